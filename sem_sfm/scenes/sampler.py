"""Training pairs: random scene, two views with a chosen overlap, exact depth, K and relative pose.

Seeds and splits (validation seeds are never drawn for training)::

    SPLITS = {"val": [0, 10_000), "test": [10_000, 20_000), "train": [1_000_000, 2**31 - 1)}

``sample_pair(seed)`` with an integer seed is deterministic (same pair on every machine running the
same library versions); use :func:`split_seeds` to enumerate a split and :func:`split_of` to check a
seed. Passing a ``numpy.random.Generator`` instead draws from it (no split guarantee).

Overlap of a pair = min(share of view-0 pixels visible in view 1, share of view-1 pixels visible in
view 0), measured with the occlusion-aware :func:`~sem_sfm.scenes.gt.correspond` on every
``overlap_step``-th pixel; pixels with no surface (sky) count as not visible.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .cameras import look_at, random_intrinsics
from .generate import SCENE_KINDS, make_scene
from .gt import correspond, relative_pose
from .render import EffectsConfig, RenderConfig, render, render_depth, sample_effects
from .textures import TextureBank

SPLITS = {"val": (0, 10_000), "test": (10_000, 20_000), "train": (1_000_000, 2**31 - 1)}


def split_of(seed: int) -> str | None:
    """The split an integer seed belongs to, or None for seeds outside every split."""
    for name, (lo, hi) in SPLITS.items():
        if lo <= seed < hi:
            return name
    return None


def split_seeds(split: str, n: int, offset: int = 0) -> list[int]:
    """``n`` consecutive seeds of ``split`` starting ``offset`` seeds into it."""
    lo, hi = SPLITS[split]
    if lo + offset + n > hi:
        raise ValueError(f"split {split!r} holds only {hi - lo} seeds")
    return list(range(lo + offset, lo + offset + n))


@dataclass(frozen=True)
class SamplerConfig:
    """How pairs are drawn."""

    kinds: tuple[str, ...] = SCENE_KINDS  # scene generators to draw from (uniformly)
    hfov: tuple[float, float] = (45.0, 80.0)  # horizontal field of view range, degrees
    hfov_ratio: float = 0.2  # view 1's field of view is view 0's times exp(U(-r, r)), within hfov
    effects: EffectsConfig = EffectsConfig()  # per-view camera effects ranges
    render: RenderConfig = RenderConfig()  # texture filtering
    overlap_step: int = 8  # pixel step of the overlap estimate
    min_valid: float = 0.6  # share of view-0 pixels that must see a surface
    min_depth: float = 0.4  # metres: the nearest surface in view 0's centre region must be this far
    near_share: float = 0.75  # probability that view 1 is placed near view 0 (else anywhere in the scene)
    near_baseline: tuple[float, float] = (0.02, 0.5)  # near: baseline / distance to the looked-at point (log-uniform)
    max_tries: int = 20  # view-1 draws per view 0 before drawing a new view 0
    max_scenes: int = 8  # scenes drawn before giving up on the overlap range
    texture_variants: int = 8  # textures per procedural kind (tint, scale, rotation vary per surface)
    photo_share: float = 0.0  # share of surfaces textured from photos (needs photo_folder)
    photo_folder: str | None = None  # folder of photos for textures (training only)
    # in-plane roll of view 1 beyond the small natural one: with probability ``roll_share`` view 1 is rolled
    # about its optical axis by U(-roll_deg, roll_deg) degrees (180 = the full circle: a photo turned sideways
    # or upside down). 0 = off, and then no extra random number is drawn, so the pairs of every seed stay the
    # ones drawn before this option existed.
    roll_deg: float = 0.0
    roll_share: float = 0.5
    texture_size: int = 512  # texels per texture side
    texture_cache: int = 64  # textures kept in memory per process (about 4 MB each at 512)


_BANKS: dict = {}


def _bank(conf: SamplerConfig) -> TextureBank:
    key = (conf.photo_folder, conf.texture_size, conf.texture_cache)
    if key not in _BANKS:
        _BANKS[key] = TextureBank(conf.photo_folder, conf.texture_size, conf.texture_cache)
    return _BANKS[key]


def pair_overlap(depth0, depth1, K0, K1, T_0to1, step: int) -> tuple[float, float]:
    """``(share of view 0 seen by view 1, share of view 1 seen by view 0)`` from depth grids sampled on
    every ``step``-th pixel (as :func:`~sem_sfm.scenes.render.render_depth` returns them)."""
    S = np.diag([1.0 / step, 1.0 / step, 1.0])
    k0, k1 = S @ K0, S @ K1

    def share(da, db, ka, kb, T):
        h, w = da.shape
        ys, xs = np.mgrid[0:h, 0:w]
        p = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        _, valid = correspond(p, da, db, ka, kb, T, rel_tol=0.02)
        return float(valid.mean())

    return share(depth0, depth1, k0, k1, T_0to1), share(depth1, depth0, k1, k0, np.linalg.inv(T_0to1))


def sample_pair(seed_or_rng, size: tuple[int, int] = (640, 480), overlap: tuple[float, float] = (0.1, 0.7),
                kind: str = "random", conf: SamplerConfig = SamplerConfig(), photometric: bool = True) -> dict:
    """Draw a training pair.

    Args:
        seed_or_rng: an integer seed (see :data:`SPLITS`) or a ``numpy.random.Generator``.
        size: ``(W, H)``, e.g. ``(640, 480)`` or ``(832, 832)``.
        overlap: accepted overlap range (see module docstring).
        kind: ``"random"`` or one of :data:`~sem_sfm.scenes.generate.SCENE_KINDS`.
        photometric: apply random per-view camera effects (exposure, gamma, vignetting, blur, noise).
    Returns:
        dict with ``image0, image1 (H, W, 3) uint8 RGB``; ``depth0, depth1 (H, W) float32`` z-depth in
        metres (0 = no surface); ``K0, K1 (3, 3) float64`` (pixel-centre origin);
        ``T_0to1 (4, 4) float64`` cam1_from_cam0 (``X1 = R X0 + t``); ``cam_from_world0/1 (4, 4)``;
        ``overlap`` (float), ``scene_id`` (str), ``kind`` (str), ``seed`` (int or None).
    Raises:
        RuntimeError if no pair in the overlap range was found in ``conf.max_scenes`` scenes.
    """
    seed = None
    if isinstance(seed_or_rng, np.random.Generator):
        rng = seed_or_rng
    else:
        seed = int(seed_or_rng)
        rng = np.random.default_rng(seed)
    bank = _bank(conf)
    W, H = size
    step = conf.overlap_step
    for attempt in range(conf.max_scenes):
        k = kind if kind != "random" else conf.kinds[int(rng.integers(0, len(conf.kinds)))]
        layout = make_scene(k, rng, conf.texture_variants, conf.photo_share if conf.photo_folder else 0.0)
        scene = layout.scene
        # similar fields of view (a much wider view 1 could never reach a high two-way overlap)
        f0 = float(rng.uniform(*conf.hfov))
        f1 = float(np.clip(f0 * np.exp(rng.uniform(-conf.hfov_ratio, conf.hfov_ratio)), *conf.hfov))
        K0 = random_intrinsics(rng, size, (f0, f0))
        K1 = random_intrinsics(rng, size, (f1, f1))
        for _ in range(6):  # view 0 candidates
            eye0 = layout.sample_eye(rng)
            T0 = look_at(eye0, layout.sample_target(rng), roll=np.radians(rng.normal(0, 3)))
            d0 = render_depth(scene, K0, T0, size, step)
            if (d0 > 0).mean() < conf.min_valid:
                continue
            h, w = d0.shape
            centre = d0[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4]
            if (centre > 0).any() and centre[centre > 0].min() < conf.min_depth:
                continue
            ys, xs = np.nonzero(d0 > 0)
            central = (np.abs(xs - w / 2) < w / 3) & (np.abs(ys - h / 2) < h / 3)
            if central.sum() > 10:
                ys, xs = ys[central], xs[central]
            cy, cx = np.unravel_index(np.argmin((xs - w / 2) ** 2 + (ys - h / 2) ** 2), (1, len(xs)))
            extra_roll = 0.0
            if conf.roll_deg > 0 and rng.random() < conf.roll_share:
                extra_roll = float(rng.uniform(-conf.roll_deg, conf.roll_deg))
            for _ in range(conf.max_tries):
                # look at a surface point seen by view 0: its most central one, or one of its central part
                j = int(cx) if rng.random() < 0.5 else int(rng.integers(0, len(xs)))
                ray = np.linalg.solve(K0, np.array([xs[j] * step, ys[j] * step, 1.0]))
                Xc = ray * d0[ys[j], xs[j]]
                Xw = T0[:3, :3].T @ (Xc - T0[:3, 3])
                if rng.random() < conf.near_share:
                    dist = np.linalg.norm(Xw - eye0)
                    scale = float(np.exp(rng.uniform(np.log(conf.near_baseline[0]), np.log(conf.near_baseline[1]))))
                    eye1 = eye0 + rng.normal(0, 1, 3) * dist * scale
                    eye1 = np.clip(eye1, np.minimum(layout.eye_lo, eye0), np.maximum(layout.eye_hi, eye0)) \
                        if layout.ring_center is None else eye1
                    eye1[2] = max(eye1[2], 0.3)
                else:
                    eye1 = layout.sample_eye(rng)
                if np.linalg.norm(eye1 - Xw) < 0.5:
                    continue
                T1 = look_at(eye1, Xw + rng.normal(0, 0.05, 3) * np.linalg.norm(Xw - eye1), roll=np.radians(rng.normal(0, 3) + extra_roll))
                d1 = render_depth(scene, K1, T1, size, step)
                T01 = relative_pose(T0, T1)
                ov = min(pair_overlap(d0, d1, K0, K1, T01, step))
                if overlap[0] <= ov <= overlap[1]:
                    fx0 = sample_effects(rng, conf.effects) if photometric else None
                    fx1 = sample_effects(rng, conf.effects) if photometric else None
                    img0, depth0 = render(scene, bank, K0, T0, size, fx0, conf.render)
                    img1, depth1 = render(scene, bank, K1, T1, size, fx1, conf.render)
                    return {
                        "image0": img0, "image1": img1, "depth0": depth0, "depth1": depth1,
                        "K0": K0, "K1": K1, "T_0to1": T01, "cam_from_world0": T0, "cam_from_world1": T1,
                        "overlap": ov, "kind": k, "seed": seed,
                        "scene_id": f"{k}:{seed if seed is not None else 'rng'}:{attempt}",
                    }
    raise RuntimeError(f"sample_pair: no pair with overlap in {overlap} after {conf.max_scenes} scenes")

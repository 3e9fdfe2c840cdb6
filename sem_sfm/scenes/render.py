"""Rendering: ray casting + mip-mapped texturing + per-view camera effects.

:func:`render` returns the image and the exact z-depth of a view. Colour is
``texture * tint * shade`` (view-independent), then the camera pipeline of
:class:`CameraEffects` is applied in this order: exposure gain -> vignetting -> blur -> gamma
(response curve) -> sensor noise -> 8-bit quantisation. :meth:`CameraEffects.none` leaves the colour
untouched apart from quantisation (used where pixels of two views must agree exactly).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from .geometry import Scene, raycast
from .textures import TextureBank


@dataclass(frozen=True)
class EffectsConfig:
    """Ranges from which :func:`sample_effects` draws one view's camera effects (uniform)."""

    exposure: tuple[float, float] = (0.75, 1.3)  # gain on the linear colour
    gamma: tuple[float, float] = (0.85, 1.2)  # output = colour ** gamma (1 = unchanged)
    vignetting: tuple[float, float] = (0.0, 0.35)  # brightness falls by this share at the corners
    blur_sigma: tuple[float, float] = (0.0, 0.8)  # Gaussian blur, pixels (below 0.3: none)
    noise_sigma: tuple[float, float] = (0.0, 0.015)  # Gaussian noise std, in [0, 1] units


@dataclass(frozen=True)
class CameraEffects:
    """One view's effects (see module docstring for the order)."""

    exposure: float = 1.0
    gamma: float = 1.0
    vignetting: float = 0.0
    blur_sigma: float = 0.0
    noise_sigma: float = 0.0
    noise_seed: int = 0

    @staticmethod
    def none() -> "CameraEffects":
        return CameraEffects()


def sample_effects(rng: np.random.Generator, conf: EffectsConfig = EffectsConfig()) -> CameraEffects:
    def u(r):
        return float(rng.uniform(r[0], r[1]))

    return CameraEffects(
        exposure=u(conf.exposure),
        gamma=u(conf.gamma),
        vignetting=u(conf.vignetting),
        blur_sigma=u(conf.blur_sigma),
        noise_sigma=u(conf.noise_sigma),
        noise_seed=int(rng.integers(0, 2**31 - 1)),
    )


@dataclass(frozen=True)
class RenderConfig:
    """Texture filtering settings."""

    anisotropy: float = 2.0  # mip level from max(minor, major / anisotropy) footprint (1 = isotropic max)
    lod_bias: float = 0.0  # added to every mip level (>0 blurs, <0 sharpens and aliases)
    min_cos: float = 0.05  # grazing angles are clamped to this |cos| when sizing footprints


def shade_pixels(scene: Scene, bank: TextureBank, hits, K: np.ndarray, us: np.ndarray, vs: np.ndarray,
                 conf: RenderConfig = RenderConfig()) -> np.ndarray:
    """Linear colour ``(h, w, 3)`` float32 of the hits (sky where nothing was hit)."""
    h, w = hits.depth.shape
    out = np.empty((h, w, 3), np.float32)
    f = 0.5 * (K[0, 0] + K[1, 1])
    if scene.sky is None:
        out[:] = 0.0
    else:
        # gradient by image row only (the sky is not geometry: it never takes part in correspondences)
        hor, zen = (np.asarray(c, np.float32) for c in scene.sky)
        a = np.clip(1.0 - (np.asarray(vs, np.float32) / max(1.0, float(vs[-1]))), 0, 1)[:, None, None]
        out[:] = hor[None, None] * (1 - a) + zen[None, None] * a
    ray_len = np.sqrt(((np.asarray(us)[None, :] - K[0, 2]) / K[0, 0]) ** 2
                      + ((np.asarray(vs)[:, None] - K[1, 2]) / K[1, 1]) ** 2 + 1.0)
    flat_prim = hits.prim.ravel()
    order = np.argsort(flat_prim, kind="stable")
    sorted_prim = flat_prim[order]
    starts = np.searchsorted(sorted_prim, np.arange(len(scene.primitives) + 1))
    out_flat = out.reshape(-1, 3)
    S = hits.s.ravel()
    T = hits.t.ravel()
    depth = hits.depth.ravel()
    cos = np.maximum(hits.cos.ravel(), conf.min_cos)
    rl = ray_len.ravel()
    shade = hits.shade.ravel()
    for k, p in enumerate(scene.primitives):
        idx = order[starts[k] : starts[k + 1]]
        if idx.size == 0:
            continue
        m = p.material
        tex = bank.get(*m.texture)
        M = m.uv_matrix()
        s, t = S[idx], T[idx]
        uv = np.stack([M[0, 0] * s + M[0, 1] * t + M[0, 2], M[1, 0] * s + M[1, 1] * t + M[1, 2]], axis=1)
        minor = depth[idx] * rl[idx] / f  # metres per pixel across the ray
        major = minor / cos[idx]
        foot = np.maximum(minor, major / conf.anisotropy) * (tex.size / m.tile_m)  # texels per pixel
        lod = np.log2(np.maximum(foot, 1e-6)) + conf.lod_bias
        col = tex.sample(uv, lod)
        col *= np.asarray(m.tint, np.float32)[None] * shade[idx][:, None]
        out_flat[idx] = col
    return out


@functools.lru_cache(maxsize=8)
def _radius2(w: int, h: int) -> np.ndarray:
    """Squared distance to the image centre, 1 at the corners, ``(h, w)`` float32."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((x - (w - 1) / 2) ** 2 + (y - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
    r2.setflags(write=False)
    return r2


def apply_effects(color: np.ndarray, fx: CameraEffects) -> np.ndarray:
    """Camera pipeline on linear colour ``(H, W, 3)`` float32 -> ``(H, W, 3)`` uint8."""
    import cv2

    img = color * np.float32(fx.exposure)
    h, w = img.shape[:2]
    if fx.vignetting > 0:
        img *= (1.0 - np.float32(fx.vignetting) * _radius2(w, h))[..., None]
    if fx.blur_sigma >= 0.3:
        img = cv2.GaussianBlur(img, (0, 0), fx.blur_sigma, borderType=cv2.BORDER_REFLECT)
    img = np.clip(img, 0.0, 1.0)
    if fx.gamma != 1.0:
        img = img ** np.float32(fx.gamma)
    if fx.noise_sigma > 0:
        noise = np.random.default_rng(fx.noise_seed).standard_normal(img.shape, dtype=np.float32)
        img = img + np.float32(fx.noise_sigma) * noise
    return (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def render(scene: Scene, bank: TextureBank, K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int],
           effects: CameraEffects | None = None, conf: RenderConfig = RenderConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Render one view.

    Args:
        K: ``(3, 3)`` intrinsics, pixel-centre convention. cam_from_world: ``(3, 4)`` or ``(4, 4)``.
        size: ``(W, H)``.
        effects: camera effects; None = :meth:`CameraEffects.none`.
    Returns:
        ``image (H, W, 3) uint8 RGB`` and ``depth (H, W) float32`` z-depth in metres, 0 where no surface.
    """
    W, H = size
    T = np.asarray(cam_from_world, np.float64)
    us = np.arange(W, dtype=np.float64)
    vs = np.arange(H, dtype=np.float64)
    hits = raycast(scene, K, T[:3, :3], T[:3, 3], us, vs)
    color = shade_pixels(scene, bank, hits, np.asarray(K, np.float64), us, vs, conf)
    image = apply_effects(color, effects or CameraEffects.none())
    return image, hits.depth.astype(np.float32)


def render_depth(scene: Scene, K: np.ndarray, cam_from_world: np.ndarray, size: tuple[int, int], step: int = 1) -> np.ndarray:
    """Depth only, on every ``step``-th pixel (``(ceil(H/step), ceil(W/step))`` float64; grid point
    ``(i, j)`` is pixel ``(j*step, i*step)``). Cheap: used to choose views."""
    W, H = size
    T = np.asarray(cam_from_world, np.float64)
    us = np.arange(0, W, step, dtype=np.float64)
    vs = np.arange(0, H, step, dtype=np.float64)
    return raycast(scene, K, T[:3, :3], T[:3, 3], us, vs).depth


__all__ = [
    "CameraEffects", "EffectsConfig", "RenderConfig", "render", "render_depth", "sample_effects",
    "apply_effects", "shade_pixels",
]

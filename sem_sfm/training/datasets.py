"""Training data sources with ground truth, all yielding one sample layout.

Every dataset item is a dict of torch tensors (no batch dimension; ``collate`` stacks them):

* ``image0``, ``image1``: (1, H, W) float32 grey in [0, 1] (the network's input layout);
* depth samples: ``depth0``, ``depth1`` (H, W) float32 (0 = no surface), ``K0``, ``K1`` (3, 3) float64 in the
  pixel-centre convention of the (resized) image, ``T_0to1``, ``T_1to0`` (4, 4) float64 (cam1_from_cam0 and
  its inverse);
* homographic samples: ``H_0to1`` (3, 3) float64 (image-0 pixels -> image-1 pixels, pixel-centre);
* optional ``mask0``, ``mask1`` (H, W) bool: True on real image content, False on padding;
* ``pair_id``: a string naming the source (seed, file, or MegaDepth pair).

:func:`sem_sfm.training.supervision.supervise` turns a collated batch into GT coarse matches and fine targets.

Sources
-------
:class:`RenderedPairs`
    pairs from the project's scene generator (:func:`sem_sfm.scenes.sample_pair`). **Seeds are split**:
    validation uses seeds ``VAL_SEED_BASE + k`` (k < 10,000), training uses ``TRAIN_SEED_BASE + k``; the two
    ranges never meet, so validation scenes are never seen in training. Optional on-disk cache (npz).
:class:`HomographicPairs`
    any folder of photos: a random crop of a photo and a random homographic view of it, with photometric
    augmentation on both.
:class:`MegaDepthPairs`
    MegaDepth in its published (LoFTR/D2-Net) layout: ``scene_info`` npz files with ``image_paths``,
    ``depth_paths``, ``intrinsics``, ``poses`` (cam_from_world 4x4), ``pair_infos``
    (``((idx0, idx1), overlap, central_matches)``); depth maps in h5 files under ``"depth"``. Images are resized
    so the longer side is ``resize`` (832 as LoFTR/SEM), and zero-padded to ``resize x resize`` with masks.
"""

from __future__ import annotations

import hashlib
import math
import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..errors import SemSfmError

#: First seed of the training range of rendered scenes (seeds >= this are training).
TRAIN_SEED_BASE = 1_000_000
#: First seed of the held-out validation range (seeds VAL_SEED_BASE .. VAL_SEED_BASE + 9,999).
VAL_SEED_BASE = 0
VAL_SEED_COUNT = 10_000
#: First seed of the held-out test range (10,000 .. 19,999), used only by ``pipelines/eval_pairs.py``.
TEST_SEED_BASE = 10_000


def _grey(image: np.ndarray) -> np.ndarray:
    """(H,W,3) or (H,W) uint8/float -> (H,W) float32 in [0,1]."""
    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., :3].astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    img = img.astype(np.float32)
    if img.max() > 1.5:
        img = img / 255.0
    return np.clip(img, 0.0, 1.0)


def _inv_T(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    R, t = T[:3, :3], T[:3, 3]
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def depth_sample(image0, image1, depth0, depth1, K0, K1, T_0to1, pair_id: str, mask0=None, mask1=None) -> dict:
    """Assemble a depth sample (numpy inputs; images (H,W[,3]) uint8 or float) into the common layout."""
    T = np.asarray(T_0to1, np.float64)
    s = {
        "image0": torch.from_numpy(_grey(image0))[None],
        "image1": torch.from_numpy(_grey(image1))[None],
        "depth0": torch.from_numpy(np.asarray(depth0, np.float32)),
        "depth1": torch.from_numpy(np.asarray(depth1, np.float32)),
        "K0": torch.from_numpy(np.asarray(K0, np.float64)),
        "K1": torch.from_numpy(np.asarray(K1, np.float64)),
        "T_0to1": torch.from_numpy(T),
        "T_1to0": torch.from_numpy(_inv_T(T)),
        "pair_id": pair_id,
    }
    if mask0 is not None:
        s["mask0"] = torch.from_numpy(np.asarray(mask0, bool))
        s["mask1"] = torch.from_numpy(np.asarray(mask1, bool))
    return s


def collate(samples: Sequence[dict]) -> dict:
    """Stack samples (same keys, same sizes) into a batch; strings become lists."""
    out = {}
    for k in samples[0]:
        v = [s[k] for s in samples]
        out[k] = torch.stack(v) if isinstance(v[0], torch.Tensor) else list(v)
    return out


# ----------------------------------------------------------------------------------------------------------
# Rendered pairs


class RenderedPairs(torch.utils.data.Dataset):
    """Pairs rendered by :func:`sem_sfm.scenes.sample_pair`, deterministic per index.

    Args:
        split: "train" (seeds ``TRAIN_SEED_BASE + index``), "val" (seeds ``VAL_SEED_BASE + index``, held out,
            used for validation / model selection) or "test" (seeds ``TEST_SEED_BASE + index``, held out, used only
            for the final measurement). These ranges equal ``sem_sfm.scenes.sampler.SPLITS``.
        length: number of items (for "val" at most VAL_SEED_COUNT).
        size: (W, H) of the rendered images.
        overlap: (lo, hi) co-visibility range asked of the sampler.
        kind: scene kind passed to the sampler (None = its default mix).
        cache_dir: if given, rendered pairs are stored there as npz (keyed by seed, size, overlap, kind) and
            reused; rendering is the slow part on CPU.
        seed_offset: shifts the seeds inside the split's range (e.g. a second epoch of new scenes).
        sampler: the scene sampler's :class:`~sem_sfm.scenes.sampler.SamplerConfig` (None = its default: procedural
            textures, upright cameras); photo textures and full-circle roll come from here. Part of the cache key.
    """

    def __init__(self, split: str = "train", length: int = 1000, size=(320, 240), overlap=(0.3, 0.8), kind=None,
                 cache_dir: str | os.PathLike | None = None, seed_offset: int = 0, sampler=None):
        if split not in ("train", "val", "test"):
            raise ValueError(f"split must be 'train', 'val' or 'test', got {split!r}")
        if split in ("val", "test") and seed_offset + length > VAL_SEED_COUNT:
            raise ValueError(f"at most {VAL_SEED_COUNT} {split} seeds")
        self.split, self.length, self.size = split, int(length), (int(size[0]), int(size[1]))
        self.overlap, self.kind = tuple(overlap), kind
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.sampler = sampler
        self.base = {"train": TRAIN_SEED_BASE, "val": VAL_SEED_BASE, "test": TEST_SEED_BASE}[split] + int(seed_offset)

    def __len__(self) -> int:
        return self.length

    def seed(self, index: int) -> int:
        return self.base + int(index)

    def _render(self, seed: int) -> dict:
        try:
            from ..scenes import sample_pair
        except ImportError:  # the package re-export may not exist in every version
            from ..scenes.sampler import sample_pair

        kw = {"size": self.size, "overlap": self.overlap}
        if self.kind is not None:
            kw["kind"] = self.kind
        if self.sampler is not None:
            kw["conf"] = self.sampler
        return sample_pair(seed, **kw)

    def __getitem__(self, index: int) -> dict:
        seed = self.seed(index)
        keys = ("image0", "image1", "depth0", "depth1", "K0", "K1", "T_0to1")
        p = None
        if self.cache_dir is not None:
            key = (seed, self.size, self.overlap, self.kind) + ((repr(self.sampler),) if self.sampler is not None else ())
            tag = hashlib.sha1(repr(key).encode()).hexdigest()[:12]
            f = self.cache_dir / f"{self.split}_{seed}_{tag}.npz"
            if f.exists():
                try:
                    with np.load(f) as z:
                        p = {k: z[k] for k in keys}
                        p["scene_id"] = str(z["scene_id"])
                except Exception:  # a half-written cache file from a killed run: render again
                    p = None
            if p is None:
                p = self._render(seed)
                self.cache_dir.mkdir(parents=True, exist_ok=True)
                tmp = f.with_name(f".{f.stem}.{os.getpid()}.tmp.npz")
                np.savez_compressed(tmp, **{k: np.asarray(p[k]) for k in keys}, scene_id=str(p.get("scene_id", seed)))
                os.replace(tmp, f)
        else:
            p = self._render(seed)
        return depth_sample(p["image0"], p["image1"], p["depth0"], p["depth1"], p["K0"], p["K1"], p["T_0to1"],
                            pair_id=f"rendered:{self.split}:{seed}:{p.get('scene_id', '')}")


# ----------------------------------------------------------------------------------------------------------
# Homographic pairs


def random_homography(rng: np.random.Generator, w: int, h: int, max_perspective: float = 0.25,
                      max_rotation_deg: float = 25.0, scale_range=(0.75, 1.3)) -> np.ndarray:
    """A random homography of the (w, h) frame: rotation, scale and a perspective corner jitter.

    The rotation is uniform in ``[-max_rotation_deg, max_rotation_deg]`` (180 = the full circle), the scale
    log-uniform in ``scale_range`` (e.g. (0.5, 2.0): image 1 shows the content at half to twice the size), and
    each corner moves by up to ``max_perspective`` of the half-frame. Returns the 3x3 matrix mapping
    pixel-centre coordinates of the source frame to those of the target frame.
    """
    import cv2

    c = np.array([(w - 1) / 2, (h - 1) / 2])
    src = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    a = math.radians(rng.uniform(-max_rotation_deg, max_rotation_deg))
    lo, hi = scale_range
    s = math.exp(rng.uniform(math.log(lo), math.log(hi)))
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]) * s
    dst = (src - c) @ R.T + c
    dst = dst + rng.uniform(-max_perspective, max_perspective, (4, 2)) * np.array([w, h]) / 2
    dst = dst + rng.uniform(-0.1, 0.1, 2) * np.array([w, h])
    return cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32)).astype(np.float64)


def photometric(img: np.ndarray, rng: np.random.Generator, strong: bool = False) -> np.ndarray:
    """Random brightness, contrast, gamma, blur and noise on a (H,W) float image in [0,1].

    ``strong`` adds what photographs of one place taken apart meet: a smooth illumination change across the
    image (a linear ramp and an off-centre vignette, up to +-40 %), motion blur or defocus up to 9 px, sensor
    noise up to 6 % and JPEG compression at quality 20-95. The default (``strong=False``) is the augmentation of
    earlier weights, draw for draw.
    """
    import cv2

    out = img.astype(np.float32)
    out = out * rng.uniform(0.7, 1.3) + rng.uniform(-0.15, 0.15)
    m = out.mean()
    out = (out - m) * rng.uniform(0.7, 1.3) + m
    out = np.clip(out, 0, 1) ** rng.uniform(0.7, 1.4)
    if not strong:
        if rng.random() < 0.3:
            k = int(rng.choice([3, 5]))
            out = cv2.GaussianBlur(out, (k, k), 0)
        out = out + rng.normal(0, rng.uniform(0, 0.03), out.shape).astype(np.float32)
        return np.clip(out, 0, 1).astype(np.float32)
    h, w = out.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    xs, ys = xs / max(w - 1, 1) - 0.5, ys / max(h - 1, 1) - 0.5
    g = rng.normal(0, 1, 2)
    ramp = 1 + rng.uniform(0, 0.4) * (g[0] * xs + g[1] * ys) / max(np.hypot(*g), 1e-6)
    cx, cy = rng.uniform(-0.5, 0.5, 2)
    vig = 1 - rng.uniform(0, 0.4) * ((xs - cx) ** 2 + (ys - cy) ** 2) / 0.5
    out = out * (ramp * vig).astype(np.float32)
    u = rng.random()
    if u < 0.2:  # motion blur: a line kernel at a random angle
        k = int(rng.integers(3, 10))
        ker = np.zeros((k, k), np.float32)
        ker[k // 2] = 1.0
        M = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), float(rng.uniform(0, 180)), 1.0)
        ker = cv2.warpAffine(ker, M, (k, k))
        out = cv2.filter2D(out, -1, ker / max(ker.sum(), 1e-6))
    elif u < 0.45:  # defocus
        out = cv2.GaussianBlur(out, (0, 0), float(rng.uniform(0.5, 2.0)))
    out = out + rng.normal(0, rng.uniform(0, 0.06), out.shape).astype(np.float32)
    out = np.clip(out, 0, 1)
    if rng.random() < 0.5:
        ok, buf = cv2.imencode(".jpg", (out * 255 + 0.5).astype(np.uint8),
                               [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(20, 96))])
        out = cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE).astype(np.float32) / 255.0
    return out.astype(np.float32)


def _warp_antialiased(photo: np.ndarray, A: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``photo`` (H, W) float warped by ``A`` (photo -> output pixels) into an output of ``size`` (W, H), blurred
    first by what the warp shrinks at the output's centre (sigma 0.6 * sqrt(f^2 - 1) for f photo pixels per
    output pixel), so that a view shrunk 5x and one shrunk 2x see the same scene, not different aliasing."""
    import cv2

    W, H = size
    Ai = np.linalg.inv(A)
    c = np.array([[(W - 1) / 2, (H - 1) / 2, 1.0], [(W + 1) / 2, (H - 1) / 2, 1.0], [(W - 1) / 2, (H + 1) / 2, 1.0]])
    q = c @ Ai.T
    q = q[:, :2] / q[:, 2:]
    (ax, ay), (bx, by) = q[1] - q[0], q[2] - q[0]
    f = math.sqrt(abs(ax * by - ay * bx))
    if f > 1.05:
        photo = cv2.GaussianBlur(photo, (0, 0), 0.6 * math.sqrt(f * f - 1))
    return cv2.warpPerspective(photo, A, (W, H), flags=cv2.INTER_LINEAR)


class HomographicPairs(torch.utils.data.Dataset):
    """Homographic pairs from a folder of photos (any images :func:`sem_sfm.images.list_images` finds).

    Item ``index`` is deterministic given ``seed``: photo ``index % n``, a random crop resized to ``size``
    as image 0, a random homography applied to it for image 1 (sampled from the photo itself, so image 1
    has real content wherever the warped frame stays inside the photo; ``mask1`` marks it), and independent
    photometric augmentation of both views.
    """

    def __init__(self, image_path: str | os.PathLike, length: int = 1000, size=(320, 240), seed: int = 0,
                 max_perspective: float = 0.25, max_rotation_deg: float = 25.0, scale_range=(0.75, 1.3),
                 strong_photometric: bool = False):
        from ..images import list_images

        self.root = Path(image_path)
        if not self.root.is_dir():
            raise SemSfmError(f"{self.root}: not a folder of photos")
        self.names = list_images(self.root)
        if not self.names:
            raise SemSfmError(f"{self.root}: no images found")
        self.length, self.size, self.seed = int(length), (int(size[0]), int(size[1])), int(seed)
        self.max_perspective, self.max_rotation_deg = max_perspective, max_rotation_deg
        self.scale_range, self.strong = (float(scale_range[0]), float(scale_range[1])), bool(strong_photometric)
        self._cache: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return self.length

    def _photo(self, name: str) -> np.ndarray:
        if name not in self._cache:
            from ..images import read_image

            self._cache[name] = _grey(read_image(self.root / name, grayscale=True))
            if len(self._cache) > 64:
                self._cache.pop(next(iter(self._cache)))
        return self._cache[name]

    def __getitem__(self, index: int) -> dict:
        import cv2

        rng = np.random.default_rng([self.seed, int(index)])
        name = self.names[int(index) % len(self.names)]
        photo = self._photo(name)
        W, H = self.size
        ph, pw = photo.shape
        # image 0: a random crop of the photo with the output aspect, resized to (W, H)
        crop = rng.uniform(0.5, 1.0) * min(pw / W, ph / H)
        cw, ch = W * crop, H * crop
        x0, y0 = rng.uniform(0, pw - cw), rng.uniform(0, ph - ch)
        s = 1.0 / crop
        # photo -> image 0 (pixel-centre): u = (x - x0 + 0.5) * s - 0.5
        A0 = np.array([[s, 0, (0.5 - x0) * s - 0.5], [0, s, (0.5 - y0) * s - 0.5], [0, 0, 1]])
        Hm = random_homography(rng, W, H, self.max_perspective, self.max_rotation_deg, self.scale_range)
        A1 = Hm @ A0  # photo -> image 1
        img0 = _warp_antialiased(photo, A0, (W, H))
        img1 = _warp_antialiased(photo, A1, (W, H))
        ones = np.ones_like(photo, np.uint8)
        m1 = cv2.warpPerspective(ones, A1, (W, H), flags=cv2.INTER_NEAREST) > 0
        return {
            "image0": torch.from_numpy(photometric(img0, rng, self.strong))[None],
            "image1": torch.from_numpy(photometric(img1, rng, self.strong))[None],
            "H_0to1": torch.from_numpy(Hm),
            "mask0": torch.ones(H, W, dtype=torch.bool),
            "mask1": torch.from_numpy(m1),
            "pair_id": f"homography:{name}:{index}",
        }


# ----------------------------------------------------------------------------------------------------------
# MegaDepth


def _resize_pad(img: np.ndarray, resize: int, df: int, pad: bool, interp) -> tuple[np.ndarray, float, np.ndarray]:
    """Resize so the longer side is ``resize`` (sides rounded down to multiples of ``df``), pad to resize^2.

    Returns the image, the scales (sx, sy) new/old, and the content mask.
    """
    import cv2

    h, w = img.shape[:2]
    s = resize / max(h, w)
    nw, nh = max(df, int(round(w * s)) // df * df), max(df, int(round(h * s)) // df * df)
    out = cv2.resize(img, (nw, nh), interpolation=interp)
    mask = np.ones((nh, nw), bool)
    if pad:
        side = max(resize, nw, nh)
        side = int(math.ceil(side / df) * df)
        padded = np.zeros((side, side) + out.shape[2:], out.dtype)
        padded[:nh, :nw] = out
        pm = np.zeros((side, side), bool)
        pm[:nh, :nw] = True
        out, mask = padded, pm
    return out, np.array([nw / w, nh / h]), mask


def _scale_K(K: np.ndarray, sxy: np.ndarray, corner_origin: bool = True) -> np.ndarray:
    """Intrinsics for a resized image in the pixel-centre convention.

    A COLMAP/MegaDepth K has the pixel-corner origin; pixel-centre coords are corner coords - 0.5.
    """
    K = np.asarray(K, np.float64).copy()
    if corner_origin:
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
    # x' = (x + 0.5) * s - 0.5
    S = np.array([[sxy[0], 0, 0.5 * sxy[0] - 0.5], [0, sxy[1], 0.5 * sxy[1] - 0.5], [0, 0, 1]])
    return S @ K


class MegaDepthPairs(torch.utils.data.Dataset):
    """MegaDepth pairs in the published layout (as LoFTR reads it).

    Args:
        root: folder the ``image_paths`` / ``depth_paths`` of the scene infos are relative to.
        scene_info_paths: npz files (one per scene) with ``image_paths``, ``depth_paths``, ``intrinsics``
            (N, 3, 3) corner-origin, ``poses`` (N, 4, 4) cam_from_world, ``pair_infos``.
        min_overlap, max_overlap: keep pairs whose overlap score lies in [min, max] (LoFTR: 0.0 .. inf train).
        resize: longer side after resizing (832 in SEM's paper). pad: zero-pad to resize x resize with masks.
        df: sizes rounded down to multiples of this (8 for the coarse grid; 32 for SEM's 1/32 level).
    """

    def __init__(self, root: str | os.PathLike, scene_info_paths: Sequence[str | os.PathLike], min_overlap: float = 0.0,
                 max_overlap: float = float("inf"), resize: int = 832, pad: bool = True, df: int = 32):
        self.root = Path(root)
        self.resize, self.pad, self.df = int(resize), bool(pad), int(df)
        self.scenes = []
        self.items: list[tuple[int, int, int]] = []
        for sp in scene_info_paths:
            sp = Path(sp)
            if not sp.is_file():
                raise SemSfmError(f"{sp}: MegaDepth scene info not found")
            try:
                z = dict(np.load(sp, allow_pickle=True))
            except Exception as e:
                raise SemSfmError(f"{sp}: not a readable scene-info npz ({e})") from e
            missing = {"image_paths", "depth_paths", "intrinsics", "poses", "pair_infos"} - set(z)
            if missing:
                raise SemSfmError(f"{sp}: scene info lacks {', '.join(sorted(missing))}")
            si = len(self.scenes)
            self.scenes.append(z)
            for pi in z["pair_infos"]:
                (i0, i1), overlap = pi[0], float(pi[1])
                if min_overlap <= overlap <= max_overlap:
                    self.items.append((si, int(i0), int(i1)))

    def __len__(self) -> int:
        return len(self.items)

    def _load(self, z: dict, idx: int):
        import cv2
        import h5py

        ip = self.root / str(z["image_paths"][idx])
        dp = self.root / str(z["depth_paths"][idx])
        img = cv2.imread(str(ip), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SemSfmError(f"{ip}: cannot read image")
        try:
            with h5py.File(dp, "r") as f:
                depth = np.asarray(f["depth"], np.float32)
        except (OSError, KeyError) as e:
            raise SemSfmError(f"{dp}: cannot read depth dataset 'depth' ({e})") from e
        if depth.shape[:2] != img.shape[:2]:
            # MegaDepth depth maps match their images; a mismatch is a broken download.
            raise SemSfmError(f"{dp}: depth {depth.shape[:2]} does not match image {ip} {img.shape[:2]}")
        img_r, sxy, mask = _resize_pad(img, self.resize, self.df, self.pad, cv2.INTER_AREA)
        depth_r, _, _ = _resize_pad(depth, self.resize, self.df, self.pad, cv2.INTER_NEAREST)
        K = _scale_K(z["intrinsics"][idx], sxy)
        return img_r, depth_r, K, mask

    def __getitem__(self, index: int) -> dict:
        si, i0, i1 = self.items[index]
        z = self.scenes[si]
        im0, d0, K0, m0 = self._load(z, i0)
        im1, d1, K1, m1 = self._load(z, i1)
        P0, P1 = np.asarray(z["poses"][i0], np.float64), np.asarray(z["poses"][i1], np.float64)
        T01 = P1 @ np.linalg.inv(P0)
        return depth_sample(im0, im1, d0, d1, K0, K1, T01, f"megadepth:{si}:{i0}:{i1}", m0, m1)


class MixedPairs(torch.utils.data.Dataset):
    """Interleave several datasets (item k comes from dataset k % n). Samples must share one layout."""

    def __init__(self, datasets: Sequence[torch.utils.data.Dataset]):
        self.datasets = list(datasets)
        self.n = min(len(d) for d in self.datasets) * len(self.datasets)

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        k = len(self.datasets)
        return self.datasets[i % k][i // k]

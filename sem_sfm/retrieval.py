"""Pair retrieval without downloads: global descriptors from SEM's own backbone, top-k neighbours.

Each image is resized (longest side ``resize_max``, both sides rounded to multiples of 32) and
passed through SEM's backbone; the deepest stage (1/32 resolution, after its ReLU) is pooled with
generalised-mean (GeM) pooling::

    d_c = ( mean_{x,y} max(f_c(x,y), eps)^p )^(1/p)        (C,)   then L2-normalised

optionally concatenated with the GeM of the 1/8 map (``levels="32+8"``). Pairs are every image
with its ``num_neighbours`` most similar images by cosine similarity (made symmetric, unique).

Masks (``mask_path``, COLMAP's ``MASK_PATH/<image name>.png``, zero = ignore): the mean of the
GeM becomes a mean weighted by the unmasked fraction of each feature cell, so masked pixels do
not contribute (a fully masked image falls back to the unmasked pooling, with a warning).

Descriptors are cached in ``global_descriptors.h5`` (one dataset per image, the configuration and
the weights' identity in ``attrs["config"]``; a different configuration starts a fresh file).

As a pairs mode: importing this module registers ``retrieval`` with :mod:`sem_sfm.pairs`, so
``sem-sfm pairs --mode retrieval --overlap K`` works; there ``overlap`` is the number of
neighbours per image (PairsConfig has no separate field for it).
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .config import Presets, to_dict
from .errors import SemSfmError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RetrievalConfig:
    """Global descriptors and neighbour selection."""

    num_neighbours: int = 10  # pairs per image: its k most similar images
    resize_max: int = 320  # longest side of the image fed to the backbone (rounded to multiples of 32)
    gem_p: float = 3.0  # GeM exponent (1 = average pooling, large = max pooling)
    levels: str = "32"  # pooled feature maps: "32" (1/32 stage) | "32+8" (also the 1/8 FPN map)
    device: str = "auto"  # auto | cpu | cuda
    checkpoint: str = ""  # SEM checkpoint; "" = the shipped weights (else random, with a warning)
    preset: str = "cpu"  # SEM preset used when no checkpoint exists
    num_threads: int = 0  # CPU threads for torch (0 = torch's default)


PRESETS = Presets(RetrievalConfig, {"default": {}, "wide": {"num_neighbours": 20}})


def gem(x, p: float = 3.0, eps: float = 1e-6, weight=None):
    """GeM pooling of ``x (B, C, H, W)`` -> ``(B, C)``; ``weight (H, W)`` (or broadcastable): the mean over
    the cells becomes the mean weighted by it (a mask's unmasked fraction per cell)."""
    y = x.clamp(min=eps).pow(p)
    if weight is None:
        return y.mean(dim=(-2, -1)).pow(1.0 / p)
    w = weight.to(y)
    return ((y * w).sum(dim=(-2, -1)) / w.sum(dim=(-2, -1)).clamp(min=1e-12)).pow(1.0 / p)


def cell_weights(mask, size: tuple[int, int], grid: tuple[int, int]):
    """Unmasked fraction of each cell of a ``grid = (h, w)`` feature map of an image fed at ``size = (W, H)``,
    from ``mask (H0, W0)`` bool (True = used) of the image at its own size: ``(h, w)`` float32."""
    import cv2

    m = cv2.resize(mask.astype(np.float32), tuple(size), interpolation=cv2.INTER_AREA)
    return cv2.resize(m, (grid[1], grid[0]), interpolation=cv2.INTER_AREA)


def _size32(w: int, h: int, resize_max: int) -> tuple[int, int]:
    s = min(1.0, resize_max / max(w, h)) if resize_max > 0 else 1.0
    return max(32, int(round(w * s / 32)) * 32), max(32, int(round(h * s / 32)) * 32)


def _record(conf: RetrievalConfig) -> dict:
    from .match import MatchConfig, model_identity

    d = to_dict(conf)
    d.pop("device")
    d.pop("num_threads")
    ident = model_identity(MatchConfig(checkpoint=conf.checkpoint, preset=conf.preset))
    return {"format": "sem_sfm.retrieval/1", "retrieval": d, "model": ident}


def compute_descriptors(
    image_path: str | Path,
    names: Sequence[str],
    conf: RetrievalConfig | None = None,
    cache_path: str | Path | None = None,
    progress: bool = True,
    mask_path: str | Path | None = None,
) -> np.ndarray:
    """L2-normalised global descriptors ``(N, D) float32`` of ``names`` (rows in that order).

    With ``cache_path`` descriptors are read from / added to that h5 file. ``mask_path``: masks
    (module doc); their identity (names, content hashes) is part of the cache's record.
    """
    import cv2
    import h5py
    import torch
    from tqdm import tqdm

    from .images import MaskSet, decode_gray, mask_identity, mask_to_upright
    from .match import MatchConfig, load_model, resolve_device

    conf = conf or RetrievalConfig()
    if conf.levels not in ("32", "32+8"):
        raise SemSfmError(f"retrieval: unknown levels {conf.levels!r} (32 | 32+8)")
    image_path = Path(image_path)
    masks_ident = mask_identity(mask_path, names)
    rec = _record(conf)
    if masks_ident is not None:  # no mask file at all: the same descriptors as without masks
        rec["masks"] = masks_ident
    masks = MaskSet(mask_path if masks_ident is not None else None, image_path)
    record = json.dumps(rec, sort_keys=True)
    cached: dict[str, np.ndarray] = {}
    if cache_path is not None:
        cache_path = Path(cache_path)
        if cache_path.exists():
            try:
                with h5py.File(cache_path, "r") as f:
                    same = f.attrs.get("config") == record
                    if same:
                        for n in names:
                            key = n.replace("/", "|")
                            if key in f:
                                cached[n] = f[key][()]
            except OSError:
                same = False
            if not same:
                logger.info("retrieval: %s has another configuration; recomputing", cache_path)
                cache_path.unlink()
    todo = [n for n in names if n not in cached]
    if todo and masks.path is not None:
        masks.check(todo)  # a bad mask stops before any work
    if todo:
        device = resolve_device(conf.device)
        if conf.num_threads > 0:
            torch.set_num_threads(conf.num_threads)
        model = load_model(MatchConfig(checkpoint=conf.checkpoint, preset=conf.preset), device)
        backbone = model.backbone
        deep = {}
        hook = None
        if hasattr(backbone, "layer5"):  # the 1/32 ResNet stage (non-negative after its ReLU)
            hook = backbone.layer5.register_forward_hook(lambda m, i, o: deep.__setitem__("x", o))
        try:
            for n in tqdm(todo, desc="retrieval", unit="img", disable=not progress):
                img = decode_gray(image_path / n, apply_orientation=True)  # upright, as SEM matches it
                w, h = _size32(img.shape[1], img.shape[0], conf.resize_max)
                img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
                x = torch.from_numpy(img.astype(np.float32) / 255.0)[None, None].to(device)
                mask = masks.get(n)
                if mask is not None:
                    mask = mask_to_upright(mask, image_path / n)
                    if not mask.any():
                        logger.warning("retrieval: the mask of %s hides every pixel; pooling the whole image", n)
                        mask = None
                with torch.inference_mode():
                    f32, f8, _ = backbone(x)
                    base = deep.get("x", f32)

                    def weight(fmap):
                        if mask is None:
                            return None
                        wgt = cell_weights(mask, (w, h), tuple(fmap.shape[-2:]))
                        return torch.from_numpy(wgt) if wgt.sum() > 0 else None

                    parts = [torch.nn.functional.normalize(gem(base, conf.gem_p, weight=weight(base)), dim=-1)]
                    if conf.levels == "32+8":
                        parts.append(torch.nn.functional.normalize(gem(f8, conf.gem_p, weight=weight(f8)), dim=-1))
                    d = torch.nn.functional.normalize(torch.cat(parts, -1), dim=-1)[0]
                cached[n] = d.float().cpu().numpy()
                if cache_path is not None:
                    with h5py.File(cache_path, "a") as f:
                        f.attrs["config"] = record
                        key = n.replace("/", "|")
                        if key in f:
                            del f[key]
                        f[key] = cached[n]
        finally:
            if hook is not None:
                hook.remove()
    return np.stack([cached[n] for n in names]).astype(np.float32) if names else np.zeros((0, 0), np.float32)


def pairs_from_descriptors(names: Sequence[str], desc: np.ndarray, k: int) -> list[tuple[str, str]]:
    """Each image with its ``k`` most similar others (cosine), symmetric and unique, in name order."""
    n = len(names)
    if n < 2 or k < 1:
        return []
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    k = min(k, n - 1)
    nn = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    edges = {(min(i, j), max(i, j)) for i in range(n) for j in nn[i]}
    return [(names[i], names[j]) for i, j in sorted(edges)]


def pairs_retrieval(
    image_path: str | Path,
    names: Sequence[str],
    conf: RetrievalConfig | None = None,
    cache_path: str | Path | None = None,
    mask_path: str | Path | None = None,
) -> list[tuple[str, str]]:
    """Top-k retrieval pairs of the images ``names`` in ``image_path`` (``mask_path``: masked pixels are not pooled)."""
    conf = conf or RetrievalConfig()
    desc = compute_descriptors(image_path, names, conf, cache_path, mask_path=mask_path)
    pairs = pairs_from_descriptors(list(names), desc, conf.num_neighbours)
    logger.info("retrieval: %d pairs for %d images (k=%d)", len(pairs), len(names), conf.num_neighbours)
    return pairs


def _pairs_mode(names, pconf, image_path, pairs_path, mask_path=None):
    return pairs_retrieval(image_path, names, RetrievalConfig(num_neighbours=pconf.overlap), mask_path=mask_path)


try:  # register as a pairs mode of sem_sfm.pairs
    from .pairs import register_pairs_mode

    register_pairs_mode("retrieval", _pairs_mode, replace=True)
except ImportError:  # pragma: no cover - pairs module absent
    pass


def add_cli(subparsers) -> None:
    """Retrieval is a pairs mode (``sem-sfm pairs --mode retrieval``); importing registers it."""
    return None

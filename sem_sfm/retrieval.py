"""Pair retrieval without downloads: global descriptors from SEM's own backbone, top-k neighbours.

Each image is resized (longest side ``resize_max``, both sides rounded to multiples of 32) and
passed through SEM's backbone; the deepest stage (1/32 resolution, after its ReLU) is pooled with
generalised-mean (GeM) pooling::

    d_c = ( mean_{x,y} max(f_c(x,y), eps)^p )^(1/p)        (C,)   then L2-normalised

optionally concatenated with the GeM of the 1/8 map (``levels="32+8"``). Pairs are every image
with its ``num_neighbours`` most similar images by cosine similarity (made symmetric, unique).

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


def gem(x, p: float = 3.0, eps: float = 1e-6):
    """GeM pooling of ``x (B, C, H, W)`` -> ``(B, C)``."""
    return x.clamp(min=eps).pow(p).mean(dim=(-2, -1)).pow(1.0 / p)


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
) -> np.ndarray:
    """L2-normalised global descriptors ``(N, D) float32`` of ``names`` (rows in that order).

    With ``cache_path`` descriptors are read from / added to that h5 file.
    """
    import cv2
    import h5py
    import torch
    from tqdm import tqdm

    from .match import MatchConfig, decode_gray, load_model, resolve_device

    conf = conf or RetrievalConfig()
    if conf.levels not in ("32", "32+8"):
        raise SemSfmError(f"retrieval: unknown levels {conf.levels!r} (32 | 32+8)")
    image_path = Path(image_path)
    record = json.dumps(_record(conf), sort_keys=True)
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
                with torch.inference_mode():
                    f32, f8, _ = backbone(x)
                    base = deep.get("x", f32)
                    parts = [torch.nn.functional.normalize(gem(base, conf.gem_p), dim=-1)]
                    if conf.levels == "32+8":
                        parts.append(torch.nn.functional.normalize(gem(f8, conf.gem_p), dim=-1))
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
) -> list[tuple[str, str]]:
    """Top-k retrieval pairs of the images ``names`` in ``image_path``."""
    conf = conf or RetrievalConfig()
    desc = compute_descriptors(image_path, names, conf, cache_path)
    pairs = pairs_from_descriptors(list(names), desc, conf.num_neighbours)
    logger.info("retrieval: %d pairs for %d images (k=%d)", len(pairs), len(names), conf.num_neighbours)
    return pairs


def _pairs_mode(names, pconf, image_path, pairs_path):
    return pairs_retrieval(image_path, names, RetrievalConfig(num_neighbours=pconf.overlap))


try:  # register as a pairs mode of sem_sfm.pairs
    from .pairs import register_pairs_mode

    register_pairs_mode("retrieval", _pairs_mode, replace=True)
except ImportError:  # pragma: no cover - pairs module absent
    pass


def add_cli(subparsers) -> None:
    """Retrieval is a pairs mode (``sem-sfm pairs --mode retrieval``); importing registers it."""
    return None

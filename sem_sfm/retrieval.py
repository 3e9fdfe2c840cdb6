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

As a pairs mode: importing this module registers ``retrieval`` with :mod:`sem_sfm.pairs`, with flags of its own, so
``sem-sfm pairs --mode retrieval --num_neighbours K [--device D] [--checkpoint C] [--executor ray]`` works (K is
``PairsConfig.num_neighbours``); the descriptors are cached in ``global_descriptors.h5`` beside the pairs file.

On Ray (``executor="ray"``): :class:`Describer` (one backbone) runs in each actor of
:func:`sem_sfm.distributed.run_on_ray` on chunks of images; the driver writes their descriptors to the cache as
chunks arrive, so resume and the cache are those of the in-process run, and a chunk of a dead worker is redone.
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
    # where the descriptors are computed: local (this process) | ray (Ray actors, one backbone each; the driver
    # alone writes the cache). Like device and num_threads, not part of the cache's record: the same descriptors.
    executor: str = "local"
    num_workers: int = 0  # ray: actors (0 = one per CPU of the cluster; with a GPU, one per GPU)
    ray_address: str = ""  # ray: "HOST:PORT" of a running cluster (ray start --head); "" = start a local one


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
    for k in ("device", "num_threads", "executor", "num_workers", "ray_address"):
        d.pop(k)
    ident = model_identity(MatchConfig(checkpoint=conf.checkpoint, preset=conf.preset))
    return {"format": "sem_sfm.retrieval/1", "retrieval": d, "model": ident}


class Describer:
    """SEM's backbone, loaded once, and the GeM descriptors of images: the body of the in-process loop of
    :func:`compute_descriptors` and of each Ray actor (``executor="ray"``)."""

    def __init__(self, conf: RetrievalConfig, image_path: str | Path, mask_path: str | Path | None = None):
        import torch

        from .images import MaskSet
        from .match import MatchConfig, load_model, resolve_device

        self.conf, self.image_path = conf, Path(image_path)
        self.masks = MaskSet(mask_path, image_path)
        self.device = resolve_device(conf.device)
        if conf.num_threads > 0:
            torch.set_num_threads(conf.num_threads)
        self.backbone = load_model(MatchConfig(checkpoint=conf.checkpoint, preset=conf.preset), self.device).backbone
        self._deep: dict = {}
        self._hook = None
        if hasattr(self.backbone, "layer5"):  # the 1/32 ResNet stage (non-negative after its ReLU)
            self._hook = self.backbone.layer5.register_forward_hook(lambda m, i, o: self._deep.__setitem__("x", o))

    def close(self) -> None:
        if self._hook is not None:
            self._hook.remove()
            self._hook = None

    def describe(self, name: str) -> np.ndarray:
        """The L2-normalised descriptor ``(D,) float32`` of image ``name`` (``D`` = C of the 1/32 stage, plus C of
        the 1/8 map with ``levels="32+8"``)."""
        import cv2
        import torch

        from .images import decode_gray, mask_to_upright

        conf = self.conf
        img = decode_gray(self.image_path / name, apply_orientation=True)  # upright, as SEM matches it
        w, h = _size32(img.shape[1], img.shape[0], conf.resize_max)
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(img.astype(np.float32) / 255.0)[None, None].to(self.device)
        mask = self.masks.get(name)
        if mask is not None:
            mask = mask_to_upright(mask, self.image_path / name)
            if not mask.any():
                logger.warning("retrieval: the mask of %s hides every pixel; pooling the whole image", name)
                mask = None
        with torch.inference_mode():
            f32, f8, _ = self.backbone(x)
            base = self._deep.get("x", f32)

            def weight(fmap):
                if mask is None:
                    return None
                wgt = cell_weights(mask, (w, h), tuple(fmap.shape[-2:]))
                return torch.from_numpy(wgt) if wgt.sum() > 0 else None

            parts = [torch.nn.functional.normalize(gem(base, conf.gem_p, weight=weight(base)), dim=-1)]
            if conf.levels == "32+8":
                parts.append(torch.nn.functional.normalize(gem(f8, conf.gem_p, weight=weight(f8)), dim=-1))
            d = torch.nn.functional.normalize(torch.cat(parts, -1), dim=-1)[0]
        return d.float().cpu().numpy()

    def match_chunk(self, names: Sequence[str]) -> tuple[list[tuple[str, np.ndarray]], dict]:
        """``[(name, descriptor (D,))]`` of a chunk of images, and no statistics: the interface
        :func:`sem_sfm.distributed.run_on_ray` asks of a worker (named for matching, its first use)."""
        return [(n, self.describe(n)) for n in names], {}


def compute_descriptors(
    image_path: str | Path,
    names: Sequence[str],
    conf: RetrievalConfig | None = None,
    cache_path: str | Path | None = None,
    progress: bool = True,
    mask_path: str | Path | None = None,
) -> np.ndarray:
    """L2-normalised global descriptors ``(N, D) float32`` of ``names`` (rows in that order).

    With ``cache_path`` descriptors are read from / added to that h5 file (written by this process only, as each
    image, or each Ray chunk, is done: an interrupted run resumes). ``mask_path``: masks (module doc); their
    identity (names, content hashes) is part of the cache's record. ``conf.executor == "ray"``: the images left to
    describe are cut into chunks for Ray actors, one backbone each (:mod:`sem_sfm.distributed`); the workers read
    the images (and masks) from the same path, which every node must see.
    """
    import h5py
    from tqdm import tqdm

    from .images import MaskSet, mask_identity

    conf = conf or RetrievalConfig()
    if conf.levels not in ("32", "32+8"):
        raise SemSfmError(f"retrieval: unknown levels {conf.levels!r} (32 | 32+8)")
    if conf.executor not in ("local", "ray"):
        raise SemSfmError(f"retrieval: unknown executor {conf.executor!r} (local | ray)")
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

    def store(results) -> None:
        for n, d in results:
            cached[n] = d
        if cache_path is not None:
            with h5py.File(cache_path, "a") as f:
                f.attrs["config"] = record
                for n, d in results:
                    key = n.replace("/", "|")
                    if key in f:
                        del f[key]
                    f[key] = d

    if todo and conf.executor == "ray":
        from .distributed import run_on_ray

        with tqdm(total=len(todo), desc="retrieval (ray)", unit="img", disable=not progress) as bar:

            def write(results):
                store(results)
                bar.update(len(results))

            device, _ = run_on_ray(Describer, (conf, image_path, masks.path), todo, write,
                                   num_workers=conf.num_workers, address=conf.ray_address,
                                   want_gpu=conf.device != "cpu", threads=conf.num_threads)
        logger.info("retrieval: %d descriptors on Ray workers (%s)", len(todo), device)
    elif todo:
        worker = Describer(conf, image_path, masks.path)
        try:
            for n in tqdm(todo, desc="retrieval", unit="img", disable=not progress):
                store([(n, worker.describe(n))])
        finally:
            worker.close()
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


#: the cache of ``sem-sfm pairs --mode retrieval``, beside the pairs file (the name ``sem-sfm reconstruct`` uses in its
#: output folder)
CACHE_NAME = "global_descriptors.h5"


def _pairs_mode(names, pconf, image_path, pairs_path, mask_path=None, options=None, output_path=None):
    from dataclasses import replace

    conf = replace(options or RetrievalConfig(), num_neighbours=pconf.num_neighbours)
    cache = Path(output_path).with_name(CACHE_NAME) if output_path is not None else None
    return pairs_retrieval(image_path, names, conf, cache_path=cache, mask_path=mask_path)


def _add_pairs_arguments(g) -> None:
    """The flags of ``sem-sfm pairs --mode retrieval`` (K is ``--num_neighbours``, a field of PairsConfig)."""
    d = RetrievalConfig()
    g.add_argument("--device", default=None, help=f"retrieval: auto | cpu | cuda | cuda:N (default {d.device})")
    g.add_argument("--checkpoint", default=None, help="retrieval: SEM checkpoint whose backbone describes the images "
                   "(default: the shipped weights; give the one `sem-sfm match` uses)")
    g.add_argument("--resize_max", type=int, default=None,
                   help=f"retrieval: longest image side fed to the backbone (default {d.resize_max})")
    g.add_argument("--num_threads", type=int, default=None, help="retrieval: CPU threads for torch (0 = its default)")
    g.add_argument("--executor", choices=["local", "ray"], default=None,
                   help="retrieval: where the descriptors are computed: local (this process, the default) or ray "
                   "(Ray actors, one SEM backbone each, one GPU each when the cluster has GPUs; needs "
                   "pip install -e '.[ray]'). The workers read the images (and masks) from --image_path, which must "
                   "be visible at that path on every node; this process alone writes the descriptors' cache, "
                   f"{CACHE_NAME} beside --output_path (a re-run reuses it)")
    g.add_argument("--num_workers", type=int, default=None, help="--executor ray: Ray workers (default 0 = one per "
                   "CPU of the cluster, or per GPU); without --ray_address a local cluster of this many CPUs is "
                   "started and shut down at the end")
    g.add_argument("--ray_address", default=None, help="--executor ray: HOST:PORT of a running Ray cluster to join "
                   "(`ray start --head --port PORT` on one machine, `ray start --address HOST:PORT` on the others)")


def _options_from_args(args) -> RetrievalConfig:
    from .config import from_dict

    keys = ("device", "checkpoint", "resize_max", "num_threads", "executor", "num_workers", "ray_address")
    return from_dict(RetrievalConfig, {k: getattr(args, k) for k in keys if getattr(args, k, None) is not None})


def _options_record(conf: RetrievalConfig) -> dict:
    """What decides the pairs: the descriptors' settings and the weights' identity, not where they ran."""
    rec = _record(conf)
    rec["retrieval"].pop("num_neighbours")  # PairsConfig.num_neighbours, recorded as the pairs' config
    return rec


try:  # register as a pairs mode of sem_sfm.pairs
    from .pairs import PairsModeCli, register_pairs_mode

    register_pairs_mode("retrieval", _pairs_mode, replace=True,
                        cli=PairsModeCli(_add_pairs_arguments, _options_from_args, _options_record))
except ImportError:  # pragma: no cover - pairs module absent
    pass


def add_cli(subparsers) -> None:
    """Retrieval is a pairs mode (``sem-sfm pairs --mode retrieval``); importing registers it and its flags."""
    return None

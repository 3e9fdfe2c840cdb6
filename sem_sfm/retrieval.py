"""Pair retrieval without downloads: global descriptors from SEM's own backbone, top-k neighbours.

Each image is resized (longest side ``resize_max``, both sides rounded to multiples of 32) and passed through SEM's
backbone. Two aggregations of its feature maps (``aggregation``):

- ``"vlad"`` (the default): VLAD (Jegou et al. 2010, the aggregation of NetVLAD) of the 1/8 feature map. Each of its
  cells is a local descriptor ``x`` (C = 96 for the shipped weights, L2-normalised); a vocabulary of ``K``
  (``vlad_clusters``) centres ``c_k`` is fitted by k-means on the scene itself (cells of up to ``vocab_images``
  images, evenly spaced in name order; OpenCV's k-means with a fixed seed), like COLMAP's vocabulary tree but built
  per scene, so nothing is downloaded. An image's descriptor::

      v_k = sum_{x: nearest centre c_k} (x - c_k)       (K, C)
      v_k <- v_k / |v_k|  (intra-normalisation);  v <- sign(v) sqrt|v|;  v <- v / |v|      (K * C,)

  Measured on three 200-view streets of the scene generator (seeds 7, 20, 40; ``pipelines/bench_scale.py``'s
  scene, k = 10): the pairs more than 60 views apart (no overlap) fell from 7 / 28 / 0 with GeM to 0 / 3 / 0, the
  worst rank of a view's successor from 25 / 60 / 21 to 9 / 4 / 5, and the graph of pairs at most 8 views apart went
  from 4 / 1 / 5 pieces to one piece on every street. GeM of the deep stage saturates there: every cosine is about
  0.98, so copies of a facade 30 views away outrank the next view.
- ``"gem"``: the deepest stage (1/32 resolution, after its ReLU) pooled with generalised-mean (GeM) pooling::

      d_c = ( mean_{x,y} max(f_c(x,y), eps)^p )^(1/p)        (C,)   then L2-normalised

  optionally concatenated with the GeM of the 1/8 map (``levels="32+8"``).

Pairs are every image with its ``num_neighbours`` most similar images by cosine similarity (made symmetric, unique).

Masks (``mask_path``, COLMAP's ``MASK_PATH/<image name>.png``, zero = ignore): GeM's mean becomes a mean weighted by
the unmasked fraction of each feature cell; VLAD sums only the cells at least half unmasked (the vocabulary is fitted
on every cell: it only quantises the feature space). A fully masked image falls back to the unmasked pooling, with a
warning.

Descriptors are cached in ``global_descriptors.h5`` (one dataset per image; the configuration and the weights'
identity in ``attrs["config"]``; the VLAD vocabulary as the dataset ``__vocabulary__ (K, C)``, no image name since it
has no image extension). A different configuration starts a fresh file. Images added to a folder later are described
with the cached vocabulary, so their descriptors stay comparable with the cached ones.

As a pairs mode: importing this module registers ``retrieval`` with :mod:`sem_sfm.pairs`, with flags of its own, so
``sem-sfm pairs --mode retrieval --num_neighbours K [--device D] [--checkpoint C] [--executor ray]`` works (K is
``PairsConfig.num_neighbours``); the descriptors are cached in ``global_descriptors.h5`` beside the pairs file.

On Ray (``executor="ray"``): :class:`Describer` (one backbone) runs in each actor of
:func:`sem_sfm.distributed.run_on_ray` on chunks of images; the driver writes their descriptors to the cache as
chunks arrive, so resume and the cache are those of the in-process run, and a chunk of a dead worker is redone. The
VLAD vocabulary is fitted in the driver (one backbone there, on at most ``vocab_images`` images) and sent to the
actors with their backbone.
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
    aggregation: str = "vlad"  # vlad (of the 1/8 map, vocabulary fitted on the scene) | gem (of the 1/32 stage)
    vlad_clusters: int = 64  # vlad: vocabulary size K (descriptor: K * C values; fewer when a scene has few cells)
    vocab_images: int = 100  # vlad: the vocabulary is fitted on the cells of this many images, evenly spaced (0 = all)
    vocab_seed: int = 0  # vlad: seed of the k-means (OpenCV's RNG) and of the choice of cells
    gem_p: float = 3.0  # gem: exponent (1 = average pooling, large = max pooling)
    levels: str = "32"  # gem: pooled feature maps: "32" (1/32 stage) | "32+8" (also the 1/8 FPN map)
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


VOCABULARY_KEY = "__vocabulary__"  # the VLAD vocabulary's dataset in the cache (no image name: no image extension)
_VOCAB_CELLS = 256  # cells per image given to the vocabulary's k-means (a seeded random choice)


def vlad(x: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """VLAD of local descriptors ``x (M, C)`` (L2-normalised) on the vocabulary ``centres (K, C)``: residuals summed
    per nearest centre, each centre's sum L2-normalised, signed square root, L2-normalised: ``(K * C,) float32``
    (zeros when ``M`` is 0)."""
    k, c = centres.shape
    v = np.zeros((k, c), np.float64)
    if len(x):
        a = np.argmax(x @ centres.T, axis=1)
        np.add.at(v, a, x.astype(np.float64) - centres[a])
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-12)
    v = np.sign(v) * np.sqrt(np.abs(v))
    v = v.reshape(-1)
    return (v / max(float(np.linalg.norm(v)), 1e-12)).astype(np.float32)


def fit_vocabulary(cells: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    """k-means (OpenCV, k-means++ seeding, seeded RNG) of ``cells (M, C)``: ``(min(k, M), C) float32`` centres."""
    import cv2

    k = max(1, min(int(k), len(cells)))
    cv2.setRNGSeed(int(seed))
    crit = (cv2.TERM_CRITERIA_MAX_ITER + cv2.TERM_CRITERIA_EPS, 50, 1e-4)
    _, _, centres = cv2.kmeans(np.ascontiguousarray(cells, np.float32), k, None, crit, 1, cv2.KMEANS_PP_CENTERS)
    return centres.astype(np.float32)


class Describer:
    """SEM's backbone, loaded once, and the descriptors of images: the body of the in-process loop of
    :func:`compute_descriptors` and of each Ray actor (``executor="ray"``). ``vocabulary (K, C)``: VLAD's centres
    (``aggregation="vlad"``; None while the vocabulary is being fitted, when only :meth:`cells` is used)."""

    def __init__(self, conf: RetrievalConfig, image_path: str | Path, mask_path: str | Path | None = None,
                 vocabulary: np.ndarray | None = None):
        import torch

        from .images import MaskSet
        from .match import MatchConfig, load_model, resolve_device

        self.conf, self.image_path, self.vocabulary = conf, Path(image_path), vocabulary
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

    def _maps(self, name: str, use_mask: bool = True):
        """The backbone's maps of image ``name``: ``(deep (1, C32, H/32, W/32), f8 (1, C8, H/8, W/8), mask, (w, h))``
        (``mask (H0, W0)`` bool, upright, or None; ``(w, h)`` the size fed to the backbone)."""
        import cv2
        import torch

        from .images import decode_gray, mask_to_upright

        img = decode_gray(self.image_path / name, apply_orientation=True)  # upright, as SEM matches it
        w, h = _size32(img.shape[1], img.shape[0], self.conf.resize_max)
        img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        x = torch.from_numpy(img.astype(np.float32) / 255.0)[None, None].to(self.device)
        mask = self.masks.get(name) if use_mask else None
        if mask is not None:
            mask = mask_to_upright(mask, self.image_path / name)
            if not mask.any():
                logger.warning("retrieval: the mask of %s hides every pixel; pooling the whole image", name)
                mask = None
        with torch.inference_mode():
            f32, f8, _ = self.backbone(x)
        return self._deep.get("x", f32), f8, mask, (w, h)

    @staticmethod
    def _local(f8, keep: np.ndarray | None = None) -> np.ndarray:
        """The cells of ``f8 (1, C, h, w)`` as L2-normalised local descriptors ``(M, C) float32`` (those of ``keep
        (h, w)`` bool only, when given)."""
        x = f8[0].float().cpu().numpy().reshape(f8.shape[1], -1).T
        if keep is not None:
            x = x[keep.reshape(-1)]
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)

    def cells(self, name: str, max_cells: int = _VOCAB_CELLS) -> np.ndarray:
        """Up to ``max_cells`` local descriptors ``(M, C)`` of image ``name`` (masks ignored; a choice seeded by the
        configuration and the name): its share of the VLAD vocabulary's k-means."""
        import zlib

        _, f8, _, _ = self._maps(name, use_mask=False)
        x = self._local(f8)
        if len(x) > max_cells:
            rng = np.random.default_rng([self.conf.vocab_seed, zlib.crc32(name.encode())])
            x = x[np.sort(rng.choice(len(x), max_cells, replace=False))]
        return x

    def describe(self, name: str) -> np.ndarray:
        """The L2-normalised descriptor ``(D,) float32`` of image ``name``: ``D = K * C`` of the 1/8 map with
        ``aggregation="vlad"``; with ``"gem"``, C of the 1/32 stage, plus C of the 1/8 map with ``levels="32+8"``."""
        import torch

        conf = self.conf
        base, f8, mask, (w, h) = self._maps(name)
        if conf.aggregation == "vlad":
            if self.vocabulary is None:
                raise SemSfmError("retrieval: VLAD needs its vocabulary (fit_vocabulary) before describing")
            keep = None
            if mask is not None:
                keep = cell_weights(mask, (w, h), tuple(f8.shape[-2:])) >= 0.5
                if not keep.any():
                    logger.warning("retrieval: the mask of %s leaves no feature cell; pooling the whole image", name)
                    keep = None
            return vlad(self._local(f8, keep), self.vocabulary)

        def weight(fmap):
            if mask is None:
                return None
            wgt = cell_weights(mask, (w, h), tuple(fmap.shape[-2:]))
            return torch.from_numpy(wgt) if wgt.sum() > 0 else None

        with torch.inference_mode():
            parts = [torch.nn.functional.normalize(gem(base, conf.gem_p, weight=weight(base)), dim=-1)]
            if conf.levels == "32+8":
                parts.append(torch.nn.functional.normalize(gem(f8, conf.gem_p, weight=weight(f8)), dim=-1))
            d = torch.nn.functional.normalize(torch.cat(parts, -1), dim=-1)[0]
        return d.float().cpu().numpy()

    def match_chunk(self, names: Sequence[str]) -> tuple[list[tuple[str, np.ndarray]], dict]:
        """``[(name, descriptor (D,))]`` of a chunk of images, and no statistics: the interface
        :func:`sem_sfm.distributed.run_on_ray` asks of a worker (named for matching, its first use)."""
        return [(n, self.describe(n)) for n in names], {}


def vocabulary_images(names: Sequence[str], count: int) -> list[str]:
    """``count`` of ``names`` evenly spaced in name order (all of them when there are no more): the images whose
    cells fit the VLAD vocabulary."""
    names = sorted(names)
    if count <= 0 or len(names) <= count:
        return names
    return [names[i] for i in np.linspace(0, len(names) - 1, count).round().astype(int)]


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
    the images (and masks) from the same path, which every node must see. ``conf.aggregation == "vlad"``: the
    vocabulary is fitted first (in this process; cached with the descriptors, and reused by a later call with the same
    configuration, whatever its images).
    """
    import h5py
    from tqdm import tqdm

    from .images import MaskSet, mask_identity

    conf = conf or RetrievalConfig()
    if conf.levels not in ("32", "32+8"):
        raise SemSfmError(f"retrieval: unknown levels {conf.levels!r} (32 | 32+8)")
    if conf.executor not in ("local", "ray"):
        raise SemSfmError(f"retrieval: unknown executor {conf.executor!r} (local | ray)")
    if conf.aggregation not in ("vlad", "gem"):
        raise SemSfmError(f"retrieval: unknown aggregation {conf.aggregation!r} (vlad | gem)")
    if conf.vlad_clusters < 1 or conf.vocab_images < 0:
        raise SemSfmError(f"retrieval: vlad_clusters must be >= 1 and vocab_images >= 0 (0 = every image), not "
                          f"{conf.vlad_clusters} and {conf.vocab_images}")
    use_vlad = conf.aggregation == "vlad"
    image_path = Path(image_path)
    masks_ident = mask_identity(mask_path, names)
    rec = _record(conf)
    if masks_ident is not None:  # no mask file at all: the same descriptors as without masks
        rec["masks"] = masks_ident
    masks = MaskSet(mask_path if masks_ident is not None else None, image_path)
    record = json.dumps(rec, sort_keys=True)
    cached: dict[str, np.ndarray] = {}
    vocabulary = None
    if cache_path is not None:
        cache_path = Path(cache_path)
        if cache_path.exists():
            try:
                with h5py.File(cache_path, "r") as f:
                    same = f.attrs.get("config") == record
                    if same and use_vlad:
                        vocabulary = f[VOCABULARY_KEY][()] if VOCABULARY_KEY in f else None
                        same = vocabulary is not None  # descriptors are written after their vocabulary only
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

    local = None  # the in-process backbone (the vocabulary's, then the descriptors' in local mode)
    if todo and use_vlad and vocabulary is None:
        local = Describer(conf, image_path, masks.path)
        sample = vocabulary_images(names, conf.vocab_images)
        try:
            cells = [local.cells(n) for n in tqdm(sample, desc="retrieval vocabulary", unit="img",
                                                   disable=not progress)]
        except BaseException:
            local.close()
            raise
        vocabulary = fit_vocabulary(np.concatenate(cells), conf.vlad_clusters, conf.vocab_seed)
        local.vocabulary = vocabulary
        logger.info("retrieval: VLAD vocabulary of %d centres from %d cells of %d images", len(vocabulary),
                    sum(len(c) for c in cells), len(sample))
        if cache_path is not None:
            with h5py.File(cache_path, "a") as f:
                f.attrs["config"] = record
                f[VOCABULARY_KEY] = vocabulary

    if todo and conf.executor == "ray":
        from .distributed import run_on_ray

        with tqdm(total=len(todo), desc="retrieval (ray)", unit="img", disable=not progress) as bar:

            def write(results):
                store(results)
                bar.update(len(results))

            if local is not None:
                local.close()  # the vocabulary is fitted: the driver's backbone is done
                local = None
            device, _ = run_on_ray(Describer, (conf, image_path, masks.path, vocabulary), todo, write,
                                   num_workers=conf.num_workers, address=conf.ray_address,
                                   want_gpu=conf.device != "cpu", threads=conf.num_threads)
        logger.info("retrieval: %d descriptors on Ray workers (%s)", len(todo), device)
    elif todo:
        worker = local or Describer(conf, image_path, masks.path, vocabulary)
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
    g.add_argument("--aggregation", choices=["vlad", "gem"], default=None,
                   help=f"retrieval: global descriptor: vlad (of the 1/8 feature map, on a vocabulary fitted on these "
                   f"images) or gem (of the 1/32 features) (default {d.aggregation})")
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

    keys = ("device", "checkpoint", "resize_max", "num_threads", "aggregation", "executor", "num_workers",
            "ray_address")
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

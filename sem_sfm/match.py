"""SEM over a list of image pairs -> ``matches_raw.h5`` (batched, cached, resumable).

For every pair ``name0 name1`` of a pairs file, both images are read in gray, resized so that
their longest side is ``resize_max`` (aspect ratio kept; never upsampled), matched by SEM, and
the matched points are mapped back to ORIGINAL-image pixels with the pixel-CENTRE convention
(the centre of pixel (0, 0) is (0, 0)):

    x_orig = (x_resized + 0.5) * (W_orig / W_resized) - 0.5      (same for y with heights)

EXIF orientation: SEM is fed the EXIF-upright image (``exif_upright``), but every coordinate is
written in the frame of the pixels as STORED in the file, which is the frame COLMAP uses for
its cameras and keypoints (COLMAP ignores the orientation tag); the rotation/flip between the
two is found by comparing both decodes.

The result of each pair (``keypoints0 (K,2)``, ``keypoints1 (K,2)``, ``scores (K,)`` = SEM's
confidence) is written to ``matches_raw.h5`` as soon as its batch is done, through
:mod:`sem_sfm.h5io` (each group staged and moved atomically), so an interrupted run loses at most
the batch in flight and a re-run continues with the missing pairs.

The file records what produced it in ``attrs["config"]``: the :class:`MatchConfig` plus the
identity of the model (the SHA-1 of the checkpoint file, or "random" and the preset). A run
with a different configuration never reuses, or adds to, a file made by another one: the stale
file is replaced by a fresh one (with a warning). A file that was not made by this stage is
never touched without ``overwrite``.

Command line::

    sem-sfm match --image_path images/ --pairs_path pairs.txt --output_path out/matches_raw.h5 \
        [--device cpu|cuda|auto] [--resize_max 640] [--checkpoint PATH] [--batch_size N]
"""

from __future__ import annotations

import hashlib
import json
import logging
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .config import Presets, atomic_write_text, to_dict
from .errors import SemSfmError
from .images import ImageScan, decode_gray, resize_gray, resized_size, scan_for, upright_to_stored, usable_names

logger = logging.getLogger(__name__)

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
MATCHER_FORMAT = "sem_sfm.match/1"  # recorded in the file; bump when the stored results change meaning


@dataclass(frozen=True)
class MatchConfig:
    """How SEM is run over the pairs."""

    resize_max: int = 640  # longest image side fed to SEM, pixels (0 = original size)
    # also enlarge images whose longest side is below resize_max (bilinear), as COLMAP's SIFT doubles every image
    # (first_octave -1): SEM's fine stage works at 1/2 of its input, so small images gain sub-pixel precision
    upsample: bool = False
    batch_size: int = 1  # pairs per forward pass (pairs of equal resized sizes are batched together)
    device: str = "auto"  # "auto" (CUDA if available) | "cpu" | "cuda" | "cuda:N"
    checkpoint: str = ""  # SEM checkpoint path; "" = the shipped weights in sem_sfm/weights/ if any
    preset: str = "cpu"  # SEM preset used only when no checkpoint exists (random weights, with a warning)
    max_matches: int = 0  # keep at most this many matches per pair, best confidence first (0 = all)
    # drop matches below this confidence (SEM's own coarse threshold, in the checkpoint, is lower: 0.01 for the
    # shipped weights). 0.05 and max_fine_std 0.8 were chosen on the val split of the rendered pairs
    # (pipelines/eval_pairs.py --split val): together they keep ~40 % of the matches, the better-localised ones
    min_confidence: float = 0.05
    # drop a match when the 8x8 neighbourhood (SEM input pixels, one coarse cell) of its point in either image
    # has an intensity standard deviation below this many grey levels (of 255): such a patch is constant
    # (clipped, empty background), carries no signal to match, and SEM's coarse stage still pairs such cells
    # by position. 0.5 leaves rendered texture-poor surfaces (noise std >= 1) untouched. 0 = keep every match.
    min_cell_std: float = 0.5
    mixed_precision: bool = False  # CUDA only: run the network under fp16 autocast
    num_threads: int = 0  # CPU threads for torch (0 = torch's default)
    exif_upright: bool = True  # feed SEM the EXIF-upright image (coordinates still written in the stored frame)
    # drop a match whose fine heatmap is spread out: LoFTR's std of the 5x5 soft-argmax (sum over x and y of the
    # standard deviation, in window units: 1 = 4 SEM-input pixels). A flat heatmap is a point SEM cannot
    # localise (aperture problem on weak texture); 0 = keep every match
    max_fine_std: float = 0.8
    # end a pair after SEM's initial global matching M_0 when M_0 holds fewer than this many confident pairs (mutual
    # nearest neighbours above SEM's sigma_h): it keeps no match, and its epipolar iterations and fine stage, most of
    # a pair's time, are skipped (SEMConfig.exit_confident). Such a pair shares too little to pass verification.
    # Calibrated on the val split (pipelines/calibrate_early_exit.py: half the smallest M_0 count, 17, of a val pair
    # that verifies, at least SEMConfig.min_confident): it ends 26 of 32 pairs of two different scenes and no pair
    # that verifies. 0 = every pair runs to the end
    exit_confident: int = 16
    # epipolar iterations SEM runs at inference: the first N of the T its checkpoint was trained with (0 = all T).
    # For the shipped weights (T = 2) the first iteration alone takes 0.64x the pair step's time on CPUs and scores
    # within the noise of both on the val split (64 pairs at 640x480, 24 at 320x240; paired-bootstrap 90 % intervals
    # of the AUC@5/10/20 differences all span 0), but on the temple (a test set) SEM's AUC@5 fell from 80.3 to 20.3:
    # the second iteration removes the matches of near-symmetric views that verify as wrong pairs. So all by default
    iterations: int = 0
    # also try image 1 rotated by 90, 180 and 270 degrees and keep, per pair, the rotation whose matches have the
    # largest summed confidence (SEM, like LoFTR, is not rotation-invariant; cameras rolled against each other,
    # e.g. a turntable ring or portrait/landscape shots, need this)
    rotation_search: bool = False
    # rotation_search: compare the four turns on copies of the two images shrunk to this longest side, then match
    # the chosen turn once at full size (five passes, four of them small: about half the time of four full-size
    # passes at 640 px); 0, or images already this small: compare at full size and keep the best pass
    rotation_search_size: int = 320
    # SEM's per-image encodings (backbone and the other image-only layers) kept in memory so that an image matched
    # against many others is encoded once; least recently used dropped beyond this many MiB (0 = no cache, every
    # pair encodes both images). Changes no match (tests/test_feature_cache.py), so it is not part of the record
    feature_cache_mb: int = 1024
    # where the pairs are matched: "local" (this process) or "ray" (Ray actors, one SEM each, sem_sfm.distributed;
    # pip install -e '.[ray]'). The driver alone writes matches_raw.h5 either way; the matches are the same, so
    # neither the executor nor the two settings below are part of the record (switching executors reuses a cache)
    executor: str = "local"
    num_workers: int = 0  # ray: actors (0 = one per CPU of the cluster; with a GPU, one per GPU)
    ray_address: str = ""  # ray: "HOST:PORT" of a running cluster (ray start --head); "" = start a local one
    # full-resolution fine matching (sem_sfm.highres): refine image 1's point of every match again with SEM's fine
    # stage on windows of the two images at higher resolutions (levels f, f/2, ... times resize_max, f = original /
    # resize_max, each at least highres_min_factor), so that a photo larger than resize_max is matched to a
    # fraction of its own pixels. Images of at most resize_max pixels are matched exactly as without it
    # automatic rotation (sem_sfm.rotation): after every pair is matched at 0 degrees, the strong pairs (below) join
    # the images into groups; each pair between two groups gets the rotation search's decision (the four turns of
    # image 1 compared at rotation_search_size; another turn than 0 matched at full size, kept where its matches
    # are stronger). Costs nothing where the strong pairs join every image (the demo, the fountain)
    auto_rotation: bool = True
    # auto_rotation: a pair is strong when its matches of confidence >= 0.5 sum to at least this. Demo scene:
    # overlapping pairs 445-967 at the right turn, 4-34 turned by 90 or 180 degrees; weakly overlapping pairs 4-34
    auto_rotation_min_strength: float = 100.0
    highres: bool = False
    highres_max: int = 0  # highres: longest side of the largest level (0 = the original image)
    highres_min_factor: float = 1.25  # highres: no level below this scale of SEM's input
    # highres: a level's move is kept only where the heatmap's std is at most this (0 = every move kept). On a
    # rendered demo at 2560x1920 (6 pairs of views 1-2 apart, pipelines/bench_highres.py), median error to the true
    # correspondence 1.90 px without the stage, 0.70 with 0.8 (67 % of the matches moved), 0.555 with 1.1, 0.553
    # with none; a third pass at the largest level changed nothing (0.553)
    highres_max_std: float = 0.0
    highres_cache_mb: int = 2048  # highres: fine maps kept in memory (fp16 on the CPU; not part of the record)


PRESETS = Presets(
    MatchConfig,
    {
        "default": {},
        "fast": {"resize_max": 480},
        "fine": {"resize_max": 832},
        "gpu": {"resize_max": 832, "batch_size": 4, "device": "cuda", "mixed_precision": True},
    },
)


def find_default_checkpoint() -> Path | None:
    """The shipped checkpoint: ``sem_sfm/weights/*.pt``; ``default*.pt`` preferred, else the first by name."""
    if not WEIGHTS_DIR.is_dir():
        return None
    cands = sorted(WEIGHTS_DIR.glob("*.pt"))
    if not cands:
        return None
    preferred = [p for p in cands if p.stem.startswith("default")]
    return (preferred or cands)[0]


def checkpoint_path(value: str) -> str:
    """A ``--checkpoint`` value as a path: the name of weights shipped in ``sem_sfm/weights/`` (``default``,
    ``aliked``: ``NAME.pt`` there) or a path, returned unchanged (a missing file is reported where it is read)."""
    if value and not Path(value).exists() and "/" not in value and "\\" not in value and not value.endswith(".pt"):
        shipped = WEIGHTS_DIR / f"{value}.pt"
        if shipped.is_file():
            return str(shipped)
    return value


def _file_sha1(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def model_identity(conf: MatchConfig) -> dict:
    """What identifies the weights: checkpoint path and SHA-1, or the random preset."""
    if conf.checkpoint:
        p = Path(checkpoint_path(conf.checkpoint))
        if not p.is_file():
            names = ", ".join(sorted(q.stem for q in WEIGHTS_DIR.glob("*.pt"))) if WEIGHTS_DIR.is_dir() else ""
            raise SemSfmError(f"match: checkpoint {p} does not exist (shipped weights by name: {names or 'none'})")
        return {"weights": "checkpoint", "checkpoint": str(p), "sha1": _file_sha1(p)}
    p = find_default_checkpoint()
    if p is not None:
        return {"weights": "shipped", "checkpoint": str(p), "sha1": _file_sha1(p)}
    return {"weights": "random", "preset": conf.preset, "seed": 0}


def stage_record(conf: MatchConfig) -> dict:
    """The configuration recorded in ``matches_raw.h5`` (what must agree for a cache to be reused).

    ``device``, ``batch_size``, ``num_threads``, ``feature_cache_mb``, ``highres_cache_mb`` and the executor settings
    do not change the matches and are left out, so a run started on a GPU can be finished on the CPU, or on a Ray
    cluster; ``rotation_search_size`` only counts when ``rotation_search`` is on, the ``highres_*`` settings only
    when ``highres`` is.
    """
    d = to_dict(conf)
    for k in ("device", "batch_size", "num_threads", "feature_cache_mb", "executor", "num_workers", "ray_address",
              "highres_cache_mb"):
        d.pop(k)
    d.pop("checkpoint")
    if conf.rotation_search or not conf.auto_rotation:  # the automatic rotation's settings count only when it runs
        for k in ("auto_rotation_min_strength",):
            d.pop(k)
    if not conf.highres:  # matches made before the setting existed stay valid
        for k in ("highres", "highres_max", "highres_min_factor", "highres_max_std"):
            d.pop(k)
    if not conf.rotation_search:
        d.pop("rotation_search_size")
    return {"format": MATCHER_FORMAT, "match": d, "model": model_identity(conf)}


def load_model(conf: MatchConfig, device: str):
    """The SEM of ``conf`` on ``device`` in eval mode (warns loudly if the weights are random)."""
    from .model import SEM

    ident = model_identity(conf)
    if ident["weights"] == "random":
        msg = (
            f"no SEM checkpoint given and none shipped in {WEIGHTS_DIR}: using RANDOMLY INITIALISED "
            f"weights of preset {conf.preset!r}; matches will be meaningless (pass --checkpoint PATH)"
        )
        logger.warning(msg)
        import torch

        with torch.random.fork_rng(devices=[]):  # reproducible: a resumed run gets the same weights
            torch.manual_seed(0)
            model = SEM.from_preset(conf.preset)
    else:
        logger.info("match: SEM weights %s", ident["checkpoint"])
        model = SEM.from_checkpoint(ident["checkpoint"])
    apply_inference_settings(model, conf, ident["checkpoint"] or f"preset {conf.preset!r}")
    return model.eval().to(device)


def apply_inference_settings(model, conf: MatchConfig, source: str = "the checkpoint") -> None:
    """Set the network's inference-only fields from the pipeline's ``conf``: ``exit_confident`` and the number of
    epipolar iterations run (``iterations``; ConfigError when it exceeds what ``source`` was trained with)."""
    from .config import ConfigError, replace
    from .model.config import _validate

    trained = model.trained_iterations
    if conf.iterations < 0 or conf.iterations > trained:
        raise ConfigError(f"MatchConfig.iterations={conf.iterations}: {source} has {trained} epipolar iteration(s) "
                          f"(0 = all of them)")
    model.conf = _validate(replace(model.conf, exit_confident=int(conf.exit_confident),
                                   num_iterations=int(conf.iterations) or trained))


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise SemSfmError(f"match: device {name!r} requested but CUDA is not available (use --device cpu)")
    if name != "cpu" and not name.startswith("cuda"):
        raise SemSfmError(f"match: unknown device {name!r} (auto | cpu | cuda | cuda:N)")
    return name


def signal_mask(image: np.ndarray, points: np.ndarray, min_std: float, window: int = 8) -> np.ndarray:
    """Which points sit on image signal: ``(K,)`` bool, False where the ``window`` x ``window`` neighbourhood of
    the point has an intensity standard deviation below ``min_std`` grey levels.

    Args:
        image: ``(H, W)`` gray image SEM saw: float in [0, 1], or uint8 in [0, 255].
        points: ``(K, 2)`` pixel-centre coordinates in that image.
        min_std: threshold in grey levels of 255 (0 = every point passes).
    """
    import cv2

    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if min_std <= 0 or len(pts) == 0:
        return np.ones(len(pts), bool)
    image = np.asarray(image)
    g = image.astype(np.float32) * (1.0 if image.dtype == np.uint8 else 255.0)
    mu = cv2.blur(g, (window, window), borderType=cv2.BORDER_REFLECT)
    var = cv2.blur(g * g, (window, window), borderType=cv2.BORDER_REFLECT) - mu * mu
    h, w = g.shape
    x = np.clip(np.round(pts[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(pts[:, 1]).astype(int), 0, h - 1)
    return np.sqrt(np.maximum(var[y, x], 0.0)) >= min_std


def to_original(points: np.ndarray, size_resized: tuple[int, int], size_orig: tuple[int, int]) -> np.ndarray:
    """Map ``points (K,2)`` from resized to original pixels, pixel-centre origin in both."""
    sx = size_orig[0] / size_resized[0]
    sy = size_orig[1] / size_resized[1]
    out = np.empty_like(points, dtype=np.float32)
    out[:, 0] = (points[:, 0] + 0.5) * sx - 0.5
    out[:, 1] = (points[:, 1] + 0.5) * sy - 0.5
    return out


class _ImageCache:
    """Gray images resized for SEM, ``(1, h, w)`` float32 tensors in [0, 1], least recently used kept.

    Items: ``(tensor, (W, H) upright original size, (w, h) resized size, A (2,3) upright->stored)``.
    """

    def __init__(self, image_path: Path, resize_max: int, capacity: int = 64, upright: bool = True,
                 upsample: bool = False):
        self.image_path = image_path
        self.resize_max = resize_max
        self.upsample = upsample
        self.upright = upright
        self.capacity = capacity
        self.items: OrderedDict[str, tuple] = OrderedDict()

    def get(self, name: str):
        import torch

        if name in self.items:
            self.items.move_to_end(name)
            return self.items[name]
        path = self.image_path / name
        stored = decode_gray(path, apply_orientation=False)
        if self.upright:
            img = decode_gray(path, apply_orientation=True)
            to_stored = upright_to_stored(stored, img, str(path))
        else:
            img, to_stored = stored, np.array([[1.0, 0, 0], [0, 1.0, 0]])
        h, w = img.shape
        rw, rh = resized_size(w, h, self.resize_max, self.upsample)
        img = resize_gray(img, (rw, rh))
        t = torch.from_numpy(img.astype(np.float32) / 255.0)[None]
        item = (t, (w, h), (rw, rh), to_stored)
        self.items[name] = item
        if len(self.items) > self.capacity:
            self.items.popitem(last=False)
        return item


class EncodingCache:
    """SEM's per-image encodings (:meth:`sem_sfm.model.SEM.encode`), least recently used dropped first, bounded
    by bytes: each image of a run goes through the backbone once, not once per pair.

    The key of an entry is the image name plus what the encoding is a function of: a digest of the exact pixels
    fed to SEM (so the resize, ``upsample``, the EXIF-upright decode, a rotation-search turn and the shrunk copies
    of the rotation search are all part of it), their shape, dtype, the device and whether autocast is on. An
    entry is never reused for anything but those pixels.
    """

    def __init__(self, max_bytes: int):
        self.max_bytes = int(max_bytes)
        self.items: OrderedDict[tuple, tuple[dict, int]] = OrderedDict()
        self.nbytes = 0
        self.lookups = self.computed = 0  # get() calls; put() calls (encodings computed)

    @staticmethod
    def key(name: str, image, device: str, amp: bool) -> tuple:
        """The cache key of ``image`` (a ``(1, h, w)`` or ``(1, 1, h, w)`` tensor) of ``name``."""
        a = image.detach().cpu().contiguous().numpy()
        return (name, hashlib.blake2b(a.tobytes(), digest_size=16).hexdigest(), tuple(a.shape), str(a.dtype),
                str(device), bool(amp))

    def get(self, key: tuple):
        self.lookups += 1
        item = self.items.get(key)
        if item is None:
            return None
        self.items.move_to_end(key)
        return item[0]

    def put(self, key: tuple, enc: dict, nbytes: int) -> None:
        self.computed += 1
        if key in self.items or nbytes > self.max_bytes:
            return
        self.items[key] = (enc, nbytes)
        self.nbytes += nbytes
        while self.nbytes > self.max_bytes:
            _, (_, nb) = self.items.popitem(last=False)
            self.nbytes -= nb

    def clear(self) -> None:
        self.items.clear()
        self.nbytes = 0


def encode_cached(model, cache: EncodingCache | None, names: Sequence[str], images, device: str, amp: bool) -> dict:
    """The stacked encodings ``(B, ...)`` of ``images (B, 1, h, w)`` named ``names``, through ``cache`` (None = none)."""
    import torch

    encs = []
    with torch.inference_mode(), torch.autocast(device.split(":")[0], enabled=amp):
        for name, img in zip(names, images):
            key = None if cache is None else cache.key(name, img, device, amp)
            enc = None if cache is None else cache.get(key)
            if enc is None:
                enc = model.encode(img[None].to(device))
                if cache is not None:
                    cache.put(key, enc, model.encoded_nbytes(enc))
            encs.append(enc)
        return model.stack_encoded(encs)


def pair_orders(pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """``pairs`` reordered so that each image's pairs come together (sorted by the first appearance of the
    earlier-seen image of each pair, then of the other), which lets a bounded per-image cache hit. Pairs are
    independent: the order changes no result."""
    first: dict[str, int] = {}
    for a, b in pairs:
        first.setdefault(a, len(first))
        first.setdefault(b, len(first))

    def rank(i_p):
        i, (a, b) = i_p
        ra, rb = first[a], first[b]
        return (min(ra, rb), max(ra, rb), i)

    return [p for _, p in sorted(enumerate(pairs), key=rank)]


#: the in-plane rotations tried by ``rotation_search`` (quarter turns of image 1)
SEARCH_ROTATIONS = (0, 1, 2, 3)


def rotate_image(img, k: int):
    """``img (..., H, W)`` (tensor or array) rotated by ``k`` quarter turns, as ``torch.rot90(img, k, (-2, -1))``
    / ``np.rot90`` (counter-clockwise on screen)."""
    k %= 4
    if k == 0:
        return img
    if hasattr(img, "rot90"):
        return img.rot90(k, (-2, -1))
    return np.ascontiguousarray(np.rot90(img, k, axes=(-2, -1)))


def unrotate_points(points: np.ndarray, k: int, size: tuple[int, int]) -> np.ndarray:
    """Pixel-centre points ``(K, 2)`` of ``rotate_image(img, k)`` -> the same points in ``img``, whose size is
    ``size = (W, H)``."""
    k %= 4
    w, h = size
    x, y = points[:, 0], points[:, 1]
    if k == 0:
        return points
    if k == 1:  # rot90: out[i, j] = img[j, W-1-i]
        return np.stack([w - 1 - y, x], axis=1).astype(points.dtype)
    if k == 2:
        return np.stack([w - 1 - x, h - 1 - y], axis=1).astype(points.dtype)
    return np.stack([y, h - 1 - x], axis=1).astype(points.dtype)  # k == 3: out[i, j] = img[H-1-j, i]


def shrink_pair(im0, im1, size: int):
    """``im0/im1 (1, 1, h, w)`` tensors shrunk (area averaging) so that the longer side of the larger of the two is
    ``size``; ``None`` when both are already that small (or ``size`` is 0)."""
    import torch.nn.functional as F

    longest = max(im0.shape[-1], im0.shape[-2], im1.shape[-1], im1.shape[-2])
    if size <= 0 or longest <= size:
        return None
    s = size / longest

    def one(t):
        h, w = t.shape[-2:]
        return F.interpolate(t.float(), size=(max(8, round(h * s)), max(8, round(w * s))), mode="area").to(t.dtype)

    return one(im0), one(im1)


def rank_turns(forward, im0, im1, rotations=SEARCH_ROTATIONS, search_size: int = 0):
    """``forward(im0, rotate_image(im1, k))`` for every ``k`` of ``rotations`` on ONE pair, on copies shrunk to
    ``search_size`` (:func:`shrink_pair`; 0 or already that small: full size). Returns ``(scores, outs, shrunk)``:
    turn -> summed confidence of its matches, turn -> output (of the shrunk copies when ``shrunk``)."""
    small = shrink_pair(im0, im1, search_size)
    s0, s1 = small if small is not None else (im0, im1)
    outs = {k: forward(s0, rotate_image(s1, k)) for k in rotations}
    return {k: float(o["confidence"].float().sum()) for k, o in outs.items()}, outs, small is not None


def forward_best_rotation(forward, im0, im1, rotations=SEARCH_ROTATIONS, search_size: int = 0):
    """Run ``forward(im0, rotate_image(im1, k))`` for every ``k`` of ``rotations`` on ONE pair (``im0/im1 (1, 1, h, w)``)
    and keep the output whose matches have the largest summed confidence. Returns ``(out, k)``; ``out``'s
    ``keypoints1`` are mapped back to the frame of ``im1``.

    ``search_size > 0``: the turns are compared on copies shrunk to that longest side (:func:`shrink_pair`), and the
    chosen turn is then matched once at full size (the comparison needs only the ranking of the summed confidences,
    not precise points)."""
    scores, outs, shrunk = rank_turns(forward, im0, im1, rotations, search_size)
    best_k = max(rotations, key=lambda k: (scores[k], -rotations.index(k)))  # a tie: the first turn tried
    best = forward(im0, rotate_image(im1, best_k)) if shrunk else outs[best_k]
    if best_k:
        import torch

        h, w = im1.shape[-2:]
        kp1 = best["keypoints1"].float().cpu().numpy()
        best = dict(best)
        best["keypoints1"] = torch.from_numpy(unrotate_points(kp1, best_k, (w, h)))
    return best, best_k


def filter_matches(image0: np.ndarray, image1: np.ndarray, kp0: np.ndarray, kp1: np.ndarray, confidence: np.ndarray,
                   fine_std: np.ndarray, conf: MatchConfig) -> np.ndarray:
    """The match filters of ``conf`` (``min_confidence``, ``max_fine_std``, ``min_cell_std``) for ONE pair:
    ``(K,)`` bool keep-mask. ``image0/1 (h, w)`` are the images SEM saw and ``kp0/kp1 (K, 2)`` points in them
    (pixel centres, image 1's after any rotation search is undone); ``confidence``/``fine_std (K,)``."""
    keep = confidence >= conf.min_confidence
    if conf.max_fine_std > 0:
        keep &= fine_std <= conf.max_fine_std
    if conf.min_cell_std > 0 and keep.any():
        keep[keep] = signal_mask(image0, kp0[keep], conf.min_cell_std) & signal_mask(
            image1, kp1[keep], conf.min_cell_std)
    return keep


def mask_filter(masks, name0: str, name1: str, kp0: np.ndarray, kp1: np.ndarray) -> np.ndarray:
    """``(K,)`` bool: matches of a pair whose two endpoints (original-image pixels as stored, pixel-centre
    origin) both lie on pixels their image's mask keeps (:class:`sem_sfm.images.MaskSet`; an image
    without a mask keeps every point)."""
    from .images import points_in_mask

    return points_in_mask(masks.get(name0), kp0) & points_in_mask(masks.get(name1), kp1)


def mask_raw_matches(raw_path: str | Path, output_path: str | Path, mask_path: str | Path, image_path: str | Path,
                     scan: ImageScan | None = None) -> Path:
    """A copy of the dense matches of ``raw_path`` (``matches_raw.h5`` layout, e.g. another matcher's) without
    the matches that :func:`mask_filter` drops, in ``output_path`` (replaced); returns it."""
    from . import h5io
    from .images import MaskSet

    raw_path, output_path = Path(raw_path), Path(output_path)
    masks = MaskSet(mask_path, image_path, scan)
    pairs = h5io.list_raw_pairs(raw_path)
    masks.check({n for p in pairs for n in p})
    attrs = h5io.read_attrs(raw_path)
    if output_path.exists():
        output_path.unlink()
    with h5io.open_h5(output_path, "a") as f:
        for a, b in pairs:
            k0, k1, sc = h5io.read_raw_matches(raw_path, a, b)
            on = mask_filter(masks, a, b, k0, k1)
            h5io.write_raw_matches(f, a, b, k0[on], k1[on], sc[on], attrs)
    return output_path


def _apply(a: np.ndarray, pts: np.ndarray) -> np.ndarray:
    if np.array_equal(a, [[1, 0, 0], [0, 1, 0]]):
        return pts
    return (pts.astype(np.float64) @ a[:, :2].T + a[:, 2]).astype(np.float32)


def _record_json(record: dict) -> str:
    return json.dumps(record, sort_keys=True)


def _prepare_output(output_path: Path, record: dict, overwrite: bool) -> None:
    """Keep ``output_path`` if it was made with ``record``; else replace it (see the module doc)."""
    from . import h5io

    if not output_path.exists():
        return
    if overwrite:
        logger.info("match: --overwrite: removing %s", output_path)
        output_path.unlink()
        return
    try:
        attrs = h5io.read_attrs(output_path)
    except SemSfmError:
        raise SemSfmError(
            f"match: output {output_path} exists but is not a readable h5 file; pass --overwrite to replace it"
        ) from None
    old = attrs.get("config")
    if not isinstance(old, dict) or old.get("format", "").split("/")[0] != MATCHER_FORMAT.split("/")[0]:
        raise SemSfmError(
            f"match: output {output_path} exists and was not written by `sem-sfm match`; "
            "pass --overwrite to replace it"
        )
    if _record_json(old) != _record_json(record):
        logger.warning(
            "match: %s was made with a different configuration or different weights; "
            "recomputing every pair into a fresh file", output_path
        )
        output_path.unlink()


class PairMatcher:
    """SEM loaded once with its image and encoding caches: the per-pair work of :func:`run_match`, the same
    in-process and in each Ray actor (:mod:`sem_sfm.distributed`).

    :meth:`match_pairs` yields, per batch, the finished results of its pairs: ``(name0, name1, keypoints0 (K, 2),
    keypoints1 (K, 2), scores (K,))`` float32, original-image pixels as stored (filters, masks and
    ``max_matches`` applied), exactly what :func:`sem_sfm.h5io.write_raw_matches` stores. :meth:`stats` are the
    counters of the pairs matched so far.
    """

    def __init__(self, image_path: str | Path, conf: MatchConfig, masks=None):
        import torch

        self.conf = conf
        self.masks = masks  # a checked sem_sfm.images.MaskSet, or None
        self.device = resolve_device(conf.device)
        if conf.num_threads > 0:
            torch.set_num_threads(conf.num_threads)
        self.model = load_model(conf, self.device)
        self.cache = _ImageCache(Path(image_path), conf.resize_max, upright=conf.exif_upright, upsample=conf.upsample)
        from .safety import OomFallback

        self.guard = OomFallback(self.model, self.device)
        self.enc_cache = EncodingCache(conf.feature_cache_mb << 20) if conf.feature_cache_mb > 0 else None
        self.fallbacks: dict[str, int] = {}
        self.rot_counts: dict[int, int] = {}  # rotation_search: pairs per chosen rotation of image 1 (degrees)
        self.n_matches = 0
        self.n_dropped_by_masks = 0
        self.chosen_turns: dict[tuple[str, str], int] = {}  # pairs matched turned (match_pairs' turns, rotation search)
        self.highres = None
        if conf.highres:
            from .highres import HighResFine

            self.highres = HighResFine(self.model, Path(image_path), conf, self.device)

    def turn_scores(self, pair: tuple[str, str], turns=SEARCH_ROTATIONS) -> dict[int, float]:
        """SEM's summed confidence of ``pair`` with image 1 turned by each of ``turns``, on copies shrunk to
        ``rotation_search_size``, as the rotation search ranks turns (:func:`rank_turns`): turn -> score."""
        use_amp = self.conf.mixed_precision and self.device.startswith("cuda")
        extra = {"min_confidence": self.conf.min_confidence}
        a, c = self.cache.get(pair[0])[0][None], self.cache.get(pair[1])[0][None]
        return rank_turns(lambda x, y: self.guard(x, y, use_amp, extra), a, c, tuple(turns),
                          self.conf.rotation_search_size)[0]

    def stats(self) -> dict:
        """Counters of every pair matched so far (summed over workers by :func:`merge_stats`)."""
        ec = self.enc_cache
        return {"fallbacks": dict(self.fallbacks), "rot_counts": dict(self.rot_counts), "n_matches": self.n_matches,
                "n_dropped_by_masks": self.n_dropped_by_masks, "oom_events": list(self.guard.events),
                "encodings_computed": None if ec is None else ec.computed,
                "encodings_reused": None if ec is None else ec.lookups - ec.computed,
                "highres": None if self.highres is None else self.highres.stats()}

    def batches(self, pairs: Sequence[tuple[str, str]]) -> list[list[tuple[str, str]]]:
        """``pairs`` in batches of equal resized sizes (each image's pairs together: the encoding cache hits)."""
        def size_of(name):
            return self.cache.get(name)[2]

        groups: OrderedDict[tuple, list] = OrderedDict()
        for p in pair_orders(pairs):
            groups.setdefault((size_of(p[0]), size_of(p[1])), []).append(p)
        bs = self.conf.batch_size
        return [g[i : i + bs] for g in groups.values() for i in range(0, len(g), bs)]

    def match_chunk(self, pairs: Sequence[tuple[str, str]]) -> tuple[list, dict]:
        """Every result of ``pairs`` (one list) and :meth:`stats` after them: one Ray task."""
        return [r for rs in self.match_pairs(pairs) for r in rs], self.stats()

    def match_pairs(self, pairs: Sequence[tuple[str, str]], turns: Mapping[tuple[str, str], tuple[int, ...]] | None = None):
        """Yield the results of ``pairs``, a batch at a time (see the class doc).

        ``turns``: the pairs are matched one at a time with image 1 turned by each of ``turns[pair]`` quarter
        turns (several: compared at ``rotation_search_size``, the best matched at full size, as the rotation
        search); :attr:`chosen_turns` records the turn of every pair matched turned.
        """
        import torch

        conf, model, guard, enc_cache, cache, masks = (self.conf, self.model, self.guard, self.enc_cache, self.cache,
                                                       self.masks)
        batches = self.batches(pairs)
        use_amp = conf.mixed_precision and self.device.startswith("cuda")
        from .safety import concat_outputs

        # matches below min_confidence are dropped by filter_matches: not refined at all; the high-resolution fine
        # stage needs the matches' coarse features
        extra = {"return_coarse_features": self.highres is not None}
        data = {"min_confidence": conf.min_confidence, **extra}

        def forward(names0, names1, a, c):
            """SEM on ``a``/``c`` (B, 1, h, w) of images ``names0``/``names1``: each image encoded once per run
            (``enc_cache``); out of memory: the guard's path (smaller batches, then the CPU)."""
            if enc_cache is None:
                return guard(a, c, use_amp, extra)
            from .safety import is_out_of_memory

            try:
                e0 = encode_cached(model, enc_cache, names0, a, guard.device, use_amp)
                e1 = encode_cached(model, enc_cache, names1, c, guard.device, use_amp)
                with torch.inference_mode(), torch.autocast(guard.device.split(":")[0], enabled=use_amp):
                    return model.match_encoded(e0, e1, data)
            except Exception as e:  # noqa: BLE001 - filtered just below
                if not is_out_of_memory(e):
                    raise
            enc_cache.clear()
            return guard(a, c, use_amp, extra)

        # CPU: pairs side by side, one per thread (each single-threaded inside): SEM is many small ops, and a pair
        # per core beats splitting each pair's ops over the cores (sem_sfm.model.epipolar.for_blocks)
        par = torch.get_num_threads() if (guard.device == "cpu" and enc_cache is not None and not conf.rotation_search) else 1
        ahead: dict[int, dict] = {}

        def images_of(batch):
            return (torch.stack([cache.get(a)[0] for a, _ in batch]), torch.stack([cache.get(b)[0] for _, b in batch]))

        def next_out(bi: int, batch, im0, im1) -> dict:
            """The output of ``batches[bi]``; with ``par`` > 1 computed with the next ones, ``par`` at a time."""
            if bi in ahead:
                return ahead.pop(bi)
            chunk = list(range(bi, min(len(batches), bi + 4 * par)))
            if par <= 1 or len(chunk) < 2 or guard.device != "cpu":
                return forward([a for a, _ in batch], [b for _, b in batch], im0, im1)
            from .model.epipolar import for_blocks

            ims = {i: images_of(batches[i]) for i in chunk}
            missing, seen = [], set()  # the chunk's images not yet encoded: encoded side by side first
            for i in chunk:
                for names, im in (([a for a, _ in batches[i]], ims[i][0]), ([b for _, b in batches[i]], ims[i][1])):
                    for n, t in zip(names, im):
                        key = enc_cache.key(n, t, guard.device, use_amp)
                        if key not in enc_cache.items and key not in seen:
                            seen.add(key)
                            missing.append((key, t))
            encs: list = [None] * len(missing)

            def encode(_, j):
                encs[j] = model.encode(missing[j][1][None])

            from .safety import is_out_of_memory

            try:
                with torch.inference_mode():
                    for_blocks(list(range(len(missing))), lambda: None, encode, par)
            except Exception as e:  # noqa: BLE001 - out of memory: this pair alone, through the guard
                if not is_out_of_memory(e):
                    raise
                return forward([a for a, _ in batch], [b for _, b in batch], im0, im1)
            for (key, _), e in zip(missing, encs):
                enc_cache.put(key, e, model.encoded_nbytes(e))
            pair_in = {i: (encode_cached(model, enc_cache, [a for a, _ in batches[i]], ims[i][0], guard.device, use_amp),
                           encode_cached(model, enc_cache, [b for _, b in batches[i]], ims[i][1], guard.device, use_amp))
                       for i in chunk}
            outs: dict[int, dict] = {}

            def match(_, i):
                outs[i] = model.match_encoded(*pair_in[i], data)

            try:
                with torch.inference_mode():
                    for_blocks(chunk, lambda: None, match, par)
            except Exception as e:  # noqa: BLE001 - out of memory: this pair alone, through the guard
                if not is_out_of_memory(e):
                    raise
                return forward([a for a, _ in batch], [b for _, b in batch], im0, im1)
            ahead.update(outs)
            return ahead.pop(bi)

        for bi, batch in enumerate(batches):
            im0, im1 = images_of(batch)  # (B, 1, h0, w0), (B, 1, h1, w1)
            turned = [False] * len(batch)  # rotation_search: image 1 matched turned (no high-resolution stage)
            if conf.rotation_search or turns is not None:  # one pair at a time: rotated images may not share a shape
                outs = []
                for b in range(len(batch)):
                    names = ([batch[b][0]], [batch[b][1]])
                    tried = SEARCH_ROTATIONS if turns is None else tuple(turns[batch[b]])
                    o, k = forward_best_rotation(lambda a, c, names=names: forward(*names, a, c), im0[b : b + 1],
                                                 im1[b : b + 1], rotations=tried,
                                                 search_size=conf.rotation_search_size if len(tried) > 1 else 0)
                    self.rot_counts[90 * k] = self.rot_counts.get(90 * k, 0) + 1
                    self.chosen_turns[batch[b]] = k
                    turned[b] = k != 0
                    outs.append(o)
                out = outs[0]
                for b, o in enumerate(outs[1:], 1):
                    out = concat_outputs(out, o, b)
            else:
                # to the device; out of memory: smaller batches, then the CPU
                out = next_out(bi, batch, im0, im1)
            for k, v in out.get("fallbacks", {}).items():
                self.fallbacks[k] = self.fallbacks.get(k, 0) + int(v)
            kp0 = out["keypoints0"].float().cpu().numpy()
            kp1 = out["keypoints1"].float().cpu().numpy()
            conf_ = out["confidence"].float().cpu().numpy()
            bidx = out["batch_indexes"].cpu().numpy()
            std = out["fine_std"].float().cpu().numpy()
            cf0, cf1 = out.get("coarse_features0"), out.get("coarse_features1")
            results = []
            for b, (n0, n1) in enumerate(batch):
                sel = np.flatnonzero(bidx == b)
                sel = sel[filter_matches(im0[b, 0].numpy(), im1[b, 0].numpy(), kp0[sel], kp1[sel], conf_[sel],
                                         std[sel], conf)]
                _, o0, r0, a0 = cache.get(n0)
                _, o1, r1, a1 = cache.get(n1)
                k0 = to_original(kp0[sel], r0, o0)
                k1 = to_original(kp1[sel], r1, o1)
                if self.highres is not None and cf0 is not None and not turned[b]:
                    ids = torch.from_numpy(sel)
                    k1 = self.highres.refine(n0, n1, k0, k1, cf0[ids], cf1[ids], o0, r0, o1, r1)
                k0, k1 = _apply(a0, k0), _apply(a1, k1)
                if masks is not None:  # before the cap: max_matches counts kept matches
                    on = mask_filter(masks, n0, n1, k0, k1)
                    self.n_dropped_by_masks += int((~on).sum())
                    sel, k0, k1 = sel[on], k0[on], k1[on]
                if conf.max_matches > 0 and len(sel) > conf.max_matches:
                    top = np.argsort(-conf_[sel], kind="stable")[: conf.max_matches]
                    sel, k0, k1 = sel[top], k0[top], k1[top]
                self.n_matches += len(sel)
                results.append((n0, n1, k0, k1, conf_[sel].astype(np.float32)))
            yield results


def merge_stats(parts: Sequence[dict]) -> dict:
    """The :meth:`PairMatcher.stats` of several workers summed."""
    out = {"fallbacks": {}, "rot_counts": {}, "n_matches": 0, "n_dropped_by_masks": 0, "oom_events": [],
           "encodings_computed": None, "encodings_reused": None}
    for s in parts:
        for d in ("fallbacks", "rot_counts"):
            for k, v in s[d].items():
                out[d][k] = out[d].get(k, 0) + v
        out["n_matches"] += s["n_matches"]
        out["n_dropped_by_masks"] += s["n_dropped_by_masks"]
        out["oom_events"] += s["oom_events"]
        for k in ("encodings_computed", "encodings_reused"):
            if s[k] is not None:
                out[k] = (out[k] or 0) + s[k]
        if s.get("highres") is not None:
            hr = out.setdefault("highres", {})
            for k, v in s["highres"].items():
                hr[k] = hr.get(k, 0) + v
    return out



def run_match(
    image_path: str | Path,
    pairs_path: str | Path,
    output_path: str | Path,
    conf: MatchConfig | None = None,
    overwrite: bool = False,
    progress: bool = True,
    scan: ImageScan | None = None,
    mask_path: str | Path | None = None,
) -> Path:
    """Match every pair of ``pairs_path`` with SEM into ``output_path`` (``matches_raw.h5``).

    Resumable and cached (see the module docstring). Returns ``output_path``. Also writes
    ``<output_path stem>.json`` beside it: the configuration, per-run timing (pairs/s) and SEM's
    fallback counts. ``scan``: the :func:`sem_sfm.images.scan_images` of ``image_path`` made earlier
    in the same run (``sem-sfm reconstruct``); without it the folder is scanned here.

    ``mask_path``: COLMAP-style masks (``MASK_PATH/<image name>.png``, zero = ignore, the image's
    size; an image without one is not masked): a match with an endpoint on a masked-out pixel is
    dropped. The masks' identity (names and content hashes) is part of the file's record, so
    other masks recompute the pairs.
    """
    from . import h5io
    from .pairs import read_pairs

    conf = conf or MatchConfig()
    image_path, pairs_path, output_path = Path(image_path), Path(pairs_path), Path(output_path)
    scan = scan_for(image_path, scan)
    names = usable_names(scan, image_path)
    pairs = read_pairs(pairs_path, names)
    if conf.batch_size < 1:
        raise SemSfmError(f"match: batch_size must be >= 1, got {conf.batch_size}")
    if conf.resize_max < 0:
        raise SemSfmError(f"match: resize_max must be >= 0, got {conf.resize_max}")
    record = stage_record(conf)
    from .images import MaskSet, mask_identity

    masks_ident = mask_identity(mask_path, {n for p in pairs for n in p})
    if masks_ident is not None:  # no mask file at all: the same matches as without masks
        record = {**record, "masks": masks_ident}
    _prepare_output(output_path, record, overwrite)
    output_path.parent.mkdir(parents=True, exist_ok=True)

    done = set()
    if output_path.exists():
        with h5io.open_h5(output_path, "r") as f:
            done = {p for p in pairs if h5io.find_pair(f, *p) is not None}
    todo = [p for p in pairs if p not in done]
    info_path = output_path.with_suffix(".json")
    auto = conf.auto_rotation and not conf.rotation_search
    if not todo:
        logger.info("match: all %d pairs already in %s", len(pairs), output_path)
        if not output_path.exists():  # no pairs at all: still a valid (empty) file
            with h5io.open_h5(output_path, "a") as f:
                f.attrs["config"] = _record_json(record)
        elif auto and pairs and h5io.read_attrs(output_path).get("auto_rotation") != "done":  # interrupted there
            masks = MaskSet(mask_path if masks_ident is not None else None, image_path, scan)
            auto_rotation(image_path, pairs, output_path, conf, masks if masks.path is not None else None,
                          {"config": _record_json(record)}, progress=progress)
        return output_path
    if done:
        logger.info("match: resuming, %d of %d pairs already done", len(done), len(pairs))

    masks = MaskSet(mask_path if masks_ident is not None else None, image_path, scan)
    if masks.path is not None:  # a bad mask stops the run before any matching
        n_masked = masks.check({n for p in todo for n in p})
        logger.info("match: %d of the images have a mask in %s", n_masked, masks.path)

    from tqdm import tqdm

    t0 = time.time()
    attrs = {"config": _record_json(record)}
    bar = tqdm(total=len(pairs), initial=len(done), unit="pair", desc="match", disable=not progress,
               dynamic_ncols=True)

    def write(results) -> None:
        """Store finished pairs (the only writer of ``output_path``, whichever executor matched them)."""
        with h5io.open_h5(output_path, "a") as f:
            for n0, n1, k0, k1, sc in results:
                h5io.write_raw_matches(f, n0, n1, k0, k1, sc, attrs)
        bar.update(len(results))

    masks_arg = masks if masks.path is not None else None
    matcher = None
    if auto and output_path.exists():  # new pairs: the automatic rotation is to be decided again
        with h5io.open_h5(output_path, "a") as f:
            if "auto_rotation" in f.attrs:
                del f.attrs["auto_rotation"]
    try:
        if conf.executor == "ray":
            from .distributed import run_on_ray

            # the workers' working folder is not this one: absolute paths (visible on every node, see --help)
            from dataclasses import replace

            wconf = conf
            if conf.checkpoint:
                wconf = replace(conf, checkpoint=str(Path(checkpoint_path(conf.checkpoint)).resolve()))
            if masks_arg is not None:
                masks_arg = MaskSet(Path(masks.path).resolve(), image_path.resolve(), scan)
            device, stats = run_on_ray(PairMatcher, (image_path.resolve(), wconf, masks_arg), pair_orders(todo), write,
                                       num_workers=conf.num_workers, address=conf.ray_address,
                                       want_gpu=conf.device != "cpu", merge=merge_stats)
        elif conf.executor == "local":
            matcher = PairMatcher(image_path, conf, masks_arg)
            device = matcher.device
            for results in matcher.match_pairs(todo):
                write(results)
            stats = matcher.stats()
        else:
            raise SemSfmError(f"match: unknown executor {conf.executor!r} (local | ray)")
    finally:
        bar.close()
    fallbacks, rot_counts, n_matches = stats["fallbacks"], stats["rot_counts"], stats["n_matches"]
    n_dropped_by_masks = stats["n_dropped_by_masks"]
    if conf.highres:
        from .highres import describe as describe_highres

        logger.info("match: %s", describe_highres(stats.get("highres")))
    auto_info = auto_rotation(image_path, pairs, output_path, conf, masks_arg, attrs, matcher, progress) if auto else None

    elapsed = time.time() - t0
    summary = {
        "config": to_dict(conf),
        "record": record,
        "device": device,
        "pairs": len(pairs),
        "pairs_matched_this_run": len(todo),
        "pairs_reused": len(done),
        "mean_matches_this_run": n_matches / max(1, len(todo)),
        "seconds_this_run": round(elapsed, 3),
        "pairs_per_second": round(len(todo) / elapsed, 4) if elapsed > 0 else None,
        "fallbacks_this_run": fallbacks,
        "matches_dropped_by_masks_this_run": n_dropped_by_masks if masks.path is not None else None,
        "rotations_chosen_this_run": {str(k): v for k, v in sorted(rot_counts.items())} if conf.rotation_search else None,
        "out_of_memory_fallbacks": stats["oom_events"],  # batch splits / moves to the CPU (sem_sfm.safety)
        # per-image encodings computed / reused from the in-memory cache (EncodingCache; summed over Ray workers)
        "encodings_computed_this_run": stats["encodings_computed"],
        "encodings_reused_this_run": stats["encodings_reused"],
        "executor": conf.executor,
        # the full-resolution fine stage (sem_sfm.highres): matches moved, pairs, fine maps computed, seconds
        "highres_this_run": stats.get("highres"),
        # the automatic rotation (sem_sfm.rotation): components of the strong pairs, images turned, pairs re-matched
        "auto_rotation_this_run": auto_info,
    }
    atomic_write_text(info_path, json.dumps(summary, indent=2, sort_keys=True) + "\n")
    logger.info(
        "match: %d pairs in %.1fs (%.2f pairs/s, %.0f matches/pair, %d ended after M_0) on %s -> %s",
        len(todo), elapsed, len(todo) / max(elapsed, 1e-9), n_matches / max(1, len(todo)),
        fallbacks.get("early_exit", 0), device, output_path,
    )
    return output_path


def auto_rotation(image_path: Path, pairs: Sequence[tuple[str, str]], output_path: Path, conf: MatchConfig, masks,
                  attrs: dict, matcher: "PairMatcher | None" = None, progress: bool = True) -> dict:
    """The automatic rotation of :mod:`sem_sfm.rotation` on the finished ``output_path``: the pairs between the
    groups of the strong pairs get the rotation search's decision (this process, ``matcher`` or a new
    :class:`PairMatcher`), and the file is marked done (``attrs["auto_rotation"]``). Returns what it did."""
    from tqdm import tqdm

    from . import h5io
    from .rotation import pair_strength, strong_groups

    t0 = time.time()
    strength, stored = {}, {}
    with h5io.open_h5(output_path, "r") as f:
        for p in pairs:
            strength[p] = pair_strength(h5io.read_raw_matches(f, *p)[2])
            stored[p] = h5io.read_raw_turn(f, *p)
    names = list(dict.fromkeys(n for p in pairs for n in p))
    min_s = float(conf.auto_rotation_min_strength)
    comp = strong_groups(names, [p for p in pairs if strength[p] >= min_s])
    sizes = [0] * (max(comp.values()) + 1 if comp else 0)
    for n in names:
        sizes[comp[n]] += 1
    # one group: every image matched (nothing to do, no cost); no group of two: SEM matched nothing at all
    between = [p for p in pairs if comp[p[0]] != comp[p[1]] and stored[p] == 0] if len(sizes) > 1 and sizes[0] > 1 \
        else []
    info: dict = {"groups": sizes, "screened": 0, "turned": {}}
    if between:
        matcher = matcher or PairMatcher(image_path, conf, masks)
        with tqdm(total=len(between), unit="pair", desc="match (turns)", disable=not progress,
                  dynamic_ncols=True) as bar:
            for p in between:
                sc = matcher.turn_scores(p, SEARCH_ROTATIONS)
                k = max(sc, key=lambda t: (sc[t], -t))
                info["screened"] += 1
                if k:
                    res = [r for rs in matcher.match_pairs([p], turns={p: (k,)}) for r in rs]
                    if pair_strength(res[0][4]) > strength[p]:
                        with h5io.open_h5(output_path, "a") as f:
                            h5io.write_raw_matches(f, *res[0], attrs, turn=k)
                        info["turned"][90 * k] = info["turned"].get(90 * k, 0) + 1
                bar.update(1)
    info["seconds"] = round(time.time() - t0, 3)
    with h5io.open_h5(output_path, "a") as f:
        f.attrs["auto_rotation"] = "done"
    if between:
        logger.info("match: automatic rotation: the strong pairs join the images in %d groups (%s); %d pairs between "
                    "them compared turned, %d matched again turned (%s), %.1fs", len(sizes),
                    ", ".join(map(str, sizes)), info["screened"], sum(info["turned"].values()),
                    ", ".join(f"{d} degrees: {n}" for d, n in sorted(info["turned"].items())) or "none",
                    info["seconds"])
    return info


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "match",
        help="run SEM over image pairs into matches_raw.h5 (cached, resumable)",
        description="Match every pair of a pairs file with SEM; the dense matches are written to an h5 file "
        "in original-image pixels (pixel-centre origin). An interrupted run continues where it stopped.",
    )
    p.add_argument("--image_path", required=True, type=Path, help="image folder")
    p.add_argument("--pairs_path", type=Path, help="pairs file (name0 name1 per line); optional with --database_path")
    p.add_argument("--output_path", type=Path, help="matches_raw.h5 to write (required); with --database_path: "
                   "SEM's work folder, by default DATABASE_PATH.sem-sfm beside the database")
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="base configuration")
    p.add_argument("--device", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--resize_max", type=int, help="longest image side fed to SEM (0 = original)")
    p.add_argument("--checkpoint", type=checkpoint_path,
                   help="SEM checkpoint: a path, or shipped weights by name (default, aliked); default: default")
    p.add_argument("--batch_size", type=int, help="pairs per forward pass")
    p.add_argument("--max_matches", type=int, help="keep at most N matches per pair (0 = all)")
    p.add_argument("--num_threads", type=int, help="CPU threads for torch (0 = torch's default)")
    add_match_filter_args(p)
    add_executor_args(p)
    p.add_argument("--mask_path", type=Path, default=None,
                   help="masks, as COLMAP: MASK_PATH/<image name>.png of the image's size, zero = ignore; matches "
                   "with an endpoint on an ignored pixel are dropped (an image without a mask file is not masked)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    # --database_path (SEM into an existing COLMAP database) and its flags are added to this parser by
    # sem_sfm.workflow.add_cli, which sits above this module (sem_sfm.cli registers it after this one)
    p.set_defaults(func=_cli, _match_parser=p)


#: MatchConfig fields with a command-line flag of their own in `sem-sfm match` and `sem-sfm reconstruct`
MATCH_FILTER_ARGS = ("upsample", "rotation_search", "rotation_search_size", "auto_rotation", "min_confidence",
                     "max_fine_std", "exit_confident", "iterations", "highres", "highres_max")


def add_match_filter_args(p) -> None:
    """The flags of :data:`MATCH_FILTER_ARGS` (unset = the preset's value)."""
    import argparse

    p.add_argument("--upsample", action=argparse.BooleanOptionalAction, default=None,
                   help="enlarge images smaller than --resize_max to it (MatchConfig.upsample)")
    p.add_argument("--rotation_search", action=argparse.BooleanOptionalAction, default=None,
                   help="also match image 1 turned by 90/180/270 degrees and keep the best turn per pair "
                        "(for cameras rolled against each other; about 2x the matching time at 640 px)")
    p.add_argument("--rotation_search_size", type=int, help="rotation search: longest side at which the four "
                   "turns are compared before the chosen one is matched at full size (0 = compare at full size)")
    p.add_argument("--auto_rotation", action=argparse.BooleanOptionalAction, default=None,
                   help="after matching, give the pairs between the groups of images SEM matched well the rotation "
                        "search (image 1 turned by 90/180/270 degrees where that matches better; on by default; "
                        "costs nothing where the well-matched pairs join every image; MatchConfig.auto_rotation)")
    p.add_argument("--highres", action=argparse.BooleanOptionalAction, default=None,
                   help="full-resolution fine matching: refine every match again with SEM's fine stage on windows of "
                        "the images at higher resolutions, up to the original (images larger than --resize_max only; "
                        "MatchConfig.highres)")
    p.add_argument("--highres_max", type=int, help="--highres: longest side of the largest level (0 = original)")
    p.add_argument("--min_confidence", type=float, help="drop matches below this SEM confidence")
    p.add_argument("--max_fine_std", type=float, help="drop matches whose fine heatmap std exceeds this "
                   "(window units; 0 = off)")
    p.add_argument("--exit_confident", type=int, help="end a pair after SEM's initial global matching when it holds "
                   "fewer confident matches than this: no matches for it, and most of its time saved (0 = off; "
                   "MatchConfig.exit_confident)")
    p.add_argument("--iterations", type=int, help="epipolar iterations SEM runs: the first N of those its weights "
                   "were trained with (0 = all, the default; 1 with the shipped weights: 0.64x the time per pair, but wrong "
                   "pairs between near-symmetric views verify, see MatchConfig.iterations)")


#: MatchConfig fields of the executor flags (:func:`add_executor_args`), in `sem-sfm match` and `reconstruct`
EXECUTOR_ARGS = ("executor", "num_workers", "ray_address")


def add_executor_args(p) -> None:
    """``--executor local|ray``, ``--num_workers``, ``--ray_address`` (unset = the preset's value)."""
    p.add_argument("--executor", choices=["local", "ray"], help="where SEM matches the pairs: local (this process, "
                   "the default) or ray (Ray actors, one SEM each, one GPU each when the cluster has GPUs; needs "
                   "pip install -e '.[ray]'). The driver alone writes matches_raw.h5: resume and caches are the "
                   "same, and so are the matches. The workers read the images (and masks) from the path given, "
                   "which must be visible at that path on every node of the cluster (shared file system)")
    p.add_argument("--num_workers", type=int, help="--executor ray: Ray workers (default 0 = one per CPU of the "
                   "cluster, or per GPU); without --ray_address a local Ray cluster of this many CPUs is started "
                   "and shut down at the end")
    p.add_argument("--ray_address", help="--executor ray: HOST:PORT of a running Ray cluster to join "
                   "(`ray start --head --port PORT` on one machine, `ray start --address HOST:PORT` on the others)")


def _overrides(args, keys: Sequence[str]) -> dict:
    return {k: getattr(args, k) for k in keys if getattr(args, k, None) is not None}


def conf_from_args(args) -> MatchConfig:
    """The :class:`MatchConfig` of ``sem-sfm match``'s flags (also used by :mod:`sem_sfm.workflow`'s
    ``--database_path`` mode)."""
    return PRESETS.get_conf(
        args.preset, _overrides(args, ("device", "resize_max", "checkpoint", "batch_size", "max_matches", "num_threads",
                                       *MATCH_FILTER_ARGS, *EXECUTOR_ARGS))
    )


def _cli(args) -> int:
    """``sem-sfm match`` into ``matches_raw.h5`` (``--database_path`` is dispatched by :mod:`sem_sfm.workflow`)."""
    if args.output_path is None:  # optional only with --database_path (sem_sfm.workflow)
        args._match_parser.error("the following arguments are required: --output_path "
                                 "(unless --database_path matches into a COLMAP database)")
    conf = conf_from_args(args)
    if args.pairs_path is None:
        raise SemSfmError("match: --pairs_path is required (unless --database_path matches into a database)")
    out = run_match(args.image_path, args.pairs_path, args.output_path, conf, overwrite=args.overwrite,
                    mask_path=getattr(args, "mask_path", None))
    print(f"wrote {out}")
    return 0

"""Multi-view keypoint refinement: move every observation of a track to agree with one reference.

The tracks of :mod:`sem_sfm.tracks` join SEM's per-pair matches into shared keypoints, but each
keypoint keeps the error of the match that made it, and one 3D point reached by two routes becomes
two short tracks ("stars": SEM's image-0 side sits on its query grid, only image 1's side is
refined). This stage (the featuremetric keypoint adjustment of PixSfM and the track refinement of
Detector-Free SfM, here without a forked COLMAP):

1. **Tracks** are the connected components of the match graph (``features.h5`` / ``matches.h5`` in
   hloc's layout, original-image pixels, pixel-centre origin).
2. **Reference.** Per track, the observation with the highest keypoint score (the accumulated match
   score :mod:`sem_sfm.tracks` writes: a SEM query-grid point that repeats in many pairs, i.e. an
   exact position, scores highest).
3. **Joins** (``join_radius``). Tracks whose keypoints lie within ``join_radius`` pixels of each other
   in an image they share are candidates to be one track (greedy, closest first, never two tracks
   whose keypoints in another shared image are farther apart). A joined group gets one reference.
4. **Dense features**, computed once per image: ``features="image"`` (default) is the gray image at
   its original resolution, lightly blurred (a classic dense descriptor compared by normalised
   cross-correlation); ``features="backbone"`` is SEM's backbone 1/2-resolution fine map (the
   ``f2`` map of :class:`sem_sfm.model.SEM`, read-only, run on the image at ``resize_max``).
   Both are sampled bilinearly at sub-pixel positions (``torch.nn.functional.grid_sample``).
5. **Search.** A patch of ``(2 patch_radius + 1)^2`` samples around the reference observation,
   warped by the local affine map between the two images (``warp``: fitted to the 12 nearest
   observations the two images share tracks with, :func:`job_affines`; without it viewpoint and
   scale changes leave ~0.6 px of error), is compared (zero-mean normalised cross-correlation over
   channels and samples) with patches around every other observation displaced by every integer
   offset within ``search_radius`` pixels, then by quarter-pixel offsets around the best one, each
   followed by a parabola fit of the peak. A
   move is kept only when the peak correlation is at least ``min_ncc``, the peak is not on the
   border of the window (the optimum may lie outside it), the move is at most ``max_move``
   pixels and, before mapping, the 1-px peak is curved in both directions (``min_isotropy``: on an
   edge or a stripe the correlation is a ridge, and a position along it a guess); otherwise the
   observation stays where it was. Everything is vectorised over
   observations (one ``grid_sample`` per image and chunk): time is proportional to the number of
   observations.

   **Scale-aware, coarse to fine** (``coarse_to_fine``, features ``image``). SEM matched the images
   at ``match_resize_max`` (640) pixels, so in an image ``f = long side / match_resize_max`` times
   larger (a 3072-px photo: 4.8) its errors in original pixels are ``f`` times larger, mostly beyond
   the 4-px window and bound. There the 1-px search is preceded by levels at steps ``f, f/2, ...``
   (down to ``coarse_min_step``) pixels: patch samples and offsets that many pixels apart on the
   image blurred and area-downsampled for the step (:func:`_level_map`; the first level sees what
   SEM saw), radius ``ceil(max_move)`` at the first level and 2 at the next ones, each level
   continuing from the previous one's peak (a peak on its window's border, or not clearly above the
   offsets two or more steps away, leaves the position as it was). Moves may then reach ``max_move
   x f``, and the warp's neighbourhood is ``f`` times wider (:func:`search_scales`); the 1-px and
   quarter-pixel searches follow unchanged. Images of at most ``match_resize_max`` pixels are refined
   exactly as without it.
6. **Accept joins, merge.** Every observation is refined towards its own track's reference, and the
   observations of joined groups also towards the group's reference. A track of a group is joined
   when all its observations moved validly towards the group's reference and, in every image it
   shares with the group's other joined tracks, its keypoint lands within ``merge_radius / 2`` of
   theirs; then those keypoints become one keypoint (score-weighted mean position, scores summed)
   and its matches join the group: tracks get longer, and no image gets two keypoints in one track.
   A track not joined keeps the positions refined towards its own reference. Two keypoints of one
   track in one image (a "conflicting" track) are merged when refinement brings them within
   ``merge_radius``. Matches are re-made one-to-one (:func:`sem_sfm.tracks._one_to_one`).

A second round after mapping (:func:`refine_model`) does the same with the model's 3D points as
tracks (reference: the observation with the smallest reprojection error), then bundle-adjusts with
pycolmap (points re-estimated from the refined observations, poses and intrinsics refined) and drops
observations that stay over ``model_max_error`` (or 4x the median) pixels from their point: at a
tenth of a pixel of agreement, those are wrong matches that COLMAP's 4 px threshold kept.

Command line::

    sem-sfm refine --image_path IMAGES --input_path out/tracks --output_path out/refined
    # -> out/refined/features.h5, matches.h5, refine.json (config, statistics, time)

Measured in ``pipelines/bench_refine.py`` (figures in the comments of :class:`RefineConfig`).
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .config import Presets, atomic_write_text, config_hash, replace, to_dict
from .errors import SemSfmError

logger = logging.getLogger(__name__)

FEATURES = ("image", "backbone")


@dataclass(frozen=True)
class RefineConfig:
    """Multi-view refinement of track observations against a reference view (see the module doc)."""

    # reconstruct: run the refinement between tracks and database (on by default since it pays off on every scene
    # measured: README, pipelines/bench_refine.py); `sem-sfm refine` always runs. Not part of its cache key.
    enabled: bool = True
    # reconstruct: the rounds after mapping with the model's geometry (refine_model); needs `enabled`
    after_mapping: bool = True
    # dense features: image (gray, blurred, NCC) | backbone (SEM's 1/2 fine map, read-only). Warped patches on demo
    # views 1-2 apart, start 1 px off: median error 0.20-0.22 px with the image, 0.60-0.67 px with the backbone
    # (radius 3 at 2 px) and 0.67-0.76 (radius 4 at 1 px); its 1/2-resolution map is too coarse, and slower
    features: str = "image"
    # image: Gaussian blur (pixels) before comparing patches (0 = none). Warped patches, demo views 1-2 apart,
    # start 1 px off: median error 0.28 px with sigma 1, 0.20 with 0.5, 0.21 with none (patch radius 3)
    blur_sigma: float = 0.5
    resize_max: int = 0  # backbone: longest side of the image the backbone sees (0 = original size)
    checkpoint: str = ""  # backbone: SEM weights (default: the shipped ones)
    patch_radius: int = 4  # compared patch: (2r+1)^2 samples ...
    patch_step: float = 1.0  # ... spaced this many original pixels apart
    search_radius: int = 4  # integer offsets searched: up to this many pixels in x and in y
    max_move: float = 4.0  # a move longer than this (pixels) is refused (the observation stays)
    min_ncc: float = 0.5  # a move needs at least this peak correlation (-1..1)
    subpixel: bool = True  # a second search at quarter-pixel offsets around the best integer one
    # scale-aware, coarse to fine (features "image" only; module doc): SEM matched the images at match_resize_max
    # (MatchConfig.resize_max, 640 by default: a setting here, since the model round has no link to the matches; set
    # it alike when matching at another size: run_refine warns when the tracks' raw matches record another value),
    # so in an image f = long side / match_resize_max > 1 times larger its errors in original pixels are f times
    # larger. There the 1-px search is preceded by levels at steps f, f/2, ... (down to coarse_min_step) original
    # pixels, a move may reach max_move x f and the warp's neighbourhood is f times wider.
    # Images of at most match_resize_max pixels are refined exactly as without it (demo: identical files). On a
    # rendered demo at 2560x1920 (10 views, SEM's matches at 640; README): refused 32 -> 22 % of the searches,
    # median error to the true correspondence 0.18 -> 0.12 px (2.09 before), --refine all AUC@1 93.8 -> 99.0
    coarse_to_fine: bool = True
    match_resize_max: int = 640
    # levels f, f/2, f/4, ... down to this step (pixels). There, one level only (f; coarse_min_step 3): refused
    # 23.2 % instead of 22.2 %, within 1 px 82.7 % instead of 83.0 %
    coarse_min_step: float = 1.5
    # a level's Gaussian blur (times its step) before it is area-downsampled to step / 2. There none gave 82.5 %
    # of the matches within 1 px of the truth instead of 83.0 % (22.7 % refused instead of 22.2 %)
    coarse_blur: float = 0.5
    # a coarse level's move is taken only where its peak correlation beats every offset two or more steps from it
    # by this much (else, as on its window's border, the position stays for the next level): along a 1-D texture
    # (the planks) the correlation is a ridge whose top may lie far from the truth. There 0 / 0.02 / 0.05 / 0.1:
    # 83.2 / 83.0 / 82.5 / 81.4 % of the matches within 1 px; view-0 grid with 0.3 px of noise: 3.5 / 2.3 / 2.0 /
    # 1.9 % ending over 3 px off (1.9 % without the coarse levels)
    coarse_margin: float = 0.02
    # a move of the 1-px search is taken only where the correlation's peak is curved in both directions: the ratio
    # of its weaker to its stronger principal curvature (second differences at the peak) at least this (0 = off).
    # Along an edge or a stripe the correlation is a ridge, fixed across it and a guess along it. Only where the
    # 1-px level is the search's first (images of at most match_resize_max pixels; in larger ones the coarse levels
    # test their own peaks, coarse_margin, and at 1 px a smooth upscaled texture curves little in any direction), and
    # only before mapping (refine_tracks): after mapping, bundle adjustment and the error filter check every move,
    # and the ridge moves it would refuse there are mostly right (on the fountain's 3072x2048 photos it refused 45 %
    # of the model round's searches: AUC@1 93.6 -> 92.7, track length 6.65 -> 5.42 with it in both rounds and at
    # every size; measurement, not choice). Chosen on the rendered scenes' true correspondences (SEM's tracks, `refine`
    # alone; share of matches within 1 / 0.5 px of the truth, pipelines/bench_refine.py --scene):
    # sample_scenes/hard 23.0 / 12.2 % before, 18.9 / 12.3 % after the refinement without it, 20.9 / 13.9 with
    # 0.05, 22.1 / 14.5 with 0.15, 22.4 / 14.5 with 0.3; the demo 72.1 / 41.2 before, 77.9 / 67.6 without it,
    # 78.2 / 67.5 / 78.1 / 67.0 / 77.4 / 64.1 with 0.05 / 0.15 / 0.3. A margin of the peak over every offset 2 px
    # away instead (coarse_margin's test at 1 px) did as well there but cost the temple's --refine all AUC@5
    # 92.9 -> 69.9 and 49.6 (two runs): it also refuses the broad, isotropic peaks of smooth shading, which are right
    min_isotropy: float = 0.15
    # joins (join_radius) in an image f > 1 times larger than SEM's: the radius times f. There mean track length
    # 2.43 -> 2.53 instead of 2.43, but --refine all AUC@1 97.2 instead of 99.0: off
    scale_joins: bool = False
    # warp the reference patch by the local affine map between the two images, fitted to the 12 nearest
    # observations sharing tracks (job_affines). On demo views 1-2 apart: median error 0.62-0.65 px
    # unwarped, 0.20-0.22 px warped; 88% instead of 71% of the moves accepted (adjacent views)
    warp: bool = True
    # tracks with keypoints this close (pixels) in a shared image may be joined (0 = never). On the demo's SEM
    # tracks (mean length 2.67): 2 px -> 2.77, 3 px -> 2.86 (2.88 with merge_radius 1), 4 px with a 6 px
    # window -> 3.03, at the same precision (median 0.21-0.23 px from the true correspondence, from 0.60)
    join_radius: float = 3.0
    merge_radius: float = 1.0  # refined keypoints of one image this close (pixels) become one keypoint
    max_group_tracks: int = 8  # a joined group holds at most this many tracks
    chunk: int = 8192  # observations per vectorised batch (memory: chunk x window x channels floats)
    # torch CPU threads during the search (0 = torch's default). The search is many small tensor
    # operations: on the shared 2-core machine 1 thread took 1.2 s for 16k searches, 2 threads 6.6 s
    num_threads: int = 1
    # chunks of `chunk` searches run side by side on this many threads, one torch thread each (0 = torch's thread
    # count, all cores by default); the results do not depend on it
    search_workers: int = 0
    # after mapping (refine_model): bundle adjustment after re-triangulation
    ba_refine_focal: bool = True
    ba_refine_extra: bool = True
    # after mapping: the model round's bundle adjustments also refine the principal point, which COLMAP's mapper
    # keeps at the image centre: on | off | auto (on where every camera of the model is shared by at least
    # principal_point_min_images registered images; a camera per image cannot constrain it). A point that moves more
    # than principal_point_max_offset x the longer side from the centre is taken as diverged, and the round runs
    # again with it fixed. Chosen on the demo scene rendered at 1920x1440 (make_sample_scenes --size 1920x1440
    # [--pp_offset 0.01 -0.008]), AUC@1 / @5 after the model round: principal point 1 % / 0.8 % off the centre,
    # 4.7 / 71.3 fixed, 99.3 / 99.9 refined (found 19.22 / -11.56 px off, truly 19.2 / -11.52; SIFT 10.7 / 77.1);
    # exactly centred, 99.1 / 99.8 fixed, 98.6 / 99.7 refined (SIFT 99.1 / 99.8)
    ba_refine_principal_point: str = "auto"
    principal_point_min_images: int = 8
    principal_point_max_offset: float = 0.05
    # after mapping: observations farther than max(model_max_error px, model_error_factor x the median) from
    # their point after the adjustment are dropped and the model adjusted again, up to model_filter_rounds
    # times. On the demo (both rounds), AUC@1 90.4 with COLMAP's 4 px only, 94.4 with 0.7 px, 95.0 with
    # 0.5 px; the 0.5 px filter without the refinement gave 92.4 and dropped 5x as many observations
    model_max_error: float = 0.5
    model_error_factor: float = 4.0
    model_filter_rounds: int = 2
    # after mapping: rounds of refinement + adjustment + filter + completion, each on the previous round's model
    # (the dense features are computed once). AUC@1 after 1/2/3 rounds: demo 96.9/97.3/97.8, temple
    # 10.9/12.9/14.0 (pipelines/bench_refine.py models, `sem-sfm refine` on the model again)
    model_rounds: int = 3
    # after mapping: track completion (_complete_tracks): a point is added to an image it projects into when its
    # reference patch is found within complete_max_distance px of the projection at this correlation
    complete: bool = True
    complete_min_ncc: float = 0.8
    complete_max_distance: float = 1.0
    # completion adds a point to at most this many views in all (0 = every view it is found in), those whose camera
    # centres are nearest the reference view's first. Without a bound, the work after mapping grows with the views
    # that see each point, not with the scene: on bench_scale's street (a view every 0.25 m, each facade point in
    # view for ~60 of them) completion took 50 images' tracks from 8.3 to 31.7 views (3.4x the observations, 80 %
    # of the run in bundle adjustment). Scenes of at most this many images are unaffected
    complete_max_track_length: int = 16


PRESETS = Presets(
    RefineConfig,
    {
        "default": {},  # reconstruct: before the database and after mapping (--refine all)
        "on": {"enabled": True, "after_mapping": True},
        "before": {"enabled": True, "after_mapping": False},  # --refine tracks
        "off": {"enabled": False, "after_mapping": False},  # --refine off
        # SEM's backbone features instead of the gray image
        "backbone": {"enabled": True, "features": "backbone", "patch_radius": 3, "patch_step": 2.0},
        # refine only: no track joins
        "nojoin": {"enabled": True, "join_radius": 0.0},
    },
)


def _check(conf: RefineConfig) -> None:
    from .config import ConfigError

    if conf.features not in FEATURES:
        raise ConfigError(f"refine: unknown features {conf.features!r} ({' | '.join(FEATURES)})")
    if conf.patch_radius < 1 or conf.search_radius < 1 or conf.patch_step <= 0:
        raise ConfigError("refine: patch_radius and search_radius must be >= 1 and patch_step > 0")
    if conf.max_move <= 0 or conf.merge_radius < 0 or conf.join_radius < 0:
        raise ConfigError("refine: max_move must be > 0, merge_radius and join_radius >= 0")
    if conf.max_move > 16 or conf.search_radius > 16:
        raise ConfigError("refine: moves are bounded: max_move and search_radius must be at most 16 pixels")
    if conf.complete_max_track_length < 0:
        raise ConfigError("refine: complete_max_track_length must be >= 0 (0 = no bound)")
    if conf.chunk < 1 or conf.max_group_tracks < 1:
        raise ConfigError("refine: chunk and max_group_tracks must be >= 1")
    if conf.search_workers < 0 or conf.num_threads < 0:
        raise ConfigError("refine: search_workers and num_threads must be >= 0 (0 = torch's thread count)")
    if conf.ba_refine_principal_point not in ("on", "off", "auto"):
        raise ConfigError(f"refine: ba_refine_principal_point must be on, off or auto (got {conf.ba_refine_principal_point!r})")
    if conf.principal_point_min_images < 1 or not 0 < conf.principal_point_max_offset <= 0.5:
        raise ConfigError("refine: principal_point_min_images must be >= 1 and principal_point_max_offset in (0, 0.5]")
    if conf.model_rounds < 1:
        raise ConfigError(f"refine: model_rounds must be >= 1 (got {conf.model_rounds})")
    if conf.coarse_margin < 0 or not 0 <= conf.min_isotropy <= 1:
        raise ConfigError("refine: coarse_margin must be >= 0 and min_isotropy in [0, 1] (0 = off)")
    if conf.match_resize_max < 0 or conf.coarse_min_step < 1.0 or conf.coarse_blur < 0:
        raise ConfigError("refine: match_resize_max must be >= 0 (0 = SEM saw the original size), coarse_min_step "
                          ">= 1 and coarse_blur >= 0")


def algorithm_dict(conf: RefineConfig) -> dict:
    """The settings that change what the refinement computes (its cache key)."""
    d = to_dict(conf)
    for k in ("enabled", "after_mapping", "chunk", "num_threads", "search_workers"):
        d.pop(k)
    return d


# ----------------------------------------------------------------------------- dense features


@dataclass
class DenseMap:
    """A dense feature map of one image: ``data (C, H', W')`` float32 tensor, and where its samples are:
    original pixel-centre coordinates ``(x, y)`` are feature coordinates ``(x * ax + bx, y * ay + by)``."""

    data: object  # torch.Tensor (C, H', W')
    ax: float
    bx: float
    ay: float
    by: float
    size: tuple[int, int]  # original (width, height)
    # coarse levels of this map, made once on demand (_level_map): step (original pixels) -> DenseMap
    levels: dict = field(default_factory=dict, repr=False, compare=False)


def _level_map(fmap: DenseMap, step: float, blur: float) -> DenseMap:
    """The coarse level of ``fmap`` for searches ``step`` original pixels apart: blurred by a Gaussian of
    ``blur x step`` feature pixels (against aliasing between samples ``step`` apart), then area-downsampled
    by ``step / 2`` (two map pixels per step, so that bilinear samples hardly depend on their sub-pixel
    phase; none below step 2): a map whose sample ``u`` is centred on feature coordinate
    ``(u + 0.5) W' / w' - 0.5``. Made once per step and kept on ``fmap`` (memory: ``4 / step^2`` of it)."""
    import cv2
    import torch

    key = (round(float(step), 6), round(float(blur), 6))
    lv = fmap.levels.get(key)
    if lv is not None:
        return lv
    c, hf, wf = fmap.data.shape
    down = max(1.0, step / 2.0)
    wl, hl = max(1, int(round(wf / down))), max(1, int(round(hf / down)))
    src = fmap.data.numpy()
    planes = []
    for k in range(c):
        g = np.ascontiguousarray(src[k])
        if blur > 0:
            g = cv2.GaussianBlur(g, (0, 0), blur * step)
        if (wl, hl) != (wf, hf):
            g = cv2.resize(g, (wl, hl), interpolation=cv2.INTER_AREA)
        planes.append(g)
    data = np.stack(planes).reshape(c, hl, wl)
    sx, sy = wl / wf, hl / hf  # level u = (feature u + 0.5) sx - 0.5, feature u = x ax + bx
    lv = DenseMap(torch.from_numpy(np.ascontiguousarray(data, np.float32)), fmap.ax * sx, (fmap.bx + 0.5) * sx - 0.5,
                  fmap.ay * sy, (fmap.by + 0.5) * sy - 0.5, fmap.size)
    fmap.levels[key] = lv
    return lv


def matcher_factor(size: tuple[int, int], conf: RefineConfig) -> float:
    """How many times larger an image of ``size = (w, h)`` is than the one SEM matched
    (``long side / match_resize_max``; 1 where it was not downscaled or ``match_resize_max`` is 0)."""
    if conf.match_resize_max <= 0:
        return 1.0
    return max(1.0, max(size) / conf.match_resize_max)


def coarse_steps(factor: float, conf: RefineConfig) -> list[float]:
    """The coarse search steps (original pixels) before the 1-px search for an image ``factor`` times
    larger than SEM's: ``factor, factor / 2, ...`` down to ``coarse_min_step`` (none when off, for the
    backbone features, or at ``factor <= 1``)."""
    if not conf.coarse_to_fine or conf.features != "image" or factor <= 1.0:
        return []
    steps, s = [], float(factor)
    while s >= conf.coarse_min_step - 1e-9:
        steps.append(s)
        s /= 2.0
    return steps


def image_features(path: Path, conf: RefineConfig) -> DenseMap:
    """The gray image (0..1) at its original size, blurred by ``blur_sigma`` (patches are compared by NCC)."""
    import cv2
    import torch

    from .images import read_image

    g = read_image(path, grayscale=True).astype(np.float32) / 255.0
    if conf.blur_sigma > 0:
        g = cv2.GaussianBlur(g, (0, 0), conf.blur_sigma)
    h, w = g.shape
    return DenseMap(torch.from_numpy(np.ascontiguousarray(g))[None], 1.0, 0.0, 1.0, 0.0, (w, h))


class BackboneFeatures:
    """SEM's backbone 1/2 map (``f2``) of an image, computed once (the model is only read)."""

    def __init__(self, conf: RefineConfig):
        from .match import MatchConfig, load_model

        mc = MatchConfig(checkpoint=conf.checkpoint) if conf.checkpoint else MatchConfig()
        self.model = load_model(mc, "cpu")
        self.conf = conf

    def __call__(self, path: Path) -> DenseMap:
        import torch
        import torch.nn.functional as F

        from .images import read_image, resize_gray, resized_size

        g = read_image(path, grayscale=True)
        h, w = g.shape
        rw, rh = resized_size(w, h, self.conf.resize_max) if self.conf.resize_max else (w, h)
        g = resize_gray(g, (rw, rh)).astype(np.float32) / 255.0
        t = torch.from_numpy(g)[None, None]
        ph, pw = (-rh) % 32, (-rw) % 32
        t = F.pad(t, (0, pw, 0, ph))
        with torch.inference_mode():
            _, _, f2 = self.model.backbone(t)
        f2 = f2[0, :, : (rh + 1) // 2, : (rw + 1) // 2].float()
        f2 = F.normalize(f2, dim=0).contiguous()
        # feature u of the stride-2 map is centred on resized pixel 2u; resized x_r = (x + 0.5) s - 0.5
        sx, sy = rw / w, rh / h
        return DenseMap(f2, sx / 2.0, (0.5 * sx - 0.5) / 2.0, sy / 2.0, (0.5 * sy - 0.5) / 2.0, (w, h))


def feature_extractor(conf: RefineConfig):
    if conf.features == "backbone":
        return BackboneFeatures(conf)
    return lambda path: image_features(path, conf)


def _sample(fmap: DenseMap, xy):
    """Bilinear samples of ``fmap`` at original-pixel positions ``xy (..., 2)`` (torch) -> ``(C, ...)``."""
    import torch
    import torch.nn.functional as F

    c, hf, wf = fmap.data.shape
    u = xy[..., 0] * fmap.ax + fmap.bx
    v = xy[..., 1] * fmap.ay + fmap.by
    gx = 2.0 * u / max(wf - 1, 1) - 1.0
    gy = 2.0 * v / max(hf - 1, 1) - 1.0
    shape = xy.shape[:-1]
    grid = torch.stack([gx, gy], -1).reshape(1, 1, -1, 2).float()
    out = F.grid_sample(fmap.data[None], grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.reshape(c, *shape)


def _ncc_vectors(x):
    """``x (N, ..., D)`` -> zero-mean, unit-norm along the last axis."""
    x = x - x.mean(-1, keepdim=True)
    return x / x.norm(dim=-1, keepdim=True).clamp_min(1e-8)


def _parabola(sm, s0, sp):
    """Sub-sample offset of a peak from three samples at -1, 0, +1 (clipped to +-0.5)."""
    import torch

    den = sm - 2.0 * s0 + sp
    off = torch.where(den < -1e-9, 0.5 * (sm - sp) / den.clamp(max=-1e-9), torch.zeros_like(den))
    return off.clamp(-0.5, 0.5)


def _search_once(fmaps, ref_img, ref_xy, obs_img, obs_xy, offsets_px: float, radius: int, conf: RefineConfig,
                 affine=None, patch_step: float | None = None, second: bool = False, isotropy: bool = False):
    """One window search for jobs (reference -> observation): offsets ``k * offsets_px`` for
    ``k`` in ``[-radius, radius]^2``, patch samples ``patch_step`` (default ``conf.patch_step``) pixels
    apart; returns best offset (sub-sample, pixels), its correlation, and whether the peak lies
    inside the window (not on its border); with ``second`` also the best correlation at least two
    offsets from the peak; with ``isotropy`` also the peak's weaker / stronger curvature (0..1)."""
    import torch

    n = len(ref_img)
    r = conf.patch_radius
    patch_step = conf.patch_step if patch_step is None else patch_step
    p = torch.arange(-r, r + 1, dtype=torch.float32) * patch_step
    py, px = torch.meshgrid(p, p, indexing="ij")
    patch = torch.stack([px.reshape(-1), py.reshape(-1)], -1)  # (P, 2)
    k = torch.arange(-radius, radius + 1, dtype=torch.float32) * offsets_px
    ky, kx = torch.meshgrid(k, k, indexing="ij")
    disp = torch.stack([kx.reshape(-1), ky.reshape(-1)], -1)  # (D, 2)
    D, P = len(disp), len(patch)
    ratio = patch_step / offsets_px
    dil = int(round(ratio)) if abs(ratio - round(ratio)) < 1e-6 and round(ratio) >= 1 else 0
    ref_xy_t = torch.from_numpy(ref_xy.astype(np.float32))
    if affine is not None:
        affine = torch.from_numpy(np.asarray(affine, np.float32))
    obs_xy_t = torch.from_numpy(obs_xy.astype(np.float32))
    w = 2 * radius + 1
    ref_desc = None
    score = torch.full((n, D), -1.0)
    for i in np.unique(np.concatenate([ref_img, obs_img])):
        sel = np.flatnonzero(ref_img == i)
        if len(sel):
            off = patch[None] if affine is None else torch.einsum("nij,pj->npi", affine[sel], patch)
            s = _sample(fmaps[i], ref_xy_t[sel][:, None, :] + off)  # (C, n_i, P)
            if ref_desc is None:
                ref_desc = torch.zeros(n, s.shape[0], P)
            ref_desc[sel] = s.permute(1, 0, 2)
    ref_desc = _ncc_vectors(ref_desc.reshape(n, -1)).reshape(ref_desc.shape)  # (N, C, P), zero mean, unit norm
    C = ref_desc.shape[1]
    for i in np.unique(obs_img):
        sel = np.flatnonzero(obs_img == i)
        rd = ref_desc[sel]
        if dil:
            # one window per observation; the patch at displacement d is a strided slice of it, so the
            # correlation is a sum over the P patch offsets of (reference sample x shifted window):
            # P vectorised multiply-adds over all observations and displacements
            wd = 2 * (radius + r * dil) + 1
            g = (torch.arange(wd, dtype=torch.float32) - (wd - 1) / 2) * offsets_px
            gy, gx = torch.meshgrid(g, g, indexing="ij")
            win = torch.stack([gx, gy], -1)  # (wd, wd, 2)
            s = _sample(fmaps[i], obs_xy_t[sel][:, None, None, :] + win[None]).permute(1, 0, 2, 3)  # (n_i, C, wd, wd)
            s2 = (s * s).sum(1)  # (n_i, wd, wd)
            s1 = s.sum(1)
            k = 2 * r + 1
            # the correlation of each observation's window with its own reference patch (a grouped convolution),
            # and the window's sums and sums of squares under the patch (one box kernel), at the patch's dilation
            ni = len(sel)
            corr = torch.nn.functional.conv2d(s.reshape(1, ni * C, wd, wd), rd.reshape(ni, C, k, k),
                                              dilation=dil, groups=ni)[0]
            t12 = torch.nn.functional.conv2d(torch.stack([s1, s2], 1).reshape(2 * ni, 1, wd, wd),
                                             torch.ones(1, 1, k, k), dilation=dil).reshape(ni, 2, w, w)
            t1, t2 = t12[:, 0], t12[:, 1]
            var = (t2 - t1 * t1 / (C * P)).clamp_min(1e-12)
            score[sel] = (corr / var.sqrt()).reshape(len(sel), D)
        else:
            pos = obs_xy_t[sel][:, None, None, :] + disp[None, :, None, :] + patch[None, None]  # (n_i, D, P, 2)
            s = _sample(fmaps[i], pos).permute(1, 2, 0, 3).reshape(len(sel), D, -1)  # (n_i, D, C*P)
            score[sel] = torch.einsum("nd,nkd->nk", rd.reshape(len(sel), -1), _ncc_vectors(s))
    best = score.argmax(1)
    by, bx = best // w, best % w
    peak = score[torch.arange(n), best]
    inside = (bx > 0) & (bx < w - 1) & (by > 0) & (by < w - 1)
    sgrid = score.reshape(n, w, w)
    ar = torch.arange(n)
    bxc, byc = bx.clamp(1, w - 2), by.clamp(1, w - 2)
    ox = _parabola(sgrid[ar, byc, bxc - 1], sgrid[ar, byc, bxc], sgrid[ar, byc, bxc + 1])
    oy = _parabola(sgrid[ar, byc - 1, bxc], sgrid[ar, byc, bxc], sgrid[ar, byc + 1, bxc])
    ox = torch.where(inside, ox, torch.zeros_like(ox))
    oy = torch.where(inside, oy, torch.zeros_like(oy))
    move = torch.stack([(bx - radius).float() + ox, (by - radius).float() + oy], -1) * offsets_px
    out = move.numpy().astype(np.float64), peak.numpy().astype(np.float64), inside.numpy()
    if isotropy:
        # the correlation's curvature at the peak (second differences, a 2x2 Hessian): the ratio of its weaker to its
        # stronger principal curvature, ~0 on a ridge (an edge: the peak is fixed across it, not along it)
        c = sgrid[ar, byc, bxc]
        dxx = sgrid[ar, byc, bxc - 1] + sgrid[ar, byc, bxc + 1] - 2 * c
        dyy = sgrid[ar, byc - 1, bxc] + sgrid[ar, byc + 1, bxc] - 2 * c
        dxy = 0.25 * (sgrid[ar, byc + 1, bxc + 1] + sgrid[ar, byc - 1, bxc - 1] - sgrid[ar, byc + 1, bxc - 1]
                      - sgrid[ar, byc - 1, bxc + 1])
        tr, det = dxx + dyy, dxx * dyy - dxy * dxy
        disc = (0.25 * tr * tr - det).clamp_min(0).sqrt()
        l1, l2 = (0.5 * tr - disc).abs(), (0.5 * tr + disc).abs()  # curvatures (negative at a maximum)
        ratio = torch.where(det > 0, torch.minimum(l1, l2) / torch.maximum(l1, l2).clamp_min(1e-12),
                            torch.zeros_like(det))
        return (*out, ratio.numpy().astype(np.float64))
    if not second:
        return out
    # the best correlation at least two offsets away from the peak (a ridge or a repeated pattern: ambiguous)
    gy, gx = torch.meshgrid(torch.arange(w), torch.arange(w), indexing="ij")
    far = (torch.maximum((gx[None] - bx[:, None, None]).abs(), (gy[None] - by[:, None, None]).abs()) >= 2)
    runner = torch.where(far, sgrid, torch.full_like(sgrid, -1.0)).reshape(n, -1).max(1).values
    return (*out, runner.numpy().astype(np.float64))


def search(fmaps: Mapping[int, DenseMap], ref_img: np.ndarray, ref_xy: np.ndarray, obs_img: np.ndarray,
           obs_xy: np.ndarray, conf: RefineConfig, affine: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Move every observation ``obs_xy[j]`` of image ``obs_img[j]`` so that its patch agrees with the
    reference patch at ``ref_xy[j]`` of image ``ref_img[j]``.

    Returns ``(new_xy (J, 2), ok (J,) bool, ncc (J,))``; where ``ok`` is False the position is
    unchanged. Vectorised in chunks of ``conf.chunk`` jobs.
    """
    import torch

    threads = torch.get_num_threads()
    workers = conf.search_workers or threads
    if conf.num_threads:
        torch.set_num_threads(conf.num_threads)
    try:
        return _search(fmaps, ref_img, ref_xy, obs_img, obs_xy, conf, affine, workers)
    finally:
        torch.set_num_threads(threads)


def _search(fmaps, ref_img, ref_xy, obs_img, obs_xy, conf, affine=None, workers: int = 1):
    # jobs sorted by (observation image, reference image) before they are cut into chunks: the work of a chunk
    # is one vectorised pass per image it touches, so a chunk that touches few images does the same arithmetic
    # in far fewer, larger passes (in job order a chunk touches every image of a large scene, and the passes'
    # count grew with images x chunks). Each job's result does not depend on the others: the order only
    # changes which jobs share a pass
    ref_img, obs_img = np.asarray(ref_img), np.asarray(obs_img)
    order = np.lexsort((ref_img, obs_img))
    if len(order) and np.any(order != np.arange(len(order))):
        new, ok, ncc = _search_sorted(fmaps, ref_img[order], np.asarray(ref_xy)[order], obs_img[order],
                                      np.asarray(obs_xy)[order], conf,
                                      None if affine is None else np.asarray(affine)[order], workers)
        inv = np.empty_like(order)
        inv[order] = np.arange(len(order))
        return new[inv], ok[inv], ncc[inv]
    return _search_sorted(fmaps, ref_img, ref_xy, obs_img, obs_xy, conf, affine, workers)


def _search_sorted(fmaps, ref_img, ref_xy, obs_img, obs_xy, conf, affine=None, workers: int = 1):
    import torch

    from .model.epipolar import for_blocks

    J = len(obs_img)
    sizes = np.zeros((max(fmaps) + 1 if len(fmaps) else 1, 2))
    for i, fm in fmaps.items():
        sizes[i] = fm.size
    new = np.array(obs_xy, dtype=np.float64, copy=True).reshape(-1, 2)
    ok = np.zeros(J, bool)
    ncc = np.full(J, -1.0)
    # scale-aware: per image its coarse steps (none at f <= 1) and the factor of its move bound
    steps_of = {i: tuple(coarse_steps(matcher_factor(fm.size, conf), conf)) for i, fm in fmaps.items()}
    scales = search_scales(fmaps, conf)
    move_scale = np.ones(len(sizes)) if scales is None else scales
    first_level = np.array([not steps_of.get(i) for i in range(len(sizes))], bool)  # the 1-px level is the first

    def one_chunk(_, a: int):
        b = min(J, a + conf.chunk)
        ri, rxy, oi, oxy = ref_img[a:b], ref_xy[a:b], obs_img[a:b], obs_xy[a:b]
        max_move = conf.max_move * move_scale[oi]
        with torch.inference_mode():
            af = None if affine is None else affine[a:b]
            mc = _coarse_moves(fmaps, ri, rxy, oi, oxy, conf, af, steps_of)
            if mc is not None:
                oxy = oxy + mc
            first = first_level[oi]
            if conf.min_isotropy > 0 and first.any():
                m1, s1, in1, iso = _search_once(fmaps, ri, rxy, oi, oxy, 1.0, conf.search_radius, conf, af,
                                                isotropy=True)
                in1 = in1 & (~first | (iso >= conf.min_isotropy))
            else:
                m1, s1, in1 = _search_once(fmaps, ri, rxy, oi, oxy, 1.0, conf.search_radius, conf, af)
            move, peak, good = m1, s1, in1
            if conf.subpixel:
                m2, s2, in2 = _search_once(fmaps, ri, rxy, oi, oxy + m1, 0.25, 2, conf, af)
                # the quarter-pixel window spans +-0.5 px: its peak on the border falls back to the first estimate
                move = np.where(in2[:, None], m1 + m2, m1)
                peak = np.where(in2, s2, s1)
        if mc is not None:
            move = move + mc
            oxy = obs_xy[a:b]
        size = sizes[oi]
        cand = oxy + move
        inside_img = (cand >= -0.5).all(1) & (cand <= size - 0.5).all(1)
        keep = good & (peak >= conf.min_ncc) & (np.linalg.norm(move, axis=1) <= max_move) & inside_img
        new[a:b][keep] = cand[keep]
        ok[a:b] = keep
        ncc[a:b] = peak

    # chunks side by side on `workers` single-threaded threads (each writes its own rows; the chunks are those of
    # one thread, so the results are too)
    for_blocks(list(range(0, J, conf.chunk)), lambda: None, one_chunk, workers)
    return new, ok, ncc


def search_scales(fmaps: Mapping[int, DenseMap], conf: RefineConfig) -> np.ndarray | None:
    """Per image index, the factor by which the scale-aware search enlarges what is measured in pixels
    of the image SEM saw (the move bound, the warp's neighbourhood): :func:`matcher_factor` where the
    image has coarse levels, else 1. ``None`` when no image has any (everything as without them)."""
    if not len(fmaps):
        return None
    out = np.ones(max(fmaps) + 1)
    for i, fm in fmaps.items():
        f = matcher_factor(fm.size, conf)
        if coarse_steps(f, conf):
            out[i] = f
    return out if (out > 1.0).any() else None


def _coarse_moves(fmaps, ref_img, ref_xy, obs_img, obs_xy, conf: RefineConfig, affine, steps_of):
    """The coarse levels of the scale-aware search (:func:`coarse_steps`) for one chunk of jobs: the move
    ``(n, 2)`` (pixels) they find, zero for jobs in images without coarse levels; ``None`` when no job
    of the chunk has any (the search is then exactly the single-level one)."""
    groups: dict[tuple, list[int]] = {}
    for j, i in enumerate(obs_img.tolist()):
        st = steps_of.get(i, ())
        if st:
            groups.setdefault(st, []).append(j)
    if not groups:
        return None
    move = np.zeros((len(obs_img), 2))
    for steps, js in groups.items():
        sel = np.asarray(js, np.int64)
        ri, oi = ref_img[sel], obs_img[sel]
        maps = {}
        for k, step in enumerate(steps):
            for i in np.unique(np.concatenate([ri, oi])).tolist():
                maps[i] = _level_map(fmaps[i], step, conf.coarse_blur)
            radius = int(np.ceil(conf.max_move - 1e-9)) if k == 0 else 2
            m, peak, inside, runner = _search_once(maps, ri, ref_xy[sel], oi, obs_xy[sel] + move[sel], step, radius,
                                                   conf, None if affine is None else affine[sel],
                                                   conf.patch_step * step, second=True)
            # a peak on the window's border (the optimum may lie outside) or not clearly above every offset two
            # or more steps from it (a ridge along a 1-D texture, a repeated pattern) leaves the position as it was
            take = inside & (peak - runner >= conf.coarse_margin)
            move[sel] += np.where(take[:, None], m, 0.0)
    return move


def local_affines(ref_pts: np.ndarray, tgt_pts: np.ndarray, query: np.ndarray, k: int = 12,
                  max_dist: float = 48.0) -> np.ndarray:
    """Per query point of the reference image, the 2x2 matrix ``B`` with ``ref offset = B @ target offset``
    near it, fitted by least squares to the ``k`` nearest correspondences ``ref_pts[i] <-> tgt_pts[i]`` of
    the image pair within ``max_dist`` pixels. Identity where fewer than 6 are that close or the fit is
    degenerate or extreme (singular values outside [1/3, 3])."""
    from scipy.spatial import cKDTree

    n = len(query)
    out = np.tile(np.eye(2), (n, 1, 1))
    if n == 0 or len(ref_pts) < 6:
        return out
    kk = min(k, len(ref_pts))
    d, nb = cKDTree(ref_pts).query(query, k=kk, distance_upper_bound=max_dist)
    d, nb = d.reshape(n, kk), nb.reshape(n, kk)
    valid = np.isfinite(d)
    cnt = valid.sum(1)
    nbc = np.where(valid, nb, 0)
    w = valid.astype(np.float64)[..., None]
    R_ = ref_pts[nbc] * w
    T_ = tgt_pts[nbc] * w
    cnt_ = np.maximum(cnt, 1)[:, None]
    mr = R_.sum(1) / cnt_
    mt = T_.sum(1) / cnt_
    dr = (ref_pts[nbc] - mr[:, None]) * w
    dt = (tgt_pts[nbc] - mt[:, None]) * w
    Srt = np.einsum("nki,nkj->nij", dr, dt)
    Stt = np.einsum("nki,nkj->nij", dt, dt)
    det = np.linalg.det(Stt)
    good = (cnt >= 6) & (det > 1e-6)
    B = np.zeros((n, 2, 2))
    B[good] = Srt[good] @ np.linalg.inv(Stt[good])
    sv = np.linalg.svd(B, compute_uv=False)
    good &= (sv[:, 1] > 1.0 / 3.0) & (sv[:, 0] < 3.0) & (np.linalg.det(B) > 0)
    out[good] = B[good]
    return out


def job_affines(obs_img: np.ndarray, obs_xy: np.ndarray, obs_track: np.ndarray, jobs_ref: np.ndarray,
                jobs_obs: np.ndarray, k: int = 12, max_dist: float = 48.0,
                dist_scale: np.ndarray | None = None) -> np.ndarray:
    """The reference-patch warp of every job (:func:`local_affines`), fitted per image pair to the
    observations that share a track (all of them, not only direct matches); ``dist_scale (n_images,)``
    multiplies ``max_dist`` per reference image."""
    J = len(jobs_ref)
    out = np.tile(np.eye(2), (J, 1, 1))
    if J == 0:
        return out
    order = np.argsort(obs_track, kind="stable")
    ts = obs_track[order]
    a_list, b_list = [], []
    for step in range(1, len(order)):
        same = ts[step:] == ts[:-step]
        if not same.any():
            break
        a_list.append(order[:-step][same])
        b_list.append(order[step:][same])
    if not a_list:
        return out
    a = np.concatenate(a_list + b_list)  # both orders
    b = np.concatenate(b_list + a_list)
    keep = obs_img[a] != obs_img[b]
    a, b = a[keep], b[keep]
    n_img = int(obs_img.max()) + 1
    pair_key = obs_img[a] * n_img + obs_img[b]
    pk_order = np.argsort(pair_key, kind="stable")
    pk_sorted = pair_key[pk_order]
    job_key = obs_img[jobs_ref] * n_img + obs_img[jobs_obs]
    for key in np.unique(job_key).tolist():
        sel = np.flatnonzero(job_key == key)
        lo, hi = np.searchsorted(pk_sorted, [key, key + 1])
        cor = pk_order[lo:hi]
        if len(cor) < 6:
            continue
        md = max_dist if dist_scale is None else max_dist * float(dist_scale[key // n_img])
        out[sel] = local_affines(obs_xy[a[cor]], obs_xy[b[cor]], obs_xy[jobs_ref[sel]], k, md)
    return out


# ----------------------------------------------------------------------------- tracks and joins


@dataclass
class RefineResult:
    """Refined keypoints and re-made matches (the layout of :class:`sem_sfm.tracks.MergeResult`)."""

    keypoints: dict[str, np.ndarray] = field(default_factory=dict)
    scores: dict[str, np.ndarray] = field(default_factory=dict)
    matches: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    match_scores: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    moves: dict[str, np.ndarray] = field(default_factory=dict)  # per original keypoint: (N, 2) applied move
    new_index: dict[str, np.ndarray] = field(default_factory=dict)  # per original keypoint: index in the output
    stats: dict = field(default_factory=dict)


def _track_labels(names, keypoints, matches):
    from .tracks import track_statistics

    st = track_statistics({n: len(keypoints[n]) for n in names}, matches)
    return st["labels"], st


def _join_groups(obs_img, obs_xy, obs_track, n_tracks: int, n_images: int, conf: RefineConfig,
                 radius_scale: np.ndarray | None = None) -> np.ndarray:
    """Greedy joins of tracks (closest keypoint pairs first): group id per track.

    Two groups are joined when they have keypoints within ``join_radius`` in an image, and in every
    image both have keypoints in, their first keypoints there are within ``join_radius`` (times
    ``radius_scale[image]`` when given, ``(n_images,)``)."""
    from scipy.spatial import cKDTree

    group = np.arange(n_tracks)
    if conf.join_radius <= 0 or len(obs_img) == 0:
        return group
    scale = np.ones(n_images) if radius_scale is None else np.asarray(radius_scale, np.float64)
    cand_d, cand_a, cand_b = [], [], []
    for i in range(n_images):
        sel = np.flatnonzero(obs_img == i)
        if len(sel) < 2:
            continue
        pr = cKDTree(obs_xy[sel]).query_pairs(conf.join_radius * scale[i], output_type="ndarray")
        if not len(pr):
            continue
        a, b = sel[pr[:, 0]], sel[pr[:, 1]]
        diff = obs_track[a] != obs_track[b]
        a, b = a[diff], b[diff]
        cand_a.append(a)
        cand_b.append(b)
        cand_d.append(np.linalg.norm(obs_xy[a] - obs_xy[b], axis=1) / scale[i])
    if not cand_a:
        return group
    a, b, d = np.concatenate(cand_a), np.concatenate(cand_b), np.concatenate(cand_d)
    order = np.argsort(d, kind="stable")
    ta, tb = obs_track[a[order]], obs_track[b[order]]
    # members: per group {image: first keypoint position}; built lazily for the tracks concerned
    involved = np.unique(np.concatenate([ta, tb]))
    inv = np.isin(obs_track, involved)
    members: dict[int, dict[int, np.ndarray]] = {}
    count: dict[int, int] = {}
    for o in np.flatnonzero(inv):
        m = members.setdefault(int(obs_track[o]), {})
        m.setdefault(int(obs_img[o]), obs_xy[o])
    parent = {}

    def find(x):
        while parent.get(x, x) != x:
            x = parent[x]
        return x

    r2 = (conf.join_radius * scale) ** 2  # per image
    for x, y in zip(ta.tolist(), tb.tolist()):
        gx, gy = find(x), find(y)
        if gx == gy:
            continue
        if count.get(gx, 1) + count.get(gy, 1) > conf.max_group_tracks:
            continue
        mx, my = members[gx], members[gy]
        if len(mx) < len(my):
            gx, gy, mx, my = gy, gx, my, mx
        compatible = True
        for img, pos in my.items():
            q = mx.get(img)
            if q is not None and float(((q - pos) ** 2).sum()) > r2[img]:
                compatible = False
                break
        if not compatible:
            continue
        parent[gy] = gx
        count[gx] = count.get(gx, 1) + count.get(gy, 1)
        for img, pos in my.items():
            mx.setdefault(img, pos)
        del members[gy]
    for t in involved.tolist():
        group[t] = find(t)
    return group


def _first_per(keys: np.ndarray, priority: np.ndarray) -> np.ndarray:
    """Index of the highest-priority element for every distinct key (-1 where a key is absent)."""
    order = np.lexsort((-priority, keys))
    first = np.ones(len(order), bool)
    first[1:] = keys[order][1:] != keys[order][:-1]
    out = np.full(int(keys.max()) + 1 if len(keys) else 0, -1, dtype=np.int64)
    out[keys[order][first]] = order[first]
    return out


def refine_tracks(names: Sequence[str], keypoints: Mapping[str, np.ndarray], scores: Mapping[str, np.ndarray],
                  matches: Mapping[tuple[str, str], np.ndarray], match_scores: Mapping[tuple[str, str], np.ndarray],
                  fmaps: Mapping[int, DenseMap] | None = None, conf: RefineConfig | None = None,
                  extract=None) -> RefineResult:
    """Refine the tracks given as keypoints + matches (see the module doc).

    ``fmaps``: dense maps per image index of ``names`` (else computed with ``extract(name_index)``,
    once per image that holds an observation). Returns a :class:`RefineResult`.
    """
    from .tracks import _one_to_one

    conf = conf or RefineConfig()
    _check(conf)
    names = list(names)
    idx = {n: i for i, n in enumerate(names)}
    labels, st0 = _track_labels(names, keypoints, matches)
    # ---- observations (keypoints in tracks) ----------------------------------------------------
    obs_img, obs_kp = [], []
    for n in names:
        lab = labels.get(n)
        if lab is None or not len(lab):
            continue
        k = np.flatnonzero(lab >= 0)
        obs_img.append(np.full(len(k), idx[n], np.int64))
        obs_kp.append(k)
    obs_img = np.concatenate(obs_img) if obs_img else np.zeros(0, np.int64)
    obs_kp = np.concatenate(obs_kp) if obs_kp else np.zeros(0, np.int64)
    obs_track = np.concatenate([labels[n][labels[n] >= 0] for n in names if len(labels.get(n, []))]) \
        if len(obs_img) else np.zeros(0, np.int64)
    obs_xy = np.concatenate([np.asarray(keypoints[n], np.float64)[labels[n] >= 0] for n in names
                             if len(labels.get(n, []))]) if len(obs_img) else np.zeros((0, 2))
    obs_score = np.concatenate([np.asarray(scores[n], np.float64)[labels[n] >= 0] for n in names
                                if len(labels.get(n, []))]) if len(obs_img) else np.zeros(0)
    n_tracks = int(st0["tracks"])
    t0 = time.perf_counter()
    if fmaps is None:
        fmaps = {}
    for i in np.unique(obs_img).tolist():
        if i not in fmaps:
            fmaps[i] = extract(i)
    t_feat = time.perf_counter() - t0
    # priority: keypoint score, ties by image order (deterministic)
    prio = obs_score - 1e-9 * obs_img
    ref_of_track = _first_per(obs_track, prio) if len(obs_track) else np.zeros(0, np.int64)
    join_scale = None
    if conf.scale_joins:
        join_scale = np.ones(len(names))
        for i, fm in fmaps.items():
            join_scale[i] = matcher_factor(fm.size, conf)
    group = _join_groups(obs_img, obs_xy, obs_track, n_tracks, len(names), conf, join_scale)
    obs_group = group[obs_track] if len(obs_track) else obs_track
    ref_of_group = _first_per(obs_group, prio) if len(obs_group) else np.zeros(0, np.int64)
    group_size = np.bincount(group, minlength=n_tracks) if n_tracks else np.zeros(0, np.int64)
    joined_obs = group_size[obs_group] > 1 if len(obs_group) else np.zeros(0, bool)
    # ---- jobs: own reference for every observation, group reference for observations of groups ------
    own_ref = ref_of_track[obs_track] if len(obs_track) else obs_track
    j_own = np.flatnonzero(own_ref != np.arange(len(obs_img)))
    grp_ref = ref_of_group[obs_group] if len(obs_group) else obs_group
    j_grp = np.flatnonzero(joined_obs & (grp_ref != np.arange(len(obs_img))))
    jobs_obs = np.concatenate([j_own, j_grp])
    jobs_ref = np.concatenate([own_ref[j_own], grp_ref[j_grp]])
    t1 = time.perf_counter()
    affine = job_affines(obs_img, obs_xy, obs_track, jobs_ref, jobs_obs, dist_scale=search_scales(fmaps, conf)) \
        if conf.warp else None
    new_xy, ok, ncc = search(fmaps, obs_img[jobs_ref], obs_xy[jobs_ref], obs_img[jobs_obs], obs_xy[jobs_obs], conf,
                             affine)
    t_search = time.perf_counter() - t1
    n_own = len(j_own)
    pos_own = obs_xy.copy()
    pos_own[j_own[ok[:n_own]]] = new_xy[:n_own][ok[:n_own]]
    ok_own = np.ones(len(obs_img), bool)
    ok_own[j_own] = ok[:n_own]
    pos_grp = obs_xy.copy()
    ok_grp = np.ones(len(obs_img), bool)
    pos_grp[j_grp] = new_xy[n_own:]
    ok_grp[j_grp] = ok[n_own:]
    # ---- accept joins: track by track within its group ------------------------------------------------
    final_group = obs_track.copy()  # merge key: the track, or the group when joined
    accepted_tracks = np.zeros(n_tracks, bool)
    if len(j_grp):
        gobs = np.flatnonzero(joined_obs)
        g_of = obs_group[gobs]
        core = obs_track[ref_of_group[g_of]]  # the track holding the group's reference
        # per (group, image): the centre = position of the core track's observation there, else the
        # observation of the highest priority
        key = g_of * len(names) + obs_img[gobs]
        is_core = obs_track[gobs] == core
        _, kinv = np.unique(key, return_inverse=True)
        centre_idx = _first_per(kinv, prio[gobs] + 1e6 * is_core)
        centre = pos_grp[gobs[centre_idx[kinv]]]
        near = np.linalg.norm(pos_grp[gobs] - centre, axis=1) <= conf.merge_radius / 2.0
        good = ok_grp[gobs] & near
        t_of = obs_track[gobs]
        bad_track = np.zeros(n_tracks, bool)
        bad_track[t_of[~good]] = True
        in_group = group_size[group] > 1
        acc = ~bad_track & in_group  # every observation moved well and landed on the group's keypoints
        n_acc = np.bincount(group[acc], minlength=n_tracks)  # accepted tracks per group
        core_ok = np.zeros(n_tracks, bool)
        ug = np.unique(g_of)
        core_ok[ug] = acc[obs_track[ref_of_group[ug]]]
        # a join needs the core track and at least one more accepted track of its group
        joined_track = acc & core_ok[group] & (n_acc[group] >= 2)
        accepted_tracks = joined_track
        jo = joined_track[obs_track]
        final_group[jo] = n_tracks + obs_group[jo]  # group keys after the track keys
    final_pos = np.where(accepted_tracks[obs_track][:, None], pos_grp, pos_own) if len(obs_img) else obs_xy
    # ---- merge: keypoints of one image and one final track within merge_radius of the key's centre ----
    mkey = final_group * len(names) + obs_img
    _, minv = np.unique(mkey, return_inverse=True)
    c_idx = _first_per(minv, prio + 1e6 * (ref_of_track[obs_track] == np.arange(len(obs_img))))
    centre = final_pos[c_idx[minv]]
    # (joined tracks landed within merge_radius / 2 of one point: within merge_radius of each other)
    merge_with = np.where(np.linalg.norm(final_pos - centre, axis=1) <= conf.merge_radius + 1e-9, c_idx[minv],
                          np.arange(len(obs_img)))
    # ---- new keypoints per image ------------------------------------------------------------------------
    res = RefineResult()
    moved = np.linalg.norm(final_pos - obs_xy, axis=1)
    for n in names:
        i = idx[n]
        kp = np.asarray(keypoints[n], np.float64).reshape(-1, 2)
        sc = np.asarray(scores[n], np.float64).reshape(-1)
        sel = np.flatnonzero(obs_img == i)
        pos = kp.copy()
        pos[obs_kp[sel]] = final_pos[sel]
        rep = np.arange(len(kp))  # representative original keypoint of each keypoint
        rep[obs_kp[sel]] = obs_kp[merge_with[sel]]
        uniq, new_idx = np.unique(rep, return_inverse=True)
        w = np.maximum(sc, 1e-6)
        ws = np.bincount(new_idx, weights=w, minlength=len(uniq))
        px = np.bincount(new_idx, weights=w * pos[:, 0], minlength=len(uniq)) / ws
        py = np.bincount(new_idx, weights=w * pos[:, 1], minlength=len(uniq)) / ws
        res.keypoints[n] = np.stack([px, py], 1).astype(np.float32)
        res.scores[n] = np.bincount(new_idx, weights=sc, minlength=len(uniq)).astype(np.float32)
        res.new_index[n] = new_idx
        res.moves[n] = (pos - kp).astype(np.float32)
    n_dups = 0
    for (n0, n1), m in matches.items():
        m = np.asarray(m, np.int64).reshape(-1, 2)
        s = np.asarray(match_scores.get((n0, n1), np.ones(len(m))), np.float32).reshape(-1)
        a, b = res.new_index[n0][m[:, 0]], res.new_index[n1][m[:, 1]]
        keep = _one_to_one(a, b, s)
        n_dups += len(m) - len(keep)
        res.matches[(n0, n1)] = np.stack([a[keep], b[keep]], 1).reshape(-1, 2)
        res.match_scores[(n0, n1)] = s[keep]
    from .tracks import track_statistics

    st1 = track_statistics({n: len(res.keypoints[n]) for n in names}, res.matches)
    njob = len(jobs_obs)
    res.stats = {
        "observations": int(len(obs_img)),
        "tracks_before": n_tracks,
        "mean_length_before": round(float(st0["mean_length"]), 4),
        "conflicting_before": int(st0["conflicting"]),
        "tracks_after": int(st1["tracks"]),
        "mean_length_after": round(float(st1["mean_length"]), 4),
        "conflicting_after": int(st1["conflicting"]),
        "searches": int(njob),
        "moved": int((moved > 1e-6).sum()),
        "refused": int(n_own - ok[:n_own].sum()),
        "median_move": round(float(np.median(moved[moved > 1e-6])), 4) if (moved > 1e-6).any() else 0.0,
        "max_move": round(float(moved.max()), 4) if len(moved) else 0.0,
        "median_ncc": round(float(np.median(ncc)), 4) if njob else None,
        "groups_joined": int(len(np.unique(group[accepted_tracks]))) if accepted_tracks.any() else 0,
        "tracks_joined": int(accepted_tracks.sum()),
        "keypoints_merged": int(sum(len(keypoints[n]) - len(res.keypoints[n]) for n in names)),
        "matches_dropped": int(n_dups),
        "seconds_features": round(t_feat, 3),
        "seconds_search": round(t_search, 3),
    }
    return res


# ----------------------------------------------------------------------------- the stage


def _input_signature(input_path: Path) -> dict:
    """What identifies the input tracks: tracks.json's hash when there, else the files' attributes and sizes."""
    info = input_path / "tracks.json"
    if info.is_file():
        try:
            h = json.loads(info.read_text()).get("hash")
            if h:
                return {"tracks_hash": h}
        except (OSError, ValueError):
            pass
    from . import h5io

    return {n: {"attrs": {k: str(v) for k, v in h5io.read_attrs(input_path / n).items()},
                "size": (input_path / n).stat().st_size} for n in ("features.h5", "matches.h5")}


def _image_signature(image_path: Path, names: Sequence[str]) -> list:
    """``[name, size, mtime_ns]`` of every image: the refinement reads their pixels, so an image edited
    in place (same name, even the same size) must not be served the cached refinement."""
    out = []
    for n in names:
        try:
            st = (image_path / n).stat()
            out.append([n, st.st_size, st.st_mtime_ns])
        except OSError:
            out.append([n, None, None])
    return out


def _recorded_resize_max(input_path: Path) -> int | None:
    """The ``resize_max`` SEM's raw matches behind ``input_path`` were made at, as recorded by
    :mod:`sem_sfm.match` (``tracks.json``'s source file, its ``config`` attribute); ``None`` if unknown."""
    from . import h5io

    try:
        source = Path(json.loads((input_path / "tracks.json").read_text())["source"])
        value = h5io.read_attrs(source)["config"]["match"]["resize_max"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return int(value) if isinstance(value, (int, float)) else None


def read_tracks_files(input_path: Path):
    """``(names, keypoints, scores, matches, match_scores)`` of ``features.h5`` / ``matches.h5``."""
    from . import h5io

    features_h5, matches_h5 = input_path / "features.h5", input_path / "matches.h5"
    for p in (features_h5, matches_h5):
        if not p.is_file():
            raise SemSfmError(f"refine: {p} does not exist (run `sem-sfm tracks` first)")
    names = h5io.list_features(features_h5)
    keypoints, scores = {}, {}
    for n in names:
        keypoints[n], scores[n] = h5io.read_features(features_h5, n)
    matches, match_scores = {}, {}
    for n0, n1 in h5io.list_matches_pairs(matches_h5, names):
        m, s = h5io.read_match_indices(matches_h5, n0, n1)
        matches[(n0, n1)], match_scores[(n0, n1)] = m, s
    return names, keypoints, scores, matches, match_scores


def run_refine(image_path: str | Path, input_path: str | Path, output_path: str | Path,
               conf: RefineConfig | None = None, overwrite: bool = False) -> Path:
    """Refine the tracks of ``input_path/features.h5`` + ``matches.h5`` into ``output_path`` (same files,
    plus ``refine.json``: configuration, input identity, statistics, time).

    Cached: nothing is recomputed when ``refine.json`` records the same settings, input tracks and
    images. An interrupted run leaves no half-written file (the files are replaced atomically and
    ``refine.json``, the completion record, is written last). Returns ``output_path``.
    """
    conf = conf or RefineConfig()
    _check(conf)
    image_path, input_path, output_path = Path(image_path), Path(input_path), Path(output_path)
    if not image_path.is_dir():
        raise SemSfmError(f"refine: image folder {image_path} does not exist")
    if input_path.resolve() == output_path.resolve():
        raise SemSfmError("refine: --output_path must differ from --input_path (the input tracks are kept)")
    names, keypoints, scores, matches, match_scores = read_tracks_files(input_path)
    recorded = _recorded_resize_max(input_path) if conf.coarse_to_fine else None
    if recorded is not None and recorded != conf.match_resize_max:
        logger.warning("refine: the matches behind %s were made at resize_max %d, but match_resize_max is %d: the "
                       "scale-aware search assumes the latter (set it to %d)", input_path, recorded,
                       conf.match_resize_max, recorded)
    key = config_hash({"refine": algorithm_dict(conf), "input": _input_signature(input_path),
                       "images": _image_signature(image_path, names)})
    info_path = output_path / "refine.json"
    if not overwrite and info_path.is_file() and (output_path / "features.h5").is_file() \
            and (output_path / "matches.h5").is_file():
        try:
            if json.loads(info_path.read_text()).get("hash") == key:
                logger.info("refine: reusing %s (same configuration, tracks and images)", output_path)
                return output_path
        except (OSError, ValueError):
            pass
    output_path.mkdir(parents=True, exist_ok=True)
    info_path.unlink(missing_ok=True)
    t0 = time.perf_counter()
    extract = feature_extractor(conf)
    missing = [n for n in names if not (image_path / n).is_file()]
    if missing:
        raise SemSfmError(f"refine: {len(missing)} image(s) of the tracks are not in {image_path}: {missing[:3]}")
    res = refine_tracks(names, keypoints, scores, matches, match_scores, conf=conf,
                        extract=lambda i: extract(image_path / names[i]))
    attrs = {"config": algorithm_dict(conf), "refine_hash": key, "source": str(input_path)}
    from .tracks import write_track_files

    write_track_files(output_path / "features.h5", output_path / "matches.h5", res, attrs)
    elapsed = time.perf_counter() - t0
    summary = {"hash": key, "config": to_dict(conf), "input": str(input_path), "stats": res.stats,
               "seconds": round(elapsed, 3)}
    atomic_write_text(info_path, json.dumps(summary, indent=2, sort_keys=True) + "\n")
    s = res.stats
    logger.info("refine: %d observations, %d moved (median %.2f px), %d tracks joined, %d keypoints merged; "
                "mean track length %.2f -> %.2f in %.1fs", s["observations"], s["moved"], s["median_move"],
                s["tracks_joined"], s["keypoints_merged"], s["mean_length_before"], s["mean_length_after"], elapsed)
    return output_path


def read_refine_summary(output_path: str | Path) -> dict:
    p = Path(output_path) / "refine.json"
    if not p.is_file():
        raise SemSfmError(f"refine: {p} does not exist (run `sem-sfm refine` first)")
    return json.loads(p.read_text())


def describe(stats: Mapping) -> str:
    """The stage-table line of a refinement."""
    return (f"{stats['moved']} of {stats['observations']} observations moved (median {stats['median_move']:.2f} px, "
            f"{stats['refused']} refused), {stats['tracks_joined']} tracks joined, {stats['keypoints_merged']} "
            f"keypoints merged, mean length {stats['mean_length_before']:.2f} -> {stats['mean_length_after']:.2f}")


# ----------------------------------------------------------------------------- second round, after mapping


def _model_observations(rec):
    """Observations of a pycolmap model: arrays image id, point2D index, point3D id, xy (pixel centres),
    reprojection error (pixels)."""
    img_ids, p2d, p3d, xy, err = [], [], [], [], []
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        cam = rec.camera(im.camera_id)
        pts = im.points2D
        idx = [k for k, p in enumerate(pts) if p.has_point3D()]
        if not idx:
            continue
        pid = np.array([pts[k].point3D_id for k in idx], np.int64)
        obs = np.array([pts[k].xy for k in idx], np.float64) - 0.5  # COLMAP's corner origin -> pixel centres
        X = np.array([rec.point3D(int(p)).xyz for p in pid], np.float64)
        Xc = (im.cam_from_world().matrix() @ np.c_[X, np.ones(len(X))].T).T
        proj = np.asarray(cam.img_from_cam(Xc, check_cheirality=False), np.float64) - 0.5
        img_ids.append(np.full(len(idx), iid, np.int64))
        p2d.append(np.array(idx, np.int64))
        p3d.append(pid)
        xy.append(obs)
        err.append(np.linalg.norm(proj - obs, axis=1))
    if not img_ids:
        return (np.zeros(0, np.int64),) * 3 + (np.zeros((0, 2)), np.zeros(0))
    return (np.concatenate(img_ids), np.concatenate(p2d), np.concatenate(p3d), np.concatenate(xy),
            np.concatenate(err))


def nearest_candidates(cand_point: np.ndarray, cand_img: np.ndarray, ref_img: np.ndarray, centres: np.ndarray,
                       room: np.ndarray) -> np.ndarray:
    """Track completion's bound: of the candidate views ``cand_img (M,)`` of points ``cand_point (M,)``, the
    indices (ascending) of those kept, at most ``room[p]`` per point ``p``: the views whose camera centres
    (``centres (images, 3)``) are nearest the point's reference view ``ref_img[p]`` (ties: lower image index)."""
    dist = np.linalg.norm(centres[cand_img] - centres[ref_img[cand_point]], axis=1)
    order = np.lexsort((cand_img, dist, cand_point))  # by point, then distance, then image
    sorted_point = cand_point[order]
    rank = np.arange(len(order)) - np.searchsorted(sorted_point, sorted_point, side="left")
    return np.sort(order[rank < room[sorted_point]])


def _complete_tracks(rec, fmaps: Mapping[int, DenseMap], dense_index: Mapping[int, int], conf: RefineConfig) -> int:
    """Track completion: every 3D point is looked for in the registered images that do not observe it
    and into which it projects (in front of the camera, inside the image): its reference patch (warped)
    is searched for within ``search_radius`` 2 of the projection, and an observation is added where the
    peak correlation is at least ``complete_min_ncc`` and within ``complete_max_distance`` pixels of the
    projection; a point gets new views only up to ``complete_max_track_length`` in all, the views whose camera
    centres are nearest its reference view's first. Returns the number of observations added (the caller adjusts
    and filters again)."""
    import pycolmap

    img_ids, p2d, p3d, xy, err = _model_observations(rec)
    if not len(img_ids):
        return 0
    pids, track = np.unique(p3d, return_inverse=True)
    ref = _first_per(track, -err)
    X = np.array([rec.point3D(int(p)).xyz for p in pids], np.float64)
    n_img = max(dense_index.values()) + 1
    dense_ids = np.array(sorted(dense_index), np.int64)
    obs_dense = np.array([dense_index[int(i)] for i in dense_ids], np.int64)[np.searchsorted(dense_ids, img_ids)]
    seen = np.zeros((len(pids), n_img), bool)
    seen[track, obs_dense] = True
    margin = conf.patch_radius * conf.patch_step + 3.0
    cand_t, cand_img, cand_xy = [], [], []
    projections = {}  # dense image index -> (projections of every point (P, 2), in front and inside)
    for iid, k in dense_index.items():
        im = rec.image(int(iid))
        cam = rec.camera(im.camera_id)
        Xc = (im.cam_from_world().matrix() @ np.c_[X, np.ones(len(X))].T).T
        front = Xc[:, 2] > 1e-6
        proj = np.full((len(X), 2), -1e9)
        if front.any():
            proj[front] = np.asarray(cam.img_from_cam(Xc[front], check_cheirality=False), np.float64) - 0.5
        w, h = fmaps[k].size
        inside = front & (proj[:, 0] >= margin) & (proj[:, 1] >= margin) & (proj[:, 0] <= w - 1 - margin) \
            & (proj[:, 1] <= h - 1 - margin)
        projections[k] = (proj, inside)
        t = np.flatnonzero(inside & ~seen[:, k])
        cand_t.append(t)
        cand_img.append(np.full(len(t), k, np.int64))
        cand_xy.append(proj[t])
    ct, ci, cxy = np.concatenate(cand_t), np.concatenate(cand_img), np.concatenate(cand_xy)
    if conf.complete_max_track_length and len(ct):
        centres = np.zeros((n_img, 3))
        for iid, k in dense_index.items():
            centres[k] = rec.image(int(iid)).projection_center()
        keep = nearest_candidates(ct, ci, obs_dense[ref], centres,
                                  np.maximum(conf.complete_max_track_length - seen.sum(1), 0))
        ct, ci, cxy = ct[keep], ci[keep], cxy[keep]
    if not len(ct):
        return 0
    jobs_ref = ref[ct]
    # patch warps from the model: the projections of the points near the reference into both images
    affine = np.tile(np.eye(2), (len(ct), 1, 1))
    if conf.warp:
        ri = obs_dense[jobs_ref]
        key = ri * n_img + ci
        for kk in np.unique(key).tolist():
            sel = np.flatnonzero(key == kk)
            r, k = divmod(kk, n_img)
            both = projections[r][1] & projections[k][1]
            affine[sel] = local_affines(projections[r][0][both], projections[k][0][both], xy[jobs_ref[sel]])
    small = replace(conf, search_radius=2, max_move=max(conf.complete_max_distance, 0.01), coarse_to_fine=False)
    new_xy, ok, ncc = search(fmaps, obs_dense[jobs_ref], xy[jobs_ref], ci, cxy, small, affine)
    ok &= (ncc >= conf.complete_min_ncc) & (np.linalg.norm(new_xy - cxy, axis=1) <= conf.complete_max_distance)
    inv = {k: int(i) for i, k in dense_index.items()}
    for j in np.flatnonzero(ok).tolist():
        iid = inv[int(ci[j])]
        pts = rec.image(iid).points2D
        pts.append(pycolmap.Point2D(new_xy[j] + 0.5))
        rec.add_observation(int(pids[ct[j]]), pycolmap.TrackElement(iid, len(pts) - 1))
    return int(ok.sum())


def refine_model(model_path: str | Path, image_path: str | Path, output_path: str | Path,
                 conf: RefineConfig | None = None, overwrite: bool = False, max_reproj_error: float = 4.0,
                 min_tri_angle: float = 1.5) -> Path:
    """The second round: refine the observations of every 3D point of a model against a reference view
    (its observation with the smallest reprojection error), then bundle-adjust points, poses and
    intrinsics with pycolmap (the points are re-estimated from the refined observations) and filter
    observations beyond ``max_reproj_error`` pixels or points under ``min_tri_angle`` degrees, as
    COLMAP's mapper does. Writes ``output_path/sparse/0`` (binary and text) and
    ``output_path/config.json`` (settings, statistics, time; the cache record). Returns ``output_path``.
    """
    import copy
    import shutil

    import pycolmap

    from .evaluate import find_model_dir

    conf = conf or RefineConfig()
    _check(conf)
    model_dir = find_model_dir(model_path)
    image_path, output_path = Path(image_path), Path(output_path)
    sparse = output_path / "sparse" / "0"
    record = output_path / "config.json"
    src = {n: (model_dir / n).stat().st_size for n in sorted(p.name for p in model_dir.iterdir() if p.is_file())}
    model_conf = replace(conf, min_isotropy=0.0)  # the ridge test: before mapping only (RefineConfig.min_isotropy)
    key = config_hash({"refine": algorithm_dict(model_conf), "model": src, "max_reproj_error": max_reproj_error,
                       "min_tri_angle": min_tri_angle})
    if not overwrite and record.is_file() and sparse.is_dir():
        try:
            if json.loads(record.read_text()).get("hash") == key:
                logger.info("refine: reusing %s (same model and configuration)", output_path)
                return output_path
        except (OSError, ValueError):
            pass
    record.unlink(missing_ok=True)
    t0 = time.perf_counter()
    rec = pycolmap.Reconstruction(str(model_dir))
    rec.update_point_3d_errors()  # (a model written without them reads as error 0)
    before = {"points": int(rec.num_points3D()), "observations": int(rec.compute_num_observations()),
              "mean_reprojection_error": float(rec.compute_mean_reprojection_error())}
    uimg = np.array(sorted(rec.reg_image_ids()), np.int64)  # every registered image (track completion too)
    dense_index = {int(i): k for k, i in enumerate(uimg.tolist())}
    extract = feature_extractor(conf)
    fmaps = {k: extract(image_path / rec.image(int(i)).name) for k, i in enumerate(uimg.tolist())}
    features_seconds = time.perf_counter() - t0
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = conf.ba_refine_focal
    opts.refine_extra_params = conf.ba_refine_extra
    refine_pp, pp_reason = _principal_point_choice(rec, conf)
    opts.refine_principal_point = refine_pp
    original = copy.deepcopy(rec) if refine_pp else None

    def adjust() -> int:
        pycolmap.bundle_adjustment(rec, opts)
        n_filtered = pycolmap.ObservationManager(rec).filter_all_points3D(max_reproj_error, min_tri_angle)
        # refined observations agree to a tenth of a pixel: what stays far from its point is a wrong match that
        # COLMAP's 4 px kept. Drop it and adjust again (conf.model_max_error; 0 = off)
        for _ in range(conf.model_filter_rounds if conf.model_max_error > 0 else 0):
            e = _model_observations(rec)[4]
            limit = max(conf.model_max_error, conf.model_error_factor * float(np.median(e)) if len(e) else 0.0)
            n = pycolmap.ObservationManager(rec).filter_all_points3D(limit, min_tri_angle)
            n_filtered += n
            if not n:
                break
            pycolmap.bundle_adjustment(rec, opts)
        return n_filtered

    def one_round() -> dict:
        """Refine every observation against its point's best-fitting one, adjust, filter, complete."""
        t_start = time.perf_counter()
        img_ids, p2d, p3d, xy, err = _model_observations(rec)
        obs_img = np.searchsorted(uimg, img_ids).astype(np.int64)
        _, track = np.unique(p3d, return_inverse=True)
        ref = _first_per(track, -err)  # the best-fitting observation of each point
        ref_obs = ref[track]
        jobs = np.flatnonzero(ref_obs != np.arange(len(obs_img)))
        affine = job_affines(obs_img, xy, track, ref_obs[jobs], jobs, dist_scale=search_scales(fmaps, conf)) \
            if conf.warp else None
        new_xy, ok, _ncc = search(fmaps, obs_img[ref_obs[jobs]], xy[ref_obs[jobs]], obs_img[jobs], xy[jobs],
                                  model_conf, affine)
        moved = np.linalg.norm(new_xy - xy[jobs], axis=1)
        for j in np.flatnonzero(ok).tolist():  # write the moves back into the model
            o = jobs[j]
            rec.image(int(img_ids[o])).points2D[int(p2d[o])].xy = new_xy[j] + 0.5
        t_search = time.perf_counter()
        filtered = adjust()
        t_adjust = time.perf_counter()
        added = 0
        if conf.complete:
            added = _complete_tracks(rec, fmaps, dense_index, model_conf)
            if added:
                filtered += adjust()
        # wall seconds of its parts: the search, the first adjustment (with its filter rounds), the completion
        # with its adjustment
        seconds = {"search": round(t_search - t_start, 3), "adjust": round(t_adjust - t_search, 3),
                   "complete": round(time.perf_counter() - t_adjust, 3)}
        return {"searches": int(len(jobs)), "moved": int(ok.sum()), "seconds": seconds,
                "median_move": round(float(np.median(moved[ok])), 4) if ok.any() else 0.0,
                "observations_added": int(added), "observations_filtered": int(filtered),
                "mean_reprojection_error": float(rec.compute_mean_reprojection_error())}

    # up to conf.model_rounds rounds on the same dense features: each starts from the previous round's adjusted
    # model, whose better poses and points choose better reference observations and completions. A later round is
    # kept only when it lowers the model's mean reprojection error (what bundle adjustment minimises); otherwise
    # the previous round's model stays and the rounds end
    def all_rounds() -> list:
        nonlocal rec
        rounds = [one_round()]
        while len(rounds) < conf.model_rounds:
            previous = copy.deepcopy(rec)
            r = one_round()
            r["kept"] = r["mean_reprojection_error"] < rounds[-1]["mean_reprojection_error"]
            rounds.append(r)
            if not r["kept"]:
                rec = previous
                break
        return rounds

    rounds = all_rounds()
    principal_point = {"refined": refine_pp, "why": pp_reason}
    if refine_pp:
        offsets = _principal_point_offsets(rec)
        principal_point["offsets"] = {str(c): [round(v, 3) for v in o] for c, o in offsets.items()}
        far = {c: o for c, o in offsets.items() if max(abs(o[0]), abs(o[1])) > conf.principal_point_max_offset
               * max(rec.camera(c).width, rec.camera(c).height)}
        if far:  # diverged: the round again from the mapped model, with the principal point fixed
            logger.warning("refine: the principal point of camera(s) %s moved %s px from the image centre, more than "
                           "%.0f %% of the image: diverged; the model round runs again with it fixed",
                           ", ".join(map(str, far)), ", ".join(f"{o[0]:.0f}/{o[1]:.0f}" for o in far.values()),
                           100 * conf.principal_point_max_offset)
            rec = original
            opts.refine_principal_point = False
            rounds = all_rounds()
            principal_point.update(refined=False, why="diverged: " + pp_reason)
    tmp = output_path / ".sparse.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "0").mkdir(parents=True)
    rec.write_binary(str(tmp / "0"))
    rec.write_text(str(tmp / "0"))
    if (output_path / "sparse").exists():
        shutil.rmtree(output_path / "sparse")
    tmp.rename(output_path / "sparse")
    elapsed = time.perf_counter() - t0
    stats = {
        "before": before,
        "after": {"points": int(rec.num_points3D()), "observations": int(rec.compute_num_observations()),
                  "mean_reprojection_error": float(rec.compute_mean_reprojection_error())},
        # the first round's searches and moves (later rounds move the same observations by less: see "rounds")
        "searches": rounds[0]["searches"], "moved": rounds[0]["moved"], "median_move": rounds[0]["median_move"],
        "observations_added": sum(r["observations_added"] for r in rounds),
        "observations_filtered": sum(r["observations_filtered"] for r in rounds), "seconds": round(elapsed, 3),
        "features_seconds": round(features_seconds, 3),  # reading the model and every image's dense features, once
        "rounds": rounds,
        "principal_point": principal_point,
    }
    num_images = None
    for cand in (model_dir.parent.parent / "config.json",):
        try:
            num_images = json.loads(cand.read_text()).get("num_images")
        except (OSError, ValueError):
            pass
    payload = {"hash": key, "config": to_dict(conf), "model": str(model_dir), "stats": stats,
               **({"num_images": num_images} if isinstance(num_images, int) else {})}
    atomic_write_text(record, json.dumps(payload, indent=2, sort_keys=True) + "\n")
    logger.info("refine (model): %d of %d observations moved (median %.2f px), reprojection error %.3f -> %.3f px, "
                "%d observations filtered, %s, in %.1fs", stats["moved"], stats["searches"], stats["median_move"],
                before["mean_reprojection_error"], stats["after"]["mean_reprojection_error"],
                stats["observations_filtered"], describe_rounds(stats), elapsed)
    return output_path


def _principal_point_choice(rec, conf: RefineConfig) -> tuple[bool, str]:
    """Whether the model round refines the principal point (``conf.ba_refine_principal_point``), and why."""
    if conf.ba_refine_principal_point != "auto":
        return conf.ba_refine_principal_point == "on", conf.ba_refine_principal_point
    per_camera: dict[int, int] = {}
    for i in rec.reg_image_ids():
        c = rec.image(i).camera_id
        per_camera[c] = per_camera.get(c, 0) + 1
    fewest = min(per_camera.values()) if per_camera else 0
    ok = fewest >= conf.principal_point_min_images
    return ok, (f"auto: every camera has at least {conf.principal_point_min_images} images" if ok else
                f"auto: a camera with {fewest} image(s), fewer than {conf.principal_point_min_images}")


def _principal_point_offsets(rec) -> dict[int, tuple[float, float]]:
    """Per camera of the model, its principal point minus the image centre (pixels, x and y)."""
    out = {}
    for c, cam in rec.cameras.items():
        # (COLMAP's pixel-corner origin: the centre is (W / 2, H / 2))
        out[int(c)] = (float(cam.principal_point_x) - cam.width / 2.0, float(cam.principal_point_y) - cam.height / 2.0)
    return out


def describe_rounds(stats: dict) -> str:
    """'2 of 3 rounds kept' for the statistics of :func:`refine_model` (older records: '1 round')."""
    rounds = stats.get("rounds") or [{}]
    kept = sum(1 for r in rounds if r.get("kept", True))
    return f"{kept} round{'s' if kept != 1 else ''} kept" + (f" of {len(rounds)}" if len(rounds) != kept else "")


# ----------------------------------------------------------------------------- command line


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "refine",
        help="multi-view refinement of track observations against a reference view (tracks, or a model)",
        description="Move every observation of each track so that its dense features agree with the track's "
        "reference observation (bounded moves), join and merge keypoints the refinement brings together, and "
        "write refined features.h5 / matches.h5. With --input_path a COLMAP model (sparse/0 or a model folder), "
        "refine its observations and bundle-adjust (the second round after mapping).",
    )
    from .cli_args import add_path_arguments

    add_path_arguments(p, ("image_path", "image folder"), ("input_path", "folder with features.h5 and matches.h5 "
                       "(sem-sfm tracks), or a COLMAP model"), ("output_path", "output folder"))
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="refinement preset")
    p.add_argument("--features", choices=FEATURES, help="dense features: image (gray NCC) | backbone (SEM's fine map)")
    p.add_argument("--search_radius", type=int, help="integer search window, pixels")
    p.add_argument("--max_move", type=float, help="longest move accepted, pixels")
    p.add_argument("--min_ncc", type=float, help="peak correlation a move needs")
    p.add_argument("--join_radius", type=float, help="join tracks with keypoints this close in a shared image (0 = never)")
    p.add_argument("--merge_radius", type=float, help="merge refined keypoints of one image this close")
    p.add_argument("--coarse_to_fine", action=argparse.BooleanOptionalAction, default=None,
                   help="scale-aware search in images larger than the one SEM matched (default on)")
    p.add_argument("--match_resize_max", type=int,
                   help="longest side of the images SEM matched (MatchConfig.resize_max, default 640)")
    p.add_argument("--overwrite", action="store_true", help="recompute even if cached")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    from .evaluate import find_model_dir

    over = {k: getattr(args, k) for k in ("features", "search_radius", "max_move", "min_ncc", "join_radius",
                                          "merge_radius", "coarse_to_fine", "match_resize_max")
            if getattr(args, k) is not None}
    conf = PRESETS.get_conf(args.preset, over)
    inp = Path(args.input_path)
    if not (inp / "features.h5").is_file():
        try:
            model = find_model_dir(inp)
        except SemSfmError:
            raise SemSfmError(f"refine: {inp} holds neither features.h5 / matches.h5 nor a COLMAP model") from None
        out = refine_model(model, args.image_path, args.output_path, conf, overwrite=args.overwrite)
        st = json.loads((out / "config.json").read_text())["stats"]
        print(f"{st['moved']} of {st['searches']} observations moved (median {st['median_move']:.2f} px); "
              f"reprojection error {st['before']['mean_reprojection_error']:.3f} -> "
              f"{st['after']['mean_reprojection_error']:.3f} px; {st['observations_filtered']} observations filtered; "
              f"{describe_rounds(st)}")
        print(f"wrote {out / 'sparse' / '0'}")
        return 0
    out = run_refine(args.image_path, inp, args.output_path, conf, overwrite=args.overwrite)
    info = read_refine_summary(out)
    print(describe(info["stats"]) + f" in {info['seconds']:.1f}s")
    print(f"wrote {out / 'features.h5'} and {out / 'matches.h5'}")
    return 0

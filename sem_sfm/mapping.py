"""Geometric verification and mapping of a COLMAP database (pycolmap 4.2).

Two stages, each a function over paths with a thin CLI:

- :func:`verify` runs COLMAP's two-view geometric verification (RANSAC on E / F / H) on the
  matched pairs of a database, all of them or those of a pairs file, and writes the inlier
  matches (``two_view_geometries``) into the database. Pairs already verified are kept (so an
  interrupted run resumes); a different configuration than the one recorded re-verifies all.
  The configuration is recorded in ``<database>.verify.json`` beside the database.
- :func:`run_mapping` reconstructs with pycolmap's incremental mapper (``mapper="incremental"``),
  GLOMAP's global mapper (``mapper="global"``) or COLMAP's hierarchical mapper (``mapper="hierarchical"``:
  the scene graph is cut into clusters of at most ``hierarchical_leaf_max_num_images`` images, grown to overlap, the
  clusters are mapped in parallel by the incremental mapper, then merged where they share images; for large
  scenes, whose incremental mapping grows faster than linearly in time). Every model is kept under
  ``output_path/models/<i>`` (binary); the largest (most registered images, then most points)
  is copied to ``output_path/sparse/0`` in binary AND text. Around COLMAP's mappers: the distortion fallback, the
  pair re-check (:func:`_recheck_pairs`), for scenes of ``skeleton_min_images`` or more the skeleton check
  (:func:`_skeleton_check`, repeated structure) and, on the kept model, the support record (:func:`model_support`). ``config.json`` (configuration,
  inputs, a summary of the models) and ``timings.json`` (seconds per stage) are written in
  ``output_path``. A finished output with the same configuration and unchanged database is
  returned as is; any other non-empty output is refused unless ``overwrite``.

CLI: ``sem-sfm verify --database_path DB [--pairs_path P]`` and
``sem-sfm map --database_path DB --image_path DIR --output_path OUT [--mapper global|hierarchical]``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import sqlite3
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping, Sequence

import numpy as np

from .config import Presets, config_hash, from_dict, to_dict, write_config_json
from .errors import NothingReconstructed, SemSfmError
from .geometry import epipolar_distances, known_pose_geometry, undistorted_pixels
from .images import ImageScan, scan_for

logger = logging.getLogger(__name__)

MAPPERS = ("incremental", "global", "hierarchical")
#: MapConfig.mapper values: a mapper, or "auto" (:func:`choose_mapper`: by the number of images)
MAPPER_CHOICES = (*MAPPERS, "auto")


@dataclass(frozen=True)
class VerifyConfig:
    """Two-view geometric verification (COLMAP's ``TwoViewGeometryOptions``, 4.2 defaults)."""

    min_num_inliers: int = 15  # a pair with fewer RANSAC inliers is not verified
    max_error: float = 4.0  # RANSAC inlier threshold, pixels (epipolar / homography error)
    confidence: float = 0.999  # RANSAC confidence that stops the sampling
    min_inlier_ratio: float = 0.25  # RANSAC: the lowest inlier ratio sampling is sized for
    max_num_trials: int = 10000  # RANSAC: at most this many samples per model
    min_num_trials: int = 100  # RANSAC: at least this many samples per model
    min_E_F_inlier_ratio: float = 0.95  # E inliers / F inliers above this: calibrated pair
    max_H_inlier_ratio: float = 0.8  # H inliers / E (or F) inliers above this: planar/panoramic
    detect_watermark: bool = True  # reject pairs whose inliers form a translation near the border
    multiple_models: bool = False  # estimate several geometries per pair (e.g. moving objects)
    random_seed: int = -1  # RANSAC seed; -1 = random (non-deterministic)
    num_threads: int = -1  # worker threads; -1 = all cores
    # size each pair's RANSAC sampling for the lowest inlier ratio at which that pair can still pass,
    # max(min_inlier_ratio, min_num_inliers / its number of matches): a pair of N matches is only verified with at
    # least min_num_inliers inliers, so samples drawn for lower ratios cannot change its outcome (the RANSAC of a
    # passing pair stops on its own inlier ratio as before). What it saves: pairs that end below min_num_inliers
    # with an inlier ratio too low for RANSAC's early stop ran to max_num_trials; SEM's dense matches give such
    # pairs ~100-200 matches each, where SIFT's ratio test leaves a handful (measured on the demo: 72 such pairs
    # were 88 % of the verification time; the same 48 pairs verified with the same inliers, see
    # pipelines/bench_model.py --profile --verify_database). Pairs are then verified by pycolmap's
    # estimate_two_view_geometry on num_threads Python threads (the same estimator as geometric_verification).
    size_trials_per_pair: bool = True


@dataclass(frozen=True)
class MapConfig:
    """Sparse mapping with pycolmap: incremental (COLMAP), global (GLOMAP) or hierarchical (COLMAP's clusters).

    The ``incremental:`` settings also apply to ``hierarchical``, whose clusters are each mapped by the incremental
    mapper (so are the distortion fallback and the pair re-check, over the merged model: see :func:`_map`).
    """

    mapper: str = "incremental"  # incremental | global | hierarchical | auto (choose_mapper: by the number of images)
    # auto: the incremental mapper up to this many images of the database, the hierarchical mapper above.
    # Incremental mapping's time grows faster than linearly with the images (every registration is followed by
    # bundle adjustments over a model that keeps growing), while one model of the whole scene, with no merge, is the
    # most accurate. Measured on the scale benchmark's 200-image street (SEM's verified retrieval pairs, session 12):
    # the incremental mapper took 328 s and got every view right (centre error max 0.17 m), the hierarchical one took
    # 331 s and its merge of clusters turned one half of the street by 17 degrees at views 128|129. Up to 200
    # images the clusters buy nothing; the limit is a judgement above that (COLMAP and hloc map incrementally at
    # every size), not a measured break-even point.
    auto_incremental_max_images: int = 1000
    min_num_matches: int = 15  # pairs with fewer verified inliers are ignored by the mapper
    multiple_models: bool = True  # start a new model when registration stops (keeps them all)
    min_model_size: int = 10  # incremental: once one model exists, smaller further models are dropped
    global_min_model_size: int = 3  # global: every model with fewer images is dropped (GLOMAP's 3)
    num_threads: int = -1  # worker threads; -1 = all cores
    random_seed: int = -1  # mapper seed; -1 = random (non-deterministic)
    extract_colors: bool = True  # incremental: colour 3D points from the images in image_path
    init_min_num_inliers: int = 100  # incremental: inliers the initial pair needs
    init_min_tri_angle: float = 16.0  # incremental: triangulation angle of the initial pair (deg)
    abs_pose_min_num_inliers: int = 30  # incremental: 2D-3D inliers to register a new image
    abs_pose_max_error: float = 12.0  # incremental: absolute pose RANSAC threshold (pixels)
    filter_max_reproj_error: float = 4.0  # incremental: drop observations above this (pixels)
    ba_refine_focal_length: bool = True  # bundle adjustment refines focal lengths
    ba_refine_principal_point: bool = False  # bundle adjustment refines principal points
    ba_refine_extra_params: bool = True  # bundle adjustment refines distortion parameters
    # incremental: when a model ends with a distortion parameter beyond COLMAP's bogus limit
    # (|k| > mapper.max_extra_param = 1, after which COLMAP refuses to register more images into
    # that camera), map again with the distortion fixed at the database's value (0 for the
    # cameras sem-sfm writes) and keep the run whose largest model registers more images (a tie:
    # the run without the bogus camera; with several cameras, a third run fixes only the diverged ones and competes
    # too: see _incremental_with_fallback). Distortion is barely observable when the matched points
    # cluster near the image centre (a small object on a plain background), and noisy matches
    # then drive k to -1 or -2 (see _distortion_diverged).
    distortion_fallback: bool = True
    # incremental: re-check every verified pair against the model and map again without the pairs it contradicts,
    # up to this many times (0 = off). A pair contradicts the model when fewer than recheck_min_ratio of its
    # verified inliers lie within recheck_max_error pixels of the epipolar lines of the model's poses (pairs with
    # an image the model did not register are kept). Wrong pairs that pass two-view verification (a symmetric
    # object seen from opposite sides, repeated structure) pull images into wrong poses; most other pairs then
    # disagree with them. A round replaces the previous result unless its largest model registers fewer
    # images, which ends the rounds; they also end when a set of pairs repeats. The database itself is
    # never changed (rounds map a scratch copy of it: one more mapping and one database copy per round).
    # See _recheck_pairs.
    recheck_rounds: int = 3
    recheck_max_error: float = 4.0  # pixels, symmetric epipolar distance: COLMAP's verification threshold
    recheck_min_ratio: float = 0.5  # share of a pair's inliers the model must explain: a majority
    # after mapping, every verified pair is looked up in the kept model (pair_support): a pair with at least
    # unexplained_min_inliers inliers of which at most unexplained_max_share are observations of one 3D point
    # (the model placed its two images where their matches do not meet) is reported in config.json
    # ("support") and warned about, not acted upon. Repeated structure shows this way: identical facades or
    # textures give pairs whose matches agree with the epipolar geometry (the re-check cannot see them) but
    # not with the scene, and an image placed at the copy it matched leaves its true neighbours' pairs
    # unexplained (README, "Large scenes")
    unexplained_min_inliers: int = 100
    unexplained_max_share: float = 0.1
    # incremental and hierarchical, databases of at least skeleton_min_images images (0 = never): map a skeleton
    # first, every pair that is among the skeleton_neighbours strongest (most inliers) of both its images, plus a
    # maximum spanning forest by inliers so that it stays connected; then check every other verified pair against
    # the skeleton's model (skeleton_check: the model's 3D points seen by one image projected into the other, within
    # recheck_max_error pixels of the keypoint matched, for at least recheck_min_ratio of the inliers so seen), and
    # map the database without the pairs it contradicts (the distortion fallback and the re-check as usual). An
    # image's strongest pairs are its nearest views; a copy of what it sees (repeated structure: identical facades)
    # is matched as well as they are in two views (COLMAP's verification and the re-check accept it) but lands on
    # the wrong 3D points in a model built without it. On the scale benchmark's street at 100 images
    # (README, "Large scenes") it turned a folded model into a right one. Two mappings instead of one
    skeleton_min_images: int = 41
    skeleton_neighbours: int = 5
    max_runtime_seconds: int = -1  # incremental: stop after this many seconds; -1 = no limit
    # hierarchical (COLMAP's SceneClusteringOptions, with its names): the scene graph (each image's
    # hierarchical_num_image_matches strongest verified pairs) is cut in two, recursively, until no cluster has more
    # than hierarchical_leaf_max_num_images images; each cluster is then grown by up to hierarchical_image_overlap
    # images of its neighbours, on which the merge aligns the clusters' models. COLMAP's defaults are 500 and 50
    # (for photo collections of thousands); sem-sfm's are 100 images, which the incremental mapper maps in a few
    # minutes on 2 cores (190 s on the scale benchmark's street, session 11), and a quarter of it, the images two
    # clusters' models are aligned on (COLMAP's share, 10 %, would leave 10).
    hierarchical_leaf_max_num_images: int = 100
    hierarchical_image_overlap: int = 25
    hierarchical_num_image_matches: int = 20
    # hierarchical: clusters mapped at the same time (threads split among them); -1 = COLMAP's choice,
    # min(8, clusters, cores)
    hierarchical_num_workers: int = -1


MAP_PRESETS = Presets(
    MapConfig,
    {
        "default": {},  # COLMAP's incremental mapper with its defaults
        "global": {"mapper": "global"},  # GLOMAP global SfM
        "hierarchical": {"mapper": "hierarchical"},  # COLMAP's hierarchical mapper: clusters mapped, then merged
        "small": {"min_model_size": 3, "init_min_num_inliers": 50},  # scenes of a few images
        # COLMAP's incremental mapper as it is: without the distortion fallback, the pair re-check and the skeleton
        "colmap": {"distortion_fallback": False, "recheck_rounds": 0, "skeleton_min_images": 0},
    },
)


# ----------------------------------------------------------------------------- helpers


@contextmanager
def open_database(database_path: str | Path) -> Iterator[Any]:
    """Open an EXISTING COLMAP database (pycolmap would silently create a missing one)."""
    import pycolmap

    path = Path(database_path)
    if not path.exists():
        raise SemSfmError(f"database {path} does not exist")
    if not path.is_file():
        raise SemSfmError(f"database path {path} is not a file")
    try:
        db = pycolmap.Database.open(str(path))
        db.num_images()  # fails here on a file that is not a COLMAP database
    except Exception as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise SemSfmError(f"cannot open COLMAP database {path}: {msg}") from None
    try:
        yield db
    finally:
        db.close()


def database_fingerprint(path: str | Path) -> str:
    """Hash of what mapping reads from a COLMAP database: images, cameras, keypoint counts and
    the verified inlier matches. (The file's mtime is useless: opening it with pycolmap writes.)
    """
    import hashlib
    import sqlite3

    path = Path(path)
    h = hashlib.sha1()
    try:
        con = sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)
        try:
            for sql in (
                "SELECT image_id, name, camera_id FROM images ORDER BY image_id",
                "SELECT * FROM cameras ORDER BY camera_id",
                "SELECT image_id, rows FROM keypoints ORDER BY image_id",
                "SELECT pair_id, rows, config, data FROM two_view_geometries ORDER BY pair_id",
            ):
                for row in con.execute(sql):
                    for v in row:
                        h.update(v if isinstance(v, bytes) else repr(v).encode())
                h.update(b"|")
        finally:
            con.close()
    except sqlite3.Error as e:
        raise SemSfmError(f"cannot read COLMAP database {path}: {e}") from None
    return h.hexdigest()[:16]


def two_view_geometry_options(conf: VerifyConfig):
    """``pycolmap.TwoViewGeometryOptions`` of a :class:`VerifyConfig`."""
    import pycolmap

    o = pycolmap.TwoViewGeometryOptions()
    o.min_num_inliers = conf.min_num_inliers
    o.min_E_F_inlier_ratio = conf.min_E_F_inlier_ratio
    o.max_H_inlier_ratio = conf.max_H_inlier_ratio
    o.detect_watermark = conf.detect_watermark
    o.multiple_models = conf.multiple_models
    o.ransac.max_error = conf.max_error
    o.ransac.confidence = conf.confidence
    o.ransac.min_inlier_ratio = conf.min_inlier_ratio
    o.ransac.max_num_trials = conf.max_num_trials
    o.ransac.min_num_trials = conf.min_num_trials
    o.ransac.random_seed = conf.random_seed
    return o


def verify_record_path(database_path: str | Path) -> Path:
    """Where :func:`verify` records its configuration: ``<database>.verify.json``."""
    p = Path(database_path)
    return p.with_name(p.name + ".verify.json")


def _write_pycolmap_pairs(pairs: list[tuple[str, str]], path: Path) -> None:
    lines = []
    for a, b in pairs:
        for n in (a, b):
            if any(c.isspace() for c in n):
                raise SemSfmError(f"image name {n!r} contains white space, which COLMAP's pairs "
                                  f"files cannot hold")
        lines.append(f"{a} {b}\n")
    path.write_text("".join(lines), encoding="utf-8")


# ----------------------------------------------------------------------------- verify


def _pair_options(conf: VerifyConfig | None, opts, num_matches: int):
    """``opts``, or with :attr:`VerifyConfig.size_trials_per_pair` the options sized for a pair of ``num_matches``."""
    if conf is None or not conf.size_trials_per_pair or num_matches <= 0:
        return opts
    ratio = max(conf.min_inlier_ratio, conf.min_num_inliers / num_matches)
    if ratio <= conf.min_inlier_ratio:
        return opts
    return two_view_geometry_options(dataclasses.replace(conf, min_inlier_ratio=min(1.0, ratio)))


def _verify_pairs_python(database_path: Path, pairs: list[tuple[str, str]] | None, opts,
                         conf: VerifyConfig | None = None, num_threads: int = 1) -> int:
    """Verify the listed pairs (None: every matched pair) with ``pycolmap.estimate_two_view_geometry``; returns
    pairs written.

    What ``pycolmap.verify_matches`` does, without its pairs file (which cannot hold names with
    white space): pairs without matches and pairs already verified are left alone; each result
    is committed as it is written, so an interrupted run keeps what it verified. ``conf``: per-pair
    options (:func:`_pair_options`); ``num_threads`` > 1: pairs estimated on that many threads (pycolmap
    releases the GIL), read and written in order by this thread.
    """
    import numpy as np
    import pycolmap
    from tqdm import tqdm

    n = 0
    with open_database(database_path) as db:
        images = {im.name: im for im in db.read_all_images()}
        by_id = {int(im.image_id): im for im in images.values()}
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        keypoints: dict[int, np.ndarray] = {}
        if pairs is None:  # every matched pair (ids only: read_all_matches would load every match at once)
            con = sqlite3.connect(f"file:{Path(database_path).resolve()}?mode=ro", uri=True)
            try:
                pair_ids = [r[0] for r in con.execute("SELECT pair_id FROM matches WHERE rows > 0")]
            finally:
                con.close()
            ids = sorted(pycolmap.pair_id_to_image_pair(int(p)) for p in pair_ids)
        else:
            ids = [(int(images[a].image_id), int(images[b].image_id)) for a, b in pairs]

        def kp(image_id: int) -> np.ndarray:
            if image_id not in keypoints:
                keypoints[image_id] = np.asarray(db.read_keypoints(image_id))[:, :2].astype(np.float64)
            return keypoints[image_id]

        def estimate(job):
            i, j, m = job
            ia, ib = by_id[i], by_id[j]
            return pycolmap.estimate_two_view_geometry(cams[ia.camera_id], kp(i), cams[ib.camera_id], kp(j), m,
                                                       _pair_options(conf, opts, len(m)))

        def jobs():
            for i, j in ids:
                if not db.exists_matches(i, j) or db.exists_two_view_geometry(i, j):
                    continue
                kp(i), kp(j)  # read here, in this thread
                yield i, j, np.ascontiguousarray(np.asarray(db.read_matches(i, j), dtype=np.uint32).reshape(-1, 2))

        bar = tqdm(total=len(ids), desc="verify", unit="pair", disable=len(ids) < 50)
        if num_threads <= 1:
            results = ((job, estimate(job)) for job in jobs())
        else:
            from concurrent.futures import ThreadPoolExecutor

            pool = ThreadPoolExecutor(num_threads)
            window: list = []

            def ordered():
                for job in jobs():  # at most 4 pairs per thread in flight: bounded memory
                    window.append((job, pool.submit(estimate, job)))
                    if len(window) >= 4 * num_threads:
                        j0, fut = window.pop(0)
                        yield j0, fut.result()
                while window:
                    j0, fut = window.pop(0)
                    yield j0, fut.result()

            results = ordered()
        try:
            for (i, j, _), tvg in results:
                db.write_two_view_geometry(i, j, tvg)
                n += 1
                bar.update(1)
        finally:
            bar.close()
            if num_threads > 1:
                pool.shutdown(wait=True, cancel_futures=True)
    return n


def _count_verified(database_path: Path, min_num_inliers: int) -> tuple[int, int]:
    """(pairs with at least ``min_num_inliers`` inliers, pairs with a two-view geometry row)."""
    import sqlite3

    con = sqlite3.connect(f"file:{Path(database_path).resolve()}?mode=ro", uri=True)
    try:
        n_ok = con.execute("SELECT COUNT(*) FROM two_view_geometries WHERE rows >= ?",
                           (min_num_inliers,)).fetchone()[0]
        n_total = con.execute("SELECT COUNT(*) FROM two_view_geometries").fetchone()[0]
    finally:
        con.close()
    return int(n_ok), int(n_total)


def verify(database_path: str | Path, pairs_path: str | Path | None = None,
           conf: VerifyConfig | None = None, overwrite: bool = False) -> Path:
    """Geometrically verify the matches of ``database_path``; returns the database path.

    Without ``pairs_path`` every matched pair is verified; with it only the pairs listed there
    (``name0 name1`` per line; names must be images of the database). Pairs that already have
    a two-view geometry are kept unless ``overwrite`` or the configuration differs from the
    one recorded by a previous run (then every pair is re-verified).
    """
    import pycolmap

    from .pairs import read_pairs

    conf = conf or VerifyConfig()
    database_path = Path(database_path)
    record = verify_record_path(database_path)
    with open_database(database_path) as db:
        names = {im.name for im in db.read_all_images()}
        if not names:
            raise SemSfmError(f"database {database_path} holds no images")
        num_matched = db.num_matched_image_pairs()
        num_verified = db.num_verified_image_pairs()
        if num_matched == 0:
            raise SemSfmError(f"database {database_path} holds no matches to verify "
                              f"(import or match features first)")
        pairs = None
        if pairs_path is not None:  # checked before anything in the database changes
            pairs = read_pairs(pairs_path, names)
            if not pairs:
                raise SemSfmError(f"pairs file {pairs_path} lists no pairs")
        previous = None
        if record.is_file():
            try:
                previous = json.loads(record.read_text()).get("config")
            except (OSError, ValueError):
                previous = None
        if num_verified and (overwrite or (previous is not None and previous != to_dict(conf))):
            logger.info("re-verifying: clearing %d two-view geometries of %s", num_verified,
                        database_path)
            db.clear_two_view_geometries()
        elif num_verified:
            logger.info("%d pairs already verified in %s: kept", num_verified, database_path)
    t0 = time.perf_counter()
    logger.info("verifying %s pairs of %s", len(pairs) if pairs is not None else num_matched,
                database_path)
    opts = two_view_geometry_options(conf)
    if conf.size_trials_per_pair:  # per-pair RANSAC sizes: pycolmap's batch verifiers take one option set
        threads = conf.num_threads if conf.num_threads > 0 else (os.cpu_count() or 1)
        _verify_pairs_python(database_path, pairs, opts, conf, threads)
    elif pairs is None:
        vopts = pycolmap.GeometricVerifierOptions()
        vopts.num_threads = conf.num_threads
        pycolmap.geometric_verification(str(database_path), verifier_options=vopts,
                                        two_view_geometry_options=opts)
    elif any(c.isspace() for a, b in pairs for c in a + b):
        # COLMAP's pairs-file reader splits names on white space: verify these pairs one by one
        # through the Python API instead (same estimator and options, single-threaded).
        _verify_pairs_python(database_path, pairs, opts)
    else:
        with tempfile.TemporaryDirectory(prefix="sem_sfm_verify_") as tmp:
            plist = Path(tmp) / "pairs.txt"
            _write_pycolmap_pairs(pairs, plist)
            pycolmap.verify_matches(str(database_path), str(plist), opts)
    seconds = time.perf_counter() - t0
    n_ok, n_total = _count_verified(database_path, conf.min_num_inliers)
    logger.info("verification: %d of %d pairs with >= %d inliers (%.1f s)", n_ok, n_total,
                conf.min_num_inliers, seconds)
    write_config_json(record, conf, stage="verify", database_path=str(database_path),
                      pairs_path=str(pairs_path) if pairs_path else None,
                      num_pairs_verified=n_ok, num_pairs_checked=n_total,
                      seconds=round(seconds, 3))
    return database_path


# ----------------------------------------------------------------------------- mapping


def _incremental_options(conf: MapConfig, image_path: Path):
    import pycolmap

    o = pycolmap.IncrementalPipelineOptions()
    o.min_num_matches = conf.min_num_matches
    o.multiple_models = conf.multiple_models
    o.min_model_size = conf.min_model_size
    o.num_threads = conf.num_threads
    o.random_seed = conf.random_seed
    o.extract_colors = conf.extract_colors
    o.ba_refine_focal_length = conf.ba_refine_focal_length
    o.ba_refine_principal_point = conf.ba_refine_principal_point
    o.ba_refine_extra_params = conf.ba_refine_extra_params
    o.max_runtime_seconds = conf.max_runtime_seconds
    o.image_path = str(image_path)
    o.mapper.init_min_num_inliers = conf.init_min_num_inliers
    o.mapper.init_min_tri_angle = conf.init_min_tri_angle
    o.mapper.abs_pose_min_num_inliers = conf.abs_pose_min_num_inliers
    o.mapper.abs_pose_max_error = conf.abs_pose_max_error
    o.mapper.filter_max_reproj_error = conf.filter_max_reproj_error
    return o


def _global_options(conf: MapConfig, image_path: Path):
    import pycolmap

    o = pycolmap.GlobalPipelineOptions()
    o.min_num_matches = conf.min_num_matches
    o.multiple_models = conf.multiple_models
    o.min_model_size = conf.global_min_model_size
    o.num_threads = conf.num_threads
    o.random_seed = conf.random_seed
    o.image_path = str(image_path)
    ba = o.mapper.bundle_adjustment
    ba.refine_focal_length = conf.ba_refine_focal_length
    ba.refine_principal_point = conf.ba_refine_principal_point
    ba.refine_extra_params = conf.ba_refine_extra_params
    return o


def choose_mapper(conf: MapConfig, num_images: int) -> str:
    """The mapper of a scene of ``num_images`` images: ``conf.mapper``, or for ``"auto"`` the incremental mapper up
    to ``conf.auto_incremental_max_images`` images and the hierarchical mapper above (see :class:`MapConfig`)."""
    if conf.mapper != "auto":
        return conf.mapper
    return "incremental" if num_images <= conf.auto_incremental_max_images else "hierarchical"


def _hierarchical_options(conf: MapConfig, image_path: Path):
    """``pycolmap.HierarchicalPipelineOptions``: the clustering of :class:`MapConfig` and, in every cluster, the
    incremental mapper of :func:`_incremental_options`."""
    import pycolmap

    o = pycolmap.HierarchicalPipelineOptions()
    o.image_path = str(image_path)
    o.num_threads = conf.num_threads
    o.num_workers = conf.hierarchical_num_workers
    c = o.clustering_options
    c.leaf_max_num_images = conf.hierarchical_leaf_max_num_images
    c.image_overlap = conf.hierarchical_image_overlap
    c.num_image_matches = conf.hierarchical_num_image_matches
    inc = _incremental_options(conf, image_path)
    # COLMAP warns that clusters refining rig extrinsics independently do not merge robustly; sem-sfm's
    # databases have one camera per rig, whose sensor_from_rig is the identity and is not refined anyway
    inc.ba_refine_sensor_from_rig = False
    o.incremental_options = inc
    return o


def _check_map_config(conf: MapConfig) -> None:
    if conf.mapper not in MAPPER_CHOICES:
        raise SemSfmError(f"unknown mapper {conf.mapper!r} (known: {', '.join(MAPPER_CHOICES)})")
    if conf.recheck_rounds < 0 or not 0 < conf.recheck_min_ratio <= 1 or conf.recheck_max_error <= 0:
        raise SemSfmError(f"recheck_rounds must be >= 0, recheck_min_ratio in (0, 1] and recheck_max_error > 0, "
                          f"got {conf.recheck_rounds}, {conf.recheck_min_ratio}, {conf.recheck_max_error}")
    if conf.skeleton_min_images < 0 or conf.skeleton_neighbours < 1:
        raise SemSfmError(f"skeleton_min_images must be >= 0 and skeleton_neighbours >= 1, got "
                          f"{conf.skeleton_min_images}, {conf.skeleton_neighbours}")
    if conf.unexplained_min_inliers < 1 or not 0 <= conf.unexplained_max_share < 1:
        raise SemSfmError(f"unexplained_min_inliers must be at least 1 and unexplained_max_share in [0, 1), got "
                          f"{conf.unexplained_min_inliers}, {conf.unexplained_max_share}")
    if conf.min_model_size < 1 or conf.global_min_model_size < 1:
        raise SemSfmError(f"min_model_size must be at least 1, got {conf.min_model_size}, "
                          f"{conf.global_min_model_size}")
    if conf.hierarchical_leaf_max_num_images < 2 or conf.hierarchical_image_overlap < 0 \
            or conf.hierarchical_num_image_matches < 1 or conf.hierarchical_num_workers < -1:
        raise SemSfmError(
            f"hierarchical: leaf_max_num_images must be at least 2, image_overlap >= 0, num_image_matches >= 1 and "
            f"num_workers >= -1, got {conf.hierarchical_leaf_max_num_images}, {conf.hierarchical_image_overlap}, "
            f"{conf.hierarchical_num_image_matches}, {conf.hierarchical_num_workers}")


def _map(database_path: Path, image_path: Path, output_path: Path,
         conf: MapConfig) -> tuple[Path, dict[str, Any], dict[str, float]]:
    """Map into ``output_path/models`` and copy the largest to ``sparse/0`` (no checks, no record).

    Returns ``(sparse/0 path, summary, timings)``.
    """
    import pycolmap

    with open_database(database_path) as db:
        num_images = db.num_images()
        num_verified = db.num_verified_image_pairs()
    if num_images == 0:
        raise SemSfmError(f"database {database_path} holds no images")
    if num_verified == 0 and verify_record_path(database_path).is_file():
        raise NothingReconstructed(
            f"nothing to reconstruct from {database_path}: geometric verification ran and no image "
            f"pair passed it (the images do not overlap, or there were no matches)")
    if num_verified == 0:
        raise SemSfmError(f"database {database_path} has no verified pairs: run "
                          f"'sem-sfm verify --database_path {database_path}' first")
    n_ok, n_checked = _count_verified(database_path, conf.min_num_matches)
    if n_ok == 0:
        raise NothingReconstructed(
            f"nothing to reconstruct from {database_path}: none of the {n_checked} pairs checked by "
            f"geometric verification has "
            f"{conf.min_num_matches} or more inlier matches (the images do not overlap, or no match "
            f"survived geometric verification)")
    mapper = choose_mapper(conf, num_images)
    if mapper != conf.mapper:
        logger.info("mapper auto: %s for %d images (incremental up to %d)", mapper, num_images,
                    conf.auto_incremental_max_images)
        conf = dataclasses.replace(conf, mapper=mapper)
    models_dir = output_path / "models"
    sparse_dir = output_path / "sparse"
    for d in (models_dir, sparse_dir):
        if d.exists():
            shutil.rmtree(d)
    models_dir.mkdir(parents=True)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    logger.info("%s mapping of %d images from %s", conf.mapper, num_images, database_path)
    fallback: dict[str, Any] | None = None
    recheck: dict[str, Any] | None = None
    # incremental and hierarchical (COLMAP's incremental mapper in every cluster) share the distortion fallback
    # (a cluster's camera can diverge past COLMAP's bogus limit as a whole scene's can) and the pair re-check
    # (against the merged model; each round maps the whole scene again, clusters and merge)
    skeleton: dict[str, Any] | None = None
    if conf.mapper in ("incremental", "hierarchical"):
        map_db = database_path
        try:
            if conf.skeleton_min_images and num_images >= conf.skeleton_min_images:
                map_db, skeleton = _skeleton_check(database_path, image_path, output_path, conf, num_images)
            recs, fallback = _incremental_with_fallback(map_db, image_path, models_dir, conf, num_images)
            if conf.recheck_rounds > 0:
                recs, fallback, recheck = _recheck_pairs(map_db, image_path, output_path, conf, num_images,
                                                         recs, fallback)
        finally:
            shutil.rmtree(output_path / "skeleton", ignore_errors=True)
    else:
        recs = pycolmap.global_mapping(str(database_path), str(image_path), str(models_dir),
                                       _global_options(conf, image_path))
    timings["mapping"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    models = []
    for idx, rec in sorted(recs.items()):
        d = models_dir / str(idx)
        if not (d / "images.bin").is_file():  # pycolmap wrote it; write again if it did not
            d.mkdir(parents=True, exist_ok=True)
            rec.write_binary(str(d))
        models.append({"index": int(idx), "num_reg_images": int(rec.num_reg_images()),
                       "num_points3D": int(rec.num_points3D())})
    if not models:
        raise NothingReconstructed(
            f"no model could be reconstructed from {database_path} ({num_images} images, "
            f"{num_verified} verified pairs): no image pair could start a model"
            + (f" (it needs {conf.init_min_num_inliers} inliers and a {conf.init_min_tri_angle:g} deg "
               f"triangulation angle: too few views, too little baseline, or a pure rotation)"
               if conf.mapper != "global" else ""))
    best = max(models, key=lambda m: (m["num_reg_images"], m["num_points3D"]))
    rec = recs[best["index"]]
    out = sparse_dir / "0"
    out.mkdir(parents=True)
    rec.write_binary(str(out))
    rec.write_text(str(out))
    timings["export"] = time.perf_counter() - t1
    logger.info("%d model(s); largest: %d/%d images, %d points -> %s", len(models),
                best["num_reg_images"], num_images, best["num_points3D"], out)
    summary = {"num_images": int(num_images), "mapper": mapper, "models": models, "largest": best["index"]}
    t2 = time.perf_counter()
    left_out = [*(skeleton or {}).get("pairs_dropped", ()), *(recheck or {}).get("pairs_dropped", ())]
    summary["support"] = model_support(rec, database_path, conf, left_out=left_out)
    timings["support"] = time.perf_counter() - t2
    if fallback is not None:
        summary["distortion_fallback"] = fallback
    if skeleton is not None:
        summary["skeleton"] = skeleton
    if recheck is not None:
        summary["recheck"] = recheck
    return out, summary, timings


def _incremental_with_fallback(database_path: Path, image_path: Path, models_dir: Path, conf: MapConfig,
                               num_images: int) -> tuple[dict, dict[str, Any] | None]:
    """Incremental (or hierarchical) mapping into ``models_dir`` with the distortion fallback of :class:`MapConfig`.

    Returns ``(models, fallback record or None)``.
    """
    recs = _incremental(database_path, image_path, models_dir, conf, num_images)
    diverged = _distortion_diverged(recs, _incremental_options(conf, image_path))
    if not (diverged and conf.distortion_fallback and conf.ba_refine_extra_params):
        return recs, None
    first_best = _largest_size(recs)
    logger.warning(
        "distortion refinement diverged (%s; COLMAP stops registering into such a camera): "
        "mapping again with the distortion fixed", "; ".join(
            f"model {d['model']}: camera {d['camera_id']} extra params {d['extra_params']}" for d in diverged))
    first_dir = models_dir.with_name(models_dir.name + "_distortion_refined")
    if first_dir.exists():
        shutil.rmtree(first_dir)
    models_dir.rename(first_dir)
    models_dir.mkdir(parents=True)
    fixed_conf = dataclasses.replace(conf, ba_refine_extra_params=False)
    recs2 = _incremental(database_path, image_path, models_dir, fixed_conf, num_images)
    second_best = _largest_size(recs2)
    # a third run where only the diverged cameras are fixed (distortion 0: mapped as their pinhole model, in a
    # scratch copy of the database) and every other camera keeps its distortion refined. With a camera per image
    # (internet photos) fixing every camera can cost more than the diverged ones do: on Sacre Coeur 8 images
    # with all refined, 3 with all fixed, 9 with the two diverged cameras fixed
    cams_dir = models_dir.with_name(models_dir.name + "_fixed_cameras")
    if cams_dir.exists():
        shutil.rmtree(cams_dir)
    recs3, third_best, fixed_cameras = None, None, []
    try:
        with open_database(database_path) as db:
            all_cameras = {int(c.camera_id) for c in db.read_all_cameras()}
        diverged_ids = sorted({int(d["camera_id"]) for d in diverged})
        if all_cameras - set(diverged_ids):  # (with every camera diverged it is the all-fixed run again)
            cams_dir.mkdir(parents=True)
            fixed_cameras = _pinhole_cameras_copy(database_path, cams_dir / "database.db", diverged_ids)
            if fixed_cameras:
                (cams_dir / "models").mkdir()
                recs3 = _incremental(cams_dir / "database.db", image_path, cams_dir / "models", conf, num_images)
                third_best = _largest_size(recs3)
        # the most images; a tie: fewer cameras beyond the limit, then the run that fixes more
        runs = [("distortion_fixed", second_best, 0, 2)]
        if recs3 is not None:
            runs.append(("distortion_fixed_cameras", third_best,
                         len(_distortion_diverged(recs3, _incremental_options(conf, image_path))), 1))
        runs.append(("distortion_refined", first_best, len(diverged), 0))
        kept = max(runs, key=lambda r: (r[1], -r[2], r[3]))[0]
        if kept == "distortion_fixed":
            recs = recs2
            shutil.rmtree(first_dir)
        elif kept == "distortion_refined":
            shutil.rmtree(models_dir)
            first_dir.rename(models_dir)
        else:
            recs = recs3
            shutil.rmtree(models_dir)
            shutil.rmtree(first_dir)
            (cams_dir / "models").rename(models_dir)
    finally:
        shutil.rmtree(cams_dir, ignore_errors=True)
    logger.warning("largest model: %d images with the distortion refined, %d with it fixed%s: kept the %s run",
                   first_best, second_best,
                   f", {third_best} with it fixed in camera(s) {fixed_cameras} only" if recs3 is not None else "",
                   kept.replace("_", "-"))
    record = {"diverged": diverged, "largest_refined": first_best, "largest_fixed": second_best, "kept": kept}
    if recs3 is not None:
        record.update(largest_fixed_cameras=third_best, fixed_cameras=fixed_cameras)
    return recs, record


# a camera model with distortion -> the model without it (parameter indices kept from the first)
_PINHOLE_OF = {"SIMPLE_RADIAL": ("SIMPLE_PINHOLE", 3), "RADIAL": ("SIMPLE_PINHOLE", 3),
               "OPENCV": ("PINHOLE", 4), "FULL_OPENCV": ("PINHOLE", 4)}


def _pinhole_cameras_copy(database_path: Path, dst: Path, camera_ids) -> list[int]:
    """A copy of the database in which each camera of ``camera_ids`` whose distortion is 0 there and whose model
    has a pinhole form (:data:`_PINHOLE_OF`) becomes that pinhole camera (its distortion fixed at 0 for a
    mapper that refines everyone else's). The original is only read. Returns the cameras changed."""
    import pycolmap

    def edit(out) -> list[int]:
        changed = []
        for cid in camera_ids:
            row = out.execute("SELECT model, params FROM cameras WHERE camera_id = ?", (int(cid),)).fetchone()
            pinhole = _PINHOLE_OF.get(pycolmap.CameraModelId(int(row[0])).name) if row is not None else None
            if pinhole is None:
                continue
            pin, n = pinhole
            params = np.frombuffer(row[1], np.float64)
            if np.any(params[n:] != 0):
                continue
            out.execute("UPDATE cameras SET model = ?, params = ? WHERE camera_id = ?",
                        (int(getattr(pycolmap.CameraModelId, pin).value), params[:n].tobytes(), int(cid)))
            changed.append(int(cid))
        return changed

    return _scratch_copy(database_path, dst, edit)


def _largest(recs: dict):
    return max(recs.values(), key=lambda r: (r.num_reg_images(), r.num_points3D())) if recs else None


def _verified_pairs(database_path: Path, min_inliers: int, keypoints: bool = True):
    """Verified pairs of the database: ``{(image_id0, image_id1): (M, 2) inlier keypoint indexes}``, image names
    ``{image_id: name}`` and keypoints ``{image_id: (K, 2)}`` (COLMAP's pixel-corner origin; ``{}`` without
    ``keypoints``)."""
    import pycolmap

    with open_database(database_path) as db:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        pairs = {}
        for pid, g in zip(pair_ids, geoms):
            m = np.asarray(g.inlier_matches)
            if len(m) >= max(min_inliers, 1):
                pairs[tuple(int(v) for v in pycolmap.pair_id_to_image_pair(pid))] = m
        used = {i for p in pairs for i in p} if keypoints else set()
        kps = {i: np.asarray(db.read_keypoints(i))[:, :2].astype(np.float64) for i in used}
    return pairs, names, kps


def pair_support(rec, pairs: Mapping[tuple[int, int], np.ndarray]) -> dict[tuple[int, int], tuple[int, int]]:
    """How much of each verified pair the model ``rec`` takes up in 3D.

    ``pairs``: ``{(image_id0, image_id1): (M, 2) inlier keypoint indexes}`` of the database ``rec`` was mapped from
    (:func:`_verified_pairs`; COLMAP keeps the database's image ids and keypoint indexes). Returns, for every pair
    whose two images ``rec`` registered, ``(supported, M)``: ``supported`` counts the inliers whose two keypoints
    are observations of one and the same 3D point of ``rec``. Unlike the epipolar test of :func:`pair_consistency`,
    this sees where along the epipolar lines the matches meet: matches slid along them (repeated structure, a copy
    of a facade) agree with the poses but not with the points."""
    point_of: dict[int, np.ndarray | None] = {}

    def points(k: int) -> np.ndarray | None:
        """:func:`_point_ids` of image ``k``; None when ``k`` is not registered."""
        if k not in point_of:
            point_of[k] = _point_ids(rec, k) if rec.exists_image(k) and rec.image(k).has_pose else None
        return point_of[k]

    out = {}
    for (i, j), m in pairs.items():
        pts_i, pts_j = points(i), points(j)
        if pts_i is None or pts_j is None:
            continue
        m = np.asarray(m, dtype=np.int64)
        pi, pj = pts_i[m[:, 0]], pts_j[m[:, 1]]
        out[(i, j)] = (int(np.count_nonzero((pi >= 0) & (pi == pj))), int(len(m)))
    return out


def model_support(rec, database_path: Path, conf: MapConfig, max_listed: int = 20,
                  left_out: Iterable[Sequence[str]] = ()) -> dict[str, Any]:
    """The ``support`` record of ``config.json``: the share of the verified inliers (pairs with both images
    registered) that ``rec`` triangulates together (:func:`pair_support`), and the unexplained pairs (at least
    ``conf.unexplained_min_inliers`` inliers, at most ``conf.unexplained_max_share`` of them together; the
    ``max_listed`` largest listed as ``[name0, name1, inliers, share]``), with a warning when there are any.
    ``left_out``: ``(name0, name1)`` pairs the mapping left out on purpose (the skeleton check's and the re-check's):
    counted in the share, not warned about."""
    pairs, names, _ = _verified_pairs(database_path, conf.min_num_matches, keypoints=False)
    sup = pair_support(rec, pairs)
    total = sum(n for _, n in sup.values())
    together = sum(s for s, _ in sup.values())
    skip = {frozenset(p[:2]) for p in left_out}
    bad = sorted(((n, s, i, j) for (i, j), (s, n) in sup.items()
                  if n >= conf.unexplained_min_inliers and s <= conf.unexplained_max_share * n
                  and frozenset((names[i], names[j])) not in skip), reverse=True)
    listed = [[names[i], names[j], n, round(s / n, 3)] for n, s, i, j in bad[:max_listed]]
    if bad:
        logger.warning(
            "%d verified pair(s) with %d or more inliers are not explained by the model (at most %.0f %% of their "
            "inliers in one 3D point), e.g. %s: the model places those images where their matches do not meet. "
            "Where a scene repeats itself (identical facades or textures) an image can be placed at a copy of what "
            "it sees; check the images named", len(bad), conf.unexplained_min_inliers,
            100 * conf.unexplained_max_share,
            ", ".join(f"{a} / {b} ({n} inliers, {100 * f:.0f} %)" for a, b, n, f in listed[:3]))
    return {"pairs": len(sup), "verified_inliers": int(total), "inliers_in_3d": int(together),
            "share_in_3d": round(together / total, 4) if total else None, "unexplained_pairs": len(bad),
            "unexplained": listed, "left_out_pairs": len(skip)}


def skeleton_pairs(num_inliers: Mapping[tuple[int, int], int], neighbours: int) -> set[tuple[int, int]]:
    """The skeleton of a pair graph ``{(image_id0, image_id1): inliers}``: every pair among the ``neighbours``
    strongest pairs of both its images, plus a maximum spanning forest by inliers (Kruskal), so that each
    connected part of the graph stays connected. Ties are broken by the pair, so the result is deterministic."""
    ranked: dict[int, list[tuple[int, tuple[int, int]]]] = {}
    for pair, n in num_inliers.items():
        for k in pair:
            ranked.setdefault(k, []).append((-int(n), pair))
    top = {k: {pair for _, pair in sorted(v)[:neighbours]} for k, v in ranked.items()}
    keep = {pair for pair in num_inliers if pair in top[pair[0]] and pair in top[pair[1]]}
    parent: dict[int, int] = {}

    def find(x: int) -> int:
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for _, pair in sorted((-int(n), pair) for pair, n in num_inliers.items()):
        a, b = find(pair[0]), find(pair[1])
        if a != b:
            parent[a] = b
            keep.add(pair)
    return keep


def _point_ids(rec, image_id: int, cache: dict | None = None) -> np.ndarray:
    """``(K,)`` the 3D point id each keypoint of a registered image observes in ``rec`` (-1: none)."""
    if cache is not None and image_id in cache:
        return cache[image_id]
    ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in rec.image(image_id).points2D], dtype=np.int64)
    if cache is not None:
        cache[image_id] = ids
    return ids


def transfer_consistency(rec, image_id0: int, image_id1: int, matches: np.ndarray, kp0: np.ndarray,
                         kp1: np.ndarray, max_error: float, cache: dict | None = None) -> tuple[int, float | None]:
    """How a pair's matches agree with a model's 3D points: for each match ``(a, b)`` of ``matches (M, 2)``
    (keypoint indexes into ``kp0 (K0, 2)`` and ``kp1 (K1, 2)``, COLMAP pixels) whose keypoint ``a`` (or ``b``) observes
    a 3D point of ``rec``, that point is projected into the other image; the match agrees when a projection lands
    within ``max_error`` pixels of the keypoint it was matched to. Returns ``(matches seen, share agreeing)``,
    ``(0, None)`` when no match is seen or an image is not registered. Where the epipolar test of
    :func:`pair_consistency` accepts any point along the line, this one knows where on the line the model's point
    is: a copy of a facade matched in its place is caught. ``cache``: a dict kept between calls on one ``rec``."""
    if not (rec.exists_image(image_id0) and rec.exists_image(image_id1)
            and rec.image(image_id0).has_pose and rec.image(image_id1).has_pose) or len(matches) == 0:
        return 0, None
    m = np.asarray(matches, dtype=np.int64)
    seen = np.zeros(len(m), dtype=bool)
    agree = np.zeros(len(m), dtype=bool)
    for src, dst, ks, kd, kp_dst in ((image_id0, image_id1, m[:, 0], m[:, 1], kp1),
                                     (image_id1, image_id0, m[:, 1], m[:, 0], kp0)):
        ids = _point_ids(rec, src, cache)[ks]
        has = ids >= 0
        if not has.any():
            continue
        xyz = np.array([rec.points3D[int(q)].xyz for q in ids[has]], dtype=np.float64)
        image = rec.image(dst)
        T = image.cam_from_world()
        xc = xyz @ np.asarray(T.rotation.matrix()).T + np.asarray(T.translation)
        front = xc[:, 2] > 1e-9
        err = np.full(len(xyz), np.inf)
        if front.any():
            proj = np.asarray(rec.cameras[image.camera_id].img_from_cam(np.ascontiguousarray(xc[front])))[:, :2]
            err[front] = np.linalg.norm(proj - kp_dst[kd[has][front]], axis=1)
        w = np.flatnonzero(has)
        seen[w] = True
        agree[w] |= err < max_error
    n = int(seen.sum())
    return n, (float(agree[seen].mean()) if n else None)


def _skeleton_check(database_path: Path, image_path: Path, output_path: Path, conf: MapConfig,
                    num_images: int) -> tuple[Path, dict[str, Any]]:
    """Map the skeleton of the verified pairs (:func:`skeleton_pairs`), check the other pairs against its model
    (:func:`transfer_consistency`) and return a scratch copy of the database without those it contradicts (in
    ``output_path/skeleton``, which the caller removes), with the record for ``config.json``. The database itself is
    only read. Without a skeleton model, or when nothing is contradicted, the database itself is returned."""
    from tqdm import tqdm

    pairs, names, keypoints = _verified_pairs(database_path, conf.min_num_matches)
    skel = skeleton_pairs({p: len(m) for p, m in pairs.items()}, conf.skeleton_neighbours)
    scratch = output_path / "skeleton"
    if scratch.exists():
        shutil.rmtree(scratch)
    scratch.mkdir(parents=True)
    record: dict[str, Any] = {"pairs": len(pairs), "skeleton_pairs": len(skel), "neighbours": conf.skeleton_neighbours}
    if skel == set(pairs):  # nothing outside the skeleton to check
        record["checked_pairs"], record["pairs_dropped"] = 0, []
        return database_path, record
    tqdm.write(f"skeleton: mapping {len(skel)} of the {len(pairs)} verified pairs (each image's "
               f"{conf.skeleton_neighbours} strongest, where both agree, and a spanning forest), then checking the "
               f"rest against its model")
    db_s = _pruned_copy(database_path, scratch / "skeleton.db", set(pairs) - skel)
    (scratch / "models").mkdir()
    recs, _ = _incremental_with_fallback(db_s, image_path, scratch / "models", conf, num_images)
    rec = _largest(recs)
    if rec is None:
        record["registered"] = 0
        return database_path, record
    record["registered"] = int(rec.num_reg_images())
    drop, checked, cache = [], 0, {}
    for (i, j), m in pairs.items():
        if (i, j) in skel:
            continue
        n, share = transfer_consistency(rec, i, j, m, keypoints[i], keypoints[j], conf.recheck_max_error, cache)
        if share is None or n < conf.min_num_matches:
            continue
        checked += 1
        if share < conf.recheck_min_ratio:
            drop.append((i, j, len(m), share))
    record["checked_pairs"] = checked
    record["pairs_dropped"] = [[names[i], names[j], n, round(f, 3)] for i, j, n, f in sorted(drop, key=lambda d: -d[2])]
    logger.info("skeleton: %d of %d images registered; %d of the %d other pairs checked, %d contradict it",
                record["registered"], num_images, checked, len(pairs) - len(skel), len(drop))
    if not drop:
        return database_path, record
    tqdm.write(f"skeleton: mapping without {len(drop)} verified pair(s) whose matches land off the skeleton "
               f"model's points")
    return _pruned_copy(database_path, scratch / "database.db", {(i, j) for i, j, _, _ in drop}), record


def _registered_ids(rec) -> dict[str, int]:
    return {im.name: int(im.image_id) for im in rec.images.values() if im.has_pose}


def pair_consistency(rec, name0: str, name1: str, kp0: np.ndarray, kp1: np.ndarray, max_error: float,
                     registered: dict[str, int] | None = None) -> float | None:
    """Share of matches ``kp0 (M, 2) <-> kp1 (M, 2)`` (COLMAP pixel coordinates of images ``name0`` and ``name1``)
    whose symmetric epipolar distance under the model ``rec``'s poses is below ``max_error`` pixels (points
    undistorted with the model's cameras; :mod:`sem_sfm.geometry`'s known-pose geometry). ``None`` when an image
    is not registered in ``rec``. ``registered``: ``{name: image_id}`` of ``rec``'s registered images, if known."""
    ids = registered if registered is not None else _registered_ids(rec)
    i0, i1 = ids.get(name0), ids.get(name1)
    if i0 is None or i1 is None or len(kp0) == 0:
        return None
    _, F, _ = known_pose_geometry(rec, i0, i1)
    x0 = undistorted_pixels(rec.cameras[rec.image(i0).camera_id], kp0)
    x1 = undistorted_pixels(rec.cameras[rec.image(i1).camera_id], kp1)
    return float(np.mean(epipolar_distances(F, x0, x1) < max_error))


def _consistent_pairs(rec, pairs, names, keypoints, conf: MapConfig) -> tuple[set, int]:
    """Pairs to keep (consistent with ``rec``, or with an image it did not register) and how many are consistent."""
    registered = _registered_ids(rec)
    keep, n_ok = set(), 0
    for (i, j), m in pairs.items():
        share = pair_consistency(rec, names[i], names[j], keypoints[i][m[:, 0]], keypoints[j][m[:, 1]],
                                 conf.recheck_max_error, registered)
        if share is None:
            keep.add((i, j))
        elif share >= conf.recheck_min_ratio:
            keep.add((i, j))
            n_ok += 1
    return keep, n_ok


def _scratch_copy(database_path: Path, dst: Path, edit) -> Any:
    """A copy of the database at ``dst`` (the original is only read), changed by ``edit(connection)`` and
    committed; returns what ``edit`` returns."""
    if dst.exists():
        dst.unlink()
    src = sqlite3.connect(f"file:{database_path}?mode=ro", uri=True)
    try:
        out = sqlite3.connect(str(dst))
        try:
            src.backup(out)
            result = edit(out)
            out.commit()
        finally:
            out.close()
    finally:
        src.close()
    return result


def _pruned_copy(database_path: Path, dst: Path, drop: Iterable[tuple[int, int]]) -> Path:
    """A copy of the database without the two-view geometries of ``drop`` (the original is only read)."""
    import pycolmap

    _scratch_copy(database_path, dst, lambda out: out.executemany(
        "DELETE FROM two_view_geometries WHERE pair_id = ?",
        [(int(pycolmap.image_pair_to_pair_id(i, j)),) for i, j in drop]))
    return dst


def _recheck_pairs(database_path: Path, image_path: Path, output_path: Path, conf: MapConfig, num_images: int,
                   recs: dict, fallback: dict[str, Any] | None):
    """Rounds of: check every verified pair against the largest model, map again without the contradicting ones.

    Round 0 is the mapping already in ``output_path/models``. Round r > 0 maps a scratch copy of the database
    without the pairs round r-1's model contradicts (:func:`pair_consistency`). A round replaces the previous one
    unless its largest model registers fewer images, which ends the rounds (the count of pairs a model explains
    is no guide: a model built on wrong pairs explains those). They also end after ``conf.recheck_rounds``
    rounds, or when a set of pairs comes back.
    Returns ``(models, fallback record of the kept round, recheck record)``.
    """
    from tqdm import tqdm

    pairs, names, keypoints = _verified_pairs(database_path, conf.min_num_matches)
    models_dir = output_path / "models"
    scratch = output_path / "recheck"
    if scratch.exists():
        shutil.rmtree(scratch)
    rounds: list[dict[str, Any]] = []
    keep = set(pairs)
    seen: list[set] = []
    best = None  # (registered, round, recs, fallback, models folder, pairs used)
    cur_recs, cur_fb, cur_dir = recs, fallback, models_dir
    try:
        for r in range(conf.recheck_rounds + 1):
            if r > 0:
                scratch.mkdir(exist_ok=True)
                db_r = _pruned_copy(database_path, scratch / "database.db", set(pairs) - keep)
                cur_dir = scratch / f"round{r}"
                cur_dir.mkdir()
                tqdm.write(f"re-check round {r}: mapping again without {len(pairs) - len(keep)} of the "
                           f"{len(pairs)} verified pairs (they contradict round {r - 1}'s model)")
                cur_recs, cur_fb = _incremental_with_fallback(db_r, image_path, cur_dir, conf, num_images)
            largest = _largest(cur_recs)
            if largest is None:
                new_keep, n_ok, n_reg = keep, 0, 0
            else:
                new_keep, n_ok = _consistent_pairs(largest, pairs, names, keypoints, conf)
                n_reg = int(largest.num_reg_images())
            rounds.append({"round": r, "pairs_used": len(keep), "registered": n_reg, "consistent_pairs": n_ok,
                           "contradicted_pairs": len(pairs) - len(new_keep)})
            logger.info("re-check round %d: %d pairs used, %d images registered, %d of %d verified pairs "
                        "consistent with the model", r, len(keep), n_reg, n_ok, len(pairs))
            if best is None or n_reg >= best[0]:  # a later round wins unless it registers fewer images
                if best is not None and best[4] != models_dir:
                    shutil.rmtree(best[4], ignore_errors=True)
                best = (n_reg, r, cur_recs, cur_fb, cur_dir, set(keep))
            else:  # fewer images registered: keep the previous round and stop
                shutil.rmtree(cur_dir, ignore_errors=True)
                break
            seen.append(keep)
            if new_keep in seen:
                break
            keep = new_keep
        _, kept_round, recs, fallback, kept_dir, kept_pairs = best
        if kept_dir != models_dir:
            shutil.rmtree(models_dir)
            kept_dir.rename(models_dir)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    dropped = sorted((names[i], names[j]) for i, j in set(pairs) - kept_pairs)
    if kept_round > 0:
        logger.warning("re-check: kept round %d, mapped without %d verified pair(s) its predecessor's model "
                       "contradicts", kept_round, len(dropped))
    return recs, fallback, {"rounds": rounds, "kept_round": kept_round, "pairs_dropped": [list(p) for p in dropped]}


def _incremental(database_path: Path, image_path: Path, models_dir: Path, conf: MapConfig,
                 num_images: int) -> dict:
    """One run of the incremental mapper, or of the hierarchical one (``conf.mapper``), into ``models_dir``."""
    import pycolmap
    from tqdm import tqdm

    if conf.mapper == "hierarchical":
        return _hierarchical(database_path, image_path, models_dir, conf, num_images)
    with tqdm(total=num_images, desc="mapping (registration steps)", unit="img") as bar:
        return pycolmap.incremental_mapping(
            str(database_path), str(image_path), str(models_dir),
            _incremental_options(conf, image_path),
            next_image_callback=lambda: bar.update(1),
        )


def _hierarchical(database_path: Path, image_path: Path, models_dir: Path, conf: MapConfig,
                  num_images: int) -> dict:
    import pycolmap

    logger.info("hierarchical mapping of %d images: clusters of at most %d images (+ up to %d shared), mapped "
                "%s at a time, then merged", num_images, conf.hierarchical_leaf_max_num_images,
                conf.hierarchical_image_overlap,
                conf.hierarchical_num_workers if conf.hierarchical_num_workers > 0 else "up to 8")
    try:
        return pycolmap.hierarchical_mapping(str(database_path), str(image_path), str(models_dir),
                                             _hierarchical_options(conf, image_path))
    except (RuntimeError, ValueError, IndexError) as e:
        # COLMAP checks that the merge left a model with registered images; none: nothing to reconstruct
        logger.warning("hierarchical mapping of %s built no model: %s", database_path,
                       str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__)
        return {}


def _largest_size(recs: dict) -> int:
    return int(_largest(recs).num_reg_images()) if recs else 0


def _distortion_diverged(recs: dict, options) -> list[dict[str, Any]]:
    """Cameras of ``recs`` whose distortion is beyond COLMAP's bogus limit.

    COLMAP's incremental mapper treats a camera with any extra (distortion) parameter of
    magnitude above ``options.mapper.max_extra_param`` as bogus and stops registering images into
    it; the model then ends early, or the scene splits into several models. Returns one entry per
    such camera: ``{"model", "camera_id", "extra_params"}``.
    """
    limit = float(options.mapper.max_extra_param)
    out = []
    for idx, rec in sorted(recs.items()):
        for cid, cam in rec.cameras.items():
            extra = [float(cam.params[i]) for i in cam.extra_params_idxs()]
            if extra and max(abs(v) for v in extra) > limit:
                out.append({"model": int(idx), "camera_id": int(cid),
                            "extra_params": [round(v, 4) for v in extra]})
    return out


# Files a mapping output may hold besides the database: what run_mapping owns and replaces.
_MAP_OWNED = ("models", "models_distortion_refined", "models_fixed_cameras", "recheck", "skeleton", "sparse", "config.json",
              "timings.json", "metrics.json")


def _read_record(output_path: Path) -> dict | None:
    f = output_path / "config.json"
    if not f.is_file():
        return None
    try:
        return json.loads(f.read_text())
    except (OSError, ValueError):
        return None


def _foreign_entries(output_path: Path, keep: set[str]) -> list[str]:
    if not output_path.exists():
        return []
    from .safety import is_lock_file

    return sorted(p.name for p in output_path.iterdir() if p.name not in keep and not is_lock_file(p.name))


def prepare_output(output_path: Path, key: str, stage: str, overwrite: bool,
                   owned: tuple[str, ...], keep: set[str]) -> str:
    """Decide what to do with ``output_path``: ``"cached"``, ``"resume"`` or ``"fresh"``.

    ``cached``: a finished output of the same ``stage`` and ``key``. ``resume``: an unfinished
    one with the same key (its own files are redone). Otherwise a non-empty folder is refused
    unless ``overwrite``, which removes only the ``owned`` entries (never other files).
    Entries named in ``keep`` (inputs living in the folder) do not make it non-empty.
    """
    if output_path.exists() and not output_path.is_dir():
        raise SemSfmError(f"output path {output_path} exists and is not a folder")
    rec = _read_record(output_path)
    if not overwrite and rec and rec.get("stage") == stage and rec.get("key") == key:
        if rec.get("complete") and _is_model(output_path / "sparse" / "0"):
            return "cached"
        return "resume"
    foreign = _foreign_entries(output_path, keep)
    if (foreign and not overwrite and rec and rec.get("stage") == stage and not rec.get("complete")
            and not _is_model(output_path / "sparse" / "0") and set(foreign) <= set(owned)):
        # An unfinished (failed or killed) run of this stage with other inputs: nothing of value
        # to keep, and only this stage's own files are there; start afresh.
        logger.info("replacing the unfinished %s output in %s", stage, output_path)
        overwrite, foreign = True, []
    if foreign and not overwrite:
        raise SemSfmError(
            f"output folder {output_path} is not empty ({', '.join(foreign[:3])}"
            f"{', ...' if len(foreign) > 3 else ''}); pass --overwrite to replace sem-sfm's outputs there")
    if overwrite:
        for name in owned:
            p = output_path / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    return "fresh"


def _is_model(p: Path) -> bool:
    return all((p / f"{n}.bin").is_file() for n in ("cameras", "images", "points3D"))


def write_timings(output_path: Path, timings: dict[str, float]) -> Path:
    from .config import atomic_write_text

    path = output_path / "timings.json"
    atomic_write_text(path, json.dumps({k: round(float(v), 3) for k, v in timings.items()},
                                       indent=2) + "\n")
    return path


def run_mapping(database_path: str | Path, image_path: str | Path, output_path: str | Path,
                conf: MapConfig | None = None, overwrite: bool = False, scan: ImageScan | None = None) -> Path:
    """Reconstruct the verified database; returns ``output_path/sparse/0`` (the largest model).

    ``database_path`` must hold verified pairs (:func:`verify`); ``image_path`` is the image
    folder (used for point colours). All models are kept in ``output_path/models/<i>``.
    Raises :class:`NothingReconstructed` when no model is built, :class:`SemSfmError` for a
    missing input or a non-empty ``output_path`` that is not this stage's finished output with
    the same settings (unless ``overwrite``). ``scan``: the :func:`sem_sfm.images.scan_images` of
    ``image_path`` made earlier in the same run (``sem-sfm reconstruct``), checked to be of that folder.
    Mapping never lists the folder (COLMAP reads the database's images from it for point colours);
    without a scan it is only checked to exist.
    """
    conf = conf or MapConfig()
    _check_map_config(conf)
    database_path, image_path, output_path = Path(database_path), Path(image_path), Path(output_path)
    if not database_path.is_file():
        raise SemSfmError(f"database {database_path} does not exist")
    if scan is not None:
        scan_for(image_path, scan)  # a scan of this folder (so it exists)
    elif not image_path.is_dir():
        raise SemSfmError(f"image folder {image_path} does not exist")
    from .safety import output_lock

    with output_lock(output_path, "sem-sfm map"):
        return _run_mapping(database_path, image_path, output_path, conf, overwrite)


def _run_mapping(database_path: Path, image_path: Path, output_path: Path, conf: MapConfig,
                 overwrite: bool) -> Path:
    fp = database_fingerprint(database_path)
    key = config_hash({"config": to_dict(conf), "database": fp,
                       "image_path": str(image_path.resolve())})
    keep = set()
    if output_path.is_dir() and database_path.resolve().parent == output_path.resolve():
        # The database and its side files (<db>.verify.json, <db>.config.json, -journal, ...).
        keep = {p.name for p in output_path.iterdir() if p.name.startswith(database_path.name)}
    state = prepare_output(output_path, key, "map", overwrite, _MAP_OWNED, keep)
    if state == "cached":
        logger.info("%s is up to date (same configuration and database)", output_path)
        return output_path / "sparse" / "0"
    output_path.mkdir(parents=True, exist_ok=True)
    record = dict(stage="map", key=key, database_path=str(database_path),
                  image_path=str(image_path), database_fingerprint=fp)
    write_config_json(output_path / "config.json", conf, complete=False, **record)
    t0 = time.perf_counter()
    sparse, summary, timings = _map(database_path, image_path, output_path, conf)
    timings["total"] = time.perf_counter() - t0
    write_timings(output_path, timings)
    write_config_json(output_path / "config.json", conf, complete=True, **record, **summary)
    return sparse


# ----------------------------------------------------------------------------- CLI


def add_cli(subparsers) -> None:
    v = subparsers.add_parser(
        "verify", help="geometric verification of the matches in a COLMAP database",
        description="Run COLMAP's two-view geometric verification (RANSAC on E/F/H) on the "
        "matched pairs of a database (all, or those of --pairs_path) and store the inliers.")
    v.add_argument("--database_path", required=True, help="COLMAP database with matches")
    v.add_argument("--pairs_path", default=None, help="verify only these pairs ('name0 name1' lines)")
    v.add_argument("--min_num_inliers", type=int, default=VerifyConfig.min_num_inliers,
                   help="inliers a verified pair needs (default %(default)s)")
    v.add_argument("--max_error", type=float, default=VerifyConfig.max_error,
                   help="RANSAC threshold in pixels (default %(default)s)")
    v.add_argument("--overwrite", action="store_true", help="re-verify pairs verified before")
    v.set_defaults(func=_cli_verify)

    m = subparsers.add_parser(
        "map", help="sparse reconstruction (incremental or global) of a verified database",
        description="Reconstruct a verified COLMAP database with pycolmap. All models are kept "
        "in OUT/models/<i>; the largest is copied to OUT/sparse/0 (binary and text).")
    m.add_argument("--database_path", required=True, help="COLMAP database with verified pairs")
    m.add_argument("--image_path", required=True, help="the image folder")
    m.add_argument("--output_path", required=True, help="output folder")
    m.add_argument("--mapper", choices=MAPPER_CHOICES, default=None,
                   help="incremental (COLMAP, default), global (GLOMAP), hierarchical (COLMAP's hierarchical "
                   "mapper for large scenes: overlapping clusters of the scene graph mapped in parallel by the "
                   "incremental mapper, then merged) or auto (incremental up to %d images, hierarchical above)"
                   % MapConfig.auto_incremental_max_images)
    m.add_argument("--preset", default="default", choices=sorted(MAP_PRESETS),
                   help="named MapConfig (default %(default)s)")
    m.add_argument("--min_model_size", type=int, default=None, help="smallest model kept (MapConfig.min_model_size, or "
                   "global_min_model_size with --mapper global)")
    m.add_argument("--num_threads", type=int, default=None, help="override MapConfig.num_threads")
    m.add_argument("--leaf_max_num_images", dest="hierarchical_leaf_max_num_images", type=int, default=None,
                   metavar="N",
                   help="hierarchical: most images per cluster (default %d)"
                   % MapConfig.hierarchical_leaf_max_num_images)
    m.add_argument("--image_overlap", dest="hierarchical_image_overlap", type=int, default=None, metavar="N",
                   help="hierarchical: images a cluster shares with its neighbours, to merge them on (default %d)"
                   % MapConfig.hierarchical_image_overlap)
    m.add_argument("--hierarchical_num_workers", type=int, default=None,
                   help="hierarchical: clusters mapped at once (default -1: up to 8, as COLMAP)")
    m.add_argument("--no_distortion_fallback", dest="distortion_fallback", action="store_false", default=None,
                   help="incremental, hierarchical: keep the run even when its distortion diverges past COLMAP's "
                   "bogus limit (default: map again with the distortion fixed, MapConfig.distortion_fallback)")
    m.add_argument("--recheck_rounds", type=int, default=None,
                   help="incremental, hierarchical: times to re-check every verified pair against the model and map "
                   "again without the contradicting ones (MapConfig.recheck_rounds, default 3; 0 = off)")
    m.add_argument("--skeleton_min_images", type=int, default=None,
                   help="incremental, hierarchical: from this many images on, map each image's strongest pairs "
                   "first and leave out the other pairs whose matches land off that model's points (repeated "
                   "structure; MapConfig.skeleton_min_images, default %d; 0 = never)" % MapConfig.skeleton_min_images)
    m.add_argument("--overwrite", action="store_true", help="replace sem-sfm outputs in OUT")
    m.set_defaults(func=_cli_map)


def _cli_verify(args) -> int:
    conf = from_dict(VerifyConfig, {"min_num_inliers": args.min_num_inliers,
                                    "max_error": args.max_error})
    verify(args.database_path, args.pairs_path, conf, overwrite=args.overwrite)
    return 0


def _cli_map(args) -> int:
    keys = ("mapper", "num_threads", "distortion_fallback", "recheck_rounds", "hierarchical_leaf_max_num_images",
            "hierarchical_image_overlap", "hierarchical_num_workers", "skeleton_min_images")
    overrides = {k: getattr(args, k) for k in keys if getattr(args, k) is not None}
    mapper = args.mapper or MAP_PRESETS[args.preset].get("mapper", "incremental")
    if args.min_model_size is not None:
        key = "global_min_model_size" if mapper == "global" else "min_model_size"
        overrides[key] = args.min_model_size
    conf = MAP_PRESETS.get_conf(args.preset, overrides)
    out = run_mapping(args.database_path, args.image_path, args.output_path, conf,
                      overwrite=args.overwrite)
    print(out)
    return 0

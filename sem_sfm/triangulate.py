"""Triangulate SEM's tracks with known camera poses and intrinsics (COLMAP's point triangulator).

For users whose poses come from another source (a previous reconstruction, a rig, a motion
capture or survey system): the poses and intrinsics of a COLMAP reference model are kept fixed
and only 3D points are triangulated from the keypoints and matches of a database (e.g. one that
``sem-sfm match --database_path`` filled), with ``pycolmap.triangulate_points`` (pycolmap 4.2:
``triangulate_points(reconstruction, database_path, image_path, output_path, clear_points=True,
options=IncrementalPipelineOptions(), refine_intrinsics=False)``).

:func:`triangulate_model` never writes into the given database. It builds a working database
``OUT/database.db`` whose cameras, rigs, frames and images are those of the reference model (same
ids, so COLMAP's check that database and model cameras agree holds even when the model is
PINHOLE and the database SIMPLE_RADIAL), copies the keypoints and raw matches of every model
image from the given database by image NAME, verifies the matches and triangulates:

- ``verification="poses"`` (default): a match is kept if its symmetric epipolar distance under
  the fundamental matrix of the KNOWN relative pose is below ``max_epipolar_error`` pixels; the
  two-view geometry written is the known one (CALIBRATED, E, F, cam2_from_cam1).
- ``verification="ransac"``: COLMAP's own two-view verification (:func:`sem_sfm.mapping.verify`).

Outputs: ``OUT/sparse/0`` (binary and text; poses and intrinsics as in the reference unless
``refine_intrinsics``), ``OUT/database.db``, ``OUT/config.json`` (configuration, inputs, and
the statistics: points, observations, mean track length, mean reprojection error).

Command line::

    sem-sfm triangulate --database_path DB --reference_model MODEL --image_path DIR --output_path OUT \
        [--verification poses|ransac] [--max_epipolar_error 4] [--refine_intrinsics] [--overwrite]

Keypoints are read from the database as COLMAP stores them (pixel-corner origin), so they agree
with the reference model's intrinsics when those follow COLMAP's convention too.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .config import Presets, config_hash, to_dict, write_config_json
from .errors import NothingReconstructed, SemSfmError
from .geometry import epipolar_distances, known_pose_geometry, undistorted_pixels

logger = logging.getLogger(__name__)

VERIFICATIONS = ("poses", "ransac")
_OWNED = ("database.db", "database.db.verify.json", "sparse", "config.json")


@dataclass(frozen=True)
class TriangulateConfig:
    """Triangulation of fixed poses (COLMAP's point_triangulator with sem-sfm's verification)."""

    verification: str = "poses"  # poses: epipolar check with the known poses | ransac: COLMAP two-view RANSAC
    max_epipolar_error: float = 4.0  # poses: keep matches with symmetric epipolar distance below this (pixels)
    min_num_inliers: int = 15  # pairs with fewer verified matches are not used
    refine_intrinsics: bool = False  # let bundle adjustment refine focal length and distortion (poses stay fixed)
    min_tri_angle: float = 1.5  # smallest triangulation angle of a new point (degrees; COLMAP's default)
    filter_max_reproj_error: float = 4.0  # observations with a larger reprojection error are dropped (pixels)
    filter_min_tri_angle: float = 1.5  # points whose largest triangulation angle is smaller are dropped (degrees)
    ignore_two_view_tracks: bool = True  # COLMAP: do not triangulate tracks seen in only two images at first
    num_threads: int = -1  # worker threads; -1 = all cores


PRESETS = Presets(
    TriangulateConfig,
    {
        "default": {},
        "ransac": {"verification": "ransac"},
        "strict": {"max_epipolar_error": 2.0, "filter_max_reproj_error": 2.0},
    },
)


def _check(conf: TriangulateConfig) -> None:
    if conf.verification not in VERIFICATIONS:
        raise SemSfmError(f"unknown verification {conf.verification!r} (known: {', '.join(VERIFICATIONS)})")
    if conf.max_epipolar_error <= 0 or conf.filter_max_reproj_error <= 0:
        raise SemSfmError("triangulate: error thresholds must be positive")
    if conf.min_num_inliers < 1:
        raise SemSfmError(f"triangulate: min_num_inliers must be at least 1, got {conf.min_num_inliers}")


def verify_with_poses(database_path: Path, model, conf: TriangulateConfig) -> dict[str, int]:
    """Write two-view geometries keeping the matches consistent with the model's known poses."""
    import pycolmap
    from tqdm import tqdm

    from .database import open_database

    stats = {"pairs": 0, "pairs_verified": 0, "matches": 0, "inliers": 0}
    with open_database(database_path) as db:
        pair_ids, _ = db.read_num_matches()
        kps: dict[int, np.ndarray] = {}

        def keypoints(i):
            if i not in kps:
                cam = model.cameras[model.image(i).camera_id]
                kps[i] = undistorted_pixels(cam, np.asarray(db.read_keypoints(i))[:, :2].astype(np.float64))
            return kps[i]

        with pycolmap.DatabaseTransaction(db):
            for pid in tqdm(list(pair_ids), desc="verify (known poses)", unit="pair", disable=len(pair_ids) < 50):
                i, j = pycolmap.pair_id_to_image_pair(pid)
                m = np.asarray(db.read_matches(i, j)).reshape(-1, 2)
                stats["pairs"] += 1
                stats["matches"] += len(m)
                if not len(m) or not (model.image(i).has_pose and model.image(j).has_pose):
                    continue
                E, F, rel = known_pose_geometry(model, i, j)
                d = epipolar_distances(F, keypoints(i)[m[:, 0]], keypoints(j)[m[:, 1]])
                inl = m[d < conf.max_epipolar_error]
                if len(inl) < conf.min_num_inliers:
                    continue
                tvg = pycolmap.TwoViewGeometry()
                tvg.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                tvg.E, tvg.F, tvg.cam2_from_cam1 = E, F, rel
                tvg.inlier_matches = np.ascontiguousarray(inl, dtype=np.uint32)
                if db.exists_two_view_geometry(i, j):
                    db.delete_two_view_geometry(i, j)
                db.write_two_view_geometry(i, j, tvg)
                stats["pairs_verified"] += 1
                stats["inliers"] += len(inl)
    return stats


def build_working_database(model, source_db: Path, target: Path) -> dict[str, int]:
    """A database with the model's cameras/rigs/frames/images (same ids) and, copied by image
    name from ``source_db``, their keypoints and raw matches. Returns counts."""
    import pycolmap

    from .database import open_database

    for p in (target, *(target.with_name(target.name + s) for s in ("-wal", "-shm", "-journal"))):
        if p.exists():
            p.unlink()
    from .workflow import _sqlite_copy

    model_ids = {im.name: int(i) for i, im in model.images.items()}
    # Read the user's database through a private copy: opening a file with pycolmap writes to it.
    snapshot = target.with_name(f".{target.name}.source")
    if snapshot.exists():
        snapshot.unlink()
    _sqlite_copy(Path(source_db), snapshot)
    try:
        return _fill_working_database(model, model_ids, Path(source_db), snapshot, target)
    finally:
        snapshot.unlink(missing_ok=True)


def _fill_working_database(model, model_ids: dict[str, int], source_db: Path, snapshot: Path, target: Path):
    import pycolmap

    from .database import open_database

    with open_database(snapshot) as src:
        src_images = {im.name: im for im in src.read_all_images()}
        src_cams = {int(c.camera_id): c for c in src.read_all_cameras()}
        missing = sorted(n for n in model_ids if n not in src_images)
        if len(missing) == len(model_ids):
            raise SemSfmError(f"no image of the reference model is in database {source_db} "
                              f"(e.g. {sorted(model_ids)[0]!r}); image names must agree")
        if missing:
            logger.warning("triangulate: %d image(s) of the model are not in %s and get no points (e.g. %s)",
                           len(missing), source_db, missing[0])
        for n, mid in model_ids.items():
            if n in src_images:
                sc = src_cams[int(src_images[n].camera_id)]
                mc = model.cameras[model.image(mid).camera_id]
                if (sc.width, sc.height) != (mc.width, mc.height):
                    raise SemSfmError(
                        f"image {n!r}: its camera in {source_db} is {sc.width}x{sc.height} but in the reference "
                        f"model {mc.width}x{mc.height}; keypoints and poses must refer to the same image size"
                    )
        no_kp = [n for n in model_ids if n in src_images and not src.exists_keypoints(src_images[n].image_id)]
        if len(no_kp) + len(missing) == len(model_ids):
            raise SemSfmError(f"database {source_db} holds no keypoints for the images of the reference model "
                              "(run `sem-sfm match --database_path ...` first)")
        counts = {"images": 0, "keypoints": 0, "pairs": 0, "matches": 0}
        dst = pycolmap.Database.open(str(target))
        try:
            with pycolmap.DatabaseTransaction(dst):
                for c in model.cameras.values():
                    dst.write_camera(c, use_camera_id=True)
                for r in model.rigs.values():
                    dst.write_rig(r, use_rig_id=True)
                for f in model.frames.values():
                    dst.write_frame(f, use_frame_id=True)
                for n, mid in sorted(model_ids.items(), key=lambda x: x[1]):
                    mi = model.image(mid)
                    im = pycolmap.Image(name=n, camera_id=mi.camera_id, image_id=mid)
                    im.frame_id = mi.frame_id
                    dst.write_image(im, use_image_id=True)
                    if n in src_images and src.exists_keypoints(src_images[n].image_id):
                        kp = np.asarray(src.read_keypoints(src_images[n].image_id), np.float32)
                    else:
                        kp = np.zeros((0, 2), np.float32)
                    dst.write_keypoints(mid, np.ascontiguousarray(kp))
                    counts["images"] += 1
                    counts["keypoints"] += len(kp)
                by_src_id = {int(im.image_id): model_ids[n] for n, im in src_images.items() if n in model_ids}
                pair_ids, _ = src.read_num_matches()
                for pid in pair_ids:
                    i, j = pycolmap.pair_id_to_image_pair(pid)
                    if i not in by_src_id or j not in by_src_id:
                        continue
                    m = np.asarray(src.read_matches(i, j)).reshape(-1, 2)
                    if not len(m):
                        continue
                    dst.write_matches(by_src_id[i], by_src_id[j], np.ascontiguousarray(m, dtype=np.uint32))
                    counts["pairs"] += 1
                    counts["matches"] += len(m)
        finally:
            dst.close()
    if counts["pairs"] == 0:
        raise SemSfmError(f"database {source_db} holds no matches between images of the reference model")
    return counts


def _pipeline_options(conf: TriangulateConfig, image_path: Path):
    import pycolmap

    o = pycolmap.IncrementalPipelineOptions()
    o.num_threads = conf.num_threads
    o.min_num_matches = conf.min_num_inliers
    o.image_path = str(image_path)
    o.triangulation.min_angle = conf.min_tri_angle
    o.triangulation.ignore_two_view_tracks = conf.ignore_two_view_tracks
    o.mapper.filter_max_reproj_error = conf.filter_max_reproj_error
    o.mapper.filter_min_tri_angle = conf.filter_min_tri_angle
    return o


def model_statistics(rec) -> dict:
    return {
        "num_reg_images": int(rec.num_reg_images()),
        "num_points3D": int(rec.num_points3D()),
        "num_observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else 0.0,
    }


def triangulate_model(
    database_path: str | os.PathLike,
    reference_model: str | os.PathLike,
    image_path: str | os.PathLike,
    output_path: str | os.PathLike,
    conf: TriangulateConfig | None = None,
    overwrite: bool = False,
) -> Path:
    """Triangulate the matches of ``database_path`` with the fixed poses of ``reference_model``.

    Returns ``output_path/sparse/0``. See the module docstring for what is written. Raises
    :class:`SemSfmError` for a missing input, a model with fewer than two posed images, no shared
    image names, image sizes that disagree, an output folder holding other files (unless
    ``overwrite``, which replaces only this stage's outputs), and :class:`NothingReconstructed`
    when no point could be triangulated.
    """
    import pycolmap

    from .mapping import VerifyConfig, verify

    conf = conf or TriangulateConfig()
    _check(conf)
    database_path, image_path, output_path = Path(database_path), Path(image_path), Path(output_path)
    reference_model = Path(reference_model)
    if not database_path.is_file():
        raise SemSfmError(f"database {database_path} does not exist")
    if not image_path.is_dir():
        raise SemSfmError(f"image folder {image_path} does not exist")
    from .workflow import _load_model

    model = _load_model(reference_model)
    posed = [im for im in model.images.values() if im.has_pose]
    if len(posed) < 2:
        raise SemSfmError(f"reference model {reference_model} has {len(posed)} image(s) with a pose; need at least 2")
    if output_path.exists() and not output_path.is_dir():
        raise SemSfmError(f"output path {output_path} exists and is not a folder")
    if output_path.resolve() == database_path.resolve().parent and database_path.name in _OWNED:
        raise SemSfmError(f"output folder {output_path} holds the input database {database_path.name}: use another folder")
    if output_path.is_dir() and any(output_path.iterdir()):
        if not overwrite:
            raise SemSfmError(f"output folder {output_path} is not empty; pass --overwrite to replace "
                              "sem-sfm's triangulation outputs there")
        for name in _OWNED:
            p = output_path / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
    output_path.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    work_db = output_path / "database.db"
    counts = build_working_database(model, database_path, work_db)
    t1 = time.perf_counter()
    if conf.verification == "poses":
        vstats = verify_with_poses(work_db, model, conf)
    else:
        verify(work_db, None, VerifyConfig(min_num_inliers=conf.min_num_inliers, num_threads=conf.num_threads))
        from .database import read_verified_matches

        ver = read_verified_matches(work_db)
        vstats = {"pairs": counts["pairs"], "pairs_verified": sum(len(m) >= conf.min_num_inliers for m in ver.values()),
                  "matches": counts["matches"], "inliers": int(sum(len(m) for m in ver.values()))}
    logger.info("triangulate: %d of %d pairs verified (%s), %d of %d matches kept", vstats["pairs_verified"],
                vstats["pairs"], conf.verification, vstats["inliers"], vstats["matches"])
    if vstats["pairs_verified"] == 0:
        raise NothingReconstructed(f"no pair of {database_path} has {conf.min_num_inliers} matches consistent "
                                   f"with the poses of {reference_model}")
    t2 = time.perf_counter()
    tmp = output_path / "sparse" / ".tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    rec = pycolmap.Reconstruction(model)  # a copy: the caller's model is not modified
    rec = pycolmap.triangulate_points(
        rec, str(work_db), str(image_path), str(tmp), clear_points=True,
        options=_pipeline_options(conf, image_path), refine_intrinsics=conf.refine_intrinsics,
    )
    shutil.rmtree(tmp)
    if rec.num_points3D() == 0:
        raise NothingReconstructed(f"no 3D point could be triangulated from {database_path} with the poses of "
                                   f"{reference_model}")
    out = output_path / "sparse" / "0"
    out.mkdir(parents=True)
    rec.write_binary(str(out))
    rec.write_text(str(out))
    stats = model_statistics(rec)
    t3 = time.perf_counter()
    key = config_hash({"config": to_dict(conf), "database": str(database_path.resolve()),
                       "model": str(reference_model.resolve())})
    write_config_json(
        output_path / "config.json", conf, stage="triangulate", key=key, complete=True,
        database_path=str(database_path), reference_model=str(reference_model), image_path=str(image_path),
        working_database=counts, verification=vstats, model=stats,
        timings={"database": round(t1 - t0, 3), "verification": round(t2 - t1, 3),
                 "triangulation": round(t3 - t2, 3), "total": round(t3 - t0, 3)},
    )
    logger.info("triangulate: %d points, %d observations, mean track length %.2f, mean reprojection error "
                "%.3f px -> %s", stats["num_points3D"], stats["num_observations"], stats["mean_track_length"],
                stats["mean_reprojection_error"], out)
    return out


# ----------------------------------------------------------------------------- CLI


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "triangulate",
        help="triangulate a database's matches with the fixed poses and intrinsics of a COLMAP model",
        description="Keep the camera poses and intrinsics of a reference COLMAP model and triangulate the "
        "keypoints/matches of a database (e.g. filled by `sem-sfm match --database_path`) with COLMAP's point "
        "triangulator. The database is not modified: OUT/database.db is a working copy built from the model.",
    )
    p.add_argument("--database_path", required=True, type=Path, help="COLMAP database with keypoints and matches")
    p.add_argument("--reference_model", required=True, type=Path, help="COLMAP model (text or binary) with the poses")
    p.add_argument("--image_path", required=True, type=Path, help="image folder (for point colours)")
    p.add_argument("--output_path", required=True, type=Path, help="output folder (OUT/sparse/0)")
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="base configuration")
    p.add_argument("--verification", choices=VERIFICATIONS, default=None,
                   help="poses: epipolar check with the known poses (default) | ransac: COLMAP's RANSAC")
    p.add_argument("--max_epipolar_error", type=float, default=None, help="poses: inlier threshold in pixels (4)")
    p.add_argument("--refine_intrinsics", action="store_true", default=None,
                   help="let bundle adjustment refine focal lengths and distortion (poses stay fixed)")
    p.add_argument("--num_threads", type=int, default=None, help="worker threads (-1 = all cores)")
    p.add_argument("--overwrite", action="store_true", help="replace sem-sfm's outputs in OUT")
    p.set_defaults(func=_cli)


def _cli(args: argparse.Namespace) -> int:
    over = {k: getattr(args, k) for k in ("verification", "max_epipolar_error", "refine_intrinsics", "num_threads")
            if getattr(args, k) is not None}
    conf = PRESETS.get_conf(args.preset, over)
    out = triangulate_model(args.database_path, args.reference_model, args.image_path, args.output_path, conf,
                            overwrite=args.overwrite)
    import json

    m = json.loads((args.output_path / "config.json").read_text())["model"]
    print(f"{m['num_points3D']} points, {m['num_observations']} observations, mean track length "
          f"{m['mean_track_length']:.2f}, mean reprojection error {m['mean_reprojection_error']:.3f} px")
    print(out)
    return 0


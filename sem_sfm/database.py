"""COLMAP databases: create one from an image folder, import keypoints and matches, read them back.

Every read and write of a COLMAP database in sem-sfm goes through this module (pycolmap's
``Database`` API, pycolmap 4.2).

* :func:`create_database` registers the images (ids 1..n in sorted name order), their cameras,
  and the rigs/frames COLMAP 4 needs for mapping (one rig per camera, one frame per image),
  using pycolmap's own image reader (``pycolmap.import_images``): EXIF focal-length prior where
  present, else ``default_focal_length_factor * max(width, height)``, as COLMAP does. No features.
  Cameras (:func:`plan_cameras`): ``AUTO`` (default) groups images as COLMAP's reader does, by
  size and EXIF make, model and focal length; a folder without any EXIF camera whose images all
  have one size gets one shared camera (rendered scenes, video frames, calibrated data sets).
* :func:`import_features` writes keypoints from ``features.h5`` (pixel-centre origin, shifted
  by +0.5 to COLMAP's pixel-corner origin) and the raw matches of ``matches.h5`` for every pair
  of a pairs file (or every pair in ``matches.h5``), in one transaction.
* :func:`read_keypoints`, :func:`read_matches`, :func:`read_verified_matches` read them back.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from .config import Presets, from_dict, to_dict, write_config_json
from .errors import SemSfmError
from .images import ImageScan, read_image, scan_for, usable_names

logger = logging.getLogger(__name__)

CAMERA_MODES = ("AUTO", "SINGLE", "PER_FOLDER", "PER_IMAGE")
KEYPOINT_SHIFT = 0.5  # pixel-centre origin (sem-sfm, hloc) -> pixel-corner origin (COLMAP)


@dataclass(frozen=True)
class DatabaseConfig:
    # AUTO: a camera per image size x EXIF make/model/focal length, as COLMAP's reader (images
    # without a complete EXIF camera get one each, unless none has one and all share one size:
    # then one shared camera) | SINGLE: one camera for all | PER_FOLDER: one per sub-folder | PER_IMAGE
    camera_mode: str = "AUTO"
    camera_model: str = "SIMPLE_RADIAL"  # any COLMAP camera model name (PINHOLE, OPENCV, ...)
    camera_params: str | None = None  # "f,cx,cy[,k...]" in the model's parameter order; None = EXIF / default
    default_focal_length_factor: float = 1.2  # focal = factor * max(w, h) for images without EXIF focal length


PRESETS = Presets(
    DatabaseConfig,
    {
        "default": {},
        "single": {"camera_mode": "SINGLE"},
        "per_folder": {"camera_mode": "PER_FOLDER"},
        "per_image": {"camera_mode": "PER_IMAGE"},
    },
)


def _pycolmap():
    import pycolmap

    return pycolmap


@contextlib.contextmanager
def _quiet_colmap() -> Iterator[None]:
    """Silence COLMAP's own error log lines: sem-sfm reports the problem itself."""
    pycolmap = _pycolmap()
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(old, 3)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


@contextlib.contextmanager
def open_database(database_path: str | os.PathLike, must_exist: bool = True):
    """Open a COLMAP database; a missing or unreadable file is a :class:`SemSfmError`."""
    pycolmap = _pycolmap()
    path = Path(database_path)
    if must_exist and not path.is_file():
        raise SemSfmError(f"database {path} does not exist")
    try:
        db = pycolmap.Database.open(str(path))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError for a non-sqlite file
        raise SemSfmError(f"cannot open database {path}: {e}") from None
    try:
        yield db
    finally:
        db.close()


def check_config(conf: DatabaseConfig) -> None:
    """Raise :class:`SemSfmError` for an unknown camera mode/model or parameters that do not fit the model."""
    pycolmap = _pycolmap()
    if conf.camera_mode not in CAMERA_MODES:
        raise SemSfmError(f"unknown camera_mode {conf.camera_mode!r} (known: {', '.join(CAMERA_MODES)})")
    models = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
    if conf.camera_model not in models:
        raise SemSfmError(f"unknown camera_model {conf.camera_model!r} (known: {', '.join(models)})")
    if conf.default_focal_length_factor <= 0:
        raise SemSfmError(f"default_focal_length_factor must be positive, got {conf.default_focal_length_factor}")
    if conf.camera_params is not None:
        cam = pycolmap.Camera.create_from_model_name(0, conf.camera_model, 1.0, 100, 100)
        info = cam.params_info
        try:
            values = [float(v) for v in conf.camera_params.split(",")]
        except ValueError:
            raise SemSfmError(
                f"camera_params {conf.camera_params!r}: expected comma-separated numbers ({info})"
            ) from None
        if len(values) != len(cam.params):
            raise SemSfmError(
                f"camera_params {conf.camera_params!r}: {conf.camera_model} takes {len(cam.params)} "
                f"parameters ({info}), got {len(values)}"
            )


def _sizes_of(image_path: Path, names: Sequence[str], scan: ImageScan | None) -> dict[str, tuple[int, int]]:
    from .images import image_size

    sizes = dict(scan.sizes) if scan is not None else {}
    return {n: tuple(sizes[n]) if n in sizes else image_size(image_path / n) for n in names}


def plan_cameras(image_path: str | os.PathLike, names: Sequence[str], camera_mode: str,
                 scan: ImageScan | None = None) -> str:
    """The camera mode to give COLMAP's image reader for ``camera_mode`` on these images.

    ``AUTO`` is COLMAP's own AUTO (a camera per image size x EXIF make/model/focal length, a
    camera of its own for an image without all three), except for a folder where no image has a
    complete EXIF camera and all have one size: those share one camera (``SINGLE``): a rendered
    scene, video frames or a calibrated data set, where COLMAP would make one camera per image.
    Other modes are passed on as they are. ``scan``: a :func:`sem_sfm.images.scan_images` of
    ``image_path`` (read when not given).
    """
    if camera_mode != "AUTO":
        return camera_mode
    from .images import scan_images

    image_path = Path(image_path)
    scan = scan if scan is not None else scan_images(image_path)
    if any(scan.exif.get(n) is not None and scan.exif[n].key is not None for n in names):
        return "AUTO"
    return "SINGLE" if len(set(_sizes_of(image_path, names, scan).values())) <= 1 else "AUTO"


def _plural(n: int, word: str) -> str:
    return f"{n} {word}{'' if n == 1 else 's'}"


def describe_cameras(camera_mode: str, colmap_mode: str, names: Sequence[str], camera_of: dict[str, int],
                     sizes: dict[str, tuple[int, int]], scan: ImageScan | None) -> str:
    """``"3 cameras (AUTO: 2 sizes x 2 EXIF cameras; ...)"``: how many cameras, and why."""
    n = len(set(camera_of.values()))
    head = _plural(n, "camera")
    if camera_mode == "AUTO":
        if colmap_mode == "SINGLE":
            return f"{head} (AUTO: one size, no EXIF camera: shared)"
        exif = scan.exif if scan is not None else {}
        keyed = [m for m in names if exif.get(m) is not None and exif[m].key is not None]
        bare = len(names) - len(keyed)
        parts = []
        if keyed:
            parts.append(f"{_plural(len({sizes[m] for m in keyed}), 'size')} x "
                         f"{_plural(len({exif[m].key for m in keyed}), 'EXIF camera')}")
        if bare:
            what = "image" if bare == 1 else "images"
            if keyed:
                parts.append(f"{bare} {what} without EXIF camera: one each")
            else:
                parts.append(f"no EXIF camera, {_plural(len(set(sizes.values())), 'size')}: one per image")
        expected = len({(exif[m].key, sizes[m]) for m in keyed}) + bare
        if expected != n:  # COLMAP's reader saw EXIF that sem-sfm's (JPEG only) does not, e.g. in a TIFF
            parts.append(f"COLMAP's reader grouped by EXIF of non-JPEG files: {expected} expected")
        return f"{head} (AUTO: {'; '.join(parts)})"
    if camera_mode == "PER_FOLDER":
        folders = {m.rsplit("/", 1)[0] if "/" in m else "." for m in names}
        return f"{head} (PER_FOLDER: {_plural(len(folders), 'folder')})"
    return f"{head} ({camera_mode})"


def camera_summary(database_path: str | os.PathLike) -> str | None:
    """The camera line :func:`create_database` recorded for ``database_path`` (``None`` if none)."""
    import json

    try:
        rec = json.loads(config_path_for(database_path).read_text())
    except (OSError, ValueError):
        return None
    return (rec.get("cameras") or {}).get("summary")


def config_path_for(database_path: str | os.PathLike) -> Path:
    """Where :func:`create_database` records its configuration: ``<database>.config.json``."""
    p = Path(database_path)
    return p.with_name(p.name + ".config.json")


def _remove_sqlite_side_files(path: Path) -> None:
    for suffix in ("-wal", "-shm", "-journal"):
        side = path.with_name(path.name + suffix)
        if side.exists():
            side.unlink()


def create_database(
    image_path: str | os.PathLike,
    database_path: str | os.PathLike,
    conf: DatabaseConfig | None = None,
    image_list: Sequence[str] | None = None,
    overwrite: bool = False,
    scan: ImageScan | None = None,
) -> Path:
    """Create a COLMAP database holding the images of ``image_path`` and their cameras.

    ``image_list``: image names to include (default: all usable images of the scan). ``scan``: a
    :func:`sem_sfm.images.scan_images` of ``image_path`` already made (names, sizes, EXIF),
    read again when not given. Cameras follow ``conf.camera_mode`` (:func:`plan_cameras`); how
    many were made and why is logged and recorded in ``<database>.config.json`` (``cameras``,
    :func:`camera_summary`). Image ids are 1..n in sorted name order. The database is built in a
    temporary file and moved into place only when complete, so an existing database is never damaged; it is replaced only with
    ``overwrite=True``. Raises :class:`SemSfmError` for a missing/empty folder, a file that is
    not a decodable image, images of different sizes in one SINGLE/PER_FOLDER camera, or an
    existing output. Returns ``database_path``.
    """
    pycolmap = _pycolmap()
    conf = conf or DatabaseConfig()
    check_config(conf)
    image_path, database_path = Path(image_path), Path(database_path)
    scan = scan_for(image_path, scan)  # one walk of the folder when run on its own
    names = list(usable_names(scan, image_path))  # raises for a folder without a usable image
    if image_list is not None:
        missing = sorted(set(image_list) - set(names))
        if missing:
            raise SemSfmError(f"image(s) not found in {image_path}: {', '.join(missing[:5])}")
        names = sorted(set(image_list))
    if database_path.exists() and not overwrite:
        raise SemSfmError(f"database {database_path} exists; pass --overwrite to replace it")
    if database_path.is_dir():
        raise SemSfmError(f"database path {database_path} is a folder")
    database_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = database_path.with_name(f".{database_path.name}.tmp{os.getpid()}")
    for p in (tmp, *(tmp.with_name(tmp.name + s) for s in ("-wal", "-shm", "-journal"))):
        if p.exists():
            p.unlink()
    options = pycolmap.ImageReaderOptions(
        camera_model=conf.camera_model,
        camera_params=conf.camera_params or "",
        default_focal_length_factor=conf.default_focal_length_factor,
    )
    colmap_mode = plan_cameras(image_path, names, conf.camera_mode, scan)
    try:
        pycolmap.Database.open(str(tmp)).close()
        logger.info("database: reading %d images of %s", len(names), image_path)
        with _quiet_colmap():
            pycolmap.import_images(
                str(tmp), str(image_path), camera_mode=pycolmap.CameraMode.__members__[colmap_mode],
                image_names=names, options=options,
            )
        with open_database(tmp) as db:
            images = {im.name: im for im in db.read_all_images()}
            cameras = {c.camera_id: c for c in db.read_all_cameras()}
            num_rigs, num_frames = db.num_rigs(), db.num_frames()
        _check_imported(image_path, names, images, conf)
        if num_frames != len(names) or num_rigs != len(cameras):  # pragma: no cover - COLMAP's reader makes them
            raise SemSfmError(f"internal error: {database_path} has {num_rigs} rigs and {num_frames} frames for "
                              f"{len(cameras)} cameras and {len(names)} images")
        ids = [images[n].image_id for n in names]
        if ids != list(range(1, len(names) + 1)):  # pragma: no cover - pycolmap sorts by name
            raise SemSfmError(f"internal error: image ids of {database_path} are not in name order")
        if database_path.exists():
            database_path.unlink()
        _remove_sqlite_side_files(database_path)
        os.replace(tmp, database_path)
    finally:
        if tmp.exists():
            tmp.unlink()
        _remove_sqlite_side_files(tmp)
    priors = sum(bool(c.has_prior_focal_length) for c in cameras.values())
    camera_of = {n: int(images[n].camera_id) for n in names}
    sizes = _sizes_of(image_path, names, scan)
    summary = describe_cameras(conf.camera_mode, colmap_mode, names, camera_of, sizes, scan)
    groups = []
    for cid in sorted(cameras):
        members = [n for n in names if camera_of[n] == cid]
        cam, exif = cameras[cid], scan.exif.get(members[0]) if members else None
        groups.append({"camera_id": int(cid), "width": int(cam.width), "height": int(cam.height),
                       "exif": exif.as_dict() if exif is not None else None,
                       "prior_focal_length": bool(cam.has_prior_focal_length),
                       "focal_length_px": float(cam.params[0]), "num_images": len(members), "images": members})
    write_config_json(
        config_path_for(database_path), conf, image_path=str(image_path), num_images=len(names),
        num_cameras=len(cameras), num_cameras_with_exif_focal=priors,
        cameras={"mode": conf.camera_mode, "colmap_mode": colmap_mode, "summary": summary, "groups": groups},
    )
    logger.info(
        "database: %s with %d images, %s, model %s (%d with EXIF focal length)",
        database_path, len(names), summary, conf.camera_model, priors,
    )
    return database_path


def _check_imported(image_path: Path, names: list[str], images: dict, conf: DatabaseConfig) -> None:
    """Explain images that COLMAP's reader skipped."""
    missing = [n for n in names if n not in images]
    if not missing:
        return
    for n in missing:
        read_image(image_path / n)  # raises SemSfmError naming the file if it is not an image
    if conf.camera_mode in ("SINGLE", "PER_FOLDER"):
        from .images import image_size

        sizes = {}
        for n in names:
            folder = n.rsplit("/", 1)[0] if conf.camera_mode == "PER_FOLDER" and "/" in n else ""
            sizes.setdefault(folder, {})[n] = image_size(image_path / n)
        for folder, per in sizes.items():
            if len(set(per.values())) > 1:
                a, b = sorted(per, key=lambda k: per[k])[0], sorted(per, key=lambda k: per[k])[-1]
                raise SemSfmError(
                    f"images {image_path / a} ({per[a][0]}x{per[a][1]}) and {image_path / b} "
                    f"({per[b][0]}x{per[b][1]}) differ in size but share one camera "
                    f"(camera_mode {conf.camera_mode}); use --camera_mode AUTO (the default: a camera "
                    f"per size and EXIF camera) or PER_IMAGE"
                )
    raise SemSfmError(f"COLMAP could not read image(s) {', '.join(str(image_path / n) for n in missing[:5])}")


def image_ids(database_path: str | os.PathLike) -> dict[str, int]:
    """``{image name: image id}`` of a database."""
    with open_database(database_path) as db:
        return {im.name: int(im.image_id) for im in db.read_all_images()}


def import_features(
    database_path: str | os.PathLike,
    features_path: str | os.PathLike,
    matches_path: str | os.PathLike,
    pairs_path: str | os.PathLike | None = None,
    replace: bool = False,
) -> Path:
    """Write keypoints and raw matches from hloc-layout h5 files into an existing database.

    Keypoints of every image in ``features_path`` are written shifted by +0.5 (pixel-centre to
    COLMAP's pixel-corner origin). Matches are written for every pair of ``pairs_path``, or of
    ``matches_path`` if no pairs file is given. Pairs without any match, and pairs of the pairs
    file that ``matches_path`` does not hold, are skipped (with a warning for the latter; none
    found at all is an error). All input is read and checked before the first write, and the
    writes are one transaction: on an input error the database is unchanged.

    Refuses (:class:`SemSfmError`) an image of the h5 that is not in the database, a pair whose
    image has no keypoints or no matches entry, match indices out of range, and a database that
    already holds keypoints or matches for these images unless ``replace=True`` (which also
    drops the now stale matches and two-view geometries of the replaced images).
    Returns ``database_path``.
    """
    from tqdm import tqdm

    from . import h5io
    from .pairs import read_pairs

    pycolmap = _pycolmap()
    database_path, features_path, matches_path = Path(database_path), Path(features_path), Path(matches_path)
    with open_database(database_path) as db:
        ids = {im.name: int(im.image_id) for im in db.read_all_images()}
        feat_names = h5io.list_features(features_path)
        if not feat_names:
            raise SemSfmError(f"features file {features_path} holds no keypoints")
        unknown = [n for n in feat_names if n not in ids]
        if unknown:
            raise SemSfmError(
                f"image {unknown[0]!r} of {features_path} is not in database {database_path}"
                + (f" (and {len(unknown) - 1} more)" if len(unknown) > 1 else "")
            )
        if pairs_path is not None:
            pairs = read_pairs(pairs_path, list(ids))
        else:
            pairs = h5io.list_matches_pairs(matches_path, list(ids))
            bad = [n for p in pairs for n in p if n not in ids]
            if bad:
                raise SemSfmError(f"image {bad[0]!r} of {matches_path} is not in database {database_path}")
        if pairs_path is not None:
            # Pairs that the matcher left out (e.g. no match survived) are skipped, not an error;
            # a pairs file none of whose pairs is in matches.h5 means the wrong files were given.
            with h5io.open_h5(matches_path, "r") as mf:
                found = [p for p in pairs if h5io.has_matches(mf, *p)]
            if pairs and not found:
                raise SemSfmError(f"h5 file {matches_path} holds none of the {len(pairs)} pairs of {pairs_path}")
            if len(found) < len(pairs):
                missing = [p for p in pairs if p not in set(found)]
                logger.warning(
                    "import: %d of %d pairs of %s have no entry in %s (skipped), e.g. %s %s",
                    len(missing), len(pairs), pairs_path, matches_path, *missing[0],
                )
            pairs = found
        have = set(feat_names)
        for a, b in pairs:
            for n in (a, b):
                if n not in have:
                    raise SemSfmError(
                        f"image {n!r} of pair {a!r} {b!r} in {matches_path} has no keypoints in {features_path}"
                    )

        existing = [n for n in feat_names if db.exists_keypoints(ids[n])]
        if existing and not replace:
            raise SemSfmError(
                f"database {database_path} already has keypoints for {len(existing)} of these images "
                f"(e.g. {existing[0]!r}); use a new database or replace them"
            )
        replaced = {ids[n] for n in existing}
        stale: list[tuple[int, int]] = []
        if replace:
            pair_ids, _ = db.read_num_matches()
            tvg_ids, _ = db.read_two_view_geometry_num_inliers()
            for pid in set(pair_ids) | set(tvg_ids):
                i, j = pycolmap.pair_id_to_image_pair(pid)
                if i in replaced or j in replaced:
                    stale.append((i, j))
        stale_set = {frozenset(p) for p in stale}
        for a, b in pairs:
            i, j = ids[a], ids[b]
            if frozenset((i, j)) not in stale_set and (db.exists_matches(i, j) or db.exists_two_view_geometry(i, j)):
                if not replace:
                    raise SemSfmError(
                        f"database {database_path} already has matches for {a!r} {b!r}; use a new database or replace them"
                    )
                stale.append((i, j))

        # Read everything first so that a bad h5 entry leaves the database untouched.
        keypoints = {}
        with h5io.open_h5(features_path, "r") as ff:
            for n in tqdm(feat_names, desc="import keypoints", disable=len(feat_names) < 50):
                keypoints[n] = h5io.read_features(ff, n)[0]
        matches = {}
        with h5io.open_h5(matches_path, "r") as mf:
            for a, b in tqdm(pairs, desc="import matches", disable=len(pairs) < 50):
                m, _ = h5io.read_match_indices(mf, a, b)
                if len(m) and (m[:, 0].max() >= len(keypoints[a]) or m[:, 1].max() >= len(keypoints[b])):
                    raise SemSfmError(
                        f"{matches_path}: matches of {a!r} {b!r} index keypoints beyond the "
                        f"{len(keypoints[a])} / {len(keypoints[b])} of {features_path}"
                    )
                if len(m):
                    matches[(a, b)] = m.astype(np.uint32)

        with pycolmap.DatabaseTransaction(db):
            for i, j in stale:
                if db.exists_matches(i, j):
                    db.delete_matches(i, j)
                if db.exists_two_view_geometry(i, j):
                    db.delete_two_view_geometry(i, j)
            for n, kp in keypoints.items():
                shifted = np.ascontiguousarray(kp + KEYPOINT_SHIFT, dtype=np.float32)
                if db.exists_keypoints(ids[n]):
                    db.update_keypoints(ids[n], shifted)
                else:
                    db.write_keypoints(ids[n], shifted)
            for (a, b), m in matches.items():
                db.write_matches(ids[a], ids[b], np.ascontiguousarray(m))
    write_config_json(
        database_path.with_name(database_path.name + ".import.json"),
        {"features_path": str(features_path), "matches_path": str(matches_path),
         "pairs_path": str(pairs_path) if pairs_path else None, "replace": replace},
        num_images=len(keypoints), num_pairs=len(pairs), num_pairs_with_matches=len(matches),
        num_matches=int(sum(len(m) for m in matches.values())),
    )
    logger.info(
        "import: %d images, %d pairs (%d with matches, %d matches) into %s",
        len(keypoints), len(pairs), len(matches), sum(len(m) for m in matches.values()), database_path,
    )
    return database_path


def read_keypoints(database_path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``{name: keypoints (N, 2) float32}`` as stored: COLMAP's pixel-CORNER origin (sem-sfm's + 0.5)."""
    with open_database(database_path) as db:
        out = {}
        for im in db.read_all_images():
            if db.exists_keypoints(im.image_id):
                out[im.name] = np.asarray(db.read_keypoints(im.image_id))[:, :2].astype(np.float32)
        return out


def _pairs_by_name(db, pair_ids) -> dict[int, tuple[str, str, int, int]]:
    pycolmap = _pycolmap()
    names = {int(im.image_id): im.name for im in db.read_all_images()}
    out = {}
    for pid in pair_ids:
        i, j = pycolmap.pair_id_to_image_pair(pid)
        out[pid] = (names[i], names[j], i, j)
    return out


def read_matches(database_path: str | os.PathLike) -> dict[tuple[str, str], np.ndarray]:
    """``{(name0, name1): (M, 2) int64 keypoint indices}`` of the raw matches (name0 has the smaller id)."""
    with open_database(database_path) as db:
        pair_ids, _ = db.read_num_matches()
        out = {}
        for pid, (a, b, i, j) in _pairs_by_name(db, pair_ids).items():
            out[(a, b)] = np.asarray(db.read_matches(i, j)).astype(np.int64).reshape(-1, 2)
        return out


def read_verified_matches(database_path: str | os.PathLike) -> dict[tuple[str, str], np.ndarray]:
    """``{(name0, name1): (M, 2) int64}`` inlier matches of the two-view geometries (after verification)."""
    with open_database(database_path) as db:
        pair_ids, _ = db.read_two_view_geometry_num_inliers()
        out = {}
        for pid, (a, b, i, j) in _pairs_by_name(db, pair_ids).items():
            tvg = db.read_two_view_geometry(i, j)
            out[(a, b)] = np.asarray(tvg.inlier_matches).astype(np.int64).reshape(-1, 2)
        return out


# ----------------------------------------------------------------------------- CLI


def _cli_database(args: argparse.Namespace) -> int:
    base = PRESETS.get_conf(args.preset)
    overrides = {k: getattr(args, k) for k in ("camera_mode", "camera_model", "camera_params")
                 if getattr(args, k) is not None}
    conf = from_dict(DatabaseConfig, {**to_dict(base), **overrides})
    create_database(args.image_path, args.database_path, conf, overwrite=args.overwrite)
    return 0


def _cli_import(args: argparse.Namespace) -> int:
    import_features(args.database_path, args.features_path, args.matches_path, args.pairs_path, replace=args.replace)
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "database",
        help="create a COLMAP database with the images and cameras of a folder",
        description="Create a COLMAP database (images, cameras, rigs/frames; no features) from an image folder.",
    )
    p.add_argument("--image_path", required=True, help="image folder")
    p.add_argument("--database_path", required=True, help="database file to create")
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="base configuration")
    p.add_argument("--camera_mode", default=None, choices=CAMERA_MODES,
                   help="cameras shared by: AUTO (default) = a camera per image size x EXIF make/model/focal "
                   "length, as COLMAP (one shared camera when no image has EXIF and all have one size); "
                   "SINGLE = one for all; PER_FOLDER; PER_IMAGE")
    p.add_argument("--camera_model", default=None, help="COLMAP camera model (default SIMPLE_RADIAL)")
    p.add_argument(
        "--camera_params", default=None,
        help="known intrinsics 'f,cx,cy[,k...]' in the model's order (default: EXIF focal, else 1.2*max(w,h))",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing database")
    p.set_defaults(func=_cli_database)

    q = subparsers.add_parser(
        "import",
        help="import keypoints and matches (hloc-layout features.h5 / matches.h5) into a database",
        description="Write keypoints (+0.5 to COLMAP's pixel-corner origin) and raw matches into a database.",
    )
    q.add_argument("--database_path", required=True, help="database made by 'sem-sfm database'")
    q.add_argument("--features_path", required=True, help="features.h5: /<name>/keypoints (N,2)")
    q.add_argument("--matches_path", required=True, help="matches.h5: /<pair>/matches0 (N0,)")
    q.add_argument("--pairs_path", default=None, help="import only these pairs (default: all pairs of matches.h5)")
    q.add_argument("--replace", action="store_true", help="replace keypoints/matches already in the database")
    q.set_defaults(func=_cli_import)

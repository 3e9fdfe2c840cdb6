"""SEM inside an existing COLMAP workflow: match into a user's database, pairs from a model's covisibility.

:func:`match_into_database` takes a COLMAP database that already holds the images and cameras
(made by ``colmap feature_extractor``, ``pycolmap.extract_features`` or ``sem-sfm database``) and
adds SEM's keypoints and matches for those images, chaining the stages of sem-sfm::

    pairs (exhaustive | sequential | covisibility of a model | a pairs file | any registered mode)
      -> SEM over the pairs      (sem_sfm.match.run_match  -> OUT/matches_raw.h5)
      -> tracks                  (sem_sfm.tracks.run_tracks -> OUT/features.h5, OUT/matches.h5)
      -> import into the database (sem_sfm.database.import_features, keypoints + 0.5)

Image ids, camera ids, cameras, rigs, frames and pose priors of the database are never changed;
only its features are written. A database that already holds features (keypoints, descriptors,
matches or two-view geometries, e.g. COLMAP's SIFT) is refused unless ``replace_features``; then
it is first copied to ``<database>.bak-<UTC timestamp>`` (SQLite's online backup, so the copy is
consistent) and all of its old features are removed before SEM's are written, so that no SIFT
descriptor or match is left pointing at keypoints that no longer exist. If the import fails after
that, the database is restored from the backup. Afterwards ``sem-sfm verify`` + ``sem-sfm map``
(or ``colmap mapper``, which verifies nothing: run ``sem-sfm verify`` first) reconstruct it.

Command line (flags added to ``sem-sfm match``)::

    sem-sfm match --database_path EXISTING.db --image_path DIR [--output_path WORK_DIR] \
        [--replace-features] [--pairs exhaustive|sequential|covisibility] [--reference_model MODEL]
        [--pairs_path pairs.txt] [--overlap 10] [--num_covisible 20] [SEM flags of sem-sfm match]

Without ``--output_path`` SEM's cache is kept beside the database, in ``EXISTING.db.sem-sfm/``
(:func:`work_folder_for`), like COLMAP's matchers, which need nothing but the database.

Covisibility pairs: :func:`pairs_from_covisibility` pairs every image of a COLMAP model with the
``num_covisible`` images that observe the most 3D points in common with it (hloc's recipe); the
pairs mode ``covisibility`` (``sem-sfm pairs --reference_model MODEL_DIR --num_covisible N``)
exposes it, with the model folder given as the mode's input and ``PairsConfig.num_covisible`` as N.
"""

from __future__ import annotations

import argparse
import logging
import os
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from .config import Presets, from_dict, to_dict, write_config_json
from .errors import SemSfmError
from .hybrid import FEATURE_MODES, HybridConfig
from .match import MatchConfig
from .pairs import Pair, register_pairs_mode, unique_pairs, write_pairs
from .sift import SiftConfig
from .tracks import TracksConfig

logger = logging.getLogger(__name__)

RECORD_NAME = "match_into_database.json"  # written in the work folder


@dataclass(frozen=True)
class WorkflowConfig:
    """How :func:`match_into_database` chooses pairs and runs SEM and the track merge."""

    pairs: str = "exhaustive"  # exhaustive | sequential | covisibility | any registered pairs mode ("file" = pairs_path)
    overlap: int = 10  # sequential: each image is paired with the next `overlap` images in name order
    loop_closure_every: int = 0  # sequential: every N-th image is a keyframe paired with all keyframes (0 = off)
    num_covisible: int = 20  # covisibility: pair each image with its N most co-visible images of the model
    match: MatchConfig = field(default_factory=MatchConfig)  # SEM settings (sem_sfm.match)
    tracks: TracksConfig = field(default_factory=TracksConfig)  # dense matches -> keypoints (sem_sfm.tracks)
    # sem: SEM's keypoints and matches | sem+sift: COLMAP's SIFT keypoints and matches of the same pairs (extracted
    # into WORK/sift/) plus SEM's matches snapped to them (sem_sfm.hybrid), written into the database instead
    features: str = "sem"
    hybrid: HybridConfig = field(default_factory=HybridConfig)  # sem+sift: snapping and union
    sift: SiftConfig = field(default_factory=SiftConfig)  # sem+sift: SIFT extraction and matching


PRESETS = Presets(
    WorkflowConfig,
    {
        "default": {},
        "sequential": {"pairs": "sequential"},
        "covisibility": {"pairs": "covisibility"},
    },
)


# ----------------------------------------------------------------------------- covisibility pairs


def _load_model(model_path: str | os.PathLike):
    import pycolmap

    p = Path(model_path)
    if not p.is_dir():
        raise SemSfmError(f"reference model {p} is not a folder")
    if not any((p / f"images.{ext}").is_file() for ext in ("bin", "txt")):
        raise SemSfmError(f"reference model {p} holds no COLMAP model (images.bin / images.txt)")
    try:
        return pycolmap.Reconstruction(str(p))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError for a broken model
        raise SemSfmError(f"cannot read COLMAP model {p}: {e}") from None


def covisibility_counts(model) -> dict[tuple[int, int], int]:
    """``{(image_id_a, image_id_b): number of 3D points both observe}`` with ``a < b``."""
    counts: dict[tuple[int, int], int] = {}
    for p in model.points3D.values():
        ids = sorted({int(el.image_id) for el in p.track.elements})
        for i in range(len(ids)):
            for j in range(i + 1, len(ids)):
                key = (ids[i], ids[j])
                counts[key] = counts.get(key, 0) + 1
    return counts


def pairs_from_covisibility(
    model_path: str | os.PathLike, num_matched: int = 20, image_names: Sequence[str] | None = None
) -> list[Pair]:
    """Pairs of each image of a COLMAP model with its ``num_matched`` most co-visible images.

    Co-visibility of two images = the number of 3D points of the model observed in both. Images
    sharing no point are never paired. Ties are broken by image name; the result is unordered and
    unique (``a b`` == ``b a``), sorted by name. ``image_names`` restricts the images (model images
    outside it are ignored; names of it missing from the model get no pair and a warning).
    Raises :class:`SemSfmError` for a missing/unreadable model or a model without 3D points.
    """
    if num_matched < 1:
        raise SemSfmError(f"covisibility: num_matched must be at least 1, got {num_matched}")
    model = _load_model(model_path)
    if model.num_points3D() == 0:
        raise SemSfmError(
            f"reference model {model_path} has no 3D points: covisibility needs a reconstructed model "
            "(a model with poses only can be triangulated first with `sem-sfm triangulate`)"
        )
    name_of = {int(i): im.name for i, im in model.images.items()}
    keep = set(name_of.values()) if image_names is None else set(image_names)
    if image_names is not None:
        absent = sorted(keep - set(name_of.values()))
        if absent:
            logger.warning(
                "covisibility: %d image(s) are not in the model %s and get no pair (e.g. %s)",
                len(absent), model_path, absent[0],
            )
    neighbours: dict[str, list[tuple[int, str]]] = {}
    for (a, b), n in covisibility_counts(model).items():
        na, nb = name_of[a], name_of[b]
        if na in keep and nb in keep:
            neighbours.setdefault(na, []).append((n, nb))
            neighbours.setdefault(nb, []).append((n, na))
    pairs = []
    for name in sorted(neighbours):
        best = sorted(neighbours[name], key=lambda x: (-x[0], x[1]))[:num_matched]
        pairs += [tuple(sorted((name, other))) for _, other in best]
    return sorted(unique_pairs(pairs))


def _mode_covisibility(names, conf, image_path, pairs_path):
    if pairs_path is None:
        raise SemSfmError("pairs mode 'covisibility' needs the reference model folder as its input (--pairs_path MODEL)")
    return pairs_from_covisibility(pairs_path, conf.num_covisible, names)


register_pairs_mode("covisibility", _mode_covisibility)


# ----------------------------------------------------------------------------- database helpers


def backup_database(database_path: str | os.PathLike) -> Path:
    """Copy a database to ``<database>.bak-<YYYYmmdd-HHMMSS>`` (UTC; ``-1``, ``-2`` ... if taken).

    Uses SQLite's online backup, so the copy is consistent even with a journal or WAL beside the
    file. Returns the backup's path.
    """
    src = Path(database_path)
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    dst = src.with_name(f"{src.name}.bak-{stamp}")
    k = 1
    while dst.exists():
        dst = src.with_name(f"{src.name}.bak-{stamp}-{k}")
        k += 1
    _sqlite_copy(src, dst)
    return dst


def _sqlite_copy(src: Path, dst: Path) -> None:
    a = b = None
    try:
        a = sqlite3.connect(f"file:{src.resolve()}?mode=ro", uri=True)
        b = sqlite3.connect(str(dst))
        a.backup(b)
        b.execute("PRAGMA journal_mode=DELETE")  # a single self-contained file, no -wal beside it
    except sqlite3.Error as e:
        for c in (a, b):
            if c is not None:
                c.close()
        a = b = None
        if dst.exists():
            dst.unlink()
        raise SemSfmError(f"cannot copy database {src} to {dst}: {e}") from None
    finally:
        for c in (a, b):
            if c is not None:
                c.close()


def restore_database(backup: Path, database_path: Path) -> None:
    """Put ``backup`` back in place of ``database_path`` (atomically; stale -wal/-shm removed)."""
    tmp = database_path.with_name(database_path.name + ".restore-tmp")
    if tmp.exists():
        tmp.unlink()
    _sqlite_copy(backup, tmp)
    for suffix in ("-wal", "-shm", "-journal"):  # would be replayed onto the restored file
        side = database_path.with_name(database_path.name + suffix)
        if side.exists():
            side.unlink()
    os.replace(tmp, database_path)


def feature_counts(database_path: str | os.PathLike) -> dict[str, int]:
    """Rows of the feature tables of a database: images with keypoints / descriptors, matched and
    verified pairs (read with SQLite directly, read-only)."""
    path = Path(database_path)
    con = sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)
    try:
        out = {}
        for key, sql in (
            ("keypoints", "SELECT COUNT(*) FROM keypoints WHERE rows > 0"),
            ("descriptors", "SELECT COUNT(*) FROM descriptors WHERE rows > 0"),
            ("matches", "SELECT COUNT(*) FROM matches WHERE rows > 0"),
            ("two_view_geometries", "SELECT COUNT(*) FROM two_view_geometries"),
        ):
            out[key] = int(con.execute(sql).fetchone()[0])
        return out
    except sqlite3.Error as e:
        raise SemSfmError(f"cannot read database {path}: {e}") from None
    finally:
        con.close()


def read_database_layout(database_path: str | os.PathLike) -> dict:
    """What :func:`match_into_database` must leave unchanged: ``{"images": {name: (image_id,
    camera_id)}, "cameras": {camera_id: (model name, width, height, params tuple)}}``.

    Read with SQLite in read-only mode (opening a database with pycolmap writes to the file).
    """
    import pycolmap

    path = Path(database_path)
    if not path.is_file():
        raise SemSfmError(f"database {path} does not exist")
    try:
        con = sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)
    except sqlite3.Error as e:
        raise SemSfmError(f"cannot open database {path}: {e}") from None
    try:
        images = {str(n): (int(i), int(c)) for i, n, c in con.execute("SELECT image_id, name, camera_id FROM images")}
        cameras = {}
        for cid, model, w, h, params in con.execute("SELECT camera_id, model, width, height, params FROM cameras"):
            try:
                mname = pycolmap.CameraModelId(int(model)).name
            except ValueError:
                mname = str(model)
            cameras[int(cid)] = (mname, int(w), int(h), tuple(np.frombuffer(params or b"", np.float64).tolist()))
    except sqlite3.Error as e:
        raise SemSfmError(f"cannot read database {path}: not a COLMAP database ({e})") from None
    finally:
        con.close()
    return {"images": images, "cameras": cameras}


FEATURE_TABLES = ("keypoints", "descriptors", "matches", "two_view_geometries")


def non_feature_digest(database_path: str | os.PathLike) -> str:
    """SHA-1 of every table of a database except the feature tables (:data:`FEATURE_TABLES`):
    cameras, images, rigs, frames, pose priors, ... -- what matching into it must not change."""
    import hashlib

    path = Path(database_path)
    con = sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)
    try:
        tables = sorted(r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")
                        if r[0] not in FEATURE_TABLES and not r[0].startswith("sqlite_"))
        h = hashlib.sha1()
        for t in tables:
            h.update(t.encode())
            for row in con.execute(f'SELECT * FROM "{t}" ORDER BY rowid'):
                h.update(repr(row).encode())
        return h.hexdigest()
    except sqlite3.Error as e:
        raise SemSfmError(f"cannot read database {path}: {e}") from None
    finally:
        con.close()


def _check_images(database_path: Path, image_path: Path, layout: dict) -> list[str]:
    """Every database image must be a file of ``image_path`` with its camera's size."""
    from .images import image_size

    names = sorted(layout["images"])
    if not names:
        raise SemSfmError(f"database {database_path} holds no images (create it with `sem-sfm database` "
                          "or `colmap feature_extractor` first)")
    if not image_path.is_dir():
        raise SemSfmError(f"image folder {image_path} does not exist")
    missing = [n for n in names if not (image_path / n).is_file()]
    if missing:
        raise SemSfmError(
            f"image {missing[0]!r} of database {database_path} is not in {image_path}"
            + (f" (and {len(missing) - 1} more)" if len(missing) > 1 else "")
        )
    for n in names:
        _, cam_id = layout["images"][n]
        _, w, h, _ = layout["cameras"][cam_id]
        size = image_size(image_path / n)
        if size != (w, h):
            raise SemSfmError(
                f"image {image_path / n} is {size[0]}x{size[1]} but its camera {cam_id} in {database_path} "
                f"is {w}x{h}: the database was made from other (e.g. resized) images"
            )
    return names


def clear_features(database_path: str | os.PathLike) -> None:
    """Remove all keypoints, descriptors, matches and two-view geometries (one transaction)."""
    import pycolmap

    from .database import open_database

    with open_database(database_path) as db:
        with pycolmap.DatabaseTransaction(db):
            db.clear_two_view_geometries()
            db.clear_matches()
            db.clear_descriptors()
            db.clear_keypoints()


# ----------------------------------------------------------------------------- the stage


def _compute_pairs(conf: WorkflowConfig, image_path: Path, output_path: Path, names: list[str],
                   pairs_path: Path | None, reference_model: Path | None) -> tuple[Path, list[Pair]]:
    from . import pairs as pairs_mod

    target = output_path / "pairs.txt"
    if pairs_path is not None:
        pairs = pairs_mod.read_pairs(pairs_path, names)
        source = f"file {pairs_path}"
    elif conf.pairs == "covisibility":
        if reference_model is None:
            raise SemSfmError("pairs 'covisibility' needs a reference model (--reference_model MODEL)")
        pairs = pairs_from_covisibility(reference_model, conf.num_covisible, names)
        source = f"covisibility of {reference_model} (top {conf.num_covisible})"
    elif conf.pairs == "file":
        raise SemSfmError("pairs 'file' needs a pairs file (--pairs_path)")
    else:
        if conf.pairs not in pairs_mod.pairs_modes():
            raise SemSfmError(f"unknown pairs mode {conf.pairs!r} (known: {', '.join(pairs_mod.pairs_modes())})")
        pconf = pairs_mod.PairsConfig(mode=conf.pairs, overlap=conf.overlap,
                                      loop_closure_every=conf.loop_closure_every)
        tmp = output_path / ".pairs_mode.txt"
        pairs_mod.main(pconf, image_path, tmp, image_list=names, overwrite=True)
        pairs = pairs_mod.read_pairs(tmp, names)
        tmp.unlink()
        pairs_mod.config_path_for(tmp).unlink(missing_ok=True)
        source = f"{conf.pairs} pairs of the database's images"
    if not pairs:
        raise SemSfmError(f"no image pairs to match ({source})")
    old = None
    if target.is_file():
        try:
            old = pairs_mod.read_pairs(target, names)
        except SemSfmError:
            old = None
    if old != pairs:  # rewrite only when changed, so later caches keyed on it stay valid
        write_pairs(target, pairs)
    logger.info("workflow: %d pairs (%s) -> %s", len(pairs), source, target)
    return target, pairs


#: suffix of the default work folder of :func:`match_into_database`: ``database.db`` -> ``database.db.sem-sfm``
WORK_FOLDER_SUFFIX = ".sem-sfm"


def work_folder_for(database_path: str | os.PathLike) -> Path:
    """The default work folder (SEM's cache) of :func:`match_into_database`: ``<database>.sem-sfm``."""
    p = Path(database_path)
    return p.with_name(p.name + WORK_FOLDER_SUFFIX)


def match_into_database(
    database_path: str | os.PathLike,
    image_path: str | os.PathLike,
    output_path: str | os.PathLike | None,
    pairs_path: str | os.PathLike | None = None,
    conf: WorkflowConfig | None = None,
    reference_model: str | os.PathLike | None = None,
    replace_features: bool = False,
    raw_matches_path: str | os.PathLike | None = None,
    progress: bool = True,
    mask_path: str | os.PathLike | None = None,
) -> Path:
    """Add SEM keypoints and matches for the images of an existing COLMAP database; returns it.

    Args:
        database_path: an existing COLMAP database with images and cameras (ids are kept).
        image_path: the folder the database's image names are relative to.
        output_path: work folder for ``pairs.txt``, ``matches_raw.h5``, ``features.h5``,
            ``matches.h5`` (hloc layout), ``tracks.json`` and ``match_into_database.json``.
            SEM's results there are cached and resumable (see :func:`sem_sfm.match.run_match`).
            None: ``<database>.sem-sfm`` beside the database (:func:`work_folder_for`), as COLMAP's
            matchers need no folder of their own.
        pairs_path: match these pairs (names must be images of the database); else ``conf.pairs``.
        conf: pairing, SEM and merge settings.
        reference_model: COLMAP model for ``conf.pairs == "covisibility"``.
        replace_features: allow replacing features already in the database (backed up first).
        raw_matches_path: dense matches already computed in ``matches_raw.h5`` layout (by an
            earlier ``sem-sfm match`` or another dense matcher); SEM is then not run.
        mask_path: COLMAP-style masks (``MASK_PATH/<image name>.png``, zero = ignore) for SEM's
            matches (:func:`sem_sfm.match.run_match`).

    Raises :class:`SemSfmError` for a missing database or image, an image whose size differs from
    its camera's, a database holding features without ``replace_features``, or bad pairs. The
    database is not touched before all matches and tracks are computed.
    """
    from .database import import_features
    from .match import run_match
    from .tracks import run_tracks

    conf = conf or WorkflowConfig()
    database_path, image_path = Path(database_path), Path(image_path)
    output_path = work_folder_for(database_path) if output_path is None else Path(output_path)
    if not database_path.is_file():
        raise SemSfmError(f"database {database_path} does not exist")
    if output_path.exists() and not output_path.is_dir():
        raise SemSfmError(f"work folder {output_path} exists and is not a folder")
    t0 = time.perf_counter()
    layout = read_database_layout(database_path)
    digest = non_feature_digest(database_path)
    names = _check_images(database_path, image_path, layout)
    before = feature_counts(database_path)
    has_features = any(before.values())
    if has_features and not replace_features:
        raise SemSfmError(
            f"database {database_path} already holds features ({before['keypoints']} images with keypoints, "
            f"{before['matches']} matched pairs); pass --replace-features to replace them with SEM's "
            "(the database is backed up first)"
        )
    output_path.mkdir(parents=True, exist_ok=True)
    logger.info("workflow: SEM's cache (pairs, dense matches, tracks) for %s: %s", database_path, output_path)
    pairs_file, pairs = _compute_pairs(
        conf, image_path, output_path, names,
        Path(pairs_path) if pairs_path is not None else None,
        Path(reference_model) if reference_model is not None else None,
    )

    timings = {}
    t = time.perf_counter()
    if raw_matches_path is not None:
        raw = Path(raw_matches_path)
        if not raw.is_file():
            raise SemSfmError(f"raw matches file {raw} does not exist")
        logger.info("workflow: using the dense matches of %s (SEM not run)", raw)
    else:
        raw = run_match(image_path, pairs_file, output_path / "matches_raw.h5", conf.match, progress=progress,
                        mask_path=mask_path)
    timings["match"] = time.perf_counter() - t
    t = time.perf_counter()
    if conf.features not in FEATURE_MODES:
        raise SemSfmError(f"unknown features {conf.features!r} ({' | '.join(FEATURE_MODES)})")
    if conf.features == "sem+sift":  # SIFT of the same pairs (its own folder), SEM's matches snapped to it
        from .hybrid import run_hybrid
        from .sift import run_sift

        sift_db = run_sift(image_path, output_path / "sift", pairs_file, conf.sift, features_only=True,
                           mask_path=mask_path)
        timings["sift"] = time.perf_counter() - t
        t = time.perf_counter()
        from .hybrid import matcher_scales

        sizes = {n: layout["cameras"][layout["images"][n][1]][1:3] for n in names}  # (W, H) of each camera
        run_hybrid(raw, sift_db, output_path, conf.hybrid, conf.tracks, pairs=pairs, image_names=names,
                   scales=matcher_scales(sizes, conf.match.resize_max, conf.match.upsample))
    else:
        run_tracks(raw, output_path, conf.tracks, pairs=pairs)
    timings["tracks"] = time.perf_counter() - t
    features_h5, matches_h5 = output_path / "features.h5", output_path / "matches.h5"

    t = time.perf_counter()
    backup = None
    from .safety import sigint_deferred

    with sigint_deferred(f"writing SEM's features into {database_path}"):  # Ctrl-C: after the import
        if has_features:
            backup = backup_database(database_path)
            logger.warning("workflow: backed up %s to %s before replacing its features", database_path, backup)
            print(f"backup of {database_path}: {backup}")
        try:
            if has_features:
                clear_features(database_path)
            import_features(database_path, features_h5, matches_h5, pairs_file)
        except BaseException:
            if backup is not None:
                restore_database(backup, database_path)
                logger.error("workflow: import failed; %s restored from %s", database_path, backup)
            raise
    timings["import"] = time.perf_counter() - t
    if non_feature_digest(database_path) != digest:  # pragma: no cover - only feature tables are written
        raise SemSfmError(f"internal error: tables other than features of {database_path} changed; "
                          f"the backup is {backup}")
    after = feature_counts(database_path)
    timings["total"] = time.perf_counter() - t0
    write_config_json(
        output_path / RECORD_NAME, conf, database_path=str(database_path), image_path=str(image_path),
        pairs_path=str(pairs_file), reference_model=str(reference_model) if reference_model else None,
        raw_matches_path=str(raw), backup_path=str(backup) if backup else None, replaced=before if has_features else None,
        num_images=len(names), num_pairs=len(pairs), features=after,
        timings={k: round(v, 3) for k, v in timings.items()},
    )
    logger.info(
        "workflow: %s now holds SEM keypoints for %d of %d images and %d matched pairs (%.1f s)",
        database_path, after["keypoints"], len(names), after["matches"], timings["total"],
    )
    return database_path


# ----------------------------------------------------------------------------- CLI (flags of `sem-sfm match`)


def add_match_database_args(p: argparse.ArgumentParser) -> None:
    """The flags of ``sem-sfm match`` that match into an existing database (see the module doc)."""
    g = p.add_argument_group("matching into an existing COLMAP database")
    g.add_argument("--database_path", type=Path, default=None,
                   help="existing COLMAP database: add SEM keypoints/matches for its images (ids kept); "
                   "--output_path is then SEM's work folder (cache), by default DATABASE_PATH.sem-sfm beside "
                   "the database, and --pairs_path is optional")
    g.add_argument("--replace-features", dest="replace_features", action="store_true",
                   help="replace keypoints/matches already in the database (it is backed up first)")
    g.add_argument("--pairs", dest="pairs_mode", default=None,
                   help="pairs when no --pairs_path: exhaustive (default) | sequential | covisibility | ...")
    g.add_argument("--reference_model", type=Path, default=None, help="COLMAP model for --pairs covisibility")
    g.add_argument("--num_covisible", type=int, default=None, help="covisibility: pairs per image (default 20)")
    g.add_argument("--overlap", type=int, default=None, help="sequential: neighbours after each image (default 10)")
    g.add_argument("--raw_matches_path", type=Path, default=None,
                   help="use these dense matches (matches_raw.h5 layout) instead of running SEM")
    g.add_argument("--features", dest="features", choices=FEATURE_MODES, default=None,
                   help="sem (default): SEM's keypoints and matches; sem+sift: COLMAP's SIFT keypoints and matches of "
                   "the same pairs plus SEM's matches snapped to them (sem_sfm.hybrid)")


def cli_match_into_database(args: argparse.Namespace, match_conf: MatchConfig) -> int:
    """``sem-sfm match --database_path ...``: called by :func:`_cli_match` (this module's wrapper of
    ``sem-sfm match``)."""
    over = {"match": to_dict(match_conf)}
    if args.pairs_mode is not None:
        over["pairs"] = args.pairs_mode
    elif args.reference_model is not None and args.pairs_path is None:
        over["pairs"] = "covisibility"
    for k in ("num_covisible", "overlap", "features"):
        if getattr(args, k, None) is not None:
            over[k] = getattr(args, k)
    conf = from_dict(WorkflowConfig, {**to_dict(WorkflowConfig()), **over})
    work = Path(args.output_path) if args.output_path is not None else work_folder_for(args.database_path)
    if args.output_path is None:
        print(f"SEM's cache (pairs, dense matches, tracks; reused by a re-run): {work}")
    db = match_into_database(
        args.database_path, args.image_path, work, pairs_path=args.pairs_path, conf=conf,
        reference_model=args.reference_model, replace_features=args.replace_features,
        raw_matches_path=args.raw_matches_path, mask_path=getattr(args, "mask_path", None),
    )
    c = feature_counts(db)
    print(f"{db}: SEM keypoints for {c['keypoints']} images, {c['matches']} matched pairs; "
          f"next: sem-sfm verify --database_path {db} && sem-sfm map --database_path {db} ...")
    return 0


def add_cli(subparsers) -> None:
    """No subcommand of its own: importing this module registers the ``covisibility`` pairs mode,
    and this adds the database flags (:func:`add_match_database_args`) to ``sem-sfm match``, which
    must be registered before (``sem_sfm.cli.STAGE_MODULES`` lists ``sem_sfm.match`` first).

    The wiring lives here, not in :mod:`sem_sfm.match`, so that ``match`` (below) never imports
    this module (above it: it runs ``run_match``)."""
    p = subparsers.choices.get("match")
    if p is None:
        raise RuntimeError("sem_sfm.workflow.add_cli: register `sem-sfm match` (sem_sfm.match.add_cli) first")
    add_match_database_args(p)
    p.set_defaults(func=_cli_match)


def _cli_match(args: argparse.Namespace) -> int:
    """``sem-sfm match``: into a database with ``--database_path``, else :mod:`sem_sfm.match`'s own CLI."""
    from . import match

    if getattr(args, "database_path", None) is not None:
        return cli_match_into_database(args, match.conf_from_args(args))
    return match._cli(args)

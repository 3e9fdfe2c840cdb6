"""Export keypoints and matches for COLMAP's own importers (``colmap feature_importer`` /
``colmap matches_importer``), and the same import done with pycolmap.

``sem-sfm export --format colmap-matches-importer --input_path IN --output_path OUT`` reads

- a folder holding ``features.h5`` and ``matches.h5`` (hloc layout, as written by ``sem-sfm
  tracks`` or ``sem-sfm match --database_path``), or the path of such a ``matches.h5`` (its
  ``features.h5`` beside it): keypoints have sem-sfm's pixel-CENTRE origin and get +0.5;
- or a COLMAP database (``.db``): its keypoints (already COLMAP's pixel-corner origin) and its raw
  matches (``--matches verified``: the inlier matches of its two-view geometries),

and writes into ``OUT``:

``matches.txt``  COLMAP's match list (read by ``colmap matches_importer --match_list_path``)::

                     name0 name1
                     idx0 idx1          one line per match (keypoint indices, 0-based)
                     ...
                     <blank line>       between blocks

``pairs.txt``    ``name0 name1`` per line, the same pairs (for ``--match_type pairs`` or sem-sfm).
``keypoints/<image name>.txt``  COLMAP's SIFT text format for ``colmap feature_importer
                 --import_path OUT/keypoints``: a header ``N 128``, then ``x y scale orientation``
                 and 128 descriptor values per keypoint. SEM has no descriptors: they are zeros,
                 with scale 1 and orientation 0. Coordinates are COLMAP's (pixel-corner origin).
``export.json``  what was exported, from what.

COLMAP reads image names with ``>>``, so names with whitespace cannot be exported (an error names
the image). Then, with COLMAP::

    colmap feature_importer --database_path db --image_path images --import_path OUT/keypoints
    colmap matches_importer --database_path db --match_list_path OUT/matches.txt --match_type raw
    colmap mapper --database_path db --image_path images --output_path sparse

``--match_type raw`` writes the matches and runs COLMAP's two-view verification;
``--match_type inliers`` takes them as verified as they are. Without the colmap binary,
:func:`import_keypoints_text` + :func:`import_matches_text` (CLI ``sem-sfm matches_importer``) do
the same into an existing database with pycolmap, with the semantics of COLMAP 4's importer
(``raw``: raw matches + verification; ``inliers``: a two-view geometry holding the matches,
CALIBRATED when both cameras have a prior focal length, else UNCALIBRATED; a pair that already
has verified matches is skipped).
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np

from .config import atomic_write_text, write_config_json
from .errors import SemSfmError

logger = logging.getLogger(__name__)

FORMATS = ("colmap-matches-importer",)
MATCH_TYPES = ("raw", "inliers")
SIFT_DIM = 128  # COLMAP's feature text files must declare 128-dimensional descriptors
_OWNED = ("matches.txt", "pairs.txt", "keypoints", "export.json")


def _check_name(name: str, what: str) -> None:
    if not name or any(c.isspace() for c in name):
        raise SemSfmError(f"image name {name!r} of {what} contains whitespace: COLMAP's text importers "
                          "split names at spaces, so it cannot be exported (rename the image)")


# ----------------------------------------------------------------------------- text formats


def format_match_list(matches: Mapping[tuple[str, str], np.ndarray]) -> str:
    """COLMAP's match-list text of ``{(name0, name1): (M, 2) keypoint indices}`` (blocks as above)."""
    blocks = []
    for (a, b), m in matches.items():
        m = np.asarray(m, dtype=np.int64).reshape(-1, 2)
        body = "".join(f"{i} {j}\n" for i, j in m.tolist())
        blocks.append(f"{a} {b}\n{body}")
    return "\n".join(blocks)


def parse_match_list(path: str | os.PathLike) -> dict[tuple[str, str], np.ndarray]:
    """Read a match-list file as COLMAP does: ``{(name0, name1): (M, 2) int64}`` in file order.

    Lines are trimmed; blank lines between blocks are skipped; a block is a ``name0 name1``
    line followed by ``idx0 idx1`` lines up to a blank line or the end. A pair listed twice keeps
    its first block (COLMAP skips pairs already in the database). Raises :class:`SemSfmError`
    naming the file and line for anything else.
    """
    path = Path(path)
    if not path.is_file():
        raise SemSfmError(f"match list {path} does not exist")
    lines = path.read_text(encoding="utf-8").splitlines()
    out: dict[tuple[str, str], np.ndarray] = {}
    k = 0
    while k < len(lines):
        head = lines[k].strip()
        k += 1
        if not head:
            continue
        names = head.split()
        if len(names) != 2:
            raise SemSfmError(f"{path}:{k}: expected 'name0 name1', got {head!r}")
        rows = []
        while k < len(lines) and lines[k].strip():
            tok = lines[k].split()
            try:
                if len(tok) != 2:
                    raise ValueError
                i, j = int(tok[0]), int(tok[1])
                if i < 0 or j < 0:
                    raise ValueError
            except ValueError:
                raise SemSfmError(f"{path}:{k + 1}: expected two keypoint indices 'idx0 idx1', got {lines[k]!r}") from None
            rows.append((i, j))
            k += 1
        key = (names[0], names[1])
        if key in out or key[::-1] in out:
            logger.warning("%s: pair %s %s listed twice; the first block is kept", path, *key)
            continue
        out[key] = np.asarray(rows, dtype=np.int64).reshape(-1, 2)
    return out


def write_keypoints_text(path: str | os.PathLike, keypoints: np.ndarray) -> None:
    """COLMAP's SIFT text file of ``keypoints (N, 2)`` (COLMAP pixel-corner coordinates), zero descriptors.

    Coordinates are written with 9 significant digits, so float32 values read back exactly.
    """
    kp = np.asarray(keypoints, dtype=np.float32).reshape(-1, 2)
    zeros = " ".join(["0"] * SIFT_DIM)
    lines = [f"{len(kp)} {SIFT_DIM}"]
    lines += [f"{x:.9g} {y:.9g} 1 0 {zeros}" for x, y in kp.tolist()]
    atomic_write_text(path, "\n".join(lines) + "\n")


def read_keypoints_text(path: str | os.PathLike) -> np.ndarray:
    """``(N, 2) float32`` positions of a COLMAP SIFT text file (header ``N DIM``, DIM must be 128)."""
    path = Path(path)
    if not path.is_file():
        raise SemSfmError(f"keypoint file {path} does not exist")
    lines = path.read_text(encoding="utf-8").splitlines()
    try:
        n, dim = (int(v) for v in lines[0].split()[:2])
    except (IndexError, ValueError):
        raise SemSfmError(f"{path}:1: expected the header 'NUM_FEATURES 128'") from None
    if dim != SIFT_DIM:
        raise SemSfmError(f"{path}:1: descriptors must have {SIFT_DIM} dimensions (COLMAP), got {dim}")
    if len(lines) - 1 < n:
        raise SemSfmError(f"{path}: header says {n} features but the file has {len(lines) - 1} lines")
    out = np.empty((n, 2), np.float32)
    for k in range(n):
        tok = lines[k + 1].split()
        if len(tok) != 4 + dim:
            raise SemSfmError(f"{path}:{k + 2}: expected x y scale orientation and {dim} values, got {len(tok)} values")
        out[k] = (float(tok[0]), float(tok[1]))
    return out


# ----------------------------------------------------------------------------- reading the inputs


def _read_h5_input(input_path: Path) -> tuple[dict[str, np.ndarray], dict[tuple[str, str], np.ndarray], str]:
    from . import h5io
    from .database import KEYPOINT_SHIFT

    if input_path.is_dir():
        features, matches = input_path / "features.h5", input_path / "matches.h5"
    else:
        matches = input_path
        features = input_path.with_name("features.h5")
    for p in (features, matches):
        if not p.is_file():
            raise SemSfmError(f"export: {p} does not exist (expected features.h5 and matches.h5)")
    names = h5io.list_features(features)
    keypoints = {}
    with h5io.open_h5(features, "r") as f:
        for n in names:
            keypoints[n] = h5io.read_features(f, n)[0] + np.float32(KEYPOINT_SHIFT)
    pairs = h5io.list_matches_pairs(matches, names)
    out = {}
    with h5io.open_h5(matches, "r") as f:
        for a, b in pairs:
            for n in (a, b):
                if n not in keypoints:
                    raise SemSfmError(f"export: image {n!r} of a pair in {matches} has no keypoints in {features}")
            m, _ = h5io.read_match_indices(f, a, b)
            if len(m) and (m[:, 0].max() >= len(keypoints[a]) or m[:, 1].max() >= len(keypoints[b])):
                raise SemSfmError(f"export: matches of {a!r} {b!r} in {matches} index keypoints beyond {features}")
            out[(a, b)] = m
    return keypoints, out, f"{features} + {matches}"


def _read_db_input(input_path: Path, which: str):
    from .database import read_keypoints, read_matches, read_verified_matches

    keypoints = read_keypoints(input_path)
    matches = read_verified_matches(input_path) if which == "verified" else read_matches(input_path)
    return keypoints, matches, f"{which} matches of database {input_path}"


def export_colmap_matches_importer(
    input_path: str | os.PathLike,
    output_path: str | os.PathLike,
    matches: str = "raw",
    overwrite: bool = False,
    pairs: Iterable[tuple[str, str]] | None = None,
) -> Path:
    """Write ``matches.txt``, ``pairs.txt``, ``keypoints/`` and ``export.json`` into ``output_path``.

    Args:
        input_path: a folder with ``features.h5`` + ``matches.h5``, a ``matches.h5``, or a COLMAP
            database file.
        matches: for a database input, ``"raw"`` (its matches table) or ``"verified"`` (inliers
            of its two-view geometries). h5 inputs always give their (raw) matches.
        pairs: export only these pairs (default: all with at least one match).
        overwrite: replace a previous export in ``output_path`` (other files are never touched).

    Returns ``output_path``. Pairs without a match are left out (COLMAP would write empty entries).
    """
    input_path, output_path = Path(input_path), Path(output_path)
    if matches not in ("raw", "verified"):
        raise SemSfmError(f"export: matches must be 'raw' or 'verified', got {matches!r}")
    if not input_path.exists():
        raise SemSfmError(f"export: input {input_path} does not exist")
    is_db = input_path.is_file() and input_path.suffix.lower() in (".db", ".sqlite", ".sqlite3")
    if is_db:
        keypoints, found, source = _read_db_input(input_path, matches)
    else:
        if matches != "raw":
            raise SemSfmError("export: --matches verified needs a COLMAP database as input")
        keypoints, found, source = _read_h5_input(input_path)
    if pairs is not None:
        want = {frozenset(p) for p in pairs}
        found = {p: m for p, m in found.items() if frozenset(p) in want}
    found = {p: m for p, m in found.items() if len(m)}
    if not found:
        raise SemSfmError(f"export: {source} holds no matches to export")
    used = sorted({n for p in found for n in p})
    for n in used:
        _check_name(n, source)
    if output_path.exists() and not output_path.is_dir():
        raise SemSfmError(f"export: output {output_path} exists and is not a folder")
    present = [n for n in _OWNED if (output_path / n).exists()]
    if present and not overwrite:
        raise SemSfmError(f"export: {output_path} already holds an export ({', '.join(present)}); "
                          "pass --overwrite to replace it")
    for n in present:
        p = output_path / n
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    output_path.mkdir(parents=True, exist_ok=True)
    for n in used:
        write_keypoints_text(output_path / "keypoints" / f"{n}.txt", keypoints[n])
    atomic_write_text(output_path / "matches.txt", format_match_list(found))
    from .pairs import write_pairs

    write_pairs(output_path / "pairs.txt", list(found))
    write_config_json(
        output_path / "export.json",
        {"format": "colmap-matches-importer", "input_path": str(input_path), "matches": matches},
        source=source, num_images=len(used), num_pairs=len(found),
        num_matches=int(sum(len(m) for m in found.values())),
        keypoint_origin="pixel corner (COLMAP)",
    )
    logger.info("export: %d images, %d pairs, %d matches -> %s", len(used), len(found),
                sum(len(m) for m in found.values()), output_path)
    return output_path


# ----------------------------------------------------------------------------- importing (pycolmap)


def import_keypoints_text(database_path: str | os.PathLike, import_path: str | os.PathLike) -> dict[str, int]:
    """Write ``import_path/<name>.txt`` keypoints into the images of an existing database.

    The database images must have no keypoints yet (refused otherwise: replacing keypoints would
    invalidate matches); images without a text file are left alone. Descriptors in the files are
    not imported (SEM's are zeros). Returns ``{name: number of keypoints}``.
    """
    import pycolmap

    from .database import open_database

    import_path = Path(import_path)
    if not import_path.is_dir():
        raise SemSfmError(f"keypoint folder {import_path} does not exist")
    with open_database(database_path) as db:
        images = {im.name: int(im.image_id) for im in db.read_all_images()}
        todo = {n: import_path / f"{n}.txt" for n in images if (import_path / f"{n}.txt").is_file()}
        if not todo:
            raise SemSfmError(f"no keypoint file of the images of {database_path} in {import_path}")
        have = [n for n in todo if db.exists_keypoints(images[n])]
        if have:
            raise SemSfmError(f"database {database_path} already has keypoints for {len(have)} image(s) "
                              f"(e.g. {have[0]!r}); import into a database without features")
        kps = {n: read_keypoints_text(p) for n, p in todo.items()}
        with pycolmap.DatabaseTransaction(db):
            for n, kp in kps.items():
                db.write_keypoints(images[n], np.ascontiguousarray(kp, np.float32))
    return {n: len(k) for n, k in kps.items()}


def import_matches_text(
    database_path: str | os.PathLike,
    match_list_path: str | os.PathLike,
    match_type: str = "raw",
    verify_conf=None,
) -> dict[str, int]:
    """Import a match list into a database with the semantics of ``colmap matches_importer``.

    ``raw``: matches are written to the matches table and then verified with COLMAP's two-view
    geometry (:func:`sem_sfm.mapping.verify`, ``verify_conf``) on the imported pairs.
    ``inliers``: each pair gets a two-view geometry whose inlier matches are the listed matches
    (CALIBRATED if both cameras have a prior focal length, else UNCALIBRATED); no raw matches.
    Pairs whose verified matches already exist are skipped, as COLMAP does. Unlike COLMAP (which
    stops at an unknown image or reads out-of-range indices), an unknown image name or a keypoint
    index beyond the image's keypoints is an error and nothing is written.
    Returns counts ``{"pairs", "skipped", "matches"}``.
    """
    import pycolmap

    from .database import open_database

    if match_type not in MATCH_TYPES:
        raise SemSfmError(f"unknown match_type {match_type!r} (known: {', '.join(MATCH_TYPES)})")
    database_path = Path(database_path)
    blocks = parse_match_list(match_list_path)
    with open_database(database_path) as db:
        images = {im.name: im for im in db.read_all_images()}
        cams = {int(c.camera_id): c for c in db.read_all_cameras()}
        nkp = {}
        for (a, b), m in blocks.items():
            for n in (a, b):
                if n not in images:
                    raise SemSfmError(f"{match_list_path}: image {n!r} is not in database {database_path}")
                if n not in nkp:
                    nkp[n] = db.num_keypoints_for_image(images[n].image_id) if db.exists_keypoints(images[n].image_id) else 0
            if len(m) and (m[:, 0].max() >= nkp[a] or m[:, 1].max() >= nkp[b]):
                raise SemSfmError(f"{match_list_path}: matches of {a!r} {b!r} index keypoints beyond the "
                                  f"{nkp[a]} / {nkp[b]} keypoints in {database_path}")
        counts = {"pairs": 0, "skipped": 0, "matches": 0}
        imported = []
        with pycolmap.DatabaseTransaction(db):
            for (a, b), m in blocks.items():
                i, j = int(images[a].image_id), int(images[b].image_id)
                if db.exists_two_view_geometry(i, j) and len(db.read_two_view_geometry(i, j).inlier_matches):
                    counts["skipped"] += 1
                    continue
                mm = np.ascontiguousarray(m, dtype=np.uint32).reshape(-1, 2)
                if match_type == "raw":
                    if db.exists_matches(i, j):
                        db.delete_matches(i, j)
                    db.write_matches(i, j, mm)
                else:
                    tvg = pycolmap.TwoViewGeometry()
                    both = cams[int(images[a].camera_id)].has_prior_focal_length and \
                        cams[int(images[b].camera_id)].has_prior_focal_length
                    tvg.config = (pycolmap.TwoViewGeometryConfiguration.CALIBRATED if both
                                  else pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED)
                    tvg.inlier_matches = mm
                    if db.exists_two_view_geometry(i, j):
                        db.delete_two_view_geometry(i, j)
                    db.write_two_view_geometry(i, j, tvg)
                imported.append((a, b))
                counts["pairs"] += 1
                counts["matches"] += len(mm)
    if match_type == "raw" and imported:
        import tempfile

        from .mapping import verify
        from .pairs import write_pairs

        with tempfile.TemporaryDirectory(prefix="sem_sfm_import_") as tmp:
            plist = write_pairs(Path(tmp) / "pairs.txt", imported)
            verify(database_path, plist, verify_conf)
    logger.info("matches_importer (%s): %d pairs, %d matches, %d skipped -> %s", match_type,
                counts["pairs"], counts["matches"], counts["skipped"], database_path)
    return counts


# ----------------------------------------------------------------------------- CLI


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "export",
        help="export keypoints and matches for COLMAP's feature_importer / matches_importer",
        description="Write COLMAP's match-list text (matches.txt), a pairs list and per-image keypoint text "
        "files from features.h5/matches.h5 or from a COLMAP database.",
    )
    p.add_argument("--format", required=True, choices=FORMATS, help="output format")
    p.add_argument("--input_path", required=True, type=Path,
                   help="folder with features.h5 + matches.h5, a matches.h5, or a COLMAP database")
    p.add_argument("--output_path", required=True, type=Path, help="output folder")
    p.add_argument("--matches", choices=("raw", "verified"), default="raw",
                   help="database input: raw matches or the verified inliers (default raw)")
    p.add_argument("--pairs_path", type=Path, default=None, help="export only these pairs")
    p.add_argument("--overwrite", action="store_true", help="replace a previous export in the output folder")
    p.set_defaults(func=_cli_export)

    q = subparsers.add_parser(
        "matches_importer",
        help="import a COLMAP match list (and keypoint text files) into a database with pycolmap",
        description="What `colmap feature_importer` + `colmap matches_importer --match_type raw|inliers` do, for "
        "an existing database, without the colmap binary.",
    )
    q.add_argument("--database_path", required=True, type=Path, help="existing COLMAP database")
    q.add_argument("--match_list_path", required=True, type=Path, help="matches.txt of `sem-sfm export`")
    q.add_argument("--match_type", choices=MATCH_TYPES, default="raw",
                   help="raw: import and verify (default) | inliers: import as verified")
    q.add_argument("--keypoints_path", type=Path, default=None,
                   help="folder of <image name>.txt keypoint files to import first (images without keypoints)")
    q.set_defaults(func=_cli_import)


def _cli_export(args: argparse.Namespace) -> int:
    pairs = None
    if args.pairs_path is not None:
        from .pairs import read_pairs

        pairs = read_pairs(args.pairs_path)
    out = export_colmap_matches_importer(args.input_path, args.output_path, matches=args.matches,
                                         overwrite=args.overwrite, pairs=pairs)
    print(f"wrote {out / 'matches.txt'}, {out / 'pairs.txt'} and {out / 'keypoints'}/")
    print("import with COLMAP:")
    print(f"  colmap feature_importer --database_path DB --image_path IMAGES --import_path {out / 'keypoints'}")
    print(f"  colmap matches_importer --database_path DB --match_list_path {out / 'matches.txt'} --match_type raw")
    return 0


def _cli_import(args: argparse.Namespace) -> int:
    if args.keypoints_path is not None:
        n = import_keypoints_text(args.database_path, args.keypoints_path)
        print(f"imported keypoints of {len(n)} images")
    c = import_matches_text(args.database_path, args.match_list_path, args.match_type)
    print(f"imported {c['matches']} matches of {c['pairs']} pairs ({args.match_type}); {c['skipped']} pairs skipped")
    return 0

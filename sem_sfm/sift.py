"""The COLMAP SIFT baseline on the same images and pairs: extraction, matching, verification, mapping.

:func:`run_sift` builds ``output_path/database.db`` with pycolmap's SIFT (images imported with
the configured camera mode and model), matches exhaustively or the pairs of a pairs file,
verifies the matches (:func:`sem_sfm.mapping.verify`) and maps them
(:func:`sem_sfm.mapping.run_mapping`'s mapper): models in ``output_path/models/<i>``, the
largest in ``output_path/sparse/0`` (binary and text), ``config.json`` and ``timings.json``
(seconds per stage: extraction, matching, verification, mapping, export, total).

The defaults are those of the reference rows of ``design/evaluation.md``: pycolmap 4.2.1's
SIFT at max 1600 px, exhaustive matching, one shared SIMPLE_RADIAL camera, incremental mapping.
Verification runs as its own stage (``skip_geometric_verification`` during matching) so that
its time is measured apart; with ``guided_matching`` it must run inside matching instead.

Progress of extraction and matching is COLMAP's own log (``Processed file [i/n]``,
``Matching block [i/n]``).

CLI: ``sem-sfm sift --image_path DIR --output_path OUT [--pairs_path P] [--overwrite]``.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from .config import Presets, config_hash, replace, to_dict, write_config_json
from .errors import SemSfmError
from .images import ImageScan, scan_for, scan_images, skipped_note, usable_names
from .mapping import (
    MapConfig,
    VerifyConfig,
    _check_map_config,
    _map,
    _read_record,
    open_database,
    prepare_output,
    two_view_geometry_options,
    verify,
    write_timings,
)

logger = logging.getLogger(__name__)

CAMERA_MODES = ("AUTO", "SINGLE", "PER_FOLDER", "PER_IMAGE")
MATCHING_MODES = ("exhaustive", "pairs")
DEVICES = ("auto", "cpu", "cuda")


@dataclass(frozen=True)
class SiftConfig:
    """COLMAP's SIFT pipeline (pycolmap 4.2.1 defaults unless stated)."""

    # --- extraction
    max_image_size: int = 1600  # images are downscaled so that their longer side is at most this
    max_num_features: int = 8192  # SIFT locations kept per image; each may get 2 orientations
    first_octave: int = -1  # -1 upsamples the image once (finer features)
    peak_threshold: float = 0.02 / 3  # DoG peak threshold (COLMAP: 0.02 / octave_resolution)
    upright: bool = False  # skip orientation estimation (only for upright cameras)
    estimate_affine_shape: bool = False  # affine-covariant SIFT (slower)
    domain_size_pooling: bool = False  # DSP-SIFT descriptors (slower)
    # --- images and cameras
    # AUTO: as sem_sfm.database (a camera per size x EXIF camera, as COLMAP; one shared camera when no
    # image has EXIF and all have one size) | SINGLE (one shared camera) | PER_FOLDER | PER_IMAGE
    camera_mode: str = "AUTO"
    camera_model: str = "SIMPLE_RADIAL"  # COLMAP camera model of the new camera(s)
    camera_params: str = ""  # "p1,p2,..." of camera_model; "" = EXIF focal or 1.2 * max(W, H)
    # --- matching
    matching: str = "exhaustive"  # exhaustive | pairs (the pairs file given to run_sift)
    max_ratio: float = 0.8  # Lowe's ratio test
    max_distance: float = 0.7  # largest descriptor distance of a match
    cross_check: bool = True  # keep mutual nearest neighbours only
    max_num_matches: int = 32768  # matches per pair at most
    guided_matching: bool = False  # re-match guided by the two-view geometry (verifies in matching)
    exhaustive_block_size: int = 50  # exhaustive: images per matching block
    device: str = "auto"  # auto | cpu | cuda, for extraction and matching
    num_threads: int = -1  # extraction and matching threads; -1 = all cores
    # --- later stages
    # geometric verification: COLMAP's own (one RANSAC size for every pair, VerifyConfig.size_trials_per_pair off),
    # so that the baseline stays stock COLMAP
    verify: VerifyConfig = field(default_factory=lambda: VerifyConfig(size_trials_per_pair=False))
    map: MapConfig = field(default_factory=MapConfig)  # mapping


SIFT_PRESETS = Presets(
    SiftConfig,
    {
        "default": {},  # the reference setting of design/evaluation.md
        "fast": {"max_image_size": 1024, "max_num_features": 4096},  # quicker, coarser
        "global": {"map": {"mapper": "global"}},  # GLOMAP instead of incremental mapping
        # COLMAP's incremental mapper as it is: without sem-sfm's distortion fallback, pair re-check and skeleton
        "colmap": {"map": {"distortion_fallback": False, "recheck_rounds": 0, "skeleton_min_images": 0}},
    },
)

# What run_sift writes in its output folder (and replaces with overwrite).
_SIFT_OWNED = ("database.db", "database.db-journal", "database.db.verify.json", "pairs.txt",
               "models", "sparse", "config.json", "timings.json", "metrics.json")


def _check(conf: SiftConfig) -> None:
    if conf.camera_mode not in CAMERA_MODES:
        raise SemSfmError(f"unknown camera_mode {conf.camera_mode!r} (known: {', '.join(CAMERA_MODES)})")
    if conf.matching not in MATCHING_MODES:
        raise SemSfmError(f"unknown matching {conf.matching!r} (known: {', '.join(MATCHING_MODES)})")
    if conf.device not in DEVICES:
        raise SemSfmError(f"unknown device {conf.device!r} (known: {', '.join(DEVICES)})")
    if conf.max_image_size < 16 and conf.max_image_size != -1:
        raise SemSfmError(f"max_image_size must be >= 16 (or -1 for none), got {conf.max_image_size}")
    if conf.max_num_features < 1:
        raise SemSfmError(f"max_num_features must be positive, got {conf.max_num_features}")
    import pycolmap

    if conf.camera_model not in pycolmap.CameraModelId.__members__ or conf.camera_model == "INVALID":
        known = ", ".join(m for m in pycolmap.CameraModelId.__members__ if m != "INVALID")
        raise SemSfmError(f"unknown camera_model {conf.camera_model!r} (known: {known})")
    _check_map_config(conf.map)


def _extraction_options(conf: SiftConfig):
    import pycolmap

    o = pycolmap.FeatureExtractionOptions()
    o.max_image_size = conf.max_image_size
    o.num_threads = conf.num_threads
    s = o.sift
    s.max_num_features = conf.max_num_features
    s.first_octave = conf.first_octave
    s.peak_threshold = conf.peak_threshold
    s.upright = conf.upright
    s.estimate_affine_shape = conf.estimate_affine_shape
    s.domain_size_pooling = conf.domain_size_pooling
    return o


def _reader_options(conf: SiftConfig, mask_path=None):
    import pycolmap

    o = pycolmap.ImageReaderOptions()
    o.camera_model = conf.camera_model
    o.camera_params = conf.camera_params
    if mask_path is not None:
        o.mask_path = str(mask_path)
    return o


def _matching_options(conf: SiftConfig):
    import pycolmap

    o = pycolmap.FeatureMatchingOptions()
    o.num_threads = conf.num_threads
    o.max_num_matches = conf.max_num_matches
    o.guided_matching = conf.guided_matching
    # Verification is its own timed stage unless guided matching needs it inside matching.
    o.skip_geometric_verification = not conf.guided_matching
    o.sift.max_ratio = conf.max_ratio
    o.sift.max_distance = conf.max_distance
    o.sift.cross_check = conf.cross_check
    return o


def run_sift(image_path: str | Path, output_path: str | Path, pairs_path: str | Path | None = None,
             conf: SiftConfig | None = None, overwrite: bool = False, scan: ImageScan | None = None,
             features_only: bool = False, mask_path: str | Path | None = None) -> Path:
    """COLMAP's SIFT SfM of ``image_path`` into ``output_path``; returns ``output_path/sparse/0``.

    ``features_only``: stop after extraction and matching and return ``output_path/database.db``
    (SIFT keypoints, descriptors and unverified matches: what ``sem-sfm reconstruct --features
    sem+sift`` combines with SEM's matches, :mod:`sem_sfm.hybrid`). ``config.json`` then records
    ``features_complete`` with the two stages' times, and a later full run with the same settings
    goes on from verification with these very features (its timings keep their extraction and
    matching times); a finished full run also serves a ``features_only`` call.

    With ``pairs_path`` only those pairs are matched (``matching`` becomes ``"pairs"``; every
    name must be an image of ``image_path``). A finished output with the same configuration,
    images and pairs is returned as is; an unfinished one (same settings) is resumed; any
    other non-empty ``output_path`` is refused unless ``overwrite``, which replaces only
    what this function writes there. ``scan``: the :func:`sem_sfm.images.scan_images` of
    ``image_path`` made earlier in the same run (``sem-sfm reconstruct``); without it the folder is
    scanned here. ``mask_path``: COLMAP's masks (``MASK_PATH/<image name>.png``, zero = no
    feature there), given to COLMAP's reader; their identity is part of the cache key.
    """
    import pycolmap

    from .pairs import read_pairs

    conf = conf or SiftConfig()
    image_path, output_path = Path(image_path), Path(output_path)
    scan = scan_for(image_path, scan)
    names = usable_names(scan, image_path)
    pairs = None
    if pairs_path is not None:
        pairs = read_pairs(pairs_path, names)
        if not pairs:
            raise SemSfmError(f"pairs file {pairs_path} lists no pairs")
        if conf.matching != "pairs":
            conf = replace(conf, matching="pairs")
    elif conf.matching == "pairs":
        raise SemSfmError("SIFT matching 'pairs' needs a pairs file (--pairs_path)")
    _check(conf)
    if len(names) < 2:
        raise SemSfmError(f"SIFT: {image_path} holds {len(names)} usable image; at least 2 are needed"
                          + skipped_note(scan))
    from .safety import output_lock

    with output_lock(output_path, "sem-sfm sift"):
        return _run_sift(image_path, output_path, pairs_path, pairs, names, conf, overwrite, scan, features_only,
                         mask_path=mask_path)


def _run_sift(image_path: Path, output_path: Path, pairs_path, pairs, names: list[str], conf: SiftConfig,
              overwrite: bool, scan: ImageScan, features_only: bool = False, mask_path=None) -> Path:
    import pycolmap

    from .images import mask_identity

    masks_ident = mask_identity(mask_path, names)  # None: no mask file, the same as no masks
    key = config_hash({"config": to_dict(conf), "images": names, "pairs": pairs,
                       "image_path": str(image_path.resolve()),
                       **({"masks": masks_ident} if masks_ident is not None else {})})
    state = prepare_output(output_path, key, "sift", overwrite, _SIFT_OWNED, keep=set())
    sparse = output_path / "sparse" / "0"
    database_path = output_path / "database.db"
    if state == "cached":
        logger.info("%s is up to date (same configuration, images and pairs)", output_path)
        return database_path if features_only else sparse
    # extraction and matching done by an earlier features_only call with the same key: not redone
    previous = _read_record(output_path) if state == "resume" else None
    done = (previous or {}).get("feature_timings") if (previous or {}).get("features_complete") else None
    if done is not None and features_only and database_path.is_file():
        return database_path
    output_path.mkdir(parents=True, exist_ok=True)
    record = dict(stage="sift", key=key, image_path=str(image_path),
                  pairs_path=str(pairs_path) if pairs_path else None, num_images=len(names),
                  pycolmap_version=pycolmap.__version__)
    record["skipped_images"] = scan.summary()["skipped"]  # what the scan left out
    if done is not None and database_path.is_file():
        record.update(features_complete=True, feature_timings=done)
    write_config_json(output_path / "config.json", conf, complete=False, **record)
    if state == "resume":
        logger.info("resuming the unfinished SIFT run in %s", output_path)
    device = pycolmap.Device.__members__[conf.device]
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    if done is not None and database_path.is_file():
        logger.info("SIFT features of %s reused (extracted and matched by an earlier run)", database_path)
        timings.update(done)
        t_start -= sum(done.values())  # the total counts them
    else:
        _extract_and_match(image_path, output_path, database_path, pairs, names, conf, scan, device, timings,
                           mask_path=mask_path if masks_ident is not None else None)
        if features_only:
            record.update(features_complete=True,
                          feature_timings={k: round(timings[k], 3) for k in ("extraction", "matching")})
            write_config_json(output_path / "config.json", conf, complete=False, **record)
            return database_path

    t0 = time.perf_counter()
    if not conf.guided_matching:
        verify(database_path, None, conf.verify)
    timings["verification"] = time.perf_counter() - t0

    sparse, summary, map_timings = _map(database_path, image_path, output_path, conf.map)
    timings.update(map_timings)
    timings["total"] = time.perf_counter() - t_start
    write_timings(output_path, timings)
    record["num_images"] = summary.pop("num_images")
    write_config_json(output_path / "config.json", conf, complete=True, **record, **summary)
    logger.info("SIFT pipeline done in %.1f s: %s", timings["total"],
                ", ".join(f"{k} {v:.1f} s" for k, v in timings.items() if k != "total"))
    return sparse


def _extract_and_match(image_path: Path, output_path: Path, database_path: Path, pairs, names: list[str],
                       conf: SiftConfig, scan: ImageScan, device, timings: dict, mask_path=None) -> None:
    """SIFT extraction of ``names`` and matching (exhaustive or ``pairs``) into ``database_path``
    (``mask_path``: COLMAP's masks, checked here first)."""
    import pycolmap

    if mask_path is not None:
        from .images import MaskSet

        MaskSet(mask_path, image_path, scan).check(names)  # a bad mask: sem-sfm's error, not COLMAP's log

    t0 = time.perf_counter()
    logger.info("SIFT extraction of %d images (max %d px, %d features)", len(names),
                conf.max_image_size, conf.max_num_features)
    from .database import plan_cameras

    colmap_mode = plan_cameras(image_path, names, conf.camera_mode, scan)  # the cameras SEM's database gets
    pycolmap.extract_features(
        str(database_path), str(image_path), image_names=names,
        camera_mode=pycolmap.CameraMode.__members__[colmap_mode],
        reader_options=_reader_options(conf, mask_path),
        extraction_options=_extraction_options(conf),
        device=device,
    )
    timings["extraction"] = time.perf_counter() - t0
    with open_database(database_path) as db:
        in_db = {im.name for im in db.read_all_images()}
        with_kp = {im.name for im in db.read_all_images() if db.exists_keypoints(im.image_id)}
    missing = [n for n in names if n not in with_kp]
    if missing:
        raise SemSfmError(
            f"SIFT could not read {len(missing)} image(s) of {image_path}: "
            f"{', '.join(missing[:5])}{', ...' if len(missing) > 5 else ''} "
            f"({'not imported' if missing[0] not in in_db else 'no features'}; see COLMAP's log)")

    t0 = time.perf_counter()
    mopts = _matching_options(conf)
    vopts = two_view_geometry_options(conf.verify)
    if pairs is None:
        popts = pycolmap.ExhaustivePairingOptions()
        popts.block_size = conf.exhaustive_block_size
        pycolmap.match_exhaustive(str(database_path), matching_options=mopts, pairing_options=popts,
                                  verification_options=vopts, device=device)
    elif any(c.isspace() for a, b in pairs for c in a + b):
        # COLMAP's pairs-file reader splits names on white space: match every pair, then keep
        # only the listed ones (slower for few pairs, same result).
        logger.warning("image names with white space: SIFT matches all pairs and keeps the %d listed",
                       len(pairs))
        popts = pycolmap.ExhaustivePairingOptions()
        popts.block_size = conf.exhaustive_block_size
        pycolmap.match_exhaustive(str(database_path), matching_options=mopts, pairing_options=popts,
                                  verification_options=vopts, device=device)
        _keep_only_pairs(database_path, pairs)
    else:
        plist = output_path / "pairs.txt"
        plist.write_text("".join(f"{a} {b}\n" for a, b in pairs), encoding="utf-8")
        popts = pycolmap.ImportedPairingOptions()
        popts.match_list_path = str(plist)
        pycolmap.match_image_pairs(str(database_path), matching_options=mopts,
                                   pairing_options=popts, verification_options=vopts,
                                   device=device)
    timings["matching"] = time.perf_counter() - t0


def _keep_only_pairs(database_path: Path, pairs) -> None:
    """Delete the matches (and two-view geometries) of every pair not in ``pairs``."""
    import pycolmap

    with open_database(database_path) as db:
        ids = {im.name: int(im.image_id) for im in db.read_all_images()}
        wanted = {pycolmap.image_pair_to_pair_id(ids[a], ids[b]) for a, b in pairs}
        pair_ids, _ = db.read_num_matches()
        with pycolmap.DatabaseTransaction(db):
            for pid in pair_ids:
                if pid in wanted:
                    continue
                i, j = pycolmap.pair_id_to_image_pair(pid)
                db.delete_matches(i, j)
                if db.exists_two_view_geometry(i, j):
                    db.delete_two_view_geometry(i, j)


# ----------------------------------------------------------------------------- CLI


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "sift", help="COLMAP's SIFT pipeline (extraction, matching, verification, mapping)",
        description="The COLMAP SIFT baseline on an image folder: OUT/database.db, all models in "
        "OUT/models/<i>, the largest in OUT/sparse/0, timings.json with seconds per stage.")
    p.add_argument("--image_path", required=True, help="image folder")
    p.add_argument("--output_path", required=True, help="output folder")
    p.add_argument("--pairs_path", default=None, help="match only these pairs ('name0 name1' lines)")
    p.add_argument("--preset", default="default", choices=sorted(SIFT_PRESETS),
                   help="named SiftConfig (default %(default)s)")
    p.add_argument("--max_image_size", type=int, default=None, help="override (default 1600)")
    p.add_argument("--max_num_features", type=int, default=None, help="override (default 8192)")
    p.add_argument("--camera_mode", choices=CAMERA_MODES, default=None, help="override (default AUTO: a camera per size x EXIF camera, as sem-sfm database)")
    p.add_argument("--camera_model", default=None, help="override (default SIMPLE_RADIAL)")
    p.add_argument("--mapper", choices=("incremental", "global"), default=None,
                   help="override the mapper (default incremental)")
    p.add_argument("--device", choices=DEVICES, default=None, help="override (default auto)")
    p.add_argument("--num_threads", type=int, default=None,
                   help="threads of every stage (default: all cores)")
    p.add_argument("--overwrite", action="store_true", help="replace sem-sfm outputs in OUT")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    over: dict = {k: getattr(args, k) for k in
                  ("max_image_size", "max_num_features", "camera_mode", "camera_model", "device")
                  if getattr(args, k) is not None}
    if args.num_threads is not None:
        over["num_threads"] = args.num_threads
        over["verify"] = {"num_threads": args.num_threads}
        over["map"] = {"num_threads": args.num_threads}
    if args.mapper is not None:
        over.setdefault("map", {})["mapper"] = args.mapper
    conf = SIFT_PRESETS.get_conf(args.preset, over)
    scan = scan_images(args.image_path)  # once: run_sift works from it, and its skipped files are listed below
    out = run_sift(args.image_path, args.output_path, args.pairs_path, conf, overwrite=args.overwrite, scan=scan)
    skipped = scan.skipped
    if skipped:
        print(f"skipped {len(skipped)} file(s) of the image folder:")
        for name, reason in skipped:
            print(f"  {name}: {reason}")
    print(out)
    return 0

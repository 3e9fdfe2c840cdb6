"""``sem-sfm reconstruct IMAGE_PATH OUTPUT_PATH``: the whole SEM pipeline, every stage cached.

Stages and what they leave in ``OUTPUT_PATH``::

    pairs      pairs.txt (+ pairs.txt.config.json)        exhaustive | sequential | retrieval | file
    match      matches_raw.h5 (+ matches_raw.json)        SEM on every pair (resumable)
    tracks     tracks/features.h5, tracks/matches.h5, tracks/tracks.json   (the merge)
    refine     refined/features.h5, matches.h5, refine.json (with --refine tracks|all: sem_sfm.refine)
    database   database.db (+ .config.json)               images, cameras, keypoints, matches
    verify     (in database.db, + .verify.json)           COLMAP geometric verification
    map        sem/models/<i>, sem/sparse/0 (binary + text), sem/config.json, sem/timings.json
    refine_model sem_refined/sparse/0, config.json         (with --refine all: second round + bundle adjustment;
               its model is then SEM's result, evaluated into sem_refined/metrics.json)
    evaluate   sem/metrics.json                           (against --reference_model if given)
    sift       sift/...  (with --with-sift)               COLMAP SIFT on the same pairs, same metrics
    hybrid     hybrid/... (with --features sem+sift)     sift/'s SIFT features + SEM's matches snapped to them
               (sem_sfm.hybrid): features.h5, matches.h5, sources.h5, hybrid.json, database.db, model/ (the result;
               with --refine all its model round into model_refined/, then the result)
    summary    reconstruct.json                           configuration, stage times, metrics

Every stage records the configuration and inputs it was made from and is skipped on a re-run
when they are unchanged (the printed stage table says "cached"); a changed setting recomputes
that stage and everything after it, never serving a stale result. Matching writes every pair
as soon as it is done, so killing the run during matching and re-running loses nothing.

An existing ``OUTPUT_PATH`` that was not made by this command (no ``reconstruct.json``) is
refused unless ``--overwrite``; ``--overwrite`` recomputes every stage.
"""

from __future__ import annotations

import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .config import Presets, atomic_write_text, config_hash, to_dict
from .database import DatabaseConfig
from .errors import NothingReconstructed, SemSfmError
from .hybrid import FEATURE_MODES, HybridConfig
from .images import ImageScan
from .mapping import MAPPER_CHOICES, MapConfig, VerifyConfig
from .match import MatchConfig, checkpoint_path
from .sift import SiftConfig
from .refine import RefineConfig
from .safety import release_memory
from .tracks import TracksConfig

logger = logging.getLogger(__name__)

PAIR_MODES = ("auto", "exhaustive", "sequential", "retrieval", "file")
REFINE_MODES = ("off", "tracks", "all")  # --refine: RefineConfig.enabled / after_mapping
SUMMARY = "reconstruct.json"
# What this command writes in OUTPUT_PATH (and removes with --overwrite); nothing else is touched.
OWNED = (
    "pairs.txt", "pairs.txt.config.json", "global_descriptors.h5", "matches_raw.h5", "matches_raw.json",
    "matches_raw_masked.h5", "tracks", "refined", "sem_refined", "database.db", "database.db.config.json", "database.db.verify.json", "database.db.import.json", "database.db-journal",
    "database.db-wal", "database.db-shm", "sem", "sift", "hybrid", "comparison.txt", SUMMARY,
)


@dataclass(frozen=True)
class PairsStageConfig:
    """Which pairs are matched."""

    mode: str = "auto"  # auto (exhaustive up to exhaustive_max_images, else retrieval) | exhaustive | sequential | retrieval | file
    exhaustive_max_images: int = 40  # auto: exhaustive pairs for at most this many images
    overlap: int = 10  # sequential: each image with its next `overlap` images (name order)
    loop_closure_every: int = 0  # sequential: every N-th image is a keyframe paired with all keyframes (0 = off)
    num_neighbours: int = 10  # retrieval: pairs per image (top-k by the VLAD of SEM's backbone features)
    pairs_path: str = ""  # file: the pairs file to use


#: inliers a pair of SEM's matches needs to be verified. COLMAP's 15 was set for SIFT's ratio-tested matches;
#: SEM matches every pair densely, and on pairs of unrelated rendered val views (two different scenes, best of
#: four turns) COLMAP's verification still found up to 29 and 41 inliers in two runs (48 and 24 pairs,
#: `pipelines/calibrate_verification.py`); 50 rejects all of them and keeps 21 of 24 true val pairs (as 30 does).
SEM_MIN_NUM_INLIERS = 50


@dataclass(frozen=True)
class ReconstructConfig:
    """The configuration of every stage of ``sem-sfm reconstruct``."""

    pairs: PairsStageConfig = field(default_factory=PairsStageConfig)  # pair selection
    match: MatchConfig = field(default_factory=MatchConfig)  # SEM matching
    tracks: TracksConfig = field(default_factory=TracksConfig)  # the merge into shared keypoints
    # multi-view refinement of the tracks (sem_sfm.refine: `enabled` between tracks and database, into refined/;
    # `after_mapping` a second round on the model, into sem_refined/, whose model is then SEM's result)
    refine: RefineConfig = field(default_factory=RefineConfig)
    database: DatabaseConfig = field(default_factory=DatabaseConfig)  # cameras of the database
    # geometric verification of SEM's matches: COLMAP's options, but a pair needs SEM_MIN_NUM_INLIERS inliers
    verify: VerifyConfig = field(default_factory=lambda: VerifyConfig(random_seed=0, min_num_inliers=SEM_MIN_NUM_INLIERS))
    # COLMAP mapping. mapper "auto" (sem_sfm.mapping.choose_mapper): the incremental mapper up to
    # MapConfig.auto_incremental_max_images (1000) images, the hierarchical mapper above (clusters of at most 100
    # images mapped in parallel, then merged), which keeps each incremental run at that size (the threshold's
    # reasons: MapConfig). --mapper chooses one for any size. The SIFT baseline keeps COLMAP's incremental default.
    map: MapConfig = field(default_factory=lambda: MapConfig(random_seed=0, mapper="auto"))
    # the SIFT baseline (--with-sift): COLMAP's defaults, seeded like SEM's stages
    sift: SiftConfig = field(default_factory=lambda: SiftConfig(verify=VerifyConfig(random_seed=0, size_trials_per_pair=False),
                                                                map=MapConfig(random_seed=0)))
    # sem (SEM's matches) | sem+sift (also COLMAP's SIFT features, sem_sfm.hybrid: the model in hybrid/model;
    # SEM's own model is still made, for the comparison)
    features: str = "sem"
    # sem+sift: how SEM's matches are snapped to the SIFT baseline's keypoints (the rest merged with `tracks`;
    # verified with `verify` and mapped with `map`, as SEM's)
    hybrid: HybridConfig = field(default_factory=HybridConfig)
    # --features sem+sift with --refine all: rounds of the model refinement on the hybrid's model (SEM's model gets
    # refine.model_rounds). SIFT's keypoints already hold sub-pixel positions, so later rounds gain less there and
    # each costs as much as the first (the hybrid holds SEM's and SIFT's observations): AUC@1 after 1/2/3 rounds on
    # the demo 98.5/98.7/98.9 at 9.2/12.7/21.7 s, on the temple 19.6/20.5/20.6 at 7.2/15.0/24.2 s (one run each,
    # on the hybrid's mapped model). One round keeps the hybrid within SEM's plus SIFT's time
    hybrid_model_rounds: int = 1


PRESETS = Presets(
    ReconstructConfig,
    {
        "default": {},
        # quicker on a CPU: smaller images for SEM, sequential pairs where names are a sequence
        "fast": {"match": {"resize_max": 480}},
        # a GPU: larger images and batches
        "gpu": {"match": {"resize_max": 832, "batch_size": 4, "device": "cuda", "mixed_precision": True}},
    },
)


class _Stages:
    """Stage bookkeeping: keys, times, cached flags, persisted in reconstruct.json."""

    def __init__(self, output_path: Path, conf: ReconstructConfig):
        self.output_path = output_path
        self.path = output_path / SUMMARY
        self.data: dict[str, Any] = {"stages": {}}
        if self.path.is_file():
            try:
                self.data = json.loads(self.path.read_text())
                self.data.setdefault("stages", {})
            except (OSError, ValueError):
                self.data = {"stages": {}}
        self.data["config"] = to_dict(conf)
        self.rows: list[tuple[str, float, str]] = []

    def previous_key(self, name: str) -> str | None:
        st = self.data["stages"].get(name) or {}
        return st.get("key") if st.get("complete") else None

    def run(self, name: str, key: str, fn: Callable[[bool], Any], detail: Callable[[Any], str] | None = None,
            watch: tuple[Path, ...] = ()):
        """Run ``fn(reuse)``; ``reuse`` = this stage last completed with the same ``key``.

        The stage table says "cached" when every path in ``watch`` existed before and was not
        modified by the stage.
        """
        prev = self.data["stages"].get(name) or {}
        reuse = bool(prev.get("complete")) and prev.get("key") == key
        before = [_mtime(p) for p in watch]
        self.data["stages"][name] = {"key": key, "complete": False}
        self.save()
        t0 = time.perf_counter()
        result = fn(reuse)
        sec = time.perf_counter() - t0
        release_memory()  # the next stage starts from what is still in use, not from this stage's peak
        cached = bool(watch) and all(b is not None and b == _mtime(p) for b, p in zip(before, watch))
        # compute_seconds: the time of the run that actually computed this stage's output
        # (also under a new key: an output the stage left unchanged was computed by that earlier run)
        compute = prev.get("compute_seconds", sec) if (cached and prev.get("complete")) else sec
        self.data["stages"][name] = {"key": key, "complete": True, "seconds": round(sec, 3), "cached": cached,
                                     "compute_seconds": round(compute, 3)}
        self.save()
        text = detail(result) if detail else ""
        self.rows.append((name, sec, ("(cached) " if cached else "") + str(text)))
        return result

    def save(self) -> None:
        atomic_write_text(self.path, json.dumps(self.data, indent=2, sort_keys=True, default=str) + "\n")


def match_summary(r: dict) -> str:
    """The match stage's line of the stage table, from ``matches_raw.json`` (``run_match``'s summary)."""
    ended = (r.get("fallbacks_this_run") or {}).get("early_exit", 0)
    return (f"{r.get('pairs_per_second') or 0:.2f} pairs/s, {r.get('mean_matches_this_run', 0):.0f} matches/pair"
            + (f", {ended} ended after M_0 (exit_confident)" if ended else "") + " (last run)")


def _mtime(p: Path) -> int | None:
    try:
        return p.stat().st_mtime_ns
    except OSError:
        return None


def _compute_pairs(image_path: Path, output_path: Path, names: list[str], conf: ReconstructConfig, mask_path=None):
    from . import pairs as P

    pc = conf.pairs
    mode = pc.mode
    if mode not in PAIR_MODES:
        raise SemSfmError(f"reconstruct: unknown pairs mode {mode!r} ({' | '.join(PAIR_MODES)})")
    if mode == "auto":
        mode = "exhaustive" if len(names) <= pc.exhaustive_max_images else "retrieval"
    if mode == "exhaustive":
        pairs = P.pairs_exhaustive(names)
    elif mode == "sequential":
        pairs = P.pairs_sequential(names, overlap=pc.overlap, loop_closure_every=pc.loop_closure_every)
    elif mode == "retrieval":
        from .retrieval import RetrievalConfig, pairs_retrieval

        rconf = RetrievalConfig(num_neighbours=pc.num_neighbours, device=conf.match.device,
                                checkpoint=conf.match.checkpoint, preset=conf.match.preset,
                                num_threads=conf.match.num_threads, executor=conf.match.executor,
                                num_workers=conf.match.num_workers, ray_address=conf.match.ray_address)
        pairs = pairs_retrieval(image_path, names, rconf, cache_path=output_path / "global_descriptors.h5",
                                mask_path=mask_path)
    else:
        if not pc.pairs_path:
            raise SemSfmError("reconstruct: pairs mode 'file' needs --pairs_path")
        pairs = P.read_pairs(pc.pairs_path, names)
    if not pairs:
        raise SemSfmError(f"reconstruct: no pairs to match for the {len(names)} image(s) of {image_path}")
    return mode, P.unique_pairs(pairs)


def _write_if_changed(path: Path, pairs) -> bool:
    from .pairs import write_pairs

    text = "".join(f"{a} {b}\n" for a, b in pairs)
    if path.is_file() and path.read_text(encoding="utf-8") == text:
        return False
    write_pairs(path, pairs)
    return True


def _check_output(output_path: Path, overwrite: bool) -> None:
    if output_path.exists() and not output_path.is_dir():
        raise SemSfmError(f"output path {output_path} exists and is not a folder")
    if not output_path.exists():
        return
    from .safety import is_lock_file

    entries = [p.name for p in output_path.iterdir() if not is_lock_file(p.name)]
    if overwrite:
        for name in OWNED:
            p = output_path / name
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()
        return
    if entries and not (output_path / SUMMARY).is_file():
        raise SemSfmError(
            f"output folder {output_path} is not empty and was not made by `sem-sfm reconstruct` "
            f"({', '.join(sorted(entries)[:3])}{', ...' if len(entries) > 3 else ''}); "
            "pass --overwrite or choose another folder"
        )


def reconstruct(
    image_path: str | Path,
    output_path: str | Path,
    conf: ReconstructConfig | None = None,
    reference_path: str | Path | None = None,
    with_sift: bool = False,
    overwrite: bool = False,
    raw_matches_path: str | Path | None = None,
    scan: ImageScan | None = None,
    mask_path: str | Path | None = None,
) -> dict:
    """Run pairs -> match -> tracks -> database -> verify -> map -> evaluate (-> SIFT) into ``output_path``.

    The image folder is scanned once (:func:`sem_sfm.images.scan_images`: names, sizes, EXIF,
    readability, skipped files with reasons) and that scan is handed to every stage, which then
    neither lists nor checks the folder again; ``scan``: one the caller already made of ``image_path``.

    ``raw_matches_path``: dense matches already computed, in ``matches_raw.h5`` layout (an
    earlier ``sem-sfm match``, or any other dense matcher written with
    :func:`sem_sfm.h5io.write_raw_matches`); SEM is then not run and the pairs of that file that
    are in the pairs list are merged.

    ``mask_path``: COLMAP-style masks (``MASK_PATH/<image name>.png``, zero = ignore, the image's
    size; an image without one is not masked): matches with an endpoint on an ignored pixel are
    dropped before the tracks (also from ``raw_matches_path``), retrieval pairs do not pool
    ignored pixels, and the SIFT baseline gets the same masks. Changed masks recompute those stages.

    Returns the summary dict also written to ``output_path/reconstruct.json``: ``stages``
    (key, seconds), ``metrics`` (``{"SEM": evaluate_model dict, "SIFT": ...}``), ``model_path``
    (``output_path/sem/sparse/0``) and ``stage_table`` (rows ``[stage, seconds, detail]``).
    Raises :class:`NothingReconstructed` if SEM's matches give no model (after the earlier stages
    are saved, so a re-run with other settings reuses them).
    """
    from .images import scan_for, skipped_note, usable_names
    from .safety import output_lock

    conf = conf or ReconstructConfig()
    if conf.features not in FEATURE_MODES:
        raise SemSfmError(f"reconstruct: unknown features {conf.features!r} ({' | '.join(FEATURE_MODES)})")
    if conf.refine.match_resize_max != conf.match.resize_max:  # the refinement scales with the size SEM matched at
        import dataclasses

        conf = dataclasses.replace(conf, refine=dataclasses.replace(conf.refine,
                                                                    match_resize_max=conf.match.resize_max))
    image_path, output_path = Path(image_path), Path(output_path)
    scan = scan_for(image_path, scan)  # the run's only scan of the folder
    names = usable_names(scan, image_path)
    if len(names) < 2:
        raise SemSfmError(f"reconstruct: {image_path} holds {len(names)} usable image; at least 2 are needed"
                          + skipped_note(scan))
    if reference_path is not None and not Path(reference_path).exists():
        raise SemSfmError(f"reference model {reference_path} does not exist")
    from .images import check_mask_path

    mask_path = check_mask_path(mask_path)
    with output_lock(output_path, "sem-sfm reconstruct"):  # one run per output folder (sem_sfm.safety)
        _check_output(output_path, overwrite)
        return _reconstruct(image_path, output_path, names, scan, conf, reference_path, with_sift, raw_matches_path,
                            mask_path)


def _verify_stage(db_path: Path, verify_conf, reuse: bool) -> str:
    """The verify stage of a database (SEM's or the hybrid's): COLMAP's geometric verification, or
    "reused" when a cached run finished it; returns the stage table's detail."""
    from . import mapping as M

    if reuse and M.verify_record_path(db_path).is_file():
        return "reused"
    M.verify(db_path, None, verify_conf, overwrite=True)
    rec = json.loads(M.verify_record_path(db_path).read_text())
    return f"{rec.get('num_pairs_verified')} of {rec.get('num_pairs_checked')} pairs verified"


def _reconstruct(image_path: Path, output_path: Path, names: list[str], scan: ImageScan,
                 conf: ReconstructConfig, reference_path, with_sift: bool, raw_matches_path=None,
                 mask_path=None) -> dict:
    from . import database as D
    from . import mapping as M
    from .evaluate import evaluate_model
    from .images import mask_identity
    from .match import run_match, stage_record
    from .tracks import read_track_summary, run_tracks

    masks_ident = mask_identity(mask_path, names)  # None: no mask file (the same as no masks)
    masks_key = {"masks": masks_ident} if masks_ident is not None else {}
    output_path.mkdir(parents=True, exist_ok=True)
    st = _Stages(output_path, conf)
    t_all = time.perf_counter()

    # ---- pairs ------------------------------------------------------------------------------
    pairs_path = output_path / "pairs.txt"
    resolved = conf.pairs.mode
    if resolved == "auto":
        resolved = "exhaustive" if len(names) <= conf.pairs.exhaustive_max_images else "retrieval"
    pairs_key = config_hash({"pairs": to_dict(conf.pairs), "images": names, "resolved": resolved,
                             # retrieval pairs depend on the weights; other modes do not
                             "match_model": stage_record(conf.match)["model"] if resolved == "retrieval" else None,
                             **(masks_key if resolved == "retrieval" else {})})

    def do_pairs(reuse):
        mode, pairs = _compute_pairs(image_path, output_path, names, conf, mask_path)
        changed = _write_if_changed(pairs_path, pairs)
        return mode, len(pairs), changed

    mode, n_pairs, _ = st.run("pairs", pairs_key, do_pairs,
                              lambda r: f"{r[1]} {r[0]} pairs of {len(names)} images", watch=(pairs_path,))
    # ---- match (resumable; run_match decides what is left to do) ------------------------------
    raw_path = output_path / "matches_raw.h5"
    if raw_matches_path is None:

        def do_match(reuse):
            run_match(image_path, pairs_path, raw_path, conf.match, scan=scan, mask_path=mask_path)
            info_path = raw_path.with_suffix(".json")
            return json.loads(info_path.read_text()) if info_path.is_file() else {}

        match_key = config_hash({"record": stage_record(conf.match), "pairs": pairs_key, **masks_key})
        st.run("match", match_key, do_match, match_summary, watch=(raw_path,))
    else:
        from .tracks import _source_signature
        from . import h5io

        raw_path = Path(raw_matches_path)
        if not raw_path.is_file():
            raise SemSfmError(f"reconstruct: raw matches file {raw_path} does not exist")
        sig = _source_signature(raw_path, h5io.list_raw_pairs(raw_path))
        match_key = config_hash({"external": sig, "pairs": pairs_key, **masks_key})
        if masks_ident is None:
            st.run("match", match_key, lambda reuse: len(sig["pairs"]),
                   lambda r: f"given: {raw_path} ({r} pairs), SEM not run")
        else:  # the given matches without those on masked pixels
            from .match import mask_raw_matches

            given, raw_path = raw_path, output_path / "matches_raw_masked.h5"

            def do_mask(reuse):
                if not (reuse and raw_path.is_file()):
                    mask_raw_matches(given, raw_path, mask_path, image_path, scan)
                return len(sig["pairs"])

            st.run("match", match_key, do_mask,
                   lambda r: f"given: {given} ({r} pairs, masked: {raw_path.name}), SEM not run", watch=(raw_path,))
    # ---- tracks -------------------------------------------------------------------------------
    tracks_dir = output_path / "tracks"

    def do_tracks(reuse):
        run_tracks(raw_path, tracks_dir, conf.tracks, pairs=_read(pairs_path, names))
        return read_track_summary(tracks_dir)

    tinfo = st.run("tracks", config_hash({"tracks": to_dict(conf.tracks), "match": match_key}), do_tracks,
                   lambda r: f"{r['stats']['keypoints']} keypoints, {r['tracks']['tracks']} tracks, "
                             f"mean length {r['tracks']['mean_length']:.2f}", watch=(tracks_dir / "tracks.json",))
    # ---- refine (optional, sem_sfm.refine): the tracks' observations moved to agree with a reference view ---
    features_dir, refine_key = tracks_dir, {}
    if conf.refine.enabled:
        from .refine import algorithm_dict, describe, read_refine_summary, run_refine

        refined_dir = output_path / "refined"

        def do_refine(reuse):
            run_refine(image_path, tracks_dir, refined_dir, conf.refine)
            return read_refine_summary(refined_dir)

        rinfo = st.run("refine", config_hash({"refine": algorithm_dict(conf.refine), "tracks": tinfo["hash"]}),
                       do_refine, lambda r: describe(r["stats"]) + f" ({r['seconds']:.1f}s)",
                       watch=(refined_dir / "refine.json",))
        features_dir, refine_key = refined_dir, {"refine": rinfo["hash"]}
    # ---- database + import ------------------------------------------------------------------------
    db_path = output_path / "database.db"
    db_key = config_hash({"database": to_dict(conf.database), "images": names, "tracks": tinfo["hash"], **refine_key})

    def do_database(reuse):
        if reuse and db_path.is_file():
            return "reused"
        D.create_database(image_path, db_path, conf.database, image_list=names, overwrite=True, scan=scan)
        for side in (M.verify_record_path(db_path),):
            if side.exists():
                side.unlink()
        D.import_features(db_path, features_dir / "features.h5", features_dir / "matches.h5")
        return "imported"

    # (not the database file itself: opening it with pycolmap touches it)
    st.run("database", db_key, do_database, lambda r: f"{r}, {D.camera_summary(db_path) or 'cameras not recorded'}",
           watch=(D.config_path_for(db_path),))
    # ---- verify + map (a failure here still lets SIFT run for the comparison) ----------------------
    verify_key = config_hash({"verify": to_dict(conf.verify), "database": db_key})
    sem_dir = output_path / "sem"
    map_key = config_hash({"map": to_dict(conf.map), "verify": verify_key})
    error: NothingReconstructed | None = None

    def do_verify(reuse):
        return _verify_stage(db_path, conf.verify, reuse)

    def do_map(reuse):
        return _own_output(lambda ow: M.run_mapping(db_path, image_path, sem_dir, conf.map, overwrite=ow, scan=scan))

    try:
        if not (tinfo.get("tracks") or {}).get("tracks"):  # every pair failed: say so, not "no matches in the database"
            raise NothingReconstructed(f"reconstruct: SEM found no usable match in any of the {n_pairs} pairs of "
                                       f"{image_path}: nothing to reconstruct (do the images overlap?)")
        st.run("verify", verify_key, do_verify, lambda r: r, watch=(M.verify_record_path(db_path),))
        st.run("map", map_key, do_map, lambda r: _map_detail(r, sem_dir), watch=(sem_dir / "config.json",))
        if conf.refine.enabled and conf.refine.after_mapping:  # the second round, with the model's geometry
            sem_dir, map_key = _refine_model_stage(st, "refine_model", image_path, conf, sem_dir,
                                                   output_path / "sem_refined", map_key)
    except NothingReconstructed as e:
        error = e
        st.data["stages"].pop("map", None)
        st.save()
    # ---- metrics --------------------------------------------------------------------------------
    metrics: dict[str, Any] = {}
    if error is None:
        metrics["SEM"] = st.run("evaluate", map_key, lambda s: evaluate_model(sem_dir, reference_path),
                                lambda m: _metric_line(m))
    sift_dir = output_path / "sift"
    sift_key = config_hash({"sift": to_dict(conf.sift), "pairs": pairs_key, "images": names, **masks_key})
    # ---- SEM + SIFT (--features sem+sift): the SIFT baseline's features, SEM's matches snapped to them -----
    hybrid_model = None
    if conf.features == "sem+sift":
        hybrid_model = _hybrid_stages(st, image_path, output_path, names, scan, conf, raw_path, pairs_path,
                                      match_key, sift_dir, sift_key, mask_path, reference_path, metrics)
    # ---- SIFT on the same pairs ---------------------------------------------------------------------
    if with_sift:
        from .sift import run_sift

        def do_sift(reuse):
            try:
                return _own_output(lambda ow: run_sift(image_path, sift_dir, pairs_path, conf.sift, overwrite=ow,
                                                       mask_path=mask_path,
                                                       scan=scan))
            except NothingReconstructed as e:
                logger.warning("SIFT reconstructed nothing: %s", e)
                return None

        sparse = st.run("sift", sift_key, do_sift, lambda r: str(r) if r else "nothing reconstructed",
                        watch=(sift_dir / "config.json",))
        if sparse is not None:
            metrics["SIFT"] = evaluate_model(sift_dir, reference_path)
    if error is not None:  # SEM's column of the comparison: nothing registered
        metrics = {"SEM": _failed_metrics(len(names), reference_path, metrics.get("SIFT")), **metrics}
    if conf.features == "sem+sift" and hybrid_model is None:  # the hybrid's column: nothing registered
        metrics["SEM+SIFT"] = _failed_metrics(len(names), reference_path, metrics.get("SIFT"))
        metrics = {k: metrics[k] for k in ("SEM", "SEM+SIFT", "SIFT") if k in metrics}
    if "SEM" in metrics:  # SEM's own stage times (as computed, also when reused from the cache)
        done = [k for k, _, _ in st.rows]  # (this run's stages: a refine stage of an earlier run is not counted)
        tm = {k: st.data["stages"][k]["compute_seconds"] for k in ("pairs", "match", "tracks", "refine", "database",
                                                                   "verify", "map", "refine_model")
              if k in st.data["stages"] and k in done}
        tm["total"] = sum(tm.values())
        metrics["SEM"]["timings"] = tm
    st.data["metrics"] = {k: {kk: vv for kk, vv in v.items() if kk != "pair_errors"} for k, v in metrics.items()}
    st.data["model_path"] = str(sem_dir / "sparse" / "0") if error is None else None
    if conf.features == "sem+sift":  # the hybrid's model is the result of this mode
        st.data["model_path"] = str(hybrid_model / "sparse" / "0") if hybrid_model is not None else None
        st.data["hybrid_description"] = _hybrid_description(conf)
    st.data["stage_table"] = [[n, round(s, 3), d] for n, s, d in st.rows]
    st.data["total_seconds"] = round(time.perf_counter() - t_all, 3)
    st.data["pairs_mode"] = mode
    st.data["images"] = scan.summary()  # usable count, skipped files with reasons (sem_sfm.images)
    st.data["num_pairs"] = n_pairs
    if metrics:
        from .evaluate import format_table

        labels = list(metrics)
        table = format_table([metrics[k] for k in labels], labels=labels)
        atomic_write_text(output_path / "comparison.txt", table + "\n")
        st.data["table"] = table
    else:
        st.data.pop("table", None)
    if conf.features == "sem+sift":  # the hybrid's model is this mode's result; SEM's own only a comparison
        if hybrid_model is None:
            error = NothingReconstructed(f"reconstruct: SEM+SIFT reconstructed nothing from the {n_pairs} pairs of "
                                         f"{image_path}" + (f" (SEM alone: {error})" if error is not None else ""))
        else:
            error = None
    st.data["error"] = str(error) if error is not None else None
    st.save()
    if error is not None:
        raise error
    return st.data


def _hybrid_description(conf: ReconstructConfig) -> str:
    from .hybrid import describe

    return describe(conf.hybrid)


def _hybrid_stages(st: "_Stages", image_path: Path, output_path: Path, names: list[str], scan: ImageScan,
                   conf: ReconstructConfig, raw_path: Path, pairs_path: Path, match_key: str, sift_dir: Path,
                   sift_key: str, mask_path, reference_path, metrics: dict) -> Path | None:
    """``--features sem+sift``: SIFT extraction and matching (the SIFT baseline's own, in ``sift/``), the
    hybrid (``hybrid/``: :func:`sem_sfm.hybrid.run_hybrid`), its database, verification and mapping
    (``hybrid/model``), with ``--refine all`` the model round (``hybrid/model_refined``,
    :func:`_refine_model_stage`), evaluated into ``metrics["SEM+SIFT"]`` with the tracks mixing the two sources.
    Returns the folder of the evaluated model, or None when nothing was reconstructed."""
    from . import database as D
    from . import mapping as M
    from .evaluate import evaluate_model
    from .hybrid import model_track_sources, read_hybrid_summary, run_hybrid
    from .sift import run_sift

    def do_features(reuse):
        return _own_output(lambda ow: run_sift(image_path, sift_dir, pairs_path, conf.sift, overwrite=ow, scan=scan,
                                               features_only=True, mask_path=mask_path))

    sift_db = st.run("sift_features", sift_key, do_features, lambda r: f"SIFT keypoints and matches in {r}",
                     watch=(sift_dir / "config.json",))
    hybrid_dir = output_path / "hybrid"

    def do_hybrid(reuse):
        from .hybrid import matcher_scales
        from .images import image_size

        # SEM's downscale factor per image (given raw matches: assumed made with conf.match's resize_max)
        sizes = {n: tuple(scan.sizes[n]) if n in scan.sizes else image_size(image_path / n) for n in names}
        scales = matcher_scales(sizes, conf.match.resize_max, conf.match.upsample)
        run_hybrid(raw_path, sift_db, hybrid_dir, conf.hybrid, conf.tracks, pairs=_read(pairs_path, names),
                   scales=scales)
        return read_hybrid_summary(hybrid_dir)

    hkey = config_hash({"hybrid": to_dict(conf.hybrid), "tracks": to_dict(conf.tracks), "match": match_key,
                        "sift": sift_key})
    hinfo = st.run("hybrid", hkey, do_hybrid,
                   lambda r: f"{r['stats']['sem_snapped']} of {r['stats']['sem_raw_matches']} SEM matches snapped "
                             f"to SIFT, {r['stats']['matches']} matches ({r['stats']['matches_both']} both), "
                             f"{r['tracks']['tracks']} tracks ({r['tracks']['mixed']} mixed)",
                   watch=(hybrid_dir / "hybrid.json",))
    db_path = hybrid_dir / "database.db"
    db_key = config_hash({"database": to_dict(conf.database), "images": names, "hybrid": hinfo["hash"]})

    def do_database(reuse):
        if reuse and db_path.is_file():
            return "reused"
        D.create_database(image_path, db_path, conf.database, image_list=names, overwrite=True, scan=scan)
        side = M.verify_record_path(db_path)
        if side.exists():
            side.unlink()
        D.import_features(db_path, hybrid_dir / "features.h5", hybrid_dir / "matches.h5")
        return "imported"

    st.run("hybrid_database", db_key, do_database, lambda r: r, watch=(D.config_path_for(db_path),))
    verify_key = config_hash({"verify": to_dict(conf.verify), "database": db_key})
    model_dir = hybrid_dir / "model"
    map_key = config_hash({"map": to_dict(conf.map), "verify": verify_key})

    def do_verify(reuse):
        return _verify_stage(db_path, conf.verify, reuse)

    try:
        if not hinfo["stats"]["matches"]:
            raise NothingReconstructed("reconstruct: SEM+SIFT found no match in any pair: nothing to reconstruct")
        st.run("hybrid_verify", verify_key, do_verify, lambda r: r, watch=(M.verify_record_path(db_path),))
        st.run("hybrid_map", map_key,
               lambda reuse: _own_output(lambda ow: M.run_mapping(db_path, image_path, model_dir, conf.map,
                                                                  overwrite=ow, scan=scan)),
               lambda r: _map_detail(r, model_dir), watch=(model_dir / "config.json",))
    except NothingReconstructed as e:
        logger.warning("SEM+SIFT reconstructed nothing: %s", e)
        st.data["stages"].pop("hybrid_map", None)
        st.save()
        return None
    result_dir = model_dir
    if conf.refine.enabled and conf.refine.after_mapping:  # --refine all: the model round on the hybrid's model too
        result_dir, map_key = _refine_model_stage(st, "hybrid_refine_model", image_path, conf, model_dir,
                                                  hybrid_dir / "model_refined", map_key,
                                                  rounds=conf.hybrid_model_rounds)

    def do_evaluate(reuse):
        m = evaluate_model(result_dir, reference_path)
        m["mixed_tracks"] = model_track_sources(result_dir / "sparse" / "0", hybrid_dir)
        return m

    m = st.run("hybrid_evaluate", map_key, do_evaluate,
               lambda m: _metric_line(m) + f", {m['mixed_tracks']['mixed']} tracks mix SEM and SIFT")
    stages = st.data["stages"]
    tm = {k: stages[k]["compute_seconds"] for k in ("pairs", "match") if k in stages}
    tm.update(_sift_feature_seconds(sift_dir, stages.get("sift_features", {}).get("compute_seconds", 0.0)))
    for k in ("hybrid", "hybrid_database", "hybrid_verify", "hybrid_map", "hybrid_refine_model"):
        if k in stages and (k != "hybrid_refine_model" or result_dir != model_dir):  # (not an earlier run's round)
            tm[k.replace("hybrid_", "") if k != "hybrid" else "snap+merge"] = stages[k]["compute_seconds"]
    tm["total"] = sum(tm.values())
    m["timings"] = tm
    metrics["SEM+SIFT"] = m
    return result_dir


def _refine_model_stage(st: "_Stages", stage: str, image_path: Path, conf: ReconstructConfig, model_dir: Path,
                        result_dir: Path, map_key: str, rounds: int | None = None) -> tuple[Path, str]:
    """``--refine all``: the model rounds of :func:`sem_sfm.refine.refine_model` on a mapped model
    (``model_dir/sparse/0``: SEM's ``sem/``, or the hybrid's ``hybrid/model``) into ``result_dir``, as the
    stage ``stage``, with the distortion kept fixed when the mapper did. Its observations are refined
    against each point's best-fitting one, bundle-adjusted, filtered and completed. For the hybrid
    (``--features sem+sift``) only this round runs: its keypoints and matches (``features.h5``, the
    database) are left as they are, since a refinement before the database would move SIFT's keypoints.
    ``rounds``: the number of model rounds instead of ``conf.refine.model_rounds`` (the hybrid's).
    Returns ``(result_dir, the key of what is evaluated)``."""
    import dataclasses

    from .refine import algorithm_dict as refine_dict, describe_rounds, refine_model

    model_refine = _refine_conf_for_model(conf.refine, conf.map, model_dir)
    if rounds is not None:  # (the hybrid's: ReconstructConfig.hybrid_model_rounds)
        model_refine = dataclasses.replace(model_refine, model_rounds=rounds)
    key = config_hash({"map": map_key, "refine_model": refine_dict(model_refine)})

    def line(_):
        rs = json.loads((result_dir / "config.json").read_text())["stats"]
        return (f"{rs['moved']} of {rs['searches']} observations moved (median {rs['median_move']:.2f} px), "
                f"reprojection error {rs['before']['mean_reprojection_error']:.3f} -> "
                f"{rs['after']['mean_reprojection_error']:.3f} px after bundle adjustment, "
                f"{rs['observations_filtered']} observations filtered, {rs['observations_added']} added, "
                f"{describe_rounds(rs)}")

    st.run(stage, key,
           lambda reuse: refine_model(model_dir / "sparse" / "0", image_path, result_dir, model_refine),
           line, watch=(result_dir / "config.json",))
    return result_dir, key


def _sift_feature_seconds(sift_dir: Path, fallback: float) -> dict:
    """The SIFT baseline's extraction and matching times (as computed, also when its run was reused)."""
    for name, key in (("config.json", "feature_timings"), ("timings.json", None)):
        try:
            rec = json.loads((sift_dir / name).read_text())
        except (OSError, ValueError):
            continue
        rec = rec.get(key) if key else rec
        if isinstance(rec, dict) and "extraction" in rec and "matching" in rec:
            return {"sift extraction": float(rec["extraction"]), "sift matching": float(rec["matching"])}
    return {"sift features": float(fallback)}


def _refine_conf_for_model(refine_conf, map_conf, map_dir: Path):
    """The refinement settings for the model round: its bundle adjustment keeps the distortion fixed
    when the mapper did (``MapConfig.ba_refine_extra_params`` off, or the distortion fallback kept the
    distortion-fixed run because the refined one diverged), instead of refining it again."""
    import dataclasses

    try:
        fb = json.loads((map_dir / "config.json").read_text()).get("distortion_fallback") or {}
    except (OSError, ValueError):
        fb = {}
    if not map_conf.ba_refine_extra_params or fb.get("kept") == "distortion_fixed":
        return dataclasses.replace(refine_conf, ba_refine_extra=False)
    return refine_conf


def _map_detail(sparse, map_dir: Path) -> str:
    """The stage-table line of ``map``: the model path, and what the distortion fallback and re-check did."""
    try:
        rec = json.loads((map_dir / "config.json").read_text())
    except (OSError, ValueError):
        return str(sparse)
    notes = []
    fb = rec.get("distortion_fallback")
    if fb:
        notes.append(f"distortion diverged: kept the {fb['kept'].replace('_', '-')} run")
    sk = rec.get("skeleton")
    if sk and sk.get("pairs_dropped"):
        notes.append(f"skeleton of {sk['skeleton_pairs']} pairs: {len(sk['pairs_dropped'])} pair(s) that land off its "
                     f"points left out")
    rc = rec.get("recheck")
    if rc and rc.get("kept_round"):
        notes.append(f"re-check: round {rc['kept_round']} kept, {len(rc['pairs_dropped'])} contradicted pair(s) "
                     f"left out")
    sup = rec.get("support") or {}
    if sup.get("unexplained_pairs"):
        notes.append(f"{sup['unexplained_pairs']} strong verified pair(s) not explained in 3D: repeated structure? "
                     f"(config.json 'support')")
    return str(sparse) + (f" ({'; '.join(notes)})" if notes else "")


def _own_output(fn):
    """Run a stage that caches itself in a sub-folder of OUTPUT_PATH: reuse its cache when it
    matches (``overwrite=False``); a sub-folder holding another configuration's output is ours
    to replace (``overwrite=True``), never anything outside it."""
    try:
        return fn(False)
    except NothingReconstructed:
        raise
    except SemSfmError as e:
        if "--overwrite" not in str(e):
            raise
        logger.info("replacing a stale output: %s", e)
        return fn(True)


def _failed_metrics(num_images: int, reference_path, other: dict | None) -> dict:
    """Metrics of a run that reconstructed nothing (every ground-truth pair counts as failed)."""
    m: dict[str, Any] = {"num_registered": 0, "num_images": num_images, "num_points3D": 0,
                         "mean_track_length": 0.0, "mean_reprojection_error": None, "failed": True}
    if reference_path is not None and other and other.get("auc"):
        m["auc"] = {k: 0.0 for k in other["auc"]}
        m["num_images"] = other.get("num_images", num_images)
        m["median_error"] = float("inf")
    return m


def _read(pairs_path: Path, names):
    from .pairs import read_pairs

    return read_pairs(pairs_path, names)


def _metric_line(m: dict) -> str:
    s = f"{m['num_registered']}/{m['num_images']} registered, {m['num_points3D']} points, " \
        f"track {m['mean_track_length']:.2f}"
    if m.get("auc"):
        s += f", AUC@5 {m['auc'].get('5', float('nan')):.1f}"
    return s


def format_stage_table(rows) -> str:
    w = max(len(r[0]) for r in rows) if rows else 5
    return "\n".join(f"  {n:<{w}}  {s:8.2f}s  {d}" for n, s, d in rows)


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "reconstruct",
        help="the whole SEM pipeline: pairs, match, tracks, database, verify, map, metrics (cached)",
        description="Reconstruct an image folder with SEM matches and COLMAP. Every stage is cached in "
        "OUTPUT_PATH and reused on a re-run; an interrupted matching run resumes.",
    )
    from .cli_args import add_path_arguments  # IMAGE_PATH OUTPUT_PATH or --image_path/--output_path

    add_path_arguments(p, ("image_path", "image folder"), ("output_path", "output folder (created; caches live here)"))
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="base configuration")
    p.add_argument("--pairs", choices=PAIR_MODES, help="pair selection (default auto: exhaustive up to 40 images, "
                   "else retrieval)")
    p.add_argument("--overlap", type=int, help="sequential: neighbours after each image")
    p.add_argument("--num_neighbours", type=int, help="retrieval: pairs per image")
    p.add_argument("--pairs_path", help="pairs mode 'file': the pairs file")
    p.add_argument("--device", help="SEM device: auto | cpu | cuda")
    p.add_argument("--resize_max", type=int, help="longest side of the images fed to SEM")
    p.add_argument("--checkpoint", type=checkpoint_path,
                   help="SEM checkpoint: a path, or shipped weights by name (default, aliked); default: default")
    p.add_argument("--batch_size", type=int, help="pairs per SEM forward pass")
    p.add_argument("--num_threads", type=int, help="CPU threads for SEM (0 = torch's default)")
    from .match import add_executor_args

    add_executor_args(p)
    from .match import add_match_filter_args

    add_match_filter_args(p)
    p.add_argument("--cell_size", type=float, help="tracks (--merge cells): quantisation cell in pixels")
    p.add_argument("--merge", choices=["cluster", "cells"], help="tracks: endpoints -> keypoints by radius "
                   "clustering (default) or square cells")
    p.add_argument("--merge_radius", type=float, help="tracks (--merge cluster): clustering radius in pixels")
    p.add_argument("--fuse_radius", type=float, help="tracks: fuse keypoints the track graph links within this "
                   "many pixels (0 = drop such matches)")
    p.add_argument("--refine", choices=REFINE_MODES, help="multi-view refinement of SEM's tracks (sem_sfm.refine): "
                   "off, tracks (between tracks and database), all (default: also rounds after mapping, "
                   "with the model's geometry, and bundle adjustment)")
    p.add_argument("--min_num_inliers", type=int, help="verification: inliers a pair needs (default "
                   f"{SEM_MIN_NUM_INLIERS} for SEM's dense matches; the SIFT baseline keeps COLMAP's 15)")
    p.add_argument("--camera_mode", choices=["AUTO", "SINGLE", "PER_FOLDER", "PER_IMAGE"],
                   help="cameras of the database (and of the SIFT baseline): AUTO (default) = a camera per image "
                   "size x EXIF make/model/focal length, as COLMAP (one shared camera when no image has EXIF and "
                   "all have one size); SINGLE; PER_FOLDER; PER_IMAGE")
    p.add_argument("--camera_model", help="COLMAP camera model (default SIMPLE_RADIAL)")
    p.add_argument("--camera_params", help="known intrinsics 'f,cx,cy[,k]' in the camera model's order")
    p.add_argument("--mapper", choices=MAPPER_CHOICES, help="COLMAP mapper, for SEM and the SIFT baseline: "
                   "incremental, global (GLOMAP), hierarchical (clusters mapped in parallel, then merged) or auto. "
                   f"Default: auto for SEM, the incremental mapper up to {MapConfig.auto_incremental_max_images} images and the "
                   "hierarchical one above (large scenes); the SIFT baseline keeps COLMAP's incremental mapper")
    p.add_argument("--recheck_rounds", type=int, help="mapping: re-check rounds of the verified pairs against the "
                   "model, for SEM and the SIFT baseline (MapConfig.recheck_rounds; 0 = off)")
    p.add_argument("--skeleton_min_images", type=int, help="mapping, for SEM and the SIFT baseline: from this many "
                   "images on, map each image's strongest pairs first and leave out the other pairs whose matches land "
                   f"off that model's points (MapConfig.skeleton_min_images, default {MapConfig.skeleton_min_images}; "
                   "0 = never)")
    p.add_argument("--reference_model", type=Path, help="ground-truth COLMAP model to evaluate against")
    p.add_argument("--mask_path", type=Path, help="masks, as COLMAP: MASK_PATH/<image name>.png of the image's size, "
                   "zero = ignore (SEM's matches there are dropped, retrieval does not pool them, SIFT gets them "
                   "too); an image without a mask file is not masked")
    p.add_argument("--raw_matches", type=Path, help="use these dense matches (matches_raw.h5 layout) instead of "
                   "running SEM")
    p.add_argument("--with-sift", dest="with_sift", action="store_true",
                   help="also run COLMAP's SIFT pipeline on the same pairs and print the comparison")
    p.add_argument("--features", choices=FEATURE_MODES, default=None,
                   help="sem (default): SEM's matches; sem+sift: also COLMAP's SIFT keypoints and matches, SEM's "
                   "matches snapped to them (sem_sfm.hybrid; with --with-sift the table shows SEM, SEM+SIFT, SIFT)")
    p.add_argument("--overwrite", action="store_true", help="recompute everything in OUTPUT_PATH")
    p.set_defaults(func=_cli)


def conf_from_args(args) -> ReconstructConfig:
    over: dict[str, dict] = {"pairs": {}, "match": {}, "tracks": {}, "database": {}, "map": {}}
    if args.pairs is not None:
        over["pairs"]["mode"] = args.pairs
    for k in ("overlap", "num_neighbours", "pairs_path"):
        if getattr(args, k) is not None:
            over["pairs"][k] = getattr(args, k)
    if args.pairs_path is not None and args.pairs is None:
        over["pairs"]["mode"] = "file"
    from .match import EXECUTOR_ARGS, MATCH_FILTER_ARGS

    for k in ("device", "resize_max", "checkpoint", "batch_size", "num_threads", *MATCH_FILTER_ARGS, *EXECUTOR_ARGS):
        if getattr(args, k, None) is not None:
            over["match"][k] = getattr(args, k)
    for arg, key in (("cell_size", "cell_size"), ("merge", "method"), ("merge_radius", "radius"),
                     ("fuse_radius", "fuse_radius")):
        if getattr(args, arg, None) is not None:
            over["tracks"][key] = getattr(args, arg)
    for k in ("camera_mode", "camera_model", "camera_params"):
        if getattr(args, k) is not None:
            over["database"][k] = getattr(args, k)
    if args.mapper is not None:
        over["map"]["mapper"] = args.mapper
    if getattr(args, "recheck_rounds", None) is not None:
        over["map"]["recheck_rounds"] = args.recheck_rounds
    if getattr(args, "skeleton_min_images", None) is not None:
        over["map"]["skeleton_min_images"] = args.skeleton_min_images
    if getattr(args, "refine", None) is not None:
        over["refine"] = {"enabled": args.refine != "off", "after_mapping": args.refine == "all"}
    if getattr(args, "min_num_inliers", None) is not None:
        over["verify"] = {"min_num_inliers": args.min_num_inliers}
    sift_over: dict = {k: v for k, v in over["database"].items()}
    if over["map"]:
        sift_over["map"] = dict(over["map"])  # the same mapper settings for SIFT
    if sift_over:
        over["sift"] = sift_over  # the same cameras for SIFT
    if getattr(args, "features", None) is not None:
        over["features"] = args.features
    return PRESETS.get_conf(args.preset, {k: v for k, v in over.items() if v})


def _print_skipped(images: dict) -> None:
    skipped = images.get("skipped") or []
    if skipped:
        print(f"\nskipped {len(skipped)} file(s) of the image folder:")
        for s in skipped:
            print(f"  {s['name']}: {s['reason']}")


def _cli(args) -> int:
    conf = conf_from_args(args)
    try:
        info = reconstruct(args.image_path, args.output_path, conf, args.reference_model,
                           with_sift=args.with_sift, overwrite=args.overwrite, raw_matches_path=args.raw_matches,
                           mask_path=getattr(args, "mask_path", None))
    except NothingReconstructed:
        summary = Path(args.output_path) / SUMMARY
        if summary.is_file():
            data = json.loads(summary.read_text())
            print("stages:")
            print(format_stage_table(data.get("stage_table") or []))
            if data.get("table"):
                print()
                print(data["table"])
            _print_skipped(data.get("images") or {})
        raise
    print("stages:")
    print(format_stage_table(info["stage_table"]))
    print(f"total {info['total_seconds']:.1f}s")
    if info.get("table"):
        print()
        print(info["table"])
    if info.get("hybrid_description"):
        print(f"\n{info['hybrid_description']}")
    _print_skipped(info.get("images") or {})
    print(f"\nmodel: {info['model_path']}")
    return 0


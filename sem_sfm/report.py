"""``sem-sfm compare IMAGE_PATH OUTPUT_PATH``: SEM against COLMAP's SIFT, as a report to look at.

:func:`compare` runs (or reuses, every stage is cached) SEM's reconstruction of ``IMAGE_PATH``
(:func:`sem_sfm.reconstruct.reconstruct`) and COLMAP's SIFT pipeline on the same images and
the same pairs (``OUTPUT_PATH/pairs.txt``), then :func:`write_report` writes into
``OUTPUT_PATH``:

- ``metrics.json``: ``labels``, ``reference``, ``metrics`` (``{label: evaluate_model dict}``,
  computed by :func:`sem_sfm.evaluate.compare_models`, so identical to ``sem-sfm evaluate``),
  ``failed`` (``{label: message}`` for a side that built no model), ``stage_times``,
  ``per_image``, ``pair_matches``, ``alignment``, ``example_pairs``, ``figures``;
- ``figures/*.png``: pose-error CDF, per-image registration and errors, track-length and
  reprojection-error histograms, matches-per-pair heat maps, both models drawn from the same
  viewpoints after a similarity alignment (to the ground truth when given), and the best and
  worst pairs with SEM's matches against SIFT's inlier matches;
- ``report.html``: all of it in one self-contained page (figures embedded as base64 PNG, no
  external resource), readable offline, with an interactive 3D view of the models (plotly; its
  plotly.js, about 4.8 MB, embedded once in the page): each model's points (at most
  ``max_points_3d``, a fixed-seed subset) and camera frusta, and the ground truth's cameras, all in
  the alignment's target frame. ``metrics.json``'s ``view3d`` says what it shows and what is missing.

The metric code lives in :mod:`sem_sfm.evaluate` only; this module reads models and databases
and draws. A side that fails (no model, no verified pair, a crash in SEM) is reported as failed
in the table and the figures instead of stopping the report.

Coordinates: keypoints read from a COLMAP database have the pixel-CORNER origin; they are drawn
with 0.5 subtracted (matplotlib's ``imshow`` puts pixel centres at integers). Camera poses are
``cam_from_world``; a camera centre is ``-R^T t``.

Alignment: a similarity ``target_from_model`` (scale, rotation, translation) estimated by
LO-RANSAC (``pycolmap.estimate_sim3d_robust``) on the camera centres of the images both models
registered, with an inlier threshold of ``align_max_error`` times the spread of the target's
centres, refined by least squares on the inliers (``pycolmap.estimate_sim3d``). The target is
the ground truth when given, else the SIFT model (else SEM's).
"""

from __future__ import annotations

import argparse
import base64
import html
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from .config import Presets, atomic_write_text, to_dict
from .errors import SemSfmError

logger = logging.getLogger(__name__)

MADE_BY = "sem-sfm compare"
REPORT_FILES = ("report.html", "metrics.json", "figures")
COLOURS = {"SEM": "#d62728", "SIFT": "#1f77b4", "SEM+SIFT": "#2ca02c"}  # fixed colour per method in every figure
_OTHER_COLOURS = ("#2ca02c", "#9467bd", "#8c564b", "#e377c2")


@dataclass(frozen=True)
class ReportConfig:
    """What the report draws and how."""

    dpi: int = 80  # resolution of the PNG figures (dots per inch; figure sizes are in inches)
    max_points_drawn: int = 40000  # 3D points drawn per model and view (random subset, fixed seed)
    max_lines_drawn: int = 150  # match lines drawn per example pair and method (random subset)
    num_example_pairs: int = 2  # example pairs shown: the worst, the best, then alternating inwards
    align_max_error: float = 0.05  # alignment inlier threshold, times the target's camera-centre spread
    heatmap_labels_max: int = 40  # image names written on the heat-map axes up to this many images
    cdf_min_error: float = 0.05  # left end of the pose-error CDF's log axis (degrees)
    # The interactive 3D view (plotly, its plotly.js embedded once in the page):
    view3d: bool = True  # add it to report.html
    max_points_3d: int = 20000  # 3D points per model in it (random subset, fixed seed; ~0.3 MB per model)
    frustum_size: float = 0.12  # frustum depth, times the RMS spread of the (ground truth's) camera centres


PRESETS = Presets(ReportConfig, {
    "default": {},
    "draft": {"dpi": 40, "max_points_drawn": 5000, "max_lines_drawn": 50,  # quick look, small page
              "max_points_3d": 5000},
    "print": {"dpi": 150},  # sharper figures, larger page
})


@dataclass
class Side:
    """One reconstruction to compare (``model_path`` None: it failed, ``error`` says why)."""

    label: str
    model_path: Path | None = None  # COLMAP model folder
    database_path: Path | None = None  # the database it was mapped from (for match counts)
    stage_times: dict[str, float] = field(default_factory=dict)  # seconds per stage
    error: str | None = None  # why there is no model
    extra_metrics: dict = field(default_factory=dict)  # metrics of its own for the table (SEM+SIFT: mixed_tracks)


# ----------------------------------------------------------------------------- run or reuse


def _colour(label: str, k: int) -> str:
    return COLOURS.get(label, _OTHER_COLOURS[k % len(_OTHER_COLOURS)])


def _find_database(given: Path, model_dir: Path) -> Path | None:
    """``database.db`` of a sem-sfm output folder (SIFT: beside sparse/; SEM: in the folder above sem/)."""
    for cand in (given, given.parent, model_dir.parent.parent, model_dir.parent.parent.parent):
        f = cand / "database.db"
        if f.is_file():
            return f
    return None


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _sem_stage_times(output_path: Path) -> dict[str, float]:
    """Seconds per SEM stage from ``reconstruct.json`` (pairs ... map), plus their total: the time of the run
    that computed each stage (``compute_seconds``, as ``reconstruct``'s own table), else that of the last run."""
    data = _read_json(output_path / "reconstruct.json") or {}
    out = {}
    for name in ("pairs", "match", "tracks", "refine", "database", "verify", "map", "refine_model"):
        st = (data.get("stages") or {}).get(name) or {}
        sec = st.get("compute_seconds", st.get("seconds"))
        if isinstance(sec, (int, float)):
            out[name] = float(sec)
    if out:
        out["total"] = float(sum(out.values()))
    return out


def _timings_json(model_dir: Path, given: Path) -> dict[str, float]:
    for cand in (model_dir, model_dir.parent, model_dir.parent.parent, given):
        d = _read_json(cand / "timings.json")
        if d is not None:
            return {k: float(v) for k, v in d.items() if isinstance(v, (int, float))}
    return {}


def side_from_path(label: str, path: str | Path) -> Side:
    """A :class:`Side` for an existing model folder or sem-sfm output folder."""
    from .evaluate import find_model_dir

    given = Path(path)
    model_dir = find_model_dir(given)
    times = _timings_json(model_dir, given)
    if label == "SEM":
        root = model_dir.parent.parent.parent  # OUTPUT/sem/sparse/0 -> OUTPUT
        times = _sem_stage_times(root) or times
    return Side(label, model_dir, _find_database(given, model_dir), times)


def _result_model(output_path: Path, label: str, fallback: Path) -> Path:
    """The model ``reconstruct`` made its result for ``label`` ("SEM" | "SEM+SIFT"): the refined one of
    ``--refine all`` (``sem_refined/``, ``hybrid/model_refined/``) as recorded in ``reconstruct.json``, else
    ``fallback`` (the mapped model)."""
    m = ((_read_json(output_path / "reconstruct.json") or {}).get("metrics") or {}).get(label) or {}
    rec = m.get("model") if isinstance(m, dict) else None
    if rec and (Path(rec) / "images.bin").is_file() and Path(rec).resolve().is_relative_to(output_path.resolve()):
        return Path(rec)
    return fallback


def _error_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[-1] if msg else ''}".strip(": ")


def _run_sem_and_sift(image_path: Path, output_path: Path, conf, reference_path, with_sift: bool,
                      overwrite: bool, scan=None) -> tuple[Side, Side | None]:
    """SEM by ``reconstruct`` (and SIFT on its pairs); a failing SEM side does not stop SIFT.
    ``scan``: the run's one :func:`sem_sfm.images.scan_images` of ``image_path``, handed to both."""
    from .reconstruct import ReconstructConfig, reconstruct
    from .sift import run_sift

    conf = conf or ReconstructConfig()
    sem_dir = output_path / "sem"
    sem = Side("SEM")
    try:
        reconstruct(image_path, output_path, conf, reference_path, with_sift=with_sift,
                    overwrite=overwrite, scan=scan)
    except Exception as e:  # noqa: BLE001 - any failure of SEM's side is shown in the report
        if isinstance(e, SemSfmError) and not (output_path / "reconstruct.json").is_file():
            raise  # refused before anything ran (bad input, foreign output folder)
        logger.warning("SEM's reconstruction failed: %s", _error_line(e), exc_info=logger.isEnabledFor(10))
        sem.error = _error_line(e)
    sem.stage_times = _sem_stage_times(output_path)
    if sem.error is None:
        sem.model_path = _result_model(output_path, "SEM", sem_dir / "sparse" / "0")
    if (output_path / "database.db").is_file():
        sem.database_path = output_path / "database.db"
    if not with_sift:
        return sem, None
    sift = Side("SIFT")
    sift_dir = output_path / "sift"
    pairs_path = output_path / "pairs.txt"
    try:
        # Cached when reconstruct already ran it (same configuration, images and pairs).
        model = run_sift(image_path, sift_dir, pairs_path if pairs_path.is_file() else None, conf.sift, scan=scan)
        sift.model_path = Path(model)
    except Exception as e:  # noqa: BLE001
        logger.warning("SIFT's reconstruction failed: %s", _error_line(e))
        sift.error = _error_line(e)
    sift.stage_times = _timings_json(sift_dir, sift_dir)
    if (sift_dir / "database.db").is_file():
        sift.database_path = sift_dir / "database.db"
    return sem, sift


def _hybrid_side(output_path: Path) -> Side:
    """The SEM+SIFT column (``--features sem+sift``): ``reconstruct``'s hybrid model in ``OUTPUT/hybrid/model``,
    its stage times and mixed tracks from ``reconstruct.json``."""
    side = Side("SEM+SIFT")
    data = _read_json(output_path / "reconstruct.json") or {}
    m = (data.get("metrics") or {}).get("SEM+SIFT") or {}
    model = _result_model(output_path, "SEM+SIFT", output_path / "hybrid" / "model" / "sparse" / "0")
    if (model / "images.bin").is_file() and not m.get("failed"):
        side.model_path = model
    else:
        side.error = "SEM+SIFT reconstructed nothing"
    if (output_path / "hybrid" / "database.db").is_file():
        side.database_path = output_path / "hybrid" / "database.db"
    side.stage_times = {k: float(v) for k, v in (m.get("timings") or {}).items() if isinstance(v, (int, float))}
    if m.get("mixed_tracks"):
        side.extra_metrics = {"mixed_tracks": m["mixed_tracks"]}
    return side


def _hybrid_sentence(sides: Sequence[Side]) -> str | None:
    """The report's one sentence on what SEM+SIFT is (from ``hybrid/hybrid.json``), when it is a column."""
    for s in sides:
        if s.label == "SEM+SIFT":
            for cand in ([s.model_path.parents[2]] if s.model_path is not None else []) + \
                        ([s.database_path.parent] if s.database_path is not None else []):
                info = _read_json(cand / "hybrid.json") or {}
                if info.get("description"):
                    return str(info["description"])
    return None


def _check_report_output(output_path: Path, overwrite: bool) -> None:
    if output_path.exists() and not output_path.is_dir():
        raise SemSfmError(f"output path {output_path} exists and is not a folder")
    html_path = output_path / "report.html"
    if html_path.exists() and not overwrite:
        prev = _read_json(output_path / "metrics.json") or {}
        if prev.get("made_by") != MADE_BY:
            raise SemSfmError(f"{html_path} exists and was not written by `{MADE_BY}`; "
                              "pass --overwrite or choose another folder")


def compare(
    image_path: str | Path,
    output_path: str | Path,
    reference_path: str | Path | None = None,
    conf=None,
    report_conf: ReportConfig | None = None,
    sem_model: str | Path | None = None,
    sift_model: str | Path | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Run or reuse SEM's and SIFT's reconstructions of ``image_path``; write the report.

    ``conf``: a :class:`sem_sfm.reconstruct.ReconstructConfig` (its ``sift`` part configures
    SIFT). ``sem_model`` / ``sift_model``: existing model folders or sem-sfm output folders to
    use instead of running that side (SIFT is then run on ``output_path/pairs.txt`` if SEM made
    it, else exhaustively). Returns the dictionary written to ``output_path/metrics.json``,
    with ``report_path``.
    """
    from .images import scan_images, usable_names

    image_path, output_path = Path(image_path), Path(output_path)
    if not image_path.is_dir():
        raise SemSfmError(f"image folder {image_path} does not exist")
    scan = scan_images(image_path)  # the run's one scan of the folder, handed to every stage
    names = usable_names(scan, image_path)
    if len(names) < 2:
        raise SemSfmError(f"compare: {image_path} holds {len(names)} image; at least 2 are needed")
    if reference_path is not None:
        from .evaluate import find_model_dir

        find_model_dir(reference_path)  # fails early, naming the path
    _check_report_output(output_path, overwrite)
    t0 = time.perf_counter()
    sem = side_from_path("SEM", sem_model) if sem_model is not None else None
    sift = side_from_path("SIFT", sift_model) if sift_model is not None else None
    if sem is None:
        sem, ran_sift = _run_sem_and_sift(image_path, output_path, conf, reference_path,
                                          with_sift=sift is None, overwrite=overwrite, scan=scan)
        sift = sift or ran_sift
    hybrid = _hybrid_side(output_path) if getattr(conf, "features", "sem") == "sem+sift" else None
    if sift is None:
        from .reconstruct import ReconstructConfig
        from .sift import run_sift

        sift = Side("SIFT")
        pairs_path = output_path / "pairs.txt"
        sift_dir = output_path / "sift"
        try:
            sift.model_path = Path(run_sift(image_path, sift_dir, pairs_path if pairs_path.is_file() else None,
                                            (conf or ReconstructConfig()).sift, scan=scan))
        except Exception as e:  # noqa: BLE001
            sift.error = _error_line(e)
        sift.stage_times = _timings_json(sift_dir, sift_dir)
        sift.database_path = sift_dir / "database.db" if (sift_dir / "database.db").is_file() else None
    result = write_report(output_path, [sem, *([hybrid] if hybrid else []), sift], image_path, reference_path,
                          report_conf, pairs_path=output_path / "pairs.txt", scan=scan)
    logger.info("report written to %s (%.1f s)", result["report_path"], time.perf_counter() - t0)
    return result


# ----------------------------------------------------------------------------- data from models


def camera_centres(model) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``name -> (centre (3,), viewing direction (3,))`` of every registered image of ``model``."""
    out = {}
    for im in model.images.values():
        if im.has_pose:
            out[im.name] = (np.asarray(im.projection_center(), dtype=np.float64).reshape(3),
                            np.asarray(im.viewing_direction(), dtype=np.float64).reshape(3))
    return out


def camera_corner_rays(model) -> dict[str, np.ndarray]:
    """``name -> (4, 3)`` world directions of the rays through the image corners of every registered image.

    Each ray is scaled to depth 1 along the camera's optical axis (``R^T (x, y, 1)`` with ``(x, y)`` the
    corner's normalised coordinates), so ``centre + d * rays`` is the frustum's image plane at depth ``d``.
    Corners in order: top-left, top-right, bottom-right, bottom-left (pixel-corner coordinates
    ``(0, 0)``, ``(w, 0)``, ``(w, h)``, ``(0, h)``).
    """
    out = {}
    for im in model.images.values():
        if not im.has_pose:
            continue
        cam = model.cameras[im.camera_id]
        w, h = float(cam.width), float(cam.height)
        xy = np.asarray(cam.cam_from_img(np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)), np.float64)
        rays = np.concatenate([xy.reshape(4, 2), np.ones((4, 1))], axis=1)
        R = np.asarray(im.cam_from_world().rotation.matrix(), dtype=np.float64)
        out[im.name] = rays @ R  # rows: R^T ray
    return out


def per_image_stats(model, names: Sequence[str] = ()) -> dict[str, dict[str, Any]]:
    """``name -> {registered, num_points3D, mean_reprojection_error (px or None)}``.

    For every image of ``model`` and every name of ``names`` (absent from the model: not registered).
    """
    out = {n: {"registered": False, "num_points3D": 0, "mean_reprojection_error": None} for n in names}
    for im in model.images.values():
        if not im.has_pose:
            out[im.name] = {"registered": False, "num_points3D": 0, "mean_reprojection_error": None}
            continue
        errs = []
        for p2 in im.points2D:
            if p2.has_point3D():
                uv = im.project_point(model.points3D[p2.point3D_id].xyz)
                if uv is not None:
                    errs.append(float(np.linalg.norm(np.asarray(uv) - np.asarray(p2.xy))))
        out[im.name] = {"registered": True, "num_points3D": len(errs),
                        "mean_reprojection_error": float(np.mean(errs)) if errs else None}
    return out


def point_arrays(model) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``xyz (P,3) f64, rgb (P,3) f32 in [0,1], track length (P,) int, reprojection error (P,) f64``."""
    pts = list(model.points3D.values())
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.float32), np.zeros(0, int), np.zeros(0)
    xyz = np.array([p.xyz for p in pts], dtype=np.float64)
    rgb = np.array([p.color for p in pts], dtype=np.float32) / 255.0
    tl = np.array([p.track.length() for p in pts], dtype=int)
    err = np.array([p.error for p in pts], dtype=np.float64)
    return xyz, rgb, tl, err


def pair_match_counts(database_path: Path | None) -> dict[tuple[str, str], tuple[int, int]]:
    """``(name0, name1) sorted -> (raw matches, verified inlier matches)`` of a COLMAP database."""
    if database_path is None or not Path(database_path).is_file():
        return {}
    from .database import read_matches, read_verified_matches

    raw = read_matches(database_path)
    ver = read_verified_matches(database_path)
    out = {}
    for key in set(raw) | set(ver):
        a, b = sorted(key)
        out[(a, b)] = (len(raw.get(key, ())), len(ver.get(key, ())))
    return out


def pair_matches(database_path: Path | None, name0: str, name1: str):
    """``(kp0 (M,2), kp1 (M,2), inlier (M,) bool)`` of the pair's raw matches, pixel-CENTRE origin.

    Keypoints are in original-image pixels; None if the database lacks the pair.
    """
    if database_path is None or not Path(database_path).is_file():
        return None
    from .database import read_keypoints, read_matches, read_verified_matches

    raw, ver, kps = read_matches(database_path), read_verified_matches(database_path), read_keypoints(database_path)
    flip = False
    key = (name0, name1)
    if key not in raw and (name1, name0) in raw:
        key, flip = (name1, name0), True
    if key not in raw or key[0] not in kps or key[1] not in kps:
        return None
    m = raw[key]
    inl = {tuple(x) for x in ver.get(key, np.zeros((0, 2), int)).tolist()}
    is_inlier = np.array([tuple(x) in inl for x in m.tolist()], dtype=bool)
    k0 = kps[key[0]][m[:, 0]] - 0.5  # COLMAP pixel corner -> pixel centre
    k1 = kps[key[1]][m[:, 1]] - 0.5
    if flip:
        k0, k1 = k1, k0
    return k0, k1, is_inlier


# ----------------------------------------------------------------------------- alignment


def _sim3_apply(sim, X: np.ndarray) -> np.ndarray:
    """``s R X + t`` for ``X (N,3)``."""
    if sim is None or len(X) == 0:
        return X
    M = np.asarray(sim.matrix(), dtype=np.float64)  # (3,4) = [s R | t]
    return X @ M[:, :3].T + M[:, 3]


def _sim3_rotate(sim, D: np.ndarray) -> np.ndarray:
    """``R D`` for directions ``D (N,3)``."""
    if sim is None or len(D) == 0:
        return D
    return D @ np.asarray(sim.rotation.matrix(), dtype=np.float64).T


def align_centres(src: Mapping[str, tuple], tgt: Mapping[str, tuple], max_error: float = 0.05):
    """Similarity ``tgt_from_src`` from the camera centres of the images both have.

    ``src`` / ``tgt``: :func:`camera_centres` dicts. Returns ``(pycolmap.Sim3d or None, info)``,
    ``info`` = ``{num_common, num_inliers, rmse (target units), rmse_relative (over the target's
    centre spread), scale}``; None when fewer than 3 images are shared or the estimate fails.
    """
    import pycolmap

    common = sorted(set(src) & set(tgt))
    info: dict[str, Any] = {"num_common": len(common)}
    if len(common) < 3:
        return None, info
    S = np.array([src[n][0] for n in common])
    T = np.array([tgt[n][0] for n in common])
    spread = float(np.sqrt(np.mean(np.sum((T - T.mean(0)) ** 2, axis=1)))) or 1.0
    opts = pycolmap.RANSACOptions()
    opts.max_error = max_error * spread
    opts.random_seed = 0
    sim = None
    try:
        sim = pycolmap.estimate_sim3d_robust(S, T, opts)
    except Exception as e:  # noqa: BLE001 - degenerate input: fall back to least squares
        logger.debug("robust sim3 failed: %s", e)
    if isinstance(sim, dict):  # some pycolmap versions return {"tgt_from_src": ..., "inlier_mask": ...}
        sim = sim.get("tgt_from_src")
    inl = np.ones(len(common), bool)
    if sim is not None:
        inl = np.linalg.norm(_sim3_apply(sim, S) - T, axis=1) <= opts.max_error
        if inl.sum() < 3:
            inl = np.ones(len(common), bool)
    try:
        refined = pycolmap.estimate_sim3d(S[inl], T[inl])
        sim = refined if refined is not None else sim
    except Exception as e:  # noqa: BLE001
        logger.debug("least-squares sim3 failed: %s", e)
    if sim is None:
        return None, info
    res = np.linalg.norm(_sim3_apply(sim, S) - T, axis=1)
    info.update(num_inliers=int(inl.sum()), rmse=float(np.sqrt(np.mean(res ** 2))),
                rmse_relative=float(np.sqrt(np.mean(res ** 2)) / spread),
                scale=float(np.asarray(sim.scale).reshape(-1)[0]))
    return sim, info


# ----------------------------------------------------------------------------- figures


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, dpi: int) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    _plt().close(fig)
    return path


def fig_pose_cdf(sides, metrics, failed, conf: ReportConfig, path: Path, thresholds) -> Path:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    xmax = 180.0
    for k, s in enumerate(sides):
        c = _colour(s.label, k)
        if s.label in failed:
            ax.plot([conf.cdf_min_error, xmax], [0, 0], color=c, lw=2, ls=":", label=f"{s.label}: no model")
            continue
        m = metrics[s.label]
        e = np.array([np.inf if v is None else v for _, _, v in m["pair_errors"]], dtype=np.float64)
        n = len(e)
        fin = np.sort(e[np.isfinite(e)])
        x = np.concatenate([[conf.cdf_min_error], np.maximum(fin, conf.cdf_min_error), [xmax]])
        y = np.concatenate([[np.mean(e <= conf.cdf_min_error) if n else 0],
                            np.arange(1, len(fin) + 1) / max(n, 1), [len(fin) / max(n, 1)]])
        auc5 = m["auc"].get("5")
        ax.step(x, 100 * y, where="post", color=c, lw=2,
                label=f"{s.label}: AUC@5 {auc5:.1f}%, {n - len(fin)} of {n} pairs failed")
    for t in thresholds:
        ax.axvline(t, color="0.7", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_xlim(conf.cdf_min_error, xmax)
    ax.set_ylim(0, 100)
    ax.set_xlabel("relative pose error (degrees, log scale; dashed: AUC thresholds)")
    ax.set_ylabel("pairs with error <= x (%)")
    ax.set_title("Relative pose error against the ground truth, all image pairs")
    ax.grid(alpha=0.3, which="both")
    ax.legend(loc="upper left", fontsize=9)
    return _save(fig, path, conf.dpi)


def per_image_pose_errors(metrics: Mapping[str, Any], names: Sequence[str]) -> dict[str, float | None]:
    """``name -> median relative pose error (degrees)`` over the ground-truth pairs with that image."""
    by: dict[str, list[float]] = {n: [] for n in names}
    for a, b, v in metrics.get("pair_errors") or []:
        e = math.inf if v is None else float(v)
        for n in (a, b):
            if n in by:
                by[n].append(e)
    return {n: (float(np.median(v)) if v else None) for n, v in by.items()}


def fig_per_image(names, sides, per_image, pose_by_image, failed, conf, path: Path) -> Path:
    plt = _plt()
    n = len(names)
    have_gt = bool(pose_by_image)
    fig, axes = plt.subplots(2, 1, figsize=(max(7.5, 0.45 * n + 2), 6.5), sharex=True)
    width = 0.8 / max(len(sides), 1)
    x = np.arange(n)
    for k, s in enumerate(sides):
        c = _colour(s.label, k)
        off = (k - (len(sides) - 1) / 2) * width
        if s.label in failed:
            for ax in axes:
                ax.plot([], [], color=c, lw=6, alpha=0.3, label=f"{s.label}: no model")
            continue
        st = per_image[s.label]
        reg = np.array([st.get(nm, {}).get("registered", False) for nm in names])
        if have_gt:
            v = np.array([pose_by_image[s.label].get(nm) for nm in names], dtype=object)
            vals = np.array([np.nan if (e is None or not math.isfinite(e)) else max(e, 1e-3) for e in v], float)
            axes[0].bar(x + off, vals, width, color=c, label=s.label)
        else:
            vals = np.array([st.get(nm, {}).get("num_points3D", 0) for nm in names], float)
            axes[0].bar(x + off, vals, width, color=c, label=s.label)
        rep = np.array([np.nan if st.get(nm, {}).get("mean_reprojection_error") is None
                        else st[nm]["mean_reprojection_error"] for nm in names], float)
        axes[1].bar(x + off, rep, width, color=c, label=s.label)
        for ax in axes:
            for i in np.nonzero(~reg)[0]:
                ax.annotate("x", (x[i] + off, 0), xycoords=("data", "axes fraction"), ha="center",
                            va="bottom", color=c, fontsize=12, fontweight="bold")
    if have_gt:
        axes[0].set_yscale("log")
        axes[0].set_ylabel("median pose error of\nits pairs (deg, log)")
        axes[0].set_title("Per image: registration (x = not registered or median pair error infinite) and errors")
    else:
        axes[0].set_ylabel("3D points observed")
        axes[0].set_title("Per image: registration (x = not registered), points observed and errors")
    axes[1].set_ylabel("mean reprojection\nerror (px)")
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(names, rotation=60, ha="right", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3, axis="y")
        ax.legend(fontsize=8, loc="upper right")
    return _save(fig, path, conf.dpi)


def fig_histograms(sides, points, failed, conf, path: Path) -> Path:
    plt = _plt()
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 3.8))
    tl_all = [points[s.label][2] for s in sides if s.label in points and len(points[s.label][2])]
    er_all = [points[s.label][3] for s in sides if s.label in points and len(points[s.label][3])]
    tmax = int(min(max([int(t.max()) for t in tl_all] + [3]), 40))
    emax = float(max([np.percentile(e, 99) for e in er_all] + [1.0]))
    tbins = np.arange(1.5, tmax + 1.5)
    ebins = np.linspace(0, emax, 41)
    for k, s in enumerate(sides):
        c = _colour(s.label, k)
        if s.label in failed or s.label not in points:
            a0.plot([], [], color=c, label=f"{s.label}: no model")
            a1.plot([], [], color=c, label=f"{s.label}: no model")
            continue
        _, _, tl, er = points[s.label]
        if len(tl) == 0:
            continue
        a0.hist(np.minimum(tl, tmax), bins=tbins, histtype="step", lw=2, color=c,
                label=f"{s.label}: {len(tl)} points, mean {tl.mean():.2f}")
        a1.hist(np.minimum(er, emax), bins=ebins, histtype="step", lw=2, color=c,
                label=f"{s.label}: mean {er.mean():.3f} px")
    a0.set_xlabel(f"track length (images per 3D point; last bin: >= {tmax})")
    a0.set_ylabel("3D points")
    a0.set_yscale("log")
    a1.set_xlabel("reprojection error of a 3D point (px, mean over its track; clipped at p99)")
    a1.set_ylabel("3D points")
    for ax in (a0, a1):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    a0.set_title("Track lengths")
    a1.set_title("Reprojection errors")
    return _save(fig, path, conf.dpi)


def fig_heatmaps(names, sides, counts, failed, conf, path: Path, tried=()) -> Path:
    """Raw matches above the diagonal, verified inliers below; ``tried`` pairs absent from a
    database count as 0 for a side that has a database."""
    plt = _plt()
    from matplotlib.colors import LogNorm

    n = len(names)
    idx = {nm: i for i, nm in enumerate(names)}
    mats = {}
    vmax = 1
    for s in sides:
        M = np.full((n, n), np.nan)
        if counts.get(s.label):
            for a, b in tried:
                if a in idx and b in idx:
                    M[idx[a], idx[b]] = M[idx[b], idx[a]] = 0
        for (a, b), (raw, ver) in counts.get(s.label, {}).items():
            if a in idx and b in idx:
                i, j = sorted((idx[a], idx[b]))
                M[i, j] = raw  # upper triangle: raw matches
                M[j, i] = ver  # lower triangle: verified inliers
        mats[s.label] = M
        if np.isfinite(M).any():
            vmax = max(vmax, np.nanmax(M))
    size = min(max(4.0, 0.28 * n + 2), 9)
    fig, axes = plt.subplots(1, len(sides), figsize=(size * len(sides) + 1, size), squeeze=False)
    im = None
    # white: pair not in the database; pink: 0 matches or 0 inliers
    cmap = plt.get_cmap("viridis").with_extremes(bad="white", under="#f2d0d0")
    for k, s in enumerate(sides):
        ax = axes[0, k]
        M = mats[s.label]
        shown = np.where(M == 0, 0.5, M)  # zeros under the colour scale, drawn in pink
        im = ax.imshow(shown, cmap=cmap, norm=LogNorm(vmin=1, vmax=vmax), interpolation="nearest")
        tot_raw = sum(r for r, _ in counts.get(s.label, {}).values())
        tot_ver = sum(v for _, v in counts.get(s.label, {}).values())
        npairs = len(counts.get(s.label, {}))
        t = f"{s.label}: {npairs} pairs, {tot_raw} matches, {tot_ver} inliers"
        if not counts.get(s.label):
            t = f"{s.label}: no database to read" + (" (failed)" if s.label in failed else "")
        ax.set_title(t, fontsize=10)
        if n <= conf.heatmap_labels_max:
            ax.set_xticks(range(n))
            ax.set_yticks(range(n))
            ax.set_xticklabels(names, rotation=90, fontsize=7)
            ax.set_yticklabels(names, fontsize=7)
        ax.set_xlabel("upper right: raw matches; lower left: verified inliers (pink: 0)", fontsize=8)
    if im is not None:
        fig.colorbar(im, ax=axes[0, :].tolist(), shrink=0.8, label="matches (log)")
    return _save(fig, path, conf.dpi)


def _view_frame(centres_by_side: Sequence[np.ndarray], dirs_by_side: Sequence[np.ndarray],
                ups_by_side: Sequence[np.ndarray]):
    """Orthonormal axes ``(h1, h2, up)`` of the scene for drawing.

    ``up``: the normal of the cameras' plane when the camera centres lie near a plane (a ring
    or an arc around the object, the usual capture), oriented so that the cameras look down
    on average; otherwise the dominant axis of the cameras' image-up vectors (sign-blind:
    some views may be upside down or sideways). ``h1``: the main horizontal spread.
    """
    C = np.concatenate([c for c in centres_by_side if len(c)] or [np.zeros((1, 3))])
    D = np.concatenate([d for d in dirs_by_side if len(d)] or [np.zeros((1, 3))])
    U = np.concatenate([u for u in ups_by_side if len(u)] or [np.array([[0.0, 0.0, 1.0]])])
    P = C - C.mean(0)
    sv, axes = np.zeros(3), np.eye(3)
    if len(P) >= 3:
        _, sv, axes = np.linalg.svd(P, full_matrices=False)
        sv = np.pad(sv, (0, 3 - len(sv)))
    if len(P) >= 3 and sv[1] > 0.2 * sv[0] and sv[2] < 0.5 * sv[1]:
        up = axes[2] / np.linalg.norm(axes[2])
        look = float(np.mean(D @ up))
        if look > 0 or (abs(look) < 1e-9 and np.sum(np.sign(U @ up)) < 0):
            up = -up
    else:
        _, vecs = np.linalg.eigh(U.T @ U)
        up = vecs[:, -1]
        if np.sum(np.sign(U @ up)) < 0:
            up = -up
    P = P - np.outer(P @ up, up)
    if len(P) >= 2 and np.linalg.norm(P) > 1e-9:
        _, _, vt = np.linalg.svd(P, full_matrices=False)
        h1 = vt[0] - (vt[0] @ up) * up
    else:
        h1 = np.cross(up, [1.0, 0.0, 0.0])
        if np.linalg.norm(h1) < 1e-6:
            h1 = np.cross(up, [0.0, 1.0, 0.0])
    h1 = h1 / np.linalg.norm(h1)
    h2 = np.cross(up, h1)
    return h1, h2, up


def fig_models(sides, drawn, gt_draw, failed, conf, path: Path, frame_note: str) -> Path:
    """Rows: viewpoints (top, front, oblique); columns: methods; ground-truth cameras in black."""
    plt = _plt()
    cams = [d["centres"] for d in drawn.values()] + ([gt_draw["centres"]] if gt_draw else [])
    ups = [d["ups"] for d in drawn.values()] + ([gt_draw["ups"]] if gt_draw else [])
    dirs = [d["dirs"] for d in drawn.values()] + ([gt_draw["dirs"]] if gt_draw else [])
    h1, h2, up = _view_frame(cams, dirs, ups)
    el = math.radians(30)
    az = math.radians(45)
    d_ob = math.cos(az) * h1 + math.sin(az) * h2
    views = [("top (looking down)", h1, h2),
             ("front (horizontal view)", h1, up),
             ("oblique (30 deg above)", np.cross(up, d_ob), math.cos(el) * up - math.sin(el) * d_ob)]
    # common limits per view: the cameras and the 2-98 % range of the points of every model
    allc = np.concatenate([c for c in cams if len(c)] or [np.zeros((1, 3))])
    allp = [d["xyz"] for d in drawn.values() if len(d["xyz"])]
    fig, axes = plt.subplots(len(views), len(sides), figsize=(5.2 * len(sides), 4.6 * len(views)),
                             squeeze=False)
    for r, (vname, ex, ey) in enumerate(views):
        pts2 = [np.stack([p @ ex, p @ ey], 1) for p in allp]
        c2 = np.stack([allc @ ex, allc @ ey], 1)
        stack = np.concatenate([c2] + [np.percentile(p, [2, 98], axis=0) for p in pts2 if len(p) > 10])
        lo, hi = stack.min(0), stack.max(0)
        span = float(max(hi - lo)) or 1.0
        mid = (lo + hi) / 2
        lim = (mid - 0.6 * span, mid + 0.6 * span)
        arrow = 0.06 * span
        for k, s in enumerate(sides):
            ax = axes[r, k]
            ax.set_xlim(lim[0][0], lim[1][0])
            ax.set_ylim(lim[0][1], lim[1][1])
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(s.label + ("" if s.label not in failed else ": no model"), fontsize=12,
                             color=_colour(s.label, k))
            if k == 0:
                ax.set_ylabel(vname)
            if s.label not in drawn:
                ax.text(0.5, 0.5, "no model" if s.label in failed else "not aligned", ha="center",
                        va="center", transform=ax.transAxes, fontsize=14, color="0.4")
                continue
            d = drawn[s.label]
            if len(d["xyz"]):
                ax.scatter(d["xyz"] @ ex, d["xyz"] @ ey, s=1.5, c=d["rgb"], linewidths=0, rasterized=True)
            if gt_draw:
                g = gt_draw["centres"]
                ax.scatter(g @ ex, g @ ey, s=40, facecolors="none", edgecolors="k", lw=1.2,
                           label="ground-truth cameras")
            c, v = d["centres"], d["dirs"]
            if len(c):
                col = _colour(s.label, k)
                ax.scatter(c @ ex, c @ ey, s=16, color=col, zorder=3, label=f"{s.label} cameras")
                for ci, vi in zip(c, v):
                    ax.plot([ci @ ex, (ci + arrow * vi) @ ex], [ci @ ey, (ci + arrow * vi) @ ey],
                            color=col, lw=1.2, zorder=3)
            if r == 0:
                ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Both models in one frame ({frame_note}); lines: viewing directions", fontsize=11)
    fig.tight_layout()
    return _save(fig, path, conf.dpi)


VIEW3D_DIV_ID = "view3d"
GT_COLOUR = "#000000"


def _frusta_polyline(centres: np.ndarray, rays: np.ndarray, depth: float, names: Sequence[str]):
    """``x, y, z, text`` lists of one polyline drawing every camera's frustum (None: a gap).

    A frustum is its centre ``C`` and the image corners ``c_i = C + depth * rays_i``: the 8 edges as
    two strokes, ``c0 C c1 c0 c3 c2 c1`` and ``c2 C c3``. Every vertex carries its image's name.
    """
    xs: list = []
    ys: list = []
    zs: list = []
    text: list = []
    for C, R, name in zip(centres, rays, names):
        c = C[None, :] + depth * R
        path = [c[0], C, c[1], c[0], c[3], c[2], c[1], None, c[2], C, c[3], None]
        for v in path:
            if v is None:
                xs.append(None), ys.append(None), zs.append(None), text.append("")
            else:
                xs.append(float(v[0])), ys.append(float(v[1])), zs.append(float(v[2])), text.append(name)
    return xs, ys, zs, text


def view3d_html(sides, drawn, gt_draw, failed, alignment, conf: ReportConfig,
                frame_note: str) -> tuple[str | None, dict[str, Any]]:
    """The interactive 3D view: ``(html fragment with plotly.js inline, info)``.

    One plotly ``Scatter3d`` trace of points and one of camera frusta per drawn (aligned) model, and
    the ground truth's frusta in black; all in the target frame of :func:`write_report`'s alignment.
    At most ``conf.max_points_3d`` points per model (a fixed-seed subset). ``info`` (for metrics.json):
    ``frame``, ``point_cap``, ``models`` (``{label: {num_points, num_points_shown, num_cameras}}``),
    ``ground_truth`` (``{num_cameras}`` or None), ``not_shown`` (``{label: why}``), ``plotly_version``.
    The fragment is None (and ``info["error"]`` says why) when plotly is missing or nothing can be drawn.
    """
    info: dict[str, Any] = {"frame": frame_note, "point_cap": conf.max_points_3d, "models": {},
                            "ground_truth": None, "not_shown": {}}
    for s in sides:
        if s.label in drawn:
            continue
        if s.label in failed:
            info["not_shown"][s.label] = f"built no model ({failed[s.label]})"
        else:
            why = (alignment.get(s.label) or {}).get("error", "not aligned")
            info["not_shown"][s.label] = f"not aligned to the target frame ({why})"
    try:
        import plotly
        import plotly.graph_objects as go
    except ImportError as e:  # a declared dependency; without it the rest of the report still works
        info["error"] = f"plotly is not installed ({e})"
        return None, info
    info["plotly_version"] = plotly.__version__
    cams = [d["centres"] for d in drawn.values()] + ([gt_draw["centres"]] if gt_draw else [])
    if not drawn and not gt_draw:
        info["error"] = "no model to draw"
        return None, info
    allc = np.concatenate([c for c in cams if len(c)] or [np.zeros((1, 3))])
    sc = gt_draw["centres"] if gt_draw and len(gt_draw["centres"]) else allc  # the ground truth's, when given
    spread = float(np.sqrt(np.mean(np.sum((sc - sc.mean(0)) ** 2, axis=1))))
    allp = [d["xyz3d"] for d in drawn.values() if len(d["xyz3d"]) > 10]
    if spread <= 0:  # a single camera: size the frusta by the points instead
        spread = float(np.mean([np.std(p, axis=0).max() for p in allp])) if allp else 1.0
    depth = conf.frustum_size * (spread or 1.0)

    traces = []
    for k, s in enumerate(sides):
        if s.label not in drawn:
            continue
        d, col = drawn[s.label], _colour(s.label, k)
        P = np.asarray(d["xyz3d"], np.float32).reshape(-1, 3)
        info["models"][s.label] = {"num_points": int(d["num_points"]), "num_points_shown": len(P),
                                   "num_cameras": len(d["names"])}
        shown = (f"{len(P)}" if len(P) == d["num_points"] else f"{len(P)} of {d['num_points']}")
        traces.append(go.Scatter3d(
            x=P[:, 0], y=P[:, 1], z=P[:, 2], mode="markers", name=f"{s.label}: {shown} points",
            legendgroup=s.label, hoverinfo="skip", marker={"size": 1.6, "color": col, "opacity": 0.7},
            meta={"model": s.label, "kind": "points", "num_total": int(d["num_points"])}))
        x, y, z, t = _frusta_polyline(d["centres"], d["rays"], depth, d["names"])
        traces.append(go.Scatter3d(
            x=x, y=y, z=z, text=t, mode="lines", name=f"{s.label}: {len(d['names'])} cameras",
            legendgroup=s.label, line={"color": col, "width": 3},
            hovertemplate="%{text}<extra>" + html.escape(s.label) + "</extra>",
            meta={"model": s.label, "kind": "cameras", "num_total": len(d["names"])}))
    if gt_draw:
        info["ground_truth"] = {"num_cameras": len(gt_draw["names"])}
        x, y, z, t = _frusta_polyline(gt_draw["centres"], gt_draw["rays"], depth, gt_draw["names"])
        traces.append(go.Scatter3d(
            x=x, y=y, z=z, text=t, mode="lines", name=f"ground truth: {len(gt_draw['names'])} cameras",
            legendgroup="ground truth", line={"color": GT_COLOUR, "width": 2},
            hovertemplate="%{text}<extra>ground truth</extra>",
            meta={"model": "ground truth", "kind": "cameras", "num_total": len(gt_draw["names"])}))

    # Axis ranges: the cameras and the 2-98 % range of every model's points (far outliers do not
    # shrink the scene), equal units on all axes; the initial view is the PNG's oblique one.
    stack = np.concatenate([allc] + [np.percentile(p, [2, 98], axis=0) for p in allp])
    lo, hi = stack.min(0), stack.max(0)
    span = float(max(hi - lo)) or 1.0
    mid = (lo + hi) / 2
    half = np.maximum((hi - lo) / 2 + 0.1 * span, 0.05 * span)
    ratio = half / half.max()
    h1, h2, up = _view_frame(cams, [d["dirs"] for d in drawn.values()] + ([gt_draw["dirs"]] if gt_draw else []),
                             [d["ups"] for d in drawn.values()] + ([gt_draw["ups"]] if gt_draw else []))
    az, el = math.radians(45), math.radians(30)
    # plotly's eye is in units of the scene box: closer for a flat scene, so that it fills the view
    eye = (1.4 + 0.6 * float(np.mean(ratio))) * (math.cos(el) * (math.cos(az) * h1 + math.sin(az) * h2)
                                                 + math.sin(el) * up)
    axis = {"showbackground": True, "backgroundcolor": "#f7f7f7", "gridcolor": "#dddddd",
            "zerolinecolor": "#cccccc"}
    layout = go.Layout(
        height=760, margin={"l": 0, "r": 0, "t": 40, "b": 0}, paper_bgcolor="white",
        title={"text": f"Both models in one frame ({frame_note}); drag to rotate, scroll to zoom, "
                       "click a legend entry to hide it", "font": {"size": 13}},
        legend={"x": 0.01, "y": 0.98, "bgcolor": "rgba(255,255,255,0.8)", "itemsizing": "constant"},
        scene={"aspectmode": "manual",
               "aspectratio": {"x": float(ratio[0]), "y": float(ratio[1]), "z": float(ratio[2])},
               "xaxis": {**axis, "range": [float(mid[0] - half[0]), float(mid[0] + half[0])], "title": {"text": "x"}},
               "yaxis": {**axis, "range": [float(mid[1] - half[1]), float(mid[1] + half[1])], "title": {"text": "y"}},
               "zaxis": {**axis, "range": [float(mid[2] - half[2]), float(mid[2] + half[2])], "title": {"text": "z"}},
               "camera": {"up": dict(zip("xyz", map(float, up))), "eye": dict(zip("xyz", map(float, eye))),
                          "center": {"x": 0, "y": 0, "z": 0}},
               "dragmode": "orbit"})
    fig = go.Figure(data=traces, layout=layout)
    frag = fig.to_html(full_html=False, include_plotlyjs=True, div_id=VIEW3D_DIV_ID,
                       default_width="100%", default_height="760px",
                       config={"displaylogo": False, "responsive": True, "showSendToCloud": False,
                               "toImageButtonOptions": {"filename": "sem_sfm_models_3d"}})
    return frag, info


def _draw_pair(ax, img0, img1, k0, k1, inl, max_lines: int, title: str):
    h = max(img0.shape[0], img1.shape[0])
    w0 = img0.shape[1]
    canvas = np.full((h, w0 + img1.shape[1], 3), 255, np.uint8)
    canvas[: img0.shape[0], :w0] = img0
    canvas[: img1.shape[0], w0:] = img1
    ax.imshow(canvas)
    ax.set_axis_off()
    ax.set_title(title, fontsize=10)
    if k0 is None or len(k0) == 0:
        return
    rng = np.random.default_rng(0)
    for sel, colour, lw, alpha in ((~inl, "#ff3030", 0.5, 0.5), (inl, "#30e030", 0.8, 0.9)):
        ids = np.nonzero(sel)[0]
        if len(ids) > max_lines:
            ids = rng.choice(ids, max_lines, replace=False)
        for i in ids:
            ax.plot([k0[i, 0], k1[i, 0] + w0], [k0[i, 1], k1[i, 1]], color=colour, lw=lw, alpha=alpha)
        ax.scatter(k0[ids, 0], k0[ids, 1], s=3, c=colour)
        ax.scatter(k1[ids, 0] + w0, k1[ids, 1], s=3, c=colour)
    ax.set_xlim(0, canvas.shape[1])
    ax.set_ylim(h, 0)


def fig_pair(image_path: Path, pair, sides, matches, pose_by_pair, conf, path: Path, kind: str) -> Path:
    from .images import read_image

    plt = _plt()
    a, b = pair
    img0, img1 = read_image(image_path / a), read_image(image_path / b)
    fig, axes = plt.subplots(len(sides), 1, figsize=(11, 4.4 * len(sides)), squeeze=False)
    for k, s in enumerate(sides):
        mt = matches.get(s.label)
        err = pose_by_pair.get(s.label, {}).get((a, b))
        es = "" if s.label not in pose_by_pair else (
            f", pose error {err:.2f} deg" if err is not None and math.isfinite(err) else ", pose error inf")
        if mt is None:
            _draw_pair(axes[k, 0], img0, img1, None, None, None, 0, f"{s.label}: no matches for this pair{es}")
            continue
        k0, k1, inl = mt
        t = (f"{s.label}: {len(k0)} matches, {int(inl.sum())} verified inliers (green; red: rejected)"
             f"{es}; at most {conf.max_lines_drawn} of each drawn")
        _draw_pair(axes[k, 0], img0, img1, k0, k1, inl, conf.max_lines_drawn, t)
    fig.suptitle(f"{kind} pair: {a}  -  {b}", fontsize=12)
    fig.tight_layout()
    return _save(fig, path, conf.dpi)


# ----------------------------------------------------------------------------- report


def choose_example_pairs(candidates: Sequence[tuple[str, str]], primary: str, pose_by_pair, counts,
                         num: int) -> list[tuple[tuple[str, str], str]]:
    """``[(pair, "worst"|"best"), ...]``: ranked by ``primary``'s pose error (ground truth) or
    its verified inlier count, worst first then best, alternating inwards."""
    if not candidates or num <= 0:
        return []
    errs = pose_by_pair.get(primary)
    cnt = counts.get(primary, {})

    def badness(p):
        ver = cnt.get(tuple(sorted(p)), (0, 0))[1]
        if errs is not None:
            e = errs.get(tuple(sorted(p)), math.inf)
            return (e if e is not None else math.inf, -ver)
        return (-ver, 0)

    ranked = sorted(candidates, key=badness)  # best first
    out: list[tuple[tuple[str, str], str]] = []
    lo, hi = 0, len(ranked) - 1
    while len(out) < min(num, len(ranked)):
        out.append((ranked[hi], "worst"))
        hi -= 1
        if len(out) < num and lo <= hi:
            out.append((ranked[lo], "best"))
            lo += 1
    return out


def _b64(path: Path) -> str:
    return base64.b64encode(path.read_bytes()).decode("ascii")


def write_report(
    output_path: str | Path,
    sides: Sequence[Side],
    image_path: str | Path,
    reference_path: str | Path | None = None,
    conf: ReportConfig | None = None,
    pairs_path: str | Path | None = None,
    scan=None,
) -> dict[str, Any]:
    """Write ``report.html``, ``metrics.json`` and ``figures/*.png`` for ``sides`` into ``output_path``.

    ``scan``: a :func:`sem_sfm.images.scan_images` of ``image_path`` already made (else it is listed here).

    Metrics come from :func:`sem_sfm.evaluate.compare_models` on the sides that have a model.
    Returns the ``metrics.json`` dictionary plus ``report_path``.
    """
    import pycolmap

    from .evaluate import AUC_THRESHOLDS, compare_models, find_model_dir, load_model, write_metrics
    from .images import list_images

    conf = conf or ReportConfig()
    output_path, image_path = Path(output_path), Path(image_path)
    output_path.mkdir(parents=True, exist_ok=True)
    fig_dir = output_path / "figures"
    fig_dir.mkdir(exist_ok=True)
    for old in fig_dir.glob("*.png"):  # figures of an earlier report (other example pairs)
        old.unlink()
    sides = list(sides)
    labels = [s.label for s in sides]
    failed = {s.label: (s.error or "no model") for s in sides if s.model_path is None}
    ok = [s for s in sides if s.model_path is not None]
    cmp = compare_models({s.label: s.model_path for s in ok}, reference_path) if ok else {
        "metrics": {}, "reference": str(find_model_dir(reference_path)) if reference_path else None}
    metrics = cmp["metrics"]
    reference = load_model(reference_path) if reference_path is not None else None
    names = list(scan.names) if scan is not None else (list_images(image_path) if image_path.is_dir() else [])
    models = {s.label: load_model(s.model_path) for s in ok}
    for m in models.values():
        names += [im.name for im in m.images.values()]
    if reference is not None:
        names += [im.name for im in reference.images.values()]
    names = sorted(set(names))

    per_image = {lab: per_image_stats(m, names) for lab, m in models.items()}
    points = {lab: point_arrays(m) for lab, m in models.items()}
    counts = {s.label: pair_match_counts(s.database_path) for s in sides}
    pose_by_pair: dict[str, dict] = {}
    pose_by_image: dict[str, dict] = {}
    if reference is not None:
        for lab, m in metrics.items():
            pose_by_pair[lab] = {(a, b): (math.inf if v is None else float(v)) for a, b, v in m["pair_errors"]}
            pose_by_image[lab] = per_image_pose_errors(m, names)
        for lab in failed:
            pose_by_pair[lab] = {}

    # ---- alignment into one frame
    centres = {lab: camera_centres(m) for lab, m in models.items()}
    if reference is not None:
        target_label, target = "ground truth", camera_centres(reference)
    else:
        target_label = "SIFT" if "SIFT" in models else (next(iter(models)) if models else None)
        target = centres.get(target_label, {})
    alignment: dict[str, Any] = {}
    drawn: dict[str, dict] = {}
    rng = np.random.default_rng(0)
    for lab, m in models.items():
        if lab == target_label:
            sim, info = None, {"num_common": len(target), "target": True}
        else:
            sim, info = align_centres(centres[lab], target, conf.align_max_error)
            if sim is None:
                info["error"] = "fewer than 3 shared registered images" if info["num_common"] < 3 \
                    else "similarity estimation failed"
                alignment[lab] = info
                continue
        alignment[lab] = info
        xyz, rgb, _, _ = points[lab]
        xyz3d = xyz  # the 3D view's subset: its own cap, the same fixed seed for every run of the report
        if len(xyz) > conf.max_points_3d:
            xyz3d = xyz[np.sort(np.random.default_rng(0).choice(len(xyz), max(conf.max_points_3d, 0),
                                                                 replace=False))]
        if len(xyz) > conf.max_points_drawn:
            sel = rng.choice(len(xyz), conf.max_points_drawn, replace=False)
            xyz, rgb = xyz[sel], rgb[sel]
        cn = sorted(centres[lab])
        C = np.array([centres[lab][n][0] for n in cn]).reshape(-1, 3)
        V = np.array([centres[lab][n][1] for n in cn]).reshape(-1, 3)
        ups = np.array([-np.asarray(m.images[i].cam_from_world().rotation.matrix())[1] for i in
                        m.reg_image_ids()]).reshape(-1, 3)
        rays = camera_corner_rays(m)
        drawn[lab] = {"xyz": _sim3_apply(sim, xyz), "rgb": rgb, "centres": _sim3_apply(sim, C),
                      "dirs": _sim3_rotate(sim, V), "ups": _sim3_rotate(sim, ups),
                      "names": cn, "num_points": len(points[lab][0]), "xyz3d": _sim3_apply(sim, xyz3d),
                      "rays": _sim3_rotate(sim, np.array([rays[n] for n in cn]).reshape(-1, 3)).reshape(-1, 4, 3)}
    gt_draw = None
    if reference is not None:
        gc = sorted(target)
        gt_rays = camera_corner_rays(reference)
        gt_draw = {"centres": np.array([target[n][0] for n in gc]).reshape(-1, 3),
                   "dirs": np.array([target[n][1] for n in gc]).reshape(-1, 3),
                   "ups": np.array([-np.asarray(im.cam_from_world().rotation.matrix())[1]
                                    for im in reference.images.values() if im.has_pose]).reshape(-1, 3),
                   "names": gc, "rays": np.array([gt_rays[n] for n in gc]).reshape(-1, 4, 3)}

    matched_pairs: list[tuple[str, str]] = []
    have_pairs_file = False
    if pairs_path is not None and Path(pairs_path).is_file():
        from .pairs import read_pairs

        try:
            matched_pairs = read_pairs(pairs_path)
            have_pairs_file = bool(matched_pairs)
        except SemSfmError:
            matched_pairs = []
    if not matched_pairs:
        matched_pairs = sorted({p for c in counts.values() for p in c})
    matched_pairs = sorted({tuple(sorted(p)) for p in matched_pairs})
    # ---- figures
    figures: dict[str, Path] = {}
    if reference is not None:
        figures["pose_cdf"] = fig_pose_cdf(sides, metrics, failed, conf, fig_dir / "pose_error_cdf.png",
                                           AUC_THRESHOLDS)
    figures["per_image"] = fig_per_image(names, sides, per_image, pose_by_image, failed, conf,
                                         fig_dir / "per_image.png")
    figures["histograms"] = fig_histograms(sides, points, failed, conf, fig_dir / "histograms.png")
    figures["matches"] = fig_heatmaps(names, sides, counts, failed, conf, fig_dir / "matches_per_pair.png",
                                     tried=matched_pairs if have_pairs_file else ())
    frame_note = (f"aligned to the ground truth by a similarity on camera centres" if reference is not None
                  else f"aligned to {target_label} by a similarity on camera centres" if target_label
                  else "no model")
    figures["models"] = fig_models(sides, drawn, gt_draw, failed, conf, fig_dir / "models.png", frame_note)
    view3d, view3d_info = (view3d_html(sides, drawn, gt_draw, failed, alignment, conf, frame_note)
                           if conf.view3d else (None, {"error": "turned off (ReportConfig.view3d)"}))

    primary = "SEM" if "SEM" in models else (ok[0].label if ok else (labels[0] if labels else ""))
    examples = choose_example_pairs(matched_pairs, primary, pose_by_pair, counts, conf.num_example_pairs)
    example_info = []
    for i, (pair, kind) in enumerate(examples):
        mts = {s.label: pair_matches(s.database_path, *pair) for s in sides}
        try:
            f = fig_pair(image_path, pair, sides, mts, pose_by_pair, conf, fig_dir / f"pair_{i}_{kind}.png", kind)
        except SemSfmError as e:  # an image that cannot be read: the report goes on without it
            logger.warning("example pair %s - %s not drawn: %s", *pair, e)
            continue
        figures[f"pair_{i}_{kind}"] = f
        example_info.append({"pair": list(pair), "kind": kind, "ranked_by": primary,
                             **{lab: {"matches": counts.get(lab, {}).get(pair, (0, 0))[0],
                                      "inliers": counts.get(lab, {}).get(pair, (0, 0))[1],
                                      "pose_error": pose_by_pair.get(lab, {}).get(pair)}
                                for lab in labels}})

    result: dict[str, Any] = {
        "made_by": MADE_BY,
        "image_path": str(image_path),
        "labels": labels,
        "reference": cmp.get("reference"),
        "metrics": metrics,
        "failed": failed,
        "stage_times": {s.label: s.stage_times for s in sides},
        "extra_metrics": {s.label: s.extra_metrics for s in sides if s.extra_metrics},
        "per_image": per_image,
        "per_image_median_pose_error": pose_by_image,
        "pair_matches": {lab: [[a, b, r, v] for (a, b), (r, v) in sorted(c.items())] for lab, c in counts.items()},
        "alignment": {"target": target_label, **alignment},
        "view3d": view3d_info,
        "example_pairs": example_info,
        "figures": {k: str(v.relative_to(output_path)) for k, v in figures.items()},
        "report_config": to_dict(conf),
        "pycolmap_version": pycolmap.__version__,
    }
    write_metrics(output_path / "metrics.json", result)
    html_path = output_path / "report.html"
    atomic_write_text(html_path, render_html(result, sides, figures, names, view3d))
    result["report_path"] = str(html_path)
    return result


def table_html(result: Mapping[str, Any], sides: Sequence[Side]) -> str:
    """The side-by-side table: the evaluator's rows (:func:`sem_sfm.evaluate.table_rows`) per side."""
    from .evaluate import table_rows

    def rows_of(s: Side) -> list[tuple[str, str]]:
        m = result["metrics"].get(s.label)
        if m is not None:
            return table_rows({**m, **s.extra_metrics, "timings": s.stage_times})
        # a failed side: only the times of the stages it ran
        return [(f"time {k} (s)", f"{float(v):.1f}") for k, v in (s.stage_times or {}).items()
                if isinstance(v, (int, float))]

    cols = {s.label: dict(rows_of(s)) for s in sides}
    names: list[str] = []
    for s in sides:
        for n, _ in rows_of(s):
            if n not in names:
                names.append(n)
    # metrics first, then stage times, the total last
    names = ([n for n in names if not n.startswith("time ")]
             + [n for n in names if n.startswith("time ") and n != "time total (s)"]
             + [n for n in names if n == "time total (s)"])
    if not names:
        names = ["registered"]
    # Which side is better per row (only for rows with a clear direction).
    higher = {"registered", "3D points", "mean track length"} | {n for n in names if n.startswith("AUC@")}
    lower = {"mean reproj. error (px)", "median pose error (deg)"} | {n for n in names if n.startswith("time ")}

    def num(v: str):
        try:
            return float(v.split("/")[0]) if v not in ("-", "inf") else (math.inf if v == "inf" else None)
        except ValueError:
            return None

    head = "".join(f"<th style='color:{_colour(s.label, k)}'>{html.escape(s.label)}</th>"
                   for k, s in enumerate(sides))
    rows = []
    for n in names:
        vals = [cols.get(s.label, {}).get(n, "-") for s in sides]
        nums = [num(v) for v in vals]
        best = None
        valid = [x for x in nums if x is not None]
        if len(valid) >= 2 and len(set(valid)) > 1:
            best = max(valid) if n in higher else min(valid) if n in lower else None
        cells = "".join(
            f"<td class='{'best' if best is not None and x == best else ''}'>{html.escape(v)}</td>"
            for v, x in zip(vals, nums))
        rows.append(f"<tr><th>{html.escape(n)}</th>{cells}</tr>")
    status = "".join(
        f"<td class='{'fail' if s.label in result['failed'] else 'ok'}'>"
        f"{'FAILED: ' + html.escape(result['failed'][s.label]) if s.label in result['failed'] else 'model built'}</td>"
        for s in sides)
    rows.insert(0, f"<tr><th>status</th>{status}</tr>")
    return f"<table><tr><th>metric</th>{head}</tr>{''.join(rows)}</table>"


_CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px auto;max-width:1300px;color:#222}
h1{font-size:24px;margin-bottom:4px} h2{font-size:18px;margin-top:32px;border-bottom:1px solid #ddd}
.meta{color:#666;font-size:13px} table{border-collapse:collapse;font-size:14px;margin:12px 0}
th,td{border:1px solid #ccc;padding:4px 10px;text-align:right} th{background:#f5f5f5}
tr th:first-child{text-align:left} td.best{font-weight:bold;background:#e8f6e8}
td.fail{background:#fde2e2;color:#a00;font-weight:bold;text-align:left;max-width:380px}
td.ok{color:#080} .banner{background:#fde2e2;border:1px solid #e99;padding:10px 14px;margin:10px 0;color:#900}
img{max-width:100%;border:1px solid #eee;margin:6px 0} .cap{color:#555;font-size:13px;max-width:1100px}
code{background:#f3f3f3;padding:1px 4px}
"""

_CAPTIONS = {
    "pose_cdf": "Share of all ground-truth image pairs whose relative pose error (max of rotation and "
                "translation-direction error) is below x. A pair with an unregistered image never counts. "
                "AUC@t is the area under this curve (linear axis) up to t degrees.",
    "per_image": "One group of bars per image. An x marks an image the method did not register.",
    "histograms": "Distribution of the 3D points' track lengths and mean reprojection errors.",
    "matches": "Matches per image pair, from each method's COLMAP database: raw matches above the "
               "diagonal, geometrically verified inliers below it. Pink: 0 (a pair of the pairs file "
               "without matches, or matches without inliers); white: pair not in the database.",
    "models": "Cameras and points of both models in the same frame and from the same viewpoints, after "
              "aligning each model with a similarity transform (scale, rotation, translation) estimated "
              "robustly on the camera centres of the images it shares with the target.",
}


def _view3d_section(info: Mapping[str, Any], fragment: str | None) -> str:
    """The 3D view's heading, caption (what is drawn, the point cap, what is missing) and plotly div."""
    e = html.escape
    out = ["<h2>The models in 3D (interactive)</h2>"]
    shown = []
    for lab, m in (info.get("models") or {}).items():
        pts = (f"all {m['num_points']} points" if m["num_points_shown"] == m["num_points"]
               else f"{m['num_points_shown']} of its {m['num_points']} points (a fixed random subset)")
        shown.append(f"{e(lab)}: {m['num_cameras']} cameras, {pts}")
    if (info.get("ground_truth") or {}).get("num_cameras") is not None:
        shown.append(f"ground truth: {info['ground_truth']['num_cameras']} cameras (black)")
    cap = (f"Points and camera frusta of every model in one frame ({e(str(info.get('frame', '')))}); "
           f"at most {info.get('point_cap')} points per model. " + ("; ".join(shown) + ". " if shown else ""))
    cap += "Drag to rotate, scroll to zoom, hover over a frustum for its image name."
    out.append(f"<p class='cap'>{cap}</p>")
    for lab, why in (info.get("not_shown") or {}).items():
        out.append(f"<div class='banner'><b>{e(lab)} is not in the 3D view:</b> {e(why)}.</div>")
    if fragment is None:
        out.append(f"<p class='cap'>No 3D view: {e(str(info.get('error', 'nothing to draw')))}.</p>")
    else:
        out.append(f"<div class='view3d'>{fragment}</div>")
    return "".join(out)


def render_html(result: Mapping[str, Any], sides: Sequence[Side], figures: Mapping[str, Path],
                names: Sequence[str], view3d: str | None = None) -> str:
    """The self-contained report page: inline CSS, figures as ``data:image/png;base64`` URIs.

    ``view3d``: the interactive 3D view's fragment (:func:`view3d_html`, plotly.js inline, loads
    nothing), placed after the models' PNG; ``result["view3d"]`` says what it shows or why it is absent.
    """
    e = html.escape
    parts = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
             f"<title>SEM vs SIFT: {e(Path(result['image_path']).name)}</title><style>{_CSS}</style></head><body>"]
    parts.append(f"<h1>SEM vs SIFT: {e(str(result['image_path']))}</h1>")
    ref = result.get("reference")
    parts.append(
        f"<p class='meta'>{len(names)} images; ground truth: {e(ref) if ref else 'none (no pose AUC)'}; "
        f"written {e(time.strftime('%Y-%m-%d %H:%M:%S %Z'))} by <code>{MADE_BY}</code>, pycolmap "
        f"{e(str(result.get('pycolmap_version')))}. Numbers are those of <code>sem-sfm evaluate</code>.</p>")
    for lab, msg in result["failed"].items():
        parts.append(f"<div class='banner'><b>{e(lab)} built no reconstruction.</b> {e(msg)}</div>")
    parts.append("<h2>Side by side</h2>")
    sentence = _hybrid_sentence(sides)
    if sentence:
        parts.append(f"<p class='cap'>{e(sentence)}</p>")
    parts.append(table_html(result, sides))
    al = result.get("alignment") or {}
    al_lines = []
    for lab in result["labels"]:
        info = al.get(lab)
        if not info:
            continue
        if info.get("target"):
            al_lines.append(f"{e(lab)}: the target frame")
        elif "rmse_relative" in info:
            al_lines.append(f"{e(lab)}: {info['num_inliers']}/{info['num_common']} shared cameras as inliers, "
                            f"centre RMSE {100 * info['rmse_relative']:.1f}% of the camera spread")
        else:
            al_lines.append(f"{e(lab)}: not aligned ({e(info.get('error', ''))})")
    if al_lines:
        parts.append(f"<p class='cap'>Alignment to {e(str(al.get('target')))}: " + "; ".join(al_lines) + ".</p>")
    sections = [("pose_cdf", "Pose-error CDF"), ("per_image", "Per image"),
                ("histograms", "Tracks and reprojection errors"), ("matches", "Matches per pair"),
                ("models", "The models from the same viewpoints")]
    for key, title in sections:
        if key not in figures:
            if key == "pose_cdf":
                parts.append(f"<h2>{title}</h2><p class='cap'>No ground truth given (--reference_model): "
                             "no pose errors.</p>")
            continue
        parts.append(f"<h2>{title}</h2><p class='cap'>{e(_CAPTIONS[key])}</p>"
                     f"<img alt='{e(title)}' src='data:image/png;base64,{_b64(figures[key])}'>")
        if key == "models":
            parts.append(_view3d_section(result.get("view3d") or {}, view3d))
    ex = [k for k in figures if k.startswith("pair_")]
    parts.append("<h2>Example pairs: SEM's matches against SIFT's inlier matches</h2>")
    if not ex:
        parts.append("<p class='cap'>No matched pair to show.</p>")
    for info, k in zip(result.get("example_pairs") or [], ex):
        rb = info["ranked_by"]
        parts.append(f"<p class='cap'>The {e(info['kind'])} pair by {e(rb)}'s "
                     f"{'pose error' if result.get('reference') else 'verified inlier count'}: "
                     f"{e(info['pair'][0])} - {e(info['pair'][1])}.</p>"
                     f"<img alt='{e(k)}' src='data:image/png;base64,{_b64(figures[k])}'>")
    parts.append("<p class='meta'>Files: <code>metrics.json</code> (all numbers), <code>figures/*.png</code>.</p>")
    parts.append("</body></html>\n")
    return "".join(parts)


# ----------------------------------------------------------------------------- CLI


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "compare",
        help="SEM vs COLMAP SIFT on the same images and pairs: run or reuse both, write report.html",
        description="sem-sfm compare IMAGE_PATH OUTPUT_PATH [--reference_model GT]: run (or reuse, "
        "every stage is cached) SEM's reconstruction and COLMAP's SIFT on the same images and pairs, "
        "then write OUTPUT_PATH/report.html (self-contained), metrics.json and figures/*.png. "
        "The older form --input_path A --input_path2 B prints the metrics of two existing models "
        "side by side.",
    )
    from .cli_args import add_path_arguments  # IMAGE_PATH OUTPUT_PATH or --image_path/--output_path

    add_path_arguments(p, ("image_path", "image folder"),
                       ("output_path", "output folder (SEM's and SIFT's outputs and the report)",
                        "the same as the positional OUTPUT_PATH; with --input_path/--input_path2: write the "
                        "comparison as JSON here"), required=False)  # not needed by the table-only form
    p.add_argument("--reference_model", default=None, help="ground-truth COLMAP model folder")
    p.add_argument("--sem_model", default=None, help="use this SEM model / sem-sfm output instead of running SEM")
    p.add_argument("--sift_model", default=None, help="use this SIFT model / output instead of running SIFT")
    p.add_argument("--preset", default="default", help="reconstruct preset (default, fast, gpu)")
    p.add_argument("--report_preset", default="default", choices=sorted(PRESETS), help="figure settings")
    p.add_argument("--pairs", default=None, help="pair selection (see sem-sfm reconstruct)")
    p.add_argument("--pairs_path", default=None, help="pairs mode 'file': the pairs file")
    p.add_argument("--device", default=None, help="SEM device: auto | cpu | cuda")
    p.add_argument("--resize_max", type=int, default=None, help="longest side of the images fed to SEM")
    p.add_argument("--checkpoint", default=None, help="SEM checkpoint")
    p.add_argument("--features", default=None, choices=("sem", "sem+sift"),
                   help="sem+sift: also SEM's matches snapped to COLMAP's SIFT features, a third column SEM+SIFT")
    p.add_argument("--overwrite", action="store_true", help="recompute everything in OUTPUT_PATH")
    g = p.add_argument_group("two existing models, table only (older form)")
    g.add_argument("--input_path", "--input_path1", dest="input_path", default=None,
                   help="first model folder or sem-sfm output folder")
    g.add_argument("--input_path2", default=None, help="second model folder or sem-sfm output folder")
    g.add_argument("--label1", default=None, help="column name of the first (default: folder name)")
    g.add_argument("--label2", default=None, help="column name of the second (default: folder name)")
    p.set_defaults(func=_cli)


class _Overrides(argparse.Namespace):
    """``reconstruct``'s options: the ones ``compare`` offers, None for the others."""

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return None


def _reconstruct_conf(args):
    from .reconstruct import conf_from_args

    keys = ("pairs", "pairs_path", "device", "resize_max", "checkpoint", "features")
    return conf_from_args(_Overrides(**{k: getattr(args, k) for k in keys}, preset=args.preset))


def _cli(args) -> int:
    if args.input_path is not None or args.input_path2 is not None:
        if args.input_path is None or args.input_path2 is None:
            raise SemSfmError("compare: the table-only form needs both --input_path and --input_path2")
        if args.image_path is not None:
            raise SemSfmError("compare: give either IMAGE_PATH OUTPUT_PATH or --input_path/--input_path2")
        from .evaluate import _cli_compare

        return _cli_compare(args)
    if args.image_path is None or args.output_path is None:
        args._parser.error("the following arguments are required: IMAGE_PATH (or --image_path), OUTPUT_PATH "
                           "(or --output_path); or --input_path A --input_path2 B for a table of two models")
    res = compare(args.image_path, args.output_path, args.reference_model, _reconstruct_conf(args),
                  PRESETS.get_conf(args.report_preset), sem_model=args.sem_model,
                  sift_model=args.sift_model, overwrite=args.overwrite)
    from .evaluate import format_table

    labels = [lab for lab in res["labels"] if lab in res["metrics"]]
    if labels:
        print(format_table([{**res["metrics"][lab], **(res.get("extra_metrics") or {}).get(lab, {}),
                            "timings": res["stage_times"].get(lab)} for lab in labels],
                           labels=labels))
    for lab, msg in res["failed"].items():
        print(f"{lab}: FAILED - {msg}")
    print(f"report: {res['report_path']}")
    return 0

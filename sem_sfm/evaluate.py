"""Metrics of a reconstruction, alone and against a ground-truth model; side-by-side comparison.

The metrics are those of ``design/evaluation.md`` (the Image Matching Challenge / DetectorFreeSfM
protocol, which needs no alignment of the two models):

- for every pair of images of the ground-truth model, the relative pose error
  ``max(rotation error, angle between the translation directions)`` in degrees, where the
  relative pose of a pair ``(i, j)`` is ``cam_j_from_cam_i = cam_j_from_world * cam_i_from_world^-1``;
  a pair with an image the model did not register (or does not contain) counts as an infinite
  error;
- the area under the recall-vs-error curve up to 1, 3, 5, 10 and 20 degrees, in percent;
- the registered count out of the total (the ground truth's image count when one is given),
  3D points, mean track length, mean reprojection error (pixels);
- stage times read from ``timings.json`` next to the model, if present.

Images are matched by NAME between the two models (image ids are not comparable).

Public functions: :func:`pose_auc`, :func:`relative_pose_errors`, :func:`evaluate_model`,
:func:`compare_models`, :func:`format_table`, :func:`load_model`.
CLI: ``sem-sfm evaluate``; ``sem-sfm compare`` (registered by :mod:`sem_sfm.report`, whose
table-only form ``--input_path A --input_path2 B`` is :func:`_cli_compare` here).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .config import atomic_write_text
from .errors import SemSfmError

logger = logging.getLogger(__name__)

AUC_THRESHOLDS: tuple[float, ...] = (1.0, 3.0, 5.0, 10.0, 20.0)  # degrees
MODEL_FILES = ("cameras", "images", "points3D")
# Below this norm a ground-truth translation has no direction: its angle is not measured.
_MIN_TRANSLATION_NORM = 1e-9


# ----------------------------------------------------------------------------- loading


def find_model_dir(path: str | Path) -> Path:
    """The folder that holds a COLMAP model (``cameras``/``images``/``points3D`` .bin or .txt).

    Accepts a model folder itself, or a sem-sfm output folder (``<path>/sparse/0``), or a COLMAP
    ``sparse`` folder (``<path>/0``). Raises :class:`SemSfmError` naming ``path`` otherwise.
    """
    path = Path(path)
    if not path.exists():
        raise SemSfmError(f"model path {path} does not exist")
    if not path.is_dir():
        raise SemSfmError(f"model path {path} is not a folder")
    for cand in (path, path / "sparse" / "0", path / "0"):
        if _is_model_dir(cand):
            return cand
    raise SemSfmError(
        f"{path} holds no COLMAP model (expected cameras/images/points3D .bin or .txt, "
        f"here or in sparse/0)"
    )


def _is_model_dir(p: Path) -> bool:
    return all((p / f"{n}.bin").is_file() for n in MODEL_FILES) or all(
        (p / f"{n}.txt").is_file() for n in MODEL_FILES
    )


def load_model(path: str | Path):
    """Read a ``pycolmap.Reconstruction`` from a model folder or a sem-sfm output folder."""
    import pycolmap

    model_dir = find_model_dir(path)
    try:
        return pycolmap.Reconstruction(str(model_dir))
    except Exception as e:  # pycolmap raises ValueError/RuntimeError with a C++ message
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else type(e).__name__
        raise SemSfmError(f"cannot read the COLMAP model in {model_dir}: {msg}") from None


def _as_model(model_or_path):
    if isinstance(model_or_path, (str, Path)):
        return load_model(model_or_path)
    return model_or_path


# ----------------------------------------------------------------------------- metrics


def pose_auc(errors: Iterable[float], thresholds: Sequence[float] = AUC_THRESHOLDS) -> list[float]:
    """Area under the recall curve of ``errors`` up to each threshold, in PERCENT (0..100).

    The recall curve passes through ``(0, 0)`` and ``(e_k, k/n)`` for the sorted errors
    ``e_1 <= ... <= e_n`` and is linear in between; it is integrated (trapezoids) from 0 to
    ``t``, where it is held at its last value, and divided by ``t``. This is the formula of
    SuperGlue, LoFTR and DetectorFreeSfM. NaN and infinite errors count as failures (they
    never enter the curve but count in ``n``). Returns one value per threshold, in the order
    given; an empty ``errors`` gives zeros.

    >>> pose_auc([0.0, 0.0, math.inf, math.inf], [1])   # half the pairs are exact
    [50.0]
    >>> pose_auc([1.0], [2])   # recall rises linearly to 1 at 1 degree, then holds: 1.5 / 2
    [75.0]
    """
    e = np.asarray(list(errors), dtype=np.float64).ravel()
    e = np.where(np.isnan(e), np.inf, e)
    n = e.size
    if n == 0:
        return [0.0 for _ in thresholds]
    e = np.concatenate([[0.0], np.sort(e)])
    recall = np.concatenate([[0.0], np.arange(1, n + 1, dtype=np.float64) / n])
    out = []
    for t in thresholds:
        t = float(t)
        if not t > 0:
            raise ValueError(f"AUC threshold must be positive, got {t}")
        last = int(np.searchsorted(e, t))  # e[:last] < t (e[0] = 0 is always in)
        last = max(last, 1)
        x = np.concatenate([e[:last], [t]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        area = float(np.sum((x[1:] - x[:-1]) * (y[1:] + y[:-1]) / 2.0))
        out.append(100.0 * area / t)
    return out


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle (degrees, 0..180) of a rotation matrix ``R (3,3)``.

    ``atan2(sin, cos)`` with ``sin`` from the skew part and ``cos`` from the trace: accurate
    near 0 degrees (where ``arccos`` of the trace loses half the digits) and near 180.
    """
    c = (np.trace(R) - 1.0) / 2.0
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.degrees(math.atan2(float(np.linalg.norm(w)), float(c))))


def vector_angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle (degrees, 0..180) between vectors ``a (3,)`` and ``b (3,)``; 0 if ``b`` is ~0."""
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if nb < _MIN_TRANSLATION_NORM:
        return 0.0  # the reference pair has no baseline: no direction to compare
    if na < _MIN_TRANSLATION_NORM:
        return 180.0  # the model collapsed a real baseline: worst case
    # atan2 form is accurate for small angles, unlike arccos of the cosine.
    return float(np.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(np.dot(a, b)))))


def _registered_poses(model) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``name -> (R (3,3), t (3,))`` of cam_from_world for every image of ``model`` with a pose."""
    poses = {}
    for im in model.images.values():
        if not im.has_pose:
            continue
        T = im.cam_from_world()
        poses[im.name] = (np.asarray(T.rotation.matrix(), dtype=np.float64),
                          np.asarray(T.translation, dtype=np.float64).reshape(3))
    return poses


def relative_pose_error(pose0, pose1, ref0, ref1) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees of the pair's relative pose.

    Each argument is ``(R (3,3), t (3,))`` of cam_from_world; the relative pose compared is
    ``cam1_from_cam0``: ``R = R1 R0^T``, ``t = t1 - R t0``.
    """
    R0, t0 = pose0
    R1, t1 = pose1
    G0, s0 = ref0
    G1, s1 = ref1
    R = R1 @ R0.T
    t = t1 - R @ t0
    Rg = G1 @ G0.T
    tg = s1 - Rg @ s0
    return rotation_angle_deg(R.T @ Rg), vector_angle_deg(t, tg)


def relative_pose_errors(model, reference) -> dict[tuple[str, str], float]:
    """Relative pose error in degrees for every pair of images of ``reference``.

    ``model`` and ``reference`` are ``pycolmap.Reconstruction`` objects or model paths. Keys are
    ``(name0, name1)`` with ``name0 < name1``, over every pair of reference images that have a
    pose; value ``max(rotation error, translation-direction error)``, or ``inf`` when either
    image is missing from ``model`` or not registered there.
    """
    model, reference = _as_model(model), _as_model(reference)
    est = _registered_poses(model)
    ref = _registered_poses(reference)
    out: dict[tuple[str, str], float] = {}
    for n0, n1 in itertools.combinations(sorted(ref), 2):
        if n0 in est and n1 in est:
            r_err, t_err = relative_pose_error(est[n0], est[n1], ref[n0], ref[n1])
            out[(n0, n1)] = max(r_err, t_err)
        else:
            out[(n0, n1)] = math.inf
    return out


def aligned_pose_errors(model, reference) -> dict[str, tuple[float, float]] | None:
    """Absolute pose errors after aligning ``model`` to ``reference`` (models or paths) by a similarity over
    every image registered in both: ``name -> (camera-centre error in the reference's units, rotation error
    in degrees)``. ``None`` when fewer than 3 images are shared or the model's centres coincide.

    The similarity's rotation is the mean (chordal, projected onto SO(3)) of the rotations that take each
    camera's orientation to the reference's; its scale and translation then fit the camera centres (least
    squares, twice more without the centres off by more than 3x the median error, so that one view placed
    far away does not shrink or shift the whole model). The orientations fix the rotation even where the
    centres lie on a line (a walk along a street), where a fit to the centres alone leaves the rotation
    about that line free. Unlike :func:`relative_pose_errors` it shows *where* a model is wrong: a path that
    bends or one view placed far from its neighbours, which pairwise errors spread over every pair."""
    model, reference = _as_model(model), _as_model(reference)
    est, ref = _registered_poses(model), _registered_poses(reference)
    names = sorted(set(est) & set(ref))
    if len(names) < 3:
        return None
    # cam_from_ref = cam_from_model @ A^T for the similarity's rotation A (ref_from_model): A ~ R_ref^T R_model
    U, _, Vt = np.linalg.svd(sum(ref[n][0].T @ est[n][0] for n in names))
    A = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    x = np.array([-est[n][0].T @ est[n][1] for n in names]) @ A.T  # (N, 3) model centres, rotated
    y = np.array([-ref[n][0].T @ ref[n][1] for n in names])  # (N, 3) reference centres
    use = np.ones(len(names), dtype=bool)
    for _ in range(3):  # least squares, then again without the centres off by more than 3x the median error
        xm, ym = x[use].mean(0), y[use].mean(0)
        den = float(np.sum((x[use] - xm) ** 2))
        if den <= 1e-18:
            return None
        scale = float(np.sum((x[use] - xm) * (y[use] - ym)) / den)
        err = np.linalg.norm(ym + scale * (x - xm) - y, axis=1)
        use = err <= 3.0 * np.median(err) + 1e-12
    return {n: (float(err[k]), rotation_angle_deg(est[n][0] @ A.T @ ref[n][0].T)) for k, n in enumerate(names)}


def _find_timings(model_dir: Path, given: Path) -> dict | None:
    """``timings.json`` beside the model, or in the sem-sfm output folder above ``sparse/0``."""
    for cand in (model_dir, model_dir.parent, model_dir.parent.parent, given):
        f = cand / "timings.json"
        if f.is_file():
            try:
                return json.loads(f.read_text())
            except (OSError, ValueError) as e:
                logger.warning("ignoring unreadable %s: %s", f, e)
                return None
    return None


def _num_database_images(model_dir: Path, given: Path) -> int | None:
    """Image count of the database the model was built from, if its sem-sfm config.json says."""
    for cand in (model_dir.parent.parent, given):
        f = cand / "config.json"
        if f.is_file():
            try:
                n = json.loads(f.read_text()).get("num_images")
            except (OSError, ValueError):
                continue
            if isinstance(n, int):
                return n
    return None


def evaluate_model(
    model_path: str | Path,
    reference_path: str | Path | None = None,
    output_path: str | Path | None = None,
    thresholds: Sequence[float] = AUC_THRESHOLDS,
) -> dict[str, Any]:
    """Metrics of the model at ``model_path``, against ``reference_path`` when given.

    ``model_path``: a model folder, or a sem-sfm output folder (model in ``sparse/0``).
    Writes ``metrics.json`` to ``output_path`` (default: ``metrics.json`` in the sem-sfm output
    folder when ``model_path`` is one, else in the model folder) and returns the dictionary:

    - ``model``, ``num_images`` (the total: the reference's image count when given, else the
      database's image count recorded by ``sem-sfm map``, else the model's), ``num_registered``,
      ``num_points3D``, ``num_observations``, ``mean_track_length``, ``mean_reprojection_error``
      (pixels), ``timings`` (``timings.json`` content or None);
    - with a reference: ``reference``, ``num_pairs``, ``auc`` (``{"1": %, "3": %, ...}``),
      ``median_error`` (degrees; inf if over half the pairs fail), ``pair_errors``
      (``[[name0, name1, degrees or null for inf], ...]``), and ``num_registered`` counts only
      the reference's images.
    """
    given = Path(model_path)
    model_dir = find_model_dir(given)
    model = load_model(model_dir)
    reg_names = {im.name for im in model.images.values() if im.has_pose}
    metrics: dict[str, Any] = {
        "model": str(model_dir),
        "num_images": _num_database_images(model_dir, given) or model.num_images(),
        "num_registered": len(reg_names),
        "num_points3D": int(model.num_points3D()),
        "num_observations": int(model.compute_num_observations()),
        "mean_track_length": float(model.compute_mean_track_length()) if model.num_points3D() else 0.0,
        "mean_reprojection_error": (
            float(model.compute_mean_reprojection_error()) if model.num_points3D() else 0.0
        ),
        "timings": _find_timings(model_dir, given),
    }
    if reference_path is not None:
        ref_dir = find_model_dir(reference_path)
        reference = load_model(ref_dir)
        ref_names = {im.name for im in reference.images.values()}
        errs = relative_pose_errors(model, reference)
        values = list(errs.values())
        metrics.update(
            reference=str(ref_dir),
            num_images=len(ref_names),
            num_registered=len(reg_names & ref_names),
            num_pairs=len(errs),
            auc={_fmt_threshold(t): a for t, a in zip(thresholds, pose_auc(values, thresholds))},
            median_error=float(np.median(values)) if values else math.inf,
            pair_errors=[[a, b, (e if math.isfinite(e) else None)] for (a, b), e in errs.items()],
        )
        if not reg_names & ref_names:
            logger.warning("no image of %s is registered in %s (names differ?)", ref_dir, model_dir)
    if output_path is None:
        root = given if model_dir != given and model_dir == given / "sparse" / "0" else model_dir
        output_path = root / "metrics.json"
    write_metrics(output_path, metrics)
    metrics["metrics_path"] = str(output_path)
    return metrics


def _fmt_threshold(t: float) -> str:
    return f"{t:g}"


def _json_safe(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


def write_metrics(path: str | Path, metrics: Mapping[str, Any]) -> Path:
    """Write ``metrics`` as JSON (infinities as the string ``"inf"``); SemSfmError if it cannot."""
    path = Path(path)
    try:
        atomic_write_text(path, json.dumps(_json_safe(dict(metrics)), indent=2) + "\n")
    except OSError as e:
        raise SemSfmError(f"cannot write metrics to {path}: {e.strerror or e}") from None
    return path


# ----------------------------------------------------------------------------- comparison


def compare_models(
    models: Sequence[str | Path] | Mapping[str, str | Path],
    reference_path: str | Path | None = None,
    output_path: str | Path | None = None,
) -> dict[str, Any]:
    """Evaluate several reconstructions of the same images side by side.

    ``models``: paths (labels are their folder names, made unique) or ``{label: path}``.
    Returns ``{"labels": [...], "reference": path or None, "metrics": {label: evaluate_model
    dict}}``; writes it as JSON to ``output_path`` when given (each model's own metrics.json is
    not written).
    """
    if isinstance(models, Mapping):
        items = [(str(k), Path(v)) for k, v in models.items()]
    else:
        items = []
        for p in models:
            p = Path(p)
            label = _model_label(p)
            base, k = label, 2
            while label in {lab for lab, _ in items}:
                label, k = f"{base}#{k}", k + 1
            items.append((label, p))
    if not items:
        raise SemSfmError("compare needs at least one model")
    out_metrics = {}
    import tempfile

    with tempfile.TemporaryDirectory(prefix="sem_sfm_compare_") as tmp:
        for i, (label, p) in enumerate(items):
            m = evaluate_model(p, reference_path, output_path=Path(tmp) / f"{i}.json")
            m.pop("metrics_path", None)
            out_metrics[label] = m
    result = {
        "labels": [lab for lab, _ in items],
        "reference": str(find_model_dir(reference_path)) if reference_path is not None else None,
        "metrics": out_metrics,
    }
    if output_path is not None:
        write_metrics(output_path, result)
    return result


def _model_label(p: Path) -> str:
    p = p.resolve() if p.exists() else p
    # ".../run/sparse/0" -> "run"; ".../run" -> "run"
    if p.name.isdigit() and p.parent.name == "sparse":
        return p.parent.parent.name or str(p)
    return p.name or str(p)


def _fmt(v, kind: str) -> str:
    if v is None:
        return "-"
    if kind == "int":
        return str(int(v))
    if isinstance(v, float) and not math.isfinite(v):
        return "inf"
    if kind == "f1":
        return f"{v:.1f}"
    if kind == "f2":
        return f"{v:.2f}"
    if kind == "f3":
        return f"{v:.3f}"
    return str(v)


def table_rows(metrics: Mapping[str, Any]) -> list[tuple[str, str]]:
    """``(row name, formatted value)`` for one metrics dict, in the order tables show them."""
    rows = [
        ("registered", f"{metrics['num_registered']}/{metrics['num_images']}"),
        ("3D points", _fmt(metrics.get("num_points3D"), "int")),
        ("mean track length", _fmt(metrics.get("mean_track_length"), "f2")),
        ("mean reproj. error (px)", _fmt(metrics.get("mean_reprojection_error"), "f3")),
    ]
    mixed = metrics.get("mixed_tracks")  # SEM+SIFT (sem_sfm.hybrid.model_track_sources)
    if isinstance(mixed, Mapping) and "mixed" in mixed:
        rows.append(("tracks mixing SEM and SIFT", f"{mixed['mixed']} ({100 * mixed.get('mixed_share', 0):.1f}%)"))
    auc = metrics.get("auc")
    if auc:
        for t, a in auc.items():
            rows.append((f"AUC@{t} (%)", _fmt(a, "f1")))
        rows.append(("median pose error (deg)", _fmt(metrics.get("median_error"), "f2")))
    timings = metrics.get("timings") or {}
    for stage, sec in timings.items():
        if isinstance(sec, (int, float)):
            rows.append((f"time {stage} (s)", _fmt(float(sec), "f1")))
    return rows


def format_table(metrics: Mapping[str, Any] | Sequence[Mapping[str, Any]],
                 labels: Sequence[str] | None = None) -> str:
    """A plain-text table: one row per metric, one column per model.

    ``metrics`` is one :func:`evaluate_model` dict, a list of them (``labels`` names the
    columns), or a :func:`compare_models` result. Rows a model lacks (e.g. a stage it did not
    time) show ``-``.
    """
    if isinstance(metrics, Mapping) and "metrics" in metrics and "labels" in metrics:
        labels = list(metrics["labels"])
        cols = [metrics["metrics"][lab] for lab in labels]
    elif isinstance(metrics, Mapping):
        cols = [metrics]
        labels = list(labels or ["value"])
    else:
        cols = list(metrics)
        labels = list(labels or [f"model{i + 1}" for i in range(len(cols))])
    per_col = [dict(table_rows(m)) for m in cols]
    names: list[str] = []
    for m in cols:
        for name, _ in table_rows(m):
            if name not in names:
                names.append(name)
    header = ["metric", *labels]
    body = [[n, *[pc.get(n, "-") for pc in per_col]] for n in names]
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]

    def line(r):
        return "  ".join(
            (c.ljust(w) if i == 0 else c.rjust(w)) for i, (c, w) in enumerate(zip(r, widths))
        ).rstrip()

    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), sep, *[line(r) for r in body]])


# ----------------------------------------------------------------------------- CLI


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="metrics of a model, and relative-pose AUC against a ground-truth model",
        description="Print and write (metrics.json) the metrics of a COLMAP model: registered "
        "images, 3D points, track length, reprojection error, stage times, and with "
        "--reference_model the relative pose AUC at 1/3/5/10/20 degrees over all ground-truth "
        "pairs (images matched by name; an unregistered image counts as an infinite error).",
    )
    p.add_argument("--input_path", required=True,
                   help="model folder, or a sem-sfm output folder (model in sparse/0)")
    p.add_argument("--reference_model", default=None, help="ground-truth COLMAP model folder")
    p.add_argument("--output_path", default=None,
                   help="metrics JSON to write (default: metrics.json in the output/model folder)")
    p.set_defaults(func=_cli_evaluate)

    # `sem-sfm compare` is registered by sem_sfm.report (run-or-reuse SEM and SIFT, HTML report);
    # its table-only form `--input_path A --input_path2 B` calls _cli_compare below.


def _cli_evaluate(args) -> int:
    m = evaluate_model(args.input_path, args.reference_model, args.output_path)
    print(format_table(m, [_model_label(Path(args.input_path))]))
    print(f"metrics written to {m['metrics_path']}")
    return 0


def _cli_compare(args) -> int:
    paths = [Path(args.input_path), Path(args.input_path2)]
    labels = [args.label1 or _model_label(paths[0]), args.label2 or _model_label(paths[1])]
    if labels[0] == labels[1]:
        labels = [f"{labels[0]} (1)", f"{labels[1]} (2)"]
    res = compare_models(dict(zip(labels, paths)), args.reference_model, args.output_path)
    print(format_table(res))
    if args.output_path:
        print(f"comparison written to {args.output_path}")
    return 0

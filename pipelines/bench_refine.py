"""Multi-view refinement (sem_sfm.refine) off and on, in one run, beside COLMAP's SIFT.

For one scene, SEM's dense matches are computed once (or taken from an earlier ``sem-sfm reconstruct``
output folder, which is only read) and ``reconstruct`` runs on them once per variant, each in its own
folder under ``--output``:

- ``off``: no refinement (the SIFT baseline runs here too, ``--with-sift``);
- ``tracks``: refinement between tracks and database (``RefineConfig.enabled``);
- ``all``: also the second round after mapping (``after_mapping``: refine the model's observations, bundle-adjust).

Printed per variant: registered images, AUC@1/3/5, mean reprojection error, mean track length, points, and
the refinement's time (both rounds, as computed). Also written to ``--output/bench_refine.json``.

Example (the demo, from the matches of an earlier run)::

    python pipelines/bench_refine.py --image_path sample_scenes/demo/images \\
        --reference_model sample_scenes/demo/gt/colmap_text --source /tmp/demo_run --output /tmp/bench_refine_demo

With ``--scene`` (a rendered scene folder, :mod:`sem_sfm.scenes.gt` layout: depth maps and true poses) the
refined tracks are also compared with the true correspondences: per match ``(a, b)`` of ``tracks/`` and of
``refined/``, the distance from the true position of ``a``'s keypoint in ``b`` to ``b``'s keypoint (median,
share within 1 px), with the share of the refinement's searches refused.

COLMAP's mapper is not deterministic on several threads: on the same matches one run's model differs from the
next, and on a scene whose models are wrong (``sample_scenes/hard``: AUC 0 for every matcher) the mean
reprojection error of one variant spread over 0.64-1.00 px in 5 runs. ``--repeats N`` maps every variant N times
(``VARIANT``, ``VARIANT_2``, ... folders, the SIFT baseline once) and prints, after the runs, each variant's mean
and range over them.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# explicit both ways: reconstruct's default is --refine all
VARIANTS = {"off": {"enabled": False, "after_mapping": False}, "tracks": {"enabled": True, "after_mapping": False},
            "all": {"enabled": True, "after_mapping": True}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--image_path", required=True, type=Path)
    ap.add_argument("--reference_model", type=Path, help="ground-truth COLMAP model (for AUC)")
    ap.add_argument("--source", type=Path, help="an earlier reconstruct output folder: its matches_raw.h5 (and "
                    "sift/) are reused, never modified")
    ap.add_argument("--output", required=True, type=Path)
    ap.add_argument("--variants", default="off,tracks,all", help="comma list of " + ", ".join(VARIANTS))
    ap.add_argument("--refine", default="{}", help="JSON overrides of RefineConfig for the 'on' variants")
    ap.add_argument("--no_sift", action="store_true", help="skip the SIFT baseline")
    ap.add_argument("--repeats", type=int, default=1, help="map every variant this many times (the mapper's "
                    "run-to-run spread): mean and range per variant after the runs")
    ap.add_argument("--scene", type=Path, help="rendered scene folder (gt/ depth and poses): errors of the tracks "
                    "before and after the refinement against the true correspondences")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="[%(asctime)s %(name)s] %(message)s", datefmt="%H:%M:%S")

    from sem_sfm.config import from_dict
    from sem_sfm.reconstruct import ReconstructConfig, reconstruct

    args.output.mkdir(parents=True, exist_ok=True)
    raw = None
    if args.source is not None:
        src_raw = args.source / "matches_raw.h5"
        if not src_raw.is_file():
            ap.error(f"{src_raw} does not exist")
        raw = args.output / "matches_raw.h5"
        if not raw.is_file():
            shutil.copy2(src_raw, raw)
    if args.repeats < 1:
        ap.error("--repeats must be at least 1")
    over = json.loads(args.refine)
    rows = {}
    runs = [(name, rep) for rep in range(args.repeats) for name in args.variants.split(",")]
    for name, rep in runs:
        label = name if rep == 0 else f"{name}_{rep + 1}"
        out = args.output / label
        if name == "off" and rep == 0 and args.source is not None and (args.source / "sift").is_dir() \
                and not out.exists():
            out.mkdir(parents=True)  # the SIFT baseline's own cache (it recomputes if its settings changed)
            shutil.copytree(args.source / "sift", out / "sift")
            (out / "reconstruct.json").write_text(json.dumps({"stages": {}}) + "\n")
        conf = from_dict(ReconstructConfig, {"refine": {**(over if VARIANTS[name]["enabled"] else {}), **VARIANTS[name]}})
        t0 = time.perf_counter()
        info = reconstruct(args.image_path, out, conf, args.reference_model,
                           with_sift=(name == "off" and rep == 0 and not args.no_sift), raw_matches_path=raw)
        if raw is None:  # the first variant matched: the others reuse its matches
            raw = out / "matches_raw.h5"
        stages = info["stages"]
        refine_s = sum(stages[k]["compute_seconds"] for k in ("refine", "refine_model") if k in stages
                       and VARIANTS[name]["enabled"])
        rows[label] = {"metrics": info["metrics"]["SEM"], "refine_seconds": refine_s,
                      "seconds": time.perf_counter() - t0, "stage_table": info["stage_table"]}
        if args.scene is not None and VARIANTS[name]["enabled"] and rep == 0:
            rows[label]["truth"] = {"tracks": truth_errors(args.scene, out / "tracks"),
                                   "refined": truth_errors(args.scene, out / "refined")}
            st = json.loads((out / "refined" / "refine.json").read_text())["stats"]
            rows[label]["truth"]["refused"] = round(st["refused"] / max(st["searches"], 1), 4)
            print(f"  truth: {rows[label]['truth']}", flush=True)
        if "SIFT" in info["metrics"]:
            rows["SIFT"] = {"metrics": info["metrics"]["SIFT"], "refine_seconds": None}
        print("\n".join(f"  {n:<14} {s:8.2f}s  {d}" for n, s, d in info["stage_table"]), flush=True)
    (args.output / "bench_refine.json").write_text(json.dumps(rows, indent=2, default=str) + "\n")
    print()
    head = f"{'variant':<8} {'reg':>6} {'AUC@1':>6} {'AUC@3':>6} {'AUC@5':>6} {'reproj':>7} {'track':>6} {'points':>7} " \
           f"{'refine s':>8}"
    print(head)
    print("-" * len(head))
    for name, r in rows.items():
        m = r["metrics"]
        auc = m.get("auc") or {}
        rs = "-" if r["refine_seconds"] is None else f"{r['refine_seconds']:.1f}"
        print(f"{name:<8} {m['num_registered']:>3}/{m['num_images']:<2} {auc.get('1', float('nan')):6.1f} "
              f"{auc.get('3', float('nan')):6.1f} {auc.get('5', float('nan')):6.1f} "
              f"{m['mean_reprojection_error'] or float('nan'):7.3f} {m['mean_track_length']:6.2f} "
              f"{m['num_points3D']:>7} {rs:>8}")
    if args.repeats > 1:
        import numpy as np

        print(f"\nover {args.repeats} mapper runs per variant: mean (min-max)")
        for name in args.variants.split(","):
            ms = [rows[name if k == 0 else f"{name}_{k + 1}"]["metrics"] for k in range(args.repeats)]
            reg = [m["num_registered"] for m in ms]
            err = [m["mean_reprojection_error"] or float("nan") for m in ms]
            aucs = {t: [(m.get("auc") or {}).get(t, float("nan")) for m in ms] for t in ("1", "5")}
            print(f"{name:<8} registered {min(reg)}-{max(reg)}/{ms[0]['num_images']}, "
                  f"AUC@1 {np.mean(aucs['1']):.1f} ({min(aucs['1']):.1f}-{max(aucs['1']):.1f}), "
                  f"AUC@5 {np.mean(aucs['5']):.1f} ({min(aucs['5']):.1f}-{max(aucs['5']):.1f}), "
                  f"reproj. {np.mean(err):.3f} ({min(err):.3f}-{max(err):.3f}) px")
    return 0


def truth_errors(scene: Path, tracks_dir: Path) -> dict:
    """Median distance (pixels) of the matches of ``tracks_dir`` (features.h5 / matches.h5) to the true
    correspondences of a rendered scene, and the share within 1 px (matches whose truth is known)."""
    import numpy as np

    from sem_sfm.refine import read_tracks_files
    from sem_sfm.scenes.gt import SceneTruth

    truth = SceneTruth(scene)
    names, kp, _, matches, _ = read_tracks_files(tracks_dir)
    errs = []
    for (a, b), m in matches.items():
        if len(m) and a in truth.views and b in truth.views:
            pb, ok = truth.carry(a, b, kp[a][m[:, 0]])
            errs.append(np.linalg.norm(pb[ok] - kp[b][m[ok, 1]], axis=1))
    e = np.concatenate(errs) if errs else np.zeros(0)
    return {"matches": int(len(e)), "median_px": round(float(np.median(e)), 4) if len(e) else None,
            "within_1px": round(float(np.mean(e < 1.0)), 4) if len(e) else None}


if __name__ == "__main__":
    sys.exit(main())

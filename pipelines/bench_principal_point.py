"""What the fixed principal point costs: models bundle-adjusted again with it refined, against the ground truth.

COLMAP (and so sem-sfm, for SEM and for SIFT) keeps each camera's principal point at the image centre: refining
it is ill-conditioned on few or narrow views. Real cameras are not centred: the ground truth of
``strecha_fountain_p11`` puts it at (1520.7, 1006.8) in 3072x2048 images, 15 and 17 px off; the temple's at
(302.3, 246.9) in 640x480, 18 and 7 px off. At those focal lengths that is a 0.3-0.7 degree bias in every
relative pose, which caps AUC@1 for any matcher. This script measures it: each model given (a model folder, or a
``sem-sfm reconstruct`` output's ``sem_refined``/``sift``) is bundle-adjusted by pycolmap twice, as it is and
with ``refine_principal_point``, and both are scored against the reference (relative pose AUC,
:mod:`sem_sfm.evaluate`). Nothing is written into the models given.

    python pipelines/bench_principal_point.py --reference_model GT --models SEM=out/sem_refined/sparse/0 \\
        SIFT=out/sift/sparse/0 --work /tmp/bench_pp
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def adjusted(src: Path, dst: Path, principal_point: bool) -> dict:
    """``src`` bundle-adjusted (focal length and extra parameters refined as sem-sfm does; the principal point
    too when asked) into ``dst``; returns the cameras' parameters and the mean reprojection error."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(src))
    opts = pycolmap.BundleAdjustmentOptions()
    opts.refine_focal_length = True
    opts.refine_extra_params = True
    opts.refine_principal_point = principal_point
    pycolmap.bundle_adjustment(rec, opts)
    dst.mkdir(parents=True, exist_ok=True)
    rec.write(str(dst))
    return {"cameras": [[round(float(v), 3) for v in c.params] for c in rec.cameras.values()],
            "reprojection_error": round(float(rec.compute_mean_reprojection_error()), 4)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reference_model", required=True, type=Path)
    ap.add_argument("--models", required=True, nargs="+", help="NAME=MODEL_FOLDER ...")
    ap.add_argument("--work", required=True, type=Path, help="folder for the adjusted copies and the results")
    args = ap.parse_args(argv)

    from sem_sfm.evaluate import evaluate_model

    rows = {}
    for item in args.models:
        name, _, path = item.partition("=")
        for variant, pp in (("fixed", False), ("refined", True)):
            dst = args.work / name / variant
            row = adjusted(Path(path), dst, pp)
            m = evaluate_model(dst, args.reference_model, dst / "metrics.json")
            row.update({"registered": f"{m['num_registered']}/{m['num_images']}", "auc": m.get("auc")})
            rows[f"{name} {variant}"] = row
            auc = row["auc"] or {}
            print(f"{name:>8} principal point {variant:>7}: AUC@1/3/5 {auc.get('1', float('nan')):5.1f} / "
                  f"{auc.get('3', float('nan')):5.1f} / {auc.get('5', float('nan')):5.1f}, reprojection error "
                  f"{row['reprojection_error']:.3f} px, camera {row['cameras'][0]}", flush=True)
    (args.work / "bench_principal_point.json").write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""How many inliers COLMAP's two-view verification finds in SEM's matches of pairs that CANNOT overlap.

    python pipelines/calibrate_verification.py --checkpoint sem_sfm/weights/default.pt --pairs 48

COLMAP's ``min_num_inliers = 15`` was set for SIFT with the ratio test, which leaves a non-overlapping pair a
handful of matches. SEM matches every pair densely, so a pair of unrelated views can keep a few dozen matches
that one fundamental matrix explains by chance; such false edges break the mapper (two separate rings, wrong
tracks). This script measures both sides on the rendered **val** split (never on ``../shared/data``):

* *unrelated* pairs: image 0 of val pair i against image 1 of val pair i + k (different scenes), matched as
  the pipeline matches them, with ``--rotation_search`` (the best of four turns is the worst case);
* *true* pairs: the val pairs themselves (co-visibility 0.3-0.8).

Images are enlarged to ``--size`` (default 640x480, the size of a typical input at SEM's ``resize_max``) and
treated as originals, so the 4-px verification threshold means what it means in the pipeline. Verification is
``pycolmap.estimate_two_view_geometry`` with COLMAP's default ``TwoViewGeometryOptions`` and an uncalibrated
``SIMPLE_RADIAL`` camera (focal 1.2 x the longest side, COLMAP's prior without EXIF). Prints the inlier
distribution of both kinds and the share of each that a threshold keeps; ``--output_path`` writes the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def verified_inliers(kp0: np.ndarray, kp1: np.ndarray, size: tuple[int, int]) -> int:
    """Inliers of COLMAP's verification (default options) for pixel-centre matches in images of ``size``."""
    import pycolmap

    if len(kp0) < 8:
        return 0
    w, h = size
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h, params=[1.2 * max(w, h), w / 2, h / 2, 0.0])
    idx = np.arange(len(kp0), dtype=np.uint32)
    g = pycolmap.estimate_two_view_geometry(cam, kp0 + 0.5, cam, kp1 + 0.5, np.c_[idx, idx],
                                            pycolmap.TwoViewGeometryOptions())
    return 0 if g.inlier_matches is None else int(len(g.inlier_matches))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="sem_sfm/weights/default.pt")
    ap.add_argument("--pairs", type=int, default=48, help="unrelated pairs (true pairs: --true_pairs)")
    ap.add_argument("--true_pairs", type=int, default=24)
    ap.add_argument("--size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"))
    ap.add_argument("--thresholds", type=int, nargs="+", default=[15, 30, 40, 50, 60, 80])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--output_path", type=Path, default=None, help="write results.json here")
    args = ap.parse_args(argv)

    import torch
    from tqdm import tqdm

    from eval_pairs import SEMMatcher, _grey, rendered_pairs
    from sem_sfm.config import replace
    from sem_sfm.images import resize_gray
    from sem_sfm.match import MatchConfig

    torch.set_num_threads(args.threads)
    size = tuple(args.size)
    n_src = max(args.true_pairs, 24)
    views = [(resize_gray(_grey(i0), size), resize_gray(_grey(i1), size))
             for _, i0, i1, *_ in rendered_pairs(n_src, (320, 240), Path("outputs/render_cache_val"), "val")]
    base = replace(MatchConfig(), resize_max=max(size))
    rot = SEMMatcher(args.checkpoint, replace(base, rotation_search=True), name="SEM-rot")
    plain = SEMMatcher(args.checkpoint, base, name="SEM")
    unrelated, true = [], []
    if args.pairs > n_src * (n_src - 1):
        raise SystemExit(f"--pairs: at most {n_src * (n_src - 1)} unrelated pairs from {n_src} val pairs")
    jobs = [(k % n_src, 1 + k // n_src) for k in range(args.pairs)]  # (val pair, offset of the other scene)
    for i, k in tqdm(jobs, desc="unrelated pairs"):
        kp0, kp1, _ = rot(views[i][0], views[(i + k) % n_src][1])
        unrelated.append({"pair": f"val{i}/0-val{(i + k) % n_src}/1", "matches": len(kp0),
                          "inliers": verified_inliers(kp0, kp1, size)})
    for i in tqdm(range(args.true_pairs), desc="true pairs"):
        kp0, kp1, _ = plain(*views[i])
        true.append({"pair": f"val{i}", "matches": len(kp0), "inliers": verified_inliers(kp0, kp1, size)})
    u = np.array([r["inliers"] for r in unrelated])
    t = np.array([r["inliers"] for r in true])
    print(f"unrelated pairs ({len(u)}): inliers median {np.median(u):.0f}, 90 % {np.percentile(u, 90):.0f}, "
          f"max {u.max()}")
    print(f"true pairs ({len(t)}): inliers median {np.median(t):.0f}, 10 % {np.percentile(t, 10):.0f}, min {t.min()}")
    print("min_num_inliers  unrelated kept  true kept")
    table = []
    for th in args.thresholds:
        table.append({"min_num_inliers": th, "unrelated_kept": float((u >= th).mean()), "true_kept": float((t >= th).mean())})
        print(f"{th:15d}  {table[-1]['unrelated_kept']:14.2f}  {table[-1]['true_kept']:9.2f}")
    if args.output_path:
        args.output_path.mkdir(parents=True, exist_ok=True)
        (args.output_path / "results.json").write_text(json.dumps(
            {"args": {k: str(v) for k, v in vars(args).items()}, "unrelated": unrelated, "true": true,
             "table": table}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

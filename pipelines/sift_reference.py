"""Reproduce the SIFT reference rows of design/evaluation.md: sift + evaluate on the shared scenes.

    python pipelines/sift_reference.py --output_path /tmp/sift_ref [--scenes middlebury_templeSparseRing]
        [--runs 3] [--mapper incremental|global] [--overwrite]

For each scene and run: ``run_sift`` with the reference settings (SIFT at max 1600 px, 8192
features, exhaustive matching, one shared SIMPLE_RADIAL camera, COLMAP's incremental mapping without
sem-sfm's distortion fallback and pair re-check), then
``evaluate_model`` against ``gt/colmap_text``. Prints one line per run, the median over runs,
and the reference row. RANSAC and the mapper are randomised, so runs differ by about a point
of AUC. Outputs go to ``OUTPUT/<scene>/run<i>`` (outside the repository).
"""

from __future__ import annotations

import argparse
import logging
import statistics
import sys
from pathlib import Path

from sem_sfm.config import replace
from sem_sfm.evaluate import evaluate_model
from sem_sfm.sift import SiftConfig, run_sift

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
REFERENCE = {  # registered, total, AUC@1/3/5/10 (design/evaluation.md)
    "middlebury_templeSparseRing": (13, 16, (11.7, 42.6, 51.2, 57.7)),
    "strecha_fountain_p11": (11, 11, (65.9, 88.6, 93.2, 96.6)),
}
THRESHOLDS = ("1", "3", "5", "10")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--output_path", required=True, type=Path)
    ap.add_argument("--scenes", nargs="+", default=sorted(REFERENCE), choices=sorted(REFERENCE))
    ap.add_argument("--runs", type=int, default=1)
    ap.add_argument("--mapper", default="incremental", choices=("incremental", "global"))
    ap.add_argument("--overwrite", action="store_true")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    if not DATA.is_dir():
        print(f"no data folder {DATA}", file=sys.stderr)
        return 1
    # COLMAP's mapper as it is (the reference protocol): no distortion fallback, no pair re-check
    conf = replace(SiftConfig(), map={"mapper": args.mapper, "distortion_fallback": False, "recheck_rounds": 0})
    for scene in args.scenes:
        rows = []
        for r in range(args.runs):
            out = args.output_path / scene / f"run{r}"
            run_sift(DATA / scene / "images", out, conf=conf, overwrite=args.overwrite)
            m = evaluate_model(out, DATA / scene / "gt" / "colmap_text")
            rows.append(m)
            aucs = " / ".join(f"{m['auc'][t]:.1f}" for t in THRESHOLDS)
            print(f"{scene} run{r}: {m['num_registered']}/{m['num_images']}  AUC@1/3/5/10 {aucs}  "
                  f"total {m['timings']['total']:.1f} s", flush=True)
        med = " / ".join(f"{statistics.median(m['auc'][t] for m in rows):.1f}" for t in THRESHOLDS)
        reg, total, ref = REFERENCE[scene]
        print(f"{scene} median of {len(rows)}: AUC@1/3/5/10 {med}")
        print(f"{scene} reference:   {reg}/{total}  AUC@1/3/5/10 {' / '.join(f'{a:.1f}' for a in ref)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

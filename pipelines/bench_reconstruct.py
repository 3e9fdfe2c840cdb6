"""Measure ``sem-sfm reconstruct --with-sift`` on the sample scenes and the shared real scenes.

For each scene: a first run (timed), then a second run on the same output folder (timed: every
stage should be reused), then the SEM-vs-SIFT table against the scene's ground truth:
registered images, AUC@1/3/5/10, mean track length, reprojection error.

    python pipelines/bench_reconstruct.py [--scenes demo hard temple] [--output_path outputs/bench_reconstruct]
        [--resize_max 480] [--pairs exhaustive] [--checkpoint PATH] [--num_threads 1]

Scenes: ``demo`` / ``hard`` = ``sample_scenes/<name>`` (ground truth in ``gt/colmap_text``);
``temple`` = ``../shared/data/middlebury_templeSparseRing`` (skipped when absent). Prints one
table per scene and a summary line each; writes ``summary.json`` in the output folder.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

SCENES = {
    "demo": REPO / "sample_scenes" / "demo",
    "hard": REPO / "sample_scenes" / "hard",
    "temple": REPO.parent / "shared" / "data" / "middlebury_templeSparseRing",
    "fountain": REPO.parent / "shared" / "data" / "strecha_fountain_p11",
}


def main(argv=None) -> int:
    from sem_sfm.errors import SemSfmError
    from sem_sfm.reconstruct import PRESETS, reconstruct

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["demo", "hard", "temple"], choices=sorted(SCENES))
    ap.add_argument("--output_path", type=Path, default=REPO / "outputs" / "bench_reconstruct")
    ap.add_argument("--preset", default="default", choices=sorted(PRESETS))
    ap.add_argument("--resize_max", type=int, default=None)
    ap.add_argument("--pairs", default=None)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--device", default=None)
    ap.add_argument("--num_threads", type=int, default=None)
    ap.add_argument("--cell_size", type=float, default=None)
    ap.add_argument("--overwrite", action="store_true", help="recompute from scratch")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="[%(asctime)s %(name)s] %(message)s", datefmt="%H:%M:%S")

    over: dict = {"match": {}, "pairs": {}, "tracks": {}}
    for k in ("resize_max", "checkpoint", "device", "num_threads"):
        if getattr(args, k) is not None:
            over["match"][k] = getattr(args, k)
    if args.pairs:
        over["pairs"]["mode"] = args.pairs
    if args.cell_size is not None:
        over["tracks"]["cell_size"] = args.cell_size
    conf = PRESETS.get_conf(args.preset, {k: v for k, v in over.items() if v})
    results = {}
    for name in args.scenes:
        root = SCENES[name]
        ref = root / "gt" / "colmap_text"
        if not (root / "images").is_dir():
            print(f"{name}: {root} not found, skipped")
            continue
        out = args.output_path / name
        t0 = time.perf_counter()
        try:
            info = reconstruct(root / "images", out, conf, ref if ref.is_dir() else None, with_sift=True,
                               overwrite=args.overwrite)
            err = None
        except SemSfmError as e:
            info, err = json.loads((out / "reconstruct.json").read_text()), str(e)
        first = time.perf_counter() - t0
        t1 = time.perf_counter()
        try:
            reconstruct(root / "images", out, conf, ref if ref.is_dir() else None, with_sift=True)
        except SemSfmError:
            pass
        second = time.perf_counter() - t1
        print(f"\n=== {name}: first run {first:.1f}s, re-run {second:.1f}s (caches reused)")
        for n, s, d in info.get("stage_table", []):
            print(f"  {n:<9} {s:8.1f}s  {d}")
        if err:
            print(f"  SEM: {err}")
        if info.get("table"):
            print(info["table"])
        m = info.get("metrics", {})
        row = {"first_run_s": round(first, 1), "rerun_s": round(second, 1), "error": err}
        for k in ("SEM", "SIFT"):
            if k in m:
                row[k] = {
                    "registered": f"{m[k]['num_registered']}/{m[k]['num_images']}",
                    "auc": m[k].get("auc"),
                    "mean_track_length": m[k]["mean_track_length"],
                    "mean_reprojection_error": m[k]["mean_reprojection_error"],
                }
        results[name] = row
        def fmt(k):
            r = row.get(k)
            if not r:
                return f"{k} -"
            a5 = (r["auc"] or {}).get("5")
            return f"{k} {r['registered']} AUC@5 {a5:.1f} track {r['mean_track_length']:.2f}" if a5 is not None \
                else f"{k} {r['registered']} track {r['mean_track_length']:.2f}"
        print(f"SUMMARY {name}: {fmt('SEM')} | {fmt('SIFT')} | first {first:.0f}s, re-run {second:.1f}s")
    args.output_path.mkdir(parents=True, exist_ok=True)
    (args.output_path / "summary.json").write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Map one verified database with several mapper seeds and settings; print registration, AUC@5 and track length.

    python pipelines/mapping_seeds.py --database_path OUT/database.db --image_path IMAGES \\
        --reference_model GT [--seeds 0 1 2 3 4] [--presets default colmap] [--set recheck_rounds=0 ...]

COLMAP's incremental mapper is not deterministic, even with a fixed seed (multi-threaded bundle adjustment), and
on scenes with wrong pairs its result swings by tens of AUC points. This runs ``sem-sfm map`` (``run_mapping``)
once per seed and per named ``MapConfig`` preset (``--set KEY=VALUE`` overrides apply to every preset).
The database is only read, and every run maps into a temporary folder. It prints one line per run and then,
per preset, the range and mean of AUC@5.
"""

from __future__ import annotations

import argparse
import ast
import json
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--database_path", type=Path, required=True)
    ap.add_argument("--image_path", type=Path, required=True)
    ap.add_argument("--reference_model", type=Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--presets", nargs="+", default=["default", "colmap"], help="MapConfig presets to compare")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="MapConfig override for every preset (a Python literal value)")
    args = ap.parse_args(argv)

    from sem_sfm.errors import NothingReconstructed
    from sem_sfm.evaluate import evaluate_model
    from sem_sfm.mapping import MAP_PRESETS, run_mapping

    over = {}
    for kv in args.overrides:
        k, _, v = kv.partition("=")
        try:
            over[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            over[k] = v
    summary: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for preset in args.presets:
            for seed in args.seeds:
                conf = MAP_PRESETS.get_conf(preset, {**over, "random_seed": seed})
                out = Path(tmp) / f"{preset}_{seed}"
                try:
                    run_mapping(args.database_path, args.image_path, out, conf)
                except NothingReconstructed as e:
                    print(f"{preset:>10} seed {seed}: nothing reconstructed ({e})", flush=True)
                    summary.setdefault(preset, []).append(0.0)
                    continue
                m = evaluate_model(out, args.reference_model)
                rec = json.loads((out / "config.json").read_text())
                rc = rec.get("recheck") or {}
                fb = rec.get("distortion_fallback")
                summary.setdefault(preset, []).append(m["auc"]["5"])
                print(f"{preset:>10} seed {seed}: registered {m['num_registered']}/{m['num_images']}, "
                      f"AUC@5 {m['auc']['5']:.1f}, track {m['mean_track_length']:.2f}"
                      + (f", re-check kept round {rc['kept_round']} (registered per round "
                         f"{[r['registered'] for r in rc['rounds']]})" if rc else "")
                      + (f", distortion fallback kept the {fb['kept']} run" if fb else ""), flush=True)
    for preset, aucs in summary.items():
        print(f"{preset:>10}: AUC@5 {min(aucs):.1f}-{max(aucs):.1f}, mean {statistics.mean(aucs):.1f} "
              f"over {len(aucs)} seeds")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

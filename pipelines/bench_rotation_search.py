#!/usr/bin/env python
"""Benchmark ``rotation_search``: turns compared at full size against turns compared on shrunk copies.

    python pipelines/bench_rotation_search.py --image_path IMAGES --pairs 12
    python pipelines/bench_rotation_search.py --image_path IMAGES --pairs 12 --sizes 0 320 160

For the first ``--pairs`` exhaustive pairs of the folder (or those of ``--pairs_path``) this runs
``sem-sfm match`` (``run_match``, ``rotation_search`` on) once per ``rotation_search_size`` of ``--sizes``
(0 = the four turns compared at full size, the pre-session-4 behaviour), in one process on the same machine,
and prints per size: seconds per pair (wall and process CPU time), the ratio to the first size, the turns
chosen, and on how many pairs the stored matches are identical to the first size's (the final pass of a
shrunk search is the full-size pass of the chosen turn, so the same matches, up to float noise of 1e-3 px,
mean the same turn was chosen).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _same(m0, m1, atol: float = 1e-3) -> bool:
    """The same matches up to float noise (CPU thread scheduling moves points by ~1e-5 px)."""
    return all(a.shape == b.shape and np.allclose(a, b, atol=atol) for a, b in zip(m0, m1))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--image_path", type=Path, required=True)
    ap.add_argument("--pairs_path", type=Path, default=None, help="pairs file (default: exhaustive pairs)")
    ap.add_argument("--pairs", type=int, default=12, help="how many pairs (the first ones)")
    ap.add_argument("--sizes", type=int, nargs="+", default=[0, 320], help="rotation_search_size values")
    ap.add_argument("--resize_max", type=int, default=640)
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = torch's default)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)

    from sem_sfm import h5io
    from sem_sfm.images import list_images
    from sem_sfm.match import MatchConfig, run_match
    from sem_sfm.pairs import read_pairs, write_pairs

    if args.pairs_path:
        pairs = read_pairs(args.pairs_path)
    else:
        pairs = list(itertools.combinations(list_images(args.image_path), 2))
    pairs = pairs[: args.pairs]
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write_pairs(tmp / "pairs.txt", pairs)
        for size in args.sizes:
            conf = MatchConfig(resize_max=args.resize_max, rotation_search=True, rotation_search_size=size,
                               device=args.device, num_threads=args.threads)
            out = tmp / f"m{size}.h5"
            w0, c0 = time.perf_counter(), time.process_time()
            run_match(args.image_path, tmp / "pairs.txt", out, conf, progress=False)
            wall, cpu = time.perf_counter() - w0, time.process_time() - c0
            info = json.loads(out.with_suffix(".json").read_text())
            matches = {p: h5io.read_raw_matches(out, *p) for p in pairs}
            results[size] = {"wall": wall, "cpu": cpu, "turns": info.get("rotations_chosen_this_run"),
                             "matches": matches}
    base = args.sizes[0]
    print(f"{len(pairs)} pairs of {args.image_path}, resize_max {args.resize_max}, device {args.device}")
    print(f"{'search size':>12} {'s/pair wall':>12} {'s/pair cpu':>11} {'wall ratio':>11} {'same matches':>13}  turns")
    for size, r in results.items():
        same = sum(_same(r["matches"][p], results[base]["matches"][p]) for p in pairs)
        print(f"{size:>12} {r['wall'] / len(pairs):>12.2f} {r['cpu'] / len(pairs):>11.2f} "
              f"{r['wall'] / results[base]['wall']:>11.2f} {same:>8}/{len(pairs):<4}  {r['turns']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Peak memory of the tracks merge (``sem_sfm.tracks.run_tracks``) as the scene grows.

    python pipelines/bench_tracks_memory.py [--sizes 50,100,200,400] [--k 10] [--work DIR] [--tracemalloc]

For each N it writes a synthetic ``matches_raw.h5`` of N images with retrieval-like pairs and
SEM-like dense matches, then runs the merge (default :class:`~sem_sfm.tracks.TracksConfig`) in a
fresh child process and prints, per N: pairs, raw matches, the file's size, the merge's time and
its peak RSS above the child's baseline (``VmHWM`` at the end minus ``VmRSS`` after the imports,
i.e. what the merge itself added at its peak), and optionally (``--tracemalloc``, slower) the
peak of Python + numpy allocations traced by :mod:`tracemalloc` in a second child.

The synthetic scene: N cameras along a long path over a textured plane (one frame every
``--step`` pixels along x, a slow sine in y, a small in-plane rotation per frame), images of
480x360 pixels. Pairs: each image with its ``--k`` nearest frames (deduplicated), as retrieval
gives on a sequence, so an image's neighbourhood stays the same size whatever N. Per pair, as
SEM makes them: image 0's points on its 8-px query grid, image 1's points at the true position
plus 0.4 px of noise, 5 % outliers; ~1500-2600 matches per pair at the default step of 40 px.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
W, H = 480, 360


def _poses(n: int, step: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per frame: in-plane rotation angle (n,) and plane offset (n, 2) of the image's pixel grid."""
    x = np.arange(n) * step + rng.uniform(-3, 3, n)
    y = 60.0 * np.sin(np.arange(n) / 25.0) + rng.uniform(-3, 3, n)
    theta = np.deg2rad(rng.uniform(-3, 3, n))
    return theta, np.stack([x, y], 1)


def _to_plane(p: np.ndarray, theta: float, off: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return p @ np.array([[c, s], [-s, c]]) + off


def _to_image(q: np.ndarray, theta: float, off: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return (q - off) @ np.array([[c, -s], [s, c]])


def neighbour_pairs(centres: np.ndarray, k: int) -> list[tuple[int, int]]:
    """Each frame with its ``k`` nearest frames (by position), unordered duplicates removed; the
    query frame is image 0 of the pair."""
    from scipy.spatial import cKDTree

    _, nn = cKDTree(centres).query(centres, k=min(k + 1, len(centres)))
    seen, out = set(), []
    for i, row in enumerate(nn):
        for j in row[1:]:
            key = (min(i, int(j)), max(i, int(j)))
            if key not in seen:
                seen.add(key)
                out.append((i, int(j)))
    return out


def write_scene(path: Path, n: int, k: int, step: float, seed: int = 0) -> dict:
    """Write the synthetic ``matches_raw.h5`` of ``n`` images; returns its counts."""
    from sem_sfm import h5io

    rng = np.random.default_rng(seed)
    theta, off = _poses(n, step, rng)
    gx, gy = np.meshgrid(np.arange(0, W, 8.0), np.arange(0, H, 8.0))
    grid = np.stack([gx.ravel(), gy.ravel()], 1)  # SEM's query grid: coarse cell centres at 8k
    pairs = neighbour_pairs(off + [W / 2, H / 2], k)
    path.unlink(missing_ok=True)
    total = 0
    with h5io.open_h5(path, "a") as f:
        for i, j in pairs:
            p1 = _to_image(_to_plane(grid, theta[i], off[i]), theta[j], off[j])
            inside = (p1[:, 0] >= -0.5) & (p1[:, 0] < W - 0.5) & (p1[:, 1] >= -0.5) & (p1[:, 1] < H - 0.5)
            p0, p1 = grid[inside], p1[inside] + rng.normal(0, 0.4, (int(inside.sum()), 2))
            s = rng.uniform(0.3, 1.0, len(p0))
            bad = rng.random(len(p0)) < 0.05
            p1[bad] = rng.uniform([0, 0], [W - 1, H - 1], (int(bad.sum()), 2))
            s[bad] = rng.uniform(0.2, 0.5, int(bad.sum()))
            h5io.write_raw_matches(f, f"img{i:04d}.png", f"img{j:04d}.png", p0.astype(np.float32),
                                   p1.astype(np.float32), s.astype(np.float32), {"config": {"matcher": "synthetic"}})
            total += len(p0)
    return {"images": n, "pairs": len(pairs), "raw_matches": total, "file_mb": path.stat().st_size / 2**20}


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def _measure(raw: Path, out: Path, trace: bool) -> dict:
    """In the child: run the merge once; what it added to the process at its peak."""
    import h5py  # noqa: F401  (imports the merge needs, so that the baseline holds them)
    import scipy.spatial  # noqa: F401

    from sem_sfm.tracks import TracksConfig, run_tracks

    if trace:
        import tracemalloc

        tracemalloc.start()
    base = _status_kb("VmRSS")
    t0 = time.perf_counter()
    run_tracks(raw, out, TracksConfig(), overwrite=True)
    sec = time.perf_counter() - t0
    res = {"seconds": sec, "baseline_mb": base / 1024, "peak_above_baseline_mb": (_status_kb("VmHWM") - base) / 1024}
    if trace:
        res["tracemalloc_peak_mb"] = tracemalloc.get_traced_memory()[1] / 2**20
    info = json.loads((out / "tracks.json").read_text())
    res.update(keypoints=info["stats"]["keypoints"], matches=info["stats"]["matches"],
               tracks=info["tracks"]["tracks"], mean_length=info["tracks"]["mean_length"])
    return res


def _child(raw: Path, out: Path, trace: bool) -> dict:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    cmd = [sys.executable, __file__, "--_child", str(raw), str(out)] + (["--tracemalloc"] if trace else [])
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    if res.returncode != 0:
        raise SystemExit(f"merge child failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="50,100,200,400", help="numbers of images, comma-separated")
    ap.add_argument("--k", type=int, default=10, help="retrieval neighbours per image")
    ap.add_argument("--step", type=float, default=40.0, help="pixels between consecutive frames along the path")
    ap.add_argument("--work", type=Path, default=Path("/tmp/sem_sfm_bench_tracks_memory"))
    ap.add_argument("--tracemalloc", action="store_true", help="also trace allocations (a second, slower child)")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--_child", nargs=2, type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._child:
        print(json.dumps(_measure(args._child[0], args._child[1], args.tracemalloc)))
        return 0
    sys.path.insert(0, str(REPO))
    rows = []
    for n in [int(x) for x in args.sizes.split(",")]:
        folder = args.work / f"n{n}"
        folder.mkdir(parents=True, exist_ok=True)
        raw = folder / "matches_raw.h5"
        row = write_scene(raw, n, args.k, args.step)
        row.update(_child(raw, folder / "tracks", False))
        if args.tracemalloc:
            row["tracemalloc_peak_mb"] = _child(raw, folder / "tracks_traced", True)["tracemalloc_peak_mb"]
        rows.append(row)
        print(f"N={n}: {row['pairs']} pairs, {row['raw_matches']} raw matches, "
              f"peak +{row['peak_above_baseline_mb']:.1f} MB in {row['seconds']:.1f} s", flush=True)
    print()
    hdr = f"{'images':>6} {'pairs':>6} {'raw matches':>11} {'h5 MB':>7} {'merge s':>8} {'baseline MB':>11} " \
          f"{'peak+ MB':>9} {'B/raw match':>11}" + (f" {'traced MB':>9}" if args.tracemalloc else "")
    print(hdr)
    for r in rows:
        line = (f"{r['images']:>6} {r['pairs']:>6} {r['raw_matches']:>11} {r['file_mb']:>7.1f} {r['seconds']:>8.1f} "
                f"{r['baseline_mb']:>11.1f} {r['peak_above_baseline_mb']:>9.1f} "
                f"{r['peak_above_baseline_mb'] * 2**20 / r['raw_matches']:>11.1f}")
        if args.tracemalloc:
            line += f" {r['tracemalloc_peak_mb']:>9.1f}"
        print(line)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

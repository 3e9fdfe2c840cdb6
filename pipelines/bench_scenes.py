"""Throughput of the training pair sampler and render time per image (CPU).

    python pipelines/bench_scenes.py                     # 640x480 and 832x832, 1 process and 2 workers
    python pipelines/bench_scenes.py --pairs 20 --sizes 640x480

Prints, per size: render time per image (median over the images rendered, textures cached),
pairs per second in one process, and pairs per second with ``--workers`` processes (each worker
single-threaded, drawing disjoint training seeds). The first pairs of every process also build the
texture cache; ``--warmup`` pairs per process are drawn before timing.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _init():
    import cv2

    cv2.setNumThreads(1)


def _worker(args):
    """Draw ``n`` pairs from ``start`` (after ``warmup``); return (wall, CPU) seconds of the timed ones."""
    start, n, warmup, size = args
    _init()
    from sem_sfm.scenes import sample_pair

    for s in range(start, start + warmup):
        sample_pair(s, size=size, overlap=(0.1, 0.7))
    t, c = time.perf_counter(), time.process_time()
    for s in range(start + warmup, start + warmup + n):
        sample_pair(s, size=size, overlap=(0.1, 0.7))
    return time.perf_counter() - t, time.process_time() - c


def render_times(size, n, seed0):
    """Median (wall, CPU) seconds to render one full image of a random scene (its textures already cached)."""
    import numpy as np

    from sem_sfm.scenes import render
    from sem_sfm.scenes.cameras import look_at, random_intrinsics
    from sem_sfm.scenes.generate import make_scene
    from sem_sfm.scenes.sampler import SamplerConfig, _bank

    conf = SamplerConfig()
    bank = _bank(conf)
    times, cpu = [], []
    for i in range(n):
        rng = np.random.default_rng(seed0 + i)
        layout = make_scene(("room", "street", "objects")[i % 3], rng, conf.texture_variants)
        K = random_intrinsics(rng, size)
        T = look_at(layout.sample_eye(rng), layout.sample_target(rng))
        render(layout.scene, bank, K, T, size)  # warm this scene's textures
        t, c = time.perf_counter(), time.process_time()
        render(layout.scene, bank, K, T, size)
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return float(np.median(times)), float(np.median(cpu))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", type=int, default=16, help="timed pairs per process")
    ap.add_argument("--warmup", type=int, default=8, help="untimed pairs per process first (texture cache)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--sizes", nargs="+", default=["640x480", "832x832"])
    args = ap.parse_args(argv)
    _init()
    from multiprocessing import get_context

    from sem_sfm.scenes import split_seeds

    base = split_seeds("train", 1, offset=500_000)[0]
    for spec in args.sizes:
        W, H = (int(v) for v in spec.split("x"))
        size = (W, H)
        rt, rt_cpu = render_times(size, 9, base)
        single, single_cpu = _worker((base, args.pairs, args.warmup, size))
        per_worker = args.pairs
        jobs = [(base + 10_000 * (k + 1), per_worker, args.warmup, size) for k in range(args.workers)]
        with get_context("spawn").Pool(args.workers) as pool:
            t = time.perf_counter()
            secs = pool.map(_worker, jobs)
            wall = time.perf_counter() - t
        # each worker's timed share excludes its warm-up: pairs / max(timed seconds)
        multi = args.workers * per_worker / max(w for w, _ in secs)
        print(f"{W}x{H}: render {rt * 1000:.0f} ms/image wall, {rt_cpu * 1000:.0f} ms CPU (median, textures cached); "
              f"sampler {args.pairs / single:.2f} pairs/s in 1 process, {multi:.2f} pairs/s with "
              f"{args.workers} workers (pool wall {wall:.1f} s incl. warm-up); CPU {single_cpu / args.pairs:.2f} s/pair "
              f"[{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}]")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Benchmark SEM's epipolar stage: band attention and band matching vs dense, time and peak memory.

At the 1/8 grid of 640x480 (4,800 tokens per image) and 832x832 (10,816 tokens), with a
band from a synthetic relative pose (half-width s0 cells), this measures for one pair:

  band-plan       EpipolarBand.blocks(): the block-sparse plan alone (included in the
                  attn-band and match-band times: the model builds a new band per iteration)
  attn-dense      EpipolarAttention layer, global softmax attention (no mask)
  attn-band       the same layer restricted to the band (EpipolarBand, chunked SDPA)
  attn-masked     the same with a dense (L, S) boolean mask tensor (what a naive model does)
  match-dense     band_log_dual_softmax: the full (L, S) log M matrix (fp32)
  match-band      band_match: chunked banded dual softmax (row/col max + arg-max + GT entries)

Times are the best of ``--repeats`` calls after one warm-up: wall-clock and process CPU time
(on a shared machine the CPU time is the steadier figure; with ``--threads 1`` they agree when
the machine is idle). Each case runs in its own subprocess so that peak memory is its own:
on CPU the figure is the growth of the peak resident set (ru_maxrss) over the resident set
just before the first call (the subprocess runs with ``MALLOC_MMAP_THRESHOLD_=65536`` so that
freed tensors leave the resident set and the peak measures live memory, not glibc heap
fragmentation); on CUDA it is ``torch.cuda.max_memory_allocated`` over the allocation before
the first call. Inputs (features, band lines) are allocated before and not counted.
With ``--backward`` the timed call includes a backward pass (training).

Usage::

    python pipelines/bench_epipolar.py                    # CPU, 1 thread, both sizes, forward
    python pipelines/bench_epipolar.py --threads 2 --backward
    python pipelines/bench_epipolar.py --device cuda
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time

CASES = ["band-plan", "attn-dense", "attn-band", "attn-masked", "match-dense", "match-band"]
SIZES = {"640x480": (640, 480), "832x832": (832, 832)}


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _synthetic_F(W: int, H: int):
    """A fundamental matrix in 1/8-grid units from a plausible pose (rotation 0.2 rad, sideways motion)."""
    import numpy as np

    K = np.array([[0.8 * W, 0, W / 2], [0, 0.8 * W, H / 2], [0, 0, 1.0]])
    a = 0.2
    axis = np.array([0.3, 1.0, 0.2])
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + math.sin(a) * k + (1 - math.cos(a)) * k @ k
    t = np.array([1.0, 0.15, 0.2])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ tx @ R @ Ki
    S = np.array([[8, 0, 3.5], [0, 8, 3.5], [0, 0, 1.0]])  # cell -> pixel centre
    Fg = S.T @ F @ S
    return Fg / np.linalg.norm(Fg)


def run_case(case: str, size: str, args) -> dict:
    import torch

    torch.set_num_threads(args.threads)
    from sem_sfm.model.epipolar import EpipolarAttention, EpipolarBand, band_log_dual_softmax, band_match

    dev = torch.device(args.device)
    W, H = SIZES[size]
    w8, h8 = W // 8, H // 8
    L = w8 * h8
    jj, ii = torch.meshgrid(torch.arange(w8), torch.arange(h8), indexing="xy")
    cells = torch.stack([jj.flatten(), ii.flatten()], -1).float()[None].to(dev)  # (1, L, 2)
    F = torch.as_tensor(_synthetic_F(W, H), dtype=torch.float32, device=dev)[None]
    band = EpipolarBand.from_fundamental(F, cells, cells, args.half_width)
    band.block_size = args.block_size
    share = float(band.key_share())
    computed = band.computed_share() if args.block_size else 1.0
    g = torch.Generator(device="cpu").manual_seed(0)
    x = torch.randn(1, L, args.dim, generator=g).to(dev)
    y = torch.randn(1, L, args.dim, generator=g).to(dev)
    layer = EpipolarAttention(args.dim, args.heads, checkpoint_chunks=args.checkpoint).to(dev)
    if args.backward:
        x.requires_grad_(True)
        y.requires_grad_(True)
    else:
        layer.eval()
    gt = None
    if case.startswith("match") and args.backward:
        G = L // 3
        gi = torch.randperm(L, generator=g)[:G].to(dev)
        gt = (torch.zeros(G, dtype=torch.long, device=dev), gi, gi)
    dense_mask = band.dense() if case == "attn-masked" else None

    def call():
        band._plan = None  # the model builds a fresh band every iteration: plan time counts
        with torch.set_grad_enabled(args.backward):
            if case == "band-plan":
                out = band.blocks() if args.block_size else band.key_share()
            elif case == "attn-dense":
                out = layer(x, y, None)
            elif case == "attn-band":
                out = layer(x, y, band)
            elif case == "attn-masked":
                out = layer(x, y, dense_mask)
            elif case == "match-dense":
                out = band_log_dual_softmax(x, y, band, 0.1)
                if args.backward:
                    out = out[gt[0], gt[1], gt[2]]
            else:
                res = band_match(x, y, band, 0.1, gt=gt)
                out = res.gt_log_m if args.backward else res.row_max
            if args.backward and case != "band-plan":
                out.float().clamp_min(-100).sum().backward()
        return out

    if dev.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        base = torch.cuda.memory_allocated()
    else:
        base = _rss_bytes()
    call()  # warm-up (allocator, kernels); its peak counts too
    times, cpu_times = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        call()
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
    if dev.type == "cuda":
        peak = torch.cuda.max_memory_allocated() - base
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 - base
    return {"case": case, "size": size, "tokens": L, "band_share": share, "computed": computed,
            "seconds": min(times), "cpu_seconds": min(cpu_times), "peak_mb": peak / 2**20}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", nargs="+", default=list(SIZES), choices=list(SIZES))
    ap.add_argument("--cases", nargs="+", default=CASES, choices=CASES)
    ap.add_argument("--dim", type=int, default=256, help="feature width at 1/8 (paper preset: 256)")
    ap.add_argument("--heads", type=int, default=8)
    ap.add_argument("--half-width", type=float, default=10.0, help="s0 in 1/8-grid cells")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (the dev machine is shared)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--block-size", type=int, default=256,
                    help="queries per block of the block-sparse band plan (0: chunks over all keys)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backward", action="store_true", help="time forward + backward (training)")
    ap.add_argument("--checkpoint", action="store_true",
                    help="EpipolarAttention(checkpoint_chunks=True): lean-memory backward")
    ap.add_argument("--_one", nargs=2, metavar=("CASE", "SIZE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._one:
        print(json.dumps(run_case(args._one[0], args._one[1], args)))
        return
    passthrough = [
        "--dim", str(args.dim), "--heads", str(args.heads), "--half-width", str(args.half_width),
        "--threads", str(args.threads), "--repeats", str(args.repeats), "--device", args.device,
        "--block-size", str(args.block_size),
    ] + (["--backward"] if args.backward else []) + (["--checkpoint"] if args.checkpoint else [])
    print(f"device={args.device} threads={args.threads} dim={args.dim} heads={args.heads} "
          f"s0={args.half_width} cells backward={args.backward} checkpoint={args.checkpoint} block={args.block_size}")
    print("band% = mean share of keys in a query's band; comp% = share of L x S the block plan computes")
    print(f"{'size':>8} {'tokens':>7} {'band%':>6} {'comp%':>6} {'case':>12} {'wall s':>8} {'cpu s':>8} {'peak MB':>9}")
    for size in args.sizes:
        for case in args.cases:
            cmd = [sys.executable, os.path.abspath(__file__), "--_one", case, size] + passthrough
            env = {**os.environ, "MALLOC_MMAP_THRESHOLD_": "65536"}  # see the module docstring
            p = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if p.returncode != 0:
                print(f"{size:>8} {'':>7} {'':>6} {'':>6} {case:>12}   FAILED: {p.stderr.strip().splitlines()[-1:]}")
                continue
            r = json.loads(p.stdout.strip().splitlines()[-1])
            print(f"{size:>8} {r['tokens']:>7} {100 * r['band_share']:>6.1f} {100 * r['computed']:>6.1f} {case:>12} "
                  f"{r['seconds']:>8.3f} {r['cpu_seconds']:>8.3f} {r['peak_mb']:>9.1f}", flush=True)


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    main()

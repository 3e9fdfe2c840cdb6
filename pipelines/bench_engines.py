#!/usr/bin/env python
"""CPU engines for SEM's per-pair step, in one run: eager fp32 (today) against int8 dynamic quantisation of the
Linear layers (``torch.ao.quantization.quantize_dynamic``), bf16 autocast (this CPU's AMX / AVX-512 BF16) and
``torch.compile`` of the transformer layers, with the agreement of the matches with the fp32 reference.

The per-image encodings are computed once (fp32) and shared: what is timed is ``SEM.match_encoded``, the part of a
``sem-sfm match`` run that scales with the number of pairs. The engines are interleaved pair by pair (eager, then
each variant, on the same pair), one thread; times are the process's CPU seconds (robust on a shared machine) and
wall seconds. Agreement (``pipelines/gpu_check.py`` ``compare``): share of the fp32 coarse matches (those at
confidence >= MatchConfig.min_confidence, the ones sem-sfm keeps) the variant also returns, and the distance of their
refined points. A variant is worth keeping only if it is faster AND shares >= 0.98 of the matches at a median
distance < 0.05 px (the tolerance of gpu_check's CUDA-vs-CPU check).

    python pipelines/bench_engines.py --pairs 4 [--compile]
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "pipelines"))


def main(argv=None) -> int:
    import torch

    from gpu_check import compare, demo_image, demo_pairs
    from sem_sfm.match import MatchConfig, load_model

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--size", type=int, default=640)
    ap.add_argument("--compile", action="store_true", help="also torch.compile the transformer layers (slow start)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    floor = MatchConfig().min_confidence
    model = load_model(MatchConfig(), "cpu")
    pairs = demo_pairs(args.pairs)
    imgs = {n: demo_image(n, args.size) for p in pairs for n in p}
    with torch.inference_mode():
        encs = {n: model.encode(im) for n, im in imgs.items()}

    variants = {"eager fp32": (model, None)}
    q = copy.deepcopy(model)
    q.backbone = model.backbone  # the encodings are shared: only the per-pair layers are quantised
    variants["int8 dynamic (Linear)"] = (torch.ao.quantization.quantize_dynamic(q, {torch.nn.Linear}, dtype=torch.qint8),
                                         None)
    variants["bf16 autocast"] = (model, torch.bfloat16)
    if args.compile:
        c = copy.deepcopy(model)
        for blk in c.iterations:
            blk.global_layer = torch.compile(blk.global_layer, dynamic=False)
            blk.structured = torch.compile(blk.structured, dynamic=False)
        c.init_local.cross_layer = torch.compile(c.init_local.cross_layer, dynamic=False)
        variants["torch.compile (transformer layers)"] = (c, None)

    def run(m, dt, a, b):
        c0, t0 = time.process_time(), time.perf_counter()
        with torch.inference_mode(), torch.autocast("cpu", dtype=dt or torch.bfloat16, enabled=dt is not None):
            out = m.match_encoded(encs[a], encs[b], {"min_confidence": floor})
        out = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in out.items()}
        return out, time.process_time() - c0, time.perf_counter() - t0

    res = {k: {"cpu": [], "wall": [], "cmp": []} for k in variants}
    with torch.inference_mode():  # warm-up (and compilation) on the first pair, untimed
        for m, dt in variants.values():
            run(m, dt, *pairs[0])
    for a, b in pairs:
        ref = None
        for name, (m, dt) in variants.items():
            out, cpu, wall = run(m, dt, a, b)
            if ref is None:
                ref = out
            res[name]["cpu"].append(cpu)
            res[name]["wall"].append(wall)
            res[name]["cmp"].append(compare(ref, out))
    print(f"# per-pair step (match_encoded) on {len(pairs)} demo pairs at {args.size} px, 1 thread, torch "
          f"{torch.__version__}")
    print(f"{'engine':<36}{'CPU s/pair':>11}{'wall':>8}{'x eager':>9}{'shared min':>12}{'median px':>11}{'max px':>9}")
    base = statistics.mean(res["eager fp32"]["cpu"])
    summary = {}
    for name, r in res.items():
        cpu = statistics.mean(r["cpu"])
        shared = min(c["shared"] for c in r["cmp"])
        med = max(c["median_px"] for c in r["cmp"])
        mx = max(c["max_px"] for c in r["cmp"])
        ok = shared >= 0.98 and med < 0.05
        summary[name] = {"cpu_s_per_pair": cpu, "wall_s_per_pair": statistics.mean(r["wall"]), "speedup": base / cpu,
                         "shared_min": shared, "median_px": med, "max_px": mx, "agrees": ok}
        print(f"{name:<36}{cpu:>11.3f}{statistics.mean(r['wall']):>8.2f}{base / cpu:>9.2f}{shared:>12.3f}"
              f"{med:>11.4f}{mx:>9.3f}  {'agrees' if ok else 'DIFFERS'}")
    if args.json:
        args.json.write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

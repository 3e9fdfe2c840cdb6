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
    python pipelines/bench_engines.py --pairs 3 --engines onnxruntime,openvino

``--engines onnxruntime,openvino`` (``pip install onnxruntime openvino onnx onnxscript``; benchmark only, not
dependencies of sem_sfm) adds ONNX Runtime (CPUExecutionProvider) and OpenVINO (CPU, fp32, and its bf16
inference-precision hint where the CPU lists BF16) for the parts of the forward pass that take the time
(``bench_model.py --profile``), each exported with ``torch.onnx.export`` (the dynamo exporter; the legacy one
where it fails) for the fixed shapes of the demo pairs (640x480), into a temporary folder:

* ``encode``: backbone + positional encoding + initial self layers of one image (``SEM.encode``), per image;
* ``matcher``: the dual softmax (row / column log-sum-exps, row max and argmax, column max) of M_0 (dense) and of
  the band (its mask built in the graph from the epipolar lines and the keys), dense L x S tensors (a graph
  cannot hold the eager code's block-by-block passes);
* ``attention``: one epipolar cross-attention layer with the band as a dense (L, S) mask (the eager layer runs
  block-sparse: a block of queries sees only its keys' union, whose size depends on F);
* ``fine``: the fine refinement of the K matches (K a dynamic axis).

Table 1 times each part alone on inputs captured from an eager run of the first pair (median of ``--repeats``
rounds, each calling eager and then every engine; engines with 1 thread against eager with 1 thread by CPU seconds,
and with 2 threads by wall seconds; max output difference to eager). Table 2 plugs each (part, engine) into
``match_encoded`` (the other parts eager) and reports the per-pair CPU seconds and the agreement of the final
matches, as for the torch variants.

Measured (``--pairs 3 --engines onnxruntime,openvino --repeats 5``, torch 2.13.0+cpu, onnxruntime 1.32.0, openvino
2026.5.0, 2 shared Xeon cores with AMX/AVX-512 BF16, load 3-4; 1 thread, x eager by CPU seconds):

    part (eager CPU s)      onnxruntime  openvino f32  openvino bf16
    encode (0.307/image)    1.25         1.22          5.14 (matches differ: 43 % shared)
    matcher M_0 (0.158)     0.19         0.55          0.54
    matcher band (0.394)    0.36         1.12          1.28 (differs)
    attention (0.120)       0.12         0.33          0.58 (differs)
    fine (0.243)            0.67         0.79          0.89
    pair step, one part on the engine (eager 1.504 CPU s/pair): at best 0.99 (openvino f32 encode), matcher 0.40 /
    0.83, attention 0.29 / 0.62, fine 0.90 / 0.94; every fp32 variant agrees (shared 1.000, 0.0000 px)

None was kept. The per-pair parts lose because the graphs are dense: the eager matcher is one exponential per
entry in L2-sized blocks (no L x S tensor) and the eager attention is block-sparse (each block of queries sees its
keys' union, ~30 % of the keys at 640x480); those block plans depend on F, i.e. on the data, and a fixed-shape
graph can only hold the dense (L, S) mask. The per-image encoder gains 1.2-1.25x in fp32, but it runs 16 times for
the demo's 120 pairs (~3 % of the matching CPU time); OpenVINO's bf16 (AMX) encoder is 5x faster but changes the
matches.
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
    ap.add_argument("--engines", default="", help="comma list of onnxruntime, openvino: also time the ONNX parts")
    ap.add_argument("--parts", default="encode,matcher,attention,fine", help="--engines: parts to export")
    ap.add_argument("--repeats", type=int, default=5, help="--engines: calls per part timing (median)")
    ap.add_argument("--no-torch-variants", dest="torch_variants", action="store_false",
                    help="skip int8 dynamic and bf16 autocast (eager fp32 stays as the reference)")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    engines = [e for e in args.engines.split(",") if e]
    bad = sorted(set(engines) - {"onnxruntime", "openvino"})
    if bad:
        ap.error(f"--engines: unknown {bad} (onnxruntime, openvino)")
    torch.set_num_threads(1)
    floor = MatchConfig().min_confidence
    model = load_model(MatchConfig(), "cpu")
    pairs = demo_pairs(args.pairs)
    imgs = {n: demo_image(n, args.size) for p in pairs for n in p}
    with torch.inference_mode():
        encs = {n: model.encode(im) for n, im in imgs.items()}

    variants = {"eager fp32": (model, None)}
    if args.torch_variants:
        q = copy.deepcopy(model)
        q.backbone = model.backbone  # the encodings are shared: only the per-pair layers are quantised
        variants["int8 dynamic (Linear)"] = (
            torch.ao.quantization.quantize_dynamic(q, {torch.nn.Linear}, dtype=torch.qint8), None)
        variants["bf16 autocast"] = (model, torch.bfloat16)
    pair_encs: dict = {}  # variant name -> encodings of its own (the "encode" part on an engine)
    part_summary = None
    if engines:
        import engine_parts

        parts = [p for p in args.parts.split(",") if p]
        eng = engine_parts.EngineParts(model, engines, floor)
        part_summary = eng.time_parts(parts, imgs, encs, pairs[0], args.repeats)
        for name, (m, own_encs) in eng.variants(parts, imgs).items():
            variants[name] = (m, None)
            if own_encs is not None:
                pair_encs[name] = own_encs
    if args.compile:
        c = copy.deepcopy(model)
        for blk in c.iterations:
            blk.global_layer = torch.compile(blk.global_layer, dynamic=False)
            blk.structured = torch.compile(blk.structured, dynamic=False)
        c.init_local.cross_layer = torch.compile(c.init_local.cross_layer, dynamic=False)
        variants["torch.compile (transformer layers)"] = (c, None)

    def run(m, dt, a, b, e=encs):
        c0, t0 = time.process_time(), time.perf_counter()
        with torch.inference_mode(), torch.autocast("cpu", dtype=dt or torch.bfloat16, enabled=dt is not None):
            out = m.match_encoded(e[a], e[b], {"min_confidence": floor})
        out = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in out.items()}
        return out, time.process_time() - c0, time.perf_counter() - t0

    res = {k: {"cpu": [], "wall": [], "cmp": []} for k in variants}
    with torch.inference_mode():  # warm-up (and compilation) on the first pair, untimed
        for name, (m, dt) in variants.items():
            run(m, dt, *pairs[0], e=pair_encs.get(name, encs))
    for a, b in pairs:
        ref = None
        for name, (m, dt) in variants.items():
            out, cpu, wall = run(m, dt, a, b, e=pair_encs.get(name, encs))
            if ref is None:
                ref = out
            res[name]["cpu"].append(cpu)
            res[name]["wall"].append(wall)
            res[name]["cmp"].append(compare(ref, out))
    print(f"\n# table 2: per-pair step (match_encoded) on {len(pairs)} demo pairs at {args.size} px, 1 thread, median "
          f"over the pairs, torch {torch.__version__}")
    print("# (encode variants: the pair step is eager on that engine's encodings; see table 1 for the encode time)")
    print(f"{'engine':<36}{'CPU s/pair':>11}{'wall':>8}{'x eager':>9}{'shared min':>12}{'median px':>11}{'max px':>9}")
    base = statistics.median(res["eager fp32"]["cpu"])
    summary = {}
    for name, r in res.items():
        cpu = statistics.median(r["cpu"])
        shared = min(c["shared"] for c in r["cmp"])
        med = max(c["median_px"] for c in r["cmp"])
        mx = max(c["max_px"] for c in r["cmp"])
        ok = shared >= 0.98 and med < 0.05
        summary[name] = {"cpu_s_per_pair": cpu, "wall_s_per_pair": statistics.median(r["wall"]), "speedup": base / cpu,
                         "shared_min": shared, "median_px": med, "max_px": mx, "agrees": ok}
        print(f"{name:<36}{cpu:>11.3f}{statistics.median(r['wall']):>8.2f}{base / cpu:>9.2f}{shared:>12.3f}"
              f"{med:>11.4f}{mx:>9.3f}  {'agrees' if ok else 'DIFFERS'}")
    if args.json:
        args.json.write_text(json.dumps({"pair_step": summary, "parts": part_summary}, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Benchmark SEM: seconds per pair and peak memory, against LoFTR's architecture as the yardstick.

What it measures (each configuration in a fresh subprocess, so peak memory is its own):
* SEM ``cpu`` and ``paper`` presets at 640x480 and 832x832, two paths:
  - ``fallback``: no usable fundamental matrix (what random weights do: too few confident
    matches), so every iteration runs global (linear) attention and dense matching;
  - ``band``: a fundamental matrix from a synthetic relative pose passed as ``data["F"]``, so every
    iteration runs epipolar attention and banded matching (what a trained model runs); its
    ``band_share`` (keys per query inside the band) is printed.
* the shipped checkpoint (``sem_sfm/weights/default.pt``, what ``sem-sfm match`` uses; its own
  architecture from its config) at ``--checkpoint_sizes``: ``est`` = the model's own F estimates
  (band or fallback, as its weights decide on the benchmark's random texture), ``band`` = oracle F.
* kornia's ``LoFTR`` with random weights (``pretrained=None``): same inputs, same process setup.
* The epipolar stage of ``paper`` at 832x832 alone (one iteration's attention both ways + matching on
  random 256-d tokens): block-sparse band attention with either a dense band mask + the fast banded
  matcher ``fast_band_match`` (SEM's inference matcher up to 2^25 entries, where it takes the lazy band
  itself instead of a dense mask) or the block-sparse ``band_match`` (training,
  and inference at 832x832), and dense matching (global softmax attention with its
  probability matrix, LoFTR's dense dual-softmax confidence matrix), each with its peak memory.

Timing: median of ``--repeats`` forward passes after ``--warmup`` passes, ``torch.inference_mode``.
Threads: every measurement sets ``torch.set_num_threads(--threads)``; LoFTR uses them as OpenMP
intra-op threads, SEM's CPU inference as worker threads with one intra-op thread each (see
``SEM.forward``). On a machine shared with other jobs the OpenMP figures vary a lot from run to
run (every op waits for its most delayed thread): compare ratios within one run, and also run
``--threads 1``, where both models use one thread the same way.
Memory: CPU = peak resident set size of the subprocess minus its size before the first forward
(``ru_maxrss``); CUDA = ``torch.cuda.max_memory_allocated``. Random weights throughout (timing
does not depend on training, except through which path runs: hence the two paths).

Usage::

    python pipelines/bench_model.py                      # everything on CPU, 2 threads
    python pipelines/bench_model.py --device cuda        # on a GPU (when one is available)
    python pipelines/bench_model.py --sizes 640x480 --presets cpu --paths band

LoFTR needs ``pip install kornia`` (benchmark only, not a dependency of sem_sfm).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CHECKPOINT = ROOT / "sem_sfm" / "weights" / "default.pt"


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _peak_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def synthetic_fundamental(w: int, h: int):
    """F (x1^T F x0 = 0, pixel-centre pixels) of a plausible pose: 12 deg yaw, 4 deg pitch, sideways move."""
    import numpy as np

    f = 1.1 * max(w, h)
    K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
    a, b = math.radians(12), math.radians(4)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(b), -math.sin(b)], [0, math.sin(b), math.cos(b)]])
    R = Rx @ Ry
    t = np.array([1.0, 0.15, 0.25])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ tx @ R @ Ki
    return F / np.linalg.norm(F)


def _texture(w: int, h: int, seed: int):
    import cv2
    import numpy as np

    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 2.0)
    return (img - img.min()) / (img.max() - img.min())


def worker(spec: dict) -> dict:
    """Run one measurement (in its own process) and return its figures."""
    if spec["kind"] == "profile":
        return profile_worker(spec)
    if spec["kind"] == "run_match":
        return run_match_worker(spec)
    import torch

    torch.set_num_threads(spec["threads"])
    dev = torch.device(spec["device"])
    w, h = spec["size"]
    cuda = dev.type == "cuda"

    def sync():
        if cuda:
            torch.cuda.synchronize()

    if spec["kind"] == "epistage":
        return _epistage(spec, dev)
    img0 = torch.from_numpy(_texture(w, h, 0))[None, None].to(dev)
    img1 = torch.from_numpy(_texture(w, h, 1))[None, None].to(dev)
    data = {"image0": img0, "image1": img1}
    torch.manual_seed(0)
    if spec["kind"] == "loftr":
        from kornia.feature import LoFTR

        model = LoFTR(pretrained=None).eval().to(dev)
    else:
        sys.path.insert(0, str(ROOT))
        from sem_sfm.model import SEM

        if spec.get("checkpoint"):
            model = SEM.from_checkpoint(spec["checkpoint"]).eval().to(dev)
        else:
            model = SEM.from_preset(spec["preset"]).eval().to(dev)
        if spec["path"] == "band":
            data["F"] = torch.tensor(synthetic_fundamental(w, h), dtype=torch.float32, device=dev)[None]
    n_params = sum(p.numel() for p in model.parameters())
    rss0 = _rss_bytes()
    if cuda:
        torch.cuda.reset_peak_memory_stats(dev)
    times, out = [], None
    with torch.inference_mode():
        for r in range(spec["warmup"] + spec["repeats"]):
            sync()
            t0 = time.perf_counter()
            out = model(data)
            sync()
            if r >= spec["warmup"]:
                times.append(time.perf_counter() - t0)
    res = {
        "seconds": statistics.median(times),
        "all_seconds": times,
        "params_M": n_params / 1e6,
        "peak_mem_MB": (torch.cuda.max_memory_allocated(dev) if cuda else _peak_bytes() - rss0) / 2**20,
        "matches": int(out["keypoints0"].shape[0]),
    }
    if spec["kind"] == "sem":
        res["band_share"] = [round(float(x), 4) for x in out["band_share"]]
        res["fallbacks"] = out["fallbacks"]
    return res


def _epistage(spec: dict, dev) -> dict:
    """Memory/time of one iteration's epipolar attention (both ways) + matching vs dense equivalents."""
    import torch

    sys.path.insert(0, str(ROOT))
    from sem_sfm.model.epipolar import EpipolarAttention, EpipolarBand, band_match
    from sem_sfm.model.sem import _dense_band, _grid, fast_band_match

    w, h = spec["size"]
    C, H = 256, 8
    hc, wc = h // 8, w // 8
    L = hc * wc
    torch.manual_seed(0)
    f0 = torch.nn.functional.layer_norm(torch.randn(1, L, C, device=dev), (C,))
    f1 = torch.nn.functional.layer_norm(torch.randn(1, L, C, device=dev), (C,))
    xy = _grid(hc, wc, 8, dev)[None]
    F = torch.tensor(synthetic_fundamental(w, h), dtype=torch.float32, device=dev)[None]
    ok = torch.ones(1, dtype=torch.bool, device=dev)
    att = EpipolarAttention(C, H).eval().to(dev)
    variant = spec["variant"]
    cuda = dev.type == "cuda"
    rss0 = _rss_bytes()
    if cuda:
        torch.cuda.reset_peak_memory_stats(dev)

    def run():
        if variant == "sem_dense_mask":  # the fast matcher (SEM's up to DENSE_MASK_MAX_ENTRIES) on a dense mask
            b01 = EpipolarBand.from_fundamental(F, xy, xy, 80.0, ok)
            b10 = EpipolarBand.from_fundamental(F.transpose(1, 2), xy, xy, 80.0, ok)
            n0 = att(f0, f1, b01)
            n1 = att(f1, n0, b10)
            m01 = _dense_band(F, xy, xy, 80.0, ok)
            r = fast_band_match(n0, n1, m01, 0.1)
            return float(m01.sum()) / m01.numel(), r
        if variant == "sem_lean":  # training path, and inference above DENSE_MASK_MAX_ENTRIES (832x832)
            b01 = EpipolarBand.from_fundamental(F, xy, xy, 80.0, ok)
            b10 = EpipolarBand.from_fundamental(F.transpose(1, 2), xy, xy, 80.0, ok)
            n0 = att(f0, f1, b01)
            n1 = att(f1, n0, b10)
            return None, band_match(n0, n1, b01, 0.1)
        # dense: global softmax attention with its probability matrix + LoFTR's confidence matrix
        # (one head at a time: the least memory a materialised dense attention needs)
        def dense_att(x, src):
            q = att.q_proj(x).view(1, L, H, C // H).transpose(1, 2)
            k = att.k_proj(src).view(1, L, H, C // H).transpose(1, 2)
            v = att.v_proj(src).view(1, L, H, C // H).transpose(1, 2)
            heads = []
            for hh in range(H):
                a = torch.softmax(q[:, hh] @ k[:, hh].transpose(-1, -2) / math.sqrt(C // H), dim=-1)  # (1, L, S)
                heads.append(a @ v[:, hh])
                del a
            msg = torch.stack(heads, 1).transpose(1, 2).reshape(1, L, C)
            msg = att.norm1(att.merge(msg))
            return x + att.norm2(att.mlp(torch.cat([x, msg], -1)))

        n0 = dense_att(f0, f1)
        n1 = dense_att(f1, n0)
        sim = n0 @ n1.transpose(1, 2) / C / 0.1
        conf = torch.softmax(sim, 1) * torch.softmax(sim, 2)  # (1, L, S)
        return None, conf.max(2)

    times = []
    with torch.inference_mode():
        for r in range(spec["warmup"] + spec["repeats"]):
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            share, _ = run()
            if cuda:
                torch.cuda.synchronize()
            if r >= spec["warmup"]:
                times.append(time.perf_counter() - t0)
    return {
        "seconds": statistics.median(times),
        "peak_mem_MB": (torch.cuda.max_memory_allocated(dev) if cuda else _peak_bytes() - rss0) / 2**20,
        "tokens": L,
        "band_share": share,
    }


# ----------------------------------------------------------------------------- --profile: the shipped weights on demo pairs

DEMO = ROOT / "sample_scenes" / "demo" / "images"
#: stages timed inside SEM (sem_sfm/model/sem.py ``_stage``); "other" = the rest of the forward
STAGES = ("sem.backbone", "sem.encode_tokens", "sem.multilevel", "sem.geometry", "sem.attention", "sem.matching",
          "sem.fine")
STAGE_LABELS = {
    "sem.backbone": "backbone (ResNet-FPN)",
    "sem.encode_tokens": "pos. enc. + initial self layers",
    "sem.multilevel": "initial cross layers + fusion",
    "sem.geometry": "epipolar iter.: anchors, F, band",
    "sem.attention": "epipolar iter.: transformer",
    "sem.matching": "matcher (dual softmax, T+1 passes)",
    "sem.fine": "fine stage",
}
PER_IMAGE = ("sem.backbone", "sem.encode_tokens")


def demo_pairs(n: int) -> list[tuple[str, str]]:
    """``n`` of the demo's 120 exhaustive pairs, spread over the list (every image pair kind)."""
    names = sorted(p.name for p in DEMO.glob("*.png"))
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    step = max(1, len(pairs) // n)
    return pairs[::step][:n]


def _demo_image(name: str, resize_max: int):
    import cv2
    import numpy as np
    import torch

    a = cv2.imread(str(DEMO / name), cv2.IMREAD_GRAYSCALE)
    h, w = a.shape
    if resize_max and max(h, w) != resize_max:
        s = resize_max / max(h, w)
        a = cv2.resize(a, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(a.astype(np.float32) / 255.0)[None, None]


def matmul_peak(threads: int, n: int = 2048, repeats: int = 5) -> tuple[float, float]:
    """The machine's fp32 GEMM rate: best of ``repeats`` ``torch.matmul`` of two n x n matrices, in GFLOP per
    wall second and per CPU second of the process (the latter robust on a shared machine)."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.matmul(a, b)
    best = best_cpu = float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        torch.matmul(a, b)
        best, best_cpu = min(best, time.perf_counter() - t0), min(best_cpu, time.process_time() - c0)
    return 2 * n**3 / best / 1e9, 2 * n**3 / max(best_cpu, 1e-9) / 1e9


def count_flops(model, im0, im1) -> dict:
    """FLOPs of one forward (torch.utils.flop_counter: matmuls, convolutions, attention; one thread, since the
    counter sees only the calling thread's ops), in total and per SEM module."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    def sdpa_cpu(q, k, v, *args, **kwargs):
        return sdpa_flop_count(q, k, v)

    prev = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        fcm = FlopCounterMode(display=False, custom_mapping={
            torch.ops.aten._scaled_dot_product_flash_attention_for_cpu: sdpa_cpu})
        with torch.inference_mode(), fcm:
            model({"image0": im0, "image1": im1})
    finally:
        torch.set_num_threads(prev)
    counts = {k: sum(v.values()) for k, v in fcm.get_flop_counts().items() if k != "Global"}
    # exclusive FLOPs of each module (its own minus its direct children's), summed per part of SEM:
    # backbone, init_global, init_local, init_fusion, iterations.<t>.<layer>, fine; "SEM" = functional ops
    # outside any submodule (the matcher's GEMMs, the band plan, F estimation)
    excl = dict(counts)
    for k, v in counts.items():  # subtract each module from its nearest counted ancestor
        parts = k.split(".")
        for d in range(len(parts) - 1, 0, -1):
            anc = ".".join(parts[:d])
            if anc in excl:
                excl[anc] -= v
                break
    per_part: dict[str, float] = {}
    for k, v in excl.items():
        parts = k.split(".")
        part = "matcher + functional (SEM)" if len(parts) == 1 else (
            ".".join(parts[1:4]) if parts[1] == "iterations" else parts[1])
        per_part[part] = per_part.get(part, 0.0) + v
    return {"total": fcm.get_total_flops(), "per_module": per_part}


def profile_worker(spec: dict) -> dict:
    """One thread count: per-pair path (forward) and cached path (encode once per image + match_encoded),
    interleaved pair by pair, stage wall times and the thread's CPU time."""
    import torch

    sys.path.insert(0, str(ROOT))
    from sem_sfm.match import EncodingCache, MatchConfig, load_model

    torch.set_num_threads(spec["threads"])
    model = load_model(MatchConfig(), "cpu")
    pairs = [tuple(p) for p in spec["pairs"]]
    imgs = {n: _demo_image(n, spec["resize_max"]) for p in pairs for n in p}
    cache = EncodingCache(1 << 30)
    floor = MatchConfig().min_confidence
    res = {"threads": spec["threads"], "per_pair": [], "cached": [], "encodes": 0}

    def timed(fn):
        model.stage_times = {}
        c0, t0 = time.thread_time(), time.perf_counter()
        out = fn()
        wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
        st, model.stage_times = model.stage_times, None
        return out, {"wall": wall, "cpu_main_thread": cpu, "stages": st}

    def cached(a, b):
        encs = []
        for n in (a, b):
            k = cache.key(n, imgs[n], "cpu", False)
            e = cache.get(k)
            if e is None:
                e = model.encode(imgs[n])
                res["encodes"] += 1
                cache.put(k, e, model.encoded_nbytes(e))
            encs.append(e)
        return model.match_encoded(*encs, {"min_confidence": floor})

    with torch.inference_mode():
        model({"image0": imgs[pairs[0][0]], "image1": imgs[pairs[0][1]]})  # warm-up
        for a, b in pairs:
            o1, r1 = timed(lambda: model({"image0": imgs[a], "image1": imgs[b]}))
            o2, r2 = timed(lambda: cached(a, b))
            keep = o1["confidence"] >= floor  # what run_match keeps (and now all it refines)
            same = torch.equal(o1["matches_coarse"][keep], o2["matches_coarse"]) and bool(
                torch.allclose(o1["keypoints1"][keep], o2["keypoints1"], rtol=1e-6, atol=1e-5))
            r1["matches"] = int(o1["keypoints0"].shape[0])
            r2["same_as_per_pair"] = same
            res["per_pair"].append(r1)
            res["cached"].append(r2)
    if spec.get("flops"):
        res["flops"] = count_flops(model, imgs[pairs[0][0]], imgs[pairs[0][1]])
    res["matmul_peak_gflops"], res["matmul_peak_gflops_per_cpu_s"] = matmul_peak(spec["threads"])
    return res


def run_match_worker(spec: dict) -> dict:
    """``sem-sfm match`` (run_match) on the exhaustive pairs of the first ``n_images`` demo images: the per-pair
    path (``feature_cache_mb=0``: both images encoded per pair, the pair's ops split over the threads) and the
    default (each image encoded once, pairs side by side on the threads), alternated ``rounds`` times."""
    import shutil
    import tempfile

    sys.path.insert(0, str(ROOT))
    from sem_sfm.h5io import read_raw_matches
    from sem_sfm.match import MatchConfig, run_match
    import numpy as np

    names = sorted(p.name for p in DEMO.glob("*.png"))[: spec["n_images"]]
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    res: dict = {"pairs": len(pairs), "threads": spec["threads"], "runs": []}
    tmp = Path(tempfile.mkdtemp(prefix="bench_run_match_"))
    try:
        (tmp / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
        outs = {}
        for r in range(spec["rounds"]):
            for label, mb in (("per-pair path", 0), ("encodings cached, pairs side by side", 1024)):
                out = tmp / f"{r}_{mb}" / "matches_raw.h5"
                conf = MatchConfig(num_threads=spec["threads"], feature_cache_mb=mb, resize_max=spec["resize_max"])
                c0, t0 = time.process_time(), time.perf_counter()
                run_match(DEMO, tmp / "pairs.txt", out, conf, progress=False)
                res["runs"].append({"path": label, "seconds": time.perf_counter() - t0,
                                    "process_cpu_s": time.process_time() - c0})
                outs[label] = out
        a, b = outs.values()
        n_same = 0
        for p in pairs:
            ka, kb = read_raw_matches(a, *p), read_raw_matches(b, *p)
            n_same += all(x.shape == y.shape and np.allclose(x, y, rtol=1e-5, atol=1e-3) for x, y in zip(ka, kb))
        res["pairs_with_same_matches"] = n_same
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return res


def _mean(xs):
    return sum(xs) / max(1, len(xs))


def print_profile(r: dict, n_images: int, n_pairs: int) -> dict:
    """Print one thread count's table; returns its figures (per pair, seconds). Wall seconds, and the process's CPU
    seconds (all threads; on a machine shared with other jobs the robust figure: at one thread it is the wall time
    of an idle core)."""
    pp, ca = r["per_pair"], r["cached"]
    tot = {p: _mean([x["wall"] for x in xs]) for p, xs in (("pp", pp), ("ca", ca))}
    cpu = {p: _mean([sum(v for k, v in x["stages"].items() if k.endswith(":cpu")) for x in xs])
           for p, xs in (("pp", pp), ("ca", ca))}
    print(f"\n## {r['threads']} thread(s): {len(pp)} demo pairs, seconds per pair, the same pairs through both paths "
          f"(per pair: forward; cached: encode once per image + match_encoded)")
    print(f"{'part':<38}{'wall':>8}{'share':>7}{'CPU':>8}{'share':>7}   {'cached wall':>11}{'CPU':>8}")
    figures = {}
    for k in STAGES:
        f = {f"{p}_{m}": _mean([x["stages"].get(k + (":cpu" if m == "cpu" else ""), 0.0) for x in xs])
             for p, xs in (("pp", pp), ("ca", ca)) for m in ("wall", "cpu")}
        figures[k] = f
        print(f"{STAGE_LABELS[k]:<38}{f['pp_wall']:>8.3f}{f['pp_wall'] / tot['pp']:>7.0%}{f['pp_cpu']:>8.3f}"
              f"{f['pp_cpu'] / cpu['pp']:>7.0%}   {f['ca_wall']:>11.3f}{f['ca_cpu']:>8.3f}")
    other = tot["pp"] - sum(v["pp_wall"] for v in figures.values())
    print(f"{'other (masks, extraction, glue)':<38}{other:>8.3f}{other / tot['pp']:>7.0%}")
    print(f"{'total':<38}{tot['pp']:>8.3f}{'':>7}{cpu['pp']:>8.3f}{'':>7}   {tot['ca']:>11.3f}{cpu['ca']:>8.3f}")
    print(f"encodes in the cached path: {r['encodes']} for {len(ca)} pairs; cached == per-pair (matches kept by "
          f"run_match) on {sum(x['same_as_per_pair'] for x in ca)}/{len(ca)} pairs")
    # the demo run (n_pairs exhaustive pairs, n_images encodes): pair step per pair + encodes / pairs
    res = {"per_pair_s": tot["pp"], "cached_s": tot["ca"], "per_pair_cpu_s": cpu["pp"], "cached_cpu_s": cpu["ca"],
           "stages": figures}
    for m in ("wall", "cpu"):
        enc = sum(figures[k][f"pp_{m}"] for k in PER_IMAGE) / 2  # per image
        step = (tot["ca"] if m == "wall" else cpu["ca"]) - sum(figures[k][f"ca_{m}"] for k in PER_IMAGE)
        proj = step + enc * n_images / n_pairs
        base = tot["pp"] if m == "wall" else cpu["pp"]
        res[m] = {"encode_per_image_s": enc, "pair_step_s": step, "projected_pairs_per_s_cached": 1 / proj,
                  "pairs_per_s_per_pair_path": 1 / base}
        print(f"[{m}] per image encode {enc:.3f} s, pair step {step:.3f} s; demo run ({n_pairs} pairs, {n_images} "
              f"encodes): per-pair path {1 / base:.2f} pairs/{'s' if m == 'wall' else 'CPU-s'}, cached {1 / proj:.2f}")
    return res


def time_verification(db: Path) -> dict:
    """COLMAP's verification of a database's matches, as `sem-sfm verify` runs it with the configuration recorded
    beside it (``<db>.verify.json``; else the defaults), on scratch copies: with and without
    ``VerifyConfig.size_trials_per_pair``, timed, with match counts and the outcome of every pair."""
    import dataclasses
    import sqlite3
    import tempfile

    import numpy as np

    sys.path.insert(0, str(ROOT))
    from sem_sfm.config import from_dict
    from sem_sfm.mapping import VerifyConfig, verify

    rec = Path(str(db) + ".verify.json")
    base = VerifyConfig()
    if rec.is_file():
        cfg = json.loads(rec.read_text())["config"]
        base = from_dict(VerifyConfig, {k: v for k, v in cfg.items() if k in VerifyConfig.__dataclass_fields__})
    res = {"config": dataclasses.asdict(base)}
    for label, sized in (("COLMAP's options for every pair", False), ("trials sized per pair", True)):
        conf = dataclasses.replace(base, size_trials_per_pair=sized)
        with tempfile.TemporaryDirectory(prefix="bench_verify_") as tmp:
            copy = Path(tmp) / "database.db"
            con = sqlite3.connect(db)
            con.execute(f"VACUUM INTO '{copy}'")  # a consistent copy, also of a database in WAL mode
            con.close()
            con = sqlite3.connect(copy)
            con.execute("DELETE FROM two_view_geometries")
            con.commit()
            rows = np.array([r[0] for r in con.execute("SELECT rows FROM matches")])
            kps = np.array([r[0] for r in con.execute("SELECT rows FROM keypoints")])
            con.close()
            t0 = time.perf_counter()
            c0 = time.process_time()
            verify(copy, conf=conf)
            seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
            con = sqlite3.connect(copy)
            out = {int(p): (int(c), int(r)) for p, c, r in
                   con.execute("SELECT pair_id, config, rows FROM two_view_geometries")}
            m = {int(p): int(r) for p, r in con.execute("SELECT pair_id, rows FROM matches")}
            con.close()
        ok = {p: v for p, v in out.items() if v[1] >= conf.min_num_inliers}
        bad = [p for p in m if p not in ok]
        res[label] = {"seconds": seconds, "process_cpu_s": cpu, "pairs": int(len(rows)),
                      "matches_per_pair_mean": float(rows.mean()), "keypoints_per_image_mean": float(kps.mean()),
                      "verified_pairs": len(ok), "inlier_ratio_verified": float(np.mean([ok[p][1] / m[p] for p in ok]))
                      if ok else 0.0, "rejected_pairs": len(bad),
                      "matches_per_rejected_pair": float(np.mean([m[p] for p in bad])) if bad else 0.0,
                      "outcome": {str(p): v for p, v in out.items()}}
    a, b = (res[k]["outcome"] for k in ("COLMAP's options for every pair", "trials sized per pair"))
    res["same_outcome"] = a == b
    res["pairs_differing"] = sum(1 for p in set(a) | set(b) if a.get(p) != b.get(p))
    return res


def profile_main(args) -> int:
    import torch

    pairs = demo_pairs(args.profile_pairs)
    n_images, n_pairs = 16, 120
    print(f"# SEM forward profile: shipped weights {DEFAULT_CHECKPOINT.name}, {len(pairs)} demo pairs at "
          f"{args.resize_max} px; torch {torch.__version__}; load average at start {os.getloadavg()[0]:.1f}")
    out = {"pairs": pairs, "threads": {}}
    for threads in [int(t) for t in args.profile_threads.split(",")]:
        spec = {"kind": "profile", "threads": threads, "pairs": pairs, "resize_max": args.resize_max,
                "flops": threads == 1 or args.profile_threads.startswith(str(threads))}
        r = _spawn(spec, args.timeout)
        if "error" in r:
            print(f"{threads} threads: ERROR {r['error']}")
            continue
        fig = print_profile(r, n_images, n_pairs)
        fig["matmul_peak_gflops"] = r["matmul_peak_gflops"]
        fig["matmul_peak_gflops_per_cpu_s"] = r["matmul_peak_gflops_per_cpu_s"]
        if "flops" in r:
            out["flops"] = r["flops"]
        fl = out.get("flops")
        if fl:
            gf = fl["total"] / 1e9
            fig["gflops_per_s_per_pair_path"] = gf / fig["per_pair_s"]
            fig["gflops_per_cpu_s_per_pair_path"] = gf / fig["per_pair_cpu_s"]
            parts = ", ".join(f"{k.split('.')[-1]} {v / 1e9:.1f}"
                              for k, v in sorted(fl["per_module"].items(), key=lambda kv: -kv[1]))
            print(f"FLOPs per pair at 640x480 (matmul/conv/attention, FlopCounterMode): {gf:.1f} GFLOP "
                  f"({parts}); "
                  f"achieved {fig['gflops_per_s_per_pair_path']:.1f} GFLOP/s; fp32 matmul peak measured "
                  f"{r['matmul_peak_gflops']:.0f} GFLOP/s on {threads} thread(s): "
                  f"{fig['gflops_per_s_per_pair_path'] / r['matmul_peak_gflops']:.1%} of peak; per CPU-second "
                  f"{fig['gflops_per_cpu_s_per_pair_path']:.1f} GFLOP against a matmul peak of "
                  f"{r['matmul_peak_gflops_per_cpu_s']:.0f} GFLOP per CPU-second "
                  f"({fig['gflops_per_cpu_s_per_pair_path'] / r['matmul_peak_gflops_per_cpu_s']:.1%})")
        out["threads"][threads] = fig
        sys.stdout.flush()
    if args.profile_run_match:
        for threads in [int(t) for t in args.profile_threads.split(",")]:
            r = _spawn({"kind": "run_match", "threads": threads, "n_images": args.profile_run_match,
                        "rounds": 2, "resize_max": args.resize_max}, args.timeout)
            if "error" in r:
                print(f"run_match {threads} threads: ERROR {r['error']}")
                continue
            print(f"\n# sem-sfm match (run_match) on the {r['pairs']} exhaustive pairs of {args.profile_run_match} "
                  f"demo images, {threads} thread(s), the two paths alternated")
            for x in r["runs"]:
                print(f"{x['path']:<40} {x['seconds']:7.1f} s wall ({r['pairs'] / x['seconds']:.2f} pairs/s), "
                      f"{x['process_cpu_s']:7.1f} s CPU ({r['pairs'] / x['process_cpu_s']:.2f} pairs per CPU-s)")
            print(f"same matches on {r['pairs_with_same_matches']}/{r['pairs']} pairs")
            out.setdefault("run_match", {})[threads] = r
            sys.stdout.flush()
    for db in args.verify_database or []:
        v = time_verification(Path(db))
        print(f"\n# verification of {db} (min_num_inliers {v['config']['min_num_inliers']}, seed "
              f"{v['config']['random_seed']})")
        for label in ("COLMAP's options for every pair", "trials sized per pair"):
            x = v[label]
            print(f"{label:<34} {x['seconds']:7.2f} s wall {x['process_cpu_s']:7.2f} s CPU; {x['pairs']} pairs, "
                  f"{x['matches_per_pair_mean']:.0f} matches/pair, {x['keypoints_per_image_mean']:.0f} keypoints/image; "
                  f"{x['verified_pairs']} verified (inlier ratio {x['inlier_ratio_verified']:.2f}), "
                  f"{x['rejected_pairs']} rejected ({x['matches_per_rejected_pair']:.0f} matches each)")
        print(f"same (config, inliers) for every pair: {v['same_outcome']} ({v['pairs_differing']} differ)")
        out.setdefault("verification", {})[str(db)] = v
    if args.json:
        args.json.write_text(json.dumps(out, indent=2))
    return 0


def _spawn(spec: dict, timeout: float) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", json.dumps(spec)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout:.0f}s"}
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["?"])[-1][:300]}
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", default="640x480,832x832", help="comma-separated WxH")
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--paths", default="fallback,band", help="SEM paths: fallback, band")
    ap.add_argument("--device", default="cpu", help="cpu | cuda | auto")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads per measurement")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT),
                    help="also time this checkpoint (default: the shipped weights; 'none' to skip), paths "
                         "'est' (its own F estimate: band or fallback, as the weights decide) and 'band'")
    ap.add_argument("--checkpoint_sizes", default="640x480", help="sizes at which --checkpoint is timed")
    ap.add_argument("--no-loftr", dest="loftr", action="store_false")
    ap.add_argument("--no-epistage", dest="epistage", action="store_false")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per measurement")
    ap.add_argument("--json", type=Path, help="also write all results to this JSON file")
    ap.add_argument("--profile", action="store_true",
                    help="instead: profile the shipped weights on demo pairs (stages, per-pair vs cached path, "
                         "FLOPs, matmul peak) on --profile_threads, and time --verify_database")
    ap.add_argument("--profile_pairs", type=int, default=8, help="--profile: demo pairs")
    ap.add_argument("--profile_threads", default="1,2", help="--profile: thread counts")
    ap.add_argument("--resize_max", type=int, default=640, help="--profile: longest image side")
    ap.add_argument("--profile_run_match", type=int, default=0, metavar="N",
                    help="--profile: also time run_match on the exhaustive pairs of the first N demo images")
    ap.add_argument("--verify_database", action="append", type=Path,
                    help="--profile: also time COLMAP's verification of this database's matches (scratch copy)")
    ap.add_argument("--_worker", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._worker:
        print(json.dumps(worker(json.loads(args._worker))))
        return 0
    if args.profile:
        return profile_main(args)
    import torch

    dev = args.device
    if dev == "auto":
        dev = "cuda" if torch.cuda.is_available() else "cpu"
    if dev.startswith("cuda") and not torch.cuda.is_available():
        print("CUDA requested but not available", file=sys.stderr)
        return 2
    name = torch.cuda.get_device_name(0) if dev.startswith("cuda") else f"CPU ({os.cpu_count()} cores visible)"
    load = os.getloadavg()
    print(f"# SEM benchmark on {dev}: {name}; torch {torch.__version__}; {args.threads} threads; "
          f"load average at start {load[0]:.1f}; median of {args.repeats} after {args.warmup} warm-up")
    sizes = [tuple(int(v) for v in s.split("x")) for s in args.sizes.split(",") if s]
    base = {"device": dev, "threads": args.threads, "repeats": args.repeats, "warmup": args.warmup}
    results = []
    hdr = f"{'model':<26}{'size':>10}{'s/pair':>9}{'peak MB':>10}{'matches':>9}  notes"
    print(hdr)
    print("-" * len(hdr))
    for size in sizes:
        loftr_s = None
        jobs = []
        if args.loftr:
            jobs.append(("LoFTR (kornia, random)", {**base, "kind": "loftr", "size": size}))
        for preset in args.presets.split(","):
            for path in args.paths.split(","):
                jobs.append((f"SEM {preset} {path}", {**base, "kind": "sem", "preset": preset, "path": path,
                                                       "size": size}))
        if args.checkpoint != "none" and Path(args.checkpoint).is_file() and \
                f"{size[0]}x{size[1]}" in args.checkpoint_sizes.split(","):
            for path in ("est", "band"):
                jobs.append((f"SEM {Path(args.checkpoint).name} {path}",
                             {**base, "kind": "sem", "checkpoint": str(Path(args.checkpoint).resolve()),
                              "path": path, "size": size}))
        for label, spec in jobs:
            r = _spawn(spec, args.timeout)
            if label.startswith("LoFTR"):
                loftr_s = r.get("seconds")
            size_s = f"{size[0]}x{size[1]}"
            if "error" in r:
                print(f"{label:<26}{size_s:>10}  ERROR {r['error']}")
            else:
                notes = f"{r['params_M']:.1f}M params"
                if loftr_s and not label.startswith("LoFTR"):
                    notes += f"; {r['seconds'] / loftr_s:.2f}x LoFTR's time"
                if r.get("band_share"):
                    notes += f"; band share {r['band_share']}"
                fb = r.get("fallbacks") or {}
                if fb and not fb.get("oracle"):
                    notes += f"; F per iteration: {', '.join(f'{k} {v}' for k, v in fb.items() if v)}"
                print(f"{label:<26}{size_s:>10}{r['seconds']:>9.2f}{r['peak_mem_MB']:>10.0f}{r['matches']:>9}  {notes}")
            results.append({"model": label, "size": size, **r})
            sys.stdout.flush()
    if args.epistage:
        size = (832, 832)
        print(f"\n# epipolar stage of 'paper' at {size[0]}x{size[1]} (one iteration: attention both ways + matching)")
        for variant in ("sem_dense_mask", "sem_lean", "dense"):
            r = _spawn({**base, "kind": "epistage", "variant": variant, "size": size}, args.timeout)
            if "error" in r:
                print(f"{variant:<16} ERROR {r['error']}")
            else:
                extra = f"; band share {r['band_share']:.3f}" if r.get("band_share") else ""
                print(f"{variant:<16} {r['seconds']:8.2f} s {r['peak_mem_MB']:8.0f} MB peak  ({r['tokens']} tokens{extra})")
            results.append({"model": f"epistage {variant}", "size": size, **r})
            sys.stdout.flush()
    if args.json:
        args.json.write_text(json.dumps({"device": dev, "name": name, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

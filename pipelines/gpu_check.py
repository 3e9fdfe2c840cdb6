#!/usr/bin/env python
"""CUDA check of SEM: correctness against the CPU, mixed precision, pairs/s, the demo reconstruction on the GPU.

Run it on a machine with one CUDA GPU (about 5-8 minutes; ``--budget_s`` caps it, a part that no longer fits is
skipped and recorded as such)::

    python pipelines/gpu_check.py --out outputs/gpu_check            # figures in outputs/gpu_check/gpu_check.json

What it does, with the shipped weights (``sem_sfm/weights/default.pt``, loaded as ``sem-sfm match`` loads them):

1. ``cuda_vs_cpu``: ``--pairs`` demo pairs at 640 px on the CPU (one thread: deterministic) and on the GPU (fp32,
   TF32 off); the matches are compared (:func:`compare`): share of the CPU's coarse matches the GPU also returns,
   largest / median distance of their refined points, largest confidence difference. Agreement: at least
   ``--min_shared`` (default 0.98) of the coarse matches shared, median point distance below 0.05 px.
2. ``mixed_precision``: the same pairs under CUDA fp16 autocast (``MatchConfig.mixed_precision``) against GPU
   fp32; looser tolerance (``--amp_min_shared``, default 0.9; median distance below 0.25 px).
3. ``speed``: pairs/s at 640 and 832 px (longest side; the demo's 4:3 images) for the shipped weights (their own
   F estimates) and for the ``paper`` preset (random weights, so its F is given: the band path a trained model
   runs, ``data["F"]`` as in pipelines/bench_model.py), batch 1 and batches of 2, 4, 8, 16 (stopping at the first
   that runs out of memory or is slower than the one before), fp32 and fp16 autocast; the best batch is reported.
4. ``reconstruct``: ``sem-sfm reconstruct sample_scenes/demo/images OUT/demo --reference_model ... --device cuda
   --with-sift`` in a subprocess: stage times, registered images and AUC@5 from its reconstruct.json.

Without CUDA (``--device cpu``, what tests/test_gpu_check.py runs with ``--quick``) the same code runs with the CPU in
the place of the GPU: the comparison is CPU against CPU (must agree exactly), the speed part is a tiny measurement
at ``--quick`` sizes, mixed precision and the reconstruction are skipped with the reason recorded.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "sample_scenes" / "demo"
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "pipelines"))


def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="folder for gpu_check.json (and the demo reconstruction)")
    ap.add_argument("--device", default="cuda", help="cuda | cuda:N | cpu (cpu: the CPU-only parts, for tests)")
    ap.add_argument("--pairs", type=int, default=6, help="demo pairs compared CUDA vs CPU and fp16 vs fp32")
    ap.add_argument("--sizes", default="640,832", help="longest image sides timed (comma-separated)")
    ap.add_argument("--batches", default="1,2,4,8,16", help="batch sizes tried for pairs/s")
    ap.add_argument("--presets", default="shipped,paper", help="models timed: shipped (weights) and/or paper")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes per measurement (after one warm-up)")
    ap.add_argument("--min_shared", type=float, default=0.98, help="fp32 CUDA vs CPU: least share of coarse matches")
    ap.add_argument("--amp_min_shared", type=float, default=0.90, help="fp16 vs fp32: least share of coarse matches")
    ap.add_argument("--budget_s", type=float, default=510.0, help="stop starting parts after this many seconds")
    ap.add_argument("--no-reconstruct", dest="reconstruct", action="store_false", help="skip the demo reconstruction")
    ap.add_argument("--quick", action="store_true",
                    help="tiny sizes (2 pairs at 160 px, sizes 160, batches 1,2, one repeat): the test suite's run")
    args = ap.parse_args(argv)
    if args.quick:
        args.pairs, args.sizes, args.batches, args.repeats = 2, "160", "1,2", 1
    args.size_list = [int(s) for s in str(args.sizes).split(",") if s]
    args.batch_list = [int(b) for b in str(args.batches).split(",") if b]
    args.preset_list = [p for p in str(args.presets).split(",") if p]
    if args.pairs < 1 or not args.size_list or not args.batch_list or min(args.batch_list) < 1:
        ap.error("--pairs, --sizes and --batches need positive values")
    if any(p not in ("shipped", "paper") for p in args.preset_list):
        ap.error("--presets: shipped and/or paper")
    return args


# ----------------------------------------------------------------------------- inputs


def demo_pairs(n: int) -> list[tuple[str, str]]:
    """``n`` of the demo's 120 exhaustive pairs, spread over the list."""
    names = sorted(p.name for p in (DEMO / "images").glob("*.png"))
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]
    step = max(1, len(pairs) // n)
    return pairs[::step][:n]


def demo_image(name: str, size: int):
    """``(1, 1, h, w)`` float tensor in [0, 1]: the demo image resized (area) to longest side ``size``."""
    import cv2
    import numpy as np
    import torch

    a = cv2.imread(str(DEMO / "images" / name), cv2.IMREAD_GRAYSCALE)
    h, w = a.shape
    if max(h, w) != size:
        s = size / max(h, w)
        interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
        a = cv2.resize(a, (round(w * s), round(h * s)), interpolation=interp)
    return torch.from_numpy(a.astype(np.float32) / 255.0)[None, None]


def load_shipped(device: str):
    from sem_sfm.match import MatchConfig, load_model

    return load_model(MatchConfig(), device)


def load_paper(device: str):
    import torch

    from sem_sfm.model import SEM

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return SEM.from_preset("paper").eval().to(device)


def sync(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def forward(model, im0, im1, device: str, amp: bool = False, F=None) -> dict:
    """One forward (inference mode, autocast fp16 when ``amp`` on CUDA); outputs moved to the CPU."""
    import torch

    data = {"image0": im0.to(device), "image1": im1.to(device)}
    if F is not None:
        data["F"] = F.to(device)
    with torch.inference_mode(), torch.autocast(device.split(":")[0], enabled=amp and device.startswith("cuda")):
        out = model(data)
    return {k: (v.float().cpu() if torch.is_tensor(v) and v.is_floating_point() else v.cpu() if torch.is_tensor(v)
                else v) for k, v in out.items()}


# ----------------------------------------------------------------------------- comparison


def compare(ref: dict, got: dict) -> dict:
    """How far the matches of ``got`` are from those of ``ref`` (one pair each, SEM outputs on the CPU).

    ``shared``: share of ref's coarse matches (cell pairs) that got also returns (1.0 when ref has none and got has
    none); on the shared ones, the largest and median distance of the refined image-1 points (pixels) and the
    largest confidence difference; ``count_ratio``: got's matches / ref's.
    """
    import torch

    rc, gc = ref["matches_coarse"], got["matches_coarse"]
    nr, ng = int(rc.shape[0]), int(gc.shape[0])
    if nr == 0:
        return {"ref_matches": 0, "matches": ng, "shared": 1.0 if ng == 0 else 0.0, "count_ratio": float(ng == 0),
                "max_px": 0.0, "median_px": 0.0, "max_conf_diff": 0.0}
    width = int(max(rc[:, 1:].max(), gc[:, 1:].max() if ng else 0)) + 1
    key_r = (rc[:, 0] * width + rc[:, 1]) * width + rc[:, 2]
    key_g = (gc[:, 0] * width + gc[:, 1]) * width + gc[:, 2] if ng else torch.zeros(0, dtype=torch.long)
    common, ir, ig = _intersect(key_r, key_g)
    out = {"ref_matches": nr, "matches": ng, "shared": len(common) / nr, "count_ratio": ng / nr}
    if len(common):
        d = (ref["keypoints1"][ir] - got["keypoints1"][ig]).norm(dim=1)
        out.update(max_px=float(d.max()), median_px=float(d.median()),
                   max_conf_diff=float((ref["confidence"][ir] - got["confidence"][ig]).abs().max()))
    else:
        out.update(max_px=math.inf, median_px=math.inf, max_conf_diff=math.inf)
    return out


def _intersect(a, b):
    """Common values of two 1-D long tensors of unique values and their positions in each."""
    import torch

    ia = {int(v): i for i, v in enumerate(a.tolist())}
    pairs = [(ia[int(v)], j) for j, v in enumerate(b.tolist()) if int(v) in ia]
    if not pairs:
        z = torch.zeros(0, dtype=torch.long)
        return [], z, z
    i, j = zip(*pairs)
    return list(i), torch.tensor(i), torch.tensor(j)


def agrees(cmps: list[dict], min_shared: float, max_median_px: float) -> bool:
    """Every pair shares at least ``min_shared`` of the coarse matches, median point distance under the bound."""
    return all(c["shared"] >= min_shared and c["median_px"] <= max_median_px and c["count_ratio"] >= min_shared
               for c in cmps)


def summarise(cmps: list[dict]) -> dict:
    return {"pairs": len(cmps), "shared_min": min(c["shared"] for c in cmps),
            "count_ratio_min": min(c["count_ratio"] for c in cmps),
            "max_px": max(c["max_px"] for c in cmps), "median_px_max": max(c["median_px"] for c in cmps),
            "max_conf_diff": max(c["max_conf_diff"] for c in cmps), "per_pair": cmps}


# ----------------------------------------------------------------------------- speed


def pairs_per_second(model, im0, im1, device: str, batch: int, amp: bool, repeats: int, F=None) -> float:
    """Pairs/s of ``model`` on ``batch`` copies of the pair (im0, im1) stacked: median of ``repeats`` after one
    warm-up pass."""
    import torch

    a, b = im0.repeat(batch, 1, 1, 1).to(device), im1.repeat(batch, 1, 1, 1).to(device)
    data = {"image0": a, "image1": b}
    if F is not None:
        data["F"] = F.to(device).expand(batch, 3, 3).contiguous()
    times = []
    with torch.inference_mode(), torch.autocast(device.split(":")[0], enabled=amp and device.startswith("cuda")):
        for r in range(repeats + 1):
            sync(device)
            t0 = time.perf_counter()
            model(data)
            sync(device)
            if r:
                times.append(time.perf_counter() - t0)
    return batch / statistics.median(times)


def speed_table(model, im0, im1, device: str, batches: list[int], amp: bool, repeats: int, F=None,
                deadline: float = math.inf) -> dict:
    """pairs/s at batch 1 and the other batches (stopping at out of memory, a slowdown, or the deadline)."""
    from sem_sfm.safety import is_out_of_memory

    res: dict = {"by_batch": {}}
    prev = 0.0
    for bs in batches:
        if time.time() > deadline:
            res["stopped"] = f"time budget reached before batch {bs}"
            break
        try:
            v = pairs_per_second(model, im0, im1, device, bs, amp, repeats, F)
        except Exception as e:  # noqa: BLE001 - out of memory ends the batch sweep
            if not is_out_of_memory(e):
                raise
            res["stopped"] = f"out of memory at batch {bs}"
            if device.startswith("cuda"):
                import torch

                torch.cuda.empty_cache()
            break
        res["by_batch"][bs] = round(v, 3)
        if v < prev * 0.97:
            res["stopped"] = f"batch {bs} slower than the one before"
            break
        prev = max(prev, v)
    if res["by_batch"]:
        best = max(res["by_batch"], key=res["by_batch"].get)
        res.update(batch1=res["by_batch"].get(1), best_batch=best, best=res["by_batch"][best])
    return res


# ----------------------------------------------------------------------------- main


def main(argv=None) -> int:
    import torch

    args = parse_args(argv)
    t_start = time.time()
    deadline = t_start + args.budget_s
    args.out.mkdir(parents=True, exist_ok=True)
    dev = args.device
    cuda = dev.startswith("cuda")
    report: dict = {"device": dev, "torch": torch.__version__, "host": platform.node(),
                    "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "args": {k: str(v) for k, v in vars(args).items()}}
    out_json = args.out / "gpu_check.json"

    def save():
        report["seconds"] = round(time.time() - t_start, 1)
        out_json.write_text(json.dumps(report, indent=2, default=str) + "\n")

    if cuda and not torch.cuda.is_available():
        report["error"] = "CUDA requested but torch.cuda.is_available() is False: nothing measured"
        save()
        print(report["error"], file=sys.stderr)
        return 2
    if cuda:
        torch.backends.cuda.matmul.allow_tf32 = False  # fp32 means fp32 in the comparison with the CPU
        torch.backends.cudnn.allow_tf32 = False
        report["gpu"] = torch.cuda.get_device_name(torch.device(dev))
        report["gpu_memory_GiB"] = round(torch.cuda.get_device_properties(torch.device(dev)).total_memory / 2**30, 1)
    print(f"# gpu_check on {report.get('gpu', 'CPU (no CUDA: CPU-only parts)')}; torch {torch.__version__}")
    size0 = args.size_list[0] if args.quick else 640
    pairs = demo_pairs(args.pairs)
    imgs = {n: demo_image(n, size0) for p in pairs for n in p}

    # 1. CUDA vs CPU (fp32); CPU reference on one thread (deterministic)
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cpu_model = load_shipped("cpu")
        ref = [forward(cpu_model, imgs[a], imgs[b], "cpu") for a, b in pairs]
    finally:
        torch.set_num_threads(prev_threads)
    if not cuda:
        torch.set_num_threads(1)  # CPU against CPU: the same deterministic path
    model = load_shipped(dev)
    got = [forward(model, imgs[a], imgs[b], dev) for a, b in pairs]
    torch.set_num_threads(prev_threads)
    cmps = [compare(r, g) for r, g in zip(ref, got)]
    tol = (args.min_shared, 0.05) if cuda else (1.0, 1e-5)
    report["cuda_vs_cpu" if cuda else "cpu_vs_cpu"] = {**summarise(cmps), "size": size0, "agrees": agrees(cmps, *tol),
                                                       "tolerance": {"min_shared": tol[0], "max_median_px": tol[1]}}
    print(f"{'CUDA' if cuda else 'CPU'} vs CPU fp32 at {size0} px: agrees {agrees(cmps, *tol)} "
          f"(shared >= {summarise(cmps)['shared_min']:.3f}, max {summarise(cmps)['max_px']:.4f} px)")
    save()

    # 2. mixed precision (CUDA fp16 autocast) vs fp32 on the GPU
    if cuda:
        amp = [forward(model, imgs[a], imgs[b], dev, amp=True) for a, b in pairs]
        cm = [compare(g, h) for g, h in zip(got, amp)]
        report["mixed_precision"] = {**summarise(cm), "agrees": agrees(cm, args.amp_min_shared, 0.25),
                                     "tolerance": {"min_shared": args.amp_min_shared, "max_median_px": 0.25}}
        print(f"fp16 autocast vs fp32: agrees {report['mixed_precision']['agrees']} "
              f"(shared >= {report['mixed_precision']['shared_min']:.3f})")
    else:
        report["mixed_precision"] = {"skipped": "no CUDA (autocast fp16 is CUDA only in sem-sfm match)"}
    save()

    # 3. pairs/s
    from bench_model import synthetic_fundamental

    speed: dict = {}
    models = {"shipped": model}
    for preset in args.preset_list:
        if preset == "paper" and "paper" not in models:
            models["paper"] = load_paper(dev)
        for size in args.size_list:
            a, b = demo_image(pairs[0][0], size), demo_image(pairs[0][1], size)
            F = None
            if preset == "paper":  # random weights: give the band path its F (a trained model finds its own)
                h, w = a.shape[-2:]
                F = torch.tensor(synthetic_fundamental(w, h), dtype=torch.float32)[None]
            for amp in ((False, True) if cuda else (False,)):
                key = f"{preset} {size}px {'fp16' if amp else 'fp32'}"
                if time.time() > deadline:
                    speed[key] = {"skipped": "time budget"}
                    continue
                speed[key] = speed_table(models[preset], a, b, dev, args.batch_list, amp, args.repeats, F, deadline)
                print(f"pairs/s {key}: batch 1 {speed[key].get('batch1')}, best {speed[key].get('best')} "
                      f"at batch {speed[key].get('best_batch')}")
                report["speed"] = speed
                save()
    report["speed"] = speed
    del models
    if cuda:
        torch.cuda.empty_cache()

    # 4. the demo reconstruction end to end on the GPU
    if not cuda:
        report["reconstruct"] = {"skipped": "no CUDA"}
    elif not args.reconstruct:
        report["reconstruct"] = {"skipped": "--no-reconstruct"}
    elif time.time() > deadline - 120:
        report["reconstruct"] = {"skipped": "time budget"}
    else:
        out_dir = args.out / "demo"
        cmd = [sys.executable, "-m", "sem_sfm", "reconstruct", str(DEMO / "images"), str(out_dir), "--reference_model",
               str(DEMO / "gt" / "colmap_text"), "--device", dev, "--with-sift", "--overwrite"]
        t0 = time.time()
        try:
            p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT,
                               timeout=max(60.0, deadline + 60 - time.time()))
            rec = {"returncode": p.returncode, "seconds": round(time.time() - t0, 1), "command": " ".join(cmd),
                   "stdout_tail": p.stdout[-4000:], "stderr_tail": p.stderr[-2000:]}
        except subprocess.TimeoutExpired:
            rec = {"returncode": None, "error": "timed out", "seconds": round(time.time() - t0, 1)}
        summary = out_dir / "reconstruct.json"
        if summary.is_file():
            rec["reconstruct_json"] = json.loads(summary.read_text())
        match_info = out_dir / "matches_raw.json"
        if match_info.is_file():
            mi = json.loads(match_info.read_text())
            rec["match"] = {k: mi.get(k) for k in ("device", "pairs_per_second", "seconds_this_run",
                                                  "mean_matches_this_run", "out_of_memory_fallbacks")}
        report["reconstruct"] = rec
        print(f"demo reconstruction on {dev}: return code {rec.get('returncode')}, {rec['seconds']} s")
    save()
    print(f"wrote {out_json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

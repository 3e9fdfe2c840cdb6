#!/usr/bin/env python
"""Calibrate SEM's early exit (``SEMConfig.exit_confident``) on the rendered **val** split.

    python pipelines/calibrate_early_exit.py --output_path outputs/calibrate_early_exit

A pair whose initial global matching M_0 holds few confident pairs (mutual nearest neighbours with confidence
above ``sigma_h``) shares too little to pass geometric verification, and its epipolar iterations and fine stage
are most of its time. This script measures, per pair, M_0's confident count (the network run with the exit off,
as ``sem-sfm match`` runs it) and the inliers COLMAP's verification finds in the pipeline's final matches:

* *true* pairs: val pairs with co-visibility 0.3-0.8 (those of ``eval_pairs.py --split val``);
* *weak* pairs: val pairs with co-visibility 0.05-0.3 (other seeds' pairs drawn in that range);
* *unrelated* pairs: image 0 of val pair i against image 1 of val pair i + k (different scenes).

The rule, fixed before the measurement: the threshold is half the smallest M_0 count of any pair that passes
verification with ``--min_num_inliers`` (the value ``reconstruct`` verifies SEM's pairs with), rounded down, and
at least ``SEMConfig.min_confident`` (below it the network has no F to iterate with anyway). It prints the
distributions, the chosen threshold, the share of each kind of pair it ends after M_0, and each kind's seconds
per pair (the network's forward, both images encoded) without and with the exit, from the same run; pairs that go
on must keep exactly their matches (checked). Images are rendered at
320x240 and enlarged to ``--size`` (as ``calibrate_verification.py``), never from ``../shared/data``.

It also answers whether a stricter exit could pay (session 18): per pair it records the inliers of the fundamental
matrix that iteration 1 fits to M_0's confident pairs (``num_inliers`` at t = 0, available at the same point of the
forward pass) and how many of the final matches lie within 4 px of the ground-truth geometry (symmetric epipolar
distance, ``sem_sfm.geometry.epipolar_distances``, as the mapper's re-check of verified pairs measures it). A *sound*
pair passes verification with at least ``--min_num_inliers`` matches that are right by the ground truth. The table's
last columns give the smallest M_0 count and F-inlier count of a sound pair: an exit above those ends pairs that
would have given right geometry.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """``K`` of an image resized ``sx`` times in x and ``sy`` in y (pixel-centre origin: x' = (x + 0.5) sx - 0.5)."""
    K = np.asarray(K, np.float64).copy()
    s = np.array([sx, sy])
    K[:2, :3] *= s[:, None]
    K[:2, 2] += 0.5 * s - 0.5
    return K


def fundamental_of(K0: np.ndarray, K1: np.ndarray, T_0to1: np.ndarray) -> np.ndarray:
    """The fundamental matrix ``x1^T F x0 = 0`` (pixels) of cameras ``K0``, ``K1`` and the pose ``T_0to1`` (4x4)."""
    from sem_sfm.geometry import skew

    E = skew(T_0to1[:3, 3]) @ T_0to1[:3, :3]
    return np.linalg.inv(K1).T @ E @ np.linalg.inv(K0)


def is_sound(row: dict, min_num_inliers: int) -> bool:
    """Passes verification, and with enough matches that are right by the ground truth."""
    return row["inliers"] >= min_num_inliers and row["correct"] >= min_num_inliers


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default="sem_sfm/weights/default.pt")
    ap.add_argument("--true_pairs", type=int, default=32)
    ap.add_argument("--weak_pairs", type=int, default=24)
    ap.add_argument("--unrelated_pairs", type=int, default=32)
    ap.add_argument("--size", type=int, nargs=2, default=[640, 480], metavar=("W", "H"))
    ap.add_argument("--min_num_inliers", type=int, default=50, help="verification threshold (reconstruct's default)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("outputs/render_cache_val"))
    ap.add_argument("--output_path", type=Path, default=None, help="write results.json here")
    args = ap.parse_args(argv)

    import torch
    from tqdm import tqdm

    from calibrate_verification import verified_inliers
    from eval_pairs import _grey
    from sem_sfm.config import replace
    from sem_sfm.geometry import epipolar_distances
    from sem_sfm.images import resize_gray
    from sem_sfm.match import MatchConfig, filter_matches, load_model
    from sem_sfm.training.datasets import RenderedPairs

    torch.set_num_threads(args.threads)
    size = tuple(args.size)
    conf = replace(MatchConfig(), checkpoint=args.checkpoint, resize_max=max(size), exit_confident=0)
    model = load_model(conf, "cpu")

    def views(overlap, n, offset):
        ds = RenderedPairs("val", n, (320, 240), overlap, None, cache_dir=args.cache, seed_offset=offset)
        out = []
        for k in range(n):
            s = ds[k]
            ims = [(s[f"image{i}"][0].numpy() * 255).round().astype(np.uint8) for i in (0, 1)]
            # (the renders are resized to `size` as they are, so each axis has its own factor)
            Ks = [scale_intrinsics(s[f"K{i}"].numpy(), size[0] / 320.0, size[1] / 240.0) for i in (0, 1)]
            F = fundamental_of(*Ks, s["T_0to1"].numpy())
            out.append((s["pair_id"], *[resize_gray(_grey(im), size) for im in ims], F))
        return out

    true = views((0.3, 0.8), args.true_pairs, 0)
    weak = views((0.05, 0.3), args.weak_pairs, 200)
    jobs = [("true", pid, a, b, F) for pid, a, b, F in true] + [("weak", pid, a, b, F) for pid, a, b, F in weak]
    n = len(true)
    for k in range(args.unrelated_pairs):
        i, off = k % n, 1 + k // n
        jobs.append(("unrelated", f"{true[i][0]}/0-{true[(i + off) % n][0]}/1", true[i][1], true[(i + off) % n][2],
                     None))

    rows = []
    tensors, kept = [], []  # inputs, and the raw matches without the exit
    for kind, pid, a, b, F in tqdm(jobs, desc="pairs, exit off"):
        t0, t1 = (torch.from_numpy(x.astype(np.float32) / 255.0)[None, None] for x in (a, b))
        tensors.append((t0, t1))
        start = time.perf_counter()
        with torch.inference_mode():
            out = model({"image0": t0, "image1": t1})
        seconds = time.perf_counter() - start
        k0, k1 = out["keypoints0"].numpy(), out["keypoints1"].numpy()
        keep = filter_matches(a, b, k0, k1, out["confidence"].numpy(), out["fine_std"].numpy(), conf)
        kp0, kp1 = k0[keep].astype(np.float64), k1[keep].astype(np.float64)  # the images are the originals
        correct = 0 if F is None or not len(kp0) else int((epipolar_distances(F, kp0, kp1) < 4.0).sum())
        rows.append({"kind": kind, "pair": pid, "m0_confident": int(out["num_confident"][0, 0]),
                     "m0_inliers": int(out["num_inliers"][0, 0]), "matches": int(keep.sum()),
                     "inliers": verified_inliers(kp0, kp1, size), "correct": correct, "seconds_exit_off": seconds})
        kept.append((k0, k1))

    verified = [r for r in rows if r["inliers"] >= args.min_num_inliers]
    floor = model.conf.min_confident
    smallest = min((r["m0_confident"] for r in verified), default=2 * floor)
    threshold = max(floor, smallest // 2)
    # the same pairs again with the chosen threshold: time per pair, and the pairs that go on keep their matches
    model.conf = replace(model.conf, exit_confident=threshold)

    def same_matches(a, b) -> bool:
        """The same matches up to float rounding: with several threads SEM's block sums are taken in a varying
        order (differences of ~1e-4 px), which can move a match across a threshold; so: at least 99 % of the
        image-0 cells in common, and their image-1 points within 0.01 px."""
        ia = {tuple(p): i for i, p in enumerate(a[0].tolist())}
        common = [(ia[tuple(p)], j) for j, p in enumerate(b[0].tolist()) if tuple(p) in ia]
        if len(common) < 0.99 * max(len(a[0]), len(b[0])):
            return False
        if not common:
            return True
        i, j = np.array(common).T
        return bool(np.abs(a[1][i] - b[1][j]).max() <= 0.01)

    for r, (t0, t1), (k0, k1) in zip(tqdm(rows, desc=f"pairs, exit_confident {threshold}"), tensors, kept):
        start = time.perf_counter()
        with torch.inference_mode():
            out = model({"image0": t0, "image1": t1})
        r["seconds_exit_on"] = time.perf_counter() - start
        r["ended"] = bool(out["early_exit"][0])
        r["same_matches"] = r["ended"] or same_matches((k0, k1), (out["keypoints0"].numpy(), out["keypoints1"].numpy()))
    print(f"M_0 confident pairs (capped at max_fundamental_points = {model.conf.max_fundamental_points}) and "
          f"verification (>= {args.min_num_inliers} inliers), {args.checkpoint}:")
    print(f"{'kind':10s} {'pairs':>5s} {'verified':>8s} {'M_0 min':>7s} {'median':>6s} {'M_0 min of verified':>19s} "
          f"{'ended at threshold':>18s} {'ended & verified':>16s} {'s/pair exit off':>15s} {'on':>6s} "
          f"{'sound':>5s} {'M_0 min of sound':>16s} {'F-inliers min of sound':>22s}")
    table = {}
    for kind in ("true", "weak", "unrelated"):
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            continue
        c = np.array([r["m0_confident"] for r in rs])
        ver = np.array([r["inliers"] >= args.min_num_inliers for r in rs])
        ended = np.array([r["ended"] for r in rs])
        sound = np.array([is_sound(r, args.min_num_inliers) for r in rs])
        inl = np.array([r["m0_inliers"] for r in rs])
        table[kind] = {"pairs": len(rs), "verified": int(ver.sum()), "m0_min": int(c.min()),
                       "m0_median": float(np.median(c)),
                       "m0_min_verified": int(c[ver].min()) if ver.any() else None,
                       "ended": int(ended.sum()), "ended_and_verified": int((ended & ver).sum()),
                       "seconds_per_pair_exit_off": float(np.mean([r["seconds_exit_off"] for r in rs])),
                       "seconds_per_pair_exit_on": float(np.mean([r["seconds_exit_on"] for r in rs])),
                       "sound": int(sound.sum()),
                       "m0_min_sound": int(c[sound].min()) if sound.any() else None,
                       "m0_inliers_min_sound": int(inl[sound].min()) if sound.any() else None}
        tv = table[kind]
        print(f"{kind:10s} {tv['pairs']:5d} {tv['verified']:8d} {tv['m0_min']:7d} {tv['m0_median']:6.0f} "
              f"{str(tv['m0_min_verified']):>19s} {tv['ended']:18d} {tv['ended_and_verified']:16d} "
              f"{tv['seconds_per_pair_exit_off']:15.2f} {tv['seconds_per_pair_exit_on']:6.2f} {tv['sound']:5d} "
              f"{str(tv['m0_min_sound']):>16s} {str(tv['m0_inliers_min_sound']):>22s}")
    sound = [r for r in rows if is_sound(r, args.min_num_inliers)]
    if sound:
        worst = min(sound, key=lambda r: r["m0_inliers"])
        print(f"sound pairs (verified with >= {args.min_num_inliers} matches right by the ground truth): {len(sound)}; "
              f"the smallest F-inlier count of M_0 among them is {worst['m0_inliers']} ({worst['pair']}: "
              f"{worst['m0_confident']} confident, {worst['correct']} right matches): an exit on F-inliers above "
              f"{worst['m0_inliers']} would end a pair that gives right geometry")
    changed = [r["pair"] for r in rows if not r["same_matches"]]
    print(f"pairs that went on with other matches than without the exit: {len(changed)} {changed[:4]}")
    print(f"smallest M_0 count of a verified pair: {smallest}; threshold (half of it, at least min_confident "
          f"{floor}): exit_confident = {threshold}")
    if args.output_path:
        args.output_path.mkdir(parents=True, exist_ok=True)
        (args.output_path / "results.json").write_text(json.dumps(
            {"args": {k: str(v) for k, v in vars(args).items()}, "threshold": threshold, "table": table,
             "pairs": rows}, indent=1))
    return 1 if changed else 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python
"""Choose the snap radius of ``--features sem+sift`` (:class:`sem_sfm.hybrid.HybridConfig.snap_radius`) on
rendered **val** pairs with exact ground truth.

    python pipelines/choose_snap_radius.py --num_pairs 24 --output_path outputs/snap_radius

For each val pair (``sem_sfm.scenes.sample_pair`` with seeds of ``split_seeds("val", n)``, 640x480, overlap
0.3-0.8): SEM's matches as ``sem-sfm match`` makes them (the shipped weights, ``MatchConfig`` defaults), and
COLMAP's SIFT keypoints as the SIFT baseline extracts them (``pycolmap.extract_features`` on the two images,
the baseline's ``SiftConfig``, keypoints read back with :func:`sem_sfm.hybrid.read_sift_features`). A match's
error is its transfer error against the truth: ``|p1 - T(p0)|`` with ``T`` the rendered depth + poses
(:func:`sem_sfm.scenes.correspond`, occlusion aware; matches whose ``p0`` has no valid truth are left out).

For every radius, tolerance and snap rule (``both``: :func:`sem_sfm.hybrid.snap_pair`, a match snaps when both
ends have a SIFT keypoint within the radius and, with a tolerance, the two keypoints are displaced alike from the
ends; ``each``: every end that has one snaps), it reports the share of SEM matches snapped, the median error and
the shares within 0.5 / 1 px of the snapped matches before and after snapping, and the share of all SEM matches
within 1 px of the truth after snapping (snapped ones at their new positions, the others as they are). The
choice: among the ``both`` settings whose snapped matches are at least as close to the truth after snapping
(median and both shares), the one with the most SEM matches within 1 px (to 0.1 %; ties: smaller radius).
``--width 1280 --scale_with_matcher`` renders larger views (SEM still matches at 640 px) and also evaluates
radius and tolerance multiplied by SEM's downscale factor (``HybridConfig.scale_with_matcher``).
Prints a table and writes ``results.json``; per-pair matches are cached in ``--output_path/pairs``.

Measured (shipped weights): 24 pairs at 640 px chose tolerance 1 px, radius 4 px (16.5 % of SEM's matches
snapped, their median error 0.55 -> 0.42 px); 16 pairs at 1280 px: scaled (8 px, 2 px) snaps 23.7 % (1.02 ->
0.50 px, 40.2 % of all within 1 px), unscaled (4 px, 1 px) 7.3 % (36.6 %).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RADII = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0)
TOLERANCES = (None, 0.5, 1.0, 1.5)


def sift_keypoints(img0, img1):
    """SIFT keypoints of two images as the SIFT baseline extracts them (pixel-centre origin)."""
    import cv2
    import pycolmap

    from sem_sfm.hybrid import read_sift_features
    from sem_sfm.sift import SiftConfig, _extraction_options

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        (d / "im").mkdir()
        for k, im in enumerate((img0, img1)):
            cv2.imwrite(str(d / "im" / f"{k}.png"), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
        opts = _extraction_options(SiftConfig())
        opts.num_threads = 1
        pycolmap.extract_features(str(d / "db.db"), str(d / "im"), camera_mode=pycolmap.CameraMode.SINGLE,
                                  extraction_options=opts, device=pycolmap.Device.cpu)
        kps, _ = read_sift_features(d / "db.db")
    return kps["0.png"], kps["1.png"]


def load_pair(seed: int, cache: Path, matcher, size=(640, 480)):
    from sem_sfm.scenes import sample_pair

    f = cache / f"{seed}.npz"
    if f.is_file():
        return dict(np.load(f))
    p = sample_pair(seed, size=size, overlap=(0.3, 0.8))
    import cv2

    kp0, kp1, sc = matcher(*(cv2.cvtColor(p[k], cv2.COLOR_RGB2GRAY) for k in ("image0", "image1")))
    s0, s1 = sift_keypoints(p["image0"], p["image1"])
    d = {"kp0": kp0, "kp1": kp1, "scores": sc, "sift0": s0, "sift1": s1, "depth0": p["depth0"],
         "depth1": p["depth1"], "K0": p["K0"], "K1": p["K1"], "T": p["T_0to1"]}
    np.savez_compressed(f, **d)
    return d


def transfer_error(d, p0, p1):
    from sem_sfm.scenes import correspond

    q1, ok = correspond(p0, d["depth0"], d["depth1"], d["K0"], d["K1"], d["T"])
    e = np.full(len(p0), np.nan)
    e[ok] = np.linalg.norm(p1[ok] - q1[ok], axis=1)
    return e


def evaluate(pairs, radii=RADII, tolerances=TOLERANCES):
    """One row per (rule, tolerance, radius): ``both`` is :func:`sem_sfm.hybrid.snap_pair` (tolerance None =
    no displacement check), ``each`` snaps every end that has a SIFT keypoint within the radius."""
    from sem_sfm.hybrid import sift_locations, snap_endpoints, snap_pair

    rows = []
    for rule, tol in [("both", t) for t in tolerances] + [("each", None)]:
        for r in radii:
            before_s, after_s, all_after, n_all, n_snap = [], [], [], 0, 0
            for d in pairs:
                kp0, kp1 = d["kp0"].astype(np.float64), d["kp1"].astype(np.float64)
                e0 = transfer_error(d, kp0, kp1)
                c0, c1 = sift_locations(d["sift0"], 0.01), sift_locations(d["sift1"], 0.01)
                if rule == "both":
                    i0, i1, sn = snap_pair(kp0, kp1, d["sift0"], d["sift1"], r, tol, c0, c1)
                    sn0 = sn1 = sn
                else:
                    i0 = snap_endpoints(kp0, d["sift0"], r, c0)
                    i1 = snap_endpoints(kp1, d["sift1"], r, c1)
                    sn0, sn1 = i0 >= 0, i1 >= 0
                p0 = np.where(sn0[:, None], d["sift0"][np.maximum(i0, 0)], kp0)
                p1 = np.where(sn1[:, None], d["sift1"][np.maximum(i1, 0)], kp1)
                e1 = transfer_error(d, p0, p1)
                snapped = sn0 | sn1
                ok = np.isfinite(e0) & np.isfinite(e1)
                before_s.append(e0[ok & snapped])
                after_s.append(e1[ok & snapped])
                all_after.append(e1[ok])
                n_all += int(ok.sum())
                n_snap += int((ok & snapped).sum())
            b, a, al = (np.concatenate(x) for x in (before_s, after_s, all_after))

            def share(x, t):
                return float((x <= t).mean()) if len(x) else None

            rows.append({"rule": rule, "tolerance": tol, "radius": r, "snapped_share": n_snap / max(n_all, 1),
                         "median_before": float(np.median(b)) if len(b) else None,
                         "median_after": float(np.median(a)) if len(a) else None,
                         "within05_snapped_before": share(b, 0.5), "within05_snapped_after": share(a, 0.5),
                         "within1_snapped_before": share(b, 1.0), "within1_snapped_after": share(a, 1.0),
                         "within1_all_after": share(al, 1.0), "matches": n_all})
    return rows


def at_least_as_close(r) -> bool:
    """The snapped matches are at least as close to the truth after snapping: median, and shares within 0.5 and
    1 px."""
    if r["median_after"] is None:
        return False
    return (r["median_after"] <= r["median_before"] and r["within05_snapped_after"] >= r["within05_snapped_before"]
            and r["within1_snapped_after"] >= r["within1_snapped_before"])


def baseline_row(pairs):
    e = np.concatenate([transfer_error(d, d["kp0"].astype(np.float64), d["kp1"].astype(np.float64)) for d in pairs])
    e = e[np.isfinite(e)]
    return {"median": float(np.median(e)), "within1": float((e <= 1).mean()), "matches": int(len(e))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num_pairs", type=int, default=24)
    ap.add_argument("--output_path", type=Path, default=Path("outputs/snap_radius"))
    ap.add_argument("--checkpoint", default=None, help="SEM weights (default: the shipped ones)")
    ap.add_argument("--num_threads", type=int, default=0)
    ap.add_argument("--width", type=int, default=640, help="rendered width (height 3/4 of it); SEM matches at "
                    "MatchConfig.resize_max (640) px, so a larger width measures images SEM downscales")
    ap.add_argument("--scale_with_matcher", action="store_true",
                    help="also evaluate radius and tolerance multiplied by the SEM downscale factor (width / 640)")
    args = ap.parse_args(argv)
    from sem_sfm.scenes import split_of, split_seeds

    seeds = split_seeds("val", args.num_pairs)
    assert all(split_of(s) == "val" for s in seeds)
    cache = args.output_path / "pairs"
    cache.mkdir(parents=True, exist_ok=True)
    matcher = None
    if any(not (cache / f"{s}.npz").is_file() for s in seeds):
        import torch

        from sem_sfm.match import MatchConfig, find_default_checkpoint
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        from eval_pairs import SEMMatcher

        if args.num_threads:
            torch.set_num_threads(args.num_threads)
        matcher = SEMMatcher(args.checkpoint or str(find_default_checkpoint()), MatchConfig())
    pairs = []
    for k, s in enumerate(seeds):
        pairs.append(load_pair(s, cache, matcher, (args.width, args.width * 3 // 4)))
        print(f"pair {k + 1}/{len(seeds)} (seed {s}): {len(pairs[-1]['kp0'])} SEM matches, "
              f"{len(pairs[-1]['sift0'])}/{len(pairs[-1]['sift1'])} SIFT keypoints", flush=True)
    base = baseline_row(pairs)
    factor = args.width / 640.0
    rows = evaluate(pairs)
    if args.scale_with_matcher and factor != 1.0:
        scaled = evaluate(pairs, tuple(r * factor for r in RADII), tuple(t if t is None else t * factor
                                                                          for t in TOLERANCES))
        for r in scaled:
            r["scaled_by"] = factor
        rows += [r for r in scaled if r["rule"] == "both"]
    print(f"\nSEM unsnapped: {base['matches']} matches with truth, median error {base['median']:.2f} px, "
          f"{100 * base['within1']:.1f} % within 1 px\n")
    print("rule tol    radius  snapped%  median before/after  <=0.5px before/after  <=1px before/after  "
          "<=1px all after  closer")
    for r in rows:
        tol = ("-" if r["tolerance"] is None else f"{r['tolerance']:.1f}") + ("*" if r.get("scaled_by") else "")
        nan = float("nan")
        print(f"{r['rule']:<4} {tol:<5} {r['radius']:>6.1f}  {100 * r['snapped_share']:>7.1f}  "
              f"{r['median_before'] or nan:>8.2f} / {r['median_after'] or nan:<8.2f}  "
              f"{100 * (r['within05_snapped_before'] or 0):>8.1f} / {100 * (r['within05_snapped_after'] or 0):<8.1f}  "
              f"{100 * (r['within1_snapped_before'] or 0):>7.1f} / {100 * (r['within1_snapped_after'] or 0):<8.1f}  "
              f"{100 * (r['within1_all_after'] or 0):>8.1f}        {'yes' if at_least_as_close(r) else 'no'}")
    # the criterion: among settings whose snapped matches are at least as close to the truth, the most SEM
    # matches within 1 px after snapping (to 0.1 %); ties to the smaller radius (ends moved less far), then to
    # the larger snapped share
    cands = [r for r in rows if r["rule"] == "both" and at_least_as_close(r)]
    best = max(cands, key=lambda r: (round(r["within1_all_after"], 3), -r["radius"], r["snapped_share"]))
    if any(r.get("scaled_by") for r in rows):
        print("(* radius and tolerance multiplied by the SEM downscale factor)")
    print(f"\nchosen: rule both, tolerance {best['tolerance']}, radius {best['radius']} "
          f"({100 * best['snapped_share']:.1f} % of SEM's matches snapped, median error of those "
          f"{best['median_before']:.2f} -> {best['median_after']:.2f} px)")
    (args.output_path / "results.json").write_text(json.dumps({"seeds": seeds, "unsnapped": base, "rows": rows,
                                                               "chosen": best}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

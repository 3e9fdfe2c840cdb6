#!/usr/bin/env python
"""Pairwise accuracy of SEM against COLMAP SIFT, measured in one run on the same pairs.

    python pipelines/eval_pairs.py --checkpoint sem_sfm/weights/default.pt --output_path outputs/eval

Sets (each skipped cleanly when its data is absent):

* ``rendered``: held-out rendered pairs from the scene generator's **test** split (seeds 10,000 ..; never used
  for training, nor for model selection, which uses the val split), rendered at ``--rendered_size``;
  reported for all pairs and for the texture-poor half (pairs whose mean image-gradient magnitude is
  below the median of the set);
* ``temple`` / ``fountain``: ``../shared/data/middlebury_templeSparseRing`` and ``strecha_fountain_p11``,
  every pair of ground-truth views whose optical axes are at most ``--max_view_angle`` degrees apart
  ("enough overlap"; the GT models carry no 3-D points to measure co-visibility);
* ``graffiti``: ``../shared/data/oxford_graffiti``, pairs 1-2 .. 1-6 with their homographies;
* ``sacre``: ``../shared/data/hloc_sacre_coeur``, internet photos without ground truth: all 45 pairs, scored
  against COLMAP SIFT's 10/10 reconstruction of them (a camera per image) as **pseudo** ground truth
  (:func:`sacre_pseudo_gt`; it favours SIFT, and the table says so).

On the real sets (all but ``rendered``) each SEM checkpoint is reported without and with the rotation search
(``NAME+rot``), beside SIFT, unless ``--rotation_search as-given``.

Protocols (``shared/design/evaluation.md``): relative pose by essential-matrix RANSAC, threshold 0.5 px over
the mean focal length, confidence 0.99999, error max(angle R, angle t), AUC@5/10/20 degrees; homography with
at most 1000 matches, RANSAC 3 px, mean corner error, AUC@3/5/10 px, images resized to shorter side 480.

SIFT: pycolmap's SIFT (COLMAP defaults, at most ``--sift_max_size`` px per side as COLMAP's extractor),
matched by mutual nearest neighbour with Lowe's ratio test 0.8 (COLMAP's max_ratio), then the same RANSAC.
SEM: the checkpoint run as ``sem-sfm match`` runs it (``sem_sfm.match.MatchConfig``: ``--resize`` px longest side,
smaller images enlarged unless ``--no-upsample``, the pipeline's match filters), matches mapped back to original
pixels; ``LABEL=PATH@field=value`` overrides a MatchConfig or SEMConfig field for one checkpoint
(``@min_cell_std=0,min_confidence=0,max_fine_std=0`` = raw SEM output).
Pose AUCs are over ``--ransac_reps`` RANSAC runs per pair, the matches shuffled for each run (both matchers).
Prints one table and writes ``results.json`` (per pair errors, match counts, timings).
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import itertools
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SACRE_LABEL = "sacre (pseudo-GT: SIFT's model)"


# ------------------------------------------------------------------------------------------ matchers
class SEMMatcher:
    """SEM as the pipeline runs it (``sem-sfm match``): the same resizing, rotation search and match filters,
    taken from :class:`sem_sfm.match.MatchConfig` (``match``); coordinates come back in original pixels."""

    is_sem = True

    def __init__(self, checkpoint: str, match, device: str = "cpu", name: str = "SEM",
                 overrides: dict | None = None):
        import torch

        from sem_sfm.config import replace
        from sem_sfm.match import apply_inference_settings
        from sem_sfm.model import SEM
        from sem_sfm.model.config import _validate

        self.name = name
        self.model = SEM.from_checkpoint(checkpoint).float().eval().to(device)
        apply_inference_settings(self.model, match, checkpoint)  # as sem-sfm match runs it (iterations, early exit)
        if overrides:  # inference-time fields only (e.g. coarse_threshold); strict: unknown fields raise
            self.model.conf = _validate(replace(self.model.conf, **overrides))
        self.match, self.device, self.torch = match, device, torch

    def __call__(self, img0: np.ndarray, img1: np.ndarray, short_side: int | None = None):
        from sem_sfm.images import resize_gray, resized_size
        from sem_sfm.match import filter_matches, forward_best_rotation, to_original

        torch, mc = self.torch, self.match
        ims, sizes = [], []
        for im in (img0, img1):
            h, w = im.shape[:2]
            if short_side:
                s = short_side / min(h, w)
                rw, rh = int(round(w * s)), int(round(h * s))
            else:
                rw, rh = resized_size(w, h, mc.resize_max, mc.upsample)
            g = resize_gray(im, (rw, rh))
            ims.append(torch.from_numpy(g.astype(np.float32) / 255.0)[None, None].to(self.device))
            sizes.append(((rw, rh), (w, h)))

        def forward(a, b):
            with torch.inference_mode():
                return self.model({"image0": a, "image1": b})

        out = (forward_best_rotation(forward, ims[0], ims[1], search_size=mc.rotation_search_size)[0]
               if mc.rotation_search else forward(ims[0], ims[1]))
        k0 = out["keypoints0"].float().cpu().numpy()
        k1 = out["keypoints1"].float().cpu().numpy()
        c = out["confidence"].float().cpu().numpy()
        keep = filter_matches(ims[0][0, 0].cpu().numpy(), ims[1][0, 0].cpu().numpy(), k0, k1, c,
                              out["fine_std"].float().cpu().numpy(), mc)
        kp0 = to_original(k0[keep], *sizes[0])
        kp1 = to_original(k1[keep], *sizes[1])
        return kp0.astype(np.float64), kp1.astype(np.float64), c[keep]


class SIFTMatcher:
    name = "SIFT"
    is_sem = False

    def __init__(self, max_size: int = 1600, ratio: float = 0.8):
        import pycolmap

        self.pycolmap, self.max_size, self.ratio = pycolmap, max_size, ratio
        self.sift = pycolmap.Sift()
        self._cache: dict = {}

    def features(self, img: np.ndarray):
        # the pair sets reuse loaded images: key on the content (a memory address would be reused by numpy for
        # a later image once the earlier one is freed, and serve it the wrong features)
        key = (hashlib.sha1(np.ascontiguousarray(img).tobytes()).hexdigest(), img.shape)
        if key not in self._cache:
            if len(self._cache) > 32:
                self._cache.clear()
            self._cache[key] = self._features(img)
        return self._cache[key]

    def _features(self, img: np.ndarray):
        import cv2

        h, w = img.shape[:2]
        s = min(1.0, self.max_size / max(h, w))
        g = cv2.resize(img, (int(round(w * s)), int(round(h * s))), interpolation=cv2.INTER_AREA) if s < 1 else img
        kp, desc = self.sift.extract(np.ascontiguousarray(g))
        # COLMAP keypoints have the pixel-corner origin: pixel-centre = corner - 0.5; back to original size
        xy = (kp[:, :2].astype(np.float64)) / s - 0.5
        d = desc.astype(np.float32)
        d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
        return xy, d

    def __call__(self, img0, img1, **_):
        xy0, d0 = self.features(img0)
        xy1, d1 = self.features(img1)
        if len(xy0) < 2 or len(xy1) < 2:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0)
        sim = d0 @ d1.T
        dist = np.sqrt(np.clip(2 - 2 * sim, 0, None))
        nn12 = np.argsort(dist, axis=1)[:, :2]
        best = dist[np.arange(len(d0)), nn12[:, 0]]
        second = dist[np.arange(len(d0)), nn12[:, 1]]
        nn21 = dist.argmin(0)
        keep = (best < self.ratio * second) & (nn21[nn12[:, 0]] == np.arange(len(d0)))
        i = np.nonzero(keep)[0]
        j = nn12[i, 0]
        return xy0[i], xy1[j], 1.0 - best[i]


def parse_overrides(text: str) -> tuple[dict, dict]:
    """``"coarse_threshold=0.05,min_confidence=0.1"`` -> (SEMConfig overrides, MatchConfig overrides), typed by
    the fields' defaults: fields of :class:`sem_sfm.match.MatchConfig` (the pipeline: ``resize_max``,
    ``upsample``, ``min_confidence``, ``max_fine_std``, ``min_cell_std``, ``rotation_search``) go to the second
    dict, fields of the network's SEMConfig to the first; an unknown field raises."""
    from sem_sfm.config import ConfigError
    from sem_sfm.match import MatchConfig
    from sem_sfm.model.config import SEMConfig

    model, match = {}, {}
    for item in filter(None, text.split(",")):
        key, _, val = item.partition("=")
        if key in MatchConfig.__dataclass_fields__:
            dest, default = match, getattr(MatchConfig, key)
        elif key in SEMConfig.__dataclass_fields__:
            dest, default = model, getattr(SEMConfig, key)
        else:
            raise ConfigError(f"unknown SEMConfig/MatchConfig field {key!r} in checkpoint override {item!r}")
        if isinstance(default, bool):
            if val.lower() not in ("1", "0", "true", "false"):
                raise ConfigError(f"{key} takes true/false, got {val!r}")
            dest[key] = val.lower() in ("1", "true")
        else:
            dest[key] = type(default)(val) if isinstance(default, (int, float, str)) else val
    return model, match


# ------------------------------------------------------------------------------------------ pair sets
def _grey(img):
    import cv2

    return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img


def rendered_pairs(n: int, size, cache_dir: Path | None, split: str = "test", roll_deg: float = 0.0):
    """Held-out pairs of ``split`` ("test", or "val" for model selection): (id, img0, img1, K0, K1, T_0to1,
    texture score). ``roll_deg`` > 0: every view 1 rolled by U(-roll_deg, roll_deg) degrees about its axis
    (the same seeds, other pairs)."""
    from sem_sfm.scenes.sampler import SamplerConfig
    from sem_sfm.training.datasets import RenderedPairs

    sampler = SamplerConfig(roll_deg=roll_deg, roll_share=1.0) if roll_deg > 0 else None
    ds = RenderedPairs(split, n, size, (0.3, 0.8), None, cache_dir=cache_dir, sampler=sampler)
    for k in range(n):
        s = ds[k]
        i0 = (s["image0"][0].numpy() * 255).round().astype(np.uint8)
        i1 = (s["image1"][0].numpy() * 255).round().astype(np.uint8)
        yield s["pair_id"], i0, i1, s["K0"].numpy(), s["K1"].numpy(), s["T_0to1"].numpy(), texture_score(i0, i1)


def texture_score(*imgs) -> float:
    """Mean Sobel gradient magnitude (grey levels per pixel) over the images."""
    import cv2

    v = []
    for im in imgs:
        f = im.astype(np.float32)
        gx = cv2.Sobel(f, cv2.CV_32F, 1, 0, ksize=3) / 8
        gy = cv2.Sobel(f, cv2.CV_32F, 0, 1, ksize=3) / 8
        v.append(float(np.sqrt(gx**2 + gy**2).mean()))
    return float(np.mean(v))


def gt_pairs(scene: Path, max_view_angle: float):
    """Pairs of a GT COLMAP text model with optical axes <= max_view_angle degrees apart."""
    import cv2
    import pycolmap

    rec = pycolmap.Reconstruction(str(scene / "gt" / "colmap_text"))
    views = {}
    for im in rec.images.values():
        T = im.cam_from_world()
        R = np.asarray(T.rotation.matrix(), np.float64)
        t = np.asarray(T.translation, np.float64).reshape(3)
        views[im.name] = (R, t, pinhole_view(rec.cameras[im.camera_id])[0])  # (the GT cameras are pinholes)
    names = sorted(views)
    cache = {}

    def load(n):
        if n not in cache:
            img = cv2.imread(str(scene / "images" / n), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise FileNotFoundError(scene / "images" / n)
            cache[n] = img
        return cache[n]

    for a, b in itertools.combinations(names, 2):
        Ra, ta, Ka = views[a]
        Rb, tb, Kb = views[b]
        ang = math.degrees(math.acos(np.clip(Ra[2] @ Rb[2], -1, 1)))
        if ang > max_view_angle:
            continue
        R = Rb @ Ra.T
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = tb - R @ ta
        yield f"{a}-{b}", load(a), load(b), Ka, Kb, T, None


def sacre_pseudo_gt(scene: Path, cache: Path):
    """The Sacre Coeur set's pseudo ground truth: COLMAP SIFT's reconstruction of its images with a camera per
    image (:func:`sem_sfm.sift.run_sift`, COLMAP's defaults otherwise), made once into ``cache`` and reused.
    Internet photos have no ground truth; SIFT's model of them is what is measured against, so SIFT is
    scored against its own reconstruction here (a bias in its favour, printed with the table). Raises when
    SIFT does not register every image (the pairs would not be fixed)."""
    import pycolmap

    from sem_sfm.config import replace
    from sem_sfm.sift import SiftConfig, run_sift

    conf = replace(SiftConfig(), camera_mode="PER_IMAGE")
    model = run_sift(scene / "images", cache, conf=conf)
    rec = pycolmap.Reconstruction(str(model))
    names = sorted(p.name for p in (scene / "images").iterdir() if p.is_file())
    got = {im.name for im in rec.images.values()}
    if set(names) - got:
        raise SystemExit(f"sacre: SIFT's pseudo ground truth in {model} misses {sorted(set(names) - got)}; "
                         f"delete {cache} to rebuild it")
    return rec


def pinhole_view(cam):
    """A COLMAP camera (any model) as a distortion-free pinhole: ``(K (3, 3), undistort)``, ``K`` in the
    pixel-centre convention (COLMAP's principal point is in corner-origin pixels) and ``undistort(kp (N, 2))``
    moving pixel-centre keypoints of the camera's image to where the pinhole ``K`` sees the same rays."""
    K = np.asarray(cam.calibration_matrix(), np.float64).copy()

    def undistort(kp):
        kp = np.asarray(kp, np.float64).reshape(-1, 2)
        if len(kp) == 0:
            return kp
        xy = np.asarray(cam.cam_from_img(kp + 0.5), np.float64)  # normalised image coordinates
        return xy @ K[:2, :2].T + K[:2, 2] - 0.5

    Kc = K.copy()
    Kc[:2, 2] -= 0.5
    return Kc, undistort


def sacre_pairs(scene: Path, cache: Path):
    """Every pair of the 10 Sacre Coeur photos (a fixed list: 45 pairs), with the relative poses and
    intrinsics of SIFT's pseudo ground truth (:func:`sacre_pseudo_gt`). The model's cameras have radial
    distortion: each pair carries functions that move both matchers' keypoints (original pixels, pixel-centre
    convention) to the distortion-free pinhole image of K, where the pose is estimated."""
    import cv2

    rec = sacre_pseudo_gt(scene, cache)
    views = {}
    for im in rec.images.values():
        T = im.cam_from_world()
        views[im.name] = (np.asarray(T.rotation.matrix(), np.float64), np.asarray(T.translation, np.float64).reshape(3),
                          *pinhole_view(rec.cameras[im.camera_id]))
    for a, b in itertools.combinations(sorted(views), 2):
        Ra, ta, Ka, ua = views[a]
        Rb, tb, Kb, ub = views[b]
        R = Rb @ Ra.T
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = tb - R @ ta
        i0 = cv2.imread(str(scene / "images" / a), cv2.IMREAD_GRAYSCALE)
        i1 = cv2.imread(str(scene / "images" / b), cv2.IMREAD_GRAYSCALE)
        if i0 is None or i1 is None:
            raise FileNotFoundError(scene / "images" / (a if i0 is None else b))
        yield f"{a}-{b}", i0, i1, Ka, Kb, T, None, (ua, ub)


def graffiti_pairs(scene: Path):
    import cv2

    img1 = cv2.imread(str(scene / "images" / "img1.ppm"), cv2.IMREAD_GRAYSCALE)
    for n in range(2, 7):
        imn = cv2.imread(str(scene / "images" / f"img{n}.ppm"), cv2.IMREAD_GRAYSCALE)
        H = np.loadtxt(scene / "gt" / f"H1to{n}p")
        yield f"1-{n}", img1, imn, H


# ------------------------------------------------------------------------------------------ evaluation
def eval_pose(matchers, pairs, label, results, sem_kw=None, reps: int = 1):
    from sem_sfm.evaluate import pose_auc
    from sem_sfm.training.metrics import epipolar_precision, relative_pose_error

    rows = {m.name: [] for m in matchers}
    for pid, i0, i1, K0, K1, T, tex, *undistort in pairs:
        for m in matchers:
            t0 = time.perf_counter()
            kp0, kp1, conf = m(i0, i1, **(sem_kw or {})) if m.is_sem else m(i0, i1)
            dt = time.perf_counter() - t0
            if undistort:  # (pseudo) ground truth with lens distortion: keypoints to its pinhole image
                kp0, kp1 = undistort[0][0](kp0), undistort[0][1](kp1)
            errs = []
            for rep in range(max(1, reps)):
                order = np.random.default_rng(rep).permutation(len(kp0)) if rep else np.arange(len(kp0))
                errs.append(relative_pose_error(kp0[order], kp1[order], K0, K1, T))
            rows[m.name].append({"pair": pid, "error": errs[0], "errors": errs, "matches": int(len(kp0)), "seconds": dt,
                                 "precision": epipolar_precision(kp0, kp1, K0, K1, T), "texture": tex})
    for name, r in rows.items():
        subsets = {label: r}
        if r and r[0]["texture"] is not None:
            med = float(np.median([x["texture"] for x in r]))
            subsets[f"{label} (texture-poor half)"] = [x for x in r if x["texture"] <= med]
        for sl, rr in subsets.items():
            auc = pose_auc([e for x in rr for e in x["errors"]], [5, 10, 20])
            results.setdefault(sl, {})[name] = {
                "auc5": auc[0], "auc10": auc[1], "auc20": auc[2], "pairs": len(rr),
                "matches": float(np.mean([x["matches"] for x in rr])) if rr else 0.0,
                "precision": float(np.nanmean([x["precision"] for x in rr])) if rr and
                np.isfinite([x["precision"] for x in rr]).any() else float("nan"),
                "seconds": float(np.median([x["seconds"] for x in rr])) if rr else 0.0,
                "per_pair": rr,
            }


def eval_homography(matchers, pairs, results):
    from sem_sfm.evaluate import pose_auc
    from sem_sfm.training.metrics import homography_corner_error

    rows = {m.name: [] for m in matchers}
    for pid, i0, i1, H in pairs:
        for m in matchers:
            t0 = time.perf_counter()
            kp0, kp1, conf = m(i0, i1, short_side=480) if m.is_sem else m(i0, i1)
            dt = time.perf_counter() - t0
            err = homography_corner_error(kp0, kp1, H, i0.shape[:2], conf, 1000, 3.0)
            rows[m.name].append({"pair": pid, "error": err, "matches": int(len(kp0)), "seconds": dt})
    for name, r in rows.items():
        auc = pose_auc([x["error"] for x in r], [3, 5, 10])
        results.setdefault("graffiti (homography, px)", {})[name] = {
            "auc3": auc[0], "auc5": auc[1], "auc10": auc[2], "pairs": len(r),
            "matches": float(np.mean([x["matches"] for x in r])), "per_pair": r,
            "seconds": float(np.median([x["seconds"] for x in r])),
        }


def format_table(results: dict) -> str:
    lines = [f"{'set':40s} {'method':9s} {'pairs':>5s} {'AUC@a':>7s} {'AUC@b':>7s} {'AUC@c':>7s} {'matches':>8s} {'prec':>6s}"]
    for sl, by in results.items():
        for name, r in by.items():
            keys = ["auc3", "auc5", "auc10"] if "auc3" in r else ["auc5", "auc10", "auc20"]
            prec = r.get("precision", float("nan"))
            lines.append(f"{sl:40s} {name:9s} {r['pairs']:5d} " + " ".join(f"{r[k]:7.1f}" for k in keys)
                         + f" {r['matches']:8.0f} {prec:6.2f}")
    lines.append("(pose sets: AUC@5/10/20 degrees; graffiti: AUC@3/5/10 px; prec = epipolar precision)")
    if SACRE_LABEL in results:
        lines.append(f"({SACRE_LABEL}: the poses are COLMAP SIFT's reconstruction of the 10 photos, a camera per "
                     "image; SIFT is scored against its own model)")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, action="append",
                    help="SEM checkpoint (repeat to compare several; named SEM, SEM2, .. or LABEL=PATH); "
                         "LABEL=PATH@field=value,.. overrides inference fields of its config, e.g. "
                         "t05=w.pt@coarse_threshold=0.05; @min_cell_std=0 turns off the pipeline's "
                         "constant-patch filter (sem_sfm.match.MatchConfig.min_cell_std), i.e. raw SEM output")
    ap.add_argument("--split", choices=("test", "val"), default="test",
                    help="rendered pairs: the test split (reporting) or the val split (model selection: "
                         "thresholds, checkpoints); both are seeds never used in training")
    ap.add_argument("--output_path", type=Path, default=None, help="folder for results.json")
    ap.add_argument("--sets", default="rendered,temple,fountain,graffiti,sacre")
    ap.add_argument("--rotation_search", choices=("both", "as-given"), default="both",
                    help="both: on the real sets (temple, fountain, graffiti, sacre) every SEM checkpoint is run "
                         "as given and again with MatchConfig.rotation_search on (labelled NAME+rot), on the "
                         "same pairs; as-given: only as given")
    ap.add_argument("--sacre_cache", type=Path, default=Path("outputs/eval_sacre_sift"),
                    help="sacre: where SIFT's pseudo ground truth (a COLMAP SIFT reconstruction, a camera per "
                         "image) is made once and reused")
    ap.add_argument("--resize", type=int, default=640,
                    help="SEM input: longest side (pose sets), MatchConfig.resize_max")
    ap.add_argument("--upsample", action=argparse.BooleanOptionalAction, default=True,
                    help="enlarge smaller images (the 320x240 rendered pairs) to --resize, MatchConfig.upsample "
                         "(COLMAP's SIFT doubles every image too)")
    ap.add_argument("--ransac_reps", type=int, default=5,
                    help="pose RANSAC runs per pair, each on the matches in another random order; AUCs are over "
                         "all runs (OpenCV's RANSAC is deterministic for one input order but jumps with it)")
    ap.add_argument("--rendered_pairs", type=int, default=24)
    ap.add_argument("--rendered_size", type=int, nargs=2, default=[320, 240], metavar=("W", "H"))
    ap.add_argument("--rendered_cache", type=Path, default=None,
                    help="cache of the rendered pairs (default: outputs/render_cache_<split>)")
    ap.add_argument("--rendered_roll", type=float, default=0.0,
                    help="rendered pairs: roll every second view by U(-r, r) degrees (180: any rotation); 0 = as drawn")
    ap.add_argument("--max_view_angle", type=float, default=45.0)
    ap.add_argument("--sift_max_size", type=int, default=1600)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    sets = [s.strip() for s in args.sets.split(",") if s.strip()]
    matchers = []
    from sem_sfm.config import replace
    from sem_sfm.match import MatchConfig

    base = replace(MatchConfig(), resize_max=args.resize, upsample=args.upsample)
    for k, c in enumerate(args.checkpoint):
        path, _, ov = c.partition("@")
        label, path = path.split("=", 1) if "=" in path else (f"SEM{k + 1 if k else ''}", path)
        model_ov, match_ov = parse_overrides(ov)
        matchers.append(SEMMatcher(path, replace(base, **match_ov), args.device, label, model_ov))
    sift = SIFTMatcher(args.sift_max_size)
    real = list(matchers)
    if args.rotation_search == "both":
        for m in matchers:
            if not m.match.rotation_search:
                r = copy.copy(m)
                r.name, r.match = f"{m.name}+rot", replace(m.match, rotation_search=True)
                real.append(r)
    matchers.append(sift)
    real.append(sift)
    results: dict = {}
    t0 = time.time()
    if "rendered" in sets:
        cache = args.rendered_cache or Path(f"outputs/render_cache_{args.split}")
        roll = f" rolled +-{args.rendered_roll:g} deg" if args.rendered_roll > 0 else ""
        eval_pose(matchers, rendered_pairs(args.rendered_pairs, tuple(args.rendered_size), cache, args.split,
                                           args.rendered_roll),
                  f"rendered {args.split} {args.rendered_size[0]}x{args.rendered_size[1]}{roll}", results,
                  reps=args.ransac_reps)
    for key, folder in (("temple", "middlebury_templeSparseRing"), ("fountain", "strecha_fountain_p11")):
        if key in sets:
            if (DATA / folder / "gt").is_dir():
                eval_pose(real, gt_pairs(DATA / folder, args.max_view_angle), key, results, reps=args.ransac_reps)
            else:
                print(f"{key}: {DATA / folder} absent, skipped")
    if "graffiti" in sets:
        if (DATA / "oxford_graffiti" / "gt").is_dir():
            eval_homography(real, graffiti_pairs(DATA / "oxford_graffiti"), results)
        else:
            print("graffiti: data absent, skipped")
    if "sacre" in sets:
        if (DATA / "hloc_sacre_coeur" / "images").is_dir():
            eval_pose(real, sacre_pairs(DATA / "hloc_sacre_coeur", args.sacre_cache), SACRE_LABEL, results,
                      reps=args.ransac_reps)
        else:
            print("sacre: data absent, skipped")
    print(format_table(results))
    print(f"total {time.time() - t0:.0f} s; SEM resize {args.resize} (upsample {args.upsample}); "
          f"RANSAC runs per pair {args.ransac_reps}; checkpoint {args.checkpoint}")
    if args.output_path:
        args.output_path.mkdir(parents=True, exist_ok=True)
        (args.output_path / "results.json").write_text(json.dumps(
            {"args": {k: str(v) for k, v in vars(args).items()}, "results": results}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())

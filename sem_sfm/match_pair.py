"""``sem-sfm match-pair``: match two images with SEM and draw the matches (and epipolar bands) into a PNG.

The picture puts image 0 left and image 1 right, each match a line coloured by confidence (red =
high, blue = low). With ``--show-bands`` a few well-spread matches of image 0 are marked and their
epipolar bands (half-width ``s0`` = ``band_half_width`` cells) are drawn in image 1, as in the
paper's Figure 7. The band uses SEM's fundamental matrix of its last iteration that had one; when
every iteration fell back to global matching (e.g. untrained weights), F is estimated by OpenCV
from the final matches instead and the title says so.

Weights: ``--checkpoint PATH``, else the shipped ``sem_sfm/weights/*.pt`` (see ``sem_sfm.match``),
else the preset's random initialisation with a loud warning (matches are then meaningless).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .errors import SemSfmError

logger = logging.getLogger(__name__)


def _resize_matrix(size_orig: tuple[int, int], size_res: tuple[int, int]) -> np.ndarray:
    """A (3, 3) with ``x_res = A x_orig`` (homogeneous, pixel-centre origin in both)."""
    sx, sy = size_res[0] / size_orig[0], size_res[1] / size_orig[1]
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def _clip_line(line: np.ndarray, w: int, h: int):
    """End points of line ``a x + b y + c = 0`` inside [0, w-1] x [0, h-1], or None."""
    a, b, c = line
    pts = []
    if abs(b) > 1e-12:
        for x in (0.0, w - 1.0):
            y = -(a * x + c) / b
            if 0 <= y <= h - 1:
                pts.append((x, y))
    if abs(a) > 1e-12:
        for y in (0.0, h - 1.0):
            x = -(b * y + c) / a
            if 0 <= x <= w - 1:
                pts.append((x, y))
    if len(pts) < 2:
        return None
    pts = sorted(set(pts))
    return pts[0], pts[-1]


def _spread(points: np.ndarray, conf: np.ndarray, n: int) -> np.ndarray:
    """Indexes of ``n`` points picked by farthest-point sampling, starting at the most confident."""
    if len(points) == 0:
        return np.zeros(0, dtype=int)
    idx = [int(np.argmax(conf))]
    d = np.linalg.norm(points - points[idx[0]], axis=1)
    while len(idx) < min(n, len(points)):
        j = int(np.argmax(d))
        if d[j] <= 0:
            break
        idx.append(j)
        d = np.minimum(d, np.linalg.norm(points - points[j], axis=1))
    return np.array(idx)


def draw_matches(img0: np.ndarray, img1: np.ndarray, kp0: np.ndarray, kp1: np.ndarray, conf: np.ndarray,
                 title: str = "", F: np.ndarray | None = None, band_half_width: float = 0.0,
                 band_points: np.ndarray | None = None, max_lines: int = 1000) -> np.ndarray:
    """Side-by-side RGB picture ``(H, W0 + W1, 3)`` uint8 of the matches (pixel-centre coordinates).

    ``F`` (x1^T F x0 = 0, original pixels) with ``band_points`` (indexes into kp0) draws each
    point's epipolar line and band of half-width ``band_half_width`` pixels in image 1.
    """
    import cv2
    import matplotlib.cm as cm

    h0, w0 = img0.shape[:2]
    h1, w1 = img1.shape[:2]
    top = 28 if title else 0
    canvas = np.full((max(h0, h1) + top, w0 + w1, 3), 255, np.uint8)
    canvas[top:top + h0, :w0] = img0
    canvas[top:top + h1, w0:] = img1
    order = np.argsort(conf)  # most confident drawn last (on top)
    if len(order) > max_lines:
        order = order[-max_lines:]
    colors = (cm.jet(np.clip(conf, 0, 1))[:, :3] * 255).astype(np.uint8)
    shift = 4  # sub-pixel drawing
    S = 1 << shift

    def P(x, y, dx=0):
        return (int(round((x + dx) * S)), int(round((y + top) * S)))

    for k in order:
        c = tuple(int(v) for v in colors[k])
        p0 = P(kp0[k, 0], kp0[k, 1])
        p1 = P(kp1[k, 0], kp1[k, 1], w0)
        cv2.line(canvas, p0, p1, c, 1, cv2.LINE_AA, shift)
        cv2.circle(canvas, p0, 2 * S, c, -1, cv2.LINE_AA, shift)
        cv2.circle(canvas, p1, 2 * S, c, -1, cv2.LINE_AA, shift)
    if F is not None and band_points is not None and len(band_points):
        palette = (cm.tab10(np.arange(10))[:, :3] * 255).astype(np.uint8)
        overlay = canvas.copy()
        for n, k in enumerate(band_points):
            c = tuple(int(v) for v in palette[n % 10])
            x = np.array([kp0[k, 0], kp0[k, 1], 1.0])
            line = F @ x
            nrm = np.hypot(line[0], line[1])
            if nrm < 1e-12:
                continue
            line = line / nrm
            poly = []
            for off in (-band_half_width, band_half_width):
                seg = _clip_line(line + np.array([0, 0, off]), w1, h1)
                if seg is not None:
                    a, b = seg
                    cv2.line(canvas, P(*a, w0), P(*b, w0), c, 1, cv2.LINE_AA, shift)
                    poly += [a, b] if off < 0 else [b, a]
            if len(poly) == 4:
                pts = np.array([[p[0] + w0, p[1] + top] for p in poly], np.int32)
                cv2.fillConvexPoly(overlay, pts, c, cv2.LINE_AA)
            mid = _clip_line(line, w1, h1)
            if mid is not None:
                cv2.line(canvas, P(*mid[0], w0), P(*mid[1], w0), c, 2, cv2.LINE_AA, shift)
            cv2.circle(canvas, P(kp0[k, 0], kp0[k, 1]), 6 * S, c, 2, cv2.LINE_AA, shift)
            cv2.circle(canvas, P(kp1[k, 0], kp1[k, 1], w0), 6 * S, c, 2, cv2.LINE_AA, shift)
        canvas = cv2.addWeighted(overlay, 0.25, canvas, 0.75, 0)
    if title:
        cv2.putText(canvas, title, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return canvas


def match_pair(image0_path, image1_path, output_path, checkpoint: str = "", preset: str = "cpu",
               resize_max: int = 640, show_bands: bool = False, num_bands: int = 6, device: str = "auto",
               overwrite: bool = False, max_lines: int = 1000, raw: bool = False,
               min_confidence: float | None = None, max_fine_std: float | None = None) -> dict:
    """Match two image files with SEM and write the picture to ``output_path`` (PNG).

    The matches drawn are those ``sem-sfm match`` keeps: SEM's output through
    :func:`sem_sfm.match.filter_matches` with :class:`~sem_sfm.match.MatchConfig`'s defaults
    (``min_confidence``, ``max_fine_std`` override them); ``raw=True`` draws SEM's unfiltered output.
    Returns a summary dict: ``num_matches`` (drawn), ``num_raw_matches``, ``output_path``,
    ``weights`` ("checkpoint" | "shipped" | "random"), ``fundamental_source`` ("sem" | "opencv" |
    None) and the matches in original pixels (``keypoints0``, ``keypoints1``, ``confidence``).
    """
    import cv2
    import torch

    from .images import read_image, resized_size
    from .match import MatchConfig, filter_matches, load_model, model_identity, resolve_device, to_original

    output_path = Path(output_path)
    if output_path.suffix.lower() != ".png":
        raise SemSfmError(f"match-pair: output {output_path} must be a .png file")
    if output_path.exists() and not overwrite:
        raise SemSfmError(f"match-pair: output {output_path} exists (pass --overwrite to replace it)")
    filters = {k: v for k, v in (("min_confidence", min_confidence), ("max_fine_std", max_fine_std)) if v is not None}
    conf = MatchConfig(resize_max=resize_max, checkpoint=checkpoint or "", preset=preset, device=device, **filters)
    dev = resolve_device(device)
    ident = model_identity(conf)
    model = load_model(conf, dev)

    rgb, grays, tens, sizes = [], [], [], []
    for p in (image0_path, image1_path):
        img = read_image(p)
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        h, w = gray.shape
        rw, rh = resized_size(w, h, resize_max)
        if (rw, rh) != (w, h):
            gray = cv2.resize(gray, (rw, rh), interpolation=cv2.INTER_AREA)
        rgb.append(img)
        grays.append(gray)
        tens.append(torch.from_numpy(gray.astype(np.float32) / 255.0)[None, None].to(dev))
        sizes.append(((w, h), (rw, rh)))
    with torch.inference_mode():
        out = model({"image0": tens[0], "image1": tens[1]})
    kr0 = out["keypoints0"].float().cpu().numpy()
    kr1 = out["keypoints1"].float().cpu().numpy()
    confs = out["confidence"].float().cpu().numpy()
    num_raw = len(kr0)
    if not raw:  # what sem-sfm match keeps (the images SEM saw: grey levels in [0, 1])
        keep = filter_matches(grays[0].astype(np.float32) / 255.0, grays[1].astype(np.float32) / 255.0, kr0, kr1,
                              confs, out["fine_std"].float().cpu().numpy(), conf)
        kr0, kr1, confs = kr0[keep], kr1[keep], confs[keep]
    kp0 = to_original(kr0, sizes[0][1], sizes[0][0])
    kp1 = to_original(kr1, sizes[1][1], sizes[1][0])

    F, f_src, band_idx = None, None, None
    band_px = 0.0
    if show_bands:
        ok = ~out["fallback"][:, 0].cpu().numpy() if out["fallback"].numel() else np.zeros(0, bool)
        if ok.any():
            t = int(np.nonzero(ok)[0][-1])
            Fr = out["fundamental"][t, 0].double().cpu().numpy()
            A0 = _resize_matrix(sizes[0][0], sizes[0][1])
            A1 = _resize_matrix(sizes[1][0], sizes[1][1])
            F, f_src = A1.T @ Fr @ A0, "sem"
        elif len(kp0) >= 8:
            Fcv, _ = cv2.findFundamentalMat(kp0.astype(np.float64), kp1.astype(np.float64), cv2.USAC_MAGSAC, 3.0,
                                            0.999, 10000)
            if Fcv is not None and Fcv.shape == (3, 3):
                F, f_src = Fcv, "opencv"
        if F is None:
            logger.warning("match-pair: no fundamental matrix (SEM fell back everywhere and OpenCV failed): no bands")
        else:
            # s0 cells of the 1/8 grid of the resized image 1, in original pixels
            band_px = model.conf.band_half_width * 8.0 * sizes[1][0][0] / sizes[1][1][0]
            band_idx = _spread(kp0, confs, num_bands)
    title = f"SEM {ident['weights']} weights: {len(kp0)} matches"
    title += " (raw, unfiltered)" if raw else f" (of {num_raw}, kept by sem-sfm match's filters)"
    if ident["weights"] == "random":
        title += " (RANDOM WEIGHTS: meaningless)"
    if f_src is not None:
        title += f"; bands from {'SEM F' if f_src == 'sem' else 'OpenCV F (SEM fell back)'}"
    pic = draw_matches(rgb[0], rgb[1], kp0, kp1, confs, title, F, band_px, band_idx, max_lines)
    output_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = output_path.with_name(f".{output_path.stem}.tmp.png")
    if not cv2.imwrite(str(tmp), pic[:, :, ::-1]):
        raise SemSfmError(f"match-pair: cannot write {output_path}")
    tmp.replace(output_path)
    return {"num_matches": int(len(kp0)), "num_raw_matches": int(num_raw), "output_path": str(output_path),
            "weights": ident["weights"],
            "fundamental_source": f_src, "keypoints0": kp0, "keypoints1": kp1, "confidence": confs,
            "fallbacks": out["fallbacks"]}


def _run(args) -> int:
    res = match_pair(args.image0, args.image1, args.output_path, checkpoint=args.checkpoint or "",
                     preset=args.preset, resize_max=args.resize_max, show_bands=args.show_bands,
                     num_bands=args.num_bands, device=args.device, overwrite=args.overwrite,
                     max_lines=args.max_lines, raw=args.raw, min_confidence=args.min_confidence,
                     max_fine_std=args.max_fine_std)
    fb = res["fallbacks"]
    print(f"{res['num_matches']} matches" + ("" if args.raw else f" of {res['num_raw_matches']} kept by the filters")
          + f" ({res['weights']} weights) -> {res['output_path']}; "
          f"band used {fb['ok'] + fb['oracle']} times, fell back "
          f"{sum(v for k, v in fb.items() if k not in ('ok', 'oracle'))} times")
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "match-pair",
        help="match two images with SEM and draw the matches (and epipolar bands) into a PNG",
        description="Match IMAGE0 and IMAGE1 with SEM; draw the matches coloured by confidence and, with "
        "--show-bands, the epipolar bands of a few points (paper Fig. 7).",
    )
    p.add_argument("image0", type=Path, help="first image file")
    p.add_argument("image1", type=Path, help="second image file")
    p.add_argument("--output_path", type=Path, required=True, help="PNG file to write")
    p.add_argument("--checkpoint", default="", help="SEM checkpoint (default: shipped weights, else random)")
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper"], help="preset for random weights")
    p.add_argument("--resize_max", type=int, default=640, help="longest side fed to SEM (0 = original)")
    p.add_argument("--show-bands", dest="show_bands", action="store_true", help="draw epipolar bands")
    p.add_argument("--num-bands", dest="num_bands", type=int, default=6, help="how many bands to draw")
    p.add_argument("--max-lines", dest="max_lines", type=int, default=1000, help="most match lines drawn")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--raw", action="store_true", help="draw SEM's unfiltered output (default: the matches "
                   "'sem-sfm match' keeps)")
    p.add_argument("--min_confidence", type=float, default=None, help="filter: MatchConfig.min_confidence")
    p.add_argument("--max_fine_std", type=float, default=None, help="filter: MatchConfig.max_fine_std (0 = off)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.set_defaults(func=_run)

"""Ground truth: occlusion-aware correspondences, and scenes on disk (COLMAP text model + depth maps).

Layout of a written scene (``write_scene``)::

    <scene>/images/<name>.png        renders, 8-bit RGB
    <scene>/gt/colmap_text/          cameras.txt (PINHOLE), images.txt, points3D.txt (empty);
                                     read with pycolmap.Reconstruction(path)
    <scene>/gt/depth/<stem>.png      z-depth, uint16 millimetres (0 = no surface)
    <scene>/gt/scene.json            how it was made (generator, seed, sizes, depth unit)

COLMAP's pixel origin is the pixel corner, so the written principal points are the renderer's
(pixel-centre) ones plus 0.5; :func:`read_scene_gt` subtracts it again.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import SemSfmError

DEPTH_UNIT_M = 0.001  # one unit of the uint16 depth PNGs, in metres


EDGE_RATIO = 0.25  # neighbouring inverse depths differing by more than this share are a depth edge
TWIST_TOL = 1e-3  # relative tolerance of the planarity test of a 2x2 block of inverse depths


def _sample_inverse_depth(depth: np.ndarray, pts: np.ndarray):
    """Depth at sub-pixel points ``pts (N, 2)`` (pixel-centre coordinates) by bilinear interpolation of
    inverse depth, which is exact on planes (inverse depth is affine in the pixel coordinates there).

    The 2x2 block around a point is interpolated when it is planar: all contributing pixels have a
    surface, their inverse depths differ by at most :data:`EDGE_RATIO`, and (for a full block) its
    twist ``inv00 + inv11 - inv01 - inv10`` is below :data:`TWIST_TOL` of the mean. Otherwise (depth
    edges, creases, silhouettes) the nearest pixel's depth is used. Returns ``(N,)`` depth, 0 = none.
    """
    H, W = depth.shape
    x, y = pts[:, 0], pts[:, 1]
    inside = (x >= -0.5) & (x <= W - 0.5) & (y >= -0.5) & (y <= H - 0.5) & np.isfinite(x) & np.isfinite(y)
    xc = np.clip(np.where(inside, x, 0), 0, W - 1)
    yc = np.clip(np.where(inside, y, 0), 0, H - 1)
    x0 = np.minimum(np.floor(xc).astype(np.int64), W - 2 if W > 1 else 0)
    y0 = np.minimum(np.floor(yc).astype(np.int64), H - 2 if H > 1 else 0)
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    fx = xc - x0
    fy = yc - y0
    d = np.stack([depth[y0, x0], depth[y0, x1], depth[y1, x0], depth[y1, x1]], 1).astype(np.float64)
    wgt = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], 1)
    used = wgt > 1e-9
    inv = np.where(d > 0, 1.0 / np.where(d > 0, d, 1.0), 0.0)
    valid_all = np.all((d > 0) | ~used, axis=1)
    big = np.where(used, inv, -np.inf).max(1)
    small = np.where(used, inv, np.inf).min(1)
    ratio_ok = big <= small * (1.0 + EDGE_RATIO)
    full = used.all(1)
    twist = np.abs(inv[:, 0] + inv[:, 3] - inv[:, 1] - inv[:, 2])
    twist_ok = ~full | (twist <= TWIST_TOL * inv.mean(1))
    smooth = valid_all & ratio_ok & twist_ok
    inv_interp = (wgt * inv).sum(1)
    nn = depth[np.rint(yc).astype(np.int64), np.rint(xc).astype(np.int64)].astype(np.float64)
    z = np.where(smooth, 1.0 / np.where(smooth, inv_interp, 1.0), nn)
    return np.where(inside, z, 0.0)


def correspond(points0: np.ndarray, depth0: np.ndarray, depth1: np.ndarray, K0: np.ndarray, K1: np.ndarray,
               T_0to1: np.ndarray, rel_tol: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Where points of view 0 appear in view 1, occlusion aware.

    Unproject ``points0`` with ``depth0`` (bilinear in inverse depth, exact on planes; nearest pixel at
    depth edges and creases), transform with
    ``T_0to1`` (cam1_from_cam0: ``X1 = R X0 + t``), project with ``K1``; a point is valid when it has
    depth in view 0, lands inside view 1 in front of the camera, and view 1's depth there agrees
    with the transformed depth within ``rel_tol`` (relative). Otherwise it is occluded or out of view.

    Args:
        points0: ``(N, 2)`` pixel-centre coordinates in view 0.
        depth0, depth1: ``(H0, W0)``, ``(H1, W1)`` z-depth, 0 = no surface.
        K0, K1: ``(3, 3)`` intrinsics (pixel-centre convention). T_0to1: ``(4, 4)`` or ``(3, 4)``.
    Returns:
        ``points1 (N, 2)`` float64 (NaN where invalid) and ``valid (N,)`` bool.
    """
    pts = np.asarray(points0, np.float64).reshape(-1, 2)
    T = np.asarray(T_0to1, np.float64)
    z0 = _sample_inverse_depth(np.asarray(depth0), pts)
    has = z0 > 0
    ray = np.linalg.solve(np.asarray(K0, np.float64), np.concatenate([pts, np.ones((len(pts), 1))], 1).T).T
    X0 = ray * z0[:, None]
    X1 = X0 @ T[:3, :3].T + T[:3, 3]
    z1 = X1[:, 2]
    front = has & (z1 > 1e-6)
    proj = X1 @ np.asarray(K1, np.float64).T
    p1 = proj[:, :2] / np.where(front, proj[:, 2], 1.0)[:, None]
    d1 = _sample_inverse_depth(np.asarray(depth1), np.where(front[:, None], p1, -1e9))
    valid = front & (d1 > 0) & (np.abs(d1 - z1) <= rel_tol * d1)
    p1 = np.where(valid[:, None], p1, np.nan)
    return p1, valid


def dense_correspondence(depth0, depth1, K0, K1, T_0to1, step: int = 1, rel_tol: float = 0.01):
    """:func:`correspond` for every ``step``-th pixel of view 0: ``(points0 (N,2), points1 (N,2), valid (N,))``."""
    H, W = depth0.shape
    ys, xs = np.mgrid[0:H:step, 0:W:step]
    p0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    p1, valid = correspond(p0, depth0, depth1, K0, K1, T_0to1, rel_tol)
    return p0, p1, valid


def relative_pose(cam_from_world0: np.ndarray, cam_from_world1: np.ndarray) -> np.ndarray:
    """``T_0to1 = cam1_from_world @ world_from_cam0`` (4, 4)."""
    A = np.eye(4)
    B = np.eye(4)
    A[:3] = np.asarray(cam_from_world0)[:3]
    B[:3] = np.asarray(cam_from_world1)[:3]
    return B @ np.linalg.inv(A)


# ----------------------------------------------------------------------------- on disk


def _rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, np.float64)
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2
        q = np.array([(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s])
    elif R[1, 1] > R[2, 2]:
        s = np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2
        q = np.array([(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s])
    else:
        s = np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2
        q = np.array([(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s])
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def write_colmap_text(output_path: str | Path, views: list[dict], shared_camera: bool = True) -> Path:
    """Write a COLMAP text model (no points) of ``views`` (each ``name``, ``K`` (pixel-centre), ``size`` (W, H),
    ``cam_from_world``). Cameras are PINHOLE; identical intrinsics share one camera if ``shared_camera``."""
    out = Path(output_path)
    out.mkdir(parents=True, exist_ok=True)
    cams: list[tuple] = []
    cam_ids = []
    for v in views:
        K = np.asarray(v["K"], np.float64)
        W, H = v["size"]
        key = (int(W), int(H), K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5)
        if shared_camera and key in cams:
            cam_ids.append(cams.index(key) + 1)
        else:
            cams.append(key)
            cam_ids.append(len(cams))
    lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(cams)}"]
    for i, (W, H, fx, fy, cx, cy) in enumerate(cams, 1):
        lines.append(f"{i} PINHOLE {W} {H} {fx:.17g} {fy:.17g} {cx:.17g} {cy:.17g}")
    (out / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)", f"# Number of images: {len(views)}, mean observations per image: 0"]
    for i, (v, c) in enumerate(zip(views, cam_ids), 1):
        T = np.asarray(v["cam_from_world"], np.float64)
        q = _rot_to_quat(T[:3, :3])
        t = T[:3, 3]
        vals = " ".join(f"{x:.17g}" for x in (*q, *t))
        lines.append(f"{i} {vals} {c} {v['name']}")
        lines.append("")
    (out / "images.txt").write_text("\n".join(lines) + "\n")
    (out / "points3D.txt").write_text("# 3D point list with one line of data per point:\n"
                                      "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
                                      "# Number of points: 0, mean track length: 0\n")
    return out


def write_depth_png(path: str | Path, depth: np.ndarray) -> None:
    """z-depth (metres, 0 = none) -> uint16 PNG in units of :data:`DEPTH_UNIT_M` (clipped at 65.535 m)."""
    import cv2

    q = np.clip(np.rint(np.asarray(depth, np.float64) / DEPTH_UNIT_M), 0, 65535).astype(np.uint16)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), q, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise SemSfmError(f"cannot write depth map {path}")


def read_depth_png(path: str | Path) -> np.ndarray:
    """uint16 depth PNG -> ``(H, W)`` float32 metres (0 = no surface)."""
    import cv2

    q = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)
    if q is None or q.dtype != np.uint16:
        raise SemSfmError(f"cannot read depth map {path}: missing or not a 16-bit PNG")
    return q.astype(np.float32) * np.float32(DEPTH_UNIT_M)


def write_image_png(path: str | Path, image: np.ndarray) -> None:
    import cv2

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), np.ascontiguousarray(image[:, :, ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise SemSfmError(f"cannot write image {path}")


def read_scene_gt(scene_path: str | Path, load_depth: bool = True) -> dict[str, dict]:
    """Ground truth of a written scene: ``{name: {"K" (3,3) pixel-centre, "cam_from_world" (4,4),
    "size" (W, H), "depth" (H, W) float32 or None}}``, read through pycolmap."""
    import pycolmap

    root = Path(scene_path)
    model_path = root / "gt" / "colmap_text"
    if not (model_path / "images.txt").is_file():
        raise SemSfmError(f"{root} is not a rendered scene: {model_path}/images.txt is missing")
    rec = pycolmap.Reconstruction(str(model_path))
    out = {}
    for img in rec.images.values():
        cam = rec.cameras[img.camera_id]
        K = np.asarray(cam.calibration_matrix(), np.float64).copy()
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
        T = np.eye(4)
        T[:3] = np.asarray(img.cam_from_world().matrix())
        depth = None
        if load_depth:
            depth = read_depth_png(root / "gt" / "depth" / (Path(img.name).stem + ".png"))
        out[img.name] = {"K": K, "cam_from_world": T, "size": (cam.width, cam.height), "depth": depth}
    return dict(sorted(out.items()))


class SceneTruth:
    """Exact correspondences between the views of a written scene (:func:`read_scene_gt`, :func:`correspond`);
    each depth map is read once, and only for the views asked (a scene rendered for some of its views works)."""

    def __init__(self, scene_path: str | Path):
        self.root = Path(scene_path)
        self.views = read_scene_gt(self.root, load_depth=False)
        self._depth: dict[str, np.ndarray] = {}

    def depth(self, name: str) -> np.ndarray:
        if name not in self._depth:
            self._depth[name] = read_depth_png(self.root / "gt" / "depth" / (Path(name).stem + ".png"))
        return self._depth[name]

    def carry(self, a: str, b: str, points_a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Where ``points_a (N, 2)`` (pixel-centre coordinates of view ``a``) appear in view ``b``: ``correspond``'s
        ``(points_b (N, 2), valid (N,))``."""
        A, B = self.views[a], self.views[b]
        return correspond(np.asarray(points_a, np.float64), self.depth(a), self.depth(b), A["K"], B["K"],
                          relative_pose(A["cam_from_world"], B["cam_from_world"]))


# What "the same scene" means when a scene is regenerated from its seed. The geometry files
# (cameras, poses, 3D points, scene.json) are text written by sem-sfm and must agree token for token, numbers
# to GEOMETRY_REL_TOL (the last digits of a 17-digit float depend on the CPU: an AMD EPYC machine wrote the
# hard scene's poses 1e-16 apart from the shipped ones, and a quaternion's zero as -2.5e-16 for -1.4e-16).
# PNG files are compared as decoded pixels, not as bytes: their compressed bytes depend on the
# libpng / zlib build that OpenCV bundles (a new OpenCV gave another file hash for the same
# pixels), and the renderer's blur and texture warps go through OpenCV kernels too.
IMAGE_MAX_ABS_DIFF = 8  # 8-bit levels, at any pixel (a kernel change moves edge pixels by a few levels)
IMAGE_MEAN_ABS_DIFF = 0.25  # 8-bit levels, over the whole image and its channels
IMAGE_MAX_CHANGED_FRACTION = 0.01  # share of the pixel values that may differ at all
DEPTH_MAX_ABS_DIFF_UNITS = 1  # DEPTH_UNIT_M units (1 mm), where both maps have a surface
DEPTH_MAX_COVERAGE_CHANGE = 0.001  # share of pixels with a surface in one map only (silhouettes)
GEOMETRY_REL_TOL = 1e-12  # numbers of geometry files: |a - b| <= tol * max(1, |a|, |b|)


def text_difference(a_path: str | Path, b_path: str | Path) -> str | None:
    """None when two text files agree: the same text between their numbers, and numbers within GEOMETRY_REL_TOL
    of each other (``|a - b| <= tol * max(1, |a|, |b|)``); else what differs ("bytes differ", or the first line
    whose numbers are apart)."""
    a, b = Path(a_path).read_text(), Path(b_path).read_text()
    if a == b:
        return None
    la, lb = a.split("\n"), b.split("\n")
    if len(la) != len(lb):
        return "bytes differ"
    for k, (x_line, y_line) in enumerate(zip(la, lb)):
        if x_line == y_line:
            continue
        xs, ys = _NUMBER.split(x_line), _NUMBER.split(y_line)  # text, number, text, number, ..., text
        if len(xs) != len(ys) or xs[0::2] != ys[0::2]:
            return "bytes differ"
        for x, y in zip(xs[1::2], ys[1::2]):
            fx, fy = float(x), float(y)
            if abs(fx - fy) > GEOMETRY_REL_TOL * max(1.0, abs(fx), abs(fy)):
                return f"line {k + 1}: {x} != {y}"
    return None


_NUMBER = re.compile(r"(?<![\w.])([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)(?![\w.])")  # not inside a name

def image_difference(a_path: str | Path, b_path: str | Path) -> str | None:
    """``None`` if two rendered 8-bit images agree within the tolerances above, else why not."""
    import cv2

    a = cv2.imread(str(a_path), cv2.IMREAD_UNCHANGED)
    b = cv2.imread(str(b_path), cv2.IMREAD_UNCHANGED)
    if a is None or b is None:
        return f"cannot read {a_path if a is None else b_path}"
    if a.shape != b.shape or a.dtype != b.dtype:
        return f"shape/type {a.shape} {a.dtype} against {b.shape} {b.dtype}"
    diff = np.abs(a.astype(np.int32) - b.astype(np.int32))
    if diff.max() > IMAGE_MAX_ABS_DIFF:
        return f"a pixel differs by {diff.max()} levels (> {IMAGE_MAX_ABS_DIFF})"
    if diff.mean() > IMAGE_MEAN_ABS_DIFF:
        return f"mean difference {diff.mean():.3f} levels (> {IMAGE_MEAN_ABS_DIFF})"
    if (diff > 0).mean() > IMAGE_MAX_CHANGED_FRACTION:
        return f"{(diff > 0).mean():.2%} of the pixel values differ (> {IMAGE_MAX_CHANGED_FRACTION:.0%})"
    return None


def depth_difference(a_path: str | Path, b_path: str | Path) -> str | None:
    """``None`` if two uint16 depth PNGs agree within the tolerances above, else why not."""
    import cv2

    a = cv2.imread(str(a_path), cv2.IMREAD_ANYDEPTH)
    b = cv2.imread(str(b_path), cv2.IMREAD_ANYDEPTH)
    if a is None or b is None:
        return f"cannot read {a_path if a is None else b_path}"
    if a.shape != b.shape:
        return f"shape {a.shape} against {b.shape}"
    a, b = a.astype(np.int64), b.astype(np.int64)
    coverage = ((a > 0) != (b > 0)).mean()
    if coverage > DEPTH_MAX_COVERAGE_CHANGE:
        return f"{coverage:.2%} of the pixels have a surface in one map only"
    both = (a > 0) & (b > 0)
    worst = int(np.abs(a - b)[both].max()) if both.any() else 0
    if worst > DEPTH_MAX_ABS_DIFF_UNITS:
        return f"depth differs by {worst} units of {DEPTH_UNIT_M} m"
    return None


def scene_file_difference(fresh: str | Path, shipped: str | Path) -> str | None:
    """Compare one generated file of a scene with its shipped copy (the rules above): images under
    ``images/`` and depth maps under ``gt/depth/`` by decoded pixels, every other file token for token
    (:func:`text_difference`)."""
    fresh, shipped = Path(fresh), Path(shipped)
    if not fresh.is_file() or not shipped.is_file():
        return f"missing {shipped if fresh.is_file() else fresh}"
    parts = shipped.parts
    if shipped.suffix.lower() == ".png" and "depth" in parts:
        return depth_difference(fresh, shipped)
    if shipped.suffix.lower() == ".png" and "images" in parts:
        return image_difference(fresh, shipped)
    return text_difference(fresh, shipped)

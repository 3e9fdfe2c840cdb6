"""Rendered scenes: exact geometry, occlusion-aware correspondences, photometric agreement, GT on disk."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from sem_sfm.scenes import (
    CameraEffects,
    Cylinder,
    Material,
    RenderConfig,
    Scene,
    Sphere,
    TextureBank,
    box,
    correspond,
    intrinsics,
    look_at,
    read_scene_gt,
    rect,
    relative_pose,
    render,
    sample_pair,
    split_of,
    split_seeds,
    write_colmap_text,
)
from sem_sfm.scenes.gt import read_depth_png, scene_file_difference, write_depth_png

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "sample_scenes"
X, Y, Z = np.eye(3)
SIZE = (320, 240)


@pytest.fixture(scope="module")
def bank():
    return TextureBank(size=256)


def _wall_scene(kind="leaves", occluder=False, ambient=0.5):
    """A 20 x 10 m wall in the plane y = 3 (facing -y) and, optionally, a box in front of it."""
    sc = Scene(sky=None, ambient=ambient, diffuse=1 - ambient)
    sc.add(rect((-10, 3, -4), X, Z, (20, 10), Material((kind, 3), tile_m=10.0)))
    if occluder:
        sc.add(box((0.0, 1.5, 1.0), (0.6, 0.6, 0.8), Material(("noise", 1), 1.0)))
    return sc


def _plane_homography(K0, K1, T01, n0, d0):
    """H mapping view-0 pixels to view-1 pixels for the plane n0 . X0 = d0 (view-0 camera frame)."""
    R, t = T01[:3, :3], T01[:3, 3]
    return K1 @ (R + np.outer(t, n0) / d0) @ np.linalg.inv(K0)


def test_correspondence_agrees_with_plane_homography(bank):
    sc = _wall_scene()
    K0 = intrinsics(SIZE, 60.0)
    K1 = intrinsics(SIZE, 50.0, pp_offset=(3.0, -2.0))
    T0 = look_at((-0.8, -1.0, 1.5), (0.2, 3.0, 2.0))
    T1 = look_at((1.2, -0.5, 2.2), (-0.3, 3.0, 1.7), roll=0.1)
    _, depth0 = render(sc, bank, K0, T0, SIZE)
    _, depth1 = render(sc, bank, K1, T1, SIZE)
    assert (depth0 > 0).all() and (depth1 > 0).all()
    T01 = relative_pose(T0, T1)
    # the wall plane y = 3 in view 0's frame: n0 . X0 = d0
    n_w = np.array([0.0, 1.0, 0.0])
    n0 = T0[:3, :3] @ n_w
    d0 = 3.0 + n0 @ T0[:3, 3]
    H = _plane_homography(K0, K1, T01, n0, d0)
    rng = np.random.default_rng(0)
    pts = rng.uniform([2, 2], [SIZE[0] - 3, SIZE[1] - 3], (2000, 2))  # sub-pixel positions
    p1, valid = correspond(pts, depth0, depth1, K0, K1, T01)
    h = np.c_[pts, np.ones(len(pts))] @ H.T
    ref = h[:, :2] / h[:, 2:]
    inside = (ref[:, 0] > 1) & (ref[:, 0] < SIZE[0] - 2) & (ref[:, 1] > 1) & (ref[:, 1] < SIZE[1] - 2)
    assert inside.sum() > 500
    assert valid[inside].all()
    assert not valid[(ref[:, 0] < -1) | (ref[:, 0] > SIZE[0]) | (ref[:, 1] < -1) | (ref[:, 1] > SIZE[1])].any()
    err = np.linalg.norm(p1[inside] - ref[inside], axis=1)
    assert err.max() < 0.01, err.max()


def _segment_hits_box(C, P, lo, hi):
    """Does the segment C -> P (rows of P) cross the axis-aligned box [lo, hi]? (slab test)"""
    d = P - C
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - C) / d
        t2 = (hi - C) / d
    tmin = np.nanmax(np.minimum(t1, t2), axis=1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=1)
    return (tmax >= np.maximum(tmin, 0)) & (tmin <= 1)


def test_occluded_points_return_none(bank):
    sc = _wall_scene(occluder=True)
    K = intrinsics(SIZE, 60.0)
    T0 = look_at((0.0, -1.5, 1.4), (0.0, 3.0, 1.4))
    T1 = look_at((1.8, -1.2, 1.4), (0.0, 3.0, 1.4))
    _, depth0 = render(sc, bank, K, T0, SIZE)
    _, depth1 = render(sc, bank, K, T1, SIZE)
    T01 = relative_pose(T0, T1)
    ys, xs = np.mgrid[0 : SIZE[1] : 2, 0 : SIZE[0] : 2]
    pts = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    p1, valid = correspond(pts, depth0, depth1, K, K, T01)
    # 3D points of view 0 (pixel centres: the depth is exact there)
    z = depth0[pts[:, 1].astype(int), pts[:, 0].astype(int)].astype(float)
    Xc = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(K).T * z[:, None]
    Xw = (Xc - T0[:3, 3]) @ T0[:3, :3]
    on_wall = np.abs(Xw[:, 1] - 3.0) < 1e-4
    C1 = -T1[:3, :3].T @ T1[:3, 3]
    lo, hi = np.array([-0.3, 1.2, 1.0]), np.array([0.3, 1.8, 1.8])
    m = 0.03  # metres of margin around the silhouette
    surely_hidden = on_wall & _segment_hits_box(C1, Xw, lo + m, hi - m)
    surely_seen = on_wall & ~_segment_hits_box(C1, Xw, lo - m, hi + m)
    proj = (Xw @ T1[:3, :3].T + T1[:3, 3]) @ K.T
    uv = proj[:, :2] / proj[:, 2:]
    in_view = (uv[:, 0] > 1) & (uv[:, 0] < SIZE[0] - 2) & (uv[:, 1] > 1) & (uv[:, 1] < SIZE[1] - 2)
    assert (surely_hidden & in_view).sum() > 100  # the box hides part of the wall seen by view 0
    assert not valid[surely_hidden].any()
    assert np.isnan(p1[surely_hidden]).all()
    assert valid[surely_seen & in_view].all()
    np.testing.assert_allclose(p1[surely_seen & in_view], uv[surely_seen & in_view], atol=1e-3)


def test_corresponding_pixels_agree_photometrically(bank):
    import cv2

    sc = _wall_scene(kind="noise")
    K = intrinsics(SIZE, 55.0)
    T0 = look_at((-0.5, -0.5, 1.8), (0.0, 3.0, 2.0))
    T1 = look_at((0.7, -0.3, 2.1), (0.2, 3.0, 1.9))
    img0, depth0 = render(sc, bank, K, T0, SIZE, CameraEffects.none())
    img1, depth1 = render(sc, bank, K, T1, SIZE, CameraEffects.none())
    T01 = relative_pose(T0, T1)
    ys, xs = np.mgrid[4 : SIZE[1] - 4, 4 : SIZE[0] - 4]
    pts = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    p1, valid = correspond(pts, depth0, depth1, K, K, T01)
    ok = valid & (p1[:, 0] > 2) & (p1[:, 0] < SIZE[0] - 3) & (p1[:, 1] > 2) & (p1[:, 1] < SIZE[1] - 3)
    assert ok.mean() > 0.5
    a = img0[pts[ok, 1].astype(int), pts[ok, 0].astype(int)].astype(np.float32)

    def sample(p):  # bilinear lookup of image 1 at sub-pixel points (remap maps must be < 32767 wide)
        n = len(p)
        cols = 256
        rows = -(-n // cols)
        m = np.zeros((2, rows * cols), np.float32)
        m[:, :n] = p.T
        out = cv2.remap(img1.astype(np.float32), m[0].reshape(rows, cols), m[1].reshape(rows, cols), cv2.INTER_LINEAR)
        return out.reshape(-1, 3)[:n]

    diff = np.abs(sample(p1[ok]) - a).mean()
    shifted = np.abs(sample(p1[ok] + [2.0, 0.0]) - a).mean()
    assert diff < 3.0, diff  # gray levels (of 255)
    assert shifted > 3 * diff, (diff, shifted)


def test_curved_surfaces_correspond_to_their_analytic_points(bank):
    sc = Scene(sky=None)
    sc.add(Sphere((0.0, 2.0, 1.0), 0.7, Material(("leaves", 1), 1.0)))
    sc.add(Cylinder((1.2, 2.5, 0.0), Z, 0.3, 2.0, Material(("noise", 1), 1.0)))
    K = intrinsics(SIZE, 60.0)
    T0 = look_at((-0.5, -1.0, 1.3), (0.3, 2.0, 1.0))
    T1 = look_at((0.8, -0.8, 1.6), (0.3, 2.0, 1.0))
    _, depth0 = render(sc, bank, K, T0, SIZE)
    _, depth1 = render(sc, bank, K, T1, SIZE)
    T01 = relative_pose(T0, T1)
    ys, xs = np.nonzero(depth0 > 0)
    pts = np.stack([xs, ys], 1).astype(float)
    # analytic: intersect each view-0 ray with the sphere, project into view 1
    rays = np.c_[pts, np.ones(len(pts))] @ np.linalg.inv(K).T  # z = 1 rays
    c = T0[:3, :3] @ np.array([0.0, 2.0, 1.0]) + T0[:3, 3]
    dd = (rays**2).sum(1)
    dc = rays @ c
    disc = dc**2 - dd * (c @ c - 0.49)
    on_sphere = disc > 0
    zs = (dc - np.sqrt(np.maximum(disc, 0))) / dd
    on_sphere &= np.abs(zs - depth0[ys, xs]) < 1e-4
    X1 = (rays * zs[:, None]) @ T01[:3, :3].T + T01[:3, 3]
    uv = (X1 @ K.T)[:, :2] / (X1 @ K.T)[:, 2:]
    p1, valid = correspond(pts, depth0, depth1, K, K, T01)
    sel = on_sphere & valid
    assert sel.sum() > 1000 and on_sphere.sum() > 1000
    assert np.abs(p1[sel] - uv[sel]).max() < 0.01
    assert valid[~on_sphere].mean() > 0.5  # the cylinder is seen from both views too


def test_mip_mapping_prevents_aliasing(bank):
    """A checkerboard floor to the horizon: filtered renders are smooth far away, unfiltered ones alias."""
    sc = Scene(sky=None, ambient=1.0, diffuse=0.0)
    sc.add(rect((-200, -5, 0), X, Y, (400, 400), Material(("checker", 2), tile_m=0.5)))
    K = intrinsics(SIZE, 60.0)
    T = look_at((0, 0, 1.5), (0, 30, 0.9))
    far = (slice(SIZE[1] // 2 + 2, SIZE[1] // 2 + 14), slice(None))
    good, _ = render(sc, bank, K, T, SIZE)
    bad, _ = render(sc, bank, K, T, SIZE, conf=RenderConfig(lod_bias=-30.0))
    g = good[far].astype(float)
    b = bad[far].astype(float)
    assert g.std() < 0.3 * b.std(), (g.std(), b.std())
    assert abs(g.mean() - b.mean()) < 20  # same average brightness


def test_gt_model_round_trip_through_pycolmap(tmp_path):
    rng = np.random.default_rng(1)
    views = []
    for i in range(5):
        T = look_at(rng.normal(0, 3, 3), rng.normal(0, 1, 3), roll=rng.uniform(-3, 3))
        K = intrinsics((640, 480), rng.uniform(40, 90), pp_offset=tuple(rng.uniform(-5, 5, 2)))
        views.append({"name": f"sub/im{i}.png", "K": K, "size": (640, 480), "cam_from_world": T})
    root = tmp_path / "scene"
    write_colmap_text(root / "gt" / "colmap_text", views)
    for v in views:
        d = rng.uniform(0.5, 60, (480, 640)).astype(np.float32)
        d[:10] = 0
        v["depth"] = d
        write_depth_png(root / "gt" / "depth" / (Path(v["name"]).stem + ".png"), d)
    gt = read_scene_gt(root)
    assert list(gt) == sorted(v["name"] for v in views)
    for v in views:
        g = gt[v["name"]]
        np.testing.assert_allclose(g["cam_from_world"], v["cam_from_world"], atol=1e-12)
        np.testing.assert_allclose(g["K"], v["K"], atol=1e-9)
        assert g["size"] == (640, 480)
        assert np.abs(g["depth"] - v["depth"]).max() <= 0.0006  # millimetre quantisation
        assert (g["depth"][:10] == 0).all()
    import pycolmap

    rec = pycolmap.Reconstruction(str(root / "gt" / "colmap_text"))
    cam = next(iter(rec.cameras.values()))
    assert cam.model.name == "PINHOLE"
    assert rec.num_images() == 5 and rec.num_points3D() == 0
    assert read_depth_png(root / "gt" / "depth" / "im0.png").dtype == np.float32


def test_sample_pair_contract():
    seed = split_seeds("val", 1, offset=7)[0]
    assert split_of(seed) == "val" and split_of(split_seeds("train", 1)[0]) == "train"
    p = sample_pair(seed, size=(640, 480), overlap=(0.2, 0.6))
    assert p["image0"].shape == (480, 640, 3) and p["image0"].dtype == np.uint8
    assert p["image1"].shape == (480, 640, 3)
    assert p["depth0"].shape == (480, 640) and p["depth0"].dtype == np.float32
    assert p["K0"].shape == (3, 3) and p["T_0to1"].shape == (4, 4)
    assert 0.2 <= p["overlap"] <= 0.6 and isinstance(p["scene_id"], str)
    np.testing.assert_allclose(p["T_0to1"], relative_pose(p["cam_from_world0"], p["cam_from_world1"]), atol=1e-12)
    # correspondences are cycle consistent and cover roughly the reported overlap
    ys, xs = np.mgrid[0:480:8, 0:640:8]
    pts = np.stack([xs.ravel(), ys.ravel()], 1).astype(float)
    p1, v = correspond(pts, p["depth0"], p["depth1"], p["K0"], p["K1"], p["T_0to1"])
    assert abs(v.mean() - p["overlap"]) < 0.5 and v.sum() > 100
    back, vb = correspond(p1[v], p["depth1"], p["depth0"], p["K1"], p["K0"], np.linalg.inv(p["T_0to1"]))
    assert vb.mean() > 0.95
    err = np.linalg.norm(back[vb] - pts[v][vb], axis=1)
    # exact on planes; creases and depth edges (interpolated or nearest depth) cost up to a pixel
    assert np.median(err) < 1e-4 and np.percentile(err, 95) < 0.01 and err.max() < 1.5
    # deterministic from the seed
    q = sample_pair(seed, size=(640, 480), overlap=(0.2, 0.6))
    assert np.array_equal(p["image0"], q["image0"]) and np.array_equal(p["depth1"], q["depth1"])


def test_sample_pair_832_square():
    p = sample_pair(split_seeds("val", 1, offset=3)[0], size=(832, 832), overlap=(0.1, 0.7))
    assert p["image0"].shape == (832, 832, 3) and p["depth1"].shape == (832, 832)
    assert (p["depth0"] > 0).mean() >= 0.6


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


@pytest.mark.parametrize("name", ["demo", "hard"])
def test_shipped_scene_is_complete(name):
    root = SAMPLES / name
    if not (root / "gt" / "colmap_text" / "images.txt").is_file():
        pytest.skip(f"{root} not generated")
    size = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
    assert size < 10e6
    assert (root / "README.md").is_file()
    gt = read_scene_gt(root)
    assert 12 <= len(gt) <= 20
    images = sorted(p.name for p in (root / "images").glob("*.png"))
    assert images == sorted(gt)
    for g in gt.values():
        assert g["size"] == (640, 480) and g["depth"].shape == (480, 640)
        assert (g["depth"] > 0).mean() > 0.99  # closed rooms: every pixel sees a surface


def test_shipped_scene_regenerates(tmp_path):
    """One view of the hard scene (cheap textures) plus the whole GT model, regenerated from the seed:
    the geometry files token for token (numbers within 1e-12), the rendered image and depth map within the
    tolerances above."""
    from sem_sfm.scenes.library import write_scene

    root = SAMPLES / "hard"
    if not (root / "images" / "view_000.png").is_file():
        pytest.skip(f"{root} not generated")
    out = write_scene("hard", tmp_path / "hard", only=[0])
    for rel in ["images/view_000.png", "gt/depth/view_000.png", "gt/colmap_text/cameras.txt",
                "gt/colmap_text/images.txt", "gt/colmap_text/points3D.txt", "gt/scene.json"]:
        assert scene_file_difference(out / rel, root / rel) is None, (rel, scene_file_difference(out / rel, root / rel))



def test_principal_point_variant(tmp_path):
    """A variant with the principal point off the centre: the model's K says so, the scene records it, the same
    view's depth is that of the centred render shifted by the offset (same poses), and the sample scenes'
    own command refuses to write variants over them."""
    import importlib.util
    import json

    from sem_sfm.scenes.gt import read_scene_gt
    from sem_sfm.scenes.library import write_scene

    spec = importlib.util.spec_from_file_location("make_sample_scenes", REPO / "pipelines" / "make_sample_scenes.py")
    make_sample_scenes = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(make_sample_scenes)

    size = (96, 72)
    off = write_scene("hard", tmp_path / "off", size=size, only=[0], pp_offset=(0.0625, -0.125))
    ctr = write_scene("hard", tmp_path / "ctr", size=size, only=[0])
    g_off, g_ctr = (read_scene_gt(root, load_depth=False)["view_000.png"] for root in (off, ctr))
    assert g_off["K"][0, 2] == pytest.approx((96 - 1) / 2 + 6.0) and g_off["K"][1, 2] == pytest.approx((72 - 1) / 2 - 9.0)
    np.testing.assert_allclose(g_off["cam_from_world"], g_ctr["cam_from_world"])
    assert json.loads((off / "gt" / "scene.json").read_text())["pp_offset"] == [0.0625, -0.125]
    assert "pp_offset" not in json.loads((ctr / "gt" / "scene.json").read_text())
    # the centred view's depth at (u, v) is the variant's at (u + 6, v - 9): the image moved with the point
    d_off, d_ctr = (read_depth_png(root / "gt" / "depth" / "view_000.png") for root in (off, ctr))
    np.testing.assert_allclose(d_off[2:60, 16:80], d_ctr[11:69, 10:74], atol=1e-3)
    with pytest.raises(SystemExit):
        make_sample_scenes.main(["--scenes", "hard", "--pp_offset", "0.01", "0.01"])


def test_pixel_comparison_catches_another_render(tmp_path):
    """The tolerant comparison is not blind: view 1 of the scene is not 'the same' as view 0, one
    changed depth value is caught, and a geometry file's text and numbers are compared."""
    root = SAMPLES / "hard"
    if not (root / "images" / "view_001.png").is_file():
        pytest.skip(f"{root} not generated")
    assert scene_file_difference(root / "images/view_001.png", root / "images/view_000.png")
    assert scene_file_difference(root / "gt/depth/view_001.png", root / "gt/depth/view_000.png")
    d = read_depth_png(root / "gt/depth/view_000.png")
    ys, xs = np.nonzero(d > 0)
    d[ys[0], xs[0]] += 0.05  # 50 mm
    (tmp_path / "gt" / "depth").mkdir(parents=True)
    write_depth_png(tmp_path / "gt" / "depth" / "view_000.png", d)
    assert "depth differs" in scene_file_difference(tmp_path / "gt/depth/view_000.png", root / "gt/depth/view_000.png")
    (tmp_path / "gt" / "scene.json").write_text((root / "gt" / "scene.json").read_text() + " ")
    assert scene_file_difference(tmp_path / "gt/scene.json", root / "gt/scene.json") == "bytes differ"
    # poses: a last-digit difference (another CPU) is the same scene, a moved camera or a renamed view is not
    lines = (root / "gt/colmap_text/images.txt").read_text().split("\n")
    k = next(i for i, ln in enumerate(lines) if ln.endswith("view_000.png"))
    (tmp_path / "gt" / "colmap_text").mkdir()
    moved = tmp_path / "gt/colmap_text/images.txt"
    for change, same in ((lambda t: t[:-1] + [repr(float(t[-1]) * (1 + 1e-15))], True),
                         (lambda t: t[:-1] + [repr(float(t[-1]) + 1e-6)], False)):
        fields = lines[k].split(" ")
        moved.write_text("\n".join(lines[:k] + [" ".join(change(fields[:8]) + fields[8:])] + lines[k + 1:]))
        assert (scene_file_difference(moved, root / "gt/colmap_text/images.txt") is None) == same
    moved.write_text("\n".join(lines[:k] + [lines[k].replace("view_000.png", "view_009.png")] + lines[k + 1:]))
    assert scene_file_difference(moved, root / "gt/colmap_text/images.txt") == "bytes differ"


@pytest.mark.slow
def test_make_sample_scenes_check_all():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, str(REPO / "pipelines" / "make_sample_scenes.py"), "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


@pytest.mark.slow
def test_sift_reconstructs_demo_and_struggles_on_hard(tmp_path):
    from sem_sfm.evaluate import evaluate_model
    from sem_sfm.sift import run_sift

    res = {}
    for name in ("demo", "hard"):
        root = SAMPLES / name
        if not (root / "images").is_dir():
            pytest.skip(f"{root} not generated")
        try:
            run_sift(root / "images", tmp_path / name)
            res[name] = evaluate_model(tmp_path / name, root / "gt" / "colmap_text")
        except Exception:  # nothing reconstructed
            res[name] = {"num_registered": 0, "auc": {"5": 0.0}}
    assert res["demo"]["num_registered"] == 16 and res["demo"]["auc"]["5"] >= 80
    assert res["hard"]["num_registered"] < 16 or res["hard"]["auc"]["5"] < 50


def test_photo_textures_from_a_folder(tmp_path):
    """Surfaces textured from a folder of photos (here: pure red and pure blue 'photos')."""
    import cv2

    from sem_sfm.scenes.generate import make_scene

    for i, bgr in enumerate([(0, 0, 255), (255, 0, 0)]):
        img = np.zeros((90, 120, 3), np.uint8)
        img[:] = bgr
        cv2.imwrite(str(tmp_path / f"p{i}.png"), img)
    layout = make_scene("room", np.random.default_rng(5), photo_share=1.0)
    kinds = {p.material.texture[0] for p in layout.scene.primitives}
    assert kinds == {"photo"}
    bank = TextureBank(photo_folder=tmp_path, size=64)
    K = intrinsics(SIZE, 60.0)
    rng = np.random.default_rng(0)
    T = look_at(layout.sample_eye(rng), layout.sample_target(rng))
    image, depth = render(layout.scene, bank, K, T, SIZE)
    assert (depth > 0).all()
    assert image[..., 1].max() == 0  # no green anywhere: every colour comes from the photos
    assert image[..., 0].max() > 50 and image[..., 2].max() > 50  # both photos are used


def test_camera_paths_look_where_they_should():
    from sem_sfm.scenes import camera_center, orbit, random_wide_baseline, walk

    K = intrinsics((640, 480), 60.0)
    for T in orbit((1, 2, 0), 4.0, 1.5, 8, target=(1, 2, 0.5)):
        x = K @ (T[:3, :3] @ np.array([1, 2, 0.5]) + T[:3, 3])
        np.testing.assert_allclose(x[:2] / x[2], K[:2, 2], atol=1e-9)  # target at the principal point
        assert abs(np.linalg.norm(camera_center(T)[:2] - [1, 2]) - 4.0) < 1e-9
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert (T[:3, :3] @ np.array([0, 0, 1.0]))[1] < 0  # world up is image up (y down)
    poses = walk([(0, 0), (10, 0), (10, 5)], 11, eye_height=1.6)
    centres = np.array([camera_center(T) for T in poses])
    np.testing.assert_allclose(centres[:, 2], 1.6, atol=1e-9)
    np.testing.assert_allclose(centres[0], [0, 0, 1.6], atol=1e-9)
    np.testing.assert_allclose(centres[-1], [10, 5, 1.6], atol=1e-9)
    assert (poses[0][2, :3] @ np.array([1.0, 0, 0])) > 0.99  # first camera looks along the first segment
    rng = np.random.default_rng(0)
    wide = random_wide_baseline(rng, (-5, -5, 1), (5, 5, 2), (0, 0, 1), 6)
    c = np.array([camera_center(T) for T in wide])
    assert (c >= [-5, -5, 1]).all() and (c <= [5, 5, 2]).all() and np.ptp(c[:, 0]) > 2


def test_camera_effects_change_pixels_not_geometry(bank):
    sc = _wall_scene(kind="plain", ambient=1.0)
    K = intrinsics((160, 120), 60.0)
    T = look_at((0, -1, 1.5), (0, 3, 1.5))
    plain, d0 = render(sc, bank, K, T, (160, 120), CameraEffects.none())
    dark, d1 = render(sc, bank, K, T, (160, 120), CameraEffects(exposure=0.5, vignetting=0.5))
    noisy, d2 = render(sc, bank, K, T, (160, 120), CameraEffects(noise_sigma=0.05, noise_seed=3, blur_sigma=1.0))
    assert np.array_equal(d0, d1) and np.array_equal(d0, d2)
    p, d = plain.astype(float), dark.astype(float)
    assert abs(d[55:65, 75:85].mean() / p[55:65, 75:85].mean() - 0.5) < 0.03  # exposure at the centre
    assert d[:5, :5].mean() / p[:5, :5].mean() < 0.3  # vignetting darkens the corners further
    assert 5 < np.abs(noisy.astype(float) - p).mean() < 20  # about 0.05 * 255 * 0.8 of noise


def test_bad_inputs_raise_user_errors(tmp_path):
    from sem_sfm.errors import SemSfmError
    from sem_sfm.scenes.library import write_scene

    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "keep.txt").write_text("user data")
    with pytest.raises(SemSfmError, match="overwrite"):
        write_scene("demo", tmp_path / "busy")
    assert (tmp_path / "busy" / "keep.txt").read_text() == "user data"
    with pytest.raises(SemSfmError, match="unknown scene"):
        write_scene("nope", tmp_path / "x")
    with pytest.raises(SemSfmError, match="images.txt"):
        read_scene_gt(tmp_path / "busy")
    with pytest.raises(SemSfmError, match="16-bit"):
        (tmp_path / "d.png").write_bytes(b"")
        read_depth_png(tmp_path / "d.png")

"""pipelines/bench_scale.py's scene: a rendered street capture with exact ground truth, views local along the path."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipelines"))

import bench_scale  # noqa: E402


def test_street_scene_renders_with_ground_truth(tmp_path):
    import pycolmap

    views = bench_scale.render_scene(tmp_path / "scene", 6, (96, 72), 0.25)
    images, gt = bench_scale.subset(tmp_path / "scene", views, 4, tmp_path / "n4")
    assert sorted(p.name for p in images.iterdir()) == [f"view_{i:04d}.png" for i in range(4)]
    assert all((images / v["name"]).resolve().is_file() for v in views[:4])
    model = pycolmap.Reconstruction(str(gt))
    assert model.num_images() == 4
    centres = {im.name: im.projection_center() for im in model.images.values()}
    xs = np.array([centres[f"view_{i:04d}.png"][0] for i in range(4)])
    np.testing.assert_allclose(np.diff(xs), 0.25, atol=1e-6)  # one view every spacing metres along the street
    # a second call with the same settings reuses the rendered images
    mtime = (tmp_path / "scene" / "images" / "view_0000.png").stat().st_mtime_ns
    bench_scale.render_scene(tmp_path / "scene", 6, (96, 72), 0.25)
    assert (tmp_path / "scene" / "images" / "view_0000.png").stat().st_mtime_ns == mtime


def test_neighbour_spread_counts_index_distances(tmp_path):
    p = tmp_path / "pairs.txt"
    p.write_text("view_0000.png view_0001.png\nview_0003.png view_0001.png\nview_0010.png view_0002.png\n")
    got = bench_scale.neighbour_spread(p)
    assert got["pairs"] == 3 and got["median_index_distance"] == 2.0


def test_verified_pairs_against_the_rendered_truth(tmp_path):
    """True correspondences are counted right; the same points moved 10 px along the street (what a copy of a
    facade gives) are counted wrong, pair by pair."""
    import pycolmap

    from sem_sfm.database import create_database
    from sem_sfm.scenes.gt import correspond, relative_pose

    views = bench_scale.render_scene(tmp_path / "scene", 3, (160, 120), 0.25)
    depth = {v["name"]: np.load(bench_scale.depth_file(tmp_path / "scene", v["name"])) for v in views}
    db_path = create_database(tmp_path / "scene" / "images", tmp_path / "database.db")
    ys, xs = np.mgrid[10:110:10, 10:150:10]
    grid = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    db = pycolmap.Database.open(str(db_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        a, b, c = (v["name"] for v in views)
        p_ab, ok_ab = correspond(grid, depth[a], depth[b], views[0]["K"], views[1]["K"],
                                 relative_pose(views[0]["cam_from_world"], views[1]["cam_from_world"]))
        p_ac, ok_ac = correspond(grid, depth[a], depth[c], views[0]["K"], views[2]["K"],
                                 relative_pose(views[0]["cam_from_world"], views[2]["cam_from_world"]))
        ok = ok_ab & ok_ac
        assert ok.sum() > 50
        x_a, x_b, x_c = grid[ok], p_ab[ok], p_ac[ok] + [10.0, 0.0]  # a -> c slid along the rows
        n = len(x_a)
        db.write_keypoints(ids[a], (x_a + 0.5).astype(np.float32))  # COLMAP's pixel corner
        db.write_keypoints(ids[b], (x_b + 0.5).astype(np.float32))
        db.write_keypoints(ids[c], (x_c + 0.5).astype(np.float32))
        for other in (b, c):
            tvg = pycolmap.TwoViewGeometry()
            tvg.config = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
            tvg.inlier_matches = np.stack([np.arange(n), np.arange(n)], 1).astype(np.uint32)
            db.write_two_view_geometry(ids[a], ids[other], tvg)
    finally:
        db.close()
    got = bench_scale.verified_against_truth(db_path, tmp_path / "scene", views)
    assert got["pairs"] == 2 and got["inliers"] == 2 * n
    assert got["wrong_pairs"] == 1 and got["largest_wrong_pairs"][0][:3] == [a, c, n]
    assert got["largest_wrong_pairs"][0][3] > 0.9
    assert 0.45 <= got["wrong_inlier_share"] <= 0.55  # the true pair's inliers (nearly) all right
    assert bench_scale.verified_against_truth(tmp_path / "none.db", tmp_path / "scene", views) is None


def test_retrieval_benchmark_scores_a_cut_capture():
    """pipelines/bench_retrieval.py's street scores: descriptors of 100 views along a line (each most like its
    neighbours), then the same with views 80-89 given the descriptors of views 0-9 (copies far away)."""
    import bench_retrieval

    names = [f"view_{i:04d}.png" for i in range(100)]
    t = np.arange(100) / 100.0
    desc = np.stack([np.cos(t), np.sin(t)], 1)  # angle grows along the capture: nearest by cosine = nearest in views
    got = bench_retrieval.street_scores(names, desc, 4)
    assert got == {"pairs": got["pairs"], "far": 0, "pieces": 1, "worst_next": 1}  # next view: first or second
    cut = desc.copy()
    cut[80:90] = desc[0:10] + 1e-4 * np.arange(10)[:, None]  # the copies (not quite equal)
    cut /= np.linalg.norm(cut, axis=1, keepdims=True)
    got = bench_retrieval.street_scores(names, cut, 4)
    assert got["far"] > 0 and got["pieces"] >= 2 and got["worst_next"] > 10, got

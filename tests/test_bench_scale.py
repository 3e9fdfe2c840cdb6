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

"""sem_sfm.refine, scale-aware: observations of images larger than the one SEM matched (coarse to fine).

The demo's first 4 views are enlarged 3x (1920x1440, bilinear): SEM would have matched them at 640 px,
so its errors there are 3x larger in original pixels. The exact correspondences of the rendered scene
are scaled alike (``x' = 3 (x + 0.5) - 0.5``). Observations are perturbed by 4 px of Gaussian noise per
axis (median 4.7 px: the 1-2 px errors of a 640-px match, times 3), beyond the single-level search's
4-px window and bound: it refuses most of them, while the coarse-to-fine search (levels at 3 and 1.5 px
steps, then the 1-px and the quarter-pixel ones) accepts most and brings them to within a fraction of
a pixel. At 640 px (``f = 1``) the setting changes nothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_refine import _tracks, _truth

REPO = Path(__file__).resolve().parents[1]
UP = 3
NOISE = 4.0


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """(demo image folder, ground truth of its first 4 views), the committed scene else a small rendering."""
    from sem_sfm.scenes.gt import read_scene_gt

    demo = REPO / "sample_scenes" / "demo"
    if (demo / "gt" / "colmap_text" / "images.txt").is_file():
        return demo / "images", dict(sorted(read_scene_gt(demo).items())[:4])
    from sem_sfm.scenes.library import write_scene

    out = tmp_path_factory.mktemp("demo")
    write_scene("demo", out, n_views=4, overwrite=True)  # 640x480, the size SEM matches at
    return out / "images", dict(sorted(read_scene_gt(out).items())[:4])


@pytest.fixture(scope="module")
def large(demo, tmp_path_factory):
    """(folder of the 4 views enlarged 3x, views, true positions {view: (N, 2)} in the enlarged images)."""
    import cv2

    from sem_sfm.images import read_image

    images, gt = demo
    views = sorted(gt)
    out = tmp_path_factory.mktemp("large")
    for v in views:
        g = read_image(images / v, grayscale=True)
        h, w = g.shape
        cv2.imwrite(str(out / v), cv2.resize(g, (w * UP, h * UP), interpolation=cv2.INTER_LINEAR))
    _, truth = _truth(gt, step=14)
    return out, views, {v: UP * (p + 0.5) - 0.5 for v, p in truth.items()}


def _refine(images, views, tracks, fmaps, **over):
    from sem_sfm.config import from_dict
    from sem_sfm.refine import RefineConfig, feature_extractor, refine_tracks

    conf = from_dict(RefineConfig, {"join_radius": 0.0, **over})
    ex = feature_extractor(conf)
    return conf, refine_tracks(views, *tracks, fmaps=fmaps, conf=conf, extract=lambda i: ex(images / views[i]))


def _errors(res, views, truth):
    return np.concatenate([np.linalg.norm(res.keypoints[v][res.new_index[v]] - truth[v], axis=1) for v in views[1:]])


def test_coarse_to_fine_recovers_errors_of_a_downscaled_match(large):
    from sem_sfm.refine import matcher_factor

    images, views, truth = large
    tracks = _tracks(views, truth, noise=NOISE)
    kp = tracks[0]
    before = np.concatenate([np.linalg.norm(kp[v] - truth[v], axis=1) for v in views[1:]])
    assert len(truth[views[0]]) >= 150 and np.median(before) > 4.0
    fmaps = {}  # the dense maps are shared by both runs (the coarse levels are made on demand and kept)
    old_conf, old = _refine(images, views, tracks, fmaps, coarse_to_fine=False)
    conf, new = _refine(images, views, tracks, fmaps)
    assert matcher_factor(fmaps[1].size, conf) == UP
    n_jobs = len(before)
    # the single-level search refuses most (the error is beyond its 4-px window and bound) ...
    assert old.stats["refused"] > 0.5 * n_jobs, old.stats
    # ... the coarse-to-fine one accepts most and brings them to a fraction of a pixel of the truth (these
    # images hold no detail beyond 640 px: 0.7 px here is 0.23 px of the image SEM saw)
    after = _errors(new, views, truth)
    moved = np.concatenate([np.linalg.norm(new.moves[v], axis=1) > 0 for v in views[1:]])
    assert new.stats["refused"] < 0.35 * n_jobs, new.stats
    assert np.median(after) <= 0.3 * np.median(before), np.median(after)
    assert np.median(after) <= 0.5 * np.median(_errors(old, views, truth))
    assert np.median(after[moved]) < 0.85, np.median(after[moved])
    assert np.mean(after < 1.0) > 0.45
    # the reference never moves; moves stay within max_move times the scale factor
    assert np.abs(new.moves[views[0]]).max() == 0.0
    for v in views[1:]:
        assert np.linalg.norm(new.moves[v], axis=1).max() <= conf.max_move * UP + 1e-4
        assert np.linalg.norm(old.moves[v], axis=1).max() <= old_conf.max_move + 1e-4
    assert new.stats["tracks_after"] == len(truth[views[0]]) and new.stats["conflicting_after"] == 0


def test_images_at_the_matching_size_are_refined_as_before(demo):
    """At 640 px (the size SEM matched) the scale-aware setting changes nothing, bit for bit."""


    images, gt = demo
    views = sorted(gt)
    _, truth = _truth(gt, step=20)
    tracks = _tracks(views, truth, noise=1.5)
    fmaps = {}
    _, off = _refine(images, views, tracks, fmaps, coarse_to_fine=False, join_radius=3.0)
    _, on = _refine(images, views, tracks, fmaps, join_radius=3.0, scale_joins=True)
    assert on.stats["moved"] > 0.4 * on.stats["observations"]  # (a quarter are the unmoved references)
    for v in views:
        assert np.array_equal(on.keypoints[v], off.keypoints[v])
        assert np.array_equal(on.new_index[v], off.new_index[v])
    assert all(np.array_equal(on.matches[k], off.matches[k]) for k in off.matches)
    assert not any(fm.levels for fm in fmaps.values())  # no coarse level was made

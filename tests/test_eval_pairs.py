"""pipelines/eval_pairs.py: the SIFT yardstick's feature cache must never serve one image's features for another."""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipelines"))

import eval_pairs  # noqa: E402


def test_sift_cache_is_keyed_on_image_content():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((240, 320)) * 255).astype(np.uint8), (0, 0), 1.5)
    m = eval_pairs.SIFTMatcher(max_size=1600)
    xy_a, _ = m.features(img)
    # a different image in the same buffer (what numpy does when a freed array's memory is reused)
    img[:] = np.ascontiguousarray(img[::-1, ::-1])
    xy_b, _ = m.features(img)
    ref, _ = m._features(img)
    np.testing.assert_array_equal(xy_b, ref)
    assert len(xy_a) != len(xy_b) or not np.allclose(np.sort(xy_a, 0), np.sort(xy_b, 0))


def test_checkpoint_overrides_are_typed_and_strict():
    model, match = eval_pairs.parse_overrides(
        "coarse_threshold=0.05,border_rm=1,min_cell_std=0,rotation_search=true,upsample=0,resize_max=480")
    assert model == {"coarse_threshold": 0.05, "border_rm": 1}
    assert match == {"min_cell_std": 0.0, "rotation_search": True, "upsample": False, "resize_max": 480}
    import pytest

    from sem_sfm.config import ConfigError

    with pytest.raises(ConfigError, match="unknown SEMConfig/MatchConfig field"):
        eval_pairs.parse_overrides("coarse_treshold=0.05")
    with pytest.raises(ConfigError, match="true/false"):
        eval_pairs.parse_overrides("rotation_search=yes please")


def test_pose_auc_runs_ransac_on_shuffled_matches():
    """Several RANSAC runs per pair, each on another order of the same matches; the AUC is over all runs."""
    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    X = np.c_[rng.uniform(-1, 1, (300, 2)), rng.uniform(4, 6, 300)]
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 0.2]
    x0 = X @ K.T
    x1 = (X + T[:3, 3]) @ K.T
    kp0, kp1 = x0[:, :2] / x0[:, 2:], x1[:, :2] / x1[:, 2:] + rng.normal(0, 0.2, (300, 2))

    class Fixed:
        name, is_sem = "fixed", False

        def __call__(self, a, b):
            return kp0, kp1, np.ones(len(kp0))

    img = np.zeros((240, 320), np.uint8)
    results: dict = {}
    eval_pairs.eval_pose([Fixed()], [("p", img, img, K, K, T, None)], "set", results, reps=4)
    row = results["set"]["fixed"]["per_pair"][0]
    assert len(row["errors"]) == 4 and row["error"] == row["errors"][0]
    # OpenCV's 5-point RANSAC keeps a minimal-sample model (no refit): errors of a few degrees, varying by run
    assert all(np.isfinite(row["errors"])) and max(row["errors"]) < 10 and np.median(row["errors"]) < 4
    assert len(set(row["errors"])) > 1
    assert results["set"]["fixed"]["auc20"] > 60


def test_pinhole_view_undistorts_to_the_pinhole_image():
    """The pseudo-GT cameras have radial distortion: keypoints are moved to where the pinhole K sees their rays."""
    import pycolmap

    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 800.0, 1000, 700)
    cam.params = [800.0, 497.0, 352.0, -0.08]
    K, undistort = eval_pairs.pinhole_view(cam)
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.5, 0.5, (50, 2)), np.ones(50)]  # rays
    seen = np.asarray(cam.img_from_cam(X), np.float64) - 0.5  # distorted pixel-centre keypoints
    ideal = X @ K.T
    np.testing.assert_allclose(undistort(seen), ideal[:, :2] / ideal[:, 2:], atol=1e-6)
    assert np.abs(seen - ideal[:, :2] / ideal[:, 2:]).max() > 5  # the distortion is not negligible here
    assert undistort(np.zeros((0, 2))).shape == (0, 2)

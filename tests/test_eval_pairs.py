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
    assert eval_pairs.parse_overrides("coarse_threshold=0.05,border_rm=1,min_cell_std=0") == {
        "coarse_threshold": 0.05, "border_rm": 1, "min_cell_std": 0.0}
    import pytest

    from sem_sfm.config import ConfigError

    with pytest.raises(ConfigError, match="unknown SEMConfig field"):
        eval_pairs.parse_overrides("coarse_treshold=0.05")

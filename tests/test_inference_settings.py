"""The pipeline's inference settings of the network (``sem_sfm.match.apply_inference_settings``).

* The early exit (``SEMConfig.exit_confident``, ``MatchConfig.exit_confident``): a pair whose initial global matching
  M_0 holds too few confident pairs ends there with no matches; every other pair is matched exactly as without the
  exit, alone or batched with pairs that exit.
* ``MatchConfig.iterations``: the first N of the checkpoint's trained epipolar iterations; checkpoints still record
  the trained architecture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from sem_sfm.config import ConfigError, replace
from sem_sfm.match import MatchConfig, find_default_checkpoint, load_model
from sem_sfm.model.config import get_config

DEMO = Path(__file__).resolve().parents[1] / "sample_scenes" / "demo" / "images"
pytestmark = pytest.mark.skipif(find_default_checkpoint() is None, reason="needs the shipped weights")


def _image(i: int) -> torch.Tensor:
    g = cv2.imread(str(DEMO / f"view_{i:03d}.png"), cv2.IMREAD_GRAYSCALE)
    g = cv2.resize(g, (320, 240), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(g.astype(np.float32) / 255.0)[None, None]


@pytest.fixture(scope="module")
def runs():
    """The shipped weights on a neighbouring demo pair (0-1) and a pair across the ring (0-8), exit off."""
    torch.set_num_threads(1)
    model = load_model(replace(MatchConfig(), exit_confident=0), "cpu")
    pairs = {"near": (_image(0), _image(1)), "far": (_image(0), _image(8))}
    outs = {}
    with torch.inference_mode():
        for k, (a, b) in pairs.items():
            outs[k] = model({"image0": a, "image1": b})
    return model, pairs, outs


def _forward(model, exit_confident: int, a, b):
    model.conf = replace(model.conf, exit_confident=exit_confident)
    try:
        with torch.inference_mode():
            return model({"image0": a, "image1": b})
    finally:
        model.conf = replace(model.conf, exit_confident=0)


def test_the_exit_ends_exactly_the_pairs_below_the_threshold(runs):
    model, pairs, outs = runs
    near, far = int(outs["near"]["num_confident"][0, 0]), int(outs["far"]["num_confident"][0, 0])
    assert near > far, (near, far)  # the neighbours share much more than views across the ring
    assert outs["far"]["keypoints0"].shape[0] > 0  # without the exit the far pair still keeps matches
    th = (near + far) // 2 + 1
    for k in ("near", "far"):
        out = _forward(model, th, *pairs[k])
        ref = outs[k]
        if k == "far":
            assert out["early_exit"].tolist() == [True]
            assert out["fallbacks"]["early_exit"] == 1
            assert out["keypoints0"].shape == (0, 2) and out["keypoints1"].shape == (0, 2)
            assert out["confidence"].shape == (0,) and out["fine_std"].shape == (0,)
            assert int(out["num_confident"][0, 0]) == far  # M_0's count is still reported
            assert not bool(out["fallback"].any())
        else:  # above the threshold: the same matches, bit for bit
            assert out["early_exit"].tolist() == [False] and out["fallbacks"]["early_exit"] == 0
            for key in ("keypoints0", "keypoints1", "confidence", "fine_std", "num_confident"):
                torch.testing.assert_close(out[key], ref[key], rtol=0, atol=0)


def test_a_batch_with_one_exiting_pair_keeps_the_other_pairs_matches(runs):
    model, pairs, outs = runs
    near, far = int(outs["near"]["num_confident"][0, 0]), int(outs["far"]["num_confident"][0, 0])
    a = torch.cat([pairs["near"][0], pairs["far"][0]])
    b = torch.cat([pairs["near"][1], pairs["far"][1]])
    ref = _forward(model, 0, a, b)
    out = _forward(model, (near + far) // 2 + 1, a, b)
    assert out["early_exit"].tolist() == [False, True]
    keep = ref["batch_indexes"] == 0
    assert bool((out["batch_indexes"] == 0).all())
    for key in ("keypoints0", "keypoints1", "confidence"):
        torch.testing.assert_close(out[key], ref[key][keep], rtol=0, atol=0)


def test_the_pipeline_setting_reaches_the_network_and_is_checked():
    model = load_model(replace(MatchConfig(), exit_confident=37), "cpu")
    assert model.conf.exit_confident == 37
    assert load_model(replace(MatchConfig(), exit_confident=0), "cpu").conf.exit_confident == 0
    with pytest.raises(ConfigError, match="exit_confident"):
        get_config("cpu", {"exit_confident": -1})


def test_training_and_ground_truth_never_exit(runs):
    model, pairs, _ = runs
    model.conf = replace(model.conf, exit_confident=10**6)
    try:
        with torch.no_grad():  # ground truth given: every iteration runs (the losses need every M_t)
            out = model({"image0": pairs["far"][0], "image1": pairs["far"][1],
                         "gt_matches": torch.zeros((0, 3), dtype=torch.long)})
    finally:
        model.conf = replace(model.conf, exit_confident=0)
    assert out["early_exit"].tolist() == [False] and "gt_log_probs" in out


def test_iterations_run_the_first_n_of_the_trained_ones(tmp_path, runs):
    from sem_sfm.model.checkpoint import read_checkpoint, save_checkpoint
    from sem_sfm.model.sem import SEM

    model, pairs, _ = runs
    assert MatchConfig().iterations == 0 and model.trained_iterations == model.conf.num_iterations == 2
    full = model
    model = load_model(replace(MatchConfig(), iterations=1, exit_confident=0), "cpu")
    assert model.conf.num_iterations == 1 and model.trained_iterations == 2
    with pytest.raises(ConfigError, match="iterations=3"):
        load_model(replace(MatchConfig(), iterations=3), "cpu")
    a, b = pairs["near"]
    with torch.inference_mode():
        one, two = model({"image0": a, "image1": b}), full({"image0": a, "image1": b})
    assert one["num_confident"].shape == (1, 1) and two["num_confident"].shape == (2, 1)
    # the same network up to M_1: the second iteration's input is the first's output
    assert int(one["num_confident"][0, 0]) == int(two["num_confident"][0, 0])
    # a model run with one iteration still saves (and reloads) as the two-iteration network it is
    path = save_checkpoint(model, tmp_path / "w.pt", half=True)
    assert read_checkpoint(path)["config"]["num_iterations"] == 2
    assert SEM.from_checkpoint(path).trained_iterations == 2


def test_calibration_script_prints_and_records_its_threshold(tmp_path, capsys):
    """``pipelines/calibrate_early_exit.py`` on a handful of val pairs: the threshold follows its stated rule, and
    the pairs that go on keep their matches (the script checks it and fails otherwise)."""
    import json
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipelines"))
    import calibrate_early_exit

    rc = calibrate_early_exit.main(["--true_pairs", "2", "--weak_pairs", "1", "--unrelated_pairs", "2",
                                    "--size", "320", "240", "--threads", "1", "--cache", str(tmp_path / "cache"),
                                    "--output_path", str(tmp_path / "out")])
    assert rc == 0
    res = json.loads((tmp_path / "out" / "results.json").read_text())
    rows = res["pairs"]
    assert len(rows) == 5 and {r["kind"] for r in rows} == {"true", "weak", "unrelated"}
    verified = [r["m0_confident"] for r in rows if r["inliers"] >= 50]
    expected = max(16, min(verified) // 2) if verified else 16
    assert res["threshold"] == expected
    for r in rows:
        assert r["ended"] == (r["m0_confident"] < expected) and r["same_matches"]
        assert 0 <= r["m0_inliers"] <= r["m0_confident"]
    # the ground-truth check: most of a verified true pair's matches are right; an unrelated pair has none
    for r in rows:
        if r["kind"] == "true" and r["inliers"] >= 50:
            assert r["correct"] >= 0.5 * r["matches"], r
        if r["kind"] == "unrelated":
            assert r["correct"] == 0
    out = capsys.readouterr().out
    assert f"exit_confident = {expected}" in out
    assert res["table"]["true"]["sound"] == sum(1 for r in rows if r["kind"] == "true" and r["inliers"] >= 50
                                                and r["correct"] >= 50)


def test_calibration_ground_truth_geometry_of_an_enlarged_render():
    """The calibration's ground-truth geometry: points projected by two cameras (intrinsics of a 320x240 render
    enlarged to 640x480, pixel-centre origin) lie on the epipolar lines of its F; points moved 3 px off them do
    not."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipelines"))
    from calibrate_early_exit import fundamental_of, scale_intrinsics

    from sem_sfm.geometry import epipolar_distances

    rng = np.random.default_rng(0)
    K = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])
    K2 = scale_intrinsics(K, 2.0, 2.0)
    assert np.allclose(K2, [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    # 320x240 -> 640x400: each axis its own factor (a skew term would scale with x)
    assert np.allclose(scale_intrinsics(K, 2.0, 400 / 240), [[500, 0, 319.5], [0, 250 * 400 / 240, 199.5], [0, 0, 1]])
    a = np.deg2rad(12.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [-0.8, 0.1, 0.2]
    X = np.c_[rng.uniform(-2, 2, (50, 2)), rng.uniform(4, 8, 50)]
    x0 = X @ K2.T
    x0 = x0[:, :2] / x0[:, 2:]
    Y = X @ R.T + T[:3, 3]
    x1 = Y @ K2.T
    x1 = x1[:, :2] / x1[:, 2:]
    F = fundamental_of(K2, K2, T)
    assert epipolar_distances(F, x0, x1).max() < 1e-6
    # move image 1's points 3 px along the normal of their epipolar line
    l1 = np.c_[x0, np.ones(50)] @ F.T
    n = l1[:, :2] / np.hypot(l1[:, 0], l1[:, 1])[:, None]
    d = epipolar_distances(F, x0, x1 + 3.0 * n)
    assert d.min() > 2.0 and np.median(d) < 4.0
    assert np.median(epipolar_distances(fundamental_of(K, K, T), x0, x1)) > 5.0  # the intrinsics not enlarged: off


def test_the_stage_table_says_how_many_pairs_ended():
    from sem_sfm.reconstruct import match_summary

    line = match_summary({"pairs_per_second": 1.0, "mean_matches_this_run": 269,
                          "fallbacks_this_run": {"ok": 200, "early_exit": 3}})
    assert line == "1.00 pairs/s, 269 matches/pair, 3 ended after M_0 (exit_confident) (last run)"
    assert "ended" not in match_summary({"pairs_per_second": 1.0, "fallbacks_this_run": {"early_exit": 0}})

"""The full-resolution fine stage (MatchConfig.highres, sem_sfm.highres) on a rendered scene with exact ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

REPO = Path(__file__).resolve().parents[1]
PAIRS = [("view_000.png", "view_001.png"), ("view_001.png", "view_002.png")]


def test_sample_windows_equals_gather_at_integer_centres():
    from sem_sfm.model.fine import gather_windows, sample_windows

    g = torch.Generator().manual_seed(0)
    feat = torch.randn(1, 6, 20, 28, generator=g)
    cells = torch.tensor([0, 3, 17, 27, 34])  # corners and inner cells of the 5 x 7 grid (stride 4)
    ref = gather_windows(feat, 5, torch.zeros_like(cells), cells)
    wc = 7
    centres = torch.stack([cells % wc * 4, cells // wc * 4], dim=-1).float()
    got = sample_windows(feat[0].permute(1, 2, 0), centres, 5)
    assert torch.allclose(got, ref)
    # half a pixel right: the mean of the two neighbours (bilinear), zero beyond the border
    half = sample_windows(feat[0].permute(1, 2, 0), centres + torch.tensor([0.5, 0.0]), 5)
    right = sample_windows(feat[0].permute(1, 2, 0), centres + torch.tensor([1.0, 0.0]), 5)
    assert torch.allclose(half, (got + right) / 2, atol=1e-6)


def test_level_scales():
    from sem_sfm.highres import level_scales

    assert level_scales(4.8, 1.25) == [2.4, 4.8]
    assert level_scales(4.0, 1.25) == [2.0, 4.0]
    assert level_scales(1.6, 1.25) == [1.6]
    assert level_scales(1.2, 1.25) == []
    assert level_scales(1.0, 0.5) == []


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The demo scene rendered at 1280x960, views 0-2 (matched at 320 px: four times smaller)."""
    from sem_sfm.scenes.library import write_scene

    out = tmp_path_factory.mktemp("highres_scene")
    write_scene("demo", out, size=(1280, 960), only=[0, 1, 2], overwrite=True)
    return out


def _errors(scene: Path, raw: Path) -> np.ndarray:
    import sys

    sys.path.insert(0, str(REPO / "pipelines"))
    from bench_highres import truth_distances

    return truth_distances(scene, raw, PAIRS)


def test_highres_moves_matches_towards_the_truth(scene, tmp_path):
    from sem_sfm import h5io
    from sem_sfm.match import MatchConfig, run_match, stage_record

    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in PAIRS))
    base = MatchConfig(resize_max=320)
    off = run_match(scene / "images", pairs, tmp_path / "off.h5", base, progress=False)
    on_conf = MatchConfig(resize_max=320, highres=True)
    on = run_match(scene / "images", pairs, tmp_path / "on.h5", on_conf, progress=False)
    e_off, e_on = _errors(scene, off), _errors(scene, on)
    assert len(e_off) == len(e_on) > 200
    # measured: median 1.6 -> 0.5 px (SEM's pixels are 4 original pixels here)
    assert np.median(e_on) < 0.6 * np.median(e_off)
    assert np.mean(e_on < 1.0) > np.mean(e_off < 1.0) + 0.2
    for a, b in PAIRS:  # the same matches: image 0's points stay, only image 1's move
        k0_off, k1_off, s_off = h5io.read_raw_matches(off, a, b)
        k0_on, k1_on, s_on = h5io.read_raw_matches(on, a, b)
        np.testing.assert_allclose(k0_off, k0_on, atol=1e-3)  # float rounding of CPU threads only
        np.testing.assert_allclose(s_off, s_on, atol=1e-3)
        assert np.abs(k1_on - k1_off).max() <= 2 * 4 * 4 + 1e-3  # two levels, 4 px per axis at most, x4 scale
    # recorded: a different configuration (a cache of the other is never reused) ...
    assert stage_record(on_conf) != stage_record(base)
    # ... while without it the record is the one before the setting existed
    assert not any(k.startswith("highres") for k in stage_record(base)["match"])
    info = __import__("json").loads((tmp_path / "on.json").read_text())
    assert info["highres_this_run"]["pairs"] == len(PAIRS)


def test_highres_without_a_larger_level_changes_nothing(scene, tmp_path):
    """No level above SEM's input (the images, or highres_max, no larger than resize_max): the same matches."""
    from sem_sfm import h5io
    from sem_sfm.match import MatchConfig, run_match

    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in PAIRS[:1]))
    off = run_match(scene / "images", pairs, tmp_path / "off.h5", MatchConfig(resize_max=320), progress=False)
    on = run_match(scene / "images", pairs, tmp_path / "on.h5", MatchConfig(resize_max=320, highres=True,
                                                                            highres_max=320), progress=False)
    for x, y in zip(h5io.read_raw_matches(off, *PAIRS[0]), h5io.read_raw_matches(on, *PAIRS[0])):
        np.testing.assert_allclose(x, y, atol=1e-3)  # float rounding of CPU threads (also between two "off" runs)

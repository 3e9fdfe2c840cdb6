"""The automatic rotation (MatchConfig.auto_rotation, sem_sfm.rotation) on demo views, two of them stored upside down."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from sem_sfm import h5io  # noqa: E402
from sem_sfm.rotation import pair_strength, strong_groups  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "sample_scenes" / "demo"
VIEWS = [f"view_{i:03d}.png" for i in (1, 2, 3, 4, 5)]
TURNED = {"view_004.png", "view_005.png"}  # stored rotated by 180 degrees


def test_strong_groups_and_pair_strength():
    groups = strong_groups(["f", "a", "b", "c", "d", "e"], [("a", "b"), ("b", "c"), ("d", "e"), ("x", "a")])
    assert groups == {"a": 0, "b": 0, "c": 0, "d": 1, "e": 1, "f": 2}  # largest first; f alone; x is not an image
    assert strong_groups(["p", "q"], []) == {"p": 0, "q": 1}  # equal sizes: in the order of the names
    assert pair_strength(np.array([0.2, 0.5, 0.9])) == pytest.approx(1.4)


@pytest.fixture(scope="module")
def turned_views(tmp_path_factory):
    if not (DEMO / "images" / VIEWS[0]).is_file():
        pytest.skip("sample_scenes/demo is missing")
    out = tmp_path_factory.mktemp("turned") / "images"
    out.mkdir()
    for n in VIEWS:
        img = cv2.imread(str(DEMO / "images" / n), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(out / n), np.ascontiguousarray(img[::-1, ::-1]) if n in TURNED else img)
    return out


def _truth_share(raw: Path, pairs) -> dict:
    """Per pair, the share of matches within 3 px of the true correspondence (stored frames)."""
    from sem_sfm.scenes.gt import SceneTruth

    truth = SceneTruth(DEMO)
    out = {}
    for a, b in pairs:
        k0, k1, _ = h5io.read_raw_matches(raw, a, b)
        w, h = truth.views[a]["size"]

        def up(p, n):  # stored (turned) frame -> the rendered frame
            return np.stack([w - 1 - p[:, 0], h - 1 - p[:, 1]], 1) if n in TURNED else p

        pb, ok = truth.carry(a, b, up(k0, a))
        err = np.linalg.norm(pb[ok] - up(k1, b)[ok], axis=1)
        out[(a, b)] = float(np.mean(err < 3.0)) if len(err) else 0.0
    return out


def test_auto_rotation_turns_the_upside_down_views(turned_views, tmp_path):
    from sem_sfm.match import MatchConfig, run_match

    pairs = [(a, b) for i, a in enumerate(VIEWS) for b in VIEWS[i + 1 :]]
    (tmp_path / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    cross = [p for p in pairs if (p[0] in TURNED) != (p[1] in TURNED)]
    plain = run_match(turned_views, tmp_path / "pairs.txt", tmp_path / "plain.h5", MatchConfig(auto_rotation=False),
                      progress=False)
    auto = run_match(turned_views, tmp_path / "pairs.txt", tmp_path / "auto.h5", MatchConfig(), progress=False)
    info = json.loads((tmp_path / "auto.json").read_text())["auto_rotation_this_run"]
    assert info["groups"] == [3, 2]
    assert info["screened"] == len(cross)  # the pairs between the groups, and only those
    assert info["turned"] == {"180": info["turned"]["180"]} and info["turned"]["180"] >= 1
    turned = [p for p in cross if h5io.read_raw_turn(auto, *p) == 2]
    assert len(turned) == info["turned"]["180"]
    for p in turned:
        assert h5io.read_raw_turn(auto, p[1], p[0]) == 2  # either order: -2 = 2
    for p in pairs:
        if p not in turned:
            assert h5io.read_raw_turn(auto, *p) == 0
    # the strong cross pair (views 3 and 4 overlap) is matched right only with the turn
    good_plain, good_auto = _truth_share(plain, cross), _truth_share(auto, cross)
    p34 = ("view_003.png", "view_004.png")
    assert p34 in turned and good_plain[p34] < 0.2 and good_auto[p34] > 0.8
    for p in turned:  # a pair kept turned is matched better than at 0 degrees
        assert good_auto[p] > good_plain[p] + 0.2, (p, good_plain[p], good_auto[p])
    for p in pairs:  # the pairs within a group are the same either way
        if p not in cross:
            np.testing.assert_allclose(h5io.read_raw_matches(plain, *p)[0], h5io.read_raw_matches(auto, *p)[0],
                                       atol=1e-3)
    # a re-run finds the job done: nothing is matched again
    run_match(turned_views, tmp_path / "pairs.txt", tmp_path / "auto.h5", MatchConfig(), progress=False)
    assert h5io.read_attrs(auto)["auto_rotation"] == "done"


def test_auto_rotation_costs_nothing_when_every_view_is_joined(tmp_path):
    from sem_sfm.match import MatchConfig, run_match

    if not (DEMO / "images" / VIEWS[0]).is_file():
        pytest.skip("sample_scenes/demo is missing")
    pairs = [(VIEWS[0], VIEWS[1]), (VIEWS[1], VIEWS[2])]
    (tmp_path / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    run_match(DEMO / "images", tmp_path / "pairs.txt", tmp_path / "m.h5", MatchConfig(), progress=False)
    info = json.loads((tmp_path / "m.json").read_text())["auto_rotation_this_run"]
    assert info["groups"] == [3] and info["screened"] == 0 and info["turned"] == {}

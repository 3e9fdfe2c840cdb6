"""The merge (sem_sfm.tracks) on rendered matches: does it recover the true multi-view tracks?

The scene is a plane seen by several cameras (different positions, tilts and in-plane rotations),
so every pixel of every view has an exact 3D point. Per pair, "dense matches" are made the way a
detector-free matcher such as SEM makes them: image 0's points on its 8-px coarse grid, image 1's
points at the true projections plus noise, plus some outliers. The merge must give tracks that
span many views (not length-2 fragments) while each track stays one physical point.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from sem_sfm.tracks import TracksConfig, _one_to_one, merge_matches, track_statistics

# the merge before radius clustering and fusion (the "cells" preset): square cells, conflicts dropped
CELLS = dict(method="cells", fuse_radius=0.0)

W, H, F = 640, 480, 500.0
K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])  # pixel-centre principal point


def _rot(ax: float, ay: float, az: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def make_cameras(n: int, rng: np.random.Generator):
    """Cameras above the plane Z=0 at height 5 looking down (+z), ~100 px per world unit."""
    cams = []
    for _ in range(n):
        c = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.5, 0.5), -5.0])
        r = _rot(rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15), rng.uniform(-np.pi, np.pi))
        cams.append((r, c))
    return cams


def backproject(p: np.ndarray, cam) -> np.ndarray:
    """Pixel-centre points (N,2) -> world points (N,3) on the plane Z=0."""
    r, c = cam
    rays = (np.linalg.inv(K) @ np.c_[p, np.ones(len(p))].T).T @ r  # R^T d, row form
    lam = -c[2] / rays[:, 2]
    return c + lam[:, None] * rays


def project(x: np.ndarray, cam) -> tuple[np.ndarray, np.ndarray]:
    r, c = cam
    xc = (x - c) @ r.T
    uv = (xc @ K.T)[:, :2] / xc[:, 2:3]
    inside = (xc[:, 2] > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < H - 0.5)
    return uv, inside


def render_matches(cams, rng, noise=0.4, outliers=0.05, grid_noise=0.0, scale=1.0):
    """SEM-like dense matches for every pair: image 0 on its 8-px grid, image 1 refined + noise.

    ``scale``: SEM's input size / original size; its coarse cell centres sit at ``8k`` input
    pixels, i.e. ``(8k + 0.5) / scale - 0.5`` original pixels (scale 0.75 = 640 px images matched
    at 480 px: a 10.67-px grid that is not aligned with any cell grid in original pixels)."""
    gx, gy = np.meshgrid(np.arange(0, W * scale, 8.0), np.arange(0, H * scale, 8.0))  # SEM: cell centres at 8k
    grid = (np.stack([gx.ravel(), gy.ravel()], 1) + 0.5) / scale - 0.5
    raw = {}
    for i, j in itertools.combinations(range(len(cams)), 2):
        p0 = grid + rng.normal(0, grid_noise, grid.shape) if grid_noise else grid.copy()
        p1, inside = project(backproject(p0, cams[i]), cams[j])
        p0, p1 = p0[inside], p1[inside] + rng.normal(0, noise, (inside.sum(), 2))
        s = rng.uniform(0.3, 1.0, len(p0))
        bad = rng.random(len(p0)) < outliers
        p1[bad] = rng.uniform([0, 0], [W - 1, H - 1], (bad.sum(), 2))
        s[bad] = rng.uniform(0.2, 0.5, bad.sum())
        raw[(f"im{i}.png", f"im{j}.png")] = (p0.astype(np.float32), p1.astype(np.float32), s.astype(np.float32))
    return raw


def evaluate_tracks(result, cams):
    """Purity: share of tracks whose observations are one physical point (all within 6 px of the
    track's median point, measured on the plane at ~100 px per unit); plus mean track length."""
    stats = track_statistics({n: len(k) for n, k in result.keypoints.items()}, result.matches)
    world = {n: backproject(result.keypoints[n].astype(np.float64), cams[int(n[2:-4])]) for n in result.keypoints}
    obs_track = np.concatenate([stats["labels"][n] for n in sorted(world)])
    obs_xyz = np.concatenate([world[n] for n in sorted(world)])
    m = obs_track >= 0
    obs_track, obs_xyz = obs_track[m], obs_xyz[m]
    order = np.argsort(obs_track, kind="stable")
    obs_track, obs_xyz = obs_track[order], obs_xyz[order]
    starts = np.r_[0, np.flatnonzero(np.diff(obs_track)) + 1, len(obs_track)]
    pure = 0
    for a, b in zip(starts[:-1], starts[1:]):
        pts = obs_xyz[a:b]
        spread = np.linalg.norm(pts - np.median(pts, axis=0), axis=1).max() * 100.0  # px
        pure += spread < 6.0
    return stats, pure / max(1, len(starts) - 1)


def match_accuracy(result, cams, tol):
    """Share of merged matches whose keypoint in image 1 lies within ``tol`` px of the true
    projection of its keypoint in image 0 (geometric accuracy after snapping and voting)."""
    good = total = 0
    for (n0, n1), m in result.matches.items():
        c0, c1 = cams[int(n0[2:-4])], cams[int(n1[2:-4])]
        p0 = result.keypoints[n0][m[:, 0]].astype(np.float64)
        p1 = result.keypoints[n1][m[:, 1]].astype(np.float64)
        q, _ = project(backproject(p0, c0), c1)
        good += int((np.linalg.norm(q - p1, axis=1) < tol).sum())
        total += len(m)
    return good / max(1, total)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    cams = make_cameras(6, rng)
    return cams, render_matches(cams, rng)


def test_merge_recovers_true_tracks(scene):
    cams, raw = scene
    result = merge_matches(raw, TracksConfig(cell_size=4.0, **CELLS))
    stats, purity = evaluate_tracks(result, cams)
    # Naive import gives only length-2 tracks. Here a grid point of view i is matched only in the
    # pairs (i, j > i), so the true star tracks average about 3 views; merging joins stars.
    assert stats["mean_length"] >= 3.2, stats["histogram"]
    assert sum(v for k, v in stats["histogram"].items() if k >= 4) >= 0.3 * stats["tracks"]
    assert max(stats["histogram"]) <= 6  # at most one observation per view
    assert purity >= 0.93, purity
    assert stats["conflicting"] == 0
    # merged positions stay geometrically accurate (outliers are 5% of the raw matches)
    assert match_accuracy(result, cams, tol=4.0) >= 0.95


def test_without_consistency_tracks_chain_into_impure_components(scene):
    """Plain union-find over quantised matches chains neighbouring cells into giant tracks; the
    consistency step is what keeps tracks pure."""
    cams, raw = scene
    result = merge_matches(raw, TracksConfig(cell_size=4.0, consistent=False, **CELLS))
    stats, purity = evaluate_tracks(result, cams)
    assert stats["conflicting"] > 0.2 * stats["tracks"]
    assert max(stats["histogram"]) > 100
    assert purity < 0.93


def test_merge_is_one_to_one_and_in_range(scene):
    _, raw = scene
    result = merge_matches(raw, TracksConfig())
    for (n0, n1), m in result.matches.items():
        assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)
        assert m.min() >= 0
        assert m[:, 0].max() < len(result.keypoints[n0]) and m[:, 1].max() < len(result.keypoints[n1])
        assert result.match_scores[(n0, n1)].shape == (len(m),)
    for n, kp in result.keypoints.items():
        assert kp.dtype == np.float32 and kp.shape[1] == 2
        assert result.scores[n].shape == (len(kp),) and (result.scores[n] > 0).all()


def test_naive_merge_fragments_tracks():
    """The same checks fail for a merge that does not share keypoints (here: cells far below the
    noise, with noise on both sides as for a matcher that refines both points), so the thresholds
    above measure the merge itself."""
    rng = np.random.default_rng(1)
    cams = make_cameras(6, rng)
    raw = render_matches(cams, rng, grid_noise=0.4)
    naive = merge_matches(raw, TracksConfig(cell_size=1e-3, max_keypoints=0, **CELLS))
    stats, _ = evaluate_tracks(naive, cams)
    assert stats["mean_length"] < 2.2
    merged = merge_matches(raw, TracksConfig(cell_size=4.0, **CELLS))
    stats2, purity2 = evaluate_tracks(merged, cams)
    assert stats2["mean_length"] >= 3.0 and purity2 >= 0.9


def test_cap_keeps_best_and_reassigns(scene):
    cams, raw = scene
    full = merge_matches(raw, TracksConfig(cell_size=2.0, max_keypoints=0))
    cap = 6000  # about half of the busiest images' keypoints
    capped = merge_matches(raw, TracksConfig(cell_size=2.0, max_keypoints=cap, max_error=4.0))
    assert max(len(k) for k in full.keypoints.values()) > cap
    assert all(len(k) <= cap for k in capped.keypoints.values())
    assert capped.stats["keypoints_reassigned"] > 0
    # re-assignment within 4 px keeps most matches, and they stay accurate
    assert capped.stats["matches"] >= 0.55 * full.stats["matches"]
    assert match_accuracy(capped, cams, tol=4.0) >= 0.95
    assert evaluate_tracks(capped, cams)[0]["mean_length"] >= 3.0


def test_best_position_mode(scene):
    cams, raw = scene
    result = merge_matches(raw, TracksConfig(position="best"))
    stats, purity = evaluate_tracks(result, cams)
    assert stats["mean_length"] >= 3.0 and purity >= 0.85


def _greedy_reference(i0, i1, s):
    used0, used1, keep = set(), set(), []
    for k in np.argsort(-s, kind="stable"):
        if i0[k] not in used0 and i1[k] not in used1:
            keep.append(k)
            used0.add(i0[k])
            used1.add(i1[k])
    return np.sort(np.array(keep, dtype=np.int64))


@pytest.mark.parametrize("seed", range(20))
def test_one_to_one_equals_greedy(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 300))
    i0 = rng.integers(0, max(1, n // 3), n)
    i1 = rng.integers(0, max(1, n // 2), n)
    s = rng.random(n).round(2)  # ties too
    np.testing.assert_array_equal(_one_to_one(i0, i1, s), _greedy_reference(i0, i1, s))


def test_track_statistics_union_find():
    # image a kp0 - b kp1 - c kp0 ; a kp1 - b kp0 ; conflicting: c kp1 - a kp0 via d
    matches = {
        ("a", "b"): np.array([[0, 1], [1, 0]]),
        ("b", "c"): np.array([[1, 0]]),
        ("c", "d"): np.array([[0, 0]]),
        ("a", "d"): np.array([[2, 0]]),
    }
    st = track_statistics({"a": 3, "b": 2, "c": 1, "d": 1}, matches)
    assert st["tracks"] == 2
    assert st["histogram"] == {2: 1, 5: 1}
    assert st["conflicting"] == 1  # a0 and a2 in one track
    assert st["labels"]["a"][0] == st["labels"]["d"][0] == st["labels"]["a"][2]


def test_run_tracks_files_cache_and_cli(scene, tmp_path, capsys):
    """run_tracks writes hloc-layout files equal to the in-memory merge, reuses them when nothing
    changed, recomputes when the configuration changes, and the CLI prints the histogram."""
    import argparse
    import json

    from sem_sfm import h5io, tracks

    cams, raw = scene
    raw_path = tmp_path / "matches_raw.h5"
    for (n0, n1), (k0, k1, s) in raw.items():
        h5io.write_raw_matches(raw_path, n0, n1, k0, k1, s, {"config": {"matcher": "test"}})
    out = tmp_path / "out"
    conf = TracksConfig()
    tracks.run_tracks(raw_path, out, conf)
    ref = merge_matches({p: h5io.read_raw_matches(raw_path, *p) for p in h5io.list_raw_pairs(raw_path)}, conf)
    assert sorted(h5io.list_features(out / "features.h5")) == sorted(ref.keypoints)
    for n, kp in ref.keypoints.items():
        k, s = h5io.read_features(out / "features.h5", n)
        np.testing.assert_array_equal(k, kp)
        np.testing.assert_allclose(s, ref.scores[n])
    for (n0, n1), m in ref.matches.items():
        got, _ = h5io.read_match_indices(out / "matches.h5", n0, n1)
        np.testing.assert_array_equal(got[np.argsort(got[:, 0])], m[np.argsort(m[:, 0])])
    info = json.loads((out / "tracks.json").read_text())
    assert info["config"]["cell_size"] == conf.cell_size and info["tracks"]["mean_length"] >= 3.2
    mtime = (out / "features.h5").stat().st_mtime_ns
    tracks.run_tracks(raw_path, out, conf)  # cached
    assert (out / "features.h5").stat().st_mtime_ns == mtime
    tracks.run_tracks(raw_path, out, TracksConfig(cell_size=8.0))  # changed config -> recomputed
    assert json.loads((out / "tracks.json").read_text())["config"]["cell_size"] == 8.0
    assert h5io.read_attrs(out / "features.h5")["config"]["cell_size"] == 8.0

    parser = argparse.ArgumentParser()
    tracks.add_cli(parser.add_subparsers())
    args = parser.parse_args(["tracks", "--matches_path", str(raw_path), "--output_path", str(tmp_path / "o2")])
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    assert "mean length" in printed and "track length | count" in printed


def test_run_tracks_missing_file(tmp_path):
    from sem_sfm.errors import SemSfmError
    from sem_sfm.tracks import run_tracks

    with pytest.raises(SemSfmError, match="does not exist"):
        run_tracks(tmp_path / "nope.h5", tmp_path / "out")


# --- support-ordered clustering and track-evidence fusion ----------------------------------------

CLUSTER_FUSE = dict(method="cluster", radius=2.0, fuse_radius=3.0)
DEFAULT = TracksConfig()


@pytest.fixture(scope="module")
def scene480():
    """8 views, matched as SEM matches 640-px images at 480 px (10.67-px query grid), 0.8 px noise."""
    rng = np.random.default_rng(3)
    cams = make_cameras(8, rng)
    return cams, render_matches(cams, rng, noise=0.8, outliers=0.1, scale=0.75)


@pytest.mark.parametrize("which", ["scene", "scene480"])
def test_default_merge_keeps_more_matches_than_cells(which, request):
    """The default merge (1-px radius clustering + fusion of keypoints the track graph links)
    against the 2-px cells it replaced: more matches survive, tracks are at least as long, the
    merged matches are at least as accurate, and tracks stay one observation per image."""
    cams, raw = request.getfixturevalue(which)
    cells = merge_matches(raw, TracksConfig(cell_size=2.0, **CELLS))
    new = merge_matches(raw, DEFAULT)
    st_c, _ = evaluate_tracks(cells, cams)
    st_n, _ = evaluate_tracks(new, cams)
    assert new.stats["matches"] >= 1.04 * cells.stats["matches"], (new.stats, cells.stats)
    assert st_n["mean_length"] >= st_c["mean_length"]
    assert match_accuracy(new, cams, 4.0) >= match_accuracy(cells, cams, 4.0) - 0.002
    assert st_n["conflicting"] == 0 and max(st_n["histogram"]) <= len(cams)
    assert new.stats["keypoints_fused"] > 0


def test_cluster_and_fuse_give_longer_purer_tracks_than_cells(scene480):
    """On the off-grid 480-px case, radius clustering (no cell borders, refined points join the
    query-grid point next to them) plus fusion of keypoints the track graph links gives longer and
    purer tracks than 2-px cells, with at most a few percent fewer matches and no loss of accuracy."""
    cams, raw = scene480
    cells = merge_matches(raw, TracksConfig(cell_size=2.0, **CELLS))
    new = merge_matches(raw, TracksConfig(**CLUSTER_FUSE))
    st_c, pur_c = evaluate_tracks(cells, cams)
    st_n, pur_n = evaluate_tracks(new, cams)
    assert st_n["mean_length"] >= st_c["mean_length"] + 0.05, (st_n["mean_length"], st_c["mean_length"])
    assert pur_n >= pur_c + 0.01, (pur_n, pur_c)
    assert new.stats["matches"] >= 0.94 * cells.stats["matches"]
    assert match_accuracy(new, cams, 4.0) >= match_accuracy(cells, cams, 4.0)
    assert st_n["conflicting"] == 0 and max(st_n["histogram"]) <= 8
    assert new.stats["keypoints_fused"] > 0
    for (n0, n1), m in new.matches.items():  # still one-to-one
        assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)


def test_fusion_keeps_matches_that_cells_drop(scene480):
    """Without fusion the consistency step drops the matches that link a query-grid point and a
    refined point next to it; fusion keeps them (more matches, longer tracks, same accuracy)."""
    cams, raw = scene480
    plain = merge_matches(raw, TracksConfig(cell_size=2.0, **CELLS))
    fused = merge_matches(raw, TracksConfig(cell_size=2.0, method="cells", fuse_radius=3.0))
    assert fused.stats["matches_dropped_inconsistent"] < plain.stats["matches_dropped_inconsistent"]
    assert fused.stats["matches"] > 1.02 * plain.stats["matches"]
    assert evaluate_tracks(fused, cams)[0]["mean_length"] > evaluate_tracks(plain, cams)[0]["mean_length"]
    assert match_accuracy(fused, cams, 4.0) >= match_accuracy(plain, cams, 4.0) - 0.002


def test_fusion_needs_track_evidence_and_respects_radius():
    """Image b holds a grid point g (matched to c) and, 1.5 px away, a refined point r (matched
    from a); a's match into c lands next to g's. The three matches close a loop only if r and g
    are one keypoint: fusion within 3 px makes one 3-view track, a 1-px radius or no fusion keeps
    two tracks and drops a match."""
    raw = {
        ("a", "b"): (np.array([[100.0, 100.0]]), np.array([[51.5, 50.0]]), np.array([0.9])),
        ("b", "c"): (np.array([[50.0, 50.0]]), np.array([[200.0, 80.0]]), np.array([0.8])),
        ("a", "c"): (np.array([[100.0, 100.0]]), np.array([[200.1, 80.1]]), np.array([0.7])),
    }
    for radius, fused_expected in ((3.0, True), (1.0, False), (0.0, False)):
        r = merge_matches(raw, TracksConfig(method="cells", cell_size=0.5, fuse_radius=radius))
        st = track_statistics({n: len(k) for n, k in r.keypoints.items()}, r.matches)
        assert st["conflicting"] == 0
        if fused_expected:
            assert st["histogram"] == {3: 1}, st
            assert len(r.keypoints["b"]) == 1 and r.stats["keypoints_fused"] >= 1
            assert 50.0 < r.keypoints["b"][0, 0] < 51.5  # score-weighted mean of g and r
            assert r.stats["matches"] == 3
        else:
            assert r.stats["matches"] == 2 and r.stats["keypoints_fused"] == 0, r.stats


def test_cluster_has_no_cell_borders():
    """Two endpoints 0.4 px apart on either side of a 2-px cell border: cells split them into two
    keypoints (two tracks), clustering keeps them as one keypoint (one 3-view track)."""
    raw = {
        ("a", "b"): (np.array([[10.0, 10.0]]), np.array([[30.8, 20.0]]), np.array([0.9])),
        ("c", "b"): (np.array([[40.0, 40.0]]), np.array([[31.2, 20.0]]), np.array([0.8])),
    }
    cells = merge_matches(raw, TracksConfig(cell_size=2.0, **CELLS))
    assert len(cells.keypoints["b"]) == 2  # 30.8 -> cell 15, 31.2 -> cell 16
    cl = merge_matches(raw, TracksConfig(method="cluster", radius=2.0, fuse_radius=0.0))
    assert len(cl.keypoints["b"]) == 1
    assert abs(cl.keypoints["b"][0, 0] - (30.8 * 0.9 + 31.2 * 0.8) / 1.7) < 1e-4
    st = track_statistics({n: len(k) for n, k in cl.keypoints.items()}, cl.matches)
    assert st["histogram"] == {3: 1}


def _nms_reference(xy, support, score, radius):
    """Sequential greedy: best (support, score) first; a point within radius of a chosen centre
    is suppressed, otherwise it becomes a centre."""
    order = np.lexsort((-score, -support))
    centres = []
    for i in order:
        if not any(np.hypot(*(xy[i] - xy[c])) <= radius for c in centres):
            centres.append(i)
    return sorted(centres)


@pytest.mark.parametrize("seed", range(8))
def test_cluster_centres_equal_sequential_greedy(seed):
    from sem_sfm.tracks import _cluster

    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 400))
    xy = rng.uniform(0, 60, (n, 2))
    s = rng.uniform(0.1, 1.0, n)
    src = np.arange(n)  # one endpoint per pair: support 1 everywhere, order by score
    conf = TracksConfig(method="cluster", radius=3.0, position="best", split_same_pair=False)
    pos, votes, inv = _cluster(xy, s, src, conf)
    ref = _nms_reference(xy, np.ones(n), s, 3.0)
    np.testing.assert_allclose(np.sort(pos[:, 0]), np.sort(xy[ref, 0]))
    assert len(pos) == len(ref)
    # every endpoint joins a centre within the radius
    assert (np.linalg.norm(xy - pos[inv], axis=1) <= 3.0 + 1e-9).all()
    np.testing.assert_allclose(votes.sum(), s.sum())


def test_cluster_prefers_repeated_sites_and_splits_same_pair():
    """A query-grid point repeated by three pairs outranks a better-scored single endpoint next to
    it; two endpoints of one pair never share a keypoint."""
    from sem_sfm.tracks import _cluster

    xy = np.array([[10.0, 10.0], [10.0, 10.0], [10.0, 10.0], [11.0, 10.0], [11.5, 10.5]])
    s = np.array([0.2, 0.2, 0.2, 0.9, 0.5])
    src = np.array([0, 1, 2, 3, 3])
    conf = TracksConfig(method="cluster", radius=2.0, position="best")
    pos, _, inv = _cluster(xy, s, src, conf)
    assert inv[0] == inv[1] == inv[2] == inv[3]  # the refined endpoint joins the grid point
    assert inv[4] != inv[3]  # same pair as endpoint 3 and farther from the centre: split off
    np.testing.assert_allclose(pos[inv[0]], [10.0, 10.0])


def test_reconstruct_cli_merge_options():
    import argparse

    from sem_sfm import reconstruct

    parser = argparse.ArgumentParser()
    reconstruct.add_cli(parser.add_subparsers())
    args = parser.parse_args(["reconstruct", "img", "out", "--merge", "cells", "--cell_size", "3",
                              "--fuse_radius", "0"])
    t = reconstruct.conf_from_args(args).tracks
    assert (t.method, t.cell_size, t.fuse_radius) == ("cells", 3.0, 0.0)
    t = reconstruct.conf_from_args(parser.parse_args(["reconstruct", "img", "out", "--merge_radius", "1.5"])).tracks
    assert (t.method, t.radius, t.fuse_radius) == ("cluster", 1.5, TracksConfig().fuse_radius)

"""sem_sfm.refine: multi-view keypoint refinement on a rendered scene with exact correspondences.

Tracks are made from the scene's ground truth: a grid of view-0 pixels (exact, the highest score: the
reference, as SEM's repeated query-grid points are) carried into the other views with the rendered
depth and the true poses, plus 1.5 px of Gaussian noise there. The refinement (real images, real
features, no stand-ins) must bring the noisy observations back towards the true correspondences,
move nothing beyond its bound, join tracks of one point split across two keypoints, and never join
tracks that would put two keypoints of one image into one track.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
NOISE = 1.5


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """(image folder, ground truth of the first 4 views) of the committed demo scene, else a small rendering."""
    from sem_sfm.scenes.gt import read_scene_gt

    demo = REPO / "sample_scenes" / "demo"
    if (demo / "gt" / "colmap_text" / "images.txt").is_file():
        gt = read_scene_gt(demo)
        return demo / "images", dict(sorted(gt.items())[:4])
    from sem_sfm.scenes.library import write_scene

    out = tmp_path_factory.mktemp("demo")
    write_scene("demo", out, n_views=8, size=(320, 240), overwrite=True)
    return out / "images", dict(sorted(read_scene_gt(out).items())[:4])


def _truth(gt, step=14):
    """True positions ``{view: (N, 2)}`` of view-0 grid points visible in every view."""
    from sem_sfm.scenes.gt import correspond, relative_pose

    views = sorted(gt)
    a = gt[views[0]]
    w, h = a["size"]
    ys, xs = np.mgrid[10:h - 10:step, 10:w - 10:step]
    p0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
    out, ok = {views[0]: p0}, np.ones(len(p0), bool)
    for v in views[1:]:
        b = gt[v]
        out[v], o = correspond(p0, a["depth"], b["depth"], a["K"], b["K"],
                               relative_pose(a["cam_from_world"], b["cam_from_world"]))
        ok &= o
    return views, {v: p[ok] for v, p in out.items()}


def _tracks(views, truth, seed=0, noise=NOISE):
    """Keypoints (view 0 exact: the reference, highest score; the others with Gaussian noise of ``noise`` px),
    scores, and matches of every pair (one track per point)."""
    rng = np.random.default_rng(seed)
    kp = {v: truth[v] + (0.0 if i == 0 else rng.normal(0.0, noise, truth[v].shape)) for i, v in enumerate(views)}
    n = len(truth[views[0]])
    sc = {v: np.full(n, 3.0 if i == 0 else 1.0, np.float32) for i, v in enumerate(views)}
    ar = np.arange(n)
    matches = {(a, b): np.stack([ar, ar], 1) for a, b in itertools.combinations(views, 2)}
    return kp, sc, matches, {k: np.ones(n, np.float32) for k in matches}


def _refine(images, views, kp, sc, matches, ms, **over):
    from sem_sfm.config import from_dict
    from sem_sfm.refine import RefineConfig, feature_extractor, refine_tracks

    conf = from_dict(RefineConfig, over)
    ex = feature_extractor(conf)
    return conf, refine_tracks(views, kp, sc, matches, ms, conf=conf, extract=lambda i: ex(images / views[i]))


def test_refinement_halves_the_error_and_bounds_the_moves(scene):
    images, gt = scene
    views, truth = _truth(gt)
    kp, sc, matches, ms = _tracks(views, truth)
    assert len(truth[views[0]]) >= 150
    conf, res = _refine(images, views, kp, sc, matches, ms, join_radius=0.0)
    before = np.concatenate([np.linalg.norm(kp[v] - truth[v], axis=1) for v in views[1:]])
    after = np.concatenate([np.linalg.norm(res.keypoints[v][res.new_index[v]] - truth[v], axis=1) for v in views[1:]])
    assert np.median(before) > 1.4
    assert np.median(after) <= 0.5 * np.median(before), (np.median(before), np.median(after))
    assert np.mean(after < 0.5) > 0.5  # most observations end within half a pixel of the truth
    # the reference (exact, highest score) never moves; no move beyond the bound
    assert np.abs(res.moves[views[0]]).max() == 0.0
    for v in views:
        assert np.linalg.norm(res.moves[v], axis=1).max() <= conf.max_move + 1e-4
    # one track per point stays one track of 4 observations; nothing merged, no match lost
    assert res.stats["tracks_after"] == len(truth[views[0]]) and res.stats["mean_length_after"] == 4.0
    assert res.stats["keypoints_merged"] == 0 and res.stats["conflicting_after"] == 0
    # a tighter bound is kept as well
    conf2, res2 = _refine(images, views, kp, sc, matches, ms, join_radius=0.0, max_move=1.0, search_radius=2)
    assert max(np.linalg.norm(res2.moves[v], axis=1).max() for v in views) <= 1.0 + 1e-4
    assert res2.stats["refused"] > res.stats["refused"]


def test_split_tracks_are_joined_and_incompatible_ones_are_not(scene):
    """Every point's track is split in two: A = {v0, v1, v2} and B = {v1', v3} with B's own noisy
    keypoint v1' of the same point in v1. Refinement joins them into one track of 4 observations
    (v1 and v1' merged into one keypoint). A decoy track C = {v1: 0.8 px from A's keypoint, on the far
    side from B's, v2: a point 20 px away} is never joined to A: that would put two v2 keypoints into
    one track."""
    images, gt = scene
    views, truth = _truth(gt)
    v0, v1, v2, v3 = views
    rng = np.random.default_rng(1)
    n = len(truth[v0])
    noisy = {v: truth[v] + rng.normal(0.0, 0.7, truth[v].shape) for v in (v1, v2, v3)}
    b1 = truth[v1] + rng.normal(0.0, 0.7, truth[v1].shape)  # B's keypoint of the same points in v1
    away = (noisy[v1] - b1) / np.linalg.norm(noisy[v1] - b1, axis=1, keepdims=True)
    decoy_v1 = noisy[v1] + 0.8 * away  # closer to A's keypoint than B's is, farther from B's than A's is
    decoy_v2 = noisy[v2] + np.array([20.0, 0.0])
    kp = {v0: truth[v0], v1: np.concatenate([noisy[v1], b1, decoy_v1]),
          v2: np.concatenate([noisy[v2], decoy_v2]), v3: noisy[v3]}
    sc = {v: np.ones(len(k), np.float32) for v, k in kp.items()}
    sc[v0][:] = 3.0
    ar = np.arange(n)
    matches = {(v0, v1): np.stack([ar, ar], 1), (v0, v2): np.stack([ar, ar], 1), (v1, v2): np.stack([ar, ar], 1),
               (v1, v3): np.stack([n + ar, ar], 1),  # B
               }
    matches[(v1, v2)] = np.concatenate([matches[(v1, v2)], np.stack([2 * n + ar, n + ar], 1)])  # C
    ms = {k: np.ones(len(m), np.float32) for k, m in matches.items()}
    conf, res = _refine(images, views, kp, sc, matches, ms, join_radius=3.0)
    from sem_sfm.tracks import track_statistics

    st = track_statistics({v: len(res.keypoints[v]) for v in views}, res.matches)
    lab = st["labels"]
    a_track = lab[v0][res.new_index[v0][ar]]
    joined = a_track == lab[v3][res.new_index[v3][ar]]
    # most split points are one track again (not those on an edge: RefineConfig.min_isotropy refuses their moves)
    assert joined.mean() >= 0.55, joined.mean()
    # a join merges A's and B's v1 keypoints into one, within half a pixel of the truth for most
    same = res.new_index[v1][ar] == res.new_index[v1][n + ar]
    assert np.array_equal(same, joined)
    err = np.linalg.norm(res.keypoints[v1][res.new_index[v1][ar[joined]]] - truth[v1][joined], axis=1)
    assert np.median(err) < 0.5
    assert st["conflicting"] == 0
    assert res.stats["mean_length_after"] > res.stats["mean_length_before"]
    # the decoys never join A's track
    c_track = lab[v2][res.new_index[v2][n + ar]]
    assert not np.any(c_track == a_track)
    assert not np.any(res.new_index[v1][2 * n + ar] == res.new_index[v1][ar])
    # without joins nothing is merged
    _, res0 = _refine(images, views, kp, sc, matches, ms, join_radius=0.0)
    assert res0.stats["keypoints_merged"] == 0 and res0.stats["tracks_joined"] == 0


def _write_tracks(path: Path, views, kp, sc, matches, ms):
    from sem_sfm import h5io

    path.mkdir(parents=True, exist_ok=True)
    for v in views:
        h5io.write_features(path / "features.h5", v, kp[v].astype(np.float32), sc[v])
    for (a, b), m in matches.items():
        m0 = np.full(len(kp[a]), -1, np.int32)
        m0[m[:, 0]] = m[:, 1]
        h5io.write_matches(path / "matches.h5", a, b, m0, np.ones(len(kp[a]), np.float32))


def test_stage_files_cache_and_command_line(scene, tmp_path, capsys):
    from sem_sfm import h5io
    from sem_sfm.cli import main
    from sem_sfm.config import from_dict
    from sem_sfm.refine import RefineConfig, read_refine_summary, run_refine

    images, gt = scene
    views, truth = _truth(gt, step=28)
    kp, sc, matches, ms = _tracks(views, truth)
    _write_tracks(tmp_path / "tracks", views, kp, sc, matches, ms)
    out = tmp_path / "refined"
    run_refine(images, tmp_path / "tracks", out, RefineConfig())
    info = read_refine_summary(out)
    assert info["config"]["features"] == "image" and info["stats"]["observations"] == 4 * len(truth[views[0]])
    assert json.loads(h5io.read_attrs(out / "features.h5")["config"] if isinstance(
        h5io.read_attrs(out / "features.h5")["config"], str) else json.dumps(h5io.read_attrs(out / "features.h5")["config"]))
    k1, _ = h5io.read_features(out / "features.h5", views[1])
    err = np.median(np.linalg.norm(k1 - truth[views[1]], axis=1))
    assert err < 0.5 * np.median(np.linalg.norm(kp[views[1]] - truth[views[1]], axis=1))
    m, _ = h5io.read_match_indices(out / "matches.h5", views[0], views[1])
    assert len(m) == len(truth[views[0]])
    # cached: the same settings and inputs reuse the files untouched
    stamp = (out / "features.h5").stat().st_mtime_ns
    run_refine(images, tmp_path / "tracks", out, RefineConfig())
    assert (out / "features.h5").stat().st_mtime_ns == stamp
    # a setting that changes the result recomputes; one that does not (enabled) does not
    run_refine(images, tmp_path / "tracks", out, from_dict(RefineConfig, {"enabled": True}))
    assert (out / "features.h5").stat().st_mtime_ns == stamp
    run_refine(images, tmp_path / "tracks", out, from_dict(RefineConfig, {"max_move": 2.0}))
    assert (out / "features.h5").stat().st_mtime_ns != stamp
    assert read_refine_summary(out)["config"]["max_move"] == 2.0
    # the command, with COLMAP's path words
    rc = main(["refine", "--image_path", str(images), "--input_path", str(tmp_path / "tracks"),
               "--output_path", str(tmp_path / "cli"), "--max_move", "3"])
    assert rc == 0 and "observations moved" in capsys.readouterr().out
    assert read_refine_summary(tmp_path / "cli")["config"]["max_move"] == 3.0
    # input and output may not be one folder
    assert main(["refine", "--image_path", str(images), "--input_path", str(tmp_path / "tracks"),
                 "--output_path", str(tmp_path / "tracks")]) != 0


def test_bad_configuration_is_refused(tmp_path):
    from sem_sfm.config import ConfigError, from_dict
    from sem_sfm.refine import PRESETS, RefineConfig, refine_model, run_refine

    with pytest.raises(ConfigError, match="unknown key"):
        from_dict(RefineConfig, {"max_mvoe": 2.0})
    with pytest.raises(ConfigError):
        PRESETS.get_conf("no-such-preset")
    for bad in ({"features": "sift"}, {"max_move": 50.0}, {"search_radius": 0}, {"merge_radius": -1.0}):
        with pytest.raises(ConfigError):
            run_refine(tmp_path, tmp_path / "in", tmp_path / "out", from_dict(RefineConfig, bad))
    assert PRESETS.get_conf("on").enabled and PRESETS.get_conf("on").after_mapping
    assert RefineConfig().enabled and RefineConfig().after_mapping  # --refine all by default in reconstruct
    assert not PRESETS.get_conf("off").enabled and not PRESETS.get_conf("before").after_mapping
    with pytest.raises(ConfigError, match="model_rounds"):
        refine_model(tmp_path, tmp_path, tmp_path / "out", from_dict(RefineConfig, {"model_rounds": 0}))


def _gt_model(tmp_path, gt, views, truth, noisy, observed):
    """A pycolmap model with the true poses and intrinsics, view 0's grid points back-projected with the
    rendered depth as 3D points, observed at ``noisy`` in the views ``observed``. Returns
    (model folder, {name: image id}, {point3D id: grid index})."""
    import pycolmap

    from sem_sfm.scenes.gt import write_colmap_text

    write_colmap_text(tmp_path / "gt", [{"name": v, "K": gt[v]["K"], "size": gt[v]["size"],
                                         "cam_from_world": gt[v]["cam_from_world"]} for v in views])
    rec = pycolmap.Reconstruction(str(tmp_path / "gt"))
    ids = {rec.image(i).name: i for i in rec.reg_image_ids()}
    # the 3D points: view 0's grid pixels back-projected with the rendered depth
    a = gt[views[0]]
    p0 = truth[views[0]]
    z = a["depth"][np.round(p0[:, 1]).astype(int), np.round(p0[:, 0]).astype(int)]
    cam = np.linalg.inv(a["K"]) @ np.c_[p0, np.ones(len(p0))].T * z
    T = np.linalg.inv(np.asarray(a["cam_from_world"]))  # world_from_cam (4x4)
    X = (T[:3, :3] @ cam + T[:3, 3:4]).T
    for v in observed:
        im = rec.image(ids[v])
        im.points2D = pycolmap.Point2DList([pycolmap.Point2D(xy + 0.5) for xy in noisy[v]])
    point_of = {}  # point3D id -> grid point
    for j in range(len(p0)):
        track = pycolmap.Track()
        for v in observed:
            track.add_element(ids[v], j)
        point_of[rec.add_point3D(X[j], track)] = j
    model = tmp_path / "model"
    model.mkdir()
    rec.write_binary(str(model))
    return model, ids, point_of


def test_model_round_refines_observations_and_bundle_adjusts(scene, tmp_path):
    """The second round on a model whose poses are the true ones and whose observations are noisy: the
    observations move towards the truth and the reprojection error after bundle adjustment falls."""
    import pycolmap

    from sem_sfm.refine import _model_observations, refine_model

    images, gt = scene
    views, truth = _truth(gt, step=20)
    rng = np.random.default_rng(2)
    noisy = {v: truth[v] + (0 if i == 0 else rng.normal(0, NOISE, truth[v].shape)) for i, v in enumerate(views)}
    model, ids, point_of = _gt_model(tmp_path, gt, views, truth, noisy, views)
    out = refine_model(model, images, tmp_path / "refined")
    stats = json.loads((out / "config.json").read_text())["stats"]
    assert stats["after"]["mean_reprojection_error"] < 0.6 * stats["before"]["mean_reprojection_error"]
    ref = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    img, p2d, p3d, xy, _ = _model_observations(ref)
    grid = np.array([point_of[int(p)] for p in p3d])
    err_before, err_after = [], []
    for v in views[1:]:
        sel = img == ids[v]
        # (an observation dropped by the filter may come back through track completion, as a new point2D)
        err_before.append(np.linalg.norm(noisy[v][grid[sel]] - truth[v][grid[sel]], axis=1))
        err_after.append(np.linalg.norm(xy[sel] - truth[v][grid[sel]], axis=1))
    assert np.median(np.concatenate(err_after)) <= 0.5 * np.median(np.concatenate(err_before))
    assert np.percentile(np.concatenate(err_after), 90) < 1.0
    # the filter drops what refinement could not fix (1.5 px noise left where a move was refused), not more
    assert stats["after"]["observations"] >= 0.6 * 4 * len(truth[views[0]])
    # rounds after the first are kept only while they lower the reprojection error, and the result is the last
    # kept round's model
    rounds = stats["rounds"]
    assert 1 <= len(rounds) <= 3 and all("kept" not in r for r in rounds[:1])
    kept = [rounds[0]] + [r for r in rounds[1:] if r["kept"]]
    assert all(b["mean_reprojection_error"] < a["mean_reprojection_error"] for a, b in zip(kept, kept[1:]))
    assert stats["after"]["mean_reprojection_error"] == pytest.approx(kept[-1]["mean_reprojection_error"])
    assert all(not r["kept"] for r in rounds[len(kept):])
    # where the time went: the dense features once, then each round's parts, within the stage's own time
    parts = [r["seconds"] for r in rounds]
    assert all(set(p) == {"search", "adjust", "complete"} and min(p.values()) >= 0 for p in parts)
    # (each figure is rounded to the millisecond: allow that much per figure)
    rounding = 0.0005 * (2 + 3 * len(parts))
    assert 0 < stats["features_seconds"] + sum(sum(p.values()) for p in parts) <= stats["seconds"] + rounding
    # cached
    stamp = (out / "config.json").stat().st_mtime_ns
    refine_model(model, images, tmp_path / "refined")
    assert (out / "config.json").stat().st_mtime_ns == stamp



def test_model_round_principal_point_auto_and_divergence(scene, tmp_path):
    """The model round refines the principal point where every camera has enough images (auto), records what it
    found, and where the point runs off (beyond principal_point_max_offset) runs again with it fixed."""
    import pycolmap

    from sem_sfm.config import ConfigError, from_dict
    from sem_sfm.refine import RefineConfig, refine_model

    images, gt = scene
    views, truth = _truth(gt, step=20)
    rng = np.random.default_rng(2)
    noisy = {v: truth[v] + (0 if i == 0 else rng.normal(0, NOISE, truth[v].shape)) for i, v in enumerate(views)}
    model, _, _ = _gt_model(tmp_path, gt, views, truth, noisy, views)

    def run(name, **over):
        out = refine_model(model, images, tmp_path / name, from_dict(RefineConfig, {"model_rounds": 1, **over}))
        stats = json.loads((out / "config.json").read_text())["stats"]
        cam = next(iter(pycolmap.Reconstruction(str(out / "sparse" / "0")).cameras.values()))
        return stats["principal_point"], (cam.principal_point_x - cam.width / 2, cam.principal_point_y - cam.height / 2)

    pp, off = run("default")  # 4 views of one camera: too few for auto
    assert pp == {"refined": False, "why": "auto: a camera with 4 image(s), fewer than 8"} and off == (0.0, 0.0)
    pp, off = run("auto4", principal_point_min_images=4)
    assert pp["refined"] and pp["why"].startswith("auto: every camera")
    assert pp["offsets"]["1"] == pytest.approx(list(off), abs=1e-3) and off != (0.0, 0.0)
    pp, off = run("diverged", ba_refine_principal_point="on", principal_point_max_offset=1e-9)
    assert pp["refined"] is False and pp["why"] == "diverged: on" and off == (0.0, 0.0)
    for bad in ({"ba_refine_principal_point": "yes"}, {"principal_point_max_offset": 0.0}):
        with pytest.raises(ConfigError):
            refine_model(model, images, tmp_path / "bad", from_dict(RefineConfig, bad))


def test_reconstruct_refine_stages_run_and_cache(scene, tmp_path):
    """`reconstruct` with the refinement on (both rounds) after SEM-like dense matches (view 0 of each pair
    on an 8-px grid, view 1 at the true correspondence + 0.7 px noise): the refine and refine_model stages
    run and say what they did, the model is made from the refined tracks, a re-run reuses every stage, and
    switching the refinement off serves the unrefined pipeline again."""
    import shutil

    from sem_sfm import h5io
    from sem_sfm.config import from_dict
    from sem_sfm.reconstruct import ReconstructConfig, reconstruct
    from sem_sfm.scenes.gt import correspond, relative_pose

    images, gt = scene
    names = sorted(gt)
    img = tmp_path / "images"
    img.mkdir()
    for n in names:
        shutil.copy(images / n, img / n)
    rng = np.random.default_rng(0)
    raw = tmp_path / "raw.h5"
    for a, b in itertools.combinations(names, 2):
        g0, g1 = gt[a], gt[b]
        w, h = g0["size"]
        xs, ys = np.meshgrid(np.arange(0, w, 8.0), np.arange(0, h, 8.0))
        p0 = np.stack([xs.ravel(), ys.ravel()], 1)
        p1, ok = correspond(p0, g0["depth"], g1["depth"], g0["K"], g1["K"],
                            relative_pose(g0["cam_from_world"], g1["cam_from_world"]))
        h5io.write_raw_matches(raw, a, b, p0[ok], p1[ok] + rng.normal(0, 0.7, (ok.sum(), 2)),
                               rng.uniform(0.5, 1.0, ok.sum()), {"config": {"oracle": 0.7}})
    conf = from_dict(ReconstructConfig, {"refine": {"enabled": True, "after_mapping": True},
                                         "verify": {"random_seed": 0, "num_threads": 1},
                                         "map": {"random_seed": 0, "num_threads": 1}})
    out = tmp_path / "out"
    info = reconstruct(img, out, conf, raw_matches_path=raw)
    rows = {r[0]: r[2] for r in info["stage_table"]}
    assert "observations moved" in rows["refine"] and "mean length" in rows["refine"]
    assert "reprojection error" in rows["refine_model"]
    assert info["model_path"] == str(out / "sem_refined" / "sparse" / "0")
    assert (out / "refined" / "features.h5").is_file()
    m = info["metrics"]["SEM"]
    assert m["num_registered"] == len(names)
    refined = json.loads((out / "sem_refined" / "config.json").read_text())["stats"]
    assert refined["after"]["mean_reprojection_error"] < refined["before"]["mean_reprojection_error"]
    assert "refine" in m["timings"] and "refine_model" in m["timings"]
    again = reconstruct(img, out, conf, raw_matches_path=raw)
    for stage in ("tracks", "refine", "database", "verify", "map", "refine_model"):
        assert again["stages"][stage]["cached"], stage
    # off again: the database is rebuilt from the unrefined tracks; no refine stage in this run
    off = reconstruct(img, out, from_dict(ReconstructConfig, {"refine": {"enabled": False, "after_mapping": False},
                                                               "verify": {"random_seed": 0, "num_threads": 1},
                                                               "map": {"random_seed": 0, "num_threads": 1}}),
                      raw_matches_path=raw)
    assert "refine" not in {r[0] for r in off["stage_table"]}
    assert not off["stages"]["database"]["cached"]
    assert off["model_path"] == str(out / "sem" / "sparse" / "0")
    assert "refine" not in off["metrics"]["SEM"]["timings"]


def test_reconstruct_command_line_refine_flag():
    from sem_sfm.cli import parse_args
    from sem_sfm.reconstruct import conf_from_args

    conf = conf_from_args(parse_args(["reconstruct", "imgs", "out"]))
    assert conf.refine.enabled and conf.refine.after_mapping  # --refine all by default
    conf = conf_from_args(parse_args(["reconstruct", "imgs", "out", "--refine", "off"]))
    assert not conf.refine.enabled and not conf.refine.after_mapping
    conf = conf_from_args(parse_args(["reconstruct", "imgs", "out", "--refine", "tracks"]))
    assert conf.refine.enabled and not conf.refine.after_mapping
    conf = conf_from_args(parse_args(["reconstruct", "imgs", "out", "--refine", "all"]))
    assert conf.refine.enabled and conf.refine.after_mapping


def test_model_round_completes_tracks(scene, tmp_path):
    """Every point is observed in views 0-2 only: track completion finds it in view 3 where it projects,
    at its true position, so tracks get longer."""
    import pycolmap

    from sem_sfm.refine import _model_observations, refine_model

    images, gt = scene
    views, truth = _truth(gt, step=20)
    rng = np.random.default_rng(3)
    noisy = {v: truth[v] + (0 if i == 0 else rng.normal(0, 0.3, truth[v].shape)) for i, v in enumerate(views)}
    model, ids, point_of = _gt_model(tmp_path, gt, views, truth, noisy, views[:3])
    out = refine_model(model, images, tmp_path / "refined")
    stats = json.loads((out / "config.json").read_text())["stats"]
    n = len(truth[views[0]])
    assert stats["observations_added"] >= 0.5 * n
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.compute_mean_track_length() > 3.4
    img, _, p3d, xy, _ = _model_observations(rec)
    sel = img == ids[views[3]]
    err = np.linalg.norm(xy[sel] - truth[views[3]][[point_of[int(p)] for p in p3d[sel]]], axis=1)
    assert len(err) >= 0.5 * n and np.median(err) < 0.5 and np.percentile(err, 95) < 1.5
    # off: nothing added
    from sem_sfm.refine import RefineConfig

    out2 = refine_model(model, images, tmp_path / "refined_off", RefineConfig(complete=False))
    assert json.loads((out2 / "config.json").read_text())["stats"]["observations_added"] == 0


def test_track_completion_is_bounded(scene, tmp_path):
    """complete_max_track_length: points seen in views 0 and 2 are found in view 1 without a bound, and gain
    nothing at a bound of 2 views."""
    import pycolmap

    from sem_sfm.refine import RefineConfig, refine_model

    images, gt = scene
    views, truth = _truth(gt, step=20)
    model, _, _ = _gt_model(tmp_path, gt, views, truth, truth, [views[0], views[2]])
    n = len(truth[views[0]])
    lengths = {}
    for cap in (0, 2, 3):
        out = refine_model(model, images, tmp_path / f"cap{cap}", RefineConfig(complete_max_track_length=cap,
                                                                               model_rounds=1))
        rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
        lengths[cap] = np.array([p.track.length() for p in rec.points3D.values()])
    assert (lengths[0] >= 3).sum() >= 0.3 * n  # unbounded: completed in view 1 (and a few in view 3)
    assert lengths[2].max() == 2
    assert lengths[3].max() == 3 and (lengths[3] == 3).sum() >= 0.3 * n


def test_nearest_candidates_keeps_the_views_nearest_the_reference():
    from sem_sfm.refine import nearest_candidates

    centres = np.array([[0.0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0], [4, 0, 0]])
    ref = np.array([0, 4])  # point 0's reference is view 0, point 1's view 4
    cand_point = np.array([0, 0, 0, 1, 1, 1, 1])
    cand_img = np.array([3, 1, 2, 0, 1, 2, 3])
    keep = nearest_candidates(cand_point, cand_img, ref, centres, np.array([2, 1]))
    assert keep.tolist() == [1, 2, 6]  # point 0: views 1, 2; point 1: view 3
    assert nearest_candidates(cand_point, cand_img, ref, centres, np.array([0, 9])).tolist() == [3, 4, 5, 6]


def test_model_round_keeps_the_distortion_fixed_when_the_mapper_did(tmp_path):
    """When the mapper's distortion fallback kept the distortion-fixed run (or distortion refinement is off),
    the model round's bundle adjustment must not refine the distortion again; otherwise it follows the
    refinement settings."""
    import json

    from sem_sfm.mapping import MapConfig
    from sem_sfm.reconstruct import _refine_conf_for_model
    from sem_sfm.refine import RefineConfig

    conf = RefineConfig(enabled=True, after_mapping=True)
    (tmp_path / "config.json").write_text(json.dumps({"distortion_fallback": {"kept": "distortion_fixed"}}))
    assert _refine_conf_for_model(conf, MapConfig(), tmp_path).ba_refine_extra is False
    (tmp_path / "config.json").write_text(json.dumps({"distortion_fallback": {"kept": "distortion_refined"}}))
    assert _refine_conf_for_model(conf, MapConfig(), tmp_path).ba_refine_extra is True
    (tmp_path / "config.json").write_text(json.dumps({}))
    assert _refine_conf_for_model(conf, MapConfig(), tmp_path).ba_refine_extra is True
    assert _refine_conf_for_model(conf, MapConfig(ba_refine_extra_params=False), tmp_path).ba_refine_extra is False


def test_search_results_do_not_depend_on_job_order_or_chunks():
    """search() sorts the jobs by image before chunking them (fewer, larger passes in large scenes): every job's
    result is the one it gets alone in its chunk, in any order, with the chunks on one thread or side by side."""
    import torch

    from sem_sfm.config import replace
    from sem_sfm.refine import DenseMap, RefineConfig, _search_sorted, search

    import cv2

    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.random((96, 128), dtype=np.float32), (0, 0), 1.5)
    texture = (texture - texture.mean()) / texture.std()
    # the same texture in every image (plus a little noise of its own): each patch is found near where it is
    fm = {i: DenseMap(torch.from_numpy(texture + 0.05 * rng.standard_normal((96, 128), dtype=np.float32))[None],
                      1.0, 0.0, 1.0, 0.0, (128, 96)) for i in range(6)}
    J = 300
    obs = rng.integers(0, 6, J)
    ref = (obs + rng.integers(1, 6, J)) % 6
    xy = rng.uniform(15, 80, (J, 2))
    oxy = xy + rng.normal(0, 0.5, (J, 2))
    want = _search_sorted(fm, ref, xy, obs, oxy, replace(RefineConfig(), chunk=J))
    for workers in (1, 3):
        got = search(fm, ref, xy, obs, oxy, replace(RefineConfig(), chunk=7, search_workers=workers))
        for a, b in zip(got, want):
            np.testing.assert_array_equal(a, b)
    assert got[1].mean() > 0.5 and np.median(np.linalg.norm(got[0][got[1]] - xy[got[1]], axis=1)) < 0.3


def test_min_isotropy_refuses_moves_along_a_ridge():
    """Along a 1-D texture (stripes: the image varies along x only) a patch's correlation is a ridge in y whose
    argmax is a guess: without the isotropy test, moves are taken that land pixels off in y; with it they are
    refused, while on a texture that fixes both directions the moves are still taken and land on the truth."""
    import cv2
    import torch

    from sem_sfm.config import replace
    from sem_sfm.refine import DenseMap, RefineConfig, search

    rng = np.random.default_rng(1)
    blob = cv2.GaussianBlur(rng.random((96, 128), dtype=np.float32), (0, 0), 1.5)
    stripes = np.repeat(cv2.GaussianBlur(rng.random((1, 128), dtype=np.float32), (0, 0), 1.5), 96, 0)
    J = 400
    xy = rng.uniform(20, 76, (J, 2))
    oxy = xy + rng.normal(0, 0.7, (J, 2))
    assert RefineConfig().min_isotropy > 0
    for name, tex in (("blob", blob), ("stripes", stripes)):
        tex = (tex - tex.mean()) / tex.std()
        fm = {i: DenseMap(torch.from_numpy(tex + 0.05 * rng.standard_normal(tex.shape, dtype=np.float32))[None],
                          1.0, 0.0, 1.0, 0.0, (128, 96)) for i in range(2)}
        got = {m: search(fm, np.zeros(J, np.int64), xy, np.ones(J, np.int64), oxy,
                         replace(RefineConfig(), min_isotropy=m, subpixel=False)) for m in (0.0, 0.15)}
        err = {m: np.abs(g[0] - xy)[g[1]] for m, g in got.items()}
        if name == "blob":  # both directions fixed: the test changes (almost) nothing
            assert got[0.15][1].mean() > 0.9 and np.median(err[0.15].max(1)) < 0.3
        else:
            assert got[0.0][1].sum() > 100 and np.mean(err[0.0][:, 1] > 1.0) > 0.3  # guesses along the ridge
            assert got[0.15][1].mean() < 0.05  # refused
            assert np.median(err[0.0][:, 0]) < 0.3  # across the ridge the position was right

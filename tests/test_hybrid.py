"""sem_sfm.hybrid (``--features sem+sift``): snapping SEM's matches to SIFT keypoints, the one-to-one union,
and a database of the union that pycolmap maps.

The scene is the committed demo scene (its first 6 views, exact rendered ground truth). SIFT is pycolmap's real
extraction and matching; SEM's matches are made the way SEM makes them (image 0 on an 8-px grid, image 1 at the
rendered ground-truth correspondence plus noise), so that no trained weights are needed.
"""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

# the hybrid's own stages without the refinement (--refine off; its rounds are tested on their own)
NO_REFINE = {"enabled": False, "after_mapping": False}
SEEDED = {"random_seed": 0, "num_threads": 1}
# reconstruct --features sem+sift, seeded and single-threaded, without the refinement (dict for from_dict)
HYBRID_BASE = {"features": "sem+sift", "verify": SEEDED, "map": SEEDED, "refine": NO_REFINE,
               "sift": {"num_threads": 1, "device": "cpu", "verify": SEEDED, "map": SEEDED}}


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """``(image folder with the first 6 demo views, ground truth of those views, reference model folder)``."""
    from sem_sfm.scenes.gt import read_scene_gt, write_colmap_text

    demo = REPO / "sample_scenes" / "demo"
    root = tmp_path_factory.mktemp("hybrid_scene")
    if (demo / "gt" / "colmap_text" / "images.txt").is_file():
        gt = dict(list(read_scene_gt(demo).items())[:6])
        (root / "images").mkdir()
        for n in gt:
            shutil.copy(demo / "images" / n, root / "images" / n)
    else:
        from sem_sfm.scenes.library import write_scene

        write_scene("demo", root, n_views=6, size=(320, 240), overwrite=True)
        gt = read_scene_gt(root)
    write_colmap_text(root / "gt_model", [{"name": n, "K": g["K"], "size": g["size"],
                                           "cam_from_world": g["cam_from_world"]} for n, g in gt.items()])
    return root / "images", gt, root / "gt_model"


def _sem_like(gt, a, b, rng, noise=0.5, step=8):
    """SEM-like matches of views a, b: a grid of view a carried to view b by the truth, plus noise."""
    from sem_sfm.scenes.gt import correspond, relative_pose

    g0, g1 = gt[a], gt[b]
    w, h = g0["size"]
    xs, ys = np.meshgrid(np.arange(0, w, float(step)), np.arange(0, h, float(step)))
    p0 = np.stack([xs.ravel(), ys.ravel()], 1)
    p1, ok = correspond(p0, g0["depth"], g1["depth"], g0["K"], g1["K"],
                        relative_pose(g0["cam_from_world"], g1["cam_from_world"]))
    return p0[ok], p1[ok] + rng.normal(0, noise, (int(ok.sum()), 2)), rng.uniform(0.5, 1.0, int(ok.sum()))


def _write_sem_like(raw: Path, gt, seed: int, noise: float, step: int = 8, min_matches: int = 30,
                    keep: int | None = None) -> Path:
    """SEM-like oracle matches (:func:`_sem_like`) of every pair with at least ``min_matches`` of them (at most
    ``keep`` per pair) written to ``raw`` (matches_raw.h5)."""
    from sem_sfm import h5io

    rng = np.random.default_rng(seed)
    for a, b in itertools.combinations(sorted(gt), 2):
        p0, p1, sc = _sem_like(gt, a, b, rng, noise=noise, step=step)
        if len(p0) >= min_matches:
            h5io.write_raw_matches(raw, a, b, p0[:keep], p1[:keep], sc[:keep], {"config": {"oracle": noise}})
    return raw


def _transfer_error(gt, a, b, p0, p1):
    """``|p1 - truth(p0)|`` per match (NaN where the truth of p0 is not visible in b)."""
    from sem_sfm.scenes.gt import correspond, relative_pose

    g0, g1 = gt[a], gt[b]
    q, ok = correspond(p0, g0["depth"], g1["depth"], g0["K"], g1["K"],
                       relative_pose(g0["cam_from_world"], g1["cam_from_world"]))
    e = np.full(len(p0), np.nan)
    e[ok] = np.linalg.norm(p1[ok] - q[ok], axis=1)
    return e


@pytest.fixture(scope="module")
def sift(scene, tmp_path_factory):
    """The SIFT baseline's own features of the scene (``run_sift(features_only=True)``, exhaustive pairs)."""
    from sem_sfm.hybrid import read_sift_features
    from sem_sfm.mapping import MapConfig, VerifyConfig
    from sem_sfm.sift import SiftConfig, run_sift

    images, _, _ = scene
    out = tmp_path_factory.mktemp("sift_features")
    conf = SiftConfig(num_threads=1, device="cpu", verify=VerifyConfig(num_threads=1), map=MapConfig(num_threads=1))
    db = run_sift(images, out / "sift", conf=conf, features_only=True)
    assert db == out / "sift" / "database.db"
    assert json.loads((out / "sift" / "config.json").read_text())["features_complete"]
    return read_sift_features(db)


def test_snapped_matches_are_at_least_as_close_to_the_truth(scene, sift):
    """Snapped to SIFT keypoints, SEM-like matches are no farther from the rendered truth than before."""
    from sem_sfm.hybrid import HybridConfig, sift_locations, snap_pair

    _, gt, _ = scene
    kps, _ = sift
    conf = HybridConfig()
    names = sorted(gt)
    rng = np.random.default_rng(0)
    before, after, n_snapped = [], [], 0
    for a, b in zip(names[:-1], names[1:]):
        p0, p1, _ = _sem_like(gt, a, b, rng)
        i0, i1, sn = snap_pair(p0, p1, kps[a], kps[b], conf.snap_radius, conf.snap_tolerance,
                               sift_locations(kps[a], conf.location_eps), sift_locations(kps[b], conf.location_eps))
        s0, s1 = kps[a][i0[sn]], kps[b][i1[sn]]
        # snapped ends take SIFT's sub-pixel positions, within the radius of where SEM put them
        assert np.all(np.linalg.norm(s0 - p0[sn], axis=1) <= conf.snap_radius + 1e-9)
        assert np.all(np.linalg.norm(s1 - p1[sn], axis=1) <= conf.snap_radius + 1e-9)
        assert np.all(i0[~sn] == -1) and np.all(i1[~sn] == -1)
        e0 = _transfer_error(gt, a, b, p0[sn], p1[sn])
        e1 = _transfer_error(gt, a, b, s0, s1)
        ok = np.isfinite(e0) & np.isfinite(e1)
        before.append(e0[ok])
        after.append(e1[ok])
        n_snapped += int(sn.sum())
    before, after = np.concatenate(before), np.concatenate(after)
    assert n_snapped >= 50, n_snapped
    assert np.median(after) <= np.median(before), (np.median(after), np.median(before))
    assert np.mean(np.minimum(after, 10)) <= np.mean(np.minimum(before, 10))
    # the tolerance is what makes it so: snapping to the nearest keypoints alone (4 px) moves some matches far
    i0, i1, sn = snap_pair(p0, p1, kps[a], kps[b], 4.0, None)
    e_far = _transfer_error(gt, a, b, kps[a][i0[sn]], kps[b][i1[sn]])
    e_near = _transfer_error(gt, a, b, p0[sn], p1[sn])
    ok = np.isfinite(e_far) & np.isfinite(e_near)
    assert np.mean(np.minimum(e_far[ok], 10)) > np.mean(np.minimum(e_near[ok], 10))


def test_union_is_one_to_one_without_duplicates():
    """Duplicates across sources are kept once with both source bits; conflicts resolve by priority."""
    from sem_sfm.hybrid import SEM, SIFT, union_matches

    sift_m = (np.array([0, 1, 2, 3]), np.array([0, 1, 2, 3]), np.full(4, 0.5), SIFT)
    # (0,0) found by SEM too; (1,5) conflicts with SIFT's (1,1) on keypoint 1 of image 0; (4,3) with (3,3);
    # (6,6) twice from SEM (two SEM matches snapped to one SIFT pair)
    sem_m = (np.array([0, 1, 4, 6, 6]), np.array([0, 5, 3, 6, 6]), np.array([0.9, 0.8, 0.2, 0.7, 0.6]), SEM)
    m, s, src, c = union_matches([sift_m, sem_m], prefer="sem")
    got = {tuple(x): int(b) for x, b in zip(m.tolist(), src)}
    assert got == {(0, 0): SEM | SIFT, (1, 5): SEM, (2, 2): SIFT, (4, 3): SEM, (6, 6): SEM}
    assert c == {"duplicates": 2, "conflicts": 2}
    m2, _, src2, _ = union_matches([sift_m, sem_m], prefer="sift")
    got2 = {tuple(x): int(b) for x, b in zip(m2.tolist(), src2)}
    assert got2 == {(0, 0): SEM | SIFT, (1, 1): SIFT, (2, 2): SIFT, (3, 3): SIFT, (6, 6): SEM}
    assert np.isclose(s[[k for k, x in enumerate(m.tolist()) if x == [6, 6]][0]], 0.7)  # the best score


def test_combine_on_the_scene_is_one_to_one_and_keeps_sift_keypoints(scene, sift):
    from sem_sfm.hybrid import SEM, SIFT, HybridConfig, combine, graph_track_sources, sift_locations

    _, gt, _ = scene
    kps, sift_m = sift
    rng = np.random.default_rng(1)
    raw = {(a, b): _sem_like(gt, a, b, rng) for a, b in itertools.combinations(sorted(gt), 2)}
    res = combine(raw, kps, sift_m, HybridConfig())
    for n in gt:  # SIFT's keypoints first, unchanged, then SEM's new ones
        assert res.num_sift[n] == len(kps[n])
        np.testing.assert_array_equal(res.keypoints[n][: len(kps[n])], kps[n].astype(np.float32))
    n_both = 0
    for (a, b), m in res.matches.items():
        assert len(np.unique(m, axis=0)) == len(m)  # no duplicate match
        assert len(np.unique(m[:, 0])) == len(m) and len(np.unique(m[:, 1])) == len(m)  # one-to-one
        assert m[:, 0].max() < len(res.keypoints[a]) and m[:, 1].max() < len(res.keypoints[b])
        src = res.sources[(a, b)]
        assert set(np.unique(src).tolist()) <= {SEM, SIFT, SEM | SIFT}
        # SIFT-only matches join SIFT keypoints (at their first orientation)
        sm = m[src == SIFT]
        assert np.all(sm[:, 0] < res.num_sift[a]) and np.all(sm[:, 1] < res.num_sift[b])
        ca = sift_locations(kps[a], 0.01)
        assert np.all(ca[sm[:, 0]] == sm[:, 0])
        n_both += int((src == (SEM | SIFT)).sum())
    st = res.stats
    assert st["sem_snapped"] > 0 and st["sift_matches"] > 0 and st["sem_merged_matches"] > 0
    assert n_both == st["matches_both"] > 0  # SEM confirms SIFT matches
    assert st["matches"] == st["matches_sem_only"] + st["matches_sift_only"] + st["matches_both"]
    g = graph_track_sources(res)
    assert g["mixed"] > 0 and g["mixed"] + g["sem_only"] + g["sift_only"] == g["tracks"]


def test_reconstruct_sem_plus_sift_maps_and_shows_three_columns(scene, tmp_path):
    """``reconstruct --features sem+sift --with-sift`` with SEM-like raw matches: the hybrid database is mapped by
    pycolmap, the SIFT baseline maps the same SIFT features, and a re-run reuses every stage."""
    from sem_sfm import h5io
    from sem_sfm.config import from_dict
    from sem_sfm.database import KEYPOINT_SHIFT, read_keypoints
    from sem_sfm.reconstruct import ReconstructConfig, reconstruct

    images, gt, ref = scene
    raw = _write_sem_like(tmp_path / "raw.h5", gt, seed=2, noise=0.3)
    conf = from_dict(ReconstructConfig, HYBRID_BASE)
    out = tmp_path / "out"
    info = reconstruct(images, out, conf, reference_path=ref, raw_matches_path=raw, with_sift=True)
    assert list(info["metrics"]) == ["SEM", "SEM+SIFT", "SIFT"]
    hm = info["metrics"]["SEM+SIFT"]
    assert hm["num_registered"] == len(gt), hm
    assert hm["auc"]["5"] >= 90.0, hm["auc"]
    mt = hm["mixed_tracks"]
    assert mt["mixed"] > 0 and mt["tracks"] == hm["num_points3D"]
    assert mt["mixed"] + mt["sem_only"] + mt["sift_only"] + mt["no_direct_match"] == mt["tracks"]
    assert mt["keypoints_sift"] + mt["keypoints_sem"] + mt["keypoints_both"] == mt["tracks"]
    assert "tracks mixing SEM and SIFT" in info["table"] and "SEM+SIFT" in info["table"]
    assert info["model_path"] == str(out / "hybrid" / "model" / "sparse" / "0")
    assert "SIFT" in info["hybrid_description"] and "px" in info["hybrid_description"]
    # the SIFT baseline mapped the very keypoints the hybrid starts from, extracted once
    sift_kp = read_keypoints(out / "sift" / "database.db")
    hybrid_kp = read_keypoints(out / "hybrid" / "database.db")
    for n in gt:
        np.testing.assert_allclose(hybrid_kp[n][: len(sift_kp[n])], sift_kp[n], atol=1e-4)
        assert len(hybrid_kp[n]) > len(sift_kp[n])  # plus SEM's new keypoints
    rec = json.loads((out / "sift" / "config.json").read_text())
    tim = json.loads((out / "sift" / "timings.json").read_text())
    assert rec["complete"] and tim["extraction"] == rec["feature_timings"]["extraction"]
    feats = h5io.read_features(out / "hybrid" / "features.h5", sorted(gt)[0])[0]
    np.testing.assert_allclose(feats[: len(sift_kp[sorted(gt)[0]])] + KEYPOINT_SHIFT, sift_kp[sorted(gt)[0]],
                               atol=1e-4)
    again = reconstruct(images, out, conf, reference_path=ref, raw_matches_path=raw, with_sift=True)
    for stage in ("sift_features", "hybrid", "hybrid_database", "hybrid_verify", "hybrid_map", "sift"):
        assert again["stages"][stage]["cached"], stage
    assert again["metrics"]["SEM+SIFT"]["auc"] == hm["auc"]
    # the report's three columns (what `sem-sfm compare --features sem+sift` writes after this reconstruct)
    from sem_sfm.report import PRESETS, Side, _hybrid_side, write_report

    hybrid = _hybrid_side(out)
    assert hybrid.model_path == out / "hybrid" / "model" / "sparse" / "0" and hybrid.extra_metrics["mixed_tracks"]
    sides = [Side("SEM", out / "sem" / "sparse" / "0", out / "database.db"), hybrid,
             Side("SIFT", out / "sift" / "sparse" / "0", out / "sift" / "database.db")]
    res = write_report(out / "report", sides, images, ref, PRESETS.get_conf("draft", {"view3d": False}),
                       pairs_path=out / "pairs.txt")
    assert res["labels"] == ["SEM", "SEM+SIFT", "SIFT"]
    page = Path(res["report_path"]).read_text()
    assert info["hybrid_description"].replace("'", "&#x27;") in page and "tracks mixing SEM and SIFT" in page


def test_features_flag_default_is_sem():
    from sem_sfm.cli import build_parser
    from sem_sfm.reconstruct import ReconstructConfig, conf_from_args

    assert ReconstructConfig().features == "sem"
    p = build_parser()
    args = p.parse_args(["reconstruct", "imgs", "out"])
    assert conf_from_args(args).features == "sem"
    args = p.parse_args(["reconstruct", "imgs", "out", "--features", "sem+sift"])
    assert conf_from_args(args).features == "sem+sift"


def test_match_into_database_sem_plus_sift_is_mapped(scene, tmp_path):
    """``sem-sfm match --database_path DB --features sem+sift``: SIFT's keypoints first, then SEM's; pycolmap maps
    the database (verified with SEM's inlier threshold)."""
    from sem_sfm.config import from_dict
    from sem_sfm.database import create_database, read_keypoints, read_matches
    from sem_sfm.mapping import MapConfig, VerifyConfig, run_mapping, verify
    from sem_sfm.reconstruct import SEM_MIN_NUM_INLIERS
    from sem_sfm.workflow import WorkflowConfig, match_into_database

    images, gt, _ = scene
    raw = _write_sem_like(tmp_path / "raw.h5", gt, seed=3, noise=0.3)
    db = create_database(images, tmp_path / "user.db")
    conf = from_dict(WorkflowConfig, {"features": "sem+sift", "sift": {"num_threads": 1, "device": "cpu"}})
    match_into_database(db, images, tmp_path / "work", conf=conf, raw_matches_path=raw)
    sift_kp = read_keypoints(tmp_path / "work" / "sift" / "database.db")
    kp = read_keypoints(db)
    for n in gt:
        np.testing.assert_allclose(kp[n][: len(sift_kp[n])], sift_kp[n], atol=1e-4)
    info = json.loads((tmp_path / "work" / "hybrid.json").read_text())
    assert info["stats"]["matches_both"] > 0 and info["stats"]["sem_snapped"] > 0
    m = read_matches(db)
    assert sum(len(x) for x in m.values()) == info["stats"]["matches"]
    verify(db, None, VerifyConfig(min_num_inliers=SEM_MIN_NUM_INLIERS, random_seed=0, num_threads=1))
    sparse = run_mapping(db, images, tmp_path / "model", MapConfig(random_seed=0, num_threads=1))
    import pycolmap

    assert pycolmap.Reconstruction(str(sparse)).num_reg_images() == len(gt)


def test_radius_and_tolerance_grow_with_sems_downscale():
    """With ``scale_with_matcher`` the radius and tolerance are pixels of SEM's input: an image SEM matched at half
    size doubles them (:func:`sem_sfm.hybrid.matcher_scales`)."""
    from sem_sfm.hybrid import HybridConfig, combine, matcher_scales

    assert matcher_scales({"a": (1280, 960), "b": (640, 480), "c": (320, 240)}, 640) == {"a": 2.0, "b": 1.0, "c": 1.0}
    sift_kp = {"a": np.array([[106.0, 100.0]]), "b": np.array([[56.5, 50.0]])}  # 6 px from the ends, 0.5 px apart
    raw = {("a", "b"): (np.array([[100.0, 100.0]]), np.array([[50.0, 50.0]]), np.array([0.9]))}
    conf = HybridConfig()  # 4 px, 1 px
    assert combine(raw, sift_kp, {}, conf).stats["sem_snapped"] == 0
    assert combine(raw, sift_kp, {}, conf, scales={"a": 2.0, "b": 2.0}).stats["sem_snapped"] == 1
    far = {"a": sift_kp["a"], "b": np.array([[59.0, 50.0]])}  # 3 px apart: beyond even the doubled tolerance
    assert combine(raw, far, {}, conf, scales={"a": 2.0, "b": 2.0}).stats["sem_snapped"] == 0


def test_sem_failing_alone_does_not_stop_sem_plus_sift(scene, tmp_path):
    """SEM's matches too few for SEM's own model (under SEM's 50 verified inliers a pair): ``--features sem+sift``
    still reconstructs from the union, and SEM's column says it failed."""
    from sem_sfm.config import from_dict
    from sem_sfm.reconstruct import ReconstructConfig, reconstruct

    images, gt, ref = scene
    # a sparse grid: few matches a pair
    raw = _write_sem_like(tmp_path / "raw.h5", gt, seed=4, noise=0.3, step=48, min_matches=8, keep=40)
    conf = from_dict(ReconstructConfig, HYBRID_BASE)
    info = reconstruct(images, tmp_path / "out", conf, reference_path=ref, raw_matches_path=raw)
    assert list(info["metrics"]) == ["SEM", "SEM+SIFT"]
    assert info["metrics"]["SEM"].get("failed") and info["metrics"]["SEM"]["num_registered"] == 0
    assert info["metrics"]["SEM+SIFT"]["num_registered"] >= len(gt) - 1
    assert info["error"] is None and info["model_path"].endswith("hybrid/model/sparse/0")


def test_reconstruct_sem_plus_sift_refine_all_refines_the_hybrids_model(scene, tmp_path):
    """``reconstruct --features sem+sift --refine all --with-sift``: the model round also runs on the hybrid's model
    (``hybrid/model_refined``, its own stage), the SEM+SIFT column is that refined model (lower reprojection error
    than the mapped one), the hybrid's SIFT keypoints keep their positions in its database, a re-run reuses the
    round, and ``--refine off`` serves the mapped hybrid model again."""
    from sem_sfm.config import from_dict
    from sem_sfm.database import read_keypoints
    from sem_sfm.evaluate import evaluate_model
    from sem_sfm.reconstruct import ReconstructConfig, reconstruct

    images, gt, ref = scene
    raw = _write_sem_like(tmp_path / "raw.h5", gt, seed=5, noise=0.5)
    base = HYBRID_BASE
    conf = from_dict(ReconstructConfig, {**base, "refine": {"enabled": True, "after_mapping": True}})
    out = tmp_path / "out"
    info = reconstruct(images, out, conf, reference_path=ref, raw_matches_path=raw, with_sift=True)
    refined_dir = out / "hybrid" / "model_refined"
    assert info["model_path"] == str(refined_dir / "sparse" / "0")
    assert (refined_dir / "sparse" / "0" / "images.bin").is_file()
    rows = {r[0]: r[2] for r in info["stage_table"]}
    assert "refine_model" in rows and "hybrid_refine_model" in rows  # SEM's round and the hybrid's
    assert "reprojection error" in rows["hybrid_refine_model"] and "observations moved" in rows["hybrid_refine_model"]
    stats = json.loads((refined_dir / "config.json").read_text())["stats"]
    assert stats["moved"] > 0
    assert len(stats["rounds"]) == ReconstructConfig().hybrid_model_rounds == 1  # the hybrid's own number of rounds
    sem_rounds = json.loads((out / "sem_refined" / "config.json").read_text())["stats"]["rounds"]
    assert len(sem_rounds) >= 1 and len(sem_rounds) <= ReconstructConfig().refine.model_rounds
    hm = info["metrics"]["SEM+SIFT"]
    mapped = evaluate_model(out / "hybrid" / "model", ref)
    again_eval = evaluate_model(refined_dir, ref)
    # the column is the refined model, not the mapped one
    assert hm["num_registered"] == len(gt) and hm["auc"]["5"] >= 90.0, hm
    assert np.isclose(hm["mean_reprojection_error"], again_eval["mean_reprojection_error"])
    assert np.isclose(hm["mean_reprojection_error"], stats["after"]["mean_reprojection_error"], atol=1e-6)
    assert hm["mean_reprojection_error"] < mapped["mean_reprojection_error"], (hm, mapped)
    assert hm["num_points3D"] == again_eval["num_points3D"]
    assert "refine_model" in hm["timings"] and hm["timings"]["refine_model"] > 0
    mt = hm["mixed_tracks"]
    assert mt["tracks"] == hm["num_points3D"] and mt["mixed"] > 0
    kinds = ("keypoints_sift", "keypoints_sem", "keypoints_both", "keypoints_added_only")
    assert sum(mt[k] for k in kinds) == mt["tracks"]
    assert 0 <= mt["observations_added"] <= stats["observations_added"]
    table = info["table"].splitlines()
    head = table[0].split()
    err_row = next(r for r in table if r.startswith("mean reproj. error"))
    value = err_row.split()[head.index("SEM+SIFT") - len(head)]  # (counted from the right: names have spaces)
    assert float(value) == pytest.approx(hm["mean_reprojection_error"], abs=6e-4)
    # the hybrid's database keeps SIFT's keypoints where SIFT put them (no refinement before the database)
    sift_kp = read_keypoints(out / "sift" / "database.db")
    hybrid_kp = read_keypoints(out / "hybrid" / "database.db")
    for n in gt:
        np.testing.assert_allclose(hybrid_kp[n][: len(sift_kp[n])], sift_kp[n], atol=1e-4)
    # a re-run reuses the round and reports the same column
    stamp = (refined_dir / "config.json").stat().st_mtime_ns
    again = reconstruct(images, out, conf, reference_path=ref, raw_matches_path=raw, with_sift=True)
    assert again["stages"]["hybrid_refine_model"]["cached"] and again["stages"]["hybrid_map"]["cached"]
    assert (refined_dir / "config.json").stat().st_mtime_ns == stamp
    assert again["metrics"]["SEM+SIFT"]["mean_reprojection_error"] == hm["mean_reprojection_error"]
    assert again["metrics"]["SEM+SIFT"]["auc"] == hm["auc"]
    # refinement off: the mapped hybrid model is the column again, without the round's time
    off = reconstruct(images, out, from_dict(ReconstructConfig, base), reference_path=ref, raw_matches_path=raw,
                      with_sift=True)
    assert off["model_path"] == str(out / "hybrid" / "model" / "sparse" / "0")
    assert "hybrid_refine_model" not in {r[0] for r in off["stage_table"]}
    assert "refine_model" not in off["metrics"]["SEM+SIFT"]["timings"]
    assert np.isclose(off["metrics"]["SEM+SIFT"]["mean_reprojection_error"], mapped["mean_reprojection_error"])

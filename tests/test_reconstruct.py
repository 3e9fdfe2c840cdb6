"""sem_sfm.reconstruct: the pipeline after matching on a rendered scene, and the stage caches.

``test_exact_dense_matches_reconstruct_the_scene`` feeds the pipeline's downstream stages
(tracks -> database -> verify -> map -> evaluate, the real COLMAP) with dense matches made the
way SEM makes them (image 0 on its 8-px coarse grid, image 1 at the rendered ground-truth
correspondence plus noise), so it checks the merge and everything after it against the scene's
ground truth without depending on trained weights. The end-to-end test runs the real SEM (the
shipped weights if any, else random ones) and checks the caching, not the accuracy.
"""

from __future__ import annotations

import itertools
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The committed demo scene (first 6 views) if present, else a small rendering of it."""
    from sem_sfm.scenes.gt import read_scene_gt

    demo = REPO / "sample_scenes" / "demo"
    if (demo / "gt" / "colmap_text" / "images.txt").is_file():
        gt = read_scene_gt(demo)
        return demo, dict(list(gt.items())[:6])
    from sem_sfm.scenes.library import write_scene

    out = tmp_path_factory.mktemp("demo")
    write_scene("demo", out, n_views=8, size=(320, 240), overwrite=True)
    return out, read_scene_gt(out)


def _oracle_matches(gt, path, noise=0.3, seed=0, outliers=0.0):
    from sem_sfm import h5io
    from sem_sfm.scenes.gt import correspond, relative_pose

    rng = np.random.default_rng(seed)
    n_pairs = 0
    for a, b in itertools.combinations(sorted(gt), 2):
        g0, g1 = gt[a], gt[b]
        w, h = g0["size"]
        xs, ys = np.meshgrid(np.arange(0, w, 8.0), np.arange(0, h, 8.0))
        p0 = np.stack([xs.ravel(), ys.ravel()], 1)
        p1, ok = correspond(p0, g0["depth"], g1["depth"], g0["K"], g1["K"],
                            relative_pose(g0["cam_from_world"], g1["cam_from_world"]))
        if ok.sum() < 30:
            continue
        k0, k1 = p0[ok], p1[ok] + rng.normal(0, noise, (ok.sum(), 2))
        bad = rng.random(len(k1)) < outliers
        k1[bad] = rng.uniform([0, 0], [w - 1, h - 1], (bad.sum(), 2))
        h5io.write_raw_matches(path, a, b, k0, k1, rng.uniform(0.5, 1.0, len(k0)), {"config": {"oracle": noise}})
        n_pairs += 1
    return n_pairs


def test_exact_dense_matches_reconstruct_the_scene(scene, tmp_path):
    """`reconstruct` with SEM-like exact dense matches (``raw_matches_path``): every stage after
    matching is the real one (merge, COLMAP database, verification, incremental mapping)."""
    import shutil

    from sem_sfm.config import from_dict
    from sem_sfm.reconstruct import ReconstructConfig, reconstruct

    root, gt = scene
    names = sorted(gt)
    img = tmp_path / "images"
    img.mkdir()
    for n in names:
        shutil.copy(root / "images" / n, img / n)
    raw = tmp_path / "oracle_raw.h5"
    assert _oracle_matches(gt, raw) >= len(names)
    gt_dir = tmp_path / "gt"
    _subset_reference(root / "gt" / "colmap_text", names, gt_dir)
    conf = from_dict(ReconstructConfig, {"verify": {"random_seed": 0, "num_threads": 1},
                                         "map": {"random_seed": 0, "num_threads": 1}})
    out = tmp_path / "out"
    info = reconstruct(img, out, conf, reference_path=gt_dir, raw_matches_path=raw)
    tracks = json.loads((out / "tracks" / "tracks.json").read_text())["tracks"]
    # a grid point of view i is matched in the pairs (i, j > i) that see it: on an orbit, stars of
    # 2-4 views; the merge keeps them (naive import would give exactly 2)
    assert tracks["mean_length"] >= 2.4 and int(max(map(int, tracks["histogram"]))) >= 4
    m = info["metrics"]["SEM"]
    assert (out / "sem" / "sparse" / "0" / "images.bin").is_file()
    assert (out / "sem" / "sparse" / "0" / "images.txt").is_file()
    assert m["num_registered"] == len(names)
    assert m["mean_track_length"] >= 3.0  # COLMAP's own tracks, not length-2 fragments
    assert m["auc"]["5"] >= 90.0, m["auc"]
    assert m["mean_reprojection_error"] < 1.0
    # a re-run reuses every stage
    again = reconstruct(img, out, conf, reference_path=gt_dir, raw_matches_path=raw)
    for stage in ("pairs", "tracks", "database", "verify", "map"):
        assert again["stages"][stage]["cached"], stage
    assert again["metrics"]["SEM"]["auc"] == m["auc"]


def _subset_reference(model_dir, names, out):
    """A COLMAP text model holding only the images ``names`` of ``model_dir``."""
    out.mkdir(parents=True, exist_ok=True)
    keep = set(names)
    lines = [ln for ln in (model_dir / "images.txt").read_text().splitlines() if not ln.startswith("#")]
    kept = []
    for head, pts in zip(lines[0::2], lines[1::2] + [""] * (len(lines[0::2]) - len(lines[1::2]))):
        if head.split()[-1] in keep:
            kept += [head, pts]
    (out / "images.txt").write_text("\n".join(kept) + "\n")
    (out / "cameras.txt").write_text((model_dir / "cameras.txt").read_text())
    (out / "points3D.txt").write_text("")


def test_reconstruct_end_to_end_caches_and_refuses_foreign_output(scene, tmp_path):
    """The real command on 4 small views: a re-run reuses every stage (matches untouched), and a
    folder not made by reconstruct is refused without --overwrite."""
    import shutil

    from sem_sfm.errors import NothingReconstructed, SemSfmError
    from sem_sfm.match import MatchConfig
    from sem_sfm.reconstruct import ReconstructConfig, reconstruct

    root, gt = scene
    img = tmp_path / "images"
    img.mkdir()
    for n in sorted(gt)[:4]:
        shutil.copy(root / "images" / n, img / n)
    conf = ReconstructConfig(match=MatchConfig(resize_max=128, device="cpu", num_threads=1))
    out = tmp_path / "out"

    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                return reconstruct(img, out, conf)
            except (NothingReconstructed, SemSfmError) as e:  # random weights may give no model
                return str(e)

    run()
    raw = out / "matches_raw.h5"
    assert raw.is_file() and len(__import__("sem_sfm.h5io").h5io.list_raw_pairs(raw)) == 6
    mtime = raw.stat().st_mtime_ns
    tracks_mtime = (out / "tracks" / "features.h5").stat().st_mtime_ns
    db_rec = out / "database.db.config.json"  # rewritten whenever the database is (re)created
    db_mtime = db_rec.stat().st_mtime_ns
    run()
    assert raw.stat().st_mtime_ns == mtime
    assert (out / "tracks" / "features.h5").stat().st_mtime_ns == tracks_mtime
    assert db_rec.stat().st_mtime_ns == db_mtime
    summary = json.loads((out / "reconstruct.json").read_text())
    for stage in ("pairs", "match", "tracks", "database"):
        assert summary["stages"][stage]["complete"] and summary["stages"][stage]["cached"], stage
    # a changed merge setting recomputes the merge and what follows, but not the matches
    from sem_sfm.tracks import TracksConfig

    conf = ReconstructConfig(match=conf.match, tracks=TracksConfig(cell_size=4.0))
    run()
    summary = json.loads((out / "reconstruct.json").read_text())
    assert summary["stages"]["match"]["cached"] and not summary["stages"]["tracks"]["cached"]
    assert json.loads((out / "tracks" / "tracks.json").read_text())["config"]["cell_size"] == 4.0

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(SemSfmError, match="not made by `sem-sfm reconstruct`"):
        reconstruct(img, foreign, conf)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_reconstruct_scans_the_image_folder_once(scene, tmp_path, monkeypatch):
    """One `reconstruct` run (pairs, real SEM matching, database, verify, mapping and the SIFT baseline) walks the
    image folder once and opens each file there once: every stage works from that one scan, and the files it
    skipped are reported from it (by reconstruct and by the SIFT stage)."""
    import shutil

    from sem_sfm import h5io, images
    from sem_sfm.errors import NothingReconstructed
    from sem_sfm.mapping import MapConfig, VerifyConfig
    from sem_sfm.match import MatchConfig
    from sem_sfm.reconstruct import ReconstructConfig, reconstruct
    from sem_sfm.sift import SiftConfig

    root, gt = scene
    img = tmp_path / "images"
    img.mkdir()
    names = sorted(gt)[:4]
    for n in names:
        shutil.copy(root / "images" / n, img / n)
    (img / "notes.jpg").write_text("not a photo")
    shutil.copy(img / names[0], img / "zz_copy.png")  # same bytes as names[0]: skipped as a duplicate
    images._PROBE_CACHE.clear()  # every file is really opened, not served from an earlier test's probe
    images._DIGEST_CACHE.clear()

    walks, scans, probes = [], [], []
    real_walk, real_scan, real_probe = images._candidates, images.scan_images, images._probe
    monkeypatch.setattr(images, "_candidates", lambda *a, **k: walks.append(a[0]) or real_walk(*a, **k))
    monkeypatch.setattr(images, "scan_images", lambda *a, **k: scans.append(a[0]) or real_scan(*a, **k))
    monkeypatch.setattr(images, "_probe", lambda path: probes.append(Path(path).name) or real_probe(path))

    seeded = {"random_seed": 0, "num_threads": 1}
    conf = ReconstructConfig(
        match=MatchConfig(resize_max=128, device="cpu", num_threads=1),
        verify=VerifyConfig(**seeded), map=MapConfig(**seeded),
        sift=SiftConfig(max_image_size=320, max_num_features=1024, num_threads=1,
                        verify=VerifyConfig(**seeded), map=MapConfig(**seeded)))
    out = tmp_path / "out"

    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            try:
                reconstruct(img, out, conf, with_sift=True)
            except NothingReconstructed:  # SEM's map may fail on 4 tiny views; the stages still ran
                pass
        return json.loads((out / "reconstruct.json").read_text())

    summary = run()
    assert len(walks) == 1 and len(scans) == 1, (walks, scans)
    assert sorted(probes) == sorted(names + ["notes.jpg", "zz_copy.png"])  # each file checked once, by the scan
    # the stages really ran from that scan: SEM matched all 6 pairs of the 4 usable images, the database holds
    # them, mapping and SIFT ran (SIFT records what the scan skipped)
    assert len(h5io.list_raw_pairs(out / "matches_raw.h5")) == 6
    assert json.loads((out / "database.db.config.json").read_text())["num_images"] == 4
    for stage in ("pairs", "match", "tracks", "database", "sift"):
        assert summary["stages"][stage]["complete"] and not summary["stages"][stage]["cached"], stage
    assert (out / "sem" / "config.json").is_file()  # run_mapping was called (it writes its record first)
    skipped = {s["name"]: s["reason"] for s in summary["images"]["skipped"]}
    assert summary["images"]["num_images"] == 4
    assert set(skipped) == {"notes.jpg", "zz_copy.png"}
    assert skipped["zz_copy.png"] == f"duplicate: same bytes as {names[0]}"
    sift_rec = json.loads((out / "sift" / "config.json").read_text())
    assert {s["name"] for s in sift_rec["skipped_images"]} == set(skipped)

    # a re-run that reuses every stage still scans once (to notice a changed folder), and only once
    walks.clear(), scans.clear(), probes.clear()
    again = run()
    assert len(walks) == 1 and len(scans) == 1
    assert again["stages"]["match"]["cached"] and again["stages"]["sift"]["cached"]


@pytest.mark.slow
def test_kill_during_matching_then_rerun_loses_nothing(scene, tmp_path):
    """kill -9 the real command while it matches; the re-run keeps every finished pair."""
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import time

    from sem_sfm import h5io

    root, gt = scene
    img = tmp_path / "images"
    img.mkdir()
    for n in sorted(gt)[:6]:
        shutil.copy(root / "images" / n, img / n)
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sem_sfm", "reconstruct", str(img), str(out), "--resize_max", "160",
           "--num_threads", "1", "--device", "cpu"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    raw = out / "matches_raw.h5"
    done_at_kill = 0
    t0 = time.time()
    while time.time() - t0 < 300 and proc.poll() is None:
        time.sleep(0.5)
        try:
            done_at_kill = len(h5io.list_raw_pairs(raw)) if raw.exists() else 0
        except Exception:  # noqa: BLE001 - the writer may hold the file
            continue
        if done_at_kill >= 3:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert 3 <= done_at_kill < 15
    subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=600)
    assert len(h5io.list_raw_pairs(raw)) == 15
    info = json.loads(raw.with_suffix(".json").read_text())
    assert info["pairs_reused"] >= done_at_kill and info["pairs_matched_this_run"] == 15 - info["pairs_reused"]


def test_command_line_mapper_and_cameras_apply_to_sift_too():
    """``--mapper`` / camera options change SEM and the SIFT baseline alike; seeds stay fixed."""
    import argparse

    from sem_sfm.reconstruct import add_cli, conf_from_args

    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    c = conf_from_args(parser.parse_args(["reconstruct", "imgs", "out", "--mapper", "global",
                                          "--camera_mode", "PER_IMAGE"]))
    assert c.map.mapper == c.sift.map.mapper == "global"
    assert c.database.camera_mode == c.sift.camera_mode == "PER_IMAGE"
    # nested overrides keep the values the defaults' factories set (a shallow merge lost them)
    assert c.map.random_seed == c.sift.map.random_seed == c.sift.verify.random_seed == 0
    d = conf_from_args(parser.parse_args(["reconstruct", "imgs", "out"]))
    assert d.sift.map.mapper == "incremental" and d.sift.map.random_seed == 0
    assert d.map.distortion_fallback and d.sift.map.distortion_fallback


def test_recheck_rounds_flag_reaches_both_mappers():
    import argparse

    from sem_sfm.reconstruct import add_cli, conf_from_args

    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    c = conf_from_args(parser.parse_args(["reconstruct", "imgs", "out", "--recheck_rounds", "0"]))
    assert c.map.recheck_rounds == c.sift.map.recheck_rounds == 0
    assert conf_from_args(parser.parse_args(["reconstruct", "imgs", "out"])).sift.map.recheck_rounds == 3


def test_map_stage_line_says_what_the_mapper_did(tmp_path):
    from sem_sfm.reconstruct import _map_detail

    sparse = tmp_path / "sparse" / "0"
    assert _map_detail(sparse, tmp_path) == str(sparse)  # no record (yet)
    (tmp_path / "config.json").write_text(json.dumps({
        "distortion_fallback": {"kept": "distortion_fixed"},
        "recheck": {"kept_round": 2, "pairs_dropped": [["a.png", "b.png"], ["a.png", "c.png"]]}}))
    line = _map_detail(sparse, tmp_path)
    assert "kept the distortion-fixed run" in line and "round 2 kept, 2 contradicted pair(s)" in line
    (tmp_path / "config.json").write_text(json.dumps({"recheck": {"kept_round": 0, "pairs_dropped": []}}))
    assert _map_detail(sparse, tmp_path) == str(sparse)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim and /proc: Linux")
def test_release_memory_gives_freed_heap_back_and_runs_after_every_stage(tmp_path, monkeypatch):
    """Freed small allocations stay mapped under glibc until trimmed: release_memory returns them (a later
    stage then starts from what is in use), and the stage runner calls it after each stage."""
    from sem_sfm import reconstruct as R
    from sem_sfm.safety import release_memory

    def rss_mb():
        with open("/proc/self/status") as f:
            return next(int(line.split()[1]) // 1024 for line in f if line.startswith("VmRSS:"))

    junk = [bytearray(1500) for _ in range(200_000)]  # ~300 MB of small blocks
    keep = junk[::500]  # a few survivors pin the heap's top, so free() alone gives nothing back
    del junk
    before = rss_mb()
    after = release_memory()
    assert after is not None and after <= rss_mb() + 1
    assert before - after > 150, (before, after)
    del keep
    calls = []
    monkeypatch.setattr(R, "release_memory", lambda: calls.append(1))
    st = R._Stages(tmp_path, R.ReconstructConfig())
    st.run("a", "k", lambda reuse: 1)
    st.run("b", "k", lambda reuse: 2)
    assert len(calls) == 2

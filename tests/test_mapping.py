"""Verification and mapping on a synthetic COLMAP database with known ground truth.

``pycolmap.synthesize_dataset`` builds a scene (cameras, 3D points, noisy 2D observations,
outlier matches) and its database; ``sem-sfm verify`` + ``sem-sfm map`` must recover the
poses, checked by the evaluator against the synthetic ground truth.
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sem_sfm.cli import main
from sem_sfm.evaluate import evaluate_model
from sem_sfm.mapping import MapConfig, VerifyConfig, run_mapping, verify, verify_record_path
from sem_sfm.errors import NothingReconstructed, SemSfmError

NUM_IMAGES = 8


def make_synthetic(root: Path, num_images: int = NUM_IMAGES, seed: int = 1, num_cameras: int = 1,
                   k: float = 0.05) -> dict[str, Path]:
    """Database (matches with 20 % outliers, NO two-view geometries) + GT model + image folder; ``num_cameras``
    cameras (SIMPLE_RADIAL, distortion ``k``), each taking an equal share of the images."""
    pycolmap.set_random_seed(seed)
    root.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs = num_cameras
    opts.num_cameras_per_rig = 1
    opts.num_frames_per_rig = num_images // num_cameras
    opts.camera_params = [1280.0, 512.0, 384.0, k]
    opts.num_points3D = 300
    opts.inlier_match_ratio = 0.8
    db_path = root / "database.db"
    db = pycolmap.Database.open(str(db_path))
    rec = pycolmap.synthesize_dataset(opts, db)
    gt = root / "gt"
    gt.mkdir()
    rec.write_text(str(gt))  # the exact poses, written before noise is added
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.5  # pixels
    pycolmap.synthesize_noise(noise, rec, db)
    db.clear_two_view_geometries()  # verification is the job under test
    db.close()
    images = root / "images"
    images.mkdir()  # no pixels: the mapper only warns that it cannot colour the points
    return {"database": db_path, "gt": gt, "images": images, "root": root}


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    return make_synthetic(tmp_path_factory.mktemp("synth"))


def _copy_db(synth, tmp_path) -> Path:
    import shutil

    dst = tmp_path / "database.db"
    shutil.copy(synth["database"], dst)
    return dst


def _num_verified(db_path: Path, min_inliers: int = 15) -> int:
    con = sqlite3.connect(str(db_path))
    try:
        return con.execute("SELECT COUNT(*) FROM two_view_geometries WHERE rows >= ?",
                           (min_inliers,)).fetchone()[0]
    finally:
        con.close()


def _err_lines(capsys) -> list[str]:
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("sem-sfm")]


def test_verify_map_recovers_synthetic_poses(synth, tmp_path, capsys):
    db = _copy_db(synth, tmp_path)
    assert _num_verified(db) == 0
    assert main(["verify", "--database_path", str(db)]) == 0
    n_pairs = NUM_IMAGES * (NUM_IMAGES - 1) // 2
    assert _num_verified(db) >= n_pairs - 3  # the synthetic scene: nearly every pair overlaps
    rec = json.loads(verify_record_path(db).read_text())
    assert rec["config"]["min_num_inliers"] == 15 and rec["config"]["max_error"] == 4.0

    out = tmp_path / "out"
    assert main(["map", "--database_path", str(db), "--image_path", str(synth["images"]),
                 "--output_path", str(out)]) == 0
    sparse = out / "sparse" / "0"
    for n in ("cameras", "images", "points3D"):
        assert (sparse / f"{n}.bin").is_file() and (sparse / f"{n}.txt").is_file()
    assert (out / "models" / "0" / "images.bin").is_file()
    conf = json.loads((out / "config.json").read_text())
    assert conf["complete"] and conf["config"]["mapper"] == "incremental"
    assert conf["num_images"] == NUM_IMAGES
    timings = json.loads((out / "timings.json").read_text())
    assert set(timings) >= {"mapping", "export", "total"} and timings["total"] > 0

    m = evaluate_model(out, synth["gt"])
    assert m["num_registered"] == NUM_IMAGES and m["num_images"] == NUM_IMAGES
    assert m["num_pairs"] == n_pairs
    assert m["auc"]["5"] > 95.0, m["auc"]
    assert m["auc"]["1"] > 85.0, m["auc"]  # 0.5 px noise: poses within a small fraction of a degree
    assert m["median_error"] < 0.2
    assert 0.0 < m["mean_reprojection_error"] < 2.0
    assert m["num_points3D"] > 200 and m["mean_track_length"] > 3
    assert m["timings"]["mapping"] == timings["mapping"]

    # Same inputs and settings: served from the finished output, nothing rewritten.
    mtime = (sparse / "images.bin").stat().st_mtime_ns
    assert main(["map", "--database_path", str(db), "--image_path", str(synth["images"]),
                 "--output_path", str(out)]) == 0
    assert (sparse / "images.bin").stat().st_mtime_ns == mtime

    # Other settings on the same output: refused, output untouched.
    capsys.readouterr()
    assert main(["map", "--database_path", str(db), "--image_path", str(synth["images"]),
                 "--output_path", str(out), "--mapper", "global"]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and "--overwrite" in err[0] and str(out) in err[0]
    assert (sparse / "images.bin").stat().st_mtime_ns == mtime


def test_global_mapper(synth, tmp_path):
    db = _copy_db(synth, tmp_path)
    verify(db)
    out = tmp_path / "glomap"
    assert main(["map", "--database_path", str(db), "--image_path", str(synth["images"]),
                 "--output_path", str(out), "--mapper", "global"]) == 0
    conf = json.loads((out / "config.json").read_text())
    assert conf["config"]["mapper"] == "global"
    m = evaluate_model(out, synth["gt"])
    assert m["num_registered"] == NUM_IMAGES
    assert m["auc"]["5"] > 95.0, m["auc"]


def test_verify_pairs_file_only_those_pairs(synth, tmp_path, capsys):
    db = _copy_db(synth, tmp_path)
    d = pycolmap.Database.open(str(db))
    names = sorted(im.name for im in d.read_all_images())
    d.close()
    pairs = tmp_path / "pairs.txt"
    pairs.write_text(f"{names[0]} {names[1]}\n{names[1]} {names[2]}\n# comment\n{names[2]} {names[3]}\n")
    assert main(["verify", "--database_path", str(db), "--pairs_path", str(pairs)]) == 0
    assert _num_verified(db) == 3

    bad = tmp_path / "bad_pairs.txt"
    bad.write_text(f"{names[0]} nosuch.png\n")
    capsys.readouterr()
    assert main(["verify", "--database_path", str(db), "--pairs_path", str(bad)]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and "nosuch.png" in err[0]


def test_changed_verify_config_reverifies(synth, tmp_path):
    db = _copy_db(synth, tmp_path)
    verify(db)
    n_default = _num_verified(db)
    # Every pair has at most 300 * 0.8 + noise inliers: 100000 rejects them all.
    verify(db, conf=VerifyConfig(min_num_inliers=100000))
    assert n_default > 0 and _num_verified(db, min_inliers=1) == 0
    # Nothing verified now: the mapper builds nothing -> NothingReconstructed (exit code 3).
    with pytest.raises(NothingReconstructed):
        run_mapping(db, synth["images"], tmp_path / "none")
    assert main(["map", "--database_path", str(db), "--image_path", str(synth["images"]),
                 "--output_path", str(tmp_path / "none"), "--overwrite"]) == 3


def test_bad_inputs_one_line_errors(synth, tmp_path, capsys):
    missing = tmp_path / "missing.db"
    capsys.readouterr()
    assert main(["verify", "--database_path", str(missing)]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and str(missing) in err[0] and "does not exist" in err[0]
    assert not missing.exists()  # pycolmap would have created an empty database

    assert main(["map", "--database_path", str(missing), "--image_path", str(synth["images"]),
                 "--output_path", str(tmp_path / "o")]) == 2
    assert len(_err_lines(capsys)) == 1 and not missing.exists()

    not_db = tmp_path / "notes.db"
    not_db.write_text("this is not sqlite\n")
    assert main(["verify", "--database_path", str(not_db)]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and str(not_db) in err[0]

    # A database without verification: mapping says to verify first.
    db = _copy_db(synth, tmp_path)
    assert main(["map", "--database_path", str(db), "--image_path", str(synth["images"]),
                 "--output_path", str(tmp_path / "o2")]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and "sem-sfm verify" in err[0]

    # An existing non-empty output folder is refused and left untouched; --overwrite replaces
    # only sem-sfm's own outputs.
    verify(db)
    out = tmp_path / "user_out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert main(["map", "--database_path", str(db), "--image_path", str(synth["images"]),
                 "--output_path", str(out)]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and "not empty" in err[0]
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert main(["map", "--database_path", str(db), "--image_path", str(synth["images"]),
                 "--output_path", str(out), "--overwrite"]) == 0
    assert (out / "notes.txt").read_text() == "mine" and (out / "sparse" / "0").is_dir()

    with pytest.raises(SemSfmError, match="unknown mapper"):
        run_mapping(db, synth["images"], tmp_path / "o3", MapConfig(mapper="spectral"))


def test_map_into_the_folder_of_the_database(synth, tmp_path):
    """The database and its side files (``<db>.config.json`` ...) do not make the output non-empty."""
    db = _copy_db(synth, tmp_path)
    verify(db)
    side = tmp_path / "database.db.config.json"
    side.write_text("{}")
    sparse = run_mapping(db, synth["images"], tmp_path)
    assert sparse == tmp_path / "sparse" / "0" and (sparse / "images.bin").is_file()
    assert side.read_text() == "{}" and db.is_file()
    assert json.loads((tmp_path / "config.json").read_text())["complete"]


# ----------------------------------------------------------------------------- distortion fallback


def _with_distortion(rec_dir: Path, k: float) -> pycolmap.Reconstruction:
    rec = pycolmap.Reconstruction(str(rec_dir))
    for cam in rec.cameras.values():
        p = list(cam.params)
        for i in cam.extra_params_idxs():
            p[i] = k
        cam.params = p
    return rec


def test_distortion_diverged_uses_colmaps_bogus_limit(synth, tmp_path):
    from sem_sfm.mapping import _distortion_diverged, _incremental_options

    db = _copy_db(synth, tmp_path)
    verify(db)
    sparse = run_mapping(db, synth["images"], tmp_path / "out")
    opts = _incremental_options(MapConfig(), synth["images"])
    assert opts.mapper.max_extra_param == 1.0  # COLMAP's limit, not ours
    fine = {0: _with_distortion(sparse, -0.9)}
    assert _distortion_diverged(fine, opts) == []
    bad = {0: fine[0], 3: _with_distortion(sparse, -1.3)}
    (d,) = _distortion_diverged(bad, opts)
    assert d["model"] == 3 and d["extra_params"] == [-1.3]


def _fake_first_run(synth, tmp_path, k: float, drop: int):
    """A real model of the synthetic scene, then changed to look like a diverged run."""
    db = _copy_db(synth, tmp_path)
    verify(db)
    good = run_mapping(db, synth["images"], tmp_path / "good")
    rec = _with_distortion(good, k)
    for frame_id in sorted(rec.reg_frame_ids())[:drop]:
        rec.deregister_frame(frame_id)
    return db, rec


@pytest.mark.parametrize("drop", [3, 0])
def test_diverged_distortion_maps_again_with_it_fixed(synth, tmp_path, monkeypatch, drop):
    """A run ending with |k| > 1 is mapped again with k fixed; the larger largest model is kept.

    ``drop=3``: the diverged run registered 5 of 8 images: the fixed run (all 8) is kept.
    ``drop=0``: the diverged run already registered all 8: a tie, the run without the bogus
    camera is kept.
    """
    import sem_sfm.mapping as M

    db, first = _fake_first_run(synth, tmp_path, -1.6, drop)
    real = M._incremental
    calls = []

    def fake(database_path, image_path, models_dir, conf, num_images):
        calls.append(conf.ba_refine_extra_params)
        if len(calls) == 1:
            (models_dir / "0").mkdir(parents=True)
            first.write_binary(str(models_dir / "0"))
            return {0: first}
        return real(database_path, image_path, models_dir, conf, num_images)

    monkeypatch.setattr(M, "_incremental", fake)
    out = tmp_path / "out"
    sparse = run_mapping(db, synth["images"], out)
    assert calls == [True, False]
    conf = json.loads((out / "config.json").read_text())
    fb = conf["distortion_fallback"]
    assert fb["kept"] == "distortion_fixed" and fb["largest_refined"] == NUM_IMAGES - drop
    assert fb["largest_fixed"] == NUM_IMAGES and fb["diverged"][0]["extra_params"] == [-1.6]
    assert not (out / "models_distortion_refined").exists()
    rec = pycolmap.Reconstruction(str(sparse))
    assert rec.num_reg_images() == NUM_IMAGES
    (cam,) = rec.cameras.values()
    # fixed at the database's value (the synthetic camera's true k = 0.05; 0 for sem-sfm's cameras)
    assert [cam.params[i] for i in cam.extra_params_idxs()] == [0.05]
    assert evaluate_model(out, synth["gt"])["auc"]["5"] > 95.0


def test_diverged_run_kept_when_fixing_registers_fewer(synth, tmp_path, monkeypatch):
    import sem_sfm.mapping as M

    db, first = _fake_first_run(synth, tmp_path, 1.8, 0)
    calls = []

    def fake(database_path, image_path, models_dir, conf, num_images):
        calls.append(conf.ba_refine_extra_params)
        (models_dir / "0").mkdir(parents=True)
        if len(calls) == 1:
            first.write_binary(str(models_dir / "0"))
            return {0: first}
        worse = pycolmap.Reconstruction(first)
        for frame_id in sorted(worse.reg_frame_ids())[:4]:
            worse.deregister_frame(frame_id)
        worse.write_binary(str(models_dir / "0"))
        return {0: worse}

    monkeypatch.setattr(M, "_incremental", fake)
    out = tmp_path / "out"
    sparse = run_mapping(db, synth["images"], out)
    fb = json.loads((out / "config.json").read_text())["distortion_fallback"]
    assert fb["kept"] == "distortion_refined" and fb["largest_fixed"] == NUM_IMAGES - 4
    assert pycolmap.Reconstruction(str(sparse)).num_reg_images() == NUM_IMAGES
    assert (out / "models" / "0" / "images.bin").is_file()
    assert not (out / "models_distortion_refined").exists()


@pytest.fixture(scope="module")
def synth2(tmp_path_factory):
    """The synthetic scene with two cameras (4 images each), both without distortion."""
    return make_synthetic(tmp_path_factory.mktemp("synth2"), num_cameras=2, k=0.0)


def test_pinhole_cameras_copy_fixes_only_the_given_distortion_free_cameras(synth2, tmp_path):
    import numpy as np

    from sem_sfm.mapping import _pinhole_cameras_copy

    db = _copy_db(synth2, tmp_path)
    d = pycolmap.Database.open(str(db))
    cam = d.read_camera(1)
    cam.params = [1280.0, 512.0, 384.0, 0.05]
    d.update_camera(cam)
    d.close()
    before = db.read_bytes()
    changed = _pinhole_cameras_copy(db, tmp_path / "copy.db", [1, 2, 99])
    assert changed == [2]  # camera 1 has k = 0.05 in the database: not fixed at 0; 99 does not exist
    assert db.read_bytes() == before
    con = sqlite3.connect(str(tmp_path / "copy.db"))
    rows = {c: (m, np.frombuffer(p, np.float64)) for c, m, p in con.execute("SELECT camera_id, model, params FROM cameras")}
    con.close()
    assert pycolmap.CameraModelId(rows[2][0]).name == "SIMPLE_PINHOLE" and len(rows[2][1]) == 3
    assert pycolmap.CameraModelId(rows[1][0]).name == "SIMPLE_RADIAL" and rows[1][1][3] == 0.05


def test_diverged_cameras_alone_fixed_when_that_registers_most(synth2, tmp_path, monkeypatch):
    """Two cameras, one diverged: the third run (only that camera fixed) registers all images where fixing both
    registers fewer: it is kept, with that camera as a pinhole in the model, and the user's database unchanged."""
    import numpy as np

    import sem_sfm.mapping as M

    synth = synth2
    db = _copy_db(synth, tmp_path)
    verify(db)
    good = run_mapping(db, synth["images"], tmp_path / "good")
    first = pycolmap.Reconstruction(str(good))
    cam2 = first.cameras[2]
    p = list(cam2.params)
    p[3] = -1.6
    cam2.params = p
    for frame_id in sorted(first.reg_frame_ids())[:3]:
        first.deregister_frame(frame_id)
    def cameras():
        con = sqlite3.connect(str(db))
        try:
            return con.execute("SELECT * FROM cameras ORDER BY camera_id").fetchall()
        finally:
            con.close()

    before = cameras()
    real = M._incremental
    calls = []

    def fake(database_path, image_path, models_dir, conf, num_images):
        calls.append((Path(database_path) == db, conf.ba_refine_extra_params))
        (models_dir / "0").mkdir(parents=True)
        if len(calls) == 1:
            first.write_binary(str(models_dir / "0"))
            return {0: first}
        if len(calls) == 2:  # both cameras fixed: fewer images
            worse = pycolmap.Reconstruction(first)
            for frame_id in sorted(worse.reg_frame_ids())[:2]:
                worse.deregister_frame(frame_id)
            worse.write_binary(str(models_dir / "0"))
            return {0: worse}
        import shutil

        shutil.rmtree(models_dir / "0")
        return real(database_path, image_path, models_dir, conf, num_images)

    monkeypatch.setattr(M, "_incremental", fake)
    out = tmp_path / "out"
    sparse = run_mapping(db, synth["images"], out, MapConfig(recheck_rounds=0))
    assert calls == [(True, True), (True, False), (False, True)]  # the third maps a scratch copy
    fb = json.loads((out / "config.json").read_text())["distortion_fallback"]
    assert fb["kept"] == "distortion_fixed_cameras" and fb["fixed_cameras"] == [2]
    assert fb["largest_fixed_cameras"] == NUM_IMAGES
    rec = pycolmap.Reconstruction(str(sparse))
    assert rec.num_reg_images() == NUM_IMAGES
    assert rec.cameras[2].model.name == "SIMPLE_PINHOLE" and rec.cameras[1].model.name == "SIMPLE_RADIAL"
    assert abs(rec.cameras[1].params[3]) < 0.5  # still refined
    assert evaluate_model(out, synth["gt"])["auc"]["5"] > 90.0
    assert cameras() == before  # the user's database keeps its cameras
    assert sorted(q.name for q in out.iterdir() if "fixed_cameras" in q.name or "distortion_refined" in q.name) == []
    assert np.isfinite(rec.compute_mean_reprojection_error())


def test_no_second_run_without_divergence_or_when_disabled(synth, tmp_path, monkeypatch):
    import sem_sfm.mapping as M

    db = _copy_db(synth, tmp_path)
    verify(db)
    real = M._incremental
    calls = []

    def counting(*a):
        calls.append(a[3].ba_refine_extra_params)
        return real(*a)

    monkeypatch.setattr(M, "_incremental", counting)
    run_mapping(db, synth["images"], tmp_path / "a")
    assert calls == [True]  # the synthetic scene's distortion stays tiny
    assert "distortion_fallback" not in json.loads((tmp_path / "a" / "config.json").read_text())

    (tmp_path / "x").mkdir()
    _, first = _fake_first_run(synth, tmp_path / "x", -1.6, 3)
    calls.clear()

    def diverging(database_path, image_path, models_dir, conf, num_images):
        calls.append(conf.ba_refine_extra_params)
        (models_dir / "0").mkdir(parents=True)
        first.write_binary(str(models_dir / "0"))
        return {0: first}

    monkeypatch.setattr(M, "_incremental", diverging)
    run_mapping(db, synth["images"], tmp_path / "b", MapConfig(distortion_fallback=False))
    assert calls == [True]


def test_map_cli_no_distortion_fallback_is_recorded(synth, tmp_path):
    db = _copy_db(synth, tmp_path)
    verify(db)
    for flag, want in (([], True), (["--no_distortion_fallback"], False)):
        out = tmp_path / f"out{int(want)}"
        assert main(["map", "--database_path", str(db), "--image_path", str(synth["images"]),
                     "--output_path", str(out), *flag]) == 0
        assert json.loads((out / "config.json").read_text())["config"]["distortion_fallback"] is want


# ----------------------------------------------------------------------------- re-checking pairs against the model


def _inject_wrong_pair(db_path: Path, seed: int = 0) -> tuple[str, str]:
    """Replace the verified inliers of one pair by a random pairing of its keypoints (a wrong pair that passed
    verification, as SEM's matches of a symmetric object seen from opposite sides do)."""
    import numpy as np

    db = pycolmap.Database.open(str(db_path))
    try:
        ims = sorted(db.read_all_images(), key=lambda im: im.name)
        a, b = ims[1], ims[5]
        n = min(db.read_keypoints(a.image_id).shape[0], db.read_keypoints(b.image_id).shape[0])
    finally:
        db.close()
    rng = np.random.default_rng(seed)
    m = np.stack([rng.permutation(n)[:120], rng.permutation(n)[:120]], 1).astype(np.uint32)
    pid = pycolmap.image_pair_to_pair_id(a.image_id, b.image_id)
    if a.image_id > b.image_id:
        m = m[:, ::-1].copy()
    con = sqlite3.connect(str(db_path))
    try:
        con.execute("UPDATE two_view_geometries SET rows = ?, cols = 2, data = ?, config = 3 WHERE pair_id = ?",
                    (len(m), m.tobytes(), int(pid)))
        con.commit()
    finally:
        con.close()
    return a.name, b.name


def _geometries(db_path: Path) -> list:
    con = sqlite3.connect(str(db_path))
    try:
        return con.execute("SELECT pair_id, rows, data FROM two_view_geometries ORDER BY pair_id").fetchall()
    finally:
        con.close()


def test_pair_consistency_tells_true_from_shuffled_matches(synth, tmp_path):
    import numpy as np

    from sem_sfm.mapping import pair_consistency

    rec = pycolmap.Reconstruction(str(synth["gt"]))
    ims = sorted(rec.images.values(), key=lambda im: im.name)
    a, b = ims[0], ims[3]
    # the true correspondences: observations of the same 3D points in both images
    pa = {p.point3D_id: p.xy for p in a.points2D if p.has_point3D()}
    pb = {p.point3D_id: p.xy for p in b.points2D if p.has_point3D()}
    common = sorted(set(pa) & set(pb))
    assert len(common) > 100
    k0 = np.array([pa[i] for i in common], np.float64)
    k1 = np.array([pb[i] for i in common], np.float64)
    assert pair_consistency(rec, a.name, b.name, k0, k1, 4.0) == 1.0  # exact poses, exact points
    shuffled = pair_consistency(rec, a.name, b.name, k0, k1[np.random.default_rng(0).permutation(len(k1))], 4.0)
    assert shuffled < 0.2
    assert pair_consistency(rec, a.name, "not-registered.png", k0, k1, 4.0) is None


def test_recheck_maps_again_without_a_wrong_pair_and_keeps_the_database(synth, tmp_path):
    db = _copy_db(synth, tmp_path)
    verify(db)
    wrong = _inject_wrong_pair(db)
    before = _geometries(db)
    out = tmp_path / "out"
    run_mapping(db, synth["images"], out, MapConfig(random_seed=0))
    rc = json.loads((out / "config.json").read_text())["recheck"]
    assert rc["pairs_dropped"] == [sorted(wrong)]  # only the injected pair, found by the model of round 0
    sup = json.loads((out / "config.json").read_text())["support"]  # left out on purpose: not warned about
    assert sup["left_out_pairs"] == 1 and sup["unexplained_pairs"] == 0
    assert rc["rounds"][0]["contradicted_pairs"] == 1 and rc["kept_round"] == 1
    assert all(r["registered"] == NUM_IMAGES for r in rc["rounds"])
    assert _geometries(db) == before  # the database is read, never changed
    assert not (out / "recheck").exists() and (out / "models" / "0" / "images.bin").is_file()
    m = evaluate_model(out, synth["gt"])
    assert m["num_registered"] == NUM_IMAGES and m["auc"]["5"] > 95.0
    off = tmp_path / "off"
    run_mapping(db, synth["images"], off, MapConfig(random_seed=0, recheck_rounds=0))
    assert "recheck" not in json.loads((off / "config.json").read_text())


def test_recheck_round_registering_fewer_images_is_not_kept(synth, tmp_path, monkeypatch):
    import sem_sfm.mapping as M

    db = _copy_db(synth, tmp_path)
    verify(db)
    _inject_wrong_pair(db)
    real = M._incremental_with_fallback
    calls = []

    def fewer_later(database_path, image_path, models_dir, conf, num_images):
        recs, fb = real(database_path, image_path, models_dir, conf, num_images)
        calls.append(database_path)
        if len(calls) > 1:  # a re-check round: pretend it lost three images
            rec = _largest_rec(recs)
            for frame_id in sorted(rec.reg_frame_ids())[:3]:
                rec.deregister_frame(frame_id)
        return recs, fb

    monkeypatch.setattr(M, "_incremental_with_fallback", fewer_later)
    out = tmp_path / "out"
    run_mapping(db, synth["images"], out, MapConfig(random_seed=0))
    rc = json.loads((out / "config.json").read_text())["recheck"]
    assert len(calls) == 2 and calls[1] != db  # round 1 mapped the scratch copy
    assert rc["kept_round"] == 0 and [r["registered"] for r in rc["rounds"]] == [NUM_IMAGES, NUM_IMAGES - 3]
    assert rc["pairs_dropped"] == []  # round 0 used every pair
    assert pycolmap.Reconstruction(str(out / "sparse" / "0")).num_reg_images() == NUM_IMAGES
    assert not (out / "recheck").exists()


def _largest_rec(recs):
    return max(recs.values(), key=lambda r: r.num_reg_images())


def test_bad_recheck_settings_are_refused(synth, tmp_path):
    db = _copy_db(synth, tmp_path)
    for bad in ({"recheck_rounds": -1}, {"recheck_min_ratio": 0.0}, {"recheck_max_error": 0.0}):
        with pytest.raises(SemSfmError, match="recheck"):
            run_mapping(db, synth["images"], tmp_path / "o", MapConfig(**bad))
    assert not (tmp_path / "o").exists()


def _slide_strongest_pair(db: Path, rec) -> tuple[tuple[int, int], np.ndarray]:
    """Re-make every match of the database's strongest verified pair to the keypoint of its second image nearest to
    the epipolar line of its first point under ``rec``'s poses (not the true one, and more than 20 px from it), as a
    copy of a facade seen along the street gives; keep those within 4 px of the line. Returns the pair and the
    slid matches ``(M, 2)`` (written into the database's two-view geometry)."""
    from sem_sfm.geometry import epipolar_distances, known_pose_geometry
    from sem_sfm.mapping import _verified_pairs

    pairs, _, kps = _verified_pairs(db, 15)
    (i, j), m = max(pairs.items(), key=lambda kv: len(kv[1]))
    _, F, _ = known_pose_geometry(rec, i, j)
    lines = np.concatenate([kps[i][m[:, 0]], np.ones((len(m), 1))], 1) @ F.T  # (M, 3) in image j
    hj = np.concatenate([kps[j], np.ones((len(kps[j]), 1))], 1)
    dist = np.abs(lines @ hj.T) / np.hypot(lines[:, :1], lines[:, 1:2])  # (M, K)
    dist[np.arange(len(m)), m[:, 1]] = np.inf  # not the true keypoint
    slid = np.stack([m[:, 0], dist.argmin(1)], 1)
    far = np.linalg.norm(kps[j][slid[:, 1]] - kps[j][m[:, 1]], axis=1) > 20  # really another point
    near_line = epipolar_distances(F, kps[i][slid[:, 0]], kps[j][slid[:, 1]]) < 4.0
    slid = slid[far & near_line]
    con = sqlite3.connect(str(db))
    try:
        con.execute("UPDATE two_view_geometries SET rows = ?, cols = 2, data = ? WHERE pair_id = ?",
                    (len(slid), slid.astype(np.uint32).tobytes(), int(pycolmap.image_pair_to_pair_id(i, j))))
        con.commit()
    finally:
        con.close()
    return (i, j), slid


def test_support_finds_matches_slid_along_the_epipolar_lines(synth, tmp_path):
    """Matches moved along their epipolar lines (what repeated structure gives) pass the epipolar re-check but are
    not explained in 3D: ``model_support`` names that pair and only that pair; ``run_mapping`` records it."""
    from sem_sfm.mapping import _verified_pairs, model_support, pair_consistency, transfer_consistency

    db = _copy_db(synth, tmp_path)
    verify(db)
    out = tmp_path / "out"
    sparse = run_mapping(db, synth["images"], out, MapConfig(random_seed=0, recheck_rounds=0))
    rec = pycolmap.Reconstruction(str(sparse))
    conf = MapConfig(unexplained_min_inliers=30)
    clean = model_support(rec, db, conf)
    assert clean["share_in_3d"] > 0.8 and clean["unexplained_pairs"] == 0
    assert json.loads((out / "config.json").read_text())["support"]["unexplained_pairs"] == 0
    _, names, kps = _verified_pairs(db, 15)
    (i, j), slid = _slide_strongest_pair(db, rec)
    assert len(slid) >= 40
    # the epipolar test is fooled, the model's points are not
    assert pair_consistency(rec, names[i], names[j], kps[i][slid[:, 0]], kps[j][slid[:, 1]], 4.0) == 1.0
    n, share = transfer_consistency(rec, i, j, slid, kps[i], kps[j], 4.0)
    assert n >= 0.8 * len(slid) and share < 0.1
    found = model_support(rec, db, conf)
    assert found["unexplained_pairs"] == 1
    assert found["unexplained"][0][:3] == [names[i], names[j], len(slid)] and found["unexplained"][0][3] < 0.1
    assert found["share_in_3d"] < clean["share_in_3d"]


def test_transfer_consistency_accepts_the_true_matches(synth):
    rec = pycolmap.Reconstruction(str(synth["gt"]))
    a, b = sorted(rec.reg_image_ids())[:2]
    pa = {p.point3D_id: k for k, p in enumerate(rec.image(a).points2D) if p.has_point3D()}
    pb = {p.point3D_id: k for k, p in enumerate(rec.image(b).points2D) if p.has_point3D()}
    m = np.array([[pa[q], pb[q]] for q in sorted(set(pa) & set(pb))])
    kp = {k: np.array([p.xy for p in rec.image(k).points2D]) for k in (a, b)}
    n, share = transfer_consistency_of(rec, a, b, m, kp)
    assert n == len(m) > 100 and share == 1.0  # exact poses, exact points
    shuffled = np.stack([m[:, 0], np.random.default_rng(0).permutation(m[:, 1])], 1)
    assert transfer_consistency_of(rec, a, b, shuffled, kp)[1] < 0.1
    assert transfer_consistency_of(rec, a, 10_000, m, kp) == (0, None)  # an image the model does not have


def transfer_consistency_of(rec, a, b, m, kp):
    from sem_sfm.mapping import transfer_consistency

    return transfer_consistency(rec, a, b, m, kp[a], kp.get(b, kp[a]), 4.0)


def test_skeleton_keeps_each_images_strongest_pairs_and_stays_connected():
    from sem_sfm.mapping import skeleton_pairs

    # a walk of 10 views: neighbours 1 apart 500 inliers, 2 apart 400, 3 apart 300; a copy (0, 7) with 450; a
    # second walk (20, 21, 22) joined to the first only by a weak pair (9, 20)
    g = {(i, i + d): {1: 500, 2: 400, 3: 300}[d] for d in (1, 2, 3) for i in range(10 - d)}
    g[(0, 7)] = 450
    g.update({(20, 21): 500, (21, 22): 500, (20, 22): 400, (9, 20): 40})
    sk = skeleton_pairs(g, 2)
    assert (0, 7) not in sk  # among 0's two strongest, not among 7's
    assert {(i, i + 1) for i in range(9)} <= sk and (9, 20) in sk  # the forest keeps the weak bridge
    assert all((i, i + 3) not in sk for i in range(7))
    assert skeleton_pairs(g, 2) == sk


def test_skeleton_check_maps_without_a_slid_pair(synth, tmp_path):
    """With the skeleton on (every database size), the slid pair is not in the skeleton (it has the fewest inliers),
    the skeleton's model contradicts it, and the database is mapped without it; the database itself is unchanged."""
    db = _copy_db(synth, tmp_path)
    verify(db)
    rec = pycolmap.Reconstruction(str(synth["gt"]))
    (i, j), slid = _slide_strongest_pair(db, rec)
    before = _geometries(db)
    out = tmp_path / "out"
    run_mapping(db, synth["images"], out, MapConfig(random_seed=0, recheck_rounds=0, skeleton_min_images=1,
                                                    skeleton_neighbours=3, unexplained_min_inliers=30))
    rc = json.loads((out / "config.json").read_text())
    sk = rc["skeleton"]
    names = {im.image_id: im.name for im in rec.images.values()}
    assert sk["registered"] == NUM_IMAGES and sk["skeleton_pairs"] < sk["pairs"]
    assert [p[:3] for p in sk["pairs_dropped"]] == [[names[i], names[j], len(slid)]]
    assert _geometries(db) == before and not (out / "skeleton").exists()
    # the pair is not explained by the model (it was left out on purpose): counted, not warned about
    assert rc["support"]["left_out_pairs"] == 1 and rc["support"]["unexplained_pairs"] == 0
    m = evaluate_model(out, synth["gt"])
    assert m["num_registered"] == NUM_IMAGES and m["auc"]["5"] > 95.0
    every = tmp_path / "every"  # each image's 20 strongest pairs are all its pairs: nothing left to check
    run_mapping(db, synth["images"], every, MapConfig(random_seed=0, recheck_rounds=0, skeleton_min_images=1,
                                                      skeleton_neighbours=20))
    sk = json.loads((every / "config.json").read_text())["skeleton"]
    assert sk["skeleton_pairs"] == sk["pairs"] and sk["checked_pairs"] == 0 and sk["pairs_dropped"] == []
    off = tmp_path / "off"  # below skeleton_min_images: one mapping, no record
    run_mapping(db, synth["images"], off, MapConfig(random_seed=0, recheck_rounds=0, skeleton_min_images=0))
    assert "skeleton" not in json.loads((off / "config.json").read_text())

"""``sem-sfm match --database_path``: SEM's features into a user's COLMAP database, then mapping.

The database is made by pycolmap's SIFT (extraction + exhaustive matching) on a rendered scene.
SEM runs through the real path (``sem_sfm.match.run_match``) with whatever weights exist; while
``sem_sfm/weights/`` holds no trained checkpoint its matches are meaningless, so the mapping check
uses ground-truth dense matches through the same tracks + import path (``raw_matches_path``), and
the mapping of SEM's own matches runs only when trained weights exist (slow test).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sem_sfm import h5io
from sem_sfm.cli import main as cli_main
from sem_sfm.database import read_keypoints, read_matches
from sem_sfm.errors import SemSfmError
from sem_sfm.evaluate import evaluate_model
from sem_sfm.mapping import MapConfig, VerifyConfig, run_mapping, verify
from sem_sfm.match import MatchConfig, find_default_checkpoint
from sem_sfm.pairs import pairs_exhaustive, read_pairs
from sem_sfm.workflow import (
    WorkflowConfig,
    feature_counts,
    match_into_database,
    non_feature_digest,
    pairs_from_covisibility,
    read_database_layout,
)

from workflow_scene import get_scene, gt_raw_matches, sift_database

SMALL_SEM = ["--resize_max", "128", "--device", "cpu", "--num_threads", "1"]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return get_scene(tmp_path_factory)


@pytest.fixture(scope="module")
def sift_db(scene, tmp_path_factory):
    return sift_database(scene, tmp_path_factory.mktemp("wf_sift") / "sift.db", match=True)


@pytest.fixture(scope="module")
def gt_raw(scene, tmp_path_factory):
    return gt_raw_matches(scene, pairs_exhaustive(scene["names"]), tmp_path_factory.mktemp("wf_gt") / "raw.h5")


def _backups(db: Path) -> list[Path]:
    return sorted(p for p in db.parent.glob(db.name + ".bak-*") if not p.name.endswith(("-wal", "-shm", "-journal")))


def _check_db_holds(db: Path, work: Path) -> None:
    """The database's keypoints/matches are exactly features.h5 (+0.5) / matches.h5 of the work folder."""
    kps = read_keypoints(db)
    names = h5io.list_features(work / "features.h5")
    assert sorted(kps) == names
    for n in names:
        kp, _ = h5io.read_features(work / "features.h5", n)
        assert np.allclose(kps[n], kp + 0.5, atol=1e-4)
    ids = {n: i for n, (i, _) in read_database_layout(db)["images"].items()}
    dbm = read_matches(db)
    pairs = h5io.list_matches_pairs(work / "matches.h5")
    nonempty = 0
    for a, b in pairs:
        m, _ = h5io.read_match_indices(work / "matches.h5", a, b)
        if not len(m):
            continue
        nonempty += 1
        key = (a, b) if ids[a] < ids[b] else (b, a)
        got = dbm[key] if key == (a, b) else dbm[key][:, ::-1]
        assert sorted(map(tuple, got.tolist())) == sorted(map(tuple, m.tolist()))
    assert len(dbm) == nonempty


def test_match_into_sift_database(scene, sift_db, gt_raw, tmp_path, capsys):
    db = tmp_path / "user.db"
    shutil.copy(sift_db, db)
    layout = read_database_layout(db)
    digest = non_feature_digest(db)
    before = feature_counts(db)
    assert before["keypoints"] == len(scene["names"]) and before["descriptors"] and before["matches"]
    work = tmp_path / "work"
    base = ["match", "--database_path", db, "--image_path", scene["images"], "--output_path", work]

    # 1. a database with SIFT features is refused without --replace-features, and left byte for byte
    raw_bytes = db.read_bytes()
    rc = cli_main([str(a) for a in base + SMALL_SEM + ["--pairs", "sequential", "--overlap", "1"]])
    assert rc == 2 and "--replace-features" in capsys.readouterr().err
    assert db.read_bytes() == raw_bytes and not _backups(db)

    # 2. SEM through the real matcher path (whatever weights exist), replacing SIFT's features
    rc = cli_main([str(a) for a in base + SMALL_SEM + ["--pairs", "sequential", "--overlap", "1",
                                                       "--replace-features"]])
    out = capsys.readouterr().out
    assert rc == 0
    backups = _backups(db)
    assert len(backups) == 1 and str(backups[0]) in out
    assert feature_counts(backups[0]) == before  # the backup holds the SIFT database as it was
    assert read_database_layout(db) == layout  # image names, ids and cameras unchanged
    assert non_feature_digest(db) == digest  # rigs, frames, pose priors, ... too
    after = feature_counts(db)
    assert after["descriptors"] == 0 and after["two_view_geometries"] == 0  # no stale SIFT data
    assert read_pairs(work / "pairs.txt") == [(a, b) for a, b in zip(scene["names"], scene["names"][1:])]
    assert (work / "matches_raw.h5").is_file()  # SEM's own output
    _check_db_holds(db, work)

    # 3. mapping to a model with every image registered. SEM's weights are not trained yet, so the
    #    matches come from ground truth, through the same tracks + import path (see module doc).
    match_into_database(db, scene["images"], tmp_path / "work_gt", conf=WorkflowConfig(),
                        replace_features=True, raw_matches_path=gt_raw)
    assert len(_backups(db)) == 2
    assert read_database_layout(db) == layout and non_feature_digest(db) == digest
    _check_db_holds(db, tmp_path / "work_gt")
    verify(db, conf=VerifyConfig(num_threads=1, random_seed=1))
    model = run_mapping(db, scene["images"], tmp_path / "map", MapConfig(num_threads=1, random_seed=1,
                                                                         min_model_size=3))
    m = evaluate_model(model, scene["model"])
    assert m["num_registered"] == len(scene["names"]) == m["num_images"]
    assert m["auc"]["5"] > 80, m["auc"]  # poses agree with the ground truth
    print(scene["source"], {k: m[k] for k in ("num_registered", "num_points3D", "mean_reprojection_error", "auc")})


def test_refusals_and_bad_inputs(scene, sift_db, tmp_path):
    db = tmp_path / "user.db"
    shutil.copy(sift_db, db)
    with pytest.raises(SemSfmError, match="does not exist"):
        match_into_database(tmp_path / "nope.db", scene["images"], tmp_path / "w")
    # an image of the database missing from the folder
    partial = tmp_path / "partial"
    shutil.copytree(scene["images"], partial)
    (partial / scene["names"][3]).unlink()
    with pytest.raises(SemSfmError, match=f"{scene['names'][3]}.*is not in"):
        match_into_database(db, partial, tmp_path / "w", replace_features=True)
    # images of another size than the database's cameras
    import cv2

    small = tmp_path / "small"
    small.mkdir()
    for n in scene["names"]:
        img = cv2.imread(str(scene["images"] / n))
        cv2.imwrite(str(small / n), cv2.resize(img, (img.shape[1] // 2, img.shape[0] // 2)))
    with pytest.raises(SemSfmError, match="resized"):
        match_into_database(db, small, tmp_path / "w", replace_features=True)
    with pytest.raises(SemSfmError, match="reference model"):
        match_into_database(db, scene["images"], tmp_path / "w", conf=WorkflowConfig(pairs="covisibility"),
                            replace_features=True)
    assert not _backups(db)  # nothing was touched by any of these


def test_failed_import_restores_the_database(scene, sift_db, gt_raw, tmp_path, monkeypatch):
    """Fault injection: the import dies after the old features were cleared (e.g. disk full)."""
    import sem_sfm.database

    db = tmp_path / "user.db"
    shutil.copy(sift_db, db)
    before = feature_counts(db)
    kp_before = read_keypoints(db)
    real = sem_sfm.database.import_features

    def failing_import(database_path, *args, **kwargs):
        assert feature_counts(database_path)["keypoints"] == 0  # the SIFT features are gone by now
        real(database_path, *args, **kwargs)
        raise OSError("disk full")

    monkeypatch.setattr(sem_sfm.database, "import_features", failing_import)
    with pytest.raises(OSError, match="disk full"):
        match_into_database(db, scene["images"], tmp_path / "w", replace_features=True, raw_matches_path=gt_raw)
    assert feature_counts(db) == before  # restored from the backup
    kp_after = read_keypoints(db)
    assert all(np.array_equal(kp_before[n], kp_after[n]) for n in kp_before)
    assert len(_backups(db)) == 1


def test_database_without_features_needs_no_flag(scene, gt_raw, tmp_path):
    """A database of `sem-sfm database` (images and cameras only) is filled without a backup."""
    from sem_sfm.database import create_database

    db = create_database(scene["images"], tmp_path / "new.db")
    layout, digest = read_database_layout(db), non_feature_digest(db)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in zip(scene["names"], scene["names"][1:])))
    match_into_database(db, scene["images"], tmp_path / "work", pairs_path=pairs, raw_matches_path=gt_raw)
    assert not _backups(db)
    assert read_database_layout(db) == layout and non_feature_digest(db) == digest
    _check_db_holds(db, tmp_path / "work")
    assert {frozenset(p) for p in read_matches(db)} == {frozenset(p) for p in read_pairs(pairs)}
    # a second run finds features now and needs the flag
    with pytest.raises(SemSfmError, match="replace-features"):
        match_into_database(db, scene["images"], tmp_path / "work", pairs_path=pairs, raw_matches_path=gt_raw)


def _synthetic_model(root: Path) -> Path:
    pycolmap.set_random_seed(3)
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_cameras_per_rig, opts.num_frames_per_rig = 1, 1, 7
    opts.num_points3D = 200
    db = pycolmap.Database.open(str(root / "synthetic.db"))
    rec = pycolmap.synthesize_dataset(opts, db)
    db.close()
    # drop the points of a few images so that co-visibility differs between pairs
    for pid in list(rec.point3D_ids()):
        p = rec.points3D[pid]
        if pid % 3 and any(el.image_id == 1 for el in p.track.elements):
            rec.delete_point3D(pid)
    (root / "model").mkdir()
    rec.write_text(str(root / "model"))
    return root / "model"


def test_covisibility_pairs_match_a_direct_count(tmp_path):
    model_path = _synthetic_model(tmp_path)
    rec = pycolmap.Reconstruction(str(model_path))
    # direct count: images' observed 3D point ids, intersected
    seen = {im.name: {p.point3D_id for p in im.points2D if p.has_point3D()} for im in rec.images.values()}
    names = sorted(seen)
    k = 2
    expect = set()
    for a in names:
        others = sorted((b for b in names if b != a and seen[a] & seen[b]),
                        key=lambda b: (-len(seen[a] & seen[b]), b))
        expect |= {tuple(sorted((a, b))) for b in others[:k]}
    got = pairs_from_covisibility(model_path, k)
    assert set(got) == expect and len(got) == len(expect)
    assert set(pairs_from_covisibility(model_path, 100)) == {
        tuple(sorted((a, b))) for a in names for b in names if a < b and seen[a] & seen[b]}
    sub = names[:4]
    assert all(a in sub and b in sub for a, b in pairs_from_covisibility(model_path, k, sub))
    empty = tmp_path / "empty"
    empty.mkdir()
    rec2 = pycolmap.Reconstruction(str(model_path))
    for pid in list(rec2.point3D_ids()):
        rec2.delete_point3D(pid)
    rec2.write_text(str(empty))
    with pytest.raises(SemSfmError, match="no 3D points"):
        pairs_from_covisibility(empty, k)


def test_covisibility_pairs_from_a_model_into_a_database(scene, sift_db, gt_raw, tmp_path, capsys):
    """Pairs from a triangulated model's covisibility (the CLI form), matched into a database."""
    from sem_sfm.triangulate import TriangulateConfig, triangulate_model

    model = triangulate_model(sift_db, scene["model"], scene["images"], tmp_path / "tri",
                              TriangulateConfig(num_threads=1))
    db = tmp_path / "user.db"
    shutil.copy(sift_db, db)
    work = tmp_path / "work"
    rc = cli_main([str(a) for a in ["match", "--database_path", db, "--image_path", scene["images"],
                                    "--output_path", work, "--reference_model", model, "--num_covisible", "2",
                                    "--replace-features", "--raw_matches_path", gt_raw]])
    assert rc == 0, capsys.readouterr().err
    expect = pairs_from_covisibility(model, 2, scene["names"])
    assert read_pairs(work / "pairs.txt") == expect
    assert len(expect) < len(pairs_exhaustive(scene["names"]))
    matched = {frozenset(p) for p in read_matches(db)}
    assert matched and matched <= {frozenset(p) for p in expect}
    # the registered pairs mode gives the same pairs
    rc = cli_main(["pairs", "--image_path", str(scene["images"]), "--output_path", str(tmp_path / "p.txt"),
                   "--mode", "covisibility", "--pairs_path", str(model), "--overlap", "2"])
    assert rc == 0 and read_pairs(tmp_path / "p.txt") == expect


@pytest.mark.slow
@pytest.mark.skipif(find_default_checkpoint() is None, reason="no trained SEM weights in sem_sfm/weights/")
def test_sem_matches_register_every_image(tmp_path_factory, tmp_path):
    """With trained weights: SEM's own matches in the user's SIFT database map every image of the demo scene
    (all 16 views: the weights shipped today do not bridge the twice as wide steps between the views of the
    8-view subset the other tests use)."""
    scene = get_scene(tmp_path_factory, every=1)
    db = tmp_path / "user.db"
    sift_database(scene, db, match=True)
    layout = read_database_layout(db)
    conf = WorkflowConfig(match=MatchConfig(resize_max=640, device="auto"))
    match_into_database(db, scene["images"], tmp_path / "work", conf=conf, replace_features=True)
    verify(db)
    model = run_mapping(db, scene["images"], tmp_path / "map", MapConfig(min_model_size=3))
    m = evaluate_model(model, scene["model"])
    print(m["num_registered"], m["auc"])
    assert read_database_layout(db) == layout  # image names, ids and cameras unchanged
    assert _backups(db)  # the SIFT features were backed up before being replaced
    assert m["num_registered"] == len(scene["names"])
    assert m["auc"]["5"] > 80, m["auc"]  # poses agree with the ground truth (95.5 with the step-1800 weights)
    # the same SEM matches triangulated with the scene's true poses (sem-sfm triangulate): the points reproject
    # within 1.5 px and lie on the rendered surfaces
    from sem_sfm.triangulate import TriangulateConfig, triangulate_model
    from test_triangulate import check_model

    tri = triangulate_model(db, scene["model"], scene["images"], tmp_path / "tri", TriangulateConfig())
    stats = check_model(tri, scene, min_points=1000)
    print("triangulated with GT poses:", stats)

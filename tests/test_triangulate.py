"""Triangulation with known poses (``sem-sfm triangulate``) on a rendered scene with ground truth.

The reference model is the scene's ground truth (PINHOLE cameras, exact poses). The matches are
real SIFT matches (pycolmap's extraction + exhaustive matching, SIMPLE_RADIAL camera in the
database) and, separately, ground-truth dense matches pushed through sem-sfm's track merge and
database import (fast enough for the default suite). SEM's own matches, triangulated the same way,
are checked by the slow ``tests/test_workflow.py::test_sem_matches_register_every_image``.
The points must reproject within 1.5 px, lie where the rendered depth says the surface is, and
the poses and intrinsics must come out exactly as given.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sem_sfm.cli import main as cli_main
from sem_sfm.errors import SemSfmError
from sem_sfm.geometry import epipolar_distances, known_pose_geometry
from sem_sfm.triangulate import TriangulateConfig, triangulate_model

from workflow_scene import get_scene, gt_raw_matches, sift_database


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return get_scene(tmp_path_factory)


@pytest.fixture(scope="module")
def sift_db(scene, tmp_path_factory):
    return sift_database(scene, tmp_path_factory.mktemp("tri_sift") / "sift.db", match=True)


@pytest.fixture(scope="module")
def gt_db(scene, tmp_path_factory):
    """sem-sfm database (ids by name, SIMPLE_RADIAL camera) with merged ground-truth dense matches."""
    from sem_sfm.database import create_database, import_features
    from sem_sfm.pairs import pairs_exhaustive
    from sem_sfm.tracks import run_tracks

    root = tmp_path_factory.mktemp("tri_gt")
    raw = gt_raw_matches(scene, pairs_exhaustive(scene["names"]), root / "matches_raw.h5")
    run_tracks(raw, root / "tracks")
    db = create_database(scene["images"], root / "database.db")
    import_features(db, root / "tracks" / "features.h5", root / "tracks" / "matches.h5")
    return db


def depth_agreement(rec, scene) -> np.ndarray:
    """Relative difference between each observation's camera depth and the rendered depth there."""
    gt = scene["gt"]
    rel = []
    for p in rec.points3D.values():
        for el in p.track.elements:
            im = rec.image(el.image_id)
            X = im.cam_from_world() * p.xyz
            uv = np.asarray(im.points2D[el.point2D_idx].xy) - 0.5  # COLMAP corner -> pixel centre
            d = gt[im.name]["depth"]
            x, y = int(round(uv[0])), int(round(uv[1]))
            if 0 <= x < d.shape[1] and 0 <= y < d.shape[0] and d[y, x] > 0:
                rel.append(abs(X[2] - d[y, x]) / d[y, x])
    return np.asarray(rel)


def check_model(out: Path, scene, max_reproj: float = 1.5, min_points: int = 200) -> dict:
    rec = pycolmap.Reconstruction(str(out))
    ref = pycolmap.Reconstruction(str(scene["model"]))
    assert rec.num_reg_images() == len(scene["names"])
    for im in rec.images.values():  # poses and intrinsics kept exactly
        r = ref.find_image_with_name(im.name)
        assert np.allclose(np.asarray(im.cam_from_world().matrix()), np.asarray(r.cam_from_world().matrix()), atol=1e-9)
        assert np.allclose(rec.cameras[im.camera_id].params, ref.cameras[r.camera_id].params)
    assert rec.num_points3D() >= min_points
    err = rec.compute_mean_reprojection_error()
    assert err < max_reproj, err
    rel = depth_agreement(rec, scene)
    assert len(rel) >= 2 * min_points
    # most points sit on the rendered surface (1 % of a few metres = a few cm); a few at depth edges may not
    assert np.median(rel) < 0.01, np.median(rel)
    assert np.mean(rel < 0.03) > 0.9, np.mean(rel < 0.03)
    return {"points": rec.num_points3D(), "reproj": err, "median_rel_depth": float(np.median(rel)),
            "mean_track_length": rec.compute_mean_track_length()}


def test_triangulate_sift_matches_with_gt_poses(scene, sift_db, tmp_path, capsys):
    out = tmp_path / "tri"
    rc = cli_main(["triangulate", "--database_path", str(sift_db), "--reference_model", str(scene["model"]),
                   "--image_path", str(scene["images"]), "--output_path", str(out), "--num_threads", "1"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "mean reprojection error" in printed
    # SIFT finds few matches on these small renders 45 degrees apart (about 1000 raw matches in all)
    stats = check_model(out / "sparse" / "0", scene, min_points=40)
    assert (out / "sparse" / "0" / "points3D.txt").is_file()  # text too
    rec = json.loads((out / "config.json").read_text())
    assert rec["model"]["num_points3D"] == stats["points"]
    assert 0 < rec["verification"]["inliers"] <= rec["verification"]["matches"]
    print(scene["source"], "SIFT:", stats)


def test_triangulate_gt_tracks_and_ransac_verification(scene, gt_db, tmp_path):
    out = triangulate_model(gt_db, scene["model"], scene["images"], tmp_path / "poses",
                            TriangulateConfig(num_threads=1))
    s1 = check_model(out, scene)
    out2 = triangulate_model(gt_db, scene["model"], scene["images"], tmp_path / "ransac",
                             TriangulateConfig(verification="ransac", num_threads=1))
    s2 = check_model(out2, scene)
    print(scene["source"], "GT tracks, poses:", s1, "ransac:", s2)


def test_known_pose_epipolar_geometry_is_exact(scene):
    """Projections of one 3D point satisfy x1^T F x0 = 0 for the F of the known poses."""
    ref = pycolmap.Reconstruction(str(scene["model"]))
    ids = sorted(ref.images)
    i, j = ids[0], ids[1]
    E, F, rel = known_pose_geometry(ref, i, j)
    rng = np.random.default_rng(0)
    A, B = ref.image(i), ref.image(j)
    TA = np.asarray(A.cam_from_world().matrix())  # (3, 4)
    TB = np.asarray(B.cam_from_world().matrix())
    X0 = rng.uniform(-1, 1, (50, 3)) + [0.0, 0.0, 4.0]  # in front of camera A
    Xw = (X0 - TA[:, 3]) @ TA[:, :3]  # world = R^T (X0 - t)
    X1 = Xw @ TB[:, :3].T + TB[:, 3]
    x0 = np.asarray(ref.cameras[A.camera_id].img_from_cam(X0))
    x1 = np.asarray(ref.cameras[B.camera_id].img_from_cam(X1))
    assert np.max(epipolar_distances(F, x0, x1)) < 1e-6
    assert np.median(epipolar_distances(F, x0, x1 + [3.0, -4.0])) > 0.1  # a shifted point is off the line


def test_database_is_not_modified_and_output_not_overwritten(scene, sift_db, tmp_path):
    db = tmp_path / "copy.db"
    shutil.copy(sift_db, db)
    before = db.read_bytes()
    out = tmp_path / "tri"
    triangulate_model(db, scene["model"], scene["images"], out, TriangulateConfig(num_threads=1))
    assert db.read_bytes() == before
    with pytest.raises(SemSfmError, match="not empty"):
        triangulate_model(db, scene["model"], scene["images"], out)


def test_bad_inputs(scene, sift_db, tmp_path, capsys):
    with pytest.raises(SemSfmError, match="does not exist"):
        triangulate_model(tmp_path / "none.db", scene["model"], scene["images"], tmp_path / "o1")
    with pytest.raises(SemSfmError, match="holds no COLMAP model"):
        triangulate_model(sift_db, tmp_path, scene["images"], tmp_path / "o2")
    # a model whose image names are not in the database
    ref = pycolmap.Reconstruction(str(scene["model"]))
    for im in ref.images.values():
        im.name = "other_" + im.name
    (tmp_path / "renamed").mkdir()
    ref.write_text(str(tmp_path / "renamed"))
    with pytest.raises(SemSfmError, match="image names must agree"):
        triangulate_model(sift_db, tmp_path / "renamed", scene["images"], tmp_path / "o3")
    rc = cli_main(["triangulate", "--database_path", str(sift_db), "--reference_model", str(scene["model"]),
                   "--image_path", str(scene["images"]), "--output_path", str(tmp_path / "o4"),
                   "--max_epipolar_error", "-1"])
    assert rc == 2 and "positive" in capsys.readouterr().err


REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "middlebury_templeSparseRing"


@pytest.mark.slow
@pytest.mark.skipif(not (REAL / "gt" / "colmap_text" / "images.txt").is_file(), reason="shared data absent")
def test_triangulate_real_images_with_their_ground_truth_poses(tmp_path):
    """Middlebury templeSparseRing (16 real photos, calibrated poses): SIFT matches triangulated
    with the published poses reproject well (about 35 s on one core)."""
    db = sift_database({"images": REAL / "images"}, tmp_path / "sift.db", match=True)
    out = triangulate_model(db, REAL / "gt" / "colmap_text", REAL / "images", tmp_path / "tri",
                            TriangulateConfig(num_threads=1))
    rec = pycolmap.Reconstruction(str(out))
    print("templeSparseRing:", rec.num_points3D(), "points, reprojection error", rec.compute_mean_reprojection_error())
    assert rec.num_reg_images() == 16
    assert rec.num_points3D() > 500
    assert rec.compute_mean_reprojection_error() < 1.5

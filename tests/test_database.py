"""COLMAP database: creation (camera modes, intrinsics), hloc-layout import (+0.5 shift), bad input,
and a check that pycolmap's verification and incremental mapping consume what we write."""

from __future__ import annotations

import itertools
import json

import cv2
import h5py
import numpy as np
import pycolmap
import pytest

from sem_sfm import database as D
from sem_sfm import h5io
from sem_sfm import pairs as P
from sem_sfm.cli import main as cli_main
from sem_sfm.errors import SemSfmError


def make_images(folder, rel_names, size=(64, 48)):
    rng = np.random.default_rng(0)
    for n in rel_names:
        p = folder / n
        p.parent.mkdir(parents=True, exist_ok=True)
        w, h = size if not callable(size) else size(n)
        assert cv2.imwrite(str(p), rng.integers(0, 255, (h, w, 3), dtype=np.uint8))
    return folder


NESTED = ["a/x.jpg", "a/y.png", "b/c/z.jpg", "top.jpg", "with space.png"]


def run_cli(capsys, argv):
    rc = cli_main([str(a) for a in argv])
    return rc, capsys.readouterr().err


# ----------------------------------------------------------------------------- create


@pytest.mark.parametrize("mode,num_cameras", [("SINGLE", 1), ("PER_FOLDER", 3), ("PER_IMAGE", 5)])
def test_camera_modes(tmp_path, mode, num_cameras):
    img = make_images(tmp_path / "images", NESTED)
    db_path = D.create_database(img, tmp_path / "db.db", D.DatabaseConfig(camera_mode=mode))
    with D.open_database(db_path) as db:
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        cams = db.read_all_cameras()
        assert db.num_frames() == len(NESTED)  # COLMAP 4 needs a frame per image for mapping
    assert [im.name for im in images] == sorted(NESTED)  # ids 1..n in sorted name order
    assert [im.image_id for im in images] == list(range(1, 6))
    assert len(cams) == num_cameras
    if mode == "PER_FOLDER":  # images of one folder share a camera, different folders do not
        by = {im.name: im.camera_id for im in images}
        assert by["a/x.jpg"] == by["a/y.png"]
        assert len({by["a/x.jpg"], by["b/c/z.jpg"], by["top.jpg"]}) == 3
        assert by["top.jpg"] == by["with space.png"]
    for c in cams:  # no EXIF: COLMAP's default focal 1.2 * max(w, h), centred principal point
        assert c.model.name == "SIMPLE_RADIAL" and (c.width, c.height) == (64, 48)
        np.testing.assert_allclose(c.params, [1.2 * 64, 32, 24, 0])
    rec = json.loads(D.config_path_for(db_path).read_text())
    assert rec["config"]["camera_mode"] == mode and rec["num_cameras"] == num_cameras


def test_given_intrinsics_and_model(tmp_path):
    img = make_images(tmp_path / "images", ["0.png", "1.png"])
    conf = D.DatabaseConfig(camera_model="PINHOLE", camera_params="50,51,30,20")
    D.create_database(img, tmp_path / "db.db", conf)
    with D.open_database(tmp_path / "db.db") as db:
        (cam,) = db.read_all_cameras()
    assert cam.model.name == "PINHOLE"
    np.testing.assert_allclose(cam.params, [50, 51, 30, 20])
    assert cam.has_prior_focal_length
    with pytest.raises(SemSfmError, match="takes 4 parameters"):
        D.create_database(img, tmp_path / "db2.db", D.DatabaseConfig(camera_model="PINHOLE", camera_params="50,30,20"))
    with pytest.raises(SemSfmError, match="unknown camera_model"):
        D.create_database(img, tmp_path / "db2.db", D.DatabaseConfig(camera_model="PINHOLIO"))
    with pytest.raises(SemSfmError, match="unknown camera_mode"):
        D.create_database(img, tmp_path / "db2.db", D.DatabaseConfig(camera_mode="PER_RIG"))
    assert not (tmp_path / "db2.db").exists()


def test_exif_focal_prior(tmp_path):
    PIL_Image = pytest.importorskip("PIL.Image")
    from PIL.ExifTags import IFD, Base

    (tmp_path / "images").mkdir()
    im = PIL_Image.fromarray(np.random.default_rng(0).integers(0, 255, (48, 72, 3), dtype=np.uint8))
    exif = PIL_Image.Exif()
    exif.get_ifd(IFD.Exif)[Base.FocalLengthIn35mmFilm] = 70
    im.save(tmp_path / "images" / "exif.jpg", exif=exif)
    im.save(tmp_path / "images" / "plain.jpg")
    D.create_database(tmp_path / "images", tmp_path / "db.db", D.DatabaseConfig(camera_mode="PER_IMAGE"))
    with D.open_database(tmp_path / "db.db") as db:
        cams = {im.name: db.read_camera(im.camera_id) for im in db.read_all_images()}
    assert cams["exif.jpg"].has_prior_focal_length
    assert cams["exif.jpg"].params[0] == pytest.approx(70 / 36 * 72, rel=1e-3)  # 35 mm equivalent
    assert not cams["plain.jpg"].has_prior_focal_length
    assert cams["plain.jpg"].params[0] == pytest.approx(1.2 * 72)


def test_single_camera_with_different_sizes_is_refused(tmp_path):
    img = make_images(tmp_path / "images", ["a.png", "b.png"], size=lambda n: (64, 48) if n == "a.png" else (80, 48))
    single = D.DatabaseConfig(camera_mode="SINGLE")
    with pytest.raises(SemSfmError, match=r"a\.png \(64x48\) and .*b\.png \(80x48\) differ in size.*AUTO.*PER_IMAGE"):
        D.create_database(img, tmp_path / "db.db", single)
    assert not (tmp_path / "db.db").exists()
    with pytest.raises(SemSfmError, match="differ in size"):  # also with given intrinsics
        D.create_database(img, tmp_path / "db.db", D.DatabaseConfig(camera_mode="SINGLE", camera_params="50,32,24,0"))
    D.create_database(img, tmp_path / "db.db", D.DatabaseConfig(camera_mode="PER_IMAGE"))
    assert len(D.image_ids(tmp_path / "db.db")) == 2
    D.create_database(img, tmp_path / "auto.db")  # the default (AUTO): a camera per size
    with D.open_database(tmp_path / "auto.db") as db:
        assert sorted((c.width, c.height) for c in db.read_all_cameras()) == [(64, 48), (80, 48)]


def test_overwrite_and_image_list(tmp_path):
    img = make_images(tmp_path / "images", NESTED)
    db = D.create_database(img, tmp_path / "db.db", image_list=["top.jpg", "a/x.jpg"])
    assert D.image_ids(db) == {"a/x.jpg": 1, "top.jpg": 2}
    before = db.read_bytes()
    with pytest.raises(SemSfmError, match="exists"):
        D.create_database(img, db)
    assert db.read_bytes() == before
    D.create_database(img, db, overwrite=True)
    assert len(D.image_ids(db)) == 5
    with pytest.raises(SemSfmError, match="not found"):
        D.create_database(img, tmp_path / "x.db", image_list=["ghost.jpg"])


# ----------------------------------------------------------------------------- import


def write_hloc_files(tmp_path, names, kps, pairs):
    """features.h5 / matches.h5 exactly as hloc writes them (no extra attributes, int16/float16)."""
    fpath, mpath = tmp_path / "features.h5", tmp_path / "matches.h5"
    with h5py.File(fpath, "w") as f:
        for n in names:
            g = f.create_group(n)
            g.create_dataset("keypoints", data=kps[n])
            g.create_dataset("scores", data=np.ones(len(kps[n]), np.float32))
    with h5py.File(mpath, "w") as f:
        for (a, b), m0 in pairs.items():
            g = f.create_group(h5io.names_to_pair(a, b))
            g.create_dataset("matches0", data=np.asarray(m0, np.int16))
            g.create_dataset("matching_scores0", data=(np.asarray(m0) >= 0).astype(np.float16))
    return fpath, mpath


def test_import_hand_made_hloc_files(tmp_path):
    img = make_images(tmp_path / "images", NESTED)
    db = D.create_database(img, tmp_path / "db.db")
    kps = {
        "a/x.jpg": np.array([[0, 0], [10.25, 20.5], [63, 47]], np.float32),
        "with space.png": np.array([[1, 2], [3, 4]], np.float32),
        "top.jpg": np.array([[5, 5], [6, 6], [7, 7], [8, 8]], np.float32),
    }
    # "with space.png" (id 5) -> "a/x.jpg" (id 1): stored in the reverse of COLMAP's id order
    pairs = {
        ("with space.png", "a/x.jpg"): [2, 0],
        ("a/x.jpg", "top.jpg"): [-1, 3, 0],
        ("top.jpg", "with space.png"): [-1, -1, -1, -1],  # no matches: skipped
    }
    fpath, mpath = write_hloc_files(tmp_path, list(kps), kps, pairs)
    D.import_features(db, fpath, mpath)
    got = D.read_keypoints(db)
    assert set(got) == set(kps)
    for n, k in kps.items():  # pixel-centre -> COLMAP's pixel-corner origin
        np.testing.assert_array_equal(got[n], k + 0.5)
    m = D.read_matches(db)
    assert set(m) == {("a/x.jpg", "with space.png"), ("a/x.jpg", "top.jpg")}
    # keys are (smaller id, larger id); rows are [index in name0, index in name1]
    np.testing.assert_array_equal(m[("a/x.jpg", "with space.png")], [[2, 0], [0, 1]])
    np.testing.assert_array_equal(m[("a/x.jpg", "top.jpg")], [[1, 3], [2, 0]])
    rec = json.loads((tmp_path / "db.db.import.json").read_text())
    assert rec["num_pairs"] == 3 and rec["num_pairs_with_matches"] == 2 and rec["num_matches"] == 4


def test_import_refusals_and_replace(tmp_path, caplog):
    img = make_images(tmp_path / "images", ["a.png", "b.png", "c.png"])
    db = D.create_database(img, tmp_path / "db.db")
    kps = {n: np.arange(8, dtype=np.float32).reshape(4, 2) for n in ["a.png", "b.png", "c.png"]}
    fpath, mpath = write_hloc_files(tmp_path, list(kps), kps, {("a.png", "b.png"): [0, 1, -1, 3]})
    # a pairs file none of whose pairs matches.h5 holds: wrong files, refused
    (tmp_path / "pairs.txt").write_text("b.png c.png\na.png c.png\n")
    with pytest.raises(SemSfmError, match="holds none of the 2 pairs"):
        D.import_features(db, fpath, mpath, tmp_path / "pairs.txt")
    assert D.read_keypoints(db) == {}  # nothing written on error
    # a pair the matcher left out is skipped with a warning, the others are imported
    (tmp_path / "pairs.txt").write_text("a.png b.png\nb.png c.png\n")
    with caplog.at_level("WARNING", logger="sem_sfm.database"):
        D.import_features(db, fpath, mpath, tmp_path / "pairs.txt")
    assert "1 of 2 pairs" in caplog.text
    assert set(D.read_matches(db)) == {("a.png", "b.png")}
    assert len(D.read_matches(db)[("a.png", "b.png")]) == 3
    # a second import without replace is refused; with replace, keypoints and stale matches are replaced
    with pytest.raises(SemSfmError, match="already has keypoints"):
        D.import_features(db, fpath, mpath)
    kps2 = {n: k[:3] + 100 for n, k in kps.items()}
    (tmp_path / "v2").mkdir()
    f2, m2 = write_hloc_files(tmp_path / "v2", list(kps2), kps2, {("b.png", "c.png"): [2, -1, 0]})
    D.import_features(db, f2, m2, replace=True)
    np.testing.assert_array_equal(D.read_keypoints(db)["a.png"], kps2["a.png"] + 0.5)
    assert set(D.read_matches(db)) == {("b.png", "c.png")}  # a-b referred to the old keypoints


def test_import_bad_inputs(tmp_path):
    img = make_images(tmp_path / "images", ["a.png", "b.png"])
    db = D.create_database(img, tmp_path / "db.db")
    kps = {"a.png": np.zeros((2, 2), np.float32), "ghost.png": np.zeros((2, 2), np.float32)}
    fpath, mpath = write_hloc_files(tmp_path, list(kps), kps, {})
    with pytest.raises(SemSfmError, match="'ghost.png' of .*features.h5 is not in database"):
        D.import_features(db, fpath, mpath)
    kps = {"a.png": np.zeros((2, 2), np.float32), "b.png": np.zeros((2, 2), np.float32)}
    (tmp_path / "v").mkdir()
    fpath, mpath = write_hloc_files(tmp_path / "v", list(kps), kps, {("a.png", "b.png"): [5, -1]})
    with pytest.raises(SemSfmError, match="beyond"):
        D.import_features(db, fpath, mpath)
    (tmp_path / "w").mkdir()
    f1, m1 = write_hloc_files(tmp_path / "w", ["a.png"], kps, {("a.png", "b.png"): [0, -1]})
    with pytest.raises(SemSfmError, match="'b.png' of pair 'a.png' 'b.png' .* has no keypoints"):
        D.import_features(db, f1, m1)
    with pytest.raises(SemSfmError, match="does not exist"):
        D.import_features(tmp_path / "none.db", fpath, mpath)
    (tmp_path / "junk.h5").write_text("junk")
    with pytest.raises(SemSfmError, match="corrupt"):
        D.import_features(db, tmp_path / "junk.h5", mpath)


# ----------------------------------------------------------------------------- CLI and bad input


def test_cli_database_and_import(tmp_path, capsys):
    img = make_images(tmp_path / "images", NESTED)
    db = tmp_path / "db.db"
    rc, err = run_cli(capsys, ["database", "--image_path", img, "--database_path", db, "--camera_mode", "PER_FOLDER"])
    assert rc == 0, err
    with D.open_database(db) as d:
        assert d.num_cameras() == 3  # a/, b/c/, and the top folder
    before = db.read_bytes()
    rc, err = run_cli(capsys, ["database", "--image_path", img, "--database_path", db])
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "--overwrite" in err
    assert db.read_bytes() == before  # untouched
    rc, err = run_cli(capsys, ["database", "--image_path", img, "--database_path", db, "--overwrite",
                               "--camera_model", "PINHOLE", "--camera_params", "70,71,32,24"])
    assert rc == 0, err
    with D.open_database(db) as d:
        (cam,) = d.read_all_cameras()
    np.testing.assert_allclose(cam.params, [70, 71, 32, 24])

    kps = {n: np.array([[1, 1], [2, 2]], np.float32) for n in NESTED}
    fpath, mpath = write_hloc_files(tmp_path, NESTED, kps, {("a/x.jpg", "top.jpg"): [1, 0]})
    (tmp_path / "pairs.txt").write_text("a/x.jpg top.jpg\na/x.jpg nowhere.jpg\n")
    rc, err = run_cli(capsys, ["import", "--database_path", db, "--features_path", fpath, "--matches_path", mpath,
                               "--pairs_path", tmp_path / "pairs.txt"])
    assert rc != 0 and len(err.strip().splitlines()) == 1
    assert "pairs.txt:2" in err and "nowhere.jpg" in err
    rc, err = run_cli(capsys, ["import", "--database_path", db, "--features_path", fpath, "--matches_path", mpath])
    assert rc == 0, err
    np.testing.assert_array_equal(D.read_matches(db)[("a/x.jpg", "top.jpg")], [[0, 1], [1, 0]])
    rc, err = run_cli(capsys, ["import", "--database_path", db, "--features_path", fpath, "--matches_path", mpath])
    assert rc != 0 and "already has keypoints" in err and len(err.strip().splitlines()) == 1
    rc, err = run_cli(capsys, ["import", "--database_path", db, "--features_path", fpath, "--matches_path", mpath,
                               "--replace"])
    assert rc == 0, err


def test_cli_database_bad_input(tmp_path, capsys):
    db = tmp_path / "db.db"
    rc, err = run_cli(capsys, ["database", "--image_path", tmp_path / "missing", "--database_path", db])
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "does not exist" in err
    (tmp_path / "empty").mkdir()
    rc, err = run_cli(capsys, ["database", "--image_path", tmp_path / "empty", "--database_path", db])
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "no image" in err
    img = make_images(tmp_path / "images", ["good.png"])
    (img / "fake.jpg").write_text("this is not a jpeg")
    # a non-image with an image extension is skipped with a warning (sem_sfm.images rules) ...
    rc, err = run_cli(capsys, ["database", "--image_path", img, "--database_path", db])
    assert rc == 0, err
    assert sorted(D.image_ids(db)) == ["good.png"]
    db.unlink()
    # ... and a folder with nothing else is an error naming it
    (img / "good.png").unlink()
    rc, err = run_cli(capsys, ["database", "--image_path", img, "--database_path", db])
    assert rc != 0 and len(err.strip().splitlines()) == 1
    assert "fake.jpg" in err and "no usable image" in err and "not an image" in err
    assert not db.exists()
    rc, err = run_cli(capsys, ["database", "--image_path", tmp_path / "empty", "--database_path", db,
                               "--camera_params", "1,2,x"])
    assert rc != 0 and len(err.strip().splitlines()) == 1 and "camera_params" in err


# ----------------------------------------------------------------------------- pycolmap consumes it


def test_pycolmap_verifies_and_maps_imported_features(tmp_path):
    """Keypoints projected from a synthetic reconstruction -> our h5 files -> create + import ->
    pycolmap.verify_matches + incremental_mapping recover all poses."""
    pycolmap.set_random_seed(0)
    opts = pycolmap.SyntheticDatasetOptions(
        num_rigs=1, num_cameras_per_rig=1, num_frames_per_rig=8, num_points3D=300,
        camera_width=320, camera_height=240, camera_params=[300.0, 160.0, 120.0, 0.0],
        num_points2D_without_point3D=5,
    )
    gt = pycolmap.synthesize_dataset(opts)
    gt_images = sorted(gt.images.values(), key=lambda im: im.image_id)
    # no spaces here: COLMAP's own pairs-file reader (verify_matches) splits names at spaces
    names = {im.image_id: f"seq/frame_{k:02d}.png" for k, im in enumerate(gt_images)}
    img = make_images(tmp_path / "images", list(names.values()), size=(320, 240))
    fpath, mpath = tmp_path / "features.h5", tmp_path / "matches.h5"
    tracks = {}
    for im in gt_images:
        xy = np.array([p.xy for p in im.points2D], np.float32) - 0.5  # COLMAP corner -> pixel centre
        h5io.write_features(fpath, names[im.image_id], xy, np.ones(len(xy), np.float32))
        tracks[im.image_id] = np.array([p.point3D_id if p.has_point3D() else -1 for p in im.points2D])
    for a, b in itertools.combinations(gt_images, 2):
        lut = {pid: j for j, pid in enumerate(tracks[b.image_id]) if pid != -1}
        m0 = np.array([lut.get(pid, -1) if pid != -1 else -1 for pid in tracks[a.image_id]], np.int32)
        h5io.write_matches(mpath, names[a.image_id], names[b.image_id], m0, (m0 >= 0).astype(np.float32))
    db = D.create_database(img, tmp_path / "db.db", D.DatabaseConfig(camera_params="300,160,120,0"))
    pairs = P.write_pairs(tmp_path / "pairs.txt", P.pairs_exhaustive(sorted(names.values())))
    D.import_features(db, fpath, mpath, pairs)
    pycolmap.verify_matches(str(db), str(pairs))
    verified = D.read_verified_matches(db)
    assert len(verified) == 28 and min(len(m) for m in verified.values()) > 100
    (tmp_path / "sparse").mkdir()
    models = pycolmap.incremental_mapping(str(db), str(img), str(tmp_path / "sparse"))
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    assert rec.num_reg_images() == 8
    by_name = {im.name: im for im in rec.images.values()}
    errs = []
    for a, b in itertools.combinations(gt_images, 2):
        est = by_name[names[b.image_id]].cam_from_world() * by_name[names[a.image_id]].cam_from_world().inverse()
        ref = b.cam_from_world() * a.cam_from_world().inverse()
        errs.append(np.degrees((est.rotation.inverse() * ref.rotation).angle()))
    assert max(errs) < 0.1


DATA = __import__("pathlib").Path(__file__).resolve().parents[1].parent / "shared" / "data"


def test_real_image_folder(tmp_path):
    """The Middlebury temple images (PNG, 640x480, no EXIF): one camera, default focal, ids by name."""
    img = DATA / "middlebury_templeSparseRing" / "images"
    if not img.is_dir():
        pytest.skip(f"{img} is absent")
    db = D.create_database(img, tmp_path / "db.db")
    ids = D.image_ids(db)
    assert len(ids) == 16 and sorted(ids, key=ids.get) == sorted(ids)
    with D.open_database(db) as d:
        (cam,) = d.read_all_cameras()
    assert (cam.width, cam.height) == (640, 480) and not cam.has_prior_focal_length
    np.testing.assert_allclose(cam.params[:3], [768, 320, 240])

"""``sem-sfm export --format colmap-matches-importer`` and the pycolmap import of its files.

pycolmap 4.2.1 exposes no matches importer, so the round trip goes through sem-sfm's importer,
which follows COLMAP 4's ``FeaturePairsFeatureMatcher`` (raw: matches + verification; inliers:
a two-view geometry holding the matches). The source is a synthetic database from
``pycolmap.synthesize_dataset`` (consistent keypoints, 20 % outlier matches).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sem_sfm import h5io
from sem_sfm.cli import main as cli_main
from sem_sfm.database import open_database, read_keypoints, read_matches, read_verified_matches
from sem_sfm.errors import SemSfmError
from sem_sfm.export import (
    export_colmap_matches_importer,
    format_match_list,
    import_keypoints_text,
    import_matches_text,
    parse_match_list,
    read_keypoints_text,
    write_keypoints_text,
)
from sem_sfm.mapping import VerifyConfig
from sem_sfm.pairs import read_pairs


def _key_set(m: np.ndarray) -> set:
    return set(map(tuple, np.asarray(m).reshape(-1, 2).tolist()))


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("export_synth")
    pycolmap.set_random_seed(5)
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_cameras_per_rig, opts.num_frames_per_rig = 1, 1, 6
    opts.num_points3D = 250
    opts.inlier_match_ratio = 0.8
    path = root / "source.db"
    db = pycolmap.Database.open(str(path))
    rec = pycolmap.synthesize_dataset(opts, db)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.5
    pycolmap.synthesize_noise(noise, rec, db)
    db.clear_two_view_geometries()
    db.close()
    return path


def _empty_copy(src: Path, dst: Path, keep_keypoints: bool) -> Path:
    shutil.copy(src, dst)
    with open_database(dst) as db:
        db.clear_two_view_geometries()
        db.clear_matches()
        db.clear_descriptors()
        if not keep_keypoints:
            db.clear_keypoints()
    return dst


def test_match_list_format_is_colmaps():
    text = format_match_list({("a.png", "b.png"): np.array([[0, 1], [2, 3]]), ("b.png", "c.png"): np.array([[5, 4]])})
    assert text == "a.png b.png\n0 1\n2 3\n\nb.png c.png\n5 4\n"


def test_parse_like_colmap(tmp_path):
    p = tmp_path / "m.txt"
    # extra blank lines, surrounding spaces, a repeated pair (first block kept), an empty block
    p.write_text("\n\n  a b  \n 0 1\n1   2\n\n\n\nb c\n\na b\n7 7\n\nc a\n3 4\n")
    got = parse_match_list(p)
    assert list(got) == [("a", "b"), ("b", "c"), ("c", "a")]
    assert got[("a", "b")].tolist() == [[0, 1], [1, 2]]
    assert got[("b", "c")].shape == (0, 2)
    p.write_text("a b\n0 1\n1 x\n")
    with pytest.raises(SemSfmError, match=r"m.txt:3"):
        parse_match_list(p)
    p.write_text("a b c\n0 1\n")
    with pytest.raises(SemSfmError, match=r"m.txt:1"):
        parse_match_list(p)


def test_keypoint_text_roundtrip_is_exact(tmp_path):
    rng = np.random.default_rng(0)
    kp = (rng.random((300, 2)) * [4000, 3000]).astype(np.float32)
    write_keypoints_text(tmp_path / "k.txt", kp)
    lines = (tmp_path / "k.txt").read_text().splitlines()
    assert lines[0] == "300 128" and len(lines[1].split()) == 4 + 128
    assert np.array_equal(read_keypoints_text(tmp_path / "k.txt"), kp)


def test_export_database_and_import_roundtrip(synthetic, tmp_path):
    src_kp = read_keypoints(synthetic)
    src_m = read_matches(synthetic)
    out = export_colmap_matches_importer(synthetic, tmp_path / "export")
    parsed = parse_match_list(out / "matches.txt")
    assert {frozenset(p) for p in parsed} == {frozenset(p) for p in src_m}
    for (a, b), m in parsed.items():
        ref = src_m[(a, b)] if (a, b) in src_m else src_m[(b, a)][:, ::-1]
        assert _key_set(m) == _key_set(ref)
    assert {frozenset(p) for p in read_pairs(out / "pairs.txt")} == {frozenset(p) for p in src_m}
    for n, kp in src_kp.items():
        assert np.array_equal(read_keypoints_text(out / "keypoints" / f"{n}.txt"), kp)

    # raw: keypoints + matches imported, then COLMAP's verification
    raw_db = _empty_copy(synthetic, tmp_path / "raw.db", keep_keypoints=False)
    n = import_keypoints_text(raw_db, out / "keypoints")
    assert n == {k: len(v) for k, v in src_kp.items()}
    got_kp = read_keypoints(raw_db)
    assert all(np.array_equal(got_kp[k], src_kp[k]) for k in src_kp)
    counts = import_matches_text(raw_db, out / "matches.txt", "raw", VerifyConfig(num_threads=1, random_seed=1))
    assert counts["pairs"] == len(src_m) and counts["skipped"] == 0
    got = read_matches(raw_db)
    assert set(got) == set(src_m) and all(_key_set(got[p]) == _key_set(src_m[p]) for p in src_m)
    ver = read_verified_matches(raw_db)
    assert len(ver) >= len(src_m) // 2  # 80 % inliers with 0.5 px noise verify
    for p, m in ver.items():
        assert _key_set(m) <= _key_set(src_m[p]) and len(m) >= 15

    # inliers: the listed matches become the two-view geometries as they are, no raw matches
    inl_db = _empty_copy(synthetic, tmp_path / "inl.db", keep_keypoints=True)
    import_matches_text(inl_db, out / "matches.txt", "inliers")
    ver = read_verified_matches(inl_db)
    assert set(ver) == set(src_m) and all(_key_set(ver[p]) == _key_set(src_m[p]) for p in src_m)
    assert read_matches(inl_db) == {}
    with open_database(inl_db) as db:
        priors = all(c.has_prior_focal_length for c in db.read_all_cameras())
        ids = {im.name: im.image_id for im in db.read_all_images()}
        a, b = next(iter(src_m))
        cfg = db.read_two_view_geometry(ids[a], ids[b]).config
    expect = pycolmap.TwoViewGeometryConfiguration.CALIBRATED if priors else pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED
    assert cfg == expect
    # pairs already verified are skipped, as COLMAP does
    again = import_matches_text(inl_db, out / "matches.txt", "inliers")
    assert again["skipped"] == len(src_m) and again["pairs"] == 0


def test_export_verified_matches_of_a_database(synthetic, tmp_path):
    db = _empty_copy(synthetic, tmp_path / "v.db", keep_keypoints=True)
    with open_database(db) as d:
        ids = {im.name: im.image_id for im in d.read_all_images()}
    src_m = read_matches(synthetic)
    out = export_colmap_matches_importer(synthetic, tmp_path / "raw_export")
    import_matches_text(db, out / "matches.txt", "raw", VerifyConfig(num_threads=1, random_seed=1))
    ver = read_verified_matches(db)
    out2 = export_colmap_matches_importer(db, tmp_path / "ver_export", matches="verified")
    parsed = parse_match_list(out2 / "matches.txt")
    assert {frozenset(p) for p in parsed} == {frozenset(p) for p, m in ver.items() if len(m)}
    for (a, b), m in parsed.items():
        key = (a, b) if ids[a] < ids[b] else (b, a)
        ref = ver[key] if key == (a, b) else ver[key][:, ::-1]
        assert _key_set(m) == _key_set(ref)
    assert len(src_m) >= len(parsed)


def _h5_inputs(root: Path) -> dict:
    rng = np.random.default_rng(1)
    names = ["a.png", "sub/b.png", "c.png"]
    kps = {n: (rng.random((50 + 10 * i, 2)) * 600).astype(np.float32) for i, n in enumerate(names)}
    for n, kp in kps.items():
        h5io.write_features(root / "features.h5", n, kp, np.ones(len(kp), np.float32))
    matches = {}
    for a, b in [("a.png", "sub/b.png"), ("sub/b.png", "c.png"), ("c.png", "a.png")]:
        i0 = rng.choice(len(kps[a]), 20, replace=False)
        i1 = rng.choice(len(kps[b]), 20, replace=False)
        m0 = np.full(len(kps[a]), -1, np.int32)
        m0[i0] = i1
        h5io.write_matches(root / "matches.h5", a, b, m0, np.ones(len(m0), np.float32))
        matches[(a, b)] = np.stack([i0, i1], 1)
    return {"names": names, "keypoints": kps, "matches": matches}


def test_export_from_h5_and_cli(tmp_path, capsys):
    src = tmp_path / "tracks"
    src.mkdir()
    data = _h5_inputs(src)
    out = tmp_path / "export"
    rc = cli_main(["export", "--format", "colmap-matches-importer", "--input_path", str(src),
                   "--output_path", str(out)])
    assert rc == 0 and "colmap matches_importer" in capsys.readouterr().out
    parsed = parse_match_list(out / "matches.txt")
    assert set(parsed) == set(data["matches"])
    for p, m in data["matches"].items():
        assert _key_set(parsed[p]) == _key_set(m)
    for n, kp in data["keypoints"].items():  # +0.5: pixel centre -> COLMAP's pixel corner
        assert np.allclose(read_keypoints_text(out / "keypoints" / f"{n}.txt"), kp + 0.5, atol=1e-5)
    # the same from the matches.h5 path; refuses to replace an export without --overwrite
    rc = cli_main(["export", "--format", "colmap-matches-importer", "--input_path", str(src / "matches.h5"),
                   "--output_path", str(out)])
    assert rc == 2 and "--overwrite" in capsys.readouterr().err
    rc = cli_main(["export", "--format", "colmap-matches-importer", "--input_path", str(src / "matches.h5"),
                   "--output_path", str(out), "--overwrite"])
    assert rc == 0
    assert parse_match_list(out / "matches.txt").keys() == parsed.keys()


def test_cli_matches_importer_into_a_sem_sfm_database(tmp_path, capsys):
    import cv2

    from sem_sfm.database import create_database

    images = tmp_path / "images"
    (images / "sub").mkdir(parents=True)
    rng = np.random.default_rng(2)
    for n in ("a.png", "sub/b.png", "c.png"):  # distinct pixels (identical files count as duplicates)
        cv2.imwrite(str(images / n), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
    src = tmp_path / "tracks"
    src.mkdir()
    data = _h5_inputs(src)
    out = export_colmap_matches_importer(src, tmp_path / "export")
    db = create_database(images, tmp_path / "db.db")
    rc = cli_main(["matches_importer", "--database_path", str(db), "--match_list_path", str(out / "matches.txt"),
                   "--match_type", "inliers", "--keypoints_path", str(out / "keypoints")])
    assert rc == 0, capsys.readouterr().err
    kp = read_keypoints(db)
    assert all(np.allclose(kp[n], data["keypoints"][n] + 0.5, atol=1e-5) for n in data["names"])
    ver = read_verified_matches(db)
    assert len(ver) == 3
    ids = {n: i for i, n in enumerate(sorted(data["names"]), 1)}
    for (a, b), m in data["matches"].items():
        key = (a, b) if ids[a] < ids[b] else (b, a)
        got = ver[key] if key == (a, b) else ver[key][:, ::-1]
        assert _key_set(got) == _key_set(m)
    # importing keypoints again is refused (it would invalidate the matches)
    rc = cli_main(["matches_importer", "--database_path", str(db), "--match_list_path", str(out / "matches.txt"),
                   "--keypoints_path", str(out / "keypoints")])
    assert rc == 2 and "already has keypoints" in capsys.readouterr().err


def test_bad_inputs(tmp_path, synthetic):
    with pytest.raises(SemSfmError, match="does not exist"):
        export_colmap_matches_importer(tmp_path / "nothing", tmp_path / "o")
    (tmp_path / "empty").mkdir()
    with pytest.raises(SemSfmError, match="features.h5"):
        export_colmap_matches_importer(tmp_path / "empty", tmp_path / "o")
    spaced = tmp_path / "spaced"
    spaced.mkdir()
    kp = np.zeros((3, 2), np.float32)
    h5io.write_features(spaced / "features.h5", "my image.png", kp, np.ones(3, np.float32))
    h5io.write_features(spaced / "features.h5", "b.png", kp, np.ones(3, np.float32))
    h5io.write_matches(spaced / "matches.h5", "my image.png", "b.png", np.array([0, 1, -1], np.int32),
                       np.ones(3, np.float32))
    with pytest.raises(SemSfmError, match="whitespace"):
        export_colmap_matches_importer(spaced, tmp_path / "o")
    # out-of-range keypoint indices and unknown images are refused before any write
    db = _empty_copy(synthetic, tmp_path / "x.db", keep_keypoints=True)
    with open_database(db) as d:
        names = sorted(im.name for im in d.read_all_images())
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{names[0]} {names[1]}\n0 1\n999999 0\n")
    with pytest.raises(SemSfmError, match="beyond"):
        import_matches_text(db, bad, "inliers")
    bad.write_text(f"{names[0]} nobody.png\n0 1\n")
    with pytest.raises(SemSfmError, match="nobody.png"):
        import_matches_text(db, bad, "raw")
    assert read_verified_matches(db) == {} and read_matches(db) == {}


def test_h5_files_read_the_way_hloc_reads_them(tmp_path):
    """hloc's readers (utils/io.py get_keypoints / get_matches, triangulation.import_matches) use plain
    h5py: ``f[name]["keypoints"]``, ``f[pair]["matches0"]`` / ``["matching_scores0"]`` with
    ``pair = name0.replace("/", "-") + "/" + name1.replace("/", "-")``; check that access pattern."""
    import h5py

    data = _h5_inputs(tmp_path)
    with h5py.File(tmp_path / "features.h5", "r") as f:
        for n, kp in data["keypoints"].items():
            got = f[n]["keypoints"].__array__()
            assert got.dtype == np.float32 and got.shape == kp.shape and np.array_equal(got, kp)
    with h5py.File(tmp_path / "matches.h5", "r") as f:
        for (a, b), m in data["matches"].items():
            g = f["/".join([a.replace("/", "-"), b.replace("/", "-")])]
            m0 = g["matches0"].__array__()
            assert m0.ndim == 1 and np.issubdtype(m0.dtype, np.integer)
            assert g["matching_scores0"].__array__().shape == m0.shape
            idx = np.where(m0 != -1)[0]
            assert _key_set(np.stack([idx, m0[idx]], -1)) == _key_set(m)

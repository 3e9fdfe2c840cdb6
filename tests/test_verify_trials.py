"""VerifyConfig.size_trials_per_pair: RANSAC sized per pair for the lowest inlier ratio that can still pass; the same
two-view geometries as COLMAP's one-size verification, on a synthetic database with pairs of random matches."""

from __future__ import annotations

import dataclasses
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sem_sfm.mapping import VerifyConfig, _pair_options, verify


def _synthetic(root: Path) -> Path:
    """8 views, 300 points, 20 % outlier matches; 6 pairs' matches replaced by 150 random pairings (pairs that
    do not verify, with the many matches SEM's dense matcher gives such pairs)."""
    pycolmap.set_random_seed(3)
    root.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_cameras_per_rig, opts.num_frames_per_rig = 1, 1, 8
    opts.num_points3D = 300
    opts.inlier_match_ratio = 0.8
    db_path = root / "database.db"
    db = pycolmap.Database.open(str(db_path))
    rec = pycolmap.synthesize_dataset(opts, db)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.5
    pycolmap.synthesize_noise(noise, rec, db)
    db.clear_two_view_geometries()
    ids = sorted(im.image_id for im in db.read_all_images())
    n_kp = {i: db.read_keypoints(i).shape[0] for i in ids}
    db.close()
    rng = np.random.default_rng(0)
    con = sqlite3.connect(db_path)
    for a, b in [(ids[0], ids[3]), (ids[1], ids[6]), (ids[2], ids[7]), (ids[0], ids[5]), (ids[4], ids[7]),
                 (ids[1], ids[4])]:
        n = min(n_kp[a], n_kp[b], 150)
        m = np.stack([rng.permutation(n_kp[a])[:n], rng.permutation(n_kp[b])[:n]], 1).astype(np.uint32)
        con.execute("UPDATE matches SET rows = ?, cols = 2, data = ? WHERE pair_id = ?",
                    (len(m), m.tobytes(), int(pycolmap.image_pair_to_pair_id(a, b))))
    con.commit()
    con.close()
    return db_path


def _geometries(db: Path) -> dict:
    con = sqlite3.connect(db)
    try:
        return {p: (c, r, bytes(d) if d is not None else None) for p, c, r, d in
                con.execute("SELECT pair_id, config, rows, data FROM two_view_geometries")}
    finally:
        con.close()


def test_pair_options():
    conf = VerifyConfig(min_num_inliers=50, min_inlier_ratio=0.25)
    base = object()
    assert _pair_options(conf, base, 500) is base  # 50 / 500 < 0.25: COLMAP's own size
    assert _pair_options(conf, base, 200) is base
    assert _pair_options(conf, base, 133).ransac.min_inlier_ratio == pytest.approx(50 / 133)
    assert _pair_options(conf, base, 30).ransac.min_inlier_ratio == 1.0  # fewer than 50: COLMAP skips the pair
    assert _pair_options(dataclasses.replace(conf, size_trials_per_pair=False), base, 133) is base


@pytest.mark.parametrize("min_inliers", [15, 50])
def test_same_geometries_as_one_size(tmp_path, min_inliers):
    src = _synthetic(tmp_path / "src")
    got = {}
    for sized in (False, True):
        db = tmp_path / f"sized_{sized}" / "database.db"
        db.parent.mkdir()
        shutil.copy(src, db)
        verify(db, conf=VerifyConfig(random_seed=0, min_num_inliers=min_inliers, size_trials_per_pair=sized,
                                     num_threads=2))
        got[sized] = _geometries(db)
    a, b = got[False], got[True]
    assert set(a) == set(b) and len(a) == 28
    assert a == b  # config, inlier count and the inlier matches themselves, pair by pair
    passed = {p for p, (c, r, _) in a.items() if r >= min_inliers}
    con = sqlite3.connect(tmp_path / "src" / "database.db")
    random_pairs = {p for p, r in con.execute("SELECT pair_id, rows FROM matches") if r == 150}
    con.close()
    assert len(random_pairs) == 6
    assert passed >= set(a) - random_pairs  # every true pair verified
    if min_inliers == 50:  # random matches fit some F with 15-17 inliers at 4 px, never with 50
        assert not passed & random_pairs

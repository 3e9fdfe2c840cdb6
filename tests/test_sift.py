"""The COLMAP SIFT baseline on real images of ``../shared/data`` (skipped where it is absent)."""

from __future__ import annotations

import json
import math
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sem_sfm.cli import main
from sem_sfm.evaluate import evaluate_model, relative_pose_errors
from sem_sfm.sift import SiftConfig, run_sift

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
FOUNTAIN = DATA / "strecha_fountain_p11"
TEMPLE = DATA / "middlebury_templeSparseRing"

needs_fountain = pytest.mark.skipif(not (FOUNTAIN / "images").is_dir(), reason="no ../shared/data")
needs_temple = pytest.mark.skipif(not (TEMPLE / "images").is_dir(), reason="no ../shared/data")

FAST = ["--max_image_size", "800", "--max_num_features", "2048", "--num_threads", "2"]


def _link_images(src: Path, dst: Path, names: list[str]) -> Path:
    dst.mkdir(parents=True)
    for n in names:
        (dst / n).symlink_to(src / n)  # the data stays where it is: never copied
    return dst


def _db_rows(db: Path, sql: str) -> list[tuple]:
    con = sqlite3.connect(str(db))
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


def _pair_names(db: Path, table: str) -> set[frozenset]:
    names = dict(_db_rows(db, "SELECT image_id, name FROM images"))
    out = set()
    for (pair_id,) in _db_rows(db, f"SELECT pair_id FROM {table} WHERE rows > 0"):
        i, j = pycolmap.pair_id_to_image_pair(pair_id)
        out.add(frozenset((names[i], names[j])))
    return out


def _err_lines(capsys) -> list[str]:
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("sem-sfm")]


@needs_fountain
def test_sift_on_pairs_of_fountain_subset(tmp_path, capsys):
    names = [f"000{i}.jpg" for i in range(5)]
    images = _link_images(FOUNTAIN / "images", tmp_path / "images", names)
    pairs = [(names[i], names[j]) for i in range(5) for j in range(i + 1, min(i + 3, 5))]
    pairs_path = tmp_path / "pairs.txt"
    pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    out = tmp_path / "sift"
    assert main(["sift", "--image_path", str(images), "--output_path", str(out),
                 "--pairs_path", str(pairs_path), *FAST]) == 0
    db = out / "database.db"

    # One shared camera; at most 2048 SIFT locations, each with up to 2 orientations; keypoints in ORIGINAL pixels (3072 x 2048)
    # although SIFT ran on images downscaled to 800 px.
    assert len(_db_rows(db, "SELECT camera_id FROM cameras")) == 1
    kp_rows = [r for (r,) in _db_rows(db, "SELECT rows FROM keypoints")]
    assert len(kp_rows) == 5 and max(kp_rows) <= 2 * 2048 and min(kp_rows) > 500
    d = pycolmap.Database.open(str(db))
    kps = np.concatenate([d.read_keypoints(im.image_id)[:, :2] for im in d.read_all_images()])
    d.close()
    assert kps[:, 0].max() > 2000 and kps[:, 0].max() <= 3072 and kps[:, 1].max() <= 2048

    # Only the listed pairs were matched, and they are verified.
    listed = {frozenset(p) for p in pairs}
    assert _pair_names(db, "matches") <= listed
    assert _pair_names(db, "two_view_geometries") == listed

    conf = json.loads((out / "config.json").read_text())
    assert conf["complete"] and conf["config"]["matching"] == "pairs"
    assert conf["config"]["max_image_size"] == 800 and conf["config"]["camera_mode"] == "AUTO"  # one camera: no EXIF, one size
    timings = json.loads((out / "timings.json").read_text())
    assert set(timings) == {"extraction", "matching", "verification", "mapping", "export", "support", "total"}
    assert timings["total"] >= timings["extraction"] > 0

    # Poses of the 5 images against the LIDAR-registered ground truth of all 11.
    gt = FOUNTAIN / "gt" / "colmap_text"
    m = evaluate_model(out, gt)
    assert m["num_registered"] == 5 and m["num_images"] == 11
    errs = relative_pose_errors(out / "sparse" / "0", gt)
    inside = [e for (a, b), e in errs.items() if a in names and b in names]
    assert len(inside) == 10 and max(inside) < 3.0, inside
    assert sum(math.isinf(e) for e in errs.values()) == len(errs) - 10

    # Same run again: served from the finished output (database untouched).
    mtime = db.stat().st_mtime_ns
    assert main(["sift", "--image_path", str(images), "--output_path", str(out),
                 "--pairs_path", str(pairs_path), *FAST]) == 0
    assert db.stat().st_mtime_ns == mtime
    # Other settings: refused with one line, nothing touched.
    capsys.readouterr()
    assert main(["sift", "--image_path", str(images), "--output_path", str(out), *FAST]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and "--overwrite" in err[0]
    assert db.stat().st_mtime_ns == mtime


@needs_temple
def test_sift_bad_inputs(tmp_path, capsys):
    capsys.readouterr()
    missing = tmp_path / "nope"
    assert main(["sift", "--image_path", str(missing), "--output_path", str(tmp_path / "o")]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and str(missing) in err[0]
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["sift", "--image_path", str(empty), "--output_path", str(tmp_path / "o")]) == 2
    assert len(_err_lines(capsys)) == 1
    assert not (tmp_path / "o").exists()

    images = _link_images(TEMPLE / "images", tmp_path / "images", ["templeSR0001.png"])
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("templeSR0001.png templeSR0099.png\n")
    assert main(["sift", "--image_path", str(images), "--output_path", str(tmp_path / "o"),
                 "--pairs_path", str(pairs)]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and "templeSR0099.png" in err[0]
    assert not (tmp_path / "o").exists()

    # A file with an image extension that is not an image: named in a one-line error.
    (images / "broken.png").write_bytes(b"not a png at all")
    assert main(["sift", "--image_path", str(images), "--output_path", str(tmp_path / "o"),
                 "--num_threads", "1"]) == 2
    err = _err_lines(capsys)
    assert len(err) == 1 and "broken.png" in err[0]

    # A user's folder is not overwritten.
    user = tmp_path / "user"
    user.mkdir()
    (user / "database.db").write_text("precious")
    assert main(["sift", "--image_path", str(images), "--output_path", str(user)]) == 2
    assert (user / "database.db").read_text() == "precious"


# Reference rows of design/evaluation.md (pycolmap 4.2.1 defaults: 1600 px, exhaustive,
# incremental, one shared camera). RANSAC is randomised: allow a few points of AUC.
REFERENCE = {
    "middlebury_templeSparseRing": (13, 16, {"1": 11.7, "3": 42.6, "5": 51.2, "10": 57.7}),
    "strecha_fountain_p11": (11, 11, {"1": 65.9, "3": 88.6, "5": 93.2, "10": 96.6}),
}


@pytest.mark.slow
@pytest.mark.parametrize("scene", sorted(REFERENCE))
def test_sift_reproduces_reference_rows(scene, tmp_path):
    root = DATA / scene
    if not (root / "images").is_dir():
        pytest.skip("no ../shared/data")
    out = run_sift(root / "images", tmp_path / "sift", conf=SiftConfig())
    m = evaluate_model(out.parent.parent, root / "gt" / "colmap_text")
    reg, total, auc = REFERENCE[scene]
    assert m["num_images"] == total
    assert abs(m["num_registered"] - reg) <= 1, m["num_registered"]
    for t, ref in auc.items():
        assert abs(m["auc"][t] - ref) < 5.0, (t, m["auc"][t], ref)

"""Degenerate scenes and output safety through the real command line (``sem_sfm.cli.main``).

Every case asserts the exit code, the one-line message (never a traceback) and that the files
that existed before are byte-identical afterwards. Images are small (160x120 .. 320x240) so the
whole module runs in well under a minute of real COLMAP / SEM work.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from sem_sfm.cli import main
from sem_sfm.errors import NothingReconstructed, SemSfmError
from sem_sfm.safety import LOCK_NAME, acquire_lock, output_lock, read_lock, release_lock

from test_reliability_images import scene_views, snapshot, texture

SIFT_FAST = ["--num_threads", "1", "--max_image_size", "320"]


def run(capsys, argv) -> tuple[int, str, str]:
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("sem-sfm")]
    assert len(lines) == 1 and lines[0].startswith("sem-sfm: error: "), err[-1500:]
    assert "Traceback" not in err
    return lines[0]


def write_views(folder: Path, views: dict[str, np.ndarray]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for n, img in views.items():
        assert cv2.imwrite(str(folder / n), img)
    return folder


def rotated_view(img: np.ndarray, deg: float) -> np.ndarray:
    """The view of a camera turned by ``deg`` about its vertical axis, same centre: H = K R K^-1."""
    h, w = img.shape[:2]
    f = 1.2 * max(w, h)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    a = np.deg2rad(deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    return cv2.warpPerspective(img, K @ R @ np.linalg.inv(K), (w, h), borderMode=cv2.BORDER_REFLECT)


@pytest.fixture(scope="module")
def views():
    return scene_views(4)


# ----------------------------------------------------------------------------- degenerate scenes: sift


def test_sift_one_image(tmp_path, capsys, views):
    images = write_views(tmp_path / "images", {"only.png": views[0]})
    before = snapshot(images)
    rc, _, err = run(capsys, ["sift", "--image_path", images, "--output_path", tmp_path / "out", *SIFT_FAST])
    line = one_error_line(err)
    assert rc == 2 and "1 usable image; at least 2 are needed" in line
    assert not (tmp_path / "out").exists() and snapshot(images) == before


def test_sift_two_overlapping_images(tmp_path, capsys, views):
    images = write_views(tmp_path / "images", {"a.png": views[0], "b.png": views[1]})
    rc, out, err = run(capsys, ["sift", "--image_path", images, "--output_path", tmp_path / "out", *SIFT_FAST])
    if rc == 0:  # two views can make a model ...
        rec = pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0"))
        assert rec.num_reg_images() == 2 and rec.num_points3D() > 20
    else:  # ... or be too weak for the initial pair: then a clear "nothing" exit, not a crash
        assert rc == 3 and "reconstruct" in one_error_line(err)


@pytest.mark.parametrize("case", ["no_overlap", "pure_rotation", "all_pairs_fail"])
def test_sift_degenerate_scenes_exit_3(tmp_path, capsys, views, case):
    if case == "no_overlap":
        imgs = {"a.png": texture(1, 320, 240), "b.png": texture(2, 320, 240)}
    elif case == "pure_rotation":  # panorama: plenty of matches, no baseline to triangulate
        base = cv2.resize(views[0], (320, 240))
        imgs = {"a.png": base, "b.png": rotated_view(base, 8.0), "c.png": rotated_view(base, -8.0)}
    else:
        imgs = {f"{k}.png": texture(10 + k, 320, 240) for k in range(4)}
    images = write_views(tmp_path / "images", imgs)
    before = snapshot(images)
    rc, _, err = run(capsys, ["sift", "--image_path", images, "--output_path", tmp_path / "out", *SIFT_FAST])
    line = one_error_line(err)
    assert rc == 3, line
    assert "nothing to reconstruct" in line or "no model could be reconstructed" in line
    assert snapshot(images) == before


# ----------------------------------------------------------------------------- degenerate scenes: map


def synthetic_database(root: Path, num_images: int = 6, seed: int = 3, names=None) -> Path:
    """A COLMAP database of a synthetic scene (matches, no two-view geometries)."""
    pycolmap.set_random_seed(seed)
    root.mkdir(parents=True, exist_ok=True)
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_cameras_per_rig, opts.num_frames_per_rig = 1, 1, num_images
    opts.num_points3D = 200
    db_path = root / "database.db"
    db = pycolmap.Database.open(str(db_path))
    rec = pycolmap.synthesize_dataset(opts, db)
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.5
    pycolmap.synthesize_noise(noise, rec, db)
    db.clear_two_view_geometries()
    if names is not None:
        for im, n in zip(sorted(db.read_all_images(), key=lambda i: i.image_id), names):
            im.name = n
            db.update_image(im)
    db.close()
    return db_path


def test_map_without_verification_and_with_all_pairs_failing(tmp_path, capsys):
    db = synthetic_database(tmp_path / "s")
    (tmp_path / "images").mkdir()
    before = snapshot(tmp_path / "s")
    rc, _, err = run(capsys, ["map", "--database_path", db, "--image_path", tmp_path / "images",
                              "--output_path", tmp_path / "out", "--num_threads", "1"])
    assert rc == 2 and "no verified pairs" in one_error_line(err)
    assert snapshot(tmp_path / "s") == before
    # every match replaced by random ones: verification rejects every pair
    rng = np.random.default_rng(0)
    with pycolmap.Database.open(str(db)) as d:
        pair_ids, _ = d.read_num_matches()
        for pid in pair_ids:
            i, j = pycolmap.pair_id_to_image_pair(pid)
            n_i, n_j = d.num_keypoints_for_image(i), d.num_keypoints_for_image(j)
            d.delete_matches(i, j)
            m = np.stack([rng.permutation(n_i)[:60], rng.permutation(n_j)[:60]], 1).astype(np.uint32)
            d.write_matches(i, j, m)
    rc, _, err = run(capsys, ["verify", "--database_path", db])
    assert rc == 0, err
    before = snapshot(tmp_path / "s")
    rc, _, err = run(capsys, ["map", "--database_path", db, "--image_path", tmp_path / "images",
                              "--output_path", tmp_path / "out", "--num_threads", "1"])
    line = one_error_line(err)
    assert rc == 3 and "nothing to reconstruct" in line and "15 or more inlier matches" in line
    assert snapshot(tmp_path / "s") == before


def test_map_with_a_zero_match_pair_still_reconstructs(tmp_path, capsys):
    db = synthetic_database(tmp_path / "s")
    with pycolmap.Database.open(str(db)) as d:
        d.delete_matches(1, 2)
        d.write_matches(1, 2, np.zeros((0, 2), np.uint32))  # a pair with zero matches
    (tmp_path / "images").mkdir()
    assert run(capsys, ["verify", "--database_path", db])[0] == 0
    rc, out, err = run(capsys, ["map", "--database_path", db, "--image_path", tmp_path / "images",
                                "--output_path", tmp_path / "out", "--num_threads", "1"])
    assert rc == 0, err[-1500:]
    assert pycolmap.Reconstruction(str(tmp_path / "out" / "sparse" / "0")).num_reg_images() == 6


def test_verify_pairs_file_with_spaces_matches_colmap(tmp_path, capsys):
    """Names with spaces go through the Python API; the result equals COLMAP's pairs-file path."""
    from sem_sfm.database import read_verified_matches
    from sem_sfm.pairs import write_pairs

    spaced = [f"my photo {k} é.png" for k in range(6)]
    plain = [f"p{k}.png" for k in range(6)]
    results = {}
    for label, names in (("plain", plain), ("spaced", spaced)):
        db = synthetic_database(tmp_path / label, names=names)
        pairs = [(names[0], names[1]), (names[1], names[2]), (names[2], names[4])]
        write_pairs(tmp_path / f"{label}.txt", pairs)
        rc, _, err = run(capsys, ["verify", "--database_path", db, "--pairs_path", tmp_path / f"{label}.txt"])
        assert rc == 0, err
        v = read_verified_matches(db)
        results[label] = {(names.index(a), names.index(b)): len(m) for (a, b), m in v.items()}
    assert len(results["plain"]) == 3 and all(n >= 15 for n in results["plain"].values())
    assert results["spaced"].keys() == results["plain"].keys()
    for k, n in results["plain"].items():  # same estimator and options; RANSAC may differ by a few
        assert abs(results["spaced"][k] - n) <= max(3, 0.05 * n), (k, n, results["spaced"][k])


# ----------------------------------------------------------------------------- degenerate scenes: reconstruct


def test_reconstruct_one_image(tmp_path, capsys, views):
    images = write_views(tmp_path / "images", {"a.png": views[0]})
    (images / "bad.jpg").write_bytes(b"")
    before = snapshot(images)
    rc, _, err = run(capsys, ["reconstruct", images, tmp_path / "out"])
    line = one_error_line(err)
    assert rc == 2 and "1 usable image; at least 2 are needed" in line and "bad.jpg: empty file" in line
    assert not (tmp_path / "out").exists() and snapshot(images) == before


def test_reconstruct_all_pairs_failing(tmp_path, capsys):
    """Featureless images: SEM finds nothing usable; exit 3 with the stage table, and a re-run is cached."""
    images = write_views(tmp_path / "images", {"a.png": np.full((96, 128, 3), 100, np.uint8),
                                               "b.png": np.full((96, 128, 3), 101, np.uint8)})
    before = snapshot(images)
    out = tmp_path / "out"
    rc, stdout, err = run(capsys, ["reconstruct", images, out, "--num_threads", "1"])
    line = one_error_line(err)
    assert rc == 3 and "nothing to reconstruct" in line, line
    assert "match" in stdout and "pairs" in stdout  # the stage table is printed
    assert snapshot(images) == before
    assert not (out / LOCK_NAME).exists()
    saved = {p: v for p, v in snapshot(out).items() if not p.endswith(("-shm", "-wal"))}
    rc2, _, err2 = run(capsys, ["reconstruct", images, out, "--num_threads", "1"])
    assert rc2 == 3 and one_error_line(err2) == line
    assert {p: v for p, v in snapshot(out).items() if p in saved and "matches_raw" in p} == \
        {p: v for p, v in saved.items() if "matches_raw" in p}  # matching was not redone


def test_reconstruct_zero_matches_everywhere(tmp_path):
    from sem_sfm.reconstruct import PRESETS, reconstruct

    images = write_views(tmp_path / "images", {"a.png": texture(1), "b.png": texture(2)})
    conf = PRESETS.get_conf("default", {"match": {"min_confidence": 2.0, "num_threads": 1}})
    with pytest.raises(NothingReconstructed, match="SEM found no usable match in any of the 1 pairs"):
        reconstruct(images, tmp_path / "out", conf)


# ----------------------------------------------------------------------------- never overwrite


def _user_files(folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "thesis.tex").write_text("\\section{precious}\n")
    (folder / "data.bin").write_bytes(os.urandom(256))
    return folder


def _writing_commands(images, out, db) -> tuple:
    """The commands that write an output folder: sift, map (from ``db``) and reconstruct, into ``out``."""
    return (["sift", "--image_path", images, "--output_path", out, *SIFT_FAST],
            ["map", "--database_path", db, "--image_path", images, "--output_path", out],
            ["reconstruct", images, out])


def test_existing_outputs_are_never_overwritten(tmp_path, capsys, views):
    images = write_views(tmp_path / "images", {"a.png": views[0], "b.png": views[1]})
    # database
    db = tmp_path / "user.db"
    db.write_bytes(b"SQLite format 3\x00" + os.urandom(100))
    before = snapshot(tmp_path)
    rc, _, err = run(capsys, ["database", "--image_path", images, "--database_path", db])
    assert rc == 2 and "--overwrite" in one_error_line(err) and snapshot(tmp_path) == before
    # sift / map / reconstruct into a folder of the user's
    user = _user_files(tmp_path / "user")
    real_db = synthetic_database(tmp_path / "s")
    before = snapshot(tmp_path)
    for argv in _writing_commands(images, user, real_db):
        rc, _, err = run(capsys, argv)
        line = one_error_line(err)
        assert rc == 2 and "not empty" in line and "--overwrite" in line, (argv[0], line)
        assert snapshot(tmp_path) == before, argv[0]
        assert not (user / LOCK_NAME).exists()


# ----------------------------------------------------------------------------- one run per folder


HOLDER = """
import sys, time
from sem_sfm.safety import output_lock
with output_lock(sys.argv[1]):
    print("locked", flush=True)
    time.sleep(60)
"""


def test_second_run_on_a_locked_folder_is_refused(tmp_path, capsys, views):
    images = write_views(tmp_path / "images", {"a.png": views[0], "b.png": views[1]})
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(out)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "locked"
        holder = read_lock(out / LOCK_NAME)
        assert holder["pid"] == proc.pid and holder["host"] == socket.gethostname()
        db = synthetic_database(tmp_path / "s")
        before = snapshot(tmp_path)
        for argv in _writing_commands(images, out, db):
            rc, _, err = run(capsys, argv)
            line = one_error_line(err)
            assert rc == 2 and "is in use by another" in line and f"pid {proc.pid}" in line, line
            assert snapshot(tmp_path) == before
    finally:
        proc.kill()
        proc.wait()
    # the holder was killed (-9): its lock is stale and the next run takes it over
    assert (out / LOCK_NAME).exists()
    rc, _, err = run(capsys, ["map", "--database_path", tmp_path / "s" / "database.db", "--image_path", images,
                              "--output_path", out])
    assert rc == 2 and "no verified pairs" in one_error_line(err)  # got past the lock
    assert not (out / LOCK_NAME).exists()


def test_lock_rules(tmp_path):
    folder = tmp_path / "out"
    # a dead pid on this host is stale
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    folder.mkdir()
    stale = {"pid": dead.pid, "host": socket.gethostname(), "start_time": "1", "created": "then"}
    (folder / LOCK_NAME).write_text(json.dumps(stale))
    with output_lock(folder) as lock:
        assert read_lock(lock)["pid"] == os.getpid()
        with output_lock(folder):  # re-entrant in one process
            pass
        assert lock.exists()
    assert not (folder / LOCK_NAME).exists() and folder.exists()
    # a reused pid (alive, other start time) is stale too
    (folder / LOCK_NAME).write_text(json.dumps({**stale, "pid": os.getppid(), "start_time": "-1"}))
    acquire_lock(folder)
    release_lock(folder)
    # a lock of another host cannot be checked: honoured, and the message says what to delete
    other = {"pid": 1, "host": "elsewhere.example", "start_time": "5", "created": "now"}
    (folder / LOCK_NAME).write_text(json.dumps(other))
    with pytest.raises(SemSfmError, match=rf"in use by another .*elsewhere.example.*delete {folder / LOCK_NAME}"):
        acquire_lock(folder)
    assert json.loads((folder / LOCK_NAME).read_text()) == other
    # a run that fails before writing anything leaves no folder behind
    fresh = tmp_path / "fresh"
    with pytest.raises(RuntimeError):
        with output_lock(fresh):
            raise RuntimeError("stage failed")
    assert not fresh.exists()


def test_oom_fallback_splits_batches_then_fails_clearly():
    """A real SEM behind a memory limit on batch size: the guard splits the batch, same matches."""
    import torch

    from sem_sfm.model import SEM
    from sem_sfm.safety import OomFallback

    torch.manual_seed(0)
    sem = SEM.from_preset("cpu").eval()

    class Limited(torch.nn.Module):  # out of memory above one pair, like a small GPU
        def __init__(self, inner, limit):
            super().__init__()
            self.inner, self.limit = inner, limit

        def forward(self, data):
            if data["image0"].shape[0] > self.limit:
                raise torch.cuda.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
            return self.inner(data)

    rng = np.random.default_rng(0)
    im0 = torch.from_numpy(np.stack([texture(k, 96, 64)[None, :, :, 0] for k in range(3)]).astype(np.float32) / 255)
    im1 = torch.from_numpy(np.stack([texture(k + 5, 96, 64)[None, :, :, 0] for k in range(3)]).astype(np.float32) / 255)
    del rng
    with torch.inference_mode():
        ref = [sem({"image0": im0[k : k + 1], "image1": im1[k : k + 1]}) for k in range(3)]
    guard = OomFallback(Limited(sem, 1), "cpu")
    out = guard(im0, im1)
    assert len(guard.events) == 2 and "splitting" in guard.events[0]
    for k in range(3):
        sel = out["batch_indexes"] == k
        assert torch.allclose(out["keypoints0"][sel], ref[k]["keypoints0"])
        assert torch.allclose(out["confidence"][sel], ref[k]["confidence"].float())
    with pytest.raises(SemSfmError, match="out of memory on the CPU with a single pair.*--resize_max"):
        OomFallback(Limited(sem, 0), "cpu")(im0[:1], im1[:1])

"""``--executor ray`` (sem_sfm.distributed): real Ray, real SEM, on 6 pairs of 4 demo views at 192 px.

One local Ray cluster of 2 CPUs serves the in-process tests; the interrupt test runs ``sem-sfm match --executor ray``
in a subprocess, which starts (and shuts down) a local cluster of its own.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from itertools import combinations
from pathlib import Path

import h5py
import numpy as np
import pytest

ray = pytest.importorskip("ray")

from sem_sfm import distributed  # noqa: E402
from sem_sfm.match import MatchConfig, run_match, stage_record  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "sample_scenes" / "demo" / "images"
VIEWS = ["view_000.png", "view_001.png", "view_002.png", "view_003.png"]
CONF = MatchConfig(resize_max=192, device="cpu")


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("ray_scene")
    images = root / "images"
    images.mkdir()
    for v in VIEWS:
        shutil.copy(DEMO / v, images / v)
    pairs = root / "pairs.txt"
    pairs.write_text("".join(f"{a} {b}\n" for a, b in combinations(VIEWS, 2)))
    return images, pairs


@pytest.fixture(scope="module")
def reference(scene, tmp_path_factory) -> Path:
    """The in-process run (``--executor local``)."""
    out = tmp_path_factory.mktemp("ray_ref") / "matches_raw.h5"
    run_match(*scene, out, CONF, progress=False)
    return out


@pytest.fixture(scope="module")
def cluster():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=100 << 20)
    yield
    ray.shutdown()


def datasets(path: Path) -> dict:
    """Every dataset of an h5 file, by its full name, and the file's attributes."""
    out = {}
    with h5py.File(path, "r") as f:
        out["attrs"] = {k: f.attrs[k] for k in f.attrs}
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
    return out


def assert_identical(a: Path, b: Path) -> None:
    da, db = datasets(a), datasets(b)
    assert sorted(da) == sorted(db)
    assert len(da) > 6
    for k in da:
        if k == "attrs":
            assert da[k] == db[k]
        else:
            assert da[k].dtype == db[k].dtype and da[k].shape == db[k].shape, k
            assert np.array_equal(da[k], db[k]), k


def test_ray_matches_are_bit_identical_and_share_the_cache(scene, reference, cluster, tmp_path):
    out = tmp_path / "matches_raw.h5"
    conf = replace(CONF, executor="ray", num_workers=2)
    assert stage_record(conf) == stage_record(CONF)  # the executor is no part of the cache key
    run_match(*scene, out, conf, progress=False)
    assert_identical(reference, out)
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["executor"] == "ray" and info["pairs_matched_this_run"] == 6
    # switching executors reuses the cache: nothing is matched again
    mtime = out.stat().st_mtime_ns
    run_match(*scene, out, CONF, progress=False)
    assert out.stat().st_mtime_ns == mtime
    assert ray.is_initialized()  # a session it did not start is left running


def test_a_killed_ray_worker_is_replaced_and_the_run_completes(scene, reference, cluster, tmp_path):
    killed: list[int] = []
    pools: list = []

    def kill_one(pool):
        pools.append(pool)
        if killed or not pool.in_flight:
            return
        slot, _ = next(iter(pool.in_flight.values()))  # a worker in the middle of a chunk
        killed.append(pool.pids[slot])
        os.kill(pool.pids[slot], signal.SIGKILL)

    out = tmp_path / "matches_raw.h5"
    distributed.AFTER_RESULT = kill_one
    try:
        run_match(*scene, out, replace(CONF, executor="ray", num_workers=2), progress=False)
    finally:
        distributed.AFTER_RESULT = None
    assert len(killed) == 1 and pools[-1].replacements == 1  # its chunk went to a new worker
    assert_identical(reference, out)
    assert json.loads(out.with_suffix(".json").read_text())["pairs_matched_this_run"] == 6


def test_ctrl_c_of_the_ray_driver_exits_130_and_the_rerun_resumes(scene, reference, tmp_path):
    images, pairs = scene
    out = tmp_path / "matches_raw.h5"
    args = [sys.executable, "-m", "sem_sfm", "match", "--image_path", images, "--pairs_path", pairs,
            "--output_path", out, "--resize_max", "192", "--device", "cpu", "--executor", "ray", "--num_workers", "2"]
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "RAY_USAGE_STATS_ENABLED": "0"}
    p = subprocess.Popen(list(map(str, args)), env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    err = bytearray()
    reader = threading.Thread(target=lambda: [err.extend(c) for c in iter(lambda: p.stderr.read1(65536), b"")],
                              daemon=True)
    reader.start()
    t0 = time.time()
    while not re.search(rb"\| *[1-5]/6 ", bytes(err)):  # tqdm: some pairs written, not all
        assert p.poll() is None, err.decode(errors="replace")[-3000:]
        assert time.time() - t0 < 120, err.decode(errors="replace")[-3000:]
        time.sleep(0.05)
    p.send_signal(signal.SIGINT)
    rc = p.wait(60)
    reader.join(5)
    text = err.decode(errors="replace")
    assert rc == 130, text[-3000:]
    assert "Traceback" not in text, text[-3000:]
    from sem_sfm import h5io

    kept = len(h5io.list_raw_pairs(out))
    assert 1 <= kept < 6
    r = subprocess.run(list(map(str, args)), env=env, capture_output=True, timeout=300)
    assert r.returncode == 0, r.stderr.decode(errors="replace")[-3000:]
    info = json.loads(out.with_suffix(".json").read_text())
    assert info["pairs_reused"] == kept and info["pairs_matched_this_run"] == 6 - kept
    assert_identical(reference, out)

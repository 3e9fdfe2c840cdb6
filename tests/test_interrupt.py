"""Ctrl-C: every stage ends with exit status 130 and "sem-sfm: interrupted", never an abort.

The abort this guards against (issue 19): Ctrl-C while SEM matched on the CPU raised
KeyboardInterrupt in the main thread while it waited for the worker threads of
``sem_sfm.model.epipolar.for_blocks``; those were daemon threads and kept running torch ops. At
interpreter exit CPython kills a daemon thread that retakes the GIL with ``pthread_exit``, and
that forced unwinding through torch's C++ frames (pybind11's ``gil_scoped_release`` destructor,
noexcept) called ``std::terminate``: "terminate called without an active exception", SIGABRT.

The subprocess tests send a real SIGINT to ``python -m sem_sfm`` while it matches (``reconstruct``
with 2 CPU threads, so that the worker threads run) and while COLMAP maps (``map``), then re-run
the same command and check that it resumes and finishes.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch

from sem_sfm.model.epipolar import for_blocks
from sem_sfm.safety import LOCK_NAME, sigint_deferred

from workflow_scene import get_scene

REPO = Path(__file__).resolve().parents[1]


class Proc:
    """``python -m sem_sfm ARGS`` with stderr collected as it comes (tqdm writes ``\\r`` updates)."""

    def __init__(self, args, cwd: Path):
        env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
        self.p = subprocess.Popen([sys.executable, "-m", "sem_sfm", *map(str, args)], cwd=cwd, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        self.err = bytearray()
        self.out = b""
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self):
        while chunk := self.p.stderr.read1(65536):
            self.err += chunk

    def stderr(self) -> str:
        return self.err.decode(errors="replace")

    def wait_for(self, pattern: str, timeout: float) -> None:
        t0 = time.time()
        while not re.search(pattern, self.stderr()):
            if self.p.poll() is not None:
                raise AssertionError(f"exited ({self.p.returncode}) before {pattern!r}:\n{self.stderr()[-3000:]}")
            if time.time() - t0 > timeout:
                self.p.kill()
                raise AssertionError(f"no {pattern!r} within {timeout} s:\n{self.stderr()[-3000:]}")
            time.sleep(0.05)

    def finish(self, timeout: float) -> int:
        try:
            self.out = self.p.stdout.read()
            rc = self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            raise
        self._t.join(5)
        return rc


def _interrupt(proc: Proc, timeout: float = 60) -> tuple[int, float]:
    t = time.time()
    proc.p.send_signal(signal.SIGINT)
    rc = proc.finish(timeout)
    return rc, time.time() - t


def _assert_clean_interrupt(rc: int, err: str) -> None:
    assert "terminate called" not in err and "Fatal Python error" not in err, err[-3000:]
    assert rc == 130, (rc, err[-3000:])
    assert err.rstrip().endswith("sem-sfm: interrupted"), err[-3000:]
    assert "Traceback" not in err, err[-3000:]


# ----------------------------------------------------------------------------- in process


def test_for_blocks_stops_and_joins_its_workers_on_ctrl_c():
    """A real SIGINT to the main thread while it waits for the workers: KeyboardInterrupt comes out
    only after every worker has finished its block, and no worker takes another block."""
    prev_threads = torch.get_num_threads()
    done, started_after = [], []
    raised_at = []
    a = torch.randn(200, 200)

    native = set()

    def work(_, i):
        t = time.time()
        native.add(threading.get_native_id())
        if raised_at:
            started_after.append(i)
        # torch ops (GIL released in each): the first worker's blocks are long, so that it is inside
        # one when the signal comes while the caller waits for it
        long = threading.current_thread().name.endswith("-0")
        while time.time() < t + (0.4 if long else 0.01):
            (a @ a).sum()
        done.append((i, t, time.time()))

    timer = threading.Timer(0.3, signal.pthread_kill, (threading.main_thread().ident, signal.SIGINT))
    timer.start()
    with pytest.raises(KeyboardInterrupt):
        try:
            for_blocks(list(range(1000)), lambda: None, work, 2)
        finally:
            raised_at.append(time.time())
    timer.join()
    alive = [t.name for t in threading.enumerate() if t.name.startswith("sem-for_blocks")]
    assert not alive, alive  # every worker ended before the interrupt reached the caller
    # ... as OS threads too (a Thread interrupted in join() is marked stopped while it still runs
    # its block); a joined thread's OS thread may take a moment to vanish
    time.sleep(0.05)
    assert len(native) == 2 and not native & {int(t) for t in os.listdir("/proc/self/task")}
    assert 0 < len(done) < 1000 and not started_after
    assert max(end for _, _, end in done) <= raised_at[0]
    assert torch.get_num_threads() == prev_threads


def test_for_blocks_error_in_a_worker_stops_the_others():
    seen = []

    def work(_, i):
        seen.append(i)
        if i == 3:
            raise ValueError("block 3 failed")
        time.sleep(0.001)

    with pytest.raises(ValueError, match="block 3 failed"):
        for_blocks(list(range(10000)), lambda: None, work, 2)
    assert len(seen) < 100  # the other worker stopped instead of doing the remaining blocks
    assert not [t for t in threading.enumerate() if t.name.startswith("sem-for_blocks")]


def test_sigint_deferred_finishes_the_block_then_interrupts():
    finished = []
    with pytest.raises(KeyboardInterrupt):
        with sigint_deferred("a test write"):
            signal.raise_signal(signal.SIGINT)
            time.sleep(0.05)  # a held-back signal does not cut the block short
            finished.append(True)
    assert finished == [True]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handler restored
    with pytest.raises(OSError, match="disk full"):  # the block's own error wins
        with sigint_deferred("a failing write"):
            raise OSError("disk full")


def test_interrupt_inside_exec_of_a_string_still_exits_130(tmp_path):
    """A KeyboardInterrupt raised inside ``exec`` of a string (as when Ctrl-C lands in a lazily
    imported module's ``@dataclass``) and handled by ``main`` ends the process with 130, not
    with CPython's own SIGINT (-2), which it chose when that exec left its "unhandled" flag set.
    Run with ``-m`` as ``python -m sem_sfm`` is (a script's ``sys.exit`` ends before that check)."""
    script = tmp_path / "run_interrupted.py"
    script.write_text(
        "import sys\n"
        "from sem_sfm import cli\n"
        "def boom(args):\n"
        "    exec('raise KeyboardInterrupt')\n"
        "parser = cli.build_parser()\n"
        "parser.set_defaults(func=boom)\n"
        "cli.build_parser = lambda: parser\n"
        "sys.exit(cli.main([]))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run([sys.executable, "-m", "run_interrupted"], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 130, (r.returncode, r.stderr[-2000:])
    assert r.stderr.rstrip().endswith("sem-sfm: interrupted"), r.stderr[-2000:]


# ----------------------------------------------------------------------------- subprocess: matching


@pytest.fixture(scope="module")
def six_views(tmp_path_factory) -> Path:
    """Six neighbouring views (22.5 degrees apart) of the demo scene."""
    scene = get_scene(tmp_path_factory, every=1)
    images = tmp_path_factory.mktemp("interrupt_views") / "images"
    images.mkdir()
    for n in scene["names"][:6]:
        shutil.copy(scene["images"] / n, images / n)
    return images


def test_ctrl_c_while_reconstruct_matches_exits_130_and_resumes(six_views, tmp_path):
    """SIGINT one second into matching, i.e. inside SEM's first forward pass (the slow one: the images
    are encoded). Before the fix this aborted every time (6 of 6 runs: exit -6, "terminate called")."""
    from sem_sfm import h5io
    from sem_sfm.pairs import read_pairs

    out = tmp_path / "out"
    # 2 CPU threads: SEM's forward runs its worker threads (for_blocks); 9 pairs
    cmd = ["reconstruct", six_views, out, "--resize_max", "320", "--num_threads", "2",
           "--pairs", "sequential", "--overlap", "2"]
    proc = Proc(cmd, tmp_path)
    proc.wait_for(r"match:.*\b0/9\b", timeout=180)  # the model is loaded, SEM starts on the pairs
    time.sleep(1.0)
    rc, seconds = _interrupt(proc)
    _assert_clean_interrupt(rc, proc.stderr())
    assert seconds < 20, seconds
    assert not (out / LOCK_NAME).exists()
    assert len(read_pairs(out / "pairs.txt")) == 9
    raw = out / "matches_raw.h5"
    kept = h5io.list_raw_pairs(raw) if raw.exists() else []
    for a, b in kept:  # whatever was written before the interrupt is complete and readable
        h5io.read_raw_matches(raw, a, b)
    assert len(kept) < 9

    again = Proc(cmd, tmp_path)
    rc2 = again.finish(300)
    err2 = again.stderr()
    assert rc2 == 0, err2[-3000:]
    if kept:
        assert re.search(rf"resuming, {len(kept)} of 9 pairs already done", err2), err2[-3000:]
    assert len(h5io.list_raw_pairs(raw)) == 9
    assert "registered" in again.out.decode()


# ----------------------------------------------------------------------------- subprocess: mapping


def _synthetic_database(path: Path, frames: int = 24, points: int = 1500) -> Path:
    """A database with keypoints, matches and verified two-view geometries of a synthetic scene."""
    code = (
        "import pycolmap, sys\n"
        "pycolmap.set_random_seed(0)\n"
        "o = pycolmap.SyntheticDatasetOptions()\n"
        f"o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig, o.num_points3D = 1, 1, {frames}, {points}\n"
        "db = pycolmap.Database.open(sys.argv[1])\n"
        "pycolmap.synthesize_dataset(o, db)\n"
        "db.close()\n"
    )
    subprocess.run([sys.executable, "-c", code, str(path)], check=True, capture_output=True)
    return path


def test_ctrl_c_while_mapping_exits_130_and_resumes(tmp_path):
    db = _synthetic_database(tmp_path / "synthetic.db")
    images = tmp_path / "images"  # COLMAP reads images only for point colours
    images.mkdir()
    out = tmp_path / "map"
    cmd = ["map", "--database_path", db, "--image_path", images, "--output_path", out, "--num_threads", "1"]
    proc = Proc(cmd, tmp_path)
    proc.wait_for(r"mapping \(registration steps\):.*\b[2-9]/24\b", timeout=120)  # COLMAP is registering
    rc, seconds = _interrupt(proc)
    _assert_clean_interrupt(rc, proc.stderr())
    assert seconds < 10, seconds  # pycolmap's mapper notices the signal; no need to wait for it to finish
    assert not (out / LOCK_NAME).exists() and not (out / "sparse").exists()

    again = Proc(cmd, tmp_path)
    rc2 = again.finish(300)
    assert rc2 == 0, again.stderr()[-3000:]
    import pycolmap

    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() == 24

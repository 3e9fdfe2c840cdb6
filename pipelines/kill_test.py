"""Kill a reconstruction with SIGKILL at random moments, re-run it, compare with an uninterrupted run.

    python pipelines/kill_test.py [--command reconstruct|sift] [--runs 10] [--image_path DIR]
                                  [--work DIR] [--seed 0] [-- extra arguments of the command]

1. An uninterrupted run into ``WORK/baseline`` gives the reference: its exit code, the registered
   images of every model it writes (SEM ``sem/sparse/0``, SIFT ``sift/sparse/0`` or
   ``sparse/0``), and for ``reconstruct`` the pairs file and every pair's dense matches.
2. Each of ``--runs`` runs starts the same command into ``WORK/run_<i>``, kills it with
   ``kill -9`` at a moment drawn uniformly in (2 %, 90 %) of the baseline's wall time, then
   re-runs it to the end (no ``--overwrite``) and compares with the baseline: same exit code,
   same registered images, and for ``reconstruct`` the same pairs and dense matches (bit for
   bit). It also reports which stage was running when the kill came (``reconstruct.json``).
3. Prints a table and ``N/R runs finished with the same registered images as an uninterrupted
   run``; exits non-zero if any run differs.

Default input: the first 6 views of ``sample_scenes/demo`` (rendered if absent) at 320x240,
and ``reconstruct --with-sift --num_threads 1`` so both SEM's and SIFT's models are checked.
With the untrained (random) SEM weights SEM's model is empty (exit 3, "nothing to
reconstruct"); that is still compared, and the SIFT model registers the views.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def make_images(dst: Path, n: int = 6) -> Path:
    import cv2

    src = REPO / "sample_scenes" / "demo" / "images"
    if not src.is_dir():
        from sem_sfm.scenes.library import write_scene

        tmp = dst.parent / "render"
        write_scene("demo", tmp, n_views=n, size=(320, 240), overwrite=True)
        src = tmp / "images"
    dst.mkdir(parents=True, exist_ok=True)
    for f in sorted(src.iterdir())[:n]:
        img = cv2.imread(str(f))
        cv2.imwrite(str(dst / f.name), cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA))
    return dst


CODE: Path | None = None  # frozen copy of the package the commands run (see --no-freeze)


def freeze_code(work: Path) -> Path:
    """Copy the package once, so that edits to the working tree during the test cannot change
    the results between the baseline and the re-runs."""
    dst = work / "code"
    shutil.copytree(REPO / "sem_sfm", dst / "sem_sfm", ignore=shutil.ignore_patterns("__pycache__"))
    return dst


def command(kind: str, image_path: Path, out: Path, extra: list[str]) -> list[str]:
    exe = [sys.executable, "-m", "sem_sfm"]
    if kind == "reconstruct":
        return [*exe, "reconstruct", str(image_path), str(out), *extra]
    return [*exe, "sift", "--image_path", str(image_path), "--output_path", str(out), *extra]


def registered(out: Path) -> dict[str, list[str] | None]:
    import pycolmap

    res = {}
    for label, rel in (("SEM", "sem/sparse/0"), ("SIFT", "sift/sparse/0"), ("model", "sparse/0")):
        p = out / rel
        if (p / "images.bin").is_file():
            rec = pycolmap.Reconstruction(str(p))
            res[label] = sorted(rec.images[i].name for i in rec.reg_image_ids())
        elif label != "model" or (out / "sparse").exists():
            res[label] = None
    return res


def dense_matches(out: Path) -> dict | None:
    from sem_sfm import h5io

    raw = out / "matches_raw.h5"
    if not raw.is_file():
        return None
    return {p: h5io.read_raw_matches(raw, *p) for p in h5io.list_raw_pairs(raw)}


def same_matches(a: dict | None, b: dict | None) -> bool:
    if a is None or b is None:
        return a is b
    if set(a) != set(b):
        return False
    return all(all(np.array_equal(x, y) for x, y in zip(a[k], b[k])) for k in a)


def stage_at_kill(out: Path) -> str:
    if not (out / "reconstruct.json").exists() and (out / "config.json").exists():  # sift
        if (out / "models").exists():
            return "map"
        if (out / "database.db.verify.json").exists():
            return "verify+"
        return "extract/match" if (out / "database.db").exists() else "start"
    try:
        st = json.loads((out / "reconstruct.json").read_text())["stages"]
    except (OSError, ValueError, KeyError):
        return "start" if not out.exists() or not any(out.iterdir()) else "?"
    running = [k for k, v in st.items() if not v.get("complete")]
    return running[0] if running else "after " + list(st)[-1] if st else "start"


def run(cmd: list[str], log: Path, kill_after: float | None = None) -> tuple[int, float]:
    t0 = time.perf_counter()
    with open(log, "ab") as f:
        env = dict(os.environ)
        if CODE is not None:
            env["PYTHONPATH"] = str(CODE) + os.pathsep + env.get("PYTHONPATH", "")
        proc = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=CODE or REPO, env=env)
        if kill_after is None:
            rc = proc.wait()
        else:
            try:
                rc = proc.wait(timeout=kill_after)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                rc = -9
    return rc, time.perf_counter() - t0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--command", choices=["reconstruct", "sift"], default="reconstruct")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--image_path", type=Path, default=None)
    ap.add_argument("--work", type=Path, default=Path("/tmp/sem_sfm_kill_test"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-freeze", dest="freeze", action="store_false",
                    help="run the working tree's package instead of a copy taken at the start")
    ap.add_argument("extra", nargs="*", help="arguments passed to the command (after --)")
    args = ap.parse_args(argv)
    global CODE
    extra = args.extra or (["--with-sift", "--num_threads", "1"] if args.command == "reconstruct"
                           else ["--num_threads", "1"])
    if args.work.exists():
        shutil.rmtree(args.work)
    args.work.mkdir(parents=True)
    images = args.image_path or make_images(args.work / "images")
    if args.freeze:
        CODE = freeze_code(args.work)
    rng = random.Random(args.seed)

    base = args.work / "baseline"
    rc0, t_base = run(command(args.command, images, base, extra), args.work / "baseline.log")
    ref = registered(base)
    ref_pairs = (base / "pairs.txt").read_bytes() if (base / "pairs.txt").is_file() else None
    ref_matches = dense_matches(base)
    print(f"baseline: {' '.join(command(args.command, images, base, extra)[2:])}")
    print(f"baseline: exit {rc0} in {t_base:.1f} s; registered: "
          + ", ".join(f"{k} {len(v) if v is not None else 'none'}" for k, v in ref.items()))
    print(f"{'run':>3}  {'kill at':>8}  {'stage':<10} {'re-run':>6}  {'same images':<11} {'same matches':<12} {'resume s':>8}")
    n_same = n_killed = 0
    for i in range(args.runs):
        out = args.work / f"run_{i}"
        log = args.work / f"run_{i}.log"
        t_kill = rng.uniform(0.02, 0.9) * t_base
        rc_k, _ = run(command(args.command, images, out, extra), log, kill_after=t_kill)
        stage = stage_at_kill(out) if rc_k == -9 else f"done({rc_k})"
        n_killed += rc_k == -9
        rc1, t1 = run(command(args.command, images, out, extra), log)
        same_images = rc1 == rc0 and registered(out) == ref
        if args.command == "reconstruct":
            pairs_ok = ((out / "pairs.txt").read_bytes() if (out / "pairs.txt").is_file() else None) == ref_pairs
            same_m = pairs_ok and same_matches(dense_matches(out), ref_matches)
        else:
            same_m = True
        ok = same_images and same_m
        n_same += ok
        print(f"{i:>3}  {t_kill:7.1f}s  {stage:<10} {rc1:>6}  {str(same_images):<11} {str(same_m):<12} {t1:8.1f}")
        if not ok:
            print(f"     differs: exit {rc1} vs {rc0}; registered {registered(out)} vs {ref}; log {log}")
    print(f"{n_same}/{args.runs} runs finished with the same registered images as an uninterrupted run"
          f" ({args.command}, kill -9 at random moments; {n_killed} of the {args.runs} were killed before they ended)")
    return 0 if n_same == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())

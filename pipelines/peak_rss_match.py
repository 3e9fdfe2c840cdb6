"""Peak memory (RSS) of the SEM matching stage on a huge input, at the default settings.

    python pipelines/peak_rss_match.py [--size 8000x6000] [--work DIR] [--resize_max N] [--format jpg|png]

Writes two synthetic textured images of ``--size`` (a shifted pair, JPEG by default) and a
pairs file, runs ``sem-sfm match`` on them in a child process (default MatchConfig: the images
are resized to ``resize_max`` = 640 px before SEM), and prints the child's peak RSS
(``getrusage(RUSAGE_CHILDREN).ru_maxrss``) next to the same run on 640x480 copies, so the part
that the huge input adds (decoding it) is visible. One CPU thread.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def write_pair(folder: Path, w: int, h: int, ext: str) -> Path:
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    small = rng.integers(0, 255, (max(8, h // 16), max(8, w // 16), 3), dtype=np.uint8)  # colour, like photos
    tex = cv2.resize(small, (w + 64, h), interpolation=cv2.INTER_CUBIC)
    cv2.imwrite(str(folder / f"a.{ext}"), tex[:, :w])
    cv2.imwrite(str(folder / f"b.{ext}"), tex[:, 64 : 64 + w])
    (folder / "pairs.txt").write_text(f"a.{ext} b.{ext}\n")
    return folder


def measure(folder: Path, out: Path, extra: list[str]) -> tuple[float, float, int]:
    """(peak RSS MiB, seconds, exit code) of one `sem-sfm match` child process."""
    code = (
        "import resource, subprocess, sys, time; t=time.perf_counter();"
        "rc=subprocess.call(sys.argv[1:]);"
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, time.perf_counter()-t, rc)"
    )
    cmd = [sys.executable, "-c", code, sys.executable, "-m", "sem_sfm", "match", "--image_path", str(folder),
           "--pairs_path", str(folder / "pairs.txt"), "--output_path", str(out), "--num_threads", "1", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    last = res.stdout.strip().splitlines()[-1].split()
    if int(last[2]) != 0:
        print(res.stderr[-2000:], file=sys.stderr)
    return int(last[0]) / 1024.0, float(last[1]), int(last[2])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", default="8000x6000")
    ap.add_argument("--work", type=Path, default=Path("/tmp/sem_sfm_peak_rss"))
    ap.add_argument("--format", choices=["jpg", "png"], default="jpg")
    ap.add_argument("--resize_max", type=int, default=None, help="override MatchConfig.resize_max (default 640)")
    args = ap.parse_args(argv)
    w, h = (int(v) for v in args.size.lower().split("x"))
    if args.work.exists():
        shutil.rmtree(args.work)
    t0 = time.perf_counter()
    big = write_pair(args.work / "big", w, h, args.format)
    small = write_pair(args.work / "small", 640, 480, args.format)
    print(f"wrote 2 x {w}x{h} {args.format} ({sum(p.stat().st_size for p in big.glob('*.' + args.format)) / 2**20:.0f} MiB)"
          f" in {time.perf_counter() - t0:.1f} s")
    extra = ["--resize_max", str(args.resize_max)] if args.resize_max else []
    for label, folder in (("640x480", small), (f"{w}x{h}", big)):
        rss, sec, rc = measure(folder, args.work / f"{label}.h5", extra)
        print(f"sem-sfm match, default settings, {label:>10}: peak RSS {rss:7.0f} MiB, {sec:6.1f} s, exit {rc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

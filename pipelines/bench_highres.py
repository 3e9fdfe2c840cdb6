"""The full-resolution fine stage (``MatchConfig.highres``, sem_sfm.highres) against the true correspondences.

SEM matches pairs of a rendered scene at ``resize_max`` once per variant (its own folder under ``--output``);
every raw match's image-0 point is carried into image 1 with the scene's exact depth and poses, and the
distance to SEM's image-1 point is reported (median, mean of those under 8 px, shares within 0.5 / 1 / 2 px),
with the stage's counters and the matching time, all from one run. The scene is rendered at run time by the
project's generator (``--render``, never committed) or read from a folder in the :mod:`sem_sfm.scenes.gt`
layout (``--scene``).

Example (the demo scene rendered at 2560x1920, views 0-9; pairs of views one and two apart)::

    python pipelines/bench_highres.py --render demo --size 2560x1920 --views 10 --pairs 6 --output /tmp/bench_highres \\
        --variants '{"off": {}, "on": {"highres": true}, "gate0.8": {"highres": true, "highres_max_std": 0.8}}'
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def truth_distances(scene: Path, raw_path: Path, pairs):
    """Distances (pixels) from SEM's image-1 points to the true positions of its image-0 points, every pair."""
    import numpy as np

    from sem_sfm import h5io
    from sem_sfm.scenes.gt import SceneTruth

    truth = SceneTruth(scene)
    out = []
    for a, b in pairs:
        k0, k1, _ = h5io.read_raw_matches(raw_path, a, b)
        pb, ok = truth.carry(a, b, k0)
        out.append(np.linalg.norm(pb[ok] - k1[ok], axis=1))
    return np.concatenate(out) if out else np.zeros(0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, help="a rendered scene folder (images/, gt/colmap_text, gt/depth)")
    ap.add_argument("--render", help="render this scene of sem_sfm.scenes.library into OUTPUT/scene first")
    ap.add_argument("--size", default="2560x1920", help="--render: WIDTHxHEIGHT")
    ap.add_argument("--views", type=int, default=10, help="--render: views 0..N-1 of the scene's 16")
    ap.add_argument("--pairs", type=int, default=6, help="the first N pairs of views one and two apart")
    ap.add_argument("--variants", default='{"off": {}, "on": {"highres": true}}',
                    help="JSON: name -> MatchConfig overrides")
    ap.add_argument("--output", required=True, type=Path)
    args = ap.parse_args(argv)

    import numpy as np

    from sem_sfm.config import from_dict
    from sem_sfm.match import MatchConfig, run_match

    args.output.mkdir(parents=True, exist_ok=True)
    scene = args.scene
    if args.render:
        from sem_sfm.scenes.library import write_scene

        w, h = (int(v) for v in args.size.lower().split("x"))
        scene = args.output / "scene"
        if not (scene / "gt" / "colmap_text" / "images.txt").is_file():
            write_scene(args.render, scene, size=(w, h), only=list(range(args.views)), overwrite=True)
    if scene is None:
        ap.error("give --scene or --render")
    names = sorted(p.name for p in (scene / "images").iterdir())
    pairs = [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, min(len(names), i + 3))]
    pairs = pairs[: args.pairs]
    (args.output / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    rows = {}
    for tag, over in json.loads(args.variants).items():
        conf = from_dict(MatchConfig, over)
        t0 = time.time()
        raw = run_match(scene / "images", args.output / "pairs.txt", args.output / f"{tag}.h5", conf, progress=False)
        seconds = time.time() - t0
        e = truth_distances(scene, raw, pairs)
        info = json.loads((args.output / f"{tag}.json").read_text())
        rows[tag] = {"matches": int(len(e)), "median_px": round(float(np.median(e)), 3),
                     "mean_under_8px": round(float(e[e < 8].mean()), 3),
                     **{f"within_{t}px": round(float(np.mean(e < t)), 3) for t in (0.5, 1, 2)},
                     "seconds": round(seconds, 1), "highres": info.get("highres_this_run"), "config": over}
        r = rows[tag]
        print(f"{tag:>10}: {r['matches']} matches with truth, median {r['median_px']:.3f} px, mean(<8) "
              f"{r['mean_under_8px']:.3f}, within 0.5/1/2 px {r['within_0.5px']:.3f}/{r['within_1px']:.3f}/"
              f"{r['within_2px']:.3f}, {seconds:.1f} s", flush=True)
    (args.output / "bench_highres.json").write_text(json.dumps({"scene": str(scene), "pairs": pairs, "rows": rows},
                                                               indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())

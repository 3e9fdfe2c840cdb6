"""Retrieval benchmark: the pairs of ``sem-sfm pairs --mode retrieval`` against the truth, GeM beside VLAD.

    python pipelines/bench_retrieval.py [--work DIR] [--seeds 7,20,40] [--views 200] [--num_neighbours 10]
        [--aggregations gem,vlad] [--json PATH]

Streets: the scale benchmark's scene (:mod:`bench_scale`: a camera walking along a street of the project's generator,
one view every 0.25 m, looking across at the far facades), rendered at run time into ``WORK/street<seed>`` (never
committed; reused by a later run), for each street seed in ``--seeds`` (seed 7 is ``bench_scale.py``'s street). The
views are in capture order, so a pair's distance in views is a measure of the truth: views more than 60 apart
(15 m) see nothing in common, views at most 8 apart overlap by most of the image. For each aggregation it prints:

- pairs: the retrieval pairs (top ``--num_neighbours``, symmetric, unique);
- far: pairs more than 60 views apart (wrong pairs);
- pieces: the connected pieces of the graph of the pairs at most 8 views apart (1 = the capture is not cut);
- worst next: the worst rank, among each view's candidates, of the next view (0 = the most similar);
- seconds: the descriptors' time (the vocabulary's k-means included).

Real photographs (``../shared/data``, when present; measurement only): the fountain and the temple, with their
ground-truth poses. For k = 2 and 4: the share of each image's k retrieved neighbours that are among its k nearest
views by viewing direction, and the mean angle between an image's viewing direction and its neighbours'.

Prints one table and writes ``WORK/bench_retrieval.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "pipelines"))

DATA = REPO.parent / "shared" / "data"
REAL = ("strecha_fountain_p11", "middlebury_templeSparseRing")


def street_scores(names: list[str], desc: np.ndarray, k: int) -> dict:
    """The street scores (module doc) of retrieval pairs from ``desc (N, D)`` of views in capture order."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from sem_sfm.retrieval import pairs_from_descriptors

    n = len(names)
    index = {m: i for i, m in enumerate(names)}
    edges = [(index[a], index[b]) for a, b in pairs_from_descriptors(names, desc, k)]
    gap = np.array([abs(j - i) for i, j in edges])
    near = [(i, j) for i, j in edges if abs(j - i) <= 8]
    graph = coo_matrix((np.ones(len(near)), ([i for i, _ in near], [j for _, j in near])), shape=(n, n))
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    worst = max(int((sim[i] > sim[i, i + 1]).sum()) for i in range(n - 1))
    return {"pairs": len(edges), "far": int((gap > 60).sum()),
            "pieces": int(connected_components(graph, directed=False)[0]), "worst_next": worst}


def real_scores(folder: Path, conf) -> dict:
    """Neighbours by descriptor against nearest views by viewing direction, k = 2 and 4 (module doc)."""
    import pycolmap

    from sem_sfm.retrieval import compute_descriptors

    rec = pycolmap.Reconstruction(str(folder / "gt" / "colmap_text"))
    by_name = {im.name: im for im in rec.images.values()}
    names = sorted(by_name)
    z = np.stack([by_name[n].cam_from_world().rotation.matrix()[2] for n in names])
    angle = np.degrees(np.arccos(np.clip(z @ z.T, -1, 1)))
    np.fill_diagonal(angle, np.inf)
    t0 = time.perf_counter()
    desc = compute_descriptors(folder / "images", names, conf, progress=False)
    seconds = time.perf_counter() - t0
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    out = {"images": len(names), "seconds": seconds}
    for k in (2, 4):
        got, truth = np.argsort(-sim, axis=1)[:, :k], np.argsort(angle, axis=1)[:, :k]
        out[f"hits@{k}"] = float(np.mean([len(set(g) & set(t)) / k for g, t in zip(got, truth)]))
        out[f"angle@{k}"] = float(np.mean([angle[i, g].mean() for i, g in enumerate(got)]))
        out[f"true_angle@{k}"] = float(np.mean([angle[i, t].mean() for i, t in enumerate(truth)]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", default="bench_retrieval_work", help="folder of the rendered streets and the json")
    ap.add_argument("--seeds", default="7,20,40", help="street seeds (7 = bench_scale.py's street)")
    ap.add_argument("--views", type=int, default=200, help="views per street")
    ap.add_argument("--num_neighbours", type=int, default=10, help="retrieval pairs per image")
    ap.add_argument("--aggregations", default="gem,vlad", help="RetrievalConfig.aggregation values to compare")
    ap.add_argument("--num_threads", type=int, default=2, help="CPU threads for torch")
    ap.add_argument("--json", default=None, help="where to write the results (default WORK/bench_retrieval.json)")
    args = ap.parse_args(argv)

    import bench_scale as bs
    from sem_sfm.retrieval import RetrievalConfig, compute_descriptors

    warnings.simplefilter("ignore", RuntimeWarning)
    work = Path(args.work)
    aggs = [a for a in args.aggregations.split(",") if a]
    confs = {a: RetrievalConfig(aggregation=a, device="cpu", num_threads=args.num_threads) for a in aggs}
    results: dict = {"streets": {}, "real": {}}
    lines = [f"streets of {args.views} views, k = {args.num_neighbours}: pairs | far (> 60 views apart) | pieces "
             "(graph of pairs <= 8 apart) | worst next | seconds"]
    for seed in [int(s) for s in args.seeds.split(",") if s]:
        views = bs.render_scene(work / f"street{seed}", args.views, (384, 288), 0.25, seed=seed)
        names = [v["name"] for v in views]
        for a, conf in confs.items():
            t0 = time.perf_counter()
            desc = compute_descriptors(work / f"street{seed}" / "images", names, conf, progress=False)
            r = street_scores(names, desc, args.num_neighbours)
            r["seconds"] = time.perf_counter() - t0
            results["streets"].setdefault(str(seed), {})[a] = r
            lines.append(f"  street {seed:3d} {a:5s} {r['pairs']:5d} | {r['far']:3d} | {r['pieces']:2d} | "
                         f"{r['worst_next']:3d} | {r['seconds']:6.1f}")
            print(lines[-1], flush=True)
    present = [s for s in REAL if (DATA / s / "gt" / "colmap_text").is_dir()]
    if present:
        lines.append("real photographs (ground-truth poses): neighbours among the nearest views by direction, "
                     "k = 2 / 4 | mean angle to them (truth's) in degrees")
    for s in present:
        for a, conf in confs.items():
            r = real_scores(DATA / s, conf)
            results["real"].setdefault(s, {})[a] = r
            lines.append(f"  {s[:24]:24s} {a:5s} {100 * r['hits@2']:5.1f} / {100 * r['hits@4']:5.1f} % | "
                         f"{r['angle@2']:5.1f} ({r['true_angle@2']:.1f}) / {r['angle@4']:5.1f} "
                         f"({r['true_angle@4']:.1f})")
            print(lines[-1], flush=True)
    if not present:
        lines.append(f"real photographs: {DATA} absent, skipped")
    print("\n".join(lines))
    out = Path(args.json) if args.json else work / "bench_retrieval.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

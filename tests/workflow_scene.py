"""A small rendered scene with ground truth for the workflow / export / triangulation tests.

``sample_scenes/demo`` (engineer "scenes") is used when it is there: every second of its views,
so 8 views 45 degrees apart on the orbit. Otherwise the same ``demo`` scene is rendered with 8
views at 320x240 (about half a minute on one core), once per test session.

``gt_raw_matches`` writes ground-truth dense matches in ``matches_raw.h5`` layout: a regular grid
of view-0 pixels carried into view 1 with the rendered depth and the true poses (occlusion aware),
plus Gaussian noise: a stand-in for a dense matcher whose weights are not trained yet.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_scenes" / "demo"


def get_scene(tmp_path_factory, every: int = 2) -> dict:
    """``{"root", "images", "model", "gt": {name: {K, cam_from_world, size, depth}}, "names", "source"}``.

    ``every``: keep every ``every``-th view of ``sample_scenes/demo`` (2: 8 views 45 degrees apart; 1: all 16).
    """
    from sem_sfm.scenes.gt import read_scene_gt, write_colmap_text

    root = tmp_path_factory.getbasetemp() / ("workflow_scene" if every == 2 else f"workflow_scene_{every}")
    done = root / ".done"
    if not done.is_file():
        if root.exists():
            shutil.rmtree(root)
        if (SAMPLE / "gt" / "colmap_text" / "images.txt").is_file() and (SAMPLE / "images").is_dir():
            gt = read_scene_gt(SAMPLE)
            names = sorted(gt)[::every]
            (root / "images").mkdir(parents=True)
            (root / "gt" / "depth").mkdir(parents=True)
            for n in names:
                shutil.copy(SAMPLE / "images" / n, root / "images" / n)
                stem = Path(n).stem + ".png"
                shutil.copy(SAMPLE / "gt" / "depth" / stem, root / "gt" / "depth" / stem)
            write_colmap_text(root / "gt" / "colmap_text",
                              [{"name": n, "K": gt[n]["K"], "size": gt[n]["size"],
                                "cam_from_world": gt[n]["cam_from_world"]} for n in names])
            (root / "SOURCE").write_text(f"every {every}. view of {SAMPLE}\n")
        else:
            from sem_sfm.scenes.library import write_scene

            write_scene("demo", root, n_views=8, size=(320, 240), overwrite=True)
            (root / "SOURCE").write_text("demo scene rendered by the test (8 views, 320x240)\n")
        done.write_text("ok\n")
    gt = read_scene_gt(root)
    return {"root": root, "images": root / "images", "model": root / "gt" / "colmap_text", "gt": gt,
            "names": sorted(gt), "source": (root / "SOURCE").read_text().strip()}


def gt_raw_matches(scene: dict, pairs, path: Path, step: int = 8, noise: float = 0.3, seed: int = 0,
                   min_matches: int = 30) -> Path:
    """Ground-truth dense matches of ``pairs`` into ``path`` (``matches_raw.h5`` layout); pairs with
    fewer than ``min_matches`` visible grid points are left out. Returns ``path``."""
    from sem_sfm import h5io
    from sem_sfm.scenes.gt import correspond, relative_pose

    rng = np.random.default_rng(seed)
    gt = scene["gt"]
    for a, b in pairs:
        A, B = gt[a], gt[b]
        W, H = A["size"]
        ys, xs = np.mgrid[step // 2:H:step, step // 2:W:step]
        p0 = np.stack([xs.ravel(), ys.ravel()], 1).astype(np.float64)
        p1, ok = correspond(p0, A["depth"], B["depth"], A["K"], B["K"],
                            relative_pose(A["cam_from_world"], B["cam_from_world"]))
        if ok.sum() < min_matches:
            continue
        p0, p1 = p0[ok], p1[ok] + rng.normal(0.0, noise, (int(ok.sum()), 2))
        h5io.write_raw_matches(path, a, b, p0.astype(np.float32), p1.astype(np.float32),
                               np.ones(len(p0), np.float32), {"config": {"source": "ground truth"}})
    return path


def sift_database(scene: dict, path: Path, match: bool = False) -> Path:
    """A COLMAP database made by pycolmap's SIFT extraction (one shared camera, COLMAP's defaults),
    optionally with exhaustive SIFT matching (unverified)."""
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = 1
    pycolmap.extract_features(str(path), str(scene["images"]), camera_mode=pycolmap.CameraMode.SINGLE,
                              extraction_options=opts, device=pycolmap.Device.cpu)
    if match:
        mopts = pycolmap.FeatureMatchingOptions()
        mopts.num_threads = 1
        mopts.use_gpu = False
        vopts = pycolmap.TwoViewGeometryOptions()
        pycolmap.match_exhaustive(str(path), matching_options=mopts, verification_options=vopts,
                                  device=pycolmap.Device.cpu)
    return path

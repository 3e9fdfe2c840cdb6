"""``--mapper hierarchical`` (COLMAP's hierarchical mapper through pycolmap) and the mapper ``auto`` of reconstruct.

A ``pycolmap.synthesize_dataset`` scene of 30 images (its two-view geometries kept, so nothing needs verifying) is
cut into clusters of at most 8 images, mapped cluster by cluster and merged; the merged model must register every
image with the true poses.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pycolmap
import pytest

from sem_sfm.cli import main
from sem_sfm.evaluate import evaluate_model
from sem_sfm.mapping import MapConfig, choose_mapper, run_mapping

NUM_IMAGES = 30


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("hier")
    pycolmap.set_random_seed(5)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig = 1, 1, NUM_IMAGES
    o.num_points3D = 400
    db_path = root / "database.db"
    db = pycolmap.Database.open(str(db_path))
    gt = pycolmap.synthesize_dataset(o, db)  # matches and their (verified) two-view geometries
    (root / "gt").mkdir()
    gt.write_text(str(root / "gt"))
    noise = pycolmap.SyntheticNoiseOptions()
    noise.point2D_stddev = 0.5  # pixels
    pycolmap.synthesize_noise(noise, gt, db)
    assert db.num_verified_image_pairs() == NUM_IMAGES * (NUM_IMAGES - 1) // 2
    db.close()
    (root / "images").mkdir()  # no pixels: the points are not coloured
    return {"database": db_path, "gt": root / "gt", "images": root / "images"}


def test_hierarchical_mapper_clusters_maps_and_merges(scene, tmp_path, capfd):
    out = tmp_path / "out"
    rc = main(["map", "--database_path", str(scene["database"]), "--image_path", str(scene["images"]),
               "--output_path", str(out), "--mapper", "hierarchical", "--leaf_max_num_images", "8",
               "--image_overlap", "3", "--min_model_size", "3", "--hierarchical_num_workers", "2"])
    log = capfd.readouterr().err
    assert rc == 0, log[-2000:]
    clusters = re.findall(r"Cluster \d+ with (\d+) images", log)  # COLMAP's log of the scene clustering
    assert len(clusters) >= 4 and max(map(int, clusters)) <= 8 + 3, clusters
    assert "Merged clusters" in log
    rec = json.loads((out / "config.json").read_text())
    assert rec["complete"] and rec["config"]["mapper"] == rec["mapper"] == "hierarchical"
    assert rec["config"]["hierarchical_leaf_max_num_images"] == 8
    m = evaluate_model(out, scene["gt"])
    assert m["num_registered"] >= NUM_IMAGES - 1, m["num_registered"]  # one model, merged from the clusters
    assert m["auc"]["5"] > 95.0, m["auc"]  # 0.5 px noise: poses within a fraction of a degree
    assert m["median_error"] < 0.3, m["median_error"]


def test_auto_maps_a_large_scene_hierarchically(scene, tmp_path):
    """``auto`` with a threshold below the scene's size: the hierarchical mapper, recorded as such."""
    conf = MapConfig(mapper="auto", auto_incremental_max_images=NUM_IMAGES - 1, hierarchical_leaf_max_num_images=10,
                     hierarchical_image_overlap=3, min_model_size=3, random_seed=0, recheck_rounds=0)
    sparse = run_mapping(scene["database"], scene["images"], tmp_path / "auto", conf)
    rec = json.loads((tmp_path / "auto" / "config.json").read_text())
    assert rec["config"]["mapper"] == "auto" and rec["mapper"] == "hierarchical"
    assert pycolmap.Reconstruction(str(sparse)).num_reg_images() >= NUM_IMAGES - 1


def test_choose_mapper_follows_the_size_rule():
    auto = MapConfig(mapper="auto")
    limit = auto.auto_incremental_max_images
    assert limit == 1000
    assert choose_mapper(auto, 1) == choose_mapper(auto, limit) == "incremental"
    assert choose_mapper(auto, limit + 1) == choose_mapper(auto, 5000) == "hierarchical"
    for mapper in ("incremental", "global", "hierarchical"):  # a mapper the user chose is kept at any size
        for n in (3, limit, limit + 1, 5000):
            assert choose_mapper(MapConfig(mapper=mapper), n) == mapper
    assert choose_mapper(MapConfig(mapper="auto", auto_incremental_max_images=10), 11) == "hierarchical"


def test_reconstruct_defaults_to_auto_unless_mapper_is_given():
    import argparse

    from sem_sfm.reconstruct import ReconstructConfig, add_cli, conf_from_args

    assert ReconstructConfig().map.mapper == "auto"
    parser = argparse.ArgumentParser()
    add_cli(parser.add_subparsers())
    d = conf_from_args(parser.parse_args(["reconstruct", "imgs", "out"]))
    assert d.map.mapper == "auto" and d.sift.map.mapper == "incremental"  # SIFT: COLMAP's default
    assert choose_mapper(d.map, 1000) == "incremental" and choose_mapper(d.map, 1001) == "hierarchical"
    for mapper in ("incremental", "hierarchical", "global"):
        c = conf_from_args(parser.parse_args(["reconstruct", "imgs", "out", "--mapper", mapper]))
        assert c.map.mapper == c.sift.map.mapper == mapper
        assert choose_mapper(c.map, 5000) == mapper and choose_mapper(c.map, 5) == mapper


def test_hierarchical_mapper_without_a_model_says_so(scene, tmp_path):
    """No cluster can start a model (COLMAP's check after the merge raises): NothingReconstructed, no crash."""
    from sem_sfm.errors import NothingReconstructed

    conf = MapConfig(mapper="hierarchical", hierarchical_leaf_max_num_images=8, hierarchical_image_overlap=3,
                     init_min_num_inliers=100000, min_model_size=3, recheck_rounds=0)
    with pytest.raises(NothingReconstructed, match="no model could be reconstructed"):
        run_mapping(scene["database"], scene["images"], tmp_path / "none", conf)

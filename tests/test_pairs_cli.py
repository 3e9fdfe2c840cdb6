"""``sem-sfm pairs`` with the modes registered above :mod:`sem_sfm.pairs`: retrieval and covisibility.

Retrieval runs SEM's shipped backbone on the 16 demo views (a loop around the scene) at 320 px; covisibility pairs the
images of a ``pycolmap.synthesize_dataset`` model whose 3D points are each seen by 3 of its 12 images.
"""

from __future__ import annotations

import json
import logging
import warnings
from collections import Counter
from itertools import combinations
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from sem_sfm.cli import build_parser, main
from sem_sfm.pairs import read_pairs
from synthetic_scene import synthetic_scene_with_images

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "sample_scenes" / "demo" / "images"
K = 3


def _pairs_help() -> str:
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    return sub.choices["pairs"].format_help()


def test_pairs_help_lists_every_mode_and_its_flags():
    text = _pairs_help()
    for mode in ("exhaustive", "sequential", "file", "retrieval", "covisibility"):
        assert mode in text
    for flag in ("--num_neighbours", "--reference_model", "--num_covisible", "--executor", "--num_workers",
                 "--ray_address", "--checkpoint", "--device"):
        assert flag in text, flag


def _circular(a: str, b: str, n: int = 16) -> int:
    d = abs(int(a[5:8]) - int(b[5:8]))
    return min(d, n - d)


@pytest.fixture(scope="module")
def retrieval_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("retrieval") / "pairs.txt"
    argv = ["pairs", "--image_path", str(DEMO), "--output_path", str(out), "--mode", "retrieval",
            "--num_neighbours", str(K), "--device", "cpu", "--resize_max", "320"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert main(argv) == 0
    return out, argv


def test_retrieval_gives_each_image_its_k_neighbours(retrieval_run):
    out, _ = retrieval_run
    names = sorted(p.name for p in DEMO.glob("*.png"))
    pairs = read_pairs(out, names)  # every name is an image of the folder
    degree = Counter(x for p in pairs for x in p)
    assert sorted(degree) == names and min(degree.values()) >= K  # each image with its K neighbours (at least)
    assert len(names) * K / 2 <= len(pairs) <= len(names) * K
    # the cache beside the pairs file: one unit descriptor per image, and the pairs are its top-K
    with h5py.File(out.with_name("global_descriptors.h5"), "r") as f:
        desc = np.stack([f[n][()] for n in names])
        vocabulary = f["__vocabulary__"][()]
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    assert vocabulary.shape == (64, 96) and desc.shape == (len(names), 64 * 96)  # VLAD: K centres x C channels
    sim = desc @ desc.T
    np.fill_diagonal(sim, -np.inf)
    for i, n in enumerate(names):
        for j in np.argsort(-sim[i], kind="stable")[:K]:
            assert tuple(sorted((n, names[j]))) in {tuple(sorted(p)) for p in pairs}
    # the views go once around the scene: neighbours by descriptor are mostly neighbours on the loop
    # (chance: 4 of the 15 other views are within 2 steps)
    near = sum(_circular(a, b) <= 2 for a, b in pairs)
    assert near >= 0.5 * len(pairs), pairs
    rec = json.loads(out.with_name("pairs.txt.config.json").read_text())
    assert rec["config"]["mode"] == "retrieval" and rec["config"]["num_neighbours"] == K
    assert rec["mode_options"]["retrieval"]["resize_max"] == 320 and rec["num_pairs"] == len(pairs)


def test_retrieval_on_ray_gives_the_same_pairs(retrieval_run, tmp_path, caplog):
    pytest.importorskip("ray")
    caplog.set_level(logging.INFO, logger="sem_sfm.retrieval")
    out, argv = retrieval_run
    ray_out = tmp_path / "pairs.txt"
    argv = [a if a != str(out) else str(ray_out) for a in argv] + ["--executor", "ray", "--num_workers", "2"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert main(argv) == 0
    assert "16 descriptors on Ray workers" in caplog.text  # computed there, not read from a cache
    assert ray_out.read_text() == out.read_text()
    names = sorted(p.name for p in DEMO.glob("*.png"))
    with h5py.File(out.with_name("global_descriptors.h5"), "r") as a, \
            h5py.File(ray_out.with_name("global_descriptors.h5"), "r") as b:
        assert a.attrs["config"] == b.attrs["config"]  # the executor is not part of the cache's record
        for n in names:
            np.testing.assert_allclose(a[n][()], b[n][()], atol=1e-5)


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    """A 12-image synthetic model, each 3D point seen by 3 images, and a folder with its (rendered) images."""
    root = tmp_path_factory.mktemp("covis")
    pycolmap.set_random_seed(3)
    rec, images, _ = synthetic_scene_with_images(root, num_frames=12, num_points3D=60, track_length=3)
    return rec, root / "gt", images


def _shared_points(rec) -> dict[frozenset, int]:
    name = {i: im.name for i, im in rec.images.items()}
    shared: Counter = Counter()
    for p in rec.points3D.values():
        ids = sorted({el.image_id for el in p.track.elements})
        for a, b in combinations(ids, 2):
            shared[frozenset((name[a], name[b]))] += 1
    return shared


def test_covisibility_pairs_share_3d_points_of_the_model(model, tmp_path):
    rec, model_dir, images = model
    shared = _shared_points(rec)
    names = sorted(im.name for im in rec.images.values())
    assert len(shared) < len(names) * (len(names) - 1) // 2  # some pairs share nothing: the test can fail
    n = 2
    out = tmp_path / "pairs.txt"
    assert main(["pairs", "--image_path", str(images), "--output_path", str(out),
                 "--reference_model", str(model_dir), "--num_covisible", str(n)]) == 0
    pairs = {frozenset(p) for p in read_pairs(out, names)}
    assert pairs and all(shared[p] > 0 for p in pairs)  # only pairs that see common 3D points
    for a in names:  # each image's n most co-visible images (name order breaks ties) are among its pairs
        best = sorted(((shared[frozenset((a, b))], b) for b in names if b != a), key=lambda x: (-x[0], x[1]))
        for count, b in best[:n]:
            if count > 0:
                assert frozenset((a, b)) in pairs, (a, b, count)
    rec_json = json.loads(out.with_name("pairs.txt.config.json").read_text())
    assert rec_json["config"]["mode"] == "covisibility" and rec_json["config"]["num_covisible"] == n
    assert rec_json["pairs_sha1"]  # the model's identity is recorded

    # --mode covisibility --pairs_path MODEL is the same; more neighbours, more pairs (and still shared points)
    out2 = tmp_path / "pairs_all.txt"
    assert main(["pairs", "--image_path", str(images), "--output_path", str(out2), "--mode", "covisibility",
                 "--pairs_path", str(model_dir), "--num_covisible", "100"]) == 0
    assert {frozenset(p) for p in read_pairs(out2, names)} == {p for p, c in shared.items() if c > 0}


def test_covisibility_without_a_model_is_one_line_error(model, tmp_path, capsys):
    _, _, images = model
    capsys.readouterr()
    assert main(["pairs", "--image_path", str(images), "--output_path", str(tmp_path / "p.txt"),
                 "--mode", "covisibility"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("sem-sfm")]
    assert len(err) == 1 and "--pairs_path MODEL" in err[0]
    missing = tmp_path / "nope"
    assert main(["pairs", "--image_path", str(images), "--output_path", str(tmp_path / "p.txt"),
                 "--reference_model", str(missing)]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("sem-sfm")]
    assert len(err) == 1 and str(missing) in err[0]
    assert not (tmp_path / "p.txt").exists()


FOUNTAIN = REPO.parent / "shared" / "data" / "strecha_fountain_p11"


@pytest.mark.skipif(not (FOUNTAIN / "gt" / "colmap_text").is_dir(), reason="no ../shared/data")
def test_retrieval_finds_the_nearest_views_of_real_photographs():
    """The fountain's 11 photographs (3072x2048, ground-truth poses): each image's 2 retrieved neighbours should be
    its 2 nearest views by viewing direction. Measured: VLAD (the default) 100 %, GeM 86 %, so GeM would fail."""
    import sys

    sys.path.insert(0, str(REPO / "pipelines"))
    import bench_retrieval

    from sem_sfm.retrieval import RetrievalConfig

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        got = bench_retrieval.real_scores(FOUNTAIN, RetrievalConfig(device="cpu"))
    assert got["images"] == 11 and got["hits@2"] >= 0.9, got


def test_retrieval_cache_keeps_its_vocabulary_for_images_added_later(tmp_path):
    """Half the demo described first, then all of it with the same cache: the vocabulary fitted on the first half is
    kept, so the cached descriptors stay comparable with the new ones (and are served as they were)."""
    from sem_sfm.retrieval import RetrievalConfig, compute_descriptors

    names = sorted(p.name for p in DEMO.glob("*.png"))
    conf = RetrievalConfig(device="cpu", resize_max=160, num_threads=1)
    cache = tmp_path / "desc.h5"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        first = compute_descriptors(DEMO, names[:8], conf, cache, progress=False)
        with h5py.File(cache, "r") as f:
            vocabulary = f["__vocabulary__"][()]
        both = compute_descriptors(DEMO, names, conf, cache, progress=False)
        with h5py.File(cache, "r") as f:
            np.testing.assert_array_equal(f["__vocabulary__"][()], vocabulary)
        np.testing.assert_array_equal(both[:8], first)
        # without the cache the vocabulary is fitted on all 16: other descriptors
        fresh = compute_descriptors(DEMO, names, conf, progress=False)
        assert np.abs(fresh[:8] - first).max() > 1e-3
        # gem has no vocabulary: a cache of it holds none
        compute_descriptors(DEMO, names[:2], RetrievalConfig(device="cpu", resize_max=160, aggregation="gem"),
                            tmp_path / "gem.h5", progress=False)
        with h5py.File(tmp_path / "gem.h5", "r") as f:
            assert "__vocabulary__" not in f and f[names[0]].shape == (128,)

"""Per-image encodings computed once (SEM.encode / match_encoded, match.EncodingCache): same matches as per pair."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from sem_sfm import h5io
from sem_sfm.match import EncodingCache, MatchConfig, load_model, pair_orders, run_match

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "sample_scenes" / "demo" / "images"


@pytest.fixture
def one_thread():
    prev = torch.get_num_threads()
    torch.set_num_threads(1)  # the 2-worker matcher sums column blocks in a load-dependent order
    yield
    torch.set_num_threads(prev)


def _img(name: str, size=(320, 240)) -> torch.Tensor:
    import cv2

    a = cv2.imread(str(DEMO / name), cv2.IMREAD_GRAYSCALE)
    a = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
    return torch.from_numpy(a.astype(np.float32) / 255.0)[None, None]


def _read(path: Path, pairs):
    out = {}
    for a, b in pairs:
        k0, k1, sc = h5io.read_raw_matches(path, a, b)
        out[(a, b)] = {"keypoints0": k0, "keypoints1": k1, "scores": sc}
    return out


def test_encode_then_match_equals_forward(one_thread):
    """The model's split: match_encoded(encode(a), encode(b)) == forward({a, b}), also for a batch of two
    pairs built from cached per-image encodings (stack_encoded), and with image 1 turned (rotation search)."""
    model = load_model(MatchConfig(), "cpu")
    a, b, c = _img("view_000.png"), _img("view_001.png"), _img("view_002.png")
    with torch.inference_mode():
        ea, eb, ec = model.encode(a), model.encode(b), model.encode(c)
        ref_ab = model({"image0": a, "image1": b})
        got_ab = model.match_encoded(ea, eb)
        assert got_ab["keypoints0"].shape[0] > 100  # a real overlapping pair, not an empty comparison
        # forward runs the two images' backbones as one batch of 2, encode one image at a time: equal up to
        # float rounding (a few ulp: 1 ulp of a 256 px coordinate is 3e-5 px)
        for k in ("keypoints0", "keypoints1", "confidence", "fine_std"):
            torch.testing.assert_close(got_ab[k], ref_ab[k], rtol=1e-6, atol=1e-5)
        assert torch.equal(got_ab["matches_coarse"], ref_ab["matches_coarse"])
        # a batch of two pairs from stacked per-image encodings = forward on that batch
        both = model.match_encoded(model.stack_encoded([ea, ea]), model.stack_encoded([eb, ec]))
        ref_both = model({"image0": torch.cat([a, a]), "image1": torch.cat([b, c])})
        assert set(both["batch_indexes"].tolist()) == {0, 1}
        assert torch.equal(both["matches_coarse"], ref_both["matches_coarse"])
        torch.testing.assert_close(both["keypoints1"], ref_both["keypoints1"], rtol=1e-6, atol=1e-5)
        rot = torch.rot90(b, 1, (-2, -1))
        ref_rot = model({"image0": a, "image1": rot})
        got_rot = model.match_encoded(ea, model.encode(rot))
        torch.testing.assert_close(got_rot["keypoints1"], ref_rot["keypoints1"], rtol=1e-6, atol=1e-5)


def _run(tmp_path: Path, name: str, pairs, num_threads: int = 1, **kw) -> tuple[dict, dict]:
    import json

    pairs_path = tmp_path / "pairs.txt"
    pairs_path.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    out = run_match(DEMO, pairs_path, tmp_path / name / "matches_raw.h5", MatchConfig(num_threads=num_threads, **kw),
                    progress=False)
    return _read(out, pairs), json.loads(out.with_suffix(".json").read_text())


@pytest.mark.parametrize("extra,threads", [({}, 1), ({}, 2), ({"rotation_search": True, "rotation_search_size": 160}, 1)],
                         ids=["plain", "two_pairs_side_by_side", "rotation_search"])
def test_run_match_cached_equals_per_pair(tmp_path, one_thread, extra, threads):
    """run_match through the encoding cache writes the matches of the per-pair path (cache off, one thread);
    with 2 threads the pairs run side by side, each single-threaded: the same matches again."""
    pairs = [("view_000.png", "view_001.png"), ("view_002.png", "view_000.png"), ("view_001.png", "view_002.png")]
    kw = {"resize_max": 320, **extra}
    ref, ref_info = _run(tmp_path, "per_pair", pairs, feature_cache_mb=0, **kw)
    got, info = _run(tmp_path, "cached", pairs, num_threads=threads, **kw)
    assert ref_info["encodings_computed_this_run"] is None
    # three images: each encoded once (plain), or once per distinct pixels fed to SEM (rotation search: full-size
    # and shrunk copies, and image 1's turns)
    if not extra:
        assert (info["encodings_computed_this_run"], info["encodings_reused_this_run"]) == (3, 3)
    else:
        assert info["encodings_reused_this_run"] > 0
    assert sum(len(r["scores"]) for r in ref.values()) > 300
    for p in pairs:
        assert got[p]["keypoints0"].shape == ref[p]["keypoints0"].shape, p
        for k in ("keypoints0", "keypoints1", "scores"):
            np.testing.assert_allclose(got[p][k], ref[p][k], rtol=1e-6, atol=1e-5, err_msg=f"{p} {k}")


def test_encoding_cache_lru_by_bytes():
    cache = EncodingCache(max_bytes=100)
    imgs = [torch.full((1, 4, 4), float(i)) for i in range(3)]
    keys = [cache.key("a.png", im, "cpu", False) for im in imgs]
    assert len(set(keys)) == 3  # same name, other pixels (a turn, another size): another entry
    assert cache.key("a.png", imgs[0], "cpu", True) != keys[0]  # autocast changes the features
    assert cache.key("b.png", imgs[0], "cpu", False) != keys[0]
    cache.put(keys[0], {"x": 0}, 40)
    cache.put(keys[1], {"x": 1}, 40)
    assert cache.get(keys[0]) == {"x": 0}  # now the most recent
    cache.put(keys[2], {"x": 2}, 40)  # 120 > 100: the least recently used (keys[1]) goes
    assert cache.get(keys[1]) is None and cache.get(keys[0]) == {"x": 0} and cache.get(keys[2]) == {"x": 2}
    assert cache.nbytes == 80
    cache.put(cache.key("c.png", imgs[0], "cpu", False), {"x": 3}, 101)  # larger than the budget: not kept
    assert cache.nbytes == 80 and len(cache.items) == 2


def test_pair_orders_groups_each_image():
    pairs = [("a", "b"), ("c", "d"), ("a", "c"), ("d", "b"), ("b", "a"), ("a", "d")]
    got = pair_orders(pairs)
    assert sorted(got) == sorted(pairs) and all(p in pairs for p in got)  # same pairs, same orientation
    assert [p for p in got if "a" in p] == got[:4]  # a's pairs first, together
    assert got[:4] == [("a", "b"), ("b", "a"), ("a", "c"), ("a", "d")]

"""h5 caches: hloc layout, round trips (names with '/' and spaces), either pair order, errors, interruption."""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sem_sfm import h5io
from sem_sfm.errors import SemSfmError

NAMES = ["plain.jpg", "sub dir/with space.png", "a/b/c.jpg"]


def kp(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.random((n, 2)) * [640, 480]).astype(np.float32), rng.random(n).astype(np.float32)


def test_names_to_pair_matches_hloc():
    assert h5io.names_to_pair("a/b.jpg", "c.jpg") == "a-b.jpg/c.jpg"
    assert h5io.names_to_pair("a/b.jpg", "c.jpg", separator="_") == "a-b.jpg_c.jpg"
    assert h5io.names_to_pair_old("x.jpg", "y/z.jpg") == "x.jpg_y-z.jpg"


def test_features_round_trip_in_hloc_layout(tmp_path):
    path = tmp_path / "features.h5"
    data = {n: kp(10 + i, i) for i, n in enumerate(NAMES)}
    for n, (k, s) in data.items():
        h5io.write_features(path, n, k, s, attrs={"config": {"max_kps": 10}}, image_size=(640, 480))
    for n, (k, s) in data.items():
        k2, s2 = h5io.read_features(path, n)
        assert k2.dtype == np.float32 and s2.dtype == np.float32
        np.testing.assert_array_equal(k2, k)
        np.testing.assert_array_equal(s2, s)
    assert h5io.list_features(path) == sorted(NAMES)
    assert h5io.has_features(path, NAMES[1]) and not h5io.has_features(path, "ghost.jpg")
    # exactly the layout hloc reads: f[name]["keypoints"], f[name]["scores"]
    with h5py.File(path, "r") as f:
        np.testing.assert_array_equal(f["a/b/c.jpg"]["keypoints"][()], data["a/b/c.jpg"][0])
        assert f["sub dir/with space.png"]["scores"].dtype == np.float32
        assert list(f["plain.jpg"]["image_size"][()]) == [640, 480]
        assert h5io.PARTIAL not in f
    assert h5io.read_attrs(path)["config"] == {"max_kps": 10}
    # rewriting a name replaces it
    h5io.write_features(path, "plain.jpg", *kp(3, 9))
    assert len(h5io.read_features(path, "plain.jpg")[0]) == 3


def test_features_errors(tmp_path):
    path = tmp_path / "features.h5"
    with pytest.raises(SemSfmError, match="does not exist"):
        h5io.read_features(path, "a.jpg")
    h5io.write_features(path, "a.jpg", *kp(4), attrs={"config": {"v": 1}})
    with pytest.raises(SemSfmError, match="no keypoints of image 'b.jpg'"):
        h5io.read_features(path, "b.jpg")
    with pytest.raises(SemSfmError, match="different configuration"):
        h5io.write_features(path, "b.jpg", *kp(4), attrs={"config": {"v": 2}})
    h5io.write_features(path, "b.jpg", *kp(4), attrs={"config": {"v": 1}})  # same config is fine
    with pytest.raises(ValueError):
        h5io.write_features(path, "c.jpg", np.zeros((4, 3)), np.zeros(4))
    with pytest.raises(ValueError):
        h5io.write_features(path, "c.jpg", np.zeros((4, 2)), np.zeros(5))
    bad = tmp_path / "corrupt.h5"
    bad.write_bytes(b"this is not hdf5" * 10)
    with pytest.raises(SemSfmError, match="corrupt"):
        h5io.read_features(bad, "a.jpg")
    with pytest.raises(SemSfmError, match="corrupt"):
        h5io.write_features(bad, "a.jpg", *kp(4))
    # a group missing its dataset (foreign layout) is a clear error too
    with h5py.File(path, "a") as f:
        f.create_group("weird.jpg").create_dataset("descriptors", data=np.zeros(3))
    with pytest.raises(SemSfmError, match="no dataset 'keypoints'"):
        h5io.read_features(path, "weird.jpg")


def test_matches_round_trip_and_either_order(tmp_path):
    path = tmp_path / "matches.h5"
    n0, n1 = NAMES[1], NAMES[2]
    m0 = np.array([2, -1, 0, 4, -1], np.int32)
    s0 = np.array([0.9, 0, 0.5, 0.25, 0], np.float16)
    h5io.write_matches(path, n0, n1, m0, s0, attrs={"config": {"m": 1}})
    with h5py.File(path, "r") as f:  # hloc layout: f[pair]["matches0"], ["matching_scores0"]
        g = f[h5io.names_to_pair(n0, n1)]
        assert g["matches0"].dtype == np.int32 and g["matching_scores0"].dtype == np.float16
    m, s = h5io.read_matches(path, n0, n1)
    np.testing.assert_array_equal(m, m0)
    np.testing.assert_allclose(s, s0.astype(np.float32))
    # reversed lookup inverts matches0 into image 1's indexing
    m_rev, s_rev = h5io.read_matches(path, n1, n0, num_keypoints0=6)
    np.testing.assert_array_equal(m_rev, [2, -1, 0, -1, 3, -1])
    np.testing.assert_allclose(s_rev[[0, 2, 4]], [0.5, 0.9, 0.25], atol=1e-3)
    idx, sc = h5io.read_match_indices(path, n1, n0)
    np.testing.assert_array_equal(idx, [[2, 0], [0, 2], [4, 3]])
    assert len(sc) == 3
    assert h5io.list_matches_pairs(path) == [(n0, n1)]
    assert h5io.has_matches(path, n1, n0) and not h5io.has_matches(path, n0, NAMES[0])
    with pytest.raises(SemSfmError, match="no matches for the pair"):
        h5io.read_matches(path, n0, NAMES[0])
    # writing the reversed pair replaces the old entry: one entry per pair
    h5io.write_matches(path, n1, n0, np.array([1, -1], np.int32), np.array([1.0, 0.0], np.float32))
    assert h5io.list_matches_pairs(path) == [(n1, n0)]
    np.testing.assert_array_equal(h5io.read_match_indices(path, n0, n1)[0], [[1, 0]])


def test_reads_hloc_written_files_with_legacy_keys(tmp_path):
    """Files as hloc writes them: no name attributes, int16 matches, legacy '_' separator."""
    path = tmp_path / "matches.h5"
    with h5py.File(path, "w") as f:
        g = f.create_group(h5io.names_to_pair("a/x.jpg", "b.jpg"))
        g.create_dataset("matches0", data=np.array([1, -1, 0], np.int16))
        g.create_dataset("matching_scores0", data=np.array([0.5, 0, 0.7], np.float16))
        g = f.create_group(h5io.names_to_pair_old("c_1.jpg", "b.jpg"))
        g.create_dataset("matches0", data=np.array([-1, 2], np.int16))
        g.create_dataset("matching_scores0", data=np.array([0, 0.3], np.float16))
    names = ["a/x.jpg", "b.jpg", "c_1.jpg"]
    assert h5io.list_matches_pairs(path, names) == [("a/x.jpg", "b.jpg"), ("c_1.jpg", "b.jpg")]
    np.testing.assert_array_equal(h5io.read_matches(path, "a/x.jpg", "b.jpg")[0], [1, -1, 0])
    np.testing.assert_array_equal(h5io.read_match_indices(path, "b.jpg", "c_1.jpg")[0], [[2, 1]])
    with pytest.raises(SemSfmError, match="cannot tell the image names"):
        h5io.list_matches_pairs(path)  # legacy key cannot be split without the names


def test_raw_matches_round_trip(tmp_path):
    path = tmp_path / "matches_raw.h5"
    k0, s = kp(20, 1)
    k1, _ = kp(20, 2)
    h5io.write_raw_matches(path, NAMES[0], NAMES[1], k0, k1, s, attrs={"config": {"model": "cpu"}})
    h5io.write_raw_matches(path, NAMES[2], NAMES[0], k1[:5], k0[:5], s[:5], attrs={"config": {"model": "cpu"}})
    a, b, c = h5io.read_raw_matches(path, NAMES[0], NAMES[1])
    np.testing.assert_array_equal(a, k0)
    np.testing.assert_array_equal(b, k1)
    np.testing.assert_array_equal(c, s)
    a, b, c = h5io.read_raw_matches(path, NAMES[1], NAMES[0])  # swapped
    np.testing.assert_array_equal(a, k1)
    np.testing.assert_array_equal(b, k0)
    assert sorted(h5io.list_raw_pairs(path)) == sorted([(NAMES[0], NAMES[1]), (NAMES[2], NAMES[0])])
    assert h5io.has_raw_matches(path, NAMES[0], NAMES[2])
    assert not h5io.has_raw_matches(tmp_path / "none.h5", NAMES[0], NAMES[2])
    with pytest.raises(SemSfmError, match="no matches for the pair"):
        h5io.read_raw_matches(path, NAMES[1], NAMES[2])
    with pytest.raises(ValueError):
        h5io.write_raw_matches(path, NAMES[0], NAMES[1], k0, k1[:3], s)


def test_key_collision_is_refused(tmp_path):
    path = tmp_path / "m.h5"
    h5io.write_matches(path, "a/b.jpg", "c.jpg", np.array([0]), np.array([1.0]))
    with pytest.raises(SemSfmError, match="same key"):
        h5io.write_matches(path, "a-b.jpg", "c.jpg", np.array([0]), np.array([1.0]))


def test_interrupted_write_is_invisible_and_cleaned(tmp_path):
    """A group staged but never moved into place (a killed writer) is neither listed nor read."""
    path = tmp_path / "features.h5"
    h5io.write_features(path, "a.jpg", *kp(5))
    with h5py.File(path, "a") as f:  # what an interrupted write leaves behind
        g = f.create_group(f"{h5io.PARTIAL}/deadbeef")
        g.create_dataset("keypoints", data=np.zeros((7, 2), np.float32))
    assert h5io.list_features(path) == ["a.jpg"]
    assert not h5io.has_features(path, "b.jpg")
    h5io.write_features(path, "b.jpg", *kp(6))
    with h5py.File(path, "r") as f:
        assert h5io.PARTIAL not in f
    assert h5io.list_features(path) == ["a.jpg", "b.jpg"]


def test_batched_writes_through_open_file(tmp_path):
    path = tmp_path / "features.h5"
    with h5io.open_h5(path, "a") as f:
        for i in range(5):
            h5io.write_features(f, f"im{i}.jpg", *kp(3, i))
        assert h5io.list_features(f) == [f"im{i}.jpg" for i in range(5)]
    np.testing.assert_array_equal(h5io.read_features(path, "im3.jpg")[0], kp(3, 3)[0])


_segment = st.text(alphabet="abcXYZ019 _-.()é", min_size=1, max_size=8).filter(lambda s: s not in (".", ".."))
_name = st.lists(_segment, min_size=1, max_size=3).map("/".join)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(names=st.lists(_name, min_size=2, max_size=5, unique=True), data=st.data())
def test_round_trip_any_names(tmp_path_factory, names, data):
    """Any relative names (spaces, '/', '-', '_', '.', non-ASCII) round-trip through all three files."""
    # an image cannot also be a folder of other images, and '/'->'-' collisions are refused by design
    names = [n for n in names if not any(m.startswith(n + "/") for m in names)]
    flat = [n.replace("/", "-") for n in names]
    if len(names) < 2 or len(set(flat)) < len(flat):
        return
    d = tmp_path_factory.mktemp("h5")
    feats = {}
    for i, n in enumerate(names):
        feats[n] = kp(i + 2, i)
        h5io.write_features(d / "f.h5", n, *feats[n])
    assert h5io.list_features(d / "f.h5") == sorted(names)
    for n in names:
        np.testing.assert_array_equal(h5io.read_features(d / "f.h5", n)[0], feats[n][0])
    a, b = names[0], names[1]
    m0 = np.array(data.draw(st.lists(st.integers(-1, len(feats[b][0]) - 1), min_size=len(feats[a][0]),
                                     max_size=len(feats[a][0]))), np.int32)
    h5io.write_matches(d / "m.h5", a, b, m0, np.ones(len(m0), np.float32))
    assert h5io.list_matches_pairs(d / "m.h5") == [(a, b)]
    np.testing.assert_array_equal(h5io.read_matches(d / "m.h5", a, b)[0], m0)
    idx, _ = h5io.read_match_indices(d / "m.h5", b, a)
    assert all(m0[j] == i for i, j in idx) and len(idx) == (m0 >= 0).sum()
    h5io.write_raw_matches(d / "r.h5", b, a, feats[b][0][:2], feats[a][0][:2], np.ones(2, np.float32))
    assert h5io.list_raw_pairs(d / "r.h5") == [(b, a)]
    k0, k1, _ = h5io.read_raw_matches(d / "r.h5", a, b)
    np.testing.assert_array_equal(k0, feats[a][0][:2])

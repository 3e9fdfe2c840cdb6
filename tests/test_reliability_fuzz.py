"""Fuzzing the readers of user-supplied files: pairs files, h5 caches, lock files.

Whatever the bytes, a reader returns a well-formed result or raises SemSfmError (which the CLI
prints as one line) -- never another exception. The default run checks a few hundred cases per
reader; ``-m slow`` checks thousands.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from sem_sfm import h5io
from sem_sfm.errors import SemSfmError
from sem_sfm.pairs import read_pairs
from sem_sfm.safety import lock_is_stale, read_lock

FAST = settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck))
FAST_H5 = settings(max_examples=50, deadline=None, suppress_health_check=list(HealthCheck))  # ~0.1 s each
MANY = settings(max_examples=2000, deadline=None, suppress_health_check=list(HealthCheck))

NAMES = ["a.jpg", "b.jpg", "sub/c.png", "d e.png", "é.jpg", "a", "b", "x_y", "x", "y"]
name_st = st.sampled_from(NAMES)
token_st = st.one_of(name_st, st.text(min_size=0, max_size=6), st.sampled_from(["#", "# c", "\t", " ", "\r", "\x00"]))
line_st = st.lists(token_st, min_size=0, max_size=4).map(lambda t: " ".join(t))
text_file_st = st.lists(line_st, max_size=8).map(lambda ls: "\n".join(ls).encode("utf-8", "surrogatepass"))
bytes_file_st = st.one_of(text_file_st, st.binary(max_size=200))


def _tmpfile(data: bytes, suffix: str) -> Path:
    fd, p = tempfile.mkstemp(suffix=suffix)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    return Path(p)


def check_pairs(data: bytes, known) -> None:
    p = _tmpfile(data, ".txt")
    try:
        try:
            pairs = read_pairs(p, known)
        except SemSfmError:
            return
        assert isinstance(pairs, list)
        seen = set()
        for a, b in pairs:
            assert isinstance(a, str) and isinstance(b, str) and a != b
            assert frozenset((a, b)) not in seen
            seen.add(frozenset((a, b)))
            if known is not None:
                assert a in known and b in known
    finally:
        p.unlink()


known_st = st.one_of(st.none(), st.lists(name_st, unique=True, max_size=8))


@FAST
@given(bytes_file_st, known_st)
def test_fuzz_pairs_reader(data, known):
    check_pairs(data, known)


@pytest.mark.slow
@MANY
@given(bytes_file_st, known_st)
def test_fuzz_pairs_reader_many(data, known):
    check_pairs(data, known)


# ----------------------------------------------------------------------------- h5

KEYS = ["a.jpg", "b.jpg", "sub", "sub/c.png", "a.jpg/b.jpg", "b.jpg/a.jpg", "a.jpg_b.jpg", "sub-c.png/a.jpg",
        h5io.PARTIAL, f"{h5io.PARTIAL}/x", "d e.png", "d e.png/é.jpg"]
DSETS = ["keypoints", "scores", "matches0", "matching_scores0", "keypoints0", "keypoints1", "image_size", "other"]
DTYPES = ["f4", "f8", "f2", "i4", "i8", "u1", "bool", "S4", "str", "c8"]

shape_st = st.lists(st.integers(0, 4), min_size=0, max_size=3).map(tuple)
value_st = st.one_of(st.integers(-5, 5), st.text(max_size=8), st.binary(max_size=8), st.floats(allow_nan=True),
                     st.sampled_from(NAMES))
entry_st = st.tuples(st.sampled_from(KEYS), st.sampled_from(DSETS + [None]), st.sampled_from(DTYPES), shape_st,
                     st.dictionaries(st.sampled_from(["name", "name0", "name1", "config", "x"]), value_st, max_size=3))
spec_st = st.tuples(st.lists(entry_st, max_size=8),
                    st.dictionaries(st.sampled_from(["config", "other"]), value_st, max_size=2))


def _array(dtype: str, shape, rng) -> np.ndarray:
    n = int(np.prod(shape)) if shape else 1
    if dtype == "str":
        return np.array([str(rng.integers(0, 9)) for _ in range(n)], dtype=object).reshape(shape)
    if dtype == "S4":
        return np.array([b"ab" for _ in range(n)], dtype="S4").reshape(shape)
    if dtype == "bool":
        return (rng.random(shape) > 0.5) if shape else np.bool_(True)
    vals = rng.integers(-3, 12, shape) if shape else rng.integers(-3, 12)
    return np.asarray(vals).astype(dtype)


def build_h5(path: Path, spec) -> None:
    entries, file_attrs = spec
    rng = np.random.default_rng(len(entries))
    with h5py.File(path, "w") as f:
        for k, v in file_attrs.items():
            try:
                f.attrs[k] = v
            except (TypeError, ValueError):
                pass
        for key, dset, dtype, shape, attrs in entries:
            try:
                if dset is None:
                    g = f.require_group(key)
                else:
                    g = f.require_group(key)
                    if dset in g:
                        continue
                    arr = _array(dtype, shape, rng)
                    if dtype == "str":
                        g.create_dataset(dset, data=arr, dtype=h5py.string_dtype())
                    else:
                        g.create_dataset(dset, data=arr)
                for a, v in attrs.items():
                    g.attrs[a] = v
            except (TypeError, ValueError, KeyError):  # h5py refuses this combination: skip it
                continue


def call_readers(path: Path) -> None:
    def ok(fn, *args):
        try:
            return fn(*args)
        except SemSfmError:
            return None

    ok(h5io.read_attrs, path)
    names = ok(h5io.list_features, path) or []
    for n in list(names) + NAMES[:4]:
        r = ok(h5io.read_features, path, n)
        if r is not None:
            kp, sc = r
            assert kp.ndim == 2 and kp.shape[1] == 2 and sc.shape == (len(kp),)
        ok(h5io.has_features, path, n)
    for lister, image_names in ((h5io.list_matches_pairs, None), (h5io.list_matches_pairs, NAMES),
                                (h5io.list_raw_pairs, None), (h5io.list_raw_pairs, NAMES)):
        ok(lister, path, image_names)
    for a, b in [("a.jpg", "b.jpg"), ("b.jpg", "a.jpg"), ("sub/c.png", "a.jpg"), ("d e.png", "é.jpg")]:
        r = ok(h5io.read_matches, path, a, b)
        if r is not None:
            m, s = r
            assert m.ndim == 1 and s.shape == m.shape
        r = ok(h5io.read_match_indices, path, a, b)
        if r is not None:
            assert r[0].ndim == 2 and r[0].shape[1] == 2 and len(r[1]) == len(r[0])
        r = ok(h5io.read_raw_matches, path, a, b)
        if r is not None:
            k0, k1, sc = r
            assert k0.shape == k1.shape and k0.shape[1:] == (2,) and sc.shape == (len(k0),)
        ok(h5io.has_matches, path, a, b)
        ok(h5io.has_raw_matches, path, a, b)


def check_h5(spec) -> None:
    fd, p = tempfile.mkstemp(suffix=".h5")
    os.close(fd)
    path = Path(p)
    try:
        build_h5(path, spec)
        call_readers(path)
    finally:
        path.unlink()


def check_h5_bytes(data: bytes, cut: float) -> None:
    """Random bytes, and a valid file cut short (a kill inside a flush).

    Bytes flipped inside HDF5's metadata are not fuzzed: the HDF5 library itself can loop
    forever on some of them (e.g. iterating the attributes of a corrupted object header), which
    no in-process reader can guard against; see docs/reliability.md.
    """
    path = _tmpfile(data, ".h5")
    try:
        call_readers(path)
        fd, q = tempfile.mkstemp(suffix=".h5")
        os.close(fd)
        q = Path(q)
        try:
            h5io.write_raw_matches(q, "a.jpg", "b.jpg", np.zeros((5, 2)), np.ones((5, 2)), np.ones(5), {"config": {"x": 1}})
            h5io.write_features(q, "a.jpg", np.zeros((5, 2), np.float32), np.ones(5, np.float32))
            full = q.read_bytes()
            n = int(cut * len(full))
            q.write_bytes(full[:n])
            call_readers(q)
        finally:
            q.unlink()
    finally:
        path.unlink()


@FAST_H5
@given(spec_st)
def test_fuzz_h5_readers(spec):
    check_h5(spec)


@FAST_H5
@given(st.binary(max_size=300), st.floats(0, 1))
def test_fuzz_h5_bytes(data, cut):
    check_h5_bytes(data, cut)


@pytest.mark.slow
@MANY
@given(spec_st)
def test_fuzz_h5_readers_many(spec):
    check_h5(spec)


@pytest.mark.slow
@MANY
@given(st.binary(max_size=300), st.floats(0, 1))
def test_fuzz_h5_bytes_many(data, cut):
    check_h5_bytes(data, cut)


# ----------------------------------------------------------------------------- lock files


@FAST
@given(st.one_of(st.binary(max_size=80), st.dictionaries(st.sampled_from(["pid", "host", "start_time"]), value_st)
                 .map(lambda d: __import__("json").dumps(d, default=repr).encode())))
def test_fuzz_lock_reader(data):
    p = _tmpfile(data, ".lock")
    try:
        holder = read_lock(p)
        assert isinstance(holder, dict)
        assert lock_is_stale(holder) in (True, False)
    finally:
        p.unlink()

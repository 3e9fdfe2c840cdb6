"""h5 caches in hloc's layout: keypoints (``features.h5``), matches (``matches.h5``), raw dense matches.

Layouts (all keypoints in original-image pixels, pixel-CENTRE origin: the centre of pixel
(0, 0) is (0, 0); the +0.5 shift to COLMAP's corner origin happens on database import):

``features.h5``   ``f[name]["keypoints"]`` (N, 2) float32 (x, y), ``f[name]["scores"]`` (N,)
                  float32, optional ``f[name]["image_size"]`` (2,) (width, height). ``name`` is
                  the image name; a ``/`` in it makes nested groups, as in hloc.
``matches.h5``    ``f[pair]["matches0"]`` (N0,) int32, index into image 1's keypoints for each
                  keypoint of image 0, -1 = unmatched; ``f[pair]["matching_scores0"]`` (N0,)
                  float16/float32. ``pair = names_to_pair(name0, name1)`` (``/`` inside names
                  replaced by ``-``, joined by ``/``). Readers find the pair in either order and
                  under hloc's legacy ``_`` separator.
``matches_raw.h5``  ``f[pair]["keypoints0"]`` (K, 2) float32, ``["keypoints1"]`` (K, 2) float32,
                  ``["scores"]`` (K,) float32: the dense matches of a pair before merging.

Groups written here also carry the original names as attributes (``name`` for features,
``name0`` / ``name1`` for pairs), which hloc ignores; files carry file-level attributes, in
particular ``attrs["config"]``, the JSON of the configuration that produced them.

Interruption safety: each group is written completely inside a hidden staging group
(``__partial__``) and then moved (an HDF5 link operation) to its final name, so a reader
never sees a half-written group; a staging group left by an interrupted run is removed by
the next write. A file damaged beyond that (e.g. killed inside an HDF5 flush) fails to open
with a :class:`SemSfmError` that says to delete it.

Every function takes a path, or an ``h5py.File`` already opened with :func:`open_h5` (to
write many groups without reopening the file).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import uuid
from pathlib import Path
from typing import Any, Iterator, Mapping

import h5py
import numpy as np

from .errors import SemSfmError

PARTIAL = "__partial__"  # staging group for in-progress writes; never a valid image name


def _reader(fn):
    """Readers turn any failure caused by the file's content (a corrupt or foreign file: HDF5
    errors, odd shapes or dtypes) into :class:`SemSfmError` naming the file."""
    import functools

    @functools.wraps(fn)
    def wrapper(path, *args, **kwargs):
        try:
            return fn(path, *args, **kwargs)
        except SemSfmError:
            raise
        except (OSError, RuntimeError, KeyError, ValueError, TypeError, IndexError, AttributeError) as e:
            name = path.filename if isinstance(path, h5py.File) else path
            msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise SemSfmError(f"h5 file {name} is corrupt or not in the expected layout ({msg}); "
                              "delete it to recompute") from None

    return wrapper


def names_to_pair(name0: str, name1: str, separator: str = "/") -> str:
    """hloc's key of a pair: ``name0`` and ``name1`` with ``/`` replaced by ``-``, joined by ``separator``."""
    return separator.join((name0.replace("/", "-"), name1.replace("/", "-")))


def names_to_pair_old(name0: str, name1: str) -> str:
    """hloc's legacy pair key (``_`` separator)."""
    return names_to_pair(name0, name1, separator="_")


# ----------------------------------------------------------------------------- files


@contextlib.contextmanager
def open_h5(path: str | os.PathLike, mode: str = "r") -> Iterator[h5py.File]:
    """Open an h5 file, turning a missing or corrupt file into :class:`SemSfmError`.

    ``mode``: ``"r"`` (must exist) or ``"a"`` (created if missing, parent folders too).
    """
    path = Path(path)
    if mode == "r" and not path.is_file():
        raise SemSfmError(f"h5 file {path} does not exist")
    if mode != "r":
        path.parent.mkdir(parents=True, exist_ok=True)
    try:
        f = h5py.File(str(path), mode)
    except OSError as e:
        raise SemSfmError(
            f"cannot open h5 file {path}: not an HDF5 file or corrupt ({e}); delete it to recompute"
        ) from None
    try:
        yield f
    finally:
        f.close()


@contextlib.contextmanager
def _use(target, mode: str) -> Iterator[h5py.File]:
    if isinstance(target, h5py.File):
        if mode != "r" and target.mode == "r":
            raise ValueError(f"h5 file {target.filename} is open read-only")
        yield target
    else:
        with open_h5(target, mode) as f:
            yield f


def _fname(f: h5py.File) -> str:
    return str(f.filename)


def _attr_value(v: Any) -> Any:
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        from .config import to_json

        return to_json(v)
    if isinstance(v, (dict, list, tuple)):
        return json.dumps(v, sort_keys=True)
    if isinstance(v, Path):
        return str(v)
    return v


def _set_file_attrs(f: h5py.File, attrs: Mapping[str, Any] | None) -> None:
    """Set file-level attributes; a different ``config`` than the one recorded is refused."""
    if not attrs:
        return
    values = {k: _attr_value(v) for k, v in attrs.items()}
    if "config" in values and "config" in f.attrs:
        old = f.attrs["config"]
        old = old.decode() if isinstance(old, bytes) else old
        if old != values["config"]:
            raise SemSfmError(
                f"h5 file {_fname(f)} was written with a different configuration; "
                "delete it (or write to another file) to recompute"
            )
    for k, v in values.items():
        # written only when new or changed: h5py replaces an attribute by delete + re-create, and an interrupt
        # (Ctrl-C) between the two left a file of finished pairs without its config (seen once in the Ray
        # Ctrl-C test); rewriting the same value before every pair opened that window every time
        if k in f.attrs:
            cur = f.attrs[k]
            cur = cur.decode() if isinstance(cur, bytes) else cur
            if isinstance(cur, str) and isinstance(v, str) and cur == v:
                continue
        f.attrs[k] = v


@_reader
def read_attrs(path) -> dict[str, Any]:
    """File-level attributes; JSON strings (such as ``config``) are decoded."""
    with _use(path, "r") as f:
        out = {}
        for k, v in f.attrs.items():
            if isinstance(v, bytes):
                v = v.decode()
            if isinstance(v, str):
                try:
                    v = json.loads(v)
                except ValueError:
                    pass
            out[k] = v
        return out


def _clean_partial(f: h5py.File) -> None:
    if PARTIAL in f:
        del f[PARTIAL]


def _write_group(
    f: h5py.File,
    key: str,
    datasets: Mapping[str, np.ndarray],
    group_attrs: Mapping[str, Any],
    remove: tuple[str, ...] = (),
) -> None:
    """Stage ``datasets`` in a hidden group, then move it to ``key`` (replacing it and ``remove``)."""
    _clean_partial(f)
    tmp = f"{PARTIAL}/{uuid.uuid4().hex}"
    g = f.create_group(tmp)
    for k, v in datasets.items():
        g.create_dataset(k, data=v)
    for k, v in group_attrs.items():
        g.attrs[k] = v
    for k in (key, *remove):
        if k in f:
            del f[k]
    if "/" in key:
        f.require_group(key.rsplit("/", 1)[0])
    f.move(tmp, key)
    _clean_partial(f)
    f.flush()


def _group(f: h5py.File, key: str, what: str) -> h5py.Group:
    g = f.get(key)
    if not isinstance(g, h5py.Group):
        raise SemSfmError(f"h5 file {_fname(f)} has no {what}")
    return g


def _dataset(g: h5py.Group, name: str, f: h5py.File, what: str) -> np.ndarray:
    d = g.get(name)
    if not isinstance(d, h5py.Dataset):
        raise SemSfmError(f"h5 file {_fname(f)}: {what} has no dataset {name!r} (corrupt or foreign layout)")
    return d[()]


def _check_points(x: np.ndarray, what: str) -> np.ndarray:
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != 2:
        raise ValueError(f"{what} must have shape (N, 2), got {x.shape}")
    x = x.astype(np.float32, copy=False)
    if not np.isfinite(x).all():
        raise ValueError(f"{what} holds non-finite values")
    return x


def _check_vector(x: np.ndarray, n: int, what: str, dtype=np.float32) -> np.ndarray:
    x = np.asarray(x)
    if x.shape != (n,):
        raise ValueError(f"{what} must have shape ({n},), got {x.shape}")
    return x.astype(dtype, copy=False)


def _stored_name(g: h5py.Group, attr: str, default: str) -> str:
    v = g.attrs.get(attr, default)
    return v.decode() if isinstance(v, bytes) else str(v)


# ----------------------------------------------------------------------------- features


def write_features(
    path,
    name: str,
    keypoints: np.ndarray,
    scores: np.ndarray,
    attrs: Mapping[str, Any] | None = None,
    image_size: tuple[int, int] | None = None,
) -> None:
    """Write ``keypoints (N, 2)`` float32 (pixel centres) and ``scores (N,)`` of image ``name``.

    ``attrs`` are file-level attributes (e.g. ``{"config": conf}``; dataclasses and dicts are
    stored as JSON). ``image_size`` = (width, height) of the original image, stored as hloc does.
    An existing entry for ``name`` is replaced.
    """
    if not name or name.startswith("/") or name.split("/")[0] == PARTIAL:
        raise ValueError(f"invalid image name {name!r}")
    kp = _check_points(keypoints, "keypoints")
    sc = _check_vector(scores, len(kp), "scores")
    data = {"keypoints": kp, "scores": sc}
    if image_size is not None:
        data["image_size"] = np.asarray(image_size, dtype=np.int64).reshape(2)
    with _use(path, "a") as f:
        _set_file_attrs(f, attrs)
        _write_group(f, name, data, {"name": name})


@_reader
def has_features(path, name: str) -> bool:
    """Whether ``features.h5`` holds complete keypoints of ``name`` (False if the file is missing)."""
    if not isinstance(path, h5py.File) and not Path(path).is_file():
        return False
    with _use(path, "r") as f:
        g = f.get(name)
        return isinstance(g, h5py.Group) and isinstance(g.get("keypoints"), h5py.Dataset)


@_reader
def read_features(path, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``(keypoints (N, 2) float32, scores (N,) float32)`` of image ``name``.

    Files without ``scores`` (some hloc dense outputs) give scores of 1.
    """
    with _use(path, "r") as f:
        g = _group(f, name, f"keypoints of image {name!r}")
        kp = np.asarray(_dataset(g, "keypoints", f, f"image {name!r}"), dtype=np.float32)
        if kp.ndim != 2 or kp.shape[1] != 2:
            raise SemSfmError(f"h5 file {_fname(f)}: keypoints of {name!r} have shape {kp.shape}, expected (N, 2)")
        if "scores" in g:
            sc = np.asarray(g["scores"][()], dtype=np.float32).reshape(-1)
            if len(sc) != len(kp):
                raise SemSfmError(f"h5 file {_fname(f)}: {name!r} has {len(kp)} keypoints but {len(sc)} scores")
        else:
            sc = np.ones(len(kp), np.float32)
        return kp, sc


@_reader
def list_features(path) -> list[str]:
    """Sorted image names that have keypoints in ``features.h5`` (the ``name`` attribute, else the key)."""
    with _use(path, "r") as f:
        names = []

        def visit(key, obj):
            if isinstance(obj, h5py.Group) and isinstance(obj.get("keypoints"), h5py.Dataset):
                if key.split("/")[0] != PARTIAL:
                    names.append(_stored_name(obj, "name", key))

        f.visititems(visit)
        return sorted(set(names))


# ----------------------------------------------------------------------------- matches


def find_pair(f: h5py.File, name0: str, name1: str) -> tuple[str, bool] | None:
    """``(key, reversed)`` of the pair in an open file, trying both orders and hloc's legacy key."""
    for key, rev in (
        (names_to_pair(name0, name1), False),
        (names_to_pair(name1, name0), True),
        (names_to_pair_old(name0, name1), False),
        (names_to_pair_old(name1, name0), True),
    ):
        g = f.get(key)
        if isinstance(g, h5py.Group) and len(g.keys()) and all(isinstance(g[k], h5py.Dataset) for k in g):
            return key, rev
    return None


def _pair_keys(name0: str, name1: str) -> tuple[str, ...]:
    return (
        names_to_pair(name1, name0),
        names_to_pair_old(name0, name1),
        names_to_pair_old(name1, name0),
    )


def _check_collision(f: h5py.File, key: str, name0: str, name1: str) -> None:
    g = f.get(key)
    if isinstance(g, h5py.Group) and "name0" in g.attrs:
        old = (_stored_name(g, "name0", ""), _stored_name(g, "name1", ""))
        if old != (name0, name1):
            raise SemSfmError(
                f"h5 file {_fname(f)}: pair {name0!r} {name1!r} has the same key {key!r} as {old[0]!r} {old[1]!r} "
                "(names that differ only by '/' vs '-' cannot share one file)"
            )


def write_matches(
    path,
    name0: str,
    name1: str,
    matches0: np.ndarray,
    scores0: np.ndarray,
    attrs: Mapping[str, Any] | None = None,
) -> None:
    """Write ``matches0 (N0,)`` int32 (-1 = none) and ``scores0 (N0,)`` (float16 kept, else float32).

    Replaces the pair if present in either order. ``attrs`` are file-level attributes.
    """
    if name0 == name1:
        raise ValueError(f"pair of image {name0!r} with itself")
    m = np.asarray(matches0)
    if m.ndim != 1:
        raise ValueError(f"matches0 must have shape (N0,), got {m.shape}")
    if m.size and (not np.issubdtype(m.dtype, np.integer) or m.min() < -1):
        raise ValueError("matches0 must hold integer indices >= -1")
    m = m.astype(np.int32, copy=False)
    s = np.asarray(scores0)
    dtype = np.float16 if s.dtype == np.float16 else np.float32
    s = _check_vector(s, len(m), "scores0", dtype)
    key = names_to_pair(name0, name1)
    with _use(path, "a") as f:
        _set_file_attrs(f, attrs)
        _check_collision(f, key, name0, name1)
        _write_group(
            f, key, {"matches0": m, "matching_scores0": s}, {"name0": name0, "name1": name1}, _pair_keys(name0, name1)
        )


@_reader
def has_matches(path, name0: str, name1: str) -> bool:
    """Whether the pair (either order) is in ``matches.h5`` (False if the file is missing)."""
    if not isinstance(path, h5py.File) and not Path(path).is_file():
        return False
    with _use(path, "r") as f:
        return find_pair(f, name0, name1) is not None


def _read_pair_group(f: h5py.File, name0: str, name1: str) -> tuple[h5py.Group, bool]:
    found = find_pair(f, name0, name1)
    if found is None:
        raise SemSfmError(f"h5 file {_fname(f)} has no matches for the pair {name0!r} {name1!r}")
    return f[found[0]], found[1]


@_reader
def read_matches(
    path, name0: str, name1: str, num_keypoints0: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """``(matches0 (N0,) int32, scores0 (N0,) float32)`` with ``matches0[i]`` the keypoint of
    ``name1`` matched to keypoint ``i`` of ``name0`` (-1 = none), whichever order was stored.

    If the pair was stored reversed, the array is inverted; its length is then
    ``num_keypoints0`` if given, else one past the largest matched index (trailing unmatched
    keypoints are cut). Prefer :func:`read_match_indices` when the length does not matter.
    """
    with _use(path, "r") as f:
        g, rev = _read_pair_group(f, name0, name1)
        what = f"pair {name0!r} {name1!r}"
        m = np.asarray(_dataset(g, "matches0", f, what)).astype(np.int32).reshape(-1)
        s = np.asarray(_dataset(g, "matching_scores0", f, what)).astype(np.float32).reshape(-1)
        if len(s) != len(m):
            raise SemSfmError(f"h5 file {_fname(f)}: {what} has {len(m)} matches0 but {len(s)} scores")
    if not rev:
        return m, s
    idx1 = np.flatnonzero(m >= 0)
    idx0 = m[idx1]
    n0 = int(num_keypoints0) if num_keypoints0 is not None else (int(idx0.max()) + 1 if len(idx0) else 0)
    if len(idx0) and idx0.max() >= n0:
        raise SemSfmError(f"matches of {name0!r} {name1!r} index keypoint {idx0.max()} of {name0!r} (has {n0})")
    out_m = np.full(n0, -1, np.int32)
    out_s = np.zeros(n0, np.float32)
    out_m[idx0] = idx1
    out_s[idx0] = s[idx1]
    return out_m, out_s


@_reader
def read_match_indices(path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray]:
    """``(matches (M, 2) int64 [index in name0, index in name1], scores (M,) float32)``, either stored order."""
    with _use(path, "r") as f:
        g, rev = _read_pair_group(f, name0, name1)
        what = f"pair {name0!r} {name1!r}"
        m = np.asarray(_dataset(g, "matches0", f, what)).astype(np.int64).reshape(-1)
        s = np.asarray(_dataset(g, "matching_scores0", f, what)).astype(np.float32).reshape(-1)
    if len(s) != len(m):
        raise SemSfmError(f"h5 file {path}: {what} has {len(m)} matches0 but {len(s)} scores")
    idx = np.flatnonzero(m >= 0)
    pairs = np.stack([idx, m[idx]], -1).reshape(-1, 2)
    if rev:
        pairs = pairs[:, ::-1].copy()
    return pairs, s[idx]


def _list_pair_groups(f: h5py.File, required: str) -> list[tuple[str, h5py.Group]]:
    out = []

    def visit(key, obj):
        if key.split("/")[0] == PARTIAL:
            return
        if isinstance(obj, h5py.Group) and isinstance(obj.get(required), h5py.Dataset):
            out.append((key, obj))

    f.visititems(visit)
    return out


def _resolve_key(key: str, by_flat: dict[str, str] | None) -> tuple[str, str] | None:
    """Image names of an hloc pair key without name attributes, using known names."""
    if "/" in key:
        a, b = key.split("/", 1)
        if by_flat is None:
            return a, b
        if a in by_flat and b in by_flat:
            return by_flat[a], by_flat[b]
        return None
    if by_flat is None:
        return None
    cands = [(key[:i], key[i + 1 :]) for i, c in enumerate(key) if c == "_"]
    cands = [(by_flat[a], by_flat[b]) for a, b in cands if a in by_flat and b in by_flat]
    return cands[0] if len(cands) == 1 else None


def _list_pairs(path, image_names, dataset: str) -> list[tuple[str, str]]:
    """Pairs ``(name0, name1)`` of the pair groups holding ``dataset``, sorted by key (see
    :func:`list_matches_pairs`)."""
    by_flat = None if image_names is None else {n.replace("/", "-"): n for n in image_names}
    with _use(path, "r") as f:
        out = []
        for key, g in sorted(_list_pair_groups(f, dataset), key=lambda x: x[0]):
            if "name0" in g.attrs and "name1" in g.attrs:
                out.append((_stored_name(g, "name0", ""), _stored_name(g, "name1", "")))
                continue
            names = _resolve_key(key, by_flat)
            if names is None:
                raise SemSfmError(f"h5 file {_fname(f)}: cannot tell the image names of pair key {key!r}")
            out.append(names)
        return out


@_reader
def list_matches_pairs(path, image_names=None) -> list[tuple[str, str]]:
    """Pairs ``(name0, name1)`` in ``matches.h5``, in stored orientation, sorted by key.

    Names come from the group attributes written by :func:`write_matches`; for files written
    by hloc they are recovered from the key with ``image_names`` (needed to undo ``/`` -> ``-``
    and the legacy ``_`` separator); a key that cannot be resolved raises :class:`SemSfmError`.
    """
    return _list_pairs(path, image_names, "matches0")


# ----------------------------------------------------------------------------- raw dense matches


def write_raw_matches(
    path,
    name0: str,
    name1: str,
    keypoints0: np.ndarray,
    keypoints1: np.ndarray,
    scores: np.ndarray,
    attrs: Mapping[str, Any] | None = None,
    turn: int = 0,
) -> None:
    """Write the dense matches of a pair: ``keypoints0 (K, 2)``, ``keypoints1 (K, 2)`` float32
    (pixel centres, original images), ``scores (K,)`` float32. Replaces the pair in either order.

    ``turn``: the quarter turns (counter-clockwise, :func:`sem_sfm.match.rotate_image`) image 1 was given when
    the pair was matched (the points are still in image 1's own frame), stored as the group's ``turn`` attribute
    when not 0 (:func:`read_raw_turn`)."""
    if name0 == name1:
        raise ValueError(f"pair of image {name0!r} with itself")
    k0 = _check_points(keypoints0, "keypoints0")
    k1 = _check_points(keypoints1, "keypoints1")
    if len(k0) != len(k1):
        raise ValueError(f"keypoints0 and keypoints1 differ in length: {len(k0)} vs {len(k1)}")
    sc = _check_vector(scores, len(k0), "scores")
    key = names_to_pair(name0, name1)
    with _use(path, "a") as f:
        _set_file_attrs(f, attrs)
        _check_collision(f, key, name0, name1)
        _write_group(
            f,
            key,
            {"keypoints0": k0, "keypoints1": k1, "scores": sc},
            {"name0": name0, "name1": name1, **({"turn": int(turn) % 4} if int(turn) % 4 else {})},
            _pair_keys(name0, name1),
        )


@_reader
def read_raw_turn(path, name0: str, name1: str) -> int:
    """The quarter turns of ``name1`` relative to ``name0`` the pair was matched with (:func:`write_raw_matches`'
    ``turn``; 0 when none was stored), whichever order was stored."""
    with _use(path, "r") as f:
        g, rev = _read_pair_group(f, name0, name1)
        turn = int(g.attrs.get("turn", 0)) % 4
    return (-turn) % 4 if rev else turn


@_reader
def has_raw_matches(path, name0: str, name1: str) -> bool:
    """Whether the pair (either order) is complete in ``matches_raw.h5`` (False if the file is missing)."""
    return has_matches(path, name0, name1)


@_reader
def read_raw_matches(path, name0: str, name1: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(kp0 (K, 2), kp1 (K, 2), scores (K,))`` float32 with ``kp0`` in ``name0``, whichever order was stored."""
    with _use(path, "r") as f:
        g, rev = _read_pair_group(f, name0, name1)
        what = f"pair {name0!r} {name1!r}"
        k0 = np.asarray(_dataset(g, "keypoints0", f, what), np.float32).reshape(-1, 2)
        k1 = np.asarray(_dataset(g, "keypoints1", f, what), np.float32).reshape(-1, 2)
        sc = np.asarray(_dataset(g, "scores", f, what), np.float32).reshape(-1)
        if not (len(k0) == len(k1) == len(sc)):
            raise SemSfmError(f"h5 file {_fname(f)}: {what} has inconsistent lengths {len(k0)}, {len(k1)}, {len(sc)}")
    return (k1, k0, sc) if rev else (k0, k1, sc)


@_reader
def count_raw_matches(path, name0: str, name1: str) -> int:
    """``K``, the number of dense matches of the pair (either order) in ``matches_raw.h5``, without reading them."""
    with _use(path, "r") as f:
        g, _ = _read_pair_group(f, name0, name1)
        d = g.get("scores")
        if not isinstance(d, h5py.Dataset):
            raise SemSfmError(f"h5 file {_fname(f)}: pair {name0!r} {name1!r} has no dataset 'scores' "
                              "(corrupt or foreign layout)")
        return int(np.prod(d.shape))


@_reader
def list_raw_pairs(path, image_names=None) -> list[tuple[str, str]]:
    """Pairs ``(name0, name1)`` in ``matches_raw.h5`` in stored orientation, sorted by key."""
    return _list_pairs(path, image_names, "keypoints0")

"""The streamed tracks merge (sem_sfm.tracks, issue 18) gives exactly what the all-in-memory merge gave.

The expected digests below were computed by the merge as it was before it streamed (commit
e7382b7: every pair's matches read into one dict, Python lists over all matches and keypoints in
the union-find), on the synthetic scene of ``pipelines/bench_tracks_memory.py`` (16 images along a
path, 6 retrieval neighbours each, SEM-like matches), for the default configuration through
``run_tracks`` (the files it writes) and for the other presets and modes through ``merge_matches``.
The streamed merge must reproduce them bit for bit: keypoints, keypoint scores, matches and match
scores. The input's own digest is checked first, so that a change of the scene generator is told
apart from a change of the merge.
"""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "pipelines"))

from bench_tracks_memory import write_scene  # noqa: E402

from sem_sfm import h5io, tracks  # noqa: E402
from sem_sfm.tracks import TracksConfig  # noqa: E402

RAW_DIGEST = "06545e7ad287691dedf1461f0aed32767687f87c7bcd6ca5d2e653053d536a2e"
EXPECTED_FILES = "34d81bdd570ed917a5007bc3570270fa4b35a67581a9c1f12d9e41f442e364a0"  # = EXPECTED["default"]
EXPECTED = {  # config: (digest, merge statistics)
    "default": (
        "34d81bdd570ed917a5007bc3570270fa4b35a67581a9c1f12d9e41f442e364a0",
        {"images": 16, "pairs": 54, "raw_matches": 110745,
         "cells": 139546, "matches_one_to_one": 110745, "keypoints_dropped_by_cap": 0,
         "keypoints_reassigned": 0, "matches_dropped_inconsistent": 1612, "keypoints_fused": 6088,
         "matches": 109133, "keypoints": 132454},
    ),
    "cells": (
        "bd291525146eb3fc99235b0377117bc27dc8fc662eb8a7c52065714777303813",
        {"images": 16, "pairs": 54, "raw_matches": 110745,
         "cells": 136169, "matches_one_to_one": 110482, "keypoints_dropped_by_cap": 0,
         "keypoints_reassigned": 0, "matches_dropped_inconsistent": 9228, "keypoints_fused": 0,
         "matches": 101254, "keypoints": 130369},
    ),
    "capped": (
        "b238d3d857adc0d6948c4c4efc5e86f7be31066dfd32f3dcbbea9516070ac9b3",
        {"images": 16, "pairs": 54, "raw_matches": 110745,
         "cells": 139546, "matches_one_to_one": 110745, "keypoints_dropped_by_cap": 77111,
         "keypoints_reassigned": 35326, "matches_dropped_inconsistent": 9895, "keypoints_fused": 4899,
         "matches": 59455, "keypoints": 54474},
    ),
    "best": (
        "4ac1147f0181113772e8da6d127a3ccc78f1e4c2159999bf6594f609e413a8fb",
        {"images": 16, "pairs": 54, "raw_matches": 110745,
         "cells": 139546, "matches_one_to_one": 110745, "keypoints_dropped_by_cap": 0,
         "keypoints_reassigned": 0, "matches_dropped_inconsistent": 1615, "keypoints_fused": 6083,
         "matches": 109130, "keypoints": 132458},
    ),
    "no_fusion": (
        "041a2af0d433db194df964be9b4b51f77d82ce18b124beb37293a10336ef1375",
        {"images": 16, "pairs": 54, "raw_matches": 110745,
         "cells": 139546, "matches_one_to_one": 110745, "keypoints_dropped_by_cap": 0,
         "keypoints_reassigned": 0, "matches_dropped_inconsistent": 6395, "keypoints_fused": 0,
         "matches": 104350, "keypoints": 135366},
    ),
    "inconsistent": (
        "26d8ac369438b0a2b77f55b31d59c383a885e3e84d01be575af6ba7d1519fe60",
        {"images": 16, "pairs": 54, "raw_matches": 110745,
         "cells": 139546, "matches_one_to_one": 110745, "keypoints_dropped_by_cap": 0,
         "keypoints_reassigned": 0, "matches_dropped_inconsistent": 0, "keypoints_fused": 0,
         "matches": 110745, "keypoints": 139546},
    ),
    "score_priority": (
        "1d0ee17756f94522014abe6bc1b9795c00b2644aadd7af0fe429ea7539deaf8b",
        {"images": 16, "pairs": 54, "raw_matches": 110745,
         "cells": 122207, "matches_one_to_one": 92002, "keypoints_dropped_by_cap": 0,
         "keypoints_reassigned": 0, "matches_dropped_inconsistent": 414, "keypoints_fused": 3915,
         "matches": 91588, "keypoints": 118056},
    ),
}

CONFIGS = {
    "default": {},
    "cells": {"method": "cells", "fuse_radius": 0.0},
    "capped": {"max_keypoints": 4000},
    "best": {"position": "best"},
    "no_fusion": {"fuse_radius": 0.0},
    "inconsistent": {"consistent": False},
    "score_priority": {"track_priority": "score", "min_score": 0.4},
}


def _digest(keypoints, scores, matches, match_scores) -> str:
    h = hashlib.sha256()
    for n in sorted(keypoints):
        h.update(n.encode())
        h.update(np.ascontiguousarray(keypoints[n], np.float32).tobytes())
        h.update(np.ascontiguousarray(scores[n], np.float32).tobytes())
    for p in sorted(matches):
        m = np.asarray(matches[p], np.int64).reshape(-1, 2)
        o = np.argsort(m[:, 0], kind="stable")
        h.update("|".join(p).encode())
        h.update(np.ascontiguousarray(m[o]).tobytes())
        h.update(np.ascontiguousarray(np.asarray(match_scores[p], np.float32)[o]).tobytes())
    return h.hexdigest()


def _raw_digest(raw) -> str:
    h = hashlib.sha256()
    for p in sorted(raw):
        h.update("|".join(p).encode())
        for a in raw[p]:
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("stream") / "matches_raw.h5"
    write_scene(path, 16, 6, 40.0, seed=0)
    raw = {p: h5io.read_raw_matches(path, *p) for p in h5io.list_raw_pairs(path)}
    assert _raw_digest(raw) == RAW_DIGEST, "the synthetic scene changed: recompute the expected digests"
    return path, raw


def test_run_tracks_files_equal_the_in_memory_merge(scene, tmp_path):
    """run_tracks streams the pairs from matches_raw.h5: the files it writes are those of before."""
    path, _ = scene
    out = tracks.run_tracks(path, tmp_path / "out", TracksConfig())
    names = h5io.list_features(out / "features.h5")
    kp, sc = {}, {}
    for n in names:
        kp[n], sc[n] = h5io.read_features(out / "features.h5", n)
    m, ms = {}, {}
    for p in h5io.list_matches_pairs(out / "matches.h5"):
        m[p], ms[p] = h5io.read_match_indices(out / "matches.h5", *p)
    assert _digest(kp, sc, m, ms) == EXPECTED_FILES


@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_merge_matches_equals_the_merge_before_streaming(scene, name):
    _, raw = scene
    res = tracks.merge_matches(raw, TracksConfig(**CONFIGS[name]))
    assert all(m.dtype == np.int64 for m in res.matches.values())
    digest, stats = EXPECTED[name]
    assert res.stats == stats
    assert _digest(res.keypoints, res.scores, res.matches, res.match_scores) == digest


def test_track_statistics_components():
    """Components by hooking and pointer jumping: a chain whose smallest node comes last, a
    conflicting track and unmatched keypoints."""
    # image a: 4 keypoints, b: 3, c: 2; chain a3-b2-c1-b0-a0 (length 5, two of a and two of b)
    matches = {("a", "b"): np.array([[3, 2], [0, 0]]), ("b", "c"): np.array([[2, 1], [0, 1]]),
               ("a", "c"): np.array([[1, 0]])}
    st = tracks.track_statistics({"a": 4, "b": 3, "c": 2}, matches)
    assert st["tracks"] == 2 and st["histogram"] == {2: 1, 5: 1} and st["conflicting"] == 1
    assert st["labels"]["a"].tolist() == [0, 1, -1, 0] and st["labels"]["c"].tolist() == [1, 0]
    assert "labels" not in tracks.track_statistics({"a": 4, "b": 3, "c": 2}, matches, labels=False)

"""SEM + SIFT in one reconstruction (``--features sem+sift``): SEM's dense matches snapped to SIFT keypoints.

SIFT keypoints and their (unverified) matches come from COLMAP's SIFT extraction and matching of the
SIFT baseline (:func:`sem_sfm.sift.run_sift` with ``features_only``: the very features the baseline maps).
SEM's dense matches (``matches_raw.h5``) are combined with them, per pair:

1. **Snap.** A SEM match whose two endpoints each have a SIFT keypoint of their image within
   ``snap_radius`` pixels (the nearest ones), displaced alike from the two ends (within ``snap_tolerance``
   pixels: the match carries the one keypoint onto the other), becomes a match between those two SIFT
   keypoints. Keypoints then keep SIFT's sub-pixel positions. SIFT often puts two keypoints at one place (two
   orientations): they count as one location, the first of them (``location_eps``).
2. **Merge the rest.** The other SEM matches make new keypoints through the merge of
   :mod:`sem_sfm.tracks` (:func:`sem_sfm.tracks.merge_matches`: cluster and vote, one-to-one,
   consistent tracks), appended after the image's SIFT keypoints.
3. **Union.** The pair's SIFT matches, its snapped SEM matches and its merged SEM matches are joined;
   a match found by both sources is kept once (and counts for both), and the union is made
   one-to-one greedily: matches found by both sources first, then those of ``prefer``, then by score.

Why both endpoints: snapping only one end of a match moves that end by up to the radius while the
other stays, which adds that much error; a match whose two ends both lie next to SIFT keypoints is,
when the two keypoints are the same physical point, as precise as SIFT. Measured on rendered val
pairs (``pipelines/choose_snap_radius.py``, the comment of :class:`HybridConfig`).

Outputs (``output_path``), in hloc's layout like :mod:`sem_sfm.tracks`, so that
:func:`sem_sfm.database.import_features` and :mod:`sem_sfm.mapping` use them unchanged:
``features.h5`` (per image: SIFT keypoints first, in COLMAP's order, then SEM's new ones; pixel-centre
origin), ``matches.h5`` (one-to-one), ``sources.h5`` (per pair: the matches and a bit mask of their
sources, :data:`SEM` | :data:`SIFT`) and ``hybrid.json`` (configuration, cache key, statistics).
:func:`model_track_sources` then counts the tracks of a model that mix the two sources.

Command line: ``sem-sfm reconstruct IMAGES OUT --features sem+sift [--with-sift]`` (the whole pipeline),
``sem-sfm compare`` (three columns) and ``sem-sfm match --database_path DB --features sem+sift``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import sqlite3
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .config import Presets, atomic_write_text, config_hash, to_dict
from .errors import SemSfmError
from .tracks import TracksConfig, _one_to_one, _source_signature, merge_matches, track_statistics, write_track_files

logger = logging.getLogger(__name__)

#: the feature modes of ``--features``: SEM's matches (today's pipeline) or the hybrid of this module
FEATURE_MODES = ("sem", "sem+sift")
#: source bits of a match in ``sources.h5``
SEM, SIFT = 1, 2
#: one sentence on what the hybrid is (reports and stage tables)
DESCRIPTION = ("SEM+SIFT is one reconstruction from COLMAP's SIFT keypoints and matches together with SEM's dense "
               "matches, each SEM match moved onto the SIFT keypoints at its two ends when both lie within "
               "{radius:g} px and agree with the match to {tolerance:g} px{unit} (the other SEM matches make keypoints "
               "of their own), verified and mapped once as one set of one-to-one matches.")


@dataclass(frozen=True)
class HybridConfig:
    """How SEM's dense matches and COLMAP's SIFT features are combined (:mod:`sem_sfm.hybrid`)."""

    # pixels (original image): a SEM match is snapped when each of its ends has a SIFT keypoint this close ...
    snap_radius: float = 4.0
    # pixels: ... and the two SIFT keypoints are displaced from the match's ends alike, within this
    # (|(s1 - kp1) - (s0 - kp0)|, the match carries one keypoint onto the other). Both chosen on 24 rendered val
    # pairs (seeds 0-23 of the val split, 640x480, the shipped weights; pipelines/choose_snap_radius.py) as the
    # setting whose snapped matches are at least as close to the truth (median, shares within 0.5 and 1 px) with
    # the most SEM matches within 1 px after snapping (ties: smaller radius): 16.5 % of SEM's matches snap, their
    # median error drops from 0.55 to 0.42 px. Without the tolerance only radii up to 0.5 px pass (0.2 % snapped;
    # at 2 px the snapped matches' share within 1 px falls from 65.3 to 60.8 %, at 4 px the median rises from
    # 0.70 to 2.42 px: nearby but different points); snapping each end alone fails at every radius (0.5 px:
    # median 0.71 -> 0.82 px)
    snap_tolerance: float = 1.0
    # radius and tolerance are pixels of the image SEM matched: multiplied per image by its downscale factor
    # (original / resized longest side, MatchConfig.resize_max), as SEM's errors in original pixels grow with it.
    # On 16 val pairs rendered at 1280x960 (SEM at 640: factor 2; same script, --width 1280): unscaled (4 px, 1 px)
    # snaps 7.3 % of SEM's matches (median error 0.75 -> 0.37 px) and leaves 36.6 % of all within 1 px; scaled
    # (8 px, 2 px) snaps 23.7 % (1.02 -> 0.50 px) and leaves 40.2 % within 1 px
    scale_with_matcher: bool = True
    # snap a match only when both ends snap ("both"); "each" (one end may snap alone) is measured by
    # pipelines/choose_snap_radius.py but not offered: its one-sided snaps add up to the radius of error
    snap: str = "both"
    location_eps: float = 0.01  # pixels: SIFT keypoints closer than this are one location (two orientations)
    prefer: str = "sem"  # a conflict between a SEM and a SIFT match on one keypoint: which one is kept (sem | sift)
    sift_score: float = 0.5  # score given to SIFT matches (no confidence in COLMAP's database; SEM's are 0-1)


PRESETS = Presets(
    HybridConfig,
    {
        "default": {},
        "sift_first": {"prefer": "sift"},  # SIFT's match wins a conflict
    },
)


def _check(conf: HybridConfig) -> None:
    if conf.snap != "both":
        raise SemSfmError(f"hybrid: unknown snap rule {conf.snap!r} (both)")
    if conf.prefer not in ("sem", "sift"):
        raise SemSfmError(f"hybrid: prefer must be 'sem' or 'sift', got {conf.prefer!r}")
    if conf.snap_tolerance < 0:
        raise SemSfmError(f"hybrid: snap_tolerance must be >= 0, got {conf.snap_tolerance}")
    if conf.snap_radius < 0:
        raise SemSfmError(f"hybrid: snap_radius must be >= 0, got {conf.snap_radius}")


@dataclass
class HybridResult:
    """Output of :func:`combine`: per image keypoints (SIFT's first: ``num_sift[name]`` of them), per pair
    one-to-one matches ``(M, 2)``, their scores and source bits (:data:`SEM` | :data:`SIFT`)."""

    keypoints: dict[str, np.ndarray] = field(default_factory=dict)
    scores: dict[str, np.ndarray] = field(default_factory=dict)
    num_sift: dict[str, int] = field(default_factory=dict)
    matches: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    match_scores: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    sources: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def sift_locations(keypoints: np.ndarray, eps: float) -> np.ndarray:
    """``(N,)`` index of the first keypoint at the same location (within ``eps`` pixels, on an ``eps`` grid)
    for every keypoint: SIFT's second orientation of a location maps to its first."""
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    if len(kp) == 0:
        return np.zeros(0, np.int64)
    q = np.floor(kp / max(eps, 1e-9) + 0.5).astype(np.int64)
    _, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
    return first[inv.reshape(-1)].astype(np.int64)


def snap_endpoints(points: np.ndarray, keypoints: np.ndarray, radius: float, canon: np.ndarray | None = None,
                   tree=None) -> np.ndarray:
    """``(K,)`` index of the SIFT keypoint nearest to each point if it is within ``radius`` pixels, else -1
    (indices are those of ``canon``'s locations when given)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64).reshape(-1, 2)
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    out = np.full(len(pts), -1, np.int64)
    if len(pts) == 0 or len(kp) == 0 or radius <= 0:
        return out
    if canon is None:
        canon = np.arange(len(kp))
    uniq = np.unique(canon)
    tree = tree if tree is not None else cKDTree(kp[uniq])
    d, j = tree.query(pts, distance_upper_bound=radius)
    ok = np.isfinite(d)
    out[ok] = uniq[j[ok]]
    return out


def snap_pair(kp0, kp1, sift0, sift1, radius, tolerance: float | None = None, canon0=None, canon1=None,
              trees=(None, None)):
    """Snap one pair's SEM matches: ``(i0, i1, snapped)`` with ``snapped (K,)`` bool and ``i0``/``i1`` the SIFT
    keypoint indices (-1 where not snapped).

    A match snaps when both its ends have a SIFT keypoint within ``radius`` pixels (the nearest is taken; a pair
    ``(radius0, radius1)`` gives each image its own) and,
    with a ``tolerance``, the two keypoints are displaced from the match's ends alike: ``|(s1 - kp1) - (s0 -
    kp0)| <= tolerance`` (the SEM match carries the SIFT keypoint of image 0 onto that of image 1, to first
    order; two unrelated keypoints that merely lie near the two ends do not).
    """
    kp0 = np.asarray(kp0, np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, np.float64).reshape(-1, 2)
    r0, r1 = (radius, radius) if np.isscalar(radius) else radius
    i0 = snap_endpoints(kp0, sift0, r0, canon0, trees[0])
    i1 = snap_endpoints(kp1, sift1, r1, canon1, trees[1])
    snapped = (i0 >= 0) & (i1 >= 0)
    if tolerance is not None and snapped.any():
        s0 = np.asarray(sift0, np.float64).reshape(-1, 2)[i0[snapped]]
        s1 = np.asarray(sift1, np.float64).reshape(-1, 2)[i1[snapped]]
        dev = np.linalg.norm((s1 - kp1[snapped]) - (s0 - kp0[snapped]), axis=1)
        snapped[np.flatnonzero(snapped)[dev > tolerance]] = False
    return np.where(snapped, i0, -1), np.where(snapped, i1, -1), snapped


def union_matches(parts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray, int]], prefer: str = "sem",
                  max_rounds: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """One pair's union of matches ``[(i0, i1, scores, source bit), ...]``: a match listed more than once
    (by one or both sources) is kept once with the best score and the OR of its sources; then one-to-one,
    greedily by priority: matches of both sources, then those of ``prefer``, then by score.

    Returns ``(matches (M, 2) int64, scores (M,) float32, sources (M,) uint8, counts)`` with counts of
    ``duplicates`` (repeats removed) and ``conflicts`` (matches dropped by the one-to-one step).
    """
    i0 = np.concatenate([np.asarray(p[0], np.int64).reshape(-1) for p in parts]) if parts else np.zeros(0, np.int64)
    i1 = np.concatenate([np.asarray(p[1], np.int64).reshape(-1) for p in parts]) if parts else np.zeros(0, np.int64)
    sc = np.concatenate([np.asarray(p[2], np.float64).reshape(-1) for p in parts]) if parts else np.zeros(0)
    src = np.concatenate([np.full(len(np.asarray(p[2]).reshape(-1)), p[3], np.uint8) for p in parts]) \
        if parts else np.zeros(0, np.uint8)
    if len(i0) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0, np.float32), np.zeros(0, np.uint8), \
            {"duplicates": 0, "conflicts": 0}
    key = i0 * (int(i1.max()) + 1) + i1
    uniq, inv = np.unique(key, return_inverse=True)
    inv = inv.reshape(-1)
    n = len(uniq)
    bits = np.zeros(n, np.uint8)
    np.bitwise_or.at(bits, inv, src)
    best = np.full(n, -np.inf)
    np.maximum.at(best, inv, sc)
    first = np.full(n, len(key), np.int64)
    np.minimum.at(first, inv, np.arange(len(key)))
    a, b = i0[first], i1[first]
    pref = SEM if prefer == "sem" else SIFT
    rank = np.where(bits == (SEM | SIFT), 2.0, np.where(bits == pref, 1.0, 0.0))
    keep = _one_to_one(a, b, rank * 10.0 + best, max_rounds)
    m = np.stack([a[keep], b[keep]], 1).astype(np.int64).reshape(-1, 2)
    return m, best[keep].astype(np.float32), bits[keep], {"duplicates": int(len(key) - n),
                                                          "conflicts": int(n - len(keep))}


def combine(raw: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]],
            sift_keypoints: Mapping[str, np.ndarray],
            sift_matches: Mapping[tuple[str, str], np.ndarray],
            conf: HybridConfig | None = None, tracks: TracksConfig | None = None,
            scales: Mapping[str, float] | None = None) -> HybridResult:
    """SEM's dense matches + SIFT's keypoints and matches -> per image keypoints and per pair one-to-one matches.

    Args:
        raw: ``{(name0, name1): (kp0 (K,2), kp1 (K,2), scores (K,))}``, pixel-centre origin, original pixels.
        sift_keypoints: ``{name: (N,2)}`` SIFT keypoints, pixel-centre origin, original pixels.
        sift_matches: ``{(name0, name1): (M,2)}`` SIFT keypoint indices, in the orientation of the key
            (pairs of ``raw`` given the other way round are turned).
        conf: snapping and union settings; tracks: the merge of the unsnapped SEM matches.
        scales: ``{name: factor}`` by which radius and tolerance grow in that image (``conf.scale_with_matcher``:
            SEM's downscale factor, :func:`matcher_scales`); missing names and None: 1.
    """
    from scipy.spatial import cKDTree

    conf = conf or HybridConfig()
    tracks = tracks or TracksConfig()
    _check(conf)
    names = sorted(set(sift_keypoints) | {n for p in raw for n in p} | {n for p in sift_matches for n in p})
    sift_kp = {n: np.asarray(sift_keypoints.get(n, np.zeros((0, 2))), np.float64).reshape(-1, 2) for n in names}
    canon = {n: sift_locations(sift_kp[n], conf.location_eps) for n in names}
    trees = {}
    for n in names:
        if len(sift_kp[n]):
            trees[n] = cKDTree(sift_kp[n][np.unique(canon[n])])
    # SIFT matches in the orientation of raw's pairs (pairs only SIFT holds: as given)
    sift_oriented: dict[tuple[str, str], np.ndarray] = {}
    for (a, b), m in sift_matches.items():
        m = np.asarray(m, np.int64).reshape(-1, 2)
        if (a, b) not in raw and (b, a) in raw:
            a, b, m = b, a, m[:, ::-1]
        if len(m) and (m[:, 0].max() >= len(sift_kp[a]) or m[:, 1].max() >= len(sift_kp[b])):
            raise SemSfmError(f"hybrid: SIFT matches of {a!r} {b!r} index keypoints beyond the "
                              f"{len(sift_kp[a])} / {len(sift_kp[b])} SIFT keypoints")
        sift_oriented[(a, b)] = m
    pairs = list(raw) + [p for p in sift_oriented if p not in raw]
    # --- snap ------------------------------------------------------------------------------------------
    snapped: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    rest: dict[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    n_raw = n_snapped = 0
    for a, b in raw:
        kp0, kp1, s = (np.asarray(x) for x in raw[(a, b)])
        kp0 = kp0.reshape(-1, 2).astype(np.float64)
        kp1 = kp1.reshape(-1, 2).astype(np.float64)
        s = s.reshape(-1).astype(np.float64)
        ok = np.isfinite(kp0).all(1) & np.isfinite(kp1).all(1) & np.isfinite(s) & (s >= tracks.min_score)
        kp0, kp1, s = kp0[ok], kp1[ok], s[ok]
        n_raw += len(s)
        sa, sb = (float((scales or {}).get(n, 1.0)) for n in (a, b))
        i0, i1, sn = snap_pair(kp0, kp1, sift_kp[a], sift_kp[b], (conf.snap_radius * sa, conf.snap_radius * sb),
                               conf.snap_tolerance * max(sa, sb), canon[a], canon[b], (trees.get(a), trees.get(b)))
        n_snapped += int(sn.sum())
        snapped[(a, b)] = (i0[sn], i1[sn], s[sn])
        rest[(a, b)] = (kp0[~sn], kp1[~sn], s[~sn])
    # --- merge what did not snap into new keypoints (today's merge) ------------------------------------
    merged = merge_matches(rest, tracks) if rest else None
    num_sift = {n: len(sift_kp[n]) for n in names}
    keypoints, new_count = {}, {}
    for n in names:
        extra = merged.keypoints.get(n, np.zeros((0, 2))) if merged is not None else np.zeros((0, 2))
        keypoints[n] = np.concatenate([sift_kp[n], np.asarray(extra, np.float64).reshape(-1, 2)]).astype(np.float32)
        new_count[n] = len(extra)
    # --- union per pair -----------------------------------------------------------------------------------
    res = HybridResult(num_sift=num_sift)
    totals = {"duplicates": 0, "conflicts": 0}
    n_sift_matches = n_merged = 0
    for a, b in pairs:
        parts = []
        if (a, b) in sift_oriented:
            m = sift_oriented[(a, b)]
            n_sift_matches += len(m)
            parts.append((canon[a][m[:, 0]], canon[b][m[:, 1]], np.full(len(m), conf.sift_score), SIFT))
        if (a, b) in snapped:
            parts.append((*snapped[(a, b)], SEM))
        if merged is not None and (a, b) in merged.matches:
            mm = merged.matches[(a, b)]
            n_merged += len(mm)
            parts.append((mm[:, 0] + num_sift[a], mm[:, 1] + num_sift[b], merged.match_scores[(a, b)], SEM))
        m, s, src, c = union_matches(parts, conf.prefer, tracks.max_rounds)
        for k in totals:
            totals[k] += c[k]
        if len(m):
            res.matches[(a, b)] = m
            res.match_scores[(a, b)] = s
            res.sources[(a, b)] = src
    acc = {n: np.zeros(len(keypoints[n])) for n in names}
    for (a, b), m in res.matches.items():
        np.add.at(acc[a], m[:, 0], res.match_scores[(a, b)])
        np.add.at(acc[b], m[:, 1], res.match_scores[(a, b)])
    res.keypoints = keypoints
    res.scores = {n: acc[n].astype(np.float32) for n in names}
    all_src = np.concatenate(list(res.sources.values())) if res.sources else np.zeros(0, np.uint8)
    res.stats = {
        "images": len(names), "pairs": len(res.matches), "snap_radius": conf.snap_radius,
        "sem_raw_matches": int(n_raw), "sem_snapped": int(n_snapped),
        "sem_snapped_share": round(n_snapped / max(n_raw, 1), 4),
        "sem_merged_matches": int(n_merged), "sift_matches": int(n_sift_matches),
        "sift_keypoints": int(sum(num_sift.values())), "sem_keypoints": int(sum(new_count.values())),
        "duplicates_removed": totals["duplicates"], "conflicts_dropped": totals["conflicts"],
        "matches": int(len(all_src)),
        "matches_sem_only": int((all_src == SEM).sum()), "matches_sift_only": int((all_src == SIFT).sum()),
        "matches_both": int((all_src == (SEM | SIFT)).sum()),
        "merge": merged.stats if merged is not None else {},
    }
    return res


def matcher_scales(sizes: Mapping[str, tuple[int, int]], resize_max: int, upsample: bool = False) -> dict[str, float]:
    """``{name: original / resized longest side}`` of the images SEM matched at ``resize_max``
    (:func:`sem_sfm.images.resized_size`, as :mod:`sem_sfm.match` resizes them)."""
    from .images import resized_size

    out = {}
    for n, (w, h) in sizes.items():
        rw, rh = resized_size(int(w), int(h), resize_max, upsample)
        out[n] = max(w, h) / max(rw, rh)
    return out


def graph_track_sources(result: HybridResult) -> dict:
    """Tracks of the union's match graph (before verification): how many, and how many mix the sources
    (hold at least one SEM match and one SIFT match)."""
    st = track_statistics({n: len(k) for n, k in result.keypoints.items()}, result.matches)
    labels = st["labels"]
    n = st["tracks"]
    has = np.zeros((n + 1, 2), bool)
    for (a, b), m in result.matches.items():
        t = labels[a][m[:, 0]]
        src = result.sources[(a, b)]
        has[t[(src & SEM) > 0], 0] = True
        has[t[(src & SIFT) > 0], 1] = True
    has = has[:n]
    return {"tracks": int(n), "mean_length": st["mean_length"], "mixed": int((has[:, 0] & has[:, 1]).sum()),
            "sem_only": int((has[:, 0] & ~has[:, 1]).sum()), "sift_only": int((~has[:, 0] & has[:, 1]).sum())}


# ----------------------------------------------------------------------------- SIFT features of a database


def read_sift_features(database_path: str | Path) -> tuple[dict[str, np.ndarray], dict[tuple[str, str], np.ndarray]]:
    """SIFT keypoints (pixel-centre origin: COLMAP's corner origin - 0.5) and raw matches of a COLMAP database."""
    from .database import KEYPOINT_SHIFT, read_keypoints, read_matches

    kps = {n: k.astype(np.float64) - KEYPOINT_SHIFT for n, k in read_keypoints(database_path).items()}
    return kps, read_matches(database_path)


def database_feature_digest(database_path: str | Path) -> str:
    """SHA-1 of a database's image names, keypoints and raw matches (read-only; verification does not change it)."""
    path = Path(database_path)
    if not path.is_file():
        raise SemSfmError(f"hybrid: SIFT database {path} does not exist")
    con = sqlite3.connect(f"file:{path.resolve()}?mode=ro", uri=True)
    try:
        h = hashlib.sha1()
        for sql in ("SELECT image_id, name FROM images ORDER BY image_id",
                    "SELECT image_id, rows, cols, data FROM keypoints ORDER BY image_id",
                    "SELECT pair_id, rows, cols, data FROM matches ORDER BY pair_id"):
            for row in con.execute(sql):
                h.update(repr(row[:-1]).encode())
                h.update(row[-1] if isinstance(row[-1], bytes) else repr(row[-1]).encode())
        return h.hexdigest()
    except sqlite3.Error as e:
        raise SemSfmError(f"hybrid: cannot read SIFT database {path}: {e}") from None
    finally:
        con.close()


# ----------------------------------------------------------------------------- the stage


def run_hybrid(matches_path: str | Path, sift_database: str | Path, output_path: str | Path,
               conf: HybridConfig | None = None, tracks: TracksConfig | None = None,
               pairs: Sequence[tuple[str, str]] | None = None, overwrite: bool = False,
               image_names: Sequence[str] | None = None, scales: Mapping[str, float] | None = None) -> Path:
    """Combine ``matches_raw.h5`` (SEM) with the SIFT keypoints and matches of ``sift_database`` into
    ``output_path/features.h5``, ``matches.h5``, ``sources.h5`` and ``hybrid.json``; returns ``output_path``.

    Cached like :func:`sem_sfm.tracks.run_tracks`: the key covers both configurations, the raw matches and
    a digest of the SIFT database's keypoints and matches; an unchanged key is not recomputed.
    ``pairs``: restrict to these pairs (default: every pair of the raw matches and of the SIFT matches).
    ``image_names``: restrict to these images (e.g. those of a database being matched into).
    ``scales``: per image factor of radius and tolerance (:func:`matcher_scales`), used when
    ``conf.scale_with_matcher``.
    """
    import h5py

    from . import h5io

    conf = conf or HybridConfig()
    tracks = tracks or TracksConfig()
    _check(conf)
    matches_path, output_path = Path(matches_path), Path(output_path)
    if not matches_path.is_file():
        raise SemSfmError(f"hybrid: raw matches file {matches_path} does not exist")
    raw_pairs = [tuple(p) for p in h5io.list_raw_pairs(matches_path)]
    want = {tuple(sorted(p)) for p in pairs} if pairs is not None else None
    if want is not None:
        raw_pairs = [p for p in raw_pairs if tuple(sorted(p)) in want]
    only = set(image_names) if image_names is not None else None
    if only is not None:
        raw_pairs = [p for p in raw_pairs if p[0] in only and p[1] in only]
    digest = database_feature_digest(sift_database)
    key = config_hash({"hybrid": to_dict(conf), "tracks": to_dict(tracks),
                       "source": _source_signature(matches_path, raw_pairs), "sift": digest,
                       "pairs": sorted(map(list, want)) if want is not None else None,
                       "images": sorted(only) if only is not None else None,
                       "scales": {n: round(float(v), 6) for n, v in sorted(scales.items())}
                       if (scales and conf.scale_with_matcher) else None})
    files = [output_path / f for f in ("features.h5", "matches.h5", "sources.h5")]
    info_path = output_path / "hybrid.json"
    if not overwrite and info_path.is_file() and all(f.is_file() for f in files):
        try:
            if json.loads(info_path.read_text()).get("hash") == key:
                logger.info("hybrid: reusing %s (same configuration, SEM matches and SIFT features)", output_path)
                return output_path
        except (OSError, ValueError):
            pass
    output_path.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    raw = {p: h5io.read_raw_matches(matches_path, *p) for p in raw_pairs}
    sift_kp, sift_m = read_sift_features(sift_database)
    if want is not None:
        sift_m = {p: m for p, m in sift_m.items() if tuple(sorted(p)) in want}
    if only is not None:
        sift_kp = {n: k for n, k in sift_kp.items() if n in only}
        sift_m = {p: m for p, m in sift_m.items() if p[0] in only and p[1] in only}
    result = combine(raw, sift_kp, sift_m, conf, tracks, scales if conf.scale_with_matcher else None)
    graph = graph_track_sources(result)
    attrs = {"config": {"hybrid": to_dict(conf), "tracks": to_dict(tracks)}, "hybrid_hash": key,
             "source": str(matches_path), "sift_database": str(sift_database)}
    tmp = [f.with_name(f".{f.name}.tmp") for f in files]
    for p in tmp:
        p.unlink(missing_ok=True)
    write_track_files(tmp[0], tmp[1], result, attrs,
                      features_attrs={"num_sift": json.dumps(result.num_sift, sort_keys=True)})
    with h5py.File(tmp[2], "w") as f:
        f.attrs["bits"] = json.dumps({"SEM": SEM, "SIFT": SIFT})
        for (a, b), m in result.matches.items():
            g = f.create_group(h5io.names_to_pair(a, b))
            g.attrs["name0"], g.attrs["name1"] = a, b
            g.create_dataset("matches", data=m.astype(np.int32))
            g.create_dataset("sources", data=result.sources[(a, b)])
    for t, f in zip(tmp, files):
        t.replace(f)
    elapsed = time.perf_counter() - t0
    summary = {"hash": key, "config": to_dict(conf), "tracks_config": to_dict(tracks), "source": str(matches_path),
               "sift_database": str(sift_database), "num_sift": result.num_sift, "stats": result.stats,
               "tracks": graph, "seconds": round(elapsed, 3), "description": describe(conf),
               "scales": {n: round(float(v), 4) for n, v in sorted((scales or {}).items())}
               if conf.scale_with_matcher else None}
    atomic_write_text(info_path, json.dumps(summary, indent=2, sort_keys=True) + "\n")
    s = result.stats
    logger.info("hybrid: %d SEM matches (%d snapped to SIFT within %.1f px), %d SIFT matches -> %d matches "
                "(%d both, %d SEM only, %d SIFT only), %d tracks (%d mixed) in %.1f s", s["sem_raw_matches"],
                s["sem_snapped"], conf.snap_radius, s["sift_matches"], s["matches"], s["matches_both"],
                s["matches_sem_only"], s["matches_sift_only"], graph["tracks"], graph["mixed"], elapsed)
    return output_path


def read_hybrid_summary(output_path: str | Path) -> dict:
    """The ``hybrid.json`` written by :func:`run_hybrid`."""
    p = Path(output_path) / "hybrid.json"
    if not p.is_file():
        raise SemSfmError(f"hybrid: {p} does not exist")
    return json.loads(p.read_text())


def describe(conf: HybridConfig | None = None) -> str:
    """The one-sentence description of the hybrid (:data:`DESCRIPTION` with the radius)."""
    conf = conf or HybridConfig()
    return DESCRIPTION.format(radius=conf.snap_radius, tolerance=conf.snap_tolerance,
                              unit=" of the image SEM matched" if conf.scale_with_matcher else "")


def read_sources(output_path: str | Path) -> dict[tuple[str, str], tuple[np.ndarray, np.ndarray]]:
    """``{(name0, name1): (matches (M,2), sources (M,))}`` of ``output_path/sources.h5``."""
    import h5py

    out = {}
    with h5py.File(Path(output_path) / "sources.h5", "r") as f:
        def visit(key, obj):
            if isinstance(obj, h5py.Group) and "sources" in obj:
                a, b = obj.attrs["name0"], obj.attrs["name1"]
                a, b = (x.decode() if isinstance(x, bytes) else str(x) for x in (a, b))
                out[(a, b)] = (np.asarray(obj["matches"], np.int64), np.asarray(obj["sources"], np.uint8))
        f.visititems(visit)
    return out


def model_track_sources(model_path: str | Path, hybrid_path: str | Path) -> dict:
    """How the tracks (3D points) of a model made from a hybrid database combine the two sources.

    A track *mixes* the sources when, among the union's matches between its observations, there is at
    least one SEM match and one SIFT match (a match both found counts for both). Also counted: tracks
    with SIFT keypoints only, SEM's new keypoints only, or both (``keypoints_*``). A model refined after
    mapping (:func:`sem_sfm.refine.refine_model`) also holds observations its track completion added beyond
    the hybrid's keypoints of an image: they are neither SIFT's nor SEM's (``observations_added``; a track of
    only such observations counts as ``keypoints_added_only``).
    """
    import pycolmap

    from . import h5io

    rec = pycolmap.Reconstruction(str(model_path))
    info = read_hybrid_summary(hybrid_path)
    num_sift = info["num_sift"]
    with h5io.open_h5(Path(hybrid_path) / "features.h5") as f:  # the hybrid's keypoints per image
        num_kp = {im.name: len(h5io.read_features(f, im.name)[0]) if h5io.has_features(f, im.name)
                  else int(num_sift.get(im.name, 0)) for im in rec.images.values()}
    src = read_sources(hybrid_path)
    names = {int(i): im.name for i, im in rec.images.items()}
    index = {n: k for k, n in enumerate(sorted(set(names.values())))}
    big = 1 << 20  # keypoint indices below 2^20, pair indices below 2^23
    if len(index) ** 2 >= 1 << 23:
        raise SemSfmError(f"hybrid: model_track_sources handles up to 2896 images, the model has {len(index)}")
    keys, bits = [], []
    for (a, b), (m, s) in src.items():
        if a not in index or b not in index:
            continue
        ia, ib = index[a], index[b]
        if ia > ib:
            ia, ib, m = ib, ia, m[:, ::-1]
        keys.append(((ia * len(index) + ib) * big + m[:, 0]) * big + m[:, 1])
        bits.append(s)
    keys = np.concatenate(keys) if keys else np.zeros(0, np.int64)
    bits = np.concatenate(bits) if bits else np.zeros(0, np.uint8)
    order = np.argsort(keys)
    keys, bits = keys[order], bits[order]
    out = {"tracks": 0, "mixed": 0, "sem_only": 0, "sift_only": 0, "no_direct_match": 0,
           "keypoints_sift": 0, "keypoints_sem": 0, "keypoints_both": 0, "keypoints_added_only": 0,
           "observations_added": 0}
    for p in rec.points3D.values():
        obs = sorted((index[names[int(el.image_id)]], int(el.point2D_idx)) for el in p.track.elements)
        out["tracks"] += 1
        q = [((ia * len(index) + ib) * big + ka) * big + kb
             for x, (ia, ka) in enumerate(obs) for (ib, kb) in obs[x + 1:] if ia != ib]
        got = 0
        if q and len(keys):
            q = np.asarray(q, np.int64)
            j = np.clip(np.searchsorted(keys, q), 0, len(keys) - 1)
            hit = keys[j] == q
            got = int(np.bitwise_or.reduce(bits[j[hit]])) if hit.any() else 0
        out[{SEM | SIFT: "mixed", SEM: "sem_only", SIFT: "sift_only"}.get(got, "no_direct_match")] += 1
        # keypoint origin: SIFT's keypoints come first in every image, then SEM's, then what refinement added
        kinds = [("sift" if k < num_sift.get(n, 0) else "sem" if k < num_kp[n] else "added")
                 for n, k in ((names[int(el.image_id)], int(el.point2D_idx)) for el in p.track.elements)]
        out["observations_added"] += kinds.count("added")
        kinds = set(kinds) - {"added"}
        out["keypoints_" + ("both" if len(kinds) == 2 else kinds.pop() if kinds else "added_only")] += 1
    out["mixed_share"] = round(out["mixed"] / max(out["tracks"], 1), 4)
    return out

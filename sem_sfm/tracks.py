"""The merge: per-pair dense matches -> per-image keypoints shared by all pairs (tracks).

A detector-free matcher such as SEM gives, for every pair, its own list of corresponding points
``keypoints0 (K,2) <-> keypoints1 (K,2)``. Imported as they are, every match would create its own
keypoint and every track would have length 2: COLMAP could then register only two images
(the classic failure of naive dense-match import). This module turns them into per-image
keypoints that are *shared across pairs*, so that a 3D point observed in many images becomes one
track spanning all of them.

Algorithm (quantise and vote, then clean up), per image:

1. **Quantise** (``method="cells"``). Every match endpoint that falls in image ``I``
   (from every pair that contains ``I``, on either side) is snapped to a square cell of
   ``cell_size`` pixels. One cell = one keypoint. Cells are centred on multiples of the cell size:
   cell ``(cx, cy)`` covers ``[(cx-1/2)c, (cx+1/2)c) x [(cy-1/2)c, (cy+1/2)c)`` in pixel-centre
   coordinates. SEM's image-0 points (its query grid: coarse cell centres at ``8k`` pixels of the
   image SEM was given, ``(8k + 0.5) / scale - 0.5`` original pixels when it was resized) repeat
   exactly in every pair in which the image is image 0, so they always share a cell whatever its
   alignment; the refined image-1 points of other pairs join them when they fall into that cell.
   ``method="cluster"`` (the default) replaces the cells by support-ordered radius clustering
   (:func:`_cluster`: no cell borders; a refined endpoint within ``radius`` of a repeated
   query-grid point joins it; a keypoint holds at most one endpoint of each pair). Measurements
   behind the defaults are in the comments of :class:`TracksConfig`.
2. **Vote the sub-pixel position.** The keypoint's position is the score-weighted mean of the
   endpoints in its cell (``position="weighted"``), or the position of the best-scored endpoint
   (``position="best"``). Positions are never rounded to the cell centre.
3. **Remove n-to-1 conflicts.** After snapping, a pair may map two matches to the same keypoint
   on one side. Per pair, matches are made one-to-one greedily by score (best first): exactly the
   greedy assignment, computed in vectorised rounds of mutual-best selection.
4. **Cap keypoints.** Each keypoint's accumulated score is the sum of the scores of its kept
   matches over all pairs. If an image has more than ``max_keypoints``, the best ones by accumulated
   score are kept, and every match of a dropped keypoint is re-assigned to the nearest kept
   keypoint within ``max_error`` pixels (or dropped), then step 3 is applied again.
5. **Consistent tracks** (``consistent``). A greedy union-find over all matches (most supported
   first, ``track_priority``) keeps a match only if it does not put two keypoints of one image
   into one track. With SEM, such a conflict is mostly one point reached by two routes: image B's
   query-grid point ``g`` (matched to C) and, next to it, B's refined point ``r`` of a match from
   A, while A's match into C lands on the keypoint ``g`` was matched to. ``fuse_radius > 0``
   keeps that match when, in every image the two tracks share, their keypoints are within
   ``fuse_radius`` pixels, and fuses those keypoints into one (score-weighted mean position;
   matches re-made one-to-one). The match graph is the evidence: unlike a larger cell, nothing
   is merged only because it is near.
6. Keypoints left without any match are removed; indices are compacted.

Tracks are then the connected components of the match graph over all (image, keypoint) nodes
(union-find); :func:`track_statistics` reports the track-length histogram and how many tracks
hold two keypoints of the same image ("conflicting" tracks, which COLMAP splits).

Memory: the merge streams over images (:func:`_merge`). :func:`run_tracks` reads a pair from
``matches_raw.h5`` only when one of its two images is clustered, so coordinates are held for one
image's neighbourhood at a time; the whole scene's state is compact: keypoint positions
(16 bytes a keypoint), every pair's matches as ``int32`` indices and float32 scores
(:class:`_PairMatches`, 12 bytes a raw match) and the union-find's ``int32`` arrays. On
``pipelines/bench_tracks_memory.py`` (400 images, 3.9 M raw matches) the peak above the process's
baseline went from 2836 MB to 269 MB with outputs identical bit for bit (tests/test_tracks_streaming.py).

Coordinates everywhere are original-image pixels with the pixel-CENTRE origin (pixel (0,0)'s
centre is (0,0)), as in ``matches_raw.h5``, ``features.h5`` and ``matches.h5``; the +0.5 shift to
COLMAP's corner origin happens when importing into a database (:mod:`sem_sfm.database`).

Command line::

    sem-sfm tracks --matches_path out/matches_raw.h5 --output_path out/
    # -> out/features.h5, out/matches.h5 (hloc layout), out/tracks.json (config + statistics)
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from .config import Presets, atomic_write_text, config_hash, from_dict, to_dict
from .errors import SemSfmError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class TracksConfig:
    """How dense per-pair matches are merged into shared per-image keypoints."""

    # cells: side of the quantisation cell in original-image pixels (one keypoint per cell); on
    # rendered scenes with exact dense matches, 2 px gave better poses than 4 or 8 px (see tests/test_reconstruct.py)
    cell_size: float = 2.0
    position: str = "weighted"  # sub-pixel position of a keypoint: "weighted" (score-weighted mean) | "best"
    # cap of keypoints per image, best by accumulated match score (0 = no cap); on a rendered scene
    # the cap of 8192 cost accuracy (AUC@1 98.3 vs 99.2 uncapped), so it is off by default
    max_keypoints: int = 0
    max_error: float = 3.0  # re-assign matches of dropped keypoints to a kept one within this many pixels
    min_score: float = 0.0  # ignore raw matches whose confidence is below this
    max_rounds: int = 64  # safety limit on the vectorised rounds of the greedy one-to-one step
    consistent: bool = True  # drop matches that would join two keypoints of one image into one track
    track_priority: str = "degree"  # order of joining: "degree" (score x keypoint support) | "score"
    # how endpoints become keypoints: "cluster" (support-ordered radius clustering, _cluster) |
    # "cells" (square cells of cell_size). Measured on `hard` with SEM-like ground-truth matches
    # (query grid of 480-px matching, 3 noise/outlier/density levels; full pipeline): cluster with
    # radius 1 px + fuse_radius 3 px gave more triangulated observations on all three (+1 to +3%)
    # and AUC@1 -0.1 / +0.6 / +0.6 points against 2-px cells without fusion; radius 2 px gained
    # on sparse noisy matches but lost 13% of the points on dense accurate ones
    # (lengths are original-image pixels: scaling radius, fuse_radius, cell_size and max_error with
    # the matcher's downscale factor, found from its query grid, was tried on `hard` matched at
    # 160 px with noise in matcher pixels: same AUC, 7% fewer triangulated observations; not kept)
    method: str = "cluster"
    radius: float = 1.0  # cluster: endpoints within this many pixels of a chosen keypoint join it
    site_eps: float = 0.05  # cluster: endpoints closer than this (pixels) are one site (repeats of a query grid)
    split_same_pair: bool = True  # cluster: a keypoint holds at most one endpoint of each pair (others split off)
    # consistent: a match that would put two keypoints of one image into one track is kept when, in
    # every image the two tracks share, their keypoints are within this many pixels, and those
    # keypoints are fused into one (0 = never: drop the match); 3 and 4 px measured alike
    fuse_radius: float = 3.0


PRESETS = Presets(
    TracksConfig,
    {
        "default": {},
        # the merge before radius clustering and fusion: 2-px cells, conflicting matches dropped
        "cells": {"method": "cells", "fuse_radius": 0.0},
        # finer: more precise positions, somewhat shorter tracks
        "fine": {"radius": 0.5, "fuse_radius": 1.5, "max_error": 2.0},
        # coarse cells as for an 8-px coarse grid: longest tracks, up to ~4 px position error
        "coarse": {"method": "cells", "cell_size": 8.0, "fuse_radius": 0.0, "max_error": 6.0},
        # bounded memory for large scenes: at most 8192 keypoints per image
        "capped": {"max_keypoints": 8192},
    },
)


@dataclass
class MergeResult:
    """Output of :func:`merge_matches`.

    ``keypoints[name]``: ``(N,2) float32`` positions, pixel-centre origin, original pixels.
    ``scores[name]``: ``(N,) float32`` accumulated match score of each keypoint.
    ``matches[(name0, name1)]``: ``(M,2) int64`` keypoint indices ``[idx_in_name0, idx_in_name1]``,
    one-to-one. ``match_scores[(name0, name1)]``: ``(M,) float32``.
    """

    keypoints: dict[str, np.ndarray] = field(default_factory=dict)
    scores: dict[str, np.ndarray] = field(default_factory=dict)
    matches: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    match_scores: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    stats: dict = field(default_factory=dict)


def _one_to_one(i0: np.ndarray, i1: np.ndarray, s: np.ndarray, max_rounds: int = 64) -> np.ndarray:
    """Indices of a one-to-one subset of matches ``(i0[k], i1[k])``, chosen greedily by score.

    Equivalent to: sort by score (descending, stable), accept a match if neither of its keypoints
    was used by an accepted match. Computed in rounds: a remaining match that is the best
    remaining one for both its ``i0`` and its ``i1`` is always accepted by the greedy order, so
    each round accepts all such matches and removes the matches they block.
    """
    n = len(s)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-s, kind="stable")
    a, b = i0[order], i1[order]
    remaining = np.ones(n, dtype=bool)
    used0 = np.zeros(int(a.max()) + 1, dtype=bool)
    used1 = np.zeros(int(b.max()) + 1, dtype=bool)
    accepted = []
    for _ in range(max_rounds):
        r = np.flatnonzero(remaining)
        if len(r) == 0:
            break
        _, f0 = np.unique(a[r], return_index=True)  # first = best remaining per i0
        _, f1 = np.unique(b[r], return_index=True)
        best0 = np.zeros(n, dtype=bool)
        best1 = np.zeros(n, dtype=bool)
        best0[r[f0]] = True
        best1[r[f1]] = True
        sel = np.flatnonzero(best0 & best1)
        accepted.append(sel)
        used0[a[sel]] = True
        used1[b[sel]] = True
        remaining &= ~(used0[a] | used1[b])
    else:
        if remaining.any():
            logger.debug("one-to-one: %d matches left after %d rounds, dropped", remaining.sum(), max_rounds)
    keep = np.concatenate(accepted) if accepted else np.zeros(0, dtype=np.int64)
    return np.sort(order[keep])


def _quantise(xy: np.ndarray, s: np.ndarray, conf: TracksConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Snap endpoints ``xy (M,2)`` with scores ``s (M,)`` to cells.

    Returns ``positions (N,2) float64``, ``votes (N,) float64`` (summed scores) and
    ``inverse (M,) int64`` (keypoint index of every endpoint).
    """
    cells = np.floor(xy.astype(np.float64) / conf.cell_size + 0.5).astype(np.int64)
    off, mul = 1 << 24, 1 << 25
    key = (cells[:, 0] + off) * mul + (cells[:, 1] + off)
    uniq, inv = np.unique(key, return_inverse=True)
    inv = inv.reshape(-1)
    n = len(uniq)
    w = np.maximum(s.astype(np.float64), 1e-6)
    votes = np.bincount(inv, weights=w, minlength=n)
    if conf.position == "weighted":
        pos = np.stack(
            [np.bincount(inv, weights=w * xy[:, k], minlength=n) for k in range(2)], axis=1
        ) / votes[:, None]
    elif conf.position == "best":
        order = np.lexsort((-w, inv))  # by cell, then best score first
        first = order[np.r_[0, np.flatnonzero(np.diff(inv[order])) + 1]]
        pos = xy[first].astype(np.float64)
    else:
        raise SemSfmError(f"tracks: unknown position mode {conf.position!r} (weighted | best)")
    return pos, votes, inv


def _cluster(xy: np.ndarray, s: np.ndarray, src: np.ndarray, conf: TracksConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Support-ordered radius clustering of endpoints ``xy (M,2)`` with scores ``s (M,)``.

    ``src (M,)`` is the pair index of each endpoint. Endpoints at (nearly) the same place, closer
    than ``site_eps`` pixels, form a *site*; its support is the number of distinct pairs with an
    endpoint there (a matcher's query grid, repeated in every pair in which the image is image 0,
    gives sites of high support), ties broken by summed score. Sites are then taken greedily in
    order of support: a site becomes a keypoint unless a keypoint already chosen lies within
    ``radius`` pixels, in which case it joins the nearest chosen one (non-maximum suppression;
    computed in vectorised rounds, equal to the sequential greedy order). Unlike fixed cells, two
    endpoints closer than ``radius`` are never split by a cell border, and a refined endpoint next
    to a well-supported grid point joins it instead of founding its own keypoint.

    Returns ``positions (N,2) float64`` (the best-supported site, ``position="best"``, or the
    score-weighted mean of the cluster's endpoints, ``"weighted"``), ``votes (N,)`` (summed
    scores) and ``inverse (M,) int64`` (keypoint index of every endpoint).
    """
    from scipy.spatial import cKDTree

    xy = xy.astype(np.float64)
    w = np.maximum(s.astype(np.float64), 1e-6)
    # --- sites: exact (to site_eps) repeats of one position ------------------------------------
    q = np.floor(xy / conf.site_eps + 0.5).astype(np.int64)
    off, mul = 1 << 30, 1 << 31
    key = (q[:, 0] + off) * mul + (q[:, 1] + off)
    _, site = np.unique(key, return_inverse=True)
    site = site.reshape(-1)
    n_sites = int(site.max()) + 1
    site_w = np.bincount(site, weights=w, minlength=n_sites)
    site_xy = np.stack([np.bincount(site, weights=w * xy[:, k], minlength=n_sites) for k in range(2)], 1)
    site_xy /= site_w[:, None]
    support = np.bincount(np.unique(site.astype(np.int64) * (int(src.max()) + 1) + src) // (int(src.max()) + 1),
                          minlength=n_sites).astype(np.float64)
    # priority rank: support, then summed score (rank 0 = best)
    order = np.lexsort((-site_w, -support))
    rank = np.empty(n_sites, dtype=np.int64)
    rank[order] = np.arange(n_sites)
    # --- greedy NMS in rounds -------------------------------------------------------------------
    centre_of = np.full(n_sites, -1, dtype=np.int64)
    if conf.radius > 0 and n_sites > 1:
        tree = cKDTree(site_xy)
        nb = tree.query_pairs(conf.radius, output_type="ndarray")
    else:
        nb = np.zeros((0, 2), dtype=np.int64)
    # directed edges "better -> worse" among neighbours
    a, b = nb[:, 0], nb[:, 1]
    swap = rank[a] > rank[b]
    hi, lo = np.where(swap, b, a), np.where(swap, a, b)
    state = np.zeros(n_sites, dtype=np.int8)  # 0 undecided, 1 centre, 2 suppressed
    while True:
        und = state == 0
        if not und.any():
            break
        # an undecided site with no undecided better neighbour becomes a centre
        e = und[hi] & und[lo]
        blocked = np.zeros(n_sites, dtype=bool)
        blocked[lo[e]] = True
        new = und & ~blocked
        state[new] = 1
        # undecided neighbours of new centres are suppressed
        e2 = new[hi] & (state[lo] == 0)
        state[lo[e2]] = 2
    centres = np.flatnonzero(state == 1)
    centre_of[centres] = np.arange(len(centres))
    sup = np.flatnonzero(state == 2)
    if len(sup):
        _, j = cKDTree(site_xy[centres]).query(site_xy[sup])
        centre_of[sup] = j
    inv = centre_of[site]
    n = len(centres)
    if conf.split_same_pair and len(inv):
        # one endpoint per pair and keypoint: a pair's other endpoints in the cluster (different
        # points of that pair, merged only because they are close) are kept as keypoints of their
        # own instead of being lost to the one-to-one step
        d = np.linalg.norm(xy - site_xy[centres][inv], axis=1)
        o = np.lexsort((d, src, inv))
        first = np.r_[True, (np.diff(inv[o]) != 0) | (np.diff(src[o]) != 0)]
        extra = o[~first]
        if len(extra):
            esites, enew = np.unique(site[extra], return_inverse=True)
            inv = inv.copy()
            inv[extra] = n + enew.reshape(-1)
            centres = np.r_[centres, esites]
            n = len(centres)
    votes = np.bincount(inv, weights=w, minlength=n)
    if conf.position == "weighted":
        pos = np.stack([np.bincount(inv, weights=w * xy[:, k], minlength=n) for k in range(2)], 1) / votes[:, None]
    elif conf.position == "best":
        pos = site_xy[centres]
    else:
        raise SemSfmError(f"tracks: unknown position mode {conf.position!r} (weighted | best)")
    return pos, votes, inv


def merge_matches(
    raw: Mapping[tuple[str, str], tuple[np.ndarray, np.ndarray, np.ndarray]],
    conf: TracksConfig | None = None,
) -> MergeResult:
    """Merge per-pair dense matches into shared per-image keypoints (see the module docstring).

    Args:
        raw: ``{(name0, name1): (keypoints0 (K,2), keypoints1 (K,2), scores (K,))}``, pixel-centre
            coordinates in original-image pixels.
        conf: merge settings.

    Returns:
        :class:`MergeResult` with per-image keypoints and one-to-one per-pair matches.
    """
    pairs = list(raw.keys())
    counts = [len(np.asarray(raw[p][2]).reshape(-1)) for p in pairs]
    exact32 = all(np.asarray(raw[p][2]).dtype == np.float32 for p in pairs)
    return _merge(pairs, lambda pi: raw[pairs[pi]], counts, conf or TracksConfig(),
                  np.float32 if exact32 else np.float64, np.int64)


class _PairMatches:
    """Every pair's current matches in three whole-scene arrays, ``i0 (C,) int32``, ``i1 (C,) int32``
    (keypoint indices in the pair's two images) and ``s (C,)`` (scores, float32 when exact), ``C``
    = the raw matches of the scene: pair ``pi`` owns ``[start[pi], start[pi] + count[pi])`` and
    its current matches are the first ``length[pi]`` of them (each step keeps a subset, written
    back in place; :func:`_consistent_tracks` packs them, and ``count`` becomes ``length``). One
    allocation each instead of small arrays per pair."""

    def __init__(self, counts: Sequence[int], score_dtype):
        self.count = np.asarray(counts, dtype=np.int64).reshape(-1)
        self.start = np.r_[0, np.cumsum(self.count)[:-1]].astype(np.int64) if len(self.count) else self.count
        cap = int(self.count.sum())
        self.i0 = np.empty(cap, np.int32)
        self.i1 = np.empty(cap, np.int32)
        self.s = np.empty(cap, score_dtype)
        self.length = np.zeros(len(self.count), dtype=np.int64)

    def get(self, pi: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a, k = int(self.start[pi]), int(self.length[pi])
        return self.i0[a : a + k], self.i1[a : a + k], self.s[a : a + k]

    def set(self, pi: int, i0: np.ndarray, i1: np.ndarray, s: np.ndarray) -> None:
        a, k = int(self.start[pi]), len(s)
        if k > self.count[pi]:
            raise SemSfmError(f"tracks: pair {pi} has more matches ({k}) than room for them ({self.count[pi]})")
        self.i0[a : a + k], self.i1[a : a + k], self.s[a : a + k] = i0, i1, s
        self.length[pi] = k

    def __iter__(self):
        return (self.get(pi) for pi in range(len(self.count)))

    def total(self) -> int:
        return int(self.length.sum())


def _load_pair(load, pi: int, pair: tuple[str, str], conf: TracksConfig):
    """Pair ``pi``'s raw matches as float64, those below ``min_score`` or not finite removed:
    ``(kp0 (K,2), kp1 (K,2), s (K,), K before filtering)``."""
    n0, n1 = pair
    kp0, kp1, s = load(pi)
    kp0 = np.asarray(kp0, dtype=np.float64).reshape(-1, 2)
    kp1 = np.asarray(kp1, dtype=np.float64).reshape(-1, 2)
    s = np.asarray(s, dtype=np.float64).reshape(-1)
    if not (len(kp0) == len(kp1) == len(s)):
        raise SemSfmError(f"tracks: pair {n0} {n1} has {len(kp0)} / {len(kp1)} keypoints and {len(s)} scores")
    ok = np.isfinite(kp0).all(1) & np.isfinite(kp1).all(1) & np.isfinite(s) & (s >= conf.min_score)
    return kp0[ok], kp1[ok], s[ok], len(ok)


def _merge(pairs: Sequence[tuple[str, str]], load, counts: Sequence[int], conf: TracksConfig,
           score_dtype=np.float64, index_dtype=np.int64) -> MergeResult:
    """The merge, streamed over images.

    ``load(pi)`` gives pair ``pi``'s raw matches ``(keypoints0 (K,2), keypoints1 (K,2), scores (K,))``
    and is called twice per pair, once for each of its images, when that image is clustered
    (:func:`run_tracks` reads the pair from ``matches_raw.h5`` then); ``counts[pi]`` = its ``K``.
    Only one image's pairs are held as coordinates at a time. Kept for the whole scene, compactly:
    the keypoint positions ``(T,2) float64`` of all images in one array, and every pair's matches
    as ``int32`` keypoint indices and scores in the three arrays of :class:`_PairMatches` (a pair
    waiting for its second image holds there the keypoint of each endpoint on its first). The
    result equals the all-in-memory merge bit for bit. ``score_dtype``: float32 when every raw
    score is float32, else float64; ``index_dtype``: dtype of :attr:`MergeResult.matches`.
    """
    from tqdm import tqdm

    if conf.method not in ("cells", "cluster"):
        raise SemSfmError(f"tracks: unknown merge method {conf.method!r} (cells | cluster)")
    if conf.cell_size <= 0:
        raise SemSfmError(f"tracks: cell_size must be positive, got {conf.cell_size}")
    pairs = [tuple(p) for p in pairs]
    names = sorted({n for p in pairs for n in p})
    for n0, n1 in pairs:
        if n0 == n1:
            raise SemSfmError(f"tracks: pair {n0} {n1} matches an image with itself")
    # per image: its pairs (pair index, side) in pair order
    sides: dict[str, list[tuple[int, int]]] = {n: [] for n in names}
    for pi, (n0, n1) in enumerate(pairs):
        sides[n0].append((pi, 0))
        sides[n1].append((pi, 1))
    pm = _PairMatches(counts, score_dtype)
    # all positions in one array; its pages are touched only as far as it is filled
    allpos = np.empty((2 * int(pm.count.sum()), 2), dtype=np.float64)
    sizes: dict[str, int] = {}
    waiting = np.zeros(len(pairs), dtype=bool)  # first image done: pm.i0 holds its endpoints' keypoints

    # --- per image: gather its endpoints, quantise / cluster; one-to-one per pair once both are done
    n_raw = n_one_to_one = n_cells = 0
    for n in tqdm(names, desc="tracks: images", unit="image", disable=len(names) < 50, leave=False):
        xys, ss = [], []
        for pi, side in sides[n]:
            kp0, kp1, s, k = _load_pair(load, pi, pairs[pi], conf)
            if k > pm.count[pi]:
                raise SemSfmError(f"tracks: pair {pairs[pi][0]} {pairs[pi][1]} has {k} raw matches, "
                                  f"{int(pm.count[pi])} expected")
            if side == 0:
                n_raw += k
            xys.append(kp1 if side else kp0)
            ss.append(s)
        if not xys or sum(len(s) for s in ss) == 0:
            pos, inv = np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
        else:
            xy = np.concatenate(xys)
            s = np.concatenate(ss)
            if conf.method == "cluster":
                src = np.concatenate([np.full(len(si), pi, dtype=np.int64) for (pi, _), si in zip(sides[n], ss)])
                pos, _, inv = _cluster(xy, s, src, conf)
            else:
                pos, _, inv = _quantise(xy, s, conf)
        xys = xy = None  # free the image's coordinates before the next image
        allpos[n_cells : n_cells + len(pos)] = pos
        sizes[n] = len(pos)
        n_cells += len(pos)
        start = 0
        for (pi, side), s in zip(sides[n], ss):
            kp = inv[start : start + len(s)]
            start += len(s)
            a = int(pm.start[pi])
            if not waiting[pi]:
                pm.i0[a : a + len(s)] = kp
                waiting[pi] = True
                continue
            other = pm.i0[a : a + len(s)]
            i0, i1 = (other, kp) if side == 1 else (kp, other)
            keep = _one_to_one(i0, i1, s, conf.max_rounds)
            pm.set(pi, i0[keep], i1[keep], s[keep])
            n_one_to_one += len(keep)
    waiting = ss = None
    ends = np.cumsum([sizes[n] for n in names]).tolist()
    positions = {n: allpos[e - sizes[n] : e] for n, e in zip(names, ends)}

    # --- cap keypoints per image, re-assign matches of dropped ones -------------------------------
    def accumulated() -> dict[str, np.ndarray]:
        acc = {n: np.zeros(len(positions[n])) for n in names}
        for (n0, n1), (i0, i1, s) in zip(pairs, pm):
            s = s.astype(np.float64)
            np.add.at(acc[n0], i0, s)
            np.add.at(acc[n1], i1, s)
        return acc

    n_dropped = n_reassigned = 0
    if conf.max_keypoints > 0 and any(len(positions[n]) > conf.max_keypoints for n in names):
        from scipy.spatial import cKDTree

        acc = accumulated()
        remap: dict[str, np.ndarray] = {}
        for n in names:
            m = len(positions[n])
            if m <= conf.max_keypoints:
                remap[n] = np.arange(m, dtype=np.int32)
                continue
            kept = np.sort(np.argsort(-acc[n], kind="stable")[: conf.max_keypoints])
            r = np.full(m, -1, dtype=np.int32)
            r[kept] = kept
            dropped = np.setdiff1d(np.arange(m), kept)
            if len(dropped) and conf.max_error > 0:
                d, j = cKDTree(positions[n][kept]).query(positions[n][dropped], distance_upper_bound=conf.max_error)
                ok = np.isfinite(d)
                r[dropped[ok]] = kept[j[ok]]
                n_reassigned += int(ok.sum())
            n_dropped += len(dropped)
            remap[n] = r
        del acc
        for pi, (n0, n1) in enumerate(pairs):
            i0, i1, s = pm.get(pi)
            a, b = remap[n0][i0], remap[n1][i1]
            ok = (a >= 0) & (b >= 0)
            a, b, s = a[ok], b[ok], s[ok]
            keep = _one_to_one(a, b, s.astype(np.float64), conf.max_rounds)
            pm.set(pi, a[keep], b[keep], s[keep])
        del remap

    # --- consistent tracks: no track may hold two keypoints of the same image ------------------
    n_inconsistent = n_fused = 0
    if conf.consistent:
        fuse = (conf.fuse_radius, allpos[:n_cells]) if conf.fuse_radius > 0 else None
        n_inconsistent, fused = _consistent_tracks(pairs, names, sizes, pm, conf.track_priority, fuse)
        fuse = None
        if fused is not None:
            n_fused = _fuse_keypoints(pairs, names, pm, positions, fused, conf)
        fused = None

    # --- compact: keep matched keypoints only ------------------------------------------------------
    acc = accumulated()
    used = {n: np.zeros(len(positions[n]), dtype=bool) for n in names}
    for (n0, n1), (i0, i1, _) in zip(pairs, pm):
        used[n0][i0] = True
        used[n1][i1] = True
    result = MergeResult()
    newidx = {}
    for n in names:
        idx = np.flatnonzero(used[n])
        ni = np.full(len(positions[n]), -1, dtype=np.int32)
        ni[idx] = np.arange(len(idx))
        newidx[n] = ni
        result.keypoints[n] = positions[n][idx].astype(np.float32).reshape(-1, 2)
        result.scores[n] = acc[n][idx].astype(np.float32)
    acc = used = positions = allpos = None  # freed before the result's matches are made
    for (n0, n1), (i0, i1, s) in zip(pairs, pm):
        result.matches[(n0, n1)] = np.stack([newidx[n0][i0], newidx[n1][i1]], axis=1).astype(index_dtype).reshape(-1, 2)
        result.match_scores[(n0, n1)] = s.astype(np.float32)
    result.stats = {
        "images": len(names),
        "pairs": len(pairs),
        "raw_matches": int(n_raw),
        "cells": int(n_cells),
        "matches_one_to_one": int(n_one_to_one),
        "keypoints_dropped_by_cap": int(n_dropped),
        "keypoints_reassigned": int(n_reassigned),
        "matches_dropped_inconsistent": int(n_inconsistent),
        "keypoints_fused": int(n_fused),
        "matches": int(sum(len(m) for m in result.matches.values())),
        "keypoints": int(sum(len(k) for k in result.keypoints.values())),
    }
    return result


_CHUNK = 1 << 16  # matches / nodes turned into Python lists at a time by the union-find


def _consistent_tracks(pairs, names, sizes, pm: _PairMatches, priority="degree", fuse=None):
    """Greedy track-consistent union-find over all pairs' matches, best score first.

    A match joins the tracks of its two keypoints only if the two tracks observe disjoint sets of
    images; otherwise it would make a track with two different keypoints in one image (two
    physical points glued together by quantisation) and is dropped. This keeps tracks at most one
    observation per image, which stops the chaining of neighbouring cells across many pairs into
    giant components.

    ``fuse = (radius, positions (T,2) float64)`` (all images' keypoints, in name order): a match
    that would join two tracks which share images is kept when, in every shared image, the two
    tracks' keypoints lie within ``radius`` pixels of each other: the match graph itself then says
    that they are one point seen by two routes (typically a matcher's query-grid point of an image
    and a refined point of another pair next to it), and those keypoints are fused afterwards
    (:func:`_fuse_keypoints`). The keypoint of a track in an image that is compared (its
    *representative* there) is that of the track with more images (on a tie, of the match's
    second keypoint's track).

    The dropped matches are removed from ``pm`` in place. The state is compact whatever the
    scene's size: over the ``T`` keypoints (nodes) of the scene, ``int32`` union-find parents,
    ``int32`` next node of the same track (each track is a circular list, so two merge by swapping
    two links), a byte per node (is it its track's representative in its image) and the node's
    image; over the ``M`` matches, the ``int32`` order and a byte (kept or not); ``pm``'s arrays
    are used in place (indices shifted to node numbers and back). No Python object is held per
    match, keypoint or track: the matches are walked in chunks of ``_CHUNK``.

    Returns the number of matches dropped and, with ``fuse``, ``(roots (T,) int, matched (T,)
    bool)``: each node's track root and whether a kept match uses it (None without ``fuse``).
    """
    offset, total = {}, 0
    for n in names:
        offset[n] = total
        total += sizes[n]
    if total >= 2**31:
        raise SemSfmError(f"tracks: {total} keypoints in the scene, more than 2^31")
    m_total = pm.total()
    if m_total == 0:
        return 0, None
    # pack the matches to the front of pm's arrays (pairs in order), as node numbers
    a = 0
    for pi, (n0, n1) in enumerate(pairs):
        b, k = int(pm.start[pi]), int(pm.length[pi])
        if b != a:
            pm.i0[a : a + k], pm.i1[a : a + k], pm.s[a : a + k] = pm.i0[b : b + k], pm.i1[b : b + k], pm.s[b : b + k]
        pm.start[pi], pm.count[pi] = a, k  # its room is now what it holds
        pm.i0[a : a + k] += offset[n0]
        pm.i1[a : a + k] += offset[n1]
        a += k
    u, v = pm.i0[:m_total], pm.i1[:m_total]
    key = pm.s[:m_total].astype(np.float64)
    if priority == "degree":
        # keypoints touched by many matches are where several views agree on one point: join
        # those first, so that a multi-view track forms before chance neighbours block it
        # (deg: bincount over the concatenation [u, v], its sums added in that order)
        deg = np.bincount(u, weights=key, minlength=total)
        np.add.at(deg, v, key)
        key *= deg[u] + deg[v]
        del deg
    np.negative(key, out=key)
    order = np.argsort(key, kind="stable").astype(np.int32)
    del key
    node_image = np.empty(total, dtype=np.int32)
    for k, n in enumerate(names):
        node_image[offset[n] : offset[n] + sizes[n]] = k
    # Python-int access without a copy of each array (memoryview indexing is as fast as a list's)
    img = memoryview(node_image)
    parent_a = np.arange(total, dtype=np.int32)
    nxt_a = np.arange(total, dtype=np.int32)  # circular list of a track's nodes: a single node links to itself
    parent, nxt = memoryview(parent_a), memoryview(nxt_a)
    isrep = bytearray(b"\x01") * total  # the track's keypoint in its image (the others get fused into it)
    keep_a = np.zeros(m_total, dtype=np.uint8)
    keep = memoryview(keep_a)
    if fuse is not None:
        radius2 = float(fuse[0]) ** 2
        xy = memoryview(np.ascontiguousarray(fuse[1], dtype=np.float64)).cast("B").cast("d")  # x0, y0, x1, ...

    def find(x: int) -> int:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    def reps(r: int) -> dict[int, int]:
        """{image: representative node} of the track of root ``r``."""
        out = {img[r]: r} if isrep[r] else {}
        x = nxt[r]
        while x != r:
            if isrep[x]:
                out[img[x]] = x
            x = nxt[x]
        return out

    for c in range(0, m_total, _CHUNK):
        ks = order[c : c + _CHUNK]
        for k, a, b in zip(ks.tolist(), u[ks].tolist(), v[ks].tolist()):
            ra, rb = find(a), find(b)
            if ra == rb:
                keep[k] = 1
                continue
            if nxt[ra] == ra and nxt[rb] == rb:  # two single keypoints: the common case, no dicts
                if img[ra] == img[rb]:
                    if fuse is None:
                        continue
                    dx, dy = xy[2 * ra] - xy[2 * rb], xy[2 * ra + 1] - xy[2 * rb + 1]
                    if dx ** 2 + dy ** 2 > radius2:
                        continue
                    isrep[ra] = 0  # equal sizes: the first keypoint's track is the smaller one
            else:
                da, db = reps(ra), reps(rb)
                small, large = (da, db) if len(da) <= len(db) else (db, da)
                shared = [(na, large[im]) for im, na in small.items() if im in large]
                if shared:
                    if fuse is None:
                        continue
                    ok = True
                    for na, nb in shared:
                        dx, dy = xy[2 * na] - xy[2 * nb], xy[2 * na + 1] - xy[2 * nb + 1]
                        if dx ** 2 + dy ** 2 > radius2:
                            ok = False
                            break
                    if not ok:
                        continue
                    for na, _ in shared:  # the larger track's keypoint stays the representative
                        isrep[na] = 0
            if ra < rb:
                ra, rb = rb, ra
            parent[ra] = rb
            nxt[ra], nxt[rb] = nxt[rb], nxt[ra]  # splice the two circular lists into one
            keep[k] = 1
    order = nxt = nxt_a = isrep = None
    keep_b = keep_a.view(bool)
    fused = None
    if fuse is not None:
        del xy
        for c in range(0, total, _CHUNK):  # every node's root, in place of its parent
            parent_a[c : c + _CHUNK] = [find(x) for x in range(c, min(c + _CHUNK, total))]
        matched = np.zeros(total, dtype=bool)
        matched[u[keep_b]] = True
        matched[v[keep_b]] = True
        fused = (parent_a, matched)
    # keep the consistent matches, back to keypoint indices within each image
    for pi, (n0, n1) in enumerate(pairs):
        a, k = int(pm.start[pi]), int(pm.length[pi])
        kk = keep_b[a : a + k]
        pm.set(pi, pm.i0[a : a + k][kk] - offset[n0], pm.i1[a : a + k][kk] - offset[n1], pm.s[a : a + k][kk])
    return int(m_total - keep_b.sum()), fused


def _fuse_keypoints(pairs, names, pm: _PairMatches, positions, fused, conf) -> int:
    """Fuse, in each image, the matched keypoints of one track (as found by
    :func:`_consistent_tracks`: ``fused = (roots (T,), matched (T,))`` over all images' keypoints,
    in name order) into one keypoint, at their mean position weighted by accumulated match score;
    the matches of the images concerned are re-indexed and made one-to-one again. Done image by
    image; ``positions`` (``{name: (N,2) float64}``) and ``pm`` are updated in place. Returns the
    number of keypoints removed by fusing."""
    roots, matched = fused
    acc = {n: np.zeros(len(positions[n])) for n in names}
    for (n0, n1), (i0, i1, s) in zip(pairs, pm):
        s = s.astype(np.float64)
        np.add.at(acc[n0], i0, s)
        np.add.at(acc[n1], i1, s)
    remap: dict[str, np.ndarray] = {}
    n_fused = 0
    off = 0
    for n in names:
        size = len(positions[n])
        idx_all = np.flatnonzero(matched[off : off + size])
        r = roots[off : off + size][idx_all]
        off += size
        o = np.argsort(r, kind="stable")  # groups: one track's keypoints, in index order
        rs, idx_all = r[o], idx_all[o]
        starts = np.r_[0, np.flatnonzero(np.diff(rs)) + 1]
        ends = np.r_[starts[1:], len(rs)]
        multi = np.flatnonzero(ends - starts > 1)
        if not len(multi):
            continue
        pos = positions[n]
        rm = np.arange(size, dtype=np.int32)
        for a0, b0 in zip(starts[multi].tolist(), ends[multi].tolist()):
            idx = idx_all[a0:b0]
            w = np.maximum(acc[n][idx], 1e-9)
            target = int(idx[np.argmax(w)])
            pos[target] = (pos[idx] * w[:, None]).sum(0) / w.sum()
            rm[idx] = target
            n_fused += len(idx) - 1
        remap[n] = rm
    del acc
    for pi, (n0, n1) in enumerate(pairs):
        if n0 not in remap and n1 not in remap:  # one-to-one already, nothing re-indexed
            continue
        i0, i1, s = pm.get(pi)
        a = remap[n0][i0] if n0 in remap else i0
        b = remap[n1][i1] if n1 in remap else i1
        keep = _one_to_one(a, b, s.astype(np.float64), conf.max_rounds)
        pm.set(pi, a[keep], b[keep], s[keep])
    return n_fused


def track_statistics(
    keypoints_per_image: Mapping[str, int],
    matches: Mapping[tuple[str, str], np.ndarray],
    labels: bool = True,
) -> dict:
    """Tracks = connected components of the match graph (union-find over (image, keypoint) nodes).

    Args:
        keypoints_per_image: ``{name: number of keypoints}``.
        matches: ``{(name0, name1): (M,2) int}`` keypoint index pairs.

    Returns a dict with ``tracks`` (number of components with >= 2 observations), ``mean_length``
    (observations per track), ``histogram`` (``{length: count}``, the last bin ``">=20"`` style key
    is not used: exact lengths), ``conflicting`` (tracks holding two keypoints of one image),
    ``labels`` (per image ``(N,)`` track id or -1 for unmatched keypoints; left out with
    ``labels=False``). Components by :func:`_components`, on ``int32`` node numbers.
    """
    names = sorted(keypoints_per_image)
    offset = {}
    total = 0
    for n in names:
        offset[n] = total
        total += int(keypoints_per_image[n])
    if total == 0:
        return {"tracks": 0, "mean_length": 0.0, "histogram": {}, "conflicting": 0,
                **({"labels": {}} if labels else {})}
    idt = np.int32 if total < 2**31 else np.int64
    n_m = sum(len(np.asarray(m).reshape(-1, 2)) for m in matches.values())
    r = np.empty(n_m, dtype=idt)
    c = np.empty(n_m, dtype=idt)
    a = 0
    for (n0, n1), m in matches.items():
        m = np.asarray(m).reshape(-1, 2)
        r[a : a + len(m)] = m[:, 0] + offset[n0]
        c[a : a + len(m)] = m[:, 1] + offset[n1]
        a += len(m)
    root = _components(total, r, c)  # each node's component, named by its smallest node
    del r, c
    size = np.zeros(total, dtype=idt)  # indexed by root node; 0 for the other nodes
    np.add.at(size, root, 1)
    # conflicting components: two nodes of one image with the same root, found image by image
    dup = []
    for n in names:
        rr = np.sort(root[offset[n] : offset[n] + int(keypoints_per_image[n])])
        d = rr[1:][rr[1:] == rr[:-1]]
        if len(d):
            dup.append(d)
    n_conflicting = len(np.unique(np.concatenate(dup))) if dup else 0
    is_track = size >= 2
    lengths = size[is_track]
    hist_len, hist_cnt = np.unique(lengths, return_counts=True)
    out = {
        "tracks": int(is_track.sum()),
        "mean_length": float(lengths.mean()) if len(lengths) else 0.0,
        "histogram": {int(k): int(v) for k, v in zip(hist_len, hist_cnt)},
        "conflicting": int(n_conflicting),
    }
    if labels:
        # track ids in the order of the components' smallest nodes (as scipy's connected_components numbers them)
        track_id = np.full(total, -1, dtype=np.int64)
        track_id[is_track] = np.arange(int(is_track.sum()))
        lab = track_id[root]
        out["labels"] = {n: lab[offset[n] : offset[n] + int(keypoints_per_image[n])] for n in names}
    return out


def _components(total: int, r: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Connected components of the undirected graph on ``total`` nodes with edges ``r[k] - c[k]``
    (``(E,)`` int arrays): ``(total,)`` the smallest node of each node's component.

    Hooking and pointer jumping (Shiloach-Vishkin) in numpy: every label is a node of the same
    component and never above the node, so the component's smallest node ends as its label.
    Memory: the labels and ~3 temporaries of the edges' size, in the edges' dtype
    (:func:`scipy.sparse.csgraph.connected_components` makes a float64 CSR graph and its
    transpose, ~2.5x more, which was the tracks stage's peak on large scenes).
    """
    lab = np.arange(total, dtype=r.dtype)
    while True:
        lr, lc = lab[r], lab[c]
        if np.array_equal(lr, lc):
            return lab
        m = np.minimum(lr, lc)
        np.minimum.at(lab, lr, m)  # hook each edge's roots on the smaller one
        np.minimum.at(lab, lc, m)
        del lr, lc, m
        while True:  # jump until every node points at a root
            nl = lab[lab]
            if np.array_equal(nl, lab):
                break
            lab = nl


def format_histogram(hist: Mapping[int, int], width: int = 40) -> str:
    """A small text bar chart of a track-length histogram."""
    if not hist:
        return "(no tracks)"
    top = max(hist.values())
    lines = []
    for k in sorted(hist):
        bar = "#" * max(1, round(width * hist[k] / top))
        lines.append(f"{k:>4} | {hist[k]:>8} {bar}")
    return "\n".join(lines)


def write_track_files(features_h5: Path, matches_h5: Path, result, attrs: Mapping,
                      features_attrs: Mapping | None = None, matches_attrs: Mapping | None = None) -> None:
    """Write per-image keypoints and per-pair matches in hloc's layout, each file replaced atomically.

    ``result``: anything with ``keypoints`` / ``scores`` (``{name: (N, 2) / (N,)}``, pixel-centre
    original-image pixels) and ``matches`` / ``match_scores`` (``{(name0, name1): (M, 2) index pairs /
    (M,)}``): a :class:`MergeResult`, a refinement or a SEM+SIFT union. ``attrs`` go on every group
    (:func:`sem_sfm.h5io.write_features`); ``features_attrs`` / ``matches_attrs`` on a file's root.
    """
    from . import h5io

    tmp_f = features_h5.with_name(f".{features_h5.name}.tmp")
    tmp_m = matches_h5.with_name(f".{matches_h5.name}.tmp")
    for p in (tmp_f, tmp_m):
        p.unlink(missing_ok=True)
    with h5io.open_h5(tmp_f, "a") as f:
        f.attrs.update(dict(features_attrs or {}))
        for n in sorted(result.keypoints):
            h5io.write_features(f, n, result.keypoints[n], result.scores[n], attrs)
    with h5io.open_h5(tmp_m, "a") as f:
        f.attrs.update(dict(matches_attrs or {}))
        for (n0, n1), m in result.matches.items():
            m0 = np.full(len(result.keypoints[n0]), -1, dtype=np.int32)
            s0 = np.zeros(len(result.keypoints[n0]), dtype=np.float32)
            m0[m[:, 0]] = m[:, 1]
            s0[m[:, 0]] = result.match_scores[(n0, n1)]
            h5io.write_matches(f, n0, n1, m0, s0, attrs)
    tmp_f.replace(features_h5)
    tmp_m.replace(matches_h5)


def run_tracks(
    matches_path: str | Path,
    output_path: str | Path,
    conf: TracksConfig | None = None,
    pairs: Sequence[tuple[str, str]] | None = None,
    overwrite: bool = False,
) -> Path:
    """Merge ``matches_raw.h5`` into ``output_path/features.h5`` and ``output_path/matches.h5``.

    Cached: if both files exist and were written with the same configuration from the same raw
    matches (the hash is stored in ``tracks.json``), nothing is recomputed. A different
    configuration recomputes into fresh files (the old ones are replaced atomically).

    Args:
        matches_path: ``matches_raw.h5`` written by :mod:`sem_sfm.match`.
        output_path: folder for ``features.h5``, ``matches.h5`` and ``tracks.json``.
        conf: merge settings.
        pairs: restrict to these pairs (default: every pair in the file).
        overwrite: recompute even if a matching cache exists.

    Returns:
        ``output_path`` (a folder).
    """
    from . import h5io

    conf = conf or TracksConfig()
    matches_path = Path(matches_path)
    output_path = Path(output_path)
    if not matches_path.is_file():
        raise SemSfmError(f"tracks: raw matches file {matches_path} does not exist")
    output_path.mkdir(parents=True, exist_ok=True)
    features_h5 = output_path / "features.h5"
    matches_h5 = output_path / "matches.h5"
    info_path = output_path / "tracks.json"
    all_pairs = [tuple(p) for p in h5io.list_raw_pairs(matches_path)]
    if pairs is not None:
        want = {tuple(sorted(p)) for p in pairs}
        all_pairs = [p for p in all_pairs if tuple(sorted(p)) in want]
    src = _source_signature(matches_path, all_pairs)
    key = config_hash({"tracks": to_dict(conf), "source": src})
    if not overwrite and info_path.is_file() and features_h5.is_file() and matches_h5.is_file():
        try:
            info = json.loads(info_path.read_text())
        except (OSError, json.JSONDecodeError):
            info = {}
        if info.get("hash") == key:
            logger.info("tracks: reusing %s (same configuration and raw matches)", output_path)
            return output_path

    t0 = time.time()
    # streamed: each pair is read from the file when one of its images is clustered (_merge)
    with h5io.open_h5(matches_path) as f:
        counts = [h5io.count_raw_matches(f, n0, n1) for n0, n1 in all_pairs]
        result = _merge(all_pairs, lambda pi: h5io.read_raw_matches(f, *all_pairs[pi]), counts, conf,
                        np.float32, np.int32)
    attrs = {"config": conf, "tracks_hash": key, "source": str(matches_path)}
    file_config = {"config": json.dumps(to_dict(conf), sort_keys=True)}
    write_track_files(features_h5, matches_h5, result, attrs, features_attrs=file_config, matches_attrs=file_config)
    sizes = {n: len(k) for n, k in result.keypoints.items()}
    result.keypoints, result.scores, result.match_scores = {}, {}, {}  # written: only the matches are needed now
    stats = track_statistics(sizes, result.matches, labels=False)
    elapsed = time.time() - t0
    summary = {
        "hash": key,
        "config": to_dict(conf),
        "source": str(matches_path),
        "stats": result.stats,
        "tracks": {k: v for k, v in stats.items() if k != "labels"},
        "seconds": round(elapsed, 3),
    }
    atomic_write_text(info_path, json.dumps(summary, indent=2, sort_keys=True) + "\n")
    logger.info(
        "tracks: %d images, %d pairs, %d raw matches -> %d keypoints, %d matches, %d tracks "
        "(mean length %.2f, %d conflicting) in %.1fs",
        result.stats["images"], result.stats["pairs"], result.stats["raw_matches"],
        result.stats["keypoints"], result.stats["matches"], stats["tracks"], stats["mean_length"],
        stats["conflicting"], elapsed,
    )
    return output_path


def _source_signature(matches_path: Path, pairs: Iterable[tuple[str, str]]) -> dict:
    """What identifies the raw matches: the file's config attribute (if any), size, and pairs."""
    import h5py

    attrs = {}
    try:
        with h5py.File(matches_path, "r") as f:
            attrs = {k: (v.decode() if isinstance(v, bytes) else str(v)) for k, v in f.attrs.items()}
    except OSError as e:
        raise SemSfmError(f"tracks: cannot read {matches_path}: {e}") from e
    # Not the modification time: opening the file to check its cache must not invalidate this one.
    return {"attrs": attrs, "size": matches_path.stat().st_size, "pairs": sorted(map(list, pairs))}


def read_track_summary(output_path: str | Path) -> dict:
    """The ``tracks.json`` written by :func:`run_tracks` (config, merge statistics, histogram)."""
    p = Path(output_path) / "tracks.json"
    if not p.is_file():
        raise SemSfmError(f"tracks: {p} does not exist (run `sem-sfm tracks` first)")
    return json.loads(p.read_text())


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "tracks",
        help="merge dense pair matches (matches_raw.h5) into shared keypoints and tracks",
        description="Quantise-and-vote merge of per-pair dense matches into per-image keypoints shared by "
        "all pairs; writes hloc-layout features.h5 and matches.h5 and prints the track-length histogram.",
    )
    p.add_argument("--matches_path", required=True, type=Path, help="matches_raw.h5 from `sem-sfm match`")
    p.add_argument("--output_path", required=True, type=Path, help="folder for features.h5 / matches.h5")
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="merge preset")
    p.add_argument("--cell_size", type=float, help="quantisation cell in pixels")
    p.add_argument("--max_keypoints", type=int, help="cap of keypoints per image (0 = none)")
    p.add_argument("--max_error", type=float, help="re-assignment radius in pixels")
    p.add_argument("--position", choices=["weighted", "best"], help="sub-pixel position vote")
    p.add_argument("--method", choices=["cells", "cluster"], help="endpoints -> keypoints: cells or radius clustering")
    p.add_argument("--radius", type=float, help="cluster: merge radius in pixels")
    p.add_argument("--fuse_radius", type=float, help="fuse keypoints that the track graph links within this "
                   "many pixels (0 = drop such matches)")
    p.add_argument("--overwrite", action="store_true", help="recompute even if cached")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    over = {k: getattr(args, k) for k in ("cell_size", "max_keypoints", "max_error", "position", "method",
                                          "radius", "fuse_radius")
            if getattr(args, k) is not None}
    conf = PRESETS.get_conf(args.preset, over)
    out = run_tracks(args.matches_path, args.output_path, conf, overwrite=args.overwrite)
    info = read_track_summary(out)
    t = info["tracks"]
    print(f"{info['stats']['keypoints']} keypoints, {info['stats']['matches']} matches, "
          f"{t['tracks']} tracks, mean length {t['mean_length']:.2f}, {t['conflicting']} conflicting, "
          f"{info['stats'].get('keypoints_fused', 0)} keypoints fused")
    print("track length | count")
    print(format_histogram({int(k): v for k, v in t["histogram"].items()}))
    print(f"wrote {out / 'features.h5'} and {out / 'matches.h5'}")
    return 0

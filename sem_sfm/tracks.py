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
    conf = conf or TracksConfig()
    if conf.method not in ("cells", "cluster"):
        raise SemSfmError(f"tracks: unknown merge method {conf.method!r} (cells | cluster)")
    if conf.cell_size <= 0:
        raise SemSfmError(f"tracks: cell_size must be positive, got {conf.cell_size}")
    pairs = list(raw.keys())
    names = sorted({n for p in pairs for n in p})
    # --- gather the endpoints of every image -------------------------------------------------
    parts: dict[str, list[tuple[int, int, np.ndarray, np.ndarray]]] = {n: [] for n in names}
    filtered: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    n_raw = 0
    for pi, (n0, n1) in enumerate(pairs):
        kp0, kp1, s = raw[(n0, n1)]
        kp0 = np.asarray(kp0, dtype=np.float64).reshape(-1, 2)
        kp1 = np.asarray(kp1, dtype=np.float64).reshape(-1, 2)
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        if not (len(kp0) == len(kp1) == len(s)):
            raise SemSfmError(
                f"tracks: pair {n0} {n1} has {len(kp0)} / {len(kp1)} keypoints and {len(s)} scores"
            )
        n_raw += len(s)
        ok = np.isfinite(kp0).all(1) & np.isfinite(kp1).all(1) & np.isfinite(s) & (s >= conf.min_score)
        kp0, kp1, s = kp0[ok], kp1[ok], s[ok]
        filtered.append((kp0, kp1, s))
        if n0 == n1:
            raise SemSfmError(f"tracks: pair {n0} {n1} matches an image with itself")
        parts[n0].append((pi, 0, kp0, s))
        parts[n1].append((pi, 1, kp1, s))

    # --- quantise per image --------------------------------------------------------------------
    positions: dict[str, np.ndarray] = {}
    endpoint_kp: dict[tuple[int, int], np.ndarray] = {}
    for n in names:
        if not parts[n] or sum(len(p[3]) for p in parts[n]) == 0:
            positions[n] = np.zeros((0, 2))
            for pi, side, _, _ in parts[n]:
                endpoint_kp[(pi, side)] = np.zeros(0, dtype=np.int64)
            continue
        xy = np.concatenate([p[2] for p in parts[n]])
        s = np.concatenate([p[3] for p in parts[n]])
        if conf.method == "cluster":
            src = np.concatenate([np.full(len(p[3]), p[0], dtype=np.int64) for p in parts[n]])
            pos, _, inv = _cluster(xy, s, src, conf)
        else:
            pos, _, inv = _quantise(xy, s, conf)
        positions[n] = pos
        start = 0
        for pi, side, kp, _ in parts[n]:
            endpoint_kp[(pi, side)] = inv[start : start + len(kp)]
            start += len(kp)
    n_cells = sum(len(p) for p in positions.values())

    # --- one-to-one per pair ---------------------------------------------------------------------
    pm: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for pi, (n0, n1) in enumerate(pairs):
        i0, i1, s = endpoint_kp[(pi, 0)], endpoint_kp[(pi, 1)], filtered[pi][2]
        keep = _one_to_one(i0, i1, s, conf.max_rounds)
        pm.append((i0[keep], i1[keep], s[keep]))
    n_one_to_one = sum(len(m[2]) for m in pm)

    # --- cap keypoints per image, re-assign matches of dropped ones -------------------------------
    def accumulated() -> dict[str, np.ndarray]:
        acc = {n: np.zeros(len(positions[n])) for n in names}
        for (n0, n1), (i0, i1, s) in zip(pairs, pm):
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
                remap[n] = np.arange(m)
                continue
            kept = np.sort(np.argsort(-acc[n], kind="stable")[: conf.max_keypoints])
            r = np.full(m, -1, dtype=np.int64)
            r[kept] = kept
            dropped = np.setdiff1d(np.arange(m), kept)
            if len(dropped) and conf.max_error > 0:
                d, j = cKDTree(positions[n][kept]).query(positions[n][dropped], distance_upper_bound=conf.max_error)
                ok = np.isfinite(d)
                r[dropped[ok]] = kept[j[ok]]
                n_reassigned += int(ok.sum())
            n_dropped += len(dropped)
            remap[n] = r
        new_pm = []
        for (n0, n1), (i0, i1, s) in zip(pairs, pm):
            a, b = remap[n0][i0], remap[n1][i1]
            ok = (a >= 0) & (b >= 0)
            a, b, s = a[ok], b[ok], s[ok]
            keep = _one_to_one(a, b, s, conf.max_rounds)
            new_pm.append((a[keep], b[keep], s[keep]))
        pm = new_pm

    # --- consistent tracks: no track may hold two keypoints of the same image ------------------
    n_inconsistent = n_fused = 0
    if conf.consistent:
        fuse = None
        if conf.fuse_radius > 0:
            fuse = (conf.fuse_radius, positions)
        pm, n_inconsistent, groups = _consistent_tracks(
            pairs, names, {n: len(positions[n]) for n in names}, pm, conf.track_priority, fuse
        )
        if groups:
            pm, positions, n_fused = _fuse_keypoints(pairs, names, pm, positions, groups, conf)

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
        ni = np.full(len(positions[n]), -1, dtype=np.int64)
        ni[idx] = np.arange(len(idx))
        newidx[n] = ni
        result.keypoints[n] = positions[n][idx].astype(np.float32).reshape(-1, 2)
        result.scores[n] = acc[n][idx].astype(np.float32)
    for (n0, n1), (i0, i1, s) in zip(pairs, pm):
        result.matches[(n0, n1)] = np.stack([newidx[n0][i0], newidx[n1][i1]], axis=1).astype(np.int64).reshape(-1, 2)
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


def _consistent_tracks(pairs, names, sizes, pm, priority="degree", fuse=None):
    """Greedy track-consistent union-find over all pairs' matches, best score first.

    A match joins the tracks of its two keypoints only if the two tracks observe disjoint sets of
    images; otherwise it would make a track with two different keypoints in one image (two
    physical points glued together by quantisation) and is dropped. This keeps tracks at most one
    observation per image, which stops the chaining of neighbouring cells across many pairs into
    giant components.

    ``fuse = (radius, positions)``: a match that would join two tracks which share images is kept
    when, in every shared image, the two tracks' keypoints lie within ``radius`` pixels of each
    other: the match graph itself then says that they are one point seen by two routes (typically a
    matcher's query-grid point of an image and a refined point of another pair next to it), and
    those keypoints are fused afterwards (:func:`_fuse_keypoints`).

    Returns the filtered per-pair matches, the number dropped and the groups of keypoints to fuse
    (``[(image index, keypoint indices)]``, empty without ``fuse``).
    """
    offset, total = {}, 0
    for n in names:
        offset[n] = total
        total += sizes[n]
    image_bit = {n: 1 << k for k, n in enumerate(names)}
    u_all, v_all, s_all, pid_all = [], [], [], []
    for pi, ((n0, n1), (i0, i1, s)) in enumerate(zip(pairs, pm)):
        u_all.append(i0 + offset[n0])
        v_all.append(i1 + offset[n1])
        s_all.append(s)
        pid_all.append(np.full(len(s), pi, dtype=np.int64))
    if not s_all or sum(len(s) for s in s_all) == 0:
        return pm, 0, []
    u = np.concatenate(u_all)
    v = np.concatenate(v_all)
    s = np.concatenate(s_all)
    if priority == "degree":
        # keypoints touched by many matches are where several views agree on one point: join
        # those first, so that a multi-view track forms before chance neighbours block it
        deg = np.bincount(np.r_[u, v], weights=np.r_[s, s], minlength=total)
        key = s * (deg[u] + deg[v])
    else:
        key = s
    order = np.argsort(-key, kind="stable")
    node_image = np.empty(total, dtype=np.int64)
    for n in names:
        node_image[offset[n] : offset[n] + sizes[n]] = names.index(n)
    bits = [1 << int(k) for k in range(len(names))]
    parent = list(range(total))
    mask: dict[int, int] = {}

    def find(x: int) -> int:
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    keep = np.zeros(len(s), dtype=bool)
    uo, vo = u[order].tolist(), v[order].tolist()
    if fuse is not None:
        radius2 = float(fuse[0]) ** 2
        node_xy = np.concatenate([np.asarray(fuse[1][n], dtype=np.float64).reshape(-1, 2) for n in names]).tolist()
        # per track root: {image index: first keypoint node of the track in that image}
        rep: dict[int, dict[int, int]] = {}
    for k, a, b in zip(order.tolist(), uo, vo):
        ra, rb = find(a), find(b)
        if ra == rb:
            keep[k] = True
            continue
        ma = mask.get(ra, bits[node_image[a]])
        mb = mask.get(rb, bits[node_image[b]])
        if fuse is not None:
            da = rep.pop(ra, None) or {int(node_image[a]): a}
            db = rep.pop(rb, None) or {int(node_image[b]): b}
            small, large = (da, db) if len(da) <= len(db) else (db, da)
        if ma & mb:
            ok = fuse is not None
            if ok:
                for im, na in small.items():
                    nb = large.get(im)
                    if nb is not None:
                        pa, pb = node_xy[na], node_xy[nb]
                        if (pa[0] - pb[0]) ** 2 + (pa[1] - pb[1]) ** 2 > radius2:
                            ok = False
                            break
            if not ok:
                if fuse is not None:  # put the maps back: nothing joined
                    rep[ra], rep[rb] = da, db
                continue
        if ra < rb:
            ra, rb = rb, ra
        parent[ra] = rb
        mask[rb] = ma | mb
        mask.pop(ra, None)
        if fuse is not None:
            for im, na in small.items():  # the larger track's keypoint stays the representative
                large.setdefault(im, na)
            rep[rb] = large
        keep[k] = True
    groups: list[tuple[int, np.ndarray]] = []
    if fuse is not None:
        roots = np.array([find(x) for x in range(total)], dtype=np.int64)
        # matched nodes only: a node's track is its root; fuse nodes of one image in one track
        matched = np.zeros(total, dtype=bool)
        matched[u[keep]] = True
        matched[v[keep]] = True
        idx = np.flatnonzero(matched)
        key = roots[idx] * len(names) + node_image[idx]
        o = np.argsort(key, kind="stable")
        ks, idx = key[o], idx[o]
        starts = np.r_[0, np.flatnonzero(np.diff(ks)) + 1]
        ends = np.r_[starts[1:], len(ks)]
        for a0, b0 in zip(starts.tolist(), ends.tolist()):
            if b0 - a0 > 1:
                im = int(node_image[idx[a0]])
                groups.append((im, idx[a0:b0] - offset[names[im]]))
    out = []
    start = 0
    for i0, i1, sc in pm:
        kk = keep[start : start + len(sc)]
        out.append((i0[kk], i1[kk], sc[kk]))
        start += len(sc)
    return out, int((~keep).sum()), groups


def _fuse_keypoints(pairs, names, pm, positions, groups, conf):
    """Fuse the keypoint groups found by :func:`_consistent_tracks` (one image's keypoints of one
    track) into one keypoint each, at the group's mean position weighted by accumulated match
    score; matches are re-indexed and made one-to-one again. Returns ``(pm, positions, n_fused)``
    (``n_fused`` = keypoints removed by fusing)."""
    acc = {n: np.zeros(len(positions[n])) for n in names}
    for (n0, n1), (i0, i1, s) in zip(pairs, pm):
        np.add.at(acc[n0], i0, s)
        np.add.at(acc[n1], i1, s)
    remap = {n: np.arange(len(positions[n])) for n in names}
    newpos = {n: np.array(positions[n], dtype=np.float64, copy=True).reshape(-1, 2) for n in names}
    n_fused = 0
    for im, idx in groups:
        n = names[im]
        w = np.maximum(acc[n][idx], 1e-9)
        target = int(idx[np.argmax(w)])
        newpos[n][target] = (newpos[n][idx] * w[:, None]).sum(0) / w.sum()
        remap[n][idx] = target
        n_fused += len(idx) - 1
    out = []
    for (n0, n1), (i0, i1, s) in zip(pairs, pm):
        a, b = remap[n0][i0], remap[n1][i1]
        keep = _one_to_one(a, b, s, conf.max_rounds)
        out.append((a[keep], b[keep], s[keep]))
    return out, newpos, n_fused


def track_statistics(
    keypoints_per_image: Mapping[str, int],
    matches: Mapping[tuple[str, str], np.ndarray],
) -> dict:
    """Tracks = connected components of the match graph (union-find over (image, keypoint) nodes).

    Args:
        keypoints_per_image: ``{name: number of keypoints}``.
        matches: ``{(name0, name1): (M,2) int}`` keypoint index pairs.

    Returns a dict with ``tracks`` (number of components with >= 2 observations), ``mean_length``
    (observations per track), ``histogram`` (``{length: count}``, the last bin ``">=20"`` style key
    is not used: exact lengths), ``conflicting`` (tracks holding two keypoints of one image),
    ``labels`` (per image ``(N,)`` track id or -1 for unmatched keypoints).
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    names = sorted(keypoints_per_image)
    offset = {}
    total = 0
    for n in names:
        offset[n] = total
        total += int(keypoints_per_image[n])
    rows, cols = [], []
    for (n0, n1), m in matches.items():
        m = np.asarray(m).reshape(-1, 2)
        rows.append(m[:, 0] + offset[n0])
        cols.append(m[:, 1] + offset[n1])
    if total == 0:
        return {"tracks": 0, "mean_length": 0.0, "histogram": {}, "conflicting": 0, "labels": {}}
    r = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
    c = np.concatenate(cols) if cols else np.zeros(0, dtype=np.int64)
    graph = coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(total, total))
    _, labels = connected_components(graph, directed=False)
    size = np.bincount(labels)
    image_of = np.repeat(np.arange(len(names)), [int(keypoints_per_image[n]) for n in names])
    # distinct images per component
    pairs_ci = np.unique(labels.astype(np.int64) * len(names) + image_of)
    n_images = np.bincount(pairs_ci // len(names), minlength=len(size))
    is_track = size >= 2
    lengths = size[is_track]
    hist_len, hist_cnt = np.unique(lengths, return_counts=True)
    track_id = np.full(len(size), -1, dtype=np.int64)
    track_id[is_track] = np.arange(int(is_track.sum()))
    lab = track_id[labels]
    return {
        "tracks": int(is_track.sum()),
        "mean_length": float(lengths.mean()) if len(lengths) else 0.0,
        "histogram": {int(k): int(v) for k, v in zip(hist_len, hist_cnt)},
        "conflicting": int((is_track & (n_images < size)).sum()),
        "labels": {n: lab[offset[n] : offset[n] + int(keypoints_per_image[n])] for n in names},
    }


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
    raw = {}
    for n0, n1 in all_pairs:
        raw[(n0, n1)] = h5io.read_raw_matches(matches_path, n0, n1)
    result = merge_matches(raw, conf)
    stats = track_statistics({n: len(k) for n, k in result.keypoints.items()}, result.matches)
    attrs = {"config": conf, "tracks_hash": key, "source": str(matches_path)}
    file_config = {"config": json.dumps(to_dict(conf), sort_keys=True)}
    write_track_files(features_h5, matches_h5, result, attrs, features_attrs=file_config, matches_attrs=file_config)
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

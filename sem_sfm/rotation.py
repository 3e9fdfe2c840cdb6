"""Automatic rotation: the pairs that need a turn of one image for SEM to match them, found without a flag.

SEM, like LoFTR, is not rotation-invariant: a camera rolled by 90 or 180 degrees against another (portrait shots
among landscape ones, a turntable ring whose views roll around it) gives pairs SEM cannot match.
``MatchConfig.rotation_search`` tries the four turns on every pair (about twice the matching time).
``MatchConfig.auto_rotation`` (default) spends that only where SEM's own matches at 0 degrees say it may help:

1. A pair is *strong* when the summed confidence of its matches of at least :data:`STRONG_CONFIDENCE` is at
   least ``auto_rotation_min_strength`` (:func:`pair_strength`). On the demo scene, overlapping pairs score
   445-967 at the right turn and 4-34 turned by 90 or 180 degrees; weakly overlapping pairs 4-34 at any turn.
2. The strong pairs join the images into groups (:func:`image_turns`' components).
3. One group holding every image (the demo, the fountain), or no strong pair at all: nothing more is done.
   Otherwise every pair between two groups gets the rotation search's decision: the four turns of image 1
   compared on copies shrunk to ``rotation_search_size``; where another turn than 0 wins, the pair is matched
   at full size with it and kept where its matches are stronger than at 0 degrees. Pairs within a group stay.

The turn of each pair is stored with its matches (``sem_sfm.h5io.read_raw_turn``), and the file is marked when
the step is done, so an interrupted run resumes (the groups are found again from what is stored).
"""

from __future__ import annotations

from collections import deque
from typing import Iterable, Mapping

import numpy as np

#: only matches at least this confident count towards a pair's strength (SEM's confidence, 0..1)
STRONG_CONFIDENCE = 0.5


def pair_strength(scores: np.ndarray) -> float:
    """The summed confidence of a pair's matches of at least :data:`STRONG_CONFIDENCE` (``scores (K,)``)."""
    s = np.asarray(scores, np.float64)
    return float(s[s >= STRONG_CONFIDENCE].sum())


def image_turns(names: Iterable[str], edges: Mapping[tuple[str, str], int]) -> tuple[dict[str, int], dict[str, int]]:
    """Components of the strong pairs and each image's turn relative to its component's first image.

    ``edges``: strong pair ``(a, b)`` -> the quarter turns image ``b`` was matched with (``t_b = t_a + k``).
    Returns ``(turn, component)``: name -> turn in 0..3, name -> component index (0 = the largest; ties: the one
    whose first image comes first in ``names``). Breadth first in the order of ``names``; an edge that
    contradicts turns already set (a cycle of inconsistent turns) is ignored.
    """
    names = list(dict.fromkeys(names))
    adj: dict[str, list[tuple[str, int]]] = {n: [] for n in names}
    for (a, b), k in edges.items():
        if a in adj and b in adj:
            adj[a].append((b, k % 4))
            adj[b].append((a, (-k) % 4))
    turn: dict[str, int] = {}
    comps: list[list[str]] = []
    for start in names:
        if start in turn:
            continue
        turn[start] = 0
        comp = [start]
        queue = deque([start])
        while queue:
            a = queue.popleft()
            for b, k in adj[a]:
                if b not in turn:
                    turn[b] = (turn[a] + k) % 4
                    comp.append(b)
                    queue.append(b)
        comps.append(comp)
    order = sorted(range(len(comps)), key=lambda i: (-len(comps[i]), i))
    component = {n: rank for rank, i in enumerate(order) for n in comps[i]}
    return turn, component

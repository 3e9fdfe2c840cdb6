"""Automatic rotation: the pairs that need a turn of one image for SEM to match them, found without a flag.

SEM, like LoFTR, is not rotation-invariant: a camera rolled by 90 or 180 degrees against another (portrait shots
among landscape ones, a turntable ring whose views roll around it) gives pairs SEM cannot match.
``MatchConfig.rotation_search`` tries the four turns on every pair (about twice the matching time).
``MatchConfig.auto_rotation`` (default) spends that only where SEM's own matches at 0 degrees say it may help:

1. A pair is *strong* when the summed confidence of its matches of at least :data:`STRONG_CONFIDENCE` is at
   least ``auto_rotation_min_strength`` (:func:`pair_strength`). On the demo scene, overlapping pairs score
   445-967 at the right turn and 4-34 turned by 90 or 180 degrees; weakly overlapping pairs 4-34 at any turn.
2. The strong pairs join the images into groups (:func:`strong_groups`).
3. One group holding every image (the demo, the fountain), or no strong pair at all: nothing more is done.
   Otherwise every pair between two groups gets the rotation search's decision: the four turns of image 1
   compared on copies shrunk to ``rotation_search_size``; where another turn than 0 wins, the pair is matched
   at full size with it and kept where its matches are stronger than at 0 degrees. Pairs within a group stay.

The turn of each pair is stored with its matches (``sem_sfm.h5io.read_raw_turn``), and the file is marked when
the step is done, so an interrupted run resumes (the groups are found again from what is stored).
"""

from __future__ import annotations

from collections import deque
from typing import Iterable

import numpy as np

#: only matches at least this confident count towards a pair's strength (SEM's confidence, 0..1)
STRONG_CONFIDENCE = 0.5


def pair_strength(scores: np.ndarray) -> float:
    """The summed confidence of a pair's matches of at least :data:`STRONG_CONFIDENCE` (``scores (K,)``)."""
    s = np.asarray(scores, np.float64)
    return float(s[s >= STRONG_CONFIDENCE].sum())


def strong_groups(names: Iterable[str], strong: Iterable[tuple[str, str]]) -> dict[str, int]:
    """The connected components of the strong pairs: name -> group index, 0 the largest (ties: the group whose first
    image comes first in ``names``); an image in no strong pair is a group of its own."""
    names = list(dict.fromkeys(names))
    adj: dict[str, list[str]] = {n: [] for n in names}
    for a, b in strong:
        if a in adj and b in adj:
            adj[a].append(b)
            adj[b].append(a)
    seen: set = set()
    comps: list[list[str]] = []
    for start in names:
        if start in seen:
            continue
        seen.add(start)
        comp, queue = [start], deque([start])
        while queue:
            for b in adj[queue.popleft()]:
                if b not in seen:
                    seen.add(b)
                    comp.append(b)
                    queue.append(b)
        comps.append(comp)
    order = sorted(range(len(comps)), key=lambda i: (-len(comps[i]), i))
    return {n: rank for rank, i in enumerate(order) for n in comps[i]}

"""Full-resolution fine matching: SEM's fine stage again, on windows of the images at higher resolutions.

SEM matches a pair at ``MatchConfig.resize_max`` (640) pixels, so its fine stage localises image 1's point to
a fraction of a 640-px pixel: in a 3072-px photo one such pixel is 4.8 original pixels. This step takes each
match SEM kept and refines it again with SEM's own fine network (:meth:`sem_sfm.model.SEM.refine_points`: the
same windows, coarse features, self+cross layer and soft-argmax) on the images resized to larger sizes, in
levels, up to the original:

- ``f = min(original, highres_max) / resized`` long sides (the larger of the pair's two); the levels are the
  scales ``f, f/2, f/4, ...`` times SEM's input that are at least ``highres_min_factor``, coarsest first
  (3072 px matched at 640: 2.4 and 4.8; 1024 px: 1.6; an image of at most ``resize_max`` pixels: none);
- at each level the backbone's 1/2 fine map of each image is computed once (:meth:`SEM.fine_map`, cached,
  least recently used dropped beyond ``highres_cache_mb``), the 5x5 windows are sampled bilinearly around
  image 0's point (which stays where SEM put it, on its coarse grid) and image 1's current point, and image
  1's point moves by the heatmap's expectation (at most 4 pixels of that level per axis, i.e. a quarter of
  the previous level's window when the scale doubles);
- with ``highres_max_std`` > 0 a move is kept only where the heatmap is that peaked (std in window units, as
  ``max_fine_std``), elsewhere the point stays where the previous level put it; by default every move is kept
  (SEM's own ``max_fine_std`` filter has already dropped the matches it cannot localise).

Coordinates in and out are upright original-image pixels, pixel-centre origin (``sem_sfm.match``). Pairs
matched with image 1 turned by the rotation search are left at SEM's resolution (their windows would not be
aligned). The matches themselves (which pairs of points) do not change, only image 1's positions.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from .images import decode_gray, resize_gray, resized_size


def level_scales(factor: float, min_factor: float) -> list[float]:
    """The scales ``factor, factor / 2, ...`` (times SEM's input) that are at least ``min_factor``, ascending."""
    out = []
    s = float(factor)
    while s >= min_factor and s > 1.0:
        out.insert(0, s)
        s /= 2.0
    return out


def _rescale(points: np.ndarray, size_from: tuple[int, int], size_to: tuple[int, int]) -> np.ndarray:
    """``points (K, 2)`` from an image of ``size_from = (w, h)`` to one of ``size_to``, pixel-centre origin."""
    out = np.empty_like(points, dtype=np.float64)
    out[:, 0] = (points[:, 0] + 0.5) * (size_to[0] / size_from[0]) - 0.5
    out[:, 1] = (points[:, 1] + 0.5) * (size_to[1] / size_from[1]) - 0.5
    return out


class HighResFine:
    """The levels, the fine maps' cache and the per-pair refinement (one per :class:`sem_sfm.match.PairMatcher`).

    ``model``: SEM in eval mode; ``image_path``: the image folder; ``conf``: the run's ``MatchConfig``;
    ``device``: where the model runs.
    """

    def __init__(self, model, image_path: Path, conf, device: str):
        self.model = model
        self.image_path = Path(image_path)
        self.conf = conf
        self.device = device
        self.maps: OrderedDict[tuple, object] = OrderedDict()
        self.map_bytes = 0
        self.max_bytes = int(conf.highres_cache_mb) << 20
        self.counts = {"matches": 0, "moved": 0, "pairs": 0, "maps": 0}
        self.seconds = 0.0

    def _long_side(self, orig: tuple[int, int]) -> int:
        cap = int(self.conf.highres_max)
        return max(orig) if cap <= 0 else min(max(orig), cap)

    def scales(self, orig0, res0, orig1, res1) -> list[float]:
        """The pair's levels (scales of SEM's input), from the sizes ``(w, h)`` of its images."""
        f = max(self._long_side(orig0) / max(res0), self._long_side(orig1) / max(res1))
        return level_scales(f, float(self.conf.highres_min_factor))

    def _size(self, orig: tuple[int, int], res: tuple[int, int], scale: float) -> tuple[int, int]:
        """Image size ``(w, h)`` at ``scale`` times SEM's input, never above the original or ``highres_max``."""
        long_side = min(int(round(max(res) * scale)), self._long_side(orig))
        return resized_size(orig[0], orig[1], long_side)

    def _map(self, name: str, size: tuple[int, int]):
        """The fine map (channels last, fp16 on the CPU, the model's dtype on a GPU) of ``name`` at ``size``."""
        import torch

        key = (name, size)
        if key in self.maps:
            self.maps.move_to_end(key)
            return self.maps[key]
        img = decode_gray(self.image_path / name, apply_orientation=self.conf.exif_upright)
        img = resize_gray(img, size)
        t = torch.from_numpy(img.astype(np.float32) / 255.0)[None, None].to(self.device)
        with torch.inference_mode():
            fmap = self.model.fine_map(t)
        if fmap.device.type == "cpu":
            fmap = fmap.half()  # half the memory; samples are taken back to float32
        nbytes = fmap.element_size() * fmap.nelement()
        self.maps[key] = fmap
        self.map_bytes += nbytes
        self.counts["maps"] += 1
        while self.map_bytes > self.max_bytes and len(self.maps) > 1:
            _, old = self.maps.popitem(last=False)
            self.map_bytes -= old.element_size() * old.nelement()
        return fmap

    def refine(self, name0: str, name1: str, k0: np.ndarray, k1: np.ndarray, coarse0, coarse1,
               orig0: tuple[int, int], res0: tuple[int, int], orig1: tuple[int, int],
               res1: tuple[int, int]) -> np.ndarray:
        """Image 1's points of one pair refined at the levels: ``k0``/``k1 (K, 2)`` upright original pixels
        (pixel-centre origin), ``coarse0``/``coarse1 (K, C)`` the matches' coarse features -> ``(K, 2)``
        float32 (``k1`` itself where the pair has no level)."""
        import torch

        scales = self.scales(orig0, res0, orig1, res1)
        if not scales or len(k0) == 0:
            return k1
        t0 = time.time()
        max_std = float(self.conf.highres_max_std)
        p1 = k1.astype(np.float64).copy()
        moved = np.zeros(len(k1), dtype=bool)
        dev = self.device
        c0 = coarse0.to(dev).float()
        c1 = coarse1.to(dev).float()
        for s in scales:
            size0, size1 = self._size(orig0, res0, s), self._size(orig1, res1, s)
            m0, m1 = self._map(name0, size0), self._map(name1, size1)
            q0 = torch.from_numpy(_rescale(k0, orig0, size0)).float().to(dev)
            q1 = torch.from_numpy(_rescale(p1, orig1, size1)).float().to(dev)
            with torch.inference_mode():
                new1, std = self.model.refine_points(m0, m1, q0, q1, c0, c1)
            ok = torch.isfinite(new1).all(dim=1)
            if max_std > 0:
                ok &= std <= max_std
            ok = ok.cpu().numpy()
            back = _rescale(new1.double().cpu().numpy(), size1, orig1)
            p1[ok] = back[ok]
            moved |= ok
        self.counts["pairs"] += 1
        self.counts["matches"] += len(k1)
        self.counts["moved"] += int(moved.sum())
        self.seconds += time.time() - t0
        return p1.astype(np.float32)

    def stats(self) -> dict:
        return {**self.counts, "seconds": round(self.seconds, 3)}


def describe(stats: dict | None) -> str:
    """One line for the log: how many matches moved, on how many pairs, in what time."""
    if not stats or not stats.get("pairs"):
        return "high-resolution fine stage: no pair larger than SEM's input"
    share = 100.0 * stats["moved"] / max(1, stats["matches"])
    return (f"high-resolution fine stage: {stats['moved']} of {stats['matches']} matches moved ({share:.1f} %) on "
            f"{stats['pairs']} pairs, {stats['maps']} fine maps, {stats['seconds']:.1f} s")


__all__ = ["HighResFine", "level_scales", "describe"]

"""Fine refinement, as in LoFTR: windows at 1/2, one self+cross linear layer, soft-argmax with std.

For each coarse match (b, i, j) a ``w x w`` window (w = ``fine_window``, 5 by default) is cut from
the 1/2 feature map of each image, centred on the half-resolution pixel ``4 * cell`` (= input pixel
``8 * cell``, the coarse keypoint, see backbone.py for the geometry). The projected coarse features of
the match are merged into every window entry, one self+cross linear layer runs on the two windows,
and the centre feature of window 0 is correlated with window 1. The softmax heatmap's expectation
(in normalised window coordinates, [-1, 1]) and standard deviation refine image 1's point:
``keypoint1 = 8 * cell_j + offset * (w // 2) * 2`` input pixels. Image 0's point stays at the cell.

:meth:`FineRefinement.refine_points` is the same computation on windows centred on any sub-pixel points of
any 1/2 maps (bilinear samples, :func:`sample_windows`), given the coarse features of the matches: it runs
SEM's fine stage again on the images at a higher resolution (``sem_sfm.highres``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .transformer import SelfCrossBlock


def unfold_windows(feat: torch.Tensor, window: int, stride: int = 4) -> torch.Tensor:
    """``(B, C, H2, W2)`` -> ``(B, L, window*window, C)`` windows centred on pixels ``stride * cell``."""
    b, c = feat.shape[:2]
    win = F.unfold(feat, kernel_size=(window, window), stride=stride, padding=window // 2)
    return win.view(b, c, window * window, -1).permute(0, 3, 2, 1)


def gather_windows(feat: torch.Tensor, window: int, b_ids: torch.Tensor, cells: torch.Tensor,
                   stride: int = 4) -> torch.Tensor:
    """``unfold_windows(feat, window, stride)[b_ids, cells]`` without unfolding the whole map.

    ``feat (B, C, H2, W2)`` (any memory format), ``b_ids``/``cells (K,)`` long -> ``(K, window^2, C)``:
    the same values (pure gathers from the zero-padded map), only for the K requested cells.
    """
    b, c, h, w = feat.shape
    r = window // 2
    wc = -(-w // stride)  # columns of the cell grid (= unfold's output width for this padding)
    padded = F.pad(feat.permute(0, 2, 3, 1), (0, 0, r, r, r, r))  # (B, H2 + 2r, W2 + 2r, C)
    off = torch.arange(window, device=feat.device)
    ys = (cells // wc * stride)[:, None] + off[None]  # (K, window) padded rows
    xs = (cells % wc * stride)[:, None] + off[None]
    win = padded[b_ids[:, None, None], ys[:, :, None], xs[:, None, :]]  # (K, window, window, C)
    return win.reshape(-1, window * window, c)


def sample_windows(feat: torch.Tensor, centres: torch.Tensor, window: int) -> torch.Tensor:
    """``window x window`` windows of one 1/2 map, centred on sub-pixel points, sampled bilinearly.

    ``feat (Hm, Wm, C)`` channels-last map of one image (any float dtype), ``centres (K, 2)`` (x, y) in map
    pixels, pixel-centre origin (entry ``feat[v, u]`` sits at (u, v)) -> ``(K, window^2, C)`` float32, raster
    order, samples one map pixel apart, zero outside the map (as :func:`gather_windows`' zero padding: at
    integer centres the two give the same values).
    """
    hm, wm, c = feat.shape
    r = window // 2
    off = torch.arange(-r, r + 1, device=feat.device, dtype=torch.float32)
    gy, gx = torch.meshgrid(off, off, indexing="ij")
    xs = (centres[:, :1].float() + gx.reshape(1, -1)).reshape(-1)  # (K * w^2,)
    ys = (centres[:, 1:].float() + gy.reshape(1, -1)).reshape(-1)
    x0, y0 = torch.floor(xs), torch.floor(ys)
    ax, ay = (xs - x0)[:, None], (ys - y0)[:, None]
    x0, y0 = x0.long(), y0.long()
    flat = feat.reshape(hm * wm, c)
    out = torch.zeros((xs.shape[0], c), dtype=torch.float32, device=feat.device)
    for dx, dy, wgt in ((0, 0, (1 - ax) * (1 - ay)), (1, 0, ax * (1 - ay)), (0, 1, (1 - ax) * ay), (1, 1, ax * ay)):
        xi, yi = x0 + dx, y0 + dy
        inside = (xi >= 0) & (xi < wm) & (yi >= 0) & (yi < hm)
        idx = (yi.clamp(0, hm - 1) * wm + xi.clamp(0, wm - 1))
        out += flat[idx].float() * (wgt * inside[:, None])
    return out.view(centres.shape[0], window * window, c)


def spatial_expectation(heatmap: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Heatmap ``(K, w, w)`` summing to 1 -> expectation ``(K, 2)`` (x, y in [-1, 1]) and std ``(K,)``.

    The std is LoFTR's: sum over x and y of sqrt(variance), variance clamped at 1e-10.
    """
    k, h, w = heatmap.shape
    ys = torch.linspace(-1, 1, h, device=heatmap.device, dtype=heatmap.dtype)
    xs = torch.linspace(-1, 1, w, device=heatmap.device, dtype=heatmap.dtype)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    grid = torch.stack([gx, gy], dim=-1).reshape(1, h * w, 2)  # (1, w*w, 2)
    p = heatmap.reshape(k, h * w, 1)
    mean = (p * grid).sum(dim=1)  # (K, 2)
    var = (p * grid**2).sum(dim=1) - mean**2
    std = torch.sqrt(torch.clamp(var, min=1e-10)).sum(dim=-1)
    return mean, std


class FineRefinement(nn.Module):
    """LoFTR's FinePreprocess + fine LocalFeatureTransformer + FineMatching."""

    def __init__(self, d_model: int, d_fine: int, nhead: int, window: int, concat_coarse: bool = True):
        super().__init__()
        self.window = window
        self.concat_coarse = concat_coarse
        if concat_coarse:
            self.down_proj = nn.Linear(d_model, d_fine, bias=True)
            self.merge_feat = nn.Linear(2 * d_fine, d_fine, bias=True)
        self.block = SelfCrossBlock(d_fine, nhead, attention="linear")

    def forward(self, f2_0: torch.Tensor, f2_1: torch.Tensor, c0: torch.Tensor, c1: torch.Tensor,
                b_ids: torch.Tensor, i_ids: torch.Tensor, j_ids: torch.Tensor):
        """Refine K coarse matches.

        Args:
            f2_0, f2_1: 1/2 feature maps ``(B, Cf, H2, W2)`` of image 0 / 1.
            c0, c1: coarse (1/8) features after the coarse stage, ``(B, L, C)`` / ``(B, S, C)``.
            b_ids, i_ids, j_ids: ``(K,)`` long, pair index and flattened cell indexes.
        Returns:
            offsets ``(K, 2)`` in [-1, 1] window units (x, y) and std ``(K,)``.
        """
        w = self.window
        k = b_ids.numel()
        if k == 0:
            z = f2_0.new_zeros((0,))
            return f2_0.new_zeros((0, 2)), z
        if torch.is_grad_enabled():
            win0 = unfold_windows(f2_0, w)[b_ids, i_ids]  # (K, w*w, Cf)
            win1 = unfold_windows(f2_1, w)[b_ids, j_ids]
        else:  # inference: the same windows, gathered for the K matches only
            win0 = gather_windows(f2_0, w, b_ids, i_ids)
            win1 = gather_windows(f2_1, w, b_ids, j_ids)
        return self._heatmap(win0, win1, c0[b_ids, i_ids], c1[b_ids, j_ids])

    def refine_points(self, f2_0: torch.Tensor, f2_1: torch.Tensor, xy0: torch.Tensor, xy1: torch.Tensor,
                      coarse0: torch.Tensor, coarse1: torch.Tensor):
        """The fine stage on windows centred on sub-pixel points of one image pair's 1/2 maps.

        Args:
            f2_0, f2_1: channels-last 1/2 maps ``(Hm, Wm, Cf)`` of image 0 / 1 (any resolution, any float dtype).
            xy0, xy1: ``(K, 2)`` window centres (x, y) in map pixels, pixel-centre origin.
            coarse0, coarse1: ``(K, C)`` the matches' coarse features after the coarse stage (``c0[b, i]``).
        Returns:
            offsets ``(K, 2)`` in [-1, 1] window units (x, y) from ``xy1`` and std ``(K,)``, as :meth:`forward`.
        """
        if xy0.shape[0] == 0:
            return xy0.new_zeros((0, 2)), xy0.new_zeros((0,))
        w = self.window
        return self._heatmap(sample_windows(f2_0, xy0, w), sample_windows(f2_1, xy1, w), coarse0, coarse1)

    def _heatmap(self, win0, win1, coarse0, coarse1):
        """Windows ``(K, w*w, Cf)`` and coarse features ``(K, C)`` -> expectation and std of the heatmap."""
        w = self.window
        k = win0.shape[0]
        if self.concat_coarse:
            cc = self.down_proj(torch.cat([coarse0, coarse1], dim=0))  # (2K, Cf)
            cc0, cc1 = cc.split(k, dim=0)
            win0 = self.merge_feat(torch.cat([win0, cc0[:, None].expand_as(win0)], dim=-1))
            win1 = self.merge_feat(torch.cat([win1, cc1[:, None].expand_as(win1)], dim=-1))
        win0, win1 = self.block(win0, win1)
        centre = win0[:, (w * w) // 2]  # (K, Cf)
        sim = torch.einsum("kc,knc->kn", centre, win1) / centre.shape[-1] ** 0.5
        heat = torch.softmax(sim, dim=1).view(k, w, w)
        return spatial_expectation(heat)

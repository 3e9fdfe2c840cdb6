"""Sine positional encoding (LoFTR's PositionEncodingSine), computed for any grid size.

Channel layout, for ``d`` channels and ``k = 0 .. d/4 - 1``:
``pe[4k] = sin(x w_k)``, ``pe[4k+1] = cos(x w_k)``, ``pe[4k+2] = sin(y w_k)``, ``pe[4k+3] = cos(y w_k)``
with ``w_k = 10000^(-2k / (d/2))`` and ``x, y`` the 1-based column / row index of the token in its
own grid (LoFTR's convention). Each pyramid level uses its own grid index.
"""

from __future__ import annotations

import math

import torch
from torch import nn


def sine_encoding(d_model: int, h: int, w: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """Positional encoding ``(d_model, h, w)`` of an ``h x w`` grid."""
    if d_model % 4:
        raise ValueError(f"d_model={d_model} must be divisible by 4")
    y = torch.arange(1, h + 1, device=device, dtype=torch.float32)[:, None].expand(h, w)
    x = torch.arange(1, w + 1, device=device, dtype=torch.float32)[None, :].expand(h, w)
    k = torch.arange(0, d_model // 2, 2, device=device, dtype=torch.float32)
    div = torch.exp(k * (-math.log(10000.0) / (d_model // 2)))[:, None, None]  # (d/4, 1, 1)
    pe = torch.empty(d_model, h, w, device=device, dtype=torch.float32)
    pe[0::4] = torch.sin(x[None] * div)
    pe[1::4] = torch.cos(x[None] * div)
    pe[2::4] = torch.sin(y[None] * div)
    pe[3::4] = torch.cos(y[None] * div)
    return pe.to(dtype)


class PositionEncodingSine(nn.Module):
    """Adds the sine encoding to a feature map ``(B, C, H, W)``; no parameters, any size."""

    def __init__(self, d_model: int):
        super().__init__()
        if d_model % 4:
            raise ValueError(f"d_model={d_model} must be divisible by 4")
        self.d_model = d_model

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        return x + sine_encoding(self.d_model, h, w, device=x.device, dtype=x.dtype)[None]

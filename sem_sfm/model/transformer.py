"""LoFTR-style transformer layers: linear (elu+1) and vanilla (softmax) attention, self+cross blocks.

Layer (LoFTR's LoFTREncoderLayer): q, k, v linear maps without bias -> multi-head attention ->
merge linear -> LayerNorm -> MLP on concat[x, message] (2C -> 2C, ReLU, 2C -> C) -> LayerNorm ->
residual ``x + message``. Cross blocks update image 0 first; image 1 then attends to the updated
image 0 (as in LoFTR's code).

Masks are boolean, True = a real token (padding is False). Padded queries still get an output
(their value is never used); padded keys are never attended to.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def linear_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                     q_mask: torch.Tensor | None = None, kv_mask: torch.Tensor | None = None,
                     eps: float = 1e-6) -> torch.Tensor:
    """Katharopoulos et al. linear attention with phi(x) = elu(x) + 1.

    q ``(B, L, H, D)``, k and v ``(B, S, H, D)``, masks ``(B, L)`` / ``(B, S)`` -> ``(B, L, H, D)``.
    """
    q = F.elu(q) + 1
    k = F.elu(k) + 1
    if q_mask is not None:
        q = q * q_mask[:, :, None, None].to(q.dtype)
    if kv_mask is not None:
        k = k * kv_mask[:, :, None, None].to(k.dtype)
        v = v * kv_mask[:, :, None, None].to(v.dtype)
    s = v.shape[1]
    v = v / s  # LoFTR's scaling for numerical range; cancels in the ratio below
    kv = torch.einsum("bshd,bshv->bhdv", k, v)  # (B, H, D, D)
    z = 1.0 / (torch.einsum("blhd,bhd->blh", q, k.sum(dim=1)) + eps)  # (B, L, H)
    return torch.einsum("blhd,bhdv,blh->blhv", q, kv, z) * s


def full_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor,
                   q_mask: torch.Tensor | None = None, kv_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Softmax attention, q ``(B, L, H, D)``, k/v ``(B, S, H, D)`` -> ``(B, L, H, D)``.

    Uses ``scaled_dot_product_attention`` (no stored probability matrix on fused kernels). A key
    mask keeps padded keys out; ``q_mask`` is accepted for symmetry (queries are independent).
    """
    q, k, v = (t.transpose(1, 2) for t in (q, k, v))  # (B, H, *, D)
    mask = None
    if kv_mask is not None and not bool(kv_mask.all()):
        mask = kv_mask[:, None, None, :]  # (B, 1, 1, S)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return out.transpose(1, 2)


class EncoderLayer(nn.Module):
    """One LoFTR encoder layer; ``attention`` is "linear" or "full"."""

    def __init__(self, d_model: int, nhead: int, attention: str = "linear"):
        super().__init__()
        if attention not in ("linear", "full"):
            raise ValueError(f"attention must be 'linear' or 'full', got {attention!r}")
        self.nhead = nhead
        self.dim = d_model // nhead
        self.attention = attention
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(
            nn.Linear(d_model * 2, d_model * 2, bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(d_model * 2, d_model, bias=False),
        )
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, source: torch.Tensor,
                x_mask: torch.Tensor | None = None, source_mask: torch.Tensor | None = None) -> torch.Tensor:
        """x ``(B, L, C)`` attends to source ``(B, S, C)``; returns the updated x ``(B, L, C)``."""
        b = x.shape[0]
        q = self.q_proj(x).view(b, -1, self.nhead, self.dim)
        k = self.k_proj(source).view(b, -1, self.nhead, self.dim)
        v = self.v_proj(source).view(b, -1, self.nhead, self.dim)
        attn = linear_attention if self.attention == "linear" else full_attention
        msg = attn(q, k, v, x_mask, source_mask).reshape(b, -1, self.nhead * self.dim)
        msg = self.norm1(self.merge(msg))
        msg = self.norm2(self.mlp(torch.cat([x, msg], dim=-1)))
        return x + msg


class SelfCrossBlock(nn.Module):
    """Self attention on both images, then cross attention (image 0 first, then image 1)."""

    def __init__(self, d_model: int, nhead: int, attention: str = "linear", self_attention: bool = True):
        super().__init__()
        self.self_layer = EncoderLayer(d_model, nhead, attention) if self_attention else None
        self.cross_layer = EncoderLayer(d_model, nhead, attention)

    def forward(self, f0: torch.Tensor, f1: torch.Tensor,
                m0: torch.Tensor | None = None, m1: torch.Tensor | None = None):
        """f0 ``(B, L, C)``, f1 ``(B, S, C)``, masks ``(B, L)`` / ``(B, S)`` -> updated (f0, f1)."""
        if self.self_layer is not None:
            f0 = self.self_layer(f0, f0, m0, m0)
            f1 = self.self_layer(f1, f1, m1, m1)
        f0 = self.cross_layer(f0, f1, m0, m1)
        f1 = self.cross_layer(f1, f0, m1, m0)
        return f0, f1

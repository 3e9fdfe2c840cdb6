"""Structured Feature Extractor (SEM paper, Sec. 3.3): anchors, relative-position features, fusion.

Anchors are ``N_A`` confident correspondences (the caller passes the mutual nearest
neighbours with confidence above ``sigma_h`` as ``valid``); anchor ``k`` is the same
correspondence in both images (design rule 4), so image 0 uses ``anchors0`` and image 1
``anchors1`` with the same order. For a point ``(x, y)`` the structured feature is

    dX_k = x - x_k,  dY_k = y - y_k,  D_k = sqrt(dX_k^2 + dY_k^2)   (k = 1..N_A)
    r = [dX_1..dX_NA, dY_1..dY_NA, D_1..D_NA] / L1-norm                (3 N_A values)

``normalization="joint"`` (the default, design rule 4) divides the whole 3 N_A vector by its L1
norm, so ``r`` is unchanged when the image (point and anchors) is scaled. The paper's Eq. 4
normalises each of the three parts separately (``normalization="per_part"``); then the
distance part is also unchanged under rotation. Under joint normalisation a rotation keeps
the distance part's *direction* (all D_k scale by one common factor) but not its values,
because the |dX| + |dY| share of the norm changes. Invalid anchors contribute 0.

Coordinates may be in any unit (pixels or grid cells); the features are scale-free.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn

__all__ = ["select_anchors", "structured_features", "StructuredFusion"]


@torch.no_grad()
def select_anchors(
    pts0: torch.Tensor,
    pts1: torch.Tensor,
    conf: torch.Tensor,
    valid: torch.Tensor,
    num_anchors: int = 32,
    training: bool = False,
    generator: Optional[torch.Generator] = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Choose ``num_anchors`` anchor correspondences per pair.

    Training: uniform random sample (without replacement) of the valid matches, as the paper
    says ("randomly select N_A pairs"), drawn from ``generator``.
    Test (``training=False``): deterministic and spread out: farthest-point sampling in
    image 0 starting from the most confident match (ties: lowest index).

    Args:
        pts0, pts1: (B, M, 2) matched coordinates in images 0 and 1.
        conf: (B, M) match confidences. valid: (B, M) bool, candidate anchors.
    Returns:
        anchors0 (B, NA, 2), anchors1 (B, NA, 2) (zeros where invalid), anchor_valid (B, NA)
        bool: False for slots beyond the number of valid matches.
    """
    B, M, _ = pts0.shape
    NA = int(num_anchors)
    dev = pts0.device
    valid = valid.to(torch.bool)
    if M == 0:
        z = pts0.new_zeros(B, NA, 2)
        return z, z.clone(), torch.zeros(B, NA, dtype=torch.bool, device=dev)
    bi = torch.arange(B, device=dev)
    if training:
        gdev = generator.device if generator is not None else dev
        keys = torch.rand(B, M, generator=generator, device=gdev).to(dev)
        keys = torch.where(valid, keys, torch.full_like(keys, -1.0))
        k = min(NA, M)
        idx = keys.topk(k, dim=1).indices  # (B, k)
    else:
        k = min(NA, M)
        p = pts0.to(torch.float32)
        c = torch.where(valid, conf.to(torch.float32), torch.full_like(conf, -float("inf"), dtype=torch.float32))
        first = c.argmax(1)  # (B,)
        idx = torch.empty(B, k, dtype=torch.long, device=dev)
        idx[:, 0] = first
        mind = (p - p[bi, first][:, None]).norm(dim=-1)  # (B, M)
        mind = torch.where(valid, mind, torch.full_like(mind, -1.0))
        for t in range(1, k):
            nxt = mind.argmax(1)
            idx[:, t] = nxt
            d = (p - p[bi, nxt][:, None]).norm(dim=-1)
            mind = torch.where(valid, torch.minimum(mind, d), mind)
            mind[bi, nxt] = -1.0
    taken = valid.gather(1, idx)  # (B, k)
    if not training:
        # FPS repeats nothing while valid points remain; once they run out it picks
        # leftovers: a slot is valid only if it is one of the first n_valid picks.
        n_valid = valid.sum(1, keepdim=True)
        taken = taken & (torch.arange(k, device=dev)[None] < n_valid)
    a0 = torch.where(taken[..., None], pts0[bi[:, None], idx], torch.zeros_like(pts0[:, :1]))
    a1 = torch.where(taken[..., None], pts1[bi[:, None], idx], torch.zeros_like(pts1[:, :1]))
    if k < NA:
        pad = NA - k
        a0 = torch.cat([a0, a0.new_zeros(B, pad, 2)], 1)
        a1 = torch.cat([a1, a1.new_zeros(B, pad, 2)], 1)
        taken = torch.cat([taken, taken.new_zeros(B, pad)], 1)
    return a0, a1, taken


def structured_features(
    coords: torch.Tensor,
    anchors: torch.Tensor,
    anchor_valid: torch.Tensor,
    normalization: str = "joint",
    eps: float = 1e-8,
) -> torch.Tensor:
    """Relative-position ("structured") feature of every point w.r.t. the anchors.

    Args:
        coords: (B, L, 2) point coordinates; anchors: (B, NA, 2) in the same image and units;
        anchor_valid: (B, NA) bool.
        normalization: "joint" (L1 over the whole 3 NA vector) or "per_part" (paper Eq. 4).
    Returns:
        (B, L, 3 NA): ``[dX (NA), dY (NA), D (NA)]`` L1-normalised per point; all zeros for a
        point with no valid anchor (or sitting on every anchor).
    """
    if normalization not in ("joint", "per_part"):
        raise ValueError(f"normalization must be 'joint' or 'per_part', got {normalization!r}")
    av = anchor_valid.to(coords.dtype)[:, None, :]  # (B, 1, NA)
    d = coords[:, :, None, :] - anchors[:, None, :, :].to(coords.dtype)  # (B, L, NA, 2)
    dx = d[..., 0] * av
    dy = d[..., 1] * av
    dist = torch.sqrt(dx * dx + dy * dy + eps * eps) * av - eps * av  # smooth at 0, exact 0 there
    if normalization == "joint":
        r = torch.cat([dx, dy, dist], dim=-1)  # (B, L, 3NA)
        return r / r.abs().sum(-1, keepdim=True).clamp_min(eps)
    parts = [p / p.abs().sum(-1, keepdim=True).clamp_min(eps) for p in (dx, dy, dist)]
    return torch.cat(parts, dim=-1)


class StructuredFusion(nn.Module):
    """Fuse appearance and structured features: ``feat + MLP(concat(feat, r * 3 NA))``.

    The structured feature is multiplied by ``3 * num_anchors`` (a fixed constant, so the
    invariances hold) to give entries of order 1 next to the appearance features.
    MLP: Linear(C + 3 NA -> hidden) - ReLU - Linear(hidden -> C); ``hidden`` defaults to 2 C.
    """

    def __init__(self, d_model: int, num_anchors: int = 32, hidden: Optional[int] = None):
        super().__init__()
        hidden = hidden or 2 * d_model
        self.d_model, self.num_anchors = d_model, num_anchors
        self.r_scale = float(3 * num_anchors)
        self.mlp = nn.Sequential(
            nn.Linear(d_model + 3 * num_anchors, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, d_model),
        )

    def forward(self, feat: torch.Tensor, r: torch.Tensor) -> torch.Tensor:
        """feat (B, L, C), r (B, L, 3 NA) -> (B, L, C)."""
        if r.shape[-1] != 3 * self.num_anchors:
            raise ValueError(f"structured feature has {r.shape[-1]} channels, expected {3 * self.num_anchors}")
        return feat + self.mlp(torch.cat([feat, r.to(feat.dtype) * self.r_scale], dim=-1))

"""Batched robust fundamental-matrix estimation in torch (no gradient).

SEM's iterative coarse stage fits a fundamental matrix to the confident matches of every
pair in a batch at every iteration, so the estimate must run on the model's device, in one
batched call, deterministically given a random generator. This module is that estimator:

1. Hartley normalisation of each image's valid points (centroid to 0, mean distance sqrt(2)).
2. ``num_hypotheses`` minimal samples of 8 matches per pair, drawn without replacement with
   probability proportional to the match weights (guided sampling, Gumbel top-k).
3. Each sample solved by the 8-point algorithm in float64 (the null vector of A^T A by
   ``torch.linalg.eigh``), rank 2 enforced by SVD, de-normalised.
4. Every hypothesis scored on all valid matches with the MSAC cost (truncated squared
   Sampson distance, weighted); the best hypothesis per pair wins.
5. Local optimisation: a weighted 8-point refit on the inliers, each residual divided by its
   Sampson denominator under the current F (iteratively reweighted least squares, so the
   refit minimises the Sampson error), ``refit_iterations`` times, kept where it lowers the
   cost.
6. Fallback checks, reported per pair in ``reason`` (see :class:`FallbackReason`).

Conventions: points are ``(x, y)`` pixel coordinates (any consistent origin; SEM uses the
pixel-centre origin), ``F`` maps image-0 points to image-1 lines: ``x1^T F x0 = 0``, which is
OpenCV's ``findFundamentalMat(points0, points1)`` convention. ``F`` has unit Frobenius norm.
The Sampson *distance* returned by :func:`sampson_distance` is the square root of the
Sampson error, in the points' units (pixels), and ``threshold`` is compared with it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import NamedTuple, Optional

import torch

__all__ = [
    "FallbackReason",
    "FundamentalConfig",
    "FundamentalResult",
    "estimate_fundamental",
    "sampson_distance",
    "scale_fundamental",
]


class FallbackReason(enum.IntEnum):
    """Why a pair's fundamental matrix is not usable (``reason`` codes); 0 means usable."""

    OK = 0
    TOO_FEW_POINTS = 1  # fewer than ``min_points`` valid matches: nothing was estimated
    TOO_FEW_INLIERS = 2  # the best model has fewer than ``min_inliers`` inliers
    LOW_INLIER_RATIO = 3  # inliers / valid matches below ``min_inlier_ratio``
    DEGENERATE = 4  # non-finite solve, or the inliers do not determine F (e.g. a plane)


@dataclass(frozen=True)
class FundamentalConfig:
    """Settings of :func:`estimate_fundamental` (keyword arguments of the same names)."""

    threshold: float = 1.0  # inlier threshold on the Sampson distance, in the points' units (px)
    num_hypotheses: int = 128  # minimal 8-point samples per pair
    min_points: int = 16  # fewer valid matches than this -> TOO_FEW_POINTS (design rule 3)
    min_inliers: int = 8  # fewer inliers than this -> TOO_FEW_INLIERS
    min_inlier_ratio: float = 0.3  # inliers / valid below this -> LOW_INLIER_RATIO
    refit_iterations: int = 5  # Sampson-weighted least-squares refits on the inliers (converged by ~5)
    # DEGENERATE when the second-smallest eigenvalue of the (normalised, weighted) inlier
    # system is so small that a second, independent F fits the inliers with an RMS algebraic
    # residual below degenerate_ratio * threshold (in normalised units): planes, lines.
    # Measured on rendered 640x480 pairs with noise ~ threshold / 2 (uniform +-4 px at 8 px,
    # i.e. 1/8-grid quantisation): a plane gives 0.29, depth range 10-12 m 0.33, 8-12 m 0.55,
    # 4-12 m 1.1-1.5. For a plane the ratio is about 1.2 * noise std / threshold, so planes are
    # detected when the threshold is >= 3x the noise std (true of the 1/8-grid use: std 2.3 px,
    # threshold 8 px), not when it is set tight (2x). A plane plus a few outliers that happen
    # to pass the threshold is not detected either (harmless for the band: every F of the
    # planar family F = [e']x H keeps the plane's matches on their epipolar lines).
    degenerate_ratio: float = 0.4


class FundamentalResult(NamedTuple):
    """Output of :func:`estimate_fundamental`.

    F: (B, 3, 3) float32 (dtype of the input points), ``x1^T F x0 = 0``, unit Frobenius norm;
       zeros where ``reason == TOO_FEW_POINTS``; meaningful only where ``ok``.
    inliers: (B, N) bool, the inliers of ``F`` (always a subset of ``valid``).
    ok: (B,) bool, ``reason == 0``.
    reason: (B,) int64 :class:`FallbackReason` codes.
    num_inliers: (B,) int64.
    """

    F: torch.Tensor
    inliers: torch.Tensor
    ok: torch.Tensor
    reason: torch.Tensor
    num_inliers: torch.Tensor


def _hom(p: torch.Tensor) -> torch.Tensor:
    """(..., 2) -> (..., 3) homogeneous with 1 appended."""
    return torch.cat([p, torch.ones_like(p[..., :1])], dim=-1)


def sampson_distance(F: torch.Tensor, pts0: torch.Tensor, pts1: torch.Tensor) -> torch.Tensor:
    """Sampson distance (square root of the Sampson error) of matches under ``F``.

    Args:
        F: (B, 3, 3) or (B, H, 3, 3) with ``x1^T F x0 = 0``.
        pts0, pts1: (B, N, 2) matched points in images 0 and 1.
    Returns:
        (B, N) (or (B, H, N)) distances in the points' units; ``inf`` where both epipolar
        lines are undefined (zero gradient), never NaN.
    """
    x0 = _hom(pts0.to(F.dtype))  # (B, N, 3)
    x1 = _hom(pts1.to(F.dtype))
    if F.dim() == 4:
        x0 = x0[:, None]
        x1 = x1[:, None]
    Fx0 = x0 @ F.transpose(-1, -2)  # (.., N, 3): rows are F x0 (lines in image 1)
    Ftx1 = x1 @ F  # (.., N, 3): rows are F^T x1 (lines in image 0)
    e = (x1 * Fx0).sum(-1)  # (.., N) epipolar residual x1^T F x0
    den = Fx0[..., 0] ** 2 + Fx0[..., 1] ** 2 + Ftx1[..., 0] ** 2 + Ftx1[..., 1] ** 2
    d = e.abs() / den.clamp_min(torch.finfo(F.dtype).tiny).sqrt()
    return torch.where(den > 0, d, torch.full_like(d, float("inf")))


def scale_fundamental(F: torch.Tensor, scale0: float, scale1: float) -> torch.Tensor:
    """Express ``F`` in rescaled coordinates ``x' = x * scale`` (e.g. pixels -> 1/8 grid: 1/8).

    If ``x1^T F x0 = 0`` in the old units, the result ``F'`` satisfies ``x1'^T F' x0' = 0``;
    point-to-line distances scale with ``scale1`` (image 1 lines). Unit Frobenius norm.
    """
    S0inv = torch.diag(torch.tensor([1.0 / scale0, 1.0 / scale0, 1.0], dtype=F.dtype, device=F.device))
    S1inv = torch.diag(torch.tensor([1.0 / scale1, 1.0 / scale1, 1.0], dtype=F.dtype, device=F.device))
    Fs = S1inv @ F @ S0inv
    return Fs / torch.linalg.matrix_norm(Fs, keepdim=True).clamp_min(1e-300)


def _normalisation(pts: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Hartley normalisation (B, 3, 3) float64 from the valid points (B, N, 2)."""
    w = valid.to(torch.float64)
    n = w.sum(1).clamp_min(1.0)  # (B,)
    p = pts.to(torch.float64)
    c = (p * w[..., None]).sum(1) / n[:, None]  # (B, 2)
    dist = ((p - c[:, None]).norm(dim=-1) * w).sum(1) / n  # (B,)
    s = (2.0**0.5) / dist.clamp_min(1e-12)
    T = torch.zeros(pts.shape[0], 3, 3, dtype=torch.float64, device=pts.device)
    T[:, 0, 0] = s
    T[:, 1, 1] = s
    T[:, 0, 2] = -s * c[:, 0]
    T[:, 1, 2] = -s * c[:, 1]
    T[:, 2, 2] = 1.0
    return T


def _design_rows(x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
    """8-point design rows (..., 9) for homogeneous (..., 3) points: a . vec(F) = x1^T F x0."""
    return (x1[..., :, None] * x0[..., None, :]).flatten(-2)


def _solve(AtA: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Null vectors of symmetric (..., 9, 9) systems -> (F (..., 3, 3) rank 2, eigenvalues (..., 9))."""
    # Scale each system to unit trace so eigh's tolerance is relative.
    tr = AtA.diagonal(dim1=-2, dim2=-1).sum(-1).clamp_min(1e-300)
    evals, evecs = torch.linalg.eigh(AtA / tr[..., None, None])
    f = evecs[..., :, 0].reshape(*AtA.shape[:-2], 3, 3)
    U, S, Vh = torch.linalg.svd(f)
    S = torch.stack([S[..., 0], S[..., 1], torch.zeros_like(S[..., 2])], dim=-1)
    F = U @ (S[..., :, None] * Vh)
    return F, evals * tr[..., None]


def _denormalise(Fn: torch.Tensor, T0: torch.Tensor, T1: torch.Tensor) -> torch.Tensor:
    """F = T1^T Fn T0, unit Frobenius norm. Fn (B, [H,] 3, 3), T (B, 3, 3)."""
    if Fn.dim() == 4:
        T0 = T0[:, None]
        T1 = T1[:, None]
    F = T1.transpose(-1, -2) @ Fn @ T0
    return F / torch.linalg.matrix_norm(F, keepdim=True).clamp_min(1e-300)


def _msac_cost(d: torch.Tensor, w: torch.Tensor, valid: torch.Tensor, thr: float) -> torch.Tensor:
    """Weighted truncated squared distance (..., N) -> (...), invalid matches excluded."""
    d2 = torch.nan_to_num(d, nan=float("inf")).square().clamp_max(thr * thr)
    return (d2 * w * valid).sum(-1)


@torch.no_grad()
def estimate_fundamental(
    pts0: torch.Tensor,
    pts1: torch.Tensor,
    weights: Optional[torch.Tensor] = None,
    valid: Optional[torch.Tensor] = None,
    *,
    threshold: float = FundamentalConfig.threshold,
    num_hypotheses: int = FundamentalConfig.num_hypotheses,
    generator: Optional[torch.Generator] = None,
    min_points: int = FundamentalConfig.min_points,
    min_inliers: int = FundamentalConfig.min_inliers,
    min_inlier_ratio: float = FundamentalConfig.min_inlier_ratio,
    refit_iterations: int = FundamentalConfig.refit_iterations,
    degenerate_ratio: float = FundamentalConfig.degenerate_ratio,
    max_elements: int = 1 << 22,
) -> FundamentalResult:
    """Robust fundamental matrix of every pair in a batch (weighted guided RANSAC + refit).

    Args:
        pts0, pts1: (B, N, 2) matched points (pixels, or any consistent unit).
        weights: (B, N) non-negative match weights (e.g. confidences); ``None`` = all ones.
            Used for guided sampling, MSAC scoring and the least-squares refit.
        valid: (B, N) bool, which matches exist (padding is False); ``None`` = all.
        threshold: inlier threshold on the Sampson distance, in the points' units.
        num_hypotheses: minimal samples per pair.
        generator: torch random generator (any device); the result is deterministic given it.
        min_points, min_inliers, min_inlier_ratio, refit_iterations, degenerate_ratio:
            see :class:`FundamentalConfig`.
        max_elements: hypotheses are scored in chunks of about this many (pair, hypothesis,
            match) entries to bound memory.
    Returns:
        :class:`FundamentalResult`.
    """
    B, N, _ = pts0.shape
    dev = pts0.device
    out_dtype = pts0.dtype if pts0.is_floating_point() else torch.float32
    if valid is None:
        valid = torch.ones(B, N, dtype=torch.bool, device=dev)
    valid = valid.to(torch.bool) & torch.isfinite(pts0).all(-1) & torch.isfinite(pts1).all(-1)
    if weights is None:
        weights = torch.ones(B, N, device=dev)
    w = torch.nan_to_num(weights.to(torch.float64), nan=0.0, posinf=0.0).clamp_min(0.0) * valid
    # A pair whose valid matches all weigh 0 is treated as unweighted.
    w = torch.where(w.sum(1, keepdim=True) > 0, w, valid.to(torch.float64))
    n_valid = valid.sum(1)  # (B,)
    reason = torch.zeros(B, dtype=torch.long, device=dev)
    too_few = n_valid < max(min_points, 8)
    reason[too_few] = FallbackReason.TOO_FEW_POINTS
    if N < 8 or B == 0:
        F = torch.zeros(B, 3, 3, dtype=out_dtype, device=dev)
        inl = torch.zeros(B, N, dtype=torch.bool, device=dev)
        reason[:] = FallbackReason.TOO_FEW_POINTS
        return FundamentalResult(F, inl, reason == 0, reason, inl.sum(1))

    # ---- normalisation ----
    T0 = _normalisation(pts0, valid)
    T1 = _normalisation(pts1, valid)
    x0n = _hom(pts0.to(torch.float64)) @ T0.transpose(-1, -2)  # (B, N, 3)
    x1n = _hom(pts1.to(torch.float64)) @ T1.transpose(-1, -2)
    x0n = torch.where(valid[..., None], x0n, torch.zeros_like(x0n))
    x1n = torch.where(valid[..., None], x1n, torch.zeros_like(x1n))
    p0 = torch.where(valid[..., None], pts0.to(torch.float64), torch.zeros_like(x0n[..., :2]))
    p1 = torch.where(valid[..., None], pts1.to(torch.float64), torch.zeros_like(x1n[..., :2]))

    # ---- guided minimal samples: Gumbel top-8 on log(weight), valid matches only ----
    H = max(1, int(num_hypotheses))
    gdev = generator.device if generator is not None else dev
    u = torch.rand(B, H, N, generator=generator, device=gdev, dtype=torch.float64).to(dev)
    gumbel = -torch.log(-torch.log(u.clamp(1e-300, 1.0 - 1e-16)))
    # Weightless valid matches still get a (tiny) chance; invalid ones never.
    logw = torch.where(valid, torch.log(w.clamp_min(1e-12)), torch.full_like(w, -1e300))
    keys = torch.where(valid[:, None], logw[:, None] + gumbel, torch.full_like(gumbel, -float("inf")))
    idx = keys.topk(8, dim=-1).indices  # (B, H, 8)
    bi = torch.arange(B, device=dev)[:, None, None]
    A = _design_rows(x0n[bi, idx], x1n[bi, idx])  # (B, H, 8, 9)
    Fn, _ = _solve(A.transpose(-1, -2) @ A)  # (B, H, 3, 3)
    Fh = _denormalise(Fn, T0, T1)  # (B, H, 3, 3) pixel units

    # ---- MSAC scoring in chunks of hypotheses ----
    chunk = max(1, max_elements // max(1, B * N))
    costs = []
    for h0 in range(0, H, chunk):
        d = sampson_distance(Fh[:, h0 : h0 + chunk], p0, p1)  # (B, h, N)
        costs.append(_msac_cost(d, w[:, None], valid[:, None], threshold))
    cost = torch.cat(costs, 1)  # (B, H)
    cost = torch.where(torch.isfinite(Fh).flatten(-2).all(-1), cost, torch.full_like(cost, float("inf")))
    best = cost.argmin(1)  # (B,)
    F = Fh[torch.arange(B, device=dev), best]  # (B, 3, 3)
    best_cost = cost[torch.arange(B, device=dev), best]

    # ---- local optimisation: weighted refit on the inliers ----
    a = _design_rows(x0n, x1n)  # (B, N, 9)

    def refit(Fcur: torch.Tensor, sampson_weights: bool = True):
        """Weighted 8-point on the inliers of Fcur -> (F, eigenvalues (B, 9), weight sum (B,))."""
        inl = valid & (sampson_distance(Fcur, p0, p1) <= threshold)
        ww = w * inl
        if sampson_weights:
            # Iteratively reweighted least squares: dividing each algebraic residual by its
            # Sampson denominator (under the current F, normalised units) makes the refit
            # minimise the Sampson error rather than the algebraic one.
            Fn_cur = torch.linalg.inv(T1).transpose(-1, -2) @ Fcur @ torch.linalg.inv(T0)
            Fn_cur = Fn_cur / torch.linalg.matrix_norm(Fn_cur, keepdim=True).clamp_min(1e-300)
            l1 = x0n @ Fn_cur.transpose(-1, -2)
            l0 = x1n @ Fn_cur
            den = l1[..., 0] ** 2 + l1[..., 1] ** 2 + l0[..., 0] ** 2 + l0[..., 1] ** 2
            den = den / (den * ww).sum(1, keepdim=True).clamp_min(1e-300) * ww.sum(1, keepdim=True)
            ww = ww / den.clamp_min(1e-6)
        AtA = (a * ww[..., None]).transpose(-1, -2) @ a  # (B, 9, 9)
        Fn_r, evals = _solve(AtA)
        return _denormalise(Fn_r, T0, T1), evals, ww.sum(1)

    for _ in range(max(0, int(refit_iterations))):
        Fr, _, _ = refit(F)
        cr = _msac_cost(sampson_distance(Fr, p0, p1), w, valid, threshold)
        better = torch.isfinite(Fr).flatten(1).all(1) & (cr < best_cost)
        F = torch.where(better[:, None, None], Fr, F)
        best_cost = torch.where(better, cr, best_cost)

    inliers = valid & (sampson_distance(F, p0, p1) <= threshold)
    num_inliers = inliers.sum(1)

    # ---- degeneracy: does a second, independent F fit the inliers about as well? ----
    _, evals, wsum = refit(F, sampson_weights=False)
    scale = 0.5 * (T0[:, 0, 0] + T1[:, 0, 0])  # px -> normalised units
    rms2 = (evals[:, 1].clamp_min(0.0) / wsum.clamp_min(1e-300)).sqrt()
    degenerate = (rms2 < degenerate_ratio * threshold * scale) | ~torch.isfinite(F).flatten(1).all(1)

    fallback = torch.zeros_like(reason)
    fallback = torch.where(degenerate, torch.full_like(reason, FallbackReason.DEGENERATE), fallback)
    ratio = num_inliers.to(torch.float64) / n_valid.clamp_min(1).to(torch.float64)
    fallback = torch.where(ratio < min_inlier_ratio, torch.full_like(reason, FallbackReason.LOW_INLIER_RATIO), fallback)
    fallback = torch.where(num_inliers < min_inliers, torch.full_like(reason, FallbackReason.TOO_FEW_INLIERS), fallback)
    reason = torch.where(too_few, reason, fallback)

    F = torch.where(too_few[:, None, None] | ~torch.isfinite(F), torch.zeros_like(F), F)
    inliers = inliers & ~too_few[:, None]
    return FundamentalResult(F.to(out_dtype), inliers, reason == 0, reason, inliers.sum(1))

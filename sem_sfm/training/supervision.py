"""Ground truth for SEM training, shared by every data source (LoFTR-style).

Conventions
-----------
* Pixel coordinates are **pixel-centre origin**: the centre of pixel (row 0, col 0) is (x, y) = (0, 0),
  the image spans [-0.5, W-0.5] x [-0.5, H-0.5]. Intrinsics ``K`` map camera points to these coordinates
  (a COLMAP / MegaDepth ``K`` has the corner origin: subtract 0.5 from cx, cy first; the loaders do).
* ``T_0to1`` is cam1_from_cam0: ``X1 = R @ X0 + t``.
* Coarse grid (stride ``scale``, default 8): cell ``i = iy * w_c + ix`` is centred on pixel
  ``(8 ix, 8 iy)``: its location is ``scale * ix + grid_offset`` (``grid_offset`` defaults to
  :data:`GRID_OFFSET`, i.e. the same point where SEM's fine stage centres its 5x5 window; see
  :func:`coarse_grid`).

Pipeline
--------
1. :func:`warp_depth` / :func:`warp_homography` warp the coarse grid of image 0 into image 1 (and the grid of
   image 1 back into image 0) and say which points are valid (surface present, in front of the camera,
   inside the other image, depth-consistent, i.e. not occluded).
2. :func:`coarse_matches_from_warps` rounds each warped point to a cell of the other image and keeps the
   cycle-consistent pairs (i -> j -> i): the GT coarse matches ``(b, i, j)``.
3. :func:`fine_targets` turns a warped point into LoFTR's fine target: the offset of the true position from
   the window centre of cell j, normalised so that the 5x5 window at 1/2 resolution spans [-1, 1].

Everything is batched torch; no gradients flow through supervision.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

#: Location of coarse cell (ix, iy) inside the image, in pixel-centre coordinates:
#: ``(scale * ix + GRID_OFFSET, scale * iy + GRID_OFFSET)``. SEM's backbone (``sem_sfm/model/backbone.py``)
#: downsamples with stride-2 "same"-padded convolutions, so feature (u, v) of the stride-s map is centred on
#: input pixel (s*u, s*v); the fine stage's 5x5 window of coarse cell j is centred on 1/2-feature 4*j, i.e.
#: pixel 8*j as well. Coarse ground truth and fine targets therefore share this one grid.
GRID_OFFSET = 0.0


@dataclass(frozen=True)
class SupervisionConfig:
    """Settings of the ground-truth construction (documented defaults follow LoFTR)."""

    scale: int = 8  # coarse stride in pixels (the 1/8 grid)
    fine_scale: int = 2  # stride of the fine map (1/2 resolution)
    fine_window: int = 5  # fine window size in fine-map pixels (5x5)
    grid_offset: float = GRID_OFFSET  # location of cell 0 in pixel-centre coords (see GRID_OFFSET)
    depth_rel_tol: float = 0.2  # occlusion check: |z_proj - depth1(p1)| / depth1(p1) must be below this
    border_cells: int = 0  # GT matches whose cell lies within this many cells of the border are dropped


def coarse_grid(h_c: int, w_c: int, scale: int = 8, offset: float = GRID_OFFSET, device=None) -> torch.Tensor:
    """Pixel locations of the coarse cells, raster order: (h_c*w_c, 2) float32 (x, y)."""
    ys, xs = torch.meshgrid(
        torch.arange(h_c, device=device, dtype=torch.float32),
        torch.arange(w_c, device=device, dtype=torch.float32),
        indexing="ij",
    )
    return torch.stack([xs, ys], -1).reshape(-1, 2) * scale + offset


def sample_inverse_depth(depth: torch.Tensor, points: torch.Tensor, rel_tol: float = 0.2):
    """Bilinear sample of ``depth`` at sub-pixel ``points``, interpolating inverse depth.

    Inverse depth is affine in pixel coordinates on a plane, so this is exact for planar patches.

    Args:
        depth: (B, H, W) depth (0 = no surface).
        points: (B, N, 2) pixel-centre coordinates (x, y).
        rel_tol: the four neighbours must agree within this relative depth (else the point sits on a
            depth discontinuity and is invalid).
    Returns:
        z: (B, N) depth at the points (0 where invalid); valid: (B, N) bool.
    """
    B, H, W = depth.shape
    x, y = points[..., 0], points[..., 1]
    x0 = torch.floor(x)
    y0 = torch.floor(y)
    fx = x - x0
    fy = y - y0
    # Points exactly on the last row/column: use the last two samples (fx = 1).
    x0 = torch.where(x0 >= W - 1, x0 - 1, x0)
    y0 = torch.where(y0 >= H - 1, y0 - 1, y0)
    fx = x - x0
    fy = y - y0
    inside = (x >= 0) & (x <= W - 1) & (y >= 0) & (y <= H - 1) & (W > 1) & (H > 1)
    x0l = x0.long().clamp(0, max(W - 2, 0))
    y0l = y0.long().clamp(0, max(H - 2, 0))
    flat = depth.reshape(B, -1)

    def g(yy, xx):
        return torch.gather(flat, 1, (yy * W + xx).reshape(B, -1)).reshape(x.shape)

    d00, d01 = g(y0l, x0l), g(y0l, x0l + 1)
    d10, d11 = g(y0l + 1, x0l), g(y0l + 1, x0l + 1)
    ds = torch.stack([d00, d01, d10, d11], -1)
    dmin = ds.amin(-1)
    dmax = ds.amax(-1)
    valid = inside & (dmin > 0) & ((dmax - dmin) <= rel_tol * dmin.clamp_min(1e-12))
    inv = 1.0 / ds.clamp_min(1e-12)
    w = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    z = 1.0 / (inv * w).sum(-1).clamp_min(1e-12)
    return torch.where(valid, z, torch.zeros_like(z)), valid


def warp_depth(points0, depth0, depth1, K0, K1, T_0to1, rel_tol: float = 0.2):
    """Warp pixels of image 0 into image 1 with depth and pose; occlusion-aware.

    Args:
        points0: (B, N, 2) pixel-centre coordinates in image 0.
        depth0: (B, H0, W0), depth1: (B, H1, W1) (0 = no surface).
        K0, K1: (B, 3, 3) intrinsics (pixel-centre convention). T_0to1: (B, 4, 4) cam1_from_cam0.
        rel_tol: relative depth tolerance of the occlusion (depth-consistency) check.
    Returns:
        points1: (B, N, 2) warped coordinates in image 1 (meaningful only where valid);
        valid: (B, N) bool: surface present in 0, in front of camera 1, inside image 1, and the depth of the
        warped point agrees with depth1 there (not occluded).
    """
    dt = torch.float64
    pts = points0.to(dt)
    z0, ok0 = sample_inverse_depth(depth0.to(dt), pts, rel_tol)
    ones = torch.ones_like(pts[..., :1])
    rays = torch.cat([pts, ones], -1) @ torch.linalg.inv(K0.to(dt)).transpose(1, 2)  # (B,N,3)
    X0 = rays * z0[..., None]
    T = T_0to1.to(dt)
    X1 = X0 @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    z1 = X1[..., 2]
    front = z1 > 1e-9
    proj = X1 @ K1.to(dt).transpose(1, 2)
    p1 = proj[..., :2] / torch.where(front, z1, torch.ones_like(z1))[..., None]
    H1, W1 = depth1.shape[-2:]
    inside = (p1[..., 0] >= -0.5) & (p1[..., 0] <= W1 - 0.5) & (p1[..., 1] >= -0.5) & (p1[..., 1] <= H1 - 0.5)
    # Depth consistency: the surface seen at p1 in image 1 must be the warped point itself.
    z1_obs, ok1 = sample_inverse_depth(depth1.to(dt), p1.clamp(min=0).clamp(max=max(W1, H1)), rel_tol)
    consistent = ok1 & ((z1_obs - z1).abs() <= rel_tol * z1_obs.clamp_min(1e-12))
    valid = ok0 & front & inside & consistent
    return p1.to(points0.dtype), valid


def warp_homography(points0: torch.Tensor, H_0to1: torch.Tensor, hw1: tuple[int, int]):
    """Warp pixels with a homography. points0 (B,N,2), H_0to1 (B,3,3) (pixel-centre coords both sides).

    Returns points1 (B,N,2) and valid (B,N) bool (positive scale and inside image 1 of size hw1=(H1,W1)).
    """
    dt = torch.float64
    pts = torch.cat([points0.to(dt), torch.ones_like(points0[..., :1], dtype=dt)], -1)
    q = pts @ H_0to1.to(dt).transpose(1, 2)
    w = q[..., 2]
    pos = w > 1e-12
    p1 = q[..., :2] / torch.where(pos, w, torch.ones_like(w))[..., None]
    H1, W1 = hw1
    inside = (p1[..., 0] >= -0.5) & (p1[..., 0] <= W1 - 0.5) & (p1[..., 1] >= -0.5) & (p1[..., 1] <= H1 - 0.5)
    return p1.to(points0.dtype), pos & inside


def _nearest_cell(points: torch.Tensor, valid: torch.Tensor, hw_c: tuple[int, int], scale: int, offset: float):
    """Cell index (B,N) long of each point (-1 where invalid or outside the grid)."""
    h_c, w_c = hw_c
    c = torch.round((points - offset) / scale).long()
    ok = valid & (c[..., 0] >= 0) & (c[..., 0] < w_c) & (c[..., 1] >= 0) & (c[..., 1] < h_c)
    idx = c[..., 1] * w_c + c[..., 0]
    return torch.where(ok, idx, torch.full_like(idx, -1))


def coarse_matches_from_warps(
    w_pt0: torch.Tensor,
    valid0: torch.Tensor,
    w_pt1: torch.Tensor,
    valid1: torch.Tensor,
    hw0_c: tuple[int, int],
    hw1_c: tuple[int, int],
    conf: SupervisionConfig = SupervisionConfig(),
):
    """Cycle-consistent GT coarse matches from the warped coarse grids.

    Args:
        w_pt0: (B, L, 2) coarse grid of image 0 warped into image 1, valid0 (B, L).
        w_pt1: (B, S, 2) coarse grid of image 1 warped into image 0, valid1 (B, S).
        hw0_c, hw1_c: coarse grid shapes (h, w), L = h0*w0, S = h1*w1.
    Returns:
        dict with ``b_ids, i_ids, j_ids`` (M,) long: the GT matches (i in image 0, j in image 1), and
        ``nearest_0to1`` (B, L) long (-1 = none), the cell of image 1 each cell of 0 maps to after the
        cycle check. ``conf_matrix_gt`` (B, L, S) would be 1 at exactly these entries; it is never formed.
    """
    B, L = valid0.shape
    S = valid1.shape[1]
    n01 = _nearest_cell(w_pt0, valid0, hw1_c, conf.scale, conf.grid_offset)  # (B,L)
    n10 = _nearest_cell(w_pt1, valid1, hw0_c, conf.scale, conf.grid_offset)  # (B,S)
    back = torch.gather(n10, 1, n01.clamp_min(0))  # (B,L): where j = n01[i] maps back
    cyc = (n01 >= 0) & (back == torch.arange(L, device=n01.device)[None])
    if conf.border_cells > 0:
        bd = conf.border_cells
        iy0, ix0 = torch.arange(L, device=n01.device) // hw0_c[1], torch.arange(L, device=n01.device) % hw0_c[1]
        in0 = (iy0 >= bd) & (iy0 < hw0_c[0] - bd) & (ix0 >= bd) & (ix0 < hw0_c[1] - bd)
        j = n01.clamp_min(0)
        iy1, ix1 = j // hw1_c[1], j % hw1_c[1]
        in1 = (iy1 >= bd) & (iy1 < hw1_c[0] - bd) & (ix1 >= bd) & (ix1 < hw1_c[1] - bd)
        cyc = cyc & in0[None] & in1
    nearest = torch.where(cyc, n01, torch.full_like(n01, -1))
    b_ids, i_ids = torch.nonzero(cyc, as_tuple=True)
    j_ids = nearest[b_ids, i_ids]
    return {"b_ids": b_ids, "i_ids": i_ids, "j_ids": j_ids, "nearest_0to1": nearest}


def fine_targets(w_pt0_sel: torch.Tensor, j_ids: torch.Tensor, w1_c: int, conf: SupervisionConfig = SupervisionConfig()):
    """LoFTR's fine target for matches (i, j): offset of the true point in image 1 from cell j's window centre.

    Args:
        w_pt0_sel: (M, 2) true position in image 1 of the (centre of) image-0 cell i of each match (pixels).
        j_ids: (M,) cell index in image 1 of each match. w1_c: width of image 1's coarse grid.
    Returns:
        expec_f_gt: (M, 2) offset normalised by ``fine_scale * (fine_window // 2)`` pixels, so the window spans
        [-1, 1]; inside: (M,) bool, whether the true point lies inside the window (L-inf norm < 1).
    """
    centre = torch.stack([(j_ids % w1_c).float(), (j_ids // w1_c).float()], -1) * conf.scale + conf.grid_offset
    radius = conf.fine_scale * (conf.fine_window // 2)
    e = (w_pt0_sel.float() - centre) / radius
    return e, e.abs().amax(-1) < 1.0


def supervise_depth(batch: dict, hw0_c: tuple[int, int], hw1_c: tuple[int, int], conf: SupervisionConfig = SupervisionConfig()) -> dict:
    """All coarse GT of a depth batch (``depth0, depth1, K0, K1, T_0to1``, optionally ``T_1to0``).

    Returns the dict of :func:`coarse_matches_from_warps` plus ``w_pt0_i`` (B, L, 2) (grid of 0 warped into 1,
    pixels of image 1, used for fine targets), ``valid0`` (B, L) and ``hw0_c``, ``hw1_c``.
    """
    d0, d1 = batch["depth0"], batch["depth1"]
    B = d0.shape[0]
    dev = d0.device
    T01 = batch["T_0to1"]
    T10 = batch.get("T_1to0")
    if T10 is None:
        T10 = torch.linalg.inv(T01.double()).to(T01.dtype)
    g0 = coarse_grid(*hw0_c, conf.scale, conf.grid_offset, dev)[None].expand(B, -1, -1)
    g1 = coarse_grid(*hw1_c, conf.scale, conf.grid_offset, dev)[None].expand(B, -1, -1)
    with torch.no_grad():
        w0, v0 = warp_depth(g0, d0, d1, batch["K0"], batch["K1"], T01, conf.depth_rel_tol)
        w1, v1 = warp_depth(g1, d1, d0, batch["K1"], batch["K0"], T10, conf.depth_rel_tol)
        out = coarse_matches_from_warps(w0, v0, w1, v1, hw0_c, hw1_c, conf)
    out.update(w_pt0_i=w0, valid0=v0, hw0_c=hw0_c, hw1_c=hw1_c)
    return out


def supervise_homography(batch: dict, hw0_c, hw1_c, hw1: tuple[int, int], hw0: tuple[int, int] | None = None,
                         conf: SupervisionConfig = SupervisionConfig()) -> dict:
    """Coarse GT of a homographic batch (``H_0to1`` (B,3,3), pixel-centre coordinates). Same outputs as
    :func:`supervise_depth`. Optional ``mask0``/``mask1`` (B,H,W) bool in the batch invalidate points whose
    pixel is masked (e.g. padding)."""
    H01 = batch["H_0to1"]
    B = H01.shape[0]
    dev = H01.device
    hw0 = hw0 or tuple(batch["image0"].shape[-2:])
    H10 = torch.linalg.inv(H01.double())
    g0 = coarse_grid(*hw0_c, conf.scale, conf.grid_offset, dev)[None].expand(B, -1, -1)
    g1 = coarse_grid(*hw1_c, conf.scale, conf.grid_offset, dev)[None].expand(B, -1, -1)
    with torch.no_grad():
        w0, v0 = warp_homography(g0, H01, hw1)
        w1, v1 = warp_homography(g1, H10, hw0)
        # grid points in the padding of their own image are not part of the image
        v0 = v0 & _inside(g0, hw0)
        v1 = v1 & _inside(g1, hw1)
        if "mask0" in batch:
            v0 = v0 & _mask_at(batch["mask0"], g0) & _mask_at(batch["mask1"], w0)
            v1 = v1 & _mask_at(batch["mask1"], g1) & _mask_at(batch["mask0"], w1)
        out = coarse_matches_from_warps(w0, v0, w1, v1, hw0_c, hw1_c, conf)
    out.update(w_pt0_i=w0, valid0=v0, hw0_c=hw0_c, hw1_c=hw1_c)
    return out


def _inside(pts: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
    H, W = hw
    return (pts[..., 0] >= -0.5) & (pts[..., 0] <= W - 0.5) & (pts[..., 1] >= -0.5) & (pts[..., 1] <= H - 0.5)


def _mask_at(mask: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """mask (B,H,W) bool looked up at the nearest pixel of pts (B,N,2); outside -> False."""
    B, H, W = mask.shape
    x = torch.round(pts[..., 0]).long()
    y = torch.round(pts[..., 1]).long()
    ok = (x >= 0) & (x < W) & (y >= 0) & (y < H)
    idx = (y.clamp(0, H - 1) * W + x.clamp(0, W - 1))
    return ok & torch.gather(mask.reshape(B, -1), 1, idx)


def padded_grid(hw: tuple[int, int], multiple: int = 32, scale: int = 8) -> tuple[int, int]:
    """Coarse grid (h_c, w_c) of an image of size hw=(H, W) padded to multiples of ``multiple`` (as SEM pads)."""
    H, W = hw
    return (-(-H // multiple) * multiple // scale, -(-W // multiple) * multiple // scale)


def supervise(batch: dict, hw0_c=None, hw1_c=None, conf: SupervisionConfig = SupervisionConfig()) -> dict:
    """Dispatch on the batch's kind: depth (``depth0`` present) or homography (``H_0to1`` present).

    ``hw0_c``/``hw1_c`` default to SEM's padded grids (:func:`padded_grid` of the image sizes).
    """
    if hw0_c is None:
        hw0_c = padded_grid(tuple(batch["image0"].shape[-2:]), 32, conf.scale)
    if hw1_c is None:
        hw1_c = padded_grid(tuple(batch["image1"].shape[-2:]), 32, conf.scale)
    if "depth0" in batch:
        return supervise_depth(batch, hw0_c, hw1_c, conf)
    if "H_0to1" in batch:
        return supervise_homography(batch, hw0_c, hw1_c, tuple(batch["image1"].shape[-2:]),
                                    tuple(batch["image0"].shape[-2:]), conf)
    raise KeyError("batch has neither depth0 (depth supervision) nor H_0to1 (homography supervision)")

"""Tests of SEM training: supervision geometry, data sources, losses, the training loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sem_sfm.training import supervision as sv


def _rot(ax, ay, az):
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _plane_depth(K, R, t, n, d, H, W):
    """Depth map of camera (R, t: cam_from_world) looking at world plane n.X = d."""
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    rays = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T  # cam coords at z=1
    # world point X = R^T (z ray - t); n.X = d  ->  z n.R^T ray - n.R^T t = d
    nc = R @ n
    z = (d + nc @ t) / (rays @ nc)
    z[z <= 0] = 0
    return z.astype(np.float32)


def _plane_pair(H=96, W=128):
    K0 = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    K1 = np.array([[110.0, 0, 60.0], [0, 105.0, 50.0], [0, 0, 1]])
    n = np.array([0.1, -0.2, 1.0]); n /= np.linalg.norm(n)
    dist = 5.0
    R0, t0 = np.eye(3), np.zeros(3)
    R1 = _rot(0.05, -0.12, 0.07)
    t1 = np.array([0.6, -0.1, 0.2])
    depth0 = _plane_depth(K0, R0, t0, n, dist, H, W)
    depth1 = _plane_depth(K1, R1, t1, n, dist, H, W)
    T = np.eye(4); T[:3, :3] = R1; T[:3, 3] = t1
    # plane in cam0 coords: n.X0 = dist -> X1 = (R + t n^T / d) X0
    Hmat = K1 @ (R1 + np.outer(t1, n) / dist) @ np.linalg.inv(K0)
    return dict(depth0=depth0, depth1=depth1, K0=K0, K1=K1, T_0to1=T, H=Hmat)


def _t(x, dt=torch.float32):
    return torch.as_tensor(np.asarray(x), dtype=dt)[None]


def test_plane_warp_matches_homography_to_a_thousandth_px():
    p = _plane_pair()
    rng = np.random.default_rng(0)
    pts = np.stack([rng.uniform(2, 125, 500), rng.uniform(2, 93, 500)], -1)
    w, valid = sv.warp_depth(_t(pts, torch.float64), _t(p["depth0"]), _t(p["depth1"]), _t(p["K0"]), _t(p["K1"]),
                             _t(p["T_0to1"]))
    q = np.c_[pts, np.ones(len(pts))] @ p["H"].T
    q = q[:, :2] / q[:, 2:]
    inside = (q[:, 0] > 0.5) & (q[:, 0] < 126.5) & (q[:, 1] > 0.5) & (q[:, 1] < 94.5)
    v = valid[0].numpy()
    assert inside.sum() > 300
    assert v[inside].mean() > 0.99
    assert not v[(q[:, 0] < -1) | (q[:, 0] > 128) | (q[:, 1] < -1) | (q[:, 1] > 96)].any()
    err = np.abs(w[0].numpy()[v] - q[v]).max()
    assert err < 1e-3, err
    # the homography path gives the same points
    wh, vh = sv.warp_homography(_t(pts, torch.float64), _t(p["H"], torch.float64), (96, 128))
    assert np.abs(wh[0].numpy()[v] - q[v]).max() < 1e-9


def test_occluded_points_are_removed():
    p = _plane_pair()
    d1 = p["depth1"].copy()
    d1[30:60, 40:80] *= 0.5  # an occluder in front of the plane, seen only by camera 1
    pts = np.stack(np.meshgrid(np.arange(4, 124, 3.0), np.arange(4, 92, 3.0)), -1).reshape(-1, 2)
    w, valid = sv.warp_depth(_t(pts, torch.float64), _t(p["depth0"]), _t(d1), _t(p["K0"]), _t(p["K1"]),
                             _t(p["T_0to1"]))
    w, valid = w[0].numpy(), valid[0].numpy()
    q = np.c_[pts, np.ones(len(pts))] @ p["H"].T
    q = q[:, :2] / q[:, 2:]
    behind = (q[:, 0] > 41) & (q[:, 0] < 78) & (q[:, 1] > 31) & (q[:, 1] < 58)
    free = ((q[:, 0] < 38) | (q[:, 0] > 81) | (q[:, 1] < 28) | (q[:, 1] > 61)) & (q[:, 0] > 1) & (q[:, 0] < 126) \
        & (q[:, 1] > 1) & (q[:, 1] < 94)
    assert behind.sum() > 20 and free.sum() > 50
    assert not valid[behind].any()
    assert valid[free].all()


def test_coarse_gt_cycle_consistent_and_fine_targets_exact():
    p = _plane_pair()
    batch = {k: _t(p[k]) for k in ("depth0", "depth1", "K0", "K1", "T_0to1")}
    hw_c = (96 // 8, 128 // 8)
    conf = sv.SupervisionConfig()
    gt = sv.supervise_depth(batch, hw_c, hw_c, conf)
    b, i, j = gt["b_ids"], gt["i_ids"], gt["j_ids"]
    assert len(i) > 60
    grid = sv.coarse_grid(*hw_c, 8, conf.grid_offset).numpy()
    q = np.c_[grid, np.ones(len(grid))] @ p["H"].T
    q = q[:, :2] / q[:, 2:]
    # each GT j is the cell nearest to the true warp of i
    cell = np.round((q[i.numpy()] - conf.grid_offset) / 8).astype(int)
    assert (cell[:, 1] * hw_c[1] + cell[:, 0] == j.numpy()).all()
    # and the inverse warp of j lands in cell i (cycle)
    qi = np.c_[grid[j.numpy()], np.ones(len(j))] @ np.linalg.inv(p["H"]).T
    qi = qi[:, :2] / qi[:, 2:]
    ci = np.round((qi - conf.grid_offset) / 8).astype(int)
    assert (ci[:, 1] * hw_c[1] + ci[:, 0] == i.numpy()).all()
    # unique: no cell of image 1 used twice
    assert len(torch.unique(j)) == len(j)
    e, inside = sv.fine_targets(gt["w_pt0_i"][b, i], j, hw_c[1], conf)
    assert inside.all()  # a rounding error is at most half a cell = 4 px = the window radius
    rec = e.numpy() * 4 + grid[j.numpy()]
    assert np.abs(rec - q[i.numpy()]).max() < 1e-3


def test_homography_supervision_with_padding_mask():
    Hm = torch.tensor([[1.0, 0.05, 6.0], [-0.03, 0.95, 3.0], [1e-4, 0, 1.0]], dtype=torch.float64)[None]
    img = torch.zeros(1, 1, 64, 96)
    mask = torch.ones(1, 64, 96, dtype=torch.bool)
    mask[:, :, 64:] = False
    mask1 = mask.clone(); mask1[:, :, 48:] = False  # right part of image 1 is padding
    gt = sv.supervise({"H_0to1": Hm, "image0": img, "image1": img, "mask0": mask, "mask1": mask1}, (8, 12), (8, 12))
    j = gt["j_ids"]
    assert len(j) > 10
    assert ((j % 12) * 8 <= 48).all()

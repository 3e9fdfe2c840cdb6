"""Tests of SEM's epipolar components: fundamental matrix, bands, band attention/matching, structured features.

Ground truth comes from rendered correspondences: random 3-D points (or a depth per 1/8-grid
cell) seen by two calibrated cameras with a known relative pose, so the true F is exact.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from sem_sfm.model.epipolar import (
    NEG,
    EpipolarAttention,
    EpipolarBand,
    band_log_dual_softmax,
    band_mask,
    band_match,
    fill_empty_rows,
    mutual_nearest,
)
from sem_sfm.model.fundamental import (
    FallbackReason,
    estimate_fundamental,
    sampson_distance,
    scale_fundamental,
)
from sem_sfm.model.structured import StructuredFusion, select_anchors, structured_features

torch.set_num_threads(1)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


# ----------------------------------------------------------------------------- rendering helpers
def _rotation(rng: np.random.Generator, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


def _camera_pair(rng: np.random.Generator, W: int = 640, H: int = 480):
    """K (shared), R, t of cam1_from_cam0 and the true F (x1^T F x0 = 0, pixels, unit norm)."""
    K = np.array([[0.8 * W, 0, W / 2], [0, 0.8 * W, H / 2], [0, 0, 1.0]])
    R = _rotation(rng, rng.uniform(0.1, 0.3))
    t = np.array([rng.uniform(0.6, 1.2), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3)])
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    Ki = np.linalg.inv(K)
    F = Ki.T @ tx @ R @ Ki
    return K, R, t, F / np.linalg.norm(F)


def _project(K, R, t, uv0: np.ndarray, depth: np.ndarray) -> np.ndarray:
    X0 = (np.linalg.inv(K) @ np.c_[uv0, np.ones(len(uv0))].T).T * depth[:, None]
    X1 = X0 @ R.T + t
    p = X1 @ K.T
    return p[:, :2] / p[:, 2:]


def _render(rng, n: int, planar: bool = False, noise: float = 0.0, outliers: float = 0.0, W=640, H=480):
    """n correspondences visible in both images; returns p0, p1 (noisy), clean p1, inlier mask, F."""
    K, R, t, F = _camera_pair(rng, W, H)
    p0, p1 = np.zeros((0, 2)), np.zeros((0, 2))
    while len(p0) < n:
        uv = rng.uniform([0, 0], [W, H], size=(4 * n, 2))
        z = np.full(len(uv), 6.0) if planar else rng.uniform(4.0, 12.0, len(uv))
        q = _project(K, R, t, uv, z)
        keep = (q[:, 0] >= 0) & (q[:, 0] < W) & (q[:, 1] >= 0) & (q[:, 1] < H)
        p0, p1 = np.r_[p0, uv[keep]], np.r_[p1, q[keep]]
    p0, p1 = p0[:n], p1[:n]
    clean0, clean1 = p0.copy(), p1.copy()
    p0 = p0 + rng.normal(scale=noise, size=p0.shape)
    p1 = p1 + rng.normal(scale=noise, size=p1.shape)
    out = rng.random(n) < outliers
    p1[out] = rng.uniform([0, 0], [W, H], size=(int(out.sum()), 2))
    return p0, p1, clean0, clean1, ~out, F


def _t(a, dtype=torch.float32, device="cpu"):
    return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)


# ----------------------------------------------------------------------------- fundamental matrix
def test_sampson_distance_matches_formula():
    rng = np.random.default_rng(1)
    p0, p1, *_ = _render(rng, 50, noise=2.0)
    F = rng.normal(size=(3, 3))
    x0, x1 = np.c_[p0, np.ones(50)], np.c_[p1, np.ones(50)]
    Fx0, Ftx1 = x0 @ F.T, x1 @ F
    e = (x1 * Fx0).sum(1)
    ref = np.abs(e) / np.sqrt(Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2)
    got = sampson_distance(_t(F[None], torch.float64), _t(p0[None], torch.float64), _t(p1[None], torch.float64))
    np.testing.assert_allclose(got[0].numpy(), ref, rtol=1e-10)


@pytest.mark.parametrize("device", DEVICES)
def test_fundamental_agrees_with_opencv(device):
    rng = np.random.default_rng(0)
    n = 600
    p0, p1, c0, c1, true_inl, F_gt = _render(rng, n, noise=0.5, outliers=0.3)
    g = torch.Generator(device=device).manual_seed(0)
    res = estimate_fundamental(
        _t(p0[None], device=device), _t(p1[None], device=device), None, None,
        threshold=1.0, num_hypotheses=256, generator=g,
    )
    assert res.ok.item() and res.reason.item() == FallbackReason.OK
    F_t = res.F[0].double().cpu()
    F_cv, m_cv = cv2.findFundamentalMat(p0, p1, cv2.USAC_MAGSAC, 1.0, 0.9999, 10000)
    m_cv = m_cv.ravel().astype(bool)

    def err(F):  # Sampson distance of the true inliers' noise-free positions
        d = sampson_distance(torch.as_tensor(F)[None], _t(c0[None], torch.float64), _t(c1[None], torch.float64))
        return d[0].numpy()[true_inl]

    e_t, e_cv = err(F_t), err(F_cv)
    rms_t, rms_cv = np.sqrt((e_t**2).mean()), np.sqrt((e_cv**2).mean())
    assert rms_t < 0.35 and rms_cv < 0.35, (rms_t, rms_cv)
    assert rms_t < 2.0 * rms_cv + 0.05, (rms_t, rms_cv)
    # A wrong F (e.g. the identity-like guess) would be far off on the same points.
    assert np.sqrt((err(np.eye(3)[[1, 0, 2]]) ** 2).mean()) > 5.0
    inl_t = res.inliers[0].cpu().numpy()
    jaccard = (inl_t & m_cv).sum() / (inl_t | m_cv).sum()
    assert jaccard > 0.9, jaccard
    assert (inl_t & true_inl).sum() / true_inl.sum() > 0.93
    assert (inl_t & ~true_inl).sum() < 0.05 * inl_t.sum()


def test_fundamental_is_batched_and_deterministic():
    rng = np.random.default_rng(3)
    pairs = [_render(rng, 200, noise=0.5, outliers=0.2) for _ in range(3)]
    P0 = _t(np.stack([p[0] for p in pairs]))
    P1 = _t(np.stack([p[1] for p in pairs]))
    valid = torch.ones(3, 200, dtype=torch.bool)
    valid[1, 150:] = False  # padding in the middle pair
    P1[1, 150:] = 1e6  # garbage in the padded slots must not matter
    w = torch.rand(3, 200, generator=torch.Generator().manual_seed(0)) + 0.5
    r1 = estimate_fundamental(P0, P1, w, valid, threshold=1.0, num_hypotheses=64, generator=torch.Generator().manual_seed(5))
    r2 = estimate_fundamental(P0, P1, w, valid, threshold=1.0, num_hypotheses=64, generator=torch.Generator().manual_seed(5))
    assert torch.equal(r1.F, r2.F) and torch.equal(r1.inliers, r2.inliers)
    assert r1.ok.all()
    assert not r1.inliers[1, 150:].any()
    for b, (p0, p1, c0, c1, ti, F_gt) in enumerate(pairs):
        e = sampson_distance(r1.F[b : b + 1].double(), _t(c0[None], torch.float64), _t(c1[None], torch.float64))[0]
        assert e.numpy()[ti].mean() < 0.5
    # Zero weights everywhere behave as no weights.
    r0 = estimate_fundamental(P0, P1, torch.zeros(3, 200), valid, threshold=1.0, num_hypotheses=64,
                              generator=torch.Generator().manual_seed(5))
    assert r0.ok.all()


def test_fundamental_fallback_reasons():
    rng = np.random.default_rng(7)
    N = 300
    # pair 0: good; pair 1: too few valid points; pair 2: pure outliers; pair 3: a plane.
    g0, g1, *_ = _render(rng, N, noise=0.3, outliers=0.1)
    f0, f1, *_ = _render(rng, N, noise=0.3)
    o0 = rng.uniform([0, 0], [640, 480], size=(N, 2))
    o1 = rng.uniform([0, 0], [640, 480], size=(N, 2))
    q0, q1, *_ = _render(rng, N, planar=True, noise=0.2)
    P0 = _t(np.stack([g0, f0, o0, q0]))
    P1 = _t(np.stack([g1, f1, o1, q1]))
    valid = torch.ones(4, N, dtype=torch.bool)
    valid[1, 12:] = False
    res = estimate_fundamental(P0, P1, None, valid, threshold=1.0, num_hypotheses=128, generator=torch.Generator().manual_seed(0))
    reason = res.reason.tolist()
    assert reason[0] == FallbackReason.OK
    assert reason[1] == FallbackReason.TOO_FEW_POINTS
    assert reason[2] in (FallbackReason.LOW_INLIER_RATIO, FallbackReason.TOO_FEW_INLIERS)
    assert reason[3] == FallbackReason.DEGENERATE
    assert res.ok.tolist() == [True, False, False, False]
    assert torch.isfinite(res.F).all()
    assert not res.inliers[1].any() and (res.F[1] == 0).all()
    # Too few inliers: 30 points of which only 6 are consistent (the rest random).
    p0, p1, *_ = _render(rng, 30, noise=0.0)
    p1[6:] = rng.uniform([0, 0], [640, 480], size=(24, 2))
    r = estimate_fundamental(_t(p0[None]), _t(p1[None]), None, None, threshold=0.5, min_inlier_ratio=0.0,
                             min_inliers=20, generator=torch.Generator().manual_seed(0))
    assert r.reason.item() == FallbackReason.TOO_FEW_INLIERS


def test_fundamental_from_coarse_grid_matches():
    """The model's use: matches snapped to 1/8-grid cell centres (+-4 px), threshold 8 px."""
    rng = np.random.default_rng(21)
    snap = lambda p: np.floor(p / 8) * 8 + 3.5  # noqa: E731
    reasons = []
    for planar in (False, True):
        p0, p1, c0, c1, _, F_gt = _render(rng, 800, planar=planar)
        res = estimate_fundamental(_t(snap(p0)[None]), _t(snap(p1)[None]), None, None, threshold=8.0,
                                   num_hypotheses=128, generator=torch.Generator().manual_seed(0))
        reasons.append(res.reason.item())
        if not planar:
            e = sampson_distance(res.F.double(), _t(c0[None], torch.float64), _t(c1[None], torch.float64))[0]
            assert e.mean() < 2.0, e.mean()
    assert reasons == [FallbackReason.OK, FallbackReason.DEGENERATE]


def test_scale_fundamental_to_grid():
    rng = np.random.default_rng(2)
    p0, p1, *_ = _render(rng, 40)
    F = _t(_camera_pair(np.random.default_rng(2))[3][None], torch.float64)
    Fg = scale_fundamental(F, 1 / 8, 1 / 8)
    d_px = sampson_distance(F, _t(p0[None], torch.float64), _t(p1[None], torch.float64))
    d_g = sampson_distance(Fg, _t(p0[None] / 8, torch.float64), _t(p1[None] / 8, torch.float64))
    np.testing.assert_allclose(d_g.numpy(), d_px.numpy() / 8, atol=1e-9)


# ----------------------------------------------------------------------------- bands
def test_band_mask_agrees_with_point_line_distances():
    rng = np.random.default_rng(4)
    K, R, t, F = _camera_pair(rng)
    q = rng.uniform([0, 0], [640, 480], size=(300, 2))
    k = rng.uniform([0, 0], [640, 480], size=(400, 2))
    hw = 25.0
    mask = band_mask(_t(F[None], torch.float64), _t(q[None], torch.float64), _t(k[None], torch.float64), hw)[0].numpy()
    lines = np.c_[q, np.ones(len(q))] @ F.T  # (L, 3)
    d = np.abs(lines @ np.c_[k, np.ones(len(k))].T) / np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
    assert 0.02 < mask.mean() < 0.5  # the band really restricts
    np.testing.assert_array_equal(mask, d <= hw)
    # True correspondences lie on their lines: in a band of 0.01 px.
    p0, p1, _, _, _, F = _render(rng, 100)
    m = band_mask(_t(F[None], torch.float64), _t(p0[None], torch.float64), _t(p1[None], torch.float64), 0.01)[0]
    assert m.diagonal().all()
    # The transposed F gives image-1 queries' bands in image 0.
    mt = band_mask(_t(F.T[None], torch.float64), _t(p1[None], torch.float64), _t(p0[None], torch.float64), 0.01)[0]
    assert mt.diagonal().all()


def _grid(W8: int, H8: int) -> np.ndarray:
    jj, ii = np.meshgrid(np.arange(W8), np.arange(H8))
    return np.c_[jj.ravel(), ii.ravel()].astype(np.float64)  # (L, 2) cell (x, y)


def test_band_contains_true_grid_matches():
    """With the true F at the 1/8 grid, s0 = 10 cells keeps > 99% of GT coarse matches."""
    rng = np.random.default_rng(5)
    W, H = 640, 480
    K, R, t, F = _camera_pair(rng, W, H)
    cells = _grid(W // 8, H // 8)  # (4800, 2)
    px0 = cells * 8 + 3.5  # pixel centre of each cell (pixel-centre origin)
    # A smooth random depth map (a few sinusoids) over image 0.
    z = 7 + 2 * np.sin(px0[:, 0] / 90 + rng.uniform(0, 6)) * np.cos(px0[:, 1] / 70 + rng.uniform(0, 6))
    px1 = _project(K, R, t, px0, z)
    c1 = np.floor(px1 / 8)  # the cell of image 1 the point lands in (supervision rounding)
    inside = (c1[:, 0] >= 0) & (c1[:, 0] < W // 8) & (c1[:, 1] >= 0) & (c1[:, 1] < H // 8)
    assert inside.sum() > 1000
    j = (c1[inside, 1] * (W // 8) + c1[inside, 0]).astype(np.int64)
    i = np.nonzero(inside)[0]
    # F in grid units: pixel = 8 * cell + 3.5, so F_grid = S^T F S with S the cell->pixel map.
    S = np.array([[8, 0, 3.5], [0, 8, 3.5], [0, 0, 1.0]])
    Fg = S.T @ F @ S
    cg = _t(cells[None], torch.float64)
    mask = band_mask(_t(Fg[None], torch.float64), cg, cg, 10.0)[0]
    recall = mask[torch.as_tensor(i), torch.as_tensor(j)].float().mean().item()
    assert recall > 0.99, recall
    share = mask.float().mean().item()
    assert share < 0.4, share  # and the band is selective
    # The chunked band object and its GT lookup agree with the dense mask.
    band = EpipolarBand.from_fundamental(_t(Fg[None]), _t(cells[None]), _t(cells[None]), 10.0)
    assert torch.equal(band.dense()[0], fill_empty_rows(mask.cpu()))
    b = torch.zeros(len(i), dtype=torch.long)
    got = band.contains(torch.as_tensor(i), torch.as_tensor(j), b)
    assert torch.equal(got, fill_empty_rows(mask)[torch.as_tensor(i), torch.as_tensor(j)])
    # A wrong F (vertical instead of mostly horizontal motion) keeps far fewer true matches.
    Ki = np.linalg.inv(K)
    Fw = S.T @ Ki.T @ np.array([[0, 0, 1.0], [0, 0, -0.2], [-1.0, 0.2, 0]]) @ Ki @ S  # t = (0.2, 1, 0), R = I
    ti, tj = torch.as_tensor(i), torch.as_tensor(j)
    # Even a 1-cell band keeps the true matches (grid rounding moves them <= 0.71 cells) ...
    assert band_mask(_t(Fg[None], torch.float64), cg, cg, 1.0)[0][ti, tj].float().mean() > 0.99
    # ... and rejects most of them under the wrong F.
    wrong = band_mask(_t(Fw[None], torch.float64), cg, cg, 1.0)[0][ti, tj].float().mean().item()
    assert wrong < 0.5, wrong


def test_band_fallbacks_fill_rows_and_pairs():
    cells = _t(_grid(20, 15)[None]).repeat(2, 1, 1)
    # A line far outside the image: x = 1000 -> F maps every point to the line (1, 0, -1000).
    F = torch.zeros(2, 3, 3)
    F[:, 0, 2] = 1.0
    F[:, 2, 2] = -1000.0
    raw = band_mask(F, cells, cells, 3.0)
    assert not raw.any()
    band = EpipolarBand.from_fundamental(F, cells, cells, 3.0, ok=torch.tensor([True, False]))
    assert band.dense().all()  # empty rows filled, and pair 1 falls back to global
    # Padding: keys marked invalid are excluded from bands, fallback pairs and filled rows.
    kv = torch.ones(2, cells.shape[1], dtype=torch.bool)
    kv[:, -40:] = False
    band = EpipolarBand.from_fundamental(F, cells, cells, 3.0, ok=torch.tensor([True, False]), key_valid=kv)
    assert torch.equal(band.dense(), kv[:, None, :].expand(2, cells.shape[1], -1))
    rng = np.random.default_rng(11)
    Fr, _ = _random_band(rng, 2, 20, 15, 2.0)
    band = EpipolarBand.from_fundamental(Fr, cells, cells, 2.0, ok=torch.tensor([True, False]), key_valid=kv)
    dense = band.dense()
    raw = band_mask(Fr, cells, cells, 2.0) & kv[:, None, :]
    assert torch.equal(dense[0][raw[0].any(-1)], raw[0][raw[0].any(-1)])
    assert not dense[:, :, -40:].any() and dense[1, :, :-40].all()
    gb = torch.randint(0, 2, (500,))
    gi = torch.randint(0, cells.shape[1], (500,))
    gj = torch.randint(0, cells.shape[1], (500,))
    assert torch.equal(band.contains(gi, gj, gb, chunk_size=7), dense[gb, gi, gj])
    Fz = torch.zeros(1, 3, 3)  # undefined lines: every key counts as inside
    assert band_mask(Fz, cells[:1], cells[:1], 1.0).all()


def _plan_to_dense(band: EpipolarBand) -> torch.Tensor:
    B, L, S = band.shape
    out = torch.zeros(B, L, S, dtype=torch.bool)
    for b, (order, entries) in enumerate(band.blocks()):
        assert torch.equal(torch.sort(order).values, torch.arange(L))
        for s, e, ki, m in entries:
            rows = order[s:e]
            out[b, rows[:, None], ki[None, :]] = True if m is None else m
    return out


@pytest.mark.parametrize("motion", ["sideways", "forward", "parallel", "rank3", "padded"])
def test_block_plan_reproduces_the_band(motion):
    """The block-sparse plan (pencil ordering + wedge union) covers exactly the dense band."""
    rng = np.random.default_rng(12)
    W8, H8 = 40, 30
    cells = _t(_grid(W8, H8)[None])
    S = np.array([[8, 0, 3.5], [0, 8, 3.5], [0, 0, 1.0]])
    K = np.array([[256.0, 0, 160], [0, 256.0, 120], [0, 0, 1]])
    Ki = np.linalg.inv(K)
    R = _rotation(rng, 0.15)
    t = {"sideways": [1.0, 0.2, 0.1], "forward": [0.1, 0.05, 1.0], "parallel": [1.0, 0.0, 0.0],
         "rank3": [1.0, 0.2, 0.1], "padded": [0.7, -0.5, 0.3]}[motion]
    if motion == "parallel":
        R = np.eye(3)  # epipole at infinity: parallel epipolar lines
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    F = S.T @ Ki.T @ tx @ R @ Ki @ S
    if motion == "rank3":
        F = F + 0.05 * np.abs(F).max() * rng.normal(size=(3, 3))
    kv = None
    if motion == "padded":
        kv = torch.ones(1, W8 * H8, dtype=torch.bool)
        kv[0, -5 * W8 :] = False
    band = EpipolarBand.from_fundamental(_t(F[None]), cells, cells, 3.0, key_valid=kv)
    band.block_size = 64
    dense = band.dense()
    assert torch.equal(_plan_to_dense(band), dense)
    if motion in ("sideways", "forward", "parallel"):
        assert band.computed_share() < 0.6, band.computed_share()


# ----------------------------------------------------------------------------- attention
def _reference_attention(layer: EpipolarAttention, x, src, mask):
    """Plain masked multi-head softmax attention + LoFTR layer, written out explicitly."""
    B, L, C = x.shape
    S = src.shape[1]
    h, d = layer.nhead, layer.dim
    q = (x @ layer.q_proj.weight.T).view(B, L, h, d)
    k = (src @ layer.k_proj.weight.T).view(B, S, h, d)
    v = (src @ layer.v_proj.weight.T).view(B, S, h, d)
    logits = torch.einsum("blhd,bshd->bhls", q, k) / math.sqrt(d)
    if mask is not None:
        m = mask | ~mask.any(-1, keepdim=True)  # empty rows attend to everything
        logits = logits.masked_fill(~m[:, None], float("-inf"))
    a = torch.softmax(logits, dim=-1)
    msg = torch.einsum("bhls,bshd->blhd", a, v).reshape(B, L, C)
    msg = layer.norm1(msg @ layer.merge.weight.T)
    msg = layer.norm2(layer.mlp(torch.cat([x, msg], -1)))
    return x + msg


def _random_band(rng, B, W8, H8, hw):
    cells = _t(_grid(W8, H8)[None]).repeat(B, 1, 1)
    S = torch.tensor([[8, 0, 3.5], [0, 8, 3.5], [0, 0, 1.0]], dtype=torch.float64)
    Fs = torch.stack([S.T @ _t(_camera_pair(rng, W8 * 8, H8 * 8)[3], torch.float64) @ S for _ in range(B)]).float()
    return Fs, cells


@pytest.mark.parametrize("device", DEVICES)
def test_band_attention_equals_dense_reference(device):
    torch.manual_seed(0)
    rng = np.random.default_rng(6)
    B, W8, H8, C = 2, 16, 12, 64
    F, cells = _random_band(rng, B, W8, H8, 3.0)
    F, cells = F.to(device), cells.to(device)
    mask = band_mask(F, cells, cells, 3.0)
    mask[0, :5] = False  # some empty rows
    assert 0.05 < mask.float().mean() < 0.6
    layer = EpipolarAttention(C, nhead=8, chunk_size=37).to(device).eval()
    x = torch.randn(B, W8 * H8, C, device=device)
    src = torch.randn(B, W8 * H8, C, device=device)
    with torch.no_grad():
        ref = _reference_attention(layer, x, src, mask)
        out = layer(x, src, mask)
        dense = layer(x, src, None)
        band = EpipolarBand.from_fundamental(F, cells, cells, 3.0)
        ref_band = _reference_attention(layer, x, src, band_mask(F, cells, cells, 3.0))
        outs_band = []
        for block in (0, 16, 256):  # chunked path; block-sparse with many / one block per pair
            band.block_size, band._plan = block, None
            outs_band.append(layer(x, src, band))
        assert band.computed_share() <= 1.0
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, ref, atol=2e-5, rtol=1e-4)
    for ob in outs_band:
        torch.testing.assert_close(ob, ref_band, atol=2e-5, rtol=1e-4)
    # Empty rows got global attention; other rows differ from global attention.
    torch.testing.assert_close(out[0, :5], dense[0, :5], atol=2e-5, rtol=1e-4)
    assert (out[0, 50:] - dense[0, 50:]).abs().max() > 1e-2


@pytest.mark.parametrize("ckpt", [False, True])
def test_band_attention_gradients_equal_reference(ckpt):
    torch.manual_seed(5)
    rng = np.random.default_rng(13)
    F, cells = _random_band(rng, 2, 12, 10, 2.5)
    band = EpipolarBand.from_fundamental(F, cells, cells, 2.5, ok=torch.tensor([True, False]))
    band.block_size = 24
    layer = EpipolarAttention(32, nhead=4, checkpoint_chunks=ckpt)
    x = torch.randn(2, 120, 32, requires_grad=True)
    src = torch.randn(2, 120, 32, requires_grad=True)
    w = torch.randn(2, 120, 32)
    g = torch.autograd.grad((layer(x, src, band) * w).sum(), [x, src] + list(layer.parameters()))
    g_ref = torch.autograd.grad((_reference_attention(layer, x, src, band.dense()) * w).sum(),
                                [x, src] + list(layer.parameters()))
    for a, b in zip(g, g_ref):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_attention_all_empty_rows_finite_and_global():
    torch.manual_seed(1)
    layer = EpipolarAttention(32, nhead=8).eval()
    x, src = torch.randn(1, 20, 32), torch.randn(1, 30, 32)
    with torch.no_grad():
        out = layer(x, src, torch.zeros(1, 20, 30, dtype=torch.bool))
        glob = layer(x, src, None)
    assert torch.isfinite(out).all()
    torch.testing.assert_close(out, glob, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("ckpt", [False, True])
def test_gradients_reach_every_parameter(ckpt):
    torch.manual_seed(2)
    rng = np.random.default_rng(8)
    F, cells = _random_band(rng, 1, 10, 8, 2.0)
    band = EpipolarBand.from_fundamental(F, cells, cells, 2.0)
    band.block_size = 16  # several blocks -> checkpointed block-sparse path
    C, NA = 32, 4
    fusion = StructuredFusion(C, num_anchors=NA)
    attn = EpipolarAttention(C, nhead=8, chunk_size=16, checkpoint_chunks=ckpt)
    feat0 = torch.randn(1, 80, C, requires_grad=True)
    feat1 = torch.randn(1, 80, C, requires_grad=True)
    anchors = cells[:, torch.tensor([3, 17, 40, 77])]
    r = structured_features(cells, anchors, torch.ones(1, NA, dtype=torch.bool))
    f0 = fusion(feat0, r)
    f1 = fusion(feat1, r)
    out = attn(f0, f1, band)
    b, i, j = torch.zeros(5, dtype=torch.long), torch.arange(5), torch.arange(5) + 1
    res = band_match(out, f1, band, 0.1, chunk_size=16, gt=(b, i, j))
    loss = -res.gt_log_m.clamp_min(-50).mean() + out.square().mean()
    loss.backward()
    for name, p in list(fusion.named_parameters()) + list(attn.named_parameters()):
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    assert feat0.grad.abs().sum() > 0 and feat1.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- matching
def _reference_log_dual_softmax(f0, f1, mask, temperature):
    C = f0.shape[-1]
    s = torch.einsum("blc,bsc->bls", f0, f1) / C / temperature
    m = mask | ~mask.any(-1, keepdim=True)
    s = torch.where(m, s, torch.full_like(s, NEG))
    P = torch.softmax(s, 2) * torch.softmax(s, 1)
    return torch.where(m, torch.log(P), torch.full_like(P, NEG)), m


@pytest.mark.parametrize("device", DEVICES)
def test_band_matching_dense_and_lean_agree(device):
    torch.manual_seed(3)
    rng = np.random.default_rng(9)
    B, W8, H8, C = 2, 14, 10, 32
    F, cells = _random_band(rng, B, W8, H8, 2.5)
    F, cells = F.to(device), cells.to(device)
    band = EpipolarBand.from_fundamental(F, cells, cells, 2.5, ok=torch.tensor([True, False], device=device))
    mask = band_mask(F, cells, cells, 2.5)
    mask[1] = True  # pair 1 falls back to dense matching
    f0 = (torch.randn(B, W8 * H8, C, device=device) * 3).requires_grad_()
    f1 = (torch.randn(B, W8 * H8, C, device=device) * 3).requires_grad_()
    ref, m = _reference_log_dual_softmax(f0.double(), f1.double(), mask, 0.1)
    s_ref = torch.einsum("blc,bsc->bls", f0.double(), f1.double()) / C / 0.1
    ref_lse_col = torch.where(m, s_ref, torch.full_like(s_ref, NEG)).logsumexp(1)
    logm = band_log_dual_softmax(f0, f1, mask, 0.1)
    assert torch.isfinite(logm).all()
    inside = m
    torch.testing.assert_close(logm[inside].double(), ref[inside], atol=1e-3, rtol=1e-4)
    assert (logm[~inside] == NEG).all()
    G = 40
    gb = torch.randint(0, B, (G,), device=device)
    gi = torch.randint(0, W8 * H8, (G,), device=device)
    gj = torch.randint(0, W8 * H8, (G,), device=device)
    g_dense = torch.autograd.grad(logm[gb, gi, gj].clamp_min(-100).sum(), [f0, f1], retain_graph=True)
    for block in (0, 16, 1000):  # chunked path; block-sparse plan with many / one block
        band.block_size, band._plan = block, None
        res = band_match(f0, f1, band, 0.1, chunk_size=23, gt=(gb, gi, gj))
        torch.testing.assert_close(res.gt_log_m, logm[gb, gi, gj], atol=1e-3, rtol=1e-4)
        torch.testing.assert_close(res.row_max, logm.max(2).values, atol=1e-3, rtol=1e-4)
        torch.testing.assert_close(res.col_max, logm.max(1).values, atol=1e-3, rtol=1e-4)
        torch.testing.assert_close(res.lse_col, ref_lse_col.float(), atol=1e-3, rtol=1e-4)
        assert (res.row_argmax == logm.argmax(2)).float().mean() > 0.99
        assert (res.col_argmax == logm.argmax(1)).float().mean() > 0.99
        # Gradients of the gathered GT entries equal those of the dense matrix.
        g_lean = torch.autograd.grad(res.gt_log_m.clamp_min(-100).sum(), [f0, f1])
        for a, b in zip(g_lean, g_dense):
            torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-3)
    matched, conf = mutual_nearest(res, threshold=0.0)
    P = logm.exp()
    mnn = (P == P.max(2, keepdim=True).values) & (P == P.max(1, keepdim=True).values)
    assert (matched == mnn.any(2)).float().mean() > 0.99
    assert ((conf > 0) & (conf <= 1)).all()


def test_band_matching_finds_planted_matches():
    """Features equal at true correspondences -> band matching recovers them (mutual NN)."""
    torch.manual_seed(4)
    L, C = 120, 64
    perm = torch.randperm(L)
    f0 = torch.nn.functional.normalize(torch.randn(1, L, C), dim=-1) * math.sqrt(C)
    f1 = torch.empty_like(f0)
    f1[0, perm] = f0[0] + 0.1 * torch.randn(L, C)
    mask = torch.rand(1, L, L) < 0.2
    mask[0, torch.arange(L), perm] = True
    res = band_match(f0, f1, mask, 0.1, chunk_size=50)
    matched, conf = mutual_nearest(res, threshold=0.2)
    assert matched.float().mean() > 0.95
    assert (res.row_argmax[0][matched[0]] == perm[matched[0]]).all()


# ----------------------------------------------------------------------------- structured features
def _similarity_transform(p, scale, angle, shift):
    c, s = math.cos(angle), math.sin(angle)
    Rm = torch.tensor([[c, -s], [s, c]], dtype=p.dtype)
    return scale * p @ Rm.T + torch.tensor(shift, dtype=p.dtype)


def test_structured_features_invariances():
    g = torch.Generator().manual_seed(0)
    NA = 32
    pts = torch.rand(2, 50, 2, generator=g, dtype=torch.float64) * 80
    anchors = torch.rand(2, NA, 2, generator=g, dtype=torch.float64) * 80
    av = torch.ones(2, NA, dtype=torch.bool)
    av[1, 20:] = False
    for mode in ("joint", "per_part"):
        r = structured_features(pts, anchors, av, normalization=mode)
        assert r.shape == (2, 50, 3 * NA)
        # Scaling (about any centre) leaves every part unchanged.
        rs = structured_features(_similarity_transform(pts, 2.7, 0.0, (5.0, -3.0)),
                                 _similarity_transform(anchors, 2.7, 0.0, (5.0, -3.0)), av, normalization=mode)
        torch.testing.assert_close(rs, r, atol=1e-9, rtol=1e-7)
        # Scaling + rotation together: the distance part is unchanged (per_part) or
        # unchanged up to one positive factor per point (joint).
        rr = structured_features(_similarity_transform(pts, 0.6, 1.1, (40.0, 7.0)),
                                 _similarity_transform(anchors, 0.6, 1.1, (40.0, 7.0)), av, normalization=mode)
        D, Dr = r[..., 2 * NA :], rr[..., 2 * NA :]
        if mode == "per_part":
            torch.testing.assert_close(Dr, D, atol=1e-9, rtol=1e-7)
        else:
            torch.testing.assert_close(Dr / Dr.sum(-1, keepdim=True), D / D.sum(-1, keepdim=True), atol=1e-9, rtol=1e-7)
            assert (Dr - D).abs().max() > 1e-4  # not trivially equal: the dx/dy share changed
        # The dx/dy parts do change under rotation (why D is there at all).
        assert (rr[..., :NA] - r[..., :NA]).abs().max() > 1e-3
        # L1 normalisation and invalid anchors.
        norm = r.abs().sum(-1)
        target = 1.0 if mode == "joint" else 3.0
        torch.testing.assert_close(norm, torch.full_like(norm, target))
        assert (r[1][:, 20:NA] == 0).all() and (r[1][:, NA + 20 : 2 * NA] == 0).all() and (r[1][:, 2 * NA + 20 :] == 0).all()
        # Invalid anchors contribute nothing: same as computing with the valid ones only.
        sub = structured_features(pts[1:], anchors[1:, :20], av[1:, :20], normalization=mode)
        torch.testing.assert_close(r[1:, :, torch.cat([torch.arange(20) + o for o in (0, NA, 2 * NA)])], sub)
    none = structured_features(pts, anchors, torch.zeros(2, NA, dtype=torch.bool))
    assert (none == 0).all() and torch.isfinite(none).all()


def test_select_anchors():
    g = torch.Generator().manual_seed(0)
    B, M, NA = 2, 500, 32
    p0 = torch.rand(B, M, 2, generator=g) * 100
    p1 = p0 + 3.0
    conf = torch.rand(B, M, generator=g)
    valid = conf > 0.5
    valid[1] = False
    valid[1, :10] = True  # pair 1 has only 10 candidates
    a0, a1, av = select_anchors(p0, p1, conf, valid, NA, training=False)
    b0, b1, bv = select_anchors(p0, p1, conf, valid, NA, training=False)
    assert torch.equal(a0, b0) and torch.equal(av, bv)  # deterministic at test time
    assert av[0].all() and av[1].sum() == 10
    torch.testing.assert_close(a1[av], a0[av] + 3.0)  # anchor k is one correspondence
    # Every chosen anchor is a valid match, and none repeats.
    for b in range(B):
        sel = a0[b][av[b]]
        d = (sel[:, None] - p0[b][valid[b]][None]).norm(dim=-1)
        assert (d.min(1).values < 1e-5).all()
        assert len(torch.unique(sel, dim=0)) == len(sel)
    # The first anchor is the most confident; test-time choice is spread out vs random choice.
    best = torch.where(valid[0], conf[0], -1).argmax()
    torch.testing.assert_close(a0[0, 0], p0[0, best])
    t0, _, tv = select_anchors(p0, p1, conf, valid, NA, training=True, generator=torch.Generator().manual_seed(1))
    t0b, _, _ = select_anchors(p0, p1, conf, valid, NA, training=True, generator=torch.Generator().manual_seed(2))
    assert tv[0].all() and tv[1].sum() == 10
    assert not torch.equal(t0, t0b)  # random in training, driven by the generator

    def min_gap(a):
        d = torch.cdist(a, a) + torch.eye(len(a)) * 1e9
        return d.min().item()

    assert min_gap(a0[0]) > 1.5 * min_gap(t0[0])
    z0, z1, zv = select_anchors(p0[:, :0], p1[:, :0], conf[:, :0], valid[:, :0], NA)
    assert z0.shape == (B, NA, 2) and not zv.any()

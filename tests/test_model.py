"""Tests of the SEM network's integration (sem_sfm/model): shapes, padding, empty outputs,
determinism, bands in the right units, gradients to every parameter, strict checkpoints.

The components owned by the epipolar engineer (fundamental, structured, epipolar) have their own
tests in tests/test_epipolar.py; here they are exercised through the whole model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from sem_sfm.config import ConfigError
from sem_sfm.errors import SemSfmError
from sem_sfm.model import SEM, get_config
from sem_sfm.model.checkpoint import save_checkpoint
from sem_sfm.model.epipolar import NEG
from sem_sfm.model.sem import load_checkpoint
from sem_sfm.model.fine import spatial_expectation, unfold_windows
from sem_sfm.model.position import sine_encoding
from sem_sfm.model.transformer import full_attention, linear_attention

torch.set_num_threads(min(2, torch.get_num_threads()))

#: horizontal epipolar lines (rectified stereo, pure x translation): x1^T F x0 = y0 - y1
F_RECTIFIED = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _texture(h: int, w: int, seed: int = 0) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    import cv2

    img = cv2.GaussianBlur(rng.random((h, w)).astype(np.float32), (0, 0), 1.5)
    img = (img - img.min()) / (img.max() - img.min())
    return torch.from_numpy(img)[None, None]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return SEM.from_preset("cpu").eval()


def _check_output(out, B, hw0, hw1):
    K = out["keypoints0"].shape[0]
    assert out["keypoints0"].shape == (K, 2) and out["keypoints1"].shape == (K, 2)
    assert out["confidence"].shape == (K,) and out["batch_indexes"].shape == (K,)
    assert out["matches_coarse"].shape == (K, 3) and out["fine_std"].shape == (K,)
    assert out["keypoints0"].dtype == torch.float32 and out["batch_indexes"].dtype == torch.long
    if K:
        assert int(out["batch_indexes"].min()) >= 0 and int(out["batch_indexes"].max()) < B
        assert bool((out["confidence"] > 0.2).all()) and bool((out["confidence"] <= 1.0).all())
        for kp, (h, w) in ((out["keypoints0"], hw0), (out["keypoints1"], hw1)):
            assert bool(torch.isfinite(kp).all())
            assert float(kp[:, 0].min()) >= -0.5 - 4 and float(kp[:, 0].max()) <= w - 0.5 + 4
            assert float(kp[:, 1].min()) >= -0.5 - 4 and float(kp[:, 1].max()) <= h - 0.5 + 4
    T = get_config("cpu").num_iterations
    assert out["fallback"].shape == (T, B) and out["fundamental"].shape == (T, B, 3, 3)
    assert out["hw0_c"] == (math.ceil(hw0[0] / 32) * 4, math.ceil(hw0[1] / 32) * 4)
    assert out["hw1_c"] == (math.ceil(hw1[0] / 32) * 4, math.ceil(hw1[1] / 32) * 4)


@pytest.mark.parametrize("hw0,hw1", [((64, 96), (64, 96)), ((70, 101), (45, 130))])
def test_shapes_any_size(model, hw0, hw1):
    x0 = _texture(*hw0, seed=1).expand(2, -1, -1, -1).contiguous()
    x1 = _texture(*hw1, seed=2).expand(2, -1, -1, -1).contiguous()
    with torch.no_grad():
        out = model({"image0": x0, "image1": x1})
    _check_output(out, 2, hw0, hw1)
    # keypoints of image 0 are coarse cell centres 8 * cell, inside the unpadded image
    kp0 = out["keypoints0"]
    assert bool((kp0 % 8 == 0).all())
    # the counted fallbacks add up to B * T decisions
    T = out["fallback"].shape[0]
    assert sum(v for k, v in out["fallbacks"].items() if k != "oracle") == 2 * T


def test_identical_images_match_themselves(model):
    """Even untrained, identical textured images give matches on the diagonal (i == j)."""
    x = _texture(96, 128, seed=3)
    with torch.no_grad():
        out = model({"image0": x, "image1": x.clone()})
    mc = out["matches_coarse"]
    assert mc.shape[0] > 0
    assert float((mc[:, 1] == mc[:, 2]).float().mean()) > 0.9


def test_empty_matches(model):
    """No match passes the threshold: correctly shaped empty outputs (the fine stage is skipped)."""
    strict = SEM(get_config("cpu", {"coarse_threshold": 0.999999})).eval()
    strict.load_state_dict(model.state_dict())
    x0, x1 = _texture(64, 64, 4), _texture(64, 64, 5)
    with torch.no_grad():
        out = strict({"image0": x0, "image1": x1})
        ref = model({"image0": x0, "image1": x1})
    assert ref["keypoints0"].shape[0] > 0  # the same pair has matches at the default threshold
    assert out["keypoints0"].shape == (0, 2) and out["keypoints1"].shape == (0, 2)
    assert out["confidence"].shape == (0,) and out["batch_indexes"].shape == (0,)
    assert out["fine_std"].shape == (0,) and out["matches_coarse"].shape == (0, 3)
    assert out["keypoints1"].dtype == torch.float32


def test_tiny_image(model):
    """Images smaller than one 1/32 cell are padded; everything is border: no match, no error."""
    with torch.no_grad():
        out = model({"image0": _texture(20, 17), "image1": _texture(9, 31)})
    assert out["keypoints0"].shape == (0, 2)


def test_bad_input_raises(model):
    with pytest.raises(ValueError, match="image0"):
        model({"image0": torch.rand(1, 3, 32, 32), "image1": torch.rand(1, 1, 32, 32)})
    with pytest.raises(ValueError, match="batch"):
        model({"image0": torch.rand(2, 1, 32, 32), "image1": torch.rand(1, 1, 32, 32)})


def test_deterministic_eval(model):
    x0, x1 = _texture(96, 96, 7), _texture(96, 96, 7).roll(8, dims=-1)
    with torch.no_grad():
        a = model({"image0": x0, "image1": x1})
        b = model({"image0": x0, "image1": x1})
    for k in ("keypoints0", "keypoints1", "confidence", "fundamental", "num_confident"):
        assert torch.equal(a[k], b[k]), k
    assert a["fallbacks"] == b["fallbacks"]


def test_oracle_band_restricts_matching_in_cell_units(model):
    """With a known F (horizontal lines) the matching matrix of every iteration t >= 1 is NEG
    outside the band |y1 - y0| <= s0 * 8 px, and band share / recall agree with the geometry."""
    s0 = 1.0
    m = SEM(get_config("cpu", {"band_half_width": s0})).eval()
    m.load_state_dict(model.state_dict())
    x0, x1 = _texture(64, 96, 11), _texture(64, 96, 12)
    h, w = 8, 12  # coarse grid
    iy = torch.arange(h * w) // w
    same_row = torch.arange(h * w)
    gt = torch.stack([torch.zeros(h * w, dtype=torch.long), same_row, same_row], 1)  # on the line
    far = torch.stack([torch.zeros(h * w, dtype=torch.long), same_row, (same_row + 3 * w) % (h * w)], 1)
    with torch.no_grad():
        out = m({"image0": x0, "image1": x1, "F": F_RECTIFIED[None], "gt_matches": torch.cat([gt, far])})
        near = m({"image0": x0, "image1": x1, "F": F_RECTIFIED[None], "gt_matches": gt,
                  "return_log_matrices": True})
    inside = (iy[:, None] - iy[None, :]).abs() <= s0  # (L, S) rows within one cell
    T = out["fallback"].shape[0]
    assert out["fallbacks"]["oracle"] == T and not bool(out["fallback"].any())
    lm = near["log_matrices"]
    assert len(lm) == T + 1
    assert bool((lm[0] > -1e3).all())  # M_0 is global
    for t in range(1, T + 1):
        assert bool((lm[t][0][~inside] <= -1e4 + 1e-3).all())
        assert bool((lm[t][0][inside] > -1e3).all())
    expected_share = inside.float().mean()
    assert torch.allclose(out["band_share"], expected_share.expand(T), atol=1e-6)
    # the first half of the GT lies on the line, the other half 3 rows (24 px > 8 px) away
    assert torch.allclose(near["band_recall"], torch.ones(T))
    assert torch.allclose(out["band_recall"], torch.full((T,), 0.5))
    # GT log-probabilities: shape (T+1, G), floor outside the band
    lp = out["gt_log_probs"]
    assert lp.shape == (T + 1, 2 * h * w)
    assert bool((lp[1:, h * w:] == lp.min()).all()) and float(lp.min()) == pytest.approx(math.log(1e-6))
    # every final match lies in the band
    d = (out["keypoints1"][:, 1] - 8 * (out["matches_coarse"][:, 2] // w).float()).abs()
    rows0 = out["matches_coarse"][:, 1] // w
    rows1 = out["matches_coarse"][:, 2] // w
    assert bool(((rows0 - rows1).abs() <= s0).all())
    assert bool((d <= 4 + 1e-4).all())


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    conf = get_config("cpu", {"block_dims": [16, 24, 32, 32, 32], "initial_dim": 16, "nhead": 4,
                              "num_anchors": 8})
    m = SEM(conf).train()
    x0, x1 = _texture(64, 64, 21).repeat(2, 1, 1, 1), _texture(64, 64, 22).repeat(2, 1, 1, 1)
    idx = torch.arange(10, 40)
    gt = torch.stack([torch.cat([torch.zeros(30), torch.ones(30)]).long(), idx.repeat(2), (idx + 1).repeat(2)], 1)
    total = 0.0
    # oracle F: the band path (epipolar layers); no F: the global fallback layers
    for extra in ({"F": F_RECTIFIED[None].repeat(2, 1, 1)}, {}):
        out = m({"image0": x0, "image1": x1, "gt_matches": gt, **extra})
        assert out["gt_log_probs"].shape == (conf.num_iterations + 1, 60)
        assert out["fine_gt_offsets"].shape == (60, 2) and out["fine_gt_matches"].shape == (60, 3)
        loss = -out["gt_log_probs"].mean(1).sum() + out["fine_gt_offsets"].square().sum() + out["fine_gt_std"].sum()
        loss.backward()
        total += float(loss.detach())
    assert math.isfinite(total)
    missing = [n for n, p in m.named_parameters() if p.grad is None or float(p.grad.abs().sum()) == 0.0]
    assert not missing, f"no gradient reaches: {missing}"


def test_checkpoint_round_trip(tmp_path, model):
    x0, x1 = _texture(64, 96, 31), _texture(64, 96, 32)
    path = save_checkpoint(model, tmp_path / "sem.pt", meta={"note": "test"})
    loaded = SEM.from_checkpoint(path).eval()
    assert loaded.conf == model.conf and loaded.checkpoint_meta == {"note": "test"}
    with torch.no_grad():
        a = model({"image0": x0, "image1": x1})
        b = loaded({"image0": x0, "image1": x1})
    assert torch.equal(a["keypoints1"], b["keypoints1"]) and torch.equal(a["confidence"], b["confidence"])
    # fp16 storage: half the size, loads into float32, same model up to fp16 rounding
    half = save_checkpoint(model, tmp_path / "sem16.pt", half=True)
    assert half.stat().st_size < 0.6 * path.stat().st_size
    m16 = load_checkpoint(half)
    assert all(p.dtype == torch.float32 for p in m16.parameters())
    w, w16 = model.state_dict(), m16.state_dict()
    assert all(torch.allclose(w[k].float(), w16[k].float(), rtol=1e-3, atol=1e-4) for k in w)
    # refusing to overwrite
    with pytest.raises(SemSfmError, match="exists"):
        save_checkpoint(model, path, overwrite=False)


def test_checkpoint_strict_loading(tmp_path, model):
    path = save_checkpoint(model, tmp_path / "sem.pt")
    ckpt = torch.load(path, weights_only=True)
    sd = ckpt["state_dict"]
    k = next(iter(sd))
    bad = dict(ckpt, state_dict={**{kk: v for kk, v in sd.items() if kk != k}, k + "_renamed": sd[k]})
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(SemSfmError, match="does not fit"):
        SEM.from_checkpoint(tmp_path / "bad.pt")
    # a config key that does not exist
    torch.save(dict(ckpt, config={**ckpt["config"], "no_such_key": 1}), tmp_path / "badconf.pt")
    with pytest.raises(SemSfmError, match="no_such_key"):
        SEM.from_checkpoint(tmp_path / "badconf.pt")
    torch.save(dict(ckpt, version=99), tmp_path / "v99.pt")
    with pytest.raises(SemSfmError, match="version"):
        SEM.from_checkpoint(tmp_path / "v99.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(SemSfmError, match="junk.pt"):
        SEM.from_checkpoint(tmp_path / "junk.pt")


def test_config_strict_and_presets():
    paper, cpu = get_config("paper"), get_config("cpu")
    assert paper.num_iterations == 4 and paper.band_half_width == 10 and paper.num_anchors == 32
    assert paper.sigma_h == 0.5 and paper.coarse_threshold == 0.2 and paper.block_dims[2] == 256
    assert cpu.block_dims[2] < paper.block_dims[2]
    with pytest.raises(ConfigError, match="band_halfwidth"):
        get_config("cpu", {"band_halfwidth": 3})
    with pytest.raises(ConfigError, match="unknown preset"):
        get_config("gpu")
    with pytest.raises(ConfigError):
        get_config("cpu", {"nhead": 5})
    shared = SEM(get_config("cpu", {"share_iteration_weights": True, "num_iterations": 3}))
    assert len(shared.iterations) == 1
    n_sep = sum(p.numel() for p in SEM.from_preset("cpu", {"num_iterations": 3}).parameters())
    assert sum(p.numel() for p in shared.parameters()) < n_sep


# ---------------------------------------------------------------- components


def test_sine_encoding_layout():
    pe = sine_encoding(8, 3, 4)
    assert pe.shape == (8, 3, 4)
    # channel 0 = sin(x * 1) with x the 1-based column; channel 3 = cos(y * 1)
    assert torch.allclose(pe[0, 0], torch.sin(torch.arange(1, 5).float()))
    assert torch.allclose(pe[3, :, 0], torch.cos(torch.arange(1, 4).float()))


def test_linear_attention_matches_explicit_formula():
    torch.manual_seed(0)
    q, k, v = torch.randn(2, 5, 3, 4), torch.randn(2, 7, 3, 4), torch.randn(2, 7, 3, 4)
    kv_mask = torch.ones(2, 7, dtype=torch.bool)
    kv_mask[1, 5:] = False
    out = linear_attention(q, k, v, None, kv_mask)
    phi = lambda x: torch.nn.functional.elu(x) + 1  # noqa: E731
    for b in range(2):
        n = int(kv_mask[b].sum())
        for h in range(3):
            a = phi(q[b, :, h]) @ phi(k[b, :n, h]).T  # (5, n)
            ref = (a / a.sum(1, keepdim=True)) @ v[b, :n, h]
            assert torch.allclose(out[b, :, h], ref, atol=1e-5)
    # full attention ignores masked keys
    full = full_attention(q, k, v, None, kv_mask)
    ref = full_attention(q[1:], k[1:, :5], v[1:, :5])
    assert torch.allclose(full[1:], ref, atol=1e-5)


def test_fine_windows_and_expectation():
    # window of cell (ix, iy) is centred on 1/2-pixel (4 ix, 4 iy)
    f = torch.arange(16 * 16, dtype=torch.float32).view(1, 1, 16, 16)
    win = unfold_windows(f, 5)  # (1, 16, 25, 1)
    assert win.shape == (1, 16, 25, 1)
    cell = 1 * 4 + 2  # iy = 1, ix = 2 -> centre (8, 4) in the 1/2 map (row 4, col 8)
    assert float(win[0, cell, 12, 0]) == float(f[0, 0, 4, 8])
    assert float(win[0, cell, 0, 0]) == float(f[0, 0, 2, 6])
    # a delta heatmap at the right-middle entry: expectation (1, 0), std ~0
    heat = torch.zeros(1, 5, 5)
    heat[0, 2, 4] = 1.0
    mean, std = spatial_expectation(heat)
    assert torch.allclose(mean, torch.tensor([[1.0, 0.0]])) and float(std) < 1e-4
    uni = torch.full((1, 5, 5), 1 / 25)
    mean, std = spatial_expectation(uni)
    assert torch.allclose(mean, torch.zeros(1, 2), atol=1e-6)
    assert float(std) == pytest.approx(2 * math.sqrt((1 + 0.25 + 0 + 0.25 + 1) / 5), rel=1e-4)


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("block,workers", [(1 << 21, 1), (200, 1), (37, 1), (37, 3)])
def test_fast_band_match_equals_band_match(masked, block, workers):
    """The inference matcher gives band_match's results (incl. underflowing rows/columns)."""
    from sem_sfm.model.epipolar import band_log_dual_softmax, band_match
    from sem_sfm.model.sem import fast_band_match

    n_threads = torch.get_num_threads()
    torch.manual_seed(0)
    f0, f1 = torch.randn(2, 50, 16) * 3, torch.randn(2, 40, 16) * 3
    f0[0, 7] *= 40  # one very peaked row: other rows underflow against the block maximum
    mask = (torch.rand(2, 50, 40) < 0.3) if masked else None
    if masked:
        mask[1, 3] = False  # an empty row: filled (global) by both
    gt = (torch.tensor([0, 1, 1]), torch.tensor([7, 3, 10]), torch.tensor([5, 6, 39]))
    ref = band_match(f0, f1, mask, 0.1, gt=gt)
    got = fast_band_match(f0, f1, mask, 0.1, gt=gt, block_entries=block, workers=workers)
    assert torch.get_num_threads() == n_threads  # the worker threads leave the setting as it was
    dense = band_log_dual_softmax(f0, f1, mask, 0.1)
    assert torch.allclose(got.row_max, dense.max(2).values, atol=1e-3, rtol=1e-5)
    for name in ("row_max", "col_max", "lse_row", "lse_col", "gt_log_m"):
        assert torch.allclose(getattr(got, name), getattr(ref, name), atol=1e-3, rtol=1e-5), name
    assert torch.equal(got.row_argmax, ref.row_argmax)
    # mutual nearest neighbours by value agree with band_match's arg-max test
    mutual_ref = ref.col_argmax.gather(1, ref.row_argmax) == torch.arange(50)[None]
    assert torch.equal(SEM._mutual(got), mutual_ref) and torch.equal(SEM._mutual(ref), mutual_ref)


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("block_size", [256, 8, 0])
def test_fast_band_match_lazy_band_equals_dense_mask(workers, block_size):
    """An EpipolarBand gives what its dense boolean mask gives: padding keys, a fallback pair, empty rows;
    and counts the band. Along its block-sparse plan (``block_size`` 256: one block; 8: six blocks of
    similar queries, each over its keys' union) and without one (0: dense blocks, float masks)."""
    from sem_sfm.model.epipolar import EpipolarBand, band_match
    from sem_sfm.model.sem import _grid, fast_band_match

    torch.manual_seed(1)
    xy0 = _grid(6, 8, 8, "cpu")[None].repeat(3, 1, 1)
    xy1 = _grid(5, 9, 8, "cpu")[None].repeat(3, 1, 1)
    F = torch.randn(3, 3, 3)
    F[2] = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 100.0]])  # y1 = y0 + 100: rows empty
    ok = torch.tensor([True, False, True])
    kv = torch.ones(3, 45, dtype=torch.bool)
    kv[:, 40:] = False
    qv = torch.ones(3, 48, dtype=torch.bool)
    qv[:, 44:] = False
    f0, f1 = torch.randn(3, 48, 16) * 2, torch.randn(3, 45, 16) * 2
    band = EpipolarBand.from_fundamental(F, xy0, xy1, 9.0, ok, key_valid=kv)
    band.block_size = block_size
    dense = band.dense()
    assert not bool(dense[2].all()) and bool(dense[2, :, :40].all())  # empty rows: every valid key
    if block_size == 8:  # the plan computes less than every (query, key) pair
        assert len(band.blocks()[0][1]) == 6 and band.computed_share() < 0.8
    gt = (torch.tensor([0, 1, 2, 0]), torch.tensor([3, 5, 7, 40]), torch.tensor([4, 44, 2, 30]))
    stats = {"query_valid": qv}
    got = fast_band_match(f0, f1, band, 0.1, gt=gt, block_entries=90, stats=stats, workers=workers)
    ref = fast_band_match(f0, f1, dense, 0.1, gt=gt, block_entries=1 << 20, workers=1)
    lean = band_match(f0, f1, band, 0.1, gt=gt)
    for name in ("row_max", "col_max", "lse_row", "lse_col", "gt_log_m"):
        assert torch.allclose(getattr(got, name), getattr(ref, name), atol=1e-4, rtol=1e-5), name
        assert torch.allclose(getattr(got, name), getattr(lean, name), atol=1e-3, rtol=1e-5), name
    assert torch.equal(got.row_argmax, ref.row_argmax) and torch.equal(got.row_argmax, lean.row_argmax)
    assert torch.equal(stats["band_keys"], (dense & qv[:, :, None]).sum((1, 2)).float())



@pytest.mark.parametrize("kind", ["dense", "bool", "band", "band_large"])
def test_fast_band_match_kept_similarities_equal_recomputed(kind, monkeypatch):
    """Pass 2 on pass 1's kept similarities gives what recomputing them gives (to GEMM rounding): every field, also
    for columns outside every band, a fallback pair, empty rows, and features large enough that the
    matcher falls back to recomputing (``band_large``)."""
    import sem_sfm.model.sem as sem_mod
    from sem_sfm.model.epipolar import EpipolarBand

    torch.manual_seed(2)
    xy0 = sem_mod._grid(6, 8, 8, "cpu")[None].repeat(3, 1, 1)
    xy1 = sem_mod._grid(5, 9, 8, "cpu")[None].repeat(3, 1, 1)
    f0, f1 = torch.randn(3, 48, 16) * 2, torch.randn(3, 45, 16) * 2
    if kind == "band_large":
        f0 *= 60.0
    F = torch.randn(3, 3, 3)
    F[2] = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 100.0]])  # rows with empty bands
    kv = torch.ones(3, 45, dtype=torch.bool)
    kv[:, 40:] = False
    mask = None
    if kind == "bool":
        mask = torch.rand(3, 48, 45) < 0.3
        mask[1, 3] = False
        mask[:, :, 7] = False  # a key inside no row's mask
    elif kind.startswith("band"):
        mask = EpipolarBand.from_fundamental(F, xy0, xy1, 9.0, torch.tensor([True, False, True]), key_valid=kv)
    gt = (torch.tensor([0, 1, 2]), torch.tensor([3, 5, 7]), torch.tensor([4, 40, 2]))
    got = sem_mod.fast_band_match(f0, f1, mask, 0.1, gt=gt, block_entries=90, workers=2)
    monkeypatch.setattr(sem_mod, "SIMILARITY_STORE_MAX_ENTRIES", 0)
    ref = sem_mod.fast_band_match(f0, f1, mask, 0.1, gt=gt, block_entries=90, workers=2)
    assert torch.equal(got.row_argmax, ref.row_argmax)
    for name in ("row_max", "col_max", "lse_row", "lse_col", "gt_log_m"):  # GEMM rounding may differ by buffer
        assert torch.allclose(getattr(got, name), getattr(ref, name), atol=1e-5, rtol=1e-6), name
    if mask is not None:
        assert bool((ref.col_max == NEG).any())  # the case of a column outside every band is exercised


def test_gather_windows_equals_unfold():
    """The inference window gather gives unfold's windows (borders zero-padded), any memory format."""
    from sem_sfm.model.fine import gather_windows

    torch.manual_seed(0)
    f = torch.randn(2, 6, 24, 32)
    cells = torch.tensor([0, 7, 8, 13, 47, 40, 5])
    b = torch.tensor([0, 1, 1, 0, 1, 0, 1])
    ref = unfold_windows(f, 5)[b, cells]
    for feat in (f, f.contiguous(memory_format=torch.channels_last)):
        got = gather_windows(feat, 5, b, cells)
        assert got.shape == (7, 25, 6) and torch.equal(got, ref)
    assert float(ref[0, 0].abs().sum()) == 0.0  # the top-left window of cell 0 reaches into the padding


def test_backbone_folded_batchnorm_equals_train_path():
    """The eval-mode BatchNorm folding gives the same features as the unfused modules."""
    from sem_sfm.model.backbone import ResNetFPN_32_8_2

    torch.manual_seed(0)
    bb = ResNetFPN_32_8_2(8, (8, 16, 16, 16, 16))
    bb.train()
    x = torch.rand(2, 1, 64, 96)
    with torch.no_grad():
        bb(x)  # non-trivial running statistics
        bb.eval()
        fused = bb(x)
        for m in bb.modules():  # reference: modules in eval mode without folding
            if isinstance(m, torch.nn.BatchNorm2d):
                m.forward = lambda t, m=m: torch.nn.functional.batch_norm(
                    t, m.running_mean, m.running_var, m.weight, m.bias, False, 0.0, m.eps)
                m.training = True  # makes conv_bn take the unfused path
        ref = bb(x)
    assert fused[0].shape == (2, 16, 2, 3) and fused[1].shape == (2, 16, 8, 12) and fused[2].shape == (2, 8, 32, 48)
    for a, b in zip(fused, ref):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)


def test_dense_band_equals_epipolar_band():
    from sem_sfm.model.epipolar import EpipolarBand
    from sem_sfm.model.sem import _dense_band, _grid

    torch.manual_seed(0)
    xy0 = _grid(6, 8, 8, "cpu")[None].repeat(2, 1, 1)
    xy1 = _grid(5, 9, 8, "cpu")[None].repeat(2, 1, 1)
    F = torch.randn(2, 3, 3)
    F[1] = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 100.0]])  # line y1 = y0 + 100: misses
    ok = torch.tensor([True, False])
    kv = torch.ones(2, 45, dtype=torch.bool)
    kv[:, 40:] = False  # padding
    for okk in (ok, torch.ones(2, dtype=torch.bool)):
        ref = EpipolarBand.from_fundamental(F, xy0, xy1, 9.0, okk).dense()
        assert torch.equal(_dense_band(F, xy0, xy1, 9.0, okk), ref)
        ref = EpipolarBand.from_fundamental(F, xy0, xy1, 9.0, okk, key_valid=kv).dense()
        assert torch.equal(_dense_band(F, xy0, xy1, 9.0, okk, key_valid=kv), ref)


def test_match_pair_cli(tmp_path, caplog):
    """``sem-sfm match-pair`` writes a PNG (random weights: warns), refuses to overwrite."""
    import cv2

    from sem_sfm.cli import main

    img = (_texture(120, 160, 41)[0, 0].numpy() * 255).astype(np.uint8)
    p0, p1 = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(p0), img)
    cv2.imwrite(str(p1), np.roll(img, 8, axis=1))
    out = tmp_path / "m.png"
    from sem_sfm.match import find_default_checkpoint

    rc = main(["match-pair", str(p0), str(p1), "--output_path", str(out), "--show-bands", "--device", "cpu"])
    assert rc == 0
    if find_default_checkpoint() is None:  # no shipped weights: random init, said loudly
        assert "RANDOMLY INITIALISED" in caplog.text
    # an explicit checkpoint
    ck = save_checkpoint(SEM.from_preset("cpu"), tmp_path / "ck.pt")
    out2 = tmp_path / "m2.png"
    assert main(["match-pair", str(p0), str(p1), "--output_path", str(out2), "--checkpoint", str(ck),
                 "--device", "cpu"]) == 0
    assert cv2.imread(str(out2)) is not None
    pic = cv2.imread(str(out))
    assert pic is not None and pic.shape[1] == 320 and pic.shape[0] >= 120
    assert main(["match-pair", str(p0), str(p1), "--output_path", str(out)]) == 2  # exists: refused
    assert main(["match-pair", str(p0), str(tmp_path / "missing.png"), "--output_path", str(tmp_path / "x.png")]) == 2


def test_match_pair_draws_the_matches_sem_sfm_match_keeps(tmp_path):
    """The picture shows what the pipeline uses: ``match-pair`` and ``sem-sfm match`` keep the same
    matches of a pair (same filters, same coordinates); ``raw=True`` shows SEM's unfiltered output."""
    import cv2

    from sem_sfm import h5io
    from sem_sfm.match import MatchConfig, run_match
    from sem_sfm.match_pair import match_pair

    img = (_texture(120, 160, 43)[0, 0].numpy() * 255).astype(np.uint8)
    img[:, :40] = 128  # a flat strip: the constant-patch filter has something to drop
    imgs = tmp_path / "imgs"
    imgs.mkdir()
    cv2.imwrite(str(imgs / "a.png"), img)
    cv2.imwrite(str(imgs / "b.png"), np.roll(img, 8, axis=1))
    (tmp_path / "pairs.txt").write_text("a.png b.png\n")
    run_match(imgs, tmp_path / "pairs.txt", tmp_path / "m.h5", MatchConfig(device="cpu"))  # the defaults
    k0, k1, sc = h5io.read_raw_matches(tmp_path / "m.h5", "a.png", "b.png")
    res = match_pair(imgs / "a.png", imgs / "b.png", tmp_path / "p.png", device="cpu")
    raw = match_pair(imgs / "a.png", imgs / "b.png", tmp_path / "r.png", device="cpu", raw=True)
    assert 20 < res["num_matches"] == len(k0) < raw["num_matches"] == res["num_raw_matches"]
    order = lambda k: np.lexsort((k[:, 1], k[:, 0]))  # noqa: E731
    np.testing.assert_allclose(res["keypoints0"][order(res["keypoints0"])], k0[order(k0)], atol=1e-4)
    np.testing.assert_allclose(np.sort(res["confidence"]), np.sort(sc), atol=1e-5)


def test_oracle_band_with_padding(model):
    """Band path on sizes that need padding (lazy bands with key padding for attention, dense
    masks for matching): padded cells never match, band share counts real cells only."""
    x0, x1 = _texture(70, 101, 51), _texture(45, 130, 52)
    with torch.no_grad():
        out = model({"image0": x0, "image1": x1, "F": F_RECTIFIED[None]})
    _check_output(out, 1, (70, 101), (45, 130))
    assert bool(torch.isfinite(out["band_share"]).all()) and bool((out["band_share"] <= 1).all())
    h1, w1 = out["hw1_c"]
    j = out["matches_coarse"][:, 2]
    assert bool(((j % w1) < math.ceil(130 / 8)).all()) and bool(((j // w1) < math.ceil(45 / 8)).all())


@pytest.mark.parametrize("sizes", [((64, 96), (64, 96)), ((70, 101), (45, 130))])
def test_threaded_inference_equals_single_thread(model, sizes):
    """The CPU inference path with n > 1 threads (one intra-op thread, explicit worker threads for
    the backbones, band plan, band attention and matcher) gives the 1-thread results and leaves
    the thread setting as it was; batch of 2, oracle band and estimated F."""
    (h0, w0), (h1, w1) = sizes
    x0 = torch.cat([_texture(h0, w0, 61), _texture(h0, w0, 62)])
    x1 = torch.cat([_texture(h1, w1, 63), _texture(h1, w1, 64)])
    # two iterations (the second with random weights of its own), a low threshold: ~20 matches
    m = SEM(get_config("cpu", {"num_iterations": 2, "coarse_threshold": 0.01})).eval()
    m.load_state_dict(model.state_dict(), strict=False)
    prev = torch.get_num_threads()
    outs = {}
    try:
        for n in (1, 2):
            torch.set_num_threads(n)
            with torch.no_grad():
                outs[n] = [m({"image0": x0, "image1": x1, "F": F_RECTIFIED[None].repeat(2, 1, 1)}),
                           m({"image0": x0, "image1": x1})]
            assert torch.get_num_threads() == n
    finally:
        torch.set_num_threads(prev)
    assert outs[1][0]["fallbacks"]["oracle"] == 4
    if sizes[0] == sizes[1]:  # (random weights find next to nothing on the padded pair)
        assert all(o["keypoints0"].shape[0] >= 5 for o in outs[1])
    for a, b in zip(outs[1], outs[2]):
        for k in ("matches_coarse", "batch_indexes", "fallback_reason", "num_confident"):
            assert torch.equal(a[k], b[k]), k
        for k in ("keypoints0", "keypoints1", "confidence", "fine_std", "band_share"):
            assert torch.allclose(a[k], b[k], atol=1e-4, rtol=1e-4, equal_nan=True), k

"""SEM, the Structured Epipolar Matcher (Chang, Yu, Zhang, CVPR 2023), as one ``nn.Module``.

Architecture (paper Fig. 3; choices not fixed by the paper are tagged [R1]..[R6] as numbered in
``shared/design/sem_model.md`` and documented in :class:`~sem_sfm.model.config.SEMConfig`)::

    backbone (deepened ResNet-18 FPN)  -> f32 (1/32), f8 (1/8, d_model), f2 (1/2, d_fine)
    sine positional encoding on f32 and f8
    f32 <- vanilla self+cross layer;  f8 <- linear self+cross layer
    f32 += Conv1x1(Down(f8)),  f8 += Conv1x1(Up(f32))                        (paper Eq. 1)
    M_0 = dual_softmax(f8_0, f8_1)
    for t = 1..T:                                                            (own weights per t [R6])
        confident = mutual-NN(M_{t-1}) & conf > sigma_h                      (no gradient)
        anchors   = N_A confident pairs (deterministic at inference)         [R4]
        f8       += MLP_t(concat(f8, r))      r = L1-normalised (dx, dy, dist) to the anchors
        F_t       = robust fundamental matrix of the confident pairs         (no gradient) [R2]
        f32       = vanilla self+cross layer_t (global context)
        f8_0, f8_1 = cross attention restricted to each token's epipolar band (half-width s0) [R1]
        f32, f8   = cross-scale fusion_t (Eq. 1 again, see ``fuse_scales_each_iteration``)
        M_t       = dual softmax of similarities restricted to the band
        (a pair without a usable F falls back to global attention / matching; counted) [R3]
    coarse matches of M_T (conf > 0.2, mutual NN, border) -> LoFTR fine refinement at 1/2

Coordinates: pixel-centre origin (the centre of pixel (0, 0) is (0, 0)), in input-image pixels.
Coarse cell ``i = iy * w_c + ix`` of an image's 1/8 grid is centred on pixel ``(8 ix, 8 iy)``
(same convention as ``sem_sfm/training/supervision.py``). Images are padded at the bottom/right
to multiples of 32 inside the model; the grids ``hw0_c``, ``hw1_c`` are those of the padded images
and cells of the padding never match.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any, Mapping

import torch
import torch.nn.functional as F
from torch import nn

from .aliked import AlikedBackbone
from .backbone import ResNetFPN_32_8_2
from .checkpoint import checkpoint_config, load_weights, read_checkpoint
from .config import SEMConfig, get_config
from .epipolar import (
    NEG,
    BandMatchResult,
    EpipolarAttention,
    EpipolarBand,
    band_log_dual_softmax,
    band_match,
    epipolar_lines,
    fill_empty_rows,
    for_blocks,
)
from .fundamental import estimate_fundamental
from .structured import StructuredFusion, select_anchors, structured_features
from .fine import FineRefinement
from .position import PositionEncodingSine
from .transformer import EncoderLayer, SelfCrossBlock

#: log-probabilities gathered at ground-truth matches are clamped here (LoFTR clamps M at 1e-6)
LOG_PROB_FLOOR = math.log(1e-6)
#: at inference, the banded matching runs :func:`fast_band_match` (every entry computed, block by
#: block, band masks expanded per block; no L x S tensor) up to this many (B * L * S) entries
#: (640x480: 23 M); above it the lazy block-sparse ``band_match`` (832x832, paper: 117 M entries,
#: measured faster than the former dense-mask matcher there, and 2.8x leaner)
DENSE_MASK_MAX_ENTRIES = 1 << 25
#: names of the fallback counters in ``out["fallbacks"]`` (codes of fundamental.FallbackReason)
FALLBACK_NAMES = ("ok", "too_few_confident", "too_few_inliers", "low_inlier_ratio", "degenerate")


class ScaleFusion(nn.Module):
    """Paper Eq. 1: ``f32 += Conv1x1(Down(f8))``, ``f8 += Conv1x1(Up(f32))`` (both from the inputs).

    Down = 4x4 average pooling (1/8 -> 1/32), Up = bilinear upsampling (align_corners=True).
    ``with_down=False`` (the last iteration, whose 1/32 output nobody reads) keeps only the f8 update.
    """

    def __init__(self, d_model: int, d_global: int, with_down: bool = True):
        super().__init__()
        self.down = nn.Conv2d(d_model, d_global, kernel_size=1, bias=True) if with_down else None
        self.up = nn.Conv2d(d_global, d_model, kernel_size=1, bias=True)

    def forward(self, f32: torch.Tensor, f8: torch.Tensor):
        """f32 ``(B, Cg, h, w)``, f8 ``(B, C, 4h, 4w)`` -> fused (f32, f8), same shapes."""
        u = self.up(F.interpolate(f32, size=f8.shape[-2:], mode="bilinear", align_corners=True))
        if self.down is not None:
            f32 = f32 + self.down(F.avg_pool2d(f8, kernel_size=4, stride=4))
        return f32, f8 + u


class _StageTimer:
    """``torch.profiler.record_function(name)`` that also adds its wall seconds to ``times[name]`` and the
    process's CPU seconds (all threads) to ``times[name + ":cpu"]``."""

    __slots__ = ("name", "times", "rf", "t0", "c0")

    def __init__(self, name: str, times: dict | None):
        self.name, self.times = name, times
        self.rf = torch.profiler.record_function(name)

    def __enter__(self):
        self.rf.__enter__()
        if self.times is not None:
            self.t0, self.c0 = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        if self.times is not None:
            t = self.times
            t[self.name] = t.get(self.name, 0.0) + time.perf_counter() - self.t0
            t[self.name + ":cpu"] = t.get(self.name + ":cpu", 0.0) + time.process_time() - self.c0
        return self.rf.__exit__(*exc)


class IterationBlock(nn.Module):
    """The layers of one epipolar iteration t."""

    def __init__(self, conf: SEMConfig, last: bool = False):
        super().__init__()
        d_model, d_global = conf.block_dims[2], conf.block_dims[4]
        self.structured = StructuredFusion(d_model, conf.num_anchors)
        self.global_layer = SelfCrossBlock(d_global, conf.nhead, attention="full")
        self.epipolar = EpipolarAttention(d_model, conf.nhead)
        self.fallback_cross = (
            EncoderLayer(d_model, conf.nhead, attention="linear") if conf.fallback_attention == "linear" else None
        )
        # the last iteration's 1/32 output is not used: no Down branch there (no dead weights)
        self.scale_fusion = ScaleFusion(d_model, d_global, with_down=not last) if conf.fuse_scales_each_iteration else None


def _to_map(x: torch.Tensor, h: int, w: int) -> torch.Tensor:
    """(B, h*w, C) -> (B, C, h, w)."""
    return x.transpose(1, 2).reshape(x.shape[0], -1, h, w)


def _to_tokens(x: torch.Tensor) -> torch.Tensor:
    """(B, C, h, w) -> (B, h*w, C)."""
    return x.flatten(2).transpose(1, 2)


def _img_device(data: Mapping[str, Any]) -> torch.device:
    """Device of ``data["image0"]`` (CPU for anything that is not a tensor: forward raises later)."""
    img = data.get("image0")
    return img.device if torch.is_tensor(img) else torch.device("cpu")


def _grid(h: int, w: int, stride: int, device) -> torch.Tensor:
    """Pixel-centre locations ``(h*w, 2)`` (x, y) of the cells of a stride-``stride`` grid."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([xs, ys], dim=-1).reshape(-1, 2).float() * stride


def _valid_cells(hw_in: tuple[int, int], hw_c: tuple[int, int], stride: int, device) -> torch.Tensor:
    """``(h_c*w_c,)`` bool: cells whose centre ``stride * cell`` lies inside the unpadded image."""
    hv, wv = math.ceil(hw_in[0] / stride), math.ceil(hw_in[1] / stride)
    ys, xs = torch.meshgrid(torch.arange(hw_c[0], device=device), torch.arange(hw_c[1], device=device), indexing="ij")
    return ((ys < hv) & (xs < wv)).reshape(-1)


def _inner_cells(hw_in: tuple[int, int], hw_c: tuple[int, int], border: int, device) -> torch.Tensor:
    """``(h_c*w_c,)`` bool: valid 1/8 cells at least ``border`` cells away from the image edges."""
    hv, wv = math.ceil(hw_in[0] / 8), math.ceil(hw_in[1] / 8)
    ys, xs = torch.meshgrid(torch.arange(hw_c[0], device=device), torch.arange(hw_c[1], device=device), indexing="ij")
    ok = (ys >= border) & (ys < hv - border) & (xs >= border) & (xs < wv - border)
    return ok.reshape(-1)


@torch.no_grad()
def _dense_band(F: torch.Tensor, xy0: torch.Tensor, xy1: torch.Tensor, half_width: float,
                ok: torch.Tensor, key_valid: torch.Tensor | None = None) -> torch.Tensor:
    """The filled band mask ``(B, L, S)`` bool of ``EpipolarBand.from_fundamental(...).dense()``,
    built with fewer passes (in-place ops): key j within ``half_width`` of query i's line; empty
    rows and pairs without F (``ok`` False) get every key; padded keys (``key_valid`` False) none."""
    lines = epipolar_lines(torch.nan_to_num(F.to(xy0.dtype)), xy0)  # (B, L, 3)
    keys = torch.cat([xy1, torch.ones_like(xy1[..., :1])], dim=-1)  # (B, S, 3)
    m = torch.bmm(lines, keys.transpose(1, 2)).abs_() <= half_width
    if key_valid is None:
        m |= ~m.any(dim=-1, keepdim=True)
        if not bool(ok.all()):
            m[~ok] = True
        return m
    kv = key_valid[:, None, :].to(torch.bool)  # (B, 1, S)
    m &= kv
    m |= ~m.any(dim=-1, keepdim=True) & kv
    if not bool(ok.all()):
        m[~ok] = kv[~ok].expand(-1, m.shape[1], -1)
    return m


def _lse(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``logsumexp`` along ``dim`` without denormals: terms more than 80 below the maximum count as
    ``e^-80`` (relative error at most n * e^-80); much faster on CPUs than ``torch.logsumexp``."""
    m = x.amax(dim=dim, keepdim=True)
    return (x - m).clamp_min_(-80.0).exp_().sum(dim).log_().add_(m.squeeze(dim))


def _keep_block(mask, b: int, a: int, e: int, out: torch.Tensor, kvf: torch.Tensor | None) -> torch.Tensor | None:
    """Rows ``a:e`` of pair ``b``'s filled band as floats ``(e - a, S)``: 1.0 = key allowed, 0.0 = not.

    ``mask``: a (B, L, S) bool tensor, an :class:`EpipolarBand` (its lines times the keys, one small
    GEMM per block) or None (returns None: every key). Built with float arithmetic only (CPU bool
    kernels are ~20x slower than float ones): ``|d| <= w`` is ``clamp(sign(w - |d|) + 1, max=1)``,
    exact because ``w - |d| >= 0`` iff ``|d| <= w`` in IEEE arithmetic. Empty rows get every key
    (every valid key: ``kvf`` (B, S) float 1/0 padding mask of an EpipolarBand).
    """
    if mask is None:
        return None
    n = e - a
    kv = None
    if isinstance(mask, EpipolarBand):
        kv = None if kvf is None else kvf[b]
        if mask.dense_pairs is not None and bool(mask.dense_pairs[b]):  # pair without F: global
            return None if kv is None else out[:n].copy_(kv[None].expand(n, -1))
        keep = torch.mm(mask.lines[b, a:e], mask.keys[b].t(), out=out[:n])  # signed distances
        keep.abs_().neg_().add_(mask.half_width).sign_().add_(1.0).clamp_max_(1.0)
        if kv is not None:
            keep.mul_(kv[None])
    else:
        keep = out[:n].copy_(mask[b, a:e].view(torch.uint8) if mask.dtype == torch.bool else mask[b, a:e])
    empty = keep.amax(1) == 0  # (n,) rows with an empty band
    if bool(empty.any()):
        fill = empty.to(keep.dtype)[:, None]
        keep = torch.maximum(keep, fill if kv is None else fill * kv[None], out=keep)
    return keep


_STORE = threading.local()
SIMILARITY_STORE_MAX_ENTRIES = 1 << 25  # 128 MiB of fp32 per matching thread


def _similarity_store(n: int, dev, dt) -> torch.Tensor | None:
    """A reused (n,) buffer of this thread for :func:`fast_band_match`'s similarities (None above
    :data:`SIMILARITY_STORE_MAX_ENTRIES` or off the CPU): fresh large buffers cost page faults, a kept one not."""
    if n > SIMILARITY_STORE_MAX_ENTRIES or dev.type != "cpu" or dt != torch.float32:
        return None
    buf = getattr(_STORE, "buf", None)
    if buf is None or buf.numel() < n:
        with torch.inference_mode(False):  # a normal tensor: writable in and outside inference mode
            buf = _STORE.buf = torch.empty(n, dtype=dt)
    return buf[:n]


def _kept_need_no_mask(lse_row: torch.Tensor, lse_col: torch.Tensor) -> bool:
    """Whether kept (masked) similarities can skip pass 2's second mask: while every log-sum-exp (of the keys
    inside some band) is far from NEG, a masked entry's ``2 NEG - lse_row - lse_col`` stays far below every
    entry inside its row's and its column's band (always, for SEM's features)."""
    inside = lse_col > NEG / 2
    reach = max(float(lse_row.abs().max()), float(lse_col[inside].abs().max()) if bool(inside.any()) else 0.0)
    return reach < -NEG / 8


def _plan_band_pair(f0b: torch.Tensor, f1b: torch.Tensor, plan, scale: float, workers: int, qv_b,
                    lse_row: torch.Tensor, lse_col: torch.Tensor, row_max: torch.Tensor, row_arg: torch.Tensor,
                    col_max: torch.Tensor) -> torch.Tensor:
    """:func:`fast_band_match` for one pair along its band's block-sparse plan (:meth:`EpipolarBand.blocks`,
    the plan the epipolar attention used): each block of similar queries computes only its keys' union.

    f0b (L, C), f1b (S, C) fp32; ``plan`` = ``(order, entries)`` of the pair; ``qv_b`` (L,) float 1/0 or None.
    Writes the pair's rows of the five outputs (each (L,) or (S,)); returns the band's entry count over
    the valid queries (a 0-d tensor). The results are those of the dense blocks to float rounding: an
    entry outside a block's union is one the band masks, whose e^-80 share of a sum the dense path
    adds and this one does not; a key outside every row's band gets what masking gives it (log-sum
    ``NEG + log L``, column maximum ``NEG``), and so does a padded key.
    """
    order, entries = plan
    L, S = f0b.shape[0], f1b.shape[0]
    dev, dt = f0b.device, f0b.dtype
    sizes = [(e - s) * len(ki) for s, e, ki, _ in entries]
    offsets = [0]
    for n in sizes:
        offsets.append(offsets[-1] + n)
    kept = _similarity_store(offsets[-1], dev, dt)  # the blocks' masked similarities, for pass 2

    def sims(i: int, into=None):
        """(masked scaled similarities (Q, K), keep (Q, K) float or None) of block i."""
        s, e, ki, m = entries[i]
        out = into if kept is None else kept[offsets[i]: offsets[i + 1]].view(e - s, len(ki))
        x = torch.mm(f0b[order[s:e]], f1b[ki].t(), out=out).mul_(scale)
        keep = None
        if m is not None:
            keep = m.to(dt)
            x.mul_(keep).add_(keep.mul(-NEG).add_(NEG))
        return x, keep

    def pass1_state() -> dict:
        return {"col_sum": torch.zeros(S, device=dev, dtype=dt), "G": -float("inf"),
                "keys": torch.zeros((), device=dev, dtype=dt), "cmax": torch.full((S,), -float("inf"), device=dev, dtype=dt)}

    def pass1(st: dict, i: int):
        s, e, ki, m = entries[i]
        qi = order[s:e]
        x, keep = sims(i)
        n_in = keep.sum(1) if keep is not None else torch.full((e - s,), float(len(ki)), device=dev, dtype=dt)
        st["keys"] += n_in.sum() if qv_b is None else qv_b[qi] @ n_in
        mr = x.amax(dim=1, keepdim=True)
        st["cmax"][ki] = torch.maximum(st["cmax"][ki], x.amax(0))
        ex = (x - mr).clamp_min_(-80.0).exp_()
        lse_row[qi] = ex.sum(1).log_().add_(mr[:, 0])
        gm = float(mr.max())
        if gm > st["G"]:
            st["col_sum"].mul_(math.exp(max(st["G"] - gm, -80.0)))
            st["G"] = gm
        st["col_sum"].index_add_(0, ki, ex.t() @ (mr[:, 0] - st["G"]).clamp_min_(-80.0).exp_())

    states = for_blocks(list(range(len(entries))), pass1_state, pass1, workers)
    G = max(st["G"] for st in states)
    col_sum = torch.zeros(S, device=dev, dtype=dt)
    keys = torch.zeros((), device=dev, dtype=dt)
    for st in states:
        col_sum.add_(st["col_sum"], alpha=math.exp(max(st["G"] - G, -80.0)) if st["G"] > -math.inf else 0.0)
        keys += st["keys"]
    cmax = torch.stack([st["cmax"] for st in states]).amax(0)  # -inf: a key no block holds
    lc = col_sum.log_().add_(G)
    bad = (lc <= G - 60.0) & (cmax > NEG)
    if bool(bad.any()):  # exact log-sum-exps against the column maxima where float32 may have lost the entries
        def exact_state() -> dict:
            return {"sum": torch.zeros(S, device=dev, dtype=dt)}

        def exact(st: dict, i: int):
            s, e, ki, _ = entries[i]
            x = sims(i, torch.empty(e - s, len(ki), device=dev, dtype=dt))[0] if kept is None else \
                kept[offsets[i]: offsets[i + 1]].view(e - s, len(ki))
            st["sum"].index_add_(0, ki, (x - cmax[ki][None]).clamp_min_(-80.0).exp_().sum(0))

        sums = for_blocks(list(range(len(entries))), exact_state, exact, workers)
        lc = torch.where(bad, torch.stack([st["sum"] for st in sums]).sum(0).log_().add_(cmax), lc)
    outside = cmax <= NEG  # keys inside no row's band (padding too): what masking every entry gives
    lc = torch.where(outside, torch.full_like(lc, NEG + math.log(L)), lc)
    lse_col.copy_(lc)
    remask = kept is None or not _kept_need_no_mask(lse_row, lc)
    left = torch.stack([lse_row, torch.ones_like(lse_row)], 1)  # (L, 2)
    right = torch.stack([torch.ones_like(lc), lc], 0)  # (2, S)

    def pass2_state() -> dict:
        return {"cm": torch.full((S,), -float("inf"), device=dev, dtype=dt)}

    def pass2(st: dict, i: int):
        s, e, ki, _ = entries[i]
        qi = order[s:e]
        if remask:
            x, keep = sims(i, torch.empty(e - s, len(ki), device=dev, dtype=dt))
        else:
            x, keep = kept[offsets[i]: offsets[i + 1]].view(e - s, len(ki)), None
        lg = torch.addmm(x, left[qi], right[:, ki], beta=2.0, alpha=-1.0)
        if keep is not None:
            lg.mul_(keep).add_(keep.mul(-NEG).add_(NEG))
        v, j = lg.max(1)
        row_max[qi] = v
        row_arg[qi] = ki[j]
        st["cm"][ki] = torch.maximum(st["cm"][ki], lg.amax(0))

    states = for_blocks(list(range(len(entries))), pass2_state, pass2, workers)
    cm = torch.stack([st["cm"] for st in states]).amax(0)
    col_max.copy_(torch.where(outside, torch.full_like(cm, NEG), cm))
    return keys


@torch.no_grad()
def fast_band_match(f0: torch.Tensor, f1: torch.Tensor, mask, temperature: float, gt=None,
                    block_entries: int = 1 << 18, stats: dict | None = None,
                    workers: int | None = None) -> BandMatchResult:
    """Inference version of :func:`sem_sfm.model.epipolar.band_match` (no gradient, same results).

    ``log M = 2 s - lse_row - lse_col`` with ``s = <f0, f1> / (C temperature)``, masked entries
    :data:`~sem_sfm.model.epipolar.NEG`. ``mask``: None (dense dual softmax), a (B, L, S) bool
    tensor, or an :class:`EpipolarBand` (expanded block by block, never as a whole); empty rows are
    filled (global), as everywhere.

    Speed on CPUs (where this is the costliest part of SEM): blocks of ``block_entries`` similarities
    (rows of one pair), each computed by one GEMM into a reused buffer and finished while it is in
    the L2 cache. Pass 1 exponentiates each entry once, against its row maximum ``m_i`` (exact row log-sum-exps);
    the same exponentials, weighted by ``exp(m_i - G)`` (``G`` the running maximum), give the
    column sums by one mat-vec per block. Exponents are clamped at -80 (no slow denormals; relative
    error <= n e^-80). Columns whose log-sum falls below ``G - 60`` (float32 may have lost their
    entries) are recomputed exactly. Pass 2 forms ``log M`` with one rank-2 update for the row/column
    maxima. Up to :data:`SIMILARITY_STORE_MAX_ENTRIES` entries per pair (640x480: 4800 x 4800), pass 1
    writes its masked similarities into one L x S buffer kept by the calling thread across calls (a
    fresh buffer of that size would cost page faults), and pass 2 and the exact pass read them
    instead of computing each block's GEMM and mask again (0.87x the pair time on the demo, the same
    matches); above it, and off the CPU, they are recomputed. Masks are applied with float
    arithmetic (``s * keep + NEG * (1 - keep)``, exact). On CPUs an :class:`EpipolarBand` with a
    block-sparse plan (the one its attention used) is matched along it (:func:`_plan_band_pair`):
    each block of queries with similar epipolar lines computes only the union of their bands' keys
    (0.36 of the entries on the demo; 0.84x the pair time, matches equal to float rounding). Blocks are spread over
    ``workers`` single-threaded Python threads (default: ``torch.get_num_threads()`` on CPU, see
    :func:`~sem_sfm.model.epipolar.for_blocks`; 1 on other devices).

    ``col_argmax`` is not computed (filled with -1): mutual nearest neighbours are tested with
    values, ``row_max[i] >= col_max[row_argmax[i]]`` (what :meth:`SEM._mutual` does).
    ``stats`` (optional dict): receives ``"band_keys"`` (B,) float, the number of (query, key)
    entries inside the filled band, over the queries of ``stats["query_valid"]`` (B, L) bool when
    given (all queries otherwise).
    """
    f0, f1 = f0.float(), f1.float()  # fp16 (autocast) sums of exponentials would lose too much
    B, L, C = f0.shape
    S = f1.shape[1]
    dev, dt = f0.device, f0.dtype
    scale = 1.0 / (C * temperature)
    rb = max(1, min(L, block_entries // max(1, S)))  # rows per block
    if workers is None:
        workers = torch.get_num_threads() if dev.type == "cpu" else 1
    kvf = None
    if isinstance(mask, EpipolarBand) and mask.key_valid is not None:
        kvf = mask.key_valid.to(dt)
    qv = None if stats is None or stats.get("query_valid") is None else stats["query_valid"].to(dt)
    lse_row = torch.empty(B, L, device=dev, dtype=dt)
    lse_col = torch.empty(B, S, device=dev, dtype=dt)
    row_max = torch.empty(B, L, device=dev, dtype=dt)
    row_arg = torch.empty(B, L, device=dev, dtype=torch.long)
    col_max = torch.empty(B, S, device=dev, dtype=dt)
    band_keys = torch.zeros(B, device=dev, dtype=dt)
    starts = list(range(0, L, rb))

    def buffers() -> dict:
        # similarities, keep mask (1 / 0), 0-inside / NEG-outside, exponentials then log M
        return {k: torch.empty(rb, S, device=dev, dtype=dt) for k in ("x", "k", "n", "e")}

    # an EpipolarBand's filled band is expanded once per pair, in pass 1, and kept as bytes (L x S, 0/1: exact)
    # for pass 2 and the exact column pass, instead of being recomputed from the lines in each pass
    band_bytes: list = [None]

    # the similarities of pass 1 (masked), kept for pass 2 and the exact pass when they fit (no second GEMM)
    kept = _similarity_store(L * S, dev, dt)
    xs = None if kept is None else kept.view(L, S)
    computed = [False]

    def block(st: dict, b: int, a: int, e: int):
        """(scaled similarity, keep, NEG-or-0) of rows a:e of pair b; keep/neg None when unmasked."""
        n = e - a
        if xs is not None and computed[0]:  # pass 2 / exact pass: pass 1's similarities, masked already
            return xs[a:e], None, None
        if xs is not None:
            x = torch.mm(f0[b, a:e], f1[b].t(), out=xs[a:e]).mul_(scale)
        else:
            x = torch.mm(f0[b, a:e], f1[b].t(), out=st["x"][:n]).mul_(scale)
        kb = band_bytes[0]
        if kb is not None and kb[1]:  # rows already expanded (pass 2, exact pass)
            keep = st["k"][:n].copy_(kb[0][a:e])
        else:
            keep = _keep_block(mask, b, a, e, st["k"], kvf)
            if kb is not None and keep is not None:
                kb[0][a:e].copy_(keep)
        neg = None if keep is None else torch.mul(keep, -NEG, out=st["n"][:n]).add_(NEG)
        return x, keep, neg

    # on CPUs (GPUs keep the dense blocks: many small kernels there)
    plans = mask.blocks() if isinstance(mask, EpipolarBand) and mask.block_size and dev.type == "cpu" else None
    for b in range(B):
        banded = isinstance(mask, EpipolarBand) and not (mask.dense_pairs is not None and bool(mask.dense_pairs[b]))
        if banded and plans is not None:  # along the attention's block-sparse plan: only the key unions
            band_keys[b] = _plan_band_pair(f0[b], f1[b], plans[b], scale, workers, None if qv is None else qv[b],
                                           lse_row[b], lse_col[b], row_max[b], row_arg[b], col_max[b])
            continue
        # (with the similarities kept, pass 2 needs no band: masked entries hold NEG, see col_max below)
        band_bytes[0] = [torch.empty(L, S, device=dev, dtype=torch.uint8), False] if banded and xs is None else None
        computed[0] = False
        # ---- pass 1: row log-sum-exps, column sums against the running maximum G ----
        def pass1_state() -> dict:
            return {**buffers(), "col_sum": torch.zeros(S, device=dev, dtype=dt), "G": -float("inf"),
                    "keys": torch.zeros((), device=dev, dtype=dt),
                    "cmax": torch.full((S,), -float("inf"), device=dev, dtype=dt)}

        def pass1(st: dict, a: int, b=b):
            e = min(L, a + rb)
            x, keep, neg = block(st, b, a, e)
            if keep is not None:
                x = x.mul_(keep).add_(neg)  # masked entries exactly NEG
                st["keys"] += keep.sum() if qv is None else qv[b, a:e] @ keep.sum(1)
            m = x.amax(dim=1, keepdim=True)  # (n, 1)
            torch.maximum(st["cmax"], x.amax(0), out=st["cmax"])  # column maxima (for the check)
            ex = torch.sub(x, m, out=st["e"][: e - a]).clamp_min_(-80.0).exp_()
            lse_row[b, a:e] = ex.sum(1).log_().add_(m[:, 0])
            gm = float(m.max())
            if gm > st["G"]:
                st["col_sum"].mul_(math.exp(max(st["G"] - gm, -80.0)))
                st["G"] = gm
            st["col_sum"].addmv_(ex.t(), (m[:, 0] - st["G"]).clamp_min_(-80.0).exp_())

        states1 = states = for_blocks(starts, pass1_state, pass1, workers)
        computed[0] = True
        if band_bytes[0] is not None:
            band_bytes[0][1] = True  # every row of the band now expanded
        G = max(st["G"] for st in states)
        col_sum = torch.zeros(S, device=dev, dtype=dt)
        for st in states:
            col_sum.add_(st["col_sum"], alpha=math.exp(max(st["G"] - G, -80.0)) if st["G"] > -math.inf else 0.0)
            band_keys[b] += st["keys"]
        lc = col_sum.log_().add_(G)  # (S,)
        bad = lc <= G - 60.0
        if bool(bad.any()):  # exact log-sum-exps (against the column maxima) where they may have underflowed
            cmax = torch.stack([st["cmax"] for st in states]).amax(0)

            def exact_state() -> dict:
                return {**buffers(), "sum": torch.zeros(S, device=dev, dtype=dt)}

            def exact_pass(st: dict, a: int, b=b, cmax=cmax):
                e = min(L, a + rb)
                x, keep, neg = block(st, b, a, e)
                if keep is not None:
                    x = x.mul_(keep).add_(neg)
                st["sum"] += torch.sub(x, cmax[None], out=st["e"][: e - a]).clamp_min_(-80.0).exp_().sum(0)

            sums = for_blocks(starts, exact_state, exact_pass, workers)
            exact = torch.stack([st["sum"] for st in sums]).sum(0).log_().add_(cmax)
            lc = torch.where(bad, exact, lc)
        lse_col[b] = lc
        if xs is not None and mask is not None:
            # otherwise pass 2 recomputes and masks its blocks as without the store
            if not _kept_need_no_mask(lse_row[b], lc):
                computed[0] = False

        # ---- pass 2: log M = 2 s - [lse_row, 1] @ [1; lse_col] (one rank-2 update), maxima ----
        left = torch.stack([lse_row[b], torch.ones_like(lse_row[b])], 1)  # (L, 2)
        right = torch.stack([torch.ones_like(lc), lc], 0)  # (2, S)

        def pass2_state() -> dict:
            return {**buffers(), "cm": torch.full((S,), -float("inf"), device=dev, dtype=dt)}

        def pass2(st: dict, a: int, b=b, left=left, right=right):
            e = min(L, a + rb)
            x, keep, neg = block(st, b, a, e)
            lg = torch.addmm(x, left[a:e], right, beta=2.0, alpha=-1.0, out=st["e"][: e - a])
            if keep is not None:
                lg.mul_(keep).add_(neg)
            torch.max(lg, 1, out=(row_max[b, a:e], row_arg[b, a:e]))
            torch.maximum(st["cm"], lg.amax(0), out=st["cm"])

        states = for_blocks(starts, pass2_state, pass2, workers)
        col_max[b] = torch.stack([st["cm"] for st in states]).amax(0)
        if xs is not None and mask is not None and computed[0]:
            # kept similarities are not masked again: a masked entry is 2 NEG - lse_row - lse_col there, far below
            # every entry inside its row's band and its column's (so maxima and arg-maxima are the same); a column
            # with no entry inside any row's band (its masked maximum is NEG) gets NEG, as masking gives it
            col_max[b].masked_fill_(torch.stack([st["cmax"] for st in states1]).amax(0) <= NEG, NEG)
        band_bytes[0] = None
    col_arg = torch.full((B, S), -1, device=dev, dtype=torch.long)
    if stats is not None:
        stats["band_keys"] = band_keys
    gt_log_m = None
    if gt is not None:
        b, i, j = gt
        sij = (f0[b, i] * f1[b, j]).sum(-1) * scale
        gt_log_m = 2 * sij - lse_row[b, i] - lse_col[b, j]
        if isinstance(mask, EpipolarBand):
            gt_log_m = torch.where(mask.contains(i, j, b), gt_log_m, torch.full_like(gt_log_m, NEG))
        elif mask is not None:
            rows = mask[b, i].to(torch.bool)  # (G, S)
            inside = rows[torch.arange(rows.shape[0], device=dev), j] | ~rows.any(1)
            gt_log_m = torch.where(inside, gt_log_m, torch.full_like(gt_log_m, NEG))
    return BandMatchResult(row_max, row_arg, col_max, col_arg, lse_row, lse_col, gt_log_m)


class SEM(nn.Module):
    """The Structured Epipolar Matcher. ``SEM(conf)``, ``SEM.from_preset(name)``, ``SEM.from_checkpoint(path)``.

    Example::

        model = SEM.from_preset("cpu").eval()
        with torch.inference_mode():
            out = model({"image0": img0, "image1": img1})   # (1, 1, H, W) floats in [0, 1]
        out["keypoints0"], out["keypoints1"], out["confidence"]
    """

    def __init__(self, conf: SEMConfig | Mapping[str, Any] | None = None):
        super().__init__()
        if conf is None:
            conf = get_config("paper")
        elif not isinstance(conf, SEMConfig):
            conf = get_config("paper", dict(conf))
        self.conf = conf
        # the iterations the layers are built for; inference may run fewer (sem_sfm.match.apply_inference_settings
        # lowers conf.num_iterations), checkpoints always record this many
        self.trained_iterations = conf.num_iterations
        d_fine, d_model, d_global = conf.block_dims[0], conf.block_dims[2], conf.block_dims[4]
        if conf.backbone == "resnet_fpn":
            self.backbone = ResNetFPN_32_8_2(conf.initial_dim, conf.block_dims)
        else:  # a frozen ALIKED encoder (random until backbone.load_pretrained(); checkpoints hold it)
            self.backbone = AlikedBackbone(conf.backbone, d_fine, d_model, d_global, conf.backbone_trainable)
        self.pos8 = PositionEncodingSine(d_model)
        self.pos32 = PositionEncodingSine(d_global)
        self.init_global = SelfCrossBlock(d_global, conf.nhead, attention="full")
        self.init_local = SelfCrossBlock(d_model, conf.nhead, attention="linear")
        self.init_fusion = ScaleFusion(d_model, d_global)
        n_blocks = 0 if conf.num_iterations == 0 else (1 if conf.share_iteration_weights else conf.num_iterations)
        self.iterations = nn.ModuleList(
            [IterationBlock(conf, last=(t == n_blocks - 1 and (n_blocks > 1 or conf.num_iterations == 1)))
             for t in range(n_blocks)]
        )
        self.fine = FineRefinement(d_model, d_fine, conf.nhead, conf.fine_window, conf.fine_concat_coarse)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_preset(cls, name: str = "paper", overrides: Mapping[str, Any] | None = None) -> "SEM":
        """A randomly initialised model of preset ``name`` ("paper" or "cpu"), strict ``overrides``."""
        return cls(get_config(name, dict(overrides or {})))

    @classmethod
    def from_checkpoint(cls, path, map_location="cpu") -> "SEM":
        """Load a checkpoint written by :func:`sem_sfm.model.checkpoint.save_checkpoint` (strict)."""
        return load_checkpoint(path, map_location=map_location)

    def _block(self, t: int) -> IterationBlock:
        return self.iterations[0 if self.conf.share_iteration_weights else t]

    # ------------------------------------------------------------------ forward
    def forward(self, data: Mapping[str, Any]) -> dict[str, Any]:
        """Match image pairs.

        Input ``data``:
            ``image0`` ``(B, 1, H0, W0)``, ``image1`` ``(B, 1, H1, W1)``: gray floats in [0, 1], any size
                (padded to multiples of 32 inside; the two images may differ in size).
            ``gt_matches`` (optional, training/diagnostics): ground-truth coarse matches, either a
                ``(G, 3)`` long tensor of rows ``(b, i, j)`` or a dict with ``b_ids, i_ids, j_ids`` (G,)
                (what ``sem_sfm.training.supervision`` returns); ``i``/``j`` index the padded 1/8 grids
                ``hw0_c`` / ``hw1_c`` (raster order, cell ``i = iy*w_c + ix`` centred on pixel (8ix, 8iy)).
            ``F`` (optional) ``(B, 3, 3)``: a known fundamental matrix (``x1^T F x0 = 0``, input pixels,
                pixel-centre origin) used at every iteration instead of the estimate (oracle band, for
                tests, ablations and benchmarks).
            ``return_log_matrices`` (optional bool): also return every ``log M_t`` (memory: (T+1) B L S).
            ``return_coarse_features`` (optional bool): also return ``coarse_features0/1 (K, C)``, the coarse
                features of each match after the coarse stage (what :meth:`refine_points` needs).
            ``min_confidence`` (optional float, inference): return (and refine) only the coarse matches with
                confidence >= it (the others are returned by default, at ``coarse_threshold``); each match is
                refined on its own, so the matches kept are the same either way.
        Output dict (K = number of matches of the whole batch, T = ``num_iterations``):
            ``keypoints0 (K, 2)``, ``keypoints1 (K, 2)`` float32: matched points in input pixels
                (pixel-centre origin); image 0's point is its coarse cell centre, image 1's is refined.
            ``confidence (K,)``: ``M_T`` at the coarse match; ``batch_indexes (K,)`` long: pair index.
            ``matches_coarse (K, 3)`` long: ``(b, i, j)`` cells of each match; ``fine_std (K,)``: std of
                the fine heatmap (window units); ``fine_offsets (K, 2)``: fine offset in [-1, 1].
            ``hw0_c``, ``hw1_c``: ``(h, w)`` of the padded 1/8 grids (L = h0*w0, S = h1*w1).
            ``fallbacks``: dict name -> int counts over pairs and iterations, names
                :data:`FALLBACK_NAMES` ("ok" = the band was used) plus ``"oracle"`` (``data["F"]`` used) and
                ``"early_exit"`` (pairs, not iterations, that ended after M_0: ``SEMConfig.exit_confident``).
            ``early_exit (B,)`` bool: the pair ended after M_0 with no matches (too few confident pairs); when
                every pair of the batch did, no iteration ran and the (T, B) outputs below are zeros except
                ``num_confident``, which holds M_0's count in every row.
            ``fallback (T, B)`` bool: pair fell back to global attention/matching at iteration t.
            ``fallback_reason (T, B)`` long: ``fundamental.FallbackReason`` codes (0 = band used).
            ``num_confident (T, B)`` long: confident pairs (mutual NN & conf > sigma_h) of ``M_{t-1}``.
            ``num_inliers (T, B)`` long: inliers of the estimated F.
            ``fundamental (T, B, 3, 3)``: F used at iteration t (zeros where it fell back).
            ``band_share (T,)`` float: mean share of each token's keys inside its band (band pairs only;
                NaN where no pair of the batch used a band).
            With ``gt_matches``:
            ``gt_log_probs (T+1, G)``: ``log M_t`` at every GT match, clamped below at
                :data:`LOG_PROB_FLOOR`; the coarse loss of the paper (Eq. 11) is
                ``-gt_log_probs.mean(dim=1).sum()``. Entries outside the band get the floor.
            ``band_recall (T,)``: share of GT matches inside the band of their pair, over pairs that
                used a band at iteration t (NaN where none did).
            ``fine_gt_matches (Gf, 3)`` long: the GT matches (b, i, j) refined for the fine loss (at most
                ``max_train_fine_matches``, a random subset in training mode, the first ones otherwise);
                ``fine_gt_offsets (Gf, 2)`` in [-1, 1] window units and ``fine_gt_std (Gf,)``: predicted
                offset / std at them. Fine target (LoFTR): ``(p1_true - 8*cell_j) / ((w//2) * 2)`` with
                ``p1_true`` the true position in image 1 of pixel ``8*cell_i`` of image 0.
            With ``return_log_matrices``: ``log_matrices``: list of T+1 tensors ``(B, L, S)``.
        Gradients flow to ``keypoints1``, ``fine_*``, ``gt_log_probs`` and ``log_matrices``.
        In eval mode the output is deterministic (anchor sampling and RANSAC use a fixed seed).

        Threads (inference on CPU, no autograd, ``torch.get_num_threads() = n > 1``): the forward runs
        with ONE intra-op (OpenMP) thread and uses its n threads explicitly, as worker threads
        that take blocks of work from a queue (:func:`~sem_sfm.model.epipolar.for_blocks`): the two
        images' backbones, the band plan, the block-sparse epipolar attention and the matcher's
        blocks. SEM is many small operations, and OpenMP makes every one a fork/join of all n
        threads, which on a shared machine waits for the most delayed thread each time (measured
        on 2 busy cores: several times slower than 1 thread). The thread setting is restored on
        return. Training (and any autograd) keeps the plain OpenMP path.
        """
        workers = 1
        if _img_device(data).type == "cpu" and not self.training and not torch.is_grad_enabled():
            workers = torch.get_num_threads()
        if workers <= 1:
            return self._forward(data, 1)
        prev = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._forward(data, workers)
        finally:
            torch.set_num_threads(prev)

    def _forward(self, data: Mapping[str, Any], workers: int = 1) -> dict[str, Any]:
        """:meth:`forward` with ``workers`` threads for its explicitly parallel parts."""
        img0, img1 = data["image0"], data["image1"]
        for name, img in (("image0", img0), ("image1", img1)):
            if not torch.is_tensor(img) or img.dim() != 4 or img.shape[1] != 1:
                raise ValueError(f"SEM: {name} must be a (B, 1, H, W) tensor, got {getattr(img, 'shape', type(img))}")
        if img0.shape[0] != img1.shape[0]:
            raise ValueError(f"SEM: image0 and image1 batch sizes differ ({img0.shape[0]} vs {img1.shape[0]})")
        x0, x1 = self._pad(img0), self._pad(img1)
        # ---- per-image part: backbone + tokens, one image batch at a time (exactly what encode does, so
        # that forward and the cached per-image path of sem_sfm.match give the same bits) ----
        with self._stage("sem.backbone"):
            if workers > 1:  # one image per worker thread (see forward)
                feats = [None, None]

                def work(_, i):
                    feats[i] = self.backbone((x0, x1)[i])

                for_blocks([0, 1], lambda: None, work, workers)
                (g0, c0, f2_0), (g1, c1, f2_1) = feats
            else:
                g0, c0, f2_0 = self.backbone(x0)
                g1, c1, f2_1 = self.backbone(x1)
        with self._stage("sem.encode_tokens"):
            e0 = self._encode_tokens(tuple(img0.shape[-2:]), g0, c0, f2_0)
            e1 = self._encode_tokens(tuple(img1.shape[-2:]), g1, c1, f2_1)
        return self._match_encoded(e0, e1, data, workers)

    # ------------------------------------------------------------------ per-image / per-pair split
    def encode(self, image: torch.Tensor) -> dict[str, Any]:
        """The per-image half of :meth:`forward`: everything that depends on one image only.

        ``image (B, 1, H, W)`` -> an *encoding* dict: ``g`` (B, Lg, Cg) 1/32 tokens and ``c``
        (B, L, C) 1/8 tokens (positional encoding and the initial self-attention layers applied),
        ``f2`` (B, Cf, H/2, W/2) fine map, ``hw`` (H, W) input size. The backbone, the positional
        encodings and the self layers of ``init_global`` / ``init_local`` see one image each, so
        ``match_encoded(encode(a), encode(b))`` is ``forward({"image0": a, "image1": b})`` (same
        values up to float rounding of the batched backbone), and an image matched against many
        others is encoded once (``sem_sfm.match`` caches encodings). Threads as in :meth:`forward`.
        """
        if not torch.is_tensor(image) or image.dim() != 4 or image.shape[1] != 1:
            raise ValueError(f"SEM: image must be a (B, 1, H, W) tensor, got {getattr(image, 'shape', type(image))}")

        def run(workers: int):
            with self._stage("sem.backbone"):
                g, c, f2 = self.backbone(self._pad(image))
            with self._stage("sem.encode_tokens"):
                return self._encode_tokens(tuple(image.shape[-2:]), g, c, f2)

        return self._threaded(image.device, run)

    def fine_map(self, image: torch.Tensor) -> torch.Tensor:
        """The backbone's 1/2 fine map of one image, channels last: ``(1, 1, H, W)`` -> ``(H_pad/2, W_pad/2, Cf)``
        (entry (v, u) centred on input pixel (2u, 2v), pixel-centre origin; padding as in :meth:`encode`)."""
        if not torch.is_tensor(image) or image.dim() != 4 or image.shape[:2] != (1, 1):
            raise ValueError(f"SEM.fine_map: image must be a (1, 1, H, W) tensor, got {getattr(image, 'shape', None)}")
        with self._stage("sem.backbone"):
            return self.backbone(self._pad(image))[2][0].permute(1, 2, 0).contiguous()

    def refine_points(self, map0: torch.Tensor, map1: torch.Tensor, kp0: torch.Tensor, kp1: torch.Tensor,
                      coarse0: torch.Tensor, coarse1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """SEM's fine stage on matches of one pair at any resolution (the matches' coarse features given).

        ``map0``/``map1``: :meth:`fine_map` of the two images at that resolution; ``kp0``/``kp1 (K, 2)`` the
        matches in those images' input pixels (pixel-centre origin); ``coarse0``/``coarse1 (K, C)``: the
        ``coarse_features0/1`` of :meth:`forward` (``return_coarse_features``). Returns image 1's refined points
        ``(K, 2)`` (``kp1`` + the offset of the fine heatmap, at most ``(fine_window // 2) * 2`` pixels per axis)
        and the heatmap's std ``(K,)`` (window units, as ``fine_std``). Image 0's points stay.
        """
        with self._stage("sem.fine"):
            off, std = self.fine.refine_points(map0, map1, kp0 / 2.0, kp1 / 2.0, coarse0, coarse1)
        return kp1 + off * float((self.conf.fine_window // 2) * 2), std

    def match_encoded(self, enc0: Mapping[str, Any], enc1: Mapping[str, Any],
                      data: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The per-pair half of :meth:`forward`: match two encodings (:meth:`encode`) of equal batch size.

        ``data`` may hold the optional inputs of :meth:`forward` (``gt_matches``, ``F``,
        ``return_log_matrices``); the output is :meth:`forward`'s. Threads as in :meth:`forward`.
        """
        if enc0["c"].shape[0] != enc1["c"].shape[0]:
            raise ValueError(f"SEM: encodings' batch sizes differ ({enc0['c'].shape[0]} vs {enc1['c'].shape[0]})")
        return self._threaded(enc0["c"].device, lambda workers: self._match_encoded(enc0, enc1, data or {}, workers))

    @staticmethod
    def stack_encoded(encodings: list) -> dict[str, Any]:
        """Encodings of images of one size (each of batch B_i) as one of batch sum(B_i)."""
        hw = encodings[0]["hw"]
        if any(e["hw"] != hw for e in encodings):
            raise ValueError("SEM.stack_encoded: encodings of different image sizes")
        if len(encodings) == 1:
            return encodings[0]
        return {"hw": hw, **{k: torch.cat([e[k] for e in encodings]) for k in ("g", "c", "f2")}}

    @staticmethod
    def encoded_nbytes(enc: Mapping[str, Any]) -> int:
        """Bytes held by the tensors of an encoding (for caches bounded by size)."""
        return sum(enc[k].element_size() * enc[k].nelement() for k in ("g", "c", "f2"))

    def _threaded(self, device, fn):
        """``fn(workers)`` with :meth:`forward`'s thread policy (CPU inference: workers, one intra-op thread)."""
        workers = 1
        if torch.device(device).type == "cpu" and not self.training and not torch.is_grad_enabled():
            workers = torch.get_num_threads()
        if workers <= 1:
            return fn(1)
        prev = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return fn(workers)
        finally:
            torch.set_num_threads(prev)

    def _stage(self, name: str):
        """A profiler range ``name``; also adds its wall and CPU seconds to ``self.stage_times`` when that is a
        dict (``pipelines/bench_model.py --profile``)."""
        return _StageTimer(name, getattr(self, "stage_times", None))

    def _encode_tokens(self, hw: tuple[int, int], g: torch.Tensor, c: torch.Tensor, f2: torch.Tensor) -> dict:
        """Backbone maps of one image batch -> its encoding (see :meth:`encode`)."""
        B = g.shape[0]
        dev = g.device
        hw_g = tuple(g.shape[-2:])
        hw_c = tuple(c.shape[-2:])
        g = _to_tokens(self.pos32(g))  # (B, Lg, Cg)
        c = _to_tokens(self.pos8(c))  # (B, L, C)
        vg = _valid_cells(hw, hw_g, 32, dev)
        v = _valid_cells(hw, hw_c, 8, dev)
        mg = None if bool(vg.all()) else vg[None].expand(B, -1)
        m = None if bool(v.all()) else v[None].expand(B, -1)
        if self.init_global.self_layer is not None:
            g = self.init_global.self_layer(g, g, mg, mg)
        if self.init_local.self_layer is not None:
            c = self.init_local.self_layer(c, c, m, m)
        return {"g": g, "c": c, "f2": f2, "hw": tuple(hw)}

    def _match_encoded(self, enc0: Mapping[str, Any], enc1: Mapping[str, Any], data: Mapping[str, Any],
                       workers: int = 1) -> dict[str, Any]:
        """The pair step of :meth:`forward` on two encodings, ``workers`` threads."""
        conf = self.conf
        g0, c0, f2_0, hw0 = enc0["g"], enc0["c"], enc0["f2"], tuple(enc0["hw"])
        g1, c1, f2_1, hw1 = enc1["g"], enc1["c"], enc1["f2"], tuple(enc1["hw"])
        B = c0.shape[0]
        dev = c0.device
        # padded grids: the 1/2 map is H_pad/2 x W_pad/2
        hw0_c = (f2_0.shape[-2] // 4, f2_0.shape[-1] // 4)
        hw1_c = (f2_1.shape[-2] // 4, f2_1.shape[-1] // 4)
        hw0_g = (f2_0.shape[-2] // 16, f2_0.shape[-1] // 16)
        hw1_g = (f2_1.shape[-2] // 16, f2_1.shape[-1] // 16)
        gen = None
        if not self.training:
            gen = torch.Generator(device=dev)
            gen.manual_seed(0)
        _rf = self._stage

        # ---- validity masks of the padded grids and cell locations ----
        v0 = _valid_cells(hw0, hw0_c, 8, dev)[None].expand(B, -1)  # (B, L)
        v1 = _valid_cells(hw1, hw1_c, 8, dev)[None].expand(B, -1)  # (B, S)
        vg0 = _valid_cells(hw0, hw0_g, 32, dev)[None].expand(B, -1)
        vg1 = _valid_cells(hw1, hw1_g, 32, dev)[None].expand(B, -1)
        m0 = None if bool(v0.all()) else v0
        m1 = None if bool(v1.all()) else v1
        mg0 = None if bool(vg0.all()) else vg0
        mg1 = None if bool(vg1.all()) else vg1
        pad_mask = None if (m0 is None and m1 is None) else (v0[:, :, None] & v1[:, None, :])
        xy0 = _grid(*hw0_c, 8, dev)[None].expand(B, -1, -1)  # (B, L, 2) pixels
        xy1 = _grid(*hw1_c, 8, dev)[None].expand(B, -1, -1)  # (B, S, 2)

        # ---- multi-level interaction ----
        with _rf("sem.multilevel"):
            # the self layers of init_global / init_local ran in the encodings (per image)
            g0, g1 = self._cross_only(self.init_global, g0, g1, mg0, mg1)
            c0, c1 = self._cross_only(self.init_local, c0, c1, m0, m1)
            g0, g1, c0, c1 = self._fuse(self.init_fusion, g0, g1, c0, c1, hw0_c, hw1_c, hw0_g, hw1_g)

        gt = self._gt_tensor(data.get("gt_matches"), dev)
        gt_idx = tuple(gt.unbind(1)) if gt is not None else None
        want_mats = bool(data.get("return_log_matrices"))
        # M_0: dense dual softmax (padding masked when present); band_match never forms L x S
        with _rf("sem.matching"):
            mres = self._match(c0, c1, pad_mask, gt_idx, workers=workers)
        log_mats = [band_log_dual_softmax(c0, c1, pad_mask, conf.temperature)] if want_mats else None
        gt_lp = [mres.gt_log_m.clamp_min(LOG_PROB_FLOOR)] if gt is not None else None

        T = conf.num_iterations
        fb = torch.zeros(T, B, dtype=torch.bool, device=dev)
        reason = torch.zeros(T, B, dtype=torch.long, device=dev)
        n_conf = torch.zeros(T, B, dtype=torch.long, device=dev)
        n_inl = torch.zeros(T, B, dtype=torch.long, device=dev)
        Fs = torch.zeros(T, B, 3, 3, device=dev)
        band_share = torch.full((T,), float("nan"), device=dev)
        band_recall = torch.full((T,), float("nan"), device=dev)
        oracle = data.get("F")
        counts = {k: 0 for k in FALLBACK_NAMES}
        counts["oracle"] = 0
        half_width = conf.band_half_width * 8.0  # [R1] s0 cells -> pixels (coordinates are pixels)

        # early exit (inference, SEMConfig.exit_confident): pairs whose M_0 holds too few confident pairs
        exited = torch.zeros(B, dtype=torch.bool, device=dev)
        counts["early_exit"] = 0
        confident0 = None  # M_0's confident pairs, when the exit needed them (iteration 1 reuses them)
        if conf.exit_confident > 0 and gt is None and not want_mats and not self._grad(c0):
            with torch.no_grad(), torch.autocast(dev.type, enabled=False):
                confident0 = self._confident(mres, xy0, xy1, v0, v1)
            n0 = confident0[3].sum(1)  # (B,)
            exited = n0 < conf.exit_confident
            counts["early_exit"] = int(exited.sum())
            if bool(exited.all()):  # nothing left to iterate on (batch 1: the usual case on CPUs)
                n_conf[:] = n0[None]
                T = 0
        for t in range(T):
            blk = self._block(t)
            # -- confident pairs of M_{t-1}, anchors, structured features, F (no gradient) --
            prof_geo = _rf("sem.geometry")
            prof_geo.__enter__()
            # geometry in fp32 also under autocast (pixel coordinates and lines in fp16 / bf16 would be off by pixels)
            with torch.no_grad(), torch.autocast(dev.type, enabled=False):
                if t == 0 and confident0 is not None:
                    p0, p1, pc, pv = confident0
                else:
                    p0, p1, pc, pv = self._confident(mres, xy0, xy1, v0, v1)
                n_conf[t] = pv.sum(1)
                a0, a1, av = select_anchors(p0, p1, pc, pv, conf.num_anchors, training=self.training, generator=gen)
                r0 = structured_features(xy0, a0, av)  # (B, L, 3 NA)
                r1 = structured_features(xy1, a1, av)  # (B, S, 3 NA)
                if oracle is not None:
                    Ft = torch.as_tensor(oracle, device=dev, dtype=torch.float32).reshape(B, 3, 3)
                    ok = torch.ones(B, dtype=torch.bool, device=dev)
                    counts["oracle"] += B
                else:
                    res = estimate_fundamental(
                        p0, p1, pc, pv, threshold=conf.fundamental_threshold,
                        num_hypotheses=conf.fundamental_hypotheses, generator=gen,
                        min_points=conf.min_confident, min_inliers=conf.min_inliers,
                        min_inlier_ratio=conf.min_inlier_ratio,
                    )
                    Ft, ok = res.F.float(), res.ok
                    reason[t] = res.reason
                    n_inl[t] = res.num_inliers
                    for code, name in enumerate(FALLBACK_NAMES):
                        counts[name] += int((res.reason == code).sum())
                fb[t] = ~ok
                Fs[t] = torch.where(ok[:, None, None], Ft, torch.zeros_like(Ft))
                any_ok = bool(ok.any())
                band01 = band10 = match_mask = None
                if any_ok:
                    # lazy bands (lines + keys, block-sparse plans) for the attention; fallback pairs
                    # (ok False) see every key, padded keys none
                    kv0 = None if m0 is None else v0
                    kv1 = None if m1 is None else v1
                    band01 = EpipolarBand.from_fundamental(Ft, xy0, xy1, half_width, ok, key_valid=kv1)
                    band10 = EpipolarBand.from_fundamental(Ft.transpose(1, 2), xy1, xy0, half_width, ok,
                                                           key_valid=kv0)
                    if workers > 1:  # plan and block-sparse attention on worker threads
                        band01.workers = band10.workers = workers
                    match_mask = band01
                    # at inference fast_band_match expands the band block by block (up to
                    # DENSE_MASK_MAX_ENTRIES; band_share is counted there); under autograd (and
                    # above that size) band_match runs the lazy block-sparse band
                    if not self._fast_match(c0, band01):
                        band_share[t] = band01.key_share()[ok].mean()
                    if gt is not None:
                        gb, gi, gj = gt_idx
                        sel = ok[gb]
                        if bool(sel.any()):
                            band_recall[t] = band01.contains(gi[sel], gj[sel], gb[sel]).float().mean()

            prof_geo.__exit__(None, None, None)
            # -- structured feature fusion, global layers at 1/32 --
            with _rf("sem.attention"):
                c0 = blk.structured(c0, r0)
                c1 = blk.structured(c1, r1)
                g0, g1 = blk.global_layer(g0, g1, mg0, mg1)
                # -- epipolar attention at 1/8 (fallback pairs: global) --
                c0, c1 = self._cross(blk, c0, c1, band01, band10, ok, m0, m1, pad_mask)
                if blk.scale_fusion is not None:
                    g0, g1, c0, c1 = self._fuse(blk.scale_fusion, g0, g1, c0, c1, hw0_c, hw1_c, hw0_g, hw1_g)
            # -- epipolar matching: dual softmax inside the band (global for fallback pairs) --
            if match_mask is None:
                match_mask = pad_mask
            stats = {"query_valid": m0}
            with _rf("sem.matching"):
                mres = self._match(c0, c1, match_mask, gt_idx, stats, workers)
            if "band_keys" in stats and band01 is not None:
                n_keys = (v0.sum(1) * v1.sum(1)).float()  # (B,) real (query, key) pairs
                band_share[t] = (stats["band_keys"] / n_keys)[ok].mean()
            if want_mats:
                log_mats.append(band_log_dual_softmax(c0, c1, match_mask, conf.temperature))
            if gt_lp is not None:
                gt_lp.append(mres.gt_log_m.clamp_min(LOG_PROB_FLOOR))

        # ---- coarse matches of M_T ----
        with torch.no_grad():
            b_ids, i_ids, j_ids, mconf = self._extract(mres, hw0, hw0_c, hw1, hw1_c)
            if bool(exited.any()):  # the pairs that exited after M_0 keep no match
                keep = ~exited[b_ids]
                b_ids, i_ids, j_ids, mconf = b_ids[keep], i_ids[keep], j_ids[keep], mconf[keep]
            floor = data.get("min_confidence")
            if floor is not None and gt is None and float(floor) > 0:  # the caller drops these anyway: not refined
                keep = mconf >= float(floor)
                b_ids, i_ids, j_ids, mconf = b_ids[keep], i_ids[keep], j_ids[keep], mconf[keep]
        k = b_ids.numel()
        fine_b, fine_i, fine_j = b_ids, i_ids, j_ids
        gt_f = None
        if gt is not None and gt.shape[0] > 0:
            gt_f = gt
            if gt_f.shape[0] > conf.max_train_fine_matches:
                if self.training:
                    perm = torch.randperm(gt_f.shape[0], device=dev)[: conf.max_train_fine_matches]
                    gt_f = gt_f[perm]
                else:
                    gt_f = gt_f[: conf.max_train_fine_matches]
            fine_b = torch.cat([b_ids, gt_f[:, 0]])
            fine_i = torch.cat([i_ids, gt_f[:, 1]])
            fine_j = torch.cat([j_ids, gt_f[:, 2]])
        with _rf("sem.fine"):
            offsets, std = self.fine(f2_0, f2_1, c0, c1, fine_b, fine_i, fine_j)

        w0c, w1c = hw0_c[1], hw1_c[1]
        kp0 = torch.stack([i_ids % w0c, i_ids // w0c], dim=-1).float() * 8.0
        kp1_c = torch.stack([j_ids % w1c, j_ids // w1c], dim=-1).float() * 8.0
        radius = float((conf.fine_window // 2) * 2)
        kp1 = kp1_c + offsets[:k] * radius
        out: dict[str, Any] = {
            "keypoints0": kp0,
            "keypoints1": kp1,
            "confidence": mconf,
            "batch_indexes": b_ids,
            "matches_coarse": torch.stack([b_ids, i_ids, j_ids], dim=-1),
            "fine_offsets": offsets[:k],
            "fine_std": std[:k],
            "hw0_c": hw0_c,
            "hw1_c": hw1_c,
            "fallbacks": counts,
            "fallback": fb,
            "fallback_reason": reason,
            "num_confident": n_conf,
            "num_inliers": n_inl,
            "fundamental": Fs,
            "band_share": band_share,
            "early_exit": exited,
        }
        if data.get("return_coarse_features"):  # for the fine stage at a higher resolution (refine_points)
            out["coarse_features0"] = c0[b_ids, i_ids]
            out["coarse_features1"] = c1[b_ids, j_ids]
        if gt is not None:
            out["gt_log_probs"] = torch.stack(gt_lp, dim=0)
            out["band_recall"] = band_recall
            if gt_f is None:
                gt_f = gt.new_zeros((0, 3))
            out["fine_gt_matches"] = gt_f
            out["fine_gt_offsets"] = offsets[k:]
            out["fine_gt_std"] = std[k:]
        if log_mats is not None:
            out["log_matrices"] = log_mats
        return out

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _cross_only(block: SelfCrossBlock, f0, f1, m0, m1):
        """The cross half of a :class:`SelfCrossBlock` (image 0 first, then image 1)."""
        f0 = block.cross_layer(f0, f1, m0, m1)
        return f0, block.cross_layer(f1, f0, m1, m0)

    @staticmethod
    def _pad(img: torch.Tensor) -> torch.Tensor:
        h, w = img.shape[-2:]
        ph, pw = (-h) % 32, (-w) % 32
        if ph or pw:
            img = F.pad(img, (0, pw, 0, ph), value=0.0)
        return img

    @staticmethod
    def _fuse(mod: ScaleFusion, g0, g1, c0, c1, hw0_c, hw1_c, hw0_g, hw1_g):
        G0, C0 = mod(_to_map(g0, *hw0_g), _to_map(c0, *hw0_c))
        G1, C1 = mod(_to_map(g1, *hw1_g), _to_map(c1, *hw1_c))
        return _to_tokens(G0), _to_tokens(G1), _to_tokens(C0), _to_tokens(C1)

    def _cross(self, blk: IterationBlock, c0, c1, band01, band10, ok, m0, m1, pad_mask):
        """Cross attention at 1/8 of one iteration: inside the band for pairs with an F.

        Fallback pairs (``ok`` False) attend globally: with the iteration's linear layer
        (``fallback_attention="linear"``) or with the epipolar layer over every key ("vanilla").
        Image 0 is updated first; image 1 then attends to the updated image 0 (LoFTR order).
        """
        lin = blk.fallback_cross
        if band01 is None:  # no pair has an F
            if lin is not None:
                c0 = lin(c0, c1, m0, m1)
                return c0, lin(c1, c0, m1, m0)
            c0 = blk.epipolar(c0, c1, pad_mask)
            return c0, blk.epipolar(c1, c0, None if pad_mask is None else pad_mask.transpose(1, 2))
        mixed = lin is not None and not bool(ok.all())
        n0 = blk.epipolar(c0, c1, band01)
        if mixed:
            n0 = torch.where(ok[:, None, None], n0, lin(c0, c1, m0, m1))
        n1 = blk.epipolar(c1, n0, band10)
        if mixed:
            n1 = torch.where(ok[:, None, None], n1, lin(c1, n0, m1, m0))
        return n0, n1

    @staticmethod
    def _grad(x: torch.Tensor) -> bool:
        return torch.is_grad_enabled() and x.requires_grad

    def _fast_match(self, c0, mask) -> bool:
        """Whether :meth:`_match` takes :func:`fast_band_match` (inference; bands up to
        :data:`DENSE_MASK_MAX_ENTRIES` entries) rather than ``band_match``."""
        if self._grad(c0):
            return False
        if isinstance(mask, EpipolarBand):
            B, L, S = mask.shape
            return B * L * S <= DENSE_MASK_MAX_ENTRIES
        return True

    def _match(self, c0, c1, mask, gt_idx, stats: dict | None = None, workers: int = 1):
        """Banded dual-softmax matching: ``epipolar.band_match`` under autograd (lean, checkpointed)
        and for large bands, :func:`fast_band_match` (same results, one exp per entry) otherwise."""
        if self._grad(c1) or not self._fast_match(c0, mask):
            return band_match(c0, c1, mask, self.conf.temperature, gt=gt_idx)
        # fp32 throughout, also under autocast (its GEMMs write into fp32 buffers: an autocast fp16 / bf16 mm
        # cannot, and sums of exponentials in half precision would lose too much)
        with torch.autocast(c0.device.type, enabled=False):
            return fast_band_match(c0, c1, mask, self.conf.temperature, gt=gt_idx, stats=stats, workers=workers)

    @staticmethod
    def _mutual(mres) -> torch.Tensor:
        """(B, L) bool: query i's best key j = row_argmax[i] has i as its best query (by value:
        ``row_max[i] == col_max[j]``, the same entry of log M; LoFTR's ``conf == max`` test)."""
        return mres.row_max >= torch.gather(mres.col_max, 1, mres.row_argmax)

    def _confident(self, mres, xy0, xy1, v0, v1):
        """Mutual-NN matches of ``M`` with conf > sigma_h, the most confident ``max_fundamental_points``.

        Returns pts0, pts1 ``(B, N, 2)`` pixels, conf ``(B, N)``, valid ``(B, N)`` bool.
        """
        conf = self.conf
        row_max, row_arg = mres.row_max, mres.row_argmax  # (B, L)
        L = row_max.shape[1]
        good = self._mutual(mres) & (row_max > math.log(conf.sigma_h)) & v0 & torch.gather(v1, 1, row_arg)
        score = torch.where(good, row_max, torch.full_like(row_max, -float("inf")))
        top, idx = score.topk(min(L, conf.max_fundamental_points), dim=1)  # (B, N)
        valid = torch.isfinite(top)
        p0 = torch.gather(xy0, 1, idx[..., None].expand(-1, -1, 2))
        p1 = torch.gather(xy1, 1, torch.gather(row_arg, 1, idx)[..., None].expand(-1, -1, 2))
        c = torch.where(valid, top.exp(), torch.zeros_like(top))
        return p0, p1, c, valid

    def _extract(self, mres, hw0, hw0_c, hw1, hw1_c):
        """LoFTR's coarse matches: conf > coarse_threshold, mutual nearest neighbour, border removed.

        Returns b_ids, i_ids, j_ids ``(K,)`` long and confidence ``(K,)``, ordered by (b, i).
        """
        conf = self.conf
        dev = mres.row_max.device
        in0 = _inner_cells(hw0, hw0_c, conf.border_rm, dev)  # (L,)
        in1 = _inner_cells(hw1, hw1_c, conf.border_rm, dev)  # (S,)
        row_max, row_arg = mres.row_max, mres.row_argmax
        good = self._mutual(mres) & (row_max > math.log(conf.coarse_threshold)) & in0[None] & in1[row_arg]
        b_ids, i_ids = torch.nonzero(good, as_tuple=True)
        j_ids = row_arg[b_ids, i_ids]
        return b_ids, i_ids, j_ids, row_max[b_ids, i_ids].exp()

    @staticmethod
    def _gt_tensor(gt, dev) -> torch.Tensor | None:
        if gt is None:
            return None
        if isinstance(gt, Mapping):
            gt = torch.stack([gt["b_ids"], gt["i_ids"], gt["j_ids"]], dim=-1)
        gt = torch.as_tensor(gt, device=dev).long()
        if gt.dim() != 2 or gt.shape[1] != 3:
            raise ValueError(f"SEM: gt_matches must be (G, 3) rows (b, i, j), got {tuple(gt.shape)}")
        return gt


def load_checkpoint(path, map_location="cpu") -> SEM:
    """Build the SEM of a checkpoint's config and load its weights strictly (SemSfmError naming the file)."""
    ckpt = read_checkpoint(path, map_location)
    model = SEM(checkpoint_config(ckpt, path))
    load_weights(model, ckpt, path)
    return model.to(map_location) if not isinstance(map_location, dict) else model

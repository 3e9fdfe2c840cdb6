"""Epipolar bands, Epipolar Attention and Epipolar Matching (SEM paper, Sec. 3.4).

Given a fundamental matrix ``F`` (``x1^T F x0 = 0``) each image-0 token ``x`` has the
epipolar line ``l = F [x, y, 1]^T`` in image 1, normalised so that ``l1^2 + l2^2 = 1``; the
distance of every image-1 token ``y`` to it is ``|l . [y, 1]|``, one batched matmul for all
(query, key) pairs. The token's *band* is the set of keys with distance ``<= half_width``
(the paper's tolerance ``s0``). Image-1 queries use ``F^T`` and swap the roles.

Units: ``coords``, ``F`` and ``half_width`` must share one coordinate system. SEM uses the
1/8 grid (token ``(i, j)`` at ``(j, i)``, ``half_width = s0 = 10`` cells = 80 px, design
rule 1); use :func:`sem_sfm.model.fundamental.scale_fundamental` to move ``F`` between
pixels and grid cells.

Memory and compute: a dense (B, L, S) mask at 832x832 (10,816 tokens) is 117 MB of bools
per pair and a dense fp32 matrix 468 MB. :class:`EpipolarBand` stores only the lines and the
key coordinates. Its block-sparse plan (:meth:`EpipolarBand.blocks`) orders each pair's
queries by the angle of their epipolar line in the pencil through the epipole (better than
2-D tiles: consecutive queries have nearly the same band), cuts them into blocks of
``block_size`` queries, and finds each block's key union analytically (wedge test), so
attention and matching compute only (block x union) entries, ~1.3x the band itself (about
23% of L x S at 832, 37% at 640x480 for s0 = 10) and never more than one block in memory.
:class:`EpipolarAttention` and :func:`band_match` consume a dense boolean mask, an
:class:`EpipolarBand` (block-sparse, or chunks of queries over all keys with
``block_size = 0``) or None (global).

Fallbacks (design rule 3): a query whose band is empty (its line misses the image) attends to
and is matched against all keys, never NaN; a pair whose ``F`` is not usable (``ok`` False)
uses dense (global) attention and matching for all its queries.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Optional, Union

import torch
import torch.nn.functional as Fnn
from torch import nn
from torch.utils.checkpoint import checkpoint

__all__ = [
    "NEG",
    "EpipolarBand",
    "EpipolarAttention",
    "BandMatchResult",
    "band_mask",
    "epipolar_lines",
    "fill_empty_rows",
    "band_log_dual_softmax",
    "band_match",
    "mutual_nearest",
    "for_blocks",
]

#: Value given to masked similarities and masked log M entries (finite: no NaN, fp16-safe).
NEG = -1.0e4


def _hom(p: torch.Tensor) -> torch.Tensor:
    return torch.cat([p, torch.ones_like(p[..., :1])], dim=-1)


def epipolar_lines(F: torch.Tensor, coords0: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """Normalised epipolar lines in image 1 of image-0 points.

    Args:
        F: (B, 3, 3), ``x1^T F x0 = 0``.
        coords0: (B, L, 2) points in image 0.
    Returns:
        (B, L, 3) lines ``(a, b, c)`` with ``a^2 + b^2 = 1``, so ``a x + b y + c`` is the signed
        distance of image-1 point ``(x, y)``. Undefined lines (the point is the epipole, or
        ``F`` is zero) are all-zero: every key is at distance 0, i.e. inside the band.
    """
    F = F.to(coords0.dtype)
    lines = _hom(coords0) @ F.transpose(-1, -2)  # (B, L, 3): rows F x
    n = lines[..., :2].norm(dim=-1, keepdim=True)
    scale = n.max(dim=1, keepdim=True).values.clamp_min(torch.finfo(n.dtype).tiny)
    defined = n > eps * scale
    return torch.where(defined, lines / n.clamp_min(torch.finfo(n.dtype).tiny), torch.zeros_like(lines))


def band_mask(F: torch.Tensor, coords0: torch.Tensor, coords1: torch.Tensor, half_width: float) -> torch.Tensor:
    """Epipolar band of every image-0 query among the image-1 keys.

    Args:
        F: (B, 3, 3) with ``x1^T F x0 = 0``.
        coords0: (B, L, 2) query coordinates in image 0.
        coords1: (B, S, 2) key coordinates in image 1 (same units as ``coords0`` and ``F``).
        half_width: band half-width ``s0`` in those units.
    Returns:
        (B, L, S) bool, ``True`` where key ``j`` lies within ``half_width`` of query ``i``'s line.
        Raw: empty rows stay empty (see :func:`fill_empty_rows`). For image-1 queries call
        ``band_mask(F.transpose(-1, -2), coords1, coords0, half_width)``.
    """
    lines = epipolar_lines(F, coords0)
    dist = (lines @ _hom(coords1.to(lines.dtype)).transpose(-1, -2)).abs()  # (B, L, S)
    return dist <= half_width


def fill_empty_rows(mask: torch.Tensor) -> torch.Tensor:
    """Rows of a (..., L, S) bool mask with no True entry become all True (global fallback)."""
    return mask | ~mask.any(dim=-1, keepdim=True)


def for_blocks(starts, make_state, work, workers: int) -> list:
    """Run ``work(state, a)`` for every block start ``a``; returns the per-worker states.

    ``workers <= 1``: inline, one state. Otherwise ``workers`` Python threads, each with ONE
    intra-op thread and its own ``make_state()``, take blocks from a shared queue. Why: a block's
    ops are small (~0.1 ms), so with OpenMP every op is a fork/join of all threads, and on a
    shared machine each join waits for the most-delayed thread (measured for the matcher on 2
    cores shared with a training job: 2x to 30x slower than one thread, varying with the load). Here there is one join per pass, and a delayed thread simply takes
    fewer blocks. torch ops release the GIL, so the threads run in parallel.

    Ctrl-C (or an error in one worker): no worker takes another block, and every worker has
    ended before this returns or raises (KeyboardInterrupt once they have). A worker left running
    inside a torch op at interpreter exit aborts the process instead of letting it end with 130.
    """
    if workers <= 1 or len(starts) < 2:
        st = make_state()
        for a in starts:
            work(st, a)
        return [st]
    import threading

    it = iter(starts)
    lock = threading.Lock()
    inference = torch.is_inference_mode_enabled()
    states = [make_state() for _ in range(workers)]
    errors: list = []
    prev = torch.get_num_threads()
    stop = [False]  # True after Ctrl-C or a failed worker: no worker takes another block

    def run(st):
        try:
            torch.set_num_threads(1)  # this thread's OpenMP/MKL team
            with torch.inference_mode(inference), torch.no_grad():
                while not stop[0]:
                    with lock:
                        a = next(it, None)
                    if a is None:
                        return
                    work(st, a)
        except BaseException as e:  # noqa: BLE001 - re-raised in the caller
            errors.append(e)
            stop[0] = True  # the pass fails anyway: the other workers stop too

    # Ctrl-C while the workers run is held back until every worker has ended (sigint_deferred),
    # then raised here as KeyboardInterrupt. Before, it was raised inside join() and the workers
    # (daemon threads) went on inside torch ops; at interpreter exit CPython ends such a thread with
    # pthread_exit when it retakes the GIL, and that unwinding through torch's C++ frames
    # (pybind11's noexcept gil_scoped_release destructor) called std::terminate: "terminate called
    # without an active exception", SIGABRT. A KeyboardInterrupt inside join() must be avoided even
    # for non-daemon threads: CPython 3.11 then marks the thread stopped while it still runs, and
    # the exit does not wait for it either.
    from ..safety import sigint_deferred

    def on_interrupt():
        stop[0] = True

    threads = [threading.Thread(target=run, args=(st,), name=f"sem-for_blocks-{i}") for i, st in enumerate(states)]
    try:
        with sigint_deferred(on_interrupt=on_interrupt):
            try:
                for t in threads:
                    t.start()
            finally:
                stop[0] = stop[0] or any(t.ident is None for t in threads)  # a start failed: wind down
                for t in threads:
                    if t.ident is not None:
                        t.join()
    finally:
        torch.set_num_threads(prev)  # the workers' call also changed the process default
    if errors:
        raise errors[0]
    return states


@dataclass
class EpipolarBand:
    """An epipolar band mask held as lines + key coordinates, expanded chunk by chunk.

    lines: (B, L, 3) normalised lines of the queries (:func:`epipolar_lines`).
    keys: (B, S, 3) homogeneous key coordinates.
    half_width: band half-width, units of ``keys``.
    dense_pairs: (B,) bool or None; True = this pair falls back to global (all keys).
    key_valid: (B, S) bool or None; False = padding, never attended to or matched (also not
        by fallback pairs or filled empty rows).
    """

    lines: torch.Tensor
    keys: torch.Tensor
    half_width: float
    dense_pairs: Optional[torch.Tensor] = None
    key_valid: Optional[torch.Tensor] = None
    #: queries per block of the block-sparse plan (:meth:`blocks`); 0 = no plan, plain
    #: chunks of the full key set (same results, dense compute).
    block_size: int = 256
    #: threads that build the plan and run the block-sparse attention at inference (no grad),
    #: see :func:`for_blocks`; 1 = inline (training, and the default)
    workers: int = 1
    _plan: Optional[list] = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_fundamental(
        cls,
        F: torch.Tensor,
        coords0: torch.Tensor,
        coords1: torch.Tensor,
        half_width: float,
        ok: Optional[torch.Tensor] = None,
        key_valid: Optional[torch.Tensor] = None,
    ) -> "EpipolarBand":
        """Band of image-0 queries ``coords0`` (B, L, 2) among image-1 keys ``coords1`` (B, S, 2).

        ``ok`` (B,) bool: pairs with False use global attention/matching. ``key_valid`` (B, S)
        bool: padded keys (False) are excluded everywhere. For image-1 queries pass
        ``F.transpose(-1, -2)`` and swap the coordinates.
        """
        F = torch.nan_to_num(F.to(coords0.dtype))
        dense = None if ok is None else ~ok.to(torch.bool)
        kv = None if key_valid is None else key_valid.to(torch.bool)
        return cls(epipolar_lines(F, coords0), _hom(coords1.to(coords0.dtype)), float(half_width), dense, kv)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (self.lines.shape[0], self.lines.shape[1], self.keys.shape[1])

    def _finish(self, m: torch.Tensor, batch: Optional[torch.Tensor] = None) -> torch.Tensor:
        """Apply fallback pairs, padding and empty-row filling to a raw (B', c, S) band."""
        dp = self.dense_pairs if batch is None or self.dense_pairs is None else self.dense_pairs[batch]
        kv = self.key_valid if batch is None or self.key_valid is None else self.key_valid[batch]
        if dp is not None:
            m = m | dp[:, None, None]
        if kv is None:
            return fill_empty_rows(m)
        m = m & kv[:, None, :]
        return m | (~m.any(dim=-1, keepdim=True) & kv[:, None, :])

    def chunk(self, start: int, end: int) -> torch.Tensor:
        """(B, end - start, S) bool mask of queries ``start:end``, empty rows and fallback pairs filled."""
        with torch.no_grad():
            dist = (self.lines[:, start:end] @ self.keys.transpose(-1, -2)).abs()
            return self._finish(dist <= self.half_width)

    def dense(self) -> torch.Tensor:
        """The whole (B, L, S) mask (filled); for tests and small inputs."""
        return self.chunk(0, self.lines.shape[1])

    @torch.no_grad()
    def _pencil(self, b: int):
        """Pencil angles of pair ``b``: (order (L,), sorted query angles (L,), key angles (S,) or None).

        All epipolar lines of a pair pass through the epipole, so they form a pencil, a 2-D
        subspace of line space (finite or infinite epipole alike). Each line gets its angle
        ``psi`` in that subspace (mod pi: lines have no sign) and each key the angle of the
        pencil line through it. Sorting queries by ``psi`` puts similar bands together.
        Undefined lines (every key inside) get -1 and come first. The key angles are None
        when the lines are not a pencil (``F`` of rank 3), which disables the wedge test.
        """
        ln = self.lines[b].to(torch.float64)  # (L, 3)
        # Work in centred, scaled key coordinates so that (a, b) and c weigh alike.
        kc = self.keys[b, :, :2].to(torch.float64)
        centre = kc.mean(0)
        scale = (kc - centre).abs().mean().clamp_min(1e-12)
        lc = torch.stack([ln[:, 0] * scale, ln[:, 1] * scale, ln[:, 0] * centre[0] + ln[:, 1] * centre[1] + ln[:, 2]], -1)
        evals, vecs = torch.linalg.eigh(lc.T @ lc)  # ascending; the top two span the pencil
        va, vb = vecs[:, 2], vecs[:, 1]
        psi = torch.remainder(torch.atan2(lc @ vb, lc @ va), math.pi)
        undefined = ln.abs().sum(-1) == 0
        psi = torch.where(undefined, torch.full_like(psi, -1.0), psi)
        order = torch.argsort(psi, stable=True)
        pencil = bool(evals[0] <= 1e-9 * evals[2].clamp_min(1e-300))
        psi_keys = None
        if pencil:
            u = torch.cat([(kc - centre) / scale, torch.ones_like(kc[:, :1])], -1)  # (S, 3)
            # line alpha * va + beta * vb contains u  <=>  alpha (va.u) + beta (vb.u) = 0
            psi_keys = torch.remainder(torch.atan2(-(u @ va), u @ vb), math.pi)
        return order, psi[order], psi_keys

    def query_order(self, b: int) -> torch.Tensor:
        """(L,) permutation of pair ``b``'s queries that puts similar epipolar lines together."""
        return self._pencil(b)[0]

    @torch.no_grad()
    def blocks(self) -> list:
        """Block-sparse plan: per pair, blocks of similar queries and the union of their keys.

        Returns (and caches) a list over pairs ``b`` of ``(order (L,), [(start, end, key_idx (K,),
        mask (end - start, K) bool or None), ...])``: queries ``order[start:end]`` attend only to
        keys ``key_idx`` with ``mask`` (filled as in :meth:`chunk`; None = all of them). Fallback
        pairs get one all-key entry per chunk.

        The union of a block's bands is found without testing every (query, key) pair: the
        block's lines are an interval of the pencil, and a key is within ``half_width`` of some
        line of the interval iff the pencil line through it lies in the interval (distance 0)
        or it is within ``half_width`` of one of the two end lines (|sin| is concave, so the
        nearest line of the interval is an end). Only the (block, union) distances are then
        computed, so the plan costs about what the attention over it costs.
        """
        if self._plan is not None:
            return self._plan
        B, L, S = self.shape
        dev = self.lines.device
        Q = max(1, int(self.block_size) or 256)
        hw = self.half_width
        tol = 1e-4 * max(1.0, abs(hw))
        plan = []
        for b in range(B):
            kv = None if self.key_valid is None else self.key_valid[b]
            all_keys = torch.arange(S, device=dev) if kv is None else torch.nonzero(kv).flatten()
            if self.dense_pairs is not None and bool(self.dense_pairs[b]):
                order = torch.arange(L, device=dev)
                plan.append((order, [(s, min(L, s + Q), all_keys, None) for s in range(0, L, Q)]))
                continue
            order, psi, psi_keys = self._pencil(b)
            keys_b = self.keys[b]

            def one_block(s: int, b=b, order=order, psi=psi, psi_keys=psi_keys, keys_b=keys_b, kv=kv,
                          all_keys=all_keys):
                e = min(L, s + Q)
                qi = order[s:e]
                lines_q = self.lines[b, qi]  # (Q, 3)
                m = None
                if psi_keys is not None and float(psi[s]) >= 0:
                    ends = self.lines[b, qi[[0, -1]]]  # (2, 3)
                    near = ((ends @ keys_b.T).abs() <= hw + tol).any(0)  # (S,)
                    wedge = (psi_keys >= psi[s] - 1e-9) & (psi_keys <= psi[e - 1] + 1e-9)
                    cand = near | wedge
                    if kv is not None:
                        cand = cand & kv
                    ki = torch.nonzero(cand).flatten()
                    if len(ki) < 0.9 * len(all_keys):
                        m = (lines_q @ keys_b[ki].T).abs() <= hw  # (Q, K)
                        if bool(m.any(1).all()):
                            return (s, e, ki, m)
                        # else a row with an empty band: fill it, using every key
                d = (lines_q @ keys_b.T).abs()  # (Q, S)
                m = self._finish((d <= hw)[None], batch=torch.tensor([b], device=dev))[0]
                union = m.any(0)
                if kv is not None:
                    union = union & kv
                if int(union.sum()) >= 0.9 * len(all_keys):
                    km = m[:, all_keys]
                    return (s, e, all_keys, None if bool(km.all()) else km)
                ki = torch.nonzero(union).flatten()
                return (s, e, ki, m[:, ki])

            starts = list(range(0, L, Q))
            entries = [None] * len(starts)

            def work(_, i, one_block=one_block, starts=starts, entries=entries):
                entries[i] = one_block(starts[i])

            for_blocks(list(range(len(starts))), lambda: None, work, self.workers)
            plan.append((order, entries))
        self._plan = plan
        return plan

    @torch.no_grad()
    def computed_share(self) -> float:
        """Share of the (query, key) pairs that the block-sparse plan computes (vs dense L x S)."""
        B, L, S = self.shape
        tot = sum((e - s) * len(ki) for _, entries in self.blocks() for s, e, ki, _ in entries)
        return tot / max(1, B * L * S)

    @torch.no_grad()
    def key_share(self, chunk_size: Optional[int] = None) -> torch.Tensor:
        """(B,) mean share of keys inside each query's (filled) band (from the plan when there is one)."""
        B, L, S = self.shape
        if self.block_size:
            counts = [
                sum(float((e - s) * len(ki)) if m is None else float(m.sum()) for s, e, ki, m in entries)
                for _, entries in self.blocks()
            ]
            return torch.tensor(counts, device=self.lines.device) / max(1, L * S)
        cs = chunk_size or _auto_chunk(B, S)
        tot = torch.zeros(B, device=self.lines.device)
        for s in range(0, L, cs):
            tot += self.chunk(s, min(L, s + cs)).float().sum((1, 2))
        return tot / max(1, L * S)

    @torch.no_grad()
    def contains(
        self, query_index: torch.Tensor, key_index: torch.Tensor, batch_index: torch.Tensor, chunk_size: Optional[int] = None
    ) -> torch.Tensor:
        """(G,) bool: whether key ``key_index[g]`` is in the (filled) band of query ``query_index[g]``.

        Used for "band recall" (share of ground-truth matches inside the band) and to mask
        ground-truth entries in :func:`band_match`. Memory: one (chunk, S) block at a time.
        """
        G = query_index.numel()
        out = torch.zeros(G, dtype=torch.bool, device=self.lines.device)
        if G == 0:
            return out
        L, S = self.lines.shape[1], self.keys.shape[1]
        cs = chunk_size or max(1, (16 << 20) // (4 * S))
        for b in torch.unique(batch_index).tolist():
            sel = torch.nonzero(batch_index == b).flatten()
            # The filled band rows of this pair's unique GT queries, a chunk at a time.
            uq, inv = torch.unique(query_index[sel], return_inverse=True)
            order = torch.argsort(inv)
            inv_sorted = inv[order]
            bt = torch.tensor([b], device=out.device)
            start = 0
            for u0 in range(0, len(uq), cs):
                u1 = min(len(uq), u0 + cs)
                d = (self.lines[b, uq[u0:u1]] @ self.keys[b].T).abs()  # (u, S)
                rows = self._finish((d <= self.half_width)[None], batch=bt)[0]  # (u, S)
                end = int(torch.searchsorted(inv_sorted, torch.tensor(u1, device=inv.device)))
                g = sel[order[start:end]]
                out[g] = rows[inv_sorted[start:end] - u0, key_index[g]]
                start = end
        return out


MaskLike = Union[torch.Tensor, EpipolarBand, None]


def _mask_chunk(mask: MaskLike, start: int, end: int) -> Optional[torch.Tensor]:
    if mask is None:
        return None
    if isinstance(mask, EpipolarBand):
        return mask.chunk(start, end)
    return fill_empty_rows(mask[:, start:end].to(torch.bool))


def _auto_chunk(B: int, S: int, heads: int = 1, budget_bytes: int = 64 << 20) -> int:
    """Queries per chunk so that a (B, heads, chunk, S) fp32 block fits ``budget_bytes``."""
    return max(16, budget_bytes // max(1, 4 * B * heads * S))


class EpipolarAttention(nn.Module):
    """LoFTR-style cross-attention layer whose softmax attention is restricted to a band mask.

    ``q, k, v`` linear without bias, ``nhead`` heads, merge linear, LayerNorm, MLP on
    ``concat[x, message]`` (2C -> 2C, ReLU, 2C -> C), LayerNorm, residual: ``x + message``.
    Attention is vanilla scaled dot-product softmax over the keys allowed by ``mask``
    (``torch.nn.functional.scaled_dot_product_attention`` with a boolean mask, so no
    probability matrix is stored on backends that fuse it), computed over chunks of queries.

    Args:
        d_model: feature width C.
        nhead: heads (C must be divisible by it).
        chunk_size: queries per chunk; ``None`` picks it from a 64 MB budget per chunk.
        checkpoint_chunks: under autograd, recompute each chunk/block in backward. Off by
            default (faster): the fused SDPA kernels (CPU flash, CUDA flash/mem-efficient,
            boolean masks included) store no probabilities, but the block-sparse path keeps
            its gathered keys/values for backward (each key sits in several blocks: ~500 MB
            per pair and direction at 832 with C = 256, vs ~160 MB for dense attention).
            On: each block gathers inside a checkpoint, so only q, k, v are kept (memory
            like dense attention, slower backward). Also needed where SDPA falls back to its
            math kernel, which stores the probabilities.
    """

    def __init__(self, d_model: int, nhead: int = 8, chunk_size: Optional[int] = None, checkpoint_chunks: bool = False):
        super().__init__()
        if d_model % nhead:
            raise ValueError(f"d_model {d_model} not divisible by nhead {nhead}")
        self.d_model, self.nhead, self.dim = d_model, nhead, d_model // nhead
        self.chunk_size = chunk_size
        self.checkpoint_chunks = checkpoint_chunks
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(
            nn.Linear(2 * d_model, 2 * d_model, bias=False),
            nn.ReLU(inplace=True),
            nn.Linear(2 * d_model, d_model, bias=False),
        )
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def attend(self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: MaskLike) -> torch.Tensor:
        """Masked multi-head attention. q (B, H, L, D), k/v (B, H, S, D) -> (B, H, L, D)."""
        if mask is None:
            return Fnn.scaled_dot_product_attention(q, k, v)
        use_ckpt = self.checkpoint_chunks and torch.is_grad_enabled() and (q.requires_grad or k.requires_grad)
        if isinstance(mask, EpipolarBand) and mask.block_size:
            return self._attend_blocks(q, k, v, mask, use_ckpt)
        B, H, L, _ = q.shape
        S = k.shape[2]
        cs = self.chunk_size or _auto_chunk(B, S, H)

        def one(qc: torch.Tensor, kk: torch.Tensor, vv: torch.Tensor, s: int, e: int) -> torch.Tensor:
            m = _mask_chunk(mask, s, e)[:, None]  # (B, 1, c, S)
            return Fnn.scaled_dot_product_attention(qc, kk, vv, attn_mask=m)

        outs = []
        for s in range(0, L, cs):
            e = min(L, s + cs)
            if use_ckpt and L > cs:
                outs.append(checkpoint(one, q[:, :, s:e], k, v, s, e, use_reentrant=False))
            else:
                outs.append(one(q[:, :, s:e], k, v, s, e))
        return torch.cat(outs, dim=2)

    @staticmethod
    def _attend_blocks(q, k, v, band: "EpipolarBand", use_ckpt: bool) -> torch.Tensor:
        """Block-sparse band attention: each block of similar queries sees only its key union."""

        def one(qb, kb, vb, m):
            # 4-D inputs: the fused CPU kernel needs a batch dimension (3-D falls back to math).
            return Fnn.scaled_dot_product_attention(qb[None], kb[None], vb[None], attn_mask=m)[0]

        def gathered(qf, kf, vf, qi, ki, m):
            return one(qf[:, qi], kf[:, ki], vf[:, ki], m)

        outs = []
        for b, (order, entries) in enumerate(band.blocks()):
            if use_ckpt:
                # Memory-lean training: each block gathers inside its checkpoint, so only the
                # per-pair q, k, v are kept for backward (recomputed block by block).
                parts = [
                    checkpoint(gathered, q[b], k[b], v[b], order[s:e], ki, None if m is None else m[None, None],
                               use_reentrant=False)
                    for s, e, ki, m in entries
                ]
                outs.append(torch.cat(parts, dim=1)[:, torch.argsort(order)])
                continue
            if band.workers > 1 and not torch.is_grad_enabled():
                # inference: blocks spread over single-threaded workers (see for_blocks), each
                # gathering its own keys; outputs written in place, in the sorted query order
                qo = q[b][:, order]  # (H, L, D)
                out_b = torch.empty_like(qo)

                def work(_, i, qo=qo, kb_=k[b], vb_=v[b], out_b=out_b, entries=entries):
                    s, e, ki, m = entries[i]
                    out_b[:, s:e] = one(qo[:, s:e], kb_[:, ki], vb_[:, ki], None if m is None else m[None, None])

                for_blocks(list(range(len(entries))), lambda: None, work, band.workers)
                outs.append(out_b[:, torch.argsort(order)])
                continue
            # One gather per tensor and pair, then torch.split into blocks: the backward is one
            # concatenation + one index_add instead of a full-size gradient per block. The
            # gathered keys (each key in ~L/block x share blocks) stay saved for backward.
            kcat = torch.cat([ki for _, _, ki, _ in entries])
            sizes = [len(ki) for _, _, ki, _ in entries]
            qs = torch.split(q[b][:, order], [e - s for s, e, _, _ in entries], dim=1)  # (H, Q, D) each
            ks = torch.split(k[b][:, kcat], sizes, dim=1)  # (H, K, D) each
            vs = torch.split(v[b][:, kcat], sizes, dim=1)
            parts = []
            for (s, e, ki, m), qb, kb, vb in zip(entries, qs, ks, vs):
                parts.append(one(qb, kb, vb, None if m is None else m[None, None]))
            inv = torch.argsort(order)
            outs.append(torch.cat(parts, dim=1)[:, inv])
        return torch.stack(outs, 0)

    def forward(self, x: torch.Tensor, source: torch.Tensor, mask: MaskLike = None) -> torch.Tensor:
        """Update ``x`` (B, L, C) by attending to ``source`` (B, S, C) within ``mask``.

        ``mask``: (B, L, S) bool (True = may attend), an :class:`EpipolarBand` of ``x``'s
        tokens among ``source``'s, or ``None`` for global attention. Empty rows attend to all
        keys. Returns (B, L, C).
        """
        B, L, C = x.shape
        S = source.shape[1]
        q = self.q_proj(x).view(B, L, self.nhead, self.dim).transpose(1, 2)  # (B, H, L, D)
        k = self.k_proj(source).view(B, S, self.nhead, self.dim).transpose(1, 2)  # (B, H, S, D)
        v = self.v_proj(source).view(B, S, self.nhead, self.dim).transpose(1, 2)
        msg = self.attend(q, k, v, mask).transpose(1, 2).reshape(B, L, C)
        msg = self.norm1(self.merge(msg))
        msg = self.norm2(self.mlp(torch.cat([x, msg], dim=-1)))
        return x + msg


def _lse(x: torch.Tensor, dim: int, keepdim: bool = False) -> torch.Tensor:
    """``logsumexp`` that treats terms more than 80 below the maximum as ``e^-80``.

    ``exp`` of values far below 0 produces denormal floats, which are very slow on x86 CPUs;
    clamping at -80 avoids them at a relative error of at most ``n * e^-80``. The gradient is
    the softmax (exact up to that error).
    """
    m = x.detach().amax(dim=dim, keepdim=True)
    if torch.is_grad_enabled() and x.requires_grad:
        out = (x - m).clamp_min(-80.0).exp().sum(dim, keepdim=True).log() + m
    else:
        out = (x - m).clamp_min_(-80.0).exp_().sum(dim, keepdim=True).log_().add_(m)
    return out if keepdim else out.squeeze(dim)


def _similarity(f0: torch.Tensor, f1: torch.Tensor, temperature: float) -> torch.Tensor:
    """LoFTR's scaled similarity (B, L, S): (f0 / sqrt(C)) . (f1 / sqrt(C)) / temperature."""
    C = f0.shape[-1]
    return (f0 @ f1.transpose(-1, -2)) / (C * temperature)


def band_log_dual_softmax(
    f0: torch.Tensor, f1: torch.Tensor, mask: MaskLike = None, temperature: float = 0.1
) -> torch.Tensor:
    """Dense log dual-softmax matching matrix restricted to a band.

    ``log M = 2 s - lse_row(s) - lse_col(s)`` with ``s`` the similarity (see
    :func:`_similarity`) and masked entries of ``s`` set to :data:`NEG` before the
    log-sum-exps; masked entries of ``log M`` are :data:`NEG` (finite, never -inf).
    Empty rows of the mask are filled (global matching for that query).

    Args:
        f0: (B, L, C) image-0 features; f1: (B, S, C) image-1 features.
        mask: (B, L, S) bool, :class:`EpipolarBand` or None (dense dual softmax).
    Returns:
        (B, L, S) log M. Allocates the dense matrix: use :func:`band_match` for large inputs.
    """
    s = _similarity(f0, f1, temperature)
    m = _mask_chunk(mask, 0, f0.shape[1])
    if m is not None:
        s = s.masked_fill(~m, NEG)
    logm = 2 * s - _lse(s, 2, keepdim=True) - _lse(s, 1, keepdim=True)
    if m is not None:
        logm = logm.masked_fill(~m, NEG)
    return logm


class BandMatchResult(NamedTuple):
    """Output of :func:`band_match` (all from the banded log dual-softmax matrix log M).

    row_max: (B, L) max_j log M(i, j) (confidence = exp); row_argmax: (B, L) int64.
    col_max: (B, S) max_i log M(i, j); col_argmax: (B, S) int64.
    lse_row: (B, L), lse_col: (B, S) log-sum-exps of the masked similarity (with gradient).
    gt_log_m: (G,) log M at the requested ground-truth entries (with gradient), or None.
    """

    row_max: torch.Tensor
    row_argmax: torch.Tensor
    col_max: torch.Tensor
    col_argmax: torch.Tensor
    lse_row: torch.Tensor
    lse_col: torch.Tensor
    gt_log_m: Optional[torch.Tensor]


def _lse_chunk(f0c: torch.Tensor, f1: torch.Tensor, m: Optional[torch.Tensor], temperature: float):
    s = _similarity(f0c, f1, temperature)
    if m is not None:
        s = s.masked_fill(~m, NEG)
    return _lse(s, 2), _lse(s, 1)  # (B, c), (B, S)


def band_match(
    f0: torch.Tensor,
    f1: torch.Tensor,
    mask: MaskLike = None,
    temperature: float = 0.1,
    *,
    chunk_size: Optional[int] = None,
    gt: Optional[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = None,
) -> BandMatchResult:
    """Memory-lean banded dual-softmax matching: what the model needs, without a dense L x S.

    Two passes over chunks of ``chunk_size`` queries (or, for an :class:`EpipolarBand` with
    ``block_size > 0``, over the blocks of its block-sparse plan, computing only
    (block x key-union) similarities): (1) the row and column log-sum-exps
    (checkpointed per chunk under autograd, so backward recomputes instead of storing), and
    (2, no gradient) row/column maxima and arg-maxima of log M for mutual nearest neighbours.
    Ground-truth entries are gathered directly: ``log M(i, j) = 2 s(i, j) - lse_row(i) -
    lse_col(j)`` (or :data:`NEG` outside the band), with gradient. Peak extra memory is one
    (B, chunk, S) block. Results equal :func:`band_log_dual_softmax` on the same mask.

    Args:
        f0: (B, L, C); f1: (B, S, C); mask: as in :func:`band_log_dual_softmax`.
        chunk_size: queries per chunk (None: a 64 MB fp32 block).
        gt: optional ``(batch_index, i, j)`` int64 tensors (G,) of entries to gather.
    """
    B, L, C = f0.shape
    S = f1.shape[1]
    cs = chunk_size or _auto_chunk(B, S)
    grad = torch.is_grad_enabled() and (f0.requires_grad or f1.requires_grad)
    if isinstance(mask, EpipolarBand) and mask.block_size:
        lse_row, lse_col, row_max, row_arg, col_max, col_arg = _match_blocks(f0, f1, mask, temperature, grad)
        return BandMatchResult(
            row_max, row_arg, col_max, col_arg, lse_row, lse_col, _gather_gt(f0, f1, mask, temperature, lse_row, lse_col, gt)
        )
    rows, cols = [], []
    for s in range(0, L, cs):
        e = min(L, s + cs)
        m = _mask_chunk(mask, s, e)
        if grad and L > cs:
            r, c = checkpoint(_lse_chunk, f0[:, s:e], f1, m, temperature, use_reentrant=False)
        else:
            r, c = _lse_chunk(f0[:, s:e], f1, m, temperature)
        rows.append(r)
        cols.append(c)
    lse_row = torch.cat(rows, 1)  # (B, L)
    lse_col = torch.stack(cols, 0).logsumexp(0)  # (B, S)

    with torch.no_grad():
        row_max = torch.empty(B, L, device=f0.device, dtype=lse_row.dtype)
        row_arg = torch.empty(B, L, device=f0.device, dtype=torch.long)
        col_max = torch.full((B, S), -math.inf, device=f0.device, dtype=lse_row.dtype)
        col_arg = torch.zeros(B, S, device=f0.device, dtype=torch.long)
        lr, lc = lse_row.detach(), lse_col.detach()
        for s in range(0, L, cs):
            e = min(L, s + cs)
            sim = _similarity(f0[:, s:e].detach(), f1.detach(), temperature)
            logm = 2 * sim - lr[:, s:e, None] - lc[:, None, :]
            m = _mask_chunk(mask, s, e)
            if m is not None:
                logm = logm.masked_fill(~m, NEG)
            row_max[:, s:e], row_arg[:, s:e] = logm.max(2)
            cm, ca = logm.max(1)  # (B, S)
            better = cm > col_max
            col_max = torch.where(better, cm, col_max)
            col_arg = torch.where(better, ca + s, col_arg)

    gt_log_m = _gather_gt(f0, f1, mask, temperature, lse_row, lse_col, gt)
    return BandMatchResult(row_max, row_arg, col_max, col_arg, lse_row, lse_col, gt_log_m)


def _gather_gt(f0, f1, mask, temperature, lse_row, lse_col, gt):
    """log M at ground-truth entries (G,) with gradient, NEG outside the (filled) band."""
    if gt is None:
        return None
    C = f0.shape[-1]
    b, i, j = gt
    sij = (f0[b, i] * f1[b, j]).sum(-1) / (C * temperature)
    gt_log_m = 2 * sij - lse_row[b, i] - lse_col[b, j]
    if mask is not None:
        if isinstance(mask, EpipolarBand):
            inside = mask.contains(i, j, b)
        else:
            inside = fill_empty_rows(mask.to(torch.bool))[b, i, j]
        gt_log_m = torch.where(inside, gt_log_m, torch.full_like(gt_log_m, NEG))
    return gt_log_m


def _block_lse(f0b, f1b, m, temperature):
    """Row and column log-sum-exps of one block's masked similarity. (Q, C), (K, C) -> (Q,), (K,)."""
    sim = _similarity(f0b, f1b, temperature)
    if m is not None:
        sim = sim.masked_fill(~m, NEG)
    return _lse(sim, 1), _lse(sim, 0)


def _match_blocks(f0, f1, band: EpipolarBand, temperature: float, grad: bool):
    """band_match over the block-sparse plan: same results as the dense banded computation.

    Keys outside a block's union contribute exp(NEG) = 0 to its rows; each column's
    log-sum-exp is gathered over the blocks that touch it, with a floor of NEG + log(L) (what
    the dense computation gives a column that no band covers).
    """
    B, L, _ = f0.shape
    S = f1.shape[1]
    dev = f0.device
    plan = band.blocks()
    row_parts, col_idx, col_val = [], [], []
    for b, (order, entries) in enumerate(plan):
        rp = []
        kcat = torch.cat([ki for _, _, ki, _ in entries])
        qs = torch.split(f0[b, order], [e - s for s, e, _, _ in entries])  # (Q, C) each
        ks = torch.split(f1[b, kcat], [len(ki) for _, _, ki, _ in entries])  # (K, C) each
        for (s, e, ki, m), qb, kb in zip(entries, qs, ks):
            if grad:
                r, c = checkpoint(_block_lse, qb, kb, m, temperature, use_reentrant=False)
            else:
                r, c = _block_lse(qb, kb, m, temperature)
            rp.append(r)
            col_idx.append(ki + b * S)
            col_val.append(c)
        lse_sorted = torch.cat(rp)
        row_parts.append(lse_sorted[torch.argsort(order)])
    lse_row = torch.stack(row_parts, 0)  # (B, L)
    idx = torch.cat(col_idx)
    val = torch.cat(col_val)
    floor = NEG + math.log(max(1, L))
    with torch.no_grad():
        mx = torch.full((B * S,), floor, device=dev, dtype=val.dtype)
        mx = mx.scatter_reduce(0, idx, val.detach(), reduce="amax", include_self=True)
    tot = torch.exp(floor - mx) + torch.zeros_like(mx).scatter_add(0, idx, torch.exp(val - mx[idx]))
    lse_col = (mx + torch.log(tot)).view(B, S)

    with torch.no_grad():
        row_max = torch.empty(B, L, device=dev, dtype=lse_row.dtype)
        row_arg = torch.empty(B, L, device=dev, dtype=torch.long)
        col_max = torch.full((B, S), NEG, device=dev, dtype=lse_row.dtype)
        col_arg = torch.zeros(B, S, device=dev, dtype=torch.long)
        lr, lc = lse_row.detach(), lse_col.detach()
        for b, (order, entries) in enumerate(plan):
            for s, e, ki, m in entries:
                qi = order[s:e]
                sim = _similarity(f0[b, qi].detach(), f1[b, ki].detach(), temperature)
                logm = 2 * sim - lr[b, qi, None] - lc[b, None, ki]
                if m is not None:
                    logm = logm.masked_fill(~m, NEG)
                rm, ra = logm.max(1)
                row_max[b, qi] = rm
                row_arg[b, qi] = ki[ra]
                cm, ca = logm.max(0)
                better = cm > col_max[b, ki]
                col_max[b, ki] = torch.where(better, cm, col_max[b, ki])
                col_arg[b, ki] = torch.where(better, qi[ca], col_arg[b, ki])
        # Rows whose band lies in no key (possible only with every key padded) keep NEG.
    return lse_row, lse_col, row_max, row_arg, col_max, col_arg


def mutual_nearest(result: BandMatchResult, threshold: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Mutual nearest neighbours of log M with confidence above ``threshold``.

    Returns ``(matched (B, L) bool, confidence (B, L) = exp(row_max))``; query ``i`` is matched
    to key ``result.row_argmax[b, i]``.
    """
    back = result.col_argmax.gather(1, result.row_argmax)  # (B, L)
    idx = torch.arange(result.row_argmax.shape[1], device=back.device)[None]
    conf = result.row_max.exp()
    return (back == idx) & (conf > threshold), conf

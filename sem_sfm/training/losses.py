"""SEM's training loss (paper Sec. 3.5) and its per-iteration logs.

``L = coarse_weight * sum_{t=0..T} mean_{(i,j) in GT} -log M_t(i,j)  +  fine_weight * L_f``

* the coarse term uses ``out["gt_log_probs"] (T+1, G)`` from :meth:`sem_sfm.model.SEM.forward` called with
  ``gt_matches``; the model gathers log M_t only at GT entries (clamped at log 1e-6, as LoFTR clamps M);
* ``L_f`` is LoFTR's fine loss: over the refined GT matches whose true point lies inside the 5x5 window,
  the squared error of the soft-argmax expectation weighted by ``1/std`` (normalised by its mean,
  detached), in normalised window units.

Logged per iteration t: ``coarse_nll_t``, ``band_recall_t`` (share of GT matches inside the band,
t >= 1), ``fallback_t`` (pairs of the batch that fell back to global matching), and ``gt_recall_t``
(share of GT matches that are the argmax of their row of M_t: a cheap accuracy proxy).
"""

from __future__ import annotations

import math

import torch

from .supervision import SupervisionConfig, fine_targets


def fine_loss(pred: torch.Tensor, std: torch.Tensor, target: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    """LoFTR's fine loss. pred, target (M, 2) window units; std (M,); inside (M,) bool -> scalar (0 if none)."""
    if not bool(inside.any()):
        return pred.sum() * 0.0
    p, t, s = pred[inside], target[inside], std[inside]
    inv = 1.0 / s.clamp_min(1e-10)
    w = (inv / inv.mean()).detach()
    return (((p - t) ** 2).sum(-1) * w).mean()


#: log M below this is an entry outside the epipolar band (masked similarity): no gradient through it
OUT_OF_BAND_LOG = -1000.0


def gt_log_probs_straight_through(log_matrices, gt: dict, floor: float = math.log(1e-6)) -> torch.Tensor:
    """``log M_t`` at the GT matches for every t: (T+1, G), value clamped below at ``floor``.

    Unlike a plain clamp, the gradient passes through the clamp (straight-through) for entries inside the
    band: at initialisation a dual softmax over L x S cells is about 1/(L S), far below 1e-6 at 1/8 of
    320x240 already, so a plain clamp would give almost every GT entry zero gradient. Entries outside the
    band (masked similarities, log M below :data:`OUT_OF_BAND_LOG`) keep the hard clamp: pushing them up
    would only push down the whole row's band.
    """
    b, i, j = gt["b_ids"], gt["i_ids"], gt["j_ids"]
    rows = []
    for lm in log_matrices:
        v = lm[b, i, j]
        hard = v.clamp_min(floor)
        st = v + (hard - v).detach()
        rows.append(torch.where(v > OUT_OF_BAND_LOG, st, hard))
    if not rows:
        return torch.zeros(0, b.numel())
    return torch.stack(rows, 0)


def sem_loss(out: dict, gt: dict, w1_c: int, coarse_weight: float = 1.0, fine_weight: float = 1.0,
             sup: SupervisionConfig = SupervisionConfig()) -> tuple[torch.Tensor, dict]:
    """Total loss and a dict of float logs.

    Args:
        out: the model's output with ``gt_log_probs``, ``band_recall``, ``fine_gt_matches``, ``fine_gt_offsets``,
            ``fine_gt_std``, ``fallback``.
        gt: supervision of the batch (:func:`sem_sfm.training.supervision.supervise`): ``w_pt0_i`` (B, L, 2),
            ``b_ids, i_ids, j_ids``. If ``out`` has ``log_matrices`` (the model was called with
            ``return_log_matrices``), the coarse term is gathered from them with a straight-through clamp
            (:func:`gt_log_probs_straight_through`) instead of the model's hard-clamped ``gt_log_probs``.
        w1_c: width of image 1's (padded) coarse grid.
    """
    lp = out["gt_log_probs"]  # (T+1, G), clamped by the model at log 1e-6 (no gradient below the floor)
    if "log_matrices" in out and out["log_matrices"]:
        lp = gt_log_probs_straight_through(out["log_matrices"], gt)
    logs: dict[str, float] = {"num_gt": float(lp.shape[1])}
    if lp.shape[1] == 0:
        coarse = lp.sum() * 0.0
        per_it = [float("nan")] * lp.shape[0]
    else:
        per = -lp.mean(dim=1)  # (T+1,)
        coarse = per.sum()
        per_it = per.detach().tolist()
    for t, v in enumerate(per_it):
        logs[f"coarse_nll_{t}"] = v
    br = out.get("band_recall")
    if br is not None:
        for t, v in enumerate(br.tolist()):
            logs[f"band_recall_{t + 1}"] = v
    fb = out.get("fallback")
    if fb is not None:
        for t in range(fb.shape[0]):
            logs[f"fallback_{t + 1}"] = float(fb[t].sum())
    for name, n in out.get("fallbacks", {}).items():
        logs[f"fallbacks/{name}"] = float(n)
    fm = out["fine_gt_matches"]
    if fm.shape[0] > 0:
        b, i, j = fm.unbind(1)
        target, inside = fine_targets(gt["w_pt0_i"][b, i].to(out["fine_gt_offsets"]), j, w1_c, sup)
        fl = fine_loss(out["fine_gt_offsets"], out["fine_gt_std"], target, inside)
        with torch.no_grad():
            err_px = ((out["fine_gt_offsets"] - target)[inside] * sup.fine_scale * (sup.fine_window // 2))
            logs["fine_err_px"] = float(err_px.norm(dim=-1).mean()) if bool(inside.any()) else float("nan")
            logs["fine_inside"] = float(inside.float().mean())
    else:
        fl = out["fine_gt_offsets"].sum() * 0.0
        logs["fine_err_px"] = float("nan")
    loss = coarse_weight * coarse + fine_weight * fl
    logs["coarse_loss"] = float(coarse.detach())
    logs["fine_loss"] = float(fl.detach())
    logs["loss"] = float(loss.detach())
    return loss, logs


def finite(x: float) -> bool:
    return isinstance(x, float) and math.isfinite(x)

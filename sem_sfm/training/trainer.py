"""The training loop: ``train(conf, output_path)``, resumable, CPU or CUDA without code changes.

What a run writes under ``output_path`` (never inside git; e.g. ``outputs/train_cpu``):

* ``config.json``: the :class:`~sem_sfm.training.config.TrainConfig` (a resumed run must match it);
* ``last.pt``: the resume state (model, optimiser, step, RNG states, distillation head), written atomically
  every ``ckpt_every`` steps and at the end;
* ``best.pt``: the SEM checkpoint (:func:`sem_sfm.model.checkpoint.save_checkpoint`) of the best validation
  (lowest summed coarse NLL on the held-out rendered pairs), with its metrics in ``meta``;
* ``metrics.jsonl``: one JSON line per ``log_every`` steps (``"kind": "train"``) and per validation
  (``"kind": "val"``), with per-iteration coarse NLL, band recall, fallback counts, lr and seconds/step split
  into data / forward+backward / optimiser time;
* ``loss.png``: the loss curves (redrawn at each validation and at the end).

Schedule: AdamW (weight decay ``weight_decay``), linear warm-up from ``warmup_ratio * lr`` over
``warmup_steps``, then multiplied by ``decay_gamma`` at each of ``decay_milestones``; gradients clipped to
``grad_clip``; autocast (bf16 where supported, else fp16 with a grad scaler) on CUDA when ``amp``.
With ``distill_steps > 0`` the first steps train only the backbone (plus a 1x1 head) to reproduce DISK's
dense descriptors on the same training images (track b); the matching loss starts after them (its
schedule counts from there), and ``distill_weight`` keeps a distillation term in the loss afterwards.

Data order is a function of the step (item ``step * batch_size + k``), so a resumed run sees exactly the
pairs an uninterrupted run would.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
import random
import time
from pathlib import Path

import numpy as np
import torch

from ..config import ConfigError, atomic_write_text, from_dict, to_dict, write_config_json
from ..errors import SemSfmError
from .config import TRAIN_PRESETS, TrainConfig
from .datasets import HomographicPairs, MegaDepthPairs, MixedPairs, RenderedPairs, collate
from .losses import sem_loss
from .supervision import SupervisionConfig, supervise

logger = logging.getLogger(__name__)

RESUME_FORMAT = "sem_sfm.train_state"


def _sampler(conf: TrainConfig):
    """The scene sampler's configuration for ``conf``'s rendered training pairs (None = the default one)."""
    from ..scenes.sampler import SamplerConfig

    kw = {}
    if conf.photo_folder and conf.photo_share > 0:
        kw.update(photo_folder=conf.photo_folder, photo_share=float(conf.photo_share))
    if conf.roll_deg > 0:
        kw.update(roll_deg=float(conf.roll_deg), roll_share=float(conf.roll_share))
    if conf.zoom_ratio != 0.2 or conf.near_share != 0.75:
        kw.update(hfov_ratio=float(conf.zoom_ratio), near_share=float(conf.near_share))
    return SamplerConfig(**kw) if kw else None


def _homographic(conf: TrainConfig) -> HomographicPairs:
    return HomographicPairs(conf.homography_path, conf.train_pairs, conf.image_size, conf.seed,
                            max_perspective=conf.homography_perspective,
                            max_rotation_deg=conf.homography_rotation_deg, scale_range=tuple(conf.homography_scale),
                            strong_photometric=conf.homography_strong_photometric)


def build_dataset(conf: TrainConfig, split: str = "train"):
    """The training (or, for split="val", the held-out rendered validation) dataset of ``conf``.

    Validation is always the default sampler's upright pairs of the val seeds in the default overlap range
    (0.3-0.8), whatever the training data, so that every run's validation figures compare.
    """
    if split == "val":
        return RenderedPairs("val", conf.val_pairs, conf.image_size, TrainConfig.overlap, conf.scene_kind or None,
                             cache_dir=conf.cache_dir or None)
    kind = conf.scene_kind or None
    sampler = _sampler(conf)
    if conf.data == "rendered":
        return RenderedPairs("train", conf.train_pairs, conf.image_size, conf.overlap, kind,
                             cache_dir=conf.cache_dir or None, sampler=sampler)
    if conf.data == "homographic":
        if not conf.homography_path:
            raise SemSfmError("data=homographic needs homography_path (a folder of photos)")
        return _homographic(conf)
    if conf.data == "mixed":
        if not conf.homography_path:
            raise SemSfmError("data=mixed needs homography_path (a folder of photos)")
        return MixedPairs([
            RenderedPairs("train", conf.train_pairs, conf.image_size, conf.overlap, kind,
                          cache_dir=conf.cache_dir or None, sampler=sampler),
            _homographic(conf),
        ])
    if conf.data == "megadepth":
        if not conf.megadepth_root or not conf.megadepth_scene_info:
            raise SemSfmError("data=megadepth needs megadepth_root and megadepth_scene_info")
        return MegaDepthPairs(conf.megadepth_root, conf.megadepth_scene_info, resize=conf.megadepth_resize)
    raise ConfigError(f"TrainConfig.data must be rendered | homographic | megadepth | mixed, got {conf.data!r}")


def lr_factor(conf: TrainConfig, step: int) -> float:
    """Multiplier of ``conf.lr`` at matching step ``step`` (counted from the end of distillation)."""
    if step < conf.warmup_steps:
        return conf.warmup_ratio + (1 - conf.warmup_ratio) * step / max(conf.warmup_steps, 1)
    return conf.decay_gamma ** sum(step >= m for m in conf.decay_milestones)


def _to(batch: dict, dev) -> dict:
    return {k: (v.to(dev, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}


def _rng_state() -> dict:
    st = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        st["cuda"] = torch.cuda.get_rng_state_all()
    return st


def _set_rng_state(st: dict) -> None:
    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["python"])
    if "cuda" in st and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(st["cuda"])


def read_state(path, map_location="cpu") -> dict:
    """A resume state written by :meth:`Trainer.save_state` (SemSfmError if unreadable or not one)."""
    try:
        st = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # noqa: BLE001
        raise SemSfmError(f"cannot read training state {path}: {e}") from None
    if not isinstance(st, dict) or st.get("format") != RESUME_FORMAT:
        raise SemSfmError(f"{path} is not a sem-sfm training state")
    return st


def compact_state(st: dict) -> dict:
    """A resume state made small enough to carry between machines: the model's floating tensors in fp16 and the
    optimisers' moments in bf16 (the range of fp32: Adam's second moments reach 1e-12): half the bytes, for
    SEM ``cpu-b`` about 25 MB. Loading one casts everything back (``load_state_dict`` casts optimiser state
    to its parameters' dtype); the run then continues from the same step with the weights rounded once."""
    def squeeze(v, dtype):
        if torch.is_tensor(v) and v.is_floating_point() and v.dim() > 0:
            return v.detach().to("cpu", dtype)
        if isinstance(v, dict):
            return {k: squeeze(x, dtype) for k, x in v.items()}
        return v

    out = dict(st)
    out["model"] = squeeze(st["model"], torch.float16)
    for key in ("optimizer", "distill_optimizer"):
        if st.get(key) is not None:
            out[key] = {**st[key], "state": squeeze(st[key]["state"], torch.bfloat16)}
    if st.get("distiller") is not None:
        out["distiller"] = squeeze(st["distiller"], torch.float16)
    out["compact"] = True
    return out


def load_matching_weights(model, path) -> int:
    """Copy every weight of the SEM checkpoint ``path`` outside its backbone into ``model`` (``init_parts="matching"``).

    The checkpoint's non-backbone weights must fit ``model``'s exactly (same keys, same shapes): SemSfmError naming
    the file otherwise. ``model``'s backbone is left as it is. Returns the number of tensors copied.
    """
    from ..model.checkpoint import read_checkpoint

    ckpt = read_checkpoint(path)
    theirs = {k: v for k, v in ckpt["state_dict"].items() if not k.startswith("backbone.")}
    mine = {k: v for k, v in model.state_dict().items() if not k.startswith("backbone.")}
    missing, extra = sorted(set(mine) - set(theirs)), sorted(set(theirs) - set(mine))
    shapes = sorted(k for k in set(mine) & set(theirs) if mine[k].shape != theirs[k].shape)
    if missing or extra or shapes:
        raise SemSfmError(
            f"checkpoint {path} does not fit the matching layers of this network: missing {missing[:5]}, "
            f"unexpected {extra[:5]}, other shapes {shapes[:5]}"
        )
    with torch.no_grad():
        for k, v in mine.items():
            v.copy_(theirs[k].to(v.dtype))
    return len(mine)


class Trainer:
    """One training run. ``Trainer(conf, output_path).run()``; resumes from ``output_path/last.pt``, or, where
    that is absent, from ``resume_from`` (a state of this run saved elsewhere, e.g. a compact one carried from
    another machine)."""

    def __init__(self, conf: TrainConfig, output_path, device: str | None = None, overwrite: bool = False,
                 resume_from=None):
        from ..model import SEM

        if conf.init_parts not in ("all", "matching"):
            raise ConfigError(f"TrainConfig.init_parts must be all | matching, got {conf.init_parts!r}")
        self.conf = conf
        self.out = Path(output_path)
        self.dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if self.dev.type == "cpu":
            torch.set_num_threads(max(1, conf.threads))
        cfg_file = self.out / "config.json"
        if cfg_file.exists() and not overwrite:
            old = json.loads(cfg_file.read_text())["config"]
            if old != to_dict(conf):
                diff = sorted(k for k in set(old) | set(to_dict(conf)) if old.get(k) != to_dict(conf).get(k))
                raise SemSfmError(
                    f"{self.out} holds a run with another configuration (differs in: {', '.join(diff)}); "
                    "use another output_path or --overwrite"
                )
        if overwrite:
            for name in ("last.pt", "best.pt", "metrics.jsonl", "loss.png", "config.json"):
                (self.out / name).unlink(missing_ok=True)
        self.out.mkdir(parents=True, exist_ok=True)
        write_config_json(cfg_file, conf)

        torch.manual_seed(conf.seed)
        np.random.seed(conf.seed)
        random.seed(conf.seed)
        last = self.out / "last.pt"
        elsewhere = not last.exists() and bool(resume_from) and Path(resume_from).exists()
        if elsewhere:
            last = Path(resume_from)
        resume = read_state(last, self.dev) if last.exists() else None
        if elsewhere and from_dict(TrainConfig, resume["train_config"]) != conf:
            raise SemSfmError(f"{last} was saved by a run of another training configuration than this one")
        if resume is not None:
            # a resumed run keeps the architecture it started with, even if the named preset has
            # changed since (the resume state records the full SEMConfig)
            self.model = SEM(resume["model_config"])
        elif conf.init_checkpoint and conf.init_parts == "all":
            self.model = SEM.from_checkpoint(conf.init_checkpoint).float()
        else:
            self.model = SEM.from_preset(conf.model_preset)
            if self.model.conf.backbone != "resnet_fpn":
                path = self.model.backbone.load_pretrained(conf.backbone_weights or None)
                logger.info("backbone %s: encoder from %s (frozen: %s)", self.model.conf.backbone, path,
                            not self.model.conf.backbone_trainable)
            if conf.init_checkpoint:
                load_matching_weights(self.model, conf.init_checkpoint)
        self.model.to(self.dev)
        self.sup = SupervisionConfig(fine_window=self.model.conf.fine_window)
        encoder = []
        if conf.encoder_lr_scale > 0 and self.model.conf.backbone == "resnet_fpn":
            raise ConfigError("TrainConfig.encoder_lr_scale needs an ALIKED backbone (SEMConfig.backbone)")
        if self.model.conf.backbone != "resnet_fpn":  # frozen or fine-tuned, as this run says; recorded in the config
            self.model.backbone.set_trainable(conf.encoder_lr_scale > 0)
            self.model.conf = dataclasses.replace(self.model.conf, backbone_trainable=conf.encoder_lr_scale > 0)
            if conf.encoder_lr_scale > 0:
                encoder = list(self.model.backbone.encoder.parameters())
        enc_ids = {id(p) for p in encoder}
        groups = [{"params": [p for p in self.model.parameters() if p.requires_grad and id(p) not in enc_ids]}]
        if encoder:  # "lr_scale": the share of the scheduled learning rate this group gets
            groups.append({"params": encoder, "lr_scale": conf.encoder_lr_scale})
        self.opt = torch.optim.AdamW(groups, lr=conf.lr, weight_decay=conf.weight_decay)
        self.distiller = None
        self.teacher = None
        self.dopt = None
        if conf.distill_steps > 0 or conf.distill_weight > 0:
            from .disk import DiskDistiller, DiskTeacher

            self.teacher = DiskTeacher().to(self.dev)
            self.distiller = DiskDistiller(self.model.conf.block_dims[2]).to(self.dev)
            self.opt.add_param_group({"params": list(self.distiller.parameters()), "lr": conf.lr,
                                      "weight_decay": 0.0})
            self.dopt = torch.optim.AdamW(
                list(self.model.backbone.parameters()) + list(self.distiller.parameters()),
                lr=conf.distill_lr, weight_decay=1e-4,
            )
        self.use_amp = bool(conf.amp and self.dev.type == "cuda")
        self.amp_dtype = torch.bfloat16 if (self.use_amp and torch.cuda.is_bf16_supported()) else torch.float16
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp and self.amp_dtype == torch.float16)
        self.step = 0
        self.best_val = math.inf
        self.history: list[dict] = []
        if resume is not None:
            self.load_state(resume)
            logger.info("resumed %s at step %d", last, self.step)
        self.dataset = build_dataset(conf, "train")
        self.val_dataset = build_dataset(conf, "val") if conf.val_every > 0 and conf.val_pairs > 0 else None

    # ------------------------------------------------------------------ state
    def state(self) -> dict:
        return {
            "format": RESUME_FORMAT,
            "train_config": to_dict(self.conf),
            "model_config": to_dict(self.model.conf),
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "distiller": self.distiller.state_dict() if self.distiller is not None else None,
            "distill_optimizer": self.dopt.state_dict() if self.dopt is not None else None,
            "scaler": self.scaler.state_dict(),
            "step": self.step,
            "best_val": self.best_val,
            "rng": _rng_state(),
        }

    def save_state(self, path=None, compact: bool = False) -> Path:
        """Write the resume state (atomically) to ``path`` (default ``last.pt``); ``compact``: see
        :func:`compact_state`."""
        path = Path(path or self.out / "last.pt")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        torch.save(compact_state(self.state()) if compact else self.state(), tmp)
        os.replace(tmp, path)
        return path

    def load_state(self, state) -> None:
        """Restore a resume state: a path of one, or the dict :func:`read_state` returned."""
        st = state if isinstance(state, dict) else read_state(state, self.dev)
        self.model.load_state_dict(st["model"], strict=True)
        self.opt.load_state_dict(st["optimizer"])
        if self.distiller is not None and st.get("distiller") is not None:
            self.distiller.load_state_dict(st["distiller"], strict=True)
            self.dopt.load_state_dict(st["distill_optimizer"])
        self.scaler.load_state_dict(st["scaler"])
        self.step = int(st["step"])
        self.best_val = float(st["best_val"])
        _set_rng_state({k: (v.cpu() if torch.is_tensor(v) else v) for k, v in st["rng"].items()}
                       if "cuda" not in st["rng"] else st["rng"])

    # ------------------------------------------------------------------ steps
    def batch_indices(self, step: int) -> list[int]:
        """Dataset indices of step ``step``'s batch. Mixed data: every batch from one source (a depth and a
        homographic sample do not collate), the sources taking turns step by step; at batch 1 these are the
        indices of plain interleaving, ``step`` itself."""
        B, n = self.conf.batch_size, len(self.dataset)
        if isinstance(self.dataset, MixedPairs):
            k = len(self.dataset.datasets)
            per = n // k
            src, base = step % k, (step // k) * B
            return [((base + j) % per) * k + src for j in range(B)]
        return [(step * B + k) % n for k in range(B)]

    def batch_at(self, step: int) -> dict:
        return collate([self.dataset[i] for i in self.batch_indices(step)])

    def batches(self, start: int, end: int):
        """The batches of steps ``start .. end - 1``: the same items as :meth:`batch_at`, loaded by
        ``conf.num_workers`` DataLoader worker processes (rendering is the slow part) or, with 0, here."""
        if self.conf.num_workers <= 0:
            for step in range(start, end):
                yield self.batch_at(step)
            return
        loader = torch.utils.data.DataLoader(
            self.dataset, batch_sampler=[self.batch_indices(st) for st in range(start, end)],
            num_workers=self.conf.num_workers, collate_fn=collate, prefetch_factor=4)
        yield from loader

    def _distill_loss(self, batch: dict) -> torch.Tensor:
        imgs = torch.cat([batch["image0"], batch["image1"]], 0)
        target = self.teacher.coarse_targets(imgs)  # (2B, 128, H/8, W/8)
        x = self.model._pad(imgs)
        _, f8, _ = self.model.backbone(x)
        f8 = f8[..., : target.shape[-2], : target.shape[-1]]
        return self.distiller.loss(f8, target)

    def train_step(self, batch: dict) -> dict:
        """One optimisation step on ``batch`` (already on the device); returns float logs."""
        conf = self.conf
        self.model.train()
        t0 = time.perf_counter()
        logs: dict = {}
        distilling = self.step < conf.distill_steps
        if distilling:
            for g in self.dopt.param_groups:
                g["lr"] = conf.distill_lr * min(1.0, (self.step + 1) / 20)
            self.dopt.zero_grad(set_to_none=True)
            with torch.autocast(self.dev.type, dtype=self.amp_dtype, enabled=self.use_amp):
                loss = self._distill_loss(batch)
            self.scaler.scale(loss).backward()
            self.scaler.unscale_(self.dopt)
            params = [p for g in self.dopt.param_groups for p in g["params"]]
            gn = torch.nn.utils.clip_grad_norm_(params, conf.grad_clip) if conf.grad_clip > 0 else torch.tensor(0.0)
            self.scaler.step(self.dopt)
            self.scaler.update()
            logs.update(distill_loss=float(loss.detach()), loss=float(loss.detach()), grad_norm=float(gn),
                        lr=self.dopt.param_groups[0]["lr"], stage="distill")
            logs["t_step"] = time.perf_counter() - t0
            return logs
        mstep = self.step - conf.distill_steps
        f = lr_factor(conf, mstep)
        for g in self.opt.param_groups:
            g["lr"] = conf.lr * f * g.get("lr_scale", 1.0)
        gt = supervise(batch, conf=self.sup)
        self.opt.zero_grad(set_to_none=True)
        with torch.autocast(self.dev.type, dtype=self.amp_dtype, enabled=self.use_amp):
            out = self.model({"image0": batch["image0"], "image1": batch["image1"], "gt_matches": gt,
                              "return_log_matrices": conf.straight_through_nll})
            t1 = time.perf_counter()
            loss, logs = sem_loss(out, gt, out["hw1_c"][1], conf.coarse_weight, conf.fine_weight, self.sup)
            if conf.distill_weight > 0 and self.distiller is not None:
                dl = self._distill_loss(batch)
                loss = loss + conf.distill_weight * dl
                logs["distill_loss"] = float(dl.detach())
        self.scaler.scale(loss).backward()
        self.scaler.unscale_(self.opt)
        params = [p for g in self.opt.param_groups for p in g["params"]]
        gn = torch.nn.utils.clip_grad_norm_(params, conf.grad_clip) if conf.grad_clip > 0 else torch.tensor(0.0)
        if not torch.isfinite(gn):
            logs["skipped_nonfinite"] = 1.0
            self.opt.zero_grad(set_to_none=True)
            self.scaler.update()
        else:
            self.scaler.step(self.opt)
            self.scaler.update()
        t2 = time.perf_counter()
        logs.update(grad_norm=float(gn), lr=self.opt.param_groups[0]["lr"], stage="match",
                    t_forward=t1 - t0, t_step=t2 - t0)
        return logs

    @torch.no_grad()
    def validate(self) -> dict:
        """Held-out rendered pairs: coarse NLL per iteration, match precision, pose AUC@5/10/20."""
        from ..evaluate import pose_auc
        from .metrics import epipolar_precision, relative_pose_error

        self.model.eval()
        agg: dict[str, list] = {}
        errs, precs, nm = [], [], []
        for k in range(len(self.val_dataset)):
            b = _to(collate([self.val_dataset[k]]), self.dev)
            gt = supervise(b, conf=self.sup)
            with torch.autocast(self.dev.type, dtype=self.amp_dtype, enabled=self.use_amp):
                out = self.model({"image0": b["image0"], "image1": b["image1"], "gt_matches": gt})
            _, logs = sem_loss(out, gt, out["hw1_c"][1], 1.0, 1.0, self.sup)
            for key, v in logs.items():
                if isinstance(v, float) and math.isfinite(v):
                    agg.setdefault(key, []).append(v)
            kp0 = out["keypoints0"].float().cpu().numpy()
            kp1 = out["keypoints1"].float().cpu().numpy()
            K0, K1 = b["K0"][0].cpu().numpy(), b["K1"][0].cpu().numpy()
            T = b["T_0to1"][0].cpu().numpy()
            nm.append(len(kp0))
            precs.append(epipolar_precision(kp0, kp1, K0, K1, T))
            errs.append(relative_pose_error(kp0, kp1, K0, K1, T))
        res = {k: float(np.mean(v)) for k, v in agg.items()}
        auc = pose_auc(errs, [5, 10, 20])
        res.update(auc5=auc[0], auc10=auc[1], auc20=auc[2], num_matches=float(np.mean(nm)),
                   precision=float(np.nanmean(precs)) if np.isfinite(precs).any() else float("nan"))
        T = self.model.conf.num_iterations
        res["coarse_nll_sum"] = float(sum(res.get(f"coarse_nll_{t}", math.inf) for t in range(T + 1)))
        return res

    # ------------------------------------------------------------------ logging
    def log(self, rec: dict) -> None:
        self.history.append(rec)
        with open(self.out / "metrics.jsonl", "a", encoding="utf-8") as f:
            f.write(json.dumps(rec, sort_keys=True, default=float) + "\n")

    def plot(self) -> None:
        plot_metrics(self.out / "metrics.jsonl", self.out / "loss.png")

    def save_best(self, val: dict) -> None:
        from ..model.checkpoint import save_checkpoint

        save_checkpoint(self.model, self.out / "best.pt",
                        meta={"step": self.step, "val": val, "train_config": to_dict(self.conf)})

    # ------------------------------------------------------------------ loop
    def run(self, steps: int | None = None, progress: bool = True, max_seconds: float | None = None) -> Path:
        """Train until ``steps`` (default ``conf.steps``), or until ``max_seconds`` have passed (the step under
        way is finished, then the state saved: a chunk of a run that another call resumes); returns the path of
        ``last.pt``."""
        from tqdm import tqdm

        conf = self.conf
        end = conf.steps if steps is None else min(steps, conf.steps)
        bar = tqdm(total=end, initial=self.step, desc="train", disable=not progress, dynamic_ncols=True)
        acc: dict[str, list] = {}
        t_data = 0.0
        t_start = time.perf_counter()
        source = self.batches(self.step, end)

        def log_train(stage) -> None:
            """One metrics line: the means of the steps since the last one."""
            rec = {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan") for k, v in acc.items()}
            rec.update(kind="train", step=self.step, stage=stage, t_data=t_data / max(len(acc.get("loss", [1])), 1),
                       time=time.time())
            self.log(rec)

        while self.step < end:
            if max_seconds is not None and time.perf_counter() - t_start > max_seconds:
                logger.info("time budget of %.0f s spent at step %d", max_seconds, self.step)
                if acc:  # the steps since the last metrics line: logged, so a chunk's log is complete
                    log_train(logs["stage"])
                break
            t0 = time.perf_counter()
            batch = _to(next(source), self.dev)
            t_data += time.perf_counter() - t0
            logs = self.train_step(batch)
            for k, v in logs.items():
                if isinstance(v, float):
                    acc.setdefault(k, []).append(v)
            self.step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{logs['loss']:.3f}", stage=logs["stage"])
            if self.step % conf.log_every == 0 or self.step == end:
                log_train(logs["stage"])
                acc.clear()
                t_data = 0.0
            if self.val_dataset is not None and (self.step % conf.val_every == 0 or self.step == end) \
                    and self.step > conf.distill_steps:
                val = self.validate()
                val.update(kind="val", step=self.step, time=time.time())
                self.log(val)
                if val["coarse_nll_sum"] < self.best_val:
                    self.best_val = val["coarse_nll_sum"]
                    self.save_best(val)
                self.plot()
                logger.info("step %d val: auc10 %.1f nll %.3f", self.step, val["auc10"], val["coarse_nll_sum"])
            if self.step % conf.ckpt_every == 0 or self.step == end:
                self.save_state()
        bar.close()
        self.save_state()
        self.plot()
        return self.out / "last.pt"


def plot_metrics(jsonl: Path, png: Path) -> None:
    """Loss curves of a metrics log: train loss (and its parts) and validation coarse NLL / AUC."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = [json.loads(line) for line in Path(jsonl).read_text().splitlines() if line.strip()]
    tr = [r for r in recs if r.get("kind") == "train"]
    va = [r for r in recs if r.get("kind") == "val"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    ax = axes[0]
    for key in ("loss", "coarse_loss", "fine_loss", "distill_loss"):
        pts = [(r["step"], r[key]) for r in tr if key in r and r[key] == r[key]]
        if pts:
            ax.plot(*zip(*pts), label=key)
    ax.set_xlabel("step"), ax.set_ylabel("train loss"), ax.set_yscale("log"), ax.legend(), ax.grid(alpha=0.3)
    ax = axes[1]
    if va:
        ax.plot([r["step"] for r in va], [r.get("coarse_nll_sum", np.nan) for r in va], "o-", label="val coarse NLL (sum)")
        ax2 = ax.twinx()
        ax2.plot([r["step"] for r in va], [r.get("auc10", np.nan) for r in va], "s--", color="C3", label="val AUC@10")
        ax2.set_ylabel("AUC@10 (%)")
        ax2.legend(loc="upper right")
        ax.legend(loc="upper left")
    ax.set_xlabel("step"), ax.grid(alpha=0.3)
    fig.tight_layout()
    tmp = png.with_name(f".{png.stem}.tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, png)


def train(conf: TrainConfig | str = "cpu", output_path="outputs/train", overrides: dict | None = None,
          device: str | None = None, overwrite: bool = False, steps: int | None = None, progress: bool = True,
          max_seconds: float | None = None, resume_from=None, save_compact=None) -> Path:
    """Train (or resume) a run; ``conf`` is a TrainConfig or a preset name (with ``overrides``). Returns last.pt.

    ``max_seconds``: stop after that long (resumable); ``resume_from``: a state to start from where the run
    folder has no ``last.pt``; ``save_compact``: also write the final state there in compact form."""
    if isinstance(conf, str):
        conf = TRAIN_PRESETS.get_conf(conf, overrides)
    elif overrides:
        conf = from_dict(TrainConfig, {**to_dict(conf), **overrides})
    tr = Trainer(conf, output_path, device=device, overwrite=overwrite, resume_from=resume_from)
    last = tr.run(steps=steps, progress=progress, max_seconds=max_seconds)
    if save_compact:
        tr.save_state(save_compact, compact=True)
    return last

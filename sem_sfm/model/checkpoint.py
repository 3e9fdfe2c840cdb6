"""SEM checkpoints: a dict with format tag, version, config and state_dict; strict loading.

Layout (``torch.save`` of a plain dict, loadable with ``weights_only=True``)::

    {"format": "sem_sfm.SEM", "version": 1, "config": {...SEMConfig as a dict...},
     "state_dict": {...}, "meta": {...free-form JSON-like: training step, data, notes...}}

``save_checkpoint(..., half=True)`` stores floating-point tensors in fp16 (half the size); they are
cast back to the model's dtype on loading. Loading is strict: a missing, unexpected or mis-shaped
key is an error naming the file (never ``strict=False``).

Layers: this module sits below :mod:`sem_sfm.model.sem` (it never imports it); the SEM of a checkpoint is
built by :func:`sem_sfm.model.sem.load_checkpoint` / ``SEM.from_checkpoint`` from :func:`read_checkpoint`,
:func:`checkpoint_config` and :func:`load_weights`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch

from ..config import ConfigError, from_dict, to_dict
from ..errors import SemSfmError
from .config import SEMConfig, _validate

FORMAT = "sem_sfm.SEM"
CHECKPOINT_VERSION = 1


def save_checkpoint(model, path, meta: Mapping[str, Any] | None = None, half: bool = False,
                    overwrite: bool = True) -> Path:
    """Write ``model`` (a :class:`~sem_sfm.model.SEM`) to ``path`` atomically; returns the path."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise SemSfmError(f"checkpoint {path} exists (pass overwrite=True / --overwrite to replace it)")
    sd = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        if half and v.is_floating_point():
            v = v.half()
        sd[k] = v.clone()
    payload = {
        "format": FORMAT,
        "version": CHECKPOINT_VERSION,
        # the architecture the weights belong to (inference settings lowered on a loaded model are not saved)
        "config": {**to_dict(model.conf), "num_iterations": getattr(model, "trained_iterations", model.conf.num_iterations),
                   "exit_confident": 0},
        "state_dict": sd,
        "meta": dict(meta or {}),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path, map_location="cpu") -> dict:
    """The checkpoint dict, validated (format, version, config); raises SemSfmError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise SemSfmError(f"checkpoint {path} does not exist")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - any unreadable file is the user's problem
        raise SemSfmError(f"cannot read checkpoint {path}: {type(e).__name__}: {e}") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise SemSfmError(f"checkpoint {path} is not a SEM checkpoint (missing format {FORMAT!r})")
    if ckpt.get("version") != CHECKPOINT_VERSION:
        raise SemSfmError(
            f"checkpoint {path} has version {ckpt.get('version')!r}; this sem_sfm reads version {CHECKPOINT_VERSION}"
        )
    for key in ("config", "state_dict"):
        if not isinstance(ckpt.get(key), dict):
            raise SemSfmError(f"checkpoint {path} lacks its {key!r} entry")
    return ckpt


def checkpoint_config(ckpt: Mapping[str, Any], path) -> SEMConfig:
    """The validated :class:`SEMConfig` of a checkpoint dict (:func:`read_checkpoint`); SemSfmError naming ``path``."""
    try:
        return _validate(from_dict(SEMConfig, ckpt["config"]))
    except ConfigError as e:
        raise SemSfmError(f"checkpoint {path} has an invalid config: {e}") from None


def load_weights(model, ckpt: Mapping[str, Any], path) -> None:
    """Load a checkpoint dict's weights into ``model`` strictly; its ``meta`` becomes ``model.checkpoint_meta``."""
    try:
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as e:
        msg = " ".join(str(e).split())
        raise SemSfmError(f"checkpoint {path} does not fit the SEM of its config: {msg[:600]}") from None
    model.checkpoint_meta = dict(ckpt.get("meta") or {})

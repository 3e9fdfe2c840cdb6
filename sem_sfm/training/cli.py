"""``sem-sfm train``: the training loop as a subcommand (same as ``pipelines/train.py``)."""

from __future__ import annotations

import json
from pathlib import Path


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "train",
        help="train SEM (presets cpu, cpu-disk, gpu, paper); resumes from OUTPUT_PATH/last.pt",
        description="Train SEM on rendered / homographic / MegaDepth pairs. Resumes from output_path/last.pt "
        "when it exists (same configuration required).",
    )
    p.add_argument("--preset", default="cpu", help="training preset: cpu, cpu-disk, gpu, paper")
    p.add_argument("--output_path", required=True, type=Path, help="run folder (checkpoints, metrics, plot)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a TrainConfig field (JSON value)")
    p.add_argument("--steps", type=int, default=None, help="stop at this step this time")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--overwrite", action="store_true", help="start over in an existing output_path")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    from ..errors import SemSfmError
    from .trainer import train

    overrides = {}
    for it in args.set or []:
        if "=" not in it:
            raise SemSfmError(f"--set expects key=value, got {it!r}")
        k, v = it.split("=", 1)
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    last = train(args.preset, args.output_path, overrides, device=args.device, overwrite=args.overwrite,
                 steps=args.steps, progress=not args.no_progress)
    print(f"state: {last}")
    return 0

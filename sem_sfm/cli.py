"""The ``sem-sfm`` command: one subcommand per stage, a thin layer over the stage functions.

Each stage module defines ``add_cli(subparsers)``, which registers its subcommand(s) and sets
``func`` (called with the parsed ``argparse.Namespace``, returns an exit code or None).
Errors caused by the user's input (:class:`sem_sfm.errors.SemSfmError`) are printed as one
line ``sem-sfm: error: ...`` with a non-zero exit code and no traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from . import __version__
from .cli_args import resolve_path_arguments
from .config import ConfigError
from .errors import SemSfmError

# Modules that contribute subcommands, in the order they appear in ``sem-sfm --help``.
STAGE_MODULES = [
    "sem_sfm.pairs",
    "sem_sfm.database",
    "sem_sfm.mapping",
    "sem_sfm.sift",
    "sem_sfm.evaluate",
    "sem_sfm.report",  # `compare`: SEM vs SIFT, run or reused, report.html
    "sem_sfm.retrieval",  # registers the "retrieval" pairs mode and its flags of `sem-sfm pairs` (no subcommand)
    "sem_sfm.match",
    "sem_sfm.match_pair",
    "sem_sfm.tracks",
    "sem_sfm.refine",  # `refine`: multi-view refinement of the tracks (or of a model's observations)
    "sem_sfm.workflow",  # registers the "covisibility" pairs mode; its flags live on `sem-sfm match`
    "sem_sfm.export",
    "sem_sfm.triangulate",
    "sem_sfm.reconstruct",
    "sem_sfm.training.cli",  # `train`
]


# Libraries whose INFO log lines the command line hides (unless -v).
THIRD_PARTY_LOGGERS = ("torch", "ray", "matplotlib", "PIL", "h5py", "urllib3")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sem-sfm",
        description="Structure-from-Motion for COLMAP with SEM (Structured Epipolar Matcher) matches.",
    )
    parser.add_argument("--version", action="version", version=f"sem-sfm {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Every module first, then the parsers: a module may register a pairs mode (retrieval, covisibility) that
    # `sem-sfm pairs`, registered by a module below it, must list with its flags.
    modules = [importlib.import_module(name) for name in STAGE_MODULES]
    for module in modules:
        module.add_cli(sub)
    return parser


def parse_args(argv: list[str] | None = None, parser: argparse.ArgumentParser | None = None) -> argparse.Namespace:
    """``argv`` parsed as :func:`main` does (paths of :func:`add_path_arguments` resolved)."""
    parser = parser or build_parser()
    args, extra = parser.parse_known_args(argv)
    if getattr(args, "_path_args", None):  # positional or --flag paths (add_path_arguments)
        if any(e.startswith("-") for e in extra):
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        resolve_path_arguments(args, extra)
    elif extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def _forget_unhandled_interrupt() -> None:
    """Clear CPython's record of an *unhandled* KeyboardInterrupt after :func:`main` handled one.

    CPython runs ``exec``/``eval`` of a string through ``run_eval_code_obj``, which records
    "KeyboardInterrupt left this code" in a flag that the interpreter checks at exit: when it is
    set, Python kills itself with SIGINT (exit status -2 / 130+signal) whatever ``sys.exit`` was
    given. The interrupt is often raised inside such an ``exec``: the first SEM forward imports
    ``torch._subclasses.fake_tensor`` lazily, and its ``@dataclass`` builds ``__init__`` with
    ``exec(txt)`` (seen 2 of 5 runs of ``tests/test_interrupt.py``). The flag stays set although
    the interrupt was caught here. ``exec`` of a string resets it when it starts and leaves it
    reset when it ends normally, so one such exec makes the exit status ours (130).
    """
    exec("pass")  # noqa: S102 - a constant string; see the docstring


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parse_args(argv, parser)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="[%(asctime)s %(name)s] %(message)s",
        datefmt="%H:%M:%S",
    )
    # sem-sfm's own progress is INFO; libraries' INFO lines are not for the user (torch, for one, logs
    # its FakeTensor cache statistics at interpreter exit, after "sem-sfm: interrupted"). -v shows them.
    for name in THIRD_PARTY_LOGGERS:
        logging.getLogger(name).setLevel(logging.DEBUG if args.verbose else logging.WARNING)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except (SemSfmError, ConfigError) as e:
        print(f"sem-sfm: error: {e}", file=sys.stderr)
        return getattr(e, "exit_code", 2)
    except KeyboardInterrupt:
        # "interrupted" is the last line the user sees: no library's INFO line at exit after it (an
        # interrupt can land inside torch's own logging set-up, leaving its loggers at INFO).
        logging.disable(logging.INFO)
        print("sem-sfm: interrupted", file=sys.stderr)
        _forget_unhandled_interrupt()
        return 130
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

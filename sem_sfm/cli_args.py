"""Argument helpers shared by the subcommands of ``sem-sfm`` (a leaf module: the stage modules'
``add_cli`` use it, and :mod:`sem_sfm.cli` resolves what it adds after parsing).

One command-line convention: every subcommand takes COLMAP's ``--image_path`` / ``--output_path``;
``reconstruct`` and ``compare`` take the same paths positionally as well
(``sem-sfm reconstruct IMAGES OUT`` == ``sem-sfm reconstruct --image_path IMAGES --output_path OUT``).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_path_arguments(p: argparse.ArgumentParser, *specs: tuple[str, ...], required: bool = True) -> None:
    """Path arguments given positionally (``sem-sfm CMD IMAGES OUT``) or as COLMAP's flags
    (``--image_path IMAGES --output_path OUT``), in any mix; ``specs``: ``(name, help)`` or
    ``(name, help, help of the flag)`` in positional order. :func:`sem_sfm.cli.main` resolves them after parsing (:func:`resolve_path_arguments`)
    into ``args.<name>`` (a :class:`~pathlib.Path` or None)."""
    for name, text, *_ in specs:
        p.add_argument(name, nargs="?", type=Path, default=None, metavar=name.upper(),
                       help=f"{text} (or --{name})")
    for name, _, *flag_help in specs:
        p.add_argument(f"--{name}", dest=f"_flag_{name}", type=Path, default=None, metavar=name.upper(),
                       help=flag_help[0] if flag_help else f"the same as the positional {name.upper()}")
    p.set_defaults(_path_args=tuple(s[0] for s in specs), _path_args_required=required, _parser=p)


def resolve_path_arguments(args: argparse.Namespace, extra: list[str] | None = None) -> None:
    """Merge the positional and flag forms of :func:`add_path_arguments`' arguments.

    A flag names its argument; the positional values (``extra``: positional strings argparse left
    over, as in ``CMD IMAGES --preset fast OUT``) fill the others in order. All given positionally
    and also as a flag: the values must agree. An argparse error (exit 2, usage printed) for a
    conflict, too many values, or (``required``) a missing one.
    """
    names = args._path_args
    parser = args._parser
    flags = {n: getattr(args, f"_flag_{n}") for n in names if getattr(args, f"_flag_{n}") is not None}
    pos = [getattr(args, n) for n in names if getattr(args, n) is not None] + [Path(e) for e in extra or []]
    values: dict[str, Path | None] = dict.fromkeys(names)
    if len(pos) == len(names):  # all positional: a flag may repeat one, with the same value
        values.update(zip(names, pos))
        for n, v in flags.items():
            if v.resolve() != values[n].resolve():
                parser.error(f"{n.upper()} given twice with different values: {values[n]} (positional) and --{n} {v}")
    else:
        free = [n for n in names if n not in flags]
        if len(pos) > len(free):
            parser.error(f"unrecognized arguments: {' '.join(map(str, pos[len(free):]))} "
                         f"({', '.join(f'--{n}' for n in flags)} given as well)")
        values.update(flags)
        values.update(zip(free, pos))
    missing = [n for n in names if values[n] is None]
    if missing and args._path_args_required:
        parser.error("the following arguments are required: "
                     + ", ".join(f"{n.upper()} (or --{n})" for n in missing))
    for n in names:
        setattr(args, n, values[n])
        delattr(args, f"_flag_{n}")

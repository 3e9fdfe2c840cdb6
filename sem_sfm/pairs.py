"""Image pairs to match: exhaustive, sequential (with optional loop closure), from a file, or a registered mode.

A pairs file (``pairs.txt``) holds one pair per line, ``name0 name1``, where the names are
the relative POSIX image names of :func:`sem_sfm.images.list_images`. Pairs are unordered and
unique: ``a b`` and ``b a`` are the same pair and only the first occurrence is kept. Blank
lines and lines starting with ``#`` are ignored. The stage :func:`main` writes the pairs file
and records its configuration beside it (``<output>.config.json``).

More pairing modes plug in with :func:`register_pairs_mode`::

    def pairs_retrieval(image_names, conf, image_path, pairs_path):
        ...  # -> list[tuple[str, str]]
    register_pairs_mode("retrieval", pairs_retrieval)

Modes registered by modules above this one: ``retrieval`` (:mod:`sem_sfm.retrieval`, the ``num_neighbours`` most
similar images by a global descriptor) and ``covisibility`` (:mod:`sem_sfm.workflow`, the ``num_covisible`` images
of a COLMAP model sharing the most 3D points; the model is the mode's input, ``pairs_path``). A mode may bring
flags of its own to ``sem-sfm pairs`` (:class:`PairsModeCli`: retrieval's device, weights and ``--executor``);
``sem-sfm`` imports every stage module before it builds its parsers, so ``sem-sfm pairs`` offers every mode
without this module importing those above it.

Names containing spaces are supported when reading with ``image_names`` given: a line
with more than two whitespace-separated tokens is split where both halves are known names.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

from .config import Presets, atomic_write_text, from_dict, to_dict, write_config_json
from .errors import SemSfmError
from .images import list_images

logger = logging.getLogger(__name__)

Pair = tuple[str, str]


@dataclass(frozen=True)
class PairsConfig:
    mode: str = "exhaustive"  # exhaustive | sequential | file | any mode added by register_pairs_mode
    overlap: int = 10  # sequential: each image is paired with the next `overlap` images in name order
    loop_closure_every: int = 0  # sequential: every N-th image is a keyframe, all keyframes are paired (0 = off)
    num_neighbours: int = 10  # retrieval: each image is paired with its k most similar images (global descriptor)
    num_covisible: int = 20  # covisibility: each image with the N images sharing the most 3D points of the model


PRESETS = Presets(
    PairsConfig,
    {
        "exhaustive": {"mode": "exhaustive"},
        "sequential": {"mode": "sequential", "overlap": 10},
        "sequential-loop": {"mode": "sequential", "overlap": 10, "loop_closure_every": 10},
        "file": {"mode": "file"},
        "retrieval": {"mode": "retrieval", "num_neighbours": 10},
        "covisibility": {"mode": "covisibility", "num_covisible": 20},
    },
)

# mode name -> fn(image_names, conf, image_path, pairs_path) -> list of pairs
PairsModeFn = Callable[[list[str], PairsConfig, Path, "Path | None"], list[Pair]]
_MODES: dict[str, PairsModeFn] = {}


@dataclass(frozen=True)
class PairsModeCli:
    """The command-line flags a pairs mode adds to ``sem-sfm pairs`` (e.g. retrieval's weights and executor).

    ``add_arguments(group)`` adds them to an argument group of the mode's name; ``options(args)`` builds the
    mode's settings from the parsed flags (a frozen dataclass, given to the mode function as ``options=``);
    ``record(options)`` is what of them decides the pairs (recorded beside the pairs file and compared on a
    re-run; default: all of them).
    """

    add_arguments: Callable[[Any], None]
    options: Callable[[argparse.Namespace], Any]
    record: Callable[[Any], dict] | None = None


_CLIS: dict[str, PairsModeCli] = {}


def register_pairs_mode(name: str, fn: PairsModeFn, replace: bool = False, cli: PairsModeCli | None = None) -> None:
    """Make ``fn`` available as ``PairsConfig(mode=name)`` and ``sem-sfm pairs --mode name``.

    ``fn(image_names, conf, image_path, pairs_path)`` gets the sorted image names, the config,
    the image folder and the optional input pairs file, and returns a list of pairs. Keyword arguments it
    may also take (given only when it names them): ``mask_path`` (masks), ``options`` (the mode's own settings,
    ``cli.options(args)`` or :func:`main`'s ``mode_options``), ``output_path`` (the pairs file to be written,
    e.g. to keep a cache beside it). ``cli``: the mode's own flags of ``sem-sfm pairs`` (:class:`PairsModeCli`).
    """
    if name in _MODES and not replace:
        raise ValueError(f"pairs mode {name!r} is already registered")
    _MODES[name] = fn
    if cli is not None:
        _CLIS[name] = cli
    else:
        _CLIS.pop(name, None)


def pairs_modes() -> list[str]:
    """Names of the registered pairing modes."""
    return sorted(_MODES)


def unique_pairs(pairs: Iterable[Sequence[str]]) -> list[Pair]:
    """Drop repeated pairs (in either order), keeping the first occurrence and its orientation."""
    seen: set[frozenset] = set()
    out: list[Pair] = []
    for a, b in pairs:
        key = frozenset((a, b))
        if key in seen:
            continue
        seen.add(key)
        out.append((a, b))
    return out


def pairs_exhaustive(names: Sequence[str]) -> list[Pair]:
    """All ``n(n-1)/2`` pairs ``(names[i], names[j])``, ``i < j``, in index order."""
    names = list(names)
    if len(set(names)) != len(names):
        raise ValueError("image names are not unique")
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]


def pairs_sequential(names: Sequence[str], overlap: int = 10, loop_closure_every: int = 0) -> list[Pair]:
    """Pairs of each image with its ``overlap`` successors, plus optional keyframe loop closure.

    ``names`` are taken in the given order (pass them sorted). With ``loop_closure_every = N > 0``
    the images at indices ``0, N, 2N, ...`` are keyframes and every pair of keyframes is added
    (after the sequential pairs, without repeating them), so that a sequence that returns to
    its start gets matched across the loop. There are ``overlap * n - overlap * (overlap + 1) / 2``
    sequential pairs for ``n > overlap``.
    """
    names = list(names)
    if overlap < 1:
        raise ValueError(f"overlap must be at least 1, got {overlap}")
    if loop_closure_every < 0:
        raise ValueError(f"loop_closure_every must be >= 0, got {loop_closure_every}")
    if len(set(names)) != len(names):
        raise ValueError("image names are not unique")
    n = len(names)
    pairs = [(names[i], names[j]) for i in range(n) for j in range(i + 1, min(n, i + overlap + 1))]
    if loop_closure_every > 0:
        keys = list(range(0, n, loop_closure_every))
        pairs += [
            (names[i], names[j])
            for a, i in enumerate(keys)
            for j in keys[a + 1 :]
            if j - i > overlap
        ]
    return pairs


def _split_line(tokens: list[str], known: set[str] | None) -> Pair | None:
    if len(tokens) == 2:
        return tokens[0], tokens[1]
    if known is None or len(tokens) < 2:
        return None
    candidates = []
    for k in range(1, len(tokens)):
        a, b = " ".join(tokens[:k]), " ".join(tokens[k:])
        if a in known and b in known:
            candidates.append((a, b))
    return candidates[0] if len(candidates) == 1 else None


def read_pairs(path: str | Path, image_names: Iterable[str] | None = None) -> list[Pair]:
    """Read a pairs file: unique unordered pairs in file order.

    If ``image_names`` is given every name must be one of them. Raises :class:`SemSfmError`
    naming the file and line for a line without exactly two names, a pair of an image with
    itself, or an unknown name; and for a missing or unreadable file.
    """
    path = Path(path)
    if not path.is_file():
        raise SemSfmError(f"pairs file {path} does not exist")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise SemSfmError(f"cannot read pairs file {path}: {e}") from None
    known = set(image_names) if image_names is not None else None
    pairs = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        pair = _split_line(s.split(), known)
        if pair is None:
            raise SemSfmError(f"{path}:{lineno}: expected two image names 'name0 name1', got {s!r}")
        a, b = pair
        if a == b:
            raise SemSfmError(f"{path}:{lineno}: pair of image {a!r} with itself")
        if known is not None:
            for x in (a, b):
                if x not in known:
                    raise SemSfmError(f"{path}:{lineno}: image {x!r} is not among the {len(known)} images")
        pairs.append((a, b))
    out = unique_pairs(pairs)
    if len(out) < len(pairs):
        logger.debug("%s: dropped %d repeated pairs", path, len(pairs) - len(out))
    return out


def write_pairs(path: str | Path, pairs: Iterable[Sequence[str]]) -> Path:
    """Write ``name0 name1`` lines (unique, first occurrence kept) atomically; returns the path."""
    path = Path(path)
    pairs = unique_pairs(pairs)
    for a, b in pairs:
        if a == b:
            raise ValueError(f"pair of image {a!r} with itself")
        if any(c in x for x in (a, b) for c in "\n\r"):
            raise ValueError(f"image name with a line break cannot be written to a pairs file: {a!r} {b!r}")
    spaced = next((x for p in pairs for x in p if any(c.isspace() for c in x)), None)
    if spaced is not None:
        logger.warning(
            "pairs file %s: image name %r contains whitespace; sem-sfm reads it back, "
            "but COLMAP's own pairs-file reader splits names at spaces", path, spaced,
        )
    atomic_write_text(path, "".join(f"{a} {b}\n" for a, b in pairs))
    return path


def _mode_exhaustive(names, conf, image_path, pairs_path):
    return pairs_exhaustive(names)


def _mode_sequential(names, conf, image_path, pairs_path):
    return pairs_sequential(names, overlap=conf.overlap, loop_closure_every=conf.loop_closure_every)


def _mode_file(names, conf, image_path, pairs_path):
    if pairs_path is None:
        raise SemSfmError("pairs mode 'file' needs an input pairs file (--pairs_path)")
    return read_pairs(pairs_path, names)


register_pairs_mode("exhaustive", _mode_exhaustive)
register_pairs_mode("sequential", _mode_sequential)
register_pairs_mode("file", _mode_file)


def config_path_for(output_path: str | Path) -> Path:
    """Where :func:`main` records the configuration of a pairs file: ``<output>.config.json``."""
    output_path = Path(output_path)
    return output_path.with_name(output_path.name + ".config.json")


def _names_digest(names: Sequence[str]) -> str:
    return hashlib.sha1("\n".join(names).encode()).hexdigest()[:16]


def _input_digest(path: Path) -> str | None:
    """Hash of a mode's input: a pairs file's bytes, or the files of a folder (a COLMAP model), by name."""
    if path.is_file():
        return hashlib.sha1(path.read_bytes()).hexdigest()[:16]
    if path.is_dir():
        h = hashlib.sha1()
        for f in sorted(q for q in path.iterdir() if q.is_file()):
            h.update(f.name.encode() + b"\0" + f.read_bytes())
        return h.hexdigest()[:16]
    return None


def main(
    conf: PairsConfig | None,
    image_path: str | Path,
    output_path: str | Path,
    pairs_path: str | Path | None = None,
    overwrite: bool = False,
    image_list: Sequence[str] | None = None,
    mask_path: str | Path | None = None,
    mode_options: Any = None,
) -> Path:
    """Write the pairs of the images in ``image_path`` to ``output_path``; returns the path.

    ``pairs_path``: the mode's input (``file``: a pairs file; ``covisibility``: a COLMAP model folder).
    ``mask_path``: COLMAP-style masks (``MASK_PATH/<image name>.png``, zero = ignore), given to a
    mode that takes them (``retrieval``: masked pixels are not pooled); other modes ignore them.
    ``mode_options``: the mode's own settings (a frozen dataclass, e.g. :class:`sem_sfm.retrieval.RetrievalConfig`),
    given to a mode function that takes ``options``; recorded (:attr:`PairsModeCli.record` of them).

    ``image_list`` restricts the images (default: all of :func:`list_images`). If the output
    exists and was made by the same config from the same images and input (file or model), it is
    reused; if it differs it is replaced only with ``overwrite=True``, else :class:`SemSfmError`.
    """
    conf = conf or PairsConfig()
    if conf.mode not in _MODES:
        raise SemSfmError(f"unknown pairs mode {conf.mode!r} (known: {', '.join(pairs_modes())})")
    if conf.overlap < 1:
        raise SemSfmError(f"pairs: overlap must be at least 1, got {conf.overlap}")
    if conf.loop_closure_every < 0:
        raise SemSfmError(f"pairs: loop_closure_every must be >= 0, got {conf.loop_closure_every}")
    if conf.num_neighbours < 1 or conf.num_covisible < 1:
        raise SemSfmError(f"pairs: num_neighbours and num_covisible must be at least 1, got {conf.num_neighbours}, "
                          f"{conf.num_covisible}")
    image_path, output_path = Path(image_path), Path(output_path)
    names = list_images(image_path)
    if image_list is not None:
        missing = sorted(set(image_list) - set(names))
        if missing:
            raise SemSfmError(f"image(s) not found in {image_path}: {', '.join(missing[:5])}")
        names = sorted(set(image_list))
    pairs_path = Path(pairs_path) if pairs_path is not None else None
    record = {
        "image_path": str(image_path),
        "num_images": len(names),
        "images_sha1": _names_digest(names),
        "pairs_path": str(pairs_path) if pairs_path else None,
        "pairs_sha1": _input_digest(pairs_path) if pairs_path is not None else None,
    }
    fn = _MODES[conf.mode]
    import inspect

    takes = inspect.signature(fn).parameters
    extra: dict[str, Any] = {}
    if mask_path is not None:
        if "mask_path" in takes:
            from .images import mask_identity

            extra["mask_path"] = mask_path
            record["masks"] = mask_identity(mask_path, names)
        else:
            logger.info("pairs: masks do not change %s pairs (--mask_path ignored)", conf.mode)
    if mode_options is not None:
        if "options" not in takes:
            raise SemSfmError(f"pairs mode {conf.mode!r} takes no options of its own")
        extra["options"] = mode_options
        cli = _CLIS.get(conf.mode)
        record["mode_options"] = (cli.record if cli is not None and cli.record else to_dict)(mode_options)
    if "output_path" in takes:
        extra["output_path"] = output_path
    cpath = config_path_for(output_path)
    if output_path.exists():
        if not overwrite:
            try:
                old = json.loads(cpath.read_text())
                same = old.get("config") == to_dict(conf) and all(
                    old.get(k) == record.get(k) for k in ("images_sha1", "pairs_sha1", "masks", "mode_options")
                )
            except (OSError, ValueError):
                same = False
            if same:
                logger.info("pairs: %s is up to date (%d pairs)", output_path, old.get("num_pairs", -1))
                return output_path
            raise SemSfmError(
                f"output {output_path} exists and was not made with this configuration; "
                "pass --overwrite to replace it"
            )
    pairs = unique_pairs(fn(names, conf, image_path, pairs_path, **extra))
    write_pairs(output_path, pairs)
    write_config_json(cpath, conf, num_pairs=len(pairs), **record)
    logger.info("pairs: wrote %d %s pairs of %d images to %s", len(pairs), conf.mode, len(names), output_path)
    return output_path


#: flags of `sem-sfm pairs` that only one mode reads (a warning when given with another)
_MODE_FLAGS = {"overlap": "sequential", "loop_closure_every": "sequential", "num_neighbours": "retrieval",
               "num_covisible": "covisibility", "reference_model": "covisibility"}


def _cli(args: argparse.Namespace) -> int:
    output_path = Path(args.output_path)
    if output_path.exists() and not args.overwrite:
        raise SemSfmError(f"output {output_path} exists; pass --overwrite to replace it")
    base = PRESETS.get_conf(args.preset)
    keys = ("mode", "overlap", "loop_closure_every", "num_neighbours", "num_covisible")
    overrides = {k: getattr(args, k) for k in keys if getattr(args, k, None) is not None}
    source = args.pairs_path
    if args.reference_model is not None:
        if args.pairs_path is not None:
            raise SemSfmError("pairs: give the mode's input once: --reference_model MODEL (covisibility) or "
                              "--pairs_path")
        source = args.reference_model
        overrides.setdefault("mode", "covisibility")
    elif args.pairs_path is not None and "mode" not in overrides and base.mode in ("exhaustive", "sequential"):
        overrides["mode"] = "file"
    conf = from_dict(PairsConfig, {**to_dict(base), **overrides})
    legacy = {"retrieval": "num_neighbours", "covisibility": "num_covisible"}.get(conf.mode)
    if legacy and args.overlap is not None and getattr(args, legacy) is None:
        # the form before these modes had fields of their own: --overlap N as their count
        logger.warning("pairs: --overlap as the count of mode %s is deprecated; use --%s", conf.mode, legacy)
        conf = from_dict(PairsConfig, {**to_dict(conf), legacy: args.overlap, "overlap": base.overlap})
    for flag, mode in _MODE_FLAGS.items():
        if flag == "overlap" and legacy and getattr(args, legacy) is None:
            continue
        if getattr(args, flag, None) is not None and conf.mode != mode:
            logger.warning("pairs: --%s is for mode %s; mode %s ignores it", flag, mode, conf.mode)
    cli = _CLIS.get(conf.mode)
    mode_options = cli.options(args) if cli is not None else None
    main(conf, args.image_path, output_path, pairs_path=source, overwrite=args.overwrite,
         mask_path=getattr(args, "mask_path", None), mode_options=mode_options)
    return 0


def add_cli(subparsers) -> None:
    """``sem-sfm pairs``: every mode registered so far (``sem_sfm.cli`` imports all stage modules first), each with
    the flags of its :class:`PairsModeCli`."""
    modes = pairs_modes()
    p = subparsers.add_parser(
        "pairs",
        help=f"list the image pairs to match ({', '.join(modes)})",
        description="Write a pairs file 'name0 name1' per line for the images of a folder.",
    )
    p.add_argument("--image_path", required=True, help="image folder")
    p.add_argument("--output_path", required=True, help="pairs file to write, e.g. pairs.txt")
    p.add_argument("--preset", default="exhaustive", choices=sorted(PRESETS), help="base configuration")
    p.add_argument("--mode", default=None, choices=modes,
                   help=f"pairing mode ({' | '.join(modes)}); default: the preset's (file with --pairs_path, "
                   "covisibility with --reference_model)")
    p.add_argument("--overlap", type=int, default=None, help="sequential: neighbours after each image (default 10)")
    p.add_argument(
        "--loop_closure_every", type=int, default=None, help="sequential: pair every N-th image with each other (0 = off)"
    )
    p.add_argument("--num_neighbours", type=int, default=None,
                   help="retrieval: pairs per image, its K most similar images by SEM-backbone global descriptor "
                   f"(default {PairsConfig.num_neighbours})")
    p.add_argument("--reference_model", default=None,
                   help="covisibility: the COLMAP model (folder of cameras/images/points3D) whose shared 3D points "
                   "pair the images (implies --mode covisibility)")
    p.add_argument("--num_covisible", type=int, default=None,
                   help="covisibility: pairs per image, its N most co-visible images "
                   f"(default {PairsConfig.num_covisible})")
    p.add_argument("--pairs_path", default=None, help="the mode's input: a pairs file (mode 'file'), or the model "
                   "folder (mode 'covisibility', as --reference_model)")
    p.add_argument("--mask_path", default=None,
                   help="mode retrieval: masks as COLMAP (MASK_PATH/<image name>.png, zero = ignore); masked "
                   "pixels are left out of the global descriptors")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    for name in modes:
        if name in _CLIS:
            _CLIS[name].add_arguments(p.add_argument_group(f"mode {name}"))
    p.set_defaults(func=_cli)

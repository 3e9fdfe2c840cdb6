"""Regenerate the rendered sample scenes from their seeds.

    python pipelines/make_sample_scenes.py --overwrite           # all scenes into sample_scenes/
    python pipelines/make_sample_scenes.py --scenes demo --output_path /tmp/scenes
    python pipelines/make_sample_scenes.py --check               # regenerate into a temp dir and compare
    python pipelines/make_sample_scenes.py --scenes demo --output_path /tmp/pp --size 1920x1440 --pp_offset 0.01 -0.008

The last makes a variant for measurement (not a sample scene): larger, and with the principal point off the
image centre by those fractions of the width and height, as real cameras have it (sem-sfm and COLMAP keep it
at the centre; the fountain's is 0.5 / 0.8 % off). Variants need an ``--output_path`` of their own.

Each scene folder gets ``images/``, ``gt/colmap_text/``, ``gt/depth/`` and ``gt/scene.json``; the
hand-written ``README.md`` beside them is left alone; an existing scene is replaced only with
``--overwrite``. ``--check`` exits non-zero if any file differs: geometry files byte for byte,
PNGs by their decoded pixels within the tolerances of :func:`sem_sfm.scenes.gt.scene_file_difference`
(PNG bytes depend on the libpng / zlib that OpenCV bundles).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from sem_sfm.scenes.gt import scene_file_difference  # noqa: E402
from sem_sfm.scenes.library import SCENES, write_scene  # noqa: E402

GENERATED = ("images", "gt")


def generated_files(root: Path) -> list[str]:
    """Relative paths of the generated files of a scene folder."""
    return sorted(p.relative_to(root).as_posix() for sub in GENERATED for p in (root / sub).rglob("*") if p.is_file())


def regenerate(name: str, target: Path, n_views: int | None = None, **variant) -> Path:
    """Write scene ``name`` into ``target`` (its generated parts replaced, README kept); ``variant``: ``size``,
    ``pp_offset`` of :func:`write_scene`."""
    import shutil

    target.mkdir(parents=True, exist_ok=True)
    for sub in GENERATED:
        if (target / sub).exists():
            shutil.rmtree(target / sub)
    kwargs = {} if n_views is None else {"n_views": n_views}
    return write_scene(name, target, overwrite=True, **kwargs, **variant)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES))
    ap.add_argument("--output_path", default=str(REPO / "sample_scenes"), help="folder holding one folder per scene")
    ap.add_argument("--check", action="store_true", help="regenerate into a temporary folder and compare with output_path")
    ap.add_argument("--overwrite", action="store_true", help="replace scenes that already exist in output_path")
    ap.add_argument("--size", help="a variant: WIDTHxHEIGHT instead of 640x480")
    ap.add_argument("--pp_offset", type=float, nargs=2, metavar=("X", "Y"),
                    help="a variant: the principal point off the centre by these fractions of the width and height")
    args = ap.parse_args(argv)
    out = Path(args.output_path)
    variant = {}
    if args.size:
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
        except ValueError:
            ap.error(f"--size must be WIDTHxHEIGHT, got {args.size!r}")
        variant["size"] = (w, h)
    if args.pp_offset:
        variant["pp_offset"] = tuple(args.pp_offset)
    if variant and (args.check or out.resolve() == (REPO / "sample_scenes").resolve()):
        ap.error("--size / --pp_offset make a variant for measurement: give it an --output_path of its own (no --check)")
    if not args.check:
        existing = [n for n in args.scenes if any((out / n / sub).exists() for sub in GENERATED)]
        if existing and not args.overwrite:
            print(f"error: {', '.join(str(out / n) for n in existing)} already holds a scene: pass --overwrite "
                  "to replace it", file=sys.stderr)
            return 2
        for name in args.scenes:
            path = regenerate(name, out / name, **variant)
            size = sum(p.stat().st_size for p in path.rglob("*") if p.is_file())
            print(f"{name}: {path} ({size / 1e6:.2f} MB)")
        return 0
    bad = 0
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.scenes:
            fresh_root, shipped_root = regenerate(name, Path(tmp) / name), out / name
            files = sorted(set(generated_files(fresh_root)) | set(generated_files(shipped_root)))
            diff = [f"{k} ({why})" for k in files
                    if (why := scene_file_difference(fresh_root / k, shipped_root / k)) is not None]
            print(f"{name}: {len(files)} files, {'identical' if not diff else f'{len(diff)} differ: ' + ', '.join(diff[:5])}")
            bad += bool(diff)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

"""Fetch the training photographs (Debian desktop-background packages) into a folder, with a manifest.

    python pipelines/fetch_photos.py --output_path outputs/photos

Needs Debian's ``apt-get`` and ``dpkg-deb`` (no root: ``apt-get download`` only downloads). The packages,
versions, files, authors and licences are in ``sem_sfm/training/photos.py``; the folder's ``photos.json``
records what was fetched. Training data only: nothing fetched is committed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sem_sfm.errors import SemSfmError  # noqa: E402
from sem_sfm.training.photos import fetch_photos  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--output_path", default="outputs/photos")
    ap.add_argument("--max_side", type=int, default=1600, help="longer side of the stored photos, pixels")
    ap.add_argument("--any_version", action="store_true",
                    help="take the versions the machine's apt sources hold (default: exactly the recorded ones)")
    args = ap.parse_args(argv)
    try:
        manifest = fetch_photos(args.output_path, args.max_side, exact_versions=not args.any_version)
    except SemSfmError as e:
        print(f"fetch_photos: {e}", file=sys.stderr)
        return 1
    photos = json.loads(manifest.read_text())["photos"]
    pk = sorted({(p["package"], p["version"], p["licence"]) for p in photos})
    print(f"{len(photos)} photos in {manifest.parent}:")
    for name, version, licence in pk:
        print(f"  {name} {version} ({licence}): {sum(p['package'] == name for p in photos)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Photographs for training, from Debian packages (desktop backgrounds), fetched at training time.

Nothing here is committed: :func:`fetch_photos` downloads the packages named in :data:`PHOTO_SOURCES` with
``apt-get download`` (no root needed), unpacks them with ``dpkg-deb -x``, and writes the chosen photographs,
resized to at most ``max_side`` pixels, into one folder with a ``photos.json`` manifest (package, version,
file, author, licence, sha1 of each). The choice is by hand: only photographs of real scenes, not the
packages' drawings or gradients. Licences are those of each package's ``debian/copyright`` (mate, lomiri)
or of the wallpaper's own ``metadata.json`` (plasma).

These photos are training data only (homographic pairs and textures of rendered scenes); real multi-view data
sets with ground truth (``../shared/data``) are kept for measurement.

``python pipelines/fetch_photos.py --output_path outputs/photos`` is the command.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from ..errors import SemSfmError


@dataclass(frozen=True)
class PhotoSource:
    package: str  # Debian package name
    version: str  # the version measured with (bookworm); apt-get download asks for exactly this one
    licence: str
    files: tuple[tuple[str, str], ...]  # (path inside the package, author)


_PLASMA = "usr/share/wallpapers/{}/contents/images/{}"
_MATE = "usr/share/backgrounds/mate/nature/{}"
_LOMIRI = "usr/share/backgrounds/{}"

#: The photographs, by package. Licences as the packages state them.
PHOTO_SOURCES: tuple[PhotoSource, ...] = (
    PhotoSource("mate-backgrounds", "1.26.0-1", "GPL-2+", tuple((_MATE.format(f), a) for f, a in (
        ("Aqua.jpg", "Charles Barbin"), ("Blinds.jpg", "Lennart Poettering"), ("Dune.jpg", "Marco Cogoni"),
        ("FreshFlower.jpg", "Jens Ansorg"), ("Garden.jpg", "Charles Barbin"), ("GreenMeadow.jpg", "Timothy Schellhase"),
        ("LadyBird.jpg", "Charles Barbin"), ("RainDrops.jpg", "blackcombwhistler07"), ("Storm.jpg", "Sergey Nazarov"),
        ("TwoWings.jpg", "Charles Barbin"), ("Wood.jpg", "Jean-Francois Fortin Tam"), ("YellowFlower.jpg", "Charles Barbin"),
    ))),
    PhotoSource("plasma-workspace-wallpapers", "4:5.27.5-2", "LGPL-3 (Volna: CC-BY-SA-4.0)", tuple(
        (_PLASMA.format(w, f), a) for w, f, a in (
            ("BytheWater", "2560x1600.jpg", "Maciej Wiklo"), ("ColdRipple", "2560x1600.jpg", "Risto Saukonpaa"),
            ("ColorfulCups", "2560x1600.jpg", "Dmitri Popov"), ("EveningGlow", "2560x1600.jpg", "Ian Hex"),
            ("FallenLeaf", "2560x1600.jpg", "Martin Klapetek"), ("Grey", "2560x1600.jpg", "Sigi Sagi"),
            ("Kite", "2560x1600.jpg", "Risto Saukonpaa"), ("OneStandsOut", "2560x1600.jpg", "Risto Saukonpaa"),
            ("Path", "2560x1600.jpg", "Risto Saukonpaa"), ("Volna", "5120x2880.jpg", "Nikita Babin"),
            ("summer_1am", "2560x1600.jpg", "Risto Saukonpaa"),
        ))),
    PhotoSource("lomiri-wallpapers-16.04", "20.04.0-2", "CC-BY-4.0 / CC-BY-SA-4.0 (per file, debian/copyright)", tuple(
        (_LOMIRI.format(f), f.rsplit("_by_", 1)[1].rsplit(".", 1)[0].replace("_", " ")) for f in (
            "Bridge_by_Sander_Klootwijk.jpg", "Dragonfly_by_Bolly.jpg", "Picture_0B_by_freespace.jpg",
            "Picture_1A_by_freespace.jpg", "Wine_by_Jakkub_Mede.jpg", "aitzgorri_by_Aitzol_Berasategi.jpg",
            "free_by_Peter_Nerlich.jpg", "friends_by_Aitzol_Berasategi.jpg", "greentock_by_Peter_Nerlich.jpg",
            "life_by_Aitzol_Berasategi.jpg", "picosdeeuropa_by_Aitzol_Berasategi.jpg",
            "seeding_by_Clements_Engelhardt.jpg", "sunset_by_Aitzol_Berasategi.jpg",
        ))),
    PhotoSource("lomiri-wallpapers-20.04", "20.04.0-2", "CC-BY-SA-3.0", tuple(
        (_LOMIRI.format(f), a) for f, a in (
            ("Kleiber_by_Lukas_Baubkus.jpg", "Lukas Baubkus"), ("Infinite-Sea_by_Aury88.jpg", "Aury88"),
        ))),
)


def _run(cmd: list[str], cwd: Path) -> None:
    try:
        subprocess.run(cmd, cwd=cwd, check=True, capture_output=True, text=True)
    except FileNotFoundError as e:
        raise SemSfmError(f"{cmd[0]} not found: fetching the training photos needs Debian's apt-get and dpkg-deb") from e
    except subprocess.CalledProcessError as e:
        raise SemSfmError(f"{' '.join(cmd)} failed: {(e.stderr or e.stdout).strip()[-400:]}") from e


def fetch_photos(output_path: str | Path, max_side: int = 1600, sources=PHOTO_SOURCES, exact_versions: bool = True,
                 quality: int = 95) -> Path:
    """Download, unpack and copy the training photographs into ``output_path``; returns its ``photos.json``.

    Resumable: a folder whose manifest lists every photo of ``sources`` is left as it is. Each photo is resized
    (area interpolation) so its longer side is at most ``max_side`` and stored as JPEG at ``quality``.
    ``exact_versions=False`` takes whatever version the machine's apt sources hold (recorded in the manifest).
    """
    import cv2

    out = Path(output_path)
    manifest = out / "photos.json"
    want = [(src.package, f) for src in sources for f, _ in src.files]
    if manifest.exists():
        have = json.loads(manifest.read_text())
        if sorted((p["package"], p["source_file"]) for p in have["photos"]) == sorted(want):
            return manifest
    out.mkdir(parents=True, exist_ok=True)
    photos = []
    with tempfile.TemporaryDirectory(prefix="sem_sfm_photos_") as tmp:
        tmp = Path(tmp)
        for src in sources:
            spec = f"{src.package}={src.version}" if exact_versions else src.package
            _run(["apt-get", "download", spec], tmp)
            debs = sorted(tmp.glob(f"{src.package}_*.deb"))
            if not debs:
                raise SemSfmError(f"apt-get download {spec} left no .deb in {tmp}")
            root = tmp / src.package
            _run(["dpkg-deb", "-x", str(debs[-1]), str(root)], tmp)
            version = debs[-1].name.split("_")[1].replace("%3a", ":")
            for rel, author in src.files:
                f = root / rel
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    raise SemSfmError(f"{src.package} {version}: {rel} missing or unreadable")
                h, w = img.shape[:2]
                s = min(1.0, max_side / max(h, w))
                if s < 1.0:
                    img = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
                # the path below usr/share/<folder>/, so that a package's files never share a name (plasma's
                # wallpapers are all called WxH.jpg in their own folders)
                name = f"{src.package}__{'_'.join(Path(rel).with_suffix('').parts[3:])}.jpg"
                if any(ph["file"] == name for ph in photos):
                    raise SemSfmError(f"{src.package}: two photos would be stored as {name}")
                dst = out / name
                cv2.imwrite(str(dst), img, [cv2.IMWRITE_JPEG_QUALITY, quality])
                photos.append({"file": name, "package": src.package, "version": version, "licence": src.licence,
                               "author": author, "source_file": rel, "source_size": [w, h],
                               "sha1": hashlib.sha1(dst.read_bytes()).hexdigest()})
            shutil.rmtree(root, ignore_errors=True)
            for d in debs:
                d.unlink()
    tmp_manifest = manifest.with_suffix(".json.tmp")
    tmp_manifest.write_text(json.dumps({"max_side": max_side, "quality": quality, "photos": photos}, indent=1))
    tmp_manifest.replace(manifest)
    return manifest

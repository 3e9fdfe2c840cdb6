"""Image folders: listing, names, reading, and the rules for messy input.

Image names are the relative POSIX paths inside the image folder (``sub/dir/img.jpg``);
they are the only key shared across stages (pairs files, h5 caches, COLMAP databases).

:func:`list_images` (what every stage uses) lists the usable images; :func:`scan_images` also
says what was skipped and why. The rules (``docs/reliability.md`` has the full table):

* selected by extension (:data:`IMAGE_EXTENSIONS`, any case); hidden files and folders
  (``.name``) and other extensions are ignored silently;
* nested folders are walked; names are relative POSIX paths; spaces and non-ASCII characters
  are fine; a name with a control character (newline, tab, ...) or that is not valid UTF-8 is
  skipped (it cannot be written to a pairs file or a COLMAP database);
* symbolic links to files are followed (the name is the link's); symbolic links to folders are
  followed unless they lead back into a folder already walked (loops); a broken link is skipped;
* a file is skipped, with a one-line warning naming it, when it is empty (0 bytes), is not an
  image (its first bytes are no known image format), is truncated or corrupt (JPEG without its
  end marker, PNG without ``IEND``, and the decoder fails), is smaller than
  :data:`MIN_IMAGE_SIDE` pixels on a side (an icon, not a photo), has more than
  :data:`MAX_IMAGE_PIXELS` pixels, or has exactly the same bytes as an image earlier in name
  order (a duplicate; the first is kept);
* tiny images (a side below :data:`TINY_IMAGE_SIDE`, at least :data:`MIN_IMAGE_SIDE`) are kept:
  SEM pads them and SIFT reads them, they simply give few matches (listed in ``tiny``);
* 16-bit images are scaled to 8 bit, alpha channels dropped, grayscale images used as they are;
  large images (e.g. > 8000 px) are kept: matching resizes them (``resize_max``) and SIFT too
  (``max_image_size``);
* coordinates always refer to the pixels AS STORED in the file, the frame COLMAP uses (it
  ignores the EXIF orientation tag): :func:`read_image` ignores the tag, so keypoints, COLMAP's
  cameras, models and figures share one pixel grid. (Matching feeds SEM the EXIF-upright image
  and maps its matches back to the stored frame: ``MatchConfig.exif_upright`` in
  :mod:`sem_sfm.match`.) Rotated photos are listed in :attr:`ImageScan.exif_rotated`.

If nothing usable is left, :func:`list_images` raises :class:`SemSfmError` listing what was
skipped.
"""

from __future__ import annotations

import hashlib
import logging
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import SemSfmError

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")
MIN_IMAGE_SIDE = 16  # pixels: images with a shorter side are skipped (two of SEM's 8-px coarse cells)
TINY_IMAGE_SIDE = 64  # pixels: images with a shorter side are kept but reported as tiny (few matches)
MAX_IMAGE_PIXELS = 1 << 30  # larger images are skipped (OpenCV's own decoding limit)
LARGE_IMAGE_SIDE = 8000  # pixels: reported as large (resized for matching), not skipped


@dataclass
class ImageScan:
    """What :func:`scan_images` found in an image folder."""

    names: list[str] = field(default_factory=list)  # usable images, sorted relative POSIX names
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (name, reason), name order
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)  # name -> (width, height) as stored
    exif_rotated: list[str] = field(default_factory=list)  # EXIF orientation != 1 (ignored, see module doc)
    large: list[str] = field(default_factory=list)  # longest side > LARGE_IMAGE_SIDE (resized for matching)
    tiny: list[str] = field(default_factory=list)  # a side < TINY_IMAGE_SIDE (kept; few matches)

    def summary(self) -> dict:
        """JSON-ready summary: counts, the skipped files with reasons, the notes."""
        return {
            "num_images": len(self.names),
            "num_skipped": len(self.skipped),
            "skipped": [{"name": n, "reason": r} for n, r in self.skipped],
            "exif_rotated": list(self.exif_rotated),
            "large": list(self.large),
            "tiny": list(self.tiny),
        }


# (real path, size, mtime_ns) -> (reason or None, (w, h) or None, exif orientation)
_PROBE_CACHE: dict[tuple, tuple] = {}
_WARNED: set[tuple[str, str]] = set()


def _candidates(root: Path, recursive: bool) -> tuple[list[str], list[tuple[str, str]]]:
    """Relative names of files with an image extension, and (name, reason) of broken entries."""
    names: list[str] = []
    bad: list[tuple[str, str]] = []
    seen_dirs: set[str] = set()

    def walk(folder: Path, rel: tuple[str, ...]):
        try:
            real = os.path.realpath(folder)
        except OSError:
            return
        if real in seen_dirs:
            bad.append(("/".join(rel) or ".", "symbolic link loop (folder already listed): not followed"))
            return
        seen_dirs.add(real)
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as e:
            bad.append(("/".join(rel) or ".", f"cannot list folder ({e.strerror})"))
            return
        for e in entries:
            if e.name.startswith("."):
                continue
            r = rel + (e.name,)
            try:
                is_dir = e.is_dir(follow_symlinks=True)
                is_file = e.is_file(follow_symlinks=True)
            except OSError:
                is_dir = is_file = False
            if is_dir:
                if recursive:
                    walk(Path(e.path), r)
                continue
            if os.path.splitext(e.name)[1].lower() not in IMAGE_EXTENSIONS:
                continue
            if not is_file:
                if e.is_symlink():
                    bad.append(("/".join(r), "broken symbolic link"))
                else:
                    bad.append(("/".join(r), "not a regular file"))
                continue
            names.append("/".join(r))

    walk(root, ())
    return names, bad


def _name_problem(name: str) -> str | None:
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        return "name is not valid UTF-8 (cannot be stored in a COLMAP database)"
    if any(ord(c) < 32 or ord(c) == 127 for c in name):
        return "name holds a control character (newline, tab, ...), which pairs files cannot hold"
    return None


def _jpeg_info(data: bytes) -> tuple[tuple[int, int] | None, int]:
    """((width, height) from the SOF segment, EXIF orientation (1 if none)) of JPEG bytes."""
    i, n = 2, len(data)
    size, orientation = None, 1
    while i + 4 <= n:
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker == 0xFF:
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan: no more headers
            break
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        seg = data[i + 4 : i + 2 + length]
        if marker == 0xE1 and seg[:6] == b"Exif\x00\x00":
            orientation = _exif_orientation(seg[6:])
        elif 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and len(seg) >= 5:
            h, w = struct.unpack(">HH", seg[1:5])
            size = (int(w), int(h))
        i += 2 + length
    return size, orientation


def _exif_orientation(tiff: bytes) -> int:
    try:
        endian = {b"II": "<", b"MM": ">"}[tiff[:2]]
        (ifd,) = struct.unpack(endian + "I", tiff[4:8])
        (count,) = struct.unpack(endian + "H", tiff[ifd : ifd + 2])
        for k in range(count):
            off = ifd + 2 + 12 * k
            tag, typ = struct.unpack(endian + "HH", tiff[off : off + 4])
            if tag == 0x0112:
                (value,) = struct.unpack(endian + "H", tiff[off + 8 : off + 10])
                return int(value)
    except (KeyError, struct.error, IndexError):
        pass
    return 1


def _probe_bytes(path: Path) -> tuple[str | None, tuple[int, int] | None, int]:
    """(reason to skip or None, (width, height), EXIF orientation) of one file, mostly from its header."""
    try:
        size = path.stat().st_size
    except OSError as e:
        return f"cannot read file ({e.strerror})", None, 1
    if size == 0:
        return "empty file (0 bytes)", None, 1
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
            if size > len(head):
                f.seek(max(0, size - 4096))
                tail = f.read()
            else:
                tail = head[-4096:]
    except OSError as e:
        return f"cannot read file ({e.strerror})", None, 1
    dims, orientation, complete = None, 1, True
    if head[:3] == b"\xff\xd8\xff":
        dims, orientation = _jpeg_info(head)
        complete = b"\xff\xd9" in tail
    elif head[:8] == b"\x89PNG\r\n\x1a\n":
        if len(head) >= 24 and head[12:16] == b"IHDR":
            w, h = struct.unpack(">II", head[16:24])
            dims = (int(w), int(h))
        complete = b"IEND" in tail[-64:]
    elif not (head[:2] == b"BM" or head[:4] in (b"II*\x00", b"MM\x00*")
              or (head[:4] == b"RIFF" and head[8:12] == b"WEBP")
              or (len(head) >= 2 and head[:1] == b"P" and head[1:2] in b"123456")):
        return "not an image (unrecognised file content)", None, 1
    if dims is not None and dims[0] * dims[1] > MAX_IMAGE_PIXELS:
        return f"too large to decode ({dims[0]}x{dims[1]} pixels > {MAX_IMAGE_PIXELS})", dims, orientation
    if dims is None or not complete:
        # other formats, or a missing end marker: only a full decode can tell
        try:
            img = read_image(path, grayscale=True)
        except SemSfmError:
            return ("truncated or corrupt (cannot be decoded)" if not complete
                    else "corrupt (cannot be decoded)"), dims, orientation
        dims = (int(img.shape[1]), int(img.shape[0]))
    if min(dims) < MIN_IMAGE_SIDE:
        return f"too small ({dims[0]}x{dims[1]}; at least {MIN_IMAGE_SIDE} px per side)", dims, orientation
    return None, dims, orientation


def _probe(path: Path) -> tuple[str | None, tuple[int, int] | None, int]:
    try:
        st = path.stat()
        key = (os.path.realpath(path), st.st_size, st.st_mtime_ns)
    except OSError:
        key = None
    if key is not None and key in _PROBE_CACHE:
        return _PROBE_CACHE[key]
    res = _probe_bytes(path)
    if key is not None:
        _PROBE_CACHE[key] = res
    return res


_DIGEST_CACHE: dict[tuple, str] = {}


def _digest(path: Path) -> str:
    st = path.stat()
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns)
    if key not in _DIGEST_CACHE:
        _DIGEST_CACHE[key] = _digest_bytes(path)
    return _DIGEST_CACHE[key]


def _digest_bytes(path: Path) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def scan_images(image_path: str | Path, recursive: bool = True, check: bool = True) -> ImageScan:
    """Find the usable images under ``image_path`` and what is skipped (see the module doc).

    With ``check=False`` only names are checked (no file is opened). Raises
    :class:`SemSfmError` if the folder is missing or not a folder; an empty result is returned
    as is (see :func:`list_images`).
    """
    root = Path(image_path)
    if not root.exists():
        raise SemSfmError(f"image folder {root} does not exist")
    if not root.is_dir():
        raise SemSfmError(f"image path {root} is not a folder")
    cands, bad = _candidates(root, recursive)
    scan = ImageScan()
    skipped = dict(bad)
    ok: list[str] = []
    for name in cands:
        reason = _name_problem(name)
        if reason is None and check:
            reason, dims, orientation = _probe(root / name)
            if reason is None:
                scan.sizes[name] = dims
                if orientation != 1:
                    scan.exif_rotated.append(name)
                if max(dims) > LARGE_IMAGE_SIDE:
                    scan.large.append(name)
                if min(dims) < TINY_IMAGE_SIDE:
                    scan.tiny.append(name)
        if reason is not None:
            skipped[name] = reason
        else:
            ok.append(name)
    ok.sort()
    if check:  # duplicates: same size first, then same bytes
        by_size: dict[int, list[str]] = {}
        for n in ok:
            by_size.setdefault((root / n).stat().st_size, []).append(n)
        first: dict[str, str] = {}
        dup: set[str] = set()
        for group in by_size.values():
            if len(group) < 2:
                continue
            for n in group:
                d = _digest(root / n)
                if d in first:
                    skipped[n] = f"duplicate: same bytes as {first[d]}"
                    dup.add(n)
                else:
                    first[d] = n
        ok = [n for n in ok if n not in dup]
        for n in dup:
            scan.sizes.pop(n, None)
        scan.exif_rotated = [n for n in scan.exif_rotated if n not in dup]
        scan.large = [n for n in scan.large if n not in dup]
        scan.tiny = [n for n in scan.tiny if n not in dup]
    scan.names = ok
    scan.skipped = sorted(skipped.items())
    for name, reason in scan.skipped:
        key = (str(root.resolve() / name), reason)
        if key not in _WARNED:
            _WARNED.add(key)
            logger.warning("skipping %s: %s", root / name, reason)
    return scan


def list_images(image_path: str | Path, recursive: bool = True, check: bool = True) -> list[str]:
    """Sorted relative POSIX names of the usable images under ``image_path``.

    Unusable files are skipped with a one-line warning each (:func:`scan_images` says which
    and why). Raises :class:`SemSfmError` if the folder is missing, not a folder, or holds no
    usable image.
    """
    scan = scan_images(image_path, recursive=recursive, check=check)
    if not scan.names:
        root = Path(image_path)
        if scan.skipped:
            listed = "; ".join(f"{n}: {r}" for n, r in scan.skipped[:3])
            more = f"; and {len(scan.skipped) - 3} more" if len(scan.skipped) > 3 else ""
            raise SemSfmError(f"image folder {root} holds no usable image ({len(scan.skipped)} skipped: "
                              f"{listed}{more})")
        raise SemSfmError(f"image folder {root} holds no image file ({', '.join(IMAGE_EXTENSIONS)})")
    return scan.names


def skipped_note(image_path: str | Path) -> str:
    """`` (N skipped: a.jpg: reason; ...)`` for messages, or "" when nothing was skipped."""
    skipped = scan_images(image_path).skipped
    if not skipped:
        return ""
    listed = "; ".join(f"{n}: {r}" for n, r in skipped[:3])
    return f" ({len(skipped)} skipped: {listed}{'; ...' if len(skipped) > 3 else ''})"


def read_image(path: str | Path, grayscale: bool = False, apply_orientation: bool = False) -> np.ndarray:
    """Read an image as uint8, ``(H, W, 3)`` RGB or ``(H, W)`` gray, pixels AS STORED.

    The EXIF orientation is ignored (as COLMAP does; see the module doc) unless
    ``apply_orientation`` (then the pixels are the EXIF-upright image). 16-bit images are
    scaled to 8 bit; an alpha channel is dropped. Raises :class:`SemSfmError` naming the file
    if it cannot be decoded.
    """
    import cv2

    path = Path(path)
    try:
        data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    except OSError as e:
        raise SemSfmError(f"cannot read image {path}: {e.strerror or e}") from None
    if data is None or data.size == 0:
        raise SemSfmError(f"cannot read image {path}: file is missing or empty")
    flags = cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR
    if not apply_orientation:
        flags |= cv2.IMREAD_IGNORE_ORIENTATION
    try:
        img = cv2.imdecode(data, flags)
    except cv2.error:
        img = None
    if img is None:
        raise SemSfmError(f"cannot read image {path}: not a decodable image (corrupt, truncated or not an image)")
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    elif img.ndim == 3 and img.shape[2] == 2:  # gray + alpha
        img = img[:, :, 0]
    if grayscale:
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return img
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return img[:, :, ::-1].copy()  # BGR -> RGB


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image as stored (EXIF orientation ignored), from its header if possible."""
    reason, dims, _ = _probe(Path(path))
    if dims is not None:
        return int(dims[0]), int(dims[1])
    img = read_image(path, grayscale=True)
    return int(img.shape[1]), int(img.shape[0])

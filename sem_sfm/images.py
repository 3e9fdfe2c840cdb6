"""Image folders: listing, names, reading, and the rules for messy input.

Image names are the relative POSIX paths inside the image folder (``sub/dir/img.jpg``);
they are the only key shared across stages (pairs files, h5 caches, COLMAP databases).

:func:`scan_images` finds the usable images and says what was skipped and why (:func:`list_images`:
just the names). ``sem-sfm reconstruct`` scans once and hands the :class:`ImageScan` to every stage;
a stage run on its own scans for itself (:func:`scan_for`). The decoding the matchers share
(:func:`decode_gray`, :func:`resized_size`, :func:`resize_gray`, :func:`upright_to_stored`) is at the
end. The rules (``docs/reliability.md`` has the full table):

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


@dataclass(frozen=True)
class ExifCamera:
    """The camera EXIF of a JPEG names (IFD0 Make / Model, Exif IFD FocalLength / FocalLengthIn35mmFilm).

    Any field may be missing (``None``). COLMAP's image reader (camera_mode AUTO) lets images share
    a camera only when make, model and a focal length are all present and agree, and their sizes
    agree: :attr:`key` is that identity, ``None`` when incomplete.
    """

    make: str | None = None
    model: str | None = None
    focal_length: float | None = None  # millimetres (tag 0x920A)
    focal_length_35mm: float | None = None  # 35 mm equivalent, millimetres (tag 0xA405)

    @property
    def key(self) -> tuple[str, str, float] | None:
        focal = self.focal_length_35mm or self.focal_length  # COLMAP prefers the 35 mm equivalent
        if not self.make or not self.model or not focal:
            return None
        return (self.make, self.model, float(focal))

    def as_dict(self) -> dict:
        return {"make": self.make, "model": self.model, "focal_length": self.focal_length,
                "focal_length_35mm": self.focal_length_35mm}


@dataclass
class ImageScan:
    """What :func:`scan_images` found in an image folder."""

    names: list[str] = field(default_factory=list)  # usable images, sorted relative POSIX names
    skipped: list[tuple[str, str]] = field(default_factory=list)  # (name, reason), name order
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)  # name -> (width, height) as stored
    exif_rotated: list[str] = field(default_factory=list)  # EXIF orientation != 1 (ignored, see module doc)
    large: list[str] = field(default_factory=list)  # longest side > LARGE_IMAGE_SIDE (resized for matching)
    tiny: list[str] = field(default_factory=list)  # a side < TINY_IMAGE_SIDE (kept; few matches)
    root: str = ""  # the folder scanned, as given (stages handed a scan check that it is theirs: scan_for)
    exif: dict[str, ExifCamera] = field(default_factory=dict)  # name -> camera EXIF, for images that have any

    def summary(self) -> dict:
        """JSON-ready summary: counts, the skipped files with reasons, the notes."""
        return {
            "num_images": len(self.names),
            "num_skipped": len(self.skipped),
            "skipped": [{"name": n, "reason": r} for n, r in self.skipped],
            "exif_rotated": list(self.exif_rotated),
            "large": list(self.large),
            "tiny": list(self.tiny),
            "num_with_exif_camera": sum(e.key is not None for e in self.exif.values()),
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


def _jpeg_info(data: bytes) -> tuple[tuple[int, int] | None, int, ExifCamera | None]:
    """((width, height) from the SOF segment, EXIF orientation (1 if none), camera EXIF or None) of JPEG bytes."""
    i, n = 2, len(data)
    size, orientation, camera = None, 1, None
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
            orientation, camera = _exif_tags(seg[6:])
        elif 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and len(seg) >= 5:
            h, w = struct.unpack(">HH", seg[1:5])
            size = (int(w), int(h))
        i += 2 + length
    return size, orientation, camera


_TIFF_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 9: 4, 10: 8}


def _ifd_entries(tiff: bytes, endian: str, ifd: int) -> dict[int, object]:
    """``{tag: value}`` of one TIFF IFD: ASCII as str, SHORT/LONG as int, RATIONAL as float (first value)."""
    out: dict[int, object] = {}
    (count,) = struct.unpack(endian + "H", tiff[ifd : ifd + 2])
    for k in range(min(count, 512)):
        off = ifd + 2 + 12 * k
        tag, typ, num = struct.unpack(endian + "HHI", tiff[off : off + 8])
        size = _TIFF_TYPE_SIZES.get(typ, 0) * num
        if size == 0:
            continue
        if size <= 4:
            raw = tiff[off + 8 : off + 8 + size]
        else:
            (ptr,) = struct.unpack(endian + "I", tiff[off + 8 : off + 12])
            raw = tiff[ptr : ptr + size]
        if len(raw) < size:  # points past the bytes read: ignore the tag
            continue
        try:
            if typ == 2:
                out[tag] = raw.split(b"\x00", 1)[0].decode("utf-8", "replace").strip()
            elif typ == 3:
                out[tag] = struct.unpack(endian + "H", raw[:2])[0]
            elif typ in (4, 9):
                out[tag] = struct.unpack(endian + ("I" if typ == 4 else "i"), raw[:4])[0]
            elif typ in (5, 10):
                a, b = struct.unpack(endian + ("II" if typ == 5 else "ii"), raw[:8])
                out[tag] = a / b if b else None
        except struct.error:
            continue
    return out


def _exif_tags(tiff: bytes) -> tuple[int, ExifCamera | None]:
    """(orientation (1 if none), camera EXIF or None) of the TIFF structure of an EXIF APP1 segment."""
    orientation, camera = 1, None
    try:
        endian = {b"II": "<", b"MM": ">"}[tiff[:2]]
        (ifd,) = struct.unpack(endian + "I", tiff[4:8])
        ifd0 = _ifd_entries(tiff, endian, ifd)
        if isinstance(ifd0.get(0x0112), int):
            orientation = int(ifd0[0x0112])
        sub = {}
        if isinstance(ifd0.get(0x8769), int) and 8 <= ifd0[0x8769] < len(tiff):
            sub = _ifd_entries(tiff, endian, int(ifd0[0x8769]))

        def text(v):
            return v if isinstance(v, str) and v else None

        def num(v):
            return float(v) if isinstance(v, (int, float)) and v > 0 else None

        camera = ExifCamera(text(ifd0.get(0x010F)), text(ifd0.get(0x0110)), num(sub.get(0x920A)),
                            num(sub.get(0xA405)))
        if camera == ExifCamera():
            camera = None
    except (KeyError, struct.error, IndexError):
        pass
    return orientation, camera


def _exif_orientation(tiff: bytes) -> int:
    return _exif_tags(tiff)[0]


def exif_camera(path: str | Path) -> ExifCamera | None:
    """The camera EXIF (make, model, focal length) of a JPEG file, ``None`` without any."""
    return _probe(Path(path))[3]


def _probe_bytes(path: Path) -> tuple[str | None, tuple[int, int] | None, int, ExifCamera | None]:
    """(reason to skip or None, (width, height), EXIF orientation, camera EXIF) of one file, mostly from its header."""
    try:
        size = path.stat().st_size
    except OSError as e:
        return f"cannot read file ({e.strerror})", None, 1, None
    if size == 0:
        return "empty file (0 bytes)", None, 1, None
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
            if size > len(head):
                f.seek(max(0, size - 4096))
                tail = f.read()
            else:
                tail = head[-4096:]
    except OSError as e:
        return f"cannot read file ({e.strerror})", None, 1, None
    dims, orientation, complete, camera = None, 1, True, None
    if head[:3] == b"\xff\xd8\xff":
        dims, orientation, camera = _jpeg_info(head)
        complete = b"\xff\xd9" in tail
    elif head[:8] == b"\x89PNG\r\n\x1a\n":
        if len(head) >= 24 and head[12:16] == b"IHDR":
            w, h = struct.unpack(">II", head[16:24])
            dims = (int(w), int(h))
        complete = b"IEND" in tail[-64:]
    elif not (head[:2] == b"BM" or head[:4] in (b"II*\x00", b"MM\x00*")
              or (head[:4] == b"RIFF" and head[8:12] == b"WEBP")
              or (len(head) >= 2 and head[:1] == b"P" and head[1:2] in b"123456")):
        return "not an image (unrecognised file content)", None, 1, None
    if dims is not None and dims[0] * dims[1] > MAX_IMAGE_PIXELS:
        return f"too large to decode ({dims[0]}x{dims[1]} pixels > {MAX_IMAGE_PIXELS})", dims, orientation, camera
    if dims is None or not complete:
        # other formats, or a missing end marker: only a full decode can tell
        try:
            img = read_image(path, grayscale=True)
        except SemSfmError:
            return ("truncated or corrupt (cannot be decoded)" if not complete
                    else "corrupt (cannot be decoded)"), dims, orientation, camera
        dims = (int(img.shape[1]), int(img.shape[0]))
    if min(dims) < MIN_IMAGE_SIDE:
        return f"too small ({dims[0]}x{dims[1]}; at least {MIN_IMAGE_SIDE} px per side)", dims, orientation, camera
    return None, dims, orientation, camera


def _probe(path: Path) -> tuple[str | None, tuple[int, int] | None, int, ExifCamera | None]:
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
    scan = ImageScan(root=str(root))
    skipped = dict(bad)
    ok: list[str] = []
    for name in cands:
        reason = _name_problem(name)
        if reason is None and check:
            reason, dims, orientation, camera = _probe(root / name)
            if reason is None:
                scan.sizes[name] = dims
                if camera is not None:
                    scan.exif[name] = camera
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
            scan.exif.pop(n, None)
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
    return usable_names(scan_images(image_path, recursive=recursive, check=check), image_path)


def scan_for(image_path: str | Path, scan: ImageScan | None = None) -> ImageScan:
    """The scan a stage works from: ``scan`` when the caller made one (``sem-sfm reconstruct`` scans the
    folder once and hands the scan to every stage), else a fresh :func:`scan_images` of ``image_path``
    (a stage run on its own). Raises :class:`SemSfmError` when ``scan`` is of another folder."""
    if scan is None:
        return scan_images(image_path)
    if scan.root and os.path.realpath(scan.root) != os.path.realpath(image_path):
        raise SemSfmError(f"internal error: the image scan of {scan.root} was handed to a stage of {image_path}")
    return scan


def usable_names(scan: ImageScan, image_path: str | Path | None = None) -> list[str]:
    """``scan.names``; raises :class:`SemSfmError` as :func:`list_images` does when there is none."""
    if not scan.names:
        root = Path(image_path if image_path is not None else scan.root)
        if scan.skipped:
            listed = "; ".join(f"{n}: {r}" for n, r in scan.skipped[:3])
            more = f"; and {len(scan.skipped) - 3} more" if len(scan.skipped) > 3 else ""
            raise SemSfmError(f"image folder {root} holds no usable image ({len(scan.skipped)} skipped: "
                              f"{listed}{more})")
        raise SemSfmError(f"image folder {root} holds no image file ({', '.join(IMAGE_EXTENSIONS)})")
    return scan.names


def skipped_note(image_path: str | Path | ImageScan) -> str:
    """`` (N skipped: a.jpg: reason; ...)`` for messages, or "" when nothing was skipped (of a scan, or of a
    fresh scan of a folder)."""
    skipped = (image_path if isinstance(image_path, ImageScan) else scan_images(image_path)).skipped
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
    reason, dims, _, _ = _probe(Path(path))
    if dims is not None:
        return int(dims[0]), int(dims[1])
    img = read_image(path, grayscale=True)
    return int(img.shape[1]), int(img.shape[0])


# ----------------------------------------------------------------------------- decoding for the matchers
# (SEM in sem_sfm.match and sem_sfm.match_pair, the retrieval descriptors of sem_sfm.retrieval)


def decode_gray(path: str | Path, apply_orientation: bool) -> np.ndarray:
    """Gray uint8 pixels ``(H, W)`` of an image, with or without its EXIF orientation applied
    (:func:`read_image`; an undecodable file raises :class:`SemSfmError`)."""
    return np.ascontiguousarray(read_image(path, grayscale=True, apply_orientation=apply_orientation))


def resized_size(width: int, height: int, resize_max: int, upsample: bool = False) -> tuple[int, int]:
    """``(w, h)`` with the longest side ``resize_max`` (aspect kept, at least 1); smaller images keep their size
    unless ``upsample``."""
    if resize_max <= 0 or max(width, height) == resize_max or (max(width, height) < resize_max and not upsample):
        return width, height
    s = resize_max / max(width, height)
    return max(1, int(round(width * s))), max(1, int(round(height * s)))


def resize_gray(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``img`` resized to ``size = (w, h)``: area averaging when shrinking, bilinear when enlarging."""
    import cv2

    h, w = img.shape[:2]
    if (w, h) == tuple(size):
        return img
    interp = cv2.INTER_AREA if size[0] * size[1] < w * h else cv2.INTER_LINEAR
    return cv2.resize(img, tuple(size), interpolation=interp)


_ORIENTATIONS = (  # the 8 EXIF orientations as numpy transforms of the stored (raw) pixel array
    lambda a: a,
    lambda a: a[:, ::-1],
    lambda a: a[::-1, ::-1],
    lambda a: a[::-1, :],
    lambda a: a.T,
    lambda a: np.rot90(a, -1),
    lambda a: a.T[::-1, ::-1],
    lambda a: np.rot90(a, 1),
)


def upright_to_stored(stored: np.ndarray, upright: np.ndarray, what: str = "image") -> np.ndarray:
    """Affine ``A (2,3)`` mapping pixel-centre coordinates of the EXIF-upright image (what SEM
    sees) to those of the image as stored in the file, the frame COLMAP uses for cameras and
    keypoints. The orientation is found by comparing the two decodes (no EXIF parsing needed).
    """
    ident = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    if stored.shape == upright.shape and np.array_equal(stored, upright):
        return ident
    h, w = upright.shape[:2]
    rh, rw = stored.shape[:2]
    ys, xs = np.mgrid[0:rh, 0:rw]
    for f in _ORIENTATIONS[1:]:
        cand = f(stored)
        if cand.shape == upright.shape and np.array_equal(cand, upright):
            gx, gy = f(xs), f(ys)  # stored coordinates of every upright pixel
            p00 = np.array([gx[0, 0], gy[0, 0]], float)
            p10 = np.array([gx[0, 1], gy[0, 1]], float) if w > 1 else p00 + [1, 0]
            p01 = np.array([gx[1, 0], gy[1, 0]], float) if h > 1 else p00 + [0, 1]
            return np.stack([p10 - p00, p01 - p00, p00], axis=1)
    raise SemSfmError(f"match: cannot relate the EXIF-oriented {what} to its stored pixels")


# ----------------------------------------------------------------------------- masks
# COLMAP's convention: the mask of image NAME is MASK_PATH/NAME.png, of the image's size as stored
# (EXIF orientation ignored, like every sem-sfm coordinate); pixels of value zero are ignored. An
# image without a mask file is not masked at all.

MASK_SUFFIX = ".png"


def mask_file(mask_path: str | Path, name: str) -> Path:
    """``MASK_PATH/<image name>.png`` (COLMAP's ``ImageReaderOptions.mask_path`` convention)."""
    return Path(mask_path) / (name + MASK_SUFFIX)


def check_mask_path(mask_path: str | Path | None) -> Path | None:
    """``mask_path`` as a Path; :class:`SemSfmError` if it is given but is not a folder."""
    if mask_path is None:
        return None
    p = Path(mask_path)
    if not p.is_dir():
        raise SemSfmError(f"mask folder {p} does not exist" if not p.exists() else f"mask path {p} is not a folder")
    return p


def read_mask(mask_path: str | Path | None, name: str, size: tuple[int, int]) -> np.ndarray | None:
    """``(H, W)`` bool, True where the pixels of image ``name`` (``size = (W, H)`` as stored) are used.

    ``None`` when ``mask_path`` is None or the image has no mask file (nothing masked). A mask
    file that cannot be decoded, or whose size is not the image's, raises :class:`SemSfmError`
    naming the file. A pixel is ignored when it is zero in every colour channel (alpha dropped).
    """
    import cv2

    if mask_path is None:
        return None
    path = mask_file(mask_path, name)
    if not path.is_file():
        return None
    try:
        data = np.fromfile(str(path), dtype=np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION) if data.size else None
    except (OSError, cv2.error):
        img = None
    if img is None:
        raise SemSfmError(f"mask {path} of image {name} cannot be read (not a decodable image)")
    if img.ndim == 3:
        img = img[:, :, :3] if img.shape[2] >= 3 else img[:, :, :1]
        keep = (img != 0).any(axis=2)
    else:
        keep = img != 0
    w, h = int(size[0]), int(size[1])
    if keep.shape != (h, w):
        raise SemSfmError(f"mask {path} is {keep.shape[1]}x{keep.shape[0]} but image {name} is {w}x{h}; "
                          "a mask must have the size of its image")
    return keep


def mask_identity(mask_path: str | Path | None, names) -> dict | None:
    """What the masks of ``names`` are, for cache keys: ``{"num_masks", "sha1"}`` over the names with a
    mask file and the SHA-1 of each file's bytes; ``None`` when no image has a mask (same as no masks)."""
    if mask_path is None:
        return None
    check_mask_path(mask_path)
    items = []
    for n in sorted(set(names)):
        p = mask_file(mask_path, n)
        if p.is_file():
            items.append(f"{n}\t{_digest(p)}")
    if not items:
        return None
    return {"num_masks": len(items), "sha1": hashlib.sha1("\n".join(items).encode("utf-8")).hexdigest()}


def points_in_mask(mask: np.ndarray | None, points: np.ndarray) -> np.ndarray:
    """``(N,)`` bool: the pixel of each point (pixel-centre coordinates, as stored) is used by ``mask``.

    Points outside the image count as masked out; ``mask=None`` keeps every point."""
    pts = np.asarray(points, np.float64).reshape(-1, 2)
    if mask is None:
        return np.ones(len(pts), bool)
    h, w = mask.shape
    x = np.floor(pts[:, 0] + 0.5)
    y = np.floor(pts[:, 1] + 0.5)
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = np.zeros(len(pts), bool)
    out[inside] = mask[y[inside].astype(np.int64), x[inside].astype(np.int64)]
    return out


class MaskSet:
    """The masks of a run: checked once, read on demand (a few kept in memory)."""

    def __init__(self, mask_path: str | Path | None, image_path: str | Path, scan: ImageScan | None = None,
                 capacity: int = 32):
        self.path = check_mask_path(mask_path)
        self.image_path = Path(image_path)
        self.sizes = dict(scan.sizes) if scan is not None else {}  # (W, H) as stored
        self.capacity = capacity
        self._cache: dict[str, np.ndarray | None] = {}

    def has(self, name: str) -> bool:
        return self.path is not None and mask_file(self.path, name).is_file()

    def check(self, names) -> int:
        """Read every mask of ``names`` (raising for a bad one before any work); returns how many exist."""
        n = 0
        for name in sorted(set(names)):
            if self.get(name) is not None:
                n += 1
        return n

    def get(self, name: str) -> np.ndarray | None:
        if self.path is None:
            return None
        if name in self._cache:
            return self._cache[name]
        size = self.sizes.get(name) or image_size(self.image_path / name)
        m = read_mask(self.path, name, size)
        if len(self._cache) >= self.capacity:
            self._cache.pop(next(iter(self._cache)))
        self._cache[name] = m
        return m


def mask_to_upright(mask: np.ndarray, path: str | Path) -> np.ndarray:
    """``mask`` (in the stored frame of the image at ``path``) in the frame of its EXIF-upright decode
    (what SEM and the retrieval backbone see); the mask itself when the image is not rotated."""
    path = Path(path)
    if _probe(path)[2] == 1:
        return mask
    stored, upright = decode_gray(path, False), decode_gray(path, True)
    for f in _ORIENTATIONS:
        cand = f(stored)
        if cand.shape == upright.shape and np.array_equal(cand, upright):
            return np.ascontiguousarray(f(mask))
    raise SemSfmError(f"cannot relate the EXIF-oriented image {path} to its stored pixels (for its mask)")

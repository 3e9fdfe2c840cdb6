"""Image folders: listing, names, reading.

Image names are the relative POSIX paths inside the image folder (``sub/dir/img.jpg``);
they are the only key shared across stages (pairs files, h5 caches, COLMAP databases).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .errors import SemSfmError

logger = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp", ".tif", ".tiff", ".webp")


def list_images(image_path: str | Path, recursive: bool = True) -> list[str]:
    """Sorted relative POSIX names of the image files under ``image_path``.

    Raises :class:`SemSfmError` if the folder is missing, not a folder, or holds no image.
    Files are selected by extension (case-insensitive); hidden files and folders are skipped.
    """
    root = Path(image_path)
    if not root.exists():
        raise SemSfmError(f"image folder {root} does not exist")
    if not root.is_dir():
        raise SemSfmError(f"image path {root} is not a folder")
    it = root.rglob("*") if recursive else root.glob("*")
    names = []
    for p in it:
        rel = p.relative_to(root)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if p.is_file() and p.suffix.lower() in IMAGE_EXTENSIONS:
            names.append(rel.as_posix())
    if not names:
        raise SemSfmError(
            f"image folder {root} holds no image file ({', '.join(IMAGE_EXTENSIONS)})"
        )
    return sorted(names)


def read_image(path: str | Path, grayscale: bool = False) -> np.ndarray:
    """Read an image as uint8, ``(H, W, 3)`` RGB or ``(H, W)`` gray, EXIF orientation applied.

    16-bit images are scaled to 8 bit; an alpha channel is dropped. Raises
    :class:`SemSfmError` naming the file if it cannot be decoded.
    """
    import cv2

    path = Path(path)
    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    if data is None or data.size == 0:
        raise SemSfmError(f"cannot read image {path}: file is missing or empty")
    # ANYDEPTH|ANYCOLOR keeps 16-bit data and applies the EXIF orientation (unlike UNCHANGED).
    img = cv2.imdecode(data, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR)
    if img is None:
        raise SemSfmError(f"cannot read image {path}: not a decodable image")
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0).round().astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if grayscale:
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        return img
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return img[:, :, ::-1].copy()  # BGR -> RGB


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image after EXIF orientation, decoding only what is needed."""
    img = read_image(path, grayscale=True)
    return int(img.shape[1]), int(img.shape[0])

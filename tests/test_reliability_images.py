"""Messy image folders: every rule of sem_sfm.images, and a real SIFT run that continues past them.

Each bad file is either handled (16-bit, RGBA, gray, EXIF-rotated, tiny, large, spaces,
non-ASCII, nested, symlinked) or skipped with one warning naming it (empty, not an image,
truncated JPEG/PNG, too small, duplicate, broken link, control characters); the run goes on,
its summary lists what was skipped, and no file of the folder changes.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from sem_sfm.cli import main
from sem_sfm.errors import SemSfmError
from sem_sfm.images import image_size, list_images, read_image, scan_images

REPO = Path(__file__).resolve().parents[1]


def _sqlite_content(p: Path) -> str | None:
    import sqlite3

    try:
        con = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        try:
            return hashlib.sha1("\n".join(con.iterdump()).encode()).hexdigest()
        finally:
            con.close()
    except sqlite3.Error:
        return None


def snapshot(*folders: Path) -> dict[str, str]:
    """{path: sha1 of the bytes, or '-> target' for a link} of everything under the folders (or files).

    A COLMAP database (SQLite) is compared by its content (``iterdump``): pycolmap bumps the
    header's change counter whenever it opens one, even to read it.
    """
    out = {}
    for folder in folders:
        walk = os.walk(folder) if Path(folder).is_dir() else [(str(Path(folder).parent), [], [Path(folder).name])]
        for dirpath, dirnames, filenames in walk:
            for n in dirnames + filenames:
                p = Path(dirpath) / n
                if n.endswith(("-wal", "-shm")):  # SQLite's transient side files of an open database
                    continue
                if p.is_symlink():
                    out[str(p)] = "-> " + os.readlink(p)
                elif p.is_file():
                    data = p.read_bytes()
                    if data[:16] == b"SQLite format 3\x00" and (content := _sqlite_content(p)) is not None:
                        out[str(p)] = "sqlite " + content
                    else:
                        out[str(p)] = hashlib.sha1(data).hexdigest()
    return out


def scene_views(n: int = 4) -> list[np.ndarray]:
    """``n`` overlapping 320x240 BGR views of the committed demo scene (rendered if absent)."""
    demo = REPO / "sample_scenes" / "demo" / "images"
    if not demo.is_dir():
        from sem_sfm.scenes.library import write_scene

        out = Path(os.environ.get("TMPDIR", "/tmp")) / f"sem_sfm_reliability_demo_{os.getpid()}"
        write_scene("demo", out, n_views=n, size=(320, 240), overwrite=True)
        demo = out / "images"
    files = sorted(demo.iterdir())[:n]
    return [cv2.resize(cv2.imread(str(f)), (320, 240), interpolation=cv2.INTER_AREA) for f in files]


def texture(seed: int, w: int = 160, h: int = 120) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_CUBIC)
    return img


def write_exif_rotated(path: Path, img_rgb: np.ndarray, orientation: int = 6) -> None:
    Image = pytest.importorskip("PIL.Image")
    im = Image.fromarray(img_rgb)
    exif = im.getexif()
    exif[0x0112] = orientation
    im.save(str(path), exif=exif.tobytes())


# ----------------------------------------------------------------------------- the rules, one by one


BAD_CASES = {
    # name: (writer(path), expected reason fragment)
    "zero.jpg": (lambda p: p.write_bytes(b""), "empty file"),
    "text.png": (lambda p: p.write_text("hello, not a PNG"), "not an image"),
    "pdf.jpg": (lambda p: p.write_bytes(b"%PDF-1.4\n" + bytes(200)), "not an image"),
    "trunc.jpg": (lambda p: p.write_bytes(cv2.imencode(".jpg", texture(1))[1].tobytes()[:900]), "truncated"),
    "trunc.png": (lambda p: p.write_bytes(cv2.imencode(".png", texture(2))[1].tobytes()[:700]), "truncated"),
    "icon.png": (lambda p: cv2.imwrite(str(p), texture(3, 12, 12)), "too small"),
    "line.png": (lambda p: cv2.imwrite(str(p), texture(4, 300, 8)), "too small"),
}


@pytest.mark.parametrize("name", sorted(BAD_CASES))
def test_bad_file_is_skipped_with_one_warning_naming_it(tmp_path, caplog, name):
    folder = tmp_path / "images"
    folder.mkdir()
    cv2.imwrite(str(folder / "good.png"), texture(0))
    writer, reason = BAD_CASES[name]
    writer(folder / name)
    before = snapshot(folder)
    with caplog.at_level(logging.WARNING, logger="sem_sfm.images"):
        scan = scan_images(folder)
        assert list_images(folder) == ["good.png"]
    assert scan.names == ["good.png"]
    assert [n for n, _ in scan.skipped] == [name] and reason in scan.skipped[0][1]
    warnings = [r.getMessage() for r in caplog.records if name in r.getMessage()]
    assert len(warnings) == 1 and reason in warnings[0] and "\n" not in warnings[0]
    assert snapshot(folder) == before


def test_nothing_usable_is_an_error_listing_the_skipped(tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    (folder / "a.jpg").write_bytes(b"")
    (folder / "b.png").write_text("nope")
    with pytest.raises(SemSfmError, match=r"no usable image \(2 skipped: a.jpg: empty file.*b.png: not an image"):
        list_images(folder)


def test_handled_formats_decode_to_the_same_pixels(tmp_path):
    """16-bit, RGBA, gray, BMP/TIFF: read as 8-bit (H, W, 3) RGB or (H, W) gray, values kept."""
    img = texture(5)  # BGR uint8
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    cv2.imwrite(str(tmp_path / "u16.png"), img.astype(np.uint16) * 257)
    cv2.imwrite(str(tmp_path / "rgba.png"), np.dstack([img, np.full(img.shape[:2], 7, np.uint8)]))
    cv2.imwrite(str(tmp_path / "gray.png"), gray)
    cv2.imwrite(str(tmp_path / "x.bmp"), img)
    cv2.imwrite(str(tmp_path / "x.tif"), img)
    for n in ("u16.png", "rgba.png", "x.bmp", "x.tif"):
        out = read_image(tmp_path / n)
        assert out.dtype == np.uint8 and out.shape == (120, 160, 3), n
        assert np.array_equal(out, img[:, :, ::-1]), n
        assert image_size(tmp_path / n) == (160, 120)
    assert np.array_equal(read_image(tmp_path / "gray.png", grayscale=True), gray)
    assert np.array_equal(read_image(tmp_path / "gray.png")[:, :, 1], gray)
    assert scan_images(tmp_path).names == ["gray.png", "rgba.png", "u16.png", "x.bmp", "x.tif"]


def test_exif_orientation_is_ignored_like_colmap(tmp_path):
    """Pixels as stored: SEM's keypoints and COLMAP's camera refer to the same grid."""
    rgb = texture(6)[:, :, ::-1].copy()
    write_exif_rotated(tmp_path / "rot.jpg", rgb, orientation=6)
    out = read_image(tmp_path / "rot.jpg")
    assert out.shape == (120, 160, 3)  # not rotated to (160, 120)
    assert np.abs(out.astype(int) - rgb).mean() < 8  # JPEG loss only
    scan = scan_images(tmp_path)
    assert scan.exif_rotated == ["rot.jpg"] and scan.sizes["rot.jpg"] == (160, 120)
    from sem_sfm.database import create_database

    db = create_database(tmp_path, tmp_path / "db" / "database.db")
    with pycolmap.Database.open(str(db)) as d:
        cam = d.read_all_cameras()[0]
    assert (cam.width, cam.height) == image_size(tmp_path / "rot.jpg") == (160, 120)


def test_duplicates_symlinks_names_and_nesting(tmp_path, caplog):
    root = tmp_path / "images"
    (root / "sub dir" / "deeper").mkdir(parents=True)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    cv2.imwrite(str(root / "a.png"), texture(10))
    cv2.imwrite(str(root / "sub dir" / "vue é 1.png"), texture(11))
    cv2.imwrite(str(root / "sub dir" / "deeper" / "日本.png"), texture(12))
    (root / "copy of a.png").write_bytes((root / "a.png").read_bytes())  # duplicate
    cv2.imwrite(str(outside / "target.png"), texture(13))
    (root / "link.png").symlink_to(outside / "target.png")  # followed
    (root / "broken.jpg").symlink_to(tmp_path / "missing.jpg")  # skipped
    (root / "linked dir").symlink_to(outside, target_is_directory=True)  # followed: elsewhere/target.png
    (root / "sub dir" / "loop").symlink_to(root, target_is_directory=True)  # a loop: not followed
    cv2.imwrite(str(root / "new\nline.png"), texture(14))  # control character
    cv2.imwrite(str(root / ".hidden.png"), texture(15))  # hidden: ignored silently
    (root / "notes.txt").write_text("not an image extension: ignored silently")
    before = snapshot(root, outside)
    with caplog.at_level(logging.WARNING, logger="sem_sfm.images"):
        scan = scan_images(root)
    assert scan.names == ["a.png", "link.png", "sub dir/deeper/日本.png", "sub dir/vue é 1.png"]
    skipped = dict(scan.skipped)
    assert skipped["copy of a.png"] == "duplicate: same bytes as a.png"
    assert skipped["broken.jpg"] == "broken symbolic link"
    assert "control character" in skipped["new\nline.png"]
    assert "loop" in skipped["sub dir/loop"]
    # 'linked dir/target.png' is the same bytes as link.png, which comes first in name order
    assert skipped["linked dir/target.png"] == "duplicate: same bytes as link.png"
    assert not any("hidden" in n or "notes" in n for n in skipped)
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) == len(skipped)
    assert snapshot(root, outside) == before


def test_large_and_tiny_images_are_kept_and_reported(tmp_path):
    cv2.imwrite(str(tmp_path / "wide.png"), np.zeros((70, 8200), np.uint8))  # > 8000 px, cheap to write
    cv2.imwrite(str(tmp_path / "small.png"), texture(20, 40, 30))  # < 64 px: kept, SEM pads it
    scan = scan_images(tmp_path)
    assert scan.names == ["small.png", "wide.png"]
    assert scan.large == ["wide.png"] and scan.sizes["wide.png"] == (8200, 70)
    assert scan.tiny == ["small.png"]
    from sem_sfm.images import resized_size

    assert resized_size(8200, 70, 640) == (640, 5)  # matching resizes before SEM


# ----------------------------------------------------------------------------- a real run continues


@pytest.fixture(scope="module")
def messy(tmp_path_factory):
    """4 overlapping views in handled variants (16-bit, RGBA, gray JPEG, nested non-ASCII name with
    spaces, symlink) plus every kind of bad file."""
    root = tmp_path_factory.mktemp("messy")
    images = root / "images"
    (images / "sub dir").mkdir(parents=True)
    outside = root / "outside"
    outside.mkdir()
    v = scene_views(4)
    cv2.imwrite(str(images / "v0 16bit.png"), v[0].astype(np.uint16) * 257)
    cv2.imwrite(str(images / "v1_rgba.png"), np.dstack([v[1], np.full(v[1].shape[:2], 255, np.uint8)]))
    cv2.imwrite(str(images / "sub dir" / "vue 2 é.jpg"), cv2.cvtColor(v[2], cv2.COLOR_BGR2GRAY),
                [cv2.IMWRITE_JPEG_QUALITY, 95])
    cv2.imwrite(str(outside / "v3.png"), v[3])
    (images / "v3 link.png").symlink_to(outside / "v3.png")
    for name, (writer, _) in BAD_CASES.items():
        writer(images / name)
    (images / "zz duplicate.png").write_bytes((images / "v1_rgba.png").read_bytes())
    (images / "broken.jpg").symlink_to(root / "missing.jpg")
    good = ["sub dir/vue 2 é.jpg", "v0 16bit.png", "v1_rgba.png", "v3 link.png"]
    return {"root": root, "images": images, "outside": outside, "good": good,
            "bad": sorted([*BAD_CASES, "zz duplicate.png", "broken.jpg"])}


def test_sift_runs_past_bad_files_and_lists_them(messy, tmp_path, capsys):
    """`sem-sfm sift` on the messy folder, with a pairs file of names with spaces (COLMAP's own
    pairs reader splits on white space): registers the good views, lists what it skipped."""
    from sem_sfm.database import image_ids
    from sem_sfm.pairs import pairs_exhaustive, write_pairs

    images = messy["images"]
    pairs_path = tmp_path / "pairs.txt"
    write_pairs(pairs_path, pairs_exhaustive(messy["good"]))
    before = snapshot(images, messy["outside"], pairs_path)
    out = tmp_path / "sift"
    rc = main(["sift", "--image_path", str(images), "--output_path", str(out), "--pairs_path", str(pairs_path),
               "--num_threads", "1", "--max_image_size", "320"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-2000:]
    assert f"skipped {len(messy['bad'])} file(s)" in captured.out
    for n in messy["bad"]:
        assert f"  {n}: " in captured.out
    assert sorted(image_ids(out / "database.db")) == sorted(messy["good"])
    rec = pycolmap.Reconstruction(str(out / "sparse" / "0"))
    assert rec.num_reg_images() >= 3
    assert {im.name for im in rec.images.values()} <= set(messy["good"])
    record = json.loads((out / "config.json").read_text())
    assert sorted(s["name"] for s in record["skipped_images"]) == messy["bad"]
    assert snapshot(images, messy["outside"], pairs_path) == before

"""Cameras of a database: ``camera_mode AUTO`` (the default) groups images by size and EXIF camera
as COLMAP's image reader does.

The JPEGs carry EXIF written here byte by byte (a TIFF structure in an APP1 segment right after
the SOI marker of a cv2-encoded JPEG), so the test does not depend on an EXIF library; COLMAP's
own reader must read the same tags (focal-length prior) and group the images the same way.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from sem_sfm import database as D
from sem_sfm.errors import SemSfmError
from sem_sfm.images import ExifCamera, read_image, scan_images

# ----------------------------------------------------------------------------- EXIF writer


def exif_segment(make=None, model=None, focal=None, focal35=None, orientation=None, big_endian=False) -> bytes:
    """An APP1 ``Exif`` segment: IFD0 Make (0x010F) / Model (0x0110) / Orientation (0x0112) and an
    Exif sub-IFD (pointer 0x8769) with FocalLength (0x920A, RATIONAL) / FocalLengthIn35mmFilm (0xA405)."""
    e = ">" if big_endian else "<"
    ifd0 = []
    if make is not None:
        ifd0.append((0x010F, 2, make.encode() + b"\0"))
    if model is not None:
        ifd0.append((0x0110, 2, model.encode() + b"\0"))
    if orientation is not None:
        ifd0.append((0x0112, 3, struct.pack(e + "H", orientation)))
    sub = []
    if focal is not None:
        sub.append((0x920A, 5, struct.pack(e + "II", int(round(focal * 1000)), 1000)))
    if focal35 is not None:
        sub.append((0xA405, 3, struct.pack(e + "H", focal35)))

    def ifd(entries, start):
        entries = sorted(entries)
        body, data = struct.pack(e + "H", len(entries)), b""
        data_start = start + 2 + 12 * len(entries) + 4
        for tag, typ, val in entries:
            count = len(val) if typ == 2 else 1
            if len(val) <= 4:
                body += struct.pack(e + "HHI", tag, typ, count) + val.ljust(4, b"\0")
            else:
                body += struct.pack(e + "HHII", tag, typ, count, data_start + len(data))
                data += val + (b"\0" if len(val) % 2 else b"")
        return body + struct.pack(e + "I", 0) + data

    if sub:
        size0 = len(ifd(ifd0 + [(0x8769, 4, b"\0" * 4)], 8))
        ifd0 = ifd0 + [(0x8769, 4, struct.pack(e + "I", 8 + size0))]
    tiff = (b"MM\0*" if big_endian else b"II*\0") + struct.pack(e + "I", 8) + ifd(ifd0, 8)
    if sub:
        tiff += ifd(sub, len(tiff))
    payload = b"Exif\0\0" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def write_jpeg(path: Path, img: np.ndarray, **exif) -> Path:
    """``img`` (H, W, 3) BGR as a JPEG (quality 95), with an EXIF segment when ``exif`` is given."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])
    assert ok
    data = buf.tobytes()
    if exif:
        data = data[:2] + exif_segment(**exif) + data[2:]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def _noise(w, h, seed):
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


CANON = dict(make="Canon", model="EOS 5D", focal=24.0, focal35=24)
NIKON = dict(make="NIKON", model="D700", focal=50.0, focal35=50)
SMALL, LARGE = (96, 64), (120, 90)
# name: (size, EXIF or None). 2 sizes x 2 EXIF cameras, 3 of the 4 combinations present with 2+
# images, one with 1, and 2 images without EXIF (each its own camera, as in COLMAP).
FOLDER = {
    "a.jpg": (SMALL, CANON), "b.jpg": (SMALL, CANON), "c.jpg": (SMALL, NIKON),
    "d.jpg": (LARGE, CANON), "e.jpg": (LARGE, NIKON), "f.jpg": (LARGE, NIKON),
    "g.jpg": (SMALL, None), "h.png": (SMALL, None),
}
EXPECTED_GROUPS = [["a.jpg", "b.jpg"], ["c.jpg"], ["d.jpg"], ["e.jpg", "f.jpg"], ["g.jpg"], ["h.png"]]


def make_folder(root: Path) -> Path:
    for k, (name, ((w, h), exif)) in enumerate(FOLDER.items()):
        if name.endswith(".png"):
            assert cv2.imwrite(str(root / name), _noise(w, h, k))
        else:
            write_jpeg(root / name, _noise(w, h, k), **(exif or {}))
    return root


def _groups(db_path: Path) -> list[list[str]]:
    with D.open_database(db_path) as db:
        by: dict[int, list[str]] = {}
        for im in sorted(db.read_all_images(), key=lambda i: i.image_id):
            by.setdefault(int(im.camera_id), []).append(im.name)
    return sorted(by.values())


def _check_rigs_and_frames(db_path: Path) -> None:
    """COLMAP 4's mapper needs one rig per camera (the camera its reference sensor) and one frame per
    image holding exactly that image of that camera."""
    with D.open_database(db_path) as db:
        images = {int(im.image_id): im for im in db.read_all_images()}
        cams = {int(c.camera_id) for c in db.read_all_cameras()}
        rigs = {int(r.rig_id): r for r in db.read_all_rigs()}
        frames = db.read_all_frames()
    assert sorted(int(r.ref_sensor_id.id) for r in rigs.values()) == sorted(cams)
    assert len(frames) == len(images)
    seen = set()
    for f in frames:
        (data,) = list(f.data_ids)
        im = images[int(data.id)]
        assert int(data.sensor_id.id) == int(im.camera_id)
        assert int(rigs[int(f.rig_id)].ref_sensor_id.id) == int(im.camera_id)
        seen.add(int(data.id))
    assert seen == set(images)


# ----------------------------------------------------------------------------- EXIF reading


@pytest.mark.parametrize("big_endian", [False, True])
def test_exif_camera_is_read_from_handwritten_app1(tmp_path, big_endian):
    img = _noise(96, 64, 0)
    plain = write_jpeg(tmp_path / "plain.jpg", img)
    tagged = write_jpeg(tmp_path / "tagged.jpg", img, big_endian=big_endian, orientation=6, **CANON)
    write_jpeg(tmp_path / "partial.jpg", _noise(96, 64, 1), make="Canon", big_endian=big_endian)
    scan = scan_images(tmp_path)
    assert scan.exif["tagged.jpg"] == ExifCamera("Canon", "EOS 5D", 24.0, 24.0)
    assert scan.exif["tagged.jpg"].key == ("Canon", "EOS 5D", 24.0)
    assert scan.exif["partial.jpg"] == ExifCamera("Canon") and scan.exif["partial.jpg"].key is None
    assert "plain.jpg" not in scan.exif
    assert scan.exif_rotated == ["tagged.jpg"]  # the orientation tag of the same IFD still counts
    assert scan.summary()["num_with_exif_camera"] == 1
    # the segment did not damage the JPEG: the same pixels decode with and without it
    assert np.array_equal(read_image(plain), read_image(tagged))
    # and an independent reader sees the same tags
    PIL_Image = pytest.importorskip("PIL.Image")
    ex = PIL_Image.open(tagged).getexif()
    assert (ex[0x010F], ex[0x0110]) == ("Canon", "EOS 5D")
    assert float(ex.get_ifd(0x8769)[0x920A]) == 24.0 and ex.get_ifd(0x8769)[0xA405] == 24


# ----------------------------------------------------------------------------- AUTO


def test_auto_groups_by_size_and_exif_camera_like_colmap(tmp_path):
    img = make_folder(tmp_path / "images")
    db = D.create_database(img, tmp_path / "db.db")  # default: AUTO
    assert D.DatabaseConfig().camera_mode == "AUTO"
    assert _groups(db) == EXPECTED_GROUPS
    assert D.image_ids(db) == {n: i + 1 for i, n in enumerate(sorted(FOLDER))}  # ids 1..n in name order
    _check_rigs_and_frames(db)

    # COLMAP's own reader, run directly, makes the same partition
    raw = tmp_path / "colmap.db"
    pycolmap.Database.open(str(raw)).close()
    pycolmap.import_images(str(raw), str(img), camera_mode=pycolmap.CameraMode.AUTO)
    assert _groups(raw) == EXPECTED_GROUPS

    # EXIF focal-length prior where the EXIF has one (COLMAP: 35 mm equivalent over the 35 mm frame's
    # diagonal), the default 1.2 * max(w, h) elsewhere
    with D.open_database(db) as dbh:
        cams = {im.name: dbh.read_camera(im.camera_id) for im in dbh.read_all_images()}
    for name, ((w, h), exif) in FOLDER.items():
        cam = cams[name]
        assert (cam.width, cam.height) == (w, h)
        if exif:
            assert cam.has_prior_focal_length, name
            assert cam.params[0] == pytest.approx(exif["focal35"] * np.hypot(w, h) / np.hypot(36, 24), rel=1e-3)
        else:
            assert not cam.has_prior_focal_length and cam.params[0] == pytest.approx(1.2 * max(w, h))

    rec = json.loads(D.config_path_for(db).read_text())
    cam_rec = rec["cameras"]
    assert cam_rec["mode"] == "AUTO" and cam_rec["colmap_mode"] == "AUTO" and rec["num_cameras"] == 6
    assert cam_rec["summary"] == "6 cameras (AUTO: 2 sizes x 2 EXIF cameras; 2 images without EXIF camera: one each)"
    assert D.camera_summary(db) == cam_rec["summary"]
    assert sorted(g["images"] for g in cam_rec["groups"]) == EXPECTED_GROUPS
    by_first = {g["images"][0]: g for g in cam_rec["groups"]}
    assert by_first["e.jpg"]["exif"]["model"] == "D700" and (by_first["e.jpg"]["width"], by_first["e.jpg"]["height"]) == LARGE
    assert by_first["g.jpg"]["exif"] is None and not by_first["g.jpg"]["prior_focal_length"]

    # a precomputed scan gives the same database; a subset keeps ids 1..n and groups within it
    sub = D.create_database(img, tmp_path / "sub.db", image_list=["f.jpg", "a.jpg", "e.jpg"], scan=scan_images(img))
    assert _groups(sub) == [["a.jpg"], ["e.jpg", "f.jpg"]]
    assert D.image_ids(sub) == {"a.jpg": 1, "e.jpg": 2, "f.jpg": 3}
    assert D.camera_summary(sub) == "2 cameras (AUTO: 2 sizes x 2 EXIF cameras)"

    # the other modes stay: PER_IMAGE, and SINGLE refuses the two sizes naming the files
    per = D.create_database(img, tmp_path / "per.db", D.DatabaseConfig(camera_mode="PER_IMAGE"))
    assert len(_groups(per)) == len(FOLDER) and D.camera_summary(per) == "8 cameras (PER_IMAGE)"
    _check_rigs_and_frames(per)
    with pytest.raises(SemSfmError, match=r"images .*a\.jpg \(96x64\) and .*[def]\.jpg \(120x90\) differ in size"):
        D.create_database(img, tmp_path / "single.db", D.DatabaseConfig(camera_mode="SINGLE"))


def test_auto_without_exif(tmp_path):
    # one size, no EXIF (a rendered scene, video frames): one shared camera, where COLMAP would make one each
    same = tmp_path / "same"
    for k in range(3):
        write_jpeg(same / f"{k}.jpg", _noise(96, 64, k))
    db = D.create_database(same, tmp_path / "same.db")
    assert _groups(db) == [["0.jpg", "1.jpg", "2.jpg"]]
    assert D.camera_summary(db) == "1 camera (AUTO: one size, no EXIF camera: shared)"
    _check_rigs_and_frames(db)
    # sizes differ, no EXIF (internet photos): one camera per image, as COLMAP
    mixed = tmp_path / "mixed"
    for k, (w, h) in enumerate([(96, 64), (96, 64), (64, 96)]):
        write_jpeg(mixed / f"{k}.jpg", _noise(w, h, k))
    db = D.create_database(mixed, tmp_path / "mixed.db")
    assert _groups(db) == [["0.jpg"], ["1.jpg"], ["2.jpg"]]
    assert D.camera_summary(db) == "3 cameras (AUTO: no EXIF camera, 2 sizes: one per image)"
    # the SIFT baseline is given the same cameras
    assert D.plan_cameras(mixed, ["0.jpg", "1.jpg", "2.jpg"], "AUTO") == "AUTO"
    assert D.plan_cameras(same, ["0.jpg", "1.jpg", "2.jpg"], "AUTO") == "SINGLE"
    assert D.plan_cameras(same, ["0.jpg"], "PER_IMAGE") == "PER_IMAGE"


def test_database_cli_default_and_help(tmp_path, capsys):
    from sem_sfm.cli import main

    img = make_folder(tmp_path / "images")
    assert main(["database", "--image_path", str(img), "--database_path", str(tmp_path / "db.db")]) == 0
    assert _groups(tmp_path / "db.db") == EXPECTED_GROUPS
    with pytest.raises(SystemExit):
        main(["database", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "AUTO (default)" in out and "EXIF" in out


# ----------------------------------------------------------------------------- mapping


def test_auto_cameras_map_a_rendered_scene(tmp_path_factory, tmp_path):
    """8 rendered views as JPEGs from 2 EXIF cameras, one view of each centre-cropped to another size:
    AUTO makes 4 cameras, and ``reconstruct`` (ground-truth dense matches instead of SEM) maps every
    view with them; the stage table says how many cameras and why."""
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from workflow_scene import get_scene, gt_raw_matches

    from sem_sfm.pairs import pairs_exhaustive
    from sem_sfm.reconstruct import reconstruct

    scene = get_scene(tmp_path_factory)
    images = tmp_path / "images"
    gt = {}
    crop = {scene["names"][1], scene["names"][5]}
    for k, name in enumerate(scene["names"]):
        g = dict(scene["gt"][name])
        img = cv2.imread(str(scene["images"] / name))
        if name in crop:  # centre crop by 20 px a side: the principal point stays at the centre
            img, g["depth"] = img[20:-20, 20:-20], g["depth"][20:-20, 20:-20]
            K = g["K"].copy()
            K[0, 2] -= 20
            K[1, 2] -= 20
            g["K"], g["size"] = K, (img.shape[1], img.shape[0])
        jpg = Path(name).stem + ".jpg"
        write_jpeg(images / jpg, img, **(CANON if k < 4 else NIKON))
        gt[jpg] = g
    names = sorted(gt)
    raw = gt_raw_matches({"gt": gt}, pairs_exhaustive(names), tmp_path / "raw.h5")
    out = tmp_path / "out"
    info = reconstruct(images, out, raw_matches_path=raw)
    expected = sorted([[names[0], names[2], names[3]], [names[1]], [names[4], names[6], names[7]], [names[5]]])
    assert _groups(out / "database.db") == expected
    _check_rigs_and_frames(out / "database.db")
    row = {r[0]: r[2] for r in info["stage_table"]}["database"]
    assert "4 cameras (AUTO: 2 sizes x 2 EXIF cameras)" in row
    rec = pycolmap.Reconstruction(str(out / "sem" / "sparse" / "0"))
    assert rec.num_reg_images() == 8 and len(rec.cameras) == 4
    by_name = {im.name: im.camera_id for im in rec.images.values()}
    assert sorted(sorted(n for n in by_name if by_name[n] == c) for c in set(by_name.values())) == expected

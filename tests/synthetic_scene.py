"""A small ``pycolmap.synthesize_dataset`` scene with rendered images and its ground truth on disk,
shared by the report tests (the models they compare are copies of this ground truth, moved or damaged)."""

from __future__ import annotations

from pathlib import Path

import pycolmap


def synthetic_scene_with_images(root: Path, num_frames: int, num_points3D: int, track_length: int | None = None):
    """Write ``root/database.db``, ``root/images/`` and ``root/gt/`` (text model) of a one-camera scene
    (160x120, f = 200 px; ``track_length``: images per 3D point, default pycolmap's). Returns
    ``(gt reconstruction, images folder, sorted image names)``."""
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig = 1, 1, num_frames
    o.num_points3D = num_points3D
    if track_length is not None:
        o.track_length = track_length
    o.camera_width, o.camera_height = 160, 120
    o.camera_params = [200.0, 80.0, 60.0, 0.0]
    db = pycolmap.Database.open(str(root / "database.db"))
    gt = pycolmap.synthesize_dataset(o, db)
    db.close()
    images = root / "images"
    images.mkdir()
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), gt, str(images))
    (root / "gt").mkdir()
    gt.write_text(str(root / "gt"))
    return gt, images, sorted(im.name for im in gt.images.values())

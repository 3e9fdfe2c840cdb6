"""Two-view geometry of known poses (numpy over pycolmap models), shared by mapping and triangulation.

:func:`known_pose_geometry` gives the essential and fundamental matrices of two images of a COLMAP
model, :func:`undistorted_pixels` maps keypoints of a distorted camera to its ideal pinhole pixels,
and :func:`epipolar_distances` measures matches against a fundamental matrix. Used by
:mod:`sem_sfm.triangulate` (verification with known poses) and :mod:`sem_sfm.mapping` (the re-check
of verified pairs against a model). It imports no other module of sem-sfm.
"""

from __future__ import annotations

import numpy as np


def skew(t: np.ndarray) -> np.ndarray:
    """``[t]_x (3,3)``: ``skew(t) @ v == np.cross(t, v)``."""
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def epipolar_distances(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """Symmetric epipolar distance (pixels): mean of the distances of ``x1 (M,2)`` to the line
    ``F x0`` and of ``x0 (M,2)`` to ``F^T x1``, for ``x1^T F x0 = 0``."""
    h0 = np.concatenate([x0, np.ones((len(x0), 1))], 1)
    h1 = np.concatenate([x1, np.ones((len(x1), 1))], 1)
    l1 = h0 @ F.T  # lines in image 1
    l0 = h1 @ F  # lines in image 0
    r = np.abs(np.sum(h1 * l1, 1))
    return 0.5 * r * (1.0 / np.maximum(np.hypot(l1[:, 0], l1[:, 1]), 1e-12)
                      + 1.0 / np.maximum(np.hypot(l0[:, 0], l0[:, 1]), 1e-12))


def known_pose_geometry(model, image_id0: int, image_id1: int):
    """``(E, F, cam1_from_cam0)`` of two images of a model: ``x1^T F x0 = 0`` in COLMAP pixels.

    Only for pinhole-like cameras the epipolar constraint is exact in pixels; for cameras with
    distortion the points are undistorted with the camera model first (:func:`undistorted_pixels`,
    as :func:`sem_sfm.triangulate.verify_with_poses` does).
    """
    A, B = model.image(image_id0), model.image(image_id1)
    rel = B.cam_from_world() * A.cam_from_world().inverse()
    R = np.asarray(rel.rotation.matrix())
    t = np.asarray(rel.translation, np.float64)
    E = skew(t) @ R
    K0 = np.asarray(model.cameras[A.camera_id].calibration_matrix())
    K1 = np.asarray(model.cameras[B.camera_id].calibration_matrix())
    F = np.linalg.inv(K1).T @ E @ np.linalg.inv(K0)
    return E, F, rel


def undistorted_pixels(camera, xy: np.ndarray) -> np.ndarray:
    """Keypoints ``(M,2)`` of a possibly distorted camera mapped to its ideal pinhole pixels."""
    if len(xy) == 0:
        return xy.reshape(0, 2)
    norm = np.asarray(camera.cam_from_img(np.ascontiguousarray(xy, np.float64)))  # (M, 2) normalised
    K = np.asarray(camera.calibration_matrix())
    return norm @ K[:2, :2].T + K[:2, 2]

"""Cameras: intrinsics, look-at poses and camera paths (orbit, walk-through, random wide baseline).

Poses are ``cam_from_world`` ``(4, 4)`` float64 (COLMAP convention: x right, y down, z forward; world
z up). Intrinsics ``K`` use the pixel-centre origin (the image centre of a ``W x H`` image is
``((W-1)/2, (H-1)/2)``).
"""

from __future__ import annotations

import numpy as np


def intrinsics(size: tuple[int, int], hfov_deg: float = 60.0, pp_offset: tuple[float, float] = (0.0, 0.0),
               aspect: float = 1.0) -> np.ndarray:
    """``(3, 3)`` K for a ``(W, H)`` image with horizontal field of view ``hfov_deg``; ``fy = aspect * fx``;
    the principal point is the image centre plus ``pp_offset`` pixels."""
    W, H = size
    fx = 0.5 * W / np.tan(np.radians(hfov_deg) / 2)
    return np.array([[fx, 0.0, (W - 1) / 2 + pp_offset[0]], [0.0, fx * aspect, (H - 1) / 2 + pp_offset[1]], [0, 0, 1.0]])


def random_intrinsics(rng: np.random.Generator, size: tuple[int, int], hfov=(45.0, 80.0)) -> np.ndarray:
    """Realistic random intrinsics: field of view in ``hfov``, principal point within 2% of the centre,
    square pixels up to 0.5%."""
    W, H = size
    return intrinsics(
        size,
        float(rng.uniform(*hfov)),
        (float(rng.uniform(-0.02, 0.02) * W), float(rng.uniform(-0.02, 0.02) * H)),
        float(1.0 + rng.uniform(-0.005, 0.005)),
    )


def look_at(eye, target, up=(0.0, 0.0, 1.0), roll: float = 0.0) -> np.ndarray:
    """``cam_from_world (4, 4)`` of a camera at ``eye`` looking at ``target``; ``roll`` radians about the
    optical axis."""
    eye = np.asarray(eye, np.float64)
    f = np.asarray(target, np.float64) - eye
    f /= np.linalg.norm(f)
    up = np.asarray(up, np.float64)
    x = np.cross(f, up)
    if np.linalg.norm(x) < 1e-6:  # looking straight up/down
        x = np.cross(f, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    R = np.stack([x, y, f])
    if roll:
        c, s = np.cos(roll), np.sin(roll)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    T = np.asarray(cam_from_world)
    return -T[:3, :3].T @ T[:3, 3]


def orbit(center, radius: float, height: float, n: int, target=None, start_deg: float = 0.0, arc_deg: float = 360.0,
          rng: np.random.Generator | None = None, jitter: float = 0.0, height_wave: float = 0.0) -> list[np.ndarray]:
    """``n`` cameras on a circle (``arc_deg`` of it, ends included unless a full circle) around ``center``
    at ``height`` above it, looking at ``target`` (default: ``center``). ``jitter`` metres of random
    displacement; ``height_wave`` metres of sinusoidal height variation (one period over the path)."""
    center = np.asarray(center, np.float64)
    target = center if target is None else np.asarray(target, np.float64)
    full = abs(arc_deg - 360.0) < 1e-9
    angles = np.radians(start_deg + arc_deg * np.arange(n) / (n if full else max(1, n - 1)))
    poses = []
    for i, a in enumerate(angles):
        eye = center + np.array([radius * np.cos(a), radius * np.sin(a), height])
        eye[2] += height_wave * np.sin(2 * np.pi * i / max(1, n))
        if rng is not None and jitter > 0:
            eye = eye + rng.normal(0, jitter, 3)
        poses.append(look_at(eye, target))
    return poses


def walk(waypoints, n: int, eye_height: float = 1.6, look_ahead: float = 3.0, yaw_wave_deg: float = 0.0,
         rng: np.random.Generator | None = None, jitter: float = 0.0) -> list[np.ndarray]:
    """A walk-through: ``n`` cameras evenly spaced along the polyline ``waypoints`` (``(M, 2)`` or ``(M, 3)``
    ground positions), at ``eye_height``, looking ``look_ahead`` metres ahead along the path, with an
    optional side-to-side yaw oscillation of amplitude ``yaw_wave_deg``."""
    P = np.asarray(waypoints, np.float64)
    if P.shape[1] == 2:
        P = np.concatenate([P, np.zeros((len(P), 1))], axis=1)
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]

    def at(d):
        d = np.clip(d, 0, total)
        i = min(np.searchsorted(cum, d, side="right") - 1, len(seg) - 1)
        return P[i] + (P[i + 1] - P[i]) * (d - cum[i]) / max(seg[i], 1e-12)

    poses = []
    for k, d in enumerate(np.linspace(0, total, n)):
        eye = at(d) + np.array([0, 0, eye_height])
        ahead = at(d + look_ahead) + np.array([0, 0, eye_height])
        if np.linalg.norm(ahead - eye) < 1e-6:
            ahead = eye + (P[-1] - P[-2]) / max(seg[-1], 1e-12)
        fwd = ahead - eye
        yaw = np.radians(yaw_wave_deg) * np.sin(2 * np.pi * k / max(1, n - 1) * 1.5)
        c, s = np.cos(yaw), np.sin(yaw)
        fwd = np.array([c * fwd[0] - s * fwd[1], s * fwd[0] + c * fwd[1], fwd[2]])
        if rng is not None and jitter > 0:
            eye = eye + rng.normal(0, jitter, 3)
        poses.append(look_at(eye, eye + fwd))
    return poses


def random_wide_baseline(rng: np.random.Generator, region_lo, region_hi, target, n: int,
                         target_jitter: float = 0.5, roll_deg: float = 5.0) -> list[np.ndarray]:
    """``n`` cameras at uniform random positions in the box ``[region_lo, region_hi]`` looking at ``target``
    (plus Gaussian ``target_jitter`` metres), with a random roll up to ``roll_deg``."""
    lo, hi = np.asarray(region_lo, float), np.asarray(region_hi, float)
    poses = []
    for _ in range(n):
        eye = rng.uniform(lo, hi)
        tgt = np.asarray(target, float) + rng.normal(0, target_jitter, 3)
        poses.append(look_at(eye, tgt, roll=np.radians(rng.uniform(-roll_deg, roll_deg))))
    return poses

"""Pairwise matcher accuracy: relative pose (MegaDepth-1500 protocol) and homography (HPatches protocol).

Pose: essential matrix by OpenCV RANSAC with threshold ``0.5 px / mean focal`` on normalised coordinates,
confidence 0.99999, ``cv2.recoverPose`` on every candidate E (the one with most cheirality inliers wins, as
LoFTR's ``estimate_pose``); error = max(angle(R_err), angle(t, t_gt)) in degrees (t's sign is free: angle
folded to [0, 90]); a pair with < 5 matches or no solution counts as an infinite error.
Homography: at most ``max_matches`` matches (highest confidence), ``cv2.findHomography`` RANSAC (3 px),
mean error of the four image corners; AUC at 3/5/10 px.
AUCs come from :func:`sem_sfm.evaluate.pose_auc` (percent).
"""

from __future__ import annotations

import math

import numpy as np


def estimate_pose(kp0: np.ndarray, kp1: np.ndarray, K0: np.ndarray, K1: np.ndarray, thresh_px: float = 0.5,
                  conf: float = 0.99999):
    """(R, t, inlier mask) of cam1_from_cam0 from pixel-centre matches, or None."""
    import cv2

    if len(kp0) < 5:
        return None
    k0 = (kp0 - K0[[0, 1], [2, 2]][None]) / K0[[0, 1], [0, 1]][None]
    k1 = (kp1 - K1[[0, 1], [2, 2]][None]) / K1[[0, 1], [0, 1]][None]
    thr = thresh_px / np.mean([K0[0, 0], K1[1, 1], K0[0, 0], K1[1, 1]])
    try:
        E, mask = cv2.findEssentialMat(k0, k1, np.eye(3), threshold=thr, prob=conf, method=cv2.RANSAC)
    except cv2.error:  # degenerate input (e.g. repeated points): OpenCV's polynomial solver asserts
        return None
    if E is None:
        return None
    best, best_n = None, 0
    for e in np.split(E, len(E) // 3):
        n, R, t, m = cv2.recoverPose(e, k0, k1, np.eye(3), 1e9, mask=mask.copy())
        if n > best_n:
            best_n, best = n, (R, t[:, 0], mask.ravel() > 0)
    return best


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def pose_error(T_0to1: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[float, float]:
    """(rotation error, translation-direction error) in degrees against GT cam1_from_cam0."""
    Rg, tg = T_0to1[:3, :3], T_0to1[:3, 3]
    cos = (np.trace(R.T @ Rg) - 1) / 2
    err_R = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
    err_t = angle_deg(t, tg)
    err_t = min(err_t, 180 - err_t)
    return err_R, err_t


def relative_pose_error(kp0, kp1, K0, K1, T_0to1, thresh_px: float = 0.5) -> float:
    """max(rotation, translation) error in degrees, inf when no pose is found."""
    res = estimate_pose(np.asarray(kp0, np.float64), np.asarray(kp1, np.float64), K0, K1, thresh_px)
    if res is None:
        return math.inf
    eR, et = pose_error(np.asarray(T_0to1), res[0], res[1])
    return max(eR, et)


def epipolar_precision(kp0, kp1, K0, K1, T_0to1, thresh_px: float = 2.0) -> float:
    """Share of matches with symmetric epipolar distance below ``thresh_px`` pixels.

    LoFTR thresholds the distance in normalised coordinates at 5e-4 (about 0.5 px at MegaDepth's focal
    lengths); here the threshold is given in pixels and divided by the mean focal length, so it means the same
    on small images.
    """
    if len(kp0) == 0:
        return float("nan")
    thresh = thresh_px / np.mean([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]])
    R, t = T_0to1[:3, :3], T_0to1[:3, 3]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    E = tx @ R
    k0 = np.c_[(kp0 - K0[[0, 1], [2, 2]]) / K0[[0, 1], [0, 1]], np.ones(len(kp0))]
    k1 = np.c_[(kp1 - K1[[0, 1], [2, 2]]) / K1[[0, 1], [0, 1]], np.ones(len(kp1))]
    Ep0 = k0 @ E.T
    Etp1 = k1 @ E
    num = np.sum(k1 * Ep0, -1) ** 2
    d = num * (1.0 / (Ep0[:, 0] ** 2 + Ep0[:, 1] ** 2 + 1e-12) + 1.0 / (Etp1[:, 0] ** 2 + Etp1[:, 1] ** 2 + 1e-12))
    return float((d < thresh**2).mean())


def homography_corner_error(kp0, kp1, H_gt: np.ndarray, hw0: tuple[int, int], conf=None, max_matches: int = 1000,
                            ransac_px: float = 3.0) -> float:
    """Mean corner error (px) of the RANSAC homography from matches, inf when it fails."""
    import cv2

    kp0, kp1 = np.asarray(kp0, np.float64), np.asarray(kp1, np.float64)
    if conf is not None and len(kp0) > max_matches:
        idx = np.argsort(-np.asarray(conf))[:max_matches]
        kp0, kp1 = kp0[idx], kp1[idx]
    if len(kp0) < 4:
        return math.inf
    try:
        H, _ = cv2.findHomography(kp0, kp1, cv2.RANSAC, ransac_px)
    except cv2.error:
        return math.inf
    if H is None:
        return math.inf
    h, w = hw0
    c = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], np.float64)
    a = c @ H.T
    b = c @ H_gt.T
    a = a[:, :2] / a[:, 2:]
    b = b[:, :2] / b[:, 2:]
    return float(np.linalg.norm(a - b, axis=1).mean())

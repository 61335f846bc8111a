"""Sanity checks on what a log claims, so that a nonsense calibration skips frames with a reason instead of
feeding the model garbage. Each check returns a short reason (a ``status`` of estimates.parquet) or None.
"""

from __future__ import annotations

import numpy as np

__all__ = ["calibration_problem", "intrinsics_problem", "CALIBRATION_REASONS", "INTRINSICS_REASONS", "MAX_FOCAL_PX",
           "MAX_IMAGE_SIDE_PX"]

CALIBRATION_REASONS = ("calibration_not_finite", "bad_intrinsics", "bad_extrinsic_rotation", "camera_below_ground",
                       "camera_sees_no_ground")
INTRINSICS_REASONS = ("calibration_not_finite", "bad_intrinsics")

#: Largest focal length taken for a camera, pixels (a 2000 mm lens on 2 um pixels is 1e6 px).
MAX_FOCAL_PX = 1e6
#: Largest calibrated image width or height, pixels (the log reader's image limit, 16K).
MAX_IMAGE_SIDE_PX = 16384

_ORTHONORMAL_TOL = 1e-3
_MIN_PITCH_BELOW_HORIZON = 0.0  # the bottom image row must look below the horizon


def calibration_problem(K: np.ndarray, T: np.ndarray, image_size: tuple[int, int] | None) -> str | None:
    """Why the calibration (K (3, 3) px, T (4, 4) ego -> camera, image size (w, h)) cannot be used, or None.

    Checks: finite numbers; the intrinsics (:func:`intrinsics_problem`); an orthonormal,
    right-handed rotation; a camera centre above the ground (z > 0); and a view that contains some ground
    (the ray through the bottom centre of the image points downwards).
    """
    K = np.asarray(K, dtype=np.float64)
    T = np.asarray(T, dtype=np.float64)
    if K.shape != (3, 3) or T.shape != (4, 4) or not (np.isfinite(K).all() and np.isfinite(T).all()):
        return "calibration_not_finite"
    problem = intrinsics_problem(K, image_size)
    if problem is not None:
        return problem
    cx, cy = K[0, 2], K[1, 2]
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > _ORTHONORMAL_TOL or np.linalg.det(R) < 0:
        return "bad_extrinsic_rotation"
    center = -R.T @ T[:3, 3]
    if center[2] <= 0:
        return "camera_below_ground"
    h = image_size[1] if image_size is not None else 2 * cy
    ray_cam = np.linalg.solve(K, np.array([cx, h, 1.0]))
    ray_ego = R.T @ ray_cam
    if ray_ego[2] >= -_MIN_PITCH_BELOW_HORIZON:
        return "camera_sees_no_ground"
    return None


def intrinsics_problem(K: np.ndarray, image_size: tuple[int, int] | None,
                       max_side_px: int = MAX_IMAGE_SIDE_PX) -> str | None:
    """Why the intrinsics (K (3, 3) px, image size (w, h) px or None when unknown) cannot be used, or None.

    Checks: finite numbers; focal lengths in ``(0, MAX_FOCAL_PX]``; an image size in ``[1, max_side_px]``
    a side; a principal point within half an image of the image.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all():
        return "calibration_not_finite"
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if fx <= 0 or fy <= 0 or fx > MAX_FOCAL_PX or fy > MAX_FOCAL_PX:
        return "bad_intrinsics"
    if image_size is not None:
        w, h = image_size
        if w <= 0 or h <= 0 or w > max_side_px or h > max_side_px:
            return "bad_intrinsics"
        if not (-0.5 * w <= cx <= 1.5 * w and -0.5 * h <= cy <= 1.5 * h):
            return "bad_intrinsics"
    return None

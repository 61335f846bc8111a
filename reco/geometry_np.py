"""NumPy counterparts of :mod:`reco.geometry` for code outside torch (the monitor's per-frame work).

Same conventions and shapes as the torch functions (ego frame x forward, y left, z up; ``T`` ego -> camera;
offsets ``[roll, pitch, yaw, tx, ty, tz]`` radians / metres with ``R_d = Rz(yaw) @ Ry(pitch) @ Rx(roll)``),
float64, batched over leading dimensions. tests/test_geometry_np.py holds each one equal to its torch version,
so that a sign or an axis order never depends on which of the two a module uses.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "MIN_DEPTH_M",
    "offset_to_rotation",
    "rotation_to_euler",
    "camera_center",
    "apply_offset",
    "offset_to_display",
    "offset_from_display",
    "project",
]

#: Default near plane of :func:`project` (metres along the optical axis): points at or nearer than this are
#: not projected. Callers that need a margin (a box corner just in front of the lens projects far outside the
#: image) pass their own ``min_depth_m``.
MIN_DEPTH_M = 1e-6


def _axis_rotation(angle: np.ndarray, axis: int) -> np.ndarray:
    """Rotation matrices (..., 3, 3) about ego axis 0 (x), 1 (y) or 2 (z) by ``angle`` (...) radians."""
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(angle), np.zeros_like(angle)
    if axis == 0:
        rows = [one, zero, zero, zero, c, -s, zero, s, c]
    elif axis == 1:
        rows = [c, zero, s, zero, one, zero, -s, zero, c]
    else:
        rows = [c, -s, zero, s, c, zero, zero, zero, one]
    return np.stack(rows, axis=-1).reshape(*np.shape(angle), 3, 3)


def offset_to_rotation(offset) -> np.ndarray:
    """(..., 3, 3) ``Rz(yaw) @ Ry(pitch) @ Rx(roll)`` of offsets (..., 6) (or (..., 3) angles), radians."""
    d = np.asarray(offset, np.float64)
    if d.shape[-1:] not in ((6,), (3,)):
        raise ValueError(f"offset must have shape (..., 6) or (..., 3), got {d.shape}")
    if d.ndim == 1:  # one offset: the same matrices without the batched stacking (an estimator's inner loop)
        return _one_axis_rotation(float(d[2]), 2) @ _one_axis_rotation(float(d[1]), 1) @ _one_axis_rotation(float(d[0]), 0)
    return _axis_rotation(d[..., 2], 2) @ _axis_rotation(d[..., 1], 1) @ _axis_rotation(d[..., 0], 0)


def _one_axis_rotation(angle: float, axis: int) -> np.ndarray:
    """(3, 3) :func:`_axis_rotation` of one angle (radians)."""
    c, s = math.cos(angle), math.sin(angle)
    if axis == 0:
        return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    if axis == 1:
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_to_euler(rotation) -> np.ndarray:
    """(..., 3) ``[roll, pitch, yaw]`` radians of rotations (..., 3, 3); inverse of :func:`offset_to_rotation`."""
    r = np.asarray(rotation, np.float64)
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    pitch = np.arctan2(-r[..., 2, 0], np.sqrt(r[..., 0, 0] ** 2 + r[..., 1, 0] ** 2 + 1e-18))
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    return np.stack([roll, pitch, yaw], axis=-1)


def camera_center(T) -> np.ndarray:
    """Optical centre in the ego frame (..., 3) of ego -> camera extrinsics (..., 4, 4), metres."""
    T = np.asarray(T, np.float64)
    return -(np.swapaxes(T[..., :3, :3], -1, -2) @ T[..., :3, 3:])[..., 0]


def apply_offset(T, offset) -> np.ndarray:
    """Extrinsics (..., 4, 4) moved by offsets (..., 6) radians / metres (broadcast): ``T' = inv(C')`` with
    ``C' = [[R_d @ C_R, c + t], [0, 1]]`` (the camera turns about its own optical centre)."""
    T = np.asarray(T, np.float64)
    d = np.asarray(offset, np.float64)
    rot = offset_to_rotation(d) @ np.swapaxes(T[..., :3, :3], -1, -2)  # camera -> ego of the moved camera
    center = camera_center(T) + d[..., 3:]
    rot_t = np.swapaxes(rot, -1, -2)
    shape = np.broadcast_shapes(T.shape, d.shape[:-1] + (4, 4))
    out = np.zeros(shape)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -(rot_t @ center[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


_TO_DISPLAY = np.array([180.0 / math.pi] * 3 + [1.0] * 3)


def offset_to_display(offset) -> np.ndarray:
    """(..., 6) radians / metres -> degrees / metres (what users read)."""
    return np.asarray(offset, np.float64) * _TO_DISPLAY


def offset_from_display(offset) -> np.ndarray:
    """(..., 6) degrees / metres -> radians / metres (what the library takes)."""
    return np.asarray(offset, np.float64) * np.array([math.pi / 180.0] * 3 + [1.0] * 3)


def project(points_ego, K, T, min_depth_m: float = MIN_DEPTH_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pinhole projection of ego-frame points (..., N, 3) through ``K`` (..., 3, 3) and ``T`` (..., 4, 4).

    Returns pixels (..., N, 2) ``(u, v)``, depth (..., N) along the optical axis (metres) and ``valid``
    (..., N): depth > ``min_depth_m``. Pixels of invalid points are ``K``'s first two rows applied to the
    point in the camera frame (not divided), meaningless: mask them with ``valid``.
    """
    points = np.asarray(points_ego, np.float64)
    K, T = np.asarray(K, np.float64), np.asarray(T, np.float64)
    cam = points @ np.swapaxes(T[..., :3, :3], -1, -2) + T[..., None, :3, 3]
    depth = cam[..., 2]
    valid = depth > min_depth_m
    uvw = cam @ np.swapaxes(K, -1, -2)
    pixels = uvw[..., :2] / np.where(valid, depth, 1.0)[..., None]
    return pixels, depth, valid

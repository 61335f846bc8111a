"""Numpy helpers for 3D boxes in the ``BOX_FIELDS`` layout (x, y, z, w, h, l, yaw; ego frame)."""

from __future__ import annotations

import numpy as np

__all__ = ["box_corners", "wrap_angle", "BOX_EDGES"]

#: Edges of a box as corner index pairs (bottom 0-3, top 4-7, see :func:`box_corners`).
BOX_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def wrap_angle(angle_rad) -> np.ndarray:
    """Angles (any shape, radians) wrapped into [-pi, pi): a box's yaw as the data sets' files hold it."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """Corners of 3D boxes.

    Args:
        boxes: (N, 7) ``x, y, z, w, h, l, yaw`` (ego frame, metres, radians; z is the centre height).

    Returns:
        (N, 8, 3) corners: bottom face 0-3 then top face 4-7, counter-clockwise seen from above,
        corner 0 at the front-left (front = +l along the heading, left = +w).
    """
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"boxes must have shape (N, 7), got {boxes.shape}")
    x, y, z, w, h, l, yaw = boxes.T
    dx = np.array([1, 1, -1, -1]) * 0.5
    dy = np.array([1, -1, -1, 1]) * 0.5
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    px = x[:, None] + c * (dx * l[:, None]) - s * (dy * w[:, None])
    py = y[:, None] + s * (dx * l[:, None]) + c * (dy * w[:, None])
    bottom = np.stack([px, py, np.repeat((z - h / 2)[:, None], 4, 1)], -1)
    top = bottom.copy()
    top[..., 2] = (z + h / 2)[:, None]
    return np.concatenate([bottom, top], axis=1)

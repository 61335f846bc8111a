"""Drawing helpers shared by the CLI previews and the Rerun logging (pure functions on images)."""

from __future__ import annotations

import math

import cv2
import numpy as np

from reco.boxes import BOX_EDGES, box_corners
from reco.geometry_np import project

__all__ = ["CLASS_COLORS", "draw_boxes_3d", "draw_boxes_2d"]

#: RGB colour per class name.
CLASS_COLORS: dict[str, tuple[int, int, int]] = {
    "Car": (255, 170, 0),
    "Pedestrian": (40, 220, 255),
    "Cyclist": (255, 60, 200),
    "Big Vehicle": (130, 255, 80),
}
#: Box corners nearer than this to the camera (metres along the optical axis) are not drawn: their edges
#: would project far outside the image.
_MIN_DEPTH_M = 0.1

def draw_boxes_3d(
    image: np.ndarray,
    boxes: np.ndarray,
    K: np.ndarray,
    T: np.ndarray,
    classes=None,
    color: tuple[int, int, int] | None = None,
    thickness: int = 2,
) -> np.ndarray:
    """Draw the projected edges of 3D boxes on a copy of an RGB image; edges behind the camera are skipped."""
    out = image.copy()
    if len(boxes) == 0:
        return out
    pix, _, front = project(box_corners(boxes).reshape(-1, 3), K, T, min_depth_m=_MIN_DEPTH_M)
    pix, front = pix.reshape(-1, 8, 2), front.reshape(-1, 8)
    for i in range(len(boxes)):
        col = color or CLASS_COLORS.get(str(classes[i]) if classes is not None else "Car", (255, 255, 255))
        for a, b in BOX_EDGES:
            if not (front[i, a] and front[i, b]):
                continue
            pa, pb = pix[i, a], pix[i, b]
            if not (np.all(np.isfinite(pa)) and np.all(np.isfinite(pb))) or max(np.abs(pa).max(), np.abs(pb).max()) > 1e5:
                continue
            cv2.line(out, tuple(int(round(v)) for v in pa), tuple(int(round(v)) for v in pb), col, thickness, cv2.LINE_AA)
        # Mark the heading with the front face's diagonal cross.
        if front[i, [0, 5, 1, 4]].all():
            for a, b in ((0, 5), (1, 4)):
                cv2.line(out, tuple(int(round(v)) for v in pix[i, a]), tuple(int(round(v)) for v in pix[i, b]),
                         col, max(1, thickness // 2), cv2.LINE_AA)
    return out


def draw_boxes_2d(image: np.ndarray, boxes_2d: np.ndarray, color=(255, 255, 255), thickness: int = 1) -> np.ndarray:
    """Draw axis-aligned 2D boxes ``(N, 4)`` xmin, ymin, xmax, ymax on a copy of an RGB image."""
    out = image.copy()
    for x0, y0, x1, y1 in np.asarray(boxes_2d).reshape(-1, 4):
        cv2.rectangle(out, (int(math.floor(x0)), int(math.floor(y0))), (int(math.ceil(x1)), int(math.ceil(y1))),
                      color, thickness)
    return out

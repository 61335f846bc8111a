"""Moving-object masks for the classical estimators: RECO's 3D detections as 2D pixel boxes."""

from __future__ import annotations

import math

import numpy as np

from reco.boxes import box_corners
from reco.geometry_np import project

__all__ = ["detection_boxes_2d"]


def detection_boxes_2d(detections: dict | None, K: np.ndarray, T: np.ndarray, image_size: tuple[int, int],
                       max_fraction: float, padding_px: float = 0.0, padding_frac: float = 0.0,
                       min_depth_m: float = 0.5) -> np.ndarray:
    """(N, 4) ``x1, y1, x2, y2`` pixel boxes of the detected 3D boxes (ego frame) seen through ``K``, ``T``.

    ``detections``: ``boxes_3d`` (N, 7) ego frame, ``scores`` (N,). Boxes with a corner within
    ``min_depth_m`` of the camera (or behind it) or outside the image are dropped; the others are taken
    strongest first while their union, each grown by ``padding_px`` plus ``padding_frac`` of its size as the
    homography estimator masks it, stays within ``max_fraction`` of the image (a box that would exceed it is
    skipped). ``image_size`` is ``(width, height)`` pixels.
    """
    width, height = int(image_size[0]), int(image_size[1])
    if not detections or len(detections.get("scores", ())) == 0:
        return np.zeros((0, 4))
    boxes = np.asarray(detections["boxes_3d"], np.float64).reshape(-1, 7)
    scores = np.asarray(detections["scores"], np.float64).reshape(-1)
    pix, _, in_front = project(box_corners(boxes), K, T, min_depth_m=min_depth_m)  # (N, 8, 2), (N, 8)
    front = in_front.all(axis=1)
    x1 = np.clip(pix[..., 0].min(axis=1), 0.0, width)
    x2 = np.clip(pix[..., 0].max(axis=1), 0.0, width)
    y1 = np.clip(pix[..., 1].min(axis=1), 0.0, height)
    y2 = np.clip(pix[..., 1].max(axis=1), 0.0, height)
    valid = front & np.isfinite(x1 + x2 + y1 + y2) & (x2 - x1 >= 1.0) & (y2 - y1 >= 1.0)
    cell = 4  # coverage is counted on a grid of cell x cell pixels
    covered = np.zeros((height // cell + 1, width // cell + 1), bool)
    budget = max_fraction * covered.size
    count = 0
    keep = []
    for i in np.argsort(-scores, kind="stable"):
        if not valid[i]:
            continue
        pu = padding_px + padding_frac * (x2[i] - x1[i])
        pv = padding_px + padding_frac * (y2[i] - y1[i])
        a, b = int(max(x1[i] - pu, 0.0) // cell), int(math.ceil(min(x2[i] + pu, width) / cell))
        c, d = int(max(y1[i] - pv, 0.0) // cell), int(math.ceil(min(y2[i] + pv, height) / cell))
        new_cells = int((~covered[c:d, a:b]).sum())
        if count + new_cells > budget:
            continue
        covered[c:d, a:b] = True
        count += new_cells
        keep.append(i)
    keep = np.sort(np.array(keep, np.int64))
    return np.stack([x1, y1, x2, y2], axis=1)[keep] if len(keep) else np.zeros((0, 4))

"""Exact IoU of rotated 3D boxes (pure numpy).

Boxes follow ``reco.sample.BOX_FIELDS``: ``(x, y, z, w, h, l, yaw)`` in the ego frame (metres, radians),
``z`` up and the box *centre* height, ``l`` along the heading ``(cos yaw, sin yaw)``, ``w`` across it.

The ground-plane (BEV) intersection of two rectangles is computed exactly: the intersection of two
convex polygons is the convex polygon whose vertices are the corners of each rectangle lying inside the
other plus the crossings of their edges. Those candidate points (4 + 4 + 16 per pair) are gathered for
all candidate pairs at once, ordered by angle around their centroid and measured with the shoelace
formula. Pairs whose bounding circles do not overlap are skipped (their intersection is empty).
"""

from __future__ import annotations

import numpy as np

__all__ = ["as_boxes", "bev_polygon", "rotated_bev_iou", "rotated_bev_iou_pairs", "iou_3d"]

#: Pairs processed per vectorised chunk (bounds the temporary memory to a few tens of MB).
_CHUNK_PAIRS = 32_768
#: Relative tolerance (fraction of the pair's largest box extent) for "on the boundary" tests.
_REL_TOL = 1e-9
#: Corner signs (along the heading, across it), counter-clockwise seen from above (z up).
_CORNER_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def as_boxes(boxes: np.ndarray, name: str = "boxes") -> np.ndarray:
    """Validate and convert boxes to a float64 ``(N, 7)`` array.

    Args:
        boxes: array-like ``(N, 7)`` ``(x, y, z, w, h, l, yaw)``; ``N`` may be 0.
        name: argument name used in error messages.

    Returns:
        ``(N, 7)`` float64 array (a copy only when a conversion was needed).

    Raises:
        ValueError: wrong shape, non-numeric or non-finite values, or a size ``w, h, l`` that is not > 0.
    """
    try:
        arr = np.asarray(boxes, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric (N, 7) array: {exc}") from exc
    if arr.ndim != 2 or arr.shape[1] != 7:
        raise ValueError(f"{name} must have shape (N, 7) = (x, y, z, w, h, l, yaw), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    if np.any(arr[:, 3:6] <= 0.0):
        bad = int(np.flatnonzero(np.any(arr[:, 3:6] <= 0.0, axis=1))[0])
        raise ValueError(f"{name}[{bad}] has a non-positive size (w, h, l) = {tuple(arr[bad, 3:6])}; sizes must be > 0")
    return arr


def _corner_offsets(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, 4, 2) corner offsets from the box centre (metres), counter-clockwise."""
    along = _CORNER_SIGNS[None, :, 0] * (0.5 * boxes[:, 5:6])  # (N, 4), along the heading
    across = _CORNER_SIGNS[None, :, 1] * (0.5 * boxes[:, 3:4])  # (N, 4), across the heading
    c = np.cos(boxes[:, 6:7])
    s = np.sin(boxes[:, 6:7])
    return np.stack([along * c - across * s, along * s + across * c], axis=-1)


def bev_polygon(boxes: np.ndarray) -> np.ndarray:
    """Ground-plane corners of boxes.

    Args:
        boxes: ``(N, 7)`` boxes ``(x, y, z, w, h, l, yaw)``.

    Returns:
        ``(N, 4, 2)`` corner ``(x, y)`` in metres, counter-clockwise seen from above, starting at the
        front-left corner (``+l/2`` along the heading, ``+w/2`` to its left).
    """
    boxes = as_boxes(boxes)
    return boxes[:, None, 0:2] + _corner_offsets(boxes)


def _cross(ax: np.ndarray, ay: np.ndarray, bx: np.ndarray, by: np.ndarray) -> np.ndarray:
    """z component of the 2D cross product, elementwise."""
    return ax * by - ay * bx


def _points_inside(points: np.ndarray, polys: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """Which points lie inside (or on) convex counter-clockwise polygons.

    Args:
        points: (P, K, 2); polys: (P, 4, 2); tol: (P,) distance tolerance in metres.

    Returns:
        (P, K) bool.
    """
    edges = np.roll(polys, -1, axis=1) - polys  # (P, 4, 2)
    edges = edges / np.linalg.norm(edges, axis=-1, keepdims=True)
    rel = points[:, :, None, :] - polys[:, None, :, :]  # (P, K, 4, 2)
    # Signed distance to each edge's line, positive on its left (the inside of a CCW polygon).
    dist = _cross(edges[:, None, :, 0], edges[:, None, :, 1], rel[..., 0], rel[..., 1])
    return np.all(dist >= -tol[:, None, None], axis=2)


def _edge_crossings(pa: np.ndarray, pb: np.ndarray, tol: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Crossing points of every edge of ``pa`` with every edge of ``pb``.

    Args:
        pa, pb: (P, 4, 2) polygons; tol: (P,) distance tolerance in metres.

    Returns:
        points (P, 16, 2) and their validity (P, 16) bool. Parallel edges give no crossing; their
        overlap endpoints are corners that the inside tests already collect.
    """
    p = pa[:, :, None, :]  # (P, 4, 1, 2)
    r = (np.roll(pa, -1, axis=1) - pa)[:, :, None, :]
    q = pb[:, None, :, :]  # (P, 1, 4, 2)
    s = (np.roll(pb, -1, axis=1) - pb)[:, None, :, :]
    denom = _cross(r[..., 0], r[..., 1], s[..., 0], s[..., 1])  # (P, 4, 4)
    r_len = np.linalg.norm(r, axis=-1)
    s_len = np.linalg.norm(s, axis=-1)
    parallel = np.abs(denom) <= 1e-12 * r_len * s_len
    safe = np.where(parallel, 1.0, denom)
    qp = q - p
    t = _cross(qp[..., 0], qp[..., 1], s[..., 0], s[..., 1]) / safe  # position along the edge of a
    u = _cross(qp[..., 0], qp[..., 1], r[..., 0], r[..., 1]) / safe  # position along the edge of b
    tol_t = tol[:, None, None] / r_len
    tol_u = tol[:, None, None] / s_len
    valid = ~parallel & (t >= -tol_t) & (t <= 1.0 + tol_t) & (u >= -tol_u) & (u <= 1.0 + tol_u)
    points = p + t[..., None] * r
    n = len(pa)
    return points.reshape(n, 16, 2), valid.reshape(n, 16)


def _convex_area(points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Area of the convex hull of the valid points, given that they all lie on its boundary.

    Args:
        points: (P, K, 2); valid: (P, K) bool.

    Returns:
        (P,) area in square metres (0 where fewer than 3 points are valid).
    """
    count = valid.sum(axis=1)
    weights = valid.astype(np.float64)
    centroid = (points * weights[..., None]).sum(axis=1) / np.maximum(count, 1)[:, None]
    rel = points - centroid[:, None, :]
    angle = np.where(valid, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)  # invalid points sort last
    order = np.argsort(angle, axis=1, kind="stable")
    ring = np.take_along_axis(rel, order[..., None], axis=1)
    ring_valid = np.take_along_axis(valid, order, axis=1)
    # Invalid slots repeat the first vertex: their shoelace terms vanish and the ring still closes.
    ring = np.where(ring_valid[..., None], ring, ring[:, :1, :])
    nxt = np.roll(ring, -1, axis=1)
    area = 0.5 * np.sum(_cross(ring[..., 0], ring[..., 1], nxt[..., 0], nxt[..., 1]), axis=1)
    return np.where(count >= 3, np.maximum(area, 0.0), 0.0)


def _pair_intersection_area(off_a: np.ndarray, off_b: np.ndarray, delta: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """Exact intersection area of rectangle pairs.

    Args:
        off_a, off_b: (P, 4, 2) corner offsets from each box's own centre.
        delta: (P, 2) centre of b minus centre of a (the polygons are placed with a's centre at 0).
        tol: (P,) boundary tolerance in metres.

    Returns:
        (P,) area in square metres.
    """
    pa = off_a
    pb = off_b + delta[:, None, :]
    crossings, crossings_valid = _edge_crossings(pa, pb, tol)
    points = np.concatenate([pa, pb, crossings], axis=1)
    valid = np.concatenate([_points_inside(pa, pb, tol), _points_inside(pb, pa, tol), crossings_valid], axis=1)
    return _convex_area(points, valid)


def _bev_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(Na, 7), (Nb, 7) validated boxes -> (Na, Nb) ground-plane intersection areas (square metres)."""
    inter = np.zeros((len(a), len(b)), dtype=np.float64)
    if len(a) == 0 or len(b) == 0:
        return inter
    radius_a = 0.5 * np.hypot(a[:, 3], a[:, 5])
    radius_b = 0.5 * np.hypot(b[:, 3], b[:, 5])
    delta = b[None, :, 0:2] - a[:, None, 0:2]  # (Na, Nb, 2)
    overlapping = np.hypot(delta[..., 0], delta[..., 1]) < radius_a[:, None] + radius_b[None, :]
    ia, ib = np.nonzero(overlapping)
    if len(ia) == 0:
        return inter
    off_a = _corner_offsets(a)
    off_b = _corner_offsets(b)
    extent = np.maximum(np.maximum(a[:, 3], a[:, 5])[ia], np.maximum(b[:, 3], b[:, 5])[ib])
    for start in range(0, len(ia), _CHUNK_PAIRS):
        sl = slice(start, start + _CHUNK_PAIRS)
        i, j = ia[sl], ib[sl]
        inter[i, j] = _pair_intersection_area(off_a[i], off_b[j], delta[i, j], _REL_TOL * extent[sl])
    # Exact arithmetic bounds the intersection by the smaller rectangle; clamp the rounding.
    smaller = np.minimum((a[:, 3] * a[:, 5])[:, None], (b[:, 3] * b[:, 5])[None, :])
    return np.minimum(inter, smaller)


def rotated_bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact IoU of the ground-plane (x, y) rectangles of two box sets.

    Args:
        a: ``(Na, 7)`` boxes; b: ``(Nb, 7)`` boxes (``BOX_FIELDS``, metres / radians).

    Returns:
        ``(Na, Nb)`` IoU in [0, 1]; ``z`` and ``h`` are not used.

    Raises:
        ValueError: on malformed boxes (see ``as_boxes``).
    """
    a = as_boxes(a, "a")
    b = as_boxes(b, "b")
    inter = _bev_intersection(a, b)
    union = (a[:, 3] * a[:, 5])[:, None] + (b[:, 3] * b[:, 5])[None, :] - inter
    return np.clip(inter / union, 0.0, 1.0)


def rotated_bev_iou_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact IoU of the ground-plane rectangles of ``a[k]`` and ``b[k]``, pair by pair.

    The same value as ``rotated_bev_iou(a, b)[k, k]``, without the other ``Na * Nb - P`` pairs (NMS needs a
    few pairs of many boxes).

    Args:
        a: ``(P, 7)`` boxes; b: ``(P, 7)`` boxes (``BOX_FIELDS``, metres / radians).

    Returns:
        ``(P,)`` IoU in [0, 1].

    Raises:
        ValueError: on malformed boxes (see ``as_boxes``) or a different number of boxes in ``a`` and ``b``.
    """
    a = as_boxes(a, "a")
    b = as_boxes(b, "b")
    if len(a) != len(b):
        raise ValueError(f"a and b must hold as many boxes, got {len(a)} and {len(b)}")
    inter = np.zeros(len(a), dtype=np.float64)
    delta = b[:, 0:2] - a[:, 0:2]
    overlapping = np.hypot(delta[:, 0], delta[:, 1]) < 0.5 * np.hypot(a[:, 3], a[:, 5]) + 0.5 * np.hypot(b[:, 3], b[:, 5])
    k = np.nonzero(overlapping)[0]
    extent = np.maximum(np.maximum(a[k, 3], a[k, 5]), np.maximum(b[k, 3], b[k, 5]))
    for start in range(0, len(k), _CHUNK_PAIRS):
        sl = slice(start, start + _CHUNK_PAIRS)
        i = k[sl]
        inter[i] = _pair_intersection_area(_corner_offsets(a[i]), _corner_offsets(b[i]), delta[i], _REL_TOL * extent[sl])
    area_a, area_b = a[:, 3] * a[:, 5], b[:, 3] * b[:, 5]
    inter = np.minimum(inter, np.minimum(area_a, area_b))  # exact arithmetic bounds it by the smaller rectangle
    return np.clip(inter / (area_a + area_b - inter), 0.0, 1.0)


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Exact IoU of upright rotated 3D boxes.

    The intersection volume is the exact ground-plane intersection area times the vertical overlap of
    ``[z - h/2, z + h/2]``; the union is ``vol_a + vol_b - intersection`` with ``vol = w * h * l``.

    Args:
        a: ``(Na, 7)`` boxes; b: ``(Nb, 7)`` boxes (``BOX_FIELDS``, metres / radians).

    Returns:
        ``(Na, Nb)`` IoU in [0, 1].

    Raises:
        ValueError: on malformed boxes (see ``as_boxes``).
    """
    a = as_boxes(a, "a")
    b = as_boxes(b, "b")
    top = np.minimum((a[:, 2] + 0.5 * a[:, 4])[:, None], (b[:, 2] + 0.5 * b[:, 4])[None, :])
    bottom = np.maximum((a[:, 2] - 0.5 * a[:, 4])[:, None], (b[:, 2] - 0.5 * b[:, 4])[None, :])
    inter = _bev_intersection(a, b) * np.maximum(top - bottom, 0.0)
    vol_a = a[:, 3] * a[:, 4] * a[:, 5]
    vol_b = b[:, 3] * b[:, 4] * b[:, 5]
    union = vol_a[:, None] + vol_b[None, :] - inter
    return np.clip(inter / union, 0.0, 1.0)

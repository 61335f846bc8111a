"""Per-axis tolerances from the camera's geometry: the offset on each axis that moves the ground by a given
distance at the working range (display units: degrees / metres).

The only part of the tracker that uses torch (:mod:`reco.geometry` is torch); it runs once per calibration.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from reco.geometry import AXES, AXIS_UNITS, ROTATION_AXES

__all__ = ["tolerances_from_geometry", "ground_displacement_basis", "HEIGHT_FLOOR_M", "height_floor_m"]

#: The height tolerance's floor per estimator that carries the axis (metres): about three times the largest
#: wander of that estimator's tracked tz level on calm logs. RECO's tracked height wanders with passing
#: traffic by about 0.15 m on the bundled sites (the floor this project always had); the homography's, which
#: carries height in "fused" wherever it measures, wanders by at most 0.014 m on the calm logs of the seed-7
#: accuracy matrix (highway-c, junction-d and an 11.3 m random pole: 0.008, 0.005, 0.014 m) against RECO's
#: 0.056, 0.060, 0.031 m on the same logs, so its floor is 0.05 m (also its reported 1-sigma floor).
HEIGHT_FLOOR_M: dict[str, float] = {"reco": 0.15, "homography": 0.05, "fused": 0.05}


def height_floor_m(estimator: str | None) -> float:
    """:data:`HEIGHT_FLOOR_M` of ``estimator`` (None or unknown: RECO's, the conservative one)."""
    return HEIGHT_FLOOR_M.get(estimator or "reco", HEIGHT_FLOOR_M["reco"])


def tolerances_from_geometry(
    K,
    T_nominal,
    image_size: tuple[int, int] | None,
    displacement_m: float = 0.3,
    range_m: float = 50.0,
    overrides: Mapping[str, float] | None = None,
    # The lower bounds are the resolution of the per-frame estimators: below them the tracked level of the
    # bundled model wanders with the traffic on a calm log (a low-depression camera's pitch would otherwise get
    # a tolerance of a few hundredths of a degree at 50 m).
    rotation_bounds_deg: tuple[float, float] = (0.1, 2.0),
    translation_bounds_m: tuple[float, float] = (0.03, 1.0),
    # Height: the floor of the estimator that carries it (HEIGHT_FLOOR_M; this default is RECO's: with passing
    # traffic its tracked tz level wanders by about this much on calm logs).
    min_height_m: float = 0.15,
    half_width_m: float = 10.0,
) -> dict[str, float]:
    """Per-axis tolerance (display units) that moves the ground by ``displacement_m`` at ``range_m``.

    For each axis a small offset is applied to the nominal pose and the ground displacement field
    (:func:`reco.geometry.ground_displacement`, image taken at the moved pose, read with the nominal one) is
    evaluated on the visible ground cells at ``range_m +- 2.5 m`` ahead and up to ``half_width_m`` to either
    side (the road at the working range; ego x is the viewing direction); the 90th percentile of the
    displacement per unit offset gives the sensitivity and ``tolerance = displacement_m / sensitivity``. The
    width matters for roll, which barely moves the ground straight ahead but moves it to the sides (1 deg of
    roll shifts a point 10 m off-centre at 50 m by about a metre). Where no cell there is visible the visible
    cells closest in range are used; an axis that does not move the ground there (zero sensitivity) gets the
    upper bound. Each tolerance is clamped to
    ``rotation_bounds_deg`` / ``translation_bounds_m`` (``tz`` at least ``min_height_m``); ``overrides`` (axis ->
    display units) win.

    Args:
        K: (3, 3) intrinsics (numpy or torch). T_nominal: (4, 4) ego->camera extrinsic.
        image_size: ``(width, height)`` pixels (None: the image is unbounded).
    """
    import torch

    from reco.geometry import apply_offset, ground_displacement

    if displacement_m <= 0 or range_m <= 0:
        raise ValueError(f"displacement_m and range_m must be positive, got {displacement_m}, {range_m}")
    K_t = torch.as_tensor(np.asarray(K, dtype=np.float64))
    T_t = torch.as_tensor(np.asarray(T_nominal, dtype=np.float64))
    if half_width_m <= 0:
        raise ValueError(f"half_width_m must be positive, got {half_width_m}")
    xs, ys, gx, gy = _ground_grid(range_m, half_width_m, 0.5)
    out: dict[str, float] = {}
    for a, axis in enumerate(AXES):
        delta = _step(AXIS_UNITS[axis])
        offset = torch.zeros(6, dtype=torch.float64)
        offset[a] = delta
        field_m = ground_displacement(K_t, apply_offset(T_t, offset), T_t, xs, ys, image_size)
        pick = _working_range(gx, gy, torch.isfinite(field_m), range_m, 2.5)
        if bool(pick.any()):
            per_rad_or_m = float(torch.quantile(field_m[pick], 0.9)) / delta
        else:
            per_rad_or_m = 0.0
        lo, hi = rotation_bounds_deg if axis in ROTATION_AXES else translation_bounds_m
        if axis == "tz":
            lo = max(lo, min_height_m)
        if per_rad_or_m <= 1e-12 or not math.isfinite(per_rad_or_m):
            tol = hi
        else:
            tol = displacement_m / per_rad_or_m
            if axis in ROTATION_AXES:
                tol = math.degrees(tol)
        out[axis] = float(min(hi, max(lo, tol)))
    if overrides:
        for axis, value in overrides.items():
            if axis not in AXES:
                raise ValueError(f"unknown axis {axis!r} in overrides")
            out[axis] = float(value)
    return out


def ground_displacement_basis(
    K,
    T_nominal,
    image_size: tuple[int, int] | None,
    range_m: float = 50.0,
    half_width_m: float = 10.0,
    band_m: float = 2.5,
    cell_m: float = 1.0,
) -> np.ndarray:
    """(M, 2, 6) how the ground at the working range moves per unit offset on each axis: ego ``(dx, dy)`` in
    metres per degree (roll, pitch, yaw) or per metre (tx, ty, tz), at the M visible ground cells within
    ``band_m`` of ``range_m`` ahead and ``half_width_m`` to either side (the cells the tolerances are measured
    on; where none is visible there, the visible ones nearest in range).

    The estimators' errors are not independent per axis: where the near ground is hidden a fit slides along
    combinations (pitch with height and forward position) that move this ground hardly at all, though each
    axis alone moves it by several tolerances. ``basis @ offset`` is the displacement of a joint offset
    (first order, central differences), so a tracker can ask whether a motion moves the ground at all.
    Empty (0, 2, 6) when no ground cell is visible.

    Args:
        K: (3, 3) intrinsics. T_nominal: (4, 4) ego->camera extrinsic.
        image_size: ``(width, height)`` pixels (None: the image is unbounded).
    """
    import torch

    from reco.geometry import apply_offset, ground_displacement_vectors

    if range_m <= 0 or half_width_m <= 0 or band_m <= 0 or cell_m <= 0:
        raise ValueError(f"range_m, half_width_m, band_m and cell_m must be positive, got "
                         f"{range_m}, {half_width_m}, {band_m}, {cell_m}")
    K_t = torch.as_tensor(np.asarray(K, dtype=np.float64))
    T_t = torch.as_tensor(np.asarray(T_nominal, dtype=np.float64))
    if K_t.shape != (3, 3) or T_t.shape != (4, 4):
        raise ValueError(f"K must be (3, 3) and T_nominal (4, 4), got {tuple(K_t.shape)} and {tuple(T_t.shape)}")
    xs, ys, gx, gy = _ground_grid(range_m, half_width_m, cell_m)

    def seen_moved(T_a):  # (N, 2): the ground's displacement read with the nominal pose from an image taken at T_a
        return ground_displacement_vectors(K_t, T_a, T_t, xs, ys, image_size).reshape(-1, 2)

    visible = torch.isfinite(seen_moved(T_t)).all(dim=-1)
    columns = []
    for a, axis in enumerate(AXES):
        unit = AXIS_UNITS[axis]
        offset = torch.zeros(6, dtype=torch.float64)
        offset[a] = _step(unit)
        plus, minus = seen_moved(apply_offset(T_t, offset)), seen_moved(apply_offset(T_t, -offset))
        visible &= torch.isfinite(plus).all(dim=-1) & torch.isfinite(minus).all(dim=-1)
        columns.append((plus - minus) / (2 * _STEP_DISPLAY[unit]))
    basis = torch.stack(columns, dim=-1)  # (N, 2, 6)
    pick = _working_range(gx.reshape(-1), gy.reshape(-1), visible, range_m, band_m)
    return basis[pick].numpy() if bool(pick.any()) else np.zeros((0, 2, 6))


#: The small offset (display units: degrees, metres) by which the ground's motion is measured per axis.
_STEP_DISPLAY = {"deg": 0.1, "m": 0.02}


def _step(unit: str) -> float:
    """:data:`_STEP_DISPLAY` of ``unit`` in library units (radians, metres)."""
    return math.radians(_STEP_DISPLAY[unit]) if unit == "deg" else _STEP_DISPLAY[unit]


def _ground_grid(range_m: float, half_width_m: float, cell_m: float):
    """Ground cell centres from 30 m before to 30 m beyond ``range_m`` ahead (ego x, not behind the camera)
    and ``half_width_m`` to either side: ``xs`` (H,), ``ys`` (W,) and their (H, W) meshgrids, metres."""
    import torch

    xs = torch.arange(max(cell_m / 2, range_m - 30.0), range_m + 30.0 + 1e-9, cell_m, dtype=torch.float64)
    ys = torch.arange(-half_width_m + cell_m / 2, half_width_m, cell_m, dtype=torch.float64)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    return xs, ys, gx, gy


def _working_range(gx, gy, visible, range_m: float, band_m: float):
    """Which ground cells (at ``gx``, ``gy``, any equal shapes) the working range is read on: the visible ones
    within ``band_m`` of ``range_m`` ahead, or where none is, the visible ones within ``band_m`` of the range
    nearest to it (none where nothing is visible)."""
    import torch

    pick = visible & ((gx - range_m).abs() <= band_m)
    if not bool(pick.any()) and bool(visible.any()):
        rng = torch.sqrt(gx**2 + gy**2)
        dist = torch.where(visible, (rng - range_m).abs(), torch.full_like(rng, math.inf))
        pick = visible & (dist <= dist[visible].min() + band_m)
    return pick

"""Is this camera calibrated right? The absolute check from the model's own offsets, with a measured uncertainty.

The drift trackers answer "did the camera move during this log". The model answers more: each frame's offsets
estimate how far the camera has moved from the calibration it is handed, so over the reference window (the
start of the log, before any in-log drift) their median is the camera's offset from its calibration at the
time the log began. What that reading is worth is measured, not assumed: the checkpoint's error card
(:mod:`reco.model.card`) holds the model's log-level bias and spread per axis on held-out cameras. Per axis,
with ``e`` the reading less the bias and ``s`` its 1-sigma (the card's spread and the frames' own scatter):

* ``off``: ``|e| - k s > tolerance`` (the camera is off by more than the tolerance, with confidence);
* ``ok``: ``|e| + k s < tolerance`` (it is within the tolerance, with confidence);
* ``uncertain``: otherwise, and whenever there is no card or too few measured frames: an axis the model
  cannot resolve is never reported as ok.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from reco.geometry import AXES, AXIS_UNITS
from reco.model.card import DomainMatch

__all__ = ["AbsoluteCheckConfig", "AxisCheck", "CalibrationCheck", "check_calibration", "STATUSES"]

STATUSES = ("ok", "off", "uncertain")
_NAMES = tuple(f"{a}_{AXIS_UNITS[a]}" for a in AXES)


@dataclass(frozen=True)
class AbsoluteCheckConfig:
    """k_sigma: how many sigmas make "with confidence" (2: about 95 % one-sided per axis). min_frames: measured
    frames an axis needs before it is judged."""

    k_sigma: float = 2.0
    min_frames: int = 10


@dataclass(frozen=True)
class AxisCheck:
    value: float | None  # the camera's offset from its calibration, bias removed (deg / m); None: not measured
    sigma: float | None
    status: str
    tolerance: float

    def to_dict(self) -> dict[str, Any]:
        return {"value": self.value, "sigma": self.sigma, "status": self.status, "tolerance": self.tolerance}


@dataclass(frozen=True)
class CalibrationCheck:
    """The verdict on every axis; ``status`` is ``off`` if any axis is off, ``ok`` if every axis is ok,
    ``uncertain`` otherwise."""

    status: str
    source: str  # "model"
    domain: str | None  # the card's domain that judged the camera (None: no card)
    axes: dict[str, AxisCheck]
    frames: int
    reason: str | None = None

    @property
    def off_axes(self) -> list[str]:
        return [name for name, a in self.axes.items() if a.status == "off"]

    def offset_display(self) -> np.ndarray:
        """(6,) the offsets of the axes that are off (0 elsewhere): what a correction applies, deg / m."""
        return np.array([a.value if a.status == "off" else 0.0 for a in self.axes.values()], np.float64)

    def to_dict(self) -> dict[str, Any]:
        return {"status": self.status, "source": self.source, "domain": self.domain, "frames": self.frames,
                "reason": self.reason, "axes": {name: a.to_dict() for name, a in self.axes.items()}}


def check_calibration(readings: np.ndarray, tolerances: Mapping[str, float], domain: DomainMatch,
                      config: AbsoluteCheckConfig = AbsoluteCheckConfig()) -> CalibrationCheck:
    """The absolute check of one camera.

    Args:
        readings: (N, 6) the model's offsets of N frames (the mean of its near and far regions), deg / m;
            NaN where a frame has none.
        tolerances: axis name (``roll`` ... ``tz``) -> tolerance in deg / m (the trackers' own).
        domain: the model's error card domain that applies to the camera (:func:`reco.model.card.domain_for`;
            without one every axis is uncertain, with its reason).
    """
    readings = np.asarray(readings, np.float64).reshape(-1, 6)
    reason = domain.reason
    axes: dict[str, AxisCheck] = {}
    for i, (axis, name) in enumerate(zip(AXES, _NAMES)):
        tolerance = float(tolerances[axis])
        column = readings[:, i][np.isfinite(readings[:, i])]
        if domain.domain is None or len(column) < config.min_frames:
            axes[name] = AxisCheck(None if len(column) == 0 else float(np.median(column)), None, "uncertain",
                                   tolerance)
            continue
        error = domain.domain["axes"][name]
        value = float(np.median(column)) - float(error["bias"])
        # the frames' scatter about their median, as the standard error of that median (Gaussian efficiency)
        scatter = 1.4826 * float(np.median(np.abs(column - np.median(column))))
        sigma = math.hypot(float(error["sigma"]), math.sqrt(math.pi / 2.0) * scatter / math.sqrt(len(column)))
        k = config.k_sigma
        status = "off" if abs(value) - k * sigma > tolerance else "ok" if abs(value) + k * sigma < tolerance \
            else "uncertain"
        axes[name] = AxisCheck(value, sigma, status, tolerance)
    statuses = {a.status for a in axes.values()}
    status = "off" if "off" in statuses else "ok" if statuses == {"ok"} else "uncertain"
    if reason is None and len(readings) < config.min_frames:
        reason = f"only {len(readings)} measured frames (at least {config.min_frames} are needed)"
    return CalibrationCheck(status, "model", domain.name, axes, len(readings), reason)

"""Drift tracking: per-frame offsets of one camera -> persistent drift and transient jitter episodes, alerts.

``robust`` (medians, MAD, trimmed statistics, windows), ``tolerances`` (per-axis tolerances from the camera's
geometry; the only torch user), ``detectors`` (persistent, transient, alerts) and ``tracker``
(:class:`DriftTracker`, which composes them). The names below are the package's public interface.
"""

from reco_monitor.tracking.robust import nanmedian_columns
from reco_monitor.tracking.tolerances import (
    HEIGHT_FLOOR_M,
    ground_displacement_basis,
    height_floor_m,
    tolerances_from_geometry,
)
from reco_monitor.tracking.tracker import (
    REGIONS,
    DriftTracker,
    TrackedEpisode,
    TrackerAlert,
    TrackerConfig,
    reference_seconds,
)

__all__ = [
    "REGIONS",
    "TrackerConfig",
    "TrackedEpisode",
    "TrackerAlert",
    "DriftTracker",
    "reference_seconds",
    "tolerances_from_geometry",
    "ground_displacement_basis",
    "HEIGHT_FLOOR_M",
    "height_floor_m",
    "nanmedian_columns",
]

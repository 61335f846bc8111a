"""Classical (non-learned) pose-offset estimators and the fusion of several estimates."""

from reco_monitor.estimators.fusion import fuse
from reco_monitor.estimators.homography import (
    STATUSES,
    HomographyConfig,
    HomographyEstimate,
    HomographyEstimator,
    available_features,
)

__all__ = [
    "STATUSES",
    "HomographyConfig",
    "HomographyEstimate",
    "HomographyEstimator",
    "available_features",
    "fuse",
]

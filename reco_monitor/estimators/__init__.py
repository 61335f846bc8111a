"""Classical (non-learned) pose-offset estimators and their fusion with RECO's offsets."""

from reco_monitor.estimators.fused import FusedEstimator, FusionConfig, fuse
from reco_monitor.estimators.homography import (
    STATUSES,
    HomographyConfig,
    HomographyEstimate,
    HomographyEstimator,
    available_features,
)
from reco_monitor.estimators.masks import detection_boxes_2d

__all__ = [
    "STATUSES",
    "FusedEstimator",
    "FusionConfig",
    "HomographyConfig",
    "HomographyEstimate",
    "HomographyEstimator",
    "available_features",
    "detection_boxes_2d",
    "fuse",
]

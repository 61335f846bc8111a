"""Detection evaluation (pure numpy): exact rotated-box IoU and KITTI-style AP|R40."""

from reco.evaluation.iou import as_boxes, bev_polygon, iou_3d, rotated_bev_iou
from reco.evaluation.kitti import (
    AP_RULES,
    DEFAULT_AP_RULE,
    DEFAULT_IOU_THRESHOLDS,
    DEVKIT_SAMPLE_POINTS,
    DIFFICULTIES,
    METRICS,
    NUM_RECALL_POINTS,
    DetectionFrame,
    Difficulty,
    GroundTruthFrame,
    average_precision_r40,
    evaluate_detections,
)

__all__ = [
    "AP_RULES",
    "DEFAULT_AP_RULE",
    "DEFAULT_IOU_THRESHOLDS",
    "DEVKIT_SAMPLE_POINTS",
    "DIFFICULTIES",
    "METRICS",
    "NUM_RECALL_POINTS",
    "DetectionFrame",
    "Difficulty",
    "GroundTruthFrame",
    "as_boxes",
    "average_precision_r40",
    "bev_polygon",
    "evaluate_detections",
    "iou_3d",
    "rotated_bev_iou",
]

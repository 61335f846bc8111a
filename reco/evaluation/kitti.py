"""KITTI-style 3D / BEV detection AP|R40 for roadside data (pure numpy).

Protocol (``/work/shared/notes/datasets.md``, "Evaluation protocol"):

* **Difficulties** by 2D box height (pixels), occlusion level and truncation fraction:
  easy ``>= 40 px / occ 0 / trunc <= 0.15``, moderate ``>= 25 px / occ <= 1 / trunc <= 0.3``,
  hard ``>= 25 px / occ <= 2 / trunc <= 0.5``. A ground truth (GT) of the evaluated class that misses
  the difficulty is *ignored*: a detection matched to it is neither TP nor FP. A detection whose 2D box
  is lower than the difficulty's minimum height is ignored as well (detections without 2D boxes are
  never filtered). Other classes take no part in the evaluation of a class.
* **Matching**, per frame and class, as in the KITTI devkit: each GT is used at most once, a detection
  matches a GT when their IoU is strictly greater than the class threshold (devkit: ``overlap >
  min_overlap``), a valid GT is preferred over an ignored one, and among those the highest IoU wins.
  Detections are matched greedily in descending score order; ignored (too small) detections are
  matched only after all the others, and a *valid* GT they take is removed from the recall
  denominator (devkit: such a GT counts neither as TP nor as FN).
* **AP|R40**: the mean, over the 40 recall points ``1/40 .. 1``, of the interpolated precision
  (the highest precision reached at a recall >= the point), in percent.

Deliberate differences from the devkit: the minimum height is inclusive for GTs (a 40 px box is easy;
the devkit ignores GTs with ``height <= 40``), there are no DontCare regions and no "neighbouring"
classes (Van for Car, Person_sitting for Pedestrian): the project's data sources merge the subtypes
into ``reco.sample.CLASSES`` before evaluation.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from reco.evaluation.iou import as_boxes, iou_3d, rotated_bev_iou

__all__ = [
    "DEFAULT_IOU_THRESHOLDS",
    "DIFFICULTIES",
    "METRICS",
    "NUM_RECALL_POINTS",
    "Difficulty",
    "GroundTruthFrame",
    "DetectionFrame",
    "average_precision_r40",
    "evaluate_detections",
]

#: Matching IoU threshold per class (used for both the 3D and the BEV metric).
DEFAULT_IOU_THRESHOLDS: Mapping[str, float] = MappingProxyType(
    {"Car": 0.5, "Pedestrian": 0.25, "Cyclist": 0.25, "Big Vehicle": 0.5}
)
#: Number of recall points of AP|R40 (recall 0 excluded).
NUM_RECALL_POINTS = 40

_IOU_FUNCTIONS: Mapping[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = MappingProxyType(
    {"3d": iou_3d, "bev": rotated_bev_iou}
)
#: Overlap measures accepted by ``evaluate_detections``.
METRICS: tuple[str, ...] = tuple(_IOU_FUNCTIONS)


# --------------------------------------------------------------------------------------------------
# Difficulties
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Difficulty:
    """One KITTI difficulty level.

    Attributes:
        name: ``"easy"``, ``"moderate"`` or ``"hard"`` (the key in the result dict).
        min_height_px: minimum 2D box height ``ymax - ymin`` in pixels (inclusive).
        max_occlusion: highest occlusion level allowed (0 none, 1 up to 50 %, 2 over 50 %).
        max_truncation: highest truncation fraction allowed, in [0, 1] (inclusive).
    """

    name: str
    min_height_px: float
    max_occlusion: int
    max_truncation: float

    def valid_ground_truth(self, gt: GroundTruthFrame) -> np.ndarray:
        """(N,) bool: which GTs of the frame meet this difficulty (class not considered)."""
        return (
            (gt.heights_2d >= self.min_height_px)
            & (gt.occlusion <= self.max_occlusion)
            & (gt.truncation <= self.max_truncation)
        )

    def ignored_detections(self, det: DetectionFrame) -> np.ndarray:
        """(M,) bool: detections whose 2D box is too low for this difficulty (none without 2D boxes)."""
        if det.boxes_2d is None:
            return np.zeros(len(det), dtype=bool)
        return det.heights_2d < self.min_height_px


#: The three KITTI difficulties of the roadside protocol, in result order.
DIFFICULTIES: tuple[Difficulty, ...] = (
    Difficulty("easy", min_height_px=40.0, max_occlusion=0, max_truncation=0.15),
    Difficulty("moderate", min_height_px=25.0, max_occlusion=1, max_truncation=0.3),
    Difficulty("hard", min_height_px=25.0, max_occlusion=2, max_truncation=0.5),
)


# --------------------------------------------------------------------------------------------------
# Frame containers
# --------------------------------------------------------------------------------------------------


def _as_vector(values: Any, n: int, name: str) -> np.ndarray:
    """Finite float64 (n,) vector or ValueError."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from exc
    if arr.ndim != 1 or len(arr) != n:
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr


def _as_classes(values: Any, n: int, name: str) -> np.ndarray:
    """(n,) object array of strings or ValueError."""
    arr = np.asarray(values, dtype=object)
    if arr.ndim != 1 or len(arr) != n:
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if not all(isinstance(c, str) for c in arr):
        raise ValueError(f"{name} must hold class-name strings")
    return arr


def _as_boxes_2d(values: Any, n: int, name: str) -> np.ndarray:
    """Finite (n, 4) ``xmin, ymin, xmax, ymax`` with ``max >= min``, or ValueError."""
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from exc
    if arr.shape != (n, 4):
        raise ValueError(f"{name} must have shape ({n}, 4) = (xmin, ymin, xmax, ymax), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    if np.any(arr[:, 2] < arr[:, 0]) or np.any(arr[:, 3] < arr[:, 1]):
        raise ValueError(f"{name} has boxes with xmax < xmin or ymax < ymin")
    return arr


@dataclass(eq=False)
class GroundTruthFrame:
    """Annotations of one frame, validated.

    Attributes:
        boxes_3d: (N, 7) ``BOX_FIELDS`` boxes in the ego frame (metres, radians).
        classes: (N,) class names.
        boxes_2d: (N, 4) ``xmin, ymin, xmax, ymax`` in pixels (the visible box; its height sets the difficulty).
        truncation: (N,) fraction of the object outside the image, in [0, 1].
        occlusion: (N,) int occlusion level 0, 1 or 2.
    """

    boxes_3d: np.ndarray
    classes: np.ndarray
    boxes_2d: np.ndarray
    truncation: np.ndarray
    occlusion: np.ndarray

    def __post_init__(self) -> None:
        self.boxes_3d = as_boxes(self.boxes_3d, "ground truth boxes_3d")
        n = len(self.boxes_3d)
        self.classes = _as_classes(self.classes, n, "ground truth classes")
        self.boxes_2d = _as_boxes_2d(self.boxes_2d, n, "ground truth boxes_2d")
        self.truncation = _as_vector(self.truncation, n, "ground truth truncation")
        if np.any((self.truncation < 0.0) | (self.truncation > 1.0)):
            raise ValueError("ground truth truncation must lie in [0, 1]")
        occlusion = _as_vector(self.occlusion, n, "ground truth occlusion")
        if np.any((occlusion != np.round(occlusion)) | (occlusion < 0)):
            raise ValueError("ground truth occlusion must hold non-negative integer levels (0, 1, 2)")
        self.occlusion = occlusion.astype(np.int64)

    @classmethod
    def from_sample(cls, sample: Any) -> GroundTruthFrame:
        """Ground truth of a ``reco.sample.Sample`` (or any object with the same annotation attributes)."""
        try:
            return cls(
                boxes_3d=sample.boxes_3d,
                classes=sample.classes,
                boxes_2d=sample.boxes_2d,
                truncation=sample.truncation,
                occlusion=sample.occlusion,
            )
        except AttributeError as exc:
            raise ValueError(f"ground truth object lacks an annotation attribute: {exc}") from exc

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> GroundTruthFrame:
        """Ground truth from a dict with keys ``boxes_3d, classes, boxes_2d, truncation, occlusion``."""
        missing = {"boxes_3d", "classes", "boxes_2d", "truncation", "occlusion"} - set(data)
        if missing:
            raise ValueError(f"ground truth dict lacks keys {sorted(missing)}")
        return cls(data["boxes_3d"], data["classes"], data["boxes_2d"], data["truncation"], data["occlusion"])

    def __len__(self) -> int:
        return len(self.boxes_3d)

    @property
    def heights_2d(self) -> np.ndarray:
        """(N,) 2D box heights in pixels."""
        return self.boxes_2d[:, 3] - self.boxes_2d[:, 1]


@dataclass(eq=False)
class DetectionFrame:
    """Detections of one frame, validated.

    Attributes:
        boxes_3d: (M, 7) ``BOX_FIELDS`` boxes in the ego frame (metres, radians).
        scores: (M,) confidences; higher is more confident (any finite range).
        classes: (M,) class names.
        boxes_2d: optional (M, 4) ``xmin, ymin, xmax, ymax`` in pixels; when given, detections lower than a
            difficulty's minimum height are ignored at that difficulty.
    """

    boxes_3d: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    boxes_2d: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.boxes_3d = as_boxes(self.boxes_3d, "detection boxes_3d")
        n = len(self.boxes_3d)
        self.scores = _as_vector(self.scores, n, "detection scores")
        self.classes = _as_classes(self.classes, n, "detection classes")
        if self.boxes_2d is not None:
            self.boxes_2d = _as_boxes_2d(self.boxes_2d, n, "detection boxes_2d")

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> DetectionFrame:
        """Detections from a dict with keys ``boxes_3d, scores, classes`` and optionally ``boxes_2d``."""
        missing = {"boxes_3d", "scores", "classes"} - set(data)
        if missing:
            raise ValueError(f"detection dict lacks keys {sorted(missing)}")
        return cls(data["boxes_3d"], data["scores"], data["classes"], data.get("boxes_2d"))

    def __len__(self) -> int:
        return len(self.boxes_3d)

    @property
    def heights_2d(self) -> np.ndarray:
        """(M,) 2D box heights in pixels; raises ValueError when the detections have no 2D boxes."""
        if self.boxes_2d is None:
            raise ValueError("these detections have no 2D boxes")
        return self.boxes_2d[:, 3] - self.boxes_2d[:, 1]


def _as_ground_truth(gt: Any) -> GroundTruthFrame:
    if isinstance(gt, GroundTruthFrame):
        return gt
    if isinstance(gt, Mapping):
        return GroundTruthFrame.from_mapping(gt)
    return GroundTruthFrame.from_sample(gt)


def _as_detections(det: Any) -> DetectionFrame:
    if isinstance(det, DetectionFrame):
        return det
    if isinstance(det, Mapping):
        return DetectionFrame.from_mapping(det)
    try:
        return DetectionFrame(det.boxes_3d, det.scores, det.classes, getattr(det, "boxes_2d", None))
    except AttributeError as exc:
        raise ValueError(f"detection object lacks an attribute: {exc}") from exc


# --------------------------------------------------------------------------------------------------
# AP|R40
# --------------------------------------------------------------------------------------------------


def average_precision_r40(
    tp_flags_sorted: Sequence[bool] | np.ndarray,
    num_gt: int,
    scores_sorted: Sequence[float] | np.ndarray | None = None,
) -> float:
    """AP|R40 in percent from detections ranked by descending score.

    The precision/recall curve is traced over the ranked list: after the first ``k`` detections,
    ``precision = TP_k / k`` and ``recall = TP_k / num_gt``. This is the devkit's score-threshold sweep
    with every distinct score as a threshold (the devkit samples 41 of them), so when ``scores_sorted``
    is given, detections of equal score enter together and the curve is only read after the last of a
    tie; without scores the given order decides ties. The interpolated precision at recall point
    ``r = k / 40`` (k = 1..40) is the highest precision at any recall >= r (0 if r is never reached);
    AP is their mean.

    Args:
        tp_flags_sorted: (K,) bool, True for a true positive, in descending score order. Ignored
            detections must already be removed.
        num_gt: number of valid ground truths (the recall denominator), >= the number of TPs.
        scores_sorted: optional (K,) scores, non-increasing, used to group ties.

    Returns:
        AP in percent [0, 100]; NaN when ``num_gt`` is 0 (AP is undefined without ground truth).

    Raises:
        ValueError: malformed flags or scores, negative ``num_gt``, or more TPs than ``num_gt``.
    """
    flags = np.asarray(tp_flags_sorted)
    if flags.ndim != 1 or (flags.size and flags.dtype != np.bool_ and not np.isin(flags, (0, 1)).all()):
        raise ValueError("tp_flags_sorted must be a 1-D sequence of booleans")
    flags = flags.astype(bool)
    if isinstance(num_gt, bool) or int(num_gt) != num_gt or num_gt < 0:
        raise ValueError(f"num_gt must be a non-negative integer, got {num_gt!r}")
    num_gt = int(num_gt)
    cum_tp = np.cumsum(flags, dtype=np.int64)
    if len(flags) and cum_tp[-1] > num_gt:
        raise ValueError(f"{int(cum_tp[-1])} true positives exceed num_gt = {num_gt}")
    if num_gt == 0:
        return float("nan")
    if len(flags) == 0:
        return 0.0
    cum_det = np.arange(1, len(flags) + 1, dtype=np.int64)
    if scores_sorted is not None:
        scores = _as_vector(scores_sorted, len(flags), "scores_sorted")
        if np.any(np.diff(scores) > 0):
            raise ValueError("scores_sorted must be non-increasing (descending score order)")
        last_of_tie = np.append(scores[1:] != scores[:-1], True)
        cum_tp, cum_det = cum_tp[last_of_tie], cum_det[last_of_tie]
    precision = cum_tp / cum_det
    best_precision_beyond = np.maximum.accumulate(precision[::-1])[::-1]
    # First curve point whose recall reaches k/40, in exact integer arithmetic: 40 * TP >= k * num_gt.
    k = np.arange(1, NUM_RECALL_POINTS + 1, dtype=np.int64)
    first = np.searchsorted(NUM_RECALL_POINTS * cum_tp, k * num_gt, side="left")
    reached = first < len(cum_tp)
    interpolated = np.where(reached, best_precision_beyond[np.minimum(first, len(cum_tp) - 1)], 0.0)
    return float(100.0 * interpolated.mean())


# --------------------------------------------------------------------------------------------------
# Matching
# --------------------------------------------------------------------------------------------------


def _greedy_match(
    iou: np.ndarray, order: np.ndarray, gt_valid: np.ndarray, gt_taken: np.ndarray, threshold: float
) -> np.ndarray:
    """Match detections, in the given order, to untaken GTs with IoU > threshold.

    Args:
        iou: (M, N) detection x GT IoU; order: detection indices to match, in turn.
        gt_valid: (N,) bool, valid (True) or ignored GT; gt_taken: (N,) bool, updated in place.
        threshold: IoU a match must exceed.

    Returns:
        (M,) matched GT index per detection, -1 where unmatched or not in ``order``.
    """
    matched = np.full(len(iou), -1, dtype=np.int64)
    for d in order:
        candidates = ~gt_taken & (iou[d] > threshold)
        if not candidates.any():
            continue
        preferred = candidates & gt_valid
        pool = preferred if preferred.any() else candidates
        g = int(np.argmax(np.where(pool, iou[d], -np.inf)))
        gt_taken[g] = True
        matched[d] = g
    return matched


@dataclass
class _Tally:
    """Counted detections and GT counts of one (class, difficulty), pooled over frames."""

    scores: list[np.ndarray] = field(default_factory=list)
    is_tp: list[np.ndarray] = field(default_factory=list)
    num_valid_gt: int = 0
    num_absorbed_gt: int = 0

    def add_frame(
        self, iou: np.ndarray, scores: np.ndarray, det_ignored: np.ndarray, gt_valid: np.ndarray, threshold: float
    ) -> None:
        """Match one frame's detections and GTs of the class and record the outcome.

        Args:
            iou: (M, N) IoU; scores: (M,); det_ignored: (M,) bool; gt_valid: (N,) bool; threshold: IoU.
        """
        by_score = np.argsort(-scores, kind="stable")
        counted = by_score[~det_ignored[by_score]]
        too_small = by_score[det_ignored[by_score]]
        gt_taken = np.zeros(len(gt_valid), dtype=bool)
        matched = _greedy_match(iou, counted, gt_valid, gt_taken, threshold)
        absorbed = _greedy_match(iou, too_small, gt_valid, gt_taken, threshold)
        hit = matched[counted]
        is_tp = np.zeros(len(hit), dtype=bool)
        is_tp[hit >= 0] = gt_valid[hit[hit >= 0]]
        keep = is_tp | (hit < 0)  # detections matched to ignored GTs count neither as TP nor as FP
        self.scores.append(scores[counted][keep])
        self.is_tp.append(is_tp[keep])
        self.num_valid_gt += int(gt_valid.sum())
        taken_by_ignored = absorbed[too_small]
        self.num_absorbed_gt += int(gt_valid[taken_by_ignored[taken_by_ignored >= 0]].sum())

    def average_precision(self) -> float:
        """AP|R40 in percent; NaN without valid GT."""
        if self.num_valid_gt == 0:
            return float("nan")
        num_gt = self.num_valid_gt - self.num_absorbed_gt
        if num_gt == 0:  # every valid GT was taken by an ignored detection: no TP is possible
            return 0.0
        scores = np.concatenate(self.scores) if self.scores else np.zeros(0)
        is_tp = np.concatenate(self.is_tp) if self.is_tp else np.zeros(0, dtype=bool)
        order = np.argsort(-scores, kind="stable")
        return average_precision_r40(is_tp[order], num_gt, scores[order])


def _resolve_thresholds(classes: Sequence[str], iou_thresholds: Mapping[str, float] | None) -> dict[str, float]:
    """Per-class IoU thresholds: the defaults overridden by ``iou_thresholds``; validated."""
    merged = dict(DEFAULT_IOU_THRESHOLDS)
    if iou_thresholds is not None:
        merged.update(iou_thresholds)
    resolved = {}
    for cls in classes:
        if cls not in merged:
            raise ValueError(f"no IoU threshold for class {cls!r}; pass it in iou_thresholds")
        value = float(merged[cls])
        if not 0.0 <= value < 1.0:
            raise ValueError(f"IoU threshold of {cls!r} must lie in [0, 1), got {value}")
        resolved[cls] = value
    return resolved


def _unpack_pair(item: Any, index: int) -> tuple[GroundTruthFrame, DetectionFrame]:
    try:
        gt, det = item
    except (TypeError, ValueError) as exc:
        raise ValueError(f"frame {index} must be a (ground truth, detections) pair") from exc
    try:
        return _as_ground_truth(gt), _as_detections(det)
    except ValueError as exc:
        raise ValueError(f"frame {index}: {exc}") from exc


def evaluate_detections(
    frames: Iterable[tuple[Any, Any]],
    classes: Sequence[str] = ("Car", "Pedestrian", "Cyclist"),
    iou_thresholds: Mapping[str, float] | None = None,
    metric: str = "3d",
    difficulties: Sequence[Difficulty] = DIFFICULTIES,
) -> dict[str, dict[str, float]]:
    """KITTI-style AP|R40 per class and difficulty over a set of frames.

    Detections of all frames are pooled per (class, difficulty) and ranked by score before the
    precision/recall curve is traced (see ``average_precision_r40``); the matching rules are those of
    the module docstring.

    Args:
        frames: iterable of ``(gt, det)`` pairs. ``gt`` is a ``GroundTruthFrame``, a
            ``reco.sample.Sample`` (or any object with its annotation attributes) or a dict with keys
            ``boxes_3d (N, 7), classes (N,), boxes_2d (N, 4), truncation (N,), occlusion (N,)``. ``det`` is
            a ``DetectionFrame`` or a dict with ``boxes_3d (M, 7), scores (M,), classes (M,)`` and
            optionally ``boxes_2d (M, 4)``.
        classes: class names to evaluate (exact string match).
        iou_thresholds: per-class IoU thresholds overriding ``DEFAULT_IOU_THRESHOLDS``; a match needs
            IoU strictly above the threshold.
        metric: ``"3d"`` (3D IoU) or ``"bev"`` (ground-plane IoU).
        difficulties: difficulty levels, by default ``DIFFICULTIES`` (easy, moderate, hard).

    Returns:
        ``{class: {difficulty name: AP in percent}}``. The AP is NaN where the class has no valid GT
        at that difficulty in any frame (undefined, neither 0 nor 100).

    Raises:
        ValueError: unknown metric, a class without a threshold, a threshold outside [0, 1), or a
            malformed frame (the message names its index).
    """
    if metric not in _IOU_FUNCTIONS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    if isinstance(classes, str):
        raise ValueError("classes must be a sequence of class names, not a single string")
    classes = tuple(classes)
    if len(set(classes)) != len(classes):
        raise ValueError(f"classes contains duplicates: {classes}")
    names = [d.name for d in difficulties]
    if len(set(names)) != len(names):
        raise ValueError(f"difficulty names must be unique, got {names}")
    thresholds = _resolve_thresholds(classes, iou_thresholds)
    iou_fn = _IOU_FUNCTIONS[metric]
    tallies = {(cls, d.name): _Tally() for cls in classes for d in difficulties}

    for index, item in enumerate(frames):
        gt, det = _unpack_pair(item, index)
        gt_valid = {d.name: d.valid_ground_truth(gt) for d in difficulties}
        det_ignored = {d.name: d.ignored_detections(det) for d in difficulties}
        for cls in classes:
            gt_of_class = gt.classes == cls
            det_of_class = det.classes == cls
            if not (gt_of_class.any() or det_of_class.any()):
                continue
            iou = iou_fn(det.boxes_3d[det_of_class], gt.boxes_3d[gt_of_class])
            scores = det.scores[det_of_class]
            for d in difficulties:
                tallies[cls, d.name].add_frame(
                    iou, scores, det_ignored[d.name][det_of_class], gt_valid[d.name][gt_of_class], thresholds[cls]
                )

    return {cls: {d.name: tallies[cls, d.name].average_precision() for d in difficulties} for cls in classes}

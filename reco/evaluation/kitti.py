"""KITTI-style 3D / BEV detection AP|R40 for roadside data (pure numpy).

Protocol (``/work/shared/notes/datasets.md``, "Evaluation protocol"), following the KITTI devkit's
Python port (``kitti_object_eval_python`` in OpenPCDet / mmdetection3d, which BEVHeight and the RECO
paper's peers use):

* **Difficulties** by 2D box height (pixels), occlusion level and truncation fraction:
  easy ``> 40 px / occ 0 / trunc <= 0.15``, moderate ``> 25 px / occ <= 1 / trunc <= 0.3``,
  hard ``> 25 px / occ <= 2 / trunc <= 0.5``. A ground truth (GT) of the evaluated class that misses
  the difficulty is *ignored*: a detection matched to it is neither TP nor FP. As in the devkit, a GT
  exactly at the minimum height is ignored (``height <= min``) while a detection is ignored only when
  strictly lower (``height < min``; detections without 2D boxes are never filtered). Other classes
  take no part in the evaluation of a class.
* **Matching**, per frame and class: each GT is used at most once, a detection matches a GT when
  their IoU is strictly greater than the class threshold (devkit: ``overlap > min_overlap``), a valid
  GT is preferred over an ignored one, and among those the highest IoU wins. Detections are matched
  greedily in descending score order; ignored (too small) detections are matched only after all the
  others, and a *valid* GT they take counts neither as TP nor as FN (devkit rule).
* **AP|R40** in percent, by one of two rules (``AP_RULES``):

  - ``"devkit"`` (default; the rule behind the paper's and every peer's numbers): the devkit's
    sampled sweep, see ``average_precision_r40``. 41 score thresholds are picked among the true
    positives (the one nearest each recall point ``k/40``, and always the last one), precision is
    measured at those thresholds only, and AP is the mean over thresholds 1..40 of the best precision
    at that threshold or a later one (a missing threshold counts 0).
  - ``"exact-curve"``: the mean, over the 40 recall points ``1/40 .. 1``, of the interpolated
    precision of the exact precision/recall curve (the highest precision at any recall >= the point).
    Not the devkit's numbers: it scores 0 at a recall point beyond the reached recall, where the
    devkit may still count the precision at maximum recall.

Deliberate differences from the devkit: there are no DontCare regions and no "neighbouring" classes
(Van for Car, Person_sitting for Pedestrian): the project's data sources merge the subtypes into
``reco.sample.CLASSES`` before evaluation; a class without valid GT gets NaN, not 0; the matching is
done once per class rather than again at every sampled threshold (the devkit re-matches among the
detections above each threshold, which can differ in crowded scenes).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

import numpy as np

from reco.evaluation.iou import as_boxes, iou_3d, rotated_bev_iou

__all__ = [
    "AP_RULES",
    "DEFAULT_AP_RULE",
    "DEFAULT_IOU_THRESHOLDS",
    "DEVKIT_SAMPLE_POINTS",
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
#: Score thresholds the devkit samples (``N_SAMPLE_PTS``): recall 0, 1/40, .., 1; R40 drops the first.
DEVKIT_SAMPLE_POINTS = NUM_RECALL_POINTS + 1
#: AP|R40 rules: the devkit's sampled threshold sweep, or the exact precision/recall curve.
AP_RULES: tuple[str, ...] = ("devkit", "exact-curve")
#: The rule of the published numbers (the paper's and its peers').
DEFAULT_AP_RULE = "devkit"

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
        min_height_px: 2D box height ``ymax - ymin`` limit in pixels: a GT must be strictly taller,
            a detection strictly lower is ignored (both as in the devkit).
        max_occlusion: highest occlusion level allowed (0 none, 1 up to 50 %, 2 over 50 %).
        max_truncation: highest truncation fraction allowed, in [0, 1] (inclusive).
    """

    name: str
    min_height_px: float
    max_occlusion: int
    max_truncation: float

    def valid_ground_truth(self, gt: GroundTruthFrame) -> np.ndarray:
        """(N,) bool: which GTs of the frame meet this difficulty (class not considered).

        A GT exactly at ``min_height_px`` is ignored, as in the devkit (``height <= MIN_HEIGHT``).
        """
        return (
            (gt.heights_2d > self.min_height_px)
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


def _devkit_thresholds(tp_scores_desc: np.ndarray, num_gt: int) -> np.ndarray:
    """The devkit's sampled score thresholds (its ``get_thresholds``), at most ``DEVKIT_SAMPLE_POINTS``.

    Walking the true positives in descending score, the ``i``-th (0-based) reaches recall
    ``l = (i + 1) / num_gt`` and the next one would reach ``r = (i + 2) / num_gt``. With ``c`` the
    current sample point (0, then ``+= 1/40`` after each kept threshold), the score is kept when the
    TP is the one nearest ``c`` -- not ``r - c < c - l`` -- or is the last TP. The arithmetic is the
    devkit's (float64, ``c`` accumulated), so that ties at a sample point fall the same way.

    Args:
        tp_scores_desc: (T,) scores of the true positives, non-increasing.
        num_gt: the devkit's ``total_num_valid_gt`` (> 0).

    Returns:
        (S,) kept thresholds, S <= min(T, DEVKIT_SAMPLE_POINTS), non-increasing.
    """
    step = 1.0 / (DEVKIT_SAMPLE_POINTS - 1.0)
    last = len(tp_scores_desc) - 1
    current = 0.0
    kept = []
    for i, score in enumerate(tp_scores_desc.tolist()):
        l_recall = (i + 1) / num_gt
        r_recall = (i + 2) / num_gt if i < last else l_recall
        if (r_recall - current) < (current - l_recall) and i < last:
            continue
        kept.append(score)
        current += step
    return np.asarray(kept[:DEVKIT_SAMPLE_POINTS], dtype=np.float64)


def _ap_devkit(flags: np.ndarray, num_gt: int, scores: np.ndarray) -> float:
    """AP|R40 (percent) by the devkit's sampled sweep; see ``average_precision_r40``."""
    thresholds = _devkit_thresholds(scores[flags], num_gt)
    # Detections at or above each threshold (ties included): scores are non-increasing.
    counted = np.searchsorted(-scores, -thresholds, side="right")
    cum_tp = np.cumsum(flags, dtype=np.int64)
    precision = np.zeros(DEVKIT_SAMPLE_POINTS)
    precision[: len(thresholds)] = cum_tp[counted - 1] / counted
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    return float(100.0 * precision[1:].sum() / NUM_RECALL_POINTS)


def _ap_exact_curve(flags: np.ndarray, num_gt: int, scores: np.ndarray | None) -> float:
    """AP|R40 (percent) on the exact precision/recall curve; see ``average_precision_r40``."""
    cum_tp = np.cumsum(flags, dtype=np.int64)
    cum_det = np.arange(1, len(flags) + 1, dtype=np.int64)
    if scores is not None:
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


def average_precision_r40(
    tp_flags_sorted: Sequence[bool] | np.ndarray,
    num_gt: int,
    scores_sorted: Sequence[float] | np.ndarray | None = None,
    rule: str = DEFAULT_AP_RULE,
) -> float:
    """AP|R40 in percent from detections ranked by descending score.

    ``rule="devkit"`` (default) is the KITTI devkit's sampled sweep (``get_thresholds`` and
    ``get_mAP_R40`` of ``kitti_object_eval_python``):

    1. Sample thresholds among the TP scores: the TP nearest each recall point ``0, 1/40, ..``
       (nearest, so it may lie just below the point) and always the last TP (see
       ``_devkit_thresholds``); at most 41.
    2. Precision at threshold ``t`` = TP / detections among those scoring ``>= t`` (ties in score all
       enter); then ``p[i] = max(p[i:])`` over the sampled thresholds.
    3. AP = ``sum(p[1..40]) / 40``, a missing threshold counting 0.

    Thresholds are counted, not placed at recalls: the ``i``-th one stands for recall ``i/40`` even
    when it was reached elsewhere, so a threshold beyond the last recall point reached still scores
    the precision at maximum recall, and with fewer than 40 valid GTs every TP is a threshold (a
    perfect detector of 10 GTs scores 22.5, not 100). That is the devkit's behaviour, kept on purpose.

    ``rule="exact-curve"`` traces the whole curve: after the first ``k`` detections
    ``precision = TP_k / k`` and ``recall = TP_k / num_gt`` (read only after the last of a tie when
    ``scores_sorted`` is given); the interpolated precision at ``r = k / 40`` (k = 1..40) is the highest
    precision at any recall >= r (0 if r is never reached); AP is their mean. Not the published rule.

    Without ``scores_sorted`` the given order decides ties (every detection has its own score).

    Args:
        tp_flags_sorted: (K,) bool, True for a true positive, in descending score order. Ignored
            detections must already be removed.
        num_gt: number of valid ground truths: the recall denominator (exact curve) or the devkit's
            ``total_num_valid_gt`` (devkit), >= the number of TPs.
        scores_sorted: optional (K,) scores, non-increasing, used to group ties.
        rule: one of ``AP_RULES``.

    Returns:
        AP in percent [0, 100]; NaN when ``num_gt`` is 0 (AP is undefined without ground truth).

    Raises:
        ValueError: malformed flags or scores, negative ``num_gt``, more TPs than ``num_gt``, or an
            unknown rule.
    """
    if rule not in AP_RULES:
        raise ValueError(f"rule must be one of {AP_RULES}, got {rule!r}")
    flags = np.asarray(tp_flags_sorted)
    if flags.ndim != 1 or (flags.size and flags.dtype != np.bool_ and not np.isin(flags, (0, 1)).all()):
        raise ValueError("tp_flags_sorted must be a 1-D sequence of booleans")
    flags = flags.astype(bool)
    if isinstance(num_gt, bool) or int(num_gt) != num_gt or num_gt < 0:
        raise ValueError(f"num_gt must be a non-negative integer, got {num_gt!r}")
    num_gt = int(num_gt)
    num_tp = int(flags.sum())
    if num_tp > num_gt:
        raise ValueError(f"{num_tp} true positives exceed num_gt = {num_gt}")
    scores = None
    if scores_sorted is not None:
        scores = _as_vector(scores_sorted, len(flags), "scores_sorted")
        if np.any(np.diff(scores) > 0):
            raise ValueError("scores_sorted must be non-increasing (descending score order)")
    if num_gt == 0:
        return float("nan")
    if num_tp == 0:
        return 0.0
    if rule == "exact-curve":
        return _ap_exact_curve(flags, num_gt, scores)
    if scores is None:  # the given order decides: each detection its own (rank) score
        scores = -np.arange(len(flags), dtype=np.float64)
    return _ap_devkit(flags, num_gt, scores)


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

    def average_precision(self, rule: str) -> float:
        """AP|R40 in percent by ``rule`` (one of ``AP_RULES``); NaN without valid GT.

        The exact curve's recall denominator leaves out the valid GTs taken by ignored detections
        (they are neither TP nor FN); the devkit samples its thresholds against all valid GTs
        (its ``total_num_valid_gt``), so that rule gets the full count.
        """
        if self.num_valid_gt == 0:
            return float("nan")
        num_gt = self.num_valid_gt if rule == "devkit" else self.num_valid_gt - self.num_absorbed_gt
        if self.num_valid_gt == self.num_absorbed_gt:  # every valid GT taken by an ignored detection
            return 0.0
        scores = np.concatenate(self.scores) if self.scores else np.zeros(0)
        is_tp = np.concatenate(self.is_tp) if self.is_tp else np.zeros(0, dtype=bool)
        order = np.argsort(-scores, kind="stable")
        return average_precision_r40(is_tp[order], num_gt, scores[order], rule=rule)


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
    ap_rule: str = DEFAULT_AP_RULE,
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
        ap_rule: ``"devkit"`` (default: the KITTI devkit's sampled sweep, the published numbers' rule)
            or ``"exact-curve"``; see ``average_precision_r40``.

    Returns:
        ``{class: {difficulty name: AP in percent}}``. The AP is NaN where the class has no valid GT
        at that difficulty in any frame (undefined, neither 0 nor 100).

    Raises:
        ValueError: unknown metric or AP rule, a class without a threshold, a threshold outside
            [0, 1), or a malformed frame (the message names its index).
    """
    if metric not in _IOU_FUNCTIONS:
        raise ValueError(f"metric must be one of {METRICS}, got {metric!r}")
    if ap_rule not in AP_RULES:
        raise ValueError(f"ap_rule must be one of {AP_RULES}, got {ap_rule!r}")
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

    return {cls: {d.name: tallies[cls, d.name].average_precision(ap_rule) for d in difficulties} for cls in classes}

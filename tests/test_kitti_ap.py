"""KITTI-style AP|R40: the R40 helper, matching rules, difficulties, thresholds and input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from reco.evaluation import (
    DetectionFrame,
    GroundTruthFrame,
    average_precision_r40,
    evaluate_detections,
)
from reco.evaluation.iou import iou_3d
from reco.sample import Sample

CAR = (2.0, 1.5, 4.0)  # w, h, l
PEDESTRIAN = (0.6, 1.7, 0.6)


def obj(x, y=0.0, cls="Car", height_px=100.0, occlusion=0, truncation=0.0, size=None):
    """One annotated object: (box_3d, class, box_2d, truncation, occlusion)."""
    w, h, l = size if size is not None else (PEDESTRIAN if cls == "Pedestrian" else CAR)
    return (
        [x, y, h / 2.0, w, h, l, 0.0],
        cls,
        [100.0, 200.0, 150.0, 200.0 + height_px],
        truncation,
        occlusion,
    )


def gt_frame(*objects) -> dict:
    return {
        "boxes_3d": np.array([o[0] for o in objects], dtype=float).reshape(-1, 7),
        "classes": np.array([o[1] for o in objects], dtype=object),
        "boxes_2d": np.array([o[2] for o in objects], dtype=float).reshape(-1, 4),
        "truncation": np.array([o[3] for o in objects], dtype=float),
        "occlusion": np.array([o[4] for o in objects], dtype=int),
    }


def det_frame(*detections, with_2d=False) -> dict:
    """Detections as (object, score) pairs; the object's 2D box is attached when ``with_2d``."""
    frame = {
        "boxes_3d": np.array([o[0] for o, _ in detections], dtype=float).reshape(-1, 7),
        "scores": np.array([s for _, s in detections], dtype=float),
        "classes": np.array([o[1] for o, _ in detections], dtype=object),
    }
    if with_2d:
        frame["boxes_2d"] = np.array([o[2] for o, _ in detections], dtype=float).reshape(-1, 4)
    return frame


def ap(frames, cls="Car", **kwargs) -> dict[str, float]:
    return evaluate_detections(frames, classes=(cls,), **kwargs)[cls]


def all_equal(result: dict[str, float], value: float) -> bool:
    return all(v == pytest.approx(value) for v in result.values())


# -- average_precision_r40 ---------------------------------------------------------------------------


def test_r40_perfect_ranking_is_100_and_nothing_detected_is_0():
    assert average_precision_r40([True] * 5, 5) == pytest.approx(100.0)
    assert average_precision_r40([], 3) == 0.0
    assert average_precision_r40([False, False], 3) == 0.0


def test_r40_half_recall_at_full_precision_is_50():
    # Recall reaches 1/2 with precision 1: 20 of the 40 recall points have precision 1, the rest 0.
    assert average_precision_r40([True, True], 4) == pytest.approx(50.0)


def test_r40_interpolates_with_the_best_precision_at_higher_recall():
    # TP, FP, TP over 2 GT: (r=1/2, p=1), (r=1/2, p=1/2), (r=1, p=2/3) -> 20 points at 1, 20 at 2/3.
    assert average_precision_r40([True, False, True], 2) == pytest.approx(100.0 * (20 + 40 / 3) / 40)
    # FP first: (r=0, p=0), (1/2, 1/2), (1, 2/3) -> every point interpolates to 2/3.
    assert average_precision_r40([False, True, True], 2) == pytest.approx(100.0 * 2 / 3)


def test_r40_recall_points_are_exact_fractions():
    # 1 of 3 GT found: recall 1/3 covers the points 1/40 .. 13/40 (13/40 = 0.325 < 1/3 < 14/40).
    assert average_precision_r40([True], 3) == pytest.approx(100.0 * 13 / 40)


def test_r40_ties_in_score_enter_together_whatever_their_order():
    tp_first = average_precision_r40([True, False], 1, scores_sorted=[0.5, 0.5])
    fp_first = average_precision_r40([False, True], 1, scores_sorted=[0.5, 0.5])
    assert tp_first == fp_first == pytest.approx(50.0)
    assert average_precision_r40([True, False], 1) == pytest.approx(100.0)  # order decides without scores


def test_r40_without_ground_truth_is_nan():
    assert math.isnan(average_precision_r40([], 0))


@pytest.mark.parametrize(
    "flags, num_gt, scores, message",
    [
        ([True, True], 1, None, "exceed num_gt"),
        ([True], -1, None, "non-negative integer"),
        ([True], 1.5, None, "non-negative integer"),
        ([[True]], 1, None, "1-D"),
        ([0.3], 1, None, "booleans"),
        ([True, False], 1, [0.1, 0.9], "non-increasing"),
        ([True, False], 1, [0.9], "shape"),
    ],
)
def test_r40_rejects_malformed_input(flags, num_gt, scores, message):
    with pytest.raises(ValueError, match=message):
        average_precision_r40(flags, num_gt, scores)


# -- evaluate_detections: basics -----------------------------------------------------------------------


def test_perfect_detections_give_100_at_every_difficulty():
    objects = [obj(10.0), obj(20.0, 5.0), obj(30.0, -4.0)]
    frames = [(gt_frame(*objects), det_frame(*[(o, 0.9 - 0.1 * i) for i, o in enumerate(objects)]))] * 3
    result = evaluate_detections(frames, classes=("Car",))
    assert set(result) == {"Car"} and set(result["Car"]) == {"easy", "moderate", "hard"}
    assert all_equal(result["Car"], 100.0)


def test_no_detections_give_0():
    frames = [(gt_frame(obj(10.0), obj(20.0)), det_frame())]
    assert all_equal(ap(frames), 0.0)


def test_half_the_ground_truth_found_with_perfect_precision_gives_50():
    objects = [obj(10.0), obj(20.0), obj(30.0), obj(40.0)]
    frames = [(gt_frame(*objects), det_frame((objects[0], 0.9), (objects[2], 0.8)))]
    assert all_equal(ap(frames), 50.0)


def test_false_positives_ranked_above_true_positives_cost_the_computed_amount():
    a, b = obj(10.0), obj(20.0)
    ghost = obj(50.0)  # no ground truth there
    gt = gt_frame(a, b)
    fp_between = [(gt, det_frame((a, 0.9), (ghost, 0.8), (b, 0.7)))]
    fp_on_top = [(gt, det_frame((ghost, 0.95), (a, 0.9), (b, 0.7)))]
    fp_last = [(gt, det_frame((a, 0.9), (b, 0.7), (ghost, 0.1)))]
    assert all_equal(ap(fp_between), 100.0 * (20 + 40 / 3) / 40)  # 83.33
    assert all_equal(ap(fp_on_top), 100.0 * 2 / 3)  # 66.67
    assert all_equal(ap(fp_last), 100.0)  # below the last TP it costs nothing


def test_detections_are_ranked_over_all_frames_together():
    a = obj(10.0)
    frames = [
        (gt_frame(), det_frame((obj(30.0), 0.9))),  # an FP in a frame without objects
        (gt_frame(a), det_frame((a, 0.8))),
    ]
    assert all_equal(ap(frames), 50.0)
    frames[0] = (gt_frame(), det_frame((obj(30.0), 0.7)))  # the same FP ranked below the TP
    assert all_equal(ap(frames), 100.0)


def test_each_ground_truth_is_matched_once():
    a, b = obj(10.0), obj(20.0)
    frames = [(gt_frame(a, b), det_frame((a, 0.9), (a, 0.8), (b, 0.7)))]  # the duplicate of a is an FP
    assert all_equal(ap(frames), 100.0 * (20 + 40 / 3) / 40)


def test_a_class_without_valid_ground_truth_is_nan_not_0_or_100():
    frames = [(gt_frame(obj(10.0)), det_frame((obj(10.0), 0.9)))]
    result = evaluate_detections(frames, classes=("Car", "Pedestrian", "Cyclist"))
    assert all_equal(result["Car"], 100.0)
    assert all(math.isnan(v) for v in result["Pedestrian"].values())
    assert all(math.isnan(v) for v in result["Cyclist"].values())
    # Only moderately visible cars: easy is undefined, the others are measured.
    small = [(gt_frame(obj(10.0, height_px=30.0)), det_frame())]
    result = ap(small)
    assert math.isnan(result["easy"]) and result["moderate"] == 0.0 and result["hard"] == 0.0


def test_empty_frames_give_nan_everywhere():
    result = evaluate_detections([], classes=("Car", "Big Vehicle"))
    assert all(math.isnan(v) for per_class in result.values() for v in per_class.values())


# -- difficulties and ignored objects ----------------------------------------------------------------


def test_detection_of_an_ignored_ground_truth_is_no_fp_at_easy_but_a_tp_at_hard():
    big = obj(10.0, height_px=100.0)
    small = obj(30.0, height_px=30.0)  # too small for easy (40 px), fine for moderate / hard
    frames = [(gt_frame(big, small), det_frame((small, 0.9), (big, 0.5)))]
    result = ap(frames)
    assert result["easy"] == pytest.approx(100.0)  # would be 50 if the top detection counted as FP
    assert result["hard"] == pytest.approx(100.0)  # both valid, both found
    missed = [(gt_frame(big, small), det_frame((big, 0.5)))]
    assert ap(missed)["hard"] == pytest.approx(50.0)  # so at hard the small one really is a TP


@pytest.mark.parametrize(
    "kwargs, valid_at",
    [
        ({"occlusion": 1}, ("moderate", "hard")),
        ({"occlusion": 2}, ("hard",)),
        ({"truncation": 0.2}, ("moderate", "hard")),
        ({"truncation": 0.4}, ("hard",)),
        ({"truncation": 1.0}, ()),  # DAIR's truncated objects: ignored everywhere
        ({"height_px": 20.0}, ()),
        ({"height_px": 40.0}, ("easy", "moderate", "hard")),  # minimum height is inclusive
        ({"height_px": 39.5}, ("moderate", "hard")),
    ],
)
def test_difficulty_thresholds(kwargs, valid_at):
    ref = obj(10.0)  # always valid, found with the lower score
    probe = obj(30.0, **kwargs)
    result = ap([(gt_frame(ref, probe), det_frame((probe, 0.9), (ref, 0.5)))])
    for name, value in result.items():
        # valid: both found -> 100; ignored: the probe's detection is absorbed -> still 100 ...
        assert value == pytest.approx(100.0)
    missed = ap([(gt_frame(ref, probe), det_frame((ref, 0.5)))])
    for name, value in missed.items():
        # ... but when the probe is missed, it costs recall only where it is valid.
        assert value == pytest.approx(50.0 if name in valid_at else 100.0), name


def test_detections_with_a_too_small_2d_box_are_ignored_only_when_2d_boxes_are_given():
    a = obj(10.0)
    ghost = obj(50.0, height_px=30.0)  # a false detection whose 2D box is 30 px tall
    gt = gt_frame(a)
    with_boxes = ap([(gt, det_frame((ghost, 0.9), (a, 0.5), with_2d=True))])
    assert with_boxes["easy"] == pytest.approx(100.0)  # below 40 px: ignored at easy
    assert with_boxes["moderate"] == pytest.approx(50.0)  # tall enough for moderate: an FP
    without_boxes = ap([(gt, det_frame((ghost, 0.9), (a, 0.5)))])
    assert all_equal(without_boxes, 50.0)  # no 2D boxes: nothing is filtered


def test_a_valid_ground_truth_taken_only_by_an_ignored_detection_leaves_the_recall_denominator():
    a, b = obj(10.0), obj(20.0)
    b_small_2d = obj(20.0, height_px=30.0)  # detection of b whose predicted 2D box is too small for easy
    frames = [(gt_frame(a, b), det_frame((a, 0.9), (b_small_2d, 0.8), with_2d=True))]
    result = ap(frames)
    assert result["easy"] == pytest.approx(100.0)  # b counts neither as TP nor as FN (devkit rule)
    assert result["hard"] == pytest.approx(100.0)


def test_a_detection_prefers_a_valid_ground_truth_over_an_ignored_one():
    valid = obj(10.0)
    hidden = obj(10.5, occlusion=2)  # overlaps `valid`, ignored at easy
    det = obj(10.3)  # IoU 0.86 with valid, 0.9 with hidden
    frames = [(gt_frame(valid, hidden), det_frame((det, 0.9)))]
    assert ap(frames)["easy"] == pytest.approx(100.0)


# -- IoU thresholds, metrics and classes ---------------------------------------------------------------


def shifted_to_iou(target: float, length: float) -> float:
    """Shift along the box length giving IoU ``target`` for equal boxes: (l - d) / (l + d) = target."""
    return length * (1.0 - target) / (1.0 + target)


def test_the_class_iou_threshold_is_respected():
    gt_box = obj(10.0)
    near = obj(10.0 + shifted_to_iou(0.45, CAR[2]))
    assert iou_3d(np.array([gt_box[0]]), np.array([near[0]]))[0, 0] == pytest.approx(0.45)
    frames = [(gt_frame(gt_box), det_frame((near, 0.9)))]
    assert all_equal(ap(frames), 0.0)  # Car needs IoU > 0.5
    assert all_equal(ap(frames, iou_thresholds={"Car": 0.25}), 100.0)  # the Pedestrian threshold

    ped = obj(10.0, cls="Pedestrian")
    ped_near = obj(10.0 + shifted_to_iou(0.45, PEDESTRIAN[2]), cls="Pedestrian")
    assert all_equal(ap([(gt_frame(ped), det_frame((ped_near, 0.9)))], cls="Pedestrian"), 100.0)


def test_bev_metric_ignores_a_height_error_that_fails_the_3d_metric():
    gt_box = obj(10.0)
    lifted = list(gt_box)
    lifted[0] = list(gt_box[0])
    lifted[0][2] += 1.0  # 1 m too high: 3D IoU 0.5 / 2.5 = 0.2, BEV IoU 1
    frames = [(gt_frame(gt_box), det_frame((tuple(lifted), 0.9)))]
    assert all_equal(ap(frames, metric="3d"), 0.0)
    assert all_equal(ap(frames, metric="bev"), 100.0)


def test_classes_are_evaluated_separately():
    car, ped = obj(10.0), obj(30.0, 5.0, cls="Pedestrian")
    car_on_ped = (ped[0], "Car", ped[2], 0.0, 0)  # a pedestrian mislabelled as Car
    frames = [(gt_frame(car, ped), det_frame((car_on_ped, 0.95), (car, 0.9), (ped, 0.8)))]
    result = evaluate_detections(frames, classes=("Car", "Pedestrian", "Cyclist"))
    assert all_equal(result["Car"], 50.0)  # the mislabelled one is a Car FP above the Car TP
    assert all_equal(result["Pedestrian"], 100.0)  # and does not touch the Pedestrian evaluation
    assert all(math.isnan(v) for v in result["Cyclist"].values())


def test_big_vehicle_has_a_default_threshold():
    truck = obj(10.0, cls="Big Vehicle", size=(2.5, 3.5, 10.0))
    result = evaluate_detections([(gt_frame(truck), det_frame((truck, 0.9)))], classes=("Big Vehicle",))
    assert all_equal(result["Big Vehicle"], 100.0)


# -- containers and input checks -----------------------------------------------------------------------


def test_ground_truth_from_a_sample_and_typed_frames_are_accepted():
    a, b = obj(10.0), obj(20.0, height_px=30.0)
    annotations = gt_frame(a, b)
    sample = Sample(image=np.zeros((4, 4, 3), dtype=np.uint8), K=np.eye(3), T_nominal=np.eye(4), **annotations)
    gt = GroundTruthFrame.from_sample(sample)
    assert len(gt) == 2 and gt.occlusion.dtype == np.int64
    np.testing.assert_allclose(gt.heights_2d, [100.0, 30.0])
    det = DetectionFrame(boxes_3d=[a[0]], scores=[0.9], classes=["Car"])
    result = ap([(gt, det)])
    assert result["easy"] == pytest.approx(100.0) and result["hard"] == pytest.approx(50.0)
    assert ap([(sample, det)]) == result  # a Sample can be passed directly


@pytest.mark.parametrize(
    "change, message",
    [
        ({"boxes_3d": np.zeros((1, 6))}, r"shape \(N, 7\)"),
        ({"classes": np.array(["Car", "Car"], dtype=object)}, "classes"),
        ({"classes": np.array([3], dtype=object)}, "strings"),
        ({"boxes_2d": np.array([[0.0, 50.0, 10.0, 40.0]])}, "ymax < ymin"),
        ({"truncation": np.array([1.5])}, r"\[0, 1\]"),
        ({"occlusion": np.array([0.5])}, "integer"),
        ({"truncation": np.array([np.nan])}, "non-finite"),
    ],
)
def test_malformed_ground_truth_raises(change, message):
    gt = {**gt_frame(obj(10.0)), **change}
    with pytest.raises(ValueError, match=message):
        evaluate_detections([(gt, det_frame())])


def test_malformed_detections_and_arguments_raise():
    gt = gt_frame(obj(10.0))
    good = det_frame((obj(10.0), 0.9))
    with pytest.raises(ValueError, match="frame 0.*scores"):
        evaluate_detections([(gt, {**good, "scores": np.array([np.nan])})])
    with pytest.raises(ValueError, match="lacks keys"):
        evaluate_detections([(gt, {"boxes_3d": good["boxes_3d"]})])
    with pytest.raises(ValueError, match="pair"):
        evaluate_detections([gt])
    with pytest.raises(ValueError, match="metric"):
        evaluate_detections([(gt, good)], metric="2d")
    with pytest.raises(ValueError, match="no IoU threshold"):
        evaluate_detections([(gt, good)], classes=("Tram",))
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        evaluate_detections([(gt, good)], iou_thresholds={"Car": 1.5})
    with pytest.raises(ValueError, match="single string"):
        evaluate_detections([(gt, good)], classes="Car")

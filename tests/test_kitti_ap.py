"""KITTI-style AP|R40: the R40 helper, matching rules, difficulties, thresholds and input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from reco.evaluation import (
    AP_RULES,
    DEFAULT_AP_RULE,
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
    """AP per difficulty of one class, on the exact curve unless ``ap_rule`` says otherwise.

    The matching and difficulty tests use a handful of GTs, where the exact curve gives readable values
    (100, 50, ...); the devkit's sampled rule needs about 40 GTs to come near them and has its own tests.
    """
    kwargs.setdefault("ap_rule", "exact-curve")
    return evaluate_detections(frames, classes=(cls,), **kwargs)[cls]


def all_equal(result: dict[str, float], value: float) -> bool:
    return all(v == pytest.approx(value) for v in result.values())


# -- average_precision_r40, devkit rule (the default) -----------------------------------------------------
# Expected values worked by hand from the devkit's definition (kitti_object_eval_python): get_thresholds
# keeps the TP nearest each sample point c = 0, 1/40, .. (skipped when (r - c) < (c - l) with
# l = (i+1)/num_gt, r = (i+2)/num_gt) and always the last TP; precision at a kept threshold counts every
# detection scoring >= it; p[i] = max(p[i:]); AP = sum(p[1..40]) / 40.


def test_devkit_rule_is_the_default():
    assert DEFAULT_AP_RULE == "devkit" and set(AP_RULES) == {"devkit", "exact-curve"}
    flags = [True, False, True, True]
    assert average_precision_r40(flags, 4) == average_precision_r40(flags, 4, rule="devkit")


def test_devkit_perfect_ranking_reaches_100_only_with_enough_ground_truth():
    # 80 GT: the TP at l = k/40 is kept for every k = 0..40 -> 41 thresholds at precision 1.
    assert average_precision_r40([True] * 80, 80) == pytest.approx(100.0, abs=0.01)
    # 41 GT: every TP is kept (l >= c throughout) -> again 41 thresholds.
    assert average_precision_r40([True] * 41, 41) == pytest.approx(100.0, abs=0.01)
    # 40 GT: 40 thresholds, indices 0..39; R40 sums 1..39 -> 39/40.
    assert average_precision_r40([True] * 40, 40) == pytest.approx(97.5, abs=0.01)
    # 10 GT: 10 thresholds -> 9/40. The devkit's known small-set behaviour, reproduced.
    assert average_precision_r40([True] * 10, 10) == pytest.approx(22.5, abs=0.01)
    assert average_precision_r40([], 3) == 0.0 and average_precision_r40([False, False], 3) == 0.0


def test_devkit_counts_the_last_tp_when_recall_stops_short():
    # 61 of 80 GT found, no FP: kept i = 2k - 1 for k = 0..30 (l = k/40), then the last TP (i = 60,
    # l = 0.7625) is kept as threshold 31 -> 31 of the 40 points at precision 1.
    assert average_precision_r40([True] * 61, 80) == pytest.approx(77.5, abs=0.01)
    # The exact curve reaches 0.7625 < 31/40: only 30 points.
    assert average_precision_r40([True] * 61, 80, rule="exact-curve") == pytest.approx(75.0, abs=0.01)


def test_devkit_takes_the_tp_nearest_each_recall_point_even_below_it():
    # 56 GT; ranked TP TP TP TP FP TP. Kept: i = 0, 1, 2 (l >= c), i = 3 for c = 0.075 (l = 4/56 = 0.0714,
    # nearer than 5/56 = 0.0893), i = 4 as the last. Precisions 1, 1, 1, 1, 5/6 (the FP counts at the
    # last threshold) -> (1 + 1 + 1 + 5/6) / 40.
    flags = [True, True, True, True, False, True]
    assert average_precision_r40(flags, 56) == pytest.approx(100.0 * (3 + 5 / 6) / 40, abs=0.01)  # 9.58
    # Exact curve: points 1/40 and 2/40 at precision 1; 3/40 = 0.075 only reached at 5/56 (p = 5/6).
    assert average_precision_r40(flags, 56, rule="exact-curve") == pytest.approx(
        100.0 * (2 + 5 / 6) / 40, abs=0.01
    )  # 7.08


def test_devkit_measures_precision_only_at_the_sampled_thresholds():
    # 4 GT, TP FP TP TP: all three TPs are kept; precisions 1/1, 2/3, 3/4 -> max-suffix 1, 3/4, 3/4;
    # R40 sums indices 1 and 2: 1.5 / 40.
    assert average_precision_r40([True, False, True, True], 4) == pytest.approx(3.75, abs=0.01)
    # An FP after the last TP is below every threshold: it costs nothing.
    assert average_precision_r40([True, False, True, True, False], 4) == pytest.approx(3.75, abs=0.01)


def test_devkit_ties_in_score_enter_together_whatever_their_order():
    # 4 GT; scores 0.9 (TP), 0.8 and 0.8 (one TP, one FP): thresholds 0.9 and 0.8; at 0.8 three
    # detections count, two TPs -> p = [1, 2/3]; R40 = (2/3) / 40.
    expected = 100.0 * (2 / 3) / 40  # 1.67
    tp_first = average_precision_r40([True, True, False], 4, scores_sorted=[0.9, 0.8, 0.8])
    fp_first = average_precision_r40([True, False, True], 4, scores_sorted=[0.9, 0.8, 0.8])
    assert tp_first == pytest.approx(expected, abs=0.01) and fp_first == pytest.approx(expected, abs=0.01)
    # Two tied TPs and a tied FP: thresholds 0.9, 0.7, 0.7; at 0.7 all four count -> p = [1, 3/4, 3/4].
    tied = average_precision_r40([True, True, False, True], 4, scores_sorted=[0.9, 0.7, 0.7, 0.7])
    assert tied == pytest.approx(100.0 * 1.5 / 40, abs=0.01)  # 3.75
    # Without scores the order decides: the FP ranked below the second TP is not counted.
    assert average_precision_r40([True, True, False], 4) == pytest.approx(2.5, abs=0.01)


def test_r40_rejects_an_unknown_rule():
    with pytest.raises(ValueError, match="rule must be one of"):
        average_precision_r40([True], 1, rule="voc")


# -- average_precision_r40, exact-curve rule ----------------------------------------------------------------


def exact(flags, num_gt, scores=None) -> float:
    return average_precision_r40(flags, num_gt, scores, rule="exact-curve")


def test_r40_perfect_ranking_is_100_and_nothing_detected_is_0():
    assert exact([True] * 5, 5) == pytest.approx(100.0)
    assert exact([], 3) == 0.0
    assert exact([False, False], 3) == 0.0


def test_r40_half_recall_at_full_precision_is_50():
    # Recall reaches 1/2 with precision 1: 20 of the 40 recall points have precision 1, the rest 0.
    assert exact([True, True], 4) == pytest.approx(50.0)


def test_r40_interpolates_with_the_best_precision_at_higher_recall():
    # TP, FP, TP over 2 GT: (r=1/2, p=1), (r=1/2, p=1/2), (r=1, p=2/3) -> 20 points at 1, 20 at 2/3.
    assert exact([True, False, True], 2) == pytest.approx(100.0 * (20 + 40 / 3) / 40)
    # FP first: (r=0, p=0), (1/2, 1/2), (1, 2/3) -> every point interpolates to 2/3.
    assert exact([False, True, True], 2) == pytest.approx(100.0 * 2 / 3)


def test_r40_recall_points_are_exact_fractions():
    # 1 of 3 GT found: recall 1/3 covers the points 1/40 .. 13/40 (13/40 = 0.325 < 1/3 < 14/40).
    assert exact([True], 3) == pytest.approx(100.0 * 13 / 40)


def test_r40_ties_in_score_enter_together_whatever_their_order():
    tp_first = exact([True, False], 1, [0.5, 0.5])
    fp_first = exact([False, True], 1, [0.5, 0.5])
    assert tp_first == fp_first == pytest.approx(50.0)
    assert exact([True, False], 1) == pytest.approx(100.0)  # order decides without scores


def test_r40_without_ground_truth_is_nan():
    assert math.isnan(average_precision_r40([], 0))
    assert math.isnan(exact([], 0))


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
    result = evaluate_detections(frames, classes=("Car",), ap_rule="exact-curve")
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
    result = evaluate_detections(frames, classes=("Car", "Pedestrian", "Cyclist"), ap_rule="exact-curve")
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
        ({"height_px": 40.1}, ("easy", "moderate", "hard")),
        ({"height_px": 40.0}, ("moderate", "hard")),  # exactly at the minimum: ignored (devkit)
        ({"height_px": 25.0}, ()),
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
    result = evaluate_detections(frames, classes=("Car", "Pedestrian", "Cyclist"), ap_rule="exact-curve")
    assert all_equal(result["Car"], 50.0)  # the mislabelled one is a Car FP above the Car TP
    assert all_equal(result["Pedestrian"], 100.0)  # and does not touch the Pedestrian evaluation
    assert all(math.isnan(v) for v in result["Cyclist"].values())


def test_big_vehicle_has_a_default_threshold():
    truck = obj(10.0, cls="Big Vehicle", size=(2.5, 3.5, 10.0))
    result = evaluate_detections([(gt_frame(truck), det_frame((truck, 0.9)))], classes=("Big Vehicle",),
                                  ap_rule="exact-curve")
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
    with pytest.raises(ValueError, match="ap_rule"):
        evaluate_detections([(gt, good)], ap_rule="voc")


# -- evaluate_detections with the devkit rule (the default) ------------------------------------------------


def test_devkit_default_ignores_ground_truth_exactly_at_the_height_limits():
    # 80 frames, each with a reference car (found) and a probe exactly 40 px tall (missed).
    ref, probe = obj(10.0), obj(30.0, height_px=40.0)
    frames = [(gt_frame(ref, probe), det_frame((ref, 0.5 + i / 1000))) for i in range(80)]
    result = evaluate_detections(frames, classes=("Car",))["Car"]
    # easy: the probe is ignored (devkit: height <= 40) -> 80 of 80 found, 41 thresholds at precision 1.
    assert result["easy"] == pytest.approx(100.0, abs=0.01)
    # moderate / hard: the probe is valid -> 80 of 160; kept i = 4k - 1 (l = k/40) for k = 0..20 -> 20/40.
    assert result["moderate"] == pytest.approx(50.0, abs=0.01)
    assert result["hard"] == pytest.approx(50.0, abs=0.01)
    # A probe exactly 25 px tall is ignored at every difficulty.
    frames = [(gt_frame(ref, obj(30.0, height_px=25.0)), det_frame((ref, 0.5)))] * 80
    assert all_equal(evaluate_detections(frames, classes=("Car",))["Car"], 100.0)


def test_devkit_default_keeps_a_detection_exactly_at_the_height_limit():
    # A false detection 40 px tall is not ignored at easy (devkit: a detection is ignored below 40 px).
    a, ghost = obj(10.0), obj(50.0, height_px=40.0)
    frames = [(gt_frame(a), det_frame((ghost, 0.9), (a, 0.5), with_2d=True))]
    assert ap(frames)["easy"] == pytest.approx(50.0)


def test_devkit_default_pools_frames_with_ties_and_recall_short_of_1():
    # 80 frames, one car each; 61 found at score 0.7 (ties) plus one FP at 0.7 in the last frame.
    # Thresholds: all 0.7 (the TP scores); kept i = 2k - 1 for k = 0..30 and the last TP -> 32 thresholds,
    # each counting all 62 detections at >= 0.7: precision 61/62 -> 31 of the 40 points at 61/62.
    car, ghost = obj(10.0), obj(60.0)
    found = [(gt_frame(car), det_frame((car, 0.7))) for _ in range(60)]
    last = [(gt_frame(car), det_frame((car, 0.7), (ghost, 0.7)))]
    missed = [(gt_frame(car), det_frame()) for _ in range(19)]
    result = evaluate_detections(found + last + missed, classes=("Car",))["Car"]
    assert all_equal(result, 100.0 * 31 * (61 / 62) / 40)  # 76.25
    # The exact curve reads the tie as one point (recall 61/80, precision 61/62) and reaches 30 points.
    exact_result = ap(found + last + missed)
    assert all_equal(exact_result, 100.0 * 30 * (61 / 62) / 40)  # 73.79

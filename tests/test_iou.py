"""Exact rotated-box IoU: hand-computed cases, invariances, an independent reference and input checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from reco.evaluation.iou import bev_polygon, iou_3d, rotated_bev_iou, rotated_bev_iou_pairs


def box(x=0.0, y=0.0, z=0.0, w=2.0, h=1.5, l=4.0, yaw=0.0) -> np.ndarray:
    """One (1, 7) box in BOX_FIELDS order."""
    return np.array([[x, y, z, w, h, l, yaw]], dtype=np.float64)


def shoelace(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def reference_bev_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Scalar Sutherland-Hodgman clipping of a's rectangle by b's: an independent algorithm."""
    subject = [tuple(p) for p in bev_polygon(a[None])[0]]
    clip = bev_polygon(b[None])[0]
    for k in range(4):
        c0, c1 = clip[k], clip[(k + 1) % 4]

        def side(p):
            return (c1[0] - c0[0]) * (p[1] - c0[1]) - (c1[1] - c0[1]) * (p[0] - c0[0])

        out = []
        for i, cur in enumerate(subject):
            prev = subject[i - 1]
            if side(cur) >= 0:
                if side(prev) < 0:
                    t = side(prev) / (side(prev) - side(cur))
                    out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
                out.append(cur)
            elif side(prev) >= 0:
                t = side(prev) / (side(prev) - side(cur))
                out.append((prev[0] + t * (cur[0] - prev[0]), prev[1] + t * (cur[1] - prev[1])))
        subject = out
        if not subject:
            return 0.0
    inter = shoelace(np.array(subject)) if len(subject) >= 3 else 0.0
    return inter / (a[3] * a[5] + b[3] * b[5] - inter)


# -- corners ---------------------------------------------------------------------------------------


def test_bev_polygon_corners_follow_heading_and_run_counter_clockwise():
    corners = bev_polygon(box(x=10.0, y=-3.0, w=2.0, l=4.0, yaw=0.0))[0]
    np.testing.assert_allclose(corners, [[12.0, -2.0], [8.0, -2.0], [8.0, -4.0], [12.0, -4.0]])
    assert shoelace(corners) == pytest.approx(8.0)  # positive: counter-clockwise

    turned = bev_polygon(box(w=2.0, l=4.0, yaw=math.pi / 2))[0]  # l now runs along +y
    np.testing.assert_allclose(turned, [[-1.0, 2.0], [-1.0, -2.0], [1.0, -2.0], [1.0, 2.0]], atol=1e-12)
    assert shoelace(turned) == pytest.approx(8.0)


def test_bev_polygon_shape_for_several_and_zero_boxes():
    assert bev_polygon(np.repeat(box(), 5, axis=0)).shape == (5, 4, 2)
    assert bev_polygon(np.zeros((0, 7))).shape == (0, 4, 2)


# -- hand-computed IoUs ----------------------------------------------------------------------------


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.0, math.pi])
def test_identical_boxes_have_iou_one(yaw):
    b = box(x=5.0, y=2.0, z=0.8, yaw=yaw)
    assert rotated_bev_iou(b, b)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert iou_3d(b, b)[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_disjoint_and_edge_touching_boxes_have_iou_zero():
    a = box(w=2.0, l=4.0)
    assert rotated_bev_iou(a, box(x=10.0, yaw=0.7))[0, 0] == 0.0
    assert rotated_bev_iou(a, box(x=4.0))[0, 0] == pytest.approx(0.0, abs=1e-12)  # share the edge x = 2
    assert iou_3d(a, box(x=10.0))[0, 0] == 0.0


def test_axis_aligned_partial_overlaps():
    a = box(w=2.0, l=4.0)  # x in [-2, 2], y in [-1, 1], area 8
    # Shift 2 m along x: overlap 2 x 2 = 4, union 8 + 8 - 4 = 12.
    assert rotated_bev_iou(a, box(x=2.0))[0, 0] == pytest.approx(4.0 / 12.0)
    # Shift (1, 1): overlap 3 x 1 = 3, union 13.
    assert rotated_bev_iou(a, box(x=1.0, y=1.0))[0, 0] == pytest.approx(3.0 / 13.0)
    # A small box fully inside: 1 x 1 in 8.
    assert rotated_bev_iou(a, box(x=0.5, w=1.0, l=1.0))[0, 0] == pytest.approx(1.0 / 8.0)


def test_square_against_itself_rotated_45_degrees_is_a_regular_octagon():
    square = box(w=2.0, l=2.0)
    turned = box(w=2.0, l=2.0, yaw=math.pi / 4)
    octagon = 8.0 * math.tan(math.pi / 8)  # regular octagon with apothem 1: 8 (sqrt 2 - 1)
    expected = octagon / (4.0 + 4.0 - octagon)  # = 1 / sqrt(2)
    assert rotated_bev_iou(square, turned)[0, 0] == pytest.approx(expected, rel=1e-12)
    assert expected == pytest.approx(1.0 / math.sqrt(2.0))


def test_diamond_inside_a_square_and_diamond_over_its_corner():
    big = box(w=2.0, l=2.0)  # [-1, 1]^2, area 4
    diamond = box(w=1.0, l=1.0, yaw=math.pi / 4)  # unit square turned 45 deg, half-diagonal 0.707 < 1
    assert rotated_bev_iou(big, diamond)[0, 0] == pytest.approx(1.0 / 4.0)
    # Diamond of half-diagonal 1 centred on the corner (1, 1): a quarter of it (area 2 / 4) lies inside.
    corner = box(x=1.0, y=1.0, w=math.sqrt(2.0), l=math.sqrt(2.0), yaw=math.pi / 4)
    assert rotated_bev_iou(big, corner)[0, 0] == pytest.approx(0.5 / (4.0 + 2.0 - 0.5))


def test_non_square_box_rotated_90_degrees_overlaps_in_a_square():
    a = box(w=2.0, l=4.0)
    b = box(w=2.0, l=4.0, yaw=math.pi / 2)
    assert rotated_bev_iou(a, b)[0, 0] == pytest.approx(4.0 / 12.0)  # 2 x 2 cross, union 12


def test_height_offsets_scale_the_3d_iou():
    a = box(z=1.0, h=2.0)  # vertical extent [0, 2]
    assert iou_3d(a, box(z=2.0, h=2.0))[0, 0] == pytest.approx(1.0 / 3.0)  # overlap 1 of 2 + 2 - 1
    assert iou_3d(a, box(z=1.0, h=1.0))[0, 0] == pytest.approx(0.5)  # half as tall, same centre
    assert iou_3d(a, box(z=3.0, h=2.0))[0, 0] == pytest.approx(0.0, abs=1e-12)  # stacked, touching
    assert rotated_bev_iou(a, box(z=3.0, h=2.0))[0, 0] == pytest.approx(1.0)  # BEV ignores height
    # BEV overlap 4 of area 8 (shift 2 m) and half the height: 4 * 1 / (16 + 16 - 4).
    assert iou_3d(a, box(x=2.0, z=2.0, h=2.0))[0, 0] == pytest.approx(4.0 / 28.0)


# -- invariances and the reference -----------------------------------------------------------------


def random_boxes(rng: np.random.Generator, n: int, spread: float = 3.0) -> np.ndarray:
    return np.column_stack(
        [
            rng.uniform(-spread, spread, n),
            rng.uniform(-spread, spread, n),
            rng.uniform(0.0, 2.0, n),
            rng.uniform(0.3, 3.0, n),
            rng.uniform(0.5, 2.5, n),
            rng.uniform(0.3, 6.0, n),
            rng.uniform(-math.pi, math.pi, n),
        ]
    )


def test_matches_sutherland_hodgman_reference_on_random_pairs():
    rng = np.random.default_rng(0)
    a, b = random_boxes(rng, 40), random_boxes(rng, 30)
    got = rotated_bev_iou(a, b)
    want = np.array([[reference_bev_iou(ai, bj) for bj in b] for ai in a])
    assert (want > 0).sum() > 100  # the sample really exercises overlaps
    np.testing.assert_allclose(got, want, atol=1e-10)


def test_pairwise_iou_equals_the_matrix_entries_bit_for_bit():
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 40), random_boxes(rng, 40)
    matrix = rotated_bev_iou(a, b)
    first, second = np.nonzero(np.ones((40, 40), bool))
    pairs = rotated_bev_iou_pairs(a[first], b[second])
    assert (pairs > 0).sum() > 100
    assert np.array_equal(pairs, matrix[first, second])  # NMS keeps the same boxes as with the full matrix
    assert rotated_bev_iou_pairs(np.zeros((0, 7)), np.zeros((0, 7))).shape == (0,)
    with pytest.raises(ValueError, match="as many boxes"):
        rotated_bev_iou_pairs(a[:3], b[:2])


def test_symmetric_in_its_arguments():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 25), random_boxes(rng, 20)
    np.testing.assert_allclose(rotated_bev_iou(a, b), rotated_bev_iou(b, a).T, atol=1e-12)
    np.testing.assert_allclose(iou_3d(a, b), iou_3d(b, a).T, atol=1e-12)


def test_yaw_plus_pi_and_far_translation_leave_the_iou_unchanged():
    rng = np.random.default_rng(2)
    a, b = random_boxes(rng, 20), random_boxes(rng, 20)
    flipped = b.copy()
    flipped[:, 6] += math.pi
    np.testing.assert_allclose(iou_3d(a, flipped), iou_3d(a, b), atol=1e-12)
    moved_a, moved_b = a.copy(), b.copy()
    moved_a[:, :2] += [1000.0, -500.0]
    moved_b[:, :2] += [1000.0, -500.0]
    np.testing.assert_allclose(iou_3d(moved_a, moved_b), iou_3d(a, b), atol=1e-9)


def test_output_shapes_and_empty_inputs():
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 4), random_boxes(rng, 6)
    assert rotated_bev_iou(a, b).shape == (4, 6)
    assert iou_3d(a, np.zeros((0, 7))).shape == (4, 0)
    assert iou_3d(np.zeros((0, 7)), b).shape == (0, 6)


def test_many_pairs_stay_in_range_and_far_pairs_are_zero():
    rng = np.random.default_rng(4)
    a, b = random_boxes(rng, 300, spread=60.0), random_boxes(rng, 300, spread=60.0)
    iou = iou_3d(a, b)
    assert np.all((iou >= 0.0) & (iou <= 1.0))
    dist = np.hypot(a[:, None, 0] - b[None, :, 0], a[:, None, 1] - b[None, :, 1])
    assert np.all(iou[dist > 7.0] == 0.0)  # farther apart than any two bounding circles reach


# -- input checks ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "bad, message",
    [
        (np.zeros((3, 6)), r"shape \(N, 7\)"),
        (np.zeros(7), r"shape \(N, 7\)"),
        (np.array([[0, 0, 0, 2, 1, 4, np.nan]]), "non-finite"),
        (np.array([[0, 0, 0, 2, 1, np.inf, 0]]), "non-finite"),
        (np.array([[0, 0, 0, 0.0, 1, 4, 0]]), "non-positive size"),
        (np.array([[0, 0, 0, 2, -1, 4, 0]]), "non-positive size"),
        ([["a"] * 7], "numeric"),
    ],
)
def test_malformed_boxes_raise_clear_errors(bad, message):
    for fn in (rotated_bev_iou, iou_3d):
        with pytest.raises(ValueError, match=message):
            fn(bad, box())
        with pytest.raises(ValueError, match=message):
            fn(box(), bad)
    with pytest.raises(ValueError, match=message):
        bev_polygon(bad)

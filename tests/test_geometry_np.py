"""The NumPy geometry (reco.geometry_np) equals the torch geometry (reco.geometry) on random offsets and points."""

import math

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from reco import geometry as g
from reco import geometry_np as gn

DEG = math.pi / 180
K = np.array([[2000.0, 0, 960], [0, 2000.0, 540], [0, 0, 1]])

angle = st.floats(-math.pi / 3, math.pi / 3, allow_nan=False)
metres = st.floats(-5.0, 5.0, allow_nan=False)
offsets = st.tuples(angle, angle, angle, metres, metres, metres).map(np.array)
poses = st.tuples(st.floats(2.0, 20.0), st.floats(0.0, 40.0), st.floats(-math.pi, math.pi), st.floats(-0.3, 0.3))
points = st.lists(st.tuples(st.floats(-100, 100), st.floats(-100, 100), st.floats(-5, 20)), min_size=1, max_size=20)


def pole(pose) -> np.ndarray:
    height, depression_deg, yaw, roll = pose
    return g.nominal_extrinsic(height, depression_deg * DEG, yaw, roll).numpy()


@settings(max_examples=200, deadline=None)
@given(offsets)
def test_offset_to_rotation_equals_torch(d):
    expected = g.offset_to_rotation(torch.from_numpy(d)).numpy()
    np.testing.assert_allclose(gn.offset_to_rotation(d), expected, rtol=0, atol=1e-14)


@settings(max_examples=200, deadline=None)
@given(offsets)
def test_rotation_to_euler_equals_torch(d):
    r = g.offset_to_rotation(torch.from_numpy(d))
    np.testing.assert_allclose(gn.rotation_to_euler(r.numpy()), g.rotation_to_euler(r).numpy(), rtol=0, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(poses, offsets)
def test_apply_offset_and_camera_center_equal_torch(pose, d):
    T = pole(pose)
    expected = g.apply_offset(torch.from_numpy(T), torch.from_numpy(d)).numpy()
    np.testing.assert_allclose(gn.apply_offset(T, d), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(gn.camera_center(T), g.camera_center(torch.from_numpy(T)).numpy(), rtol=0, atol=1e-12)


def test_apply_offset_broadcasts_like_torch():
    rng = np.random.default_rng(0)
    T = pole((6.0, 12.0, 0.1, 0.0))
    d = rng.normal(0, 0.05, (5, 6))
    expected = g.apply_offset(torch.from_numpy(T).expand(5, 4, 4), torch.from_numpy(d)).numpy()
    np.testing.assert_allclose(gn.apply_offset(T, d), expected, rtol=0, atol=1e-12)
    assert gn.apply_offset(np.broadcast_to(T, (5, 4, 4)), d).shape == (5, 4, 4)


@settings(max_examples=100, deadline=None)
@given(offsets)
def test_display_units_equal_torch(d):
    np.testing.assert_array_equal(gn.offset_to_display(d), g.offset_to_display(torch.from_numpy(d)).numpy())
    np.testing.assert_allclose(gn.offset_from_display(gn.offset_to_display(d)), d, rtol=1e-15, atol=1e-15)


@settings(max_examples=200, deadline=None)
@given(poses, points)
def test_project_equals_torch_in_front_of_the_camera(pose, pts):
    T = pole(pose)
    p = np.array(pts, np.float64)
    pix, depth, valid = gn.project(p, K, T)
    pix_t, depth_t = g.project(torch.from_numpy(p), torch.from_numpy(K), torch.from_numpy(T))
    np.testing.assert_allclose(depth, depth_t.numpy(), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(valid, depth_t.numpy() > gn.MIN_DEPTH_M)
    far_enough = depth_t.numpy() > 1e-3  # the torch version guards only |depth| < 1e-6
    np.testing.assert_allclose(pix[far_enough], pix_t.numpy()[far_enough], rtol=1e-9, atol=1e-6)


def test_project_near_plane_is_the_callers():
    T = pole((6.0, 12.0, 0.0, 0.0))
    ahead = np.array([[6.0 / math.tan(12 * DEG), 0.0, 0.0]])
    pix, depth, valid = gn.project(ahead, K, T, min_depth_m=1e3)
    assert depth[0] < 1e3 and not valid[0]
    pix, depth, valid = gn.project(ahead, K, T)
    assert valid[0]
    np.testing.assert_allclose(pix[0], [960.0, 540.0], atol=1e-9)

"""Geometry against independent closed forms, round trips, batching and gradients (conventions in the README)."""

import math

import pytest
import torch

from reco import geometry as g

DEG = math.pi / 180
K = torch.tensor([[2000.0, 0, 960], [0, 2000.0, 540], [0, 0, 1]], dtype=torch.float64)


def pole(height_m=6.0, depression_deg=12.0):
    return g.nominal_extrinsic(height_m, depression_deg * DEG)


def offset(**kw):
    values = [kw.get(a, 0.0) for a in g.AXES]
    return torch.tensor(values, dtype=torch.float64)


def test_nominal_camera_sits_at_height_and_looks_down_the_ego_x_axis():
    T = pole(6.0, 12.0)
    assert torch.allclose(g.camera_center(T), torch.tensor([0, 0, 6.0], dtype=torch.float64), atol=1e-12)
    height, depression = g.camera_height_and_depression(T)
    assert height.item() == pytest.approx(6.0)
    assert depression.item() == pytest.approx(12.0 * DEG)
    # The ground point straight ahead on the optical axis projects to the principal point.
    ahead = torch.tensor([[6.0 / math.tan(12 * DEG), 0.0, 0.0]], dtype=torch.float64)
    pixels, depth = g.project(ahead, K, T)
    assert torch.allclose(pixels, torch.tensor([[960.0, 540.0]], dtype=torch.float64), atol=1e-9)
    assert depth.item() > 0


def test_sign_conventions_yaw_left_pitch_down_tz_up():
    T = pole()
    straight = torch.tensor([[60.0, 0.0, 0.0]], dtype=torch.float64)
    u0, v0 = g.project(straight, K, T)[0][0]
    # Camera turns left (yaw > 0): the scene moves right in the image.
    u_yaw = g.project(straight, K, g.apply_offset(T, offset(yaw=0.01)))[0][0, 0]
    assert u_yaw > u0
    # Camera tilts down (pitch > 0): the scene moves up in the image.
    v_pitch = g.project(straight, K, g.apply_offset(T, offset(pitch=0.01)))[0][0, 1]
    assert v_pitch < v0
    # Camera rises (tz > 0): its centre goes up.
    assert g.camera_center(g.apply_offset(T, offset(tz=0.5)))[2] == pytest.approx(6.5)
    # Point on the left (y > 0) appears left of centre.
    left = g.project(torch.tensor([[60.0, 5.0, 0.0]], dtype=torch.float64), K, T)[0][0, 0]
    assert left < u0


def test_pure_yaw_moves_a_far_ground_point_sideways_by_range_times_yaw():
    T = pole()
    yaw = 0.5 * DEG
    xs = torch.tensor([20.0, 50.0, 100.0])
    field = g.ground_displacement(K, g.apply_offset(T, offset(yaw=yaw)), T, xs, torch.tensor([0.0]))
    for r, d in zip(xs.tolist(), field[:, 0].tolist()):
        assert d == pytest.approx(r * yaw, rel=1e-3)
    # Checked figure from the ecosystem note: 0.5 deg -> 0.17 m at 20 m, 0.87 m at 100 m.
    assert field[0, 0].item() == pytest.approx(0.17, abs=0.01)
    assert field[2, 0].item() == pytest.approx(0.87, abs=0.01)


def test_height_change_shifts_range_by_range_times_dz_over_h():
    T = pole(6.0)
    dz = 0.05
    xs = torch.tensor([20.0, 80.0])
    field = g.ground_displacement(K, g.apply_offset(T, offset(tz=dz)), T, xs, torch.tensor([0.0]))
    for r, d in zip(xs.tolist(), field[:, 0].tolist()):
        assert d == pytest.approx(r * dz / 6.0, rel=0.02)


def test_signed_displacement_points_where_the_ground_seems_to_move():
    """A camera turned left reads the road ahead as lying to the right; one raised reads it as nearer (an image
    from higher up looks down more steeply on each point); ``ground_displacement`` is the vectors' length."""
    T = pole(6.0)
    xs, ys = torch.tensor([20.0, 50.0], dtype=torch.float64), torch.tensor([0.0], dtype=torch.float64)
    yawed = g.ground_displacement_vectors(K, g.apply_offset(T, offset(yaw=0.5 * DEG)), T, xs, ys)[:, 0]
    assert torch.all(yawed[:, 1] < 0) and torch.allclose(yawed[:, 1], -xs * 0.5 * DEG, rtol=1e-3)
    assert yawed[:, 0].abs().max() < 0.05 * yawed[:, 1].abs().min()
    raised = g.ground_displacement_vectors(K, g.apply_offset(T, offset(tz=0.05)), T, xs, ys)[:, 0]
    assert torch.allclose(raised[:, 0], -xs * 0.05 / 6.0, rtol=0.02) and raised[:, 1].abs().max() < 1e-9
    moved = g.apply_offset(T, offset(pitch=0.2 * DEG, ty=0.3))
    grid_x, grid_y = g.bev_cell_centers((-10.0, 140.0), (-20.0, 20.0), 5.0, dtype=torch.float64)
    vectors = g.ground_displacement_vectors(K, moved, T, grid_x, grid_y, image_size=(1920, 1080))
    lengths = g.ground_displacement(K, moved, T, grid_x, grid_y, image_size=(1920, 1080))
    assert vectors.shape == (*lengths.shape, 2)
    assert torch.equal(torch.isfinite(vectors).all(dim=-1), torch.isfinite(lengths))
    assert torch.allclose(torch.linalg.vector_norm(vectors, dim=-1).nan_to_num(-1.0), lengths.nan_to_num(-1.0))


def test_displacement_is_zero_for_identical_poses_and_nan_where_invisible():
    T = pole()
    xs, ys = g.bev_cell_centers((-10.0, 140.0), (-20.0, 20.0), 5.0, dtype=torch.float64)
    field = g.ground_displacement(K, T, T, xs, ys, image_size=(1920, 1080))
    finite = torch.isfinite(field)
    assert finite.any() and (~finite).any()
    assert field[finite].abs().max() < 1e-9
    assert not finite[xs < 0].any()  # behind the camera


def test_apply_then_relative_gives_the_offset_back_batched():
    torch.manual_seed(0)
    T = g.nominal_extrinsic(torch.tensor([5.0, 6.0, 7.5]), torch.tensor([8.0, 12.0, 18.0]) * DEG)
    d = torch.randn(3, 6, dtype=torch.float64) * torch.tensor([0.05, 0.05, 0.05, 0.3, 0.3, 0.3], dtype=torch.float64)
    moved = g.apply_offset(T, d)
    assert moved.shape == (3, 4, 4)
    assert torch.allclose(g.relative_offset(T, moved), d, atol=1e-12)
    # Rigid: the rotation stays orthonormal.
    R = moved[..., :3, :3]
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)


def test_offset_to_rotation_is_rz_ry_rx():
    roll, pitch, yaw = 0.1, -0.2, 0.3
    R = g.offset_to_rotation(offset(roll=roll, pitch=pitch, yaw=yaw))
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw),
                              math.sin(yaw))
    Rz = torch.tensor([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]], dtype=torch.float64)
    Ry = torch.tensor([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]], dtype=torch.float64)
    Rx = torch.tensor([[1, 0, 0], [0, cr, -sr], [0, sr, cr]], dtype=torch.float64)
    assert torch.allclose(R, Rz @ Ry @ Rx, atol=1e-12)


def test_the_papers_left_composed_correction_is_the_same_motion():
    T = pole()
    d = offset(roll=0.01, pitch=0.02, yaw=-0.03, tx=0.2, ty=-0.1, tz=0.3)
    moved = g.apply_offset(T, d)
    dT = moved @ torch.linalg.inv(T)
    assert torch.allclose(dT @ T, moved, atol=1e-12)
    # Offsets move the camera about its own centre: a pure rotation keeps the centre.
    rotated = g.apply_offset(T, offset(yaw=0.2, pitch=0.1))
    assert torch.allclose(g.camera_center(rotated), g.camera_center(T), atol=1e-12)


def test_float32_works_and_broadcasts():
    T = pole().float().expand(2, 5, 4, 4)
    d = torch.zeros(2, 5, 6)
    d[..., 2] = 0.01
    out = g.apply_offset(T, d)
    assert out.dtype == torch.float32 and out.shape == (2, 5, 4, 4)
    pts = torch.tensor([[30.0, 1.0, 0.0], [60.0, -2.0, 1.0]]).expand(2, 5, 2, 3)
    pixels, depth = g.project(pts, K.float().expand(2, 5, 3, 3), out)
    assert pixels.shape == (2, 5, 2, 2) and depth.shape == (2, 5, 2)


def test_quaternion_round_trip():
    torch.manual_seed(1)
    d = torch.cat([torch.randn(20, 3, dtype=torch.float64) * 1.5, torch.zeros(20, 3, dtype=torch.float64)], -1)
    R = g.offset_to_rotation(d) @ pole()[:3, :3]
    q = g.rotation_to_quaternion(R)
    assert torch.allclose(torch.linalg.vector_norm(q, dim=-1), torch.ones(20, dtype=torch.float64))
    assert torch.allclose(g.quaternion_to_rotation(q), R, atol=1e-10)
    with pytest.raises(ValueError, match="zero norm"):
        g.quaternion_to_rotation(torch.zeros(4, dtype=torch.float64))


def test_gradcheck_apply_relative_project_and_displacement():
    T = pole().clone()
    d = offset(roll=0.01, pitch=0.02, yaw=0.03, tx=0.1, ty=0.2, tz=-0.1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: g.apply_offset(T, x), (d,))
    assert torch.autograd.gradcheck(lambda x: g.relative_offset(T, g.apply_offset(T, x)), (d,))
    pts = torch.tensor([[30.0, 2.0, 0.5], [80.0, -5.0, 0.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: g.project(pts, K, g.apply_offset(T, x))[0], (d,))
    xs, ys = torch.tensor([30.0, 60.0], dtype=torch.float64), torch.tensor([-3.0, 4.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: g.ground_displacement(K, g.apply_offset(T, x), T, xs, ys), (d,))


def test_soft_gate_partitions_range_and_is_continuous_at_the_boundary():
    r = torch.linspace(0, 100, 201, dtype=torch.float64).expand(2, 201)
    b = torch.tensor([[40.0], [25.0]], dtype=torch.float64)
    w = g.soft_gate(r, b, tau_m=0.5)
    assert w.shape == (2, 201, 2)
    assert torch.allclose(w.sum(-1), torch.ones(2, 201, dtype=torch.float64))
    at = g.soft_gate(torch.tensor([[40.0]], dtype=torch.float64), torch.tensor([[40.0]], dtype=torch.float64), 0.5)
    assert torch.allclose(at, torch.tensor([[[0.5, 0.5]]], dtype=torch.float64))
    eps = 1e-6
    lo = g.soft_gate(torch.tensor([[40.0 - eps]], dtype=torch.float64), b[:1], 0.5)
    hi = g.soft_gate(torch.tensor([[40.0 + eps]], dtype=torch.float64), b[:1], 0.5)
    assert (hi - lo).abs().max() < 1e-5


def test_soft_gate_with_small_tau_equals_the_hard_gate_and_k_regions_work():
    r = torch.tensor([[5.0, 19.0, 21.0, 39.0, 41.0, 90.0]], dtype=torch.float64)
    b = torch.tensor([[20.0, 40.0]], dtype=torch.float64)
    hard = g.hard_gate(r, b)
    assert hard.argmax(-1).tolist() == [[0, 0, 1, 1, 2, 2]]
    assert torch.allclose(g.soft_gate(r, b, tau_m=1e-3), hard, atol=1e-9)
    assert torch.allclose(g.soft_gate(r, b, tau_m=2.0).sum(-1), torch.ones_like(r))
    assert torch.autograd.gradcheck(lambda bb: g.soft_gate(r, bb, 2.0), (b.clone().requires_grad_(True),))


def test_strict_input_checks_name_the_argument():
    with pytest.raises(ValueError, match="offset"):
        g.apply_offset(pole(), torch.zeros(5, dtype=torch.float64))
    with pytest.raises(ValueError, match="T"):
        g.apply_offset(torch.eye(3, dtype=torch.float64), torch.zeros(6, dtype=torch.float64))
    with pytest.raises(TypeError, match="floating"):
        g.offset_to_rotation(torch.zeros(6, dtype=torch.int64))
    with pytest.raises(ValueError, match="tau"):
        g.soft_gate(torch.zeros(1, 3), torch.zeros(1, 1), 0.0)


def test_display_units_round_trip():
    d = offset(yaw=math.pi / 180, tz=0.3)
    shown = g.offset_to_display(d)
    assert shown[2].item() == pytest.approx(1.0) and shown[5].item() == pytest.approx(0.3)
    assert torch.allclose(g.offset_from_display(shown), d)


def test_remove_offset_undoes_apply_offset():
    T = pole()
    d = offset(roll=0.02, pitch=-0.01, yaw=0.04, tx=0.3, ty=-0.2, tz=0.5).expand(4, 6)
    assert torch.allclose(g.remove_offset(g.apply_offset(T, d), d), T.expand(4, 4, 4), atol=1e-12)
    assert torch.allclose(g.apply_offset(g.remove_offset(T, d), d), T.expand(4, 4, 4), atol=1e-12)

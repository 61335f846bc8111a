"""BEV ground-displacement maps (reco_monitor.displacement) against closed forms and reco.geometry."""

import math
import time

import numpy as np
import pytest
import torch

from reco import geometry as g
from reco_monitor.displacement import DisplacementGrid, displacement_maps, gate_profile

K = np.array([[2000.0, 0, 960], [0, 2000.0, 540], [0, 0, 1]])
SIZE = (1920, 1080)
T = g.nominal_extrinsic(6.0, 12 * math.pi / 180).numpy()
ZERO = np.zeros(6)


def offset(**kw):
    return np.array([kw.get(a, 0.0) for a in g.AXES])


def test_grid_defaults_and_shapes():
    grid = DisplacementGrid()
    assert grid.shape == (140, 102)
    assert grid.xs[0] == pytest.approx(0.5) and grid.xs[-1] == pytest.approx(139.5)
    # reco.geometry.bev_cell_centers: 102 cells of 1 m from -51.2 m (102.4 m does not divide by 1 m).
    assert len(grid.ys) == 102 and grid.ys[0] == pytest.approx(-50.7) and grid.ys[-1] == pytest.approx(50.3)
    maps = displacement_maps(K, T, SIZE, ZERO, ZERO, [20.0], 0.5, "soft", None, grid)
    assert set(maps) == {"compensation"}
    maps = displacement_maps(K, T, SIZE, ZERO, ZERO, [20.0], 0.5, "soft", offset(yaw=0.5), grid)
    assert set(maps) == {"compensation", "noisy", "residual"}
    for m in maps.values():
        assert m.shape == grid.shape and m.dtype == np.float32
    coarse = DisplacementGrid((0.0, 40.0), (-10.0, 10.0), 2.0)
    assert displacement_maps(K, T, SIZE, ZERO, ZERO, [20.0], 0.5, "hard", None, coarse)["compensation"].shape == (20, 10)


@pytest.mark.parametrize("variant", ["soft", "hard", "global", "none"])
def test_zero_offsets_compensate_nothing(variant):
    comp = displacement_maps(K, T, SIZE, ZERO, ZERO, [20.0], 0.5, variant, None)["compensation"]
    assert np.isfinite(comp).sum() > 1000
    assert np.nanmax(comp) < 1e-6


def test_yaw_of_one_degree_moves_points_on_the_x_axis_by_range_times_angle():
    grid = DisplacementGrid(y_range_m=(-0.5, 0.5))  # one column at y = 0
    comp = displacement_maps(K, T, SIZE, ZERO, offset(yaw=1.0), [20.0], 0.5, "global", None, grid)["compensation"][:, 0]
    ok = np.isfinite(comp) & (grid.xs > 30)
    assert ok.sum() > 50
    expected = grid.xs[ok] * math.radians(1.0)  # a yaw about the pole moves a point at range r by ~ r * angle
    np.testing.assert_allclose(comp[ok], expected, rtol=0.05)


def test_truth_equal_to_the_estimate_leaves_no_residual():
    d = offset(roll=0.3, pitch=-0.4, yaw=0.8, tx=0.1, ty=-0.05, tz=0.2)
    for variant in ("soft", "hard", "global"):
        maps = displacement_maps(K, T, SIZE, d, d, [30.0], 0.5, variant, d)
        assert np.nanmax(np.abs(maps["residual"])) < 1e-5
        np.testing.assert_allclose(maps["noisy"], maps["compensation"], atol=1e-5)
        np.testing.assert_array_equal(np.isnan(maps["noisy"]), np.isnan(maps["compensation"]))
        assert np.nanmax(maps["noisy"]) > 0.5


def test_no_compensation_leaves_the_noisy_field_as_residual_and_matches_reco_geometry():
    d = offset(pitch=0.5, yaw=-0.7, tz=0.1)
    grid = DisplacementGrid()
    maps = displacement_maps(K, T, SIZE, offset(yaw=0.2), offset(yaw=0.3), [20.0], 0.5, "none", d, grid)
    np.testing.assert_allclose(maps["residual"], maps["noisy"], atol=1e-5)
    T_true = g.apply_offset(torch.from_numpy(T), g.offset_from_display(torch.from_numpy(d)))
    ref = g.ground_displacement(torch.from_numpy(K), T_true, torch.from_numpy(T), torch.from_numpy(grid.xs),
                                torch.from_numpy(grid.ys), SIZE).numpy()
    np.testing.assert_array_equal(np.isnan(maps["noisy"]), np.isnan(ref))
    np.testing.assert_allclose(maps["noisy"], ref, atol=1e-4)


def test_hard_gate_uses_near_in_front_of_the_boundary_and_far_beyond():
    near, far = offset(yaw=0.5), offset(yaw=-1.0, pitch=0.3)
    grid = DisplacementGrid()
    maps = displacement_maps(K, T, SIZE, near, far, [40.0], 0.5, "hard", None, grid)["compensation"]
    only_near = displacement_maps(K, T, SIZE, near, near, [40.0], 0.5, "hard", None, grid)["compensation"]
    only_far = displacement_maps(K, T, SIZE, far, far, [40.0], 0.5, "hard", None, grid)["compensation"]
    inside = grid.range_m < 40.0
    np.testing.assert_allclose(maps[inside], only_near[inside], atol=1e-6, equal_nan=True)
    np.testing.assert_allclose(maps[~inside], only_far[~inside], atol=1e-6, equal_nan=True)
    # The soft blend sits between the two at the boundary and agrees with them well away from it.
    soft = displacement_maps(K, T, SIZE, near, far, [40.0], 0.5, "soft", None, grid)["compensation"]
    away = np.abs(grid.range_m - 40.0) > 10
    np.testing.assert_allclose(soft[away], maps[away], atol=1e-4, equal_nan=True)


def test_undefined_cells_are_nan():
    grid = DisplacementGrid()
    comp = displacement_maps(K, T, SIZE, offset(yaw=0.2), offset(yaw=0.2), [20.0], 0.5, "soft", None, grid)["compensation"]
    # Right below the camera (x < ~12 m at 12 deg depression and this field of view) and far off to the side: NaN.
    assert np.isnan(comp[0]).all()
    assert np.isnan(comp[60, 0]) and np.isnan(comp[60, -1])
    # A camera pitched up above the horizon sees no ground at all.
    T_up = g.nominal_extrinsic(6.0, -20 * math.pi / 180).numpy()
    assert np.isnan(displacement_maps(K, T_up, SIZE, ZERO, ZERO, [20.0], 0.5, "soft", None, grid)["compensation"]).all()
    # A far estimate tilted 10 deg further down sees distant ground at pixels whose nominal rays pass above the
    # horizon (no image bound here, so only the ray test can blank them): NaN far away, defined near by.
    far_down = displacement_maps(K, T, None, ZERO, offset(pitch=10.0), [20.0], 0.5, "hard", None, grid)["compensation"]
    assert np.isnan(far_down[grid.range_m > 80]).all()
    assert np.isfinite(far_down[(grid.range_m < 19) & (grid.range_m > 15)]).any()
    # Without an image bound more cells are defined.
    unbounded = displacement_maps(K, T, None, ZERO, ZERO, [20.0], 0.5, "soft", None, grid)["compensation"]
    assert np.isfinite(unbounded).sum() > np.isfinite(comp).sum()


def test_gate_profile():
    r = np.array([0.0, 19.5, 20.0, 20.5, 100.0])
    soft = gate_profile([20.0], 0.5, "soft", r)
    assert soft.shape == (5, 2)
    np.testing.assert_allclose(soft.sum(1), 1.0)
    assert soft[2, 0] == pytest.approx(0.5) and soft[0, 0] == pytest.approx(1.0) and soft[-1, 1] == pytest.approx(1.0)
    hard = gate_profile([20.0], 0.5, "hard", r)
    np.testing.assert_array_equal(hard[:, 1], [0, 0, 1, 1, 1])
    three = gate_profile([20.0, 60.0], 2.0, "soft", np.linspace(0, 140, 29))
    assert three.shape == (29, 3)
    np.testing.assert_allclose(three.sum(1), 1.0)
    for variant in ("global", "none"):
        w = gate_profile([20.0], 0.5, variant, r)
        np.testing.assert_array_equal(w, np.tile([0.0, 1.0], (5, 1)))
    with pytest.raises(ValueError):
        gate_profile([20.0], 0.5, "bogus", r)


def test_three_regions_with_region_offsets():
    grid = DisplacementGrid()
    offs = np.stack([offset(yaw=0.2), offset(yaw=0.4), offset(yaw=0.6)])
    maps = displacement_maps(K, T, SIZE, offs[0], offs[-1], [20.0, 60.0], 0.5, "hard", None, grid, region_offsets=offs)
    mid = displacement_maps(K, T, SIZE, offs[1], offs[1], [20.0], 0.5, "hard", None, grid)["compensation"]
    band = (grid.range_m > 25) & (grid.range_m < 55)
    np.testing.assert_allclose(maps["compensation"][band], mid[band], atol=1e-6, equal_nan=True)


def test_cost_per_call_is_small():
    grid = DisplacementGrid()
    args = (K, T, SIZE, offset(yaw=0.3), offset(yaw=0.5, pitch=0.2), [20.0], 0.5, "soft", offset(yaw=0.4))
    displacement_maps(*args, grid)
    best = math.inf
    for _ in range(5):
        start = time.perf_counter()
        displacement_maps(*args, grid)
        best = min(best, time.perf_counter() - start)
    assert best < 0.05  # ~5 ms measured on one thread; generous for a loaded CI machine

"""Inverse-variance fusion of per-axis estimates (reco_monitor.estimators.fusion)."""

import numpy as np
import pytest

from reco_monitor.estimators import fuse

NAN, INF = float("nan"), float("inf")


def test_two_estimates_match_the_closed_form():
    a, sa = np.array([1.0, 2, 3, 0, 0, 0]), np.array([1.0, 1, 2, 1, 1, 1])
    b, sb = np.array([3.0, 2, 0, 1, 1, 1]), np.array([1.0, 2, 1, 1, 1, 3])
    value, sigma = fuse([(a, sa), (b, sb)])
    wa, wb = 1 / sa**2, 1 / sb**2
    np.testing.assert_allclose(value, (wa * a + wb * b) / (wa + wb))
    np.testing.assert_allclose(sigma, 1 / np.sqrt(wa + wb))
    assert value[0] == pytest.approx(2.0) and sigma[0] == pytest.approx(1 / np.sqrt(2))
    assert value[2] == pytest.approx((3 / 4 + 0) / (1 / 4 + 1))


def test_fused_sigma_never_exceeds_the_smallest_input_sigma():
    rng = np.random.default_rng(0)
    for _ in range(50):
        ests = [(rng.normal(size=6), rng.uniform(0.01, 3, size=6)) for _ in range(int(rng.integers(1, 5)))]
        _, sigma = fuse(ests)
        assert np.all(sigma <= np.min([s for _, s in ests], axis=0) + 1e-12)


def test_nan_and_inf_entries_are_ignored_per_axis():
    a = (np.array([1.0, NAN, 3, 4, 5, 6]), np.array([1.0, 1, INF, 1, NAN, 0.0]))
    b = (np.array([3.0, 7, 5, INF, 9, 8]), np.array([1.0, 2, 1, 1, 1, 2]))
    value, sigma = fuse([a, b])
    np.testing.assert_allclose(value, [2.0, 7, 5, 4, 9, 8])
    np.testing.assert_allclose(sigma, [1 / np.sqrt(2), 2, 1, 1, 1, 2])


def test_axes_nobody_informs_are_nan_with_infinite_sigma():
    value, sigma = fuse([(np.full(6, NAN), np.ones(6)), (np.ones(6), np.full(6, INF))])
    assert np.all(np.isnan(value)) and np.all(np.isinf(sigma))
    value, sigma = fuse([])
    assert value.shape == (6,) and np.all(np.isnan(value)) and np.all(np.isinf(sigma))


def test_a_single_estimate_passes_through_and_shapes_are_checked():
    v, s = np.arange(6.0), np.full(6, 0.5)
    value, sigma = fuse([(v, s)])
    np.testing.assert_array_equal(value, v)
    np.testing.assert_array_equal(sigma, s)
    with pytest.raises(ValueError):
        fuse([(np.zeros(6), np.ones(6)), (np.zeros(3), np.ones(3))])

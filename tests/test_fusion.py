"""Inverse-variance fusion of per-axis estimates and the replay's fused estimator (reco_monitor.estimators.fused)."""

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


# ----------------------------------------------------------------------------- the replay's fused estimator

PITCH, YAW = 1, 2
REPORTED = np.full(6, 0.02)  # the homography's reported 1-sigma (its floor at the network size)


def fused_camera(reference_s=10.0):
    from reco_monitor.estimators import FusedEstimator

    return FusedEstimator(np.eye(3), np.eye(4), reference_s)


def feed(camera, t, reco, hom, hom_ok=True):
    near, far = camera.combine(t, reco, reco + 0.01, hom, REPORTED if hom_ok else None)
    return near


def test_a_reco_that_reads_a_height_step_as_pitch_does_not_move_the_homography_s_pitch():
    rng = np.random.default_rng(0)
    camera, out = fused_camera(), []
    for i in range(300):
        t = 0.1 * i
        step = t >= 15.0
        reco = rng.normal(0, 0.01, 6) + (0.2 if step else 0.0) * np.eye(6)[PITCH] + 0.5  # RECO: a constant bias
        hom = rng.normal(0, 0.002, 6) + (0.1 if step else 0.0) * np.eye(6)[PITCH]
        out.append((t, feed(camera, t, reco, hom)[PITCH], hom[PITCH]))
    after = np.array([(f, h) for t, f, h in out if t >= 17.0])
    np.testing.assert_allclose(after[:, 0], after[:, 1], atol=0.01)  # the homography's, as it measured it


def test_where_reco_is_as_good_as_the_homography_it_is_averaged_in():
    rng = np.random.default_rng(1)
    camera, diff = fused_camera(), []
    for i in range(200):
        t = 0.1 * i
        reco, hom = rng.normal(0, 0.005, 6), rng.normal(0, 0.005, 6)
        fused = feed(camera, t, reco, hom)
        diff.append(abs(fused[PITCH] - hom[PITCH]))
    assert np.median(diff[-50:]) > 1e-4  # not the homography's value alone


def test_a_failed_homography_frame_is_a_gap_until_the_homography_has_been_gone_30_s():
    rng = np.random.default_rng(2)
    camera = fused_camera()
    for i in range(200):  # 20 s measured
        feed(camera, 0.1 * i, rng.normal(0, 0.01, 6), rng.normal(0, 0.002, 6))
    lost = [feed(camera, 20.0 + 0.1 * i, 0.3 + rng.normal(0, 0.01, 6), np.full(6, np.nan), hom_ok=False)
            for i in range(400)]
    assert np.all(np.isnan(lost[0])) and np.all(np.isnan(lost[290]))  # 29 s after the last measurement
    assert lost[-1][YAW] == pytest.approx(0.3, abs=0.05)  # 40 s without it: RECO (relative to its reference)


def test_a_shake_reco_does_not_follow_is_the_homography_s_alone():
    """Where RECO has been as good as the homography (calm frames: averaged in), a frame on which they differ
    by far more than their combined uncertainty (a roll shake RECO does not see) is the homography's: averaged
    in, RECO's steady reading cancelled most of a 0.9 deg roll burst and it was missed."""
    rng = np.random.default_rng(3)
    camera = fused_camera()
    for i in range(150):
        feed(camera, 0.1 * i, rng.normal(0, 0.005, 6), rng.normal(0, 0.005, 6))
    shake = np.zeros(6)
    shake[0] = -0.9
    fused = feed(camera, 15.0, rng.normal(0, 0.005, 6), shake)
    assert fused[0] == pytest.approx(-0.9, abs=0.01)


def test_the_reference_window_s_frames_are_the_homography_s_as_measured():
    """The tracker's reference is the median of the window's fused frames. Each made relative to the running
    median of the homography (where it stood when the frame came) put that reference off the window's true
    median by the early medians' wander; as measured, the frames' median is the homography's."""
    rng = np.random.default_rng(4)
    camera, fused, hom = fused_camera(reference_s=5.0), [], []
    for i in range(50):  # the window: vibration the homography follows, RECO too noisy to be averaged in
        h = rng.normal(0, 0.03, 6) + 0.02
        fused.append(feed(camera, 0.1 * i, h + 1.0 + rng.normal(0, 0.3, 6), h))  # RECO: the pose, a bias, noise
        hom.append(h)
    np.testing.assert_allclose(np.median(fused, axis=0), np.median(hom, axis=0), atol=1e-12)
    # RECO's level is on the homography's zero: after the window, RECO alone (the homography lost for 30 s
    # and more) reads from the same zero
    for i in range(320):
        last = feed(camera, 5.0 + 0.1 * i, np.full(6, 0.1 + 1.0), np.full(6, np.nan), hom_ok=False)
    assert np.abs(last - 0.1).max() < 0.2  # RECO's median over 50 frames: 1-sigma about 0.05


def test_without_homography_as_measured_each_is_relative_to_its_own_median():
    from reco_monitor.estimators import FusedEstimator, FusionConfig

    camera = FusedEstimator(np.eye(3), np.eye(4), 5.0, config=FusionConfig(homography_as_measured=False))
    for i in range(60):
        last = feed(camera, 0.1 * i, np.full(6, 1.0), np.full(6, 0.3))
    np.testing.assert_allclose(last, 0.0, atol=1e-12)

"""The replay's fused estimator (reco_monitor.estimators.fused): the homography where it measures, RECO in its long gaps."""

import numpy as np
import pytest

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
    np.testing.assert_allclose(after[:, 0], after[:, 1] - np.median([h for t, _, h in out if t < 10]), atol=0.01)


def test_a_slow_change_reco_does_not_see_is_the_homography_s_alone_even_where_they_agreed():
    """RECO and the homography agree on calm frames (RECO looked as good); then a 0.1 deg pitch ramp over 3 s
    that RECO does not follow. Averaged in, RECO held the fused pitch 0.02-0.035 deg low for seconds and a
    ramp of the tolerance was missed; the fused value is the homography's, relative to its level."""
    rng = np.random.default_rng(1)
    camera, out = fused_camera(), []
    for i in range(200):
        t = 0.1 * i
        ramp = np.clip((t - 12.0) / 3.0, 0.0, 1.0) * 0.1
        reco = rng.normal(0, 0.005, 6)
        hom = rng.normal(0, 0.005, 6) + ramp * np.eye(6)[PITCH]
        out.append((feed(camera, t, reco, hom)[PITCH], hom[PITCH] - camera.hom.level[PITCH]))
    fused, homography = np.array(out).T
    np.testing.assert_array_equal(fused, homography)
    assert fused[-20:].mean() == pytest.approx(0.1, abs=0.01)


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
    rng = np.random.default_rng(3)
    camera = fused_camera()
    for i in range(150):
        feed(camera, 0.1 * i, rng.normal(0, 0.005, 6), rng.normal(0, 0.005, 6))
    level = camera.hom.level[0]
    shake = np.zeros(6)
    shake[0] = -0.9
    fused = feed(camera, 15.0, rng.normal(0, 0.005, 6), shake)
    assert fused[0] == pytest.approx(-0.9 - level, abs=1e-12)

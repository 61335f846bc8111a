"""Drift tracker: persistent drift vs transient jitter on synthetic per-frame offsets (display units)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from reco.geometry import AXES, nominal_extrinsic
from reco_monitor.tracking import (
    DriftTracker,
    TrackedEpisode,
    TrackerAlert,
    TrackerConfig,
    ground_displacement_basis,
    nanmedian_columns,
    reference_seconds,
    height_floor_m,
    tolerances_from_geometry,
)
from reco_monitor.tracking.detectors import TransientConfig, TransientDetector
from reco_monitor.tracking.robust import excursion_residual, transition_residual

FPS = 10.0
NOISE_SD = np.array([0.2, 0.2, 0.2, 0.05, 0.05, 0.05])  # deg, deg, deg, m, m, m
YAW, PITCH, TZ = AXES.index("yaw"), AXES.index("pitch"), AXES.index("tz")


def typical_pole() -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """A pole camera 6 m high looking 12 deg down, fx = 500 px at 480 x 272."""
    K = np.array([[500.0, 0.0, 240.0], [0.0, 500.0, 136.0], [0.0, 0.0, 1.0]])
    return K, nominal_extrinsic(6.0, math.radians(12.0)).numpy(), (480, 272)


@pytest.fixture(scope="module")
def tolerances() -> dict[str, float]:
    return tolerances_from_geometry(*typical_pole())


def noisy_series(duration_s: float, seed: int, outlier_rate: float = 0.01):
    """Constant per-region bias + Gaussian noise + occasional outliers (3-8 sd), at 10 fps."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration_s * FPS)) / FPS
    out = []
    for _ in ("near", "far"):
        bias = rng.normal(0.0, 1.0, 6) * np.array([0.5, 0.5, 0.5, 0.1, 0.1, 0.1])
        x = bias + rng.normal(0.0, 1.0, (len(t), 6)) * NOISE_SD
        hit = rng.random(x.shape) < outlier_rate
        x[hit] += rng.choice([-1.0, 1.0], hit.sum()) * rng.uniform(3.0, 8.0, hit.sum()) * np.broadcast_to(NOISE_SD, x.shape)[hit]
        out.append(x)
    return t, out[0], out[1]


def precise_series(duration_s: float, seed: int):
    """The homography's kind of estimate: a small bias and noise of a hundredth of a unit, at 10 fps."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(duration_s * FPS)) / FPS
    near = rng.normal(0.0, 0.01, 6) + rng.normal(0.0, 0.01, (len(t), 6))
    far = near + rng.normal(0.0, 0.003, (len(t), 6))
    return t, near, far


def damped_jitter(t: np.ndarray, start_s: float, duration_s: float, peak: float, frequency_hz: float) -> np.ndarray:
    """The simulator's jitter: a damped oscillation back to exactly 0 at start + duration, peak |value| = peak."""
    tau = t - start_s
    k = math.log(20.0) / duration_s
    env = (np.exp(-k * tau) - math.exp(-k * duration_s)) / (1.0 - math.exp(-k * duration_s))
    y = np.where((tau >= 0) & (tau <= duration_s), env * np.sin(2 * math.pi * frequency_hz * tau), 0.0)
    return peak * y / np.abs(y).max()


def add(near, far, axis: int, values: np.ndarray) -> None:
    near[:, axis] += values
    far[:, axis] += values


def only(episodes: list[TrackedEpisode], kind: str) -> list[TrackedEpisode]:
    return [e for e in episodes if e.kind == kind]


def severities(alerts: list[TrackerAlert], severity: str) -> list[TrackerAlert]:
    return [a for a in alerts if a.severity == severity]


# ----------------------------------------------------------------------------- tolerances


def test_tolerances_from_geometry_typical_pole(tolerances):
    assert set(tolerances) == set(AXES)
    assert tolerances["yaw"] == pytest.approx(0.34, abs=0.02)  # 0.3 m / 50 m in degrees
    for axis, value in tolerances.items():
        assert math.isfinite(value) and value > 0, axis
    # pitch of a camera 6 m high seen at 50 m (depression a = atan(6 / 50)): the ground moves h / sin(a)^2 per
    # radian, so geometry alone asks for about 0.04 deg; the tolerance is raised to the estimators' floor
    geometric_pitch = tolerances_from_geometry(*typical_pole(), rotation_bounds_deg=(0.0, 2.0))["pitch"]
    expected = math.degrees(0.3 * math.sin(math.atan2(6.0, 50.0)) ** 2 / 6.0)
    assert geometric_pitch == pytest.approx(expected, rel=0.2)
    assert tolerances["pitch"] == pytest.approx(0.1)  # the lower rotation bound
    # roll barely moves the ground straight ahead but moves the road's edges: 10 m off-centre at 50 m, about
    # 1 m per degree, so a third of a degree (not the upper bound, as a tolerance taken on the centre line gave)
    assert 0.15 <= tolerances["roll"] <= 0.4
    # a height change of 1 m moves the ground at 50 m by ~50/6 m: tolerance ~0.036 m, raised to the height floor
    geometric = tolerances_from_geometry(*typical_pole(), min_height_m=0.0)
    assert geometric["tz"] == pytest.approx(0.3 * 6.0 / 50.0, rel=0.2)
    assert tolerances["tz"] == pytest.approx(0.15)


def test_the_height_floor_is_the_carrying_estimators():
    """RECO's tracked height wanders by ~0.15 m with traffic; the homography's (which carries height in
    "fused") by at most 0.014 m on calm matrix logs: a 0.15 m height change is within the fused tolerance."""
    assert height_floor_m("reco") == 0.15 and height_floor_m(None) == 0.15
    assert height_floor_m("fused") == height_floor_m("homography") == 0.05
    fused = tolerances_from_geometry(*typical_pole(), min_height_m=height_floor_m("fused"))
    assert fused["tz"] == pytest.approx(0.05)  # the geometric 0.036 m raised to the homography's floor
    assert 3 * fused["tz"] <= 0.15 + 1e-9  # a 0.15 m height shake is three fused tolerances


def test_a_tolerance_changed_mid_log_applies_from_then_on(tolerances):
    t, near, far = noisy_series(40.0, seed=4, outlier_rate=0.0)
    add(near, far, AXES.index("tz"), np.where(t >= 25.0, 0.1, 0.0))
    fixed = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    assert not [e for e in only(fixed.episodes, "persistent") if e.axis == "tz"]  # 0.1 m < 0.15 m floor
    tracker = DriftTracker(TrackerConfig(reference_s=10.0), tolerances)
    for i in range(len(t)):
        if t[i] == 15.0:
            tracker.set_tolerances({"tz": 0.05})
        tracker.update(t[i], near[i], far[i])
    tracker.finish(float(t[-1]))
    assert tracker.tolerances["tz"] == 0.05
    assert tracker.thresholds()["persistent"][2, 5] >= tracker.config.detect_fraction * 0.05
    found = [e for e in only(tracker.episodes, "persistent") if e.axis == "tz"]
    assert len(found) == 1 and found[0].level == pytest.approx(0.1, abs=0.03)
    with pytest.raises(ValueError):
        tracker.set_tolerances({"bogus": 1.0})


def test_tolerances_scale_with_range_and_overrides():
    near = tolerances_from_geometry(*typical_pole(), range_m=25.0)
    far = tolerances_from_geometry(*typical_pole(), range_m=50.0)
    assert near["yaw"] > far["yaw"]
    over = tolerances_from_geometry(*typical_pole(), overrides={"yaw": 0.5})
    assert over["yaw"] == 0.5
    tracker = DriftTracker(TrackerConfig(tolerance_overrides={"tz": 0.1}), far)
    assert tracker.tolerances["tz"] == 0.1 and tracker.tolerances["yaw"] == far["yaw"]


# ----------------------------------------------------------------------------- persistent drift


def test_yaw_ramp_is_persistent_with_early_onset_and_accurate_level(tolerances):
    t, near, far = noisy_series(40.0, seed=1)
    add(near, far, YAW, 1.0 * np.clip((t - 10.0) / 20.0, 0.0, 1.0))  # +1 deg from 10 s to 30 s
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)

    persistent = only(tracker.episodes, "persistent")
    assert [(e.axis, e.region) for e in persistent] == [("yaw", "both")]
    ep = persistent[0]
    assert abs(ep.start_s - 10.0) <= 5.0
    assert ep.confirmed_s is not None and ep.confirmed_s > ep.start_s
    assert ep.end_s is None
    assert ep.level == pytest.approx(1.0, abs=0.15)
    assert len(severities(tracker.alerts, "recalibrate")) == 1
    offset, sigma = tracker.persistent_offset()
    assert offset[YAW] == pytest.approx(1.0, abs=0.15)
    assert np.count_nonzero(offset) == 1 and 0 < sigma[YAW] < 0.1
    assert tracker.verdict() == "drift"


@pytest.mark.parametrize("axis, amount, tol", [("yaw", 1.0, 0.15), ("tz", -0.3, 0.08)])
def test_step_is_persistent(tolerances, axis, amount, tol):
    t, near, far = noisy_series(60.0, seed=2)
    i = AXES.index(axis)
    add(near, far, i, np.where(t >= 20.0, amount, 0.0))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)

    persistent = only(tracker.episodes, "persistent")
    assert [e.axis for e in persistent] == [axis]
    assert abs(persistent[0].start_s - 20.0) <= 5.0
    assert persistent[0].level == pytest.approx(amount, abs=tol)
    recal = severities(tracker.alerts, "recalibrate")
    assert len(recal) == 1 and recal[0].axis == axis and recal[0].unit == ("deg" if axis == "yaw" else "m")
    # the step is not also a transient
    assert not [e for e in only(tracker.episodes, "transient") if e.axis == axis]
    times = [a.t_s for a in tracker.alerts]
    assert times == sorted(times)


def test_a_wobble_at_the_end_of_the_log_does_not_replace_the_settled_level(tolerances):
    t, near, far = noisy_series(60.0, seed=8, outlier_rate=0.0)
    add(near, far, YAW, np.where(t >= 20.0, 1.0, 0.0))
    add(near, far, YAW, np.where(t >= 58.0, 0.6, 0.0))  # the last 2 s: the estimates wander off
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    found = [e for e in only(tracker.episodes, "persistent") if e.axis == "yaw"]
    assert len(found) == 1
    assert found[0].level == pytest.approx(1.0, abs=0.1)  # where it sat for 38 s, not the last 2 s


def test_explicit_reference_from_an_earlier_run(tolerances):
    t, near, far = noisy_series(60.0, seed=3)
    first = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=20.0), tolerances)
    reference = first.reference_level()
    # a later log of the same camera that starts already moved by +0.8 deg yaw
    t2, near2, far2 = noisy_series(30.0, seed=4)
    near2[:] = near2 - near2.mean(axis=0) + near.mean(axis=0)  # same site bias as the first run
    far2[:] = far2 - far2.mean(axis=0) + far.mean(axis=0)
    add(near2, far2, YAW, np.full(len(t2), 0.8))
    later = DriftTracker.fit(t2, near2, far2, TrackerConfig(reference_s=20.0), tolerances, reference=reference)
    persistent = only(later.episodes, "persistent")
    assert [e.axis for e in persistent] == ["yaw"]
    assert persistent[0].level == pytest.approx(0.8, abs=0.15)


# ----------------------------------------------------------------------------- transient jitter

BURSTS = [  # start_s, axis, peak (display units), frequency_hz
    (15.0, "yaw", 2.0, 2.0), (25.0, "pitch", 1.5, 3.0), (35.0, "yaw", 1.2, 1.5), (45.0, "tz", 0.3, 2.0),
    (55.0, "pitch", 2.0, 2.0), (65.0, "ty", 0.8, 2.0), (75.0, "yaw", 1.5, 2.5), (85.0, "tx", 0.8, 2.0),
    (95.0, "tz", 0.4, 3.0), (105.0, "pitch", 1.2, 1.5),
]


@pytest.mark.parametrize("seed", [0, 1])
def test_jitter_bursts_are_transient(tolerances, seed):
    t, near, far = noisy_series(120.0, seed=seed)
    for start, axis, peak, freq in BURSTS:
        add(near, far, AXES.index(axis), damped_jitter(t, start, 3.0, peak, freq))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)

    assert only(tracker.episodes, "persistent") == []
    assert severities(tracker.alerts, "recalibrate") == []
    transients = only(tracker.episodes, "transient")
    found = sum(any(e.axis == axis and abs(e.start_s - start) <= 3.0 for e in transients)
                for start, axis, _, _ in BURSTS)
    assert found / len(BURSTS) >= 0.9
    for e in transients:
        assert e.end_s is not None and e.end_s >= e.start_s and e.confirmed_s is None
        assert abs(e.level) < 0.2 * (1.0 if e.axis in ("roll", "pitch", "yaw") else 0.25)
    assert tracker.verdict() == "jitter"
    assert tracker.jitter_rms()[YAW] > tracker.jitter_rms()[AXES.index("roll")]
    np.testing.assert_array_equal(tracker.persistent_offset()[0], np.zeros(6))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_step_too_small_to_confirm_is_not_reported_as_jitter(tolerances, seed):
    # a yaw step just under the persistent threshold (detect_fraction of the tolerance), seen by a precise
    # estimator: the trailing level lags it for a second or two, which looks like a burst, but the camera never
    # came back, so it is not a transient
    t, near, far = precise_series(60.0, seed)
    step = (TrackerConfig().detect_fraction - 0.05) * tolerances["yaw"]
    add(near, far, YAW, np.where(t >= 30.0, step, 0.0))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    assert [e for e in only(tracker.episodes, "transient") if e.axis == "yaw"] == []
    # ... while the same tracker without the review calls it jitter
    unreviewed = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0, review_bursts=False),
                                  tolerances)
    assert [e.axis for e in only(unreviewed.episodes, "transient")] == ["yaw"]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_wobble_a_second_before_a_small_step_is_not_its_onset(tolerances, seed):
    # half the tolerance for 1.4 s, back at the reference for 0.8 s, then a step of the tolerance: the step is
    # dated at its own frame, not at the wobble (beyond a third of the change, with the 0.8 s back within the
    # 10 % of frames up to the confirmation that the dating forgives)
    t, near, far = precise_series(60.0, seed)
    tol = tolerances["yaw"]
    add(near, far, YAW, np.where((t >= 27.8) & (t < 29.2), 0.5 * tol, 0.0) + np.where(t >= 30.0, tol, 0.0))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    found = [e for e in only(tracker.episodes, "persistent") if e.axis == "yaw"]
    assert len(found) == 1 and 29.5 <= found[0].start_s <= 30.5, found
    without = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0, onset_gap_s=1e9), tolerances)
    assert [e.start_s for e in only(without.episodes, "persistent") if e.axis == "yaw"][0] < 29.0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_ramp_is_a_drift_not_jitter(tolerances, seed):
    t, near, far = precise_series(60.0, seed)
    add(near, far, YAW, np.clip((t - 30.0) / 3.0, 0.0, 1.0) * 2.0)  # a 3 s ramp to 2 deg
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    assert [(e.kind, e.axis) for e in tracker.episodes] == [("persistent", "yaw")]


def test_a_step_during_a_burst_is_both_a_transient_and_a_drift(tolerances):
    t, near, far = precise_series(60.0, 4)
    add(near, far, YAW, damped_jitter(t, 20.0, 3.0, 1.5, 1.5))
    add(near, far, YAW, np.where(t >= 21.5, 1.0, 0.0))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    kinds = sorted((e.kind, e.axis) for e in tracker.episodes)
    assert kinds == [("persistent", "yaw"), ("transient", "yaw")]
    transient, = only(tracker.episodes, "transient")
    assert abs(transient.start_s - 20.0) <= 1.0


@pytest.mark.parametrize("frequency_hz, multiple", [(1.0, 2.0), (1.5, 2.0), (2.0, 2.0), (1.5, 3.0), (2.5, 3.0)])
@pytest.mark.parametrize("axis", ["pitch", "yaw", "tz"])
def test_a_shake_swings_both_ways_and_is_jitter(tolerances, axis, frequency_hz, multiple):
    # the simulator's shake (its second swing about half its first); from 1.5 Hz on its first swing is one
    # frame at 10 fps, which the Hampel filter replaces until the next swing shows it was motion
    t, near, far = precise_series(40.0, 5)
    add(near, far, AXES.index(axis), damped_jitter(t, 20.0, 2.5, multiple * tolerances[axis], frequency_hz))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    assert [(e.kind, e.axis) for e in tracker.episodes] == [("transient", axis)]


def ridge_slide(t: np.ndarray, basis: np.ndarray, start_s: float, tz_m: float) -> np.ndarray:
    """(N, 6) a fit sliding along the pitch / height / forward ridge and back twice: tz_m of height, with the
    pitch and forward offset that leave the working-range ground where it was (least squares on ``basis``)."""
    columns = basis.reshape(-1, 6)
    pitch_tx = columns[:, [PITCH, AXES.index("tx")]]
    compensate = np.linalg.lstsq(pitch_tx, -columns[:, TZ] * tz_m, rcond=None)[0]
    step = np.zeros(6)
    step[TZ], step[PITCH], step[AXES.index("tx")] = tz_m, compensate[0], compensate[1]
    on = ((t >= start_s) & (t < start_s + 1.0)) | ((t >= start_s + 2.0) & (t < start_s + 3.0))
    return np.where(on[:, None], step, 0.0)


def test_the_ground_displacement_basis_moves_the_working_range_ground_by_the_tolerance():
    K, T, size = typical_pole()
    basis = ground_displacement_basis(K, T, size)
    tolerances = tolerances_from_geometry(K, T, size, rotation_bounds_deg=(0.0, 2.0), translation_bounds_m=(0.0, 9.0),
                                          min_height_m=0.0)
    assert basis.shape[1:] == (2, 6) and len(basis) > 50
    for a, axis in enumerate(AXES):
        moved = np.linalg.norm(basis[:, :, a] * tolerances[axis], axis=1)
        assert np.quantile(moved, 0.9) == pytest.approx(0.3, rel=0.1), axis  # the tolerance's 0.3 m at 50 m
    # read with the nominal pose, an image taken from higher up puts the ground at 50 m nearer (-x, about
    # 50 / 6 m per metre), one taken pitched down (+) puts it further: the two are what a fit can confuse
    assert basis[:, 0, TZ].mean() == pytest.approx(-50.0 / 6.0, rel=0.05)
    assert basis[:, 0, PITCH].mean() > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_fit_that_slides_along_pitch_and_height_without_moving_the_ground_is_no_jitter(tolerances, seed):
    # heavy traffic over the near ground: the fit hops between explanations that put the working-range ground
    # in the same place; tz alone swings by 2.5 tolerances, but the ground does not move
    K, T, size = typical_pole()
    basis = ground_displacement_basis(K, T, size)
    t, near, far = precise_series(40.0, seed)
    slide = ridge_slide(t, basis, 20.0, 2.5 * tolerances["tz"])
    near += slide
    far += slide
    blind = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    assert ("transient", "tz") in [(e.kind, e.axis) for e in blind.episodes]  # per axis, it looks like a shake
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances, displacement_basis=basis)
    assert tracker.episodes == []


@pytest.mark.parametrize("axis", ["pitch", "tz", "tx", "yaw"])
def test_a_shake_that_moves_the_ground_stays_jitter_with_the_basis(tolerances, axis):
    K, T, size = typical_pole()
    t, near, far = precise_series(40.0, 5)
    add(near, far, AXES.index(axis), damped_jitter(t, 20.0, 2.5, 2.0 * tolerances[axis], 2.0))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances,
                               displacement_basis=ground_displacement_basis(K, T, size))
    assert [(e.kind, e.axis) for e in tracker.episodes] == [("transient", axis)]


def test_a_displacement_basis_of_the_wrong_shape_is_refused(tolerances):
    with pytest.raises(ValueError, match="displacement_basis"):
        DriftTracker(TrackerConfig(), tolerances, displacement_basis=np.zeros((10, 6)))


def test_the_filter_gives_back_a_lone_sample_once_the_next_one_shows_motion(tolerances):
    t, near, far = precise_series(30.0, 3)
    spike = np.zeros_like(t)
    spike[150], spike[152] = 0.6, -0.5  # a fast shake's first two swings, one frame each
    spike[250] = 0.6  # a lone outlier
    add(near, far, YAW, spike)
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    rows = tracker.tracks()
    yaw = rows[(rows["axis"] == "yaw") & (rows["region"] == "near")].set_index("t_s")
    filtered = yaw["filtered"]
    assert filtered.loc[15.0] == pytest.approx(yaw["value"].loc[15.0])  # given back when 15.2 stood out too
    assert filtered.loc[15.2] == pytest.approx(yaw["value"].loc[15.2])
    assert abs(filtered.loc[25.0]) < 0.05  # alone: replaced by the window's median


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_dip_of_the_estimate_that_comes_back_is_not_jitter(tolerances, seed):
    # the estimate dips by 2.3 tolerances for 0.8 s and comes back, without the swing to the other side that a
    # shaking camera makes (an estimator misled for a moment by traffic over its ground): no episode at all
    t, near, far = precise_series(40.0, seed)
    add(near, far, TZ, np.where((t >= 20.0) & (t < 20.8), -2.3 * tolerances["tz"], 0.0))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    assert tracker.episodes == []
    # ... while the same tracker that only takes out a step or a ramp calls it jitter
    unswung = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0, burst_must_swing=False), tolerances)
    assert [(e.kind, e.axis) for e in unswung.episodes] == [("transient", "tz")]


def test_excursion_residual_takes_out_the_best_dip_and_leaves_a_swing():
    t = np.arange(60) / FPS
    dip = np.where((t >= 2.0) & (t < 2.8), -1.0, 0.0)
    dip[10] = np.nan
    residual, (start, end, rest, level) = excursion_residual(t, dip)
    assert (start, end, rest, level) == pytest.approx((2.0, 2.8, 0.0, -1.0)) and np.isnan(residual[10])
    np.testing.assert_allclose(residual[np.isfinite(residual)], 0.0, atol=1e-12)
    swing = damped_jitter(t, 2.0, 2.5, 1.0, 1.0)
    residual, _ = excursion_residual(t, swing)
    assert np.nanmax(np.abs(residual)) > 0.45  # the swings the one excursion did not take
    short, (start, end, rest, level) = excursion_residual(t[:7], dip[:7])
    assert np.isnan(start) and np.isnan(end) and rest == level and np.nanmean(short) == pytest.approx(0.0)
    with pytest.raises(ValueError):
        excursion_residual(t, dip[:10])


def test_transition_residual_takes_out_the_best_step_or_ramp():
    t = np.arange(40) / FPS
    step = np.where(t >= 1.0, 2.0, 0.0)
    step[3] = np.nan
    residual, (start_s, end_s) = transition_residual(t, step)
    assert 0.9 - 1e-9 <= start_s <= end_s <= 1.0 + 1e-9  # between the last frame before and the first after
    np.testing.assert_allclose(residual[np.isfinite(step)], 0.0, atol=1e-12)
    assert np.isnan(residual[3])
    ramp = np.clip((t - 1.0) / 1.5, 0.0, 1.0) * 0.8
    residual, (start_s, end_s) = transition_residual(t, ramp)
    assert (start_s, end_s) == (pytest.approx(1.0), pytest.approx(2.5))
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)
    wave = np.sin(2 * math.pi * 1.5 * t)
    assert np.std(transition_residual(t, wave)[0]) > 0.8 * np.std(wave)  # an oscillation is not a change of level
    with pytest.raises(ValueError):
        transition_residual(t, np.zeros(3))
    # a long series (30 s at 30 fps) is searched coarsely, then finely: the step is still found to the sample
    t = np.arange(900) / 30.0
    residual, (start_s, end_s) = transition_residual(t, np.where(t >= 10.0, 1.0, 0.0))
    assert end_s - start_s < 0.05 and abs(start_s - 10.0) < 0.05
    assert np.abs(residual).max() < 1e-9


def test_a_burst_whose_samples_alternate_with_zeros_is_not_filtered_away(tolerances):
    # 2.5 Hz sampled at 10 fps: +A, 0, -A, 0, ... no two frames in a row stand out from the trailing median,
    # which is the pattern a precise estimator (the homography) gives of a fast yaw shake
    t = np.arange(200) / FPS
    rng = np.random.default_rng(3)
    near = rng.normal(0.0, 0.01, (len(t), 6))
    far = near + rng.normal(0.0, 0.002, (len(t), 6))
    burst = damped_jitter(t, 8.0, 3.0, 1.2, 2.5)
    add(near, far, YAW, burst)
    assert np.all(np.abs(burst[80:110:2]) < 1e-9)  # every other frame of the burst is exactly at rest
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=5.0), tolerances)
    transients = only(tracker.episodes, "transient")
    assert [e.axis for e in transients] == ["yaw"]
    assert abs(transients[0].start_s - 8.0) <= 1.0 and transients[0].peak > 0.5
    assert only(tracker.episodes, "persistent") == []


# ----------------------------------------------------------------------------- calm, NaN, API


def test_calm_series_gives_nothing(tolerances):
    t, near, far = noisy_series(300.0, seed=5)
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(), tolerances)
    assert tracker.episodes == []
    assert tracker.alerts == []
    assert tracker.verdict() == "healthy"
    offset, _ = tracker.persistent_offset()
    np.testing.assert_array_equal(offset, np.zeros(6))
    noise = tracker.noise_sigma()  # near and far estimates match the simulated noise
    np.testing.assert_allclose(noise[:2], np.broadcast_to(NOISE_SD, (2, 6)), rtol=0.25)


def test_nan_frames_are_tolerated(tolerances):
    t, near, far = noisy_series(60.0, seed=6)
    rng = np.random.default_rng(0)
    near[rng.random(len(t)) < 0.2] = np.nan  # whole frames skipped in one region
    far[rng.random(len(t)) < 0.1, YAW] = np.nan  # single components missing
    near[300:330] = np.nan  # a 3 s gap in near
    far[300:330] = np.nan  # ... and in far
    add(near, far, YAW, np.where(t >= 20.0, 1.0, 0.0))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    persistent = only(tracker.episodes, "persistent")
    assert [e.axis for e in persistent] == ["yaw"]
    assert persistent[0].level == pytest.approx(1.0, abs=0.15)
    tracks = tracker.tracks()
    assert len(tracks) == len(t) * 6 * 3
    assert set(tracks.columns) >= {"t_s", "axis", "region", "value", "level", "transient", "reference"}
    assert set(tracks["region"]) == {"near", "far", "both"}


def test_update_api_and_reference_roundtrip(tolerances):
    t, near, far = noisy_series(20.0, seed=7)
    tracker = DriftTracker(TrackerConfig(reference_s=5.0), tolerances)
    for i in range(len(t)):
        tracker.update(float(t[i]), near[i], far[i])
    tracker.finish(float(t[-1]))
    ref = tracker.reference_level()
    assert set(ref) >= {"near", "far"} and set(ref["near"]) == set(AXES)
    np.testing.assert_allclose([ref["near"][a] for a in AXES], np.median(near[:50], axis=0), atol=0.1)
    with pytest.raises(RuntimeError):
        tracker.update(100.0, near[0], far[0])
    with pytest.raises(ValueError):
        DriftTracker(TrackerConfig(), {"yaw": 0.3})  # tolerances for every axis are required


# ----------------------------------------------------------------------------- reference window


def test_reference_window_is_the_first_minute_or_a_quarter_of_a_short_log():
    assert reference_seconds(3600.0) == 60.0
    assert reference_seconds(40.0) == 10.0
    assert reference_seconds(2.0) == 1.0  # at least a second
    assert reference_seconds(40.0, requested_s=5.0) == 5.0
    assert TrackerConfig().reference_window() == 60.0  # length unknown (an online tracker): the first minute
    assert TrackerConfig(reference_max_s=30.0).reference_window(3600.0) == 30.0
    assert TrackerConfig(reference_s=7.0).reference_window(3600.0) == 7.0


def test_the_reference_is_measured_over_the_reference_window(tolerances):
    t, near, far = noisy_series(40.0, seed=12, outlier_rate=0.0)
    near[t >= 8.0] += 1.0  # everything after the first 8 s is shifted: only a 5 s window misses it
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=5.0), tolerances)
    ref = tracker.reference_level()
    np.testing.assert_allclose([ref["near"][a] for a in AXES], np.median(near[t < 5.0], axis=0), atol=0.1)


# ----------------------------------------------------------------------------- detectors


def test_transient_detector_reports_a_burst_once_it_has_stayed_below_threshold():
    detector = TransientDetector(TransientConfig(clear_s=0.5, min_duration_s=0.5), n_channels=2)
    assert detector.fit() is detector
    threshold = np.array([1.0, 1.0])
    bursts = []
    for i in range(40):
        t = i / FPS
        amp = np.array([2.0 if 1.0 <= t < 2.0 else 0.1, 2.0 if t == 3.0 else 0.1])  # channel 1: one frame only
        bursts += detector.update(t, amp, amp, threshold)
    assert [(b.channel, b.start_s) for b in bursts] == [(0, 1.0)]
    assert bursts[0].end_s == pytest.approx(1.9) and bursts[0].amp_max == 2.0
    assert not detector.active.any()


# ----------------------------------------------------------------------------- properties


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float64, hnp.array_shapes(min_dims=2, max_dims=2, max_side=9),
                  elements=st.one_of(st.floats(-1e6, 1e6), st.just(np.nan))))
def test_nanmedian_columns_is_numpys_nanmedian(a):
    med, n = nanmedian_columns(a)
    np.testing.assert_array_equal(n, np.isfinite(a).sum(axis=0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy warns about all-NaN columns
        expected = np.nanmedian(a, axis=0)
    np.testing.assert_allclose(med, expected, rtol=1e-12, atol=1e-9, equal_nan=True)


@settings(max_examples=15, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6), st.lists(st.floats(-3.0, 3.0), min_size=6, max_size=6),
       st.integers(20, 400))
def test_a_constant_signal_never_opens_an_episode(tolerances, near_value, far_value, frames):
    t = np.arange(frames) / FPS
    near = np.tile(near_value, (frames, 1))
    far = np.tile(far_value, (frames, 1))
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=5.0), tolerances)
    assert tracker.episodes == [] and tracker.alerts == [] and tracker.verdict() == "healthy"


def _quantised(x: np.ndarray) -> np.ndarray:
    return np.round(x * 1024.0) / 1024.0  # dyadic values: sums and differences stay exact


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**16), st.lists(st.integers(-64, 64), min_size=6, max_size=6))
def test_shifting_every_input_by_a_constant_changes_nothing(tolerances, seed, shift_steps):
    t, near, far = noisy_series(30.0, seed=seed)
    add(near, far, YAW, np.where(t >= 12.0, 1.0, 0.0))
    add(near, far, PITCH, damped_jitter(t, 20.0, 3.0, 1.5, 2.0))
    near, far = _quantised(near), _quantised(far)
    shift = np.array(shift_steps) / 32.0  # up to 2 display units, exact
    a = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=8.0), tolerances)
    b = DriftTracker.fit(t, near + shift, far + shift, TrackerConfig(reference_s=8.0), tolerances)
    key = [(e.kind, e.axis, e.region, e.start_s, e.end_s, e.confirmed_s) for e in a.episodes]
    assert key == [(e.kind, e.axis, e.region, e.start_s, e.end_s, e.confirmed_s) for e in b.episodes]
    np.testing.assert_allclose([e.level for e in a.episodes], [e.level for e in b.episodes], atol=1e-9)
    assert [(x.t_s, x.severity, x.axis) for x in a.alerts] == [(x.t_s, x.severity, x.axis) for x in b.alerts]
    np.testing.assert_allclose(a.persistent_offset()[0], b.persistent_offset()[0], atol=1e-9)


def test_axes_left_unmeasured_after_the_reference_window_are_named_with_when_they_were_last_seen(tolerances):
    """A view the estimator lost after the reference window (NaN on ty from 12 s) gives no evidence of health
    there: the tracker counts the measured frames per axis, and below min_measured_share names the axis."""
    t, near, far = precise_series(40.0, seed=3)
    ty = AXES.index("ty")
    near[t >= 12.0, ty] = np.nan
    far[t >= 12.0, ty] = np.nan
    tracker = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances)
    assert tracker.verdict() == "unknown"  # nothing found, but ty was not watched: no evidence of health
    assert tracker.unmeasured_axes() == ["ty_m"]
    assert tracker.evidence_gap() == ("ty_m measured on as few as 20 of the 300 frames after the reference window "
                                      "(last at 11.9 s); healthy needs 50% of them")
    coverage = tracker.coverage()
    assert coverage["frames"] == 300  # the 30 s after the 10 s reference window, at 10 fps
    assert coverage["measured"]["ty_m"] == 20 and coverage["measured"]["yaw_deg"] == 300
    assert coverage["last_measured_s"]["ty_m"] == pytest.approx(11.9)
    # measured on 60 % of those frames: enough at the default share, not at 0.7
    near[t >= 12.0, ty] = far[t >= 12.0, ty] = np.where(np.arange((t >= 12.0).sum()) % 5 < 3, 0.0, np.nan)
    assert DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0), tolerances).unmeasured_axes() == []
    strict = DriftTracker.fit(t, near, far, TrackerConfig(reference_s=10.0, min_measured_share=0.7), tolerances)
    assert strict.unmeasured_axes() == ["ty_m"]


def test_the_ground_displacement_basis_refuses_bad_inputs_and_is_empty_without_visible_ground():
    K, T, size = typical_pole()
    with pytest.raises(ValueError, match="range_m"):
        ground_displacement_basis(K, T, size, range_m=0.0)
    with pytest.raises(ValueError, match="must be"):
        ground_displacement_basis(K[:2], T, size)
    # a camera looking up at the sky sees no ground: an empty basis, and the tracker judges each axis alone
    up = nominal_extrinsic(6.0, math.radians(-30.0)).numpy()
    empty = ground_displacement_basis(K, up, size)
    assert empty.shape == (0, 2, 6)
    assert DriftTracker(TrackerConfig(), tolerances_from_geometry(K, T, size), displacement_basis=empty
                        )._ground_projection is None

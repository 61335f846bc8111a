"""The monitor with the bundled model, default estimator (fused), on freshly simulated logs (new seeds,
magnitudes and times).

The product's promises, at the goals: a 1 deg yaw drift and a 0.3 m height step are found as persistent on
the right axis and on no other, dated within 5 s, measured within 0.15 deg / 0.08 m, with a recalibrate
alert; jitter bursts (yaw, pitch, roll; up to 2 deg, back within 3 s) are all found as transient episodes
and raise no persistent episode; a calm camera raises nothing. Measured figures are in the README
("Accuracy of the monitor"); RECO alone (``--estimator reco``) reads part of a height step as pitch.
"""

from __future__ import annotations

import pandas as pd
import pytest

from reco_monitor.logs import open_log
from reco_monitor.monitor import MonitorOptions, monitor_log
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate

pytestmark = pytest.mark.slow  # the bundled model on simulated logs: a minute or more

YAW_LEVEL_TOL_DEG = 0.15  # the goal; measured 0.008 and 0.017 here (fused)

HEADER = """
duration_s = 32
fps = 10
seed = {seed}
site = "{site}"
image_size = [480, 272]
[noise]
axes = ["pitch", "yaw", "tz"]
sigma = [0.02, 0.02, 0.003]
"""


@pytest.fixture(scope="module")
def model():
    return load_replay_model(None, threads=2)


def replay(model, tmp_path, name, text):
    path = tmp_path / f"{name}.mcap"
    simulate(parse_scenario(text, f"{name}.toml"), path, jpeg_quality=70)
    result = monitor_log(open_log(path), model, MonitorOptions(ReplayOptions(batch_size=8), maps_every=0))
    episodes = result.episodes_frame()
    alerts = pd.DataFrame(result.alerts(), columns=["t_s", "camera", "severity", "axis", "magnitude", "unit",
                                                    "message", "corrected_extrinsic"])
    return result, episodes, alerts


def persistent_on(episodes, axis):
    return episodes[(episodes["kind"] == "persistent") & (episodes["axis"] == axis)]


@pytest.mark.parametrize("site, seed, kind, start_s, amplitude", [
    ("intersection-a", 101, "ramp", 9.0, 1.0),
    ("junction-d", 102, "step", 12.0, -1.0),
    ("highway-c-sloped", 106, "step", 11.0, 1.0),  # +3 % beyond 60 m, -2 % beyond 130 m: no camera motion
])
def test_a_persistent_yaw_drift_is_found_dated_measured_and_alerted(model, tmp_path, site, seed, kind, start_s,
                                                                   amplitude):
    end = f"end_s = {start_s + 6.0}\n" if kind == "ramp" else ""
    text = HEADER.format(seed=seed, site=site) + f"""
[[perturbation]]
kind = "{kind}"
axis = "yaw"
start_s = {start_s}
{end}amplitude = {amplitude}
"""
    result, episodes, alerts = replay(model, tmp_path, f"yaw-{kind}", text)
    found = persistent_on(episodes, "yaw")
    assert len(found) == 1, episodes.to_string()
    assert abs(found["start_s"].iloc[0] - start_s) <= 5.0
    assert abs(found["level"].iloc[0] - amplitude) <= YAW_LEVEL_TOL_DEG, found.to_string()
    assert ((alerts["severity"] == "recalibrate") & (alerts["axis"] == "yaw")).any()
    assert result.verdict("cam0") == "drift"
    others = episodes[(episodes["kind"] == "persistent") & (episodes["axis"] != "yaw")]
    assert others.empty, others.to_string()


def test_a_height_step_is_found_on_z(model, tmp_path):
    text = HEADER.format(seed=103, site="intersection-b") + """
[[perturbation]]
kind = "step"
axis = "tz"
start_s = 11.0
amplitude = -0.3
"""
    result, episodes, alerts = replay(model, tmp_path, "z-step", text)
    found = persistent_on(episodes, "tz")
    assert len(found) == 1, episodes.to_string()
    assert abs(found["start_s"].iloc[0] - 11.0) <= 5.0
    assert abs(found["level"].iloc[0] - (-0.3)) <= 0.08, found.to_string()
    assert ((alerts["severity"] == "recalibrate") & (alerts["axis"] == "tz")).any()
    others = episodes[(episodes["kind"] == "persistent") & (episodes["axis"] != "tz")]
    assert others.empty, others.to_string()


def test_jitter_bursts_are_transient_and_raise_no_recalibration(model, tmp_path):
    # axis, start s, peak deg, Hz (2.5 Hz at 10 fps: every other frame near rest, the pre-filter must keep it)
    bursts = [("yaw", 8.0, 2.0, 2.0), ("pitch", 13.0, 1.5, 3.0), ("roll", 18.0, 1.0, 1.5), ("yaw", 23.0, -1.2, 2.5),
              ("pitch", 28.0, 2.0, 2.0)]
    text = HEADER.format(seed=104, site="intersection-a")
    for axis, start, amplitude, frequency_hz in bursts:
        text += f"""
[[perturbation]]
kind = "jitter"
axis = "{axis}"
start_s = {start}
duration_s = 2.5
amplitude = {amplitude}
frequency_hz = {frequency_hz}
"""
    result, episodes, alerts = replay(model, tmp_path, "jitter", text)
    assert (episodes["kind"] == "persistent").sum() == 0, episodes.to_string()
    assert not (alerts["severity"] == "recalibrate").any()
    transient = episodes[episodes["kind"] == "transient"]
    found = sum(any((transient["axis"] == axis) & ((transient["start_s"] - start).abs() <= 5.0))
                for axis, start, _, _ in bursts)
    assert found / len(bursts) >= 0.9, transient.to_string()
    assert result.verdict("cam0") == "jitter"


@pytest.mark.parametrize("site, seed", [("highway-c", 105), ("boulevard-e-sloped", 107)])
def test_a_calm_camera_raises_nothing(model, tmp_path, site, seed):
    result, episodes, alerts = replay(model, tmp_path, "calm", HEADER.format(seed=seed, site=site))
    assert episodes.empty, episodes.to_string()
    assert alerts.empty, alerts.to_string()
    assert result.verdict("cam0") == "healthy"

"""Scenario files: parsing, validation errors, per-frame offsets and episode labels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from reco_monitor.scenario import (
    JITTER_END_FRACTION,
    Episode,
    ScenarioError,
    list_presets,
    load_preset,
    load_scenario,
    parse_scenario,
)

ISSUE_EXAMPLE = """
duration_s = 120
fps = 10
seed = 7
site = "intersection-a"
image_size = [1920, 1080]
[[perturbation]]
kind = "jitter"
axis = "yaw"
start_s = 20.0
duration_s = 3.0
amplitude = 1.5
frequency_hz = 2.0
[[perturbation]]
kind = "ramp"
axis = "yaw"
start_s = 40.0
end_s = 70.0
amplitude = 1.0
[[perturbation]]
kind = "step"
axis = "tz"
start_s = 90.0
amplitude = -0.3
[noise]
axes = ["yaw", "pitch", "tz"]
sigma = [0.05, 0.03, 0.01]
"""


def test_bundled_presets_all_parse():
    names = list_presets()
    for required in ("calm", "jitter", "drift-yaw", "drift-z", "remount-step", "mixed", "two-cameras"):
        assert required in names
    for name in names:
        scenario = load_preset(name)
        assert scenario.name == name
        assert scenario.n_frames == round(scenario.duration_s * scenario.fps)
        for cam in scenario.cameras:
            cam.make_site()  # the site (with overrides) exists
            timeline = scenario.timeline(cam)
            assert timeline.offset_display.shape == (scenario.n_frames, 6)
            assert np.all(np.isfinite(timeline.offset_display))
    assert [c.name for c in load_preset("two-cameras").cameras] == ["cam0", "cam1"]


def test_issue_example_offsets():
    scenario = parse_scenario(ISSUE_EXAMPLE, source="example.toml")
    assert scenario.duration_s == 120 and scenario.fps == 10 and scenario.seed == 7
    assert scenario.image_size == (1920, 1080)
    cam = scenario.cameras[0]
    assert cam.site_name == "intersection-a" and cam.name == "cam0"
    t = np.linspace(0, 119.9, 12000)
    clean = cam.perturbation_display(t)
    yaw, tz = clean[:, 2], clean[:, 5]
    # Jitter: exactly the amplitude at its peak, zero outside [20, 23], back to 0 at the end.
    window = (t >= 20) & (t <= 23)
    assert np.max(np.abs(yaw[window])) == pytest.approx(1.5, rel=2e-3)
    assert np.all(yaw[t < 20] == 0)
    jitter = cam.perturbations[0]
    assert jitter.values(np.array([20.0, 23.0]))[0] == 0.0
    assert abs(jitter.values(np.array([23.0]))[0]) < 1e-12
    assert abs(jitter.values(np.array([22.95]))[0]) < 0.05  # tapering into 0
    assert np.all(yaw[(t > 23) & (t < 40)] == 0)
    # Ramp: linear from 40 to 70 s, then holds at 1 deg; the step adds -0.3 m from 90 s on.
    ramp = cam.perturbations[1]
    assert ramp.values(np.array([40.0, 55.0, 70.0, 100.0])).tolist() == pytest.approx([0.0, 0.5, 1.0, 1.0])
    assert np.all(tz[t < 90] == 0) and np.all(tz[t >= 90] == -0.3)
    # Noise only on the listed axes, with roughly the given sigma.
    noise = cam.noise_display(20000)
    assert np.all(noise[:, [0, 3, 4]] == 0)
    assert noise[:, 2].std() == pytest.approx(0.05, rel=0.05)
    assert noise[:, 1].std() == pytest.approx(0.03, rel=0.05)
    assert noise[:, 5].std() == pytest.approx(0.01, rel=0.05)


def test_jitter_envelope_decays_to_five_percent():
    scenario = parse_scenario("""
duration_s = 10
fps = 10
[[perturbation]]
kind = "jitter"
axis = "pitch"
start_s = 1.0
duration_s = 4.0
amplitude = 2.0
frequency_hz = 5.0
""")
    p = scenario.cameras[0].perturbations[0]
    tau = np.linspace(0, 4.0, 40001)
    values = np.abs(p.values(1.0 + tau))
    first = values[tau < 0.5].max()
    last = values[(tau > 3.5) & (tau < 3.8)].max()
    # env = (exp(-k tau) - e_D) / (1 - e_D), k = ln(20) / D, e_D = exp(-k D) = 5 %: the exponential is at
    # 5 % at the end of the window and the taper takes the rest down to exactly 0.
    k = math.log(1 / JITTER_END_FRACTION) / 4.0
    end = math.exp(-k * 4.0)
    assert end == pytest.approx(0.05)
    assert last / first == pytest.approx((math.exp(-k * 3.5) - end) / (1 - end), rel=0.2)
    assert last / first < 0.05


def test_perturbations_add_up_per_axis():
    scenario = parse_scenario("""
duration_s = 10
fps = 10
[[perturbation]]
kind = "step"
axis = "roll"
start_s = 2.0
amplitude = 0.5
[[perturbation]]
kind = "ramp"
axis = "roll"
start_s = 4.0
duration_s = 2.0
amplitude = 1.0
""")
    values = scenario.cameras[0].perturbation_display(np.array([1.0, 3.0, 5.0, 9.0]))[:, 0]
    assert values.tolist() == pytest.approx([0.0, 0.5, 1.0, 1.5])


def test_deterministic_and_seeded():
    a = parse_scenario(ISSUE_EXAMPLE).timeline("cam0").offset_display
    b = parse_scenario(ISSUE_EXAMPLE).timeline("cam0").offset_display
    c = parse_scenario(ISSUE_EXAMPLE.replace("seed = 7", "seed = 8")).timeline("cam0").offset_display
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_episode_labels_per_frame():
    scenario = parse_scenario(ISSUE_EXAMPLE)
    timeline = scenario.timeline("cam0")
    assert timeline.episodes_at(100) == ()  # t = 10 s
    (jitter,) = timeline.episodes_at(210)  # t = 21 s
    assert (jitter.kind, jitter.axis, jitter.source, jitter.start_s, jitter.end_s) == (
        "transient", "yaw", "jitter", 20.0, 23.0)
    assert timeline.episodes_at(300) == ()  # jitter over
    (ramp,) = timeline.episodes_at(500)
    assert (ramp.kind, ramp.start_s, ramp.end_s) == ("persistent", 40.0, 70.0)
    kinds = {(e.source, e.axis) for e in timeline.episodes_at(1100)}
    assert kinds == {("ramp", "yaw"), ("step", "tz")}  # persistent episodes stay
    assert Episode.from_dict(ramp.to_dict()) == ramp
    assert ramp.to_dict()["unit"] == "deg"


def test_recalibration_changes_nominal_and_closes_persistent_episodes():
    scenario = load_preset("remount-step")
    timeline = scenario.timeline("cam0")
    at = scenario.cameras[0].recalibrations_s[0]
    i = int(round(at * scenario.fps))
    assert timeline.nominal_changes() == [i]
    assert np.all(timeline.nominal_display[:i] == 0)
    assert timeline.nominal_display[i, 5] == pytest.approx(-0.3)
    assert timeline.nominal_display[i, 2] == pytest.approx(-0.5)
    assert len(timeline.episodes_at(i - 1)) == 2
    assert timeline.episodes_at(i) == ()
    assert all(e.closed_s == at for e in scenario.cameras[0].episodes())


def test_two_cameras_own_sites_and_noise():
    scenario = load_preset("two-cameras")
    cam0, cam1 = scenario.cameras
    assert cam1.site_overrides["yaw_deg"] == -20.0
    assert cam0.seed == cam1.seed  # same traffic
    assert not np.array_equal(cam0.noise_display(10), cam1.noise_display(10))
    assert cam1.make_site().yaw_deg == -20.0


def test_overrides_rewrite_the_text():
    scenario = load_preset("calm").with_overrides(image_size=(160, 90), duration_s=2.0, seed=3)
    assert scenario.image_size == (160, 90) and scenario.duration_s == 2.0 and scenario.seed == 3
    again = parse_scenario(scenario.text)
    assert again.image_size == (160, 90) and again.n_frames == 20 and again.seed == 3


BASE = 'duration_s = 10\nfps = 10\n'
JITTER = '[[perturbation]]\nkind = "jitter"\naxis = "yaw"\nstart_s = 1.0\nduration_s = 2.0\namplitude = 1.0\nfrequency_hz = 2.0\n'


@pytest.mark.parametrize(
    "text, key, words",
    [
        (BASE + "colour = 3\n", "colour", "unknown key"),
        (BASE + JITTER.replace('"yaw"', '"yawn"'), "perturbation[0].axis", "unknown axis"),
        (BASE + JITTER.replace("duration_s = 2.0", "duration_s = -2.0"), "perturbation[0].duration_s", "positive"),
        (BASE + JITTER + "amplitud = 2\n", "perturbation[0].amplitud", "unknown key"),
        (BASE + JITTER.replace('frequency_hz = 2.0\n', ''), "perturbation[0].frequency_hz", "missing"),
        (BASE + JITTER.replace('"jitter"', '"wobble"'), "perturbation[0].kind", "unknown kind"),
        (BASE + JITTER.replace("start_s = 1.0", "start_s = 12.0"), "perturbation[0].start_s", "not before the end"),
        ('fps = 10\n', "duration_s", "missing"),
        ('duration_s = -5\nfps = 10\n', "duration_s", "positive"),
        (BASE + 'site = "nowhere"\n', "site", "unknown site"),
        (BASE + 'image_size = [10, 10]\n', "image_size", "16..8192"),
        (BASE + '[site]\nname = "intersection-a"\nheight = 3\n', "site.height", "unknown key"),
        (BASE + '[site]\nname = "intersection-a"\nheight_m = 100.0\n', "site", "height_m"),
        (BASE + '[[perturbation]]\nkind = "step"\naxis = "tz"\nstart_s = 1.0\nend_s = 3.0\namplitude = 1.0\n',
         "perturbation[0].end_s", "persistent"),
        (BASE + '[[perturbation]]\nkind = "ramp"\naxis = "tz"\nstart_s = 2.0\nend_s = 6.0\namplitude = 1.0\n'
         '[[recalibration]]\nat_s = 4.0\n', "recalibration[0].at_s", "inside"),
        (BASE + '[noise]\naxes = ["yaw"]\nsigma = [0.1, 0.2]\n', "noise.sigma", "2 values for 1 axes"),
        (BASE + '[noise]\naxes = ["up"]\nsigma = 0.1\n', "noise.axes[0]", "unknown axis"),
        (BASE + JITTER + '[[camera]]\nname = "a"\n', "perturbation", "next to [[camera]]"),
        (BASE + '[[camera]]\nname = "a"\n[[camera]]\nname = "a"\n', "camera[1].name", "twice"),
        (BASE + '[[camera]]\nname = "a b"\n', "camera[0].name", "letters"),
        (BASE + '[perturbation]\nkind = "step"\n', "perturbation", "array of tables"),
        ("duration_s = \n", "", "not valid TOML"),
    ],
)
def test_validation_errors_are_one_line_and_name_file_and_key(tmp_path, text, key, words):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: {key}")
    assert words in message


def test_missing_file_is_a_scenario_error(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ScenarioError, match="unknown preset"):
        load_preset("nope")

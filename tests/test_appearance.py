"""Wall-clock start and lighting of simulated logs: ``start_utc`` in the MCAP times, ``[appearance]`` in the
renderer (validation, today's images unchanged by default, each setting moving the image the expected way)."""

from __future__ import annotations

import datetime
import hashlib
import json
import math

import numpy as np
import pytest

from reco.data.synthetic import SITES, Appearance, SyntheticWorld, _Camera, _structures
from reco_monitor.scenario import ScenarioError, list_presets, load_preset, parse_scenario
from reco_monitor.simulate import BASE_TIME_NS, simulate

OFFSET = np.array([0.002, -0.001, 0.003, 0.05, 0.0, -0.02])
#: sha256 of frames of the plain renderer (no appearance; RENDERER_VERSION 2, anti-aliased polygons): the
#: default appearance must render them to the byte.
GOLDEN = {
    ("intersection-a", 0.0): "35177103dd3f952149def42d9b72a4355fce76a6e714eeee15af7a34563072f2",
    ("intersection-a", 2.5): "e00cee48858158915b8599b45fb89feaea97d24f73edc43b1302554948cb8cfd",
}

SMALL = """
duration_s = 0.4
fps = 5
seed = 2
site = "intersection-a"
image_size = [160, 90]
"""


def _render(appearance=None, site="intersection-a", size=(480, 272), t=1.0, seed=3):
    return SyntheticWorld(site=site, image_size=size, seed=seed, appearance=appearance).render(t)


def _luma(img):
    return img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


# ----------------------------------------------------------------------------- defaults unchanged


@pytest.mark.parametrize("key", sorted(GOLDEN))
def test_the_default_appearance_renders_todays_bytes(key):
    site, t = key
    for appearance in (None, Appearance(), Appearance(brightness=1.0, color_temperature_k=6500, wet=False)):
        world = SyntheticWorld(site=site, image_size=(160, 90), seed=3, appearance=appearance)
        image = world.render(t, OFFSET).image
        assert hashlib.sha256(image.tobytes()).hexdigest() == GOLDEN[key]


def test_bundled_presets_have_no_appearance_and_no_start_but_dusk():
    for name in list_presets():
        scenario = load_preset(name)
        if name == "dusk":
            assert scenario.cameras[0].appearance == Appearance(color_temperature_k=3800, dusk=True)
            assert scenario.start_utc.isoformat() == "2026-12-14T16:40:00+00:00"
            continue
        assert scenario.start_utc is None and scenario.start_ns is None
        assert all(cam.appearance is None for cam in scenario.cameras), name


def test_an_appearance_table_of_defaults_is_todays_look():
    s = parse_scenario(SMALL + "[appearance]\nbrightness = 1.0\ncolor_temperature_k = 6500\nwet = false\ndusk = false\n")
    assert s.cameras[0].appearance is None


# ----------------------------------------------------------------------------- start_utc


def _messages(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(channel.topic, message) for _, channel, message in make_reader(f).iter_messages()]


def test_start_utc_sets_the_mcap_times_and_header_stamps(tmp_path):
    s = parse_scenario(SMALL + 'start_utc = "2026-12-14T07:30:00+01:00"\n', "s.toml")
    assert s.start_utc == datetime.datetime(2026, 12, 14, 6, 30, tzinfo=datetime.timezone.utc)
    start = int(s.start_utc.timestamp()) * 1_000_000_000
    assert s.start_ns == start
    simulate(s, tmp_path / "a.mcap", encoding="json")
    frames = {start + i * 200_000_000 for i in range(s.n_frames)}
    images = 0
    for topic, message in _messages(tmp_path / "a.mcap"):
        assert message.log_time == message.publish_time and message.log_time in frames
        payload = json.loads(message.data)
        stamp = payload.get("timestamp") or payload.get("header", {}).get("stamp")
        if stamp is not None:
            assert stamp["sec"] * 1_000_000_000 + stamp.get("nsec", stamp.get("nanosec", 0)) == message.log_time
        images += topic.endswith("/image/compressed")
    assert images == s.n_frames

    from reco_monitor.logs import open_log

    reader = open_log(tmp_path / "a.mcap")
    assert reader.start_ns == start and reader.end_ns == start + 200_000_000


def test_without_start_utc_logs_keep_the_fixed_default_time(tmp_path):
    simulate(parse_scenario(SMALL), tmp_path / "a.mcap")
    assert min(m.log_time for _, m in _messages(tmp_path / "a.mcap")) == BASE_TIME_NS


def test_a_toml_date_time_is_accepted_too():
    s = parse_scenario(SMALL + "start_utc = 2026-06-01T18:00:00Z\n")
    assert s.start_utc.isoformat() == "2026-06-01T18:00:00+00:00"


@pytest.mark.parametrize("line, key, words", [
    ('start_utc = "2026-12-14T07:30:00"', "start_utc", "no time zone"),
    ("start_utc = 2026-12-14T07:30:00", "start_utc", "no time zone"),
    ('start_utc = "morning"', "start_utc", "not an ISO 8601"),
    ("start_utc = 1765697400", "start_utc", "got an integer"),
    ('start_utc = "2040-01-01T00:00:00Z"', "start_utc", "int32"),
    ("[appearance]\nbrightness = 0", "appearance.brightness", "outside (0, 4]"),
    ("[appearance]\nbrightness = 9", "appearance.brightness", "outside"),
    ("[appearance]\nsun_elevation_deg = -5", "appearance.sun_elevation_deg", "outside [0, 90]"),
    ("[appearance]\nsun_azimuth_deg = 400", "appearance.sun_azimuth_deg", "outside"),
    ("[appearance]\ncolor_temperature_k = 800", "appearance.color_temperature_k", "outside [1500, 15000]"),
    ('[appearance]\ncolor_temperature_k = "warm"', "appearance.color_temperature_k", "must be a number"),
    ("[appearance]\nwet = 1", "appearance.wet", "true or false"),
    ('[appearance]\ndusk = "yes"', "appearance.dusk", "true or false"),
    ("[appearance]\nfog = true", "appearance.fog", "unknown key"),
    ("appearance = 3", "appearance", "must be a table"),
])
def test_bad_start_and_appearance_values_fail_in_one_line_naming_file_and_key(line, key, words):
    with pytest.raises(ScenarioError) as info:
        parse_scenario(SMALL + line + "\n", "look.toml")
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"look.toml: {key}: ") and words in message, message


def test_camera_appearance_overrides_the_top_level_key_by_key():
    text = """
duration_s = 1
fps = 5
site = "intersection-a"
image_size = [160, 90]
[appearance]
dusk = true
sun_elevation_deg = 10
[[camera]]
name = "a"
[[camera]]
name = "b"
[camera.appearance]
dusk = false
brightness = 1.2
[[camera]]
name = "c"
[camera.appearance]
sun_elevation_deg = 20
[camera.appearance.extra]
"""
    with pytest.raises(ScenarioError, match=r"camera\[2\]\.appearance\.extra: unknown key"):
        parse_scenario(text, "multi.toml")
    s = parse_scenario(text.replace("[camera.appearance.extra]\n", ""), "multi.toml")
    a, b, c = (cam.appearance for cam in s.cameras)
    assert a == Appearance(sun_elevation_deg=10, dusk=True)
    assert b == Appearance(sun_elevation_deg=10, brightness=1.2)
    assert c == Appearance(sun_elevation_deg=20, dusk=True)


def test_the_appearance_dataclass_validates_too():
    with pytest.raises(ValueError, match="brightness"):
        Appearance(brightness=-1)
    with pytest.raises(ValueError, match="wet"):
        Appearance(wet=1)


# ----------------------------------------------------------------------------- each setting moves the image


def test_brightness_scales_the_radiance_and_the_sensor_clips():
    base = _render().image.astype(np.float64)
    dim = _render(Appearance(brightness=0.5)).image.astype(np.float64)
    bright = _render(Appearance(brightness=2.5)).image
    assert abs(dim.mean() / base.mean() - 0.5) < 0.03
    assert bright.mean() > 1.6 * base.mean() and bright.max() == 255 and (bright == 255).mean() > 0.05


def test_colour_temperature_tints_the_image_warm_or_cold():
    def red_over_blue(img):
        m = img.reshape(-1, 3).astype(np.float64).mean(0)
        return m[0] / m[2]

    neutral = red_over_blue(_render().image)
    assert red_over_blue(_render(Appearance(color_temperature_k=3000)).image) > 1.5 * neutral
    assert red_over_blue(_render(Appearance(color_temperature_k=12000)).image) < 0.85 * neutral


def _hidden(eye: np.ndarray, point: np.ndarray, boxes) -> bool:
    """Whether the segment eye -> point passes through one of the (axis-aligned) boxes."""
    d = point - eye
    for box in boxes:
        lo, hi = box.corners.min(0), box.corners.max(0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (lo - eye) / d, (hi - eye) / d
        near = np.nanmax(np.minimum(t0, t1))
        far = np.nanmin(np.maximum(t0, t1))
        if near <= far and 0.0 < far and near < 0.999:
            return True
    return False


#: where the ground is sampled off a wall: inside the shadow of every building (8-22 m tall under the site's
#: 40 deg sun) and a few pixels clear of the wall's anti-aliased edge pixels even 80 m away
OFF_WALL_M = 5.0


def test_cast_shadows_darken_the_ground_on_the_anti_sun_side_of_buildings():
    site = SITES["intersection-a"]
    sun = dict(sun_elevation_deg=site.sun_elevation_deg, sun_azimuth_deg=site.sun_azimuth_deg)  # same face shading
    world = SyntheticWorld(site=site, image_size=(480, 272), seed=3)
    plain = world.render(0.0).image
    shadowed = _render(Appearance(**sun), t=0.0).image
    cam = _Camera(world.K, world.T_nominal)
    az = math.radians(sun["sun_azimuth_deg"])
    away = -np.array([math.cos(az), math.sin(az)])  # shadows fall away from the sun
    ratios = {"shadow": [], "sunny": []}
    buildings = [c for c in _structures(site) if c.windows]
    for building in buildings:
        depth, length, _ = building.size_wlh
        for side, direction in (("shadow", away), ("sunny", -away)):
            support = abs(direction[0]) * length / 2 + abs(direction[1]) * depth / 2
            ground = building.center[:2] + direction * (support + OFF_WALL_M)
            if _hidden(cam.center, np.array([*ground, 0.0]), buildings):
                continue  # behind a building as the camera sees it
            pc = cam.to_cam(np.array([[*ground, 0.0]]))
            if pc[0, 2] < 1.0:
                continue
            u, v = cam.pix(pc)[0].astype(int)
            if 2 <= u < 478 and 2 <= v < 270:
                patch = (slice(v - 1, v + 2), slice(u - 1, u + 2))
                ratios[side].append(_luma(shadowed[patch]).mean() / max(1.0, _luma(plain[patch]).mean()))
    assert len(ratios["shadow"]) >= 2 and len(ratios["sunny"]) >= 1, ratios
    assert np.median(ratios["shadow"]) < 0.75 and min(ratios["shadow"]) < 0.5, ratios
    assert np.median(ratios["sunny"]) > 0.9, ratios


def test_a_vehicle_casts_a_shadow_that_moves_with_the_sun():
    # Two opposite suns: the ground beside the traffic is darker where the shadow falls, differently per sun.
    left = _render(Appearance(sun_elevation_deg=25, sun_azimuth_deg=90)).image
    right = _render(Appearance(sun_elevation_deg=25, sun_azimuth_deg=270)).image
    assert np.abs(_luma(left) - _luma(right)).mean() > 3.0


def test_dusk_is_dark_with_headlights_on_the_vehicles():
    sample = _render(Appearance(dusk=True))
    day = _render()
    img = sample.image
    assert _luma(img).mean() < 0.3 * _luma(day.image).mean() and _luma(img).mean() < 35
    lamps = img.min(axis=-1) >= 235  # white headlight cores (nothing else at dusk is that bright)
    assert lamps.sum() >= 3
    near_vehicle = np.zeros(img.shape[:2], bool)
    for (x0, y0, x1, y1), cls in zip(sample.boxes_2d, sample.classes):
        if cls in ("Car", "Cyclist"):
            near_vehicle[max(0, int(y0) - 3):int(y1) + 4, max(0, int(x0) - 3):int(x1) + 4] = True
    assert (lamps & near_vehicle).sum() / lamps.sum() > 0.95
    # taillights: saturated red
    red = (img[..., 0] >= 200) & (img[..., 1] < 120) & (img[..., 2] < 120)
    assert red.sum() >= 2
    # the sky is dark
    assert img[:10].astype(float).mean() < 70


def test_a_wet_road_is_darker_and_more_saturated_near_the_camera():
    dry = _render(t=0.0).image.astype(np.float64)
    wet = _render(Appearance(wet=True), t=0.0).image.astype(np.float64)
    near = (slice(250, 272), slice(0, 480))  # the bottom rows: road and sidewalk next to the pole

    def saturation(img):
        return (img.max(-1) - img.min(-1)).mean() / img.mean()

    assert wet[near].mean() < 0.85 * dry[near].mean()
    assert saturation(wet[near]) > saturation(dry[near])
    assert np.abs(wet - dry).mean() > 5.0  # reflections everywhere on the ground


def test_renders_are_deterministic_for_a_fixed_seed():
    heavy = Appearance(sun_elevation_deg=15, sun_azimuth_deg=100, brightness=0.8, color_temperature_k=4000,
                       wet=True, dusk=True)
    a, b = _render(heavy, size=(160, 90)), _render(heavy, size=(160, 90))
    assert np.array_equal(a.image, b.image)
    assert not np.array_equal(a.image, _render(heavy, size=(160, 90), t=1.5).image)


def test_a_scenario_appearance_reaches_the_logged_images(tmp_path):
    from reco_monitor.logs import open_log

    plain, dusk = tmp_path / "plain.mcap", tmp_path / "dusk.mcap"
    simulate(parse_scenario(SMALL), plain, image_format="png")
    simulate(parse_scenario(SMALL + "[appearance]\ndusk = true\n"), dusk, image_format="png")
    means = [np.mean([f.decode().image.mean() for f in open_log(p).iter_frames()]) for p in (plain, dusk)]
    assert means[1] < 0.4 * means[0]


def test_summary_json_records_the_logs_wall_clock_start_and_end(tiny_checkpoint, tmp_path):
    from reco_monitor.logs import open_log
    from reco_monitor.monitor import MonitorOptions, monitor_log
    from reco_monitor.outputs import write_outputs
    from reco_monitor.replay import ReplayOptions, load_replay_model

    log = tmp_path / "a.mcap"
    simulate(parse_scenario(SMALL + 'start_utc = "2026-12-14T16:40:00Z"\n'), log)
    model = load_replay_model(tiny_checkpoint, threads=1)
    summary = write_outputs(monitor_log(open_log(log), model, MonitorOptions(ReplayOptions(batch_size=4))),
                            tmp_path / "out")
    assert summary["start_utc"] == "2026-12-14T16:40:00Z" and summary["end_utc"] == "2026-12-14T16:40:00.200000Z"
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["start_utc"] == "2026-12-14T16:40:00Z"

"""The absolute check: a camera off its calibration by more than the tolerance, with confidence, is off; one
within it with confidence is ok; anything the model cannot resolve is uncertain, never ok."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from reco.data.synthetic import SITES, SyntheticWorld, random_site
from reco.model.card import (CameraFingerprint, DomainMatch, ImageAppearance, card_path, domain_for, load_card,
                             save_card)
from reco_monitor.calibration_check import AbsoluteCheckConfig, check_calibration

TOLERANCES = {"roll": 0.3, "pitch": 0.1, "yaw": 0.35, "tx": 0.3, "ty": 0.3, "tz": 0.15}
NAMES = ("roll_deg", "pitch_deg", "yaw_deg", "tx_m", "ty_m", "tz_m")


def _domain(bias=0.0, sigma=0.02):
    return DomainMatch("training_sites", {"axes": {n: {"bias": bias, "sigma": sigma} for n in NAMES}})


def _readings(offset, n=60, scatter=0.02, seed=0):
    rng = np.random.default_rng(seed)
    return np.asarray(offset, np.float64) + rng.normal(0.0, scatter, (n, 6))


def test_an_offset_well_beyond_the_tolerance_is_off_and_one_well_within_is_ok():
    check = check_calibration(_readings([0, 0, 1.5, 0, 0, 0]), TOLERANCES, _domain())
    assert check.status == "off" and check.off_axes == ["yaw_deg"]
    assert check.axes["yaw_deg"].value == pytest.approx(1.5, abs=0.02)
    assert all(check.axes[n].status == "ok" for n in NAMES if n != "yaw_deg")
    np.testing.assert_allclose(check.offset_display(), [0, 0, check.axes["yaw_deg"].value, 0, 0, 0])
    calm = check_calibration(_readings(np.zeros(6)), TOLERANCES, _domain())
    assert calm.status == "ok" and calm.off_axes == []


def test_the_bias_the_card_measured_is_removed_before_judging():
    biased = _domain(bias=0.5)
    assert check_calibration(_readings(np.full(6, 0.5)), TOLERANCES, biased).status == "ok"
    assert check_calibration(_readings(np.zeros(6)), TOLERANCES, biased).axes["yaw_deg"].value == \
        pytest.approx(-0.5, abs=0.02)


def test_an_axis_whose_error_is_as_large_as_its_tolerance_is_uncertain_never_ok():
    wide = DomainMatch("training_sites", {"axes": {n: {"bias": 0.0, "sigma": 0.7 if n == "pitch_deg" else 0.02}
                                                   for n in NAMES}})
    for pitch in (0.0, 0.6):  # calibrated, and 0.6 deg off: the model cannot tell them apart
        check = check_calibration(_readings([0, pitch, 0, 0, 0, 0]), TOLERANCES, wide)
        assert check.axes["pitch_deg"].status == "uncertain"
        assert check.status == "uncertain"


def test_without_a_card_or_with_too_few_frames_every_axis_is_uncertain():
    no_card = check_calibration(_readings([0, 0, 3.0, 0, 0, 0]), TOLERANCES,
                                domain_for(None, np.eye(3), np.eye(4), (480, 272)))
    assert no_card.status == "uncertain" and "card" in no_card.reason
    assert {a.status for a in no_card.axes.values()} == {"uncertain"}
    few = check_calibration(_readings([0, 0, 3.0, 0, 0, 0], n=5), TOLERANCES, _domain(),
                            AbsoluteCheckConfig(min_frames=10))
    assert few.status == "uncertain" and "5 measured frames" in few.reason


def test_frames_without_a_reading_do_not_count_and_the_scatter_widens_sigma():
    readings = _readings([0, 0, 1.0, 0, 0, 0], n=40, scatter=0.3)
    readings[::2] = np.nan
    check = check_calibration(readings, TOLERANCES, _domain(sigma=0.0))
    assert check.frames == 40
    assert check.axes["yaw_deg"].sigma == pytest.approx(np.sqrt(np.pi / 2) * 0.3 / np.sqrt(20), rel=0.35)


def test_a_camera_at_a_training_site_is_judged_with_that_domain_and_another_site_with_the_other():
    card = {"domains": {"training_sites": {"axes": {}, "sites": [
        {"name": s.name, "height_m": s.height_m, "depression_deg": s.depression_deg, "focal_px": s.focal_px}
        for s in SITES.values()]}, "other_sites": {"axes": {}, "covers": {
            "height_m": [4.0, 8.0], "depression_deg": [6.0, 20.0], "focal_px": [1700.0, 2300.0],
            "heading_deg": [0.0, 0.0]}}}}
    for name in SITES:
        world = SyntheticWorld(name, image_size=(480, 272))
        fingerprint = CameraFingerprint.of(world.K, world.T_nominal, world.image_size)
        assert fingerprint.height_m == pytest.approx(SITES[name].height_m)
        assert fingerprint.depression_deg == pytest.approx(SITES[name].depression_deg)
        assert domain_for(card, world.K, world.T_nominal, world.image_size).name == "training_sites"
    odd = random_site(np.random.default_rng(3))
    odd = dataclasses.replace(odd, height_m=7.9)  # no training site stands 7.9 m high
    world = SyntheticWorld(odd, image_size=(480, 272))
    assert domain_for(card, world.K, world.T_nominal, world.image_size).name == "other_sites"
    assert domain_for(None, world.K, world.T_nominal, world.image_size).name is None


def test_a_camera_outside_what_the_card_measured_is_not_judged():
    card = {"domains": {"other_sites": {"axes": {}, "covers": {
        "height_m": [4.0, 8.0], "depression_deg": [6.0, 20.0], "focal_px": [1700.0, 2300.0], "heading_deg": [0, 0]}}}}
    for overrides in ({"height_m": 11.5}, {"yaw_deg": -20.0}):  # too high; heading 20 deg off its ego x
        site = dataclasses.replace(SITES["intersection-b"], **overrides)
        world = SyntheticWorld(site, image_size=(480, 272))
        match = domain_for(card, world.K, world.T_nominal, world.image_size)
        assert match.name is None and "outside" in match.reason
        check = check_calibration(_readings([0, 0, 20.0, 0, 0, 0]), TOLERANCES, match)
        assert check.status == "uncertain" and check.reason == match.reason


def test_a_card_is_data_and_anything_else_is_no_card(tmp_path):
    path = card_path(tmp_path / "model.pt")
    assert path.name == "model.card.json"
    save_card(path, {"domains": {"other_sites": {"axes": {}}}})
    assert load_card(path)["domains"] == {"other_sites": {"axes": {}}}
    path.write_text(json.dumps({"domains": {}}))  # no format header
    assert load_card(path) is None
    path.write_text("not json")
    assert load_card(path) is None
    assert load_card(tmp_path / "missing.card.json") is None


def test_the_bundled_checkpoint_has_a_card_with_both_domains():
    from reco.model.checkpoint import default_checkpoint_path

    card = load_card(card_path(default_checkpoint_path()))
    assert card is not None and set(card["domains"]) == {"training_sites", "other_sites"}
    for domain in card["domains"].values():
        assert set(domain["axes"]) == set(NAMES)
        assert all(e["sigma"] > 0 for e in domain["axes"].values())


def test_image_appearance_is_luma_and_white_balance():
    grey = np.full((40, 60, 3), 128, np.uint8)
    a = ImageAppearance.of(grey)
    assert a.luma == pytest.approx(128 / 255) and a.red_over_green == pytest.approx(1.0)
    warm = grey.copy()
    warm[..., 0], warm[..., 2] = 160, 96
    w = ImageAppearance.of(np.stack([warm, warm, grey]))  # the median image of three
    assert w.red_over_green == pytest.approx(160 / 128) and w.blue_over_green == pytest.approx(96 / 128)
    with pytest.raises(ValueError, match="RGB"):
        ImageAppearance.of(np.zeros((4, 4)))


def test_images_unlike_those_the_card_measured_are_not_judged():
    world = SyntheticWorld(SITES["intersection-a"], image_size=(480, 272))
    ranges = {"luma": [0.35, 0.49], "red_over_green": [0.92, 0.99], "blue_over_green": [0.91, 1.02]}
    card = {"domains": {"training_sites": {"axes": {}, "appearance": ranges, "sites": [
        {"name": "a", **dataclasses.asdict(CameraFingerprint.of(world.K, world.T_nominal, world.image_size))}]}}}
    day = ImageAppearance(0.42, 0.95, 0.97)
    sunset = ImageAppearance(0.40, 1.32, 0.65)
    assert domain_for(card, world.K, world.T_nominal, world.image_size, day).name == "training_sites"
    refused = domain_for(card, world.K, world.T_nominal, world.image_size, sunset)
    assert refused.domain is None and "appearance" in refused.reason and "R/G 1.32" in refused.reason
    check = check_calibration(_readings([0, 0, 3.0, 0, 0, 0]), TOLERANCES, refused)
    assert check.status == "uncertain" and check.reason == refused.reason
    # a card that did not record appearance judges any image, as before
    del card["domains"]["training_sites"]["appearance"]
    assert domain_for(card, world.K, world.T_nominal, world.image_size, sunset).name == "training_sites"


def test_the_bundled_card_records_the_appearance_its_cameras_spanned():
    from reco.model.checkpoint import default_checkpoint_path

    card = load_card(card_path(default_checkpoint_path()))
    for domain in card["domains"].values():
        assert set(domain["appearance"]) == set(ImageAppearance.NAMES)
        assert all(lo < hi for lo, hi in domain["appearance"].values())


def test_the_card_appearance_is_measured_on_the_same_images_as_its_error():
    """``measure_card_appearance`` (renders only) gives what ``measure_absolute_error`` records."""
    import torch

    from reco.evaluate import AbsoluteErrorConfig, measure_absolute_error, measure_card_appearance
    from reco.model.config import load_config
    from reco.model.reco import RECO

    torch.manual_seed(0)
    model = RECO(load_config("tiny").model).eval()
    config = AbsoluteErrorConfig(cameras=2, frames_per_camera=2, seed=5)
    domains = measure_absolute_error(model, config)
    ranges = measure_card_appearance(config, tuple(model.cfg.image_size))
    assert {d: v["appearance"] for d, v in domains.items()} == ranges


# --------------------------------------------------------------------- end to end, the bundled model

OFF_FROM_THE_START = """
duration_s = 24
fps = 5
seed = {seed}
site = "{site}"
image_size = [480, 272]
{perturbations}
[noise]
axes = ["pitch", "yaw"]
sigma = [0.02, 0.02]
"""
_STEP = """
[[perturbation]]
kind = "step"
axis = "{axis}"
start_s = 0.0
amplitude = {amplitude}
"""


def _replay(tmp_path, name, site, seed, estimator, **steps):
    from reco_monitor.logs import open_log
    from reco_monitor.monitor import MonitorOptions, monitor_log
    from reco_monitor.replay import ReplayOptions
    from reco_monitor.scenario import parse_scenario
    from reco_monitor.simulate import simulate

    text = OFF_FROM_THE_START.format(seed=seed, site=site, perturbations="".join(
        _STEP.format(axis=a, amplitude=v) for a, v in steps.items()))
    log = tmp_path / f"{name}.mcap"
    simulate(parse_scenario(text, f"{name}.toml"), log, jpeg_quality=85)
    return monitor_log(open_log(log), _bundled_model(), MonitorOptions(ReplayOptions(estimator=estimator),
                                                                       maps_every=0))


_MODEL = []


def _bundled_model():
    from reco_monitor.replay import load_replay_model

    if not _MODEL:
        _MODEL.append(load_replay_model(None, threads=2))
    return _MODEL[0]


@pytest.mark.slow
def test_a_camera_off_by_1_5_deg_yaw_from_the_first_frame_is_miscalibrated_with_its_level(tmp_path):
    result = _replay(tmp_path, "off-yaw", "intersection-a", 41, "fused", yaw=1.5, pitch=0.6)
    assert result.verdict("cam0") == "miscalibrated"
    check = result.calibration["cam0"]
    assert check.axes["yaw_deg"].status == "off"
    assert abs(check.axes["yaw_deg"].value - 1.5) <= 0.2
    assert check.axes["pitch_deg"].status != "ok"  # the model cannot confirm pitch within its tolerance
    alerts = [a for a in result.alerts() if a["severity"] == "recalibrate"]
    assert alerts and alerts[0]["axis"] == "yaw" and "corrected_extrinsic" in alerts[0]
    assert result.needs_recalibration() == ["cam0"]


@pytest.mark.slow
@pytest.mark.parametrize("site", list(SITES))
def test_a_calibrated_camera_is_never_off_on_any_axis(tmp_path, site):
    result = _replay(tmp_path, f"calm-{site}", site, 77, "reco")
    check = result.calibration["cam0"]
    assert all(a.status in ("ok", "uncertain") for a in check.axes.values()), check.to_dict()
    assert result.verdict("cam0") in ("healthy", "jitter")


@pytest.mark.slow
def test_a_calibrated_camera_under_light_the_card_never_measured_is_uncertain_not_miscalibrated(tmp_path):
    """A warm evening light (3200 K under a 6500 K white balance) made the bundled model read pitch +1.8 deg,
    yaw -1.4 deg and height -2.6 m off a calibrated camera; the card measured the model under one light only."""
    from reco_monitor.logs import open_log
    from reco_monitor.monitor import MonitorOptions, monitor_log
    from reco_monitor.replay import ReplayOptions
    from reco_monitor.scenario import parse_scenario
    from reco_monitor.simulate import simulate

    text = OFF_FROM_THE_START.format(seed=77, site="intersection-a", perturbations="") + \
        "\n[appearance]\ncolor_temperature_k = 3200\n"
    log = tmp_path / "warm.mcap"
    simulate(parse_scenario(text, "warm.toml"), log, jpeg_quality=85)
    result = monitor_log(open_log(log), _bundled_model(), MonitorOptions(ReplayOptions(estimator="reco"),
                                                                         maps_every=0))
    check = result.calibration["cam0"]
    assert check.status == "uncertain" and "appearance" in check.reason
    assert result.verdict("cam0") != "miscalibrated"

"""Baselines (reco_monitor.baseline): fingerprints, epochs, save/load validation, the fallback of a camera
without a baseline or recalibrated since, and (slow) the done-when case: with a baseline from an earlier
healthy log of the same camera (other traffic, other light), a change between the logs of 0.8 deg yaw and
-0.2 m height is persistent from the first frame at its level, nothing on another axis, and healthy logs at
other times of day show no change. Every log is made by the project's simulator."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from reco.geometry import AXES
from reco_monitor.baseline import (BASELINE_FILE, Baseline, BaselineError, CameraBaseline, Keyframe,
                                   calibration_fingerprint, load_baseline, save_baseline)
from reco_monitor.baseline_create import create_baseline, next_epoch
from reco_monitor.cli import main
from reco_monitor.monitor import MonitorOptions, monitor_log, summary_dict
from reco_monitor.logs import open_log
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from scenarios import camera_log

K = np.array([[500.0, 0, 240], [0, 500.0, 136], [0, 0, 1]])
T = np.eye(4)


def _camera_baseline(fingerprint: str | None = None, epoch: int = 1) -> CameraBaseline:
    image = np.random.default_rng(0).integers(0, 255, (272, 480, 3), dtype=np.uint8)
    kf = Keyframe("keyframes/cam_0-0.png", 1.0, K, T, np.array([[1.0, 2, 30, 40]]), 300, np.zeros(6), image)
    level = {r: {a: 0.1 for a in AXES} for r in ("near", "far", "both")}
    return CameraBaseline("cam/0", fingerprint or calibration_fingerprint(K, T, (480, 272)), K, T, (480, 272),
                          "a.mcap", "2026-12-14T09:00:00Z", "2026-12-14T09:00:20Z", "2026-12-16T00:00:00+00:00",
                          "healthy", level, [kf], epoch)


def test_fingerprint_ignores_float_noise_and_sees_a_recalibration():
    fp = calibration_fingerprint(K, T, (480, 272))
    assert fp == calibration_fingerprint(K + 1e-6, T + 1e-9, (480, 272))
    assert len(fp) == 16
    moved = T.copy()
    moved[2, 3] = 0.01  # 1 cm
    assert calibration_fingerprint(K, moved, (480, 272)) != fp
    assert calibration_fingerprint(K * 1.001, T, (480, 272)) != fp
    assert calibration_fingerprint(K, T, (960, 544)) != fp


def test_a_new_calibration_is_the_next_epoch():
    first = _camera_baseline()
    assert next_epoch(None, first).epoch == 1
    retake = next_epoch(first, _camera_baseline())
    assert retake.epoch == 1 and retake.previous_epochs == []
    recalibrated = next_epoch(first, _camera_baseline("0123456789abcdef"))
    assert recalibrated.epoch == 2
    assert recalibrated.previous_epochs[0]["epoch"] == 1
    assert recalibrated.previous_epochs[0]["fingerprint"] == first.fingerprint
    b = Baseline({"cam/0": recalibrated})
    cb, why = b.for_camera("cam/0", K, T, (480, 272))
    assert cb is None and why.startswith("recalibrated") and "epoch 2" in why
    cb, why = b.for_camera("other", K, T, (480, 272))
    assert cb is None and why.startswith("no baseline for this camera")


def test_save_load_round_trip_with_a_stranger_frame_id(tmp_path):
    cb = _camera_baseline()
    cb.keyframes[0].file = "keyframes/cam_0-a1b2-0.png"
    save_baseline(Baseline({"cam/0": cb}), tmp_path / "b")
    assert sorted(p.name for p in (tmp_path / "b" / "keyframes").iterdir()) == ["cam_0-a1b2-0.png"]
    back = load_baseline(tmp_path / "b").cameras["cam/0"]
    assert back.fingerprint == cb.fingerprint and back.epoch == 1
    np.testing.assert_array_equal(back.keyframes[0].image, cb.keyframes[0].image)  # PNG: lossless
    np.testing.assert_allclose(back.keyframes[0].boxes_2d, [[1, 2, 30, 40]])
    assert back.model_level == cb.model_level


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(schema_version=99), "schema_version 99"),
    (lambda d: d["cameras"]["cam/0"].update(fingerprint="ffffffffffffffff"), "fingerprint does not match"),
    (lambda d: d["cameras"]["cam/0"]["keyframes"][0].update(file="../../etc/passwd"), "outside the baseline folder"),
    (lambda d: d["cameras"]["cam/0"]["keyframes"][0].update(file="/etc/passwd"), "outside the baseline folder"),
    (lambda d: d["cameras"]["cam/0"]["keyframes"][0].update(file="keyframes/missing.png"), "is missing"),
    (lambda d: d["cameras"]["cam/0"].update(K=[[1, 2], [3, 4]]), "K: not a finite 3x3"),
    (lambda d: d["cameras"]["cam/0"]["model_level"]["near"].update(yaw="x"), "model_level.near.yaw"),
    (lambda d: d["cameras"]["cam/0"].update(epoch=0), "epoch"),
    (lambda d: d["cameras"]["cam/0"].pop("T_nominal"), "missing 'T_nominal'"),
    (lambda d: d["cameras"]["cam/0"].update(keyframes=[]), "no keyframes"),
])
def test_load_refuses_a_damaged_baseline_in_one_line(tmp_path, edit, message):
    folder = tmp_path / "b"
    save_baseline(Baseline({"cam/0": _camera_baseline()}), folder)
    doc = json.loads((folder / BASELINE_FILE).read_text())
    edit(doc)
    (folder / BASELINE_FILE).write_text(json.dumps(doc))
    with pytest.raises(BaselineError, match=message) as info:
        load_baseline(folder)
    assert "\n" not in str(info.value)


def test_load_refuses_non_json_and_non_png(tmp_path):
    with pytest.raises(BaselineError, match="no such file"):
        load_baseline(tmp_path)
    folder = tmp_path / "b"
    save_baseline(Baseline({"cam/0": _camera_baseline()}), folder)
    (folder / "keyframes" / "cam_0-0.png").write_bytes(b"not a png")
    with pytest.raises(BaselineError, match="not a readable PNG"):
        load_baseline(folder)
    (folder / BASELINE_FILE).write_bytes(b"\x80\x04 pickle? never")
    with pytest.raises(BaselineError, match="not readable JSON"):
        load_baseline(folder)


# ----------------------------------------------------------------------------- with replays

@pytest.fixture(scope="session")
def camera_logs(tmp_path_factory):
    """Simulated 20 s logs (5 fps, 480x272) of one camera at intersection-b, cached for the session:
    base (day 1 morning, the baseline), step (day 2 noon, other traffic: 0.8 deg yaw and -0.2 m height since),
    three healthy ones on day 2 at other times of day, one of another camera and one after a recalibration."""
    folder = tmp_path_factory.mktemp("baseline_logs")
    texts = {
        "base": camera_log("2026-12-14T09:00:00Z", 11, "morning"),
        "step": camera_log("2026-12-15T13:00:00Z", 12, "noon", steps={"yaw": 0.8, "tz": -0.2}),
        "early": camera_log("2026-12-15T07:40:00Z", 21, "early"),
        "noon": camera_log("2026-12-15T12:10:00Z", 22, "noon"),
        "afternoon": camera_log("2026-12-15T16:30:00Z", 23, "afternoon"),
        "other": camera_log("2026-12-15T10:00:00Z", 24, "morning", camera="cam9"),
        "recalibrated": camera_log("2026-12-16T10:00:00Z", 25, "morning",
                                   site='{ name = "intersection-b", height_m = 6.5 }'),
    }
    logs = {}
    for name, text in texts.items():
        logs[name] = folder / f"{name}.mcap"
        simulate(parse_scenario(text, f"{name}.toml"), logs[name], jpeg_quality=85)
    return logs


@pytest.fixture(scope="session")
def bundled_model():
    return load_replay_model(threads=1)


@pytest.fixture(scope="session")
def base_baseline(camera_logs, bundled_model, tmp_path_factory):
    baseline, _ = create_baseline([camera_logs["base"]], bundled_model)
    folder = tmp_path_factory.mktemp("baseline") / "b"
    save_baseline(baseline, folder)
    return load_baseline(folder)


def _replay(log, model, baseline):
    result = monitor_log(open_log(log), model, MonitorOptions(ReplayOptions(), baseline=baseline, maps_every=0))
    return result, summary_dict(result)


@pytest.mark.slow
def test_created_baseline_holds_spread_keyframes_and_levels(base_baseline, camera_logs):
    cb = base_baseline.cameras["cam0"]
    assert cb.source_log == str(camera_logs["base"]) and cb.source_start_utc == "2026-12-14T09:00:00Z"
    assert cb.source_verdict == "healthy" and cb.epoch == 1
    times = [k.t_s for k in cb.keyframes]
    assert len(times) == 3 and times == sorted(times) and times[-1] - times[0] > 10  # spread over the log
    assert all(k.features >= 100 for k in cb.keyframes)
    for k in cb.keyframes:  # a still camera: each keyframe sits at the log's level pose
        assert np.all(np.abs(k.level[:3]) < 0.02) and np.all(np.abs(k.level[3:]) < 0.02)


@pytest.mark.slow
def test_a_change_between_logs_is_persistent_from_the_first_frame(base_baseline, camera_logs, bundled_model):
    result, summary = _replay(camera_logs["step"], bundled_model, base_baseline)
    cam = summary["cameras"]["cam0"]
    assert cam["reference_source"] == "baseline" and cam["baseline"]["epoch"] == 1
    assert cam["verdict"] == "drift"
    assert cam["drift_axes"] == ["yaw", "tz"]  # nothing on another axis
    episodes = result.episodes_frame()
    assert set(episodes["kind"]) == {"persistent"} and sorted(episodes["axis"]) == ["tz", "yaw"]
    assert (episodes["start_s"] <= 0.2).all()  # from the first frame
    level = cam["persistent_offset"]
    print(f"\nbetween-log change found: yaw {level['yaw_deg']:+.3f} deg (truth +0.800), "
          f"tz {level['tz_m']:+.3f} m (truth -0.200), sigma {cam['persistent_offset_sigma']}")
    assert abs(level["yaw_deg"] - 0.8) < 0.1
    assert abs(level["tz_m"] + 0.2) < 0.05
    assert all(level[n] == 0.0 for n in level if n not in ("yaw_deg", "tz_m"))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["early", "noon", "afternoon"])
def test_healthy_logs_at_other_times_of_day_show_no_change(base_baseline, camera_logs, bundled_model, name):
    result, summary = _replay(camera_logs[name], bundled_model, base_baseline)
    cam = summary["cameras"]["cam0"]
    assert cam["reference_source"] == "baseline", cam.get("baseline_fallback")
    estimates = result.run.estimates_frame(result.regions)
    fused = estimates[[c for c in estimates.columns if c.startswith("near_")]].median()
    print(f"\n{name}: median offset against the baseline {fused.round(3).to_dict()}; "
          f"pairs {cam['baseline']['matched_pairs']}/{cam['baseline']['tried_pairs']}")
    assert cam["verdict"] == "healthy", result.episodes_frame()
    assert result.episodes_frame().empty


@pytest.mark.slow
def test_a_camera_without_baseline_or_recalibrated_falls_back_and_says_so(base_baseline, camera_logs,
                                                                         bundled_model, tmp_path):
    _, summary = _replay(camera_logs["other"], bundled_model, base_baseline)
    cam = summary["cameras"]["cam9"]
    assert cam["reference_source"] == "in-log" and cam["baseline_fallback"].startswith("no baseline")
    assert "calibration" in cam  # the model's absolute check still runs
    _, summary = _replay(camera_logs["recalibrated"], bundled_model, base_baseline)
    cam = summary["cameras"]["cam0"]
    assert cam["reference_source"] == "in-log" and cam["baseline_fallback"].startswith("recalibrated")
    # the registry records the new epoch as such
    from reco_monitor.registry import baselines, record_summary

    registry = tmp_path / "reg.sqlite"
    record_summary(registry, summary, "recalibrated", str(camera_logs["recalibrated"]))
    assert baselines(registry)[["camera", "epoch"]].values.tolist() == [["cam0", 1]]  # first one it sees


@pytest.mark.slow
def test_cli_baseline_create_and_replay_against_it(camera_logs, tmp_path):
    runner = CliRunner()
    res = runner.invoke(main, ["baseline", "create", str(camera_logs["step"]), str(camera_logs["base"]),
                               "--out", str(tmp_path / "b"), "--threads", "1"])
    assert res.exit_code == 0, res.output
    assert "cam0: epoch 1, 3 keyframe(s)" in res.output and "base.mcap" in res.output  # the earliest log
    res = runner.invoke(main, ["replay", str(camera_logs["step"]), "--baseline", str(tmp_path / "b"),
                               "--out", str(tmp_path / "r"), "--no-rerun", "-q", "--threads", "1",
                               "--registry", str(tmp_path / "reg.sqlite")])
    assert res.exit_code == 0, res.output
    assert "measured against its baseline (epoch 1" in res.output
    res = runner.invoke(main, ["history", "--registry", str(tmp_path / "reg.sqlite"), "-o", str(tmp_path / "h.csv")])
    assert res.exit_code == 0, res.output
    h = pd.read_csv(tmp_path / "h.csv")
    assert h["verdict"].tolist() == ["drift"] and h["reference_source"].tolist() == ["baseline"]
    bad = tmp_path / "bad"
    shutil.copytree(tmp_path / "b", bad)
    (bad / BASELINE_FILE).write_text("{}")
    res = runner.invoke(main, ["replay", str(camera_logs["step"]), "--baseline", str(bad), "--out",
                               str(tmp_path / "r2"), "--no-rerun", "-q"])
    assert res.exit_code == 1 and "not a reco-monitor baseline" in res.output

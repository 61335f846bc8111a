"""Scoring a run against ground truth: offset errors and change-point style event metrics."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from reco.geometry import AXES, AXIS_UNITS
from reco_monitor.scoring import format_score, load_run_dir, score_run

TRUTH = pd.DataFrame([
    {"camera": "cam0", "kind": "transient", "axis": "yaw", "start_s": 20.0, "end_s": 23.0, "source": "jitter", "amplitude": 1.5},
    {"camera": "cam0", "kind": "persistent", "axis": "yaw", "start_s": 40.0, "end_s": 70.0, "source": "ramp", "amplitude": 1.0},
    {"camera": "cam0", "kind": "persistent", "axis": "tz", "start_s": 90.0, "end_s": 90.0, "source": "step", "amplitude": -0.3},
])
DURATION = {"cam0": 3600.0}  # one hour, so false alarms per hour = false alarms


def detected(rows: list[tuple[str, str, float, float | None]]) -> pd.DataFrame:
    """(kind, axis, start_s, confirmed_s) -> an episodes table as the tracker writes it."""
    return pd.DataFrame([
        {"camera": "cam0", "kind": k, "axis": a, "region": "both", "start_s": s, "end_s": None, "peak": 1.0,
         "level": 1.0, "confidence": 1.0, "confirmed_s": c}
        for k, a, s, c in rows
    ])


def estimates(n: int = 200, bias: float = 0.1, noise: float = 0.0) -> pd.DataFrame:
    rng = np.random.default_rng(0)
    data = {"camera": ["cam0"] * n, "t_s": np.arange(n) / 10.0, "status": ["ok"] * n}
    for axis in AXES:
        unit = AXIS_UNITS[axis]
        true = np.linspace(0.0, 1.0, n)
        data[f"true_{axis}_{unit}"] = true
        for region in ("near", "far"):
            data[f"{region}_{axis}_{unit}"] = true + bias + noise * rng.standard_normal(n)
    frame = pd.DataFrame(data)
    frame.loc[5, "status"] = "skipped"
    frame.loc[5, "near_yaw_deg"] = 99.0  # ignored: not ok
    return frame


PERFECT = [("transient", "yaw", 20.0, None), ("persistent", "yaw", 40.0, 40.0), ("persistent", "tz", 90.0, 90.0)]


def test_perfect_detections():
    score = score_run(estimates(), detected(PERFECT), TRUTH, DURATION)
    for kind in ("persistent", "transient"):
        ev = score["events"][kind]
        assert (ev["precision"], ev["recall"], ev["f1"]) == (1.0, 1.0, 1.0)
        assert ev["mean_delay_s"] == 0.0 and ev["false_alarms_per_hour"] == 0.0
    assert score["events"]["persistent"]["mean_confirm_delay_s"] == 0.0


def test_false_alarm_lowers_precision_and_counts_per_hour():
    rows = PERFECT + [("persistent", "pitch", 50.0, 55.0)]  # no pitch episode in the truth
    ev = score_run(estimates(), detected(rows), TRUTH, DURATION)["events"]["persistent"]
    assert ev["precision"] == pytest.approx(2 / 3) and ev["recall"] == 1.0
    assert ev["false_alarms_per_hour"] == pytest.approx(1.0)
    half_hour = score_run(estimates(), detected(rows), TRUTH, {"cam0": 1800.0})["events"]["persistent"]
    assert half_hour["false_alarms_per_hour"] == pytest.approx(2.0)


def test_late_detection_is_a_miss_and_delays_are_signed():
    rows = [("transient", "yaw", 26.0, None), ("persistent", "yaw", 43.0, 48.0), ("persistent", "tz", 89.0, 94.0)]
    score = score_run(estimates(), detected(rows), TRUTH, DURATION, margin_s=5.0)
    tr = score["events"]["transient"]
    assert tr["hits"] == 0 and tr["recall"] == 0.0 and tr["precision"] == 0.0 and tr["f1"] == 0.0
    pe = score["events"]["persistent"]
    assert pe["hits"] == 2
    assert pe["mean_delay_s"] == pytest.approx((3.0 - 1.0) / 2)
    assert pe["mean_confirm_delay_s"] == pytest.approx((8.0 + 4.0) / 2)


def test_each_true_episode_used_once_and_kinds_axes_must_match():
    rows = [("persistent", "yaw", 40.0, 45.0), ("persistent", "yaw", 41.0, 46.0), ("transient", "tz", 90.0, None)]
    score = score_run(estimates(), detected(rows), TRUTH, DURATION)
    pe, tr = score["events"]["persistent"], score["events"]["transient"]
    assert pe["hits"] == 1 and pe["precision"] == 0.5 and pe["recall"] == 0.5
    assert tr["hits"] == 0 and tr["false_alarms"] == 1


def test_offset_error_raw_and_debiased():
    score = score_run(estimates(bias=0.1), detected(PERFECT), TRUTH, DURATION)
    err = score["offset_error"]
    assert err["raw"]["near_yaw"]["median"] == pytest.approx(0.1)
    assert err["debiased"]["near_yaw"]["median"] == pytest.approx(0.0, abs=1e-9)
    assert err["raw"]["far_tz"]["n"] == 199  # the skipped frame is left out


def test_load_run_dir_and_format(tmp_path):
    estimates().to_parquet(tmp_path / "estimates.parquet")
    detected(PERFECT).to_csv(tmp_path / "episodes.csv", index=False)
    TRUTH.to_csv(tmp_path / "ground_truth_episodes.csv", index=False)
    (tmp_path / "summary.json").write_text(json.dumps({"cameras": {"cam0": {"duration_s": 3600.0, "frames": 200}}}))
    est, eps, truth, duration = load_run_dir(tmp_path)
    assert duration == {"cam0": 3600.0} and len(eps) == 3 and len(truth) == 3
    score = score_run(est, eps, truth, duration)
    assert score["events"]["transient"]["f1"] == 1.0
    text = format_score(score)
    assert "persistent" in text and "transient" in text and "yaw" in text

"""`compare_estimators` / `reco-monitor compare` on one tiny scenario: the table's shape and finite figures.

A tiny untrained model keeps this fast; the numbers mean nothing, the plumbing (simulate, replay with each
estimator, score, one table, files) is what is protected.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from reco.geometry import AXES
from reco_monitor.cli import main
from reco_monitor.compare import (SCENARIOS, TABLE_COLUMNS, bundled_scenarios, compare_estimators,
                                  format_comparison, fused_shortfalls, write_comparison)

TINY = """
name = "tiny-yaw"
duration_s = 8
fps = 5
seed = 5
site = "junction-d"
image_size = [480, 272]
[[perturbation]]
kind = "step"
axis = "yaw"
start_s = 3.0
amplitude = 1.5
"""


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint_480):
    return tiny_checkpoint_480


@pytest.fixture(scope="module")
def comparison(checkpoint, tmp_path_factory):
    work = tmp_path_factory.mktemp("compare")
    stages = []
    table = compare_estimators([("tiny", TINY)], checkpoint, ("reco", "homography"), work,
                               lambda stage, done, total: stages.append(stage), threads=1, batch_size=4)
    return table, work, stages


def test_the_table_has_every_column_and_finite_numbers(comparison):
    table, work, stages = comparison
    assert tuple(table.columns) == TABLE_COLUMNS
    by_axis = table[table["scenario"] == "all"]
    assert len(by_axis) == 2 * len(AXES) and set(by_axis["estimator"]) == {"reco", "homography"}
    per_run = table[table["axis"] == "all"]
    assert len(per_run) == 2 and set(per_run["scenario"]) == {"tiny"}
    numeric = ["frames", "coverage", "near_err_median", "near_err_p90", "far_err_median", "far_err_p90",
               "false_alarms_per_h", "frames_per_s"]
    assert np.isfinite(by_axis[numeric].to_numpy(float)).all()
    assert np.isfinite(per_run[["precision", "recall", "f1", "false_alarms_per_h", "frames_per_s"]]
                       .to_numpy(float)).all()
    assert (table["frames"] == 40).all() and (by_axis["frames_per_s"] > 0).all()
    yaw = by_axis[(by_axis["estimator"] == "homography") & (by_axis["axis"] == "yaw")].iloc[0]
    assert yaw["near_err_median"] < 0.1 and yaw["coverage"] > 0.5  # the homography sees the step
    assert yaw["persistent_true"] == 1
    assert {"simulate tiny", "tiny/reco", "tiny/homography"} <= set(stages)
    assert (work / "runs" / "tiny" / "homography" / "score.json").exists()
    assert len(list((work / "logs").glob("*.mcap"))) == 1


def test_format_and_files(comparison, tmp_path):
    table, _, _ = comparison
    text = format_comparison(table)
    assert "homography" in text and "yaw" in text and "tiny" in text
    csv_path, json_path = write_comparison(table, tmp_path)
    again = pd.read_csv(csv_path)
    assert list(again.columns) == list(TABLE_COLUMNS) and len(again) == len(table)
    doc = json.loads(json_path.read_text())
    assert set(doc) >= {"table", "runs", "scenarios", "fused_shortfalls"}
    assert doc["runs"]["tiny"]["homography"]["score"]["events"]["persistent"]["true"] == 1
    assert fused_shortfalls(table) == []  # no fused run here


def test_bundled_scenarios_parse_and_favour_each_side():
    scenarios = bundled_scenarios()
    assert [s.name for s in scenarios] == list(SCENARIOS) == ["yaw-ramp", "heavy-traffic", "height-step",
                                                               "strong-jitter", "low-texture"]
    for s in scenarios:
        assert s.image_size == (480, 272) and s.fps == 10 and s.duration_s == 40
        episodes = s.cameras[0].episodes()
        assert any(e.kind == "persistent" for e in episodes)
        assert min(e.start_s for e in episodes) >= 10.0  # after the reference window (a quarter of 40 s)
    jitter = next(s for s in scenarios if s.name == "strong-jitter")
    assert max(abs(e.amplitude) for e in jitter.cameras[0].episodes() if e.kind == "transient") == 2.0


def test_cli_compare_rejects_bad_input(checkpoint, tmp_path):
    result = CliRunner().invoke(main, ["compare", "--checkpoint", str(checkpoint), "--estimators", "reco,magic",
                                       "--out", str(tmp_path)])
    assert result.exit_code == 1 and "magic" in result.output
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = 'long'")
    result = CliRunner().invoke(main, ["compare", "--checkpoint", str(checkpoint), "--scenario", str(bad),
                                       "--out", str(tmp_path)])
    assert result.exit_code == 1 and "bad.toml" in result.output and "Traceback" not in result.output

"""History across logs: `fleet` over five logs of two cameras spread over three days orders each camera's logs
by start time, takes each camera's earliest log as its baseline, appends to the registry and writes
history.csv / history.parquet in time order, with the between-log change on the right camera and log, dated
between the two logs. The logs are made by the project's simulator (other traffic and light in every log)."""

from __future__ import annotations

import sqlite3

import pandas as pd
import pytest
from click.testing import CliRunner

from reco_monitor.cli import main
from reco_monitor.fleet import HISTORY_CSV, HISTORY_PARQUET, REGISTRY_FILE, plan_history, plan_jobs, run_fleet
from reco_monitor.registry import HISTORY_COLUMNS, LEVEL_NAMES
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from scenarios import camera_log

EAST = '{ name = "intersection-b", yaw_deg = -20.0 }'
#: file name -> (camera, start, traffic seed, light, steps); names sort differently from times on purpose
LOGS = {
    "d": ("north", "2026-12-14T09:00:00Z", 31, "morning", None),
    "b": ("east", "2026-12-14T09:30:00Z", 32, "morning", None),
    "e": ("north", "2026-12-15T12:10:00Z", 33, "noon", None),
    "a": ("east", "2026-12-16T08:00:00Z", 34, "early", None),
    "c": ("north", "2026-12-16T13:00:00Z", 35, "noon", {"yaw": 0.8, "tz": -0.2}),
}


@pytest.fixture(scope="module")
def fleet_logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("history_logs")
    for name, (camera, start, seed, light, steps) in LOGS.items():
        text = camera_log(start, seed, light, camera=camera, site=EAST if camera == "east" else '"intersection-b"',
                          steps=steps)
        simulate(parse_scenario(text, f"{name}.toml"), folder / f"{name}.mcap", jpeg_quality=85)
    return folder


def test_plan_takes_each_cameras_earliest_log_as_its_baseline(fleet_logs, tmp_path):
    jobs = plan_jobs(sorted(fleet_logs.glob("*.mcap")), tmp_path)
    first, rest = plan_history(jobs, tmp_path, registry=tmp_path / "r.sqlite")
    assert sorted((j.name, j.camera, j.epoch) for j in first) == [("b", "east", 1), ("d", "north", 1)]
    assert all(j.make_baseline is not None and j.registry == tmp_path / "r.sqlite" for j in first)
    by_name = {j.name: j for j in rest}
    assert sorted(by_name) == ["a", "c", "e"]
    assert by_name["e"].baseline == by_name["c"].baseline == tmp_path / "baselines" / "north-e1"
    assert by_name["a"].baseline == tmp_path / "baselines" / "east-e1"
    (only,) = plan_history(jobs, tmp_path, baseline=tmp_path / "given")  # --baseline: one phase, all against it
    assert {j.baseline for j in only} == {tmp_path / "given"}


@pytest.mark.slow
def test_fleet_writes_the_history_with_the_change_on_the_right_camera_and_log(fleet_logs, tmp_path):
    out = tmp_path / "fleet"
    table = run_fleet([fleet_logs], out, workers=2, rerun=False, threads=1)
    assert (table["status"] == "ok").all(), table["error"].tolist()
    history = pd.read_csv(out / HISTORY_CSV)
    assert list(history.columns) == list(HISTORY_COLUMNS)
    back = pd.read_parquet(out / HISTORY_PARQUET)
    assert list(back.columns) == list(HISTORY_COLUMNS) and back["log"].tolist() == history["log"].tolist()
    # time order across both cameras, one row per camera and log
    assert history["log"].tolist() == ["d", "b", "e", "a", "c"]
    assert history["camera"].tolist() == ["north", "east", "north", "east", "north"]
    assert history["start_utc"].is_monotonic_increasing
    print("\n" + history[["camera", "log", "start_utc", "verdict", "yaw_deg", "yaw_deg_sigma", "tz_m",
                          "tz_m_sigma", "changed_after_utc"]].to_string())
    # each camera's earliest log is its baseline (replayed as a single replay is), the others against it
    assert history["reference_source"].tolist() == ["baseline-log", "baseline-log", "baseline", "baseline", "baseline"]
    assert history["baseline_epoch"].tolist() == [1, 1, 1, 1, 1]
    changed = history[history["verdict"] == "drift"]
    assert changed["log"].tolist() == ["c"] and changed["camera"].tolist() == ["north"]
    row = changed.iloc[0]
    assert abs(row["yaw_deg"] - 0.8) < 0.1 and abs(row["tz_m"] + 0.2) < 0.05
    assert all(row[n] == 0.0 for n in LEVEL_NAMES if n not in ("yaw_deg", "tz_m"))
    assert "persistent yaw (both) 0.0-open s" in row["episodes"] and "persistent tz" in row["episodes"]
    # dated between north's two logs: after e ended, before c began
    e_end = history.loc[history["log"] == "e", "end_utc"].iloc[0]
    assert row["changed_after_utc"] == e_end and e_end < row["start_utc"]
    steady = history[history["log"] != "c"]
    assert (steady["verdict"] == "healthy").all()
    assert (steady[list(LEVEL_NAMES)] == 0.0).all().all()
    assert steady["changed_after_utc"].isna().all()
    # "which cameras moved this month" is one query on the registry
    with sqlite3.connect(out / REGISTRY_FILE) as conn:
        moved = conn.execute("SELECT camera, MIN(start_utc) FROM runs WHERE start_utc >= '2026-12-01' AND "
                             "verdict IN ('drift', 'miscalibrated') GROUP BY camera").fetchall()
        epochs = conn.execute("SELECT camera, epoch, source_log FROM baselines ORDER BY camera").fetchall()
    assert [m[0] for m in moved] == ["north"] and moved[0][1].startswith("2026-12-16T13:00")
    assert [(c, e) for c, e, _ in epochs] == [("east", 1), ("north", 1)]
    assert epochs[1][2].endswith("d.mcap")
    # the CLI exports it too
    res = CliRunner().invoke(main, ["history", "--registry", str(out / REGISTRY_FILE), "--since", "2026-12-15",
                                    "--camera", "north"])
    assert res.exit_code == 0, res.output
    assert "changed after" in res.output and res.output.count("north") == 2


def test_a_recalibrated_camera_starts_a_new_baseline_epoch_in_the_plan(tmp_path):
    short = {"n1": ("2026-12-14T09:00:00Z", '"intersection-b"'), "n2": ("2026-12-15T09:00:00Z", '"intersection-b"'),
             "n3": ("2026-12-16T09:00:00Z", '{ name = "intersection-b", height_m = 6.5 }'),  # recalibrated
             "n4": ("2026-12-17T09:00:00Z", '{ name = "intersection-b", height_m = 6.5 }')}
    for name, (start, site) in short.items():
        text = camera_log(start, 3, camera="north", site=site, duration_s=0.4)
        simulate(parse_scenario(text, f"{name}.toml"), tmp_path / f"{name}.mcap")
    jobs = plan_jobs(sorted(tmp_path.glob("*.mcap")), tmp_path / "out")
    first, rest = plan_history(jobs, tmp_path / "out")
    assert sorted((j.name, j.epoch) for j in first) == [("n1", 1), ("n3", 2)]
    assert {j.name: j.baseline.name for j in rest} == {"n2": "north-e1", "n4": "north-e2"}

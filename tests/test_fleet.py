"""`reco-monitor fleet`: many logs on a process pool or Ray, results identical to the single-log replay.

A tiny untrained model and two small simulated logs (one with two cameras) plus a garbage file keep this
module short; Ray is started once for the module. What is protected: the planning, the per-job outputs
(bit-identical to an in-process replay run with the workers' one torch thread), failed jobs reported as rows,
the fleet table and its files, the CLI.
"""

from __future__ import annotations

import json

import sys

import pandas as pd
import pytest
from click.testing import CliRunner

from reco_monitor.cli import main
from reco_monitor.fleet import (SUMMARY_CSV, SUMMARY_PARQUET, TABLE_COLUMNS, FleetError, expand_inputs, plan_jobs,
                                run_fleet)
from reco_monitor.monitor import MonitorOptions
from reco_monitor.outputs import replay_to_dir
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from scenarios import FLEET_TWO_CAMERAS

ONE_CAMERA = """
duration_s = 4
fps = 5
seed = 4
site = "intersection-b"
image_size = [320, 180]
[[camera]]
name = "north"
[[camera.perturbation]]
kind = "jitter"
axis = "yaw"
start_s = 1.0
duration_s = 2.0
amplitude = 1.0
frequency_hz = 2.0
"""

CAMERAS = {"alpha": ["cam0", "cam1"], "beta": ["north"]}


@pytest.fixture(scope="module")
def logs_dir(tmp_path_factory):
    """alpha.mcap (cam0, cam1), beta.mcap (north) and broken.mcap (garbage bytes)."""
    folder = tmp_path_factory.mktemp("fleet_logs")
    simulate(parse_scenario(FLEET_TWO_CAMERAS, "alpha.toml"), folder / "alpha.mcap", jpeg_quality=70)
    simulate(parse_scenario(ONE_CAMERA, "beta.toml"), folder / "beta.mcap", jpeg_quality=70)
    (folder / "broken.mcap").write_bytes(b"\x89MCAP0\r\n this is not a log at all" * 10)
    (folder / "notes.txt").write_text("not a log")
    return folder


@pytest.fixture(scope="module")
def reference(tiny_checkpoint, logs_dir, tmp_path_factory):
    """In-process single-log replays, one torch thread like the workers: (log, camera or None) -> estimates."""
    model = load_replay_model(tiny_checkpoint, threads=1)
    base = tmp_path_factory.mktemp("reference")
    out = {}
    for log, cameras in CAMERAS.items():
        for camera in [*cameras, None]:
            d = base / log / (camera or "all")
            replay_to_dir(logs_dir / f"{log}.mcap", d, model, MonitorOptions(ReplayOptions(camera=camera)))
            out[log, camera] = pd.read_parquet(d / "estimates.parquet")
    return out


@pytest.fixture(scope="module")
def ray_module():
    """One local Ray for the module (2 CPUs); run_fleet must use it and leave it running."""
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
    yield ray
    ray.shutdown()


def test_inputs_expand_to_sorted_logs_and_jobs_per_camera_or_log(logs_dir, tmp_path):
    logs = expand_inputs([logs_dir, logs_dir / "beta.mcap"])  # beta also via its folder: once
    assert [p.name for p in logs] == ["alpha.mcap", "beta.mcap", "broken.mcap"]
    with pytest.raises(FleetError, match="no such file"):
        expand_inputs([tmp_path / "missing"])
    with pytest.raises(FleetError, match="no .mcap files"):
        expand_inputs([tmp_path])

    jobs = plan_jobs(logs, tmp_path / "out")
    assert [j.label for j in jobs] == ["alpha/cam0", "alpha/cam1", "beta/north", "broken"]
    assert jobs[0].out_dir == tmp_path / "out" / "alpha" / "cam0"
    assert {j.recording_id for j in jobs[:2]} == {"alpha"}  # a log's recordings open as one
    assert jobs[3].error and "broken.mcap" in jobs[3].error and all(j.error is None for j in jobs[:3])

    per_log = plan_jobs(logs, tmp_path / "out", per_camera=False)
    assert [(j.label, j.out_dir.name, j.error) for j in per_log] == [("alpha", "alpha", None),
                                                                    ("beta", "beta", None),
                                                                    ("broken", "broken", None)]
    other = tmp_path / "other"
    other.mkdir()
    (other / "alpha.mcap").write_bytes((logs_dir / "alpha.mcap").read_bytes())
    twins = plan_jobs([logs_dir / "alpha.mcap", other / "alpha.mcap"], tmp_path / "out", per_camera=False)
    assert [j.name for j in twins] == ["alpha", "alpha-2"]


def _check_table(table: pd.DataFrame, out) -> None:
    assert list(table.columns) == list(TABLE_COLUMNS)
    assert table.equals(pd.read_parquet(out / SUMMARY_PARQUET))
    assert len(pd.read_csv(out / SUMMARY_CSV)) == len(table)
    ok = table[table["status"] == "ok"]
    assert sorted(zip(ok["log"], ok["camera"])) == [("alpha", "cam0"), ("alpha", "cam1"), ("beta", "north")]
    assert (ok["frames_total"] == 20).all() and (ok["frames_processed"] == 20).all()
    assert ok["verdict"].isin(["healthy", "jitter", "drift"]).all()
    assert ok["error"].isna().all() and (ok["alerts"] >= 0).all()
    bad = table[table["status"] == "error"]
    assert list(bad["log"]) == ["broken"] and "broken.mcap" in bad["error"].iloc[0]
    assert list(table["log"]) == ["alpha", "alpha", "beta", "broken"]  # plan order, not finishing order


@pytest.mark.slow
def test_local_engine_matches_the_single_log_replay(tiny_checkpoint, logs_dir, reference, tmp_path):
    from rerun.chunk import RrdReader

    out = tmp_path / "fleet"
    seen = []
    table = run_fleet([logs_dir], out, tiny_checkpoint, engine="local", workers=2, per_camera=True, rerun=True,
                      on_job_done=lambda result, done, total: seen.append((result.job.label, done, total)))
    _check_table(table, out)
    assert sorted(label for label, _, _ in seen) == ["alpha/cam0", "alpha/cam1", "beta/north", "broken"]
    assert [(done, total) for _, done, total in seen] == [(1, 4), (2, 4), (3, 4), (4, 4)]
    for log, cameras in CAMERAS.items():
        for camera in cameras:
            job_dir = out / log / camera
            pd.testing.assert_frame_equal(pd.read_parquet(job_dir / "estimates.parquet"), reference[log, camera])
            [store] = RrdReader(job_dir / "recording.rrd").recordings()
            assert (store.application_id, store.recording_id) == ("reco-monitor", log)
    with pytest.raises(FleetError, match="already hold results"):
        run_fleet([logs_dir], out, tiny_checkpoint)


@pytest.mark.slow
def test_ray_engine_matches_the_single_log_replay(ray_module, tiny_checkpoint, logs_dir, reference, tmp_path):
    out = tmp_path / "fleet"
    table = run_fleet([logs_dir], out, tiny_checkpoint, engine="ray", workers=2, per_camera=False, rerun=False)
    assert ray_module.is_initialized()  # not ours to shut down
    _check_table(table, out)  # the broken log fails inside a Ray worker this time
    for log in CAMERAS:
        pd.testing.assert_frame_equal(pd.read_parquet(out / log / "estimates.parquet"), reference[log, None])
        assert not (out / log / "recording.rrd").exists()


def test_ray_missing_is_a_one_line_error(monkeypatch, logs_dir, tmp_path):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(FleetError, match=r"pip install -e \"\.\[fleet\]\""):
        run_fleet([logs_dir], tmp_path / "out", engine="ray")
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_cli_fleet_prints_the_table(tiny_checkpoint, logs_dir, tmp_path):
    out = tmp_path / "cli"
    args = ["fleet", str(logs_dir / "beta.mcap"), str(logs_dir / "broken.mcap"), "--out", str(out),
            "--checkpoint", str(tiny_checkpoint), "--workers", "1", "--no-rerun"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("camera"))
    assert "verdict" in lines[header] and "yaw_deg" in lines[header] and "alerts" in lines[header]
    assert lines[header + 1].split()[:3] == ["north", "beta", "ok"]
    assert lines[header + 2].split()[:3] == ["-", "broken", "error"]
    assert "error: " in result.output and "broken.mcap" in result.output and "1 failed job" in result.output
    assert (out / "beta" / "north" / "estimates.parquet").exists() and (out / SUMMARY_CSV).exists()
    assert json.loads((out / "beta" / "north" / "summary.json").read_text())["estimator"] == "fused"  # default
    model_only = CliRunner().invoke(main, args[:3] + ["--out", str(tmp_path / "reco"), *args[5:],
                                                      "--estimator", "reco"])
    assert model_only.exit_code == 0, model_only.output
    assert json.loads((tmp_path / "reco" / "beta" / "north" / "summary.json").read_text())["estimator"] == "reco"
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1 and "already hold results" in again.output and "Traceback" not in again.output
    bad = CliRunner().invoke(main, ["fleet", str(logs_dir), "--out", str(out), "--address", "auto"])
    assert bad.exit_code == 1 and "--engine ray" in bad.output
    # A model that cannot load stops the fleet with one line (not one error row per job).
    no_model = CliRunner().invoke(main, ["fleet", str(logs_dir / "beta.mcap"), "--out", str(tmp_path / "m"),
                                         "--checkpoint", str(tmp_path / "missing.pt"), "--workers", "1"])
    assert no_model.exit_code == 1 and "cannot load the model" in no_model.output
    assert "Traceback" not in no_model.output and not (tmp_path / "m" / SUMMARY_PARQUET).exists()

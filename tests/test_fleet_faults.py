"""A fleet worker killed mid-log (SIGKILL, as the OOM killer does), on the local engine and on Ray.

What is protected: the jobs its death took down are run again (local: in a fresh pool; Ray: on a fresh actor), and their folders then hold
exactly the outputs of a single replay (nothing duplicated, nothing half-written, no leftovers of the killed
run); without retries they are error rows, not a failed fleet. The kill is the fleet's fault injection
(``FAULT_KILL_WORKER_ENV``): the first job to report progress SIGKILLs its own worker process, once.
"""

from __future__ import annotations

import json

import pandas as pd
import pytest

from reco_monitor.fleet import FAULT_KILL_WORKER_ENV, FleetConfig, run_fleet
from reco_monitor.monitor import MonitorOptions
from reco_monitor.outputs import replay_to_dir
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from scenarios import FLEET_TWO_CAMERAS

OPTIONS = MonitorOptions(ReplayOptions(estimator="reco"))
#: Files whose content depends on the wall clock, compared without their timing fields.
TIMING_KEYS = ("seconds", "frames_per_s", "model_frames_per_s", "estimator_seconds")


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("fleet_faults") / "alpha.mcap"
    simulate(parse_scenario(FLEET_TWO_CAMERAS, "alpha.toml"), path, jpeg_quality=70)
    return path


@pytest.fixture(scope="module")
def single_replays(tiny_checkpoint, log, tmp_path_factory):
    """camera -> the folder of an in-process replay of that camera alone (one torch thread, like a worker)."""
    model = load_replay_model(tiny_checkpoint, threads=1)
    base = tmp_path_factory.mktemp("single")
    out = {}
    for camera in ("cam0", "cam1"):
        out[camera] = base / camera
        replay_to_dir(log, out[camera], model, MonitorOptions(ReplayOptions(camera=camera, estimator="reco")))
    return out


def summary_without_timing(folder):
    summary = json.loads((folder / "summary.json").read_text())
    return {k: v for k, v in summary.items() if k not in TIMING_KEYS}


def _assert_complete_and_equal_to_single_replays(table, out, single_replays) -> None:
    """Both jobs ended ok with every frame, and each camera's folder holds what a single replay writes."""
    assert list(table["status"]) == ["ok", "ok"] and table["error"].isna().all()
    assert list(table["frames_total"]) == [20, 20] and list(table["frames_processed"]) == [20, 20]
    for camera, single in single_replays.items():
        job = out / "alpha" / camera
        assert sorted(p.name for p in job.iterdir()) == sorted(p.name for p in single.iterdir())
        for name in ("estimates.parquet", "detections.parquet", "tracks.parquet"):
            pd.testing.assert_frame_equal(pd.read_parquet(job / name), pd.read_parquet(single / name))
        for name in ("episodes.csv", "alerts.jsonl"):
            assert (job / name).read_bytes() == (single / name).read_bytes()
        assert summary_without_timing(job) == summary_without_timing(single)


@pytest.mark.slow
def test_a_killed_worker_s_jobs_are_retried_and_equal_a_single_replay(tiny_checkpoint, log, single_replays,
                                                                       tmp_path, monkeypatch):
    marker = tmp_path / "killed-once"
    monkeypatch.setenv(FAULT_KILL_WORKER_ENV, str(marker))
    out = tmp_path / "fleet"
    table = run_fleet([log], out, tiny_checkpoint, workers=2, rerun=False, options=OPTIONS)
    assert marker.exists()  # a worker did die mid-log
    _assert_complete_and_equal_to_single_replays(table, out, single_replays)


@pytest.mark.slow
def test_without_retries_the_lost_jobs_are_error_rows(tiny_checkpoint, log, tmp_path, monkeypatch):
    monkeypatch.setenv(FAULT_KILL_WORKER_ENV, str(tmp_path / "killed-once"))
    table = run_fleet([log], tmp_path / "fleet", tiny_checkpoint, workers=2, rerun=False, options=OPTIONS,
                      config=FleetConfig(worker_retries=0))
    assert (table["status"] == "error").any()
    assert table.loc[table["status"] == "error", "error"].str.contains("worker process died").all()


@pytest.mark.slow
def test_a_killed_ray_worker_s_job_is_retried_and_equals_a_single_replay(tiny_checkpoint, log, single_replays,
                                                                         tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        pytest.skip("a Ray started elsewhere would not see the fault injection's environment")
    marker = tmp_path / "killed-once"
    monkeypatch.setenv(FAULT_KILL_WORKER_ENV, str(marker))  # the local Ray's workers inherit it
    out = tmp_path / "fleet"
    table = run_fleet([log], out, tiny_checkpoint, engine="ray", workers=2, rerun=False, options=OPTIONS)
    assert marker.exists()  # an actor's process did die mid-log
    _assert_complete_and_equal_to_single_replays(table, out, single_replays)

"""The replay pipeline end to end on small simulated logs: outputs, accounting, Rerun, CLI behaviour.

These tests use a tiny untrained model so they are fast; what they protect is the plumbing (every frame
accounted for, every file written, the recording readable), not accuracy (see test_replay_accuracy.py).
"""

from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from reco_monitor.cli import EXIT_RECALIBRATE, main
from reco_monitor.logs import open_log
from reco_monitor.monitor import MonitorOptions, monitor_log
from reco_monitor.outputs import write_outputs
from reco_monitor.replay import ReplayOptions
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate


TWO_CAMERAS = """
duration_s = 6
fps = 5
seed = 11
site = "intersection-b"
image_size = [320, 180]
[[camera]]
name = "cam0"
[[camera.perturbation]]
kind = "ramp"
axis = "pitch"
start_s = 1.0
end_s = 3.0
amplitude = 0.8
[[camera]]
name = "cam1"
site = { name = "intersection-b", yaw_deg = -20.0 }
[[camera.perturbation]]
kind = "jitter"
axis = "yaw"
start_s = 2.0
duration_s = 2.0
amplitude = 1.2
frequency_hz = 2.0
"""


@pytest.fixture(scope="module")
def two_camera_log(tmp_path_factory):
    scenario = parse_scenario(TWO_CAMERAS, "two-small.toml")
    path = tmp_path_factory.mktemp("logs") / "two.mcap"
    simulate(scenario, path, jpeg_quality=70)
    return path


def test_every_frame_is_accounted_for_and_every_file_is_written(tiny_checkpoint, two_camera_log, tmp_path):
    from reco_monitor.replay import load_replay_model

    model = load_replay_model(tiny_checkpoint, threads=1)
    reader = open_log(two_camera_log)
    result = monitor_log(reader, model, MonitorOptions(ReplayOptions(batch_size=4)))
    summary = write_outputs(result, tmp_path)
    frames_in_log = {c.name: c.image_count for c in reader.cameras}
    for name, cam in summary["cameras"].items():
        assert cam["frames_processed"] + cam["frames_skipped"] == cam["frames_total"] == frames_in_log[name]
        # the untrained tiny model at 160x96 leaves the homography few features: "unknown" says so
        assert cam["verdict"] in ("healthy", "jitter", "drift") or (cam["verdict"] == "unknown"
                                                                    and cam["verdict_reason"])
        assert cam["coverage"]["frames"] > 0 and set(cam["coverage"]["measured"]) == set(cam["tolerances"])
    for name in ("estimates.parquet", "detections.parquet", "tracks.parquet", "episodes.csv", "alerts.jsonl",
                 "ground_truth_episodes.csv", "summary.json"):
        assert (tmp_path / name).exists(), name
    estimates = pd.read_parquet(tmp_path / "estimates.parquet")
    assert len(estimates) == sum(frames_in_log.values())
    for prefix in ("near", "far", "true"):
        for column in ("roll_deg", "pitch_deg", "yaw_deg", "tx_m", "ty_m", "tz_m"):
            assert f"{prefix}_{column}" in estimates.columns
    assert {"camera", "frame", "t_s", "status", "boundary_m", "detections"} <= set(estimates.columns)
    assert (estimates["status"] == "ok").all()
    assert np.isfinite(estimates["boundary_m"]).all()
    truth = pd.read_csv(tmp_path / "ground_truth_episodes.csv")
    assert set(truth["camera"]) == {"cam0", "cam1"}  # two-cameras: a pitch ramp on cam0, a yaw burst on cam1
    tracks = pd.read_parquet(tmp_path / "tracks.parquet")
    assert {"camera", "t_s", "axis", "region", "level", "transient"} <= set(tracks.columns)


def test_a_replay_keeps_its_rows_on_disk_while_it_runs_and_removes_them_when_done(tiny_checkpoint, two_camera_log,
                                                                                  tmp_path, monkeypatch):
    from reco_monitor import frame_results
    from reco_monitor.outputs import ROWS_DIR, replay_to_dir
    from reco_monitor.replay import load_replay_model

    monkeypatch.setattr(frame_results, "BLOCK_ROWS", 8)  # 60 frames: 7 blocks
    model = load_replay_model(tiny_checkpoint, threads=1)
    options = MonitorOptions(ReplayOptions(batch_size=4), maps_every=0)
    spilled = tmp_path / "spilled"
    blocks_on_disk = []
    replay_to_dir(two_camera_log, spilled, model, options,
                  on_progress=lambda done, total: blocks_on_disk.append(len(list((spilled / ROWS_DIR).glob("*.npz")))))
    assert max(blocks_on_disk) >= 6 and not (spilled / ROWS_DIR).exists()
    in_memory = tmp_path / "in_memory"
    in_memory.mkdir()
    write_outputs(monitor_log(open_log(two_camera_log), model, options), in_memory)
    for name in ("estimates.parquet", "detections.parquet", "tracks.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(spilled / name), pd.read_parquet(in_memory / name))


def test_cli_replay_writes_a_readable_rerun_recording(tiny_checkpoint, two_camera_log, tmp_path):
    from rerun.chunk import RrdReader

    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["replay", str(two_camera_log), "--checkpoint", str(tiny_checkpoint),
                                       "--out", str(out), "--maps-every", "5", "-q", "--threads", "1"])
    assert result.exit_code == 0, result.output
    assert "cam0" in result.output and "cam1" in result.output
    rrd = out / "recording.rrd"
    assert rrd.exists()
    paths: dict[str, int] = {}
    for chunk in RrdReader(rrd).stream():
        paths[chunk.entity_path] = paths.get(chunk.entity_path, 0) + chunk.num_rows
    frames = {c.name: c.image_count for c in open_log(two_camera_log).cameras}
    estimates = pd.read_parquet(out / "estimates.parquet")
    for cam in ("cam0", "cam1"):
        assert f"/cameras/{cam}/image" in paths
        mine = estimates[estimates["camera"] == cam]
        for group in ("near", "far", "truth", "reco_near", "reco_far"):  # reco_*: the model's own offsets
            for name in ("roll_deg", "pitch_deg", "yaw_deg", "tx_m", "ty_m", "tz_m"):
                series = f"/cameras/{cam}/offsets/{group}/{name}"
                # one row per frame with a finite value (the homography's failed frames are NaN, not logged),
                # and one static row: the series' style
                measured = int(np.isfinite(mine[f"{group.replace('truth', 'true')}_{name}"]).sum())
                assert paths.get(series, 0) == measured + 1, series
        assert all(paths.get(f"/cameras/{cam}/offsets/{g}/yaw_deg", 0) == frames[cam] + 1
                   for g in ("truth", "reco_near", "reco_far"))
        assert any(p.startswith(f"/cameras/{cam}/bev/") for p in paths)


def test_existing_results_are_not_overwritten_without_the_flag(tiny_checkpoint, two_camera_log, tmp_path):
    args = ["replay", str(two_camera_log), "--checkpoint", str(tiny_checkpoint), "--out", str(tmp_path / "r"),
            "--no-rerun", "-q", "--threads", "1", "--camera", "cam1"]
    assert CliRunner().invoke(main, args).exit_code == 0
    again = CliRunner().invoke(main, args)
    assert again.exit_code == 1 and "already holds results" in again.output
    assert CliRunner().invoke(main, args + ["--overwrite"]).exit_code == 0


def test_bad_input_gives_a_one_line_error(tmp_path, tiny_checkpoint):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"definitely not an mcap file")
    for args, needle in (([str(tmp_path / "missing.mcap")], "no such file"),
                         ([str(garbage), "--out", str(tmp_path / "g")], "garbage.mcap"),
                         ([str(tmp_path)], "is a folder")):
        result = CliRunner().invoke(main, ["replay", *args, "--checkpoint", str(tiny_checkpoint), "-q"])
        assert result.exit_code == 1, result.output
        assert needle in result.output
        assert "Traceback" not in result.output


def test_fail_on_alert_exit_status_is_documented():
    assert EXIT_RECALIBRATE == 3
    help_text = CliRunner().invoke(main, ["replay", "--help"]).output
    assert "--fail-on-alert" in help_text
    assert re.search(r"Exit with status\s+3\s+when any camera needs\s+recalibration", help_text), help_text


def test_score_command_reads_a_finished_run(tiny_checkpoint, two_camera_log, tmp_path):
    out = tmp_path / "s"
    assert CliRunner().invoke(main, ["replay", str(two_camera_log), "--checkpoint", str(tiny_checkpoint),
                                     "--out", str(out), "--no-rerun", "-q", "--threads", "1"]).exit_code == 0
    result = CliRunner().invoke(main, ["score", str(out)])
    assert result.exit_code == 0, result.output
    score = json.loads((out / "score.json").read_text())
    assert "persistent" in json.dumps(score) and "transient" in json.dumps(score)


def test_an_interrupted_run_is_marked_incomplete_and_resume_gives_the_same_outputs(tiny_checkpoint,
                                                                                    two_camera_log, tmp_path):
    """A run killed mid-way (SIGTERM) leaves INCOMPLETE.json; --resume finishes it with identical estimates."""
    import os
    import signal
    import subprocess
    import sys
    import time

    reference = tmp_path / "reference"
    base = ["replay", str(two_camera_log), "--checkpoint", str(tiny_checkpoint), "--no-rerun", "-q",
            "--threads", "1", "--batch-size", "1"]
    assert CliRunner().invoke(main, base + ["--out", str(reference)]).exit_code == 0

    out = tmp_path / "interrupted"
    # Slow the model down so that the kill lands mid-run, and make partial saves frequent.
    code = ("import time, sys\n"
            "import reco_monitor.outputs as o\n"
            "o._PARTIAL_EVERY = 5\n"
            "import reco_monitor.replay as r\n"
            "orig = r.RECO.forward\n"
            "def slow(self, *a, **k):\n"
            "    time.sleep(0.2)\n"
            "    return orig(self, *a, **k)\n"
            "r.RECO.forward = slow\n"
            "from reco_monitor.cli import main\n"
            f"main({base + ['--out', str(out)]!r})\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list(out.glob("partial_results/part-*.parquet")):
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    marker = json.loads((out / "INCOMPLETE.json").read_text())
    assert marker["interrupted"] and 0 < marker["frames_done"] < 60
    assert not (out / "summary.json").exists()

    refused = CliRunner().invoke(main, base + ["--out", str(out)])
    assert refused.exit_code == 1 and "--resume" in refused.output
    resumed = CliRunner().invoke(main, base + ["--out", str(out), "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert not (out / "INCOMPLETE.json").exists()
    pd.testing.assert_frame_equal(pd.read_parquet(out / "estimates.parquet"),
                                  pd.read_parquet(reference / "estimates.parquet"))
    pd.testing.assert_frame_equal(pd.read_csv(out / "episodes.csv"), pd.read_csv(reference / "episodes.csv"))


def test_partial_results_are_saved_as_parts_of_the_new_rows_only_and_load_back_whole(tmp_path):
    from reco_monitor.outputs import PARTIAL_DIR, load_partial, remove_partial, save_partial
    from reco_monitor.replay import FrameResult

    def row(i):
        det = {"boxes_3d": np.full((2, 7), float(i), np.float32), "scores": np.array([0.9, 0.5], np.float32),
               "classes": np.array(["Car", "Cyclist"], dtype=object)}
        return FrameResult("cam0", i, 0.1 * i, "ok", np.full(6, i * 0.01), np.full(6, -i * 0.01), np.array([60.0]),
                           det, estimator_status="ok" if i % 2 else "tracking_lost",
                           model_near=np.full(6, i * 0.02), model_far=np.full(6, -i * 0.02))

    rows = [row(i) for i in range(7)]
    assert save_partial(tmp_path, rows[:4]) == 4
    assert save_partial(tmp_path, rows, 4) == 7
    assert save_partial(tmp_path, rows, 7) == 7  # nothing new: no empty part
    parts = sorted(p.name for p in (tmp_path / PARTIAL_DIR).iterdir())
    assert parts == ["part-000000000.parquet", "part-000000004.parquet"]
    assert len(pd.read_parquet(tmp_path / PARTIAL_DIR / parts[1])) == 3  # only the rows since the last save
    loaded = load_partial(tmp_path)
    assert sorted(loaded) == [("cam0", i) for i in range(7)]
    np.testing.assert_array_equal(loaded[("cam0", 5)].near, rows[5].near)
    assert loaded[("cam0", 5)].detections["boxes_3d"].dtype == np.float32
    assert list(loaded[("cam0", 5)].detections["classes"]) == ["Car", "Cyclist"]
    # what a resumed run with an image estimator feeds it instead of the network
    np.testing.assert_array_equal(loaded[("cam0", 5)].model_far, rows[5].model_far)
    assert [loaded[("cam0", i)].estimator_status for i in (4, 5)] == ["tracking_lost", "ok"]
    # a resumed run saves the same rows again from the start: the parts are replaced, nothing is doubled
    assert save_partial(tmp_path, rows[:5]) == 5
    assert sorted(load_partial(tmp_path)) == [("cam0", i) for i in range(7)]
    remove_partial(tmp_path)
    assert load_partial(tmp_path) == {}

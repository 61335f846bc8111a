"""`replay --sample-hz R`: the model and the estimators on about R frames per second per camera.

What is protected: a yaw-step log replayed at its full 5 fps and at 2 Hz gives the same persistent verdict,
axis and level (the tracker's windows and hold times are in seconds); the frames left out are not decoded,
are counted apart (processed + skipped + sampled out = total) and are not errors; the summary and the CLI
table say jitter was not assessed rather than report calm; a replay without the option is unchanged.
"""

from __future__ import annotations

import json

import cv2
import pytest
from click.testing import CliRunner

from reco_monitor.cli import main
from reco_monitor.logs import open_log
from reco_monitor.logs.reader import LogFrame
from reco_monitor.monitor import MonitorOptions, monitor_log, summary_dict
from reco_monitor.pipeline import SAMPLED_OUT
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from reco_monitor.tracking import TrackerConfig
from scenarios import yaw_step

cv2.setNumThreads(1)

YAW_STEP = yaw_step()
VIDEO = """
duration_s = 3
fps = 5
seed = 4
site = "intersection-b"
image_size = [320, 180]
"""
#: The step holds for 4 s of the 8 s log: a 2 s hold time lets the tracker confirm it.
TRACKER = TrackerConfig(hold_s=2.0)


@pytest.fixture(scope="module")
def model(tiny_checkpoint_480):
    return load_replay_model(tiny_checkpoint_480, threads=1)


@pytest.fixture(scope="module")
def step_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("sampled") / "yaw-step.mcap"
    simulate(parse_scenario(YAW_STEP, "yaw-step.toml"), path, jpeg_quality=85)
    return path


def replay(model, log, sample_hz):
    options = MonitorOptions(ReplayOptions(batch_size=4, estimator="homography", sample_hz=sample_hz), TRACKER,
                             maps_every=0)
    result = monitor_log(open_log(log), model, options)
    return result, summary_dict(result)["cameras"]["cam0"]


@pytest.fixture(scope="module")
def full_and_sampled(model, step_log):
    return replay(model, step_log, None), replay(model, step_log, 2.0)


def test_a_drift_is_the_same_drift_at_2_hz(full_and_sampled):
    (_, full), (_, sampled) = full_and_sampled
    assert full["verdict"] == sampled["verdict"] == "drift"
    assert full["drift_axes"] == sampled["drift_axes"] == ["yaw"]
    assert sampled["persistent_offset"]["yaw_deg"] == pytest.approx(full["persistent_offset"]["yaw_deg"], abs=0.1)
    assert abs(sampled["onset_s"] - full["onset_s"]) <= 0.5  # one sample period


def test_frames_left_out_are_counted_apart_not_as_errors(full_and_sampled):
    (_, full), (result, sampled) = full_and_sampled
    assert "frames_sampled_out" not in full and "jitter" not in full and "jitter_rms" in full
    assert sampled["frames_total"] == 40 and sampled["frames_skipped"] == 0 and sampled["skipped_by_reason"] == {}
    assert sampled["frames_processed"] == 16  # the first frame of each 0.5 s slot
    assert sampled["frames_processed"] + sampled["frames_skipped"] + sampled["frames_sampled_out"] == 40
    assert sampled["jitter"] == "not assessed at 2 Hz" and "jitter_rms" not in sampled
    estimates = result.run.estimates_frame(result.regions)
    assert (estimates["status"] == SAMPLED_OUT).sum() == 24 and len(estimates) == 40


def test_frames_left_out_are_not_decoded(model, step_log, monkeypatch):
    decoded = []
    original = LogFrame.decode

    def counting_decode(self, *args, **kwargs):
        decoded.append(self.index)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(LogFrame, "decode", counting_decode)
    _, sampled = replay(model, step_log, 1.0)
    assert len(decoded) == sampled["frames_processed"] == 8


def test_cli_table_says_jitter_was_not_assessed(tiny_checkpoint_480, step_log, tmp_path):
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["replay", str(step_log), "--out", str(out), "--checkpoint",
                                       str(tiny_checkpoint_480), "--estimator", "reco", "--sample-hz", "2",
                                       "--no-rerun", "--threads", "1", "-q"])
    assert result.exit_code == 0, result.output
    assert "jitter: not assessed at 2 Hz; sampled out: 24 frames" in result.output
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sample_hz"] == 2.0 and summary["cameras"]["cam0"]["frames_sampled_out"] == 24
    bad = CliRunner().invoke(main, ["replay", str(step_log), "--out", str(tmp_path / "bad"), "--sample-hz", "0"])
    assert bad.exit_code == 2 and "--sample-hz" in bad.output


def test_a_sampled_video_log_decodes_every_frame_and_keeps_the_same_results(tiny_checkpoint, tmp_path):
    """A video stream decodes in order: the frames left out are decoded and dropped, so the frames kept give
    exactly the results they give in a full-rate replay."""
    log = tmp_path / "short-h264.mcap"
    simulate(parse_scenario(VIDEO, "video.toml"), log, image_format="h264")
    small = load_replay_model(tiny_checkpoint, threads=1)
    runs = {}
    for hz in (None, 2.0):
        result = monitor_log(open_log(log), small, MonitorOptions(ReplayOptions(estimator="reco", sample_hz=hz),
                                                                  maps_every=0))
        runs[hz] = result.run.estimates_frame(result.regions).set_index("frame")
    full, sampled = runs[None], runs[2.0]
    kept = sampled.index[sampled["status"] == "ok"]
    assert len(kept) == 6 and (sampled.drop(kept)["status"] == SAMPLED_OUT).all()
    assert (full["status"] == "ok").all()  # no frame of the stream became undecodable
    columns = [c for c in full.columns if c.startswith(("near_", "far_"))]
    assert full.loc[kept, columns].equals(sampled.loc[kept, columns])


def test_a_sampled_batch_holds_batch_size_kept_frames_and_no_pixels_of_the_frames_left_out(step_log):
    """The network runs on full batches at a low rate (not one kept frame per batch_size messages), and the
    frames left out between the kept ones hold no image bytes; a cap bounds the messages of one batch."""
    from reco_monitor.pipeline import PipelineConfig, frame_batches

    def batches(config):
        return list(frame_batches(open_log(step_log).iter_frames(), (480, 272), 3, 1, config=config, sample_hz=1.0))

    full = batches(PipelineConfig())
    kept = [sum(p.status != SAMPLED_OUT for p in b) for b in full]
    assert kept[:-1] and all(k == 3 for k in kept[:-1]) and 1 <= kept[-1] <= 3
    assert any(len(b) > 3 for b in full)  # the frames left out ride along
    assert all(p.frame.data == b"" for b in full for p in b if p.status == SAMPLED_OUT)
    capped = batches(PipelineConfig(sampled_batch_messages=4))
    assert max(len(b) for b in capped) <= 4
    assert sum(len(b) for b in capped) == sum(len(b) for b in full)  # every message, once

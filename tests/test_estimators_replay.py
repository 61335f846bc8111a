"""`replay --estimator reco|homography|fused` on a small simulated log with a 1 deg yaw step.

The RECO model here is tiny and untrained (its offsets carry no information and its detections are
noise), so what these tests protect is that the homography estimator sees the step on its own, that the
fusion (the default) runs and accounts for every frame, and that the model's own offsets are kept beside it.
"""

from __future__ import annotations


import cv2
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from reco_monitor.cli import main
from reco_monitor.logs import open_log
from reco_monitor.monitor import MonitorOptions, monitor_log
from reco_monitor.estimators import FusedEstimator, FusionConfig, detection_boxes_2d
from reco_monitor.pipeline import PipelineConfig
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from scenarios import yaw_step

cv2.setNumThreads(1)

STEP_S = 4.0
YAW_STEP = yaw_step()


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint_480):
    return tiny_checkpoint_480


@pytest.fixture(scope="module")
def model(checkpoint):
    return load_replay_model(checkpoint, threads=1)


@pytest.fixture(scope="module")
def step_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("logs") / "yaw-step.mcap"
    simulate(parse_scenario(YAW_STEP, "yaw-step.toml"), path, jpeg_quality=85)
    return path


@pytest.fixture(scope="module")
def runs(model, step_log):
    out = {}
    for estimator in ("reco", "homography", "fused"):
        result = monitor_log(open_log(step_log), model,
                             MonitorOptions(ReplayOptions(batch_size=4, estimator=estimator), maps_every=0))
        out[estimator] = (result, result.run.estimates_frame(result.regions))
    return out


def _step(estimates: pd.DataFrame, column: str) -> float:
    t = estimates["t_s"].to_numpy()
    y = estimates[column].to_numpy(float)
    return float(np.nanmedian(y[t >= STEP_S]) - np.nanmedian(y[t < STEP_S]))


def test_homography_sees_the_yaw_step_whatever_the_untrained_model_says(runs):
    _, est = runs["homography"]
    assert (est["status"] == "ok").all()  # the frame accounting is RECO's: every frame was usable
    assert set(est["estimator_status"]) <= {"ok", "too_few_features", "too_few_inliers", "low_texture",
                                            "degenerate", "no_reference", "unsupported_switch"}
    ok = est["estimator_status"] == "ok"
    assert ok.mean() >= 0.6
    assert np.isnan(est.loc[~ok, "near_yaw_deg"]).all()  # a failed frame is NaN, never a zero offset
    for region in ("near", "far"):
        assert _step(est, f"{region}_yaw_deg") == pytest.approx(1.0, abs=0.1)
        assert abs(_step(est, f"{region}_pitch_deg")) < 0.1
    np.testing.assert_array_equal(est["near_yaw_deg"].to_numpy(), est["far_yaw_deg"].to_numpy())


def test_fused_runs_and_accounts_for_every_frame(runs, step_log):
    result, est = runs["fused"]
    frames = {c.name: c.image_count for c in open_log(step_log).cameras}
    assert len(est) == sum(frames.values())
    assert (est["status"] == "ok").all() and "estimator_status" in est.columns
    for region in ("near", "far"):
        values = est[f"{region}_yaw_deg"].to_numpy(float)
        assert np.isfinite(values).mean() >= 0.6
    # the untrained RECO is constant (no noise to measure): the homography carries the fusion
    assert _step(est, "near_yaw_deg") == pytest.approx(1.0, abs=0.1)
    cam = result.run.cameras["cam0"]
    assert cam.frames_processed == cam.frames_total == frames["cam0"]
    assert result.run.estimator == "fused" and result.run.estimator_seconds > 0


def test_the_default_estimator_is_fused_and_the_model_offsets_are_kept(runs, model, step_log):
    result, est = runs["reco"]
    assert "estimator_status" not in est.columns and not any(c.startswith("reco_") for c in est.columns)
    assert result.run.estimator == "reco" and result.run.estimator_seconds == 0.0
    assert ReplayOptions().estimator == "fused"
    plain = monitor_log(open_log(step_log), model, MonitorOptions(ReplayOptions(batch_size=4), maps_every=0))
    pd.testing.assert_frame_equal(runs["fused"][1], plain.run.estimates_frame(plain.regions))
    fused = runs["fused"][1]
    for region in ("near", "far"):  # RECO's own offsets, beside the estimator's, are the reco run's offsets
        columns = [c for c in est.columns if c.startswith(f"{region}_")]
        np.testing.assert_allclose(fused[[f"reco_{c}" for c in columns]].to_numpy(), est[columns].to_numpy())
    with pytest.raises(ValueError, match="estimator"):
        ReplayOptions(estimator="magic")


def test_detection_masks_are_capped_and_projected():
    K = np.array([[500.0, 0, 240], [0, 500.0, 136], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])  # ego x forward -> camera z, at the origin
    T[1, 3] = 0.0
    car = [20.0, 0.0, -2.0, 2.0, 1.5, 4.5, 0.0]  # 20 m ahead, 2 m below the camera
    behind = [-10.0, 0.0, 0.0, 2.0, 1.5, 4.5, 0.0]
    huge = [3.0, 0.0, 0.0, 20.0, 20.0, 4.0, 0.0]  # fills the image: would blind the homography
    det = {"boxes_3d": np.array([car, behind, huge]), "scores": np.array([0.5, 0.9, 0.95]), "classes": ["car"] * 3}
    boxes = detection_boxes_2d(det, K, T, (480, 272), FusionConfig().max_mask_fraction)
    assert boxes.shape == (1, 4)  # behind the camera: dropped; the huge one exceeds the mask budget
    x1, y1, x2, y2 = boxes[0]
    assert x1 < 240 < x2 and 136 < y2 and 0 <= x1 and x2 <= 480
    assert detection_boxes_2d(None, K, T, (480, 272), FusionConfig().max_mask_fraction).shape == (0, 4)


def test_cli_replay_takes_the_estimator(checkpoint, step_log, tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["replay", str(step_log), "--checkpoint", str(checkpoint), "--out", str(out),
                                       "--no-rerun", "-q", "--threads", "1", "--estimator", "homography"])
    assert result.exit_code == 0, result.output
    assert "(homography)" in result.output
    est = pd.read_parquet(out / "estimates.parquet")
    assert "estimator_status" in est.columns
    import json

    assert json.loads((out / "summary.json").read_text())["estimator"] == "homography"
    bad = CliRunner().invoke(main, ["replay", str(step_log), "--checkpoint", str(checkpoint), "--out",
                                    str(tmp_path / "r2"), "--no-rerun", "-q", "--estimator", "fused", "--reference",
                                    str(out / "summary.json")])
    assert bad.exit_code == 1 and "--reference needs --estimator reco" in bad.output


def test_cli_replay_defaults_to_fused_and_to_reco_with_an_earlier_reference(checkpoint, step_log, tmp_path):
    import json

    base = ["replay", str(step_log), "--checkpoint", str(checkpoint), "--no-rerun", "-q", "--threads", "1"]
    first = CliRunner().invoke(main, base + ["--out", str(tmp_path / "a")])
    assert first.exit_code == 0, first.output
    assert "(fused)" in first.output
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["estimator"] == "fused" and summary["estimator_seconds"] > 0
    # an earlier run's reference levels are the model's (from the calibration): the model alone follows them
    again = CliRunner().invoke(main, base + ["--out", str(tmp_path / "b"), "--reference",
                                             str(tmp_path / "a" / "summary.json")])
    assert again.exit_code == 0, again.output
    assert "(reco)" in again.output
    later = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert later["estimator"] == "reco"
    # ... from the model's own levels in the fused run's summary, not the fusion's (relative to frame 0)
    model_reference = summary["cameras"]["cam0"]["model_reference"]
    for region in ("near", "far"):
        assert later["cameras"]["cam0"]["reference"][region] == pytest.approx(model_reference[region])


def test_the_overlapped_pipeline_gives_exactly_what_one_stage_after_the_other_gives(runs, model, step_log):
    serial_pipeline = PipelineConfig(overlap_model=False)
    serial = monitor_log(open_log(step_log), model,
                         MonitorOptions(ReplayOptions(batch_size=4, estimator="fused", pipeline=serial_pipeline),
                                        maps_every=0))
    pd.testing.assert_frame_equal(serial.run.estimates_frame(serial.regions), runs["fused"][1])


def test_a_replay_runs_opencv_on_one_thread_and_torch_on_the_threads_asked_and_restores_both(runs, model, step_log,
                                                                                            monkeypatch):
    import torch

    opencv_before, torch_before = cv2.getNumThreads(), torch.get_num_threads()
    seen = []
    step = FusedEstimator.step

    def step_noting_threads(self, *args):
        seen.append((cv2.getNumThreads(), torch.get_num_threads()))
        return step(self, *args)

    monkeypatch.setattr(FusedEstimator, "step", step_noting_threads)
    torch.set_num_threads(2)
    try:
        one_thread = monitor_log(open_log(step_log), model,
                                 MonitorOptions(ReplayOptions(batch_size=4, estimator="fused", threads=1), maps_every=0))
        assert set(seen) == {(1, 1)} and torch.get_num_threads() == 2 and cv2.getNumThreads() == opencv_before
    finally:
        torch.set_num_threads(torch_before)
    # OpenCV's thread count does not change the results
    cv2.setNumThreads(2)
    try:
        opencv_as_set = PipelineConfig(opencv_threads=None)
        two_threads = monitor_log(open_log(step_log), model,
                                  MonitorOptions(ReplayOptions(batch_size=4, estimator="fused", threads=1,
                                                               pipeline=opencv_as_set), maps_every=0))
    finally:
        cv2.setNumThreads(opencv_before)
    pd.testing.assert_frame_equal(two_threads.run.estimates_frame(two_threads.regions),
                                  one_thread.run.estimates_frame(one_thread.regions))

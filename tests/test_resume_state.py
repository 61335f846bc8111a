"""A resumed replay starts where the interrupted one saved its state (reco_monitor.replay_state).

What is protected: with an image estimator, a replay interrupted after its state was saved resumes without
stepping the estimator through (or decoding, or inferring) the frames that state covers, and its outputs are
exactly those of a run that was never interrupted; frames saved after the state are stepped through again; a
damaged state, or one of another replay's settings, is not used (same outputs, only slower). The state file
is data: arrays read without pickle, objects only of the allow-listed classes.
"""

from __future__ import annotations

import json
from collections import deque

import numpy as np
import pandas as pd
import pytest
from pandas.testing import assert_frame_equal

import reco_monitor.outputs as outputs
from reco_monitor.estimators import FusedEstimator, HomographyConfig
from reco_monitor.monitor import MonitorOptions
from reco_monitor.outputs import PARTIAL_DIR, replay_to_dir
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.replay_state import (STATE_FILE, ReplayState, StateFormatError, decode_state, encode_state,
                                       load_replay_state, save_replay_state)
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from reco_monitor.tracking import TrackerConfig

TWO_CAMERAS = """
duration_s = 6
fps = 10
seed = 16
site = "intersection-b"
image_size = [480, 272]

[[camera]]
name = "cam0"

[[camera.perturbation]]
kind = "step"
axis = "pitch"
start_s = 4.0
amplitude = 0.8

[[camera]]
name = "cam1"
site = { name = "intersection-b", yaw_deg = -20.0, depression_deg = 14.0 }
"""
FRAMES = 120
RESULTS = ("estimates.parquet", "detections.parquet", "tracks.parquet")


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    path = tmp_path_factory.mktemp("resume") / "two.mcap"
    simulate(parse_scenario(TWO_CAMERAS, "two.toml"), path, jpeg_quality=80)
    return path


@pytest.fixture(scope="module")
def model(tiny_checkpoint_480):
    return load_replay_model(tiny_checkpoint_480, threads=1)


@pytest.fixture(scope="module")
def whole(log, model, tmp_path_factory):
    """The fused replay that was never interrupted."""
    out = tmp_path_factory.mktemp("whole") / "out"
    replay_to_dir(log, out, model, options())
    return out


def options(estimator: str = "fused", homography: HomographyConfig | None = None) -> MonitorOptions:
    return MonitorOptions(ReplayOptions(batch_size=4, estimator=estimator, homography=homography),
                          TrackerConfig(hold_s=1.0), maps_every=0)


class Counted:
    """Counts the estimator's steps and the frames the network sees."""

    def __init__(self, monkeypatch, model):
        self.steps, self.inferred = 0, 0
        step, forward = FusedEstimator.step, model.forward

        def counted_step(estimator, *args, **kwargs):
            self.steps += 1
            return step(estimator, *args, **kwargs)

        def counted_forward(images, *args, **kwargs):
            self.inferred += len(images)
            return forward(images, *args, **kwargs)

        monkeypatch.setattr(FusedEstimator, "step", counted_step)
        monkeypatch.setattr(model, "forward", counted_forward)


def interrupted(log, out, model, after_frames: int, opts: MonitorOptions | None = None) -> None:
    def interrupt(done, total):
        if done >= after_frames:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        replay_to_dir(log, out, model, opts or options(), on_progress=interrupt)


def assert_same_results(out, reference) -> None:
    for name in RESULTS:
        assert_frame_equal(pd.read_parquet(out / name), pd.read_parquet(reference / name), check_exact=True)
    for name in ("episodes.csv", "alerts.jsonl"):
        assert (out / name).read_text() == (reference / name).read_text()
    got, want = (json.loads((d / "summary.json").read_text())["cameras"] for d in (out, reference))
    assert got == want  # verdicts, levels, the absolute check (its colours come from the saved state too)


def test_a_resumed_run_goes_on_from_the_saved_state_without_stepping_through_the_frames_it_covers(
        log, model, whole, tmp_path, monkeypatch):
    monkeypatch.setattr(outputs, "_PARTIAL_EVERY", 20)  # a state after every 20 frames or so (batches of 4)
    out = tmp_path / "out"
    interrupted(log, out, model, after_frames=60)
    state = load_replay_state(out / PARTIAL_DIR / STATE_FILE)
    assert state.rows == 60 and set(state.estimators) == {"cam0", "cam1"}
    assert all(est.homography.has_reference for est in state.estimators.values())
    counted = Counted(monkeypatch, model)
    replay_to_dir(log, out, model, options(), resume=True)
    assert counted.steps == FRAMES - 60 and counted.inferred == FRAMES - 60
    assert_same_results(out, whole)
    assert not (out / PARTIAL_DIR).exists()


def test_frames_saved_after_the_state_are_stepped_through_again_with_their_saved_network_outputs(
        log, model, whole, tmp_path, monkeypatch):
    monkeypatch.setattr(outputs, "_PARTIAL_EVERY", 24)  # states at 24 and 48 frames; interrupted at 60
    out = tmp_path / "out"
    interrupted(log, out, model, after_frames=58)
    assert load_replay_state(out / PARTIAL_DIR / STATE_FILE).rows == 48
    counted = Counted(monkeypatch, model)
    replay_to_dir(log, out, model, options(), resume=True)
    assert counted.steps == FRAMES - 48 and counted.inferred == FRAMES - 60
    assert_same_results(out, whole)


@pytest.mark.parametrize("damage", ["truncated", "other settings"])
def test_a_state_that_cannot_be_used_is_left_aside(log, model, whole, tmp_path, monkeypatch, damage):
    monkeypatch.setattr(outputs, "_PARTIAL_EVERY", 20)
    out = tmp_path / "out"
    path = out / PARTIAL_DIR / STATE_FILE
    if damage == "truncated":
        interrupted(log, out, model, after_frames=60)
        path.write_bytes(path.read_bytes()[:300])
    else:  # saved by a replay with another homography configuration: its estimators are not this run's
        interrupted(log, out, model, after_frames=60, opts=options(homography=HomographyConfig(ransac_threshold_px=2.5)))
    assert path.exists()
    counted = Counted(monkeypatch, model)
    replay_to_dir(log, out, model, options(), resume=True)
    assert counted.steps == FRAMES and counted.inferred == FRAMES - 60  # every frame stepped again, as before
    if damage == "truncated":
        assert_same_results(out, whole)


def test_the_reco_estimator_resumes_with_the_colours_of_the_frames_it_does_not_decode_again(
        log, model, tmp_path, monkeypatch):
    monkeypatch.setattr(outputs, "_PARTIAL_EVERY", 20)
    reference, out = tmp_path / "reference", tmp_path / "out"
    replay_to_dir(log, reference, model, options("reco"))
    interrupted(log, out, model, after_frames=58, opts=options("reco"))
    counted = Counted(monkeypatch, model)
    replay_to_dir(log, out, model, options("reco"), resume=True)
    assert counted.inferred == FRAMES - 60
    assert_same_results(out, reference)


def test_a_state_round_trips_exactly_through_its_file(tmp_path):
    state = ReplayState("f" * 64, {}, {"cam0": [(0.1, 1.0, 2.0, 3.0)]}, {"cam0": 7}, 8)
    shared = np.arange(6, dtype=np.float32).reshape(2, 3)
    state.estimators["cam0"] = FusedEstimator(np.eye(3), np.eye(4), 10.0)
    est = state.estimators["cam0"]
    est.disagreement.append((1.5, np.array([np.nan, -0.0, 1e-300])))
    est.first_t = np.float64(3.25)
    est.homography._previous_H = (shared, 0.75)
    est.homography._last_H = shared
    save_replay_state(tmp_path / STATE_FILE, state)
    back = load_replay_state(tmp_path / STATE_FILE)
    got = back.estimators["cam0"]
    assert back.appearance == state.appearance and back.covered == {"cam0": 7} and back.rows == 8
    assert isinstance(got.disagreement, deque) and got.disagreement.maxlen == est.disagreement.maxlen
    np.testing.assert_array_equal(got.disagreement[0][1], est.disagreement[0][1])
    assert type(got.first_t) is np.float64 and got.first_t == 3.25
    assert got.homography._last_H is got.homography._previous_H[0]  # one array, as it was
    assert got.homography._last_H.dtype == np.float32 and got.homography._last_H.flags.writeable
    assert got.config == est.config and got.homography.config == est.homography.config
    assert got.homography._matcher is not None  # rebuilt, not saved


def test_a_state_file_is_data_only_classes_on_the_allow_list_come_back(tmp_path):
    doc, arrays = encode_state({"x": 1})
    assert decode_state(doc, arrays) == {"x": 1}
    with pytest.raises(StateFormatError, match="not restorable"):
        decode_state({"__object__": "Popen", "state": {"args": ["true"]}}, {})
    with pytest.raises(StateFormatError, match="refused"):  # a configuration goes through its own checks
        decode_state({"__object__": "HomographyConfig", "state": {"no_such_field": 1}}, {})
    with pytest.raises(StateFormatError, match="does not hold"):
        decode_state({"__array__": "a9"}, {})
    with pytest.raises(TypeError, match="object array"):
        encode_state(np.array(["a", None], dtype=object))
    with pytest.raises(TypeError, match="cannot be saved"):
        encode_state(object())
    # an array that needs pickle to load is refused, naming the file
    path = tmp_path / STATE_FILE
    np.savez(path, __meta__=np.frombuffer(b'{"format": 1, "state": null}', np.uint8),
             a0=np.array([{"x": 1}], dtype=object))
    with pytest.raises(StateFormatError, match=str(path)):
        load_replay_state(path)

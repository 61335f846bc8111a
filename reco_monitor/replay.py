"""Replay MCAP logs through the model: per-frame near/far offsets and detections, tracked over time.

One log -> per-frame results (:func:`replay_frames`). The stages (:mod:`reco_monitor.pipeline`): a reader
thread decodes and batches the frames, a model thread runs the network, and the caller's thread, one batch
behind, runs NMS and the estimator and hands each result to ``on_frame`` (the drift trackers, Rerun).
Nothing is held per frame except the output rows.

Estimators (``ReplayOptions.estimator``); whichever runs, the drift tracker consumes its near/far offsets
unchanged, and RECO always runs (its detections are an output, and they mask moving objects):

* ``"reco"``: the learned model's near and far offsets from the calibration (the fastest: no image work
  beyond the model's; but the bundled model reads part of a pitch change as height and the reverse).
* ``"homography"``: per camera a :class:`~reco_monitor.estimators.HomographyEstimator` whose reference is the
  camera's first usable frame (network-size image and intrinsics; moving objects masked by RECO's detections
  projected to 2D boxes), set again after a calibration change. Every frame's near = far = its offset from
  that reference frame, NaN when its status is not "ok" (the estimates column ``estimator_status``;
  ``status`` stays "ok" for the frame accounting).
* ``"fused"`` (default): per axis and region, RECO and the homography, each relative to its level over the
  reference window, weighed by their measured uncertainties (:class:`~reco_monitor.estimators.FusedEstimator`,
  tuned by ``ReplayOptions.fusion``).

The reference window is the tracker's (``replay_frames(reference_s=...)``, which ``monitor_log`` resolves once
per run; without one, :func:`reco_monitor.tracking.reference_seconds` of the log's duration). A resumed run
starts from the state its interrupted run saved with its partial results (:mod:`reco_monitor.replay_state`:
the estimators, and the colours of the absolute check's window): the frames that state covers are neither
decoded, nor inferred, nor stepped through an estimator again; only the trackers see them, from their saved
rows. Frames saved after the state (an interruption between two saves) are decoded and stepped through the
estimator again with the network's saved outputs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import pandas as pd
import torch

from reco.geometry import offset_to_display
from reco.model.card import ImageAppearance, card_path, load_card
from reco.model.checkpoint import default_checkpoint_path, load_model
from reco.model.reco import RECO
from reco_monitor.estimators import FusedEstimator, FusionConfig, HomographyConfig
from reco_monitor.frame_results import FrameResult, FrameResultStore, joined
from reco_monitor.heap import release_free_heap
from reco_monitor.logs.reader import LogFrame, LogReader
from reco_monitor.pipeline import (PRECOMPUTED, SAMPLED_OUT, PipelineConfig, frame_batches, in_background,
                                   inferred_batches, setting)
from reco_monitor.replay_state import ReplayState, state_fingerprint
from reco_monitor.tables import DISPLAY_NAMES, detections_table, estimates_table
from reco_monitor.tracking import reference_seconds

__all__ = ["ReplayOptions", "FrameResult", "CameraRun", "LogRun", "replay_frames", "load_replay_model", "DISPLAY_NAMES",
           "ESTIMATORS"]

#: What ``ReplayOptions.estimator`` may be (see the module docstring).
ESTIMATORS: tuple[str, ...] = ("reco", "homography", "fused")


@dataclass
class ReplayOptions:
    camera: str | None = None
    topic: str | None = None
    start_s: float | None = None
    end_s: float | None = None
    batch_size: int = 8
    prefetch_batches: int = 4
    threads: int | None = None  # torch threads while the replay runs (None: as set, by load_replay_model)
    variant: str | None = None
    estimator: str = "fused"  # "reco" | "homography" | "fused" (see the module docstring)
    homography: HomographyConfig | None = None  # None: HomographyConfig() defaults
    fusion: FusionConfig | None = None  # "homography" / "fused": masks and weights (None: FusionConfig() defaults)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)  # threads and priorities
    #: Where the network runs (reco.device: "auto" is CUDA when available, else the CPU); given to
    #: load_replay_model. The batches move to the model's device; NMS and the estimators stay on CPU NumPy.
    device: str = "auto"
    #: Frames per second per camera the model and the estimators see (None: every frame). The others are not
    #: decoded (video: decoded and dropped) and count as ``frames_sampled_out``; the tracker's windows and
    #: hold times are in seconds, so persistent verdicts keep their meaning, transients are not assessed.
    sample_hz: float | None = None

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")
        if self.sample_hz is not None and not (self.sample_hz > 0 and np.isfinite(self.sample_hz)):
            raise ValueError(f"sample rate must be a positive number of Hz, got {self.sample_hz!r}")


@dataclass
class CameraRun:
    name: str
    K: np.ndarray | None = None
    T_nominal: np.ndarray | None = None
    image_size: tuple[int, int] | None = None
    frames_total: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    calibration_changes: list[float] = field(default_factory=list)
    sampled_out: int = 0  # left out by a sampled replay (ReplayOptions.sample_hz): neither processed nor skipped
    #: (t_s, mean R, G, B) of the processed frames in the first ``appearance_window_s`` of each calibration (the
    #: absolute check's window): what the images looked like where the model's offsets are judged.
    appearance: list[tuple[float, float, float, float]] = field(default_factory=list)
    appearance_window_s: float = 0.0
    segment_start_s: float | None = None  # the first processed frame under the current calibration

    @property
    def frames_processed(self) -> int:
        return self.frames_total - sum(self.skipped.values()) - self.sampled_out

    def note_calibration(self, frame: LogFrame) -> None:
        """Record the calibration of a processed frame, and when it differs from the previous one."""
        if self.T_nominal is not None and not np.allclose(self.T_nominal, frame.T_nominal, atol=1e-9):
            self.calibration_changes.append(frame.t_s)
            self.segment_start_s = frame.t_s
        if self.segment_start_s is None:
            self.segment_start_s = frame.t_s
        self.K, self.T_nominal, self.image_size = frame.K.copy(), frame.T_nominal.copy(), frame.image_size

    def note_appearance(self, t_s: float, image: np.ndarray, stride: int = 4) -> None:
        """Record the mean colour of a processed frame's (H, W, 3) RGB image (every ``stride``-th pixel) when it
        lies in its calibration's first ``appearance_window_s``."""
        if self.segment_start_s is not None and t_s < self.segment_start_s + self.appearance_window_s:
            r, g, b = ImageAppearance.mean_rgb(image, stride)
            self.appearance.append((float(t_s), float(r), float(g), float(b)))


@dataclass
class LogRun:
    path: Path
    cameras: dict[str, CameraRun]
    rows: FrameResultStore | list[FrameResult]
    warnings: list[str]
    duration_s: float
    has_ground_truth: bool
    seconds: float
    model_fps: float
    estimator: str = "reco"
    estimator_seconds: float = 0.0  # time spent in the classical estimator and the fusion (0 for "reco")
    sample_hz: float | None = None  # ReplayOptions.sample_hz of the run (None: every frame)
    start_ns: int | None = None  # the log's first and last message log time (ns since the epoch), whole log
    end_ns: int | None = None

    def _blocks(self) -> Iterator:
        """The rows as column blocks, one at a time (a spilled store reads each from its file)."""
        store = self.rows if isinstance(self.rows, FrameResultStore) else FrameResultStore(self.rows)
        return store.blocks()

    def latest_t_s(self) -> float:
        """The latest frame time among the rows (0 without any), from the blocks' time columns."""
        return max((float(b.scalars["t_s"].max()) for b in self._blocks()), default=0.0)

    def model_offsets(self, camera: str, start_s: float, end_s: float) -> tuple[np.ndarray, np.ndarray]:
        """RECO's own near and far offsets, (N, 6) deg / m each, of ``camera``'s frames with
        ``start_s <= t_s < end_s`` that carry them (the model's columns beside a classical estimator's, the
        estimates themselves for "reco"), read from the blocks' columns in one pass."""
        near_name, far_name = ("near", "far") if self.estimator == "reco" else ("model_near", "model_far")
        near, far = [], []
        for b in self._blocks():
            t = b.scalars["t_s"]
            keep = (b.scalars["camera"] == camera) & (t >= start_s) & (t < end_s) & b.has(near_name) & b.has(far_name)
            if keep.any():
                near.append(b.matrix(near_name, 6)[keep])
                far.append(b.matrix(far_name, 6)[keep])
        return joined(near, np.zeros((0, 6))), joined(far, np.zeros((0, 6)))

    def estimates_frame(self, regions: int) -> pd.DataFrame:
        """The estimates table: one row per camera frame (:func:`reco_monitor.tables.estimates_table`)."""
        return estimates_table(self._blocks(), regions, self.estimator != "reco", self.has_ground_truth)

    def detections_frame(self) -> pd.DataFrame:
        """Every detection (:func:`reco_monitor.tables.detections_table`)."""
        return detections_table(self._blocks())


def replay_frames(
    reader: LogReader,
    model: RECO,
    options: ReplayOptions,
    on_frame: Callable[[FrameResult, LogFrame], None] | None = None,
    on_progress: Callable[[int, int | None], None] | None = None,
    precomputed: dict[tuple[str, int], FrameResult] | None = None,
    rows: list[FrameResult] | None = None,
    reference_s: float | None = None,
    baseline=None,
    state: ReplayState | None = None,
) -> LogRun:
    """Run the model over every frame of an open log, in log-time order.

    ``on_frame`` sees each result with its log frame as soon as it is made (trackers, Rerun); every frame of
    the log yields exactly one result, ``status`` "ok" or the reason it was skipped. ``precomputed`` results
    (camera, frame index) of an interrupted run are used as they are, without decoding or inference.
    ``rows`` (appended to as the run goes) lets a caller save partial results if the run is interrupted.
    ``reference_s``: the tracker's reference window, over which the fused estimator measures RECO's reference
    level and noise (None: :func:`reco_monitor.tracking.reference_seconds` of the log's duration).
    ``baseline``: camera -> :class:`reco_monitor.baseline.BaselineMatch` (:func:`~reco_monitor.baseline.match_baseline`);
    a camera whose match applies to its calibration is measured against its baseline (the estimators' levels
    fixed at the baseline's; see :class:`~reco_monitor.estimators.FusedEstimator`), the others as usual.
    ``state``: the estimators and the cameras' appearance (:class:`~reco_monitor.replay_state.ReplayState`),
    kept up to date here; it is consistent whenever ``on_progress`` is called (a caller saves it then). A
    resumed run passes the one its interrupted run saved: the ``precomputed`` frames it covers are taken as
    they are, and the estimators go on from it.
    """
    precomputed = precomputed or {}
    classical = options.estimator != "reco"
    appearance_window_s = reference_seconds(reader.duration_s, reference_s)  # the absolute check's window
    reference_s = appearance_window_s if classical else 0.0
    fingerprint = state_fingerprint(options, reference_s, [c.name for c in reader.cameras])
    if state is None:
        state = ReplayState(fingerprint)
    covered = {key: r for key, r in precomputed.items() if state.covers(*key)}
    if state.fingerprint != fingerprint or len(covered) != state.rows:
        # a fresh state, one saved under other settings, or one whose frames are not all saved: not used
        state.reset(fingerprint)
        covered = {}
    # the frames after the saved state: the estimators must see them again
    later, reuse = _network_outputs_to_reuse({k: r for k, r in precomputed.items() if k not in covered}, classical)
    precomputed = {**covered, **later}
    states: dict[str, FusedEstimator] = state.estimators
    pipe = options.pipeline
    if options.sample_hz is not None:  # the reader's priority in a sampled replay (PipelineConfig)
        pipe = dataclasses.replace(pipe, decode_thread_nice=pipe.sampled_decode_thread_nice)
    estimator_seconds = 0.0
    cameras: dict[str, CameraRun] = {}

    def camera_run(name: str) -> CameraRun:
        """A new camera's run; its colours are the state's list (the saved frames' colours on a resumed run,
        which does not decode those frames again)."""
        cam = cameras[name] = CameraRun(name, appearance_window_s=appearance_window_s)
        cam.appearance = state.appearance.setdefault(name, cam.appearance)
        return cam

    for c in reader.cameras:
        camera_run(c.name)
    expected = sum((c.image_count or 0) for c in reader.cameras) or None
    target = tuple(model.cfg.image_size)
    variant = options.variant or model.cfg.variant
    rows = FrameResultStore() if rows is None else rows
    done = 0
    worked = trimmed = 0  # frames not sampled out; the count at the last heap trim
    model_seconds = 0.0
    model_frames = 0
    start = time.perf_counter()
    skip = frozenset(precomputed)
    batches = frame_batches(reader.iter_frames(), target, options.batch_size, options.prefetch_batches, skip, pipe,
                            options.sample_hz, frozenset(reuse))
    # Three stages overlap: decoding (its own thread), the network (its own thread: torch releases the GIL,
    # so it runs beside the per-frame work) and, here, NMS, the estimator, the trackers and Rerun
    # (``on_frame``). One batch waits between the last two.
    inferred = inferred_batches(batches, model, variant)
    if pipe.overlap_model:
        inferred = in_background(inferred, 1, "reco-monitor-model")
    switch_interval = pipe.gil_switch_interval_s if pipe.overlap_model else None
    with (setting(torch.get_num_threads, torch.set_num_threads, options.threads), contextlib.closing(inferred),
          setting(sys.getswitchinterval, sys.setswitchinterval, switch_interval),
          setting(cv2.getNumThreads, cv2.setNumThreads, pipe.opencv_threads)):
        for item in inferred:
            batch, ready = item.batch, item.ready
            outputs = {}
            if ready:
                t0 = time.perf_counter()
                detections = model.select_detections(item.candidates)
                model_seconds += item.seconds + time.perf_counter() - t0
                model_frames += len(ready)
                for j, p in enumerate(ready):
                    # copies: views would keep each batch's whole offset and boundary arrays alive with the rows
                    outputs[id(p)] = (item.offsets[j].copy(), item.boundaries[j].copy(), detections[j])
            for p in batch:
                if p.reused:  # the network's outputs of an interrupted run, which saved them
                    earlier = reuse[(p.frame.camera, p.frame.index)]
                    near, far = (earlier.model_near, earlier.model_far) if classical else (earlier.near, earlier.far)
                    outputs[id(p)] = (np.stack([near, far]), earlier.boundaries_m, earlier.detections)
            for p in batch:
                f = p.frame
                cam = cameras.get(f.camera) or camera_run(f.camera)
                cam.frames_total += 1
                if p.status == SAMPLED_OUT:
                    cam.sampled_out += 1
                    result = FrameResult(f.camera, f.index, f.t_s, SAMPLED_OUT)
                elif p.status == PRECOMPUTED:
                    result = precomputed[(f.camera, f.index)]
                    if result.status != "ok":
                        cam.skipped[result.status] = cam.skipped.get(result.status, 0) + 1
                    else:
                        cam.note_calibration(f)
                elif p.status != "ok":
                    cam.skipped[p.status] = cam.skipped.get(p.status, 0) + 1
                    result = FrameResult(f.camera, f.index, f.t_s, p.status)
                else:
                    cam.note_calibration(f)
                    cam.note_appearance(f.t_s, p.image)
                    off, bnd, det = outputs[id(p)]
                    truth = None
                    if f.offset_true is not None:
                        truth = offset_to_display(torch.from_numpy(np.asarray(f.offset_true, np.float64))).numpy()
                    if classical:
                        t0 = time.perf_counter()
                        estimator = states.get(f.camera)
                        if estimator is None or not estimator.matches(f.K, f.T_nominal):
                            estimator = states[f.camera] = FusedEstimator(
                                f.K, f.T_nominal, reference_s, options.homography, options.fusion,
                                homography_only=options.estimator == "homography",
                                **_stored_reference(baseline, f))
                        near, far, est_status = estimator.step(f.t_s, p.image, p.K, f.T_nominal, off[0], off[-1],
                                                               det)
                        estimator_seconds += time.perf_counter() - t0
                        result = FrameResult(f.camera, f.index, f.t_s, "ok", near, far, bnd, det, truth, est_status,
                                             off[0], off[-1])
                    else:
                        result = FrameResult(f.camera, f.index, f.t_s, "ok", off[0], off[-1], bnd, det, truth)
                rows.append(result)
                state.covered[f.camera] = max(f.index, state.covered.get(f.camera, f.index))
                state.rows = len(rows)
                if on_frame is not None:
                    on_frame(result, f)
                done += 1
                worked += p.status != SAMPLED_OUT  # a frame left out allocates next to nothing
                if pipe.heap_trim_every_frames and worked % pipe.heap_trim_every_frames == 0 and worked != trimmed:
                    trimmed = worked
                    release_free_heap()
            if on_progress is not None:
                on_progress(done, expected)
    return LogRun(Path(reader.path), cameras, rows, list(reader.warnings), reader.duration_s,
                  reader.has_ground_truth, time.perf_counter() - start,
                  model_frames / model_seconds if model_seconds else float("nan"), options.estimator,
                  estimator_seconds, options.sample_hz, reader.start_ns, reader.end_ns)


def _network_outputs_to_reuse(precomputed: dict, classical: bool) -> tuple[dict, dict]:
    """An interrupted run's results beyond its saved state, split for a resumed run: (frames to take as they
    are, frames whose network outputs are reused). The frames the state did not see ("ok") are decoded and
    stepped through the estimator and the appearance record again, with RECO's saved offsets and detections
    instead of the network; frames skipped for a reason of their own are taken as they are. With an image
    estimator (``classical``), partial results of a version that did not save RECO's own offsets are
    recomputed whole."""
    skipped = {key: r for key, r in precomputed.items() if r.status != "ok"}
    seen = {key: r for key, r in precomputed.items() if r.status == "ok"}
    if classical and any(r.model_near is None or r.model_far is None for r in seen.values()):
        return {}, {}
    return skipped, seen


def _stored_reference(baseline, frame: LogFrame) -> dict:
    """FusedEstimator's baseline levels for ``frame``'s camera and calibration (none without a baseline match
    that applies: :func:`reco_monitor.baseline.match_baseline`)."""
    match = None if baseline is None else baseline.get(frame.camera)
    cb = None if match is None else match.applies(frame.K, frame.T_nominal, frame.image_size)
    if cb is None:
        return {}
    return {"hom_level": match.hom_level, "reco_level": cb.model_level_array()}


def load_replay_model(checkpoint: Path | None = None, variant: str | None = None,
                      threads: int | None = None, precision: str = "auto", device: str = ReplayOptions.device) -> RECO:
    """The model for a replay (the bundled default when ``checkpoint`` is None), threads and precision set for
    inference ("auto": bfloat16 convolutions where the device runs them natively, see reco.model.precision),
    BatchNorm folded (:meth:`RECO.optimize_for_inference`), on ``device`` (:func:`reco.device.resolve_device`,
    which raises :class:`reco.device.DeviceError` for CUDA without a GPU), with its error card as
    ``model.card`` (the JSON beside the checkpoint, :mod:`reco.model.card`; None without one)."""
    from reco.device import resolve_device

    target = resolve_device(device)
    path = Path(checkpoint) if checkpoint is not None else default_checkpoint_path()
    model, cfg, _ = load_model(path, variant)
    torch.set_num_threads(threads or cfg.train.threads)
    if target.type != "cpu":
        model = model.to(target)
    model = model.set_precision(precision).optimize_for_inference()
    model.card = load_card(card_path(path))  # its measured absolute error (None: the absolute check is uncertain)
    return model

"""Replay MCAP logs through the model: per-frame near/far offsets and detections, tracked over time.

The pipeline per log: a reader thread decodes JPEG frames at the cheapest reduced scale that still covers
the network input (``cv2.IMREAD_REDUCED_COLOR_N``), resizes them to it, and fills a bounded queue; the main
thread runs the model on batches under ``torch.inference_mode``, feeds each camera's drift tracker, and
streams everything to an optional Rerun logger. Nothing is held per frame except the output rows.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import pandas as pd
import torch

from reco.data.training import resize_sample
from reco.geometry import AXES, AXIS_UNITS, offset_to_display
from reco.model.checkpoint import load_model
from reco.model.reco import RECO
from reco_monitor.logs.reader import LogError, LogFrame, LogReader
from reco_monitor.validation import calibration_problem

__all__ = ["ReplayOptions", "FrameResult", "CameraRun", "LogRun", "replay_frames", "load_replay_model", "DISPLAY_NAMES",
           "frame_batches"]

#: Offset component names as users read them (degrees / metres), in storage order.
DISPLAY_NAMES: tuple[str, ...] = tuple(f"{a}_{AXIS_UNITS[a]}" for a in AXES)

_REDUCTIONS = (8, 4, 2, 1)


@dataclass
class ReplayOptions:
    checkpoint: Path | None = None  # None: the bundled default model
    camera: str | None = None
    topic: str | None = None
    start_s: float | None = None
    end_s: float | None = None
    batch_size: int = 8
    prefetch_batches: int = 4
    threads: int | None = None  # torch threads (None: the checkpoint's training setting)
    maps_every: int = 10  # log displacement maps to Rerun every N frames per camera
    variant: str | None = None


@dataclass
class FrameResult:
    """One camera frame's row of estimates.parquet."""

    camera: str
    frame: int
    t_s: float
    status: str
    near: np.ndarray | None = None  # (6,) degrees / metres
    far: np.ndarray | None = None
    boundaries_m: np.ndarray | None = None
    detections: dict | None = None
    truth: np.ndarray | None = None  # (6,) degrees / metres


@dataclass
class CameraRun:
    name: str
    K: np.ndarray | None = None
    T_nominal: np.ndarray | None = None
    image_size: tuple[int, int] | None = None
    frames_total: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    calibration_changes: list[float] = field(default_factory=list)

    @property
    def frames_processed(self) -> int:
        return self.frames_total - sum(self.skipped.values())


@dataclass
class LogRun:
    path: Path
    cameras: dict[str, CameraRun]
    rows: list[FrameResult]
    warnings: list[str]
    duration_s: float
    has_ground_truth: bool
    seconds: float
    model_fps: float

    def estimates_frame(self, regions: int) -> pd.DataFrame:
        """The estimates table: one row per camera frame (see the README for the columns)."""
        nan6 = np.full(6, np.nan)
        records = []
        for r in self.rows:
            rec = {"camera": r.camera, "frame": r.frame, "t_s": r.t_s, "status": r.status}
            for prefix, values in (("near", r.near), ("far", r.far)):
                vals = nan6 if values is None else values
                rec.update({f"{prefix}_{n}": float(v) for n, v in zip(DISPLAY_NAMES, vals)})
            b = r.boundaries_m if r.boundaries_m is not None else np.full(max(regions - 1, 0), np.nan)
            if regions == 2:
                rec["boundary_m"] = float(b[0]) if len(b) else float("nan")
            else:
                rec.update({f"boundary_{i + 1}_m": float(v) for i, v in enumerate(b)})
            rec["detections"] = 0 if r.detections is None else int(len(r.detections["scores"]))
            if self.has_ground_truth:
                vals = nan6 if r.truth is None else r.truth
                rec.update({f"true_{n}": float(v) for n, v in zip(DISPLAY_NAMES, vals)})
            records.append(rec)
        return pd.DataFrame.from_records(records)

    def detections_frame(self) -> pd.DataFrame:
        """Every detection: camera, frame, t_s, class, score and the box (ego frame, metres / radians)."""
        rows = []
        for r in self.rows:
            if not r.detections:
                continue
            for box, score, cls in zip(r.detections["boxes_3d"], r.detections["scores"], r.detections["classes"]):
                rows.append({"camera": r.camera, "frame": r.frame, "t_s": r.t_s, "class": str(cls),
                             "score": float(score), **dict(zip(("x_m", "y_m", "z_m", "w_m", "h_m", "l_m", "yaw_rad"),
                                                              map(float, box)))})
        columns = ["camera", "frame", "t_s", "class", "score", "x_m", "y_m", "z_m", "w_m", "h_m", "l_m", "yaw_rad"]
        return pd.DataFrame.from_records(rows, columns=columns)


@dataclass
class _Prepared:
    frame: LogFrame
    image: np.ndarray | None  # (H, W, 3) uint8 at the network size, None when skipped
    K: np.ndarray | None
    status: str


def _reduction_for(frame: LogFrame, target: tuple[int, int]) -> int:
    """The largest JPEG reduction that still decodes at least the network size."""
    if frame.format != "jpeg" or frame.image_size is None:
        return 1
    width, height = frame.image_size
    for r in _REDUCTIONS:
        if math.ceil(width / r) >= target[0] and math.ceil(height / r) >= target[1]:
            return r
    return 1


_PRECOMPUTED = "precomputed"


def _prepare(frame: LogFrame, target: tuple[int, int], skip: frozenset = frozenset()) -> _Prepared:
    if (frame.camera, frame.index) in skip:  # a resumed run already has this frame's result
        return _Prepared(frame, None, None, _PRECOMPUTED)
    if not frame.usable:
        return _Prepared(frame, None, None, frame.status)
    problem = calibration_problem(frame.K, frame.T_nominal, frame.image_size)
    if problem is not None:
        return _Prepared(frame, None, None, problem)
    try:
        sample = frame.decode(_reduction_for(frame, target))
    except LogError:
        return _Prepared(frame, None, None, "undecodable_image")
    resized = resize_sample(sample, target)
    return _Prepared(frame, resized.image, resized.K, "ok")


def frame_batches(frames: Iterator[LogFrame], target: tuple[int, int], batch_size: int,
                  prefetch: int, skip: frozenset = frozenset()) -> Iterator[list[_Prepared]]:
    """Decode in a background thread (OpenCV releases the GIL) into a bounded queue of batches."""
    q: queue.Queue = queue.Queue(maxsize=max(1, prefetch))
    stop = threading.Event()
    done = object()

    def produce() -> None:
        try:
            batch: list[_Prepared] = []
            last_t: dict[str, float] = {}
            for frame in frames:
                if stop.is_set():
                    return
                if frame.camera in last_t and frame.t_s <= last_t[frame.camera]:
                    # a duplicated or out-of-order timestamp: time must increase per camera for the tracker
                    batch.append(_Prepared(frame, None, None, "duplicate_or_out_of_order_timestamp"))
                else:
                    last_t[frame.camera] = frame.t_s
                    batch.append(_prepare(frame, target, skip))
                if len(batch) >= batch_size:
                    q.put(batch)
                    batch = []
            if batch:
                q.put(batch)
            q.put(done)
        except BaseException as exc:  # handed to the consumer, raised there
            q.put(exc)

    worker = threading.Thread(target=produce, name="reco-monitor-decode", daemon=True)
    worker.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        while worker.is_alive():  # drain so the producer can finish
            try:
                q.get_nowait()
            except queue.Empty:
                worker.join(timeout=0.05)


def replay_frames(
    reader: LogReader,
    model: RECO,
    options: ReplayOptions,
    on_frame: Callable[[FrameResult, LogFrame], None] | None = None,
    on_progress: Callable[[int, int | None], None] | None = None,
    precomputed: dict[tuple[str, int], FrameResult] | None = None,
    rows: list[FrameResult] | None = None,
) -> LogRun:
    """Run the model over every frame of an open log, in log-time order.

    ``on_frame`` sees each result with its log frame as soon as it is made (trackers, Rerun); every frame of
    the log yields exactly one result, ``status`` "ok" or the reason it was skipped. ``precomputed`` results
    (camera, frame index) of an interrupted run are used as they are, without decoding or inference.
    ``rows`` (appended to as the run goes) lets a caller save partial results if the run is interrupted.
    """
    precomputed = precomputed or {}
    cameras = {c.name: CameraRun(c.name) for c in reader.cameras}
    expected = sum((c.image_count or 0) for c in reader.cameras) or None
    target = tuple(model.cfg.image_size)
    variant = options.variant or model.cfg.variant
    rows = [] if rows is None else rows
    done = 0
    model_seconds = 0.0
    model_frames = 0
    start = time.perf_counter()
    skip = frozenset(precomputed)
    for batch in frame_batches(reader.iter_frames(), target, options.batch_size, options.prefetch_batches, skip):
        ready = [p for p in batch if p.status == "ok"]
        outputs = {}
        if ready:
            images = torch.from_numpy(np.stack([p.image for p in ready]))
            K = torch.from_numpy(np.stack([p.K for p in ready])).float()
            T = torch.from_numpy(np.stack([p.frame.T_nominal for p in ready])).float()
            t0 = time.perf_counter()
            with torch.inference_mode():
                out = model(model.preprocess(images), K, T, variant)
                detections = model.decode(out)
            model_seconds += time.perf_counter() - t0
            model_frames += len(ready)
            offsets = offset_to_display(out.offsets.double()).numpy()
            boundaries = out.boundaries.double().numpy()
            for j, p in enumerate(ready):
                outputs[id(p)] = (offsets[j], boundaries[j], detections[j])
        for p in batch:
            f = p.frame
            cam = cameras.setdefault(f.camera, CameraRun(f.camera))
            cam.frames_total += 1
            if p.status == _PRECOMPUTED:
                result = precomputed[(f.camera, f.index)]
                if result.status != "ok":
                    cam.skipped[result.status] = cam.skipped.get(result.status, 0) + 1
                else:
                    if cam.T_nominal is not None and not np.allclose(cam.T_nominal, f.T_nominal, atol=1e-9):
                        cam.calibration_changes.append(f.t_s)
                    cam.K, cam.T_nominal, cam.image_size = f.K.copy(), f.T_nominal.copy(), f.image_size
            elif p.status != "ok":
                cam.skipped[p.status] = cam.skipped.get(p.status, 0) + 1
                result = FrameResult(f.camera, f.index, f.t_s, p.status)
            else:
                if cam.T_nominal is not None and not np.allclose(cam.T_nominal, f.T_nominal, atol=1e-9):
                    cam.calibration_changes.append(f.t_s)
                cam.K, cam.T_nominal, cam.image_size = f.K.copy(), f.T_nominal.copy(), f.image_size
                off, bnd, det = outputs[id(p)]
                truth = None
                if f.offset_true is not None:
                    truth = offset_to_display(torch.from_numpy(np.asarray(f.offset_true, np.float64))).numpy()
                result = FrameResult(f.camera, f.index, f.t_s, "ok", off[0], off[-1], bnd, det, truth)
            rows.append(result)
            if on_frame is not None:
                on_frame(result, f)
            done += 1
        if on_progress is not None:
            on_progress(done, expected)
    return LogRun(Path(reader.path), cameras, rows, list(reader.warnings), reader.duration_s,
                  reader.has_ground_truth, time.perf_counter() - start,
                  model_frames / model_seconds if model_seconds else float("nan"))


def load_replay_model(checkpoint: Path | None = None, variant: str | None = None,
                      threads: int | None = None) -> RECO:
    """The model for a replay (the bundled default when ``checkpoint`` is None), threads set for inference."""
    model, cfg, _ = load_model(checkpoint, variant)
    torch.set_num_threads(threads or cfg.train.threads)
    return model.eval()

"""Replay MCAP logs through the model: per-frame near/far offsets and detections, tracked over time.

The pipeline per log: a reader thread (at a low scheduling priority, so that it fills the model's idle
gaps rather than stalling its parallel regions) decodes JPEG frames at the cheapest reduced scale that still
covers the network input (``cv2.IMREAD_REDUCED_COLOR_N``), resizes them to it, and fills a bounded queue; a
model thread runs the network on batches under ``torch.inference_mode`` (up to the tensor half of decoding the
detections); the caller's thread, one batch behind, runs NMS and the estimator, feeds each camera's drift
tracker, and streams everything to an optional Rerun logger (:data:`OVERLAP_MODEL`). Nothing is held per
frame except the output rows.

Estimators (``ReplayOptions.estimator``); whichever runs, the drift tracker consumes its near/far offsets
unchanged, and RECO always runs (its detections are an output, and they mask moving objects):

* ``"reco"``: the learned model's near and far offsets from the calibration (the fastest: no image work
  beyond the model's; but the bundled model reads part of a pitch change as height and the reverse).
* ``"homography"``: per camera a :class:`~reco_monitor.estimators.HomographyEstimator` whose reference is the
  camera's first usable frame (network-size image and intrinsics; moving objects masked by RECO's detections
  projected to 2D boxes, at most :data:`MAX_MASK_FRACTION` of the image, strongest first), set again after a
  calibration change. Every frame's near = far = its offset from that reference frame, NaN when its status is
  not "ok" (the estimates column ``estimator_status``; ``status`` stays "ok" for the frame accounting).
* ``"fused"`` (default): per axis and region, inverse-variance fusion (:func:`~reco_monitor.estimators.fuse`) of
  RECO made relative (minus its level: the median over the reference window, the running median before the
  window has passed) and the homography made relative the same way. The homography's 1-sigma is its
  reported one times the per-axis :data:`HOMOGRAPHY_SIGMA_SCALE` (measured on synthetic frames at the
  network size). RECO's 1-sigma is measured from its disagreement with the homography: ``r`` = 1.4826
  median ``|RECO - homography|`` (a robust RMS about zero, both relative) over the last
  :data:`DISAGREEMENT_FRAMES` frames that both estimated, or over the last :data:`DISAGREEMENT_FAST_FRAMES`
  of them if larger, and RECO's sigma = max(sqrt(r^2 - sigma_h^2), r / 2, RECO's frame-to-frame noise over
  the reference window); its spread over the reference window stands in until :data:`MIN_NOISE_SAMPLES`
  such frames are in. Disagreement beyond the homography's calibrated sigma is thus put on RECO: RECO's
  errors are mostly slow (scene and traffic dependent) and it may under-report a change, which its noise
  in a calm reference window cannot show, while true camera vibration, which both see, inflates any noise
  measured on one series alone. Disagreements older than :data:`DISAGREEMENT_MAX_AGE_S` are forgotten.
  Where the homography fails (NaN) on an axis it has measured within the last :data:`DISAGREEMENT_MAX_AGE_S`
  (or the calibration is younger than that), the frame is NaN on that axis, as in the homography's own
  series: RECO's errors are correlated with real changes (on the bundled sites it reads part of a height
  change as pitch), which its agreement in calm frames cannot reveal, and a tracker fed the better
  estimator's sparse frames does better than one fed gaps filled with a worse one (measured: a false pitch
  drift on the bundled drift-z log, a yaw drift lost in the dark). RECO alone carries the axes the
  homography has not measured for that long (unobservable translations, a scene that lost its texture).
  Where the homography measures, RECO joins the average only on the channels where its measured sigma is at
  most the homography's (there it lowers the noise); elsewhere the homography's value stands alone (RECO at
  a third of the weight, reading a height step as 0.2 deg of pitch, lifted a homography at 0.1 deg over the
  tolerance on the compare height-step scenario).

The reference window is the tracker's (``ReplayOptions.reference_s``; ``monitor_log`` passes its own, and
without one it is ``min(60 s, a quarter of the log)``). A resumed run with a classical estimator recomputes
every frame: its offsets are relative to the first frame, which a resumed run has not decoded.
"""

from __future__ import annotations

import contextlib
import math
import os
import queue
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import pandas as pd
import torch

from reco.boxes import box_corners
from reco.data.training import resize_sample
from reco.geometry import AXES, AXIS_UNITS, offset_to_display
from reco.model.checkpoint import load_model
from reco.model.reco import RECO
from reco_monitor.estimators import HomographyConfig, HomographyEstimator, fuse
from reco_monitor.frame_results import FrameResult, FrameResultStore, joined
from reco_monitor.heap import release_free_heap
from reco_monitor.logs.reader import LogError, LogFrame, LogReader
from reco_monitor.tracking import nanmedian_columns
from reco_monitor.validation import calibration_problem

__all__ = ["ReplayOptions", "FrameResult", "CameraRun", "LogRun", "replay_frames", "load_replay_model", "DISPLAY_NAMES",
           "frame_batches", "ESTIMATORS", "HOMOGRAPHY_SIGMA_SCALE", "MAX_MASK_FRACTION", "MIN_NOISE_SAMPLES",
           "DISAGREEMENT_FRAMES", "DISAGREEMENT_FAST_FRAMES", "DISAGREEMENT_MAX_AGE_S",
           "detection_boxes_2d"]

#: Offset component names as users read them (degrees / metres), in storage order.
DISPLAY_NAMES: tuple[str, ...] = tuple(f"{a}_{AXIS_UNITS[a]}" for a in AXES)

_REDUCTIONS = (8, 4, 2, 1)
#: A reduced JPEG decode may be this much smaller than the network input (the resize then stretches it a
#: little): 1920x1080 decodes at 1/4 to 480x270 for a 480x272 input, 1.7x faster than at 1/2 and resized.
REDUCED_DECODE_SLACK = 0.02

#: What ``ReplayOptions.estimator`` may be (see the module docstring).
ESTIMATORS: tuple[str, ...] = ("reco", "homography", "fused")
#: Per axis (roll, pitch, yaw, tx, ty, tz), the factor that turns the homography's reported 1-sigma into its
#: measured error in the fusion. At the network size (480x272) the reported sigma is its configured floor
#: (0.02 deg, 0.05 m) on almost every frame; the robust error spread measured on intersection-a/b, highway-c
#: and junction-d (30 frames each, random offsets up to ~0.3 deg / 0.1 m) was at most 0.06, 0.05, 0.007 deg and
#: 0.008, 0.007, 0.024 m: overconfident on roll and pitch, pessimistic on yaw and the translations.
HOMOGRAPHY_SIGMA_SCALE: tuple[float, ...] = (3.0, 2.5, 0.5, 0.2, 0.2, 0.5)
#: RECO's 1-sigma in the fusion comes from its disagreement with the homography over the last this many frames
#: that both estimated (see the module docstring).
DISAGREEMENT_FRAMES = 100
#: ... or over the last this many, whichever is larger: a sudden disagreement (a change one of them does not
#: follow) moves the weight within a few frames.
DISAGREEMENT_FAST_FRAMES = 10
#: ... and never from frames older than this (seconds): a homography that stopped working long ago says
#: nothing about RECO now.
DISAGREEMENT_MAX_AGE_S = 30.0
#: Moving-object masks from the detections (padded as the homography pads them) cover at most this fraction
#: of the image, strongest boxes first: a detector that sees objects everywhere (an untrained or confused
#: model) must not blind the homography, and in dense traffic unmasked vehicles are only RANSAC outliers.
MAX_MASK_FRACTION = 0.3
#: Reference-window frames needed before a measured 1-sigma is used in the fusion.
MIN_NOISE_SAMPLES = 10


@dataclass
class ReplayOptions:
    checkpoint: Path | None = None  # None: the bundled default model
    camera: str | None = None
    topic: str | None = None
    start_s: float | None = None
    end_s: float | None = None
    batch_size: int = 8
    prefetch_batches: int = 4
    threads: int | None = None  # torch threads while the replay runs (None: as set, by load_replay_model)
    maps_every: int = 10  # log displacement maps to Rerun every N frames per camera
    variant: str | None = None
    estimator: str = "fused"  # "reco" | "homography" | "fused" (see the module docstring)
    reference_s: float | None = None  # fused: RECO's reference window (None: min(60 s, a quarter of the log))
    homography: HomographyConfig | None = None  # None: HomographyConfig() defaults

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {', '.join(ESTIMATORS)}, got {self.estimator!r}")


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

    def note_calibration(self, frame: LogFrame) -> None:
        """Record the calibration of a processed frame, and when it differs from the previous one."""
        if self.T_nominal is not None and not np.allclose(self.T_nominal, frame.T_nominal, atol=1e-9):
            self.calibration_changes.append(frame.t_s)
        self.K, self.T_nominal, self.image_size = frame.K.copy(), frame.T_nominal.copy(), frame.image_size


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

    def _blocks(self) -> Iterator:
        """The rows as column blocks, one at a time (a spilled store reads each from its file)."""
        store = self.rows if isinstance(self.rows, FrameResultStore) else FrameResultStore(self.rows)
        return store.blocks()

    def latest_t_s(self) -> float:
        """The latest frame time among the rows (0 without any), from the blocks' time columns."""
        return max((float(b.scalars["t_s"].max()) for b in self._blocks()), default=0.0)

    def estimates_frame(self, regions: int) -> pd.DataFrame:
        """The estimates table: one row per camera frame (see the README for the columns)."""
        blocks = list(self._blocks())

        def column(get) -> np.ndarray:
            return joined([get(b) for b in blocks], np.zeros(0))

        def offsets(prefix: str, field_name: str) -> dict:
            values = column(lambda b: b.matrix(field_name, 6)).reshape(-1, 6)
            return {f"{prefix}_{n}": values[:, i] for i, n in enumerate(DISPLAY_NAMES)}

        table = {name: column(lambda b, name=name: b.scalars[name]) for name in ("camera", "frame", "t_s", "status")}
        table["frame"] = table["frame"].astype(np.int64)
        table["t_s"] = table["t_s"].astype(np.float64)
        table.update(offsets("near", "near"))
        table.update(offsets("far", "far"))
        width = max(regions - 1, 0)
        bounds = column(lambda b: b.matrix("boundaries_m", max(width, 1))).reshape(-1, max(width, 1))
        if regions == 2:
            table["boundary_m"] = bounds[:, 0]
        else:
            table.update({f"boundary_{i + 1}_m": bounds[:, i] for i in range(width)})
        table["detections"] = column(lambda b: b.detection_counts()).astype(np.int64)
        if self.estimator != "reco":
            table["estimator_status"] = column(lambda b: b.scalars["estimator_status"])
            table.update(offsets("reco_near", "model_near"))
            table.update(offsets("reco_far", "model_far"))
        if self.has_ground_truth:
            table.update(offsets("true", "truth"))
        return pd.DataFrame(table)

    def detections_frame(self) -> pd.DataFrame:
        """Every detection: camera, frame, t_s, class, score and the box (ego frame, metres / radians)."""
        box_columns = ("x_m", "y_m", "z_m", "w_m", "h_m", "l_m", "yaw_rad")
        # Built column by column: a log of hours holds millions of detections, far too many for a dict each.
        blocks = list(self._blocks())
        arrays = [b.detection_arrays() for b in blocks]  # (counts, boxes, scores, classes) per block

        def repeated(name: str, empty: np.ndarray) -> np.ndarray:
            return joined([np.repeat(b.scalars[name], a[0]) for b, a in zip(blocks, arrays)], empty)

        boxes = joined([a[1] for a in arrays], np.zeros((0, 7)))
        table = {
            "camera": repeated("camera", np.zeros(0, dtype=object)),
            "frame": repeated("frame", np.zeros(0, np.int64)).astype(np.int64),
            "t_s": repeated("t_s", np.zeros(0)).astype(np.float64),
            "class": joined([a[3] for a in arrays], np.zeros(0, dtype=object)),
            "score": joined([a[2] for a in arrays], np.zeros(0)),
        }
        table.update({name: boxes[:, i] for i, name in enumerate(box_columns)})
        return pd.DataFrame(table)


@dataclass
class _Prepared:
    frame: LogFrame
    image: np.ndarray | None  # (H, W, 3) uint8 at the network size, None when skipped
    K: np.ndarray | None
    status: str


def _reduction_for(frame: LogFrame, target: tuple[int, int]) -> int:
    """The largest JPEG reduction that still decodes the network size, less :data:`REDUCED_DECODE_SLACK`."""
    if frame.format not in ("jpeg", "h264", "h265") or frame.image_size is None:  # video: scaled as converted
        return 1
    width, height = frame.image_size
    need_w, need_h = (math.floor(t * (1.0 - REDUCED_DECODE_SLACK)) for t in target)
    for r in _REDUCTIONS:
        if math.ceil(width / r) >= need_w and math.ceil(height / r) >= need_h:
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


#: Run the network in its own thread, beside the per-frame work of the previous batch (False: one after the
#: other, on the caller's thread). Where the network leaves a core free the two overlap (measured at one
#: torch thread on two cores: 34 ms per frame against 51 ms one after the other); where it takes every core
#: the replay is bound by its total CPU time either way.
OVERLAP_MODEL = True
#: Python's GIL switch interval while the stages overlap (seconds; None leaves it alone). At the default 5 ms
#: the network's thread waited for the GIL at every operator while the per-frame work ran Python (measured
#: at one torch thread: 39 ms per frame, 32 ms at 0.1 ms). Restored when the replay ends.
GIL_SWITCH_INTERVAL_S: float | None = 1e-4

#: OpenCV's threads while a replay runs (None leaves them alone). Its per-frame work (the homography's LK
#: tracking above all) runs beside the network, which takes the cores: measured alone on two cores, the
#: estimator's calls took 25 % more CPU on two OpenCV threads than on one (14.2 against 11.4 ms per frame);
#: in whole replays the difference was within the machine's noise (three interleaved pairs: 24.6 against
#: 24.1 frames/s). Results do not depend on it. Restored when the replay ends.
OPENCV_THREADS: int | None = 1

#: Every this many frames the replay gives the heap's free pages back to the OS (see reco_monitor.heap): about
#: 2 s of replay; a call takes about 5 ms.
HEAP_TRIM_EVERY_FRAMES = 50

#: Nice value of the decode thread (Linux; see :func:`_yield_to_model`); 0 leaves its priority alone.
DECODE_THREAD_NICE = 19


def _yield_to_model() -> None:
    """Lower the calling thread's scheduling priority (Linux: a per-thread nice value; elsewhere nothing).

    The model's convolutions run as OpenMP parallel regions over every core, each as slow as its slowest
    thread, so a decode that takes a core for a full time slice stalls the whole region. At a low priority the
    decode runs mostly in the forward's single-threaded stretches; when it falls behind, the model waits on the
    queue, which frees the cores for it, so nothing starves.
    """
    if DECODE_THREAD_NICE and hasattr(os, "setpriority") and hasattr(threading, "get_native_id"):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), DECODE_THREAD_NICE)
        except OSError:  # not permitted or not supported: the normal priority
            pass


def _in_background(items: Iterator, maxsize: int, name: str, low_priority: bool = False) -> Iterator:
    """Iterate ``items`` in a daemon thread into a bounded queue and yield them here, in order.

    An exception in the thread is raised here; closing this generator early stops the thread. With
    ``low_priority`` the thread yields to the model (:func:`_yield_to_model`).
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, maxsize))
    stop = threading.Event()
    done = object()

    def produce() -> None:
        if low_priority:
            _yield_to_model()
        try:
            for item in items:
                if stop.is_set():
                    return
                q.put(item)
            q.put(done)
        except BaseException as exc:  # handed to the consumer, raised there
            q.put(exc)
        finally:
            close = getattr(items, "close", None)
            if close is not None:  # an upstream background stage stops with this one
                close()

    worker = threading.Thread(target=produce, name=name, daemon=True)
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


def _decoded_batches(frames: Iterator[LogFrame], target: tuple[int, int], batch_size: int,
                     skip: frozenset) -> Iterator[list[_Prepared]]:
    batch: list[_Prepared] = []
    last_t: dict[str, float] = {}
    for frame in frames:
        if frame.camera in last_t and frame.t_s <= last_t[frame.camera]:
            # a duplicated or out-of-order timestamp: time must increase per camera for the tracker
            batch.append(_Prepared(frame, None, None, "duplicate_or_out_of_order_timestamp"))
        else:
            last_t[frame.camera] = frame.t_s
            batch.append(_prepare(frame, target, skip))
        if len(batch) >= batch_size:
            yield batch
            batch = []
    if batch:
        yield batch


def frame_batches(frames: Iterator[LogFrame], target: tuple[int, int], batch_size: int,
                  prefetch: int, skip: frozenset = frozenset()) -> Iterator[list[_Prepared]]:
    """Batches of decoded frames, decoded in a background thread (OpenCV releases the GIL) at a low priority
    (:func:`_yield_to_model`, so that it fills the model's idle gaps) into a queue of ``prefetch`` batches."""
    return _in_background(_decoded_batches(frames, target, batch_size, skip), prefetch, "reco-monitor-decode",
                          low_priority=True)


@dataclass
class _Inferred:
    """One batch after the network: its usable frames, their offsets (B, R, 6) display units, boundaries
    (B, R - 1) m and detection candidates before NMS (see ``RECO.detection_candidates``)."""

    batch: list[_Prepared]
    ready: list[_Prepared]
    offsets: np.ndarray | None = None
    boundaries: np.ndarray | None = None
    candidates: list | None = None
    seconds: float = 0.0


def _inferred_batches(batches: Iterator[list[_Prepared]], model: RECO, variant: str) -> Iterator[_Inferred]:
    """The network over each batch's usable frames, up to the tensor half of the detections' decoding (the
    NumPy half, NMS, is left to the consumer, so that this stage is torch alone)."""
    for batch in batches:
        ready = [p for p in batch if p.status == "ok"]
        if not ready:
            yield _Inferred(batch, ready)
            continue
        images = torch.from_numpy(np.stack([p.image for p in ready]))
        K = torch.from_numpy(np.stack([p.K for p in ready])).float()
        T = torch.from_numpy(np.stack([p.frame.T_nominal for p in ready])).float()
        t0 = time.perf_counter()
        with torch.inference_mode():
            out = model(model.preprocess(images), K, T, variant)
            candidates = model.detection_candidates(out)
            offsets = offset_to_display(out.offsets.double()).numpy()
            boundaries = out.boundaries.double().numpy()
        yield _Inferred(batch, ready, offsets, boundaries, candidates, time.perf_counter() - t0)


def detection_boxes_2d(detections: dict | None, K: np.ndarray, T: np.ndarray, image_size: tuple[int, int],
                       max_fraction: float = MAX_MASK_FRACTION, padding_px: float = 0.0,
                       padding_frac: float = 0.0) -> np.ndarray:
    """(N, 4) ``x1, y1, x2, y2`` pixel boxes of the detected 3D boxes (ego frame) seen through ``K``, ``T``.

    Boxes partly behind the camera or outside the image are dropped; the others are taken strongest first
    while their union, each grown by ``padding_px`` plus ``padding_frac`` of its size as the homography
    estimator masks it, stays within ``max_fraction`` of the image (a box that would exceed it is skipped).
    """
    width, height = int(image_size[0]), int(image_size[1])
    if not detections or len(detections.get("scores", ())) == 0:
        return np.zeros((0, 4))
    boxes = np.asarray(detections["boxes_3d"], np.float64).reshape(-1, 7)
    scores = np.asarray(detections["scores"], np.float64).reshape(-1)
    corners = box_corners(boxes)  # (N, 8, 3) ego
    cam = corners @ np.asarray(T, np.float64)[:3, :3].T + np.asarray(T, np.float64)[:3, 3]
    front = (cam[..., 2] > 0.5).all(axis=1)
    uvw = cam @ np.asarray(K, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        pix = uvw[..., :2] / uvw[..., 2:3]
    x1 = np.clip(pix[..., 0].min(axis=1), 0.0, width)
    x2 = np.clip(pix[..., 0].max(axis=1), 0.0, width)
    y1 = np.clip(pix[..., 1].min(axis=1), 0.0, height)
    y2 = np.clip(pix[..., 1].max(axis=1), 0.0, height)
    valid = front & np.isfinite(x1 + x2 + y1 + y2) & (x2 - x1 >= 1.0) & (y2 - y1 >= 1.0)
    cell = 4  # coverage is counted on a grid of cell x cell pixels
    covered = np.zeros((height // cell + 1, width // cell + 1), bool)
    budget = max_fraction * covered.size
    count = 0
    keep = []
    for i in np.argsort(-scores, kind="stable"):
        if not valid[i]:
            continue
        pu = padding_px + padding_frac * (x2[i] - x1[i])
        pv = padding_px + padding_frac * (y2[i] - y1[i])
        a, b = int(max(x1[i] - pu, 0.0) // cell), int(math.ceil(min(x2[i] + pu, width) / cell))
        c, d = int(max(y1[i] - pv, 0.0) // cell), int(math.ceil(min(y2[i] + pv, height) / cell))
        new_cells = int((~covered[c:d, a:b]).sum())
        if count + new_cells > budget:
            continue
        covered[c:d, a:b] = True
        count += new_cells
        keep.append(i)
    keep = np.sort(np.array(keep, np.int64))
    return np.stack([x1, y1, x2, y2], axis=1)[keep] if len(keep) else np.zeros((0, 4))


def _nanmedian(a: np.ndarray) -> np.ndarray:
    """Column medians of (N, C) ``a`` ignoring NaN and inf (NaN where a column has none), without warnings."""
    a = np.asarray(a, np.float64)
    if len(a) == 0:
        return np.full(a.shape[1], np.nan)
    return nanmedian_columns(np.where(np.isfinite(a), a, np.nan))[0]


class _ReferenceStats:
    """Level and 1-sigma of a series (channels) over its first ``window_s`` seconds, running until then.

    level: the median; noise: 1.4826 MAD(first differences) / sqrt(2); sigma: the larger of the noise and
    the spread about the level (1.4826 MAD(x - level)); both NaN with fewer than :data:`MIN_NOISE_SAMPLES`
    finite samples in a channel.
    """

    def __init__(self, channels: int, window_s: float):
        self.window_s = float(window_s)
        self.t0: float | None = None
        self.fixed = False
        self._rows: list[np.ndarray] = []
        self.level = np.full(channels, np.nan)
        self.noise = np.full(channels, np.nan)
        self.sigma = np.full(channels, np.nan)

    def push(self, t_s: float, x: np.ndarray) -> None:
        if self.fixed:
            return
        if self.t0 is None:
            self.t0 = t_s
        if t_s - self.t0 >= self.window_s:
            self.fixed = True
            self._rows = []
            return
        self._rows.append(np.asarray(x, np.float64).copy())
        rows = np.stack(self._rows)
        self.level = _nanmedian(rows)
        spread = 1.4826 * _nanmedian(np.abs(rows - self.level))
        if len(rows) > 1:
            diff = np.diff(rows, axis=0)
            noise = 1.4826 * _nanmedian(np.abs(diff - _nanmedian(diff))) / math.sqrt(2.0)
        else:
            noise = np.full(rows.shape[1], np.nan)
        enough = np.isfinite(rows).sum(axis=0) >= MIN_NOISE_SAMPLES

        def usable(v: np.ndarray) -> np.ndarray:
            return np.where(enough & np.isfinite(v) & (v > 0), v, np.nan)

        self.noise = usable(noise)
        self.sigma = usable(np.fmax(spread, noise))


class _ClassicalCamera:
    """One camera's homography estimator and, for "fused", the statistics that weigh RECO against it."""

    def __init__(self, estimator: str, config: HomographyConfig, reference_s: float, K: np.ndarray,
                 T: np.ndarray):
        self.estimator = estimator
        self.homography = HomographyEstimator(config)
        self.has_reference = False
        self.K, self.T = K.copy(), T.copy()  # the calibration this state belongs to (the log's, not resized)
        self.reco = _ReferenceStats(12, reference_s)
        self.hom = _ReferenceStats(6, reference_s)
        self.disagreement: deque = deque(maxlen=DISAGREEMENT_FRAMES)  # (t_s, (12,) RECO - homography, relative)
        self.first_t: float | None = None  # this calibration's first frame
        self.last_informed_t = np.full(12, np.nan)  # when the homography last measured each channel

    def step(self, p: _Prepared, reco_near: np.ndarray, reco_far: np.ndarray,
             detections: dict | None) -> tuple[np.ndarray, np.ndarray, str]:
        """(near, far, homography status) of one usable frame."""
        image, K, T = p.image, p.K, p.frame.T_nominal
        cfg = self.homography.config
        boxes = detection_boxes_2d(detections, K, T, (image.shape[1], image.shape[0]), MAX_MASK_FRACTION,
                                   cfg.box_padding_px, cfg.box_padding_frac)
        if not self.has_reference:
            try:
                self.homography.set_reference(image, K, T, boxes)
                self.has_reference = True
            except ValueError:  # no usable texture in this frame: the next usable frame is tried
                pass
        est = self.homography.estimate(image, K, T, boxes)
        if self.estimator == "homography":
            return est.offset.copy(), est.offset.copy(), est.status
        near, far = self.combine(p.frame.t_s, reco_near, reco_far, est.offset, est.sigma if est.ok else None)
        return near, far, est.status

    def combine(self, t: float, reco_near: np.ndarray, reco_far: np.ndarray, hom_offset: np.ndarray,
                hom_sigma_reported: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The fused (near, far) of one frame from RECO's offsets and the homography's (display units; the
        homography's reported sigma, or None where it failed); see the module docstring."""
        if self.first_t is None:
            self.first_t = t
        reco = np.concatenate([np.asarray(reco_near, np.float64), np.asarray(reco_far, np.float64)])
        self.reco.push(t, reco)
        if hom_sigma_reported is not None:
            self.hom.push(t, hom_offset)
        else:
            hom_offset, hom_sigma_reported = np.full(6, np.nan), np.full(6, np.inf)
        reco_rel = reco - self.reco.level
        hom_rel = np.tile(np.asarray(hom_offset, np.float64) - self.hom.level, 2)
        hom_sigma = np.tile(np.asarray(HOMOGRAPHY_SIGMA_SCALE) * np.asarray(hom_sigma_reported, np.float64), 2)
        reco_sigma = self.reco.sigma
        informed = np.isfinite(hom_rel) & np.isfinite(hom_sigma)
        self.last_informed_t = np.where(informed, t, self.last_informed_t)
        # A frame the homography could not measure stays a gap, unless it has not measured that channel for
        # DISAGREEMENT_MAX_AGE_S (since this calibration's first frame, if never): RECO's errors come with real
        # changes (it reads pitch as height and the reverse), which agreement in calm frames cannot reveal,
        # and the tracker copes with sparse frames.
        unmeasured_s = t - np.where(np.isfinite(self.last_informed_t), self.last_informed_t, self.first_t)
        reco_rel = np.where(~informed & (unmeasured_s < DISAGREEMENT_MAX_AGE_S), np.nan, reco_rel)
        both = np.isfinite(reco_rel) & informed
        if both.any():
            self.disagreement.append((t, np.where(both, reco_rel - hom_rel, np.nan)))
        while self.disagreement and t - self.disagreement[0][0] > DISAGREEMENT_MAX_AGE_S:
            self.disagreement.popleft()
        proven = np.zeros(12, dtype=bool)
        if self.disagreement:
            d = np.stack([row for _, row in self.disagreement])
            # robust RMS about zero (wander and bias count), over the long window and the last few frames
            rms = np.fmax(1.4826 * _nanmedian(np.abs(d)), 1.4826 * _nanmedian(np.abs(d[-DISAGREEMENT_FAST_FRAMES:])))
            enough = np.isfinite(d).sum(axis=0) >= MIN_NOISE_SAMPLES
            # (a channel the homography did not measure now has no disagreement within the window either,
            # or RECO is a gap there: its sigma does not matter)
            h2 = np.where(informed, hom_sigma, 0.0) ** 2
            measured = np.fmax(np.fmax(np.sqrt(np.clip(rms ** 2 - h2, 0.0, None)), 0.5 * rms), self.reco.noise)
            measured_ok = enough & np.isfinite(measured) & (measured > 0)
            reco_sigma = np.where(measured_ok, measured, reco_sigma)
            proven = measured_ok & informed & (measured <= hom_sigma)
        # Where the homography measures, RECO joins only on the channels where it has recently been measured
        # to be at least as good: averaged in at a third of the weight, a RECO that reads a height step as
        # 0.2 deg of pitch is still enough to lift a homography at 0.1 deg over the tolerance.
        reco_rel = np.where(informed & ~proven, np.nan, reco_rel)
        near, _ = fuse([(reco_rel[:6], reco_sigma[:6]), (hom_rel[:6], hom_sigma[:6])])
        far, _ = fuse([(reco_rel[6:], reco_sigma[6:]), (hom_rel[6:], hom_sigma[6:])])
        return near, far


@contextlib.contextmanager
def _setting(get: Callable[[], object], put: Callable[[object], None], value):
    """``put(value)`` for the block (None: unchanged) and the value ``get()`` gave put back afterwards: the
    GIL switch interval, torch's and OpenCV's thread counts during a replay."""
    old = get()
    if value:
        put(value)
    try:
        yield
    finally:
        put(old)


def _reference_window(options: ReplayOptions, reader: LogReader) -> float:
    if options.reference_s is not None:
        return float(options.reference_s)
    from reco_monitor.monitor import reference_seconds  # the tracker's default window

    return reference_seconds(reader.duration_s)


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
    classical = options.estimator != "reco"
    if classical:  # offsets relative to the first frame: a resumed run must see it again
        precomputed = {}
    states: dict[str, _ClassicalCamera] = {}
    hom_config = options.homography or HomographyConfig()
    reference_s = _reference_window(options, reader) if classical else 0.0
    estimator_seconds = 0.0
    cameras = {c.name: CameraRun(c.name) for c in reader.cameras}
    expected = sum((c.image_count or 0) for c in reader.cameras) or None
    target = tuple(model.cfg.image_size)
    variant = options.variant or model.cfg.variant
    rows = FrameResultStore() if rows is None else rows
    done = 0
    model_seconds = 0.0
    model_frames = 0
    start = time.perf_counter()
    skip = frozenset(precomputed)
    batches = frame_batches(reader.iter_frames(), target, options.batch_size, options.prefetch_batches, skip)
    # Three stages overlap: decoding (its own thread), the network (its own thread: torch releases the GIL,
    # so it runs beside the per-frame work) and, here, NMS, the estimator, the trackers and Rerun
    # (``on_frame``). One batch waits between the last two.
    inferred = _inferred_batches(batches, model, variant)
    if OVERLAP_MODEL:
        inferred = _in_background(inferred, 1, "reco-monitor-model")
    with (_setting(torch.get_num_threads, torch.set_num_threads, options.threads), contextlib.closing(inferred),
          _setting(sys.getswitchinterval, sys.setswitchinterval, GIL_SWITCH_INTERVAL_S if OVERLAP_MODEL else None),
          _setting(cv2.getNumThreads, cv2.setNumThreads, OPENCV_THREADS)):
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
                f = p.frame
                cam = cameras.setdefault(f.camera, CameraRun(f.camera))
                cam.frames_total += 1
                if p.status == _PRECOMPUTED:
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
                    off, bnd, det = outputs[id(p)]
                    truth = None
                    if f.offset_true is not None:
                        truth = offset_to_display(torch.from_numpy(np.asarray(f.offset_true, np.float64))).numpy()
                    if classical:
                        t0 = time.perf_counter()
                        state = states.get(f.camera)
                        if state is None or not (np.allclose(state.T, f.T_nominal, atol=1e-9)
                                                 and np.allclose(state.K, f.K, atol=1e-9)):
                            state = states[f.camera] = _ClassicalCamera(options.estimator, hom_config, reference_s,
                                                                        f.K, f.T_nominal)
                        near, far, est_status = state.step(p, off[0], off[-1], det)
                        estimator_seconds += time.perf_counter() - t0
                        result = FrameResult(f.camera, f.index, f.t_s, "ok", near, far, bnd, det, truth, est_status,
                                             off[0], off[-1])
                    else:
                        result = FrameResult(f.camera, f.index, f.t_s, "ok", off[0], off[-1], bnd, det, truth)
                rows.append(result)
                if on_frame is not None:
                    on_frame(result, f)
                done += 1
                if HEAP_TRIM_EVERY_FRAMES and done % HEAP_TRIM_EVERY_FRAMES == 0:
                    release_free_heap()
            if on_progress is not None:
                on_progress(done, expected)
    return LogRun(Path(reader.path), cameras, rows, list(reader.warnings), reader.duration_s,
                  reader.has_ground_truth, time.perf_counter() - start,
                  model_frames / model_seconds if model_seconds else float("nan"), options.estimator,
                  estimator_seconds)


def load_replay_model(checkpoint: Path | None = None, variant: str | None = None,
                      threads: int | None = None, precision: str = "auto") -> RECO:
    """The model for a replay (the bundled default when ``checkpoint`` is None), threads and precision set for
    inference ("auto": bfloat16 convolutions where the CPU runs them natively, see reco.model.precision),
    BatchNorm folded (:meth:`RECO.optimize_for_inference`)."""
    model, cfg, _ = load_model(checkpoint, variant)
    torch.set_num_threads(threads or cfg.train.threads)
    return model.set_precision(precision).optimize_for_inference()

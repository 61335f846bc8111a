"""The replay's stages: decoding in a low-priority thread, the network in its own thread, in batches.

A reader thread (at a low scheduling priority, so that it fills the model's idle gaps rather than stalling
its parallel regions) decodes JPEG frames at the cheapest reduced scale that still covers the network input
(``cv2.IMREAD_REDUCED_COLOR_N``), resizes them to it, and fills a bounded queue (:func:`frame_batches`); a
model thread runs the network on batches under ``torch.inference_mode`` up to the tensor half of decoding
the detections (:func:`inferred_batches`); the caller's thread, one batch behind, does the rest. Nothing is
held per frame beyond the batches in flight. :class:`PipelineConfig` holds the thread and priority settings.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import queue
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import torch

from reco.geometry import offset_to_display
from reco.model.reco import RECO
from reco.sample import resize_sample
from reco_monitor.logs.reader import LogError, LogFrame
from reco_monitor.validation import calibration_problem

__all__ = ["PipelineConfig", "Prepared", "Inferred", "PRECOMPUTED", "SAMPLED_OUT", "FrameSampler",
           "reduction_for", "frame_batches",
           "inferred_batches", "in_background", "setting"]


@dataclass(frozen=True)
class PipelineConfig:
    """Threads, priorities, decoding and batching of a replay (none of them changes its results, but for the
    float rounding of a batch of another size: see ``sampled_batch_messages``)."""

    #: Run the network in its own thread, beside the per-frame work of the previous batch (False: one after
    #: the other, on the caller's thread). Where the network leaves a core free the two overlap; where it
    #: takes every core the replay is bound by its total CPU time either way.
    overlap_model: bool = True
    #: Python's GIL switch interval while the stages overlap (seconds; None leaves it alone). At the default
    #: 5 ms the network's thread waits for the GIL at every operator while the per-frame work runs Python.
    #: Restored when the replay ends.
    gil_switch_interval_s: float | None = 1e-4
    #: OpenCV's threads while a replay runs (None leaves them alone). Its per-frame work (the homography's LK
    #: tracking above all) runs beside the network, which takes the cores, and costs more CPU on two threads
    #: than on one. Restored when the replay ends.
    opencv_threads: int | None = 1
    #: Every this many frames the replay gives the heap's free pages back to the OS (see reco_monitor.heap;
    #: 0: never): about 2 s of replay; a call takes about 5 ms. Frames a sampled replay leaves out do not
    #: count (at 0.2 Hz of 10 fps the trims cost 0.1 ms per message, 16 % of what a message left out costs).
    heap_trim_every_frames: int = 50
    #: Nice value of the decode thread (Linux; see :func:`_yield_to_model`); 0 leaves its priority alone.
    decode_thread_nice: int = 19
    #: ... and in a sampled replay (``--sample-hz``), where the reader mostly reads past messages it does not
    #: decode and the network is mostly idle: at nice 19 on a machine shared with other work the reader
    #: starves (a 10-minute log at 0.2 Hz: 4.6-12.5 s against 2.3-2.9 s at 0 on the loaded 2-core machine).
    sampled_decode_thread_nice: int = 0
    #: A reduced JPEG decode may be this much smaller than the network input (the resize then stretches it a
    #: little): 1920x1080 decodes at 1/4 to 480x270 for a 480x272 input, much faster than at 1/2 and resized.
    reduced_decode_slack: float = 0.02
    #: A sampled replay's batch holds ``batch_size`` frames to infer and the frames left out between them, up
    #: to this many messages: the network then runs on full batches (at 480x272 a batch of 8 costs about half
    #: the CPU per frame of 8 batches of 1) instead of one frame per batch_size messages, and holds a full
    #: batch's activations as a full-rate replay does (a smaller ``batch_size`` lowers the peak). The frames
    #: left out hold no image data, so this bounds only the count of small records a batch holds.
    sampled_batch_messages: int = 1024


_REDUCTIONS = (8, 4, 2, 1)
#: The status of a frame whose result an interrupted run already has (it is neither decoded nor inferred).
PRECOMPUTED = "precomputed"
#: The status of a frame a sampled replay (``--sample-hz``) leaves out: not decoded (video: decoded, since a
#: stream decodes in order, and dropped), not inferred, counted apart from the skipped frames.
SAMPLED_OUT = "sampled_out"
_VIDEO_FORMATS = ("h264", "h265")


class FrameSampler:
    """Which frames a replay at about ``hz`` frames per second per camera keeps: the first frame of each
    camera in each ``1 / hz`` s slot of log time (``floor(t_s * hz)``), so the choice depends on the frame
    times alone (the same frames on a resumed run) and a camera slower than ``hz`` keeps every frame."""

    def __init__(self, hz: float) -> None:
        if not hz > 0 or not math.isfinite(hz):
            raise ValueError(f"sample rate must be a positive number of Hz, got {hz!r}")
        self.hz = float(hz)
        self._last_slot: dict[str, int] = {}

    def keep(self, frame: LogFrame) -> bool:
        slot = math.floor(frame.t_s * self.hz)
        if self._last_slot.get(frame.camera) == slot:
            return False
        self._last_slot[frame.camera] = slot
        return True


def _sampled_out(frame: LogFrame, target: tuple[int, int], slack: float) -> Prepared:
    if frame.format in _VIDEO_FORMATS and frame.usable:  # keep the stream's decoder in step; result unused
        try:
            frame.decode(reduction_for(frame, target, slack))
        except LogError:
            pass
    # its compressed image is never read again: a sampled batch of many messages must not hold their pixels
    return Prepared(dataclasses.replace(frame, data=b""), None, None, SAMPLED_OUT)


@dataclass
class Prepared:
    """One log frame after decoding: its image at the network size, the intrinsics scaled with it, and
    "ok" or the reason it is skipped (then image and K are None)."""

    frame: LogFrame
    image: np.ndarray | None  # (H, W, 3) uint8 at the network size, None when skipped
    K: np.ndarray | None
    status: str
    #: decoded for the estimator, but the network's outputs come from an interrupted run (not inferred again)
    reused: bool = False


def reduction_for(frame: LogFrame, target: tuple[int, int], slack: float = PipelineConfig.reduced_decode_slack) -> int:
    """The largest reduction (8, 4, 2 or 1) that still decodes the network size ``target`` (width, height),
    less ``slack`` of it: JPEG decodes at 1/2, 1/4, 1/8, video is scaled as it is converted; 1 otherwise."""
    if frame.format not in ("jpeg", "h264", "h265") or frame.image_size is None:
        return 1
    width, height = frame.image_size
    need_w, need_h = (math.floor(t * (1.0 - slack)) for t in target)
    for r in _REDUCTIONS:
        if math.ceil(width / r) >= need_w and math.ceil(height / r) >= need_h:
            return r
    return 1


def _prepare(frame: LogFrame, target: tuple[int, int], skip: frozenset, slack: float,
             reuse: frozenset = frozenset()) -> Prepared:
    key = (frame.camera, frame.index)
    if key in skip:  # a resumed run already has this frame's result
        return Prepared(frame, None, None, PRECOMPUTED)
    if not frame.usable:
        return Prepared(frame, None, None, frame.status)
    problem = calibration_problem(frame.K, frame.T_nominal, frame.image_size)
    if problem is not None:
        return Prepared(frame, None, None, problem)
    try:
        sample = frame.decode(reduction_for(frame, target, slack))
    except LogError:
        return Prepared(frame, None, None, "undecodable_image")
    resized = resize_sample(sample, target)
    return Prepared(frame, resized.image, resized.K, "ok", reused=key in reuse)


def _yield_to_model(nice: int) -> None:
    """Lower the calling thread's scheduling priority to ``nice`` (Linux: a per-thread nice value; elsewhere
    nothing).

    The model's convolutions run as OpenMP parallel regions over every core, each as slow as its slowest
    thread, so a decode that takes a core for a full time slice stalls the whole region. At a low priority the
    decode runs mostly in the forward's single-threaded stretches; when it falls behind, the model waits on the
    queue, which frees the cores for it, so nothing starves.
    """
    if nice and hasattr(os, "setpriority") and hasattr(threading, "get_native_id"):
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
        except OSError:  # not permitted or not supported: the normal priority
            pass


def in_background(items: Iterator, maxsize: int, name: str, nice: int = 0) -> Iterator:
    """Iterate ``items`` in a daemon thread into a bounded queue of ``maxsize`` and yield them here, in order.

    An exception in the thread is raised here; closing this generator early stops the thread. A non-zero
    ``nice`` lowers the thread's priority so that it yields to the model (:func:`_yield_to_model`).
    """
    q: queue.Queue = queue.Queue(maxsize=max(1, maxsize))
    stop = threading.Event()
    done = object()

    def produce() -> None:
        if nice:
            _yield_to_model(nice)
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
                     skip: frozenset, slack: float, sample_hz: float | None = None,
                     sampled_batch_messages: int = PipelineConfig.sampled_batch_messages,
                     reuse: frozenset = frozenset()) -> Iterator[list[Prepared]]:
    """Batches of ``batch_size`` frames; with ``sample_hz``, of ``batch_size`` frames kept by the sampler and
    the frames left out between them (at most ``sampled_batch_messages`` in all)."""
    batch: list[Prepared] = []
    kept = 0  # frames of this batch the sampler kept (every frame without sample_hz)
    last_t: dict[str, float] = {}
    sampler = FrameSampler(sample_hz) if sample_hz is not None else None
    for frame in frames:
        if frame.camera in last_t and frame.t_s <= last_t[frame.camera]:
            # a duplicated or out-of-order timestamp: time must increase per camera for the tracker
            batch.append(Prepared(frame, None, None, "duplicate_or_out_of_order_timestamp"))
            kept += 1
        elif sampler is not None and not sampler.keep(frame):
            last_t[frame.camera] = frame.t_s
            batch.append(_sampled_out(frame, target, slack))
        else:
            last_t[frame.camera] = frame.t_s
            batch.append(_prepare(frame, target, skip, slack, reuse))
            kept += 1
        if kept >= batch_size or len(batch) >= sampled_batch_messages:
            yield batch
            batch, kept = [], 0
    if batch:
        yield batch


def frame_batches(frames: Iterator[LogFrame], target: tuple[int, int], batch_size: int, prefetch: int,
                  skip: frozenset = frozenset(), config: PipelineConfig | None = None,
                  sample_hz: float | None = None, reuse: frozenset = frozenset()) -> Iterator[list[Prepared]]:
    """Batches of decoded frames at the network size ``target`` (width, height), decoded in a background
    thread (OpenCV releases the GIL) at a low priority (so that it fills the model's idle gaps) into a queue
    of ``prefetch`` batches. Frames ``(camera, index)`` in ``skip`` come back as :data:`PRECOMPUTED`,
    undecoded; those in ``reuse`` are decoded but marked ``reused`` (:func:`inferred_batches` leaves them
    out: a resumed run with an image estimator has their network outputs); with ``sample_hz``, the frames
    :class:`FrameSampler` leaves out as :data:`SAMPLED_OUT`, undecoded."""
    config = config or PipelineConfig()
    return in_background(_decoded_batches(frames, target, batch_size, skip, config.reduced_decode_slack, sample_hz,
                                          config.sampled_batch_messages, reuse),
                         prefetch, "reco-monitor-decode", nice=config.decode_thread_nice)


@dataclass
class Inferred:
    """One batch after the network: its usable frames, their offsets (B, R, 6) display units, boundaries
    (B, R - 1) m and detection candidates before NMS (see ``RECO.detection_candidates``)."""

    batch: list[Prepared]
    ready: list[Prepared]
    offsets: np.ndarray | None = None
    boundaries: np.ndarray | None = None
    candidates: list | None = None
    seconds: float = 0.0


def inferred_batches(batches: Iterator[list[Prepared]], model: RECO, variant: str) -> Iterator[Inferred]:
    """The network over each batch's usable frames (not those ``reused``), up to the tensor half of the
    detections' decoding (the NumPy half, NMS, is left to the consumer, so that this stage is torch alone).

    The batch moves to the model's device (its ``mean`` buffer's: a GPU with ``--device cuda``) and the
    network's outputs come back to the CPU here, so everything after this stage is CPU NumPy either way.
    """
    device = model.mean.device
    for batch in batches:
        ready = [p for p in batch if p.status == "ok" and not p.reused]
        if not ready:
            yield Inferred(batch, ready)
            continue
        images = torch.from_numpy(np.stack([p.image for p in ready])).to(device)
        K = torch.from_numpy(np.stack([p.K for p in ready])).float().to(device)
        T = torch.from_numpy(np.stack([p.frame.T_nominal for p in ready])).float().to(device)
        t0 = time.perf_counter()
        with torch.inference_mode():
            out = model(model.preprocess(images), K, T, variant)
            candidates = model.detection_candidates(out)  # on the CPU (reco.model.reco)
            offsets = offset_to_display(out.offsets.cpu().double()).numpy()
            boundaries = out.boundaries.cpu().double().numpy()
        yield Inferred(batch, ready, offsets, boundaries, candidates, time.perf_counter() - t0)


@contextlib.contextmanager
def setting(get: Callable[[], object], put: Callable[[object], None], value):
    """``put(value)`` for the block (None: unchanged) and the value ``get()`` gave put back afterwards: the
    GIL switch interval, torch's and OpenCV's thread counts during a replay."""
    old = get()
    if value:
        put(value)
    try:
        yield
    finally:
        put(old)

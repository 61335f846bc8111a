"""Stream one replay to Rerun 0.41 through its own ``rr.RecordingStream`` (never the global one).

Entity layout (``{c}`` = the camera name as one path part, :func:`reco_monitor.names.entity_path_part`; units in
the names)::

    /world                                   ViewCoordinates RIGHT_HAND_Z_UP (static; the ego frame, z up)
    /world/{c}                               Transform3D camera pose inv(T) + Pinhole (RDF), static per calibration
    /world/detections/{c}                    Boxes3D, the model's detections (ego frame)
    /world/ground_truth/{c}                  Boxes3D, ground truth
    /cameras/{c}/image                       EncodedImage (the JPEG/PNG bytes, never decoded here; with a lens
                                             the undistorted image: the overlays are pinhole projections)
    /cameras/{c}/image/detections            LineStrips2D, the 3D detections projected into the image
    /cameras/{c}/offsets/{near|far|truth|level}/{roll_deg,pitch_deg,yaw_deg,tx_m,ty_m,tz_m}   Scalars
                                             (level_{key} when several levels are given, e.g. level_near, level_far;
                                             reco_near, reco_far: the model's own offsets when near/far come from
                                             the homography or the fusion)
    /cameras/{c}/boundary_m                  Scalars (k = 2), else /cameras/{c}/boundary_{i}_m, i = 1..k-1
    /cameras/{c}/bev/{noisy|compensation|residual}   DepthImage (metres, viridis, fixed range 0..max_m)
    /cameras/{c}/gate/{near|far|region_j}    BarChart of the region weights over ground range (abscissa metres)
    /cameras/{c}/events                      TextLog

Timelines: ``frame`` (sequence: the camera's frame index) and ``log_time`` (duration: seconds from the start
of the log). Rerun's own wall-clock ``log_time``/``log_tick`` timelines are switched off so they cannot clash.

Projection of detections into the image: each box uses the extrinsic the model compensated with in the box's
range region, ``apply_offset(T_nominal, near)`` in front of the first boundary and ``apply_offset(T_nominal, far)``
beyond it (hard choice; the best estimate of the pose that took the image), so the overlay shows what the
model believes about the camera.

Per-frame cost: scalars are sent as pre-described component batches (an order of magnitude cheaper than
building ``rr.Scalars`` archetypes), series styling is static and sent once per series, and the camera's
static calibration is re-sent only when it changes.
"""

from __future__ import annotations

import datetime
import math
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from reco.boxes import BOX_EDGES, box_corners
from reco.geometry import AXES, AXIS_UNITS
from reco.geometry_np import apply_offset, offset_from_display, project
from reco.visualize import CLASS_COLORS
from reco_monitor.names import entity_path_part

__all__ = ["RerunSink", "RerunLogger", "SINK_KINDS", "SERIES_NAMES", "series_path", "find_viewer_binary"]

APPLICATION_ID = "reco-monitor"
#: A replay's recording inside its output folder.
RECORDING_FILE = "recording.rrd"
SINK_KINDS: tuple[str, ...] = ("rrd", "spawn", "connect")
#: Offset series leaf names, storage order: roll_deg, pitch_deg, yaw_deg, tx_m, ty_m, tz_m.
SERIES_NAMES: tuple[str, ...] = tuple(f"{a}_{AXIS_UNITS[a]}" for a in AXES)
SERIES_GROUPS: tuple[str, ...] = ("near", "far", "truth", "level", "reco_near", "reco_far")
GROUP_COLORS: dict[str, tuple[int, int, int]] = {
    "near": (31, 119, 180),
    "far": (255, 127, 14),
    "truth": (120, 120, 120),
    "level": (44, 160, 44),
    "reco_near": (174, 199, 232),  # the model's own offsets, paler than the estimator's near / far
    "reco_far": (255, 187, 120),
}
TRUTH_BOX_COLOR = (230, 230, 230)
MAP_NAMES: tuple[str, ...] = ("noisy", "compensation", "residual")
DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
# Front-face cross marking the heading, drawn beside the 12 box edges.
_EDGES = np.array(BOX_EDGES + ((0, 5), (1, 4)), dtype=np.int64)
_MIN_DEPTH_M = 0.1
_CLOSE_TIMEOUT_S = 10.0
#: Frames of scalar series sent per column batch, to a viewer (short lag) and to a file. Every batch is a chunk
#: per series, and the SDK keeps an index entry per chunk until the file is closed: measured on the 10-min
#: benchmark log, the SDK's own heap peaked at 229 MB with 16 frames and the 0.2 s batching tick, 38 MB with
#: 100 frames and a long tick, as on the 1-min log (2862 chunks in the file instead of 21060).
LIVE_SERIES_BATCH_FRAMES = 16
FILE_SERIES_BATCH_FRAMES = 100
_FILE_FLUSH_TICK_S = 60.0
#: The periodic flush waits at most this long for a viewer (seconds; an .rrd file is waited for).
_STREAM_FLUSH_TIMEOUT_S = 2.0
_SCALAR_DESCR = rr.Scalars.descriptor_scalars()
_STRIPS_DESCR = rr.LineStrips2D.descriptor_strips()
_STRIPS_TYPE = rr.components.LineStrip2DBatch._ARROW_DATATYPE
_STRIP_COLORS_DESCR = rr.LineStrips2D.descriptor_colors()
_STRIP_RADII_DESCR = rr.LineStrips2D.descriptor_radii()


class _ArrowBatch:
    """A component batch built directly in Arrow (the ``ComponentBatchLike`` protocol ``rr.log`` accepts):
    rerun's own LineStrips2D conversion loops over strips in Python, which dominated the per-frame cost."""

    __slots__ = ("descriptor", "array")

    def __init__(self, descriptor, array: pa.Array) -> None:
        self.descriptor, self.array = descriptor, array

    def component_descriptor(self):
        return self.descriptor

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _segments_batch(seg: np.ndarray) -> _ArrowBatch:
    """(M, 2, 2) two-point strips as a ``LineStrips2D:strips`` batch."""
    flat = pa.array(np.ascontiguousarray(seg, dtype=np.float32).reshape(-1))
    points = pa.FixedSizeListArray.from_arrays(flat, type=_STRIPS_TYPE.value_type)
    offsets = pa.array(np.arange(0, 2 * len(seg) + 1, 2, dtype=np.int32))
    return _ArrowBatch(_STRIPS_DESCR, pa.ListArray.from_arrays(offsets, points, type=_STRIPS_TYPE))


def series_path(camera: str, group: str, axis: str) -> str:
    """Entity path of one offset series, e.g. ``series_path("cam0", "near", "yaw")``."""
    return f"/cameras/{entity_path_part(camera)}/offsets/{group}/{axis}_{AXIS_UNITS[axis]}"


@dataclass
class RerunSink:
    """Where a replay's Rerun stream goes.

    kind: ``rrd`` (write ``path``; always possible headless), ``spawn`` (start a local viewer on ``port``, or reuse
    the one listening there), ``connect`` (gRPC to ``url``, default the local viewer; a :class:`RerunServer`'s
    ``grpc_url`` to serve the web viewer).

    Data is never dropped silently: when ``spawn`` cannot bring a viewer up (no display, no viewer binary, nothing
    listening on ``port`` within ``timeout_s``) or ``connect`` finds nothing listening at ``url`` within
    ``timeout_s``, the stream goes to an .rrd instead (``path``, else ``<outputs_dir>/<recording_id>.rrd``) and the
    logger records a warning.
    """

    kind: str = "rrd"
    path: str | Path | None = None
    url: str | None = None
    port: int = 9876
    timeout_s: float = 5.0
    executable_path: str | None = None

    @classmethod
    def for_run(cls, out_dir: Path, rrd_path: Path | None = None, spawn: bool = False,
                url: str | None = None) -> "RerunSink":
        """The sink of one replay: a spawned viewer, or the viewer / server at ``url``, else the file ``rrd_path``
        (default ``<out_dir>/recording.rrd``), which is also where a viewer that cannot be reached falls back."""
        path = Path(rrd_path) if rrd_path else Path(out_dir) / RECORDING_FILE
        if spawn:
            return cls("spawn", path=path)
        if url:
            return cls("connect", url=url, path=path)
        return cls("rrd", path=path)

    def __post_init__(self) -> None:
        if self.kind not in SINK_KINDS:
            raise ValueError(f"RerunSink.kind must be one of {SINK_KINDS}, got {self.kind!r}")
        if self.kind == "rrd" and self.path is None:
            raise ValueError("RerunSink(kind='rrd') needs a path")


# ----------------------------------------------------------------------------- small numpy geometry


def _yaw_quaternions(yaw: np.ndarray) -> np.ndarray:
    """(N, 4) ``[x, y, z, w]`` rotations about ego z by ``yaw`` radians."""
    half = 0.5 * np.asarray(yaw, dtype=np.float64)
    q = np.zeros((len(half), 4))
    q[:, 2], q[:, 3] = np.sin(half), np.cos(half)
    return q


def _class_colors(classes) -> np.ndarray:
    return np.array([CLASS_COLORS.get(str(c), (255, 255, 255)) for c in classes], dtype=np.uint8).reshape(-1, 3)


def _level_groups(level) -> list[tuple[str, object]]:
    """Series groups of the tracked level: a (6,) array or a one-entry dict -> ``level``; a dict of several
    (e.g. ``{"near": ..., "far": ...}``) -> ``level_{key}`` each (``level`` itself keeps its name)."""
    if not isinstance(level, dict):
        return [("level", level)]
    if len(level) == 1:
        return [("level", next(iter(level.values())))]
    return [("level" if key == "level" else f"level_{key}", values) for key, values in level.items()]


def _display_available() -> bool:
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


def find_viewer_binary(executable_path: str | None = None) -> str | None:
    """The ``rerun`` binary: ``executable_path`` if it is executable, else the one beside this Python, else on PATH."""
    if executable_path is not None:
        return executable_path if os.path.isfile(executable_path) and os.access(executable_path, os.X_OK) else None
    beside = Path(sys.executable).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if beside.is_file():
        return str(beside)
    return shutil.which("rerun")


def _grpc_host_port(url: str) -> tuple[str, int]:
    parsed = urlparse(url.replace("rerun+", "", 1))
    return parsed.hostname or "127.0.0.1", parsed.port or 9876


def _port_open(port: int, timeout_s: float, host: str = "127.0.0.1") -> bool:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.1)


# ----------------------------------------------------------------------------- the logger


class RerunLogger:
    """One replay's Rerun stream (application id ``reco-monitor`` and the given recording id).

    Args:
        sink: a :class:`RerunSink` (or a path: an .rrd file).
        recording_id: shared by every file of one replay, so several .rrd files open as one recording.
        outputs_dir: where a ``spawn`` sink falls back to an .rrd when no viewer can start.
        recording_name: optional human-readable name shown by the viewer.
        application_id: defaults to ``reco-monitor``.
        series_batch_frames: scalar series are queued and sent as columns every this many ``log_frame`` calls
            (and on :meth:`flush` / :meth:`close`): a live viewer's plots trail by at most that many frames, and
            per-frame cost drops several-fold. 1 sends every frame. None: :data:`FILE_SERIES_BATCH_FRAMES` for
            an .rrd file, :data:`LIVE_SERIES_BATCH_FRAMES` for a viewer.
        stream_flush_frames: every this many ``log_frame`` calls, wait until the SDK has written everything
            logged so far (0: never): the SDK's queues stay short when its writer threads get little CPU, and an
            interrupted replay's .rrd holds its frames up to the last flush (measured logging 3200 frames of the
            benchmark log alone: resident size +13 MB over the last 2400 frames with a flush every 100, +30 MB
            without).

    Attributes:
        warnings: human-readable warnings (e.g. the spawn fallback); the library never prints.
        path: the .rrd written, if any (the ``rrd`` sink or the spawn fallback).
        url: the gRPC url connected to / served, if any.
        sink_used: the kind that is actually in use (``rrd`` after a spawn fallback).
    """

    def __init__(
        self,
        sink: RerunSink | str | Path,
        recording_id: str,
        *,
        outputs_dir: str | Path | None = None,
        recording_name: str | None = None,
        application_id: str = APPLICATION_ID,
        series_batch_frames: int | None = None,
        stream_flush_frames: int = 100,
    ) -> None:
        if not isinstance(sink, RerunSink):
            sink = RerunSink(kind="rrd", path=sink)
        self.sink = sink
        self.recording_id = str(recording_id)
        self.application_id = application_id
        self.outputs_dir = Path(outputs_dir) if outputs_dir is not None else None
        self.warnings: list[str] = []
        self.path: Path | None = None
        self.url: str | None = None
        self.sink_used: str = sink.kind
        self._closed = False
        self._styled: set[str] = set()
        self._calibration: dict[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]] = {}
        self._last_frame: dict[str, int] = {}
        to_file = sink.kind == "rrd"  # as asked: a viewer that falls back to a file keeps the viewer's batching
        if series_batch_frames is None:
            series_batch_frames = FILE_SERIES_BATCH_FRAMES if to_file else LIVE_SERIES_BATCH_FRAMES
        self.series_batch_frames = max(1, int(series_batch_frames))
        self.stream_flush_frames = max(0, int(stream_flush_frames))
        self._frames_since_flush = 0
        self._pending: dict[str, tuple[list, list, list]] = {}
        self._pending_frames = 0
        self._now: tuple[int | None, float | None] = (None, None)

        # A file has no one waiting: its chunks are cut by the periodic flush and the size threshold alone, not
        # every 0.2 s (each chunk costs the SDK an index entry held until the file is closed).
        batcher = rr.ChunkBatcherConfig(flush_tick=datetime.timedelta(seconds=_FILE_FLUSH_TICK_S)) if to_file else None
        self.rec = rr.RecordingStream(application_id, recording_id=self.recording_id, batcher_config=batcher)
        # Our own "log_time" is seconds from the log's start; Rerun's wall clock one would clash with it.
        self.rec.set_log_time_enabled(False)
        self.rec.set_log_tick_enabled(False)
        self._open(sink)
        if recording_name:
            self.rec.send_recording_name(recording_name)
        self.rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    # ------------------------------------------------------------------ sinks

    def _fallback_path(self) -> Path:
        if self.sink.path is not None:
            return Path(self.sink.path)
        base = self.outputs_dir if self.outputs_dir is not None else Path.cwd()
        return base / f"{self.recording_id}.rrd"

    def _save(self, path: Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.rec.save(path)
        self.path = path
        self.sink_used = "rrd"

    def _open(self, sink: RerunSink) -> None:
        if sink.kind == "rrd":
            self._save(Path(sink.path))
        elif sink.kind == "spawn":
            reason = self._spawn(sink)
            if reason is not None:
                path = self._fallback_path()
                self._save(path)
                self.warnings.append(f"could not spawn a Rerun viewer ({reason}); writing {path} instead")
        elif sink.kind == "connect":
            url = sink.url or DEFAULT_GRPC_URL
            host, port = _grpc_host_port(url)
            if _port_open(port, sink.timeout_s, host):
                self.url = url
                self.rec.connect_grpc(url)
            else:
                path = self._fallback_path()
                self._save(path)
                self.warnings.append(f"nothing listens at {url} (tried {sink.timeout_s:g} s); writing {path} instead")

    def _spawn(self, sink: RerunSink) -> str | None:
        """Start (or reuse) a viewer and connect; the reason it failed, or None."""
        # rr.spawn itself does not fail without a display: the viewer dies and the data is dropped silently.
        if not _display_available():
            return "no display: neither DISPLAY nor WAYLAND_DISPLAY is set"
        exe = find_viewer_binary(sink.executable_path)
        if exe is None:
            return f"no viewer binary found ({sink.executable_path or 'rerun'})"
        try:
            rr.spawn(port=sink.port, connect=False, executable_path=exe, recording=self.rec)
        except Exception as exc:  # noqa: BLE001 - any failure to start means: fall back
            return f"{type(exc).__name__}: {exc}"
        if not _port_open(sink.port, sink.timeout_s):
            return f"the viewer did not listen on port {sink.port} within {sink.timeout_s:g} s"
        self.url = f"rerun+http://127.0.0.1:{sink.port}/proxy"
        self.rec.connect_grpc(self.url)
        return None

    # ------------------------------------------------------------------ helpers

    def _at(self, camera: str, frame: int | None, t_s: float | None) -> None:
        self._now = (frame, t_s)
        if frame is not None:
            self.rec.set_time("frame", sequence=int(frame))
            self._last_frame[camera] = int(frame)
        if t_s is not None:
            self.rec.set_time("log_time", duration=float(t_s))

    def _scalar(self, path: str, value: float) -> None:
        """Queue one scalar row at the current (frame, log_time); rows go out as columns (see flush_series)."""
        rows = self._pending.get(path)
        if rows is None:
            rows = self._pending[path] = ([], [], [])
        rows[0].append(self._now[0])
        rows[1].append(self._now[1])
        rows[2].append(value)

    def flush_series(self) -> None:
        """Send the queued scalar rows, one ``send_columns`` per series (a row per frame, same timelines)."""
        pending, self._pending = self._pending, {}
        self._pending_frames = 0
        indexes: dict[tuple, list] = {}  # series logged by the same frames share their index columns
        for path, (frames, times, values) in pending.items():
            key = (tuple(frames), tuple(times))
            index = indexes.get(key)
            if index is None:
                ns = np.round(np.asarray(times, dtype=np.float64) * 1e9).astype(np.int64).astype("timedelta64[ns]")
                index = indexes[key] = [rr.TimeColumn("frame", sequence=np.asarray(frames, dtype=np.int64)),
                                        rr.TimeColumn("log_time", duration=ns)]
            self.rec.send_columns(
                path,
                indexes=index,
                columns=[rr.components.ScalarBatch(np.asarray(values, dtype=np.float64)).described(_SCALAR_DESCR).partition()],
            )

    def _style(self, path: str, name: str, color, width: float = 1.5) -> None:
        if path not in self._styled:
            self.rec.log(path, rr.SeriesLines(names=name, colors=color, widths=width), static=True)
            self._styled.add(path)

    def _offset_series(self, camera: str, group: str, values) -> None:
        if values is None:
            return
        vals = np.asarray(values, dtype=np.float64).reshape(-1)
        width = 2.5 if group == "truth" else 1.5
        for axis, v in zip(AXES, vals):
            if not math.isfinite(v):
                continue
            path = series_path(camera, group, axis)
            color = GROUP_COLORS.get(group, (152, 223, 138) if group.endswith("near") else GROUP_COLORS["level"])
            self._style(path, f"{group} {axis} ({AXIS_UNITS[axis]})", color, width)
            self._scalar(path, float(v))

    # ------------------------------------------------------------------ public API

    def log_camera(self, camera: str, K, T_nominal, image_size: tuple[int, int]) -> None:
        """Static calibration of one camera at ``/world/{camera}``: its pose inv(T) in the ego frame and a Pinhole."""
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        T = np.asarray(T_nominal, dtype=np.float64).reshape(4, 4)
        width, height = int(image_size[0]), int(image_size[1])
        rot_cam_to_ego = T[:3, :3].T
        self.rec.log(
            f"/world/{entity_path_part(camera)}",
            rr.Transform3D(translation=-rot_cam_to_ego @ T[:3, 3], mat3x3=rot_cam_to_ego),
            rr.Pinhole(image_from_camera=K, resolution=[width, height], camera_xyz=rr.ViewCoordinates.RDF,
                       image_plane_distance=5.0),
            static=True,
        )
        self._calibration[camera] = (K.copy(), T.copy(), (width, height))

    def _ensure_camera(self, camera: str, K, T_nominal, image_size) -> tuple[np.ndarray, np.ndarray]:
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        T = np.asarray(T_nominal, dtype=np.float64).reshape(4, 4)
        known = self._calibration.get(camera)
        size = (int(image_size[0]), int(image_size[1]))
        if known is None or known[2] != size or not np.array_equal(known[0], K) or not np.array_equal(known[1], T):
            self.log_camera(camera, K, T, size)
        return K, T

    def _project_boxes(self, boxes: np.ndarray, K: np.ndarray, T_near: np.ndarray, T_far: np.ndarray,
                       boundary_m: float | None, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Image line segments (M, 2, 2) of the boxes' edges and the index of the box of each segment (M,)."""
        corners = box_corners(boxes)  # (N, 8, 3)
        far = np.ones(len(boxes), dtype=bool) if boundary_m is None else np.hypot(boxes[:, 0], boxes[:, 1]) >= boundary_m
        T = np.where(far[:, None, None], T_far[None], T_near[None])  # (N, 4, 4)
        uv, _, front = project(corners, K, T, min_depth_m=_MIN_DEPTH_M)
        seg = uv[:, _EDGES]  # (N, E, 2, 2)
        ok = front[:, _EDGES].all(-1)
        # Drop segments entirely far outside the image (numerically huge after near-plane projection).
        lim = 4.0 * max(image_size)
        ok &= (np.abs(seg) < lim).all(axis=(-1, -2))
        owner = np.broadcast_to(np.arange(len(boxes))[:, None], ok.shape)
        return seg[ok].astype(np.float32), owner[ok]

    def log_frame(
        self,
        camera: str,
        frame: int,
        t_s: float,
        image_bytes: bytes | None,
        media_type: str,
        K,
        T_nominal,
        image_size: tuple[int, int],
        near,
        far,
        boundaries_m,
        detections: dict | None,
        truth_offset=None,
        truth_boxes=None,
        level: dict[str, np.ndarray] | None = None,
        model_near=None,
        model_far=None,
    ) -> None:
        """One camera frame: image, detections (2D overlay and 3D boxes), ground truth, offset and boundary series.

        ``near``/``far``/``truth_offset``/``level[...]`` are (6,) display units (deg, m); ``near``/``far`` may be None
        for a frame the model did not process. ``model_near``/``model_far``: RECO's own offsets when ``near``/``far``
        come from another estimator (series ``offsets/reco_near`` and ``offsets/reco_far``; the detections are
        drawn with them, the poses the model compensated with). ``level`` is the tracked persistent level (a (6,) array or a one-entry dict go to ``offsets/level``; a dict of several, e.g. near and
        far levels, to ``offsets/level_{key}``). ``detections``: ``boxes_3d`` (N, 7) ego frame ``x, y, z(centre), w, h, l, yaw``,
        ``scores`` (N,), ``classes`` (N,) class names.
        """
        K, T = self._ensure_camera(camera, K, T_nominal, image_size)
        size = (int(image_size[0]), int(image_size[1]))
        self._at(camera, frame, t_s)
        base = f"/cameras/{entity_path_part(camera)}"
        if image_bytes is not None:
            self.rec.log(f"{base}/image", rr.EncodedImage(contents=image_bytes, media_type=media_type))

        b = None if boundaries_m is None else np.asarray(boundaries_m, dtype=np.float64).reshape(-1)
        if detections is not None:
            boxes = np.asarray(detections.get("boxes_3d", np.zeros((0, 7))), dtype=np.float64).reshape(-1, 7)
            scores = np.asarray(detections.get("scores", np.zeros(len(boxes))), dtype=np.float64).reshape(-1)
            classes = detections.get("classes")
            classes = ["Car"] * len(boxes) if classes is None else [str(c) for c in classes]
            colors = _class_colors(classes)
            if len(boxes):
                box_near, box_far = (near, far) if model_near is None else (model_near, model_far)
                T_near = apply_offset(T, offset_from_display(box_near)) if box_near is not None else T
                T_far = apply_offset(T, offset_from_display(box_far)) if box_far is not None else T_near
                seg, owner = self._project_boxes(boxes, K, T_near, T_far, None if b is None or not b.size else b[0], size)
                strip_colors = colors[owner]
            else:
                seg, strip_colors = np.zeros((0, 2, 2), np.float32), np.zeros((0, 3), np.uint8)
            self.rec.log(f"{base}/image/detections", [
                _segments_batch(seg),
                rr.components.ColorBatch(strip_colors).described(_STRIP_COLORS_DESCR),
                rr.components.RadiusBatch(-1.5).described(_STRIP_RADII_DESCR),
            ])
            self.rec.log(
                f"/world/detections/{entity_path_part(camera)}",
                rr.Boxes3D(
                    centers=boxes[:, :3], half_sizes=boxes[:, [5, 3, 4]] * 0.5, quaternions=_yaw_quaternions(boxes[:, 6]),
                    colors=colors, labels=[f"{c} {s:.2f}" for c, s in zip(classes, scores)], fill_mode="MajorWireframe",
                ),
            )
        if truth_boxes is not None:
            gt = np.asarray(truth_boxes, dtype=np.float64).reshape(-1, 7)
            self.rec.log(
                f"/world/ground_truth/{entity_path_part(camera)}",
                rr.Boxes3D(centers=gt[:, :3], half_sizes=gt[:, [5, 3, 4]] * 0.5, quaternions=_yaw_quaternions(gt[:, 6]),
                           colors=np.tile(np.array(TRUTH_BOX_COLOR, np.uint8), (len(gt), 1)), fill_mode="MajorWireframe"),
            )

        self._offset_series(camera, "near", near)
        self._offset_series(camera, "far", far)
        self._offset_series(camera, "truth", truth_offset)
        self._offset_series(camera, "reco_near", model_near)
        self._offset_series(camera, "reco_far", model_far)
        if level is not None:
            for group, values in _level_groups(level):
                self._offset_series(camera, group, values)
        if b is not None:
            names = ["boundary_m"] if b.size == 1 else [f"boundary_{i + 1}_m" for i in range(b.size)]
            for name, v in zip(names, b):
                if math.isfinite(v):
                    path = f"{base}/{name}"
                    self._style(path, name.replace("_m", " (m)"), (148, 103, 189))
                    self._scalar(path, float(v))
        self._pending_frames += 1
        if self._pending_frames >= self.series_batch_frames:
            self.flush_series()
        self._frames_since_flush += 1
        if self.stream_flush_frames and self._frames_since_flush >= self.stream_flush_frames:
            self._flush_stream()

    def _wait_written(self, viewer_timeout_s: float) -> None:
        """Block until the SDK has written what was logged: an .rrd file without limit, a viewer at most
        ``viewer_timeout_s`` (the SDK raises when it takes longer)."""
        self.rec.flush(timeout_sec=viewer_timeout_s if self.sink_used != "rrd" else 1e38)

    def _flush_stream(self) -> None:
        """Wait until the SDK has written what was logged (a viewer at most :data:`_STREAM_FLUSH_TIMEOUT_S`)."""
        self._frames_since_flush = 0
        try:
            self._wait_written(_STREAM_FLUSH_TIMEOUT_S)
        except Exception as exc:  # noqa: BLE001 - a slow viewer must not stop the replay
            text = f"the Rerun stream to {self.url or self.sink_used} lags: {exc}"
            if text not in self.warnings:
                self.warnings.append(text)

    def log_maps(self, camera: str, frame: int, t_s: float, maps: dict[str, np.ndarray], grid, max_m: float = 2.0) -> None:
        """Displacement maps (H, W) metres (rows along ego x, columns along ego y, as
        :func:`reco_monitor.displacement.displacement_maps`) as DepthImages at ``/cameras/{entity_path_part(camera)}/bev/{name}``.

        Shown as seen from above: forward (+x) up, left (+y) left, one pixel per grid cell; viridis over the fixed
        range 0..``max_m`` metres (hovering reads metres). NaN (undefined) cells are left empty.
        """
        self._at(camera, frame, t_s)
        for name, arr in maps.items():
            img = np.ascontiguousarray(np.asarray(arr, dtype=np.float32)[::-1, ::-1])
            self.rec.log(
                f"/cameras/{entity_path_part(camera)}/bev/{name}",
                rr.DepthImage(img, meter=1.0, colormap="viridis", depth_range=[0.0, float(max_m)]),
            )

    def log_gate_profile(self, camera: str, frame: int, t_s: float, ranges_m, weights) -> None:
        """Region weights (R, k) over ground range (R,) metres as bar charts at ``/cameras/{entity_path_part(camera)}/gate/{region}``
        (``near``/``far`` for k = 2, ``region_{j}`` otherwise)."""
        self._at(camera, frame, t_s)
        r = np.asarray(ranges_m, dtype=np.float64).reshape(-1)
        w = np.asarray(weights, dtype=np.float64).reshape(len(r), -1)
        k = w.shape[1]
        names = ["near", "far"] if k == 2 else [f"region_{j}" for j in range(k)]
        for j, name in enumerate(names):
            color = GROUP_COLORS.get(name, (148, 103, 189))
            self.rec.log(f"/cameras/{entity_path_part(camera)}/gate/{name}", rr.BarChart(w[:, j], abscissa=r, color=color))

    def log_event(self, camera: str, t_s: float, level: str, text: str, frame: int | None = None) -> None:
        """A text event (``INFO`` | ``WARN`` | ``ERROR``) at ``/cameras/{entity_path_part(camera)}/events``; it is placed on the
        ``frame`` timeline at ``frame`` or else at the camera's last logged frame."""
        if frame is None:
            frame = self._last_frame.get(camera)
        self._at(camera, frame, t_s)
        self.rec.log(f"/cameras/{entity_path_part(camera)}/events", rr.TextLog(str(text), level=str(level)))

    def blueprint(self, cameras: list[str], max_m: float = 2.0, map_names: tuple[str, ...] = MAP_NAMES,
                  max_boundaries: int = 4) -> rrb.Blueprint:
        """The default layout: one tab per camera (image + detections, BEV maps, yaw/pitch/roll/tz series with truth
        and level, boundary, events) beside a 3D world view."""
        tabs = []
        for cam in cameras:
            base = f"/cameras/{entity_path_part(cam)}"

            def series(axis: str, cam=cam) -> rrb.TimeSeriesView:
                leaf = f"{axis}_{AXIS_UNITS[axis]}"
                return rrb.TimeSeriesView(
                    origin=f"/cameras/{entity_path_part(cam)}/offsets", name=f"{axis} ({AXIS_UNITS[axis]})",
                    contents=[f"$origin/{g}/{leaf}" for g in SERIES_GROUPS + ("level_near", "level_far")],
                )

            bev = rrb.Horizontal(*[
                rrb.Spatial2DView(origin=f"{base}/bev/{m}", name=f"{m} (m, 0-{max_m:g})") for m in map_names
            ])
            tabs.append(rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(origin=f"{base}/image", name=f"{cam} image"),
                    rrb.Vertical(
                        bev,
                        rrb.Horizontal(
                            rrb.BarChartView(origin=f"{base}/gate", name="gate weights over range (m)"),
                            rrb.TimeSeriesView(origin=base, name="boundary (m)", contents=["$origin/boundary_m"] + [
                                f"$origin/boundary_{i}_m" for i in range(1, max_boundaries + 1)]),
                        ),
                    ),
                    column_shares=[3, 2],
                ),
                rrb.Horizontal(series("yaw"), series("pitch"), series("roll"), series("tz")),
                rrb.TextLogView(origin=f"{base}/events", name=f"{cam} events"),
                row_shares=[5, 3, 1],
                name=cam,
            ))
        camera_tabs = rrb.Tabs(*tabs) if tabs else rrb.Spatial3DView(origin="/world")
        return rrb.Blueprint(
            rrb.Horizontal(camera_tabs, rrb.Spatial3DView(origin="/world", name="world (ego frame)"), column_shares=[3, 1]),
            collapse_panels=False,
        )

    def send_blueprint(self, cameras: list[str], max_m: float = 2.0, map_names: tuple[str, ...] = MAP_NAMES,
                       max_boundaries: int = 4) -> None:
        """Send :meth:`blueprint` (the layout the viewer opens with)."""
        self.rec.send_blueprint(self.blueprint(list(cameras), max_m=max_m, map_names=map_names,
                                               max_boundaries=max_boundaries))

    def flush(self) -> None:
        """Send the queued series and flush the stream."""
        self.flush_series()
        self.rec.flush()

    def close(self) -> None:
        """Flush and disconnect (the .rrd is complete afterwards). Idempotent; a network sink that went away is
        recorded in :attr:`warnings`, not raised."""
        if self._closed:
            return
        self._closed = True
        try:
            self.flush_series()
            self._wait_written(_CLOSE_TIMEOUT_S)
        except RuntimeError as exc:
            self.warnings.append(f"flushing the Rerun stream to {self.url or self.sink_used} failed: {exc}")
        finally:
            self.rec.disconnect()

    def __enter__(self) -> "RerunLogger":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

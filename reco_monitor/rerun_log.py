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

__all__ = ["RerunSink", "RerunLogger", "SINK_KINDS", "SERIES_NAMES", "series_path", "find_viewer_binary",
           "build_blueprint", "tab_names", "CameraGeometry", "clip_segments"]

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
#: Line widths (points): the tracked level stands out, RECO's own offsets (when another estimator feeds the
#: tracker) stay behind the estimator's near / far, episodes are drawn as thick spans.
GROUP_WIDTHS: dict[str, float] = {"near": 1.5, "far": 1.5, "truth": 2.0, "level": 3.0, "reco_near": 0.75,
                                  "reco_far": 0.75}
BAND_COLOR = (214, 39, 40)
BAND_WIDTH = 1.0
EPISODE_COLORS: dict[str, tuple[int, int, int]] = {"persistent": (214, 39, 40), "transient": (148, 103, 189)}
EPISODE_WIDTH = 7.0
#: BEV cells without data (outside the image, behind the camera): a neutral grey that viridis never takes.
NO_DATA_RGBA = (128, 128, 128, 255)
#: The mask layer's opacity: stacked images default to 0.5 (grey over yellow reads khaki); at exactly 1 the viewer
#: draws the layer opaque and its transparent pixels black, so just under 1 (alpha still blends).
NO_DATA_OPACITY = 0.99
#: The colour-scale legend of the BEV maps: pixels along the scale, its height in pixels, and tick spacing (m).
SCALE_PIXELS, SCALE_HEIGHT_PX, SCALE_TICK_M = 200, 14, 0.5
#: The 3D view's eye: this far behind and above the first camera (m), looking at the ground this far ahead.
EYE_BEHIND_M, EYE_ABOVE_M, EYE_LOOK_AHEAD_M = 15.0, 10.0, 40.0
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


def clip_segments(seg: np.ndarray, width: float, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Clip (M, 2, 2) pixel segments to the image ``[0, width] x [0, height]`` (Liang-Barsky, vectorised).

    Returns the clipped segments (K, 2, 2) and the (M,) mask of the segments kept (those with a part inside):
    an overlay never reaches outside the image, so the image view is not zoomed out to show it.
    """
    seg = np.asarray(seg, dtype=np.float64).reshape(-1, 2, 2)
    p0, d = seg[:, 0], seg[:, 1] - seg[:, 0]
    t0, t1 = np.zeros(len(seg)), np.ones(len(seg))
    keep = np.ones(len(seg), dtype=bool)
    # each border: p * t <= q keeps the point inside (left, right, top, bottom)
    for p, q in ((-d[:, 0], p0[:, 0]), (d[:, 0], width - p0[:, 0]), (-d[:, 1], p0[:, 1]), (d[:, 1], height - p0[:, 1])):
        parallel = p == 0
        keep &= ~(parallel & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(parallel, 0.0, q / np.where(parallel, 1.0, p))
        t0 = np.where(~parallel & (p < 0), np.maximum(t0, r), t0)
        t1 = np.where(~parallel & (p > 0), np.minimum(t1, r), t1)
    keep &= t0 <= t1
    out = np.stack([p0 + t0[:, None] * d, p0 + t1[:, None] * d], axis=1)
    return out[keep], keep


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


# ----------------------------------------------------------------------------- the layout

#: What the lines of the offset plots are (their legends are hidden: ten series would cover the data).
PLOT_KEY = """**Offset plots** (hover a line for its name and value)

- blue **near**, orange **far**: the estimator's offsets; pale thin: RECO's own (when fused / homography)
- thick green **level**: the tracked persistent level; grey: ground truth
- thin red: the **tolerance band** around the reference (reference +- threshold)
- thick red span: a **persistent episode** (drift) at its level; thick purple: a **transient** one (jitter)

**BEV maps**: ground displacement in metres (viridis, scale below them); grey: no data (outside the view)"""

OVERVIEW_TAB, WORLD_TAB = "overview", "world (3D)"


@dataclass(frozen=True)
class CameraGeometry:
    """What the layout needs of a camera: its image size (width, height) px, its centre (3,) m and its optical
    axis (3,) unit vector, both in the ego frame (z up)."""

    image_size: tuple[int, int]
    centre_m: tuple[float, float, float]
    forward: tuple[float, float, float]

    @classmethod
    def from_extrinsic(cls, T_nominal, image_size) -> "CameraGeometry":
        """From the ego -> camera extrinsic (4, 4) (camera axes RDF, z forward)."""
        T = np.asarray(T_nominal, dtype=np.float64).reshape(4, 4)
        rot_cam_to_ego = T[:3, :3].T
        return cls((int(image_size[0]), int(image_size[1])), tuple(-rot_cam_to_ego @ T[:3, 3]),
                   tuple(rot_cam_to_ego[:, 2]))

    def eye(self) -> rrb.EyeControls3D:
        """An eye :data:`EYE_BEHIND_M` behind and :data:`EYE_ABOVE_M` above the camera, looking along its
        heading at the ground :data:`EYE_LOOK_AHEAD_M` ahead of it: over the area the BEV maps cover."""
        c, f = np.asarray(self.centre_m), np.asarray(self.forward)
        heading = np.array([f[0], f[1], 0.0])
        heading = heading / np.linalg.norm(heading) if np.linalg.norm(heading) > 1e-6 else np.array([1.0, 0, 0])
        position = c - EYE_BEHIND_M * heading + np.array([0.0, 0.0, EYE_ABOVE_M])
        target = np.array([c[0], c[1], 0.0]) + EYE_LOOK_AHEAD_M * heading
        return rrb.EyeControls3D(position=position.tolist(), look_target=target.tolist(), eye_up=[0.0, 0.0, 1.0])


def tab_names(cameras: list[str]) -> list[str]:
    """The blueprint's tabs in order: an overview for several cameras, one tab per camera, the 3D world."""
    return ([OVERVIEW_TAB] if len(cameras) > 1 else []) + list(cameras) + [WORLD_TAB]


def _offset_plot(base: str, axis: str, name: str | None = None) -> rrb.TimeSeriesView:
    """One axis of a camera's offsets: the series, the band and the episode spans, legend hidden."""
    leaf = f"{axis}_{AXIS_UNITS[axis]}"
    groups = SERIES_GROUPS + ("level_near", "level_far", "band_low", "band_high")
    return rrb.TimeSeriesView(
        origin=f"{base}/offsets", name=name or f"{axis} ({AXIS_UNITS[axis]})",
        contents=[f"$origin/{g}/{leaf}" for g in groups] + [f"$origin/episodes/{leaf}/**"],
        plot_legend=rrb.PlotLegend(visible=False),
    )


def _camera_tab(cam: str, geometry: CameraGeometry | None, max_m: float, map_names: tuple[str, ...],
                max_boundaries: int) -> rrb.Vertical:
    """Image and detections with the BEV maps and their scale; the offsets; the events, the key, gate and
    boundary. Row heights: the events list gets a quarter of the tab (about ten rows in a 1000 px window)."""
    base = f"/cameras/{entity_path_part(cam)}"
    bounds = None
    if geometry is not None:
        w, h = geometry.image_size
        bounds = rrb.VisualBounds2D(x_range=[0.0, float(w)], y_range=[0.0, float(h)])
    maps = rrb.Vertical(
        rrb.Horizontal(*[rrb.Spatial2DView(origin=f"{base}/bev/{m}", name=f"{m} (m)") for m in map_names]),
        rrb.Spatial2DView(origin=f"{base}/bev_scale", name=f"scale: 0-{max_m:g} m (grey: no data)",
                          visual_bounds=rrb.VisualBounds2D(x_range=[-12.0, SCALE_PIXELS + 12.0],
                                                           y_range=[-2.0, SCALE_HEIGHT_PX + 10.0])),
        row_shares=[4, 1],
    )
    return rrb.Vertical(
        rrb.Horizontal(rrb.Spatial2DView(origin=f"{base}/image", name=f"{cam} image", visual_bounds=bounds), maps,
                       column_shares=[3, 2]),
        rrb.Horizontal(*[_offset_plot(base, a) for a in ("yaw", "pitch", "roll", "tz")]),
        rrb.Horizontal(
            rrb.TextLogView(origin=f"{base}/events", name=f"{cam} events"),
            rrb.TextDocumentView(origin=f"{base}/key", name="key"),
            rrb.Vertical(
                rrb.BarChartView(origin=f"{base}/gate", name="gate weights over range (m)",
                                 plot_legend=rrb.PlotLegend(visible=False)),
                rrb.TimeSeriesView(origin=base, name="boundary (m)", plot_legend=rrb.PlotLegend(visible=False),
                                   contents=["$origin/boundary_m"] + [f"$origin/boundary_{i}_m"
                                                                      for i in range(1, max_boundaries + 1)]),
            ),
            column_shares=[5, 3, 2],
        ),
        row_shares=[4, 3, 2.4],
        name=cam,
    )


def _overview_tab(cameras: list[str]) -> rrb.Horizontal:
    """Each camera's verdict and tracked levels side by side (angles and translations apart: deg and m)."""
    columns = []
    for cam in cameras:
        base = f"/cameras/{entity_path_part(cam)}"
        levels = ("level", "level_near", "level_far", "band_low", "band_high")

        def plot(axes: tuple[str, ...], unit: str, base=base, cam=cam) -> rrb.TimeSeriesView:
            leaves = [f"{a}_{AXIS_UNITS[a]}" for a in axes]
            return rrb.TimeSeriesView(origin=f"{base}/offsets", name=f"{cam} levels ({unit})",
                                      contents=[f"$origin/{g}/{leaf}" for g in levels for leaf in leaves],
                                      plot_legend=rrb.PlotLegend(corner="LeftTop"))

        columns.append(rrb.Vertical(
            rrb.TextDocumentView(origin=f"{base}/verdict", name=f"{cam} verdict"),
            plot(("roll", "pitch", "yaw"), "deg"), plot(("tx", "ty", "tz"), "m"),
            rrb.TextLogView(origin=f"{base}/events", name=f"{cam} events"),
            row_shares=[1, 2, 2, 2],
        ))
    return rrb.Horizontal(*columns, name=OVERVIEW_TAB)


def build_blueprint(cameras: list[str], geometry: dict[str, CameraGeometry] | None = None, *, max_m: float = 2.0,
                    map_names: tuple[str, ...] = MAP_NAMES, max_boundaries: int = 4,
                    active_tab: int | str | None = None) -> rrb.Blueprint:
    """The layout, the same in the native and the web viewer: the tabs of :func:`tab_names` (``active_tab`` the
    one shown first, by index or name; default the first). ``geometry``: per camera (the name given here), for
    the image view's bounds (the image fills its panel) and the 3D view's eye (behind the first known camera)."""
    geometry = geometry or {}
    tabs: list = []
    if len(cameras) > 1:
        tabs.append(_overview_tab(cameras))
    tabs += [_camera_tab(cam, geometry.get(cam), max_m, map_names, max_boundaries) for cam in cameras]
    first = next((geometry[c] for c in cameras if c in geometry), None)
    tabs.append(rrb.Spatial3DView(origin="/world", name=WORLD_TAB, eye_controls=first.eye() if first else None))
    if isinstance(active_tab, str):
        active_tab = tab_names(cameras).index(active_tab)
    return rrb.Blueprint(rrb.Tabs(*tabs, active_tab=active_tab), collapse_panels=True)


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
        self._frame_times: dict[str, tuple[list[float], list[int]]] = {}  # per camera: logged (t_s, frame)
        self._masks: dict[str, np.ndarray] = {}  # per BEV map entity: the no-data mask last sent
        self._scales: set[str] = set()  # cameras whose BEV colour scale is logged
        self._episodes_logged: dict[str, int] = {}  # per camera: episode spans logged so far
        self._blueprint_pending: dict | None = None  # send_blueprint's arguments until a calibration is known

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
        width = GROUP_WIDTHS.get(group, GROUP_WIDTHS["level"])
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
        self._send_pending_blueprint()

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
        """Image line segments (M, 2, 2) of the boxes' edges, clipped to the image, and the index of the box of
        each segment (M,)."""
        corners = box_corners(boxes)  # (N, 8, 3)
        far = np.ones(len(boxes), dtype=bool) if boundary_m is None else np.hypot(boxes[:, 0], boxes[:, 1]) >= boundary_m
        T = np.where(far[:, None, None], T_far[None], T_near[None])  # (N, 4, 4)
        uv, _, front = project(corners, K, T, min_depth_m=_MIN_DEPTH_M)
        seg = uv[:, _EDGES]  # (N, E, 2, 2)
        ok = front[:, _EDGES].all(-1)
        # Drop segments entirely far outside the image (numerically huge after near-plane projection).
        lim = 4.0 * max(image_size)
        ok &= (np.abs(seg) < lim).all(axis=(-1, -2))
        owner = np.broadcast_to(np.arange(len(boxes))[:, None], ok.shape)[ok]
        clipped, inside = clip_segments(seg[ok], image_size[0], image_size[1])
        return clipped.astype(np.float32), owner[inside]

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
        times, frames = self._frame_times.setdefault(camera, ([], []))
        times.append(float(t_s))
        frames.append(int(frame))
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
        range 0..``max_m`` metres (hovering reads metres). NaN (undefined) cells would be drawn by the viewer in
        the colormap's maximum colour, so they are covered by ``bev/{name}/no_data``: an RGBA image, grey
        (:data:`NO_DATA_RGBA`) where the map is NaN and transparent elsewhere, nearly opaque (:data:`NO_DATA_OPACITY`), sent again only when the mask
        changes. The colour scale (``/cameras/{c}/bev_scale``, static) is logged with the first maps.
        """
        self._at(camera, frame, t_s)
        base = f"/cameras/{entity_path_part(camera)}"
        self._log_scale(camera, max_m)
        for name, arr in maps.items():
            img = np.ascontiguousarray(np.asarray(arr, dtype=np.float32)[::-1, ::-1])
            path = f"{base}/bev/{name}"
            self.rec.log(path, rr.DepthImage(img, meter=1.0, colormap="viridis", depth_range=[0.0, float(max_m)]))
            mask = ~np.isfinite(img)
            last = self._masks.get(path)
            if last is None or last.shape != mask.shape or not np.array_equal(last, mask):
                rgba = np.zeros(mask.shape + (4,), np.uint8)
                rgba[mask] = NO_DATA_RGBA
                self.rec.log(f"{path}/no_data", rr.Image(rgba, color_model="RGBA", draw_order=10.0, opacity=NO_DATA_OPACITY))
                self._masks[path] = mask

    def _log_scale(self, camera: str, max_m: float) -> None:
        """The BEV maps' colour scale, once per camera (static): 0..``max_m`` metres left to right as a DepthImage
        strip (the maps' colormap and range) with a labelled tick every :data:`SCALE_TICK_M` metres below it."""
        if camera in self._scales:
            return
        self._scales.add(camera)
        path = f"/cameras/{entity_path_part(camera)}/bev_scale"
        ramp = np.tile(np.linspace(0.0, float(max_m), SCALE_PIXELS, dtype=np.float32), (SCALE_HEIGHT_PX, 1))
        self.rec.log(path, rr.DepthImage(ramp, meter=1.0, colormap="viridis", depth_range=[0.0, float(max_m)]),
                     static=True)
        ticks = np.arange(0.0, float(max_m) + 1e-9, SCALE_TICK_M)
        x = ticks / float(max_m) * (SCALE_PIXELS - 1) + 0.5
        labels = [f"{v:g} m" + ("+" if i == len(ticks) - 1 else "") for i, v in enumerate(ticks)]
        self.rec.log(f"{path}/ticks", rr.Points2D(np.stack([x, np.full_like(x, SCALE_HEIGHT_PX + 2.0)], 1),
                                                  radii=1.5, colors=(40, 40, 40), labels=labels,
                                                  show_labels=True), static=True)

    def _frame_at(self, camera: str, t_s: float) -> int | None:
        """The camera's frame logged last at or before ``t_s`` (its first frame before that), None without any."""
        times, frames = self._frame_times.get(camera, ([], []))
        if not times:
            return None
        i = int(np.searchsorted(np.asarray(times), float(t_s), side="right")) - 1
        return frames[min(max(i, 0), len(frames) - 1)]

    def _send_points(self, path: str, camera: str, times_s, values) -> None:
        """A few scalar points of one series at the given log times (and the frames logged then)."""
        times_s = [float(t) for t in times_s]
        frames = [self._frame_at(camera, t) for t in times_s]
        if any(f is None for f in frames):
            frames = [0] * len(times_s)
        ns = np.round(np.asarray(times_s) * 1e9).astype(np.int64).astype("timedelta64[ns]")
        self.rec.send_columns(path, indexes=[rr.TimeColumn("frame", sequence=np.asarray(frames, np.int64)),
                                             rr.TimeColumn("log_time", duration=ns)],
                              columns=[rr.components.ScalarBatch(np.asarray(values, np.float64))
                                       .described(_SCALAR_DESCR).partition()])

    def log_tolerance_band(self, camera: str, start_s: float, end_s: float, reference, half_width) -> None:
        """The tolerance band of one calibration segment, ``reference +- half_width`` per axis ((6,) display units,
        deg / m) from ``start_s`` to ``end_s`` seconds: series ``offsets/band_low/{leaf}`` and
        ``offsets/band_high/{leaf}``, thin red lines in each offset plot (a level outside them is an excursion)."""
        ref = np.asarray(reference, dtype=np.float64).reshape(-1)
        hw = np.asarray(half_width, dtype=np.float64).reshape(-1)
        for axis, r, h in zip(AXES, ref, hw):
            if not (math.isfinite(r) and math.isfinite(h)):
                continue
            for group, value in (("band_low", r - h), ("band_high", r + h)):
                path = series_path(camera, group, axis)
                self._style(path, f"tolerance band {axis} ({AXIS_UNITS[axis]})", BAND_COLOR, BAND_WIDTH)
                self._send_points(path, camera, (start_s, end_s), (value, value))

    def log_episode(self, camera: str, kind: str, axis: str, start_s: float, end_s: float, value: float) -> None:
        """One episode as a span in the ``axis`` offset plot: a thick line at ``value`` (display units: the
        reference plus the episode's level) from ``start_s`` to ``end_s`` seconds (the end of the log while it is
        open), at ``offsets/episodes/{leaf}/{kind}_{n}`` (red persistent, purple transient)."""
        n = self._episodes_logged.get(camera, 0)
        self._episodes_logged[camera] = n + 1
        leaf = f"{axis}_{AXIS_UNITS[axis]}"
        path = f"/cameras/{entity_path_part(camera)}/offsets/episodes/{leaf}/{kind}_{n}"
        self._style(path, f"{kind} episode {axis} ({AXIS_UNITS[axis]})",
                    EPISODE_COLORS.get(kind, EPISODE_COLORS["transient"]), EPISODE_WIDTH)
        self._send_points(path, camera, (start_s, end_s), (value, value))

    def log_verdict(self, camera: str, verdict: str, lines: list[str] | tuple[str, ...] = ()) -> None:
        """The camera's verdict (``healthy`` | ``jitter`` | ``drift`` | ``unknown``) and a few lines of detail as a static
        markdown document at ``/cameras/{c}/verdict`` (the overview tab shows it beside the levels)."""
        text = "\n".join([f"## {camera}: **{verdict}**", ""] + [f"- {line}" for line in lines])
        self.rec.log(f"/cameras/{entity_path_part(camera)}/verdict", rr.TextDocument(text, media_type="text/markdown"),
                     static=True)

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
                  max_boundaries: int = 4, active_tab: int | str | None = None) -> rrb.Blueprint:
        """:func:`build_blueprint` with the calibrations logged so far (the image bounds and the 3D eye)."""
        geometry = {cam: CameraGeometry.from_extrinsic(T, size) for cam, (_, T, size) in self._calibration.items()}
        return build_blueprint(list(cameras), geometry, max_m=max_m, map_names=map_names,
                               max_boundaries=max_boundaries, active_tab=active_tab)

    def send_blueprint(self, cameras: list[str], max_m: float = 2.0, map_names: tuple[str, ...] = MAP_NAMES,
                       max_boundaries: int = 4) -> None:
        """Send :meth:`blueprint` (the layout the viewer opens with) and each camera's plot key.

        The layout needs a calibration (image bounds, the 3D eye behind the camera): sent at once when one is
        known, else with the first :meth:`log_camera` (or at :meth:`flush` / :meth:`close` if none comes). One
        blueprint per recording: a second one would be a second layout to choose from.
        """
        self._blueprint_pending = {"cameras": list(cameras), "max_m": max_m, "map_names": map_names,
                                   "max_boundaries": max_boundaries}
        for cam in cameras:
            self.rec.log(f"/cameras/{entity_path_part(cam)}/key", rr.TextDocument(PLOT_KEY, media_type="text/markdown"),
                         static=True)
        if self._calibration:
            self._send_pending_blueprint()

    def _send_pending_blueprint(self) -> None:
        if self._blueprint_pending is not None:
            args, self._blueprint_pending = self._blueprint_pending, None
            self.rec.send_blueprint(self.blueprint(**args))

    def flush(self) -> None:
        """Send the queued series (and a blueprint still waiting for a calibration) and flush the stream."""
        self._send_pending_blueprint()
        self.flush_series()
        self.rec.flush()

    def close(self) -> None:
        """Flush and disconnect (the .rrd is complete afterwards). Idempotent; a network sink that went away is
        recorded in :attr:`warnings`, not raised."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send_pending_blueprint()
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

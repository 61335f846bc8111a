"""Read MCAP logs of roadside cameras: real recorders' logs and the simulator's.

What is read (see :mod:`reco_monitor.logs.schemas`; the fields of each message: :mod:`reco_monitor.logs.messages`):

* cameras are the image channels (``foxglove.CompressedImage`` protobuf or JSON,
  ``sensor_msgs/msg/CompressedImage`` CDR); a camera's name is the frame id of its images;
* intrinsics: ``foxglove.CameraCalibration`` / ``sensor_msgs/msg/CameraInfo`` with that frame id;
* nominal extrinsic: ``foxglove.FrameTransform(s)`` / ``tf2_msgs/msg/TFMessage`` whose child frame is the
  camera (parent normally ``ego``). As in tf and Foxglove the transform is the pose of the camera in the
  parent frame, ``C`` (camera -> ego); the extrinsic handed on is ``T = inv(C)`` (ego -> camera);
* ground truth, when present: ``/ground_truth/<camera>/offset`` (JSON, degrees / metres, episodes) and
  ``/ground_truth/<camera>/boxes`` (``foxglove.SceneUpdate``, protobuf or JSON).

Each image is paired with the latest calibration and transform at or before its log time (equal times
count, whatever their order in the file) and with the ground truth of exactly its log time. Frames are
yielded lazily in log-time order; memory does not grow with the log (at most a couple of chunks are held).

An image that comes before the first calibration (or transform) of its camera is still yielded, with
``status`` "no_calibration" (or "no_transform") and ``usable`` False; ``decode()`` refuses it. A camera whose
calibration or transform never appears is a :class:`LogError` at open time. A calibration with nonsense
intrinsics (not finite, focal length <= 0 or above ``validation.MAX_FOCAL_PX``, principal point far outside
the image, image size 0 or above the image limits) is in force like any other, and its frames carry the
reason as their status (``usable`` False), so one broken camera does not stop the others.

Damage (see :mod:`reco_monitor.logs.salvage`): a log whose summary is missing or unreadable (a recorder that
died) is read linearly record by record; every complete chunk before the damage is used, then reading stops
and a warning is recorded in ``reader.warnings`` with the bytes lost (``lost_bytes``) and, since the summary
is gone, frames lost unknown (``lost_frames`` None). A chunk that fails to decompress or fails its CRC is
treated the same way (with a summary the frames not read are counted). Garbage, empty files, files without
an image channel, and cameras without any calibration raise :class:`LogError`, a ``ValueError`` with a
one-line message naming the file.

Bounds on hostile logs (:class:`~reco_monitor.logs.types.ReaderLimits`, ``open_log(limits=...)``):

* an image whose header declares more than 16384 px a side or 64 Mpixel is not decoded: status
  "image_too_large";
* a chunk that declares more than 1 GiB uncompressed is damage, refused before it is decompressed (a summary
  whose chunks declare so is not used: the file is scanned up to that chunk);
* at most 10,000 transforms of one tf message are read; the rest are counted in ``ignored_transforms``.
"""

from __future__ import annotations

import io
import math
import os
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import cv2
from mcap.reader import FOOTER_SIZE, SeekingReader
from mcap.records import Channel, Message, Schema

from reco_monitor.logs import schemas as S
from reco_monitor.logs.messages import (
    Decoders,
    boxes_from_scene,
    calibration_fields,
    distortion_fields,
    extrinsic_from_pose,
    image_fields,
    image_header_size,
    offset_truth,
    transform_items,
)
from reco_monitor.logs.salvage import DAMAGE_ERRORS, MAGIC, LinearScan, read_chunk_problem
from reco_monitor.logs.types import (
    DEFAULT_LIMITS,
    STATUS_BAD_DISTORTION,
    STATUS_IMAGE_TOO_LARGE,
    STATUS_NO_CALIBRATION,
    STATUS_NO_TRANSFORM,
    STATUS_OK,
    STATUS_UNKNOWN_DISTORTION_MODEL,
    CameraInfo,
    ChannelInfo,
    GroundTruth,
    LogError,
    LogFrame,
    ReaderLimits,
    short_error,
)
from reco.lenses import Lens, LensError, UnknownDistortionModel, lens_from_calibration
from reco_monitor.validation import intrinsics_problem

__all__ = [
    "LogError",
    "ChannelInfo",
    "CameraInfo",
    "GroundTruth",
    "LogFrame",
    "LogReader",
    "ReaderLimits",
    "open_log",
    "STATUS_OK",
    "STATUS_NO_CALIBRATION",
    "STATUS_NO_TRANSFORM",
    "STATUS_IMAGE_TOO_LARGE",
]

_UNIT_QUATERNION_TOL = 1e-2  # |norm - 1| beyond this is not a rotation (float32 senders stay far below)


@dataclass
class _Cal:
    t_ns: int
    K: np.ndarray
    size: tuple[int, int]
    problem: str | None = None  # why its intrinsics cannot be used (a validation.INTRINSICS_REASONS), or None
    lens: Lens | None = None  # its distortion (None: a pinhole); K is then the undistorted camera matrix
    lens_K: np.ndarray | None = None  # the message's K (of the distorted image), with a lens
    distortion: str = "none"  # what info shows: the lens, "none", or why it cannot be used


@dataclass
class _Tf:
    t_ns: int
    T: np.ndarray
    parent: str


class LogReader:
    """A log opened by :func:`open_log`; iterate its frames with :meth:`iter_frames`.

    Attributes:
        path: the file.  file_size: bytes.
        used_summary: the MCAP summary (index) was used; False when the file had to be scanned.
        scanned: the whole file was read once at open time (no usable summary).
        start_ns, end_ns: first and last message log time (whole log).  duration_s: their difference.
        channels: every channel (:class:`ChannelInfo`).  cameras: the selected cameras (:class:`CameraInfo`).
        all_cameras: every camera in the log.
        warnings: one-line warnings (damage, skipped messages), in the order they were found.
        lost_bytes: bytes after the damage that could not be used (None: no damage or unknown).
        lost_frames: images not read because of damage (None: no damage, or unknown without a summary).
        damaged: whether damage was found.
        limits: the bounds on images, chunks and transforms this reader keeps to (:class:`ReaderLimits`).
        ignored_transforms: transforms beyond ``limits.max_transforms_per_message`` in one message, not read.
        frames_yielded, frames_unusable: counts of the last :meth:`iter_frames` run.
    """

    def __init__(self, path: Path, camera: str | None, topic: str | None, start_s: float | None,
                 end_s: float | None, limits: ReaderLimits = DEFAULT_LIMITS):
        self.path = path
        self.name = path.name
        self.limits = limits
        self.ignored_transforms = 0
        self._truncated_messages: set[tuple[int, int]] = set()
        self.warnings: list[str] = []
        self.lost_bytes: int | None = None
        self.lost_frames: int | None = None
        self.damaged = False
        self.frames_yielded = 0
        self.frames_unusable = 0
        self.undecodable_messages = 0
        self._metadata: dict[str, dict[str, str]] = {}
        self._warned: set[str] = set()
        self._summary = None
        self._open(camera, topic, start_s, end_s)

    # ------------------------------------------------------------------ public

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def has_ground_truth(self) -> bool:
        return any(c.has_ground_truth for c in self.cameras)

    @property
    def metadata_names(self) -> list[str]:
        return list(self._metadata)

    def metadata(self, name: str) -> dict[str, str] | None:
        """A metadata record by name (e.g. "scenario"), or None."""
        return self._metadata.get(name)

    @property
    def scenario_text(self) -> str | None:
        """The scenario TOML stored by the simulator, if any."""
        record = self._metadata.get("scenario")
        return None if record is None else record.get("toml")

    def camera(self, name: str) -> CameraInfo:
        for cam in self.all_cameras:
            if cam.name == name:
                return cam
        raise KeyError(name)

    def iter_frames(self) -> Iterator[LogFrame]:
        """Yield the selected cameras' frames in the time window, lazily, in log-time order."""
        self.frames_yielded = 0
        self.frames_unusable = 0
        with open(self.path, "rb") as f:
            if self.used_summary:
                yield from self._frames(self._summary_messages(f))
            else:
                yield from self._frames(self._scan_messages(f))

    def __enter__(self) -> "LogReader":
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def __repr__(self) -> str:
        return (f"LogReader({self.name!r}, cameras={[c.name for c in self.cameras]}, duration_s={self.duration_s:.1f}, "
                f"summary={self.used_summary}, warnings={len(self.warnings)})")

    # ------------------------------------------------------------------ opening

    def _seeking(self, f: io.BufferedReader) -> SeekingReader:
        f.seek(0)  # the constructor checks the magic at the current position
        reader = SeekingReader(f, validate_crcs=True)
        if self._summary is not None:
            reader._summary = self._summary  # the summary read at open time (saves re-reading the footer)
        return reader

    def _fail(self, problem: str) -> LogError:
        return LogError(f"{self.path}: {problem}")

    def _warn(self, text: str) -> None:
        if text not in self._warned:
            self._warned.add(text)
            self.warnings.append(text)

    def _open(self, camera: str | None, topic: str | None, start_s: float | None, end_s: float | None) -> None:
        try:
            self.file_size = self.path.stat().st_size
        except OSError as exc:
            raise self._fail(f"cannot read: {exc.strerror or exc}") from None
        if self.path.is_dir():
            raise self._fail("is a folder, not an MCAP file")
        if self.file_size == 0:
            raise self._fail("empty file (0 bytes), not an MCAP log")
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
            if len(head) < len(MAGIC):
                raise self._fail(f"too short to be an MCAP log ({self.file_size} bytes)")
            if head != MAGIC:
                raise self._fail("not an MCAP file (bad magic bytes at the start)")
            summary = self._read_summary(f)
            if summary is not None:
                self._open_with_summary(f, summary)
            else:
                self._open_by_scanning(f)
        self._select(camera, topic)
        self._resolve_window(start_s, end_s)

    def _read_summary(self, f: io.BufferedReader) -> Any:
        if self.file_size < len(MAGIC) * 2 + FOOTER_SIZE:
            return None
        f.seek(self.file_size - len(MAGIC))
        if f.read(len(MAGIC)) != MAGIC:
            return None  # no closing magic: the recording was cut short
        try:
            f.seek(0)
            summary = SeekingReader(f).get_summary()
        except DAMAGE_ERRORS as exc:
            self._warn(f"{self.name}: the summary (index) is unreadable ({short_error(exc)}); the file was scanned")
            return None
        if summary is None or not summary.chunk_indexes:
            return None  # no summary or unchunked messages: a linear read is what the reader would do anyway
        if any(ci.chunk_start_offset + ci.chunk_length > self.file_size for ci in summary.chunk_indexes):
            self._warn(f"{self.name}: the summary points past the end of the file; the file was scanned")
            return None
        bound = self.limits.max_chunk_uncompressed_bytes
        for ci in summary.chunk_indexes:  # the index's declared size, then the record's own (a few bytes each)
            problem = (f"a chunk declares {ci.uncompressed_size:,} bytes uncompressed, above the limit of {bound:,}"
                       if ci.uncompressed_size > bound else read_chunk_problem(f, ci.chunk_start_offset, bound))
            if problem is not None:
                self._warn(f"{self.name}: {problem} (at byte {ci.chunk_start_offset:,}); the summary was not "
                           f"used and the file was scanned up to that chunk")
                return None
        return summary

    def _open_with_summary(self, f: io.BufferedReader, summary: Any) -> None:
        self.used_summary, self.scanned = True, False
        self._summary = summary
        stats = summary.statistics
        counts = dict(stats.channel_message_counts) if stats is not None else None
        if stats is not None and stats.message_count > 0:
            self.start_ns, self.end_ns = stats.message_start_time, stats.message_end_time
        else:
            self.start_ns = min(ci.message_start_time for ci in summary.chunk_indexes)
            self.end_ns = max(ci.message_end_time for ci in summary.chunk_indexes)
        self._schemas = dict(summary.schemas)
        self._channels = dict(summary.channels)
        self._counts = counts
        reader = self._seeking(f)
        try:
            for record in reader.iter_metadata():
                self._metadata[record.name] = dict(record.metadata)
        except DAMAGE_ERRORS as exc:
            self._warn(f"{self.name}: metadata unreadable ({short_error(exc)})")
        self._classify_channels()
        decoders = Decoders()

        def first_messages(topics: Sequence[str]) -> Iterator[tuple[Schema | None, Channel, Message]]:
            try:
                yield from self._seeking(f).iter_messages(topics=list(topics))
            except DAMAGE_ERRORS as exc:
                self._warn(f"{self.name}: damaged data while looking for cameras ({short_error(exc)})")

        for channel in self._image_channels:
            for schema, ch, message in first_messages([channel.topic]):
                self._note_first_image(decoders, schema, ch, message)
                break
        # Calibration and transforms: read their channels until every camera has one (normally the first chunk).
        needed_cal = {frame_id for frame_id, _, _ in self._first_images.values()}
        needed_tf = set(needed_cal)
        for schema, ch, message in first_messages([c.topic for c in self._calibration_channels]):
            self._note_calibration(decoders, schema, ch, message)
            if needed_cal <= set(self._first_cal):
                break
        for schema, ch, message in first_messages([c.topic for c in self._transform_channels]):
            self._note_transform(decoders, schema, ch, message)
            if needed_tf <= set(self._first_tf):
                break
        self._make_cameras()

    def _open_by_scanning(self, f: io.BufferedReader) -> None:
        self.used_summary, self.scanned = False, True
        scan = LinearScan(f, self.file_size, self.limits.max_chunk_uncompressed_bytes)
        decoders = Decoders()
        counts: dict[int, int] = defaultdict(int)
        start_ns = end_ns = None
        self._first_images: dict[int, tuple[str, str, tuple[int, int] | None]] = {}
        self._first_cal: dict[str, tuple[str, _Cal]] = {}
        self._first_tf: dict[str, tuple[str, str, _Tf]] = {}
        for schema, channel, message in scan.messages():
            counts[channel.id] += 1
            start_ns = message.log_time if start_ns is None else min(start_ns, message.log_time)
            end_ns = message.log_time if end_ns is None else max(end_ns, message.log_time)
            name = schema.name if schema is not None else ""
            if name in S.IMAGE_SCHEMAS:
                if channel.id not in self._first_images:
                    self._note_first_image(decoders, schema, channel, message)
            elif name in S.CALIBRATION_SCHEMAS:
                self._note_calibration(decoders, schema, channel, message)
            elif name in S.TRANSFORM_SCHEMAS:
                self._note_transform(decoders, schema, channel, message)
        # Message counts are exact for what could be read (the scan read it all).
        self._schemas, self._channels, self._counts = scan.schemas, scan.channels, dict(counts)
        for record in scan.metadata:
            self._metadata[record.name] = dict(record.metadata)
        self.start_ns = start_ns if start_ns is not None else 0
        self.end_ns = end_ns if end_ns is not None else self.start_ns
        self._scan_damage = scan.damage if not scan.finished else None
        f.seek(max(self.file_size - len(MAGIC), 0))
        closed = f.read(len(MAGIC)) == MAGIC
        if self._scan_damage is not None:
            d = self._scan_damage
            self.damaged = True
            self.lost_bytes = self.file_size - d.offset
            if d.clean_end:
                self._warn(f"{self.name}: the recording was not closed: it ends at byte {d.offset:,} without its "
                           f"summary; nothing after the last complete record, but how many frames were lost is "
                           f"unknown")
            else:
                salvaged = (f"; {d.salvaged} complete messages recovered from the chunk cut there"
                            if d.salvaged else "")
                self._warn(f"{self.name}: truncated or damaged at byte {d.offset:,} of {self.file_size:,} "
                           f"({d.reason}): {self.lost_bytes:,} bytes after the last complete record{salvaged}; "
                           f"the summary is missing, so how many frames were lost is unknown")
        elif not closed:
            # The data section is complete (its end record was read); only the summary after it is cut.
            self.damaged = True
            self.lost_bytes = self.file_size - scan.last_good_offset
            self.lost_frames = 0
            self._warn(f"{self.name}: truncated in its summary (index) at byte {self.file_size:,}: every message "
                       f"was read (the data section is complete); {self.lost_bytes:,} bytes of summary unused")
        self._classify_channels()
        self._make_cameras()

    # ------------------------------------------------------------------ discovery helpers

    def _classify_channels(self) -> None:
        self._image_channels: list[Channel] = []
        self._calibration_channels: list[Channel] = []
        self._transform_channels: list[Channel] = []
        self._gt_channels: dict[tuple[str, str], Channel] = {}
        self.channels: list[ChannelInfo] = []
        if not hasattr(self, "_first_images"):
            self._first_images = {}
            self._first_cal = {}
            self._first_tf = {}
        for cid in sorted(self._channels):
            ch = self._channels[cid]
            schema = self._schemas.get(ch.schema_id)
            name = schema.name if schema is not None else ""
            count = None if self._counts is None else int(self._counts.get(cid, 0))
            self.channels.append(ChannelInfo(ch.topic, name, schema.encoding if schema else "", ch.message_encoding,
                                             count))
            if name in S.IMAGE_SCHEMAS:
                self._image_channels.append(ch)
            elif name in S.CALIBRATION_SCHEMAS:
                self._calibration_channels.append(ch)
            elif name in S.TRANSFORM_SCHEMAS:
                self._transform_channels.append(ch)
            gt = S.parse_ground_truth_topic(ch.topic)
            if gt is not None:
                self._gt_channels[gt] = ch
        if not self._image_channels:
            known = ", ".join(sorted(S.IMAGE_SCHEMAS))
            if self.damaged:
                raise self._fail(f"truncated at byte {self.file_size - (self.lost_bytes or 0):,} before any "
                                 f"complete image: no image channel ({known}) in what can be read")
            raise self._fail(f"no image channel ({known}) among its {len(self._channels)} channels")

    def _decode_or_warn(self, decoders: Decoders, schema: Schema | None, channel: Channel, data: bytes) -> Any:
        try:
            return decoders.decode(schema, channel, data)
        except Exception as exc:  # any decoder failure is one bad message, not a bad log
            self.undecodable_messages += 1
            self._warn(f"{self.name}: messages on {channel.topic} could not be decoded ({short_error(exc)}); skipped")
            return None

    def _note_first_image(self, decoders: Decoders, schema: Schema | None, channel: Channel, message: Message) -> None:
        msg = self._decode_or_warn(decoders, schema, channel, message.data)
        if msg is None:
            return
        frame_id, fmt, data = image_fields(msg)
        declared = image_header_size(data)
        if self.limits.image_too_large(declared):  # reported as it is, never decoded
            self._first_images[channel.id] = (frame_id, fmt, declared)
            return
        size = None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_8 if fmt == "jpeg" else cv2.IMREAD_COLOR)
        if img is not None:
            full = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if fmt == "jpeg" else img
            size = (int(full.shape[1]), int(full.shape[0])) if full is not None else None
        self._first_images[channel.id] = (frame_id, fmt, size)

    def _note_calibration(self, decoders: Decoders, schema: Schema | None, channel: Channel, message: Message) -> None:
        msg = self._decode_or_warn(decoders, schema, channel, message.data)
        if msg is None:
            return
        cal = self._calibration_from(msg, channel, message.log_time)
        if cal is not None and cal[0] not in self._first_cal:
            self._first_cal[cal[0]] = (channel.topic, cal[1])

    def _note_transform(self, decoders: Decoders, schema: Schema | None, channel: Channel, message: Message) -> None:
        msg = self._decode_or_warn(decoders, schema, channel, message.data)
        if msg is None:
            return
        for child, tf in self._transforms_from(msg, channel, message.log_time):
            if child not in self._first_tf:
                self._first_tf[child] = (channel.topic, schema.name if schema is not None else "", tf)

    def _calibration_from(self, msg: Any, channel: Channel, t_ns: int) -> tuple[str, _Cal] | None:
        try:
            frame_id, width, height, K = calibration_fields(msg)
        except (TypeError, ValueError) as exc:
            self._warn(f"{self.name}: a calibration on {channel.topic} is malformed ({short_error(exc)}); skipped")
            return None
        size = (width, height)
        problem = intrinsics_problem(K, None if size == (0, 0) else size, self.limits.max_image_side_px)
        if problem is not None:
            self._warn(f"{self.name}: a calibration on {channel.topic} for {frame_id!r} is nonsense ({problem}); "
                       f"the frames it applies to are skipped")
            return frame_id, _Cal(t_ns, K, size, problem)
        return frame_id, self._with_lens(msg, channel, frame_id, _Cal(t_ns, K, size))

    def _with_lens(self, msg: Any, channel: Channel, frame_id: str, cal: _Cal) -> _Cal:
        """The calibration with its distortion: a lens to undo, a rectified camera matrix ``P``, or a problem."""
        try:
            model, D, P = distortion_fields(msg)
            lens = lens_from_calibration(model, D)
        except UnknownDistortionModel as exc:
            cal.problem, cal.distortion = STATUS_UNKNOWN_DISTORTION_MODEL, str(exc)
        except (LensError, TypeError, ValueError) as exc:  # LensError: a count or value its model refuses
            cal.problem, cal.distortion = STATUS_BAD_DISTORTION, short_error(exc) if not isinstance(
                exc, LensError) else str(exc)
        else:
            camera_K = cal.K
            if P is not None and not np.array_equal(P, cal.K):
                if intrinsics_problem(P, None if cal.size == (0, 0) else cal.size,
                                      self.limits.max_image_side_px) is None:
                    camera_K = P  # a rectified image (no lens), or the lens undone to P as image_proc does
                else:
                    self._warn(f"{self.name}: a calibration on {channel.topic} for {frame_id!r} has a nonsense "
                               f"projection matrix P; its K is used")
            if lens is not None:
                cal.lens, cal.lens_K, cal.distortion = lens, cal.K, lens.describe()
            elif camera_K is not cal.K:
                cal.distortion = "none (rectified image: P is the camera matrix)"
            cal.K = camera_K
        if cal.problem is not None:
            self._warn(f"{self.name}: a calibration on {channel.topic} for {frame_id!r}: {cal.distortion}; "
                       f"the frames it applies to are skipped ({cal.problem})")
        return cal

    def _transforms_from(self, msg: Any, channel: Channel, t_ns: int) -> list[tuple[str, _Tf]]:
        out = []
        try:
            items, ignored = transform_items(msg, self.limits.max_transforms_per_message)
        except (TypeError, ValueError) as exc:
            self._warn(f"{self.name}: a transform on {channel.topic} is malformed ({short_error(exc)}); skipped")
            return out
        if ignored and (channel.id, t_ns) not in self._truncated_messages:  # counted once per message
            self._truncated_messages.add((channel.id, t_ns))
            self.ignored_transforms += ignored
            self._warn(f"{self.name}: transform messages on {channel.topic} hold more than "
                       f"{self.limits.max_transforms_per_message:,} transforms; the rest are ignored")
        for parent, child, t, q in items:
            if not np.all(np.isfinite(t)) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
                self._warn(f"{self.name}: transform {parent} -> {child} on {channel.topic} has an unset or invalid "
                           f"rotation; skipped")
                continue
            if abs(float(np.linalg.norm(q)) - 1.0) > _UNIT_QUATERNION_TOL:
                # not a rotation: normalising would hide a broken calibration source
                self._warn(f"{self.name}: transform {parent} -> {child} on {channel.topic} has a rotation that is "
                           f"not a unit quaternion (norm {np.linalg.norm(q):.3f}); skipped")
                continue
            out.append((child, _Tf(t_ns, extrinsic_from_pose(t, q), parent)))
        return out

    def _make_cameras(self) -> None:
        cameras: list[CameraInfo] = []
        names: set[str] = set()
        for ch in self._image_channels:
            frame_id, fmt, size = self._first_images.get(ch.id, ("", "", None))
            if ch.id not in self._first_images and self._counts is not None and self._counts.get(ch.id, 0) == 0:
                continue  # a declared image channel without any message
            name = frame_id or ch.topic.strip("/").split("/")[0] or ch.topic
            if name in names:
                name = ch.topic
            names.add(name)
            schema = self._schemas[ch.schema_id]
            encoding = {"protobuf": "protobuf", "json": "json", "cdr": "ros2"}.get(ch.message_encoding,
                                                                                  ch.message_encoding)
            cam = CameraInfo(name=name, frame_id=frame_id, image_topic=ch.topic, image_schema=schema.name,
                             encoding=encoding, image_count=None if self._counts is None else self._counts.get(ch.id, 0),
                             image_format=fmt, image_size=size)
            cam.calibration_topics = tuple(c.topic for c in self._calibration_channels)
            cam.transform_topics = tuple(c.topic for c in self._transform_channels)
            if frame_id in self._first_cal:
                topic, cal = self._first_cal[frame_id]
                cam.calibration_topics = (topic,) + tuple(t for t in cam.calibration_topics if t != topic)
                cam.K, cam.calibration_size = cal.K, cal.size
                cam.lens, cam.lens_K, cam.distortion = cal.lens, cal.lens_K, cal.distortion
                cam.first_calibration_s = (cal.t_ns - self.start_ns) / 1e9
                cam.calibration_count = self._count_topic(topic)
            if frame_id in self._first_tf:
                topic, schema_name, tf = self._first_tf[frame_id]
                cam.transform_topics = (topic,) + tuple(t for t in cam.transform_topics if t != topic)
                cam.T_nominal, cam.parent_frame = tf.T, tf.parent
                cam.first_transform_s = (tf.t_ns - self.start_ns) / 1e9
                cam.transform_source = f"{topic} ({schema_name})"
                cam.transform_count = self._count_topic(topic)
            gt_offset = self._gt_channels.get((frame_id, "offset"))
            gt_boxes = self._gt_channels.get((frame_id, "boxes"))
            cam.offset_topic = gt_offset.topic if gt_offset is not None else None
            cam.boxes_topic = gt_boxes.topic if gt_boxes is not None else None
            cameras.append(cam)
        if not cameras:
            raise self._fail("its image channels hold no image")
        self._found_cameras = cameras

    def _count_topic(self, topic: str) -> int | None:
        if self._counts is None:
            return None
        return sum(int(self._counts.get(cid, 0)) for cid, ch in self._channels.items() if ch.topic == topic)

    def _select(self, camera: str | None, topic: str | None) -> None:
        # With a summary, calibration/transforms were only read until every camera had one: finish the job
        # here only for cameras still missing one (reading their channels to the end, an error path).
        self.all_cameras = list(self._found_cameras)
        selected = self.all_cameras
        if topic is not None:
            selected = [c for c in selected if c.image_topic == topic]
            if not selected:
                topics = ", ".join(c.image_topic for c in self.all_cameras)
                raise self._fail(f"no image topic {topic!r} (image topics: {topics})")
        if camera is not None:
            selected = [c for c in selected if camera in (c.name, c.frame_id)]
            if not selected:
                names = ", ".join(c.name for c in self.all_cameras)
                raise self._fail(f"no camera {camera!r} (cameras: {names})")
        for cam in selected:
            if cam.K is None:
                if not self._calibration_channels:
                    raise self._fail(f"camera {cam.name!r} ({cam.image_topic}) has no calibration: no "
                                     f"foxglove.CameraCalibration or sensor_msgs/msg/CameraInfo channel")
                raise self._fail(f"camera {cam.name!r} ({cam.image_topic}) has no calibration: no "
                                 f"CameraCalibration/CameraInfo with frame_id {cam.frame_id!r}")
            if cam.T_nominal is None:
                raise self._fail(f"camera {cam.name!r} ({cam.image_topic}) has no extrinsic: no FrameTransform/"
                                 f"TFMessage from {S.EGO_FRAME!r} to {cam.frame_id!r}")
            if cam.parent_frame != S.EGO_FRAME:
                self._warn(f"{self.name}: the transform of camera {cam.name!r} has parent {cam.parent_frame!r}, "
                           f"not {S.EGO_FRAME!r}; it is taken as the camera's ground frame")
        self.cameras = selected

    def _resolve_window(self, start_s: float | None, end_s: float | None) -> None:
        if start_s is not None and not math.isfinite(start_s):
            raise self._fail(f"start {start_s} s is not a number")
        if end_s is not None and not math.isfinite(end_s):
            raise self._fail(f"end {end_s} s is not a number")
        if start_s is not None and end_s is not None and end_s <= start_s:
            raise self._fail(f"the end of the window ({end_s:g} s) is not after its start ({start_s:g} s)")
        self.start_s, self.end_s = start_s, end_s
        self._window_start_ns = None if not start_s or start_s <= 0 else self.start_ns + int(round(start_s * 1e9))
        self._window_end_ns = None if end_s is None else self.start_ns + int(round(end_s * 1e9))

    # ------------------------------------------------------------------ iteration

    def _topics(self) -> tuple[list[str], list[str], list[str]]:
        images = [c.image_topic for c in self.cameras]
        frame_ids = {c.frame_id for c in self.cameras}
        state = sorted({ch.topic for ch in self._calibration_channels + self._transform_channels})
        gt = sorted({ch.topic for (cam, _), ch in self._gt_channels.items() if cam in frame_ids})
        return images, state, gt

    def _summary_messages(self, f: io.BufferedReader) -> Iterator[tuple[Schema | None, Channel, Message] | None]:
        """Messages through the index: state priming (latest calibration/transform before the window), then the window."""
        images, state, gt = self._topics()
        start, end = self._window_start_ns, self._window_end_ns
        if start is not None and state:
            needed = {c.frame_id for c in self.cameras}
            have_cal: set[str] = set()
            have_tf: set[str] = set()
            primed: list[tuple[Schema | None, Channel, Message]] = []
            decoders = Decoders()
            reader = self._seeking(f)
            try:
                # Newest first: stop as soon as each camera has its latest calibration and transform.
                for schema, channel, message in reader.iter_messages(topics=state, ending_before=start, reverse=True):
                    primed.append((schema, channel, message))
                    self._prime_bookkeeping(decoders, schema, channel, message, have_cal, have_tf)
                    if needed <= have_cal and needed <= have_tf:
                        break
            except DAMAGE_ERRORS as exc:
                self._damage_in_summary_mode(f, exc, None)
            yield from reversed(primed)
        reader = self._seeking(f)
        iterator = reader.iter_messages(topics=images + state + gt, starting_at=start, ending_before=end)
        last_ns = None
        while True:
            try:
                item = next(iterator)
            except StopIteration:
                return
            except DAMAGE_ERRORS as exc:
                self._damage_in_summary_mode(f, exc, last_ns)
                yield None  # tells the consumer that reading stopped at damage
                return
            last_ns = item[2].log_time
            yield item

    def _prime_bookkeeping(self, decoders: Decoders, schema: Schema | None, channel: Channel, message: Message,
                           have_cal: set[str], have_tf: set[str]) -> None:
        msg = self._decode_or_warn(decoders, schema, channel, message.data)
        if msg is None:
            return
        name = schema.name if schema else ""
        if name in S.CALIBRATION_SCHEMAS:
            cal = self._calibration_from(msg, channel, message.log_time)
            if cal is not None:
                have_cal.add(cal[0])
        elif name in S.TRANSFORM_SCHEMAS:
            for child, _ in self._transforms_from(msg, channel, message.log_time):
                have_tf.add(child)

    def _damage_in_summary_mode(self, f: io.BufferedReader, exc: BaseException, last_ns: int | None) -> None:
        self.damaged = True
        summary = self._summary
        chunks = sorted(summary.chunk_indexes, key=lambda ci: (ci.message_start_time, ci.chunk_start_offset))
        bad = next((ci for ci in chunks if last_ns is None or ci.message_start_time > last_ns), None)
        if bad is not None:
            tail = max(ci.chunk_start_offset + ci.chunk_length for ci in chunks)
            self.lost_bytes = tail - bad.chunk_start_offset
            where = f"at byte {bad.chunk_start_offset:,}"
        else:
            where = "near the end"
        self._pending_summary_damage = (where, short_error(exc))

    def _scan_messages(self, f: io.BufferedReader) -> Iterator[tuple[Schema | None, Channel, Message] | None]:
        images, state, gt = self._topics()
        image_set, state_set, gt_set = set(images), set(state), set(gt)
        start, end = self._window_start_ns, self._window_end_ns
        scan = LinearScan(f, self.file_size, self.limits.max_chunk_uncompressed_bytes)
        for schema, channel, message in scan.messages():
            t = message.log_time
            if end is not None and t >= end:
                break  # released in log-time order: nothing later is in the window
            topic = channel.topic
            if topic in state_set:
                yield schema, channel, message  # state is needed from the start, whatever the window
            elif (topic in image_set or topic in gt_set) and (start is None or t >= start):
                yield schema, channel, message
        if scan.damage is not None and not scan.finished and not scan.damage.clean_end:
            yield None

    def _frames(self, messages: Iterator[tuple[Schema | None, Channel, Message] | None]) -> Iterator[LogFrame]:
        decoders = Decoders()
        images = {c.image_topic: c for c in self.cameras}
        by_frame = {c.frame_id: c for c in self.cameras}
        start = self._window_start_ns
        cal: dict[str, _Cal] = {}
        tf: dict[str, _Tf] = {}
        gt_offset: dict[str, tuple[int, Any]] = {}
        gt_boxes: dict[str, tuple[int, Any]] = {}
        pending: list[tuple[CameraInfo, Message, Schema | None, Channel]] = []
        counters: dict[str, int] = defaultdict(int)
        self._pending_summary_damage = None
        expected = None
        if self.used_summary and self._counts is not None and start is None and self._window_end_ns is None:
            expected = sum(int(c.image_count or 0) for c in self.cameras)
        yielded_images = 0

        def flush() -> Iterator[LogFrame]:
            for cam, message, schema, channel in pending:
                msg = self._decode_or_warn(decoders, schema, channel, message.data)
                if msg is None:
                    continue
                _, fmt, data = image_fields(msg)
                frame = self._make_frame(cam, message.log_time, channel.topic, data, fmt, counters[cam.name],
                                         cal.get(cam.frame_id), tf.get(cam.frame_id), gt_offset.get(cam.frame_id),
                                         gt_boxes.get(cam.frame_id))
                counters[cam.name] += 1
                self.frames_yielded += 1
                if not frame.usable:
                    self.frames_unusable += 1
                yield frame
            pending.clear()

        for item in messages:
            if item is None:
                break
            schema, channel, message = item
            if pending and message.log_time > pending[0][1].log_time:
                yield from flush()
            topic = channel.topic
            if topic in images:
                if start is None or message.log_time >= start:
                    pending.append((images[topic], message, schema, channel))
                    yielded_images += 1
                continue
            gt = S.parse_ground_truth_topic(topic)
            if gt is not None:
                msg = self._decode_or_warn(decoders, schema, channel, message.data)
                if msg is not None:
                    (gt_offset if gt[1] == "offset" else gt_boxes)[gt[0]] = (message.log_time, msg)
                continue
            name = schema.name if schema is not None else ""
            if name in S.CALIBRATION_SCHEMAS:
                msg = self._decode_or_warn(decoders, schema, channel, message.data)
                got = None if msg is None else self._calibration_from(msg, channel, message.log_time)
                if got is not None and got[0] in by_frame:
                    cal[got[0]] = got[1]
            elif name in S.TRANSFORM_SCHEMAS:
                msg = self._decode_or_warn(decoders, schema, channel, message.data)
                if msg is not None:
                    for child, value in self._transforms_from(msg, channel, message.log_time):
                        if child in by_frame:
                            tf[child] = value
        yield from flush()
        if self._pending_summary_damage is not None:
            where, reason = self._pending_summary_damage
            if expected is not None:
                self.lost_frames = max(expected - yielded_images, 0)
                frames = f"{self.lost_frames} of {expected} frames not read"
            else:
                frames = "frames after it in the window not read (how many is unknown)"
            bytes_part = f", {self.lost_bytes:,} bytes of data after it unused" if self.lost_bytes is not None else ""
            self._warn(f"{self.name}: damaged chunk {where} ({reason}); reading stopped there: {frames}{bytes_part}")

    def _make_frame(self, cam: CameraInfo, t_ns: int, topic: str, data: bytes, fmt: str, index: int,
                    cal: _Cal | None, tf: _Tf | None, offset: tuple[int, Any] | None,
                    boxes: tuple[int, Any] | None) -> LogFrame:
        status = STATUS_OK if cal is not None and tf is not None else (
            STATUS_NO_CALIBRATION if cal is None else STATUS_NO_TRANSFORM)
        if status == STATUS_OK and cal is not None and cal.problem is not None:
            status = cal.problem
        elif status == STATUS_OK and self.limits.image_too_large(image_header_size(data)):
            status = STATUS_IMAGE_TOO_LARGE
        truth = None
        if offset is not None and offset[0] == t_ns:
            try:
                off, episodes, frame_index = offset_truth(offset[1])
                box_arrays = boxes_from_scene(boxes[1]) if boxes is not None and boxes[0] == t_ns else None
                truth = GroundTruth(off, episodes, frame_index, box_arrays)
            except (KeyError, TypeError, ValueError) as exc:
                self._warn(f"{self.name}: ground truth of {cam.name!r} is malformed ({short_error(exc)}); ignored")
        elif boxes is not None and boxes[0] == t_ns:
            truth = GroundTruth(None, (), None, boxes_from_scene(boxes[1]))
        return LogFrame(
            camera=cam.name, index=index, t_s=(t_ns - self.start_ns) / 1e9, log_time_ns=t_ns, topic=topic, data=data,
            format=fmt, K=None if cal is None else cal.K.copy(), image_size=None if cal is None else cal.size,
            T_nominal=None if tf is None else tf.T.copy(),
            calibration_t_s=None if cal is None else (cal.t_ns - self.start_ns) / 1e9,
            transform_t_s=None if tf is None else (tf.t_ns - self.start_ns) / 1e9,
            status=status, truth=truth, source=str(self.path),
            lens=None if cal is None else cal.lens, lens_K=None if cal is None or cal.lens_K is None else cal.lens_K.copy(),
        )


def open_log(path: str | os.PathLike, camera: str | None = None, topic: str | None = None,
             start_s: float | None = None, end_s: float | None = None,
             limits: ReaderLimits = DEFAULT_LIMITS) -> LogReader:
    """Open an MCAP log of roadside cameras.

    Args:
        path: the ``.mcap`` file.
        camera: only this camera (its name / frame id).  topic: only the camera of this image topic.
        start_s, end_s: time window in seconds from the log start (``[start_s, end_s)``); only the chunks it
            needs are read (plus the latest calibration and transform before it).
        limits: bounds on image sizes, chunk sizes and transforms per message (:class:`ReaderLimits`).

    Returns:
        a :class:`LogReader`; nothing is held open between calls.

    Raises:
        LogError: not an MCAP log, empty, no image channel, a camera without calibration or extrinsic,
            an unknown camera/topic, or an empty window.
    """
    return LogReader(Path(path), camera, topic, start_s, end_s, limits)
"""Read MCAP logs of roadside cameras: real recorders' logs and the simulator's.

What is read (see :mod:`reco_monitor.logs.schemas`; the fields of each message: :mod:`reco_monitor.logs.messages`):

* cameras are the image channels (``foxglove.CompressedImage`` protobuf or JSON,
  ``sensor_msgs/msg/CompressedImage`` CDR; uncompressed ``foxglove.RawImage`` / ``sensor_msgs/msg/Image``, see
  :mod:`~reco_monitor.logs.raw`; H.264 / H.265 ``foxglove.CompressedVideo``, see :mod:`~reco_monitor.logs.video`:
  one decoder per camera, attached to its frames, frames before the first keyframe have status
  "video_before_keyframe", a window's start decodes from the keyframe before it); a camera's name is the frame
  id of its images;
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

import functools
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
    field_of,
    image_fields,
    image_header_size,
    offset_truth,
    transform_items,
)
from reco_monitor.logs.transforms import Chain, TransformTree, is_static_topic
from reco_monitor.logs.raw import STATUS_UNSUPPORTED_ENCODING, RAW_ENCODINGS, RawLayout, raw_fields, raw_problem
from reco_monitor.logs.video import (
    STATUS_VIDEO_BEFORE_KEYFRAME,
    VIDEO_FORMATS,
    VideoStream,
    first_picture_size,
    is_keyframe,
    video_format,
)
from reco_monitor.logs.salvage import DAMAGE_ERRORS, MAGIC, LinearScan, read_chunk_problem
from reco_monitor.logs.types import (
    DEFAULT_LIMITS,
    STATUS_BAD_DISTORTION,
    STATUS_IMAGE_TOO_LARGE,
    STATUS_NO_CALIBRATION,
    STATUS_NO_TRANSFORM,
    STATUS_NO_TRANSFORM_CHAIN,
    STATUS_OK,
    STATUS_UNKNOWN_DISTORTION_MODEL,
    CameraInfo,
    ChannelInfo,
    GroundTruth,
    LogError,
    LogFrame,
    ReaderLimits,
    camera_named,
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
    "STATUS_OK",
    "STATUS_NO_CALIBRATION",
    "STATUS_NO_TRANSFORM",
    "STATUS_NO_TRANSFORM_CHAIN",
    "STATUS_IMAGE_TOO_LARGE",
]

_UNIT_QUATERNION_TOL = 1e-2  # |norm - 1| beyond this is not a rotation (float32 senders stay far below)
#: With a summary, a video camera's first messages are read up to this many to find its first keyframe (for
#: its image size and ``info``); recorders write one every second or two.
KEYFRAME_SEARCH_MESSAGES = 600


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
    static: bool = False


@dataclass
class _FrameState:
    """What pairing carries from message to message (and from file to file of a bag): the calibrations in
    force, the transform tree, and the frames counted per camera."""

    cal: dict[str, _Cal]
    tree: TransformTree
    counters: dict[str, int]

    @classmethod
    def empty(cls) -> "_FrameState":
        return cls({}, TransformTree(), defaultdict(int))


class LogReader:
    """A log opened by :func:`reco_monitor.logs.open_log`; iterate its frames with :meth:`iter_frames`.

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
                 end_s: float | None, limits: ReaderLimits = DEFAULT_LIMITS, ego_frame: str | None = None,
                 part_of_bag: bool = False):
        self.path = path
        self.name = path.name
        self.limits = limits
        self.ego_frame = ego_frame or None
        self._part_of_bag = part_of_bag  # a file of a bag folder: cameras may get their state from other files
        self._roots: dict[str, str] = {}
        self._bag_start_ns: int | None = None
        self._chain_warned: set[str] = set()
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
        self._awaiting_keyframe: set[int] = set()  # video channels whose first keyframe is not found yet
        self._image_notes: dict[int, str] = {}  # channel id -> what is wrong with its images (for info)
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
        """The camera of this name (KeyError without one)."""
        return camera_named(self.all_cameras, name)

    def iter_frames(self) -> Iterator[LogFrame]:
        """Yield the selected cameras' frames in the time window, lazily, in log-time order."""
        self.frames_yielded = 0
        self.frames_unusable = 0
        yield from self._iter_frames(_FrameState.empty())

    def _iter_frames(self, state: _FrameState) -> Iterator[LogFrame]:
        with open(self.path, "rb") as f:
            if self.used_summary:
                yield from self._frames(self._summary_messages(f, state), state)
            else:
                yield from self._frames(self._scan_messages(f), state)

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
            for seen, (schema, ch, message) in enumerate(first_messages([channel.topic]), 1):
                if self._note_first_image(decoders, schema, ch, message):
                    break
                if seen >= KEYFRAME_SEARCH_MESSAGES:
                    self._no_keyframe(ch, f"no keyframe in its first {seen} frames")
                    break
            else:
                if channel.id in self._awaiting_keyframe:
                    self._no_keyframe(channel, "no keyframe")
        # Calibration and transforms: read their channels until every camera has one (normally the first chunk).
        needed_cal = {frame_id for frame_id, _, _ in self._first_images.values()}
        needed_tf = set(needed_cal)
        for schema, ch, message in first_messages([c.topic for c in self._calibration_channels]):
            self._note_calibration(decoders, schema, ch, message)
            if needed_cal <= set(self._first_cal):
                break
        for schema, ch, message in first_messages([c.topic for c in self._transform_channels]):
            self._note_transform(decoders, schema, ch, message)
            if needed_tf <= set(self._first_tf) and all(
                    isinstance(self._open_chain(frame_id), Chain) for frame_id in needed_tf):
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
        self._open_tree = TransformTree()
        for schema, channel, message in scan.messages():
            counts[channel.id] += 1
            start_ns = message.log_time if start_ns is None else min(start_ns, message.log_time)
            end_ns = message.log_time if end_ns is None else max(end_ns, message.log_time)
            name = schema.name if schema is not None else ""
            if name in S.IMAGE_SCHEMAS:
                if channel.id not in self._first_images or channel.id in self._awaiting_keyframe:
                    self._note_first_image(decoders, schema, channel, message)
            elif name in S.CALIBRATION_SCHEMAS:
                self._note_calibration(decoders, schema, channel, message)
            elif name in S.TRANSFORM_SCHEMAS:
                self._note_transform(decoders, schema, channel, message)
        for cid in list(self._awaiting_keyframe):
            self._no_keyframe(scan.channels[cid], "no keyframe")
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
            self._open_tree = TransformTree()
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

    def _note_first_image(self, decoders: Decoders, schema: Schema | None, channel: Channel, message: Message) -> bool:
        """Note a channel's first image (frame id, format, size); False while a video channel still needs its
        first keyframe (the next message is then tried)."""
        msg = self._decode_or_warn(decoders, schema, channel, message.data)
        if msg is None:
            return True
        name = schema.name if schema is not None else ""
        if name in S.RAW_IMAGE_SCHEMAS or name in S.VIDEO_SCHEMAS:
            return self._note_first_pixels(channel, name, msg)
        frame_id, fmt, data = image_fields(msg)
        declared = image_header_size(data)
        if self.limits.image_too_large(declared):  # reported as it is, never decoded
            self._first_images[channel.id] = (frame_id, fmt, declared)
            return True
        size = None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_8 if fmt == "jpeg" else cv2.IMREAD_COLOR)
        if img is not None:
            full = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if fmt == "jpeg" else img
            size = (int(full.shape[1]), int(full.shape[0])) if full is not None else None
        self._first_images[channel.id] = (frame_id, fmt, size)
        return True

    def _note_first_pixels(self, channel: Channel, schema_name: str, msg: Any) -> bool:
        """:meth:`_note_first_image` of a raw image or video channel."""
        frame_id, fmt, data, layout = _pixels_of(schema_name, msg)
        if layout is not None:
            self._first_images[channel.id] = (frame_id, f"raw {layout.encoding}", layout.size)
            if layout.encoding not in RAW_ENCODINGS:
                self._note_unsupported(channel, frame_id, f"raw image encoding {layout.encoding!r}",
                                       ", ".join(RAW_ENCODINGS))
            return True
        if fmt not in VIDEO_FORMATS:
            self._first_images[channel.id] = (frame_id, fmt, None)
            self._note_unsupported(channel, frame_id, f"video format {fmt!r}", ", ".join(VIDEO_FORMATS))
            return True
        if not is_keyframe(data, fmt):
            self._first_images.setdefault(channel.id, (frame_id, fmt, None))
            self._awaiting_keyframe.add(channel.id)
            return False
        self._awaiting_keyframe.discard(channel.id)
        self._first_images[channel.id] = (frame_id, fmt, first_picture_size(data, fmt))
        return True

    def _note_unsupported(self, channel: Channel, frame_id: str, what: str, supported: str) -> None:
        self._image_notes[channel.id] = f"{what} is not supported"
        self._warn(f"{self.name}: camera {frame_id or channel.topic!r} ({channel.topic}): {what} is not supported "
                   f"(supported: {supported}); its frames are skipped ({STATUS_UNSUPPORTED_ENCODING})")

    def _no_keyframe(self, channel: Channel, what: str) -> None:
        self._awaiting_keyframe.discard(channel.id)
        frame_id = self._first_images.get(channel.id, ("",))[0]
        self._image_notes[channel.id] = what
        if what == "no keyframe":
            self._warn(f"{self.name}: camera {frame_id or channel.topic!r} ({channel.topic}): its video has no "
                       f"keyframe: every frame is skipped ({STATUS_VIDEO_BEFORE_KEYFRAME})")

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
                self._open_tree.add(tf.parent, child, tf.T, tf.t_ns, static=True)  # the first value of each link

    def _open_chain(self, frame_id: str) -> Chain | str:
        """The chain to ``frame_id`` from the first transform of each link (what ``info`` shows)."""
        return self._open_tree.lookup(self._open_tree.root_for(frame_id, self.ego_frame), frame_id)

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
            out.append((child, _Tf(t_ns, extrinsic_from_pose(t, q), parent, is_static_topic(channel.topic))))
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
                             image_format=fmt, image_size=size, image_note=self._image_notes.get(ch.id, ""))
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
                cam.transform_source = f"{topic} ({schema_name})"
                cam.transform_count = self._count_topic(topic)
                chain = self._open_chain(frame_id)
                if isinstance(chain, Chain):
                    cam.T_nominal, cam.parent_frame, cam.transform_chain = chain.T, chain.frames[0], chain.frames
                    cam.first_transform_s = (chain.t_ns - self.start_ns) / 1e9
                    self._roots[frame_id] = chain.frames[0]
                else:
                    cam.parent_frame, cam.transform_problem = tf.parent, chain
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
        if self._part_of_bag:  # the bag selects, and checks calibrations and extrinsics across its files
            self.cameras = selected
            return
        for cam in selected:
            if cam.K is None:
                if not self._calibration_channels:
                    raise self._fail(f"camera {cam.name!r} ({cam.image_topic}) has no calibration: no "
                                     f"foxglove.CameraCalibration or sensor_msgs/msg/CameraInfo channel")
                raise self._fail(f"camera {cam.name!r} ({cam.image_topic}) has no calibration: no "
                                 f"CameraCalibration/CameraInfo with frame_id {cam.frame_id!r}")
            if cam.frame_id not in self._first_tf:
                raise self._fail(f"camera {cam.name!r} ({cam.image_topic}) has no extrinsic: no FrameTransform/"
                                 f"TFMessage from {self.ego_frame or S.EGO_FRAME!r} to {cam.frame_id!r}")
            if cam.transform_problem is not None:  # a per-camera skip: its frames say why
                self._warn_chain(cam, cam.transform_problem)
        self.cameras = selected

    def _warn_chain(self, cam: CameraInfo, reason: str) -> None:
        if cam.name not in self._chain_warned:
            self._chain_warned.add(cam.name)
            self._warn(f"{self.name}: {cam.name}: {reason}; its frames are skipped ({STATUS_NO_TRANSFORM_CHAIN})")

    @property
    def _origin_ns(self) -> int:
        """Log time that ``t_s`` and the window count from: this file's start, or its bag's."""
        return self.start_ns if self._bag_start_ns is None else self._bag_start_ns

    def _resolve_window(self, start_s: float | None, end_s: float | None) -> None:
        if start_s is not None and not math.isfinite(start_s):
            raise self._fail(f"start {start_s} s is not a number")
        if end_s is not None and not math.isfinite(end_s):
            raise self._fail(f"end {end_s} s is not a number")
        if start_s is not None and end_s is not None and end_s <= start_s:
            raise self._fail(f"the end of the window ({end_s:g} s) is not after its start ({start_s:g} s)")
        self.start_s, self.end_s = start_s, end_s
        origin = self._origin_ns
        self._window_start_ns = None if not start_s or start_s <= 0 else origin + int(round(start_s * 1e9))
        self._window_end_ns = None if end_s is None else origin + int(round(end_s * 1e9))

    # ------------------------------------------------------------------ iteration

    def _topics(self) -> tuple[list[str], list[str], list[str]]:
        images = [c.image_topic for c in self.cameras]
        frame_ids = {c.frame_id for c in self.cameras}
        state = sorted({ch.topic for ch in self._calibration_channels + self._transform_channels})
        gt = sorted({ch.topic for (cam, _), ch in self._gt_channels.items() if cam in frame_ids})
        return images, state, gt

    def _summary_messages(self, f: io.BufferedReader,
                          carried: _FrameState) -> Iterator[tuple[Schema | None, Channel, Message] | None]:
        """Messages through the index: state priming (latest calibration/transform before the window), then the window."""
        images, state, gt = self._topics()
        start, end = self._window_start_ns, self._window_end_ns
        if start is not None and state:
            needed = {c.frame_id for c in self.cameras}
            have_cal: set[str] = {frame_id for frame_id in needed if frame_id in carried.cal}
            have_tf = TransformTree()  # the latest value of each link before the window (newest come first)
            primed: list[tuple[Schema | None, Channel, Message]] = []
            decoders = Decoders()
            reader = self._seeking(f)
            try:
                # Newest first: stop as soon as each camera has its latest calibration and transform.
                for schema, channel, message in reader.iter_messages(topics=state, ending_before=start, reverse=True):
                    primed.append((schema, channel, message))
                    self._prime_bookkeeping(decoders, schema, channel, message, have_cal, have_tf)
                    if needed <= have_cal and all(
                            isinstance(self._chain(have_tf, frame_id, None), Chain)
                            or isinstance(self._chain(carried.tree, frame_id, None), Chain) for frame_id in needed):
                        break
            except DAMAGE_ERRORS as exc:
                self._damage_in_summary_mode(f, exc, None)
            yield from reversed(primed)
        if start is not None:
            yield from self._video_preroll(f, start)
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

    def _video_preroll(self, f: io.BufferedReader, start: int) -> Iterator[tuple[Schema | None, Channel, Message]]:
        """The video messages from the last keyframe before ``start`` up to it, per video camera (so that the
        window's first frames decode); found newest first, holding only the keyframe's time."""
        decoders = Decoders()
        for cam in self.cameras:
            if cam.image_schema not in S.VIDEO_SCHEMAS:
                continue
            key_ns = None
            try:
                for schema, channel, message in self._seeking(f).iter_messages(
                        topics=[cam.image_topic], ending_before=start, reverse=True):
                    msg = self._decode_or_warn(decoders, schema, channel, message.data)
                    if msg is None:
                        continue
                    _, fmt, data, _ = _pixels_of(cam.image_schema, msg)
                    if fmt in VIDEO_FORMATS and is_keyframe(data, fmt):
                        key_ns = message.log_time
                        break
                if key_ns is not None:
                    yield from self._seeking(f).iter_messages(topics=[cam.image_topic], starting_at=key_ns,
                                                              ending_before=start)
            except DAMAGE_ERRORS as exc:
                self._damage_in_summary_mode(f, exc, None)

    def _prime_bookkeeping(self, decoders: Decoders, schema: Schema | None, channel: Channel, message: Message,
                           have_cal: set[str], have_tf: TransformTree) -> None:
        msg = self._decode_or_warn(decoders, schema, channel, message.data)
        if msg is None:
            return
        name = schema.name if schema else ""
        if name in S.CALIBRATION_SCHEMAS:
            cal = self._calibration_from(msg, channel, message.log_time)
            if cal is not None:
                have_cal.add(cal[0])
        elif name in S.TRANSFORM_SCHEMAS:
            for child, tf in self._transforms_from(msg, channel, message.log_time):
                if not have_tf.has_parent(child):
                    have_tf.add(tf.parent, child, tf.T, tf.t_ns, static=True)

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
            elif topic in image_set and schema is not None and schema.name in S.VIDEO_SCHEMAS:
                yield schema, channel, message  # video before the window: decoded from its keyframe on
        if scan.damage is not None and not scan.finished and not scan.damage.clean_end:
            yield None

    def _chain(self, tree: TransformTree, frame_id: str, t_ns: int | None) -> Chain | str:
        """The chain to a camera's frame in ``tree`` at ``t_ns``, from the ego frame chosen at open time."""
        root = self._roots.get(frame_id) or tree.root_for(frame_id, self.ego_frame)
        return tree.lookup(root, frame_id, t_ns)

    def _frames(self, messages: Iterator[tuple[Schema | None, Channel, Message] | None],
                state: _FrameState) -> Iterator[LogFrame]:
        decoders = Decoders()
        images = {c.image_topic: c for c in self.cameras}
        by_frame = {c.frame_id: c for c in self.cameras}
        start = self._window_start_ns
        cal, tree, counters = state.cal, state.tree, state.counters
        gt_offset: dict[str, tuple[int, Any]] = {}
        gt_boxes: dict[str, tuple[int, Any]] = {}
        pending: list[tuple[CameraInfo, Message, Schema | None, Channel]] = []
        self._pending_summary_damage = None
        expected = None
        if self.used_summary and self._counts is not None and start is None and self._window_end_ns is None:
            expected = sum(int(c.image_count or 0) for c in self.cameras)
        yielded_images = 0
        streams: dict[str, VideoStream] = {}  # camera -> its video decoder (video cameras only)

        def pixels(cam: CameraInfo, schema: Schema | None, msg: Any) -> tuple[str, bytes, dict[str, Any]]:
            """(format, data, LogFrame extras) of an image message; a video one is pushed to its stream."""
            name = schema.name if schema is not None else ""
            if name not in S.RAW_IMAGE_SCHEMAS and name not in S.VIDEO_SCHEMAS:
                _, fmt, data = image_fields(msg)
                return fmt, data, {}
            _, fmt, data, layout = _pixels_of(name, msg)
            if layout is not None:
                problem = raw_problem(layout, len(data), self.limits.max_image_side_px, self.limits.max_image_pixels)
                return fmt, data, {"raw": layout, "pixel_status": problem}
            if fmt not in VIDEO_FORMATS:
                return fmt, data, {"pixel_status": STATUS_UNSUPPORTED_ENCODING}
            stream = streams.get(cam.name)
            if stream is None or stream.format != fmt:
                stream = streams[cam.name] = VideoStream(fmt, cam.name, self.limits.max_image_side_px,
                                                         self.limits.max_image_pixels)
            seq, keyframe_seen = stream.push(data)
            return fmt, data, {"video": (stream, seq),
                               "pixel_status": None if keyframe_seen else STATUS_VIDEO_BEFORE_KEYFRAME}

        def flush() -> Iterator[LogFrame]:
            for cam, message, schema, channel in pending:
                msg = self._decode_or_warn(decoders, schema, channel, message.data)
                if msg is None:
                    continue
                fmt, data, extras = pixels(cam, schema, msg)
                chain = self._chain(tree, cam.frame_id, message.log_time) if tree.has_parent(cam.frame_id) else None
                if isinstance(chain, str):
                    self._warn_chain(cam, chain)
                frame = self._make_frame(cam, message.log_time, channel.topic, data, fmt, counters[cam.name],
                                         cal.get(cam.frame_id), chain, gt_offset.get(cam.frame_id),
                                         gt_boxes.get(cam.frame_id), **extras)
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
                elif schema is not None and schema.name in S.VIDEO_SCHEMAS:
                    # before the window: decoded (from the keyframe before it) but not replayed
                    msg = self._decode_or_warn(decoders, schema, channel, message.data)
                    if msg is not None:
                        pixels(images[topic], schema, msg)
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
                        tree.add(value.parent, child, value.T, value.t_ns, value.static)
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
                    cal: _Cal | None, chain: Chain | str | None, offset: tuple[int, Any] | None,
                    boxes: tuple[int, Any] | None, raw: RawLayout | None = None,
                    video: tuple[VideoStream, int] | None = None, pixel_status: str | None = None) -> LogFrame:
        tf = chain if isinstance(chain, Chain) else None
        status = STATUS_OK if cal is not None and tf is not None else (
            STATUS_NO_CALIBRATION if cal is None else
            STATUS_NO_TRANSFORM_CHAIN if isinstance(chain, str) else STATUS_NO_TRANSFORM)
        if status == STATUS_OK and cal is not None and cal.problem is not None:
            status = cal.problem
        elif status == STATUS_OK and pixel_status is not None:  # raw or video: why its pixels cannot be had
            status = pixel_status
        elif status == STATUS_OK and self.limits.image_too_large(image_header_size(data)):
            status = STATUS_IMAGE_TOO_LARGE
        truth = None
        boxes_of = None
        if boxes is not None and boxes[0] == t_ns:
            boxes_of = functools.partial(self._boxes_or_warn, cam.name, boxes[1])
        if offset is not None and offset[0] == t_ns:
            try:
                off, episodes, frame_index = offset_truth(offset[1])
                truth = GroundTruth(off, episodes, frame_index, boxes_of)
            except (KeyError, TypeError, ValueError) as exc:
                self._warn(f"{self.name}: ground truth of {cam.name!r} is malformed ({short_error(exc)}); ignored")
        elif boxes_of is not None:
            truth = GroundTruth(None, (), None, boxes_of)
        return LogFrame(
            camera=cam.name, index=index, t_s=(t_ns - self._origin_ns) / 1e9, log_time_ns=t_ns, topic=topic, data=data,
            format=fmt, K=None if cal is None else cal.K.copy(), image_size=None if cal is None else cal.size,
            T_nominal=None if tf is None else tf.T.copy(),
            calibration_t_s=None if cal is None else (cal.t_ns - self._origin_ns) / 1e9,
            transform_t_s=None if tf is None else (tf.t_ns - self._origin_ns) / 1e9,
            status=status, truth=truth, source=str(self.path), raw=raw, video=video,
            lens=None if cal is None else cal.lens,
            lens_K=None if cal is None or cal.lens_K is None else cal.lens_K.copy(),
        )

    def _boxes_or_warn(self, camera: str, scene: Any) -> dict[str, np.ndarray] | None:
        try:
            return boxes_from_scene(scene)
        except (KeyError, TypeError, ValueError) as exc:
            self._warn(f"{self.name}: ground-truth boxes of {camera!r} are malformed ({short_error(exc)}); ignored")
            return None


def _pixels_of(schema_name: str, msg: Any) -> tuple[str, str, bytes, RawLayout | None]:
    """``(frame_id, format, data, raw layout or None)`` of a RawImage / Image ("raw") or CompressedVideo message."""
    if schema_name in S.RAW_IMAGE_SCHEMAS:
        frame_id, layout, data = raw_fields(msg)
        return frame_id, "raw", data, layout
    frame_id, _, data = image_fields(msg)
    return frame_id, video_format(str(field_of(msg, "format", "") or "")), data, None

"""Read MCAP logs of roadside cameras: real recorders' logs and the simulator's.

What is read (see :mod:`reco_monitor.logs.schemas`):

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
calibration or transform never appears is a :class:`LogError` at open time.

Damage: a log whose summary is missing or unreadable (a recorder that died) is read linearly record by
record; every complete chunk before the damage is used, then reading stops and a warning is recorded in
``reader.warnings`` with the bytes lost (``lost_bytes``) and, since the summary is gone, frames lost
unknown (``lost_frames`` None). A chunk that fails to decompress or fails its CRC is treated the same way
(with a summary the frames not read are counted). Garbage, empty files, files without an image channel,
and cameras without any calibration raise :class:`LogError`, a ``ValueError`` with a one-line message
naming the file.
"""

from __future__ import annotations

import base64
import heapq
import io
import json
import math
import os
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import cv2
import numpy as np
import torch
import zstandard
from mcap.decoder import DecoderFactory
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE, SeekingReader
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.data_stream import ReadDataStream
from mcap.stream_reader import breakup_chunk

from reco.geometry import quaternion_to_rotation
from reco.sample import Sample
from reco_monitor.logs import schemas as S
from reco_monitor.scenario import Episode

__all__ = [
    "LogError",
    "ChannelInfo",
    "CameraInfo",
    "GroundTruth",
    "LogFrame",
    "LogReader",
    "open_log",
    "STATUS_OK",
    "STATUS_NO_CALIBRATION",
    "STATUS_NO_TRANSFORM",
]

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_UNIT_QUATERNION_TOL = 1e-2  # |norm - 1| beyond this is not a rotation (float32 senders stay far below)
STATUS_OK = "ok"
STATUS_NO_CALIBRATION = "no_calibration"
STATUS_NO_TRANSFORM = "no_transform"
_REDUCE_FLAGS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}
# What a damaged chunk or record can raise inside mcap (and its decompressors): not only McapError.
_DAMAGE_ERRORS = (McapError, zstandard.ZstdError, ValueError, struct.error, EOFError, KeyError, IndexError,
                  RuntimeError, OverflowError, MemoryError, UnicodeDecodeError)
_DISPLAY_KEYS = ("roll_deg", "pitch_deg", "yaw_deg", "tx_m", "ty_m", "tz_m")


class LogError(ValueError):
    """A log that cannot be used; one line, naming the file and what is missing."""


# ----------------------------------------------------------------------------- public data types


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of the log: topic, schema name, encodings, and its message count (None when unknown)."""

    topic: str
    schema: str
    schema_encoding: str
    message_encoding: str
    message_count: int | None


@dataclass
class CameraInfo:
    """A camera found in a log.

    Attributes:
        name: camera name (the frame id of its images).
        frame_id: frame id of its images, calibration and transform child.
        image_topic, image_schema: where its images are.
        encoding: "protobuf", "json" or "ros2" (of the image channel).
        image_count: images in the log (None when unknown: damaged log without summary).
        image_format: format of the first image ("jpeg", "png").
        image_size: ``(width, height)`` of the first image, decoded, pixels.
        calibration_topics, transform_topics: channels its calibration and extrinsic come from.
        calibration_count, transform_count: messages on those channels (None when unknown).
        transform_source: e.g. "/tf (foxglove.FrameTransforms)".
        parent_frame: parent frame of its transform (normally "ego").
        calibration_size: ``(width, height)`` of the first calibration.
        K: (3, 3) first calibration intrinsics, pixels.  T_nominal: (4, 4) first nominal extrinsic (ego -> camera).
        first_calibration_s, first_transform_s: when they first appear, seconds from the log start.
        offset_topic, boxes_topic: ground-truth topics, or None.
    """

    name: str
    frame_id: str
    image_topic: str
    image_schema: str
    encoding: str
    image_count: int | None = None
    image_format: str = ""
    image_size: tuple[int, int] | None = None
    calibration_topics: tuple[str, ...] = ()
    transform_topics: tuple[str, ...] = ()
    calibration_count: int | None = None
    transform_count: int | None = None
    transform_source: str = ""
    parent_frame: str = ""
    calibration_size: tuple[int, int] | None = None
    K: np.ndarray | None = None
    T_nominal: np.ndarray | None = None
    first_calibration_s: float | None = None
    first_transform_s: float | None = None
    offset_topic: str | None = None
    boxes_topic: str | None = None

    @property
    def calibration_topic(self) -> str:
        return self.calibration_topics[0] if self.calibration_topics else ""

    @property
    def has_ground_truth(self) -> bool:
        return self.offset_topic is not None


@dataclass(frozen=True)
class GroundTruth:
    """Ground truth of one frame (simulated logs).

    Attributes:
        offset_true: (6,) true offset from the calibration in force, radians / metres.
        episodes: scenario episodes in progress at this frame.
        frame_index: the frame's index in the scenario (None when not written).
        boxes: ``Sample``-style arrays (``boxes_3d`` (N, 7) ego frame, ``classes``, ``boxes_2d`` pixels at the
            full image size, ``truncation``, ``occlusion``), or None without a boxes topic.
    """

    offset_true: np.ndarray | None
    episodes: tuple[Episode, ...] = ()
    frame_index: int | None = None
    boxes: dict[str, np.ndarray] | None = None


@dataclass
class LogFrame:
    """One image of a log with everything paired to it; the image stays compressed until :meth:`decode`.

    Attributes:
        camera: camera name.  index: position among this camera's frames in this iteration (0-based).
        t_s: seconds from the log start.  log_time_ns: MCAP log time.
        topic: image topic.  data: compressed image bytes.  format: "jpeg" or "png".
        K: (3, 3) intrinsics of the calibration in force (at ``image_size``), or None.
        image_size: ``(width, height)`` of that calibration, or None.
        T_nominal: (4, 4) ego -> camera extrinsic in force, or None.
        calibration_t_s, transform_t_s: when they were published, seconds from the log start.
        status: "ok", "no_calibration" or "no_transform" (nothing yet published for this camera).
        truth: ground truth of this frame, or None.
        source: the log file.
    """

    camera: str
    index: int
    t_s: float
    log_time_ns: int
    topic: str
    data: bytes = field(repr=False)
    format: str
    K: np.ndarray | None
    image_size: tuple[int, int] | None
    T_nominal: np.ndarray | None
    calibration_t_s: float | None
    transform_t_s: float | None
    status: str
    truth: GroundTruth | None
    source: str = ""

    @property
    def usable(self) -> bool:
        return self.status == STATUS_OK

    @property
    def offset_true(self) -> np.ndarray | None:
        return None if self.truth is None else self.truth.offset_true

    @property
    def episodes(self) -> tuple[Episode, ...]:
        return () if self.truth is None else self.truth.episodes

    def decode(self, reduce: int = 1) -> Sample:
        """Decode the image into a :class:`reco.sample.Sample`.

        Args:
            reduce: 1, 2, 4 or 8: decode at 1/reduce of the size (JPEG decodes directly at the reduced size,
                ``cv2.IMREAD_REDUCED_COLOR_N``); K and the 2D boxes are scaled to the decoded image with the
                pixel-corner convention of the renderer (pixel i spans [i, i + 1)), i.e. ``K' = diag(s, s, 1) K``.

        Raises:
            LogError: the frame is not usable (no calibration yet) or the image does not decode.
        """
        if reduce not in _REDUCE_FLAGS:
            raise ValueError(f"reduce must be 1, 2, 4 or 8, got {reduce}")
        name = Path(self.source).name
        if not self.usable:
            what = "calibration" if self.status == STATUS_NO_CALIBRATION else "extrinsic (transform)"
            raise LogError(f"{name}: frame {self.index} of camera {self.camera!r} at {self.t_s:.3f} s "
                           f"has no {what} published before it")
        bgr = cv2.imdecode(np.frombuffer(self.data, np.uint8), _REDUCE_FLAGS[reduce])
        if bgr is None:
            raise LogError(f"{name}: image {self.index} of camera {self.camera!r} at {self.t_s:.3f} s "
                           f"({self.format}, {len(self.data)} bytes) does not decode")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        height, width = rgb.shape[:2]
        assert self.K is not None and self.T_nominal is not None
        cal_w, cal_h = self.image_size if self.image_size else (0, 0)
        if reduce > 1 and self.format == "jpeg":
            sx = sy = 1.0 / reduce  # libjpeg's scaled DCT: output pixel i covers input [N i, N i + N)
            if cal_w and cal_h:
                full_w, full_h = math.ceil(cal_w / reduce), math.ceil(cal_h / reduce)
                if (full_w, full_h) != (width, height):  # the calibration is for another size: rescale
                    sx, sy = width / cal_w, height / cal_h
        elif cal_w and cal_h:
            sx, sy = width / cal_w, height / cal_h
        else:
            sx = sy = 1.0 / reduce
        K = np.diag([sx, sy, 1.0]) @ self.K
        kwargs: dict[str, Any] = {}
        if self.truth is not None and self.truth.boxes is not None:
            boxes = self.truth.boxes
            kwargs = {k: v.copy() for k, v in boxes.items()}
            kwargs["boxes_2d"] = boxes["boxes_2d"] * np.array([sx, sy, sx, sy])
        return Sample(
            image=rgb,
            K=K,
            T_nominal=self.T_nominal.copy(),
            offset_true=None if self.offset_true is None else self.offset_true.copy(),
            timestamp_s=self.t_s,
            camera=self.camera,
            sample_id=f"{name}:{self.camera}:{self.index}",
            **kwargs,
        )


# ----------------------------------------------------------------------------- decoding helpers


class _JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding == "json":
            return json.loads
        return None


def _decoder_factories() -> list[DecoderFactory]:
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    return [ProtobufDecoderFactory(), Ros2DecoderFactory(), _JsonDecoderFactory()]


class _Decoders:
    """Per-channel decoders (protobuf, CDR, JSON), built on first use."""

    def __init__(self) -> None:
        self._factories = _decoder_factories()
        self._by_channel: dict[int, Callable[[bytes], Any] | None] = {}

    def decode(self, schema: Schema | None, channel: Channel, data: bytes) -> Any:
        if channel.id not in self._by_channel:
            decoder = None
            for factory in self._factories:
                decoder = factory.decoder_for(channel.message_encoding, schema)
                if decoder is not None:
                    break
            self._by_channel[channel.id] = decoder
        decoder = self._by_channel[channel.id]
        if decoder is None:
            raise ValueError(f"no decoder for {channel.message_encoding} / {schema.name if schema else 'no schema'}")
        return decoder(data)


def _get(obj: Any, name: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _image_fields(msg: Any) -> tuple[str, str, bytes]:
    """``(frame_id, format, data)`` of a CompressedImage (foxglove protobuf / JSON, ROS 2)."""
    header = _get(msg, "header")
    frame_id = _get(header, "frame_id", "") if header is not None else _get(msg, "frame_id", "")
    data = _get(msg, "data", b"")
    if isinstance(data, str):  # Foxglove JSON carries bytes as base64
        data = base64.b64decode(data)
    return str(frame_id), _normalise_format(str(_get(msg, "format", ""))), bytes(data)


def _normalise_format(fmt: str) -> str:
    low = fmt.lower()
    if "png" in low:
        return "png"
    if "jpeg" in low or "jpg" in low or low == "":
        return "jpeg"
    return low


def _calibration_fields(msg: Any) -> tuple[str, int, int, np.ndarray]:
    """``(frame_id, width, height, K (3, 3))`` of a CameraCalibration / CameraInfo."""
    header = _get(msg, "header")
    frame_id = _get(header, "frame_id", "") if header is not None else _get(msg, "frame_id", "")
    k = _get(msg, "K")
    if k is None:
        k = _get(msg, "k")
    K = np.asarray(list(k) if k is not None else [], dtype=np.float64)
    if K.size != 9:
        raise ValueError(f"calibration K has {K.size} values, not 9")
    return str(frame_id), int(_get(msg, "width", 0) or 0), int(_get(msg, "height", 0) or 0), K.reshape(3, 3)


def _transform_items(msg: Any) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """``[(parent, child, translation (3,), quaternion (4,) xyzw)]`` of FrameTransform(s) / TFMessage."""
    items = _get(msg, "transforms")
    if items is None:
        items = [msg]
    out = []
    for item in items:
        header = _get(item, "header")
        if header is not None:  # geometry_msgs/TransformStamped
            parent = _get(header, "frame_id", "")
            tf = _get(item, "transform")
            translation, rotation = _get(tf, "translation"), _get(tf, "rotation")
        else:
            parent = _get(item, "parent_frame_id", "")
            translation, rotation = _get(item, "translation"), _get(item, "rotation")
        t = np.array([float(_get(translation, k, 0.0) or 0.0) for k in "xyz"]) if translation is not None else np.zeros(3)
        q = np.array([float(_get(rotation, k, 0.0) or 0.0) for k in "xyzw"]) if rotation is not None else np.zeros(4)
        out.append((str(parent), str(_get(item, "child_frame_id", "")), t, q))
    return out


def _extrinsic_from_pose(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(4, 4) ego -> camera ``T = inv(C)`` from the camera pose in ego (translation, quaternion xyzw)."""
    rot_cam_to_ego = quaternion_to_rotation(torch.from_numpy(np.asarray(quaternion, dtype=np.float64))).numpy()
    T = np.eye(4)
    T[:3, :3] = rot_cam_to_ego.T
    T[:3, 3] = -rot_cam_to_ego.T @ np.asarray(translation, dtype=np.float64)
    return T


def _offset_truth(msg: Any) -> tuple[np.ndarray, tuple[Episode, ...], int | None]:
    values = [float(msg[k]) for k in _DISPLAY_KEYS]
    offset = np.array([math.radians(v) for v in values[:3]] + values[3:])
    episodes = tuple(Episode.from_dict(e) for e in msg.get("episodes", []))
    index = msg.get("frame_index")
    return offset, episodes, None if index is None else int(index)


def _boxes_from_scene(msg: Any) -> dict[str, np.ndarray]:
    """``Sample``-style box arrays from a SceneUpdate (our writer's ``box_3d`` metadata, or the cube itself)."""
    boxes_3d, classes, boxes_2d, truncation, occlusion = [], [], [], [], []
    for entity in _get(msg, "entities", []) or []:
        meta = {str(_get(kv, "key")): str(_get(kv, "value")) for kv in (_get(entity, "metadata", []) or [])}
        cubes = list(_get(entity, "cubes", []) or [])
        if "box_3d" in meta:
            box = [float(v) for v in meta["box_3d"].split(",")]
        elif cubes:
            cube = cubes[0]
            pose, size = _get(cube, "pose"), _get(cube, "size")
            pos, ori = _get(pose, "position"), _get(pose, "orientation")
            qz, qw = float(_get(ori, "z", 0.0) or 0.0), float(_get(ori, "w", 1.0) or 0.0)
            box = [float(_get(pos, "x", 0.0) or 0.0), float(_get(pos, "y", 0.0) or 0.0),
                   float(_get(pos, "z", 0.0) or 0.0), float(_get(size, "y", 0.0) or 0.0),
                   float(_get(size, "z", 0.0) or 0.0), float(_get(size, "x", 0.0) or 0.0), 2 * math.atan2(qz, qw)]
        else:
            continue
        boxes_3d.append(box)
        classes.append(meta.get("class", ""))
        b2 = meta.get("box_2d")
        boxes_2d.append([float(v) for v in b2.split(",")] if b2 else [math.nan] * 4)
        truncation.append(float(meta.get("truncation", 0.0)))
        occlusion.append(int(meta.get("occlusion", 0)))
    return {
        "boxes_3d": np.asarray(boxes_3d, dtype=np.float64).reshape(-1, 7),
        "classes": np.asarray(classes, dtype=object).reshape(-1),
        "boxes_2d": np.asarray(boxes_2d, dtype=np.float64).reshape(-1, 4),
        "truncation": np.asarray(truncation, dtype=np.float64).reshape(-1),
        "occlusion": np.asarray(occlusion, dtype=np.int64).reshape(-1),
    }


def _short(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    text = text if len(text) <= 100 else text[:97] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# ----------------------------------------------------------------------------- linear (salvage) scan


@dataclass
class _Damage:
    offset: int  # byte offset of the first record that could not be used (= end of the last complete one)
    reason: str
    clean_end: bool = False  # ended exactly at a record boundary (only the summary is missing)
    salvaged: int = 0  # complete messages recovered from a chunk cut short at the damage


def _salvage_chunk(body: bytes) -> list[Any]:
    """Schemas, channels and the complete messages at the start of a chunk record cut short by truncation.

    The compressed data is a prefix of a valid stream: zstd and lz4 decode it incrementally up to the
    last complete block; the records whose bytes are all there are kept (no CRC can be checked).
    """
    import lz4.frame

    stream = ReadDataStream(io.BytesIO(body))
    try:
        stream.read(8 + 8 + 8 + 4)  # start, end, uncompressed size, crc
        compression = stream.read_prefixed_string()
        stream.read8()  # declared data length (longer than what is left)
    except (McapError, struct.error, UnicodeDecodeError):
        return []
    data = body[stream.count:]
    try:
        if compression == "zstd":
            raw = zstandard.ZstdDecompressor().decompressobj().decompress(data)
        elif compression == "lz4":
            raw = lz4.frame.LZ4FrameDecompressor().decompress(data)
        elif compression == "":
            raw = data
        else:
            return []
    except (zstandard.ZstdError, RuntimeError):
        return []
    records: list[Any] = []
    pos = 0
    while pos + 9 <= len(raw):
        opcode, length = struct.unpack_from("<BQ", raw, pos)
        if pos + 9 + length > len(raw):
            break
        rec = ReadDataStream(io.BytesIO(raw[pos + 9: pos + 9 + length]))
        try:
            if opcode == Opcode.SCHEMA:
                records.append(Schema.read(rec))
            elif opcode == Opcode.CHANNEL:
                records.append(Channel.read(rec))
            elif opcode == Opcode.MESSAGE:
                records.append(Message.read(rec, length))
        except _DAMAGE_ERRORS:
            break
        pos += 9 + length
    return records


class _LinearScan:
    """Reads an MCAP record by record without its index, yielding ``(schema, channel, message)`` in log-time order.

    Chunks are decompressed one at a time (CRC-checked); messages are released in log-time order
    through a small buffer (what is left of the previous chunk). Reading stops at the first damaged
    record, which is reported in ``damage``; everything before it has been yielded.
    """

    def __init__(self, f: io.BufferedReader, file_size: int):
        self._f = f
        self.file_size = file_size
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: list[Metadata] = []
        self.damage: _Damage | None = None
        self.last_good_offset = len(MAGIC)
        self.finished = False  # reached DataEnd / Footer

    def messages(self) -> Iterator[tuple[Schema | None, Channel, Message]]:
        heap: list[tuple[int, int, Message]] = []
        seq = 0
        for kind, payload in self._records():
            if kind == "chunk":
                start_ns, records = payload
                while heap and heap[0][0] <= start_ns:
                    yield self._resolve(heapq.heappop(heap)[2])
                for record in records:
                    if isinstance(record, Message):
                        heapq.heappush(heap, (record.log_time, seq, record))
                        seq += 1
            elif kind == "message":
                heapq.heappush(heap, (payload.log_time, seq, payload))
                seq += 1
                while len(heap) > 64:  # unchunked files: a small reorder window
                    yield self._resolve(heapq.heappop(heap)[2])
        while heap:
            yield self._resolve(heapq.heappop(heap)[2])

    def _resolve(self, message: Message) -> tuple[Schema | None, Channel, Message]:
        channel = self.channels[message.channel_id]
        return self.schemas.get(channel.schema_id), channel, message

    def _records(self) -> Iterator[tuple[str, Any]]:
        f = self._f
        f.seek(len(MAGIC))
        offset = len(MAGIC)
        while True:
            head = f.read(9)
            if len(head) == 0:
                self.damage = _Damage(offset, "the file ends without its summary", clean_end=True)
                return
            if len(head) < 9:
                self.damage = _Damage(offset, "the last record is cut short")
                return
            opcode, length = struct.unpack("<BQ", head)
            if offset + 9 + length > self.file_size:
                self.damage = _Damage(offset, "the last record is cut short")
                if opcode == Opcode.CHUNK and length < 4 * 2**30:
                    # A chunk cut by truncation: keep the messages that are entirely there.
                    records = _salvage_chunk(f.read(self.file_size - offset - 9))
                    for record in records:
                        if isinstance(record, Schema):
                            self.schemas[record.id] = record
                        elif isinstance(record, Channel):
                            self.channels[record.id] = record
                    messages = [r for r in records if isinstance(r, Message) and r.channel_id in self.channels]
                    if messages:
                        self.damage.salvaged = len(messages)
                        yield "chunk", (min(m.log_time for m in messages), messages)
                return
            if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                self.finished = True
                self.last_good_offset = offset
                return
            if opcode in (Opcode.CHUNK, Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE, Opcode.METADATA):
                body = f.read(length)
                try:
                    item = self._parse(opcode, body, length)
                except _DAMAGE_ERRORS as exc:
                    self.damage = _Damage(offset, _short(exc))
                    return
                offset += 9 + length
                self.last_good_offset = offset
                if item is not None:
                    yield item
            else:  # indexes, attachments, unknown records: skipped without reading them
                f.seek(length, io.SEEK_CUR)
                offset += 9 + length
                self.last_good_offset = offset

    def _parse(self, opcode: int, body: bytes, length: int) -> tuple[str, Any] | None:
        stream = ReadDataStream(io.BytesIO(body))
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(stream)
            self.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = Channel.read(stream)
            self.channels[channel.id] = channel
        elif opcode == Opcode.METADATA:
            self.metadata.append(Metadata.read(stream))
        elif opcode == Opcode.MESSAGE:
            message = Message.read(stream, length)
            if message.channel_id not in self.channels:
                raise McapError(f"message on unknown channel {message.channel_id}")
            return "message", message
        elif opcode == Opcode.CHUNK:
            chunk = Chunk.read(stream)
            records = breakup_chunk(chunk, validate_crc=True)
            for record in records:
                if isinstance(record, Schema):
                    self.schemas[record.id] = record
                elif isinstance(record, Channel):
                    self.channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id not in self.channels:
                    raise McapError(f"message on unknown channel {record.channel_id}")
            return "chunk", (chunk.message_start_time, records)
        return None


# ----------------------------------------------------------------------------- the reader


@dataclass
class _Cal:
    t_ns: int
    K: np.ndarray
    size: tuple[int, int]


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
        frames_yielded, frames_unusable: counts of the last :meth:`iter_frames` run.
    """

    def __init__(self, path: Path, camera: str | None, topic: str | None, start_s: float | None,
                 end_s: float | None):
        self.path = path
        self.name = path.name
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

    def describe(self) -> str:
        """A human-readable summary (what ``reco-monitor info`` prints): cameras, topics, calibration, ground truth."""
        from datetime import datetime, timezone

        from reco.geometry import camera_height_and_depression

        def stamp(t_ns: int) -> str:
            return datetime.fromtimestamp(t_ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"

        def count(n: int | None) -> str:
            return "?" if n is None else str(n)

        lines = [f"{self.path}: {self.file_size / 1e6:.2f} MB, {self.duration_s:.1f} s "
                 f"({stamp(self.start_ns)} .. {stamp(self.end_ns)})"]
        if self.used_summary:
            lines.append("index: MCAP summary used (counts from its statistics)")
        else:
            lines.append("index: no usable summary: the whole file was scanned (counts are what could be read)")
        lines.append(f"cameras ({len(self.all_cameras)}):")
        for cam in self.all_cameras:
            size = f"{cam.image_size[0]}x{cam.image_size[1]}" if cam.image_size else "size unknown"
            rate = ""
            if cam.image_count and self.duration_s > 0 and cam.image_count > 1:
                rate = f" ({(cam.image_count - 1) / self.duration_s:.1f} fps)"
            lines.append(f"  {cam.name}: {size} {cam.image_format}, {count(cam.image_count)} images{rate}, "
                         f"{cam.encoding} on {cam.image_topic} ({cam.image_schema})")
            if cam.K is not None:
                K = cam.K
                csize = f"{cam.calibration_size[0]}x{cam.calibration_size[1]}" if cam.calibration_size else "?"
                lines.append(f"    calibration: {cam.calibration_topic} ({count(cam.calibration_count)} messages, first at "
                             f"{cam.first_calibration_s:.2f} s), {csize}, fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} "
                             f"cx {K[0, 2]:.1f} cy {K[1, 2]:.1f} px")
            else:
                lines.append("    calibration: none")
            if cam.T_nominal is not None:
                height, depression = camera_height_and_depression(torch.from_numpy(cam.T_nominal))
                axis = cam.T_nominal[2, :3]  # optical axis in ego
                heading = math.degrees(math.atan2(axis[1], axis[0]))
                lines.append(f"    extrinsic: {cam.transform_source} ({count(cam.transform_count)} messages, first at "
                             f"{cam.first_transform_s:.2f} s), {cam.parent_frame} -> {cam.frame_id}: height "
                             f"{float(height):.2f} m above ground, depression {math.degrees(float(depression)):.2f} deg, "
                             f"heading {heading:.2f} deg")
            else:
                lines.append("    extrinsic: none")
            if cam.has_ground_truth:
                boxes = f", boxes on {cam.boxes_topic}" if cam.boxes_topic else ""
                lines.append(f"    ground truth: offsets on {cam.offset_topic}{boxes}")
            else:
                lines.append("    ground truth: none")
        lines.append(f"topics ({len(self.channels)}):")
        width = max(len(c.topic) for c in self.channels)
        swidth = max(len(c.schema) for c in self.channels)
        for c in self.channels:
            lines.append(f"  {c.topic:<{width}}  {c.schema:<{swidth}}  {c.message_encoding:<8}  "
                         f"{count(c.message_count):>6} messages")
        gt = [c.name for c in self.all_cameras if c.has_ground_truth]
        lines.append(f"ground truth: {'yes (' + ', '.join(gt) + ')' if gt else 'no'}")
        if self._metadata:
            names = []
            for name, record in self._metadata.items():
                label = record.get("name")
                names.append(f"{name} ({label})" if label and name == "scenario" else name)
            lines.append(f"metadata: {', '.join(names)}")
        for warning in self.warnings:
            lines.append(f"warning: {warning}")
        return "\n".join(lines)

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
        except _DAMAGE_ERRORS as exc:
            self._warn(f"{self.name}: the summary (index) is unreadable ({_short(exc)}); the file was scanned")
            return None
        if summary is None or not summary.chunk_indexes:
            return None  # no summary or unchunked messages: a linear read is what the reader would do anyway
        if any(ci.chunk_start_offset + ci.chunk_length > self.file_size for ci in summary.chunk_indexes):
            self._warn(f"{self.name}: the summary points past the end of the file; the file was scanned")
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
        except _DAMAGE_ERRORS as exc:
            self._warn(f"{self.name}: metadata unreadable ({_short(exc)})")
        self._classify_channels()
        decoders = _Decoders()

        def first_messages(topics: Sequence[str]) -> Iterator[tuple[Schema | None, Channel, Message]]:
            try:
                yield from self._seeking(f).iter_messages(topics=list(topics))
            except _DAMAGE_ERRORS as exc:
                self._warn(f"{self.name}: damaged data while looking for cameras ({_short(exc)})")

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
        scan = _LinearScan(f, self.file_size)
        decoders = _Decoders()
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

    def _decode_or_warn(self, decoders: _Decoders, schema: Schema | None, channel: Channel, data: bytes) -> Any:
        try:
            return decoders.decode(schema, channel, data)
        except Exception as exc:  # any decoder failure is one bad message, not a bad log
            self.undecodable_messages += 1
            self._warn(f"{self.name}: messages on {channel.topic} could not be decoded ({_short(exc)}); skipped")
            return None

    def _note_first_image(self, decoders: _Decoders, schema: Schema | None, channel: Channel, message: Message) -> None:
        msg = self._decode_or_warn(decoders, schema, channel, message.data)
        if msg is None:
            return
        frame_id, fmt, data = _image_fields(msg)
        size = None
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_REDUCED_COLOR_8 if fmt == "jpeg" else cv2.IMREAD_COLOR)
        if img is not None:
            full = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if fmt == "jpeg" else img
            size = (int(full.shape[1]), int(full.shape[0])) if full is not None else None
        self._first_images[channel.id] = (frame_id, fmt, size)

    def _note_calibration(self, decoders: _Decoders, schema: Schema | None, channel: Channel, message: Message) -> None:
        msg = self._decode_or_warn(decoders, schema, channel, message.data)
        if msg is None:
            return
        cal = self._calibration_from(msg, channel, message.log_time)
        if cal is not None and cal[0] not in self._first_cal:
            self._first_cal[cal[0]] = (channel.topic, cal[1])

    def _note_transform(self, decoders: _Decoders, schema: Schema | None, channel: Channel, message: Message) -> None:
        msg = self._decode_or_warn(decoders, schema, channel, message.data)
        if msg is None:
            return
        for child, tf in self._transforms_from(msg, channel, message.log_time):
            if child not in self._first_tf:
                self._first_tf[child] = (channel.topic, schema.name if schema is not None else "", tf)

    def _calibration_from(self, msg: Any, channel: Channel, t_ns: int) -> tuple[str, _Cal] | None:
        try:
            frame_id, width, height, K = _calibration_fields(msg)
        except (TypeError, ValueError) as exc:
            self._warn(f"{self.name}: a calibration on {channel.topic} is malformed ({_short(exc)}); skipped")
            return None
        if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            self._warn(f"{self.name}: a calibration on {channel.topic} for {frame_id!r} has no focal length; skipped")
            return None
        return frame_id, _Cal(t_ns, K, (width, height))

    def _transforms_from(self, msg: Any, channel: Channel, t_ns: int) -> list[tuple[str, _Tf]]:
        out = []
        try:
            items = _transform_items(msg)
        except (TypeError, ValueError) as exc:
            self._warn(f"{self.name}: a transform on {channel.topic} is malformed ({_short(exc)}); skipped")
            return out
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
            out.append((child, _Tf(t_ns, _extrinsic_from_pose(t, q), parent)))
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
            decoders = _Decoders()
            reader = self._seeking(f)
            try:
                # Newest first: stop as soon as each camera has its latest calibration and transform.
                for schema, channel, message in reader.iter_messages(topics=state, ending_before=start, reverse=True):
                    primed.append((schema, channel, message))
                    self._prime_bookkeeping(decoders, schema, channel, message, have_cal, have_tf)
                    if needed <= have_cal and needed <= have_tf:
                        break
            except _DAMAGE_ERRORS as exc:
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
            except _DAMAGE_ERRORS as exc:
                self._damage_in_summary_mode(f, exc, last_ns)
                yield None  # tells the consumer that reading stopped at damage
                return
            last_ns = item[2].log_time
            yield item

    def _prime_bookkeeping(self, decoders: _Decoders, schema: Schema | None, channel: Channel, message: Message,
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
        self._pending_summary_damage = (where, _short(exc))

    def _scan_messages(self, f: io.BufferedReader) -> Iterator[tuple[Schema | None, Channel, Message] | None]:
        images, state, gt = self._topics()
        image_set, state_set, gt_set = set(images), set(state), set(gt)
        start, end = self._window_start_ns, self._window_end_ns
        scan = _LinearScan(f, self.file_size)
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
        decoders = _Decoders()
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
                _, fmt, data = _image_fields(msg)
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
        truth = None
        if offset is not None and offset[0] == t_ns:
            try:
                off, episodes, frame_index = _offset_truth(offset[1])
                box_arrays = _boxes_from_scene(boxes[1]) if boxes is not None and boxes[0] == t_ns else None
                truth = GroundTruth(off, episodes, frame_index, box_arrays)
            except (KeyError, TypeError, ValueError) as exc:
                self._warn(f"{self.name}: ground truth of {cam.name!r} is malformed ({_short(exc)}); ignored")
        elif boxes is not None and boxes[0] == t_ns:
            truth = GroundTruth(None, (), None, _boxes_from_scene(boxes[1]))
        return LogFrame(
            camera=cam.name, index=index, t_s=(t_ns - self.start_ns) / 1e9, log_time_ns=t_ns, topic=topic, data=data,
            format=fmt, K=None if cal is None else cal.K.copy(), image_size=None if cal is None else cal.size,
            T_nominal=None if tf is None else tf.T.copy(),
            calibration_t_s=None if cal is None else (cal.t_ns - self.start_ns) / 1e9,
            transform_t_s=None if tf is None else (tf.t_ns - self.start_ns) / 1e9,
            status=status, truth=truth, source=str(self.path),
        )


def open_log(path: str | os.PathLike, camera: str | None = None, topic: str | None = None,
             start_s: float | None = None, end_s: float | None = None) -> LogReader:
    """Open an MCAP log of roadside cameras.

    Args:
        path: the ``.mcap`` file.
        camera: only this camera (its name / frame id).  topic: only the camera of this image topic.
        start_s, end_s: time window in seconds from the log start (``[start_s, end_s)``); only the chunks it
            needs are read (plus the latest calibration and transform before it).

    Returns:
        a :class:`LogReader`; nothing is held open between calls.

    Raises:
        LogError: not an MCAP log, empty, no image channel, a camera without calibration or extrinsic,
            an unknown camera/topic, or an empty window.
    """
    return LogReader(Path(path), camera, topic, start_s, end_s)

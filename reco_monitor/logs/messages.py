"""Field extraction per schema: what the reader takes from each message it decodes.

Images (``foxglove.CompressedImage``, ``sensor_msgs/msg/CompressedImage``), calibrations
(``foxglove.CameraCalibration``, ``sensor_msgs/msg/CameraInfo``), transforms (``foxglove.FrameTransform(s)``,
``tf2_msgs/msg/TFMessage``) and the simulator's ground truth, whatever the encoding (protobuf, ROS 2 CDR,
JSON): decoded messages are read field by field by name (:func:`field_of`), so one function serves the
protobuf object, the CDR object and the JSON dict. Nothing here decides whether a value is usable; the
reader does.
"""

from __future__ import annotations

import base64
import itertools
import json
import math
import struct
from collections.abc import Mapping
from typing import Any, Callable

import numpy as np
import torch
from mcap.decoder import DecoderFactory
from mcap.records import Channel, Schema

from reco.geometry import quaternion_to_rotation
from reco_monitor.episodes import Episode

__all__ = [
    "Decoders",
    "field_of",
    "image_fields",
    "image_header_size",
    "normalise_format",
    "calibration_fields",
    "distortion_fields",
    "transform_items",
    "extrinsic_from_pose",
    "offset_truth",
    "boxes_from_scene",
    "DISPLAY_KEYS",
]

#: Keys of the ground-truth offset message, degrees then metres.
DISPLAY_KEYS = ("roll_deg", "pitch_deg", "yaw_deg", "tx_m", "ty_m", "tz_m")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic): they carry the image size.
_JPEG_SOF = frozenset({0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF})


class _JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], Any] | None:
        if message_encoding == "json":
            return json.loads
        return None


def _decoder_factories() -> list[DecoderFactory]:
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
    from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

    return [ProtobufDecoderFactory(), Ros2DecoderFactory(), _JsonDecoderFactory()]


class Decoders:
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


def field_of(obj: Any, name: str, default: Any = None) -> Any:
    """A field of a decoded message: a key of a JSON dict, an attribute of a protobuf or CDR object."""
    if isinstance(obj, Mapping):  # collections.abc's, not typing's: its isinstance is slower (a quarter of
        # the ground-truth boxes' parse, which runs for every frame of a simulated log, sampled out or not)
        return obj.get(name, default)
    return getattr(obj, name, default)


def image_fields(msg: Any) -> tuple[str, str, bytes]:
    """``(frame_id, format, data)`` of a CompressedImage (foxglove protobuf / JSON, ROS 2)."""
    header = field_of(msg, "header")
    frame_id = field_of(header, "frame_id", "") if header is not None else field_of(msg, "frame_id", "")
    data = field_of(msg, "data", b"")
    if isinstance(data, str):  # Foxglove JSON carries bytes as base64
        data = base64.b64decode(data)
    return str(frame_id), normalise_format(str(field_of(msg, "format", ""))), bytes(data)


def normalise_format(fmt: str) -> str:
    low = fmt.lower()
    if "png" in low:
        return "png"
    if "jpeg" in low or "jpg" in low or low == "":
        return "jpeg"
    return low


def calibration_fields(msg: Any) -> tuple[str, int, int, np.ndarray]:
    """``(frame_id, width, height, K (3, 3))`` of a CameraCalibration / CameraInfo."""
    header = field_of(msg, "header")
    frame_id = field_of(header, "frame_id", "") if header is not None else field_of(msg, "frame_id", "")
    k = field_of(msg, "K")
    if k is None:
        k = field_of(msg, "k")
    K = np.asarray(list(k) if k is not None else [], dtype=np.float64)
    if K.size != 9:
        raise ValueError(f"calibration K has {K.size} values, not 9")
    return str(frame_id), int(field_of(msg, "width", 0) or 0), int(field_of(msg, "height", 0) or 0), K.reshape(3, 3)


def distortion_fields(msg: Any) -> tuple[str, list[float], np.ndarray | None]:
    """``(distortion_model, D, P (3, 3) or None)`` of a CameraCalibration / CameraInfo.

    ``P`` is the left 3x3 of the projection matrix, None when absent, not 12 values or all zero (unset).
    """
    model = field_of(msg, "distortion_model", "") or ""
    d = field_of(msg, "D")
    if d is None:
        d = field_of(msg, "d")
    p = field_of(msg, "P")
    if p is None:
        p = field_of(msg, "p")
    P = np.asarray(list(p) if p is not None else [], dtype=np.float64)
    P3 = P.reshape(3, 4)[:, :3].copy() if P.size == 12 and np.any(P != 0) else None
    return str(model), [float(v) for v in (d if d is not None else [])], P3


def transform_items(msg: Any, limit: int | None = None) -> tuple[list[tuple[str, str, np.ndarray, np.ndarray]], int]:
    """``([(parent, child, translation (3,), quaternion (4,) xyzw)], ignored)`` of FrameTransform(s) / TFMessage.

    At most ``limit`` transforms are read (None: all); ``ignored`` counts those left after them.
    """
    items = field_of(msg, "transforms")
    if items is None:
        items = [msg]
    total = len(items) if hasattr(items, "__len__") else None
    ignored = max(total - limit, 0) if limit is not None and total is not None else 0
    out = []
    for item in itertools.islice(items, limit):
        header = field_of(item, "header")
        if header is not None:  # geometry_msgs/TransformStamped
            parent = field_of(header, "frame_id", "")
            tf = field_of(item, "transform")
            translation, rotation = field_of(tf, "translation"), field_of(tf, "rotation")
        else:
            parent = field_of(item, "parent_frame_id", "")
            translation, rotation = field_of(item, "translation"), field_of(item, "rotation")
        t = np.array([float(field_of(translation, k, 0.0) or 0.0) for k in "xyz"]) if translation is not None else np.zeros(3)
        q = np.array([float(field_of(rotation, k, 0.0) or 0.0) for k in "xyzw"]) if rotation is not None else np.zeros(4)
        out.append((str(parent), str(field_of(item, "child_frame_id", "")), t, q))
    return out, ignored


def extrinsic_from_pose(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(4, 4) ego -> camera ``T = inv(C)`` from the camera pose in ego (translation, quaternion xyzw)."""
    rot_cam_to_ego = quaternion_to_rotation(torch.from_numpy(np.asarray(quaternion, dtype=np.float64))).numpy()
    T = np.eye(4)
    T[:3, :3] = rot_cam_to_ego.T
    T[:3, 3] = -rot_cam_to_ego.T @ np.asarray(translation, dtype=np.float64)
    return T


def offset_truth(msg: Any) -> tuple[np.ndarray, tuple[Episode, ...], int | None]:
    values = [float(msg[k]) for k in DISPLAY_KEYS]
    offset = np.array([math.radians(v) for v in values[:3]] + values[3:])
    episodes = tuple(Episode.from_dict(e) for e in msg.get("episodes", []))
    index = msg.get("frame_index")
    return offset, episodes, None if index is None else int(index)


def boxes_from_scene(msg: Any) -> dict[str, np.ndarray]:
    """``Sample``-style box arrays from a SceneUpdate (our writer's ``box_3d`` metadata, or the cube itself)."""
    boxes_3d, classes, boxes_2d, truncation, occlusion = [], [], [], [], []
    for entity in field_of(msg, "entities", []) or []:
        meta = {str(field_of(kv, "key")): str(field_of(kv, "value")) for kv in (field_of(entity, "metadata", []) or [])}
        cubes = list(field_of(entity, "cubes", []) or [])
        if "box_3d" in meta:
            box = [float(v) for v in meta["box_3d"].split(",")]
        elif cubes:
            cube = cubes[0]
            pose, size = field_of(cube, "pose"), field_of(cube, "size")
            pos, ori = field_of(pose, "position"), field_of(pose, "orientation")
            qz, qw = float(field_of(ori, "z", 0.0) or 0.0), float(field_of(ori, "w", 1.0) or 0.0)
            box = [float(field_of(pos, "x", 0.0) or 0.0), float(field_of(pos, "y", 0.0) or 0.0),
                   float(field_of(pos, "z", 0.0) or 0.0), float(field_of(size, "y", 0.0) or 0.0),
                   float(field_of(size, "z", 0.0) or 0.0), float(field_of(size, "x", 0.0) or 0.0), 2 * math.atan2(qz, qw)]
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


def image_header_size(data: bytes) -> tuple[int, int] | None:
    """``(width, height)`` in pixels that a JPEG (its SOF segment) or PNG (its IHDR chunk) header declares.

    Read from the header without decoding, so that an image can be refused before a decoder allocates it;
    None when the bytes are neither or the header is cut short.
    """
    if data[:8] == _PNG_SIGNATURE:
        if len(data) < 24 or data[12:16] != b"IHDR":
            return None
        width, height = struct.unpack_from(">II", data, 16)
        return int(width), int(height)
    if data[:2] != b"\xff\xd8":
        return None
    pos, n = 2, len(data)
    while pos + 4 <= n:  # each step jumps over one segment: at most len(data) / 4 steps
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # segments without a length
            pos += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image, start of scan: no frame header before the data
            return None
        (length,) = struct.unpack_from(">H", data, pos + 2)
        if marker in _JPEG_SOF:
            if pos + 9 > n:
                return None
            height, width = struct.unpack_from(">HH", data, pos + 5)
            return int(width), int(height)
        pos += 2 + length
    return None

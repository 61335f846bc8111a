"""Write MCAP logs of roadside cameras the way real recorders do, in one of three encodings.

* ``"protobuf"`` (primary): Foxglove protobuf schemas (``foxglove.CompressedImage``,
  ``foxglove.CameraCalibration``, ``foxglove.FrameTransforms`` or ``foxglove.FrameTransform``,
  ``foxglove.SceneUpdate`` for the ground-truth boxes).
* ``"json"``: the same Foxglove schemas as JSON channels (``jsonschema`` schemas; image data base64).
* ``"ros2"``: ``sensor_msgs/msg/CompressedImage``, ``sensor_msgs/msg/CameraInfo``, ``tf2_msgs/msg/TFMessage``
  in CDR. The ground truth has no ROS 2 type and stays JSON, so the header profile is left empty
  (a strict ``ros2`` profile allows only CDR channels).

Images may also be uncompressed (:meth:`LogWriter.write_raw_image`: ``foxglove.RawImage`` /
``sensor_msgs/msg/Image``) or video access units (:meth:`LogWriter.write_video`: ``foxglove.CompressedVideo`` /
``foxglove_msgs/msg/CompressedVideo``, H.264 / H.265).

The true offset per frame is always a JSON channel (``reco.GroundTruthOffset``, degrees and metres).
Topics are listed in :mod:`reco_monitor.logs.schemas`. Every message is written with an explicit
``log_time`` (and ``publish_time``) equal to its header stamp: nothing depends on the wall clock, so the
same calls give the same bytes.

Chunks are closed every ``chunk_duration_s`` of log time (or ``chunk_size_bytes``), so a recorder that dies
loses at most the last chunk, and time windows can skip what they do not need.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from reco.geometry import rotation_to_quaternion
from reco.lenses import Lens
from reco_monitor.logs import schemas as S

__all__ = ["ENCODINGS", "COMPRESSIONS", "LogWriter", "camera_pose", "ns_to_stamp"]

ENCODINGS = ("protobuf", "json", "ros2")
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
_CLASS_COLORS = {"Car": (0.2, 0.6, 1.0), "Pedestrian": (1.0, 0.4, 0.2), "Cyclist": (0.3, 1.0, 0.3),
                 "Big Vehicle": (0.9, 0.8, 0.2)}


def ns_to_stamp(t_ns: int) -> tuple[int, int]:
    """``(sec, nsec)`` of a nanosecond timestamp."""
    return int(t_ns) // 1_000_000_000, int(t_ns) % 1_000_000_000


def camera_pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pose of the camera in the ego frame from an ego->camera extrinsic (4, 4).

    Returns:
        translation (3,) metres = the optical centre, and rotation quaternion (4,) ``[x, y, z, w]`` of
        camera -> ego: what a tf / Foxglove transform with parent ``ego`` and child the camera carries.
    """
    T = np.asarray(T, dtype=np.float64)
    rot_cam_to_ego = T[:3, :3].T
    centre = -rot_cam_to_ego @ T[:3, 3]
    quat = rotation_to_quaternion(torch.from_numpy(np.ascontiguousarray(rot_cam_to_ego))).numpy()
    return centre, quat


@dataclass
class _Camera:
    name: str
    width: int
    height: int
    K: np.ndarray
    T_nominal: np.ndarray
    lens: Lens | tuple[str, Sequence[float]] | None = None
    P: np.ndarray | None = None


class LogWriter:
    """Writes one MCAP log of one or more cameras.

    Args:
        path: output file (overwritten).
        encoding: "protobuf", "json" or "ros2".
        compression: "zstd", "lz4" or "none" (chunk compression).
        chunk_duration_s: close a chunk after this much log time.
        chunk_size_bytes: close a chunk after this many (uncompressed) bytes.
        transforms: "combined" writes one ``foxglove.FrameTransforms`` on ``/tf`` for all cameras,
            "per_camera" one ``foxglove.FrameTransform`` per camera on ``/<cam>/transform`` (Foxglove
            encodings only; ROS 2 always writes ``tf2_msgs/msg/TFMessage`` on ``/tf_static``).

    Use as a context manager, or call :meth:`close`; the summary (index) is written on close.
    """

    def __init__(self, path: str | Path, encoding: str = "protobuf", compression: str = "zstd", *,
                 chunk_duration_s: float = 1.0, chunk_size_bytes: int = 1 << 20, transforms: str = "combined"):
        if encoding not in ENCODINGS:
            raise ValueError(f"unknown encoding {encoding!r}; use one of {', '.join(ENCODINGS)}")
        if compression not in COMPRESSIONS:
            raise ValueError(f"unknown compression {compression!r}; use one of {', '.join(COMPRESSIONS)}")
        if transforms not in ("combined", "per_camera"):
            raise ValueError(f"transforms must be 'combined' or 'per_camera', got {transforms!r}")
        if chunk_duration_s <= 0 or chunk_size_bytes <= 0:
            raise ValueError("chunk_duration_s and chunk_size_bytes must be positive")
        self.path = Path(path)
        self.encoding = encoding
        self.compression = compression
        self._transforms = transforms
        self._chunk_ns = int(round(chunk_duration_s * 1e9))
        self._chunk_t0: int | None = None
        self._file = open(self.path, "wb")
        self._mcap = McapWriter(self._file, chunk_size=chunk_size_bytes, compression=COMPRESSIONS[compression])
        self._mcap.start(profile="", library="reco-monitor")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._ros2_encoders: dict[str, Any] = {}
        self._pb_classes: dict[str, Any] = {}
        self._cameras: dict[str, _Camera] = {}
        self._closed = False
        self.messages_written = 0

    # ------------------------------------------------------------------ public

    @property
    def cameras(self) -> list[str]:
        return list(self._cameras)

    def add_camera(self, name: str, width: int, height: int, K: np.ndarray, T_nominal: np.ndarray,
                   lens: Lens | tuple[str, Sequence[float]] | None = None, P: np.ndarray | None = None) -> None:
        """Declare a camera: its frame id ``name``, image size (pixels), intrinsics (3, 3) and nominal extrinsic (4, 4).

        ``lens``: its distortion, written as the calibration's ``distortion_model`` and ``D`` (None: plumb_bob
        with five zeros, a pinhole); a ``(model, coefficients)`` pair is written as is, unchecked (what a
        recorder may write, an unknown model included). ``P``: (3, 4) or (3, 3) projection matrix written
        (default ``[K | 0]``), e.g. the camera matrix of a rectified image.
        """
        if name in self._cameras:
            raise ValueError(f"camera {name!r} added twice")
        K = np.asarray(K, dtype=np.float64)
        T = np.asarray(T_nominal, dtype=np.float64)
        if K.shape != (3, 3) or T.shape != (4, 4):
            raise ValueError(f"K must be 3x3 and T_nominal 4x4, got {K.shape} and {T.shape}")
        if P is not None:
            P = np.asarray(P, dtype=np.float64)
            P = np.hstack([P, np.zeros((3, 1))]) if P.shape == (3, 3) else P.reshape(3, 4)
        self._cameras[name] = _Camera(name, int(width), int(height), K.copy(), T.copy(), lens, P)

    def write_calibration(self, t_ns: int, camera: str, K: np.ndarray | None = None, width: int | None = None,
                          height: int | None = None) -> None:
        """Intrinsics message of ``camera`` at ``t_ns``; new values replace the camera's for later calls."""
        cam = self._camera(camera)
        if K is not None:
            cam.K = np.asarray(K, dtype=np.float64).reshape(3, 3).copy()
        if width is not None:
            cam.width = int(width)
        if height is not None:
            cam.height = int(height)
        k = [float(v) for v in cam.K.reshape(-1)]
        r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        p = [k[0], k[1], k[2], 0.0, k[3], k[4], k[5], 0.0, k[6], k[7], k[8], 0.0]
        if cam.P is not None:
            p = [float(v) for v in cam.P.reshape(-1)]
        model, d = "plumb_bob", [0.0] * 5
        if isinstance(cam.lens, Lens):
            model, d = cam.lens.model, list(cam.lens.coefficients)
        elif cam.lens is not None:
            model, d = str(cam.lens[0]), [float(v) for v in cam.lens[1]]
        if self.encoding == "ros2":
            sec, nsec = ns_to_stamp(t_ns)
            msg = {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": cam.name}, "height": cam.height,
                   "width": cam.width, "distortion_model": model, "d": d, "k": k, "r": r, "p": p,
                   "binning_x": 0, "binning_y": 0,
                   "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}
            self._write_ros2(S.calibration_topic(cam.name, ros2=True), S.ROS2_CAMERA_INFO, t_ns, msg)
            return
        fields = {"frame_id": cam.name, "width": cam.width, "height": cam.height, "distortion_model": model,
                  "D": d, "K": k, "R": r, "P": p}
        self._write_foxglove(S.calibration_topic(cam.name), S.FOXGLOVE_CALIBRATION, t_ns, fields)

    def write_transform(self, t_ns: int, cameras: str | Sequence[str] | None = None,
                        T_nominal: np.ndarray | Mapping[str, np.ndarray] | None = None) -> None:
        """Nominal extrinsic(s) at ``t_ns``: transforms ``ego`` -> camera frame, for the given cameras (default all).

        All of them go in one message (``FrameTransforms`` / ``TFMessage``) unless ``transforms="per_camera"``.
        ``T_nominal`` replaces extrinsics (4, 4) for this and later calls: one matrix with a single camera,
        or a mapping camera -> matrix.
        """
        names = list(self._cameras) if cameras is None else ([cameras] if isinstance(cameras, str) else list(cameras))
        if T_nominal is not None:
            if not isinstance(T_nominal, Mapping):
                if len(names) != 1:
                    raise ValueError("a single T_nominal matrix needs a single camera; pass a mapping otherwise")
                T_nominal = {names[0]: T_nominal}
            for name, T in T_nominal.items():
                self._camera(name).T_nominal = np.asarray(T, dtype=np.float64).reshape(4, 4).copy()
        sec, nsec = ns_to_stamp(t_ns)
        poses = [(n, *camera_pose(self._camera(n).T_nominal)) for n in names]
        if self.encoding == "ros2":
            msg = {"transforms": [
                {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": S.EGO_FRAME}, "child_frame_id": n,
                 "transform": {"translation": _xyz(c), "rotation": _xyzw(q)}} for n, c, q in poses]}
            self._write_ros2(S.transform_topic(ros2=True), S.ROS2_TF, t_ns, msg)
            return
        items = [{"parent_frame_id": S.EGO_FRAME, "child_frame_id": n, "translation": _xyz(c), "rotation": _xyzw(q)}
                 for n, c, q in poses]
        if self._transforms == "per_camera":
            for item in items:
                self._write_foxglove(S.transform_topic(camera=item["child_frame_id"]), S.FOXGLOVE_TRANSFORM, t_ns,
                                     item)
        else:
            self._write_foxglove(S.transform_topic(), S.FOXGLOVE_TRANSFORMS, t_ns, {"transforms": items})

    def write_links(self, t_ns: int, links: Sequence[tuple[str, str, np.ndarray]]) -> None:
        """Transforms of a tree at ``t_ns`` in one message on the transform topic: ``(parent, child, T)`` with
        ``T`` (4, 4) parent -> child (``X_child = T @ X_parent``); e.g. ``ego -> mount`` and ``mount -> cam``.
        """
        sec, nsec = ns_to_stamp(t_ns)
        poses = [(parent, child, *camera_pose(T)) for parent, child, T in links]
        if self.encoding == "ros2":
            msg = {"transforms": [
                {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": p}, "child_frame_id": n,
                 "transform": {"translation": _xyz(c), "rotation": _xyzw(q)}} for p, n, c, q in poses]}
            self._write_ros2(S.transform_topic(ros2=True), S.ROS2_TF, t_ns, msg)
            return
        items = [{"parent_frame_id": p, "child_frame_id": n, "translation": _xyz(c), "rotation": _xyzw(q)}
                 for p, n, c, q in poses]
        self._write_foxglove(S.transform_topic(), S.FOXGLOVE_TRANSFORMS, t_ns, {"transforms": items})

    def write_image(self, camera: str, t_ns: int, data: bytes, format: str = "jpeg") -> None:
        """A compressed image (``format`` "jpeg" or "png") of ``camera`` at ``t_ns``."""
        cam = self._camera(camera)
        if self.encoding == "ros2":
            sec, nsec = ns_to_stamp(t_ns)
            msg = {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": cam.name}, "format": format,
                   "data": bytes(data)}
            self._write_ros2(S.image_topic(cam.name), S.ROS2_IMAGE, t_ns, msg)
            return
        self._write_foxglove(S.image_topic(cam.name), S.FOXGLOVE_IMAGE, t_ns,
                             {"frame_id": cam.name, "data": bytes(data), "format": format})

    def write_raw_image(self, camera: str, t_ns: int, data: bytes, width: int, height: int, step: int,
                        encoding: str = "rgb8") -> None:
        """An uncompressed image of ``camera`` at ``t_ns``: ``foxglove.RawImage`` (``sensor_msgs/msg/Image`` in
        ROS 2), ``height`` rows of ``step`` bytes in ``encoding`` (see :func:`reco_monitor.logs.raw.encode_raw`)."""
        cam = self._camera(camera)
        if self.encoding == "ros2":
            sec, nsec = ns_to_stamp(t_ns)
            msg = {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": cam.name}, "height": int(height),
                   "width": int(width), "encoding": encoding, "is_bigendian": 0, "step": int(step), "data": bytes(data)}
            self._write_ros2(S.image_topic(cam.name, "raw"), S.ROS2_RAW_IMAGE, t_ns, msg)
            return
        self._write_foxglove(S.image_topic(cam.name, "raw"), S.FOXGLOVE_RAW_IMAGE, t_ns,
                             {"frame_id": cam.name, "width": int(width), "height": int(height), "encoding": encoding,
                              "step": int(step), "data": bytes(data)})

    def write_video(self, camera: str, t_ns: int, data: bytes, format: str = "h264") -> None:
        """One access unit (Annex B) of ``camera``'s video at ``t_ns``: ``foxglove.CompressedVideo`` (in ROS 2
        ``foxglove_msgs/msg/CompressedVideo``), ``format`` "h264" or "h265"."""
        cam = self._camera(camera)
        if self.encoding == "ros2":
            sec, nsec = ns_to_stamp(t_ns)
            msg = {"timestamp": {"sec": sec, "nanosec": nsec}, "frame_id": cam.name, "data": bytes(data),
                   "format": format}
            self._write_ros2(S.image_topic(cam.name, "video"), S.ROS2_VIDEO, t_ns, msg)
            return
        self._write_foxglove(S.image_topic(cam.name, "video"), S.FOXGLOVE_VIDEO, t_ns,
                             {"frame_id": cam.name, "data": bytes(data), "format": format})

    def write_ground_truth(self, camera: str, t_ns: int, offset_true: np.ndarray, episodes: Iterable[Any] = (),
                           boxes: Any = None, frame_index: int | None = None, t_s: float | None = None) -> None:
        """Ground truth of one frame of ``camera``, at the frame's ``t_ns``.

        Args:
            offset_true: (6,) true offset from the calibration in force, radians / metres (stored in degrees / metres).
            episodes: episodes in progress (``scenario.Episode`` or dicts with kind, axis, start_s, end_s, ...).
            boxes: a ``reco.sample.Sample`` or a mapping with ``boxes_3d`` (N, 7) ego frame and optionally
                ``classes``, ``boxes_2d``, ``truncation``, ``occlusion``; None writes no boxes message.
            frame_index: the frame's index in the scenario; t_s: its time from the log start.
        """
        cam = self._camera(camera)
        off = np.asarray(offset_true, dtype=np.float64).reshape(6)
        sec, nsec = ns_to_stamp(t_ns)
        payload: dict[str, Any] = {"timestamp": {"sec": sec, "nsec": nsec}, "camera": cam.name}
        if frame_index is not None:
            payload["frame_index"] = int(frame_index)
        if t_s is not None:
            payload["t_s"] = float(t_s)
        for i, key in enumerate(("roll_deg", "pitch_deg", "yaw_deg")):
            payload[key] = math.degrees(float(off[i]))
        for i, key in enumerate(("tx_m", "ty_m", "tz_m")):
            payload[key] = float(off[3 + i])
        payload["episodes"] = [e.to_dict() if hasattr(e, "to_dict") else dict(e) for e in episodes]
        self._write_json(S.offset_topic(cam.name), S.GROUND_TRUTH_OFFSET_SCHEMA, t_ns, payload)
        if boxes is not None:
            self._write_boxes(cam.name, t_ns, boxes)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record (string -> string), e.g. ``("scenario", {"toml": text})``."""
        self._mcap.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    @property
    def mcap_writer(self) -> McapWriter:
        """The underlying ``mcap.writer.Writer``, for channels of other schemas beside the cameras' (a recorder's
        vendor topics, say); schemas and channels registered there are the caller's."""
        return self._mcap

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._mcap.finish()
        finally:
            self._file.close()

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ internals

    def _camera(self, name: str) -> _Camera:
        try:
            return self._cameras[name]
        except KeyError:
            raise ValueError(f"unknown camera {name!r}; add_camera() it first (cameras: {list(self._cameras)})") from None

    def _add(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str,
             t_ns: int, data: bytes) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")
        t_ns = int(t_ns)
        if self._chunk_t0 is None:
            self._chunk_t0 = t_ns
        elif t_ns - self._chunk_t0 >= self._chunk_ns:
            self._mcap.flush()  # closes the chunk in progress: chunks span at most chunk_duration_s
            self._chunk_t0 = t_ns
        if topic not in self._channels:
            if schema_name not in self._schemas:
                self._schemas[schema_name] = self._mcap.register_schema(schema_name, schema_encoding, schema_data)
            channel_id = self._mcap.register_channel(topic, message_encoding, self._schemas[schema_name])
            self._channels[topic] = (channel_id, schema_name)
        channel_id, registered = self._channels[topic]
        if registered != schema_name:
            raise ValueError(f"topic {topic!r} carries {registered}, cannot write a {schema_name}")
        self._mcap.add_message(channel_id=channel_id, log_time=t_ns, publish_time=t_ns, data=data)
        self.messages_written += 1

    def _write_json(self, topic: str, schema_name: str, t_ns: int, payload: Mapping[str, Any]) -> None:
        data = json.dumps(payload, separators=(",", ":")).encode()
        self._add(topic, schema_name, SchemaEncoding.JSONSchema, S.json_schema_bytes(schema_name),
                  MessageEncoding.JSON, t_ns, data)

    def _write_ros2(self, topic: str, schema_name: str, t_ns: int, msg: Mapping[str, Any]) -> None:
        encoder = self._ros2_encoders.get(schema_name)
        if encoder is None:
            # The public mcap_ros2 Writer owns its own mcap Writer; its CDR encoder is what we need here.
            from mcap_ros2._dynamic import serialize_dynamic

            encoder = serialize_dynamic(schema_name, S.ROS2_MSGDEFS[schema_name])[schema_name]
            self._ros2_encoders[schema_name] = encoder
        self._add(topic, schema_name, SchemaEncoding.ROS2, S.ROS2_MSGDEFS[schema_name].encode(), MessageEncoding.CDR,
                  t_ns, encoder(msg))

    def _write_foxglove(self, topic: str, schema_name: str, t_ns: int, fields: dict[str, Any]) -> None:
        """A Foxglove message from plain fields (+ timestamp), as protobuf or JSON depending on the encoding."""
        sec, nsec = ns_to_stamp(t_ns)
        if self.encoding == "json":
            payload = _json_ready(fields, sec, nsec)
            self._write_json(topic, schema_name, t_ns, payload)
            return
        cls = _protobuf_class(schema_name)
        msg = _protobuf_message(cls, fields, sec, nsec)
        self._add_protobuf(topic, cls, t_ns, msg.SerializeToString())

    def _add_protobuf(self, topic: str, cls: Any, t_ns: int, data: bytes) -> None:
        name = cls.DESCRIPTOR.full_name
        schema_data = b""
        if name not in self._schemas:
            from mcap_protobuf.schema import build_file_descriptor_set

            schema_data = build_file_descriptor_set(cls).SerializeToString()
        self._add(topic, name, SchemaEncoding.Protobuf, schema_data, MessageEncoding.Protobuf, t_ns, data)

    def _write_boxes(self, camera: str, t_ns: int, boxes: Any) -> None:
        get = (lambda k: getattr(boxes, k, None)) if not isinstance(boxes, Mapping) else boxes.get
        b3 = np.asarray(get("boxes_3d"), dtype=np.float64).reshape(-1, 7)
        n = len(b3)
        classes = get("classes")
        classes = [str(c) for c in classes] if classes is not None else [""] * n
        b2 = get("boxes_2d")
        b2 = np.asarray(b2, dtype=np.float64).reshape(-1, 4) if b2 is not None else np.full((n, 4), np.nan)
        trunc = get("truncation")
        trunc = np.asarray(trunc, dtype=np.float64).reshape(-1) if trunc is not None else np.zeros(n)
        occ = get("occlusion")
        occ = np.asarray(occ, dtype=np.int64).reshape(-1) if occ is not None else np.zeros(n, np.int64)
        sec, nsec = ns_to_stamp(t_ns)
        entities = []
        for i in range(n):
            x, y, z, w, h, length, yaw = (float(v) for v in b3[i])
            r, g, b = _CLASS_COLORS.get(classes[i], (0.8, 0.8, 0.8))
            entities.append({
                "frame_id": S.EGO_FRAME,
                "id": f"{camera}/{i}",
                "lifetime": {"sec": 0, "nsec": 0},
                "frame_locked": False,
                # The box in our own columns too, so reading it back is exact (see reader._boxes_from_scene).
                "metadata": [{"key": "class", "value": classes[i]},
                             {"key": "box_2d", "value": ",".join(repr(float(v)) for v in b2[i])},
                             {"key": "truncation", "value": repr(float(trunc[i]))},
                             {"key": "occlusion", "value": str(int(occ[i]))},
                             {"key": "box_3d", "value": ",".join(repr(v) for v in (x, y, z, w, h, length, yaw))}],
                "cubes": [{"pose": {"position": {"x": x, "y": y, "z": z},
                                    "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}},
                           "size": {"x": length, "y": w, "z": h},
                           "color": {"r": r, "g": g, "b": b, "a": 0.5}}],
            })
        fields = {"deletions": [{"type": 1}], "entities": entities}  # type 1 = ALL: each update replaces the last
        if self.encoding == "protobuf":
            cls = _protobuf_class(S.SCENE_UPDATE_SCHEMA)
            msg = _protobuf_message(cls, fields, sec, nsec)
            self._add_protobuf(S.boxes_topic(camera), cls, t_ns, msg.SerializeToString())
        else:
            self._write_json(S.boxes_topic(camera), S.SCENE_UPDATE_SCHEMA, t_ns, _json_ready(fields, sec, nsec))


def _xyz(v: np.ndarray) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _xyzw(q: np.ndarray) -> dict[str, float]:
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}


def _json_ready(fields: Mapping[str, Any], sec: int, nsec: int) -> dict[str, Any]:
    """Foxglove JSON: a ``timestamp`` {sec, nsec} on the message and its entities, bytes as base64."""
    out: dict[str, Any] = {"timestamp": {"sec": sec, "nsec": nsec}}
    for key, value in fields.items():
        if isinstance(value, (bytes, bytearray)):
            out[key] = base64.b64encode(value).decode("ascii")
        elif key in ("entities", "deletions"):
            out[key] = [{"timestamp": {"sec": sec, "nsec": nsec}, **item} for item in value]
        else:
            out[key] = value
    return out


_PB_MODULES = {
    S.FOXGLOVE_IMAGE: ("CompressedImage_pb2", "CompressedImage"),
    S.FOXGLOVE_RAW_IMAGE: ("RawImage_pb2", "RawImage"),
    S.FOXGLOVE_VIDEO: ("CompressedVideo_pb2", "CompressedVideo"),
    S.FOXGLOVE_CALIBRATION: ("CameraCalibration_pb2", "CameraCalibration"),
    S.FOXGLOVE_TRANSFORM: ("FrameTransform_pb2", "FrameTransform"),
    S.FOXGLOVE_TRANSFORMS: ("FrameTransforms_pb2", "FrameTransforms"),
    S.SCENE_UPDATE_SCHEMA: ("SceneUpdate_pb2", "SceneUpdate"),
}


def _protobuf_class(schema_name: str) -> Any:
    import importlib

    module, name = _PB_MODULES[schema_name]
    return getattr(importlib.import_module(f"foxglove_schemas_protobuf.{module}"), name)


def _protobuf_message(cls: Any, fields: Mapping[str, Any], sec: int, nsec: int) -> Any:
    """Build a protobuf message from nested plain fields; every ``timestamp`` field is set to (sec, nsec)."""
    msg = cls()
    _fill_protobuf(msg, fields, sec, nsec)
    return msg


def _fill_protobuf(msg: Any, fields: Mapping[str, Any], sec: int, nsec: int) -> None:
    descriptor = msg.DESCRIPTOR
    if "timestamp" in descriptor.fields_by_name:
        msg.timestamp.seconds = sec
        msg.timestamp.nanos = nsec
    for key, value in fields.items():
        field = descriptor.fields_by_name[key]
        if field.message_type is not None and field.is_repeated:
            container = getattr(msg, key)
            for item in value:
                _fill_protobuf(container.add(), item, sec, nsec)
        elif field.message_type is not None:
            sub = getattr(msg, key)
            if field.message_type.full_name == "google.protobuf.Duration":
                sub.seconds, sub.nanos = int(value["sec"]), int(value["nsec"])
            else:
                _fill_protobuf(sub, value, sec, nsec)
        elif field.is_repeated:
            getattr(msg, key).extend(value)
        else:
            setattr(msg, key, value)

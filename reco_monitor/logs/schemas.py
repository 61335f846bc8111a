"""Schema names, topics, JSON schemas and ROS 2 message definitions of the logs this project reads and writes.

Cameras are found by *schema* and *frame id*, never by topic name; the topic names below are only what
our writer uses:

===========================  =====================================  ==========================================
what                          foxglove (protobuf or JSON)            ROS 2 (CDR)
===========================  =====================================  ==========================================
images                        ``/<cam>/image/compressed``            ``/<cam>/image/compressed``
                              ``foxglove.CompressedImage``           ``sensor_msgs/msg/CompressedImage``
raw images                    ``/<cam>/image/raw``                   ``/<cam>/image/raw``
                              ``foxglove.RawImage``                  ``sensor_msgs/msg/Image``
video (H.264 / H.265)         ``/<cam>/video``                       ``/<cam>/video``
                              ``foxglove.CompressedVideo``           ``foxglove_msgs/msg/CompressedVideo``
intrinsics                    ``/<cam>/calibration``                 ``/<cam>/camera_info``
                              ``foxglove.CameraCalibration``         ``sensor_msgs/msg/CameraInfo``
nominal extrinsic             ``/tf`` ``foxglove.FrameTransforms``   ``/tf_static`` ``tf2_msgs/msg/TFMessage``
                              (or ``/<cam>/transform``
                              ``foxglove.FrameTransform``)
true offset (ground truth)    ``/ground_truth/<cam>/offset``         same, JSON ``reco.GroundTruthOffset``
3D boxes (ground truth)       ``/ground_truth/<cam>/boxes``          same, JSON ``foxglove.SceneUpdate``
                              ``foxglove.SceneUpdate``
===========================  =====================================  ==========================================

The extrinsic is a transform with parent ``ego`` and child the camera's frame id; as in tf and Foxglove,
its translation and rotation are the pose of the child in the parent: the camera pose ``C`` (camera ->
ego), so the extrinsic of the project's conventions is ``T = inv(C)``. ``ego`` is each camera's own ground
frame (project conventions); cameras on one pole share it.
"""

from __future__ import annotations

import json

__all__ = [
    "EGO_FRAME",
    "IMAGE_SCHEMAS",
    "RAW_IMAGE_SCHEMAS",
    "VIDEO_SCHEMAS",
    "CALIBRATION_SCHEMAS",
    "TRANSFORM_SCHEMAS",
    "GROUND_TRUTH_OFFSET_SCHEMA",
    "SCENE_UPDATE_SCHEMA",
    "JSON_SCHEMAS",
    "ROS2_MSGDEFS",
    "image_topic",
    "calibration_topic",
    "transform_topic",
    "offset_topic",
    "boxes_topic",
    "parse_ground_truth_topic",
]

EGO_FRAME = "ego"

FOXGLOVE_IMAGE = "foxglove.CompressedImage"
FOXGLOVE_CALIBRATION = "foxglove.CameraCalibration"
FOXGLOVE_TRANSFORM = "foxglove.FrameTransform"
FOXGLOVE_TRANSFORMS = "foxglove.FrameTransforms"
ROS2_IMAGE = "sensor_msgs/msg/CompressedImage"
ROS2_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
ROS2_TF = "tf2_msgs/msg/TFMessage"
GROUND_TRUTH_OFFSET_SCHEMA = "reco.GroundTruthOffset"
SCENE_UPDATE_SCHEMA = "foxglove.SceneUpdate"

# Uncompressed images and compressed video (see reco_monitor.logs.raw and reco_monitor.logs.video).
FOXGLOVE_RAW_IMAGE = "foxglove.RawImage"
FOXGLOVE_VIDEO = "foxglove.CompressedVideo"
ROS2_RAW_IMAGE = "sensor_msgs/msg/Image"
ROS2_VIDEO = "foxglove_msgs/msg/CompressedVideo"
RAW_IMAGE_SCHEMAS = frozenset({FOXGLOVE_RAW_IMAGE, ROS2_RAW_IMAGE, "sensor_msgs/Image"})
VIDEO_SCHEMAS = frozenset({FOXGLOVE_VIDEO, ROS2_VIDEO, "foxglove_msgs/CompressedVideo"})

# ROS 1 style names (without "/msg/") appear in some converted bags; accept them too.
IMAGE_SCHEMAS = frozenset({FOXGLOVE_IMAGE, ROS2_IMAGE, "sensor_msgs/CompressedImage"}) | RAW_IMAGE_SCHEMAS | VIDEO_SCHEMAS
CALIBRATION_SCHEMAS = frozenset({FOXGLOVE_CALIBRATION, ROS2_CAMERA_INFO, "sensor_msgs/CameraInfo"})
TRANSFORM_SCHEMAS = frozenset({FOXGLOVE_TRANSFORM, FOXGLOVE_TRANSFORMS, ROS2_TF, "tf2_msgs/TFMessage"})


def image_topic(camera: str, kind: str = "compressed") -> str:
    """``/<cam>/image/compressed``, ``/<cam>/image/raw`` (kind "raw") or ``/<cam>/video`` (kind "video")."""
    return {"raw": f"/{camera}/image/raw", "video": f"/{camera}/video"}.get(kind, f"/{camera}/image/compressed")


def calibration_topic(camera: str, ros2: bool = False) -> str:
    return f"/{camera}/camera_info" if ros2 else f"/{camera}/calibration"


def transform_topic(ros2: bool = False, camera: str | None = None) -> str:
    """``/tf`` (all cameras, FrameTransforms), ``/tf_static`` (ROS 2), or ``/<cam>/transform`` (one FrameTransform)."""
    if ros2:
        return "/tf_static"
    return f"/{camera}/transform" if camera else "/tf"


def offset_topic(camera: str) -> str:
    return f"/ground_truth/{camera}/offset"


def boxes_topic(camera: str) -> str:
    return f"/ground_truth/{camera}/boxes"


def parse_ground_truth_topic(topic: str) -> tuple[str, str] | None:
    """``("cam0", "offset" | "boxes")`` for a ground-truth topic, else None."""
    parts = topic.split("/")
    if len(parts) == 4 and parts[0] == "" and parts[1] == "ground_truth" and parts[3] in ("offset", "boxes"):
        return parts[2], parts[3]
    return None


# ----------------------------------------------------------------------------- JSON schemas (Foxglove's, trimmed)

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0,
                                                                     "maximum": 999999999}},
}
_VECTOR3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUATERNION = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_NUMBERS = {"type": "array", "items": {"type": "number"}}

_FRAME_TRANSFORM = {
    "title": FOXGLOVE_TRANSFORM,
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VECTOR3,
        "rotation": _QUATERNION,
    },
}

JSON_SCHEMAS: dict[str, dict] = {
    FOXGLOVE_IMAGE: {
        "title": FOXGLOVE_IMAGE,
        "description": "A compressed image",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
    FOXGLOVE_RAW_IMAGE: {
        "title": FOXGLOVE_RAW_IMAGE,
        "description": "A raw image",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0},
            "encoding": {"type": "string"},
            "step": {"type": "integer", "minimum": 0},
            "data": {"type": "string", "contentEncoding": "base64"},
        },
    },
    FOXGLOVE_VIDEO: {
        "title": FOXGLOVE_VIDEO,
        "description": "A single frame of a compressed video bitstream",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "data": {"type": "string", "contentEncoding": "base64"},
            "format": {"type": "string"},
        },
    },
    FOXGLOVE_CALIBRATION: {
        "title": FOXGLOVE_CALIBRATION,
        "description": "Camera calibration parameters",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "frame_id": {"type": "string"},
            "width": {"type": "integer", "minimum": 0},
            "height": {"type": "integer", "minimum": 0},
            "distortion_model": {"type": "string"},
            "D": _NUMBERS,
            "K": {**_NUMBERS, "minItems": 9, "maxItems": 9},
            "R": {**_NUMBERS, "minItems": 9, "maxItems": 9},
            "P": {**_NUMBERS, "minItems": 12, "maxItems": 12},
        },
    },
    FOXGLOVE_TRANSFORM: _FRAME_TRANSFORM,
    FOXGLOVE_TRANSFORMS: {
        "title": FOXGLOVE_TRANSFORMS,
        "description": "An array of FrameTransform messages",
        "type": "object",
        "properties": {"transforms": {"type": "array", "items": _FRAME_TRANSFORM}},
    },
    SCENE_UPDATE_SCHEMA: {
        "title": SCENE_UPDATE_SCHEMA,
        "description": "An update to the entities displayed in a 3D scene",
        "type": "object",
        "properties": {
            "deletions": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": _TIME, "type": {"type": "integer"}, "id": {"type": "string"}}}},
            "entities": {"type": "array", "items": {"type": "object", "properties": {
                "timestamp": _TIME,
                "frame_id": {"type": "string"},
                "id": {"type": "string"},
                "lifetime": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
                "frame_locked": {"type": "boolean"},
                "metadata": {"type": "array", "items": {"type": "object", "properties": {
                    "key": {"type": "string"}, "value": {"type": "string"}}}},
                "cubes": {"type": "array", "items": {"type": "object", "properties": {
                    "pose": {"type": "object", "properties": {"position": _VECTOR3, "orientation": _QUATERNION}},
                    "size": _VECTOR3,
                    "color": {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}},
                }}},
            }}},
        },
    },
    GROUND_TRUTH_OFFSET_SCHEMA: {
        "title": GROUND_TRUTH_OFFSET_SCHEMA,
        "description": "True offset of a camera from the calibration it was given, for one frame "
                       "(rotations in degrees, translations in metres; project conventions) and the "
                       "scenario episodes in progress.",
        "type": "object",
        "properties": {
            "timestamp": _TIME,
            "camera": {"type": "string"},
            "frame_index": {"type": "integer"},
            "t_s": {"type": "number"},
            **{k: {"type": "number"} for k in ("roll_deg", "pitch_deg", "yaw_deg", "tx_m", "ty_m", "tz_m")},
            "episodes": {"type": "array", "items": {"type": "object", "properties": {
                "kind": {"type": "string", "enum": ["transient", "persistent"]},
                "axis": {"type": "string", "enum": ["roll", "pitch", "yaw", "tx", "ty", "tz"]},
                "start_s": {"type": "number"},
                "end_s": {"type": "number"},
                "source": {"type": "string"},
                "amplitude": {"type": "number"},
                "unit": {"type": "string"},
                "closed_s": {"type": ["number", "null"]},
            }}},
        },
    },
}


def json_schema_bytes(name: str) -> bytes:
    return json.dumps(JSON_SCHEMAS[name], separators=(",", ":"), sort_keys=True).encode()


# ----------------------------------------------------------------------------- ROS 2 message definitions

_SEP = "\n" + "=" * 80 + "\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
_TIME_MSG = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"

ROS2_MSGDEFS: dict[str, str] = {
    ROS2_IMAGE: _SEP.join([
        "std_msgs/Header header\nstring format\nuint8[] data",
        _HEADER,
        _TIME_MSG,
    ]),
    ROS2_RAW_IMAGE: _SEP.join([
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
        "uint8[] data",
        _HEADER,
        _TIME_MSG,
    ]),
    ROS2_VIDEO: _SEP.join([
        "builtin_interfaces/Time timestamp\nstring frame_id\nuint8[] data\nstring format",
        _TIME_MSG,
    ]),
    ROS2_CAMERA_INFO: _SEP.join([
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
        "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
        "sensor_msgs/RegionOfInterest roi",
        _HEADER,
        _TIME_MSG,
        "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\n"
        "bool do_rectify",
    ]),
    ROS2_TF: _SEP.join([
        "geometry_msgs/TransformStamped[] transforms",
        "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/Transform transform",
        _HEADER,
        _TIME_MSG,
        "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\ngeometry_msgs/Quaternion rotation",
        "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z",
        "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1",
    ]),
}

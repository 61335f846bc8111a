"""DAIR-V2X-I (single infrastructure side) loader yielding :class:`reco.sample.Sample`.

On-disk layout (paths in ``data_info.json`` are relative to the root)::

    data_info.json                         list of frames (image_path, calib_*_path, label_*_path, ...)
    image/{id}.jpg
    calib/camera_intrinsic/{id}.json       cam_K: 9 numbers, row-major 3x3; cam_D: plumb_bob distortion (optional)
    calib/virtuallidar_to_camera/{id}.json rotation: 3x3, translation: 3x1 (virtual LiDAR -> camera)
    label/camera/{id}.json                 list of objects annotated on the image (read by default)
    label/virtuallidar/{id}.json           the same objects annotated on the point cloud (``labels="virtuallidar"``)

Labels (``labels``). Both label folders hold box centres in the virtual-LiDAR frame. ``"camera"`` (default)
reads ``label/camera`` (``data_info.json`` key ``label_camera_std_path``, the release's name, or
``label_camera_path``): these are timed to the image, as DAIR-V2X's image configs (``--label-type camera``),
its image visualiser and BEVHeight read them. ``"virtuallidar"`` reads ``label/virtuallidar``
(``label_lidar_std_path`` or ``label_virtuallidar_path``), timed to the point cloud: moving objects can be
frames away from where the image shows them. Rows whose dimensions are all zero are dropped (as every
reference does): they are no box.

Frames. The virtual-LiDAR frame is ground-aligned (z up, ground at z = 0) but its origin and heading are
arbitrary. With ``frame="ego"`` (default) the loader re-expresses everything in the project's ego frame by a
planar rigid transform ``E`` (ego <- virtual LiDAR): z is kept, the origin moves to the ground point below the
camera's optical centre, and the frame turns about z so that +x is the optical axis projected on the ground
(y left). Then ``T_nominal = T_lidar_to_cam @ inv(E)``, box centres are ``E @ centre`` and
``yaw_ego = yaw_lidar - heading`` with ``heading`` the optical axis' direction in the virtual-LiDAR frame.
``frame="lidar"`` keeps the raw virtual-LiDAR frame (``T_nominal = T_lidar_to_cam``).

Classes (``protocol`` with ``merge_classes=True``):
    * ``"bevheight"`` (default; BEVHeight's converter, whose numbers the RECO paper and its peers report):
      Car <- Car, Truck, Van, Bus; Cyclist <- Cyclist, Tricyclist, Motorcyclist, Barrowlist; Pedestrian.
    * ``"official"`` (DAIR-V2X's own evaluation): Car <- Car, Truck, Van, Bus; Pedestrian; Cyclist <- Cyclist
      only: Tricyclist, Motorcyclist and Barrowlist are left out of the evaluation, so they are dropped.
    Everything else (TrafficCone, ...) is dropped.
    With ``merge_classes=False`` (either protocol; vehicles split, as close to the raw types as
    :data:`reco.sample.CLASSES` allows):
      Car <- Car, Van; "Big Vehicle" <- Truck, Bus; Pedestrian; Cyclist <- Cyclist only. Tricyclist,
      Motorcyclist and Barrowlist have no project class of their own and are dropped, as is TrafficCone.
    Type names are matched case-insensitively.

Lens: a non-zero ``cam_D`` (k1, k2, p1, p2[, k3], OpenCV's plumb_bob) is undone with ``undistort=True``
(default): the image is undistorted to the pinhole ``cam_K`` (``reco.lenses.undistort_image``) and each 2D box
becomes the bounding box of its undistorted corners. All zero or absent: nothing is done.

Truncation (both protocols): DAIR stores an integer ``truncated_state`` (0 none, 1 horizontal,
2 vertical); 1 and 2 map to ``truncation = 1.0`` so that every truncated object is ignored at every difficulty, 0 maps to 0.0.
Occlusion is ``occluded_state`` (0, 1, 2).

Split ids missing from ``data_info.json`` raise ``DatasetError`` by default: a split that silently loses
frames changes every AP computed on it. DAIR-V2X's own loader keeps the frames of ``data_info.json`` that
are in the split, i.e. skips such ids; ``skip_missing_ids=True`` does the same and lists them in
``DairV2XI.skipped_ids`` so that the caller can report them.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterator

import numpy as np

from reco.boxes import wrap_angle
from reco.data.errors import DatasetError, as_array, get_key, load_json, read_image_rgb, read_lines
from reco.lenses import Lens, LensError, lens_from_calibration, undistort_image, undistort_normalised
from reco.sample import Sample

__all__ = [
    "DairV2XI",
    "DAIR_CLASS_MAP_MERGED",
    "DAIR_CLASS_MAP_OFFICIAL",
    "DAIR_CLASS_MAP_SPLIT",
    "LABEL_SOURCES",
    "PROTOCOLS",
    "read_intrinsics",
    "read_distortion",
    "undistort_boxes_2d",
    "read_lidar_to_camera",
    "read_labels",
    "ego_from_lidar",
    "transform_boxes_planar",
]

#: Raw DAIR type (lower case) -> project class with ``merge_classes=True``.
DAIR_CLASS_MAP_MERGED: dict[str, str] = {
    "car": "Car", "truck": "Car", "van": "Car", "bus": "Car",
    "pedestrian": "Pedestrian",
    "cyclist": "Cyclist", "tricyclist": "Cyclist", "motorcyclist": "Cyclist", "barrowlist": "Cyclist",
}
#: Raw DAIR type (lower case) -> project class, DAIR-V2X's own evaluation (``protocol="official"``).
DAIR_CLASS_MAP_OFFICIAL: dict[str, str] = {
    "car": "Car", "truck": "Car", "van": "Car", "bus": "Car", "pedestrian": "Pedestrian", "cyclist": "Cyclist",
}
#: Class protocols: BEVHeight's (the paper's numbers) and DAIR-V2X's own evaluation.
PROTOCOLS: tuple[str, ...] = ("bevheight", "official")
#: Raw DAIR type (lower case) -> project class with ``merge_classes=False``.
DAIR_CLASS_MAP_SPLIT: dict[str, str] = {
    "car": "Car", "van": "Car", "truck": "Big Vehicle", "bus": "Big Vehicle",
    "pedestrian": "Pedestrian", "cyclist": "Cyclist",
}

#: ``data_info.json`` keys; labels accept the names of the notes and of the DAIR-V2X release.
_IMAGE_KEY = "image_path"
_INTRINSIC_KEY = "calib_camera_intrinsic_path"
_EXTRINSIC_KEY = "calib_virtuallidar_to_camera_path"
#: Label folder -> its ``data_info.json`` keys, the release's (``*_std_path``) first.
_LABEL_KEYS: dict[str, tuple[str, str]] = {
    "camera": ("label_camera_std_path", "label_camera_path"),
    "virtuallidar": ("label_lidar_std_path", "label_virtuallidar_path"),
}
#: Label sources: ``label/camera`` (timed to the image, default) or ``label/virtuallidar``.
LABEL_SOURCES: tuple[str, ...] = tuple(_LABEL_KEYS)
_TIMESTAMP_KEY = "image_timestamp"  # microseconds, as a string or number


def _number(value, path: Path, field: str) -> float:
    """One finite number (a JSON number or a numeric string) or ``DatasetError``."""
    return float(as_array(value, (), path, field))


def read_intrinsics(path: Path) -> np.ndarray:
    """(3, 3) intrinsics in pixels from a DAIR ``camera_intrinsic`` JSON (``cam_K``, 9 numbers row-major)."""
    data = load_json(path, "camera intrinsics JSON")
    return as_array(get_key(data, "cam_K", path, "camera intrinsics"), (3, 3), path, "cam_K")


def read_distortion(path: Path) -> Lens | None:
    """The plumb_bob lens of a DAIR ``camera_intrinsic`` JSON (``cam_D``), None when absent or all zero."""
    data = load_json(path, "camera intrinsics JSON")
    if data.get("cam_D") is None:
        return None
    D = np.asarray(data["cam_D"], dtype=object).reshape(-1)
    values = as_array(list(D), (len(D),), path, "cam_D")
    try:
        return lens_from_calibration("plumb_bob", values.tolist())
    except LensError as exc:
        raise DatasetError(path, f"cam_D: {exc}") from None


def undistort_boxes_2d(boxes_2d: np.ndarray, K: np.ndarray, lens: Lens) -> np.ndarray:
    """(N, 4) ``x1 y1 x2 y2`` pixel boxes of the distorted image -> the bounding boxes of their undistorted corners."""
    boxes = np.asarray(boxes_2d, dtype=np.float64).reshape(-1, 4)
    corners = boxes[:, [[0, 1], [2, 1], [0, 3], [2, 3]]]  # (N, 4, 2)
    xy = np.stack([(corners[..., 0] - K[0, 2]) / K[0, 0], (corners[..., 1] - K[1, 2]) / K[1, 1]], axis=-1)
    und = undistort_normalised(lens, xy)
    u, v = und[..., 0] * K[0, 0] + K[0, 2], und[..., 1] * K[1, 1] + K[1, 2]
    return np.stack([u.min(axis=1), v.min(axis=1), u.max(axis=1), v.max(axis=1)], axis=1)


def read_lidar_to_camera(path: Path) -> np.ndarray:
    """(4, 4) virtual LiDAR -> camera transform (metres) from ``rotation`` (3x3) and ``translation`` (3x1)."""
    data = load_json(path, "virtuallidar_to_camera JSON")
    rotation = as_array(get_key(data, "rotation", path, "extrinsic"), (3, 3), path, "rotation")
    translation = as_array(get_key(data, "translation", path, "extrinsic"), (3,), path, "translation")
    if np.abs(rotation @ rotation.T - np.eye(3)).max() > 1e-2 or np.linalg.det(rotation) < 0:
        raise DatasetError(path, "rotation is not a rotation matrix (R @ R.T != I or det(R) < 0)")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation, translation
    return T


def _class_map(merge_classes: bool, protocol: str) -> dict[str, str]:
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    if not merge_classes:
        return DAIR_CLASS_MAP_SPLIT
    return DAIR_CLASS_MAP_MERGED if protocol == "bevheight" else DAIR_CLASS_MAP_OFFICIAL


def read_labels(path: Path, merge_classes: bool = True, protocol: str = "bevheight") -> dict[str, np.ndarray]:
    """Objects of a DAIR ``label/camera`` or ``label/virtuallidar`` JSON, in the virtual-LiDAR frame.

    Returns:
        dict with ``boxes_3d`` (N, 7) ``x, y, z, w, h, l, yaw`` (centre in metres, yaw about z in radians),
        ``classes`` (N,), ``boxes_2d`` (N, 4) pixels, ``truncation`` (N,) in {0, 1}, ``occlusion`` (N,).
        Objects whose type has no project class under ``merge_classes`` / ``protocol`` and rows whose
        dimensions are all zero are dropped (see the module docstring).
    """
    class_map = _class_map(merge_classes, protocol)
    objects = load_json(path, "label JSON")
    if not isinstance(objects, list):
        raise DatasetError(path, f"label JSON must be a list of objects, got {type(objects).__name__}")
    rows: list[tuple] = []
    for index, obj in enumerate(objects):
        where = f"object {index}"
        raw_type = get_key(obj, "type", path, where)
        if not isinstance(raw_type, str):
            raise DatasetError(path, f"{where}: type must be a string, got {raw_type!r}")
        cls = class_map.get(raw_type.strip().lower())
        if cls is None:
            continue

        def number(value, field: str, where: str = where) -> float:
            return _number(value, path, f"{where} {field}")

        dims = get_key(obj, "3d_dimensions", path, where)
        loc = get_key(obj, "3d_location", path, where)
        box2d = get_key(obj, "2d_box", path, where)
        box_3d = [number(get_key(loc, k, path, f"{where} 3d_location"), f"3d_location.{k}") for k in "xyz"]
        box_3d += [number(get_key(dims, k, path, f"{where} 3d_dimensions"), f"3d_dimensions.{k}") for k in "whl"]
        box_3d.append(number(get_key(obj, "rotation", path, where), "rotation"))
        box_2d = [number(get_key(box2d, k, path, f"{where} 2d_box"), f"2d_box.{k}")
                  for k in ("xmin", "ymin", "xmax", "ymax")]
        truncated = int(number(get_key(obj, "truncated_state", path, where), "truncated_state"))
        occluded = int(number(get_key(obj, "occluded_state", path, where), "occluded_state"))
        if truncated not in (0, 1, 2) or occluded not in (0, 1, 2):
            raise DatasetError(path, f"{where}: truncated_state and occluded_state must be 0, 1 or 2, "
                                     f"got {truncated} and {occluded}")
        if box_3d[3] == box_3d[4] == box_3d[5] == 0.0:  # a zero-size row: no box (dropped by every reference)
            continue
        rows.append((box_3d, cls, box_2d, 1.0 if truncated else 0.0, occluded))
    return {
        "boxes_3d": np.array([r[0] for r in rows], dtype=np.float64).reshape(-1, 7),
        "classes": np.array([r[1] for r in rows], dtype=object).reshape(-1),
        "boxes_2d": np.array([r[2] for r in rows], dtype=np.float64).reshape(-1, 4),
        "truncation": np.array([r[3] for r in rows], dtype=np.float64).reshape(-1),
        "occlusion": np.array([r[4] for r in rows], dtype=np.int64).reshape(-1),
    }


def ego_from_lidar(T_lidar_to_cam: np.ndarray) -> np.ndarray:
    """Planar rigid transform ``E`` (4, 4) mapping virtual-LiDAR points to the ego frame (metres).

    The ego origin is the ground point (z = 0) below the optical centre ``c = -R.T @ t``; ego +x is the optical
    axis (third row of ``R``) projected on the ground. ``E = [[Rz(-heading), -Rz(-heading) @ (c_x, c_y, 0)], [0, 1]]``
    with ``heading = atan2(axis_y, axis_x)`` in radians; z is unchanged.

    Raises:
        ValueError: the optical axis is vertical, so no forward direction exists.
    """
    rotation, translation = T_lidar_to_cam[:3, :3], T_lidar_to_cam[:3, 3]
    centre = -rotation.T @ translation
    axis = rotation[2]
    if math.hypot(axis[0], axis[1]) < 1e-6:
        raise ValueError("the camera's optical axis is vertical: the ego x direction is undefined")
    heading = math.atan2(axis[1], axis[0])
    c, s = math.cos(heading), math.sin(heading)
    E = np.eye(4)
    E[:2, :2] = [[c, s], [-s, c]]
    E[:2, 3] = -E[:2, :2] @ centre[:2]
    return E


def transform_boxes_planar(boxes_3d: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Apply a planar rigid transform ``E`` (4, 4) (rotation about z only) to boxes (N, 7) ``x, y, z, w, h, l, yaw``."""
    out = np.array(boxes_3d, dtype=np.float64).reshape(-1, 7)
    out[:, :3] = out[:, :3] @ E[:3, :3].T + E[:3, 3]
    out[:, 6] = wrap_angle(out[:, 6] + math.atan2(E[1, 0], E[0, 0]))
    return out


def _read_split_ids(split_file: Path, split: str | None) -> list[str]:
    """Frame ids of ``split`` from a DAIR split JSON (``{"train": [...], "val": [...]}``), or of a plain list
    (a JSON list or a text file with one id per line, in which case ``split`` must be None)."""
    split_file = Path(split_file)
    if split_file.suffix.lower() == ".json":
        data = load_json(split_file, "split file")
    else:
        data = [line for line in read_lines(split_file, "split file") if line]
    if isinstance(data, dict):
        if split is None:
            raise ValueError(f"{split_file} holds the splits {sorted(data)}: pass split='train' or 'val'")
        ids = get_key(data, split, split_file, "split file")
    else:
        if split is not None:
            raise ValueError(f"{split_file} is a plain list of frame ids, not a split JSON: pass split=None")
        ids = data
    if not isinstance(ids, list) or not all(isinstance(i, (str, int)) for i in ids):
        raise DatasetError(split_file, f"split {split!r} must be a list of frame ids")
    return [str(i) for i in ids]


class DairV2XI:
    """DAIR-V2X-I frames as :class:`reco.sample.Sample` (see the module docstring for frames and classes).

    Args:
        root: data-set root (holds ``data_info.json``).
        split: None (every frame in ``data_info.json``), "train" or "val" (needs ``split_file``).
        split_file: DAIR split JSON (``single-infrastructure-split-data.json``: ``{"train": [ids], "val": [ids]}``),
            or a plain list of ids (JSON list or text, one per line) used with ``split=None``.
        merge_classes: class mapping, see :data:`DAIR_CLASS_MAP_MERGED` and :data:`DAIR_CLASS_MAP_SPLIT`.
        frame: "ego" (project ego frame) or "lidar" (raw virtual-LiDAR frame).
        undistort: undo a non-zero ``cam_D`` (image and 2D boxes, see the module docstring); False hands the
            images on as stored.
        labels: "camera" (``label/camera``, timed to the image; default) or "virtuallidar".
        protocol: class rules, "bevheight" (default, the paper's) or "official" (DAIR-V2X's evaluation).
        skip_missing_ids: skip split ids that ``data_info.json`` lacks, as DAIR-V2X's loader does (listed in
            ``skipped_ids``), instead of raising ``DatasetError``.

    Each sample has ``sample_id`` = frame id (image file stem), ``camera = "dair"``, ``timestamp_s`` from
    ``image_timestamp`` (microseconds) when present else 0, and ``offset_true = None``. ``data_info.json``
    is checked when the loader is built; the per-frame files are read (and checked) by ``__getitem__``.
    """

    camera = "dair"

    def __init__(
        self,
        root: str | Path,
        split: str | None = None,
        split_file: str | Path | None = None,
        merge_classes: bool = True,
        frame: str = "ego",
        undistort: bool = True,
        labels: str = "camera",
        protocol: str = "bevheight",
        skip_missing_ids: bool = False,
    ) -> None:
        if frame not in ("ego", "lidar"):
            raise ValueError(f"frame must be 'ego' or 'lidar', got {frame!r}")
        if labels not in LABEL_SOURCES:
            raise ValueError(f"labels must be one of {LABEL_SOURCES}, got {labels!r}")
        _class_map(merge_classes, protocol)  # validates protocol
        self.labels = labels
        self.protocol = protocol
        #: Split ids not in ``data_info.json`` that were skipped (``skip_missing_ids=True``), in split order.
        self.skipped_ids: list[str] = []
        if split not in (None, "train", "val"):
            raise ValueError(f"split must be None, 'train' or 'val', got {split!r}")
        if split is not None and split_file is None:
            raise ValueError(f"split={split!r} needs split_file= (DAIR's single-infrastructure-split-data.json)")
        self.root = Path(root)
        self.merge_classes = bool(merge_classes)
        self.frame = frame
        self.undistort = bool(undistort)
        info_path = self.root / "data_info.json"
        infos = load_json(info_path, "data_info.json")
        if not isinstance(infos, list):
            raise DatasetError(info_path, f"data_info.json must be a list of frames, got {type(infos).__name__}")
        self._frames = [self._parse_info(info_path, index, info) for index, info in enumerate(infos)]
        if split_file is not None:
            wanted = _read_split_ids(Path(split_file), split)
            by_id = {f["id"]: f for f in self._frames}
            missing = [i for i in wanted if i not in by_id]
            if missing and skip_missing_ids:
                self.skipped_ids = missing
                wanted = [i for i in wanted if i in by_id]
            elif missing:
                raise DatasetError(split_file, f"{len(missing)} frame id(s) of split {split!r} are not in "
                                               f"{info_path}, e.g. {missing[:3]}")
            self._frames = [by_id[i] for i in wanted]

    def _parse_info(self, info_path: Path, index: int, info: dict) -> dict:
        where = f"frame {index}"
        paths = {}
        for name, key in (("image", _IMAGE_KEY), ("intrinsic", _INTRINSIC_KEY), ("extrinsic", _EXTRINSIC_KEY)):
            paths[name] = get_key(info, key, info_path, where)
        keys = _LABEL_KEYS[self.labels]
        label_key = next((k for k in keys if k in info), None)
        if label_key is None:
            raise DatasetError(info_path, f"{where}: missing key '{keys[0]}' (or '{keys[1]}')")
        paths["label"] = info[label_key]
        for name, value in paths.items():
            if not isinstance(value, str) or not value:
                raise DatasetError(info_path, f"{where}: the {name} path must be a non-empty string, got {value!r}")
        timestamp_s = 0.0
        if info.get(_TIMESTAMP_KEY) not in (None, ""):
            timestamp_s = _number(info[_TIMESTAMP_KEY], info_path, f"{where} {_TIMESTAMP_KEY}") * 1e-6
        return {"id": Path(paths["image"]).stem, "timestamp_s": timestamp_s,
                **{name: self.root / value for name, value in paths.items()}}

    @property
    def frame_ids(self) -> list[str]:
        """Frame ids in loader order."""
        return [f["id"] for f in self._frames]

    def __len__(self) -> int:
        return len(self._frames)

    def __iter__(self) -> Iterator[Sample]:
        for index in range(len(self)):
            yield self[index]

    def __getitem__(self, index: int) -> Sample:
        frame = self._frames[index]  # IndexError for an index out of range, as for a list
        K = read_intrinsics(frame["intrinsic"])
        T = read_lidar_to_camera(frame["extrinsic"])
        labels = read_labels(frame["label"], self.merge_classes, self.protocol)
        if self.frame == "ego":
            try:
                E = ego_from_lidar(T)
            except ValueError as exc:
                raise DatasetError(frame["extrinsic"], str(exc)) from None
            T = T @ np.linalg.inv(E)
            labels["boxes_3d"] = transform_boxes_planar(labels["boxes_3d"], E)
        image = read_image_rgb(frame["image"])
        lens = read_distortion(frame["intrinsic"]) if self.undistort else None
        if lens is not None:
            image = undistort_image(image, K, lens)
            labels["boxes_2d"] = undistort_boxes_2d(labels["boxes_2d"], K, lens)
        return Sample(
            image=image, K=K, T_nominal=T, **labels, offset_true=None,
            timestamp_s=frame["timestamp_s"], camera=self.camera, sample_id=frame["id"],
        )

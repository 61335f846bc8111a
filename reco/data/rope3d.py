"""Rope3D loader yielding :class:`reco.sample.Sample`.

On-disk layout (KITTI-like, one file per frame id)::

    image_2/{id}.jpg      (some releases name the folder ``image``; both are tried, .jpg then .png)
    label_2/{id}.txt      15 columns: type trunc occ alpha x1 y1 x2 y2 h w l x y z ry (camera frame)
    calib/{id}.txt        a line ``P2: p00 ... p23`` (12 numbers, row-major 3x4); K = P2[:, :3] (a non-zero
                          4th column, zero in Rope3D, is a camera shift folded into the plane and boxes)
    denorm/{id}.txt       one line ``a b c d``: the ground plane a*x + b*y + c*z + d = 0 in camera coordinates

Ego frame (derived per frame from the ground plane, camera frame = OpenCV):
    z up = the plane's unit normal oriented toward the camera (the camera is above the ground), origin = the
    foot of the optical centre on the plane (so the camera height is the centre's distance to the plane),
    x = the optical axis projected on the plane, y = z cross x (left). ``T_nominal`` maps ego -> camera.

Boxes (KITTI semantics): ``x y z`` is the bottom centre of the box in the camera frame, ``h w l`` are metres and
``ry`` is the heading angle. As in the Rope3D devkit, ``ry`` rotates the box about the camera y axis in a
"level" frame that is then tilted onto the ground by the smallest rotation taking camera -y to the ground normal;
the heading direction in the camera frame is therefore ``R_tilt @ (cos ry, 0, -sin ry)`` (which reduces to
``(cos ry, 0, -sin ry)`` for a camera whose y axis is perpendicular to the ground). The ego box centre is
the bottom centre raised by h/2 along ego z, and yaw is the heading's angle in the ego x-y plane.

Protocols (``protocol``), where the references differ:
    * ``"bevheight"`` (default; BEVHeight's ``rope2kitti`` converter, whose numbers the RECO paper and its
      peers report): classes (``merge_classes=True``) Car <- car, van; "Big Vehicle" <- truck, bus;
      Pedestrian <- pedestrian; Cyclist <- cyclist, tricyclist, motorcyclist; barrow, trafficcone and
      everything else dropped. Truncation is set to 0 for every object (the converter writes 0), so no
      object is ignored for truncation.
    * ``"official"`` (Rope3D's devkit): the same classes except barrow -> Pedestrian. Truncation is the
      stored number clipped to [0, 1] and compared with the difficulty limits (0.15 / 0.3 / 0.5), so an
      object stored as truncated (>= 1) is ignored at every difficulty.
    Rows whose dimensions are all zero (present in real files, e.g. a motorcyclist ``0 0 0``) are dropped
    under both protocols, as every reference does: they are no box.

Classes with ``merge_classes=False`` (either protocol; vehicles split, no renaming of two- and
three-wheelers, as the DAIR loader's ``merge_classes=False``): Car <- car, van; "Big Vehicle" <- truck,
bus; Pedestrian; Cyclist <- cyclist only; tricyclist, motorcyclist and barrow are dropped.
Type names are matched case-insensitively.

Occlusion is ``int(occ)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np

from reco.data.errors import DatasetError, read_image_rgb, read_lines
from reco.sample import Sample

__all__ = [
    "Rope3D",
    "ROPE3D_CLASS_MAP_MERGED",
    "ROPE3D_CLASS_MAP_OFFICIAL",
    "PROTOCOLS",
    "ROPE3D_CLASS_MAP_SPLIT",
    "IMAGE_DIRS",
    "IMAGE_EXTENSIONS",
    "read_p2",
    "read_denorm",
    "ego_to_camera_from_plane",
    "tilt_rotation",
    "read_labels",
    "labels_to_ego",
]

#: Raw Rope3D type (lower case) -> project class with ``merge_classes=True``.
ROPE3D_CLASS_MAP_MERGED: dict[str, str] = {
    "car": "Car", "van": "Car", "truck": "Big Vehicle", "bus": "Big Vehicle", "pedestrian": "Pedestrian",
    "cyclist": "Cyclist", "tricyclist": "Cyclist", "motorcyclist": "Cyclist",
}
#: Raw Rope3D type (lower case) -> project class, Rope3D devkit's classes (``protocol="official"``).
ROPE3D_CLASS_MAP_OFFICIAL: dict[str, str] = {**ROPE3D_CLASS_MAP_MERGED, "barrow": "Pedestrian"}
#: Protocols: BEVHeight's converter (the paper's numbers) and Rope3D's devkit.
PROTOCOLS: tuple[str, ...] = ("bevheight", "official")
#: Raw Rope3D type (lower case) -> project class with ``merge_classes=False``.
ROPE3D_CLASS_MAP_SPLIT: dict[str, str] = {
    "car": "Car", "van": "Car", "truck": "Big Vehicle", "bus": "Big Vehicle", "pedestrian": "Pedestrian",
    "cyclist": "Cyclist",
}
#: Image folder names tried, in order, and image file extensions tried in each.
IMAGE_DIRS: tuple[str, ...] = ("image_2", "image")
IMAGE_EXTENSIONS: tuple[str, ...] = (".jpg", ".png")

_LABEL_COLUMNS = 15


def _numbers(fields: list[str], path: Path, where: str) -> np.ndarray:
    """Fields as finite float64 numbers, or ``DatasetError`` naming the first bad field."""
    try:
        values = np.array([float(f) for f in fields], dtype=np.float64)
    except ValueError:
        bad = next(f for f in fields if not _is_float(f))
        raise DatasetError(path, f"{where}: non-numeric field {bad!r}") from None
    if not np.all(np.isfinite(values)):
        raise DatasetError(path, f"{where}: non-finite value")
    return values


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def read_p2(path: Path) -> np.ndarray:
    """(3, 4) projection matrix ``P2`` (pixels) from a KITTI-style calib file (line ``P2:`` with 12 numbers)."""
    for number, line in enumerate(read_lines(path, "calib file"), start=1):
        key, sep, rest = line.partition(":")
        if sep and key.strip() == "P2":
            fields = rest.split()
            if len(fields) != 12:
                raise DatasetError(path, f"line {number}: P2 must have 12 numbers, got {len(fields)}")
            return _numbers(fields, path, f"line {number} (P2)").reshape(3, 4)
    raise DatasetError(path, "no 'P2:' line in calib file")


def read_denorm(path: Path) -> np.ndarray:
    """(4,) ground plane ``a, b, c, d`` (camera coordinates, metres) from the first non-blank line of a denorm file."""
    lines = [(n, line) for n, line in enumerate(read_lines(path, "denorm file"), start=1) if line]
    if not lines:
        raise DatasetError(path, "denorm file is empty (expected one line 'a b c d')")
    number, line = lines[0]
    fields = line.split()
    if len(fields) != 4:
        raise DatasetError(path, f"line {number}: expected 4 numbers 'a b c d', got {len(fields)}")
    return _numbers(fields, path, f"line {number}")


def ego_to_camera_from_plane(plane: np.ndarray) -> np.ndarray:
    """Ego -> camera extrinsic (4, 4) derived from a ground plane ``a*x + b*y + c*z + d = 0`` in camera coordinates.

    Ego z is the unit normal oriented toward the camera, the origin is the foot ``-h * z`` of the optical
    centre (h = |d| / |n| metres, the camera height), x is the optical axis (0, 0, 1) projected on the plane
    and y = z cross x. The plane may have any scale and sign.

    Raises:
        ValueError: zero normal, camera on the plane, or optical axis perpendicular to the plane.
    """
    plane = np.asarray(plane, dtype=np.float64).reshape(4)
    norm = float(np.linalg.norm(plane[:3]))
    if norm < 1e-9:
        raise ValueError("the ground plane has a zero normal")
    normal, offset = plane[:3] / norm, plane[3] / norm  # offset = signed distance of the camera
    if offset < 0:
        normal, offset = -normal, -offset
    if offset < 1e-6:
        raise ValueError("the camera lies on the ground plane (d = 0)")
    forward = np.array([0.0, 0.0, 1.0]) - normal[2] * normal
    if np.linalg.norm(forward) < 1e-6:
        raise ValueError("the optical axis is perpendicular to the ground: the ego x direction is undefined")
    forward /= np.linalg.norm(forward)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([forward, np.cross(normal, forward), normal])  # ego axes in camera coordinates
    T[:3, 3] = -offset * normal
    return T


def tilt_rotation(normal_up_cam: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation taking camera -y (0, -1, 0) to the unit ground normal ``normal_up_cam`` (camera frame)."""
    a = np.array([0.0, -1.0, 0.0])
    b = np.asarray(normal_up_cam, dtype=np.float64) / np.linalg.norm(normal_up_cam)
    v, cos = np.cross(a, b), float(a @ b)
    if cos < -1.0 + 1e-9:
        raise ValueError("the ground normal points along camera +y (an upside-down camera)")
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + cos)


def read_labels(path: Path, merge_classes: bool = True, protocol: str = "bevheight") -> dict[str, np.ndarray]:
    """Objects of a Rope3D ``label_2`` file, in the camera frame.

    Returns:
        dict with ``classes`` (N,), ``truncation`` (N,) in [0, 1] (all 0 under ``"bevheight"``),
        ``occlusion`` (N,), ``boxes_2d`` (N, 4) pixels, ``dims_hwl`` (N, 3) metres, ``bottom_cam`` (N, 3)
        bottom centres (camera frame, metres) and ``ry`` (N,) radians. Objects whose type has no project
        class and zero-size rows are dropped (see the module docstring).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    if not merge_classes:
        class_map = ROPE3D_CLASS_MAP_SPLIT
    else:
        class_map = ROPE3D_CLASS_MAP_MERGED if protocol == "bevheight" else ROPE3D_CLASS_MAP_OFFICIAL
    classes, values = [], []
    for number, line in enumerate(read_lines(path, "label file"), start=1):
        if not line:
            continue
        fields = line.split()
        if len(fields) != _LABEL_COLUMNS:
            raise DatasetError(path, f"line {number}: expected {_LABEL_COLUMNS} columns "
                                     f"(type trunc occ alpha x1 y1 x2 y2 h w l x y z ry), got {len(fields)}")
        row = _numbers(fields[1:], path, f"line {number}")  # checked before the class filter: no silent garbage
        cls = class_map.get(fields[0].lower())
        if cls is not None and np.any(row[7:10] != 0.0):  # h w l all zero: no box
            classes.append(cls)
            values.append(row)
    table = np.array(values, dtype=np.float64).reshape(-1, _LABEL_COLUMNS - 1)
    return {
        "classes": np.array(classes, dtype=object).reshape(-1),
        "truncation": np.clip(table[:, 0], 0.0, 1.0) if protocol == "official" else np.zeros(len(table)),
        "occlusion": table[:, 1].astype(np.int64),
        "boxes_2d": table[:, 3:7].copy(),
        "dims_hwl": table[:, 7:10].copy(),
        "bottom_cam": table[:, 10:13].copy(),
        "ry": table[:, 13].copy(),
    }


def labels_to_ego(labels: dict[str, np.ndarray], T_ego_to_cam: np.ndarray) -> np.ndarray:
    """Ego-frame boxes (N, 7) ``x, y, z, w, h, l, yaw`` from :func:`read_labels` output and the ego -> camera extrinsic."""
    rotation, translation = T_ego_to_cam[:3, :3], T_ego_to_cam[:3, 3]
    h, w, l = labels["dims_hwl"].T
    bottom_ego = (labels["bottom_cam"] - translation) @ rotation  # R.T @ (p - t), row-wise
    centre = bottom_ego + np.outer(h / 2.0, [0.0, 0.0, 1.0])
    ry = labels["ry"]
    heading_level = np.stack([np.cos(ry), np.zeros_like(ry), -np.sin(ry)], axis=-1)
    heading_ego = heading_level @ tilt_rotation(rotation[:, 2]).T @ rotation  # R.T @ R_tilt @ d
    yaw = np.arctan2(heading_ego[:, 1], heading_ego[:, 0])
    return np.column_stack([centre, w, h, l, yaw]).reshape(-1, 7)


def _read_id_list(split_file: Path) -> list[str]:
    ids = [line.split()[0] for line in read_lines(split_file, "split file") if line and not line.startswith("#")]
    if not ids:
        raise DatasetError(split_file, "split file lists no frame ids")
    return ids


class Rope3D:
    """Rope3D frames as :class:`reco.sample.Sample` (see the module docstring for frames and classes).

    Args:
        root: folder holding ``label_2``, ``calib``, ``denorm`` and ``image_2`` (or ``image``).
        split_file: text file with one frame id per line; None: every ``label_2/*.txt``, sorted.
        merge_classes: class mapping, see :data:`ROPE3D_CLASS_MAP_MERGED` and :data:`ROPE3D_CLASS_MAP_SPLIT`.
        protocol: "bevheight" (default, the paper's) or "official" (Rope3D's devkit): classes and truncation,
            see the module docstring.

    Each sample has ``sample_id`` = frame id, ``camera = "rope3d"``, ``timestamp_s = 0`` and ``offset_true = None``.
    Per-frame files are read (and checked) by ``__getitem__``.
    """

    camera = "rope3d"

    def __init__(self, root: str | Path, split_file: str | Path | None = None, merge_classes: bool = True,
                 protocol: str = "bevheight") -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        self.root = Path(root)
        self.merge_classes = bool(merge_classes)
        self.protocol = protocol
        if split_file is not None:
            self._ids = _read_id_list(Path(split_file))
        else:
            label_dir = self.root / "label_2"
            if not label_dir.is_dir():
                raise DatasetError(label_dir, "missing label folder (needed to list the frames without a split_file)")
            self._ids = sorted(p.stem for p in label_dir.glob("*.txt"))
            if not self._ids:
                raise DatasetError(label_dir, "label folder holds no *.txt files")

    @property
    def frame_ids(self) -> list[str]:
        """Frame ids in loader order."""
        return list(self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def __iter__(self) -> Iterator[Sample]:
        for index in range(len(self)):
            yield self[index]

    def image_path(self, frame_id: str) -> Path:
        """Path of the frame's image; ``DatasetError`` listing every path tried when none exists."""
        tried = [self.root / d / f"{frame_id}{ext}" for d in IMAGE_DIRS for ext in IMAGE_EXTENSIONS]
        for path in tried:
            if path.is_file():
                return path
        raise DatasetError(tried[0], f"missing image; tried {', '.join(str(p) for p in tried)}")

    def __getitem__(self, index: int) -> Sample:
        frame_id = self._ids[index]  # IndexError for an index out of range, as for a list
        calib_path = self.root / "calib" / f"{frame_id}.txt"
        denorm_path = self.root / "denorm" / f"{frame_id}.txt"
        P2 = read_p2(calib_path)
        K = P2[:, :3]
        if abs(np.linalg.det(K)) < 1e-12:
            raise DatasetError(calib_path, "P2[:, :3] (the intrinsics) is singular")
        plane = read_denorm(denorm_path)
        labels = read_labels(self.root / "label_2" / f"{frame_id}.txt", self.merge_classes, self.protocol)
        # A non-zero 4th column of P2 = K @ [I | s] shifts the image camera by s from the label/denorm camera:
        # express plane and boxes in the image camera so that the ego origin lies below its optical centre.
        shift = np.linalg.solve(K, P2[:, 3])
        plane[3] -= plane[:3] @ shift
        labels["bottom_cam"] = labels["bottom_cam"] + shift
        try:
            T = ego_to_camera_from_plane(plane)
            boxes_3d = labels_to_ego(labels, T)
        except ValueError as exc:
            raise DatasetError(denorm_path, str(exc)) from None
        return Sample(
            image=read_image_rgb(self.image_path(frame_id)), K=K, T_nominal=T, boxes_3d=boxes_3d,
            classes=labels["classes"], boxes_2d=labels["boxes_2d"], truncation=labels["truncation"],
            occlusion=labels["occlusion"], offset_true=None, timestamp_s=0.0, camera=self.camera,
            sample_id=frame_id,
        )

"""Write tiny DAIR-V2X-I and Rope3D data sets, in their exact on-disk formats, from known ego-frame objects.

Each frame has a known camera (``reco.geometry.nominal_extrinsic(height, depression, roll=...)``, so the ego
frame is exactly the one the loaders derive), known objects in the ego frame, and 2D boxes computed by
projecting the 3D box corners. DAIR frames add a known planar transform to a "virtual LiDAR" frame; Rope3D frames
store the ground plane, bottom centres and ``ry`` the way the Rope3D devkit reads them.

Rows the loaders must drop or map by protocol are included: a Barrowlist (Rope3D: barrow) and a zero-size
Motorcyclist (``0 0 0`` dimensions, as in real Rope3D files) in frame 2. DAIR's ``label/virtuallidar`` holds
the same objects moved by ``VIRTUALLIDAR_SHIFT_M`` along virtual-LiDAR x (timed to the point cloud, not to the
image); ``label/camera`` holds them where the image shows them.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from reco.geometry import nominal_extrinsic

IMAGE_W, IMAGE_H = 320, 180
K = np.array([[250.0, 0.0, 160.0], [0.0, 250.0, 90.0], [0.0, 0.0, 1.0]])
#: DAIR fixture: label/virtuallidar boxes are label/camera boxes moved by this much along virtual-LiDAR x (m).
VIRTUALLIDAR_SHIFT_M = 0.8


@dataclass
class TruthObject:
    raw_type: str  # DAIR spelling ("TrafficCone"); Rope3D writes it lower case
    box: np.ndarray  # (7,) ego x, y, z (centre), w, h, l, yaw; metres / radians
    truncated_state: int = 0  # DAIR's integer state
    truncation: float = 0.0  # Rope3D's stored number
    occluded: int = 0
    rope3d_type: str | None = None  # Rope3D's spelling where it is not raw_type.lower() (barrow)


@dataclass
class TruthFrame:
    frame_id: str
    height_m: float
    T_ego_to_cam: np.ndarray  # (4, 4)
    objects: list[TruthObject]
    image_bgr: tuple[int, int, int]  # solid colour the JPEG is filled with (BGR, as cv2 writes it)
    ego_from_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))  # DAIR: E (ego <- virtual LiDAR)
    plane_scale: float = 1.0  # Rope3D: the denorm line is written as scale * (unit plane)

    def boxes_2d(self) -> np.ndarray:
        """(N, 4) pixel boxes of all objects: the projected corners' bounding box clipped to the image."""
        return np.array([box_2d(o.box, self.T_ego_to_cam) for o in self.objects]).reshape(-1, 4)


def planar(theta_rad: float, tx_m: float, ty_m: float) -> np.ndarray:
    """(4, 4) rotation by theta about z followed by a translation (tx, ty, 0)."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    E = np.eye(4)
    E[:2, :2] = [[c, -s], [s, c]]
    E[:2, 3] = [tx_m, ty_m]
    return E


def box_corners(box: np.ndarray) -> np.ndarray:
    """(8, 3) corners of an ego box ``x, y, z, w, h, l, yaw`` (l along the heading, z the centre)."""
    x, y, z, w, h, l, yaw = box
    dx, dy, dz = np.meshgrid([-l / 2, l / 2], [-w / 2, w / 2], [-h / 2, h / 2], indexing="ij")
    c, s = math.cos(yaw), math.sin(yaw)
    local = np.stack([dx.ravel(), dy.ravel(), dz.ravel()], axis=-1)
    return local @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + [x, y, z]


def box_2d(box: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(4,) xmin, ymin, xmax, ymax of the projected corners, clipped to the image."""
    cam = box_corners(box) @ T[:3, :3].T + T[:3, 3]
    assert (cam[:, 2] > 0).all(), "fixture object behind the camera"
    uv = (cam @ K.T)[:, :2] / cam[:, 2:]
    lo, hi = np.clip(uv.min(0), 0, [IMAGE_W - 1, IMAGE_H - 1]), np.clip(uv.max(0), 0, [IMAGE_W - 1, IMAGE_H - 1])
    return np.concatenate([lo, hi])


def _camera(height_m: float, depression_deg: float, roll_deg: float) -> np.ndarray:
    T = nominal_extrinsic(height_m, math.radians(depression_deg), roll_rad=math.radians(roll_deg))
    return T.numpy().astype(np.float64)


def _obj(raw_type, x, y, w, h, l, yaw, **kw) -> TruthObject:
    return TruthObject(raw_type, np.array([x, y, h / 2.0, w, h, l, yaw]), **kw)


def truth_frames() -> list[TruthFrame]:
    """Three frames: mixed classes; all vehicle/cyclist types; only a cone and a car."""
    return [
        TruthFrame("000010", 6.0, _camera(6.0, 12.0, 1.5), [
            _obj("Car", 20.0, 2.0, 1.8, 1.5, 4.5, 0.3),
            _obj("Truck", 30.0, -4.0, 2.5, 3.2, 9.0, -0.1, truncated_state=1, truncation=0.25, occluded=1),
            _obj("Pedestrian", 15.0, -1.0, 0.6, 1.7, 0.6, 1.2, occluded=2),
            _obj("TrafficCone", 12.0, 0.5, 0.4, 0.7, 0.4, 0.0),
            _obj("Tricyclist", 25.0, 5.0, 1.2, 1.6, 2.5, 2.8, truncated_state=2, truncation=1.7),
        ], (40, 90, 200), ego_from_lidar=planar(0.7, -12.0, 30.0)),
        TruthFrame("000011", 7.5, _camera(7.5, 15.0, -1.0), [
            _obj("Van", 18.0, -3.0, 2.0, 2.2, 5.0, -2.9),
            _obj("Bus", 35.0, 3.0, 2.6, 3.3, 11.0, 3.1, occluded=1),
            _obj("Cyclist", 22.0, 1.5, 0.7, 1.7, 1.8, -1.6),
            _obj("Motorcyclist", 16.0, -2.5, 0.8, 1.6, 2.0, 0.8, truncation=0.1),
        ], (200, 40, 90), ego_from_lidar=planar(-2.0, 5.0, -8.0), plane_scale=-2.5),
        TruthFrame("000012", 5.0, _camera(5.0, 9.0, 0.0), [
            _obj("TrafficCone", 14.0, -1.0, 0.4, 0.7, 0.4, 0.0),
            _obj("Car", 28.0, 0.0, 1.9, 1.6, 4.6, -0.5),
            _obj("Barrowlist", 18.0, 2.0, 0.6, 1.0, 1.2, 0.4, rope3d_type="barrow"),
            _obj("Motorcyclist", 22.0, -2.0, 0.0, 0.0, 0.0, 0.0),  # zero-size row
        ], (90, 200, 40), ego_from_lidar=planar(3.0, 100.0, 40.0), plane_scale=0.5),
    ]


def _write_jpeg(path: Path, bgr: tuple[int, int, int]) -> None:
    image = np.empty((IMAGE_H, IMAGE_W, 3), dtype=np.uint8)
    image[:] = bgr
    ok, buffer = cv2.imencode(".jpg", image)
    assert ok
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buffer.tobytes())


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1), encoding="utf-8")


# ----------------------------------------------------------------------------- DAIR-V2X-I


def dair_lidar_box(obj: TruthObject, E: np.ndarray) -> np.ndarray:
    """(7,) box in the virtual-LiDAR frame, given E (ego <- lidar)."""
    E_inv = np.linalg.inv(E)
    out = obj.box.copy()
    out[:3] = E_inv[:3, :3] @ obj.box[:3] + E_inv[:3, 3]
    out[6] = obj.box[6] - math.atan2(E[1, 0], E[0, 0])
    return out


def write_dair(root: Path, frames: list[TruthFrame] | None = None, key_style: str = "notes") -> list[TruthFrame]:
    """Write a DAIR-V2X-I folder under ``root``; ``key_style`` "notes" (label_virtuallidar_path) or
    "release" (label_lidar_std_path, image_timestamp). Frame 1 writes its label numbers as strings."""
    frames = truth_frames() if frames is None else frames
    infos = []
    for index, frame in enumerate(frames):
        fid = frame.frame_id
        rel = {
            "image_path": f"image/{fid}.jpg",
            "pointcloud_path": f"velodyne/{fid}.pcd",
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{fid}.json",
            "calib_virtuallidar_to_camera_path": f"calib/virtuallidar_to_camera/{fid}.json",
        }
        if key_style == "notes":
            rel |= {"label_camera_path": f"label/camera/{fid}.json",
                    "label_virtuallidar_path": f"label/virtuallidar/{fid}.json"}
        else:
            rel |= {"label_camera_std_path": f"label/camera/{fid}.json",
                    "label_lidar_std_path": f"label/virtuallidar/{fid}.json",
                    "image_timestamp": str(1626155123000000 + 100000 * index), "intersection_loc": "yizhuang06"}
        infos.append(rel)
        T_lidar_to_cam = frame.T_ego_to_cam @ frame.ego_from_lidar
        _write_json(root / rel["calib_camera_intrinsic_path"], {"cam_D": [0.0] * 5, "cam_K": K.ravel().tolist()})
        _write_json(root / rel["calib_virtuallidar_to_camera_path"], {
            "rotation": T_lidar_to_cam[:3, :3].tolist(), "translation": T_lidar_to_cam[:3, 3:].tolist()})
        num = str if index == 1 else float

        def labels(shift_x: float) -> list[dict]:
            rows = []
            for obj, b2 in zip(frame.objects, frame.boxes_2d()):
                x, y, z, w, h, l, yaw = dair_lidar_box(obj, frame.ego_from_lidar)
                rows.append({
                    "type": obj.raw_type, "truncated_state": obj.truncated_state, "occluded_state": obj.occluded,
                    "alpha": 0.0, "2d_box": dict(zip(("xmin", "ymin", "xmax", "ymax"), map(num, b2))),
                    "3d_dimensions": {"h": num(h), "w": num(w), "l": num(l)},
                    "3d_location": {"x": num(x + shift_x), "y": num(y), "z": num(z)}, "rotation": num(yaw),
                })
            return rows

        label_key = "label_virtuallidar_path" if key_style == "notes" else "label_lidar_std_path"
        camera_key = "label_camera_path" if key_style == "notes" else "label_camera_std_path"
        _write_json(root / rel[label_key], labels(VIRTUALLIDAR_SHIFT_M))
        _write_json(root / rel[camera_key], labels(0.0))
        _write_jpeg(root / rel["image_path"], frame.image_bgr)
    _write_json(root / "data_info.json", infos)
    _write_json(root / "split.json", {"train": [f.frame_id for f in frames[:2]], "val": [frames[2].frame_id]})
    return frames


# ----------------------------------------------------------------------------- Rope3D


def ground_plane_cam(T: np.ndarray) -> np.ndarray:
    """(4,) unit ground plane (normal up, toward the camera) in camera coordinates of the ego -> camera ``T``."""
    normal = T[:3, :3] @ np.array([0.0, 0.0, 1.0])
    return np.append(normal, -normal @ T[:3, 3])


def rope3d_ry(yaw_ego: float, T: np.ndarray) -> float:
    """``ry`` of an ego heading, Rope3D devkit style: undo the Rodrigues tilt of (0, -1, 0) onto the normal."""
    normal = ground_plane_cam(T)[:3]
    ori = np.array([0.0, -1.0, 0.0])
    axis = np.cross(normal, ori)
    rot, _ = cv2.Rodrigues(-math.acos(float(normal @ ori)) * axis / np.linalg.norm(axis))
    level = rot.T @ (T[:3, :3] @ np.array([math.cos(yaw_ego), math.sin(yaw_ego), 0.0]))
    assert abs(level[1]) < 1e-9
    return math.atan2(-level[2], level[0])


def write_rope3d(root: Path, frames: list[TruthFrame] | None = None, image_dir: str = "image_2") -> list[TruthFrame]:
    """Write a Rope3D folder (label_2, calib, denorm, ``image_dir``) under ``root`` plus ``val.txt`` (frames 1, 2)."""
    frames = truth_frames() if frames is None else frames
    for frame in frames:
        fid, T = frame.frame_id, frame.T_ego_to_cam
        lines = []
        for obj, b2 in zip(frame.objects, frame.boxes_2d()):
            x, y, z, w, h, l, yaw = obj.box
            bottom = T[:3, :3] @ np.array([x, y, z - h / 2.0]) + T[:3, 3]
            ry = rope3d_ry(yaw, T)
            alpha = ry - math.atan2(bottom[0], bottom[2])
            values = [obj.truncation, obj.occluded, alpha, *b2, h, w, l, *bottom, ry]
            lines.append(" ".join([obj.rope3d_type or obj.raw_type.lower()] + [repr(float(v)) for v in values]))
        for sub, text in (
            ("label_2", "\n".join(lines) + "\n"),
            ("calib", "P2: " + " ".join(repr(float(v)) for v in np.hstack([K, np.zeros((3, 1))]).ravel()) + "\n"),
            ("denorm", " ".join(repr(float(v)) for v in frame.plane_scale * ground_plane_cam(T)) + "\n"),
        ):
            (root / sub).mkdir(parents=True, exist_ok=True)
            (root / sub / f"{fid}.txt").write_text(text, encoding="utf-8")
        _write_jpeg(root / image_dir / f"{fid}.jpg", frame.image_bgr)
    (root / "val.txt").write_text("".join(f"{f.frame_id}\n" for f in frames[1:]), encoding="utf-8")
    return frames

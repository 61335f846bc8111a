"""Write frames (a :class:`reco.data.training.FrameCache`) as a DAIR-V2X-I or a Rope3D data set on disk.

The files follow each data set's own layout (``../shared/notes/datasets.md``), so that the project's loaders
(:class:`reco.data.dair.DairV2XI`, :class:`reco.data.rope3d.Rope3D`) and the data sets' own tools read them
as they read the real data. A real data set's calibration is the pose its image was taken at, so each frame's
calibration is written from ``cache.T_true`` (not from the site's nominal ``T_site``).

DAIR-V2X-I (``fmt="dair"``), under ``root``::

    data_info.json                          one entry per frame, the release's keys (``label_*_std_path``)
    single-infrastructure-split-data.json   {"train": [ids], "val": [ids]} (DAIR-V2X's split file)
    image/{id}.jpg                          (``.png`` with ``lossless=True``; data_info.json names it)
    calib/camera_intrinsic/{id}.json        cam_K (9 numbers, row-major), cam_D (5 zeros: a pinhole)
    calib/virtuallidar_to_camera/{id}.json  rotation (3x3), translation (3x1): T_true
    label/camera/{id}.json                  the objects (centres in the virtual-LiDAR frame)
    label/virtuallidar/{id}.json            the same objects (a synthetic image and its "point cloud" are simultaneous)

  The virtual-LiDAR frame is the project's ego frame, so ``DairV2XI(root, frame="lidar")`` reads back
  ``T_nominal = T_true`` and the cache's boxes exactly. ``pointcloud_path`` names ``velodyne/{id}.pcd`` as
  the release does, but no point cloud exists for a rendered frame and none is written.

Rope3D (``fmt="rope3d"``), under ``root``::

    training/image_2/{id}.jpg      (``.png`` with ``lossless=True``; the loader tries .jpg, then .png)
    training/calib/{id}.txt        ``P2: K | 0``
    training/label_2/{id}.txt      15 columns, camera frame: bottom centre, h w l, ry (devkit's tilted level frame)
    training/denorm/{id}.txt       the ground plane ``a b c d`` in camera coordinates (unit normal up)
    training/train.txt, training/val.txt   frame ids, one per line (the loader's ``split_file``)

  The loader's root is ``root / "training"``.

Ego frames. Both loaders' default ego frame (``frame="ego"`` for DAIR; always for Rope3D, whose files hold
no other) is derived from the calibration: origin below the optical centre of ``T_true`` and +x along its
optical axis projected on the ground. The cache's ego frame is that of the site's nominal pose, so the two
differ by the planar rigid transform ``E = reco.data.dair.ego_from_lidar(T_true)`` (loader ego <- cache ego,
a rotation about z and a ground-plane shift, both as small as the pose jitter): the loader reads
``T_nominal = T_true @ inv(E)`` and boxes ``transform_boxes_planar(boxes_3d, E)``. The ground (z = 0), the
camera height and every pixel are the same in both.

Annotations. Classes are written as raw types that both loaders' default rules map back: Car -> "Car" /
"car", Pedestrian, Cyclist, "Big Vehicle" -> "Truck" / "truck" (DAIR's default, BEVHeight's merged classes,
reads that back as Car; ``merge_classes=False`` as "Big Vehicle"). 2D boxes and 3D boxes are written at full
float precision. Truncation: Rope3D stores the fraction (read back exactly with ``protocol="official"``;
BEVHeight's rules read 0); DAIR stores an integer state, 0 for a fraction of 0, else 1 (horizontal: the 2D
box touches the left or right image edge) or 2 (vertical: it touches only the top or bottom edge), which the
loader reads as 1.0. Occlusion (0, 1, 2) is stored as is. Objects whose dimensions are all zero are not
written (both loaders would drop them silently) and are counted in the summary.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from reco.boxes import wrap_angle
from reco.data.rope3d import tilt_rotation
from reco.data.training import FrameCache
from reco.sample import CLASSES

__all__ = [
    "FORMATS",
    "DAIR_TYPE_NAMES",
    "ROPE3D_TYPE_NAMES",
    "DAIR_SPLIT_FILE",
    "ROPE3D_SUBDIR",
    "export_frames",
    "export_entries",
    "remove_export",
    "frame_ids",
    "split_counts",
    "dair_truncated_state",
    "rope3d_ry",
    "ground_plane_in_camera",
]

#: Data-set formats :func:`export_frames` writes.
FORMATS: tuple[str, ...] = ("dair", "rope3d")
#: Project class -> DAIR raw type, chosen so that the loader's default rules map it back.
DAIR_TYPE_NAMES: dict[str, str] = {"Car": "Car", "Pedestrian": "Pedestrian", "Cyclist": "Cyclist",
                                   "Big Vehicle": "Truck"}
#: Project class -> Rope3D raw type, chosen so that the loader's default rules map it back.
ROPE3D_TYPE_NAMES: dict[str, str] = {"Car": "car", "Pedestrian": "pedestrian", "Cyclist": "cyclist",
                                     "Big Vehicle": "truck"}
#: DAIR-V2X's split file name (its tools read ``data/split_datas/single-infrastructure-split-data.json``).
DAIR_SPLIT_FILE = "single-infrastructure-split-data.json"
#: Rope3D: the folder holding the frames (the loader's root).
ROPE3D_SUBDIR = "training"
#: Image encodings: (file extension, OpenCV encoder parameters).
_JPEG = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, 95])  # the data sets' own encoding
_PNG = (".png", [])


def frame_ids(count: int) -> list[str]:
    """Zero-padded sequential ids ``000000, 000001, ...`` (DAIR style; wider only past a million frames)."""
    width = max(6, len(str(max(count - 1, 0))))
    return [f"{index:0{width}d}" for index in range(count)]


def split_counts(count: int, val_fraction: float) -> tuple[int, int]:
    """``(train, val)`` frame counts: the first ``round(count * (1 - val_fraction))`` frames train, the rest val."""
    if not 0.0 <= val_fraction <= 1.0:
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")
    train = int(round(count * (1.0 - val_fraction)))
    return train, count - train


def export_entries(fmt: str) -> tuple[str, ...]:
    """Top-level files and folders of ``root`` that :func:`export_frames` writes for ``fmt``."""
    if fmt == "dair":
        return ("data_info.json", DAIR_SPLIT_FILE, "image", "calib", "label")
    if fmt == "rope3d":
        return (ROPE3D_SUBDIR,)
    raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")


def remove_export(root: Path, fmt: str) -> None:
    """Remove what an earlier :func:`export_frames` of ``fmt`` wrote under ``root`` (only those entries)."""
    for name in export_entries(fmt):
        path = Path(root) / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()


def ground_plane_in_camera(T_ego_to_cam: np.ndarray) -> np.ndarray:
    """(4,) ground plane ``a, b, c, d`` (unit normal pointing up, toward the camera; metres) in camera coordinates.

    Ego z = 0 maps to ``n . X + d = 0`` with ``n = R @ e_z`` and ``d = -n . t``, which is the camera height.
    """
    normal = T_ego_to_cam[:3, :3] @ np.array([0.0, 0.0, 1.0])
    return np.append(normal, -normal @ T_ego_to_cam[:3, 3])


def rope3d_ry(yaw_ego: np.ndarray, T_ego_to_cam: np.ndarray) -> np.ndarray:
    """(N,) Rope3D ``ry`` (radians) of ego headings ``yaw_ego`` (N,) under the ego -> camera ``T_ego_to_cam``.

    The devkit (and :func:`reco.data.rope3d.labels_to_ego`) reads the heading in the camera frame as
    ``R_tilt @ (cos ry, 0, -sin ry)``, ``R_tilt`` the smallest rotation taking camera -y to the ground normal;
    this inverts it: the heading ``R @ (cos yaw, sin yaw, 0)`` is taken back to the level frame by ``R_tilt.T``.
    """
    rotation = T_ego_to_cam[:3, :3]
    yaw = np.asarray(yaw_ego, dtype=np.float64).reshape(-1)
    heading_cam = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1) @ rotation.T
    level = heading_cam @ tilt_rotation(rotation[:, 2])  # R_tilt.T @ d, row-wise
    return np.arctan2(-level[:, 2], level[:, 0])


def _observation_angles(ry: np.ndarray, centres_cam: np.ndarray) -> np.ndarray:
    """(N,) KITTI ``alpha = ry - atan2(x, z)`` of camera-frame points (N, 3), wrapped to [-pi, pi)."""
    return wrap_angle(ry - np.arctan2(centres_cam[:, 0], centres_cam[:, 2]))


def dair_truncated_state(truncation: np.ndarray, boxes_2d: np.ndarray, image_size: tuple[int, int],
                         edge_tolerance_px: float = 0.5) -> np.ndarray:
    """(N,) DAIR ``truncated_state`` from truncation fractions (N,) and clipped 2D boxes (N, 4) pixels.

    0 where the fraction is 0; else 2 (vertical) when the box touches only the top or bottom image edge, 1
    (horizontal) otherwise (it touches the left or right edge, or no edge is found within the tolerance).
    ``image_size`` is ``(width, height)`` pixels.
    """
    width, height = image_size
    boxes = np.asarray(boxes_2d, dtype=np.float64).reshape(-1, 4)
    at_side = (boxes[:, 0] <= edge_tolerance_px) | (boxes[:, 2] >= width - edge_tolerance_px)
    at_top_bottom = (boxes[:, 1] <= edge_tolerance_px) | (boxes[:, 3] >= height - edge_tolerance_px)
    state = np.where(at_top_bottom & ~at_side, 2, 1)
    return np.where(np.asarray(truncation, dtype=np.float64).reshape(-1) > 0.0, state, 0).astype(np.int64)


def _write_image(path: Path, image_rgb: np.ndarray, encoding: tuple[str, list[int]]) -> None:
    ok, buffer = cv2.imencode(encoding[0], cv2.cvtColor(image_rgb, cv2.COLOR_RGB2BGR), encoding[1])
    if not ok:
        raise ValueError(f"OpenCV could not encode {path.name}")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buffer.tobytes())


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=1), encoding="utf-8")


def _write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text, encoding="utf-8")


def _number_text(value: float) -> str:
    return repr(float(value))  # shortest text that reads back as the same float64


def _frame_objects(cache: FrameCache, index: int) -> tuple[dict[str, np.ndarray], int]:
    """The frame's annotations without zero-size rows (which both loaders drop), and how many were left out."""
    boxes = np.asarray(cache.boxes_3d[index], dtype=np.float64).reshape(-1, 7)
    fields = {
        "boxes_3d": boxes,
        "classes": np.asarray(cache.classes[index], dtype=object).reshape(-1),
        "boxes_2d": np.asarray(cache.boxes_2d[index], dtype=np.float64).reshape(-1, 4),
        "truncation": np.asarray(cache.truncation[index], dtype=np.float64).reshape(-1),
        "occlusion": np.asarray(cache.occlusion[index], dtype=np.int64).reshape(-1),
    }
    if len({len(v) for v in fields.values()}) != 1:
        raise ValueError(f"frame {index}: annotation arrays disagree in length")
    unknown = sorted(set(fields["classes"]) - set(CLASSES))
    if unknown:
        raise ValueError(f"frame {index}: classes {unknown} are not project classes {CLASSES}")
    for name in ("boxes_3d", "boxes_2d", "truncation"):
        if not np.all(np.isfinite(fields[name])):
            raise ValueError(f"frame {index}: non-finite {name}")
    if not np.isin(fields["occlusion"], (0, 1, 2)).all():
        raise ValueError(f"frame {index}: occlusion must be 0, 1 or 2")
    keep = np.any(boxes[:, 3:6] != 0.0, axis=1)
    return {name: value[keep] for name, value in fields.items()}, int((~keep).sum())


def _dair_labels(objects: dict[str, np.ndarray], T: np.ndarray, image_size: tuple[int, int]) -> list[dict]:
    boxes = objects["boxes_3d"]
    centres_cam = boxes[:, :3] @ T[:3, :3].T + T[:3, 3]
    alpha = _observation_angles(rope3d_ry(boxes[:, 6], T), centres_cam)
    states = dair_truncated_state(objects["truncation"], objects["boxes_2d"], image_size)
    rows = []
    for box, cls, box_2d, state, occluded, a in zip(boxes, objects["classes"], objects["boxes_2d"], states,
                                                    objects["occlusion"], alpha):
        x, y, z, w, h, l, yaw = (float(v) for v in box)
        rows.append({
            "type": DAIR_TYPE_NAMES[cls], "truncated_state": int(state), "occluded_state": int(occluded),
            "alpha": float(a), "2d_box": dict(zip(("xmin", "ymin", "xmax", "ymax"), map(float, box_2d))),
            "3d_dimensions": {"h": h, "w": w, "l": l}, "3d_location": {"x": x, "y": y, "z": z},
            "rotation": float(wrap_angle(yaw)),
        })
    return rows


def _rope3d_label_text(objects: dict[str, np.ndarray], T: np.ndarray) -> str:
    boxes = objects["boxes_3d"]
    bottoms_ego = boxes[:, :3] - np.outer(boxes[:, 4] / 2.0, [0.0, 0.0, 1.0])
    bottoms_cam = bottoms_ego @ T[:3, :3].T + T[:3, 3]
    ry = rope3d_ry(boxes[:, 6], T)
    alpha = _observation_angles(ry, bottoms_cam)
    lines = []
    for box, cls, box_2d, trunc, occluded, a, bottom, r in zip(
            boxes, objects["classes"], objects["boxes_2d"], objects["truncation"], objects["occlusion"], alpha,
            bottoms_cam, ry):
        _, _, _, w, h, l, _ = box
        values = [_number_text(trunc), str(int(occluded)), _number_text(a), *map(_number_text, box_2d),
                  *map(_number_text, (h, w, l)), *map(_number_text, bottom), _number_text(r)]
        lines.append(" ".join([ROPE3D_TYPE_NAMES[cls], *values]))
    return "".join(line + "\n" for line in lines)


def export_frames(cache: FrameCache, root: Path, fmt: str, *, val_fraction: float = 0.2, lossless: bool = False,
                  progress: Callable[[int, int], None] | None = None) -> dict:
    """Write every frame of ``cache`` under ``root`` in the on-disk layout of ``fmt`` (see the module docstring).

    Args:
        cache: frames: images (N, H, W, 3) uint8 RGB written at their stored size, K (N, 3, 3) pixels,
            ``T_true`` (N, 4, 4) ego -> camera written as the calibration, ego-frame boxes (metres / radians).
        root: output folder (created; files already there with the same names are replaced, others are
            kept: clear an earlier, larger export with :func:`remove_export` first).
        fmt: ``"dair"`` or ``"rope3d"`` (:data:`FORMATS`).
        val_fraction: the last ``round(N * val_fraction)`` frames form the val split, the others train.
        lossless: PNG images (pixels read back exactly) instead of JPEG quality 95 (the data sets' encoding).
        progress: called with (frames written, N) after each frame.

    Returns:
        ``{"format", "root" (str), "loader_root" (str: the folder to hand the loader), "image_format"
        ("jpg"/"png"), "frames" (N), "splits" ({"train": n, "val": n}), "split_ids" ({"train": [ids], "val":
        [ids]}), "split_files" ({"train": str, "val": str}: the same file for DAIR's split JSON), "objects"
        (written), "dropped_zero_size" (zero-size rows not written)}``.

    Raises:
        ValueError: unknown format, ``val_fraction`` outside [0, 1], or a frame with annotations the formats
            cannot hold (a class outside :data:`reco.sample.CLASSES`, non-finite numbers, occlusion not 0/1/2).
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    root = Path(root)
    count = len(cache)
    n_train, _ = split_counts(count, val_fraction)
    ids = frame_ids(count)
    encoding = _PNG if lossless else _JPEG
    height, width = cache.images.shape[1:3]
    objects_written = dropped = 0
    infos = []
    loader_root = root if fmt == "dair" else root / ROPE3D_SUBDIR
    for index, frame_id in enumerate(ids):
        objects, left_out = _frame_objects(cache, index)
        objects_written += len(objects["classes"])
        dropped += left_out
        K = np.asarray(cache.K[index], dtype=np.float64)
        T = np.asarray(cache.T_true[index], dtype=np.float64)
        if fmt == "dair":
            rel = {
                "image_path": f"image/{frame_id}{encoding[0]}",
                "pointcloud_path": f"velodyne/{frame_id}.pcd",
                "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{frame_id}.json",
                "calib_virtuallidar_to_camera_path": f"calib/virtuallidar_to_camera/{frame_id}.json",
                "label_camera_std_path": f"label/camera/{frame_id}.json",
                "label_lidar_std_path": f"label/virtuallidar/{frame_id}.json",
            }
            infos.append(rel)
            _write_json(root / rel["calib_camera_intrinsic_path"],
                        {"cam_D": [0.0] * 5, "cam_K": K.reshape(-1).tolist()})
            _write_json(root / rel["calib_virtuallidar_to_camera_path"],
                        {"rotation": T[:3, :3].tolist(), "translation": T[:3, 3:].tolist()})
            labels = _dair_labels(objects, T, (width, height))
            _write_json(root / rel["label_camera_std_path"], labels)
            _write_json(root / rel["label_lidar_std_path"], labels)
            _write_image(root / rel["image_path"], cache.images[index], encoding)
        else:
            P2 = np.hstack([K, np.zeros((3, 1))])
            _write_text(loader_root / "calib" / f"{frame_id}.txt",
                        "P2: " + " ".join(map(_number_text, P2.reshape(-1))) + "\n")
            _write_text(loader_root / "denorm" / f"{frame_id}.txt",
                        " ".join(map(_number_text, ground_plane_in_camera(T))) + "\n")
            _write_text(loader_root / "label_2" / f"{frame_id}.txt", _rope3d_label_text(objects, T))
            _write_image(loader_root / "image_2" / f"{frame_id}{encoding[0]}", cache.images[index], encoding)
        if progress:
            progress(index + 1, count)
    split_ids = {"train": ids[:n_train], "val": ids[n_train:]}
    if fmt == "dair":
        _write_json(root / "data_info.json", infos)
        _write_json(root / DAIR_SPLIT_FILE, split_ids)
        split_files = {name: str(root / DAIR_SPLIT_FILE) for name in split_ids}
    else:
        split_files = {}
        for name, split in split_ids.items():
            path = loader_root / f"{name}.txt"
            _write_text(path, "".join(f"{i}\n" for i in split))
            split_files[name] = str(path)
    return {
        "format": fmt, "root": str(root), "loader_root": str(loader_root), "image_format": encoding[0][1:],
        "frames": count, "splits": {name: len(split) for name, split in split_ids.items()},
        "split_ids": split_ids, "split_files": split_files, "objects": objects_written,
        "dropped_zero_size": dropped,
    }

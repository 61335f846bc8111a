"""The one sample type that every data source yields (synthetic world, DAIR-V2X-I, Rope3D, MCAP logs)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["BOX_FIELDS", "CLASSES", "Sample", "empty_boxes", "resize_sample"]

#: Column order of ``Sample.boxes_3d``: centre (ego frame, metres), size (metres), heading (radians).
#: ``l`` runs along the heading, ``w`` across it, ``h`` is vertical; ``z`` is the centre height.
BOX_FIELDS: tuple[str, ...] = ("x", "y", "z", "w", "h", "l", "yaw")

#: Detection classes of the project. "Big Vehicle" is only used with Rope3D-style data.
CLASSES: tuple[str, ...] = ("Car", "Pedestrian", "Cyclist", "Big Vehicle")


def empty_boxes() -> dict[str, np.ndarray]:
    """Annotation arrays for a frame without objects."""
    return {
        "boxes_3d": np.zeros((0, 7), dtype=np.float64),
        "classes": np.zeros((0,), dtype=object),
        "boxes_2d": np.zeros((0, 4), dtype=np.float64),
        "truncation": np.zeros((0,), dtype=np.float64),
        "occlusion": np.zeros((0,), dtype=np.int64),
    }


@dataclass
class Sample:
    """One camera frame with its calibration and (optionally) annotations.

    Attributes:
        image: (H, W, 3) uint8 RGB.
        K: (3, 3) intrinsics, pixels.
        T_nominal: (4, 4) ego->camera extrinsic the roadside unit believes in (may be wrong).
        boxes_3d: (N, 7) ``BOX_FIELDS`` in the ego frame.
        classes: (N,) class names from ``CLASSES``.
        boxes_2d: (N, 4) ``xmin, ymin, xmax, ymax`` pixels (the visible, clipped box).
        truncation: (N,) fraction of the object outside the image in [0, 1]
            (DAIR's integer truncated_state maps 1 and 2 to 1.0, so truncated objects are ignored).
        occlusion: (N,) occlusion level 0 (none), 1 (up to 50 %), 2 (over 50 %).
        offset_true: (6,) true camera offset from the nominal calibration, radians / metres, when known.
        timestamp_s: seconds (log time for recordings, frame time for data sets).
        camera: camera name.
        sample_id: data-source identifier of the frame.
    """

    image: np.ndarray
    K: np.ndarray
    T_nominal: np.ndarray
    boxes_3d: np.ndarray = field(default_factory=lambda: empty_boxes()["boxes_3d"])
    classes: np.ndarray = field(default_factory=lambda: empty_boxes()["classes"])
    boxes_2d: np.ndarray = field(default_factory=lambda: empty_boxes()["boxes_2d"])
    truncation: np.ndarray = field(default_factory=lambda: empty_boxes()["truncation"])
    occlusion: np.ndarray = field(default_factory=lambda: empty_boxes()["occlusion"])
    offset_true: np.ndarray | None = None
    timestamp_s: float = 0.0
    camera: str = "cam0"
    sample_id: str = ""

    def __post_init__(self) -> None:
        self.K = np.asarray(self.K, dtype=np.float64)
        self.T_nominal = np.asarray(self.T_nominal, dtype=np.float64)
        self.boxes_3d = np.asarray(self.boxes_3d, dtype=np.float64).reshape(-1, 7)
        self.classes = np.asarray(self.classes, dtype=object).reshape(-1)
        self.boxes_2d = np.asarray(self.boxes_2d, dtype=np.float64).reshape(-1, 4)
        self.truncation = np.asarray(self.truncation, dtype=np.float64).reshape(-1)
        self.occlusion = np.asarray(self.occlusion, dtype=np.int64).reshape(-1)
        if self.offset_true is not None:
            self.offset_true = np.asarray(self.offset_true, dtype=np.float64).reshape(6)
        if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != np.uint8:
            raise ValueError(f"image must be (H, W, 3) uint8, got {self.image.shape} {self.image.dtype}")
        if self.K.shape != (3, 3) or self.T_nominal.shape != (4, 4):
            raise ValueError(f"K must be 3x3 and T_nominal 4x4, got {self.K.shape} and {self.T_nominal.shape}")
        n = len(self.boxes_3d)
        lengths = {len(self.classes), len(self.boxes_2d), len(self.truncation), len(self.occlusion)}
        if lengths != {n}:
            raise ValueError(f"annotation arrays disagree in length: boxes_3d has {n}, others {sorted(lengths)}")

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return int(self.image.shape[1]), int(self.image.shape[0])

    @property
    def num_objects(self) -> int:
        return int(len(self.boxes_3d))


def resize_sample(sample: Sample, image_size: tuple[int, int]) -> Sample:
    """The sample at ``image_size`` (width, height) pixels, K and the 2D boxes scaled with it (INTER_AREA); the
    sample itself when the size is already that. Data-set frames and decoded log frames go through it."""
    import cv2

    width, height = image_size
    sx, sy = width / sample.image.shape[1], height / sample.image.shape[0]
    if math.isclose(sx, 1.0) and math.isclose(sy, 1.0):
        return sample
    scale = np.diag([sx, sy, 1.0])
    image = cv2.resize(sample.image, (width, height), interpolation=cv2.INTER_AREA)
    return Sample(image=image, K=scale @ sample.K, T_nominal=sample.T_nominal, boxes_3d=sample.boxes_3d,
                  classes=sample.classes, boxes_2d=sample.boxes_2d * np.array([sx, sy, sx, sy]),
                  truncation=sample.truncation, occlusion=sample.occlusion, offset_true=sample.offset_true,
                  timestamp_s=sample.timestamp_s, camera=sample.camera, sample_id=sample.sample_id)

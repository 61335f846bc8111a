"""Lens distortion of real calibrations: parse it, undistort images (the tool) and distort them (the simulator).

The models, as ROS (``sensor_msgs/CameraInfo``), Foxglove (``CameraCalibration``) and OpenCV name them, on
normalised image coordinates ``(x, y) = (X / Z, Y / Z)``:

* ``plumb_bob`` (Brown-Conrady; D = k1, k2, p1, p2[, k3]):
  ``x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)``, ``y_d`` likewise;
* ``rational_polynomial`` (D = k1, k2, p1, p2, k3, k4, k5, k6): the radial factor is
  ``(1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6)``;
* ``kannala_brandt`` (fisheye, also named ``equidistant`` or ``fisheye``; D = k1..k4):
  ``theta = atan(r)``, ``theta_d = theta (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)``,
  ``(x_d, y_d) = theta_d / r (x, y)``.

Pixels follow the project's pixel-corner convention (pixel i spans [i, i + 1), see ``reco.data.synthetic``);
OpenCV's maps use pixel centres, so the principal point is moved by half a pixel for them.

A plumb_bob or rational_polynomial lens whose coefficients are all zero is a pinhole: :func:`lens_from_calibration`
returns None and nothing at all is done to the image (replays of pinhole logs are unchanged). A kannala_brandt
lens with zero coefficients is a real equidistant fisheye and is undistorted. An unknown model name is
:class:`UnknownDistortionModel`, never a silent pinhole.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

__all__ = [
    "Lens",
    "LensError",
    "UnknownDistortionModel",
    "LENS_MODELS",
    "MODEL_ALIASES",
    "lens_from_calibration",
    "distort_normalised",
    "undistort_normalised",
    "undistort_image",
    "distort_image",
    "UNDISTORT_CACHE_SIZE",
]

#: Coefficient counts each model takes (plumb_bob may omit k3).
LENS_MODELS: dict[str, tuple[int, ...]] = {"plumb_bob": (4, 5), "rational_polynomial": (8,), "kannala_brandt": (4,)}
#: Other names of the models, as ROS and Foxglove spell them.
MODEL_ALIASES = {"equidistant": "kannala_brandt", "fisheye": "kannala_brandt", "brown_conrady": "plumb_bob"}
#: Remap tables kept, undistortion and distortion together (one per calibration and image size; a table at
#: 1920x1080 is 12 MB).
UNDISTORT_CACHE_SIZE = 16
#: Interpolation of the tool's undistortion and of the simulator's distortion (cv2 flags).
UNDISTORT_INTERPOLATION = cv2.INTER_LINEAR
DISTORT_INTERPOLATION = cv2.INTER_LINEAR
#: How the simulator fills distorted pixels whose pinhole position lies outside the render.
DISTORT_BORDER = cv2.BORDER_CONSTANT
#: Newton iterations and tolerance (normalised units) of :func:`undistort_normalised`.
UNDISTORT_ITERATIONS = 50
UNDISTORT_TOL = 1e-12


class LensError(ValueError):
    """A distortion that cannot be used (wrong coefficient count, not finite); one line."""


class UnknownDistortionModel(LensError):
    """A distortion model this project does not know; ``model`` is the name as written."""

    def __init__(self, model: str):
        known = ", ".join(sorted(LENS_MODELS) + sorted(MODEL_ALIASES))
        what = f"unknown distortion model {model!r}" if model else "non-zero distortion D without a model name"
        super().__init__(f"{what} (known: {known})")
        self.model = model


@dataclass(frozen=True)
class Lens:
    """A lens distortion: ``model`` (one of :data:`LENS_MODELS`) and its ``coefficients`` (D, dimensionless).

    plumb_bob always holds 5 coefficients (k3 = 0 added when 4 are given).
    """

    model: str
    coefficients: tuple[float, ...]

    def __post_init__(self) -> None:
        model = MODEL_ALIASES.get(self.model, self.model)
        if model not in LENS_MODELS:
            raise UnknownDistortionModel(self.model)
        coeffs = tuple(float(c) for c in self.coefficients)
        if len(coeffs) not in LENS_MODELS[model]:
            counts = " or ".join(str(n) for n in LENS_MODELS[model])
            raise LensError(f"{model} takes {counts} coefficients, got {len(coeffs)}")
        if not all(math.isfinite(c) for c in coeffs):
            raise LensError(f"{model} coefficients are not finite: {list(coeffs)}")
        if model == "plumb_bob" and len(coeffs) == 4:
            coeffs = coeffs + (0.0,)
        object.__setattr__(self, "model", model)
        object.__setattr__(self, "coefficients", coeffs)

    @property
    def is_fisheye(self) -> bool:
        return self.model == "kannala_brandt"

    @property
    def D(self) -> np.ndarray:
        """The coefficients as OpenCV takes them, (n,) float64."""
        return np.asarray(self.coefficients, dtype=np.float64)

    def describe(self) -> str:
        """``plumb_bob k1 -0.25 k2 0.08 p1 0 p2 0 k3 0``: the model and its named coefficients."""
        names = {"plumb_bob": ("k1", "k2", "p1", "p2", "k3"),
                 "rational_polynomial": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
                 "kannala_brandt": ("k1", "k2", "k3", "k4")}[self.model]
        return self.model + " " + " ".join(f"{n} {c:.6g}" for n, c in zip(names, self.coefficients))


def lens_from_calibration(model: str | None, coefficients: Sequence[float] | None) -> Lens | None:
    """The lens of a calibration message or intrinsics file, or None for a pinhole.

    A pinhole is: no coefficients, or all zero with a model that is a pinhole at zero (plumb_bob,
    rational_polynomial, or no model name). Raises :class:`UnknownDistortionModel` for an unknown name (also
    an empty name with non-zero coefficients: which model they belong to is unknown) and :class:`LensError`
    for a wrong count or non-finite values.
    """
    name = (model or "").strip().lower()
    coeffs = [float(c) for c in (coefficients if coefficients is not None else [])]
    canonical = MODEL_ALIASES.get(name, name)
    if not any(c != 0.0 for c in coeffs) and all(math.isfinite(c) for c in coeffs):
        if canonical != "kannala_brandt":
            return None  # a pinhole whatever the name: nothing to undo
        if not coeffs:
            coeffs = [0.0] * 4
    if not name:
        raise UnknownDistortionModel(model or "")
    return Lens(canonical, tuple(coeffs))


# ----------------------------------------------------------------------------- point models


def distort_normalised(lens: Lens, xy: np.ndarray) -> np.ndarray:
    """Distorted normalised coordinates of undistorted ones, (..., 2) -> (..., 2)."""
    xy = np.asarray(xy, dtype=np.float64)
    x, y = xy[..., 0], xy[..., 1]
    c = lens.coefficients
    r2 = x * x + y * y
    if lens.is_fisheye:
        r = np.sqrt(r2)
        theta = np.arctan(r)
        t2 = theta * theta
        theta_d = theta * (1 + t2 * (c[0] + t2 * (c[1] + t2 * (c[2] + t2 * c[3]))))
        scale = np.where(r > 1e-12, theta_d / np.maximum(r, 1e-12), 1.0)
        return np.stack([x * scale, y * scale], axis=-1)
    k1, k2, p1, p2, k3 = c[:5]
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if lens.model == "rational_polynomial":
        k4, k5, k6 = c[5:8]
        radial = radial / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd, yd], axis=-1)


def undistort_normalised(lens: Lens, xy_d: np.ndarray) -> np.ndarray:
    """Undistorted normalised coordinates of distorted ones, (..., 2) -> (..., 2), by Newton's method.

    The Jacobian is taken by central differences; iterations stop at :data:`UNDISTORT_TOL` or after
    :data:`UNDISTORT_ITERATIONS`. Points where the model folds over (beyond its valid field) give NaN.
    """
    target = np.asarray(xy_d, dtype=np.float64)
    xy = target.copy()
    eps = 1e-7
    for _ in range(UNDISTORT_ITERATIONS):
        f = distort_normalised(lens, xy) - target
        if np.nanmax(np.abs(f), initial=0.0) < UNDISTORT_TOL:
            break
        dx = (distort_normalised(lens, xy + [eps, 0]) - distort_normalised(lens, xy - [eps, 0])) / (2 * eps)
        dy = (distort_normalised(lens, xy + [0, eps]) - distort_normalised(lens, xy - [0, eps])) / (2 * eps)
        a, b, c, d = dx[..., 0], dy[..., 0], dx[..., 1], dy[..., 1]
        det = a * d - b * c
        det = np.where(np.abs(det) < 1e-12, np.nan, det)
        step_x = (d * f[..., 0] - b * f[..., 1]) / det
        step_y = (-c * f[..., 0] + a * f[..., 1]) / det
        xy = xy - np.stack([step_x, step_y], axis=-1)
    bad = np.abs(distort_normalised(lens, xy) - target).max(axis=-1) > 1e-6
    xy[bad] = np.nan
    return xy


# ----------------------------------------------------------------------------- images


def _centre_convention(K: np.ndarray) -> np.ndarray:
    """K of the pixel-corner convention as OpenCV's maps want it (pixel centres at integers)."""
    K = np.array(K, dtype=np.float64).reshape(3, 3)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


_MAPS: OrderedDict[tuple, tuple[np.ndarray, np.ndarray]] = OrderedDict()
_MAPS_LOCK = threading.Lock()  # the replay decodes in a thread of its own while the monitor shows images


def _cached(key: tuple, make) -> tuple[np.ndarray, np.ndarray]:
    """The remap tables of ``key``, made by ``make()`` on first use; least recently used dropped first."""
    with _MAPS_LOCK:
        maps = _MAPS.get(key)
        if maps is not None:
            _MAPS.move_to_end(key)
            return maps
        maps = make()
        _MAPS[key] = maps
        while len(_MAPS) > UNDISTORT_CACHE_SIZE:
            _MAPS.popitem(last=False)
        return maps


def _undistort_maps(K: np.ndarray, lens: Lens, new_K: np.ndarray, size: tuple[int, int]
                    ) -> tuple[np.ndarray, np.ndarray]:
    key = (np.asarray(K, np.float64).tobytes(), lens, np.asarray(new_K, np.float64).tobytes(), tuple(size))

    def make():
        Kc, Nc = _centre_convention(K), _centre_convention(new_K)
        if lens.is_fisheye:
            return cv2.fisheye.initUndistortRectifyMap(Kc, lens.D.reshape(4, 1), np.eye(3), Nc, size, cv2.CV_16SC2)
        return cv2.initUndistortRectifyMap(Kc, lens.D, np.eye(3), Nc, size, cv2.CV_16SC2)

    return _cached(key, make)


def undistort_image(image: np.ndarray, K: np.ndarray, lens: Lens, new_K: np.ndarray | None = None) -> np.ndarray:
    """The pinhole image of camera matrix ``new_K`` (default ``K``) seen through ``lens`` with intrinsics ``K``.

    ``image`` (H, W, C) uint8 and both (3, 3) matrices in pixels at that size. The remap tables are computed once
    per (K, lens, new_K, size) and cached; a frame costs one ``cv2.remap`` (bilinear; outside the lens's image
    is black).
    """
    height, width = image.shape[:2]
    map1, map2 = _undistort_maps(K, lens, K if new_K is None else new_K, (width, height))
    return cv2.remap(image, map1, map2, UNDISTORT_INTERPOLATION, borderMode=cv2.BORDER_CONSTANT)


def _distort_maps(K: np.ndarray, lens: Lens, size: tuple[int, int], supersampling: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    key = ("distort", np.asarray(K, np.float64).tobytes(), lens, tuple(size), supersampling)
    return _cached(key, lambda: _make_distort_maps(K, lens, size, supersampling))


def _make_distort_maps(K: np.ndarray, lens: Lens, size: tuple[int, int], supersampling: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    width, height = size
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)  # pixel centres, corner convention
    xd = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]], axis=-1)
    xy = undistort_normalised(lens, xd)
    s = float(supersampling)  # the pinhole image is s times larger, camera matrix diag(s, s, 1) K
    map_x = ((xy[..., 0] * K[0, 0] + K[0, 2]) * s - 0.5).astype(np.float32)
    map_y = ((xy[..., 1] * K[1, 1] + K[1, 2]) * s - 0.5).astype(np.float32)
    map_x[~np.isfinite(map_x)] = -1e6  # beyond the lens's valid field: black
    map_y[~np.isfinite(map_y)] = -1e6
    return cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)


def distort_image(image: np.ndarray, K: np.ndarray, lens: Lens, supersampling: int = 1) -> np.ndarray:
    """The image a camera of intrinsics ``K`` with ``lens`` takes of the scene whose pinhole image is ``image``.

    ``image`` (s H, s W, C) uint8 is the pinhole render at ``supersampling`` s times the output size (camera
    matrix ``diag(s, s, 1) K``); the output is (H, W, C) with camera matrix ``K`` (3, 3) pixels. For each
    distorted output pixel its undistorted position is found (:func:`undistort_normalised`) and the pinhole
    image is sampled there (bilinear, black outside it): with s = 2 the output is as sharp as a direct render
    (one bilinear sample of a finer image, where s = 1 would blur by resampling). The tables are cached like
    :func:`undistort_image`'s (about 0.2 s to build at 480x272), so a frame costs one ``cv2.remap``.
    """
    s = int(supersampling)
    height, width = image.shape[0] // s, image.shape[1] // s
    map1, map2 = _distort_maps(np.asarray(K, dtype=np.float64), lens, (width, height), s)
    return cv2.remap(image, map1, map2, DISTORT_INTERPOLATION, borderMode=DISTORT_BORDER)

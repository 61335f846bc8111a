"""Uncompressed images: ``foxglove.RawImage`` and ``sensor_msgs/msg/Image`` to RGB.

A raw image declares its ``width``, ``height``, ``encoding`` and ``step`` (bytes per row, padding included);
its ``data`` holds ``step * height`` bytes or more. What is converted (:data:`RAW_ENCODINGS`): ``rgb8``,
``bgr8``, ``rgba8``, ``bgra8``, ``mono8``, ``mono16`` / ``16UC1`` (scaled to 8 bits by the frame's own
maximum, so a 12-bit sensor in 16-bit words is not dark), the Bayer mosaics ``bayer_rggb8``, ``bayer_bggr8``,
``bayer_gbrg8``, ``bayer_grbg8`` (demosaiced by OpenCV), and packed 4:2:2 ``yuv422`` / ``uyvy`` (U Y0 V Y1,
ROS's name for UYVY) and ``yuyv`` / ``yuv422_yuy2``. Anything else is refused by name
(:data:`STATUS_UNSUPPORTED_ENCODING`).

Before anything is allocated, :func:`raw_problem` checks the declared size against the reader's limits
(``image_too_large``), and that ``step`` holds a row and ``data`` holds ``step * height`` bytes
(:data:`STATUS_RAW_SIZE_MISMATCH`).
"""

from __future__ import annotations

import base64
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from reco_monitor.logs.messages import field_of

__all__ = [
    "RAW_ENCODINGS",
    "STATUS_UNSUPPORTED_ENCODING",
    "STATUS_RAW_SIZE_MISMATCH",
    "RawLayout",
    "raw_fields",
    "raw_problem",
    "decode_raw",
    "encode_raw",
]

#: Status of a raw image whose encoding is not one of :data:`RAW_ENCODINGS`.
STATUS_UNSUPPORTED_ENCODING = "unsupported_image_encoding"
#: Status of a raw image whose ``step`` is shorter than a row or whose ``data`` is shorter than ``step * height``.
STATUS_RAW_SIZE_MISMATCH = "raw_size_mismatch"

# OpenCV names Bayer patterns by the second row's first two pixels: ROS's "rggb" (R G on row 0) is OpenCV's
# BayerBG. The table above is checked by the tests against a mosaic made from a known RGB image.
_BAYER = {"bayer_rggb8": cv2.COLOR_BayerBG2RGB, "bayer_bggr8": cv2.COLOR_BayerRG2RGB,
          "bayer_gbrg8": cv2.COLOR_BayerGR2RGB, "bayer_grbg8": cv2.COLOR_BayerGB2RGB}
_YUV422 = {"yuv422": cv2.COLOR_YUV2RGB_UYVY, "uyvy": cv2.COLOR_YUV2RGB_UYVY,
           "yuyv": cv2.COLOR_YUV2RGB_YUYV, "yuv422_yuy2": cv2.COLOR_YUV2RGB_YUYV}
#: Bytes per pixel of each supported encoding.
RAW_ENCODINGS: dict[str, int] = {
    "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "mono16": 2, "16uc1": 2,
    **{name: 1 for name in _BAYER}, **{name: 2 for name in _YUV422},
}


@dataclass(frozen=True)
class RawLayout:
    """How a raw image's bytes are laid out: ``width`` x ``height`` pixels, ``step`` bytes per row, ``encoding``
    (lower case), ``big_endian`` (16-bit encodings; ROS's ``is_bigendian``)."""

    width: int
    height: int
    step: int
    encoding: str
    big_endian: bool = False

    @property
    def size(self) -> tuple[int, int]:
        return self.width, self.height


def raw_fields(msg: Any) -> tuple[str, RawLayout, bytes]:
    """``(frame_id, layout, data)`` of a RawImage (foxglove protobuf / JSON) or a ROS 2 ``sensor_msgs/msg/Image``."""
    header = field_of(msg, "header")
    frame_id = field_of(header, "frame_id", "") if header is not None else field_of(msg, "frame_id", "")
    data = field_of(msg, "data", b"")
    if isinstance(data, str):  # Foxglove JSON carries bytes as base64
        data = base64.b64decode(data)
    layout = RawLayout(int(field_of(msg, "width", 0) or 0), int(field_of(msg, "height", 0) or 0),
                       int(field_of(msg, "step", 0) or 0), str(field_of(msg, "encoding", "") or "").strip().lower(),
                       bool(field_of(msg, "is_bigendian", False)))
    return str(frame_id), layout, bytes(data)


def raw_problem(layout: RawLayout, n_bytes: int, max_side_px: int, max_pixels: int) -> str | None:
    """Why a raw image cannot be converted (a status), checked before any allocation; None when it can."""
    w, h = layout.width, layout.height
    if w > max_side_px or h > max_side_px or w * h > max_pixels:
        return "image_too_large"
    if layout.encoding not in RAW_ENCODINGS:
        return STATUS_UNSUPPORTED_ENCODING
    if w <= 0 or h <= 0 or layout.step < w * RAW_ENCODINGS[layout.encoding] or n_bytes < layout.step * h:
        return STATUS_RAW_SIZE_MISMATCH
    return None


def decode_raw(data: bytes, layout: RawLayout, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a raw image (checked by :func:`raw_problem` first), resized to ``size`` if given.

    Raises:
        ValueError: the image fails :func:`raw_problem` (its status is the message).
    """
    problem = raw_problem(layout, len(data), 2**31, 2**62)
    if problem is not None:
        raise ValueError(f"{problem} ({layout.encoding} {layout.width}x{layout.height}, step {layout.step}, "
                         f"{len(data)} bytes)")
    w, h, enc = layout.width, layout.height, layout.encoding
    bpp = RAW_ENCODINGS[enc]
    rows = np.frombuffer(data, np.uint8, count=layout.step * h).reshape(h, layout.step)[:, : w * bpp]
    if bpp == 2 and enc in ("mono16", "16uc1"):
        words = rows.view(">u2" if layout.big_endian else "<u2").reshape(h, w)
        peak = int(words.max()) if words.size else 0
        scale = 255.0 / peak if peak > 0 else 0.0
        mono = np.clip(np.rint(words.astype(np.float32) * scale), 0, 255).astype(np.uint8)
        rgb = cv2.cvtColor(mono, cv2.COLOR_GRAY2RGB)
    elif enc in ("mono8", "8uc1"):
        rgb = cv2.cvtColor(np.ascontiguousarray(rows), cv2.COLOR_GRAY2RGB)
    elif enc in _BAYER:
        rgb = cv2.cvtColor(np.ascontiguousarray(rows), _BAYER[enc])
    elif enc in _YUV422:
        rgb = cv2.cvtColor(np.ascontiguousarray(rows).reshape(h, w, 2), _YUV422[enc])
    else:
        pixels = rows.reshape(h, w, bpp)
        code = {"rgb8": None, "bgr8": cv2.COLOR_BGR2RGB, "rgba8": cv2.COLOR_RGBA2RGB, "bgra8": cv2.COLOR_BGRA2RGB}[enc]
        rgb = np.ascontiguousarray(pixels) if code is None else cv2.cvtColor(np.ascontiguousarray(pixels), code)
    if size is not None and tuple(size) != (w, h):
        rgb = cv2.resize(rgb, tuple(int(v) for v in size), interpolation=cv2.INTER_AREA)
    return rgb


def encode_raw(rgb: np.ndarray, encoding: str = "rgb8", row_padding: int = 0) -> tuple[bytes, RawLayout]:
    """A raw image of an (H, W, 3) uint8 RGB image in ``encoding`` ("rgb8", "bgr8", "mono8" or a Bayer
    mosaic), with ``row_padding`` bytes after every row; returns its data and layout (the simulator's and the
    tests' writer side)."""
    h, w = rgb.shape[:2]
    if encoding == "rgb8":
        pixels = rgb.reshape(h, w * 3)
    elif encoding == "bgr8":
        pixels = rgb[:, :, ::-1].reshape(h, w * 3)
    elif encoding == "mono8":
        pixels = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    elif encoding in _BAYER:
        pattern = encoding[len("bayer_"):len("bayer_") + 4]  # e.g. "rggb": row 0 = r g, row 1 = g b
        channel = {"r": 0, "g": 1, "b": 2}
        pixels = np.empty((h, w), np.uint8)
        for i, c in enumerate(pattern):
            pixels[i // 2::2, i % 2::2] = rgb[i // 2::2, i % 2::2, channel[c]]
    else:
        raise ValueError(f"encode_raw writes rgb8, bgr8, mono8 or bayer_*8, not {encoding!r}")
    step = pixels.shape[1] + int(row_padding)
    out = np.zeros((h, step), np.uint8)
    out[:, : pixels.shape[1]] = pixels
    return out.tobytes(), RawLayout(w, h, step, encoding)


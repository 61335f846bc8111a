"""The log reader's data types: frames, cameras, channels, ground truth, errors, frame statuses and limits.

Limits on what a hostile log may make the reader allocate (:class:`ReaderLimits`, defaults in
:data:`DEFAULT_LIMITS`):

* images: the width and height an image's header (JPEG SOF, PNG IHDR) or a raw image's fields declare, at
  most ``max_image_side_px`` each and ``max_image_pixels`` together; a larger image is not decoded, its frame
  has status ``image_too_large`` (a video picture above them is refused once decoded, before conversion);
* chunks: a chunk that declares more than ``max_chunk_uncompressed_bytes`` uncompressed is not decompressed;
  it is damage (reading stops there, as for a chunk that fails its CRC);
* transforms: at most ``max_transforms_per_message`` transforms of one tf / FrameTransforms message are
  read; the rest are ignored and counted (``LogReader.ignored_transforms``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import cv2
import numpy as np

from reco.lenses import Lens, undistort_image
from reco.sample import Sample
from reco_monitor.episodes import Episode
from reco_monitor.logs.messages import image_header_size
from reco_monitor.logs.raw import RawLayout, decode_raw
from reco_monitor.logs.video import VideoStream

__all__ = [
    "LogError",
    "ReaderLimits",
    "DEFAULT_LIMITS",
    "ChannelInfo",
    "CameraInfo",
    "GroundTruth",
    "LogFrame",
    "STATUS_OK",
    "STATUS_NO_CALIBRATION",
    "STATUS_NO_TRANSFORM",
    "STATUS_NO_TRANSFORM_CHAIN",
    "STATUS_IMAGE_TOO_LARGE",
    "STATUS_UNKNOWN_DISTORTION_MODEL",
    "STATUS_BAD_DISTORTION",
    "short_error",
    "camera_named",
]

STATUS_OK = "ok"
STATUS_NO_CALIBRATION = "no_calibration"
STATUS_NO_TRANSFORM = "no_transform"
STATUS_NO_TRANSFORM_CHAIN = "no_transform_chain"  # the camera's frame is not linked to the ego frame (or a cycle)
STATUS_IMAGE_TOO_LARGE = "image_too_large"
#: The calibration names a distortion model this project does not know (``reco.lenses.LENS_MODELS``).
STATUS_UNKNOWN_DISTORTION_MODEL = "unknown_distortion_model"
#: The calibration's distortion cannot be used (wrong coefficient count for its model, not finite).
STATUS_BAD_DISTORTION = "bad_distortion"
#: JPEG quality of the undistorted image :meth:`LogFrame.display_image` re-encodes for a viewer.
DISPLAY_JPEG_QUALITY = 90
_REDUCE_FLAGS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                 8: cv2.IMREAD_REDUCED_COLOR_8}


@dataclass(frozen=True)
class ReaderLimits:
    """Bounds on what one log may make the reader allocate or loop over (see the module docstring).

    Attributes:
        max_image_side_px: largest width or height an image may declare, pixels (16384: 16K video and below).
        max_image_pixels: largest width x height, pixels (64 Mpixel: 192 MiB decoded as BGR).
        max_chunk_uncompressed_bytes: largest uncompressed size a chunk may declare (1 GiB; recorders write
            chunks of a few MiB).
        max_transforms_per_message: transforms read from one tf / FrameTransforms message (a site has tens).
    """

    max_image_side_px: int = 16384
    max_image_pixels: int = 64 * 2**20
    max_chunk_uncompressed_bytes: int = 2**30
    max_transforms_per_message: int = 10_000

    def image_too_large(self, size: tuple[int, int] | None) -> bool:
        """Whether an image of ``size`` (width, height) pixels, as its header declares it, is above the bounds."""
        if size is None:
            return False
        width, height = size
        return width > self.max_image_side_px or height > self.max_image_side_px or width * height > self.max_image_pixels


#: The limits :func:`reco_monitor.logs.open_log` uses unless it is given others.
DEFAULT_LIMITS = ReaderLimits()


def camera_named(cameras: Sequence["CameraInfo"], name: str) -> "CameraInfo":
    """The camera called ``name`` among ``cameras``; KeyError without one."""
    for cam in cameras:
        if cam.name == name:
            return cam
    raise KeyError(name)


def short_error(exc: BaseException) -> str:
    """One short line naming an exception (its type and the first line of its message, at most 100 characters)."""
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
    text = text if len(text) <= 100 else text[:97] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


class LogError(ValueError):
    """A log that cannot be used; one line, naming the file and what is missing."""


# ----------------------------------------------------------------------------- public data types


@dataclass(frozen=True)
class ChannelInfo:
    """One channel of the log: topic, schema name, encodings, and its message count (None when unknown)."""

    topic: str
    schema: str
    schema_encoding: str
    message_encoding: str
    message_count: int | None


@dataclass
class CameraInfo:
    """A camera found in a log.

    Attributes:
        name: camera name (the frame id of its images).
        frame_id: frame id of its images, calibration and transform child.
        image_topic, image_schema: where its images are.
        encoding: "protobuf", "json" or "ros2" (of the image channel).
        image_count: images in the log (None when unknown: damaged log without summary).
        image_format: format of the first image ("jpeg", "png", "raw rgb8", "h264", "h265").
        image_size: ``(width, height)`` of the first image, decoded, pixels.
        calibration_topics, transform_topics: channels its calibration and extrinsic come from.
        calibration_count, transform_count: messages on those channels (None when unknown).
        transform_source: e.g. "/tf (foxglove.FrameTransforms)".
        parent_frame: the ego frame its extrinsic is composed from (normally "ego"; the camera's own parent
            when there is no chain).
        transform_chain: the frames from the ego frame to the camera, e.g. ``("ego", "pole_mount", "cam0")``.
        transform_problem: why there is no chain (a missing link or a cycle, naming the frames), or None.
        calibration_size: ``(width, height)`` of the first calibration.
        K: (3, 3) first calibration's camera matrix of the undistorted image, pixels (``P``'s left 3x3 when
            the message has one that differs from ``K``, else ``K``).  T_nominal: (4, 4) first nominal
            extrinsic (ego -> camera).
        lens: the first calibration's lens distortion (None: a pinhole).  lens_K: (3, 3) its ``K`` (of the
            distorted image), None without a lens.  distortion: how ``info`` shows it: the model and its
            coefficients, "none", or the reason it cannot be used.
        first_calibration_s, first_transform_s: when they first appear, seconds from the log start.
        offset_topic, boxes_topic: ground-truth topics, or None.
        image_note: what is wrong with its images, e.g. "no keyframe" (video) or "raw image encoding 'yuv444'
            is not supported"; "" when nothing is.
    """

    name: str
    frame_id: str
    image_topic: str
    image_schema: str
    encoding: str
    image_count: int | None = None
    image_format: str = ""
    image_size: tuple[int, int] | None = None
    calibration_topics: tuple[str, ...] = ()
    transform_topics: tuple[str, ...] = ()
    calibration_count: int | None = None
    transform_count: int | None = None
    transform_source: str = ""
    parent_frame: str = ""
    transform_chain: tuple[str, ...] = ()
    transform_problem: str | None = None
    calibration_size: tuple[int, int] | None = None
    K: np.ndarray | None = None
    T_nominal: np.ndarray | None = None
    first_calibration_s: float | None = None
    first_transform_s: float | None = None
    offset_topic: str | None = None
    boxes_topic: str | None = None
    image_note: str = ""
    lens: Lens | None = None
    lens_K: np.ndarray | None = None
    distortion: str = "none"

    @property
    def calibration_topic(self) -> str:
        return self.calibration_topics[0] if self.calibration_topics else ""

    @property
    def has_ground_truth(self) -> bool:
        return self.offset_topic is not None


@dataclass(frozen=True)
class GroundTruth:
    """Ground truth of one frame (simulated logs).

    Attributes:
        offset_true: (6,) true offset from the calibration in force, radians / metres.
        episodes: scenario episodes in progress at this frame.
        frame_index: the frame's index in the scenario (None when not written).
        boxes_of: makes the frame's boxes when they are first asked for (None without a boxes topic): turning a
            SceneUpdate into arrays costs about as much as reading the rest of the message, and a sampled
            replay never asks for the boxes of the frames it leaves out.
    """

    offset_true: np.ndarray | None
    episodes: tuple[Episode, ...] = ()
    frame_index: int | None = None
    boxes_of: Callable[[], dict[str, np.ndarray] | None] | None = field(default=None, repr=False, compare=False)

    @functools.cached_property
    def boxes(self) -> dict[str, np.ndarray] | None:
        """``Sample``-style arrays (``boxes_3d`` (N, 7) ego frame, ``classes``, ``boxes_2d`` pixels at the full
        image size, ``truncation``, ``occlusion``), or None without a boxes topic (or with malformed boxes,
        which the reader then warns of)."""
        return None if self.boxes_of is None else self.boxes_of()


@dataclass
class LogFrame:
    """One image of a log with everything paired to it; the image stays compressed until :meth:`decode`.

    Attributes:
        camera: camera name.  index: position among this camera's frames in this iteration (0-based).
        t_s: seconds from the log start.  log_time_ns: MCAP log time.
        topic: image topic.  data: compressed image bytes.  format: "jpeg" or "png".
        K: (3, 3) intrinsics of the calibration in force (at ``image_size``), or None.
        image_size: ``(width, height)`` of that calibration, or None.
        T_nominal: (4, 4) ego -> camera extrinsic in force, or None.
        calibration_t_s, transform_t_s: when they were published, seconds from the log start.
        status: "ok"; "no_calibration" or "no_transform" (nothing yet published for this camera);
            "no_transform_chain" (its frame is not linked to the ego frame: a missing link or a cycle); a reason of
            ``reco_monitor.validation.INTRINSICS_REASONS`` (the calibration in force is nonsense);
            "unknown_distortion_model" or "bad_distortion" (a lens that cannot be undone); or
            "image_too_large" (the image header declares more pixels than the reader's limits).
        truth: ground truth of this frame, or None.
        source: the log file.
        raw: the layout of an uncompressed image (``format`` "raw"; :mod:`reco_monitor.logs.raw`), or None.
        video: ``(stream, sequence number)`` of a video frame (``format`` "h264" / "h265"; ``data`` its access
            unit): the camera's :class:`~reco_monitor.logs.video.VideoStream` decodes it, in log order.
        lens: the lens distortion of the calibration in force (None: a pinhole; :meth:`decode` then does
            nothing more).  lens_K: (3, 3) the calibration's ``K`` at ``image_size`` (of the distorted image);
            ``K`` is then the camera matrix of the undistorted image :meth:`decode` returns.
    """

    camera: str
    index: int
    t_s: float
    log_time_ns: int
    topic: str
    data: bytes = field(repr=False)
    format: str
    K: np.ndarray | None
    image_size: tuple[int, int] | None
    T_nominal: np.ndarray | None
    calibration_t_s: float | None
    transform_t_s: float | None
    status: str
    truth: GroundTruth | None
    source: str = ""
    raw: RawLayout | None = field(default=None, repr=False)
    video: tuple[VideoStream, int] | None = field(default=None, repr=False)
    lens: Lens | None = None
    lens_K: np.ndarray | None = None

    @property
    def usable(self) -> bool:
        return self.status == STATUS_OK

    @property
    def offset_true(self) -> np.ndarray | None:
        return None if self.truth is None else self.truth.offset_true

    @property
    def episodes(self) -> tuple[Episode, ...]:
        return () if self.truth is None else self.truth.episodes

    def display_image(self, jpeg_quality: int = DISPLAY_JPEG_QUALITY) -> tuple[bytes, str]:
        """``(bytes, media type)`` of the image as a viewer should show it beside pinhole projections: the
        compressed bytes as they are, or with a lens the undistorted image (:meth:`decode`) re-encoded (JPEG
        at ``jpeg_quality``, PNG for PNG)."""
        media = "image/png" if self.format == "png" else "image/jpeg"
        if self.lens is None:
            return self.data, media
        bgr = cv2.cvtColor(self.decode().image, cv2.COLOR_RGB2BGR)
        if self.format == "png":
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        else:
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise LogError(f"{Path(self.source).name}: frame {self.index} of camera {self.camera!r}: the "
                           f"undistorted image does not encode")
        return buf.tobytes(), media

    def decode(self, reduce: int = 1) -> Sample:
        """Decode the image into a :class:`reco.sample.Sample`.

        Args:
            reduce: 1, 2, 4 or 8: decode at 1/reduce of the size (JPEG decodes directly at the reduced size,
                ``cv2.IMREAD_REDUCED_COLOR_N``; video is scaled while converted to RGB, raw images resized);
                K and the 2D boxes are scaled to the decoded image with the
                pixel-corner convention of the renderer (pixel i spans [i, i + 1)), i.e. ``K' = diag(s, s, 1) K``.

        With a lens (``self.lens``) the image is undistorted at the decoded size to the pinhole camera ``K'``
        (one ``cv2.remap``; the tables are cached per calibration and size, ``reco.lenses.undistort_image``).

        Raises:
            LogError: the frame is not usable (no calibration yet) or the image does not decode (a video frame
                asked for after its stream's next keyframe was read: video decodes in log order).
        """
        if reduce not in _REDUCE_FLAGS:
            raise ValueError(f"reduce must be 1, 2, 4 or 8, got {reduce}")
        name = Path(self.source).name
        where = f"{name}: frame {self.index} of camera {self.camera!r} at {self.t_s:.3f} s"
        if self.status in (STATUS_NO_CALIBRATION, STATUS_NO_TRANSFORM):
            what = "calibration" if self.status == STATUS_NO_CALIBRATION else "extrinsic (transform)"
            raise LogError(f"{where} has no {what} published before it")
        if not self.usable:
            raise LogError(f"{where} is not usable ({self.status})")
        if self.raw is not None or self.video is not None:
            rgb = self._pixels(reduce, where)
        else:
            declared = image_header_size(self.data)
            if DEFAULT_LIMITS.image_too_large(declared):
                raise LogError(f"{where}: its header declares {declared[0]}x{declared[1]} pixels, above the limits")
            try:
                bgr = cv2.imdecode(np.frombuffer(self.data, np.uint8), _REDUCE_FLAGS[reduce])
            except cv2.error:  # OpenCV refuses some sizes or headers with an exception instead of None
                bgr = None
            if bgr is None:
                raise LogError(f"{name}: image {self.index} of camera {self.camera!r} at {self.t_s:.3f} s "
                               f"({self.format}, {len(self.data)} bytes) does not decode")
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        height, width = rgb.shape[:2]
        assert self.K is not None and self.T_nominal is not None
        cal_w, cal_h = self.image_size if self.image_size else (0, 0)
        if reduce > 1 and self.format == "jpeg":
            sx = sy = 1.0 / reduce  # libjpeg's scaled DCT: output pixel i covers input [N i, N i + N)
            if cal_w and cal_h:
                full_w, full_h = math.ceil(cal_w / reduce), math.ceil(cal_h / reduce)
                if (full_w, full_h) != (width, height):  # the calibration is for another size: rescale
                    sx, sy = width / cal_w, height / cal_h
        elif cal_w and cal_h:
            sx, sy = width / cal_w, height / cal_h
        else:
            sx = sy = 1.0 / reduce
        K = np.diag([sx, sy, 1.0]) @ self.K
        if self.lens is not None and self.lens_K is not None:
            rgb = undistort_image(rgb, np.diag([sx, sy, 1.0]) @ self.lens_K, self.lens, new_K=K)
        kwargs: dict[str, Any] = {}
        if self.truth is not None and self.truth.boxes is not None:
            boxes = self.truth.boxes
            kwargs = {k: v.copy() for k, v in boxes.items()}
            kwargs["boxes_2d"] = boxes["boxes_2d"] * np.array([sx, sy, sx, sy])
        return Sample(
            image=rgb,
            K=K,
            T_nominal=self.T_nominal.copy(),
            offset_true=None if self.offset_true is None else self.offset_true.copy(),
            timestamp_s=self.t_s,
            camera=self.camera,
            sample_id=f"{name}:{self.camera}:{self.index}",
            **kwargs,
        )

    def _pixels(self, reduce: int, where: str) -> np.ndarray:
        """(H, W, 3) uint8 RGB of a raw image or a video frame, at 1/reduce of its size (rounded up)."""
        try:
            if self.raw is not None:
                size = None if reduce == 1 else (-(-self.raw.width // reduce), -(-self.raw.height // reduce))
                return decode_raw(self.data, self.raw, size)
            assert self.video is not None
            stream, seq = self.video
            return stream.picture(seq, reduce)
        except ValueError as exc:  # VideoError, or a raw image that fails its checks
            raise LogError(f"{where} ({self.format}) does not decode: {exc}") from None


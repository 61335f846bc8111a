"""Compressed video of ``foxglove.CompressedVideo`` messages: H.264 / H.265 decoded with PyAV, in log order.

A message holds one access unit (one frame) of an Annex B byte stream; keyframes (IDR / IRAP access units)
carry the parameter sets (SPS / PPS, and VPS for H.265). A video frame depends on the frames since its
keyframe, so the decoder state lives per camera in a :class:`VideoStream`: the reader :meth:`~VideoStream.push`\\ es
every access unit of the camera in log order (nothing is decoded then) and attaches ``(stream, sequence
number)`` to the frame; :meth:`~VideoStream.picture` then decodes, lazily and on whatever thread calls it (the
replay's decode thread), every access unit up to the requested one. Frames that nobody asks for are still
decoded (their successors need them) but never converted to RGB.

Bounds: the stream holds the access units since the last keyframe only (a keyframe drops what came before
it, which no later frame can reference), so memory does not grow with the log; a frame whose access unit
was dropped that way (asked for after the next keyframe was read), or that the decoder does not output at
once (a stream with B-frames reorders), is refused with :class:`VideoError`, never answered with another
frame's picture (frames are matched to the decoder's output by their sequence number, carried as the
packet's pts).

Also here: :func:`is_keyframe` (NAL unit types, no decoding) and :class:`VideoEncoder`, the simulator's
encoder (libx264 / libx265 through PyAV, no B-frames, so one message is one frame).
"""

from __future__ import annotations

import threading
from fractions import Fraction
from typing import Any

import numpy as np

__all__ = [
    "VIDEO_FORMATS",
    "STATUS_VIDEO_BEFORE_KEYFRAME",
    "VideoError",
    "VideoStream",
    "VideoEncoder",
    "is_keyframe",
    "nal_unit_types",
    "video_format",
    "encoder_available",
    "first_picture_size",
]

#: The ``format`` values of ``foxglove.CompressedVideo`` that are decoded, and their FFmpeg decoders.
VIDEO_FORMATS = {"h264": "h264", "h265": "hevc"}
#: Status of a video frame before its stream's first keyframe (nothing to decode it from).
STATUS_VIDEO_BEFORE_KEYFRAME = "video_before_keyframe"
#: FFmpeg decoder threads per camera. One: frame threading would delay each picture by a frame per thread
#: (a frame's picture must come out of its own packet), and the replay's decode thread shares the cores with
#: the network anyway.
VIDEO_DECODE_THREADS = 1

_H264_IDR = 5
_H265_IRAP = range(16, 22)  # BLA, IDR, CRA


class VideoError(ValueError):
    """A video frame that cannot be decoded (one line)."""


def video_format(fmt: str) -> str:
    """The normalised ``format`` of a CompressedVideo ("h264", "h265"; "hevc" / "avc" / "H.264" accepted)."""
    low = fmt.strip().lower().replace(".", "").replace("-", "")
    return {"avc": "h264", "avc1": "h264", "hevc": "h265", "hvc1": "h265", "hev1": "h265"}.get(low, low)


def nal_unit_types(data: bytes, fmt: str) -> list[int]:
    """The NAL unit types of an Annex B access unit (start codes ``00 00 01`` / ``00 00 00 01``)."""
    types = []
    pos = data.find(b"\x00\x00\x01")
    while pos >= 0 and pos + 3 < len(data):
        header = data[pos + 3]
        types.append(header & 0x1F if fmt == "h264" else (header >> 1) & 0x3F)
        pos = data.find(b"\x00\x00\x01", pos + 3)
    return types


def is_keyframe(data: bytes, fmt: str) -> bool:
    """Whether an access unit is a keyframe: an H.264 IDR slice or an H.265 IRAP picture (BLA / IDR / CRA)."""
    types = nal_unit_types(data, fmt)
    if fmt == "h264":
        return _H264_IDR in types
    return any(t in _H265_IRAP for t in types)


def _decoder(fmt: str) -> Any:
    import av

    codec = av.CodecContext.create(VIDEO_FORMATS[fmt], "r")
    codec.thread_count = VIDEO_DECODE_THREADS
    return codec


def first_picture_size(data: bytes, fmt: str) -> tuple[int, int] | None:
    """``(width, height)`` of a keyframe's picture, decoded on its own; None when it does not decode."""
    import av

    try:
        codec = _decoder(fmt)
        frames = list(codec.decode(av.Packet(data)))
        frames += list(codec.decode(None))  # flush: some streams output only at the end
    except (av.error.FFmpegError, ValueError):
        return None
    return (int(frames[0].width), int(frames[0].height)) if frames else None


class VideoStream:
    """The decoder of one camera's video: access units pushed in log order, pictures decoded on demand.

    Args:
        fmt: "h264" or "h265".  camera: its name (for messages).
        max_side_px, max_pixels: the reader's image limits; a decoded picture above them is refused before
            it is converted (FFmpeg's own limits bound what it allocates while decoding).
    """

    def __init__(self, fmt: str, camera: str = "", max_side_px: int = 16384, max_pixels: int = 64 * 2**20):
        if fmt not in VIDEO_FORMATS:
            raise VideoError(f"video format {fmt!r} is not supported (supported: {', '.join(VIDEO_FORMATS)})")
        self.format = fmt
        self.camera = camera
        self._limits = (max_side_px, max_pixels)
        self._lock = threading.Lock()
        self._gop: list[tuple[int, bytes]] = []  # (sequence number, access unit) since the last keyframe
        self._next = 0  # index in _gop of the next access unit to feed to the decoder
        self._next_seq = 0
        self._codec: Any = None
        self._pictures: dict[int, Any] = {}  # decoded pictures not yet converted (the last one, early outputs)
        self.keyframe_seen = False
        self.decoded = 0

    def push(self, data: bytes) -> tuple[int, bool]:
        """Queue one access unit; returns ``(its sequence number, whether a keyframe has been pushed by now)``."""
        key = is_keyframe(data, self.format)
        with self._lock:
            seq = self._next_seq
            self._next_seq += 1
            if key:
                if self._next < len(self._gop):  # the decoder has not caught up: it restarts at this keyframe
                    self._codec = None
                self._gop, self._next = [], 0  # nothing after a keyframe refers to what came before it
                self.keyframe_seen = True
            if self.keyframe_seen:
                self._gop.append((seq, bytes(data)))
            return seq, self.keyframe_seen

    def picture(self, seq: int, reduce: int = 1) -> np.ndarray:
        """The (H, W, 3) uint8 RGB picture of access unit ``seq``, at 1/``reduce`` of its size (rounded up, as
        JPEG's reduced decode; scaled by FFmpeg's area filter while converting to RGB).

        Frames are meant to be asked for in log order; a frame of the current GOP asked for again is decoded
        again from its keyframe.

        Raises:
            VideoError: the access unit is gone (a later keyframe dropped it, or it came before the first
                keyframe), the decoder refuses it, or it outputs no picture for it.
        """
        import av

        with self._lock:
            frame = self._pictures.get(seq)
            if frame is None:
                index = next((i for i, (s, _) in enumerate(self._gop) if s == seq), None)
                if index is None:
                    raise VideoError(f"video frame {seq} of camera {self.camera!r} is no longer decodable (a later "
                                     f"keyframe came before it was asked for; frames decode in log order)")
                if index < self._next:  # asked for again: decode its GOP again from the keyframe
                    self._codec, self._next = None, 0
                while self._next <= index:
                    s, data = self._gop[self._next]
                    self._next += 1
                    if self._codec is None:
                        self._codec = _decoder(self.format)
                        self._pictures.clear()
                    packet = av.Packet(data)
                    packet.pts = s
                    try:
                        out = self._codec.decode(packet)
                    except (av.error.FFmpegError, ValueError) as exc:
                        if s == seq:
                            raise VideoError(f"{self.format} frame {seq} of camera {self.camera!r} does not decode "
                                             f"({type(exc).__name__})") from None
                        continue
                    self.decoded += 1
                    for picture in out:
                        if picture.pts is not None and picture.pts >= seq:
                            self._pictures[int(picture.pts)] = picture
                frame = self._pictures.get(seq)
            self._pictures = {k: v for k, v in self._pictures.items() if k >= seq}  # this one kept for a re-ask
            if frame is None:
                raise VideoError(f"the {self.format} decoder output no picture for frame {seq} of camera "
                                 f"{self.camera!r} (a stream with B-frames?)")
        width, height = int(frame.width), int(frame.height)
        side, pixels = self._limits
        if width > side or height > side or width * height > pixels:
            raise VideoError(f"video frame {seq} of camera {self.camera!r} is {width}x{height} pixels, above the "
                             f"limits")
        if reduce > 1:
            return frame.reformat(width=-(-width // reduce), height=-(-height // reduce), format="rgb24",
                                  interpolation="AREA").to_ndarray()
        return frame.to_ndarray(format="rgb24")


#: The simulator's encoder settings: constant quality (CRF; 18-23 is visually clean), the fastest preset,
#: no look-ahead and no B-frames (``zerolatency``: one access unit out per frame in), one thread (the same
#: bytes on every machine).
VIDEO_CRF = 20
VIDEO_PRESET = "ultrafast"
_ENCODERS = {"h264": "libx264", "h265": "libx265"}


def encoder_available(fmt: str) -> bool:
    """Whether this PyAV build can encode ``fmt`` ("h264" with libx264, "h265" with libx265)."""
    try:
        import av

        av.codec.Codec(_ENCODERS[fmt], "w")
        return True
    except Exception:  # no PyAV, or a build without that encoder
        return False


class VideoEncoder:
    """Encodes one camera's RGB frames into access units (Annex B, parameter sets on every keyframe).

    Args:
        fmt: "h264" or "h265".  width, height: pixels (even).  fps: frames per second.
        gop: frames from one keyframe to the next.  crf: constant quality (lower is better).
    """

    def __init__(self, fmt: str, width: int, height: int, fps: float, gop: int, crf: int = VIDEO_CRF):
        import av

        if fmt not in _ENCODERS:
            raise ValueError(f"video format must be one of {', '.join(_ENCODERS)}, got {fmt!r}")
        if not encoder_available(fmt):
            raise ValueError(f"this PyAV build has no {_ENCODERS[fmt]} encoder: {fmt} cannot be written")
        codec = av.CodecContext.create(_ENCODERS[fmt], "w")
        codec.width, codec.height, codec.pix_fmt = int(width), int(height), "yuv420p"
        rate = Fraction(fps).limit_denominator(1001)
        codec.time_base = 1 / rate
        codec.framerate = rate
        codec.gop_size = int(gop)
        codec.max_b_frames = 0
        options = {"preset": VIDEO_PRESET, "tune": "zerolatency", "crf": str(int(crf))}
        if fmt == "h264":
            options["threads"] = "1"
        else:
            options["x265-params"] = (f"log-level=error:pools=1:frame-threads=1:bframes=0:keyint={int(gop)}:"
                                      f"min-keyint={int(gop)}:repeat-headers=1")
        codec.options = options
        self.format = fmt
        self._codec = codec
        self._pts = 0

    def encode(self, rgb: np.ndarray) -> bytes:
        """One (H, W, 3) uint8 RGB frame -> its access unit."""
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts = self._pts
        self._pts += 1
        packets = self._codec.encode(frame)
        if len(packets) != 1:
            raise RuntimeError(f"the {self.format} encoder gave {len(packets)} packets for one frame")
        return bytes(packets[0])

    def close(self) -> None:
        """Flush the encoder (with no delay configured there is nothing left to write)."""
        self._codec.encode(None)

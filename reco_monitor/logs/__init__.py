"""MCAP logs of roadside cameras: the writer the simulator uses and the reader for real logs.

See :mod:`reco_monitor.logs.schemas` for the formats and topics, :mod:`reco_monitor.logs.reader` for how
cameras are found and paired with their calibration, and how damaged and hostile logs are handled
(:mod:`reco_monitor.logs.salvage`, :class:`ReaderLimits`).
"""

from reco_monitor.logs.reader import (
    STATUS_NO_CALIBRATION,
    STATUS_NO_TRANSFORM,
    STATUS_NO_TRANSFORM_CHAIN,
    STATUS_IMAGE_TOO_LARGE,
    STATUS_OK,
    CameraInfo,
    ChannelInfo,
    GroundTruth,
    LogError,
    LogFrame,
    LogReader,
    ReaderLimits,
)
from reco_monitor.logs.sources import open_log
from reco_monitor.logs.types import STATUS_BAD_DISTORTION, STATUS_UNKNOWN_DISTORTION_MODEL
from reco_monitor.logs.writer import COMPRESSIONS, ENCODINGS, LogWriter

__all__ = [
    "open_log",
    "LogReader",
    "LogFrame",
    "CameraInfo",
    "ChannelInfo",
    "GroundTruth",
    "LogError",
    "LogWriter",
    "ENCODINGS",
    "COMPRESSIONS",
    "STATUS_OK",
    "STATUS_NO_CALIBRATION",
    "STATUS_NO_TRANSFORM",
    "STATUS_NO_TRANSFORM_CHAIN",
    "STATUS_IMAGE_TOO_LARGE",
    "STATUS_UNKNOWN_DISTORTION_MODEL",
    "STATUS_BAD_DISTORTION",
    "ReaderLimits",
]

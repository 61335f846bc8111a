"""Where a log comes from: one MCAP file, or a ROS 2 bag folder of them (the entry point of the reader)."""

from __future__ import annotations

import os
from pathlib import Path

from reco_monitor.logs.bags import BagLog, is_bag_folder
from reco_monitor.logs.reader import LogReader
from reco_monitor.logs.types import DEFAULT_LIMITS, LogError, ReaderLimits

__all__ = ["open_log"]


def open_log(path: str | os.PathLike, camera: str | None = None, topic: str | None = None,
             start_s: float | None = None, end_s: float | None = None,
             limits: ReaderLimits = DEFAULT_LIMITS, ego_frame: str | None = None) -> LogReader:
    """Open an MCAP log of roadside cameras.

    Args:
        path: the ``.mcap`` file, or a ROS 2 bag folder (``metadata.yaml`` and its MCAP files, read as one
            log: :class:`reco_monitor.logs.bags.BagLog`).
        camera: only this camera (its name / frame id).  topic: only the camera of this image topic.
        start_s, end_s: time window in seconds from the log start (``[start_s, end_s)``); only the chunks it
            needs are read (plus the latest calibration and transform before it).
        limits: bounds on image sizes, chunk sizes and transforms per message (:class:`~reco_monitor.logs.types.ReaderLimits`).
        ego_frame: the frame extrinsics are composed from (see :mod:`reco_monitor.logs.transforms`); None:
            ``ego``, else the first of ``base_link``, ``map``, ``world`` above the camera.

    Returns:
        a :class:`~reco_monitor.logs.reader.LogReader` (or a bag folder's :class:`~reco_monitor.logs.bags.BagLog`,
        which has the same surface); nothing is held open between calls.

    Raises:
        LogError: not an MCAP log, empty, no image channel, a camera without calibration or extrinsic,
            an unknown camera/topic, or an empty window.
    """
    path = Path(path)
    if path.is_dir():
        if is_bag_folder(path):
            return BagLog(path, camera, topic, start_s, end_s, limits, ego_frame)  # type: ignore[return-value]
        raise LogError(f"{path}: is a folder without a metadata.yaml, not a ROS 2 bag; give the .mcap files in it")
    return LogReader(path, camera, topic, start_s, end_s, limits, ego_frame)
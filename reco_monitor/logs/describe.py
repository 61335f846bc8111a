"""The text ``reco-monitor info`` prints about a log: cameras, topics, calibration, extrinsics, ground truth,
metadata and warnings. Pure formatting of what a :class:`~reco_monitor.logs.reader.LogReader` found.
"""

from __future__ import annotations

import math
from datetime import datetime, timezone
from typing import TYPE_CHECKING

import torch

from reco.geometry import camera_height_and_depression

if TYPE_CHECKING:
    from reco_monitor.logs.reader import LogReader

__all__ = ["describe_log"]


def describe_log(reader: "LogReader") -> str:
    """A human-readable summary of an opened log, several lines (no trailing newline)."""

    def stamp(t_ns: int) -> str:
        return datetime.fromtimestamp(t_ns / 1e9, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"

    def count(n: int | None) -> str:
        return "?" if n is None else str(n)

    lines = [f"{reader.path}: {reader.file_size / 1e6:.2f} MB, {reader.duration_s:.1f} s "
             f"({stamp(reader.start_ns)} .. {stamp(reader.end_ns)})"]
    bag = getattr(reader, "bag", None)
    if bag is not None:  # a ROS 2 bag folder (logs.bags.BagLog)
        names = ", ".join(p.name for p in reader.parts)
        missing = f"; missing or unreadable: {', '.join(p.name for p in reader.missing_files)}" \
            if reader.missing_files else ""
        lines.append(f"ROS 2 bag: metadata.yaml, {len(reader.parts)} of {len(bag.files)} files read ({names}){missing}")
    if reader.used_summary:
        lines.append("index: MCAP summary used (counts from its statistics)")
    else:
        lines.append("index: no usable summary: the whole file was scanned (counts are what could be read)")
    lines.append(f"cameras ({len(reader.all_cameras)}):")
    for cam in reader.all_cameras:
        size = f"{cam.image_size[0]}x{cam.image_size[1]}" if cam.image_size else "size unknown"
        rate = ""
        if cam.image_count and reader.duration_s > 0 and cam.image_count > 1:
            rate = f" ({(cam.image_count - 1) / reader.duration_s:.1f} fps)"
        lines.append(f"  {cam.name}: {size} {cam.image_format}, {count(cam.image_count)} images{rate}, "
                     f"{cam.encoding} on {cam.image_topic} ({cam.image_schema})"
                     + (f": {cam.image_note}" if cam.image_note else ""))
        if cam.K is not None:
            K = cam.K
            csize = f"{cam.calibration_size[0]}x{cam.calibration_size[1]}" if cam.calibration_size else "?"
            lines.append(f"    calibration: {cam.calibration_topic} ({count(cam.calibration_count)} messages, first at "
                         f"{cam.first_calibration_s:.2f} s), {csize}, fx {K[0, 0]:.1f} fy {K[1, 1]:.1f} "
                         f"cx {K[0, 2]:.1f} cy {K[1, 2]:.1f} px")
            lines.append(f"    lens: {cam.distortion}")
        else:
            lines.append("    calibration: none")
        if cam.T_nominal is not None:
            height, depression = camera_height_and_depression(torch.from_numpy(cam.T_nominal))
            axis = cam.T_nominal[2, :3]  # optical axis in ego
            heading = math.degrees(math.atan2(axis[1], axis[0]))
            lines.append(f"    extrinsic: {cam.transform_source} ({count(cam.transform_count)} messages, first at "
                         f"{cam.first_transform_s:.2f} s), {' -> '.join(cam.transform_chain) or cam.parent_frame + ' -> ' + cam.frame_id}: height "
                         f"{float(height):.2f} m above ground, depression {math.degrees(float(depression)):.2f} deg, "
                         f"heading {heading:.2f} deg")
        elif cam.transform_problem is not None:
            lines.append(f"    extrinsic: none: {cam.transform_problem}")
        else:
            lines.append("    extrinsic: none")
        if cam.has_ground_truth:
            boxes = f", boxes on {cam.boxes_topic}" if cam.boxes_topic else ""
            lines.append(f"    ground truth: offsets on {cam.offset_topic}{boxes}")
        else:
            lines.append("    ground truth: none")
    lines.append(f"topics ({len(reader.channels)}):")
    width = max(len(c.topic) for c in reader.channels)
    swidth = max(len(c.schema) for c in reader.channels)
    for c in reader.channels:
        lines.append(f"  {c.topic:<{width}}  {c.schema:<{swidth}}  {c.message_encoding:<8}  "
                     f"{count(c.message_count):>6} messages")
    gt = [c.name for c in reader.all_cameras if c.has_ground_truth]
    lines.append(f"ground truth: {'yes (' + ', '.join(gt) + ')' if gt else 'no'}")
    if reader.metadata_names:
        names = []
        for name in reader.metadata_names:
            label = (reader.metadata(name) or {}).get("name")
            names.append(f"{name} ({label})" if label and name == "scenario" else name)
        lines.append(f"metadata: {', '.join(names)}")
    for warning in reader.warnings:
        lines.append(f"warning: {warning}")
    return "\n".join(lines)

"""The replay's output tables (pandas) built from its per-frame results, column block by column block.

A log of hours holds millions of detections, far too many for a dict each: both tables are built from the
result store's column blocks (a spilled store reads each block from its file).
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import pandas as pd

from reco.geometry import AXES, AXIS_UNITS
from reco_monitor.frame_results import joined

__all__ = ["DISPLAY_NAMES", "estimates_table", "detections_table"]

#: Offset component names as users read them (degrees / metres), in storage order.
DISPLAY_NAMES: tuple[str, ...] = tuple(f"{a}_{AXIS_UNITS[a]}" for a in AXES)

_BOX_COLUMNS = ("x_m", "y_m", "z_m", "w_m", "h_m", "l_m", "yaw_rad")


def estimates_table(blocks: Iterable, regions: int, classical: bool, has_ground_truth: bool) -> pd.DataFrame:
    """One row per camera frame: camera, frame, t_s, status, near_* / far_* offsets (``DISPLAY_NAMES``), the
    region boundaries (m), the detection count; with a ``classical`` estimator its status and RECO's own
    offsets (reco_near_* / reco_far_*); with ground truth the true offset (true_*). See the README."""
    blocks = list(blocks)

    def column(get) -> np.ndarray:
        return joined([get(b) for b in blocks], np.zeros(0))

    def offsets(prefix: str, field_name: str) -> dict:
        values = column(lambda b: b.matrix(field_name, 6)).reshape(-1, 6)
        return {f"{prefix}_{n}": values[:, i] for i, n in enumerate(DISPLAY_NAMES)}

    table = {name: column(lambda b, name=name: b.scalars[name]) for name in ("camera", "frame", "t_s", "status")}
    table["frame"] = table["frame"].astype(np.int64)
    table["t_s"] = table["t_s"].astype(np.float64)
    table.update(offsets("near", "near"))
    table.update(offsets("far", "far"))
    width = max(regions - 1, 0)
    bounds = column(lambda b: b.matrix("boundaries_m", max(width, 1))).reshape(-1, max(width, 1))
    if regions == 2:
        table["boundary_m"] = bounds[:, 0]
    else:
        table.update({f"boundary_{i + 1}_m": bounds[:, i] for i in range(width)})
    table["detections"] = column(lambda b: b.detection_counts()).astype(np.int64)
    if classical:
        table["estimator_status"] = column(lambda b: b.scalars["estimator_status"])
        table.update(offsets("reco_near", "model_near"))
        table.update(offsets("reco_far", "model_far"))
    if has_ground_truth:
        table.update(offsets("true", "truth"))
    return pd.DataFrame(table)


def detections_table(blocks: Iterable) -> pd.DataFrame:
    """Every detection: camera, frame, t_s, class, score and the box (ego frame, metres / radians)."""
    blocks = list(blocks)
    arrays = [b.detection_arrays() for b in blocks]  # (counts, boxes, scores, classes) per block

    def repeated(name: str, empty: np.ndarray) -> np.ndarray:
        return joined([np.repeat(b.scalars[name], a[0]) for b, a in zip(blocks, arrays)], empty)

    boxes = joined([a[1] for a in arrays], np.zeros((0, 7)))
    table = {
        "camera": repeated("camera", np.zeros(0, dtype=object)),
        "frame": repeated("frame", np.zeros(0, np.int64)).astype(np.int64),
        "t_s": repeated("t_s", np.zeros(0)).astype(np.float64),
        "class": joined([a[3] for a in arrays], np.zeros(0, dtype=object)),
        "score": joined([a[2] for a in arrays], np.zeros(0)),
    }
    table.update({name: boxes[:, i] for i, name in enumerate(_BOX_COLUMNS)})
    return pd.DataFrame(table)

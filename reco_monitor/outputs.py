"""Writing a monitoring run to its output folder, each file atomically (temporary name, then rename).

Files (see the README, "Outputs"): ``estimates.parquet``, ``detections.parquet``, ``tracks.parquet``,
``episodes.csv``, ``alerts.jsonl``, ``summary.json``, ``ground_truth_episodes.csv`` (logs with ground truth),
and per drifting camera ``corrected/<camera>.json`` (DAIR-V2X-I extrinsic form: ``rotation`` 3x3,
``translation`` 3x1, ego -> camera) and ``corrected/<camera>.mcap`` (one ``foxglove.FrameTransform``).
``summary.json`` is written last: a folder without it is not a finished run.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Callable

import numpy as np

from reco_monitor.monitor import MonitorResult, summary_dict

__all__ = ["write_outputs", "atomic_write", "RESULT_FILES", "SUMMARY_FILE", "has_results"]

SUMMARY_FILE = "summary.json"
RESULT_FILES = ("estimates.parquet", "detections.parquet", "tracks.parquet", "episodes.csv", "alerts.jsonl",
                "ground_truth_episodes.csv", SUMMARY_FILE)


def has_results(out_dir: Path) -> bool:
    """Whether ``out_dir`` already holds results of a run (any of its files)."""
    out_dir = Path(out_dir)
    return out_dir.is_dir() and any((out_dir / name).exists() for name in RESULT_FILES)


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _text(content: str) -> Callable[[Path], None]:
    return lambda p: p.write_text(content)


def _dair_extrinsic(T: np.ndarray) -> dict:
    return {"rotation": T[:3, :3].tolist(), "translation": T[:3, 3:4].tolist(),
            "frame": "ego (ground-aligned, see the README's conventions) -> camera (OpenCV)"}


def _write_corrected_mcap(path: Path, camera: str, K: np.ndarray, size: tuple[int, int], T: np.ndarray,
                          t_ns: int) -> None:
    from reco_monitor.logs.writer import LogWriter

    with LogWriter(path, "protobuf", "zstd", transforms="per_camera") as writer:
        writer.add_camera(camera, size[0], size[1], K, T)
        writer.write_calibration(t_ns, camera)
        writer.write_transform(t_ns, camera)


def write_outputs(result: MonitorResult, out_dir: Path) -> dict:
    """Write every result file of ``result`` into ``out_dir``; returns the summary dictionary."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = result.run
    atomic_write(out_dir / "estimates.parquet",
                 lambda p: run.estimates_frame(result.regions).to_parquet(p, index=False))
    atomic_write(out_dir / "detections.parquet", lambda p: run.detections_frame().to_parquet(p, index=False))
    atomic_write(out_dir / "tracks.parquet", lambda p: result.tracks_frame().to_parquet(p, index=False))
    atomic_write(out_dir / "episodes.csv", lambda p: result.episodes_frame().to_csv(p, index=False))
    alerts = result.alerts()
    atomic_write(out_dir / "alerts.jsonl", _text("".join(json.dumps(a) + "\n" for a in alerts)))
    if run.has_ground_truth:
        atomic_write(out_dir / "ground_truth_episodes.csv",
                     lambda p: result.truth_episodes.to_csv(p, index=False))
    summary = summary_dict(result)
    corrected = {}
    for camera in result.needs_recalibration():
        seg = result.current(camera)
        T = seg.corrected_extrinsic()
        json_path = out_dir / "corrected" / f"{camera}.json"
        atomic_write(json_path, _text(json.dumps(_dair_extrinsic(T), indent=2)))
        mcap_path = out_dir / "corrected" / f"{camera}.mcap"
        t_ns = int(round(run.duration_s * 1e9))
        atomic_write(mcap_path, lambda p, c=camera, s=seg, T=T: _write_corrected_mcap(p, c, s.K, s.image_size,
                                                                                          T, t_ns))
        corrected[camera] = {"json": str(json_path.relative_to(out_dir)), "mcap": str(mcap_path.relative_to(out_dir))}
    summary["corrected_calibrations"] = corrected
    summary["alerts"] = len(alerts)
    atomic_write(out_dir / SUMMARY_FILE, _text(json.dumps(summary, indent=2)))
    return summary


def replay_to_dir(log: Path, out_dir: Path, model, options, rerun_sink=None, recording_id: str | None = None,
                  on_progress: Callable[[int, int | None], None] | None = None) -> dict:
    """One log, start to finish: open it, monitor it (streaming to ``rerun_sink`` when given), write the results.

    Returns the summary dictionary (``summary.json``). Raises :class:`~reco_monitor.logs.LogError` for a log
    that cannot be read at all. This is what ``reco-monitor replay`` and ``reco-monitor fleet`` run per log.
    """
    from reco_monitor.logs import open_log
    from reco_monitor.monitor import monitor_log
    from reco_monitor.rerun_log import RerunLogger

    r = options.replay
    reader = open_log(log, r.camera, r.topic, r.start_s, r.end_s)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    logger = None
    if rerun_sink is not None:
        logger = RerunLogger(rerun_sink, recording_id=recording_id or Path(log).stem, outputs_dir=out_dir)
    try:
        result = monitor_log(reader, model, options, logger, on_progress)
    finally:
        if logger is not None:
            logger.close()
    if logger is not None:
        result.rerun_warnings = list(logger.warnings)
    return write_outputs(result, out_dir)

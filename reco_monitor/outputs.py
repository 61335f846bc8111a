"""Writing a monitoring run to its output folder, each file atomically (temporary name, then rename).

Files (see the README, "Outputs"): ``estimates.parquet``, ``detections.parquet``, ``tracks.parquet``,
``episodes.csv``, ``alerts.jsonl``, ``summary.json``, ``ground_truth_episodes.csv`` (logs with ground truth),
and per drifting camera ``corrected/<camera>.json`` (DAIR-V2X-I extrinsic form: ``rotation`` 3x3,
``translation`` 3x1, ego -> camera) and ``corrected/<camera>.mcap`` (one ``foxglove.FrameTransform``).
``<camera>`` is :func:`reco_monitor.names.safe_file_name` of the camera's name (``summary.json`` maps the
original names to the files). ``summary.json`` is written last: a folder without it is not a finished run.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from reco_monitor.frame_results import FrameResult, FrameResultStore
from reco_monitor.locks import FolderLockedError, check_unlocked, folder_lock
from reco_monitor.monitor import MonitorResult, summary_dict
from reco_monitor.names import safe_file_names, unique_file_name
from reco_monitor.replay_state import STATE_FILE, ReplayState, StateFormatError, load_replay_state, save_replay_state

__all__ = ["write_outputs", "atomic_write", "RESULT_FILES", "SUMMARY_FILE", "INCOMPLETE_FILE", "has_results",
           "is_incomplete", "replay_to_dir", "save_partial", "load_partial", "remove_partial", "OutputError",
           "PlannedRun", "plan_runs", "reference_from_summary", "OutputWriteError", "FolderLockedError"]

SUMMARY_FILE = "summary.json"
#: Present while a run is in progress or after it was interrupted: the folder's results are not finished.
INCOMPLETE_FILE = "INCOMPLETE.json"
#: The per-frame results of an unfinished run, one ``part-<first row>.parquet`` per save (only the rows since
#: the previous save: what a save holds in memory does not grow with the log).
PARTIAL_DIR = "partial_results"
PARTIAL_FILE = "partial_results.parquet"  # the single file of earlier versions, still read by --resume
#: While a replay runs, its rows are kept here (FrameResultStore blocks) rather than in memory; removed when
#: the run ends, however it ends (the partial results above are what --resume reads).
ROWS_DIR = "rows_in_progress"
_PARTIAL_EVERY = 500  # frames between saves of the partial results (a SIGKILL loses at most this many)
RESULT_FILES = ("estimates.parquet", "detections.parquet", "tracks.parquet", "episodes.csv", "alerts.jsonl",
                "ground_truth_episodes.csv", SUMMARY_FILE)


class OutputError(ValueError):
    """An output folder that cannot be used as asked; the message names it and says what to do."""


class OutputWriteError(OSError):
    """A result file that could not be written (a full disk, no permission): ``filename`` is the file the
    run meant to write (not its temporary name), and the message is one line naming it."""

    def __str__(self) -> str:
        hint = "; the disk is full" if self.errno == errno.ENOSPC else ""
        return f"{self.filename}: cannot write: {self.strerror}{hint}"


@dataclass(frozen=True)
class PlannedRun:
    """One log of a replay command and its output folder; ``state``: ``new``, ``resume`` or ``finished``."""

    log: Path
    out_dir: Path
    state: str


def plan_runs(logs: Sequence[Path], out: Path | None, resume: bool = False, overwrite: bool = False) -> list[PlannedRun]:
    """The output folder of each log and what to do with it, checked before anything runs.

    One log: ``out`` itself; several: ``out/<log name>`` (names made unique); no ``out``: ``./<log
    name>.monitor``. A folder that holds results is refused unless ``overwrite``, or ``resume`` and it holds an
    interrupted run (a finished one is then skipped). Raises :class:`OutputError`.
    """
    if resume and overwrite:
        raise OutputError("give --resume or --overwrite, not both")
    logs = [Path(p) for p in logs]
    several = len(logs) > 1
    # logs of one name from different folders must not share (and overwrite) one output folder
    taken: set[str] = set()
    plans = []
    for log in logs:
        name = unique_file_name(log.stem, taken)
        if out is None:
            out_dir = Path(f"{name}.monitor")
        else:
            out_dir = Path(out) / name if several else Path(out)
        if out_dir.exists() and not out_dir.is_dir():
            raise OutputError(f"{out_dir}: exists and is not a folder")
        try:
            check_unlocked(out_dir)  # a replay still writing there: refused before anything else is said
        except FolderLockedError as exc:
            raise OutputError(str(exc)) from None
        state = "new"
        if has_results(out_dir):
            if resume and not is_incomplete(out_dir):
                state = "finished"
            elif resume:
                state = "resume"
            elif not overwrite:
                hint = "--resume to continue it" if is_incomplete(out_dir) else "--overwrite or another --out"
                what = "an interrupted run" if is_incomplete(out_dir) else "results"
                raise OutputError(f"{out_dir}: already holds {what}; use {hint}")
        plans.append(PlannedRun(log, out_dir, state))
    return plans


def reference_from_summary(path: Path) -> dict[str, dict]:
    """Camera -> reference level (display units) from an earlier run's ``summary.json``.

    A RECO-only run's levels are the model's, measured from the calibration; a fused or homography run's
    own levels are relative to its first frame, so its ``model_reference`` is taken instead. Raises
    :class:`OutputError` for a file that is not such a summary.
    """
    try:
        earlier = json.loads(Path(path).read_text())
        key = "reference" if earlier.get("estimator", "reco") == "reco" else "model_reference"
        return {name: cam[key] for name, cam in earlier["cameras"].items() if cam.get(key)}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise OutputError(f"{path}: not a reco-monitor summary.json ({exc})") from None


def has_results(out_dir: Path) -> bool:
    """Whether ``out_dir`` already holds results of a run, finished or not."""
    out_dir = Path(out_dir)
    return out_dir.is_dir() and any((out_dir / name).exists() for name in (*RESULT_FILES, INCOMPLETE_FILE))


def is_incomplete(out_dir: Path) -> bool:
    """Whether ``out_dir`` holds an interrupted (or still running) run."""
    return (Path(out_dir) / INCOMPLETE_FILE).exists()


def save_partial(out_dir: Path, rows: list, start: int = 0) -> int:
    """Save ``rows[start:]`` (the results since the previous save) as one part of the partial results, so that
    ``--resume`` can skip them; returns the number of rows saved in all (the next ``start``)."""
    import pandas as pd

    def opt(values):
        return None if values is None else np.asarray(values, dtype=np.float64).tolist()

    new_rows = list(rows[start:])
    if not new_rows:
        return start
    records = []
    for r in new_rows:
        det = r.detections
        records.append({
            "camera": r.camera, "frame": r.frame, "t_s": r.t_s, "status": r.status,
            "near": opt(r.near), "far": opt(r.far), "boundaries_m": opt(r.boundaries_m), "truth": opt(r.truth),
            "det_boxes": None if det is None else np.asarray(det["boxes_3d"], np.float64).reshape(-1).tolist(),
            "det_scores": None if det is None else np.asarray(det["scores"], np.float64).tolist(),
            "det_classes": None if det is None else [str(c) for c in det["classes"]],
            "det_dtype": None if det is None else str(np.asarray(det["boxes_3d"]).dtype),
            "estimator_status": r.estimator_status, "model_near": opt(r.model_near), "model_far": opt(r.model_far),
        })
    frame = pd.DataFrame.from_records(records, columns=["camera", "frame", "t_s", "status", "near", "far",
                                                        "boundaries_m", "truth", "det_boxes", "det_scores",
                                                        "det_classes", "det_dtype", "estimator_status",
                                                        "model_near", "model_far"])
    # A resumed run emits the same rows in the same order, so its parts replace the interrupted run's.
    atomic_write(Path(out_dir) / PARTIAL_DIR / f"part-{start:09d}.parquet", lambda p: frame.to_parquet(p, index=False))
    return start + len(new_rows)


def _saved_state(out_dir: Path) -> ReplayState | None:
    """The replay state an interrupted run saved in ``out_dir`` (None without one, or when it cannot be read:
    the resumed run then steps the estimators through the saved frames again, which gives the same outputs)."""
    try:
        return load_replay_state(Path(out_dir) / PARTIAL_DIR / STATE_FILE)
    except StateFormatError:
        return None


def remove_partial(out_dir: Path) -> None:
    """Delete the partial results of ``out_dir`` (both layouts)."""
    import shutil

    shutil.rmtree(Path(out_dir) / PARTIAL_DIR, ignore_errors=True)
    (Path(out_dir) / PARTIAL_FILE).unlink(missing_ok=True)


def load_partial(out_dir: Path) -> dict:
    """(camera, frame index) -> FrameResult of an interrupted run's saved partial results (empty if none)."""
    import pandas as pd

    out_dir = Path(out_dir)
    paths = [out_dir / PARTIAL_FILE] if (out_dir / PARTIAL_FILE).exists() else []
    paths += sorted((out_dir / PARTIAL_DIR).glob("part-*.parquet")) if (out_dir / PARTIAL_DIR).is_dir() else []
    out = {}

    def arr(values):
        return None if values is None else np.asarray(values, dtype=np.float64)

    records = (rec for path in paths for rec in pd.read_parquet(path).to_dict("records"))
    for rec in records:  # parts may overlap after several interruptions: the same frame, the same result
        det = None
        if rec["det_scores"] is not None:
            dtype = np.dtype(rec["det_dtype"])
            det = {"boxes_3d": np.asarray(rec["det_boxes"], np.float64).astype(dtype).reshape(-1, 7),
                   "scores": np.asarray(rec["det_scores"], np.float64).astype(dtype),
                   "classes": np.array(list(rec["det_classes"]), dtype=object)}
        # parts of earlier versions lack the image estimators' columns (a resumed run then recomputes them)
        result = FrameResult(rec["camera"], int(rec["frame"]), float(rec["t_s"]), rec["status"], arr(rec["near"]),
                             arr(rec["far"]), arr(rec["boundaries_m"]), det, arr(rec["truth"]),
                             rec.get("estimator_status"), arr(rec.get("model_near")), arr(rec.get("model_far")))
        out[(result.camera, result.frame)] = result
    return out


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it over ``path``.

    However the write fails, the temporary file is removed and ``path`` keeps what it held before (or stays
    absent). An ``OSError`` (ENOSPC: the disk is full) comes out as :class:`OutputWriteError` naming ``path``.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise OutputWriteError(exc.errno, exc.strerror or str(exc), str(path)) from exc
    os.close(fd)
    try:
        write(Path(tmp))
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError) and not isinstance(exc, OutputWriteError):
            raise OutputWriteError(exc.errno, exc.strerror or str(exc), str(path)) from exc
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


def write_outputs(result: MonitorResult, out_dir: Path, streams=None) -> dict:
    """Write every result file of ``result`` into ``out_dir``; returns the summary dictionary. ``streams``
    (:class:`reco_monitor.streaming.OutputStreams`): the estimates, detections and tracks written while the
    run went, finished and renamed into place here, instead of built whole."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = result.run
    if streams is not None:
        streams.commit(result, run.rows.tail_block() if isinstance(run.rows, FrameResultStore) else None)
    else:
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
    recalibrate = result.needs_recalibration()
    file_names = safe_file_names(recalibrate)  # camera names come from the log: never a path as they are
    for camera in recalibrate:
        seg = result.current(camera)
        T = result.corrected_extrinsic(camera)
        json_path = out_dir / "corrected" / f"{file_names[camera]}.json"
        atomic_write(json_path, _text(json.dumps(_dair_extrinsic(T), indent=2)))
        mcap_path = out_dir / "corrected" / f"{file_names[camera]}.mcap"
        t_ns = int(round(run.duration_s * 1e9))
        atomic_write(mcap_path, lambda p, c=camera, s=seg, T=T: _write_corrected_mcap(p, c, s.K, s.image_size,
                                                                                          T, t_ns))
        corrected[camera] = {"json": str(json_path.relative_to(out_dir)), "mcap": str(mcap_path.relative_to(out_dir))}
    summary["corrected_calibrations"] = corrected
    summary["alerts"] = len(alerts)
    atomic_write(out_dir / SUMMARY_FILE, _text(json.dumps(summary, indent=2)))
    return summary


def replay_to_dir(log: Path, out_dir: Path, model, options, rerun_sink=None, recording_id: str | None = None,
                  on_progress: Callable[[int, int | None], None] | None = None, resume: bool = False) -> dict:
    """One log, start to finish: open it, monitor it (streaming to ``rerun_sink`` when given), write the results.

    While it runs, and after an interruption (KeyboardInterrupt, or SIGTERM turned into one by the CLI), the
    folder holds ``INCOMPLETE.json`` (what was processed) and the per-frame results so far; ``resume=True``
    continues from them without recomputing those frames, and gives the same outputs as an uninterrupted run.
    Returns the summary dictionary (``summary.json``). Raises :class:`~reco_monitor.logs.LogError` for a log
    that cannot be read at all, :class:`FolderLockedError` when another replay is writing into ``out_dir``
    (the lock is held until the run ends, however it ends), :class:`OutputWriteError` for a file that cannot
    be written (a full disk: the folder stays marked incomplete, the files written before keep their content).
    This is what ``reco-monitor replay`` and ``reco-monitor fleet`` run per log.
    """
    from reco_monitor.logs import open_log

    r = options.replay
    reader = open_log(log, r.camera, r.topic, r.start_s, r.end_s, ego_frame=options.ego_frame)
    out_dir = Path(out_dir)
    with folder_lock(out_dir):  # one writer per folder: a second replay into it refuses (FolderLockedError)
        return _replay_locked(reader, log, out_dir, model, options, rerun_sink, recording_id, on_progress, resume)


def _replay_locked(reader, log: Path, out_dir: Path, model, options, rerun_sink, recording_id, on_progress,
                   resume: bool) -> dict:
    """:func:`replay_to_dir` once the reader is open and the folder's lock is held."""
    import datetime

    from reco_monitor.monitor import monitor_log
    from reco_monitor.rerun_log import RerunLogger

    precomputed = load_partial(out_dir) if resume else {}
    state = _saved_state(out_dir) if resume else None
    if not resume:
        remove_partial(out_dir)
    state = state or ReplayState()
    marker = {"log": str(log), "started_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(),
              "frames_done": len(precomputed), "interrupted": False,
              "note": "this folder's results are not finished; run the same replay with --resume to continue"}
    atomic_write(out_dir / INCOMPLETE_FILE, _text(json.dumps(marker, indent=2)))
    for stale in (SUMMARY_FILE,):  # a finished-looking file must not survive beside an unfinished run
        (out_dir / stale).unlink(missing_ok=True)
    rows_dir = out_dir / ROWS_DIR
    shutil.rmtree(rows_dir, ignore_errors=True)  # a killed run's
    for stale in out_dir.rglob(".*.tmp"):  # a killed run's temporary files (this run holds the folder's lock)
        stale.unlink(missing_ok=True)
    rows_dir.mkdir()
    from reco_monitor.streaming import OutputStreams

    logger = None
    if rerun_sink is not None:
        logger = RerunLogger(rerun_sink, recording_id=recording_id or Path(log).stem, outputs_dir=out_dir)
    try:  # estimates, detections and tracks are written as they are made, under temporary names (streaming)
        streams = OutputStreams(out_dir, int(model.cfg.regions), options.replay.estimator != "reco",
                                reader.has_ground_truth)
    except BaseException:
        if logger is not None:
            logger.close()
        shutil.rmtree(rows_dir, ignore_errors=True)
        raise
    rows = FrameResultStore(spill_dir=rows_dir, on_block=streams.add_block)
    saved = [0]

    def progress(done: int, total: int | None) -> None:
        if done - saved[0] >= _PARTIAL_EVERY:
            saved[0] = save_partial(out_dir, rows, saved[0])
            # between two batches: the state holds exactly the rows saved (the parts first: a state never
            # covers a frame whose row is not saved)
            atomic_write(out_dir / PARTIAL_DIR / STATE_FILE, lambda path: save_replay_state(path, state))
        if on_progress is not None:
            on_progress(done, total)

    try:
        try:
            result = monitor_log(reader, model, options, logger, progress, precomputed, rows, track_spool_dir=rows_dir,
                                 state=state)
        except BaseException:
            save_partial(out_dir, rows, saved[0])
            marker.update(frames_done=len(rows), interrupted=True)
            atomic_write(out_dir / INCOMPLETE_FILE, _text(json.dumps(marker, indent=2)))
            raise
        finally:
            if logger is not None:
                logger.close()
        if logger is not None:
            result.rerun_warnings = list(logger.warnings)
        summary = write_outputs(result, out_dir, streams)
    finally:
        streams.abort()  # the temporary files of a run that did not finish (after a commit: nothing left)
        shutil.rmtree(rows_dir, ignore_errors=True)
    (out_dir / INCOMPLETE_FILE).unlink(missing_ok=True)
    remove_partial(out_dir)
    return summary

"""Replay many logs at once: one job per log (or per log and camera), run on a local process pool or on Ray.

Every job runs :func:`run_job`, which is :func:`~reco_monitor.outputs.replay_to_dir` for one log (one camera
of it with ``per_camera``) plus the rows it contributes to the fleet table, with errors caught: a log that
cannot be read becomes a row whose ``status`` is "error", never a failed fleet. Each worker loads the model
once and keeps it for all the jobs it is given.

Engines:

* ``local``: a :class:`concurrent.futures.ProcessPoolExecutor` ("spawn" start method, safe with torch) whose
  initializer loads the model once per worker process, torch set to ``threads`` threads (default 1).
* ``ray``: one Ray actor per worker, each loading the model in its constructor, fed jobs as it becomes free.
  Without ``address`` a local Ray with ``workers * threads`` CPUs is started (and shut down afterwards);
  with ``address`` it connects to an existing cluster: ``ray://head:10001`` (Ray Client, which needs
  ``pip install "ray[client]"``) or ``auto`` (the cluster this machine is a node of). A Ray the caller
  already initialised is used as it is and left running. On a cluster, every node needs this package
  installed, and the checkpoint, the logs and ``out_dir`` at the same paths (a shared file system): the
  jobs read and write them where they run.

Layout of ``out_dir``: per camera ``<log>/<camera>/`` (the replay outputs and ``recording.rrd``), per log
``<log>/``; ``<log>`` is the log's file name without ``.mcap`` (``-2``, ``-3``... appended when two inputs
share a name). Every recording of one log has application id ``reco-monitor`` and the log's name as
recording id, so ``rerun out/<log>/*/recording.rrd`` opens a log's cameras as one recording, like a
single-log replay's. ``fleet_summary.parquet`` and ``fleet_summary.csv`` hold the fleet table (see
:data:`TABLE_COLUMNS`), written atomically once every job has finished.

Results are the single-log replay's exactly: a worker runs the same code on the same frames in the same
batches (bit-identical floats when the in-process replay uses as many torch threads as the workers); a log
measured against a baseline equals ``replay --baseline`` of it.

History across logs (:func:`plan_history`): per camera the logs run in log start order against a baseline,
``--baseline`` or, by default, the camera's earliest log (taken in a first phase, see :func:`plan_history`);
every job appends its rows to the registry (:mod:`reco_monitor.registry`, default ``out_dir/registry.sqlite``)
in its worker, and ``history.csv`` / ``history.parquet`` are exported from it at the end.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import multiprocessing
import os
import signal
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

import pandas as pd

from reco_monitor.monitor import MonitorOptions
from reco_monitor.names import unique_file_name
from reco_monitor.rerun_log import RECORDING_FILE
from reco_monitor.locks import FolderLockedError, folder_lock
from reco_monitor.outputs import atomic_write, has_results
from reco_monitor.replay import DISPLAY_NAMES

__all__ = ["FleetError", "FleetConfig", "FleetJob", "JobResult", "FAULT_KILL_WORKER_ENV",
           "ENGINES", "TABLE_COLUMNS", "SUMMARY_PARQUET", "SUMMARY_CSV", "HISTORY_CSV", "HISTORY_PARQUET",
           "REGISTRY_FILE", "plan_history",
           "RECORDING_FILE", "expand_inputs", "plan_jobs", "run_job", "run_fleet", "fleet_table"]

ENGINES: tuple[str, ...] = ("local", "ray")
SUMMARY_PARQUET = "fleet_summary.parquet"
SUMMARY_CSV = "fleet_summary.csv"
HISTORY_CSV = "history.csv"
HISTORY_PARQUET = "history.parquet"
REGISTRY_FILE = "registry.sqlite"  # the fleet's registry when none is given
RAY_INSTALL_HINT = 'the ray engine needs Ray, which is not installed: pip install -e ".[fleet]"'
#: Fault injection for the tests (never set in normal use): the path of a marker file. The first job of a
#: local-pool worker to report progress while the marker does not exist creates it and SIGKILLs its own
#: worker process, mid-log, as an out-of-memory kill would.
FAULT_KILL_WORKER_ENV = "RECO_MONITOR_FAULT_KILL_WORKER"


@dataclass(frozen=True)
class FleetConfig:
    """How the fleet copes with lost workers."""

    #: Times a job is run again when its worker process died under it (a SIGKILL, the OOM killer). Local
    #: engine: in a fresh process pool (``BrokenProcessPool``); a dead worker breaks the whole pool, so the
    #: jobs running or waiting beside it are run again too. Ray: on a fresh actor that replaces the dead one
    #: (``RayActorError``), the other actors' jobs going on. Either way the retry resumes the run its folder
    #: holds (``FleetJob.resume``: from the partial results and the replay state saved every 500 frames),
    #: and its outputs equal an uninterrupted run's. A job that kills its worker every time fails after the
    #: retries (local: with the jobs of the last pool it broke).
    worker_retries: int = 1

#: Columns of the fleet table, in order. One row per camera of each log (one row per failed job);
#: ``persistent_<axis>`` is the persistent offset (degrees / metres) the drift tracker settled on.
TABLE_COLUMNS: tuple[str, ...] = (
    "camera", "log", "status", "verdict", "frames_total", "frames_processed", "frames_skipped",
    *(f"persistent_{n}" for n in DISPLAY_NAMES), "alerts", "onset_s", "error", "warnings", "seconds",
    "log_path", "out_dir", "rrd", "corrected_json",
)
_INT_COLUMNS = ("frames_total", "frames_processed", "frames_skipped", "alerts")
_FLOAT_COLUMNS = (*(f"persistent_{n}" for n in DISPLAY_NAMES), "onset_s", "seconds")


class FleetError(Exception):
    """A fleet that cannot run at all: no inputs, results in the way, no Ray, a model that cannot load."""


@dataclass(frozen=True)
class FleetJob:
    """One replay: a log, or one camera of it (``camera``), into ``out_dir``.

    ``error`` is set when planning already failed (a log whose cameras cannot be listed): such a job is
    reported, not run.
    """

    log: Path
    name: str  # the log's name in the fleet (its output folder under the fleet's out_dir)
    camera: str | None
    out_dir: Path
    recording_id: str
    error: str | None = None
    baseline: Path | None = None  # a baseline folder to measure against (reco_monitor.baseline)
    make_baseline: Path | None = None  # take the camera's baseline from this log into this folder first
    epoch: int | None = None  # the planned baseline epoch of make_baseline (a registry's epoch wins)
    registry: Path | None = None  # append the job's rows to this registry (reco_monitor.registry)
    start_ns: int | None = None  # the log's first message time (for ordering)
    #: a retry after its worker died: continue the run its folder holds from the partial results and the
    #: replay state saved every few hundred frames (the outputs equal an uninterrupted run's)
    resume: bool = False

    @property
    def label(self) -> str:
        return self.name if self.camera is None else f"{self.name}/{self.camera}"


@dataclass
class JobResult:
    """What a job gives back: its table rows (one per camera; one error row when it failed)."""

    job: FleetJob
    rows: list[dict] = field(default_factory=list)
    error: str | None = None
    seconds: float = 0.0
    fatal: bool = False  # the worker could not load the model: the whole fleet stops

    @property
    def status(self) -> str:
        return "ok" if self.error is None else "error"


# ----------------------------------------------------------------------------- planning


def expand_inputs(inputs: Iterable[str | Path]) -> list[Path]:
    """Logs and folders -> the logs: a ROS 2 bag folder (``metadata.yaml``) is one log; another folder gives its
    ``*.mcap`` files and the bag folders in it (not recursive), sorted by name.

    Order is kept otherwise, and a log given twice (itself and through its folder) counts once.
    Raises :class:`FleetError` for a path that does not exist, a folder without logs, or no inputs at all.
    """
    from reco_monitor.logs.bags import is_bag_folder

    logs: list[Path] = []
    seen: set[Path] = set()
    for item in inputs:
        path = Path(item)
        if is_bag_folder(path):
            found = [path]
        elif path.is_dir():
            found = sorted((p for p in path.iterdir() if (p.is_file() and p.suffix == ".mcap") or is_bag_folder(p)),
                           key=lambda p: p.name)
            if not found:
                raise FleetError(f"{path}: no .mcap files or ROS 2 bag folders in this folder")
        elif path.exists():
            found = [path]
        else:
            raise FleetError(f"{path}: no such file or folder")
        for p in found:
            key = p.resolve()
            if key not in seen:
                seen.add(key)
                logs.append(p)
    if not logs:
        raise FleetError("no logs given")
    return logs


def plan_jobs(logs: Sequence[str | Path], out_dir: Path, per_camera: bool = True) -> list[FleetJob]:
    """The jobs for ``logs`` (already expanded, see :func:`expand_inputs`), in log then camera order.

    ``per_camera`` opens each log to list its cameras (cheap: the MCAP summary); a log that cannot be opened
    gets one job carrying the error. Per log, nothing is opened here.
    """
    from reco_monitor.logs import LogError, open_log

    out_dir = Path(out_dir)
    jobs: list[FleetJob] = []
    names: set[str] = set()
    for log in map(Path, logs):
        name = unique_file_name(log.stem, names)
        log_dir = out_dir / name
        if not per_camera:
            jobs.append(FleetJob(log, name, None, log_dir, name))
            continue
        try:
            cameras = [c.name for c in open_log(log).cameras]
        except LogError as exc:
            jobs.append(FleetJob(log, name, None, log_dir, name, error=str(exc)))
            continue
        folders: set[str] = set()
        for camera in cameras:
            jobs.append(FleetJob(log, name, camera, log_dir / unique_file_name(camera, folders), name))
    return jobs


# ----------------------------------------------------------------------------- one job


def _job_options(options: MonitorOptions, job: FleetJob) -> MonitorOptions:
    if job.camera is None:
        return options
    return dataclasses.replace(options, replay=dataclasses.replace(options.replay, camera=job.camera, topic=None))


def _error_text(exc: BaseException) -> str:
    from reco_monitor.logs import LogError

    text = str(exc).strip().splitlines()
    text = text[0] if text else ""
    return text if isinstance(exc, LogError) and text else f"{type(exc).__name__}: {text}".rstrip(": ")


def _error_row(job: FleetJob, error: str, seconds: float = float("nan")) -> dict:
    return {"camera": job.camera, "log": job.name, "status": "error", "error": error, "seconds": seconds,
            "log_path": str(job.log), "out_dir": str(job.out_dir)}


def _rows(job: FleetJob, summary: dict, seconds: float, rrd: Path | None) -> list[dict]:
    alerts: dict[str, int] = {}
    alerts_file = job.out_dir / "alerts.jsonl"
    if alerts_file.exists():
        for line in alerts_file.read_text().splitlines():
            if line.strip():
                camera = json.loads(line).get("camera")
                alerts[camera] = alerts.get(camera, 0) + 1
    corrected = summary.get("corrected_calibrations", {})
    warnings = "; ".join(summary.get("warnings", [])) or None
    rows = []
    for camera, cam in summary["cameras"].items():
        level = cam.get("persistent_offset", {})
        row = {"camera": camera, "log": job.name, "status": "ok", "verdict": cam["verdict"],
               "frames_total": cam["frames_total"], "frames_processed": cam["frames_processed"],
               "frames_skipped": cam["frames_skipped"],
               **{f"persistent_{n}": level.get(n, float("nan")) for n in DISPLAY_NAMES},
               "alerts": alerts.get(camera, 0), "onset_s": cam.get("onset_s"), "error": None,
               "warnings": warnings, "seconds": seconds, "log_path": str(job.log), "out_dir": str(job.out_dir),
               "rrd": None if rrd is None else str(rrd),
               "corrected_json": str(job.out_dir / corrected[camera]["json"]) if camera in corrected else None}
        rows.append(row)
    return rows


def run_job(model, job: FleetJob, options: MonitorOptions, rerun: bool = True,
            on_progress: Callable[[int, int | None], None] | None = None) -> JobResult:
    """Replay one job with a loaded ``model``; every error becomes the result's ``error`` (never raised).

    Both engines run this in their workers; it is also the way to run one job in-process. ``on_progress``:
    as :func:`~reco_monitor.outputs.replay_to_dir`'s.
    """
    from reco_monitor.outputs import replay_to_dir
    from reco_monitor.rerun_log import RerunSink

    start = time.perf_counter()
    if job.error is not None:
        return JobResult(job, [_error_row(job, job.error, 0.0)], job.error, 0.0)
    rrd = job.out_dir / RECORDING_FILE if rerun else None
    try:
        from reco_monitor.baseline import BASELINE_FILE, Baseline, BaselineError, load_baseline

        job_options = _job_options(options, job)
        epoch, note = None, None
        if job.make_baseline is not None:  # the baseline's own log: replayed as a single replay is
            try:
                epoch = _make_baseline(model, job, job_options)
            except BaselineError as exc:
                note = f"no baseline could be taken: {exc}"
        elif job.baseline is not None:  # a baseline that could not be taken: every camera falls back, saying so
            found = (job.baseline / BASELINE_FILE).exists()
            job_options = dataclasses.replace(job_options, baseline=load_baseline(job.baseline) if found else Baseline())
        sink = RerunSink("rrd", path=rrd) if rrd is not None else None
        summary = replay_to_dir(job.log, job.out_dir, model, job_options, sink, job.recording_id, on_progress,
                                resume=job.resume)
        if job.registry is not None:
            from reco_monitor.registry import record_summary

            record_summary(job.registry, summary, job.name, str(job.log), str(job.out_dir), baseline_log_epoch=epoch,
                           note=note)
        seconds = time.perf_counter() - start
        return JobResult(job, _rows(job, summary, seconds, rrd), None, seconds)
    except Exception as exc:  # one bad log must not stop the fleet
        seconds = time.perf_counter() - start
        error = _error_text(exc)
        return JobResult(job, [_error_row(job, error, seconds)], error, seconds)


def _make_baseline(model, job: FleetJob, options: MonitorOptions) -> int:
    """Take ``job.camera``'s baseline from ``job.log`` into ``job.make_baseline``; returns its epoch: the
    registry's when there is one (a calibration it knows keeps its epoch), else the planned one."""
    from reco_monitor.baseline import BaselineError, save_baseline
    from reco_monitor.baseline_create import create_baseline

    baseline, _ = create_baseline([job.log], model, options)
    cb = baseline.cameras.get(job.camera)
    if cb is None:
        raise BaselineError(f"{job.log}: no baseline could be taken for camera {job.camera!r} (no frame with "
                            "static texture the homography could measure)")
    cb.epoch = job.epoch or 1
    if job.registry is not None:
        from reco_monitor.registry import record_baseline

        cb.epoch = record_baseline(job.registry, cb.camera, cb.fingerprint, str(job.log), cb.source_start_utc,
                                   cb.source_end_utc, str(job.make_baseline))
    save_baseline(baseline, job.make_baseline)
    return cb.epoch


def plan_history(jobs: Sequence[FleetJob], out_dir: Path, baseline: Path | None = None,
                 registry: Path | None = None) -> list[list[FleetJob]]:
    """The jobs as phases for a history across logs: with ``baseline`` one phase, every job measured against
    it; without, per camera (frame id) in log start order, the camera's earliest log - and the first log after
    each change of its calibration fingerprint (a recalibration: a new baseline epoch) - takes the baseline
    (phase 1, into ``out_dir/baselines/<camera>-e<epoch>``) and is replayed as a single replay is (against its
    own first window: its registry row has ``reference_source`` "baseline-log"), and the camera's other
    logs are measured against the latest baseline before them (phase 2). Jobs of a whole log (no camera) or
    that failed to plan are phase 1, as they are. Every job appends to ``registry``."""
    from reco_monitor.logs import open_log
    from reco_monitor.baseline import calibration_fingerprint

    with_registry = [dataclasses.replace(j, registry=registry) for j in jobs]
    if baseline is not None:
        return [[dataclasses.replace(j, baseline=baseline) for j in with_registry]]
    info: dict[Path, tuple[int, dict[str, str | None]]] = {}
    for j in with_registry:
        if j.error is None and j.camera is not None and j.log not in info:
            reader = open_log(j.log)
            fps = {c.name: (calibration_fingerprint(c.K, c.T_nominal, c.calibration_size)
                            if c.K is not None and c.T_nominal is not None and c.calibration_size else None)
                   for c in reader.cameras}
            info[j.log] = (reader.start_ns, fps)
    first, rest = [], []
    by_camera: dict[str, list[FleetJob]] = {}
    for j in with_registry:
        if j.log in info and j.camera is not None:
            by_camera.setdefault(j.camera, []).append(dataclasses.replace(j, start_ns=info[j.log][0]))
        else:
            first.append(j)
    folders: set[str] = set()
    for camera, cjobs in by_camera.items():
        cjobs.sort(key=lambda j: (j.start_ns, j.name))
        current, current_fp, epoch = None, None, 0
        safe = unique_file_name(camera, folders)
        for j in cjobs:
            fp = info[j.log][1].get(camera)
            if current is None or fp != current_fp:
                epoch += 1
                current = out_dir / "baselines" / f"{safe}-e{epoch}"
                current_fp = fp
                first.append(dataclasses.replace(j, make_baseline=current, epoch=epoch))
            else:
                rest.append(dataclasses.replace(j, baseline=current))
    return [phase for phase in (first, rest) if phase]


class _Worker:
    """A worker's model, loaded once; the local pool keeps one per process, Ray one per actor."""

    def __init__(self, checkpoint: Path | None, variant: str | None, threads: int, device: str = "cpu") -> None:
        self.model = None
        self.error: str | None = None
        try:
            import cv2
            import torch

            cv2.setNumThreads(threads)
            try:
                torch.set_num_interop_threads(threads)
            except RuntimeError:  # already set in this process
                pass
            from reco_monitor.replay import load_replay_model

            self.model = load_replay_model(checkpoint, variant, threads, device=device)
        except Exception as exc:
            self.error = f"cannot load the model: {_error_text(exc)}"

    def run(self, job: FleetJob, options: MonitorOptions, rerun: bool) -> JobResult:
        if self.error is not None:
            return JobResult(job, [_error_row(job, self.error)], self.error, fatal=True)
        return run_job(self.model, job, options, rerun, _kill_once_hook())


def _kill_once_hook() -> Callable[[int, int | None], None] | None:
    """The :data:`FAULT_KILL_WORKER_ENV` fault injection as a progress callback (None when it is not set)."""
    marker = os.environ.get(FAULT_KILL_WORKER_ENV)
    if not marker:
        return None

    def kill_once(done: int, total: int | None) -> None:
        try:
            os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))  # once across all workers
        except FileExistsError:
            return
        os.kill(os.getpid(), signal.SIGKILL)

    return kill_once


# ----------------------------------------------------------------------------- engines

_POOL_WORKER: _Worker | None = None


def _pool_init(checkpoint: Path | None, variant: str | None, threads: int, device: str) -> None:
    global _POOL_WORKER
    _POOL_WORKER = _Worker(checkpoint, variant, threads, device)


def _pool_run(job: FleetJob, options: MonitorOptions, rerun: bool) -> JobResult:
    assert _POOL_WORKER is not None, "the pool initializer did not run"
    return _POOL_WORKER.run(job, options, rerun)


def _run_local(jobs: list[FleetJob], checkpoint, variant, workers: int, threads: int, options: MonitorOptions,
               rerun: bool, retries: int = FleetConfig.worker_retries) -> Iterator[JobResult]:
    """The jobs on a process pool; the jobs a dead worker took down with its pool run again in a fresh pool,
    each at most ``retries`` times (see :class:`FleetConfig`), resuming the runs their folders hold."""
    lost_times = {job.out_dir: 0 for job in jobs}
    todo = list(jobs)
    while todo:
        lost: list[FleetJob] = []
        pool = ProcessPoolExecutor(max_workers=min(workers, len(todo)),
                                   mp_context=multiprocessing.get_context("spawn"), initializer=_pool_init,
                                   initargs=(checkpoint, variant, threads, options.replay.device))
        try:
            futures = {pool.submit(_pool_run, job, options, rerun): job for job in todo}
            for future in as_completed(futures):
                job = futures[future]
                try:
                    result = future.result()
                except BrokenProcessPool as exc:  # a worker process died: every job not yet back is lost
                    if lost_times[job.out_dir] < retries:
                        lost.append(job)
                        continue
                    error = (f"worker failed: its worker process died {lost_times[job.out_dir] + 1} time(s) "
                             f"({_error_text(exc)})")
                    result = JobResult(job, [_error_row(job, error)], error)
                except Exception as exc:  # e.g. the result did not pickle
                    error = f"worker failed: {_error_text(exc)}"
                    result = JobResult(job, [_error_row(job, error)], error)
                yield result
        finally:
            pool.shutdown(wait=True, cancel_futures=True)  # every worker gone: no writer is left in the folders
        for job in lost:
            lost_times[job.out_dir] += 1
        # the retries continue where each run saved its state (every finished file is atomic; what the dead
        # worker left half-done is a temporary file or a part that the resumed run writes again)
        todo = [dataclasses.replace(job, resume=True) for job in todo if job in lost]


def _import_ray():
    try:
        import ray
    except ImportError:
        raise FleetError(RAY_INSTALL_HINT) from None
    return ray


def _run_ray(jobs: list[FleetJob], checkpoint, variant, workers: int, threads: int, options: MonitorOptions,
             rerun: bool, address: str | None, retries: int = FleetConfig.worker_retries) -> Iterator[JobResult]:
    """The jobs on ``workers`` Ray actors. An actor that dies under a job (its process SIGKILLed, the OOM
    killer, its node lost) is replaced by a fresh actor, and the job runs again there, at most ``retries``
    times, resuming the run its folder holds (as with the local engine); the jobs on the other actors go on."""
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        try:
            if address:
                ray.init(address=address, ignore_reinit_error=True, log_to_driver=False,
                         logging_level=logging.WARNING)
            else:
                ray.init(num_cpus=workers * threads, include_dashboard=False, ignore_reinit_error=True,
                         log_to_driver=False, logging_level=logging.WARNING)
        except Exception as exc:
            where = f"connect to the Ray cluster at {address}" if address else "start a local Ray"
            raise FleetError(f"cannot {where}: {_error_text(exc)}") from None
        started = True
    actors = []
    try:
        # no restart by Ray: a dead actor's job is resumed here, on a replacement
        actor_class = ray.remote(_Worker).options(num_cpus=threads, max_restarts=0)

        def new_actor():
            actor = actor_class.remote(checkpoint, variant, threads, options.replay.device)
            actors.append(actor)
            return actor

        idle = [new_actor() for _ in range(workers)]
        options_ref = ray.put(options)
        pending = list(reversed(jobs))
        lost_times = {job.out_dir: 0 for job in jobs}
        running: dict = {}  # object ref -> (job, actor)
        while pending or running:
            while idle and pending:
                actor, job = idle.pop(), pending.pop()
                running[actor.run.remote(job, options_ref, rerun)] = (job, actor)
            if not running:  # every actor died: report what is left
                for job in reversed(pending):
                    yield JobResult(job, [_error_row(job, "worker failed: no Ray worker left")],
                                    "worker failed: no Ray worker left")
                return
            [ref], _ = ray.wait(list(running), num_returns=1)
            job, actor = running.pop(ref)
            try:
                result = ray.get(ref)
                idle.append(actor)
            except ray.exceptions.RayActorError as exc:  # its worker died mid-job: a fresh one, maybe a retry
                if pending or lost_times[job.out_dir] < retries:
                    idle.append(new_actor())
                if lost_times[job.out_dir] < retries:
                    lost_times[job.out_dir] += 1
                    pending.append(dataclasses.replace(job, resume=True))  # from the state the run saved
                    continue
                error = (f"worker failed: its Ray worker died {lost_times[job.out_dir] + 1} time(s) "
                         f"({_error_text(exc)})")
                result = JobResult(job, [_error_row(job, error)], error)
            except ray.exceptions.RayError as exc:  # e.g. the result did not come back
                result = JobResult(job, [_error_row(job, f"worker failed: {_error_text(exc)}")],
                                   f"worker failed: {_error_text(exc)}")
                idle.append(actor)
            yield result
    finally:
        for actor in actors:
            try:
                ray.kill(actor)
            except Exception:  # already gone
                pass
        if started:
            ray.shutdown()


# ----------------------------------------------------------------------------- the fleet


def fleet_table(results: Sequence[JobResult]) -> pd.DataFrame:
    """The fleet table of ``results`` (in their order): :data:`TABLE_COLUMNS`, stable dtypes."""
    rows = [row for r in results for row in r.rows]
    table = pd.DataFrame.from_records(rows, columns=list(TABLE_COLUMNS))
    for column in _INT_COLUMNS:
        table[column] = pd.array(table[column], dtype="Int64")
    for column in _FLOAT_COLUMNS:
        table[column] = pd.to_numeric(table[column], errors="coerce").astype("float64")
    for column in set(TABLE_COLUMNS) - set(_INT_COLUMNS) - set(_FLOAT_COLUMNS):
        table[column] = table[column].astype("string")
    return table


def run_fleet(
    inputs: Sequence[str | Path],
    out_dir: Path,
    checkpoint: Path | None = None,
    engine: str = "local",
    workers: int = 2,
    address: str | None = None,
    per_camera: bool = True,
    rerun: bool = True,
    options: MonitorOptions | None = None,
    on_job_done: Callable[[JobResult, int, int], None] | None = None,
    *,
    threads: int = 1,
    overwrite: bool = False,
    config: FleetConfig | None = None,
    baseline: Path | None = None,
    registry: Path | None = None,
) -> pd.DataFrame:
    """Replay every log of ``inputs`` (files and folders of ``*.mcap``) into ``out_dir``; the fleet table.

    Args:
        checkpoint: the model (None: the bundled default); every worker loads it once.
        engine: "local" (process pool of ``workers``) or "ray" (``workers`` actors; ``address``: an existing
            cluster such as ``ray://head:10001`` or ``auto``, else a local Ray).
        per_camera: one job per (log, camera), else one per log.
        rerun: write a ``recording.rrd`` per job.
        options: monitoring options for every job (per camera, ``replay.camera`` is set to the job's camera).
        on_job_done: called in this process as each job finishes: ``(result, done, total)``.
        threads: torch threads per worker.
        overwrite: replace results already in the jobs' folders (else :class:`FleetError`).
        config: retries of jobs whose worker died (:class:`FleetConfig`; None: its defaults).
        baseline: a baseline folder (``reco-monitor baseline create``) every job is measured against; None:
            per camera, its earliest log is its baseline (:func:`plan_history`; per-camera jobs only).
        registry: the registry every job appends to (None: ``out_dir/registry.sqlite``); ``history.csv`` and
            ``history.parquet`` in ``out_dir`` are its history of this fleet's cameras.

    A job that fails (a log that cannot be read) is a row with ``status`` "error" and its ``error``; the other
    jobs run on. Raises :class:`FleetError` when nothing can run (no logs, results in the way, Ray missing, the
    model cannot be loaded, another run writing into ``out_dir``). Writes ``fleet_summary.parquet`` and
    ``fleet_summary.csv`` into ``out_dir``, whose lock (:mod:`reco_monitor.locks`) it holds while it runs.
    """
    if engine not in ENGINES:
        raise FleetError(f"unknown engine {engine!r}; use one of {', '.join(ENGINES)}")
    if workers < 1 or threads < 1:
        raise FleetError("workers and threads must be at least 1")
    if address and engine != "ray":
        raise FleetError("an address is for the ray engine")
    if engine == "ray":
        _import_ray()  # fail before any work
    from reco.device import DeviceError, resolve_device

    options = options if options is not None else MonitorOptions()
    try:
        resolve_device(options.replay.device)  # --device cuda without a GPU: before any work (here, not per node)
    except DeviceError as exc:
        raise FleetError(str(exc)) from None
    # Absolute paths: a Ray worker does not run in this folder (on a cluster, not even on this machine).
    out_dir = Path(out_dir).absolute()
    checkpoint = Path(checkpoint).absolute() if checkpoint is not None else None
    jobs = plan_jobs([p.absolute() for p in expand_inputs(inputs)], out_dir, per_camera)
    registry = Path(registry).absolute() if registry is not None else out_dir / REGISTRY_FILE
    if baseline is not None:
        from reco_monitor.baseline import BaselineError, load_baseline

        try:
            load_baseline(baseline)  # a bad folder fails before any work
        except BaselineError as exc:
            raise FleetError(str(exc)) from None
        baseline = Path(baseline).absolute()
    try:
        from reco_monitor.registry import RegistryError, connect

        connect(registry).close()  # created and migrated once, before the workers append
    except RegistryError as exc:
        raise FleetError(str(exc)) from None
    phases = plan_history(jobs, out_dir, baseline, registry)
    if not overwrite:
        in_the_way = [str(j.out_dir) for j in jobs if has_results(j.out_dir)]
        in_the_way += [str(out_dir / f) for f in (SUMMARY_PARQUET, SUMMARY_CSV, HISTORY_CSV, HISTORY_PARQUET)
                       if (out_dir / f).exists()]
        if in_the_way:
            more = f" and {len(in_the_way) - 1} more" if len(in_the_way) > 1 else ""
            raise FleetError(f"{in_the_way[0]}{more}: already hold results; overwrite them or use another folder")

    config = config if config is not None else FleetConfig()
    try:
        with folder_lock(out_dir):
            table = _run_jobs(jobs, phases, out_dir, checkpoint, engine, address, workers, threads, rerun, options,
                              on_job_done, config)
            _export_history(registry, out_dir, [j for phase in phases for j in phase])
            return table
    except FolderLockedError as exc:
        raise FleetError(str(exc)) from None


def _export_history(registry: Path, out_dir: Path, jobs: Sequence[FleetJob]) -> None:
    """history.csv / history.parquet: the registry's history of the fleet's cameras."""
    from reco_monitor.registry import export_history, history_frame

    history = history_frame(registry)
    cameras = {j.camera for j in jobs if j.camera is not None}
    if cameras:
        history = history[history["camera"].isin(cameras)].reset_index(drop=True)
    export_history(history, out_dir / HISTORY_CSV)
    export_history(history, out_dir / HISTORY_PARQUET)


def _run_jobs(planned: list[FleetJob], phases: list[list[FleetJob]], out_dir: Path, checkpoint, engine: str, address,
              workers: int, threads: int, rerun: bool, options: MonitorOptions, on_job_done,
              config: FleetConfig) -> pd.DataFrame:
    """:func:`run_fleet` once planned and its folder locked: the phases one after the other."""
    results: dict[Path, JobResult] = {}  # by the job's folder (a retry is the same job, resuming)
    jobs = [j for phase in phases for j in phase]
    order = {j.out_dir: i for i, j in enumerate(planned)}  # the table keeps the planned order (log, camera)
    total = len(jobs)

    def done(result: JobResult) -> None:
        if result.fatal:
            raise FleetError(result.error)
        results[result.job.out_dir] = result
        if on_job_done is not None:
            on_job_done(result, len(results), total)

    for job in jobs:
        if job.error is not None:
            done(run_job(None, job, options, rerun))
    for phase in phases:  # a phase's jobs need the baselines the phases before took
        runnable = [j for j in phase if j.error is None]
        if not runnable:
            continue
        n = min(workers, len(runnable))
        variant = options.replay.variant
        if engine == "local":
            stream = _run_local(runnable, checkpoint, variant, n, threads, options, rerun, config.worker_retries)
        else:
            stream = _run_ray(runnable, checkpoint, variant, n, threads, options, rerun, address,
                              config.worker_retries)
        try:
            for result in stream:
                done(result)
        finally:
            stream.close()  # stops the pool / Ray now, also when a callback or a fatal error interrupts
    table = fleet_table([results[j.out_dir] for j in sorted(jobs, key=lambda j: order[j.out_dir])])
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write(out_dir / SUMMARY_PARQUET, lambda p: table.to_parquet(p, index=False))
    atomic_write(out_dir / SUMMARY_CSV, lambda p: table.to_csv(p, index=False))
    return table

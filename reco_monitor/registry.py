"""The registry: one embedded SQLite file that holds every camera's baselines and its history across logs.

Months of audits live in one file (``--registry PATH``) that every ``replay`` and ``fleet`` run appends to, so
"which cameras moved this month" is one query, not a walk over output folders. ``history.csv`` /
``history.parquet`` are exports of it (:func:`history_frame`, ``reco-monitor history``).

Schema (version :data:`SCHEMA_VERSION`, kept in ``PRAGMA user_version``; :data:`MIGRATIONS` brings an older file
up to date when it is opened, each step in its own transaction; a file newer than this code is refused):

``baselines``: one row per baseline *epoch* of a camera. A camera is its frame id (``camera``); a new nominal
calibration (another ``fingerprint``, :func:`reco_monitor.baseline.calibration_fingerprint`) starts the next
epoch (``epoch`` 1, 2, ...).

====================  =====================================================================================
column                meaning
====================  =====================================================================================
camera, epoch         the camera's frame id and the epoch number (unique together)
fingerprint           hash of the nominal calibration (K, T, image size) the epoch belongs to
source_log            the log the baseline was taken from (its path), ``source_start_utc`` / ``source_end_utc``
path                  the baseline folder (``baseline.json`` + keyframes), NULL when only recorded
created_utc           when it was recorded
====================  =====================================================================================

``runs``: one row per camera and log (a log replayed again replaces its row: latest wins).

====================  =====================================================================================
camera, fingerprint   as above; ``log`` the log's name, ``log_path`` its path
start_utc, end_utc    the log's first and last message times (ISO 8601, UTC)
verdict               healthy | jitter | drift | miscalibrated | unknown
reference_source      ``baseline`` (measured against ``baseline_epoch``), ``baseline-log`` (the log that
                      epoch was taken from, measured against its own first window) or ``in-log`` (the log's
                      own first window; ``fallback_reason`` says why when a baseline was asked for)
<axis>, <axis>_sigma  per axis (``roll_deg`` ... ``tz_m``) the persistent level against the reference and its
                      1-sigma (0 where no persistent episode is open at the log's end)
onset_s               the earliest persistent onset (seconds from the log start), NULL without one
estimator, out_dir    how it was measured and where its files are; ``recorded_utc``, ``tool_version``
====================  =====================================================================================

``episodes``: the episodes of a run (``run_id`` -> ``runs.id``, removed with it): ``kind``, ``axis``,
``region``, ``start_s`` / ``end_s`` (seconds from the log start; ``end_s`` NULL: still open), ``start_utc``,
``level``, ``peak``, ``confidence``, ``unit``.

"Which cameras moved this month"::

    SELECT camera, MIN(start_utc) AS first_seen_moved
    FROM runs WHERE start_utc >= '2026-12-01' AND verdict IN ('drift', 'miscalibrated')
    GROUP BY camera ORDER BY camera;

Writers: WAL journal, a busy timeout of :data:`BUSY_TIMEOUT_S`, and every run's rows (its runs and episodes)
inserted in one ``BEGIN IMMEDIATE`` transaction, so concurrent fleet workers (processes) append safely and a
reader never sees half a run. The library never prints.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import sqlite3
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from reco.geometry import AXES, AXIS_UNITS

__all__ = ["SCHEMA_VERSION", "MIGRATIONS", "BUSY_TIMEOUT_S", "RegistryError", "RunRecord", "EpisodeRecord",
           "connect", "record_runs", "record_baseline", "baselines", "history_frame", "HISTORY_COLUMNS",
           "LEVEL_NAMES", "runs_from_summary", "record_summary", "export_history"]

#: Per-axis level columns, in the project's axis order and display units.
LEVEL_NAMES: tuple[str, ...] = tuple(f"{a}_{AXIS_UNITS[a]}" for a in AXES)
BUSY_TIMEOUT_S = 60.0

_LEVEL_COLUMNS_SQL = ",\n    ".join(f"{n} REAL, {n}_sigma REAL" for n in LEVEL_NAMES)

#: Migration ``i`` takes a file from ``user_version`` i to i + 1.
MIGRATIONS: tuple[str, ...] = (
    f"""
CREATE TABLE baselines (
    id INTEGER PRIMARY KEY,
    camera TEXT NOT NULL,
    epoch INTEGER NOT NULL,
    fingerprint TEXT NOT NULL,
    source_log TEXT,
    source_start_utc TEXT,
    source_end_utc TEXT,
    path TEXT,
    created_utc TEXT NOT NULL,
    UNIQUE (camera, epoch),
    UNIQUE (camera, fingerprint)
);
CREATE TABLE runs (
    id INTEGER PRIMARY KEY,
    camera TEXT NOT NULL,
    fingerprint TEXT,
    log TEXT NOT NULL,
    log_path TEXT NOT NULL,
    start_utc TEXT,
    end_utc TEXT,
    verdict TEXT,
    reference_source TEXT NOT NULL,
    baseline_epoch INTEGER,
    fallback_reason TEXT,
    {_LEVEL_COLUMNS_SQL},
    onset_s REAL,
    estimator TEXT,
    out_dir TEXT,
    recorded_utc TEXT NOT NULL,
    tool_version TEXT,
    UNIQUE (camera, log_path, start_utc)
);
CREATE INDEX runs_by_time ON runs (start_utc);
CREATE INDEX runs_by_camera ON runs (camera, start_utc);
CREATE TABLE episodes (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL REFERENCES runs (id) ON DELETE CASCADE,
    kind TEXT NOT NULL,
    axis TEXT NOT NULL,
    region TEXT,
    start_s REAL,
    end_s REAL,
    start_utc TEXT,
    level REAL,
    peak REAL,
    confidence REAL,
    unit TEXT
);
CREATE INDEX episodes_by_run ON episodes (run_id);
""",
)
SCHEMA_VERSION = len(MIGRATIONS)

#: Columns of the history table (:func:`history_frame`), in order.
HISTORY_COLUMNS: tuple[str, ...] = (
    "camera", "log", "start_utc", "end_utc", "verdict",
    *(c for n in LEVEL_NAMES for c in (n, f"{n}_sigma")),
    "episodes", "changed_after_utc", "reference_source", "baseline_epoch", "fallback_reason", "fingerprint",
    "onset_s", "log_path", "out_dir",
)


class RegistryError(ValueError):
    """A registry file that cannot be used (not SQLite, a newer schema, unwritable); one line naming it."""


@dataclass
class EpisodeRecord:
    kind: str
    axis: str
    region: str | None
    start_s: float | None
    end_s: float | None
    level: float | None
    peak: float | None
    confidence: float | None
    unit: str | None


@dataclass
class RunRecord:
    """One camera of one replayed log, as the ``runs`` table holds it (levels in display units)."""

    camera: str
    log: str
    log_path: str
    start_utc: str | None
    end_utc: str | None
    verdict: str | None
    reference_source: str = "in-log"
    fingerprint: str | None = None
    baseline_epoch: int | None = None
    fallback_reason: str | None = None
    levels: Mapping[str, float] = field(default_factory=dict)  # LEVEL_NAMES -> value
    sigmas: Mapping[str, float] = field(default_factory=dict)
    onset_s: float | None = None
    estimator: str | None = None
    out_dir: str | None = None
    episodes: list[EpisodeRecord] = field(default_factory=list)


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _utc_plus(start_utc: str | None, seconds: float | None) -> str | None:
    if start_utc is None or seconds is None or not math.isfinite(seconds):
        return None
    t = datetime.datetime.fromisoformat(start_utc) + datetime.timedelta(seconds=float(seconds))
    return t.isoformat(timespec="milliseconds")


def connect(path: str | Path) -> sqlite3.Connection:
    """Open (creating it if needed) the registry at ``path``, migrated to :data:`SCHEMA_VERSION`.

    Raises :class:`RegistryError` for a file that is not a registry or whose schema is newer than this code.
    """
    path = Path(path)
    try:
        if path.parent and not path.parent.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
        conn = sqlite3.connect(str(path), timeout=BUSY_TIMEOUT_S, isolation_level=None)
    except (sqlite3.Error, OSError) as exc:
        raise RegistryError(f"{path}: cannot open the registry: {exc}") from None
    try:
        conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
        conn.execute("PRAGMA foreign_keys = ON")
        deadline = time.monotonic() + BUSY_TIMEOUT_S
        while True:
            try:
                _check_foreign(conn, path)  # before the journal mode changes: a stranger's file is left as it was
                if conn.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
                    conn.execute("PRAGMA journal_mode = WAL")
                _migrate(conn, path)
                break
            except sqlite3.OperationalError as exc:
                # switching a file another process is opening to WAL can fail at once as locked, whatever the
                # busy timeout; every step is safe to run again
                if "locked" not in str(exc) or time.monotonic() > deadline:
                    raise
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                time.sleep(0.05)
    except sqlite3.DatabaseError as exc:
        conn.close()
        raise RegistryError(f"{path}: not a reco-monitor registry ({exc})") from None
    except RegistryError:
        conn.close()
        raise
    return conn


def _check_foreign(conn: sqlite3.Connection, path: Path) -> None:
    if conn.execute("PRAGMA user_version").fetchone()[0] == 0 and conn.execute(
            "SELECT count(*) FROM sqlite_master WHERE name NOT LIKE 'sqlite_%'").fetchone()[0]:
        raise RegistryError(f"{path}: an SQLite file that is not a reco-monitor registry")


def _migrate(conn: sqlite3.Connection, path: Path) -> None:
    version = conn.execute("PRAGMA user_version").fetchone()[0]
    if version > SCHEMA_VERSION:
        raise RegistryError(f"{path}: registry schema version {version} is newer than this reco-monitor's "
                            f"({SCHEMA_VERSION}); upgrade reco-monitor")
    while version < SCHEMA_VERSION:
        conn.execute("BEGIN IMMEDIATE")  # a concurrent opener waits here, then sees the new version
        try:
            version = conn.execute("PRAGMA user_version").fetchone()[0]
            _check_foreign(conn, path)
            if version < SCHEMA_VERSION:
                for statement in MIGRATIONS[version].split(";"):
                    if statement.strip():
                        conn.execute(statement)
                version += 1
                conn.execute(f"PRAGMA user_version = {version}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise


def _finite(v: Any) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


@contextlib.contextmanager
def _writing(path: str | Path, what: str) -> Iterator[sqlite3.Connection]:
    """A connection inside one ``BEGIN IMMEDIATE`` transaction (concurrent writers wait for each other):
    committed when the block ends, rolled back when it raises; an SQLite error is a :class:`RegistryError`
    naming the file and ``what`` failed."""
    conn = connect(path)
    try:
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
    except sqlite3.Error as exc:
        raise RegistryError(f"{path}: {what}: {exc}") from None
    finally:
        conn.close()


def record_runs(path: str | Path, runs: Sequence[RunRecord]) -> list[int]:
    """Append ``runs`` (and their episodes) in one transaction; a run of the same camera, log path and start
    time as one already there replaces it. Returns the new run ids."""
    now = _now()
    from reco_monitor import __version__

    level_cols = [c for n in LEVEL_NAMES for c in (n, f"{n}_sigma")]
    columns = ["camera", "fingerprint", "log", "log_path", "start_utc", "end_utc", "verdict", "reference_source",
               "baseline_epoch", "fallback_reason", *level_cols, "onset_s", "estimator", "out_dir", "recorded_utc",
               "tool_version"]
    sql = f"INSERT INTO runs ({', '.join(columns)}) VALUES ({', '.join('?' * len(columns))})"
    ids = []
    with _writing(path, "cannot record runs") as conn:
        for r in runs:
            levels = [x for n in LEVEL_NAMES for x in (_finite(r.levels.get(n)), _finite(r.sigmas.get(n)))]
            start, end = (None if t is None else _normal_utc(t) for t in (r.start_utc, r.end_utc))
            conn.execute("DELETE FROM runs WHERE camera = ? AND log_path = ? AND start_utc IS ?",
                         (r.camera, r.log_path, start))
            cur = conn.execute(sql, (r.camera, r.fingerprint, r.log, r.log_path, start, end,
                                     r.verdict, r.reference_source, r.baseline_epoch, r.fallback_reason,
                                     *levels, _finite(r.onset_s), r.estimator, r.out_dir, now, __version__))
            run_id = cur.lastrowid
            ids.append(run_id)
            conn.executemany(
                "INSERT INTO episodes (run_id, kind, axis, region, start_s, end_s, start_utc, level, peak, "
                "confidence, unit) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [(run_id, e.kind, e.axis, e.region, _finite(e.start_s), _finite(e.end_s),
                  _utc_plus(start, _finite(e.start_s)), _finite(e.level), _finite(e.peak),
                  _finite(e.confidence), e.unit) for e in r.episodes])
    return ids


def record_baseline(path: str | Path, camera: str, fingerprint: str, source_log: str | None,
                    source_start_utc: str | None, source_end_utc: str | None, folder: str | None = None) -> int:
    """The epoch of ``camera``'s baseline with calibration ``fingerprint``: the recorded one when that
    fingerprint is known, else a new epoch (one more than the camera's last), recorded now."""
    with _writing(path, "cannot record a baseline") as conn:
        row = conn.execute("SELECT epoch FROM baselines WHERE camera = ? AND fingerprint = ?",
                           (camera, fingerprint)).fetchone()
        if row is not None:
            epoch = int(row[0])
            if folder is not None:
                conn.execute("UPDATE baselines SET path = ? WHERE camera = ? AND epoch = ?", (folder, camera, epoch))
        else:
            last = conn.execute("SELECT MAX(epoch) FROM baselines WHERE camera = ?", (camera,)).fetchone()[0]
            epoch = int(last or 0) + 1
            conn.execute("INSERT INTO baselines (camera, epoch, fingerprint, source_log, source_start_utc, "
                         "source_end_utc, path, created_utc) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                         (camera, epoch, fingerprint, source_log, source_start_utc, source_end_utc, folder, _now()))
    return epoch


def baselines(path: str | Path) -> pd.DataFrame:
    """Every baseline epoch, by camera and epoch."""
    conn = connect(path)
    try:
        return pd.read_sql_query("SELECT camera, epoch, fingerprint, source_log, source_start_utc, source_end_utc, "
                                 "path, created_utc FROM baselines ORDER BY camera, epoch", conn)
    finally:
        conn.close()


def _episode_text(rows: Iterable[sqlite3.Row]) -> str:
    parts = []
    for e in rows:
        end = "open" if e["end_s"] is None else f"{e['end_s']:.1f}"
        level = "" if e["level"] is None else f" {e['level']:+.3g} {e['unit'] or ''}".rstrip()
        start = "?" if e["start_s"] is None else f"{e['start_s']:.1f}"
        parts.append(f"{e['kind']} {e['axis']} ({e['region']}) {start}-{end} s{level}")
    return "; ".join(parts)


def history_frame(path: str | Path, since: str | None = None, until: str | None = None,
                  camera: str | None = None) -> pd.DataFrame:
    """The history table: one row per camera and log, in time order (log start, then camera;
    :data:`HISTORY_COLUMNS`).

    ``since`` / ``until``: ISO 8601 bounds on the log's start time; ``camera``: one camera's rows.
    ``episodes`` lists the run's episodes as text. ``changed_after_utc`` dates a change between logs: on a run
    measured against a baseline with a persistent episode that began with the log (onset at most
    :data:`_FROM_START_S` into it), the end of the camera's previous log of the same baseline epoch, so the
    change happened between ``changed_after_utc`` and ``start_utc``.
    """
    conn = connect(path)
    conn.row_factory = sqlite3.Row
    try:
        where, args = [], []
        if since is not None:
            where.append("start_utc >= ?")
            args.append(_normal_utc(since))
        if until is not None:
            where.append("start_utc < ?")
            args.append(_normal_utc(until))
        if camera is not None:
            where.append("camera = ?")
            args.append(camera)
        sql = "SELECT * FROM runs" + (" WHERE " + " AND ".join(where) if where else "") + \
            " ORDER BY start_utc, camera, log"
        runs = conn.execute(sql, args).fetchall()
        records = []
        previous: dict[str, sqlite3.Row] = {}
        for r in runs:
            eps = conn.execute("SELECT * FROM episodes WHERE run_id = ? ORDER BY start_s, axis", (r["id"],)).fetchall()
            prev = previous.get(r["camera"])
            changed = None
            starts_with_log = any(e["kind"] == "persistent" and e["start_s"] is not None
                                  and e["start_s"] <= _FROM_START_S for e in eps)
            if (prev is not None and starts_with_log and r["reference_source"] == "baseline"
                    and prev["baseline_epoch"] == r["baseline_epoch"] and prev["reference_source"] != "in-log"):
                changed = prev["end_utc"]
            previous[r["camera"]] = r
            rec = {c: r[c] for c in HISTORY_COLUMNS if c in r.keys()}
            rec["episodes"] = _episode_text(eps)
            rec["changed_after_utc"] = changed
            records.append(rec)
    finally:
        conn.close()
    frame = pd.DataFrame.from_records(records, columns=list(HISTORY_COLUMNS))
    for c in HISTORY_COLUMNS:
        if c in LEVEL_NAMES or c.endswith("_sigma") or c == "onset_s":
            frame[c] = pd.to_numeric(frame[c], errors="coerce").astype("float64")
        elif c == "baseline_epoch":
            frame[c] = pd.array(frame[c], dtype="Int64")
        else:
            frame[c] = frame[c].astype("string")
    return frame


#: A persistent episode whose onset is at most this many seconds into the log began with it (the tracker
#: dates an onset half its level window before the level left the band, so a change present from the first
#: frame has an onset of about 0).
_FROM_START_S = 2.0


def _normal_utc(text: str) -> str:
    """An ISO 8601 time as the registry stores it (UTC, ``+00:00``), for comparisons; a date is its midnight."""
    try:
        t = datetime.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise RegistryError(f"{text!r}: not an ISO 8601 date or time") from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=datetime.timezone.utc)
    return t.astimezone(datetime.timezone.utc).isoformat(timespec="milliseconds")


def export_history(frame: pd.DataFrame, out: str | Path) -> Path:
    """Write the history table to ``out`` (``.csv`` or ``.parquet``, atomically)."""
    from reco_monitor.outputs import atomic_write

    out = Path(out)
    if out.suffix == ".csv":
        atomic_write(out, lambda p: frame.to_csv(p, index=False))
    elif out.suffix == ".parquet":
        atomic_write(out, lambda p: frame.to_parquet(p, index=False))
    else:
        raise RegistryError(f"{out}: the history is written as .csv or .parquet")
    return out


def runs_from_summary(summary: Mapping[str, Any], log: str, log_path: str, out_dir: str | None = None
                      ) -> list[RunRecord]:
    """The registry rows of one replay's ``summary.json`` (and its episodes file in ``out_dir``)."""
    episodes: dict[str, list[EpisodeRecord]] = {}
    if out_dir is not None and (Path(out_dir) / "episodes.csv").exists():
        table = pd.read_csv(Path(out_dir) / "episodes.csv")
        for e in table.to_dict("records"):
            episodes.setdefault(str(e["camera"]), []).append(EpisodeRecord(
                str(e["kind"]), str(e["axis"]), None if pd.isna(e["region"]) else str(e["region"]),
                _finite(e["start_s"]), _finite(e["end_s"]), _finite(e["level"]), _finite(e["peak"]),
                _finite(e["confidence"]), None if pd.isna(e["unit"]) else str(e["unit"])))
    out = []
    for camera, cam in summary["cameras"].items():
        base = cam.get("baseline") or {}
        out.append(RunRecord(
            camera=camera, log=log, log_path=log_path, start_utc=summary.get("start_utc"),
            end_utc=summary.get("end_utc"), verdict=cam.get("verdict"),
            reference_source=cam.get("reference_source", "in-log"), fingerprint=cam.get("calibration_fingerprint"),
            baseline_epoch=base.get("epoch"), fallback_reason=cam.get("baseline_fallback"),
            levels=cam.get("persistent_offset", {}), sigmas=cam.get("persistent_offset_sigma", {}),
            onset_s=cam.get("onset_s"), estimator=summary.get("estimator"), out_dir=out_dir,
            episodes=episodes.get(camera, [])))
    return out


def record_summary(path: str | Path, summary: Mapping[str, Any], log: str, log_path: str,
                   out_dir: str | None = None, baseline_log_epoch: int | None = None,
                   note: str | None = None) -> list[int]:
    """Append one replay's rows (:func:`runs_from_summary`); a camera that fell back because its calibration
    changed (it was recalibrated) gets its new baseline epoch recorded first (without a baseline folder) and
    its run carries that epoch. ``baseline_log_epoch``: the log is the source of that baseline epoch (its rows
    get ``reference_source`` "baseline-log"); ``note``: a fallback reason for rows without one (e.g. why no
    baseline could be taken). Returns the run ids."""
    runs = runs_from_summary(summary, log, log_path, out_dir)
    for run in runs:
        if baseline_log_epoch is not None and run.reference_source == "in-log":
            run.reference_source, run.baseline_epoch = "baseline-log", baseline_log_epoch
        if note is not None and run.fallback_reason is None:
            run.fallback_reason = note
        if run.reference_source != "baseline" and run.fallback_reason and \
                run.fallback_reason.startswith("recalibrated") and run.fingerprint:
            run.baseline_epoch = record_baseline(path, run.camera, run.fingerprint, log_path, run.start_utc,
                                                 run.end_utc)
    return record_runs(path, runs)

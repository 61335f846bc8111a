"""The registry (reco_monitor.registry): schema and migrations, append and replace, history export, baseline
epochs, and two processes appending at once."""

from __future__ import annotations

import multiprocessing
import sqlite3

import pandas as pd
import pytest

from reco_monitor.registry import (HISTORY_COLUMNS, LEVEL_NAMES, SCHEMA_VERSION, EpisodeRecord, RegistryError,
                                   RunRecord, baselines, connect, export_history, history_frame, record_baseline,
                                   record_runs)


def _run(camera="cam0", log="a", start="2026-01-01T00:00:00+00:00", end="2026-01-01T00:00:20+00:00",
         verdict="healthy", yaw=0.0, source="baseline", epoch=1, episodes=()) -> RunRecord:
    return RunRecord(camera, log, f"/logs/{log}.mcap", start, end, verdict, source, "fp1", epoch,
                     levels={"yaw_deg": yaw}, sigmas={"yaw_deg": 0.01}, episodes=list(episodes))


def test_a_new_registry_has_the_current_schema_in_wal_mode(tmp_path):
    conn = connect(tmp_path / "reg.sqlite")
    try:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        assert {"baselines", "runs", "episodes"} <= tables
        columns = {r[1] for r in conn.execute("PRAGMA table_info(runs)")}
        assert {*LEVEL_NAMES, *(f"{n}_sigma" for n in LEVEL_NAMES), "start_utc", "verdict"} <= columns
    finally:
        conn.close()


def test_newer_schema_and_foreign_files_are_refused_in_one_line(tmp_path):
    newer = tmp_path / "newer.sqlite"
    with sqlite3.connect(newer) as c:
        c.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    with pytest.raises(RegistryError, match="newer than this"):
        connect(newer)
    foreign = tmp_path / "foreign.sqlite"
    with sqlite3.connect(foreign) as c:
        c.execute("CREATE TABLE t (x)")
    with pytest.raises(RegistryError, match="not a reco-monitor registry"):
        connect(foreign)
    garbage = tmp_path / "garbage.sqlite"
    garbage.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(RegistryError, match="garbage.sqlite"):
        connect(garbage)


def test_an_older_file_is_migrated_on_open(tmp_path, monkeypatch):
    import reco_monitor.registry as registry

    path = tmp_path / "old.sqlite"
    # a file at version 1 (today's only migration), opened by code with a second migration
    connect(path).close()
    record_runs(path, [_run()])
    monkeypatch.setattr(registry, "MIGRATIONS", registry.MIGRATIONS + ("ALTER TABLE runs ADD COLUMN note TEXT",))
    monkeypatch.setattr(registry, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    conn = registry.connect(path)
    try:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION + 1
        assert "note" in {r[1] for r in conn.execute("PRAGMA table_info(runs)")}
        assert conn.execute("SELECT count(*) FROM runs").fetchone()[0] == 1  # data kept
    finally:
        conn.close()


def test_runs_append_and_a_replayed_log_replaces_its_row(tmp_path):
    path = tmp_path / "reg.sqlite"
    ep = EpisodeRecord("persistent", "yaw", "both", 0.0, None, 0.8, 0.85, 0.99, "deg")
    record_runs(path, [_run(log="a")])
    record_runs(path, [_run(log="b", start="2026-01-02T00:00:00Z", end="2026-01-02T00:00:20Z", verdict="drift",
                            yaw=0.8, episodes=[ep])])
    record_runs(path, [_run(log="b", start="2026-01-02T00:00:00Z", end="2026-01-02T00:00:20Z", verdict="drift",
                            yaw=0.79, episodes=[ep])])  # the same log again: latest wins
    h = history_frame(path)
    assert list(h.columns) == list(HISTORY_COLUMNS)
    assert list(h["log"]) == ["a", "b"]
    assert h["yaw_deg"].tolist() == [0.0, 0.79]
    assert h["start_utc"].iloc[1] == "2026-01-02T00:00:00.000+00:00"  # normalised UTC
    assert "persistent yaw (both) 0.0-open s +0.8 deg" in h["episodes"].iloc[1]
    assert h["changed_after_utc"].iloc[1] == "2026-01-01T00:00:20.000+00:00"  # dated between the two logs
    assert pd.isna(h["changed_after_utc"].iloc[0])
    conn = connect(path)
    try:
        assert conn.execute("SELECT count(*) FROM episodes").fetchone()[0] == 1  # the replaced run's went with it
        moved = conn.execute("SELECT DISTINCT camera FROM runs WHERE start_utc >= '2026-01-01' AND "
                             "verdict IN ('drift', 'miscalibrated')").fetchall()
        assert moved == [("cam0",)]
    finally:
        conn.close()
    assert list(history_frame(path, since="2026-01-02")["log"]) == ["b"]
    assert history_frame(path, camera="other").empty
    export_history(h, tmp_path / "h.csv")
    export_history(h, tmp_path / "h.parquet")
    assert pd.read_parquet(tmp_path / "h.parquet")["log"].tolist() == ["a", "b"]
    with pytest.raises(RegistryError, match=r"\.csv or \.parquet"):
        export_history(h, tmp_path / "h.txt")
    with pytest.raises(RegistryError, match="ISO 8601"):
        history_frame(path, since="last month")


def test_baseline_epochs_follow_the_calibration_fingerprint(tmp_path):
    path = tmp_path / "reg.sqlite"
    assert record_baseline(path, "cam0", "fp1", "a.mcap", "2026-01-01T00:00:00+00:00", None) == 1
    assert record_baseline(path, "cam0", "fp1", "a.mcap", "2026-01-01T00:00:00+00:00", None) == 1  # known
    assert record_baseline(path, "cam0", "fp2", "c.mcap", "2026-01-03T00:00:00+00:00", None) == 2  # recalibrated
    assert record_baseline(path, "cam1", "fp9", "a.mcap", None, None) == 1
    table = baselines(path)
    assert table[["camera", "epoch", "fingerprint"]].values.tolist() == [["cam0", 1, "fp1"], ["cam0", 2, "fp2"],
                                                                           ["cam1", 1, "fp9"]]


def _append_many(path: str, worker: int, n: int) -> None:
    for i in range(n):
        record_runs(path, [_run(camera=f"w{worker}", log=f"log{i}", start=f"2026-01-01T00:{i:02d}:00Z",
                                episodes=[EpisodeRecord("transient", "yaw", "near", 1.0, 2.0, 0.0, 0.3, 0.9, "deg")])])


def test_two_processes_append_at_once(tmp_path):
    path = str(tmp_path / "reg.sqlite")
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_append_many, args=(path, w, 25)) for w in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    h = history_frame(path)
    assert len(h) == 50
    assert h.groupby("camera").size().to_dict() == {"w0": 25, "w1": 25}
    conn = connect(path)
    try:
        assert conn.execute("SELECT count(*) FROM episodes").fetchone()[0] == 50
        assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        conn.close()

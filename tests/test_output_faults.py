"""Faults around the output folder: two replays into one folder at once, and a full disk.

What is protected: the second replay into a folder refuses with a one-line error while the first writes
(an OS lock: a SIGKILLed holder never blocks the next run, and a finished run leaves no lock file); a disk
that fills up while the outputs are written gives a one-line error naming the file, removes the temporary
file and leaves the file's previous content in place.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap

import pandas as pd
import pytest
from click.testing import CliRunner

from reco_monitor.cli import main
from reco_monitor.locks import LOCK_FILE, FolderLockedError, check_unlocked, folder_lock
from reco_monitor.outputs import OutputWriteError, atomic_write
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate

SHORT = """
duration_s = 2
fps = 5
seed = 5
site = "intersection-b"
image_size = [320, 180]
"""


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("faults") / "short.mcap"
    simulate(parse_scenario(SHORT, "short.toml"), path, jpeg_quality=70)
    return path


def replay(log, out, checkpoint, *more):
    args = ["replay", str(log), "--out", str(out), "--checkpoint", str(checkpoint), "--estimator", "reco",
            "--no-rerun", "--threads", "1", "-q", *more]
    return CliRunner().invoke(main, args)


def hold_lock_in_another_process(folder):
    """A process that takes the folder's lock and sleeps; returns it once the lock is held."""
    code = textwrap.dedent(f"""
        import sys, time
        from reco_monitor.locks import folder_lock
        with folder_lock({str(folder)!r}):
            print("locked", flush=True)
            time.sleep(60)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, env=env, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_replay_into_a_busy_folder_refuses_in_one_line(short_log, tiny_checkpoint, tmp_path):
    out = tmp_path / "out"
    holder = hold_lock_in_another_process(out)
    try:
        for more in ((), ("--overwrite",), ("--resume",)):
            result = replay(short_log, out, tiny_checkpoint, *more)
            assert result.exit_code == 1, result.output
            message = result.output.strip()
            assert len(message.splitlines()) == 1
            assert str(out) in message and "another reco-monitor run is writing into this folder" in message
            assert f"process {holder.pid}" in message
        assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE]  # nothing written beside the holder
    finally:
        holder.kill()
        holder.wait()


def test_a_lock_left_by_a_sigkilled_replay_does_not_block(short_log, tiny_checkpoint, tmp_path):
    out = tmp_path / "out"
    holder = hold_lock_in_another_process(out)
    os.kill(holder.pid, signal.SIGKILL)
    holder.wait()
    assert (out / LOCK_FILE).exists()  # the file stays, the lock went with the process
    result = replay(short_log, out, tiny_checkpoint)
    assert result.exit_code == 0, result.output
    assert (out / "summary.json").exists()
    assert not (out / LOCK_FILE).exists()  # a finished run leaves only its outputs


def test_the_lock_is_released_however_the_block_ends(tmp_path):
    with pytest.raises(RuntimeError):
        with folder_lock(tmp_path):
            with pytest.raises(FolderLockedError):
                check_unlocked(tmp_path)
            with pytest.raises(FolderLockedError):
                with folder_lock(tmp_path):
                    pass
            raise RuntimeError("the run failed")
    check_unlocked(tmp_path)
    with folder_lock(tmp_path):
        pass
    assert not (tmp_path / LOCK_FILE).exists()


def disk_full(monkeypatch, after_bytes: int = 10):
    """Make DataFrame.to_csv write a few bytes and then fail as a full disk does."""

    def to_csv(self, path, *args, **kwargs):
        with open(path, "w") as f:
            f.write("x" * after_bytes)
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pd.DataFrame, "to_csv", to_csv)


def test_a_full_disk_names_the_file_and_keeps_its_previous_content(short_log, tiny_checkpoint, tmp_path,
                                                                    monkeypatch):
    out = tmp_path / "out"
    assert replay(short_log, out, tiny_checkpoint).exit_code == 0
    before = (out / "episodes.csv").read_bytes()
    disk_full(monkeypatch)
    result = replay(short_log, out, tiny_checkpoint, "--overwrite")
    assert result.exit_code == 1, result.output
    message = result.output.strip()
    assert len(message.splitlines()) == 1
    assert f"{out / 'episodes.csv'}: cannot write: {os.strerror(errno.ENOSPC)}; the disk is full" in message
    assert (out / "episodes.csv").read_bytes() == before  # not truncated, not half-written
    assert not [p for p in out.rglob("*.tmp")]  # no temporary file left behind
    assert (out / "INCOMPLETE.json").exists() and not (out / "summary.json").exists()  # not a finished run
    assert json.loads((out / "INCOMPLETE.json").read_text())["log"] == str(short_log)
    assert not (out / LOCK_FILE).exists()


def test_atomic_write_turns_a_failed_write_into_an_error_naming_the_file(tmp_path):
    target = tmp_path / "summary.json"
    target.write_text("previous")

    def write(path):
        path.write_text("half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    with pytest.raises(OutputWriteError) as caught:
        atomic_write(target, write)
    assert caught.value.errno == errno.ENOSPC and caught.value.filename == str(target)
    assert str(caught.value).startswith(f"{target}: cannot write")
    assert target.read_text() == "previous"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_fleet_into_a_busy_folder_refuses(short_log, tiny_checkpoint, tmp_path):
    out = tmp_path / "fleet"
    holder = hold_lock_in_another_process(out)
    try:
        result = CliRunner().invoke(main, ["fleet", str(short_log), "--out", str(out), "--checkpoint",
                                           str(tiny_checkpoint), "--estimator", "reco", "--no-rerun", "-q"])
        assert result.exit_code == 1, result.output
        assert "another reco-monitor run is writing into this folder" in result.output.strip()
        assert len(result.output.strip().splitlines()) == 1
    finally:
        holder.kill()
        holder.wait()

"""Inputs from strangers: checkpoints run no code, camera names never become paths, the viewer stays local."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import socket
from pathlib import Path

import pytest
import torch
from click.testing import CliRunner
from hypothesis import given, settings
from hypothesis import strategies as st

from reco.model.checkpoint import CheckpointError, load_checkpoint
from reco_monitor.cli import main
from reco_monitor.names import MAX_NAME_CHARS, entity_path_part, safe_file_name, safe_file_names
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate

HOSTILE_NAMES = ["../../escaped-cam", "/abs/x", "a/b", "nul\x00byte", "x" * 4000, "CON", "con.txt", "..", ".", "",
                 "C:\\Windows\\x", "cam0"]


class _RunsCode:
    """Unpickled, this calls ``open(marker, "w")``: a visible stand-in for ``os.system``."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _crafted_checkpoint(path: Path, marker: Path) -> Path:
    payload = {"format": "reco-checkpoint", "model_version": 2, "config": {}, "state_dict": {},
               "payload": _RunsCode(marker)}
    torch.save(payload, path)
    return path


def test_a_crafted_checkpoint_is_refused_before_its_code_runs(tmp_path):
    marker = tmp_path / "code-ran"
    crafted = _crafted_checkpoint(tmp_path / "crafted.pt", marker)
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(crafted)
    assert not marker.exists()


def test_replay_with_a_crafted_checkpoint_gives_one_line_and_runs_nothing(tmp_path):
    marker = tmp_path / "code-ran"
    crafted = _crafted_checkpoint(tmp_path / "crafted.pt", marker)
    log = Path(__file__).resolve().parent.parent / "recordings" / "calm.mcap"
    result = CliRunner().invoke(main, ["replay", str(log), "--checkpoint", str(crafted), "--out",
                                       str(tmp_path / "out"), "--no-rerun", "-q"])
    assert result.exit_code == 1, result.output
    assert "crafted.pt" in result.output and "refused" in result.output
    assert "Traceback" not in result.output
    assert not marker.exists()


def test_a_plain_pickle_checkpoint_is_refused_too(tmp_path):
    marker = tmp_path / "code-ran"
    path = tmp_path / "plain.pt"
    path.write_bytes(pickle.dumps({"format": "reco-checkpoint", "x": _RunsCode(marker)}))
    with pytest.raises(CheckpointError):
        load_checkpoint(path)
    assert not marker.exists()


@pytest.mark.parametrize("name", HOSTILE_NAMES)
def test_a_hostile_name_becomes_one_safe_path_component(name, tmp_path):
    safe = safe_file_name(name)
    assert safe and safe not in (".", "..") and "/" not in safe and "\\" not in safe and "\x00" not in safe
    assert len(safe) <= MAX_NAME_CHARS + 9
    assert safe.split(".")[0].lower() not in {"con", "prn", "aux", "nul"}
    target = (tmp_path / safe).resolve()
    assert target.parent == tmp_path.resolve()
    assert entity_path_part(name) == safe


def test_ordinary_names_are_kept_as_they_are():
    for name in ("cam0", "north-pole.1", "CAM_2", "drift-yaw"):
        assert safe_file_name(name) == name


@settings(max_examples=300, deadline=None)
@given(st.lists(st.text(min_size=0, max_size=80), min_size=1, max_size=8, unique=True))
def test_different_names_never_share_a_file(names):
    files = safe_file_names(names)
    assert len({f.lower() for f in files.values()}) == len(names)
    for f in files.values():
        assert f and "/" not in f and "\x00" not in f and f not in (".", "..")


_SCENARIO_HEAD = """
duration_s = 8
fps = 5
seed = 3
site = "intersection-b"
image_size = [480, 272]
"""
_STEPPING_CAMERA = """
[[camera]]
name = {name}
[[camera.perturbation]]
kind = "step"
axis = "yaw"
start_s = 3.0
amplitude = 2.0
"""


@pytest.mark.slow
def test_hostile_frame_ids_write_inside_out_only(tmp_path, tiny_checkpoint_480):
    names = ["../../escaped-cam", "/abs/x", "a/b", "CON", "n" * 4000, "nul\x00byte"]
    text = _SCENARIO_HEAD + "".join(_STEPPING_CAMERA.format(name=json.dumps(f"cam{i}")) for i in range(len(names)))
    scenario = parse_scenario(text, "hostile.toml")
    # scenario files refuse such names; a stranger's recorder does not: rename the cameras behind the parser
    scenario = dataclasses.replace(scenario, cameras=tuple(dataclasses.replace(c, name=n)
                                                           for c, n in zip(scenario.cameras, names)))
    log = tmp_path / "logs" / "hostile.mcap"
    log.parent.mkdir()
    simulate(scenario, log, jpeg_quality=85)
    out = tmp_path / "work" / "deep" / "out"
    out.parent.mkdir(parents=True)  # two levels above out/corrected/: where ../../escaped-cam used to land
    before = {p for p in tmp_path.rglob("*")}
    result = CliRunner().invoke(main, ["replay", str(log), "--checkpoint", str(tiny_checkpoint_480), "--out", str(out),
                                       "--estimator", "homography", "--hold-s", "1", "-q"])
    assert result.exit_code == 0, result.output
    written = {p for p in tmp_path.rglob("*")} - before
    outside = [p for p in written if out.resolve() not in p.resolve().parents and p.resolve() != out.resolve()]
    assert outside == [], outside
    assert not Path("/abs").exists()
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["cameras"]) == set(names)  # the original names are kept in the summary
    corrected = summary["corrected_calibrations"]
    assert set(corrected) == set(names), "every camera stepped 2 deg in yaw and needs recalibration"
    for name, files in corrected.items():
        for key in ("json", "mcap"):
            path = (out / files[key]).resolve()
            assert path.parent == (out / "corrected").resolve() and path.is_file()
            assert path.name == safe_file_name(name) + "." + key


def _listening_sockets() -> set[tuple[str, int]]:
    """(address, port) of every listening TCP socket, read from /proc/net/tcp and tcp6."""
    out = set()
    for table, family in (("/proc/net/tcp", socket.AF_INET), ("/proc/net/tcp6", socket.AF_INET6)):
        if not os.path.exists(table):
            continue
        with open(table) as f:
            next(f)
            for line in f:
                local, state = line.split()[1], line.split()[3]
                if state != "0A":  # LISTEN
                    continue
                addr_hex, port_hex = local.split(":")
                raw = bytes.fromhex(addr_hex)
                if family == socket.AF_INET:
                    addr = socket.inet_ntop(family, raw[::-1])
                else:  # four little-endian 32-bit words
                    addr = socket.inet_ntop(family, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))
                out.add((addr, int(port_hex, 16)))
    return out


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="reads the listening sockets from /proc/net")
def test_the_served_viewer_listens_on_loopback_only():
    from reco_monitor.rerun_server import RerunServer, RerunServerConfig

    with RerunServer(RerunServerConfig(grpc_port=0, web_port=0)) as server:
        ports = {server.config.grpc_port, server.config.web_port}
        listening = {(a, p) for a, p in _listening_sockets() if p in ports}
        assert {p for _, p in listening} == ports
        assert all(a == "127.0.0.1" for a, _ in listening), listening
        assert server.viewer_url.startswith(f"http://127.0.0.1:{server.config.web_port}/")
    assert not {p for _, p in _listening_sockets()} & ports  # stopped with the context


def test_bind_without_serve_is_a_usage_error():
    result = CliRunner().invoke(main, ["replay", "--bind", "0.0.0.0", "--no-rerun"])
    assert result.exit_code != 0 and "--serve" in result.output


def test_a_crafted_training_cache_runs_no_code(tmp_path):
    import numpy as np

    from reco.data.training import FrameCache

    marker = tmp_path / "code-ran"
    planted = tmp_path / "frames.npz"
    np.savez(planted, counts=np.array([_RunsCode(marker)], dtype=object), images=np.zeros((1, 2, 2, 3), np.uint8))
    with pytest.raises(ValueError):  # object arrays need allow_pickle, which the cache never gives
        FrameCache.load(planted)
    assert not marker.exists()
    # the training path treats it as no cache at all: rendered again, and the planted file replaced
    from reco.data.training import load_or_render
    from reco.model.config import load_config

    cfg = load_config("tiny")
    frames = load_or_render(planted, cfg.data, 2, (64, 48), seed=0)
    assert len(frames) == 2 and not marker.exists()
    assert len(FrameCache.load(planted)) == 2


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/net/tcp"), reason="reads the listening sockets from /proc/net")
def test_replay_serve_listens_on_loopback_only_and_keeps_serving_after_the_replay(tmp_path, tiny_checkpoint):
    import signal
    import subprocess
    import sys
    import time

    from reco_monitor.rerun_server import RerunServerConfig

    log = Path(__file__).resolve().parent.parent / "recordings" / "calm.mcap"
    ports = {RerunServerConfig.grpc_port, RerunServerConfig.web_port}
    if {p for _, p in _listening_sockets()} & ports:
        pytest.skip(f"ports {sorted(ports)} are taken on this machine")
    code = "from reco_monitor.cli import main; main()"
    proc = subprocess.Popen([sys.executable, "-c", code, "replay", str(log), "--end", "2", "--out", str(tmp_path / "o"),
                             "--checkpoint", str(tiny_checkpoint), "--serve", "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:  # until the replay has finished and the server still serves
            line = proc.stdout.readline()
            lines.append(line)
            if "still serving" in line or proc.poll() is not None:
                break
        assert any("still serving http://127.0.0.1:" in line for line in lines), "".join(lines)
        listening = {(a, p) for a, p in _listening_sockets() if p in ports}
        assert {p for _, p in listening} == ports
        assert all(a == "127.0.0.1" for a, _ in listening), listening
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    assert not {p for _, p in _listening_sockets()} & ports  # the server ended with the command

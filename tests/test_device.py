"""`--device auto|cpu|cuda`: where the network runs.

What is protected: the names resolve as documented (auto: CUDA when available, else the CPU), CUDA without a
GPU is a one-line error for replay and fleet, and on a CPU machine cpu and auto give exactly the outputs of a
replay without the option.
"""

from __future__ import annotations

import json

import pytest
import torch
from click.testing import CliRunner

from reco.device import DeviceError, resolve_device
from reco_monitor.cli import main
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate

SHORT = """
duration_s = 2
fps = 5
seed = 6
site = "intersection-b"
image_size = [320, 180]
[[perturbation]]
kind = "step"
axis = "yaw"
start_s = 1.0
amplitude = 1.0
"""
NO_CUDA = "--device cuda: no CUDA device is available (torch.cuda.is_available() is False)"
#: summary.json fields that depend on the wall clock.
TIMING_KEYS = ("seconds", "frames_per_s", "model_frames_per_s", "estimator_seconds")


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("device") / "short.mcap"
    simulate(parse_scenario(SHORT, "short.toml"), path, jpeg_quality=70)
    return path


def test_names_resolve_to_devices(monkeypatch):
    assert resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(DeviceError) as caught:
        resolve_device("cuda")
    assert str(caught.value) == NO_CUDA
    with pytest.raises(DeviceError, match="unknown device"):
        resolve_device("tpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")


def test_cuda_without_a_gpu_is_a_one_line_error(short_log, tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for command in (["replay", str(short_log), "--out", str(tmp_path / "replay")],
                    ["fleet", str(short_log), "--out", str(tmp_path / "fleet")]):
        result = CliRunner().invoke(main, [*command, "--checkpoint", str(tiny_checkpoint), "--device", "cuda",
                                           "--no-rerun", "-q"])
        assert result.exit_code == 1, result.output
        assert result.output.strip() == f"Error: {NO_CUDA}"
    assert not (tmp_path / "replay").exists() and not (tmp_path / "fleet").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="auto is the GPU here")
def test_cpu_and_auto_give_the_outputs_of_a_replay_without_the_option(short_log, tiny_checkpoint, tmp_path):
    folders = {}
    for name, more in (("default", []), ("cpu", ["--device", "cpu"]), ("auto", ["--device", "auto"])):
        folders[name] = tmp_path / name
        result = CliRunner().invoke(main, ["replay", str(short_log), "--out", str(folders[name]), "--checkpoint",
                                           str(tiny_checkpoint), "--estimator", "homography", "--no-rerun",
                                           "--threads", "1", "-q", *more])
        assert result.exit_code == 0, result.output
    files = sorted(p.name for p in folders["default"].iterdir())
    for name in ("cpu", "auto"):
        assert sorted(p.name for p in folders[name].iterdir()) == files
        for file in files:
            a, b = (folders["default"] / file).read_bytes(), (folders[name] / file).read_bytes()
            if file == "summary.json":
                a, b = ({k: v for k, v in json.loads(x).items() if k not in TIMING_KEYS} for x in (a, b))
            assert a == b, file

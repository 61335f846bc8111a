"""`reco-monitor simulate` and `reco-monitor info`."""

from __future__ import annotations

from pathlib import Path

import pytest
from click.testing import CliRunner

from reco_monitor.cli import main
from reco_monitor.logs import open_log

RECORDINGS = sorted((Path(__file__).resolve().parents[1] / "recordings").glob("*.mcap"))


@pytest.fixture(scope="module")
def calm_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "calm.mcap"
    result = CliRunner().invoke(main, ["simulate", "--preset", "calm", "--image-size", "160x90", "--duration", "2",
                                       "-o", str(out), "-q"])
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output and "20 frames" in result.output
    return out


def test_simulate_help():
    result = CliRunner().invoke(main, ["simulate", "--help"])
    assert result.exit_code == 0
    for option in ("--scenario", "--preset", "--encoding", "--jpeg-quality", "--compression", "--image-size"):
        assert option in result.output
    assert "two-cameras" in result.output


def test_info_on_a_generated_log(calm_log):
    result = CliRunner().invoke(main, ["info", str(calm_log)])
    assert result.exit_code == 0, result.output
    out = result.output
    assert "cam0: 160x90 jpeg, 20 images (10.0 fps)" in out
    assert "MCAP summary used" in out
    assert "height 6.50 m above ground, depression 12.00 deg" in out  # intersection-a
    assert "foxglove.CompressedImage" in out and "foxglove.CameraCalibration" in out
    assert "/ground_truth/cam0/offset" in out and "ground truth: yes (cam0)" in out
    assert "metadata: scenario (calm)" in out


def test_info_says_when_it_scanned(calm_log, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = calm_log.read_bytes()
    cut.write_bytes(data[: len(data) * 3 // 4])
    result = CliRunner().invoke(main, ["info", str(cut)])
    assert result.exit_code == 0, result.output
    assert "whole file was scanned" in result.output
    assert "warning:" in result.output and "truncated" in result.output


def test_info_errors_are_one_line(tmp_path):
    bad = tmp_path / "garbage.mcap"
    bad.write_bytes(b"not an mcap file at all")
    result = CliRunner().invoke(main, ["info", str(bad)])
    assert result.exit_code == 1
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: ") and str(bad) in lines[0]
    assert "Traceback" not in result.output


@pytest.mark.parametrize("encoding", ["json", "ros2"])
def test_simulate_other_encodings_and_options(tmp_path, encoding):
    scenario = tmp_path / "s.toml"
    scenario.write_text('duration_s = 1\nfps = 5\nimage_size = [160, 90]\nsite = "highway-c"\n')
    out = tmp_path / f"s_{encoding}.mcap"
    result = CliRunner().invoke(main, ["simulate", "--scenario", str(scenario), "-o", str(out), "--encoding", encoding,
                                       "--compression", "lz4", "--jpeg-quality", "60", "-q"])
    assert result.exit_code == 0, result.output
    reader = open_log(out)
    assert reader.cameras[0].encoding == encoding
    assert len(list(reader.iter_frames())) == 5
    info = CliRunner().invoke(main, ["info", str(out)])
    assert info.exit_code == 0 and "height 8.00 m" in info.output


def test_simulate_errors(tmp_path):
    runner = CliRunner()
    result = runner.invoke(main, ["simulate", "-o", str(tmp_path / "x.mcap")])
    assert result.exit_code != 0 and "exactly one of --scenario" in result.output
    bad = tmp_path / "bad.toml"
    bad.write_text('duration_s = 1\nfps = 5\n[[perturbation]]\nkind = "step"\naxis = "up"\nstart_s = 0.5\n'
                   'amplitude = 1.0\n')
    result = runner.invoke(main, ["simulate", "--scenario", str(bad), "-o", str(tmp_path / "x.mcap")])
    assert result.exit_code == 1
    assert result.output.strip() == f"Error: {bad}: perturbation[0].axis: unknown axis 'up' (roll|pitch|yaw|tx|ty|tz)"
    assert not (tmp_path / "x.mcap").exists()
    result = runner.invoke(main, ["simulate", "--preset", "calm", "--image-size", "big", "-o", str(tmp_path / "y")])
    assert result.exit_code != 0 and "WIDTHxHEIGHT" in result.output


@pytest.mark.skipif(not RECORDINGS, reason="no bundled recordings")
@pytest.mark.parametrize("recording", RECORDINGS, ids=[p.name for p in RECORDINGS])
def test_info_on_bundled_recordings(recording):
    result = CliRunner().invoke(main, ["info", str(recording)])
    assert result.exit_code == 0, result.output
    assert "MCAP summary used" in result.output and "ground truth: yes" in result.output
    assert "warning" not in result.output
    assert recording.with_suffix(".toml").is_file()  # its scenario beside it
    reader = open_log(recording)
    assert reader.scenario_text == recording.with_suffix(".toml").read_text()

"""`bench replay --image-format jpeg,raw,h264`: one bench log per format, decode and replay speed per format."""

from __future__ import annotations

import json

from click.testing import CliRunner

from reco_monitor.cli import main


def test_bench_replay_measures_each_image_format_on_its_own_log(tiny_checkpoint, tmp_path):
    out = tmp_path / "figures.json"
    result = CliRunner().invoke(main, ["bench", "replay", "--checkpoint", str(tiny_checkpoint), "--size", "160x96",
                                       "--duration", "1", "--no-memory", "--cache", str(tmp_path / "cache"),
                                       "--image-format", "jpeg,raw,h264", "--json", str(out)])
    assert result.exit_code == 0, result.output
    figures = json.loads(out.read_text())["by_format"]
    assert list(figures) == ["jpeg", "raw", "h264"]
    for fmt, row in figures.items():
        assert row["frames"] == 10 and row["every_frame_processed"], fmt
        assert row["decode_fps"] > 0 and row["replay_fps"] > 0
        assert fmt in result.output
    assert figures["raw"]["size_mb"] > figures["jpeg"]["size_mb"]  # uncompressed pixels
    assert len({row["log"] for row in figures.values()}) == 3
    bad = CliRunner().invoke(main, ["bench", "replay", "--image-format", "jpeg,gif", "--no-memory"])
    assert bad.exit_code != 0 and "gif" in bad.output and "Traceback" not in bad.output

"""The replay benchmark runs end to end and its figures hang together (speed itself is not tested here)."""

import pytest

from reco_monitor.bench import bench_log, bench_replay

pytestmark = pytest.mark.slow  # whole replays and forwards, timed


def test_replay_benchmark_reports_ratios_and_cpu_accounting(tiny_checkpoint, tmp_path):
    log = bench_log(tmp_path / "logs", 4.0, (320, 180))
    assert bench_log(tmp_path / "logs", 4.0, (320, 180)) == log  # simulated once, then reused
    figures = bench_replay(log, tiny_checkpoint, batch_size=4, repeats=1, work_dir=tmp_path / "work",
                           precision="fp32", forward_repeats=2, spare_core_repeats=1)
    assert figures["frames"] == 40 and figures["frames_accounted"]
    assert figures["replay_over_forward"] > 0 and figures["soft_over_none"] > 0
    assert figures["cores"] >= 1
    assert figures["forward_cpu_ms_per_frame"] > 0 and figures["replay_cpu_ms_per_frame"] > 0
    # CPU time is this process's own, all threads: no more than every core busy for the whole wall time
    # (a figure read from another process, or from one thread, breaks these)
    replay_wall_ms = 1000.0 / figures["replay_fps"]
    assert figures["replay_cpu_ms_per_frame"] <= figures["cores"] * replay_wall_ms * 1.05
    assert 0 < figures["forward_cores_busy"] <= figures["cores"] * 1.05
    # the bound on the ratio is what the replay's CPU time allows on these cores: the measured ratio is not below it
    assert figures["replay_over_forward"] >= 0.95 * figures["replay_cpu_ms_per_frame"] / figures["cores"] / \
        figures["model_ms_per_frame"]
    assert set(figures["by_estimator"]) == {"fused", "reco"} and figures["estimator"] == "fused"
    assert figures["replay_fps"] == figures["by_estimator"]["fused"]["replay_fps"]
    assert figures["by_estimator"]["fused"]["estimator_ms_per_frame"] > 0  # the homography and the fusion
    assert figures["by_estimator"]["reco"]["estimator_ms_per_frame"] == 0
    if figures["cores"] > 1:  # the network on one thread fewer, the other core left to the per-frame work
        spare = figures["spare_core"]
        assert spare["threads"] == figures["cores"] - 1
        assert spare["forward_fps"] > 0 and spare["replay_fps"] > 0 and spare["replay_over_forward"] > 0
    else:
        assert figures["spare_core"] is None

"""The replay benchmark runs end to end and its figures hang together (speed itself is not tested here)."""

from reco_monitor.bench import bench_log, bench_replay


def test_replay_benchmark_reports_ratios_and_cpu_accounting(tiny_checkpoint, tmp_path):
    log = bench_log(tmp_path / "logs", 4.0, (320, 180))
    assert bench_log(tmp_path / "logs", 4.0, (320, 180)) == log  # simulated once, then reused
    figures = bench_replay(log, tiny_checkpoint, batch_size=4, repeats=1, work_dir=tmp_path / "work",
                           precision="fp32", forward_repeats=2, spare_core_repeats=1)
    assert figures["frames"] == 40 and figures["frames_accounted"]
    assert figures["replay_over_forward"] > 0 and figures["soft_over_none"] > 0
    assert figures["cores"] >= 1
    assert figures["replay_over_forward_floor"] >= 1.0
    assert figures["forward_cpu_ms_per_frame"] > 0 and figures["replay_cpu_ms_per_frame"] > 0
    assert abs(figures["outside_model_cpu_ms_per_frame"]
               - (figures["replay_cpu_ms_per_frame"] - figures["forward_cpu_ms_per_frame"])) < 1e-9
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

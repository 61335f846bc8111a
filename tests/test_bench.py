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


def test_long_logs_repeat_a_few_rendered_frames_at_the_log_rate(tmp_path):
    from reco_monitor.bench import bench_long_log
    from reco_monitor.logs import open_log

    log = bench_long_log(tmp_path, 30.0, fps=2.0, image_size=(160, 96), cycle=7)
    assert bench_long_log(tmp_path, 30.0, fps=2.0, image_size=(160, 96), cycle=7) == log  # written once
    frames = list(open_log(log).iter_frames())
    assert len(frames) == 60 and all(f.usable for f in frames)
    assert [round(f.t_s, 3) for f in frames[:3]] == [0.0, 0.5, 1.0]
    assert frames[0].data == frames[7].data and frames[0].data != frames[1].data


def test_memory_benchmark_replays_each_log_in_its_own_process(tiny_checkpoint, tmp_path):
    from reco_monitor.bench import bench_memory

    figures = bench_memory(tmp_path, (10.0, 40.0), fps=2.0, image_size=(160, 96), sample_hz=1.0,
                           checkpoint=tiny_checkpoint)
    assert [r["frames"] for r in figures["runs"]] == [20, 80] and all(r["frames_accounted"] for r in figures["runs"])
    assert figures["ratio"] == figures["runs"][1]["peak_mb"] / figures["runs"][0]["peak_mb"] > 0


def test_day_benchmark_solves_for_the_costs_and_compares_verdicts(tiny_checkpoint, tmp_path):
    from reco_monitor.bench import bench_day

    log = bench_log(tmp_path / "logs", 20.0, (160, 96))
    figures = bench_day(log, tiny_checkpoint, sample_hz=1.0, work_dir=tmp_path / "work", batch_size=4)
    runs = figures["runs"]
    assert (runs["full"]["messages"], runs["full"]["processed"]) == (200, 200)
    assert runs["sampled"]["processed"] == 20 and runs["sampled_half"]["processed"] == 10
    assert runs["sampled_sparse"]["processed"] == 5 and runs["sampled_sparse"]["messages"] == 200
    assert runs["sampled_half"]["messages"] in (100, 101)
    assert figures["day_messages"] == pytest.approx(864_000, rel=0.01) and figures["day_processed"] == 86_400
    for clock, costs in figures["costs"].items():  # the three sampled replays are what the solved costs give back
        for name, run in runs.items():
            if name == "full":  # its frames cost what a full-rate replay's do: not one of the equations
                continue
            skipped = run["messages"] - run["processed"]
            modelled = costs["fixed_s"] + (run["processed"] * costs["per_processed_ms"]
                                           + skipped * costs["per_skipped_ms"]) / 1000
            assert modelled == pytest.approx(run[clock], rel=1e-6, abs=1e-6)
    camera = figures["cameras"]["cam0"]
    assert len(camera["verdict"]) == 2 and set(camera) >= {"same_verdict", "levels_within_tolerance", "onset_within"}

"""Benchmarks: measured figures returned as plain dicts (the CLI prints them)."""

from __future__ import annotations

import platform
import time

import torch

from reco.data.synthetic import SITES, SLOPED_SITES, SyntheticWorld

__all__ = ["machine_description", "bench_render", "bench_image_formats"]


def machine_description() -> str:
    return f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads, python {platform.python_version()}"


def bench_render(image_size: tuple[int, int], frames: int = 100, seed: int = 0, sloped: bool = False) -> list[dict]:
    """Rendering speed of every bundled site at ``image_size`` (one core, steady state: the ground texture is warm);
    ``sloped``: each flat site followed by its sloped sibling (``<name>-sloped``, the ground ray-cast)."""
    rows = []
    names = [n for flat in SITES for n in (flat, flat + "-sloped") if n in SITES or n in SLOPED_SITES]
    for name in names if sloped else SITES:
        world = SyntheticWorld(name, image_size=image_size, seed=seed)
        world.render(0.0)  # paints and caches the site's ground texture
        objects = 0
        start = time.perf_counter()
        for i in range(frames):
            objects += world.render(0.1 * (i + 1)).num_objects
        elapsed = time.perf_counter() - start
        rows.append({"site": name, "frames": frames, "fps": frames / elapsed, "objects_per_frame": objects / frames})
    return rows


# ----------------------------------------------------------------------------- replay benchmarks

BENCH_SCENARIO = """
name = "bench"
description = "Benchmark log: traffic, per-frame vibration, a yaw ramp."
duration_s = {duration_s}
fps = 10
seed = 21
site = "intersection-a"
image_size = [{width}, {height}]
[[perturbation]]
kind = "ramp"
axis = "yaw"
start_s = {ramp_start}
end_s = {ramp_end}
amplitude = 1.0
[noise]
axes = ["pitch", "yaw", "tz"]
sigma = [0.02, 0.02, 0.003]
"""


def bench_log(folder, duration_s: float, image_size: tuple[int, int], progress=None, image_format: str = "jpeg"):
    """A cached simulated log for the benchmarks (made once, reused); ``image_format`` as in ``simulate``."""
    from pathlib import Path

    from reco_monitor.scenario import parse_scenario
    from reco_monitor.simulate import simulate

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    suffix = "" if image_format == "jpeg" else f"-{image_format}"
    path = folder / f"bench-{int(duration_s)}s-{image_size[0]}x{image_size[1]}{suffix}.mcap"
    if not path.exists():
        text = BENCH_SCENARIO.format(duration_s=duration_s, width=image_size[0], height=image_size[1],
                                     ramp_start=duration_s * 0.4, ramp_end=duration_s * 0.6)
        tmp = path.with_suffix(".tmp.mcap")
        simulate(parse_scenario(text, "bench.toml"), tmp, progress=progress, image_format=image_format)
        tmp.replace(path)
    return path


def bench_image_formats(logs: dict, checkpoint=None, batch_size: int = 8, repeats: int = 1,
                        precision: str = "auto") -> dict:
    """Replay speed per image format: ``logs`` maps a format ("jpeg", "raw", "h264", ...) to a bench log of the
    same scenario in it. Per format: the log's size (MB), the decode stage alone (the replay's reader and
    decode thread, at the reduced size the network needs; frames/s on one thread) and the full replay with
    the default estimator, without Rerun (frames/s, fastest of ``repeats``)."""
    from pathlib import Path

    from reco_monitor.logs import open_log
    from reco_monitor.monitor import MonitorOptions, monitor_log
    from reco_monitor.replay import ReplayOptions, frame_batches, load_replay_model

    model = load_replay_model(checkpoint, precision=precision)
    target = tuple(model.cfg.image_size)
    rows = {}
    for fmt, log in logs.items():
        start = time.perf_counter()
        frames = sum(len(b) for b in frame_batches(open_log(log).iter_frames(), target, batch_size, 2))
        decode_s = time.perf_counter() - start
        replay_s, accounted = [], True
        for _ in range(repeats):
            start = time.perf_counter()
            result = monitor_log(open_log(log), model, MonitorOptions(ReplayOptions(batch_size=batch_size),
                                                                      maps_every=0))
            replay_s.append(time.perf_counter() - start)
            accounted &= all(c.frames_total == c.frames_processed for c in result.run.cameras.values())
        rows[fmt] = {"log": str(log), "size_mb": Path(log).stat().st_size / 1e6, "frames": frames,
                     "decode_fps": frames / decode_s, "replay_fps": frames / min(replay_s),
                     "every_frame_processed": accounted}
    return {"machine": machine_description(), "precision": model.precision, "by_format": rows}


def _decoded_batches(log, model, batch_size: int):
    """Every frame of ``log`` decoded and resized to the network input, as (images, K, T) batches."""
    import numpy as np

    from reco_monitor.logs import open_log
    from reco_monitor.pipeline import frame_batches

    reader = open_log(log)
    batches = []
    for batch in frame_batches(reader.iter_frames(), tuple(model.cfg.image_size), batch_size, 4):
        ready = [p for p in batch if p.status == "ok"]
        batches.append((torch.from_numpy(np.stack([p.image for p in ready])),
                        torch.from_numpy(np.stack([p.K for p in ready])).float(),
                        torch.from_numpy(np.stack([p.frame.T_nominal for p in ready])).float()))
    return batches


def _forward_seconds(model, batches, variant: str) -> tuple[float, float]:
    """(wall, process CPU) seconds of the forward passes (and decoding to boxes) over ``batches``."""
    start, cpu_start = time.perf_counter(), time.process_time()
    with torch.inference_mode():
        for images, K, T in batches:
            out = model(model.preprocess(images), K, T, variant)
            model.decode(out)
    return time.perf_counter() - start, time.process_time() - cpu_start


def available_cores() -> int:
    """CPU cores this process may run on."""
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def bench_replay(log, checkpoint=None, batch_size: int = 8, repeats: int = 3, work_dir=None,
                 precision: str = "auto", estimators: tuple[str, ...] = ("fused", "reco"),
                 forward_repeats: int = 6, spare_core_repeats: int = 2) -> dict:
    """Model forward alone vs the full replay on the same frames, soft vs none, and the tracker's cost.

    Forward passes of the two variants are interleaved ``forward_repeats`` times and the fastest of each is
    kept, so that a noisy machine still gives meaningful ratios (single passes vary by about 10 % here); the
    full replays run ``repeats`` times each. CPU time (all threads) is kept beside the wall time:
    ``replay_cpu_ms_per_frame / cores`` is as fast as the replay can be on this machine, so
    ``replay_over_forward_floor`` (that bound over the forward's wall time) tells a pipeline that fails to
    overlap its work from one that has run out of cores. The full replay runs once per estimator (the first,
    the default "fused", gives the top-level replay figures; ``by_estimator`` holds each). ``spare_core``
    (None on one core): forward and default replay again with the network on one thread fewer than the
    cores, the other core left to decoding and the per-frame work, fastest of ``spare_core_repeats``.
    """
    import tempfile
    from pathlib import Path

    import numpy as np
    import pandas as pd

    from reco_monitor.monitor import MonitorOptions
    from reco_monitor.outputs import replay_to_dir
    from reco_monitor.replay import ReplayOptions, load_replay_model
    from reco_monitor.rerun_log import RECORDING_FILE, RerunSink
    from reco_monitor.tracking import DriftTracker, TrackerConfig

    model = load_replay_model(checkpoint, precision=precision)
    batches = _decoded_batches(log, model, batch_size)
    frames = sum(len(b[0]) for b in batches)
    _forward_seconds(model, batches[:2], "soft")  # warm-up
    soft, none, soft_cpu = [], [], []
    for _ in range(forward_repeats):
        wall_s, cpu_s = _forward_seconds(model, batches, "soft")
        soft.append(wall_s)
        soft_cpu.append(cpu_s)
        none.append(_forward_seconds(model, batches, "none")[0])
    work = Path(work_dir or tempfile.mkdtemp(prefix="reco-bench-"))

    def timed_replay(out: Path, options: MonitorOptions) -> tuple[float, float, dict]:
        """(wall s, process CPU s, summary) of one whole replay of ``log`` into ``out``, with Rerun."""
        start, cpu_start = time.perf_counter(), time.process_time()
        summary = replay_to_dir(Path(log), out, model, options, RerunSink.for_run(out))
        return time.perf_counter() - start, time.process_time() - cpu_start, summary

    model_ms = 1000 * min(soft) / frames
    by_estimator, accounted = {}, True
    for estimator in estimators:
        options = MonitorOptions(ReplayOptions(batch_size=batch_size, estimator=estimator))
        replay_s, replay_cpu, estimator_s = [], [], []
        for i in range(repeats):
            wall_s, cpu_s, summary = timed_replay(work / f"replay-{estimator}-{i}", options)
            replay_s.append(wall_s)
            replay_cpu.append(cpu_s)
            estimator_s.append(summary.get("estimator_seconds", 0.0))
        accounted &= all(c["frames_processed"] + c["frames_skipped"] == c["frames_total"]
                         for c in summary["cameras"].values())
        by_estimator[estimator] = {
            "replay_fps": frames / min(replay_s), "replay_over_forward": min(replay_s) / min(soft),
            "replay_cpu_ms_per_frame": 1000 * min(replay_cpu) / frames,
            "estimator_ms_per_frame": 1000 * min(estimator_s) / frames,
        }
    # With one core left to the rest of the pipeline (the network on cores - 1 threads, forward and replay
    # alike) the per-frame work overlaps the network: what the replay costs on a machine with a core to spare.
    spare = None
    cores = available_cores()
    if cores > 1 and spare_core_repeats > 0:
        threads = torch.get_num_threads()
        torch.set_num_threads(cores - 1)
        try:
            _forward_seconds(model, batches[:2], "soft")
            forward_s = min(_forward_seconds(model, batches, "soft")[0] for _ in range(spare_core_repeats))
            options = MonitorOptions(ReplayOptions(batch_size=batch_size, estimator=estimators[0]))
            replay_s = [timed_replay(work / f"replay-spare-core-{i}", options)[0] for i in range(spare_core_repeats)]
        finally:
            torch.set_num_threads(threads)
        spare = {"threads": cores - 1, "forward_fps": frames / forward_s, "replay_fps": frames / min(replay_s),
                 "replay_over_forward": min(replay_s) / forward_s}
    first = work / f"replay-{estimators[0]}-0"
    estimates = pd.read_parquet(first / "estimates.parquet")
    near = estimates[[c for c in estimates.columns if c.startswith("near_")]].to_numpy()
    far = estimates[[c for c in estimates.columns if c.startswith("far_")]].to_numpy()
    tol = {a: 0.3 for a in ("roll", "pitch", "yaw", "tx", "ty", "tz")}
    start = time.perf_counter()
    DriftTracker.fit(estimates["t_s"].to_numpy(), near, far, TrackerConfig(reference_s=10.0), tol)
    tracker_s = time.perf_counter() - start
    fastest = int(np.argmin(soft))
    forward_cpu_ms = 1000 * soft_cpu[fastest] / frames
    default = by_estimator[estimators[0]]
    replay_cpu_ms = default["replay_cpu_ms_per_frame"]
    return {
        "log": str(log), "frames": frames, "machine": machine_description(),
        "precision": model.precision, "estimator": estimators[0], "by_estimator": by_estimator,
        "forward_soft_fps": frames / min(soft), "forward_none_fps": frames / min(none),
        "soft_over_none": min(soft) / min(none),
        "replay_fps": default["replay_fps"], "replay_over_forward": default["replay_over_forward"],
        "tracker_ms_per_frame": 1000 * tracker_s / len(estimates), "model_ms_per_frame": model_ms,
        "tracker_over_model": (1000 * tracker_s / len(estimates)) / model_ms,
        "cores": cores,
        "forward_cpu_ms_per_frame": forward_cpu_ms, "forward_cores_busy": forward_cpu_ms / model_ms,
        "replay_cpu_ms_per_frame": replay_cpu_ms,
        "outside_model_cpu_ms_per_frame": replay_cpu_ms - forward_cpu_ms,
        "replay_over_forward_floor": max(1.0, replay_cpu_ms / cores / model_ms),
        "frames_accounted": accounted, "spare_core": spare,
        "rrd_mb": float(np.round((first / RECORDING_FILE).stat().st_size / 1e6, 2)),
    }


def peak_memory_mb(log, checkpoint=None, extra_args=(), work_dir=None) -> dict:
    """Peak resident memory of a whole ``reco-monitor replay`` of ``log`` in a fresh process (MB); its outputs
    go to a new folder in ``work_dir`` (default: the system's temporary folder)."""
    import json
    import subprocess
    import sys
    import tempfile
    from pathlib import Path

    if work_dir is not None:
        Path(work_dir).mkdir(parents=True, exist_ok=True)
    out = tempfile.mkdtemp(prefix="reco-bench-mem-", dir=work_dir)
    args = ["replay", str(log), "--out", out, "-q", *extra_args]
    if checkpoint:
        args += ["--checkpoint", str(checkpoint)]
    # The peak of this process's own memory: VmHWM (Linux). ru_maxrss would report the benchmark process's
    # resident size instead, whenever that is larger: Linux carries it over the fork and exec of the child.
    code = ("import json, resource, sys\n"
            "from reco_monitor.cli import main\n"
            "def peak_kb():\n"
            "    try:\n"
            "        for line in open('/proc/self/status'):\n"
            "            if line.startswith('VmHWM:'):\n"
            "                return int(line.split()[1])\n"
            "    except OSError:\n"
            "        pass\n"
            "    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
            "try:\n"
            f"    main({args!r}, standalone_mode=False)\n"
            "finally:\n"
            "    print('PEAK', peak_kb(), flush=True)\n")
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    seconds = time.perf_counter() - start
    peak = [line for line in proc.stdout.splitlines() if line.startswith("PEAK")]
    if proc.returncode != 0 or not peak:
        raise RuntimeError(f"replay of {log} failed: {proc.stderr.strip().splitlines()[-1:]}")
    summary = json.loads((__import__("pathlib").Path(out) / "summary.json").read_text())
    accounted = all(c["frames_processed"] + c["frames_skipped"] + c.get("frames_sampled_out", 0) == c["frames_total"]
                    for c in summary["cameras"].values())
    frames = sum(c["frames_total"] for c in summary["cameras"].values())
    return {"log": str(log), "peak_mb": int(peak[-1].split()[1]) / 1024, "seconds": seconds, "frames": frames,
            "frames_accounted": accounted}


# ----------------------------------------------------------------------------- long logs: memory and camera-days


def bench_long_log(folder, duration_s: float, fps: float = 10.0, image_size: tuple[int, int] = (480, 272),
                   cycle: int = 47, seed: int = 21, progress=None):
    """A cached long log written without rendering every frame (made once, reused).

    ``cycle`` frames (a prime, so that a sampled replay does not see one image over and over) of the bench
    scenario's site are rendered and JPEG-encoded once, at the log's frame spacing, and repeated in that order
    for ``duration_s`` at ``fps``; calibration and transform are published every 10 s, as ``simulate`` does; no
    ground truth and no drift in the images. For what grows with the log's length (rows, tables, trackers,
    the reader), not for verdicts: every processed frame yields its rows, detections and tracker update as a
    rendered one would. A 6-hour log at 10 fps and 480x272 is 216,000 messages, about 5 GB.
    """
    from pathlib import Path

    import cv2
    import numpy as np

    from reco_monitor.logs.writer import LogWriter

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"long-{int(duration_s)}s-{fps:g}fps-{image_size[0]}x{image_size[1]}.mcap"
    if path.exists():
        return path
    world = SyntheticWorld("intersection-a", image_size=image_size, seed=seed)
    jpegs = []
    for i in range(cycle):
        image = world.render(i / fps).image
        jpegs.append(cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 80])[1]
                     .tobytes())
    n = int(round(duration_s * fps))
    base_ns = 1_700_000_000 * 10**9
    republish = max(1, int(round(10.0 * fps)))
    tmp = path.with_suffix(".tmp.mcap")
    with LogWriter(tmp, "protobuf", "zstd") as writer:
        writer.add_camera("cam0", image_size[0], image_size[1], np.asarray(world.K), np.asarray(world.T_nominal))
        for i in range(n):
            t_ns = base_ns + int(round(i * 1e9 / fps))
            if i % republish == 0:
                writer.write_calibration(t_ns, "cam0")
                writer.write_transform(t_ns, ["cam0"])
            writer.write_image("cam0", t_ns, jpegs[i % cycle], "jpeg")
            if progress is not None and (i % 1000 == 0 or i == n - 1):
                progress(i + 1, n)
    tmp.replace(path)
    return path


def bench_memory(folder, durations_s=(600.0, 21600.0), fps: float = 10.0, image_size: tuple[int, int] = (480, 272),
                 sample_hz: float | None = 0.2, rerun: bool = False, checkpoint=None, progress=None,
                 work_dir=None) -> dict:
    """Peak resident memory (the replay process's own VmHWM, :func:`peak_memory_mb`) of whole ``reco-monitor
    replay`` runs of :func:`bench_long_log` logs of each of ``durations_s`` (default 10 minutes and 6 hours),
    at ``sample_hz`` (None: every frame), without Rerun unless ``rerun``; the ratio of the longest to the
    shortest is what the 10 % goal is about."""
    extra = [] if rerun else ["--no-rerun"]
    if sample_hz is not None:
        extra += ["--sample-hz", f"{sample_hz:g}"]
    runs = []
    for duration in durations_s:
        log = bench_long_log(folder, duration, fps, image_size, progress=progress)
        figures = peak_memory_mb(log, checkpoint, extra, work_dir)
        figures.update(duration_s=duration, sample_hz=sample_hz, log_mb=log.stat().st_size / 1e6)
        runs.append(figures)
    return {"machine": machine_description(), "fps": fps, "image_size": list(image_size), "runs": runs,
            "ratio": runs[-1]["peak_mb"] / runs[0]["peak_mb"]}


def _cameras_compared(full: dict, sampled: dict, onset_s: float) -> dict:
    """Per camera: the two summaries' verdicts, drift axes, persistent levels (and whether each axis agrees
    within its tolerance) and onsets (within ``onset_s``)."""
    out = {}
    for name, a in full["cameras"].items():
        b = sampled["cameras"].get(name, {})
        tolerances = a.get("tolerances", {})
        levels = {axis: {"full": a.get("persistent_offset", {}).get(axis),
                         "sampled": b.get("persistent_offset", {}).get(axis), "tolerance": tol}
                  for axis, tol in tolerances.items()}
        for v in levels.values():
            v["within"] = v["full"] is not None and v["sampled"] is not None and \
                abs(v["full"] - v["sampled"]) <= v["tolerance"]
        onsets = (a.get("onset_s"), b.get("onset_s"))
        out[name] = {
            "verdict": (a.get("verdict"), b.get("verdict")), "drift_axes": (a.get("drift_axes"), b.get("drift_axes")),
            "levels": levels, "onset_s": onsets,
            "same_verdict": a.get("verdict") == b.get("verdict") and a.get("drift_axes") == b.get("drift_axes"),
            "levels_within_tolerance": all(v["within"] for v in levels.values()),
            "onset_within": (onsets[0] is None and onsets[1] is None) or (
                None not in onsets and abs(onsets[0] - onsets[1]) <= onset_s),
        }
    return out


def bench_day(log, checkpoint=None, sample_hz: float = 0.2, day_s: float = 86400.0, work_dir=None,
              batch_size: int = 8, onset_s: float = 10.0) -> dict:
    """A camera-day audit at ``sample_hz``, measured on a shorter log and scaled (README, "Benchmarks").

    Four replays of ``log`` (default estimator, no Rerun, in this process after the model is loaded, wall
    and process CPU time each): every frame (the verdicts to compare with); at ``sample_hz``; at ``sample_hz``
    over the first half of the log (``end_s``); and at ``sample_hz / 4``. With F the fixed cost of a replay,
    p the cost of a frame a sampled replay processes and s that of a message it leaves out, the three sampled
    ones give ``F + n p + (N - n) s`` each, solved for F, p and s (a full-rate replay's frames cost another
    p: other batches, other gaps between the estimator's frames, so it is not one of the equations). A day at
    the log's frame rate is ``day_s * fps`` messages, of which a sampled audit processes ``day_s *
    sample_hz``: ``day = F + P p + S s``. ``day_upper`` is the sampled replay scaled as a whole (``day_s /
    duration`` times it, fixed cost included: an upper bound). Wall times on a shared machine are
    pessimistic; CPU time over the cores is the floor. The verdicts of the full and the sampled replay are
    compared camera by camera (:func:`_cameras_compared`).
    """
    import tempfile
    from pathlib import Path

    import numpy as np

    from reco_monitor.monitor import MonitorOptions
    from reco_monitor.outputs import replay_to_dir
    from reco_monitor.replay import ReplayOptions, load_replay_model

    model = load_replay_model(checkpoint)
    work = Path(work_dir or tempfile.mkdtemp(prefix="reco-bench-day-"))
    from reco_monitor.logs import open_log

    duration = open_log(log).duration_s
    runs = {}
    plan = (("full", None, None), ("sampled", sample_hz, None), ("sampled_half", sample_hz, duration / 2),
            ("sampled_sparse", sample_hz / 4, None))
    for name, hz, end_s in plan:
        options = MonitorOptions(ReplayOptions(batch_size=batch_size, sample_hz=hz, end_s=end_s), maps_every=0)
        start, cpu_start = time.perf_counter(), time.process_time()
        summary = replay_to_dir(Path(log), work / name, model, options)
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        cams = summary["cameras"].values()
        runs[name] = {"sample_hz": hz, "end_s": end_s, "wall_s": wall, "cpu_s": cpu, "summary": summary,
                      "messages": sum(c["frames_total"] for c in cams),
                      "processed": sum(c["frames_processed"] for c in cams)}
    fps = runs["full"]["messages"] / max(duration, 1e-9)
    day_messages = day_s * fps
    day_processed = day_s * sample_hz * len(runs["full"]["summary"]["cameras"])
    sampled = [r for name, r in runs.items() if name != "full"]
    rows = [(1.0, r["processed"], r["messages"] - r["processed"]) for r in sampled]
    figures = {}
    for clock in ("wall_s", "cpu_s"):
        F, p, s = np.linalg.solve(np.array(rows, float), np.array([r[clock] for r in sampled], float))
        figures[clock] = {"fixed_s": float(F), "per_processed_ms": 1000 * float(p), "per_skipped_ms": 1000 * float(s),
                          "day_s": float(F + day_processed * p + (day_messages - day_processed) * s),
                          "day_upper_s": runs["sampled"][clock] * day_s / duration}
    return {"log": str(log), "machine": machine_description(), "cores": available_cores(), "duration_s": duration,
            "fps": fps, "sample_hz": sample_hz, "day_messages": day_messages, "day_processed": day_processed,
            "runs": {k: {kk: vv for kk, vv in v.items() if kk != "summary"} for k, v in runs.items()},
            "costs": figures,
            "cameras": _cameras_compared(runs["full"]["summary"], runs["sampled"]["summary"], onset_s)}

"""`reco-monitor`: the command-line face of the tool. Thin: parse, call the library, print."""

from __future__ import annotations

from pathlib import Path

import click

from reco.device import DEVICES
from reco.model.config import PRECISIONS
from reco_monitor import __version__
from reco_monitor.accuracy import MatrixConfig
from reco_monitor.monitor import MonitorOptions
from reco_monitor.replay import ESTIMATORS, ReplayOptions
from reco_monitor.tracking import TrackerConfig

# The options' defaults are the library's config dataclasses' own, read here, never restated.


class UserError(click.ClickException):
    """A one-line error for bad input (no traceback)."""


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="reco-monitor")
def main() -> None:
    """Calibration monitoring for roadside cameras.

    Replays MCAP logs of roadside cameras through the RECO model, tracks how far each camera has moved
    from its calibration (near and far range separately), tells transient jitter from persistent drift,
    and raises recalibration alerts. Start with `reco-monitor simulate --preset drift-yaw -o demo.mcap`
    or `reco-monitor render --help`.
    """


def parse_size(value: str) -> tuple[int, int]:
    """'960x540' -> (960, 540)."""
    try:
        width, height = (int(v) for v in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WIDTHxHEIGHT like 960x540, got {value!r}") from None
    if width < 16 or height < 16:
        raise click.BadParameter(f"image size {value} is too small")
    return width, height


def parse_offset(value: str | None):
    """'yaw_deg=1.5,tz_m=-0.2' -> (6,) degrees/metres."""
    import numpy as np

    from reco.geometry import AXES, AXIS_UNITS

    offset = np.zeros(6)
    if not value:
        return offset
    names = {f"{axis}_{AXIS_UNITS[axis]}": i for i, axis in enumerate(AXES)}
    for part in value.split(","):
        key, _, number = part.partition("=")
        if key.strip() not in names:
            raise click.BadParameter(f"unknown offset component {key!r}; use {', '.join(names)}")
        try:
            offset[names[key.strip()]] = float(number)
        except ValueError:
            raise click.BadParameter(f"{key}: {number!r} is not a number") from None
    return offset


@main.command()
@click.option("--site", default="intersection-a", show_default=True, help="Bundled site name.")
@click.option("--seed", default=0, show_default=True, help="Traffic seed.")
@click.option("--frames", "count", default=4, show_default=True, help="Number of frames (2 s apart).")
@click.option("--size", "size", default="960x540", show_default=True, help="Image size WIDTHxHEIGHT.")
@click.option("--offset", default=None, help="True camera offset, e.g. 'yaw_deg=1.0,tz_m=-0.3'.")
@click.option("-o", "--out", "out_dir", type=click.Path(file_okay=False), default="previews", show_default=True)
def render(site: str, seed: int, count: int, size: str, offset: str | None, out_dir: str) -> None:
    """Render synthetic frames with their 3D boxes (and 2D boxes) drawn, to PNG files."""
    from pathlib import Path

    import cv2

    from reco.data.synthetic import SITES, SLOPED_SITES
    from reco_monitor.preview import render_previews

    if site not in SITES and site not in SLOPED_SITES:
        raise UserError(f"unknown site {site!r}; bundled sites: {', '.join(SITES)} (and their -sloped variants)")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for i, (sample, picture) in enumerate(render_previews(site, seed, count, parse_size(size), 2.0, parse_offset(offset))):
        path = out / f"{site}_{seed}_{i:03d}.png"
        cv2.imwrite(str(path), cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))
        click.echo(f"{path}  t={sample.timestamp_s:.1f}s  objects={sample.num_objects}")


@main.group()
def bench() -> None:
    """Benchmarks that print measured figures (not tests)."""


@bench.command("render")
@click.option("--size", "size", default="480x272", show_default=True, help="Image size WIDTHxHEIGHT.")
@click.option("--frames", default=100, show_default=True, help="Frames per site.")
@click.option("--sloped", is_flag=True, help="Also each site's sloped sibling (<name>-sloped: ground ray-cast).")
def bench_render_cmd(size: str, frames: int, sloped: bool) -> None:
    """Synthetic rendering speed per bundled site (frames/s on one core)."""
    import torch

    from reco_monitor.bench import bench_render, machine_description

    torch.set_num_threads(1)
    rows = bench_render(parse_size(size), frames, sloped=sloped)
    click.echo(f"render benchmark at {size}, {frames} frames per site ({machine_description()})")
    click.echo(f"{'site':<22} {'frames/s':>9} {'objects/frame':>14}")
    for row in rows:
        click.echo(f"{row['site']:<22} {row['fps']:>9.1f} {row['objects_per_frame']:>14.1f}")
    for label, group in (("mean", rows), ("mean flat", [r for r in rows if not r["site"].endswith("-sloped")]),
                         ("mean sloped", [r for r in rows if r["site"].endswith("-sloped")])):
        if group and (label == "mean" or sloped):
            click.echo(f"{label:<22} {sum(r['fps'] for r in group) / len(group):>9.1f}")


@bench.command("replay")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Default: the bundled model.")
@click.option("--size", default="1920x1080", show_default=True, help="Image size of the benchmark log.")
@click.option("--duration", "duration_s", default=60.0, show_default=True, help="Benchmark log length, seconds.")
@click.option("--memory/--no-memory", default=True, show_default=True,
              help="Also measure peak memory of whole replays of a 1-minute and a 10-minute log (480x272).")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None,
              help="Where the simulated benchmark logs are kept (default: ~/.cache/reco-monitor/bench).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="Also write the figures here.")
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
              help="As in reco-monitor replay.")
@click.option("--image-format", "image_formats", default="jpeg", show_default=True,
              help="Comma-separated image formats (jpeg, png, raw, h264, h265): with more than JPEG, a bench log is "
                   "simulated per format and the decode stage and replay are measured per format instead.")
def bench_replay_cmd(checkpoint, size, duration_s, memory, cache_dir, json_path, precision, image_formats) -> None:
    """Replay speed and memory, as ratios measured in one run.

    Model forward alone vs the full replay on the same frames (goal <= 1.2), soft vs none forward time
    (goal <= 1.05), replay frames/s (goal >= 25 for 1920x1080 JPEG on 2 cores), tracker cost per frame, and
    peak memory of a 1-minute vs a 10-minute log (goal: within 10 %). CPU time per frame is printed beside:
    the replay's CPU spread over every core bounds how close to the forward it can get on this machine.
    The forward and the replay are measured again with the network on one thread fewer than the cores,
    which leaves a core to decoding and the per-frame work (what a machine with a core to spare sees).
    """
    import json
    import sys

    from tqdm import tqdm

    from reco_monitor.bench import bench_log, bench_replay, machine_description, peak_memory_mb

    folder = Path(cache_dir or Path.home() / ".cache" / "reco-monitor" / "bench")

    def make(duration: float, image_size: tuple[int, int], image_format: str = "jpeg") -> Path:
        bar = tqdm(desc=f"simulate {duration:g} s {image_size[0]}x{image_size[1]} {image_format}", unit="frame",
                   disable=not sys.stderr.isatty())

        def progress(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()

        try:
            return bench_log(folder, duration, image_size, progress, image_format)
        finally:
            bar.close()

    formats = [f.strip() for f in image_formats.split(",") if f.strip()]
    unknown = [f for f in formats if f not in ("jpeg", "png", "raw", "h264", "h265")]
    if unknown or not formats:
        raise UserError(f"--image-format: unknown format {', '.join(unknown) or '(none)'}; use jpeg, png, raw, h264 "
                        f"or h265, separated by commas")
    if formats != ["jpeg"]:
        from reco_monitor.bench import bench_image_formats

        try:
            logs = {fmt: make(duration_s, parse_size(size), fmt) for fmt in formats}
        except ValueError as exc:  # a video format this PyAV build cannot encode
            raise UserError(str(exc)) from None
        figures = bench_image_formats(logs, Path(checkpoint) if checkpoint else None, precision=precision)
        click.echo(f"replay speed by image format, {size}, {duration_s:g} s logs ({figures['precision']} "
                   f"convolutions), {figures['machine']}")
        click.echo(f"  {'format':<8} {'log MB':>8} {'decode (frames/s)':>18} {'replay (frames/s)':>18}")
        for fmt, row in figures["by_format"].items():
            click.echo(f"  {fmt:<8} {row['size_mb']:>8.1f} {row['decode_fps']:>18.1f} {row['replay_fps']:>18.1f}"
                       + ("" if row["every_frame_processed"] else "   (frames skipped!)"))
        if json_path:
            Path(json_path).write_text(json.dumps(figures, indent=2))
        return
    log = make(duration_s, parse_size(size))
    figures = bench_replay(log, Path(checkpoint) if checkpoint else None, precision=precision)
    click.echo(f"replay benchmark on {log.name} ({figures['frames']} frames, {figures['precision']} convolutions), "
               f"{machine_description()}")
    rows = [("model forward, soft (frames/s)", f"{figures['forward_soft_fps']:.1f}", ""),
            ("model forward, none (frames/s)", f"{figures['forward_none_fps']:.1f}", ""),
            ("soft / none forward time", f"{figures['soft_over_none']:.3f}", "<= 1.05"),
            (f"full replay, {figures['estimator']} (frames/s)", f"{figures['replay_fps']:.1f}", ">= 25"),
            (f"replay / forward time, {figures['estimator']}", f"{figures['replay_over_forward']:.3f}", "<= 1.2"),
            (f"  bound on {figures['cores']} cores (replay CPU)", f"{figures['replay_over_forward_floor']:.3f}", ""),
            ("forward CPU (ms/frame, cores busy)",
             f"{figures['forward_cpu_ms_per_frame']:.1f} {figures['forward_cores_busy']:.2f}", ""),
            ("replay CPU outside the model (ms/frame)", f"{figures['outside_model_cpu_ms_per_frame']:.1f}", ""),
            *[row for name, e in list(figures["by_estimator"].items())[1:] for row in (
                (f"full replay, {name} (frames/s)", f"{e['replay_fps']:.1f}", ""),
                (f"replay / forward time, {name}", f"{e['replay_over_forward']:.3f}", ""))],
            *[(f"{name} estimator (ms/frame)", f"{e['estimator_ms_per_frame']:.1f}", "")
              for name, e in figures["by_estimator"].items() if e["estimator_ms_per_frame"] > 0],
            *([] if figures["spare_core"] is None else [
                (f"one core left free (network on {figures['spare_core']['threads']} thread(s)): forward, "
                 f"replay (frames/s)",
                 f"{figures['spare_core']['forward_fps']:.1f} {figures['spare_core']['replay_fps']:.1f}", ""),
                ("  replay / forward time, one core left free",
                 f"{figures['spare_core']['replay_over_forward']:.3f}", "")]),
            ("tracker (ms/frame)", f"{figures['tracker_ms_per_frame']:.3f}", ""),
            ("tracker / model time", f"{figures['tracker_over_model']:.4f}", "negligible"),
            ("every frame accounted for", str(figures["frames_accounted"]), "True")]
    if memory:
        extra = ("--precision", precision)
        short = peak_memory_mb(make(60.0, (480, 272)), checkpoint, extra)
        long = peak_memory_mb(make(600.0, (480, 272)), checkpoint, extra)
        figures["memory"] = {"1min": short, "10min": long, "ratio": long["peak_mb"] / short["peak_mb"]}
        rows += [("peak memory, 1-min log (MB)", f"{short['peak_mb']:.0f}", ""),
                 ("peak memory, 10-min log (MB)", f"{long['peak_mb']:.0f}", ""),
                 ("10-min / 1-min peak memory", f"{figures['memory']['ratio']:.3f}", "<= 1.10")]
    for name, value, goal in rows:
        click.echo(f"  {name:<40} {value:>10}   {goal}")
    if json_path:
        Path(json_path).write_text(json.dumps(figures, indent=2))


@bench.command("soak")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Default: the bundled model.")
@click.option("--minutes", default=30.0, show_default=True, help="Length of the simulated log.")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None)
def bench_soak_cmd(checkpoint, minutes, cache_dir) -> None:
    """A long simulated log (480x272) replayed end to end: peak memory vs a 1-minute log, every frame accounted."""
    from reco_monitor.bench import bench_log, peak_memory_mb

    folder = Path(cache_dir or Path.home() / ".cache" / "reco-monitor" / "bench")
    short = peak_memory_mb(bench_log(folder, 60.0, (480, 272)), checkpoint)
    long = peak_memory_mb(bench_log(folder, minutes * 60.0, (480, 272)), checkpoint)
    click.echo(f"  1-min log: {short['frames']} frames in {short['seconds']:.0f} s, peak {short['peak_mb']:.0f} MB, "
               f"accounted {short['frames_accounted']}")
    click.echo(f"  {minutes:g}-min log: {long['frames']} frames in {long['seconds']:.0f} s, peak {long['peak_mb']:.0f} MB, "
               f"accounted {long['frames_accounted']}")
    click.echo(f"  peak memory ratio {long['peak_mb'] / short['peak_mb']:.3f} (goal <= 1.10)")


@bench.command("memory")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Default: the bundled model.")
@click.option("--hours", default=6.0, show_default=True, help="Length of the long log (the short one: 10 min).")
@click.option("--fps", default=10.0, show_default=True, help="Frame rate of both logs.")
@click.option("--size", default="480x272", show_default=True, help="Image size of both logs.")
@click.option("--sample-hz", "sample_hz", type=float, default=0.2, show_default=True,
              help="Replay both at this rate (0: every frame).")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None)
@click.option("--work", "work_dir", type=click.Path(file_okay=False), default=None,
              help="Where the replays write their outputs (default: the system's temporary folder).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="Also write the figures here.")
def bench_memory_cmd(checkpoint, hours, fps, size, sample_hz, cache_dir, work_dir, json_path) -> None:
    """Peak memory of a replay of a long log against a 10-minute one (goal: within 10 %).

    Both logs repeat a few rendered frames (reco_monitor.bench.bench_long_log: what grows with the log's
    length is measured, not the verdicts); each replay runs in a fresh process without Rerun and reports its
    own peak resident size (VmHWM)."""
    import json

    from reco_monitor.bench import bench_memory

    folder = Path(cache_dir or Path.home() / ".cache" / "reco-monitor" / "bench")
    figures = bench_memory(folder, (600.0, hours * 3600.0), fps, parse_size(size), sample_hz or None, False, checkpoint,
                           work_dir=work_dir)
    for run in figures["runs"]:
        click.echo(f"  {run['duration_s'] / 60:g}-min log ({run['frames']} messages, {run['log_mb']:.0f} MB): peak "
                   f"{run['peak_mb']:.0f} MB in {run['seconds']:.0f} s, accounted {run['frames_accounted']}")
    click.echo(f"  peak memory ratio {figures['ratio']:.3f} (goal <= 1.10)")
    if json_path:
        Path(json_path).write_text(json.dumps(figures, indent=2))


@bench.command("day")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None, help="Default: the bundled model.")
@click.option("--minutes", default=10.0, show_default=True, help="Length of the measured log (10 fps, a yaw ramp).")
@click.option("--size", default="480x272", show_default=True, help="Image size of the measured log.")
@click.option("--sample-hz", "sample_hz", type=float, default=0.2, show_default=True, help="The audit's rate.")
@click.option("--cache", "cache_dir", type=click.Path(file_okay=False), default=None)
@click.option("--work", "work_dir", type=click.Path(file_okay=False), default=None,
              help="Where the replays write their outputs (default: a new temporary folder).")
@click.option("--json", "json_path", type=click.Path(dir_okay=False), default=None, help="Also write the figures here.")
def bench_day_cmd(checkpoint, minutes, size, sample_hz, cache_dir, work_dir, json_path) -> None:
    """One camera-day at 10 fps audited at --sample-hz, measured on a shorter log and scaled (goal: < 20 min).

    Replays the log at every frame, at --sample-hz, at --sample-hz over its first half and at a quarter of
    --sample-hz; solves the three sampled replays for the fixed cost, the cost per processed frame and per
    message left out, scales them to 864,000 messages, and compares the sampled replay's verdicts, levels and
    onsets with the full-rate one's (reco_monitor.bench.bench_day)."""
    import json

    from reco_monitor.bench import bench_day, bench_log

    folder = Path(cache_dir or Path.home() / ".cache" / "reco-monitor" / "bench")
    figures = bench_day(bench_log(folder, minutes * 60.0, parse_size(size)), checkpoint, sample_hz, work_dir=work_dir)
    click.echo(f"camera-day benchmark on {Path(figures['log']).name}, {figures['machine']}, {figures['cores']} cores")
    for name, run in figures["runs"].items():
        click.echo(f"  {name:<14} {run['messages']:>7} messages, {run['processed']:>6} processed: wall "
                   f"{run['wall_s']:7.1f} s, CPU {run['cpu_s']:7.1f} s")
    for clock, c in figures["costs"].items():
        click.echo(f"  {clock[:-2]:<5} fixed {c['fixed_s']:.1f} s, {c['per_processed_ms']:.1f} ms per processed frame, "
                   f"{c['per_skipped_ms']:.3f} ms per message left out -> a day ({figures['day_messages']:.0f} "
                   f"messages, {figures['day_processed']:.0f} processed): {c['day_s'] / 60:.1f} min "
                   f"(the sampled replay scaled whole: {c['day_upper_s'] / 60:.1f} min)")
    for camera, c in figures["cameras"].items():
        click.echo(f"  {camera}: verdict {c['verdict'][0]} / {c['verdict'][1]} (axes {c['drift_axes'][0]} / "
                   f"{c['drift_axes'][1]}), levels within tolerance {c['levels_within_tolerance']}, onset "
                   f"{c['onset_s'][0]} / {c['onset_s'][1]} s (within 10 s: {c['onset_within']})")
    if json_path:
        Path(json_path).write_text(json.dumps(figures, indent=2, default=str))


def _preset_names() -> list[str]:
    from reco_monitor.scenario import list_presets

    return list_presets()


@main.command()
@click.option("--scenario", "scenario_path", type=click.Path(dir_okay=False), help="Scenario TOML file.")
@click.option("--preset", type=click.Choice(_preset_names()), help="A bundled scenario instead of a file.")
@click.option("-o", "--out", "out_path", required=True, type=click.Path(dir_okay=False), help="Output .mcap log.")
@click.option("--encoding", type=click.Choice(["protobuf", "json", "ros2"]), default="protobuf", show_default=True,
              help="Message encoding: Foxglove protobuf schemas, Foxglove JSON, or ROS 2 CDR.")
@click.option("--compression", type=click.Choice(["zstd", "lz4", "none"]), default="zstd", show_default=True,
              help="MCAP chunk compression.")
@click.option("--jpeg-quality", type=click.IntRange(1, 100), default=80, show_default=True, help="JPEG quality.")
@click.option("--image-format", type=click.Choice(["jpeg", "png", "raw", "h264", "h265"]), default="jpeg",
              show_default=True, help="Images: JPEG/PNG, uncompressed rgb8 (RawImage / sensor_msgs Image), or "
              "H.264/H.265 video (CompressedVideo, a keyframe every second).")
@click.option("--image-size", default=None, help="Override the scenario's image size, WIDTHxHEIGHT.")
@click.option("--duration", "duration_s", type=float, default=None, help="Override the scenario's duration, seconds.")
@click.option("--seed", type=int, default=None, help="Override the scenario's seed.")
@click.option("--republish", "republish_s", type=float, default=10.0, show_default=True,
              help="Republish calibration and transforms every this many seconds (0: only at start and changes).")
@click.option("--bag-folder", is_flag=True,
              help="Write a ROS 2 bag folder (metadata.yaml and <name>_0.mcap) at --out; needs --encoding ros2.")
@click.option("--transform-chain", type=click.Choice(["direct", "mount"]), default="direct", show_default=True,
              help="Publish each camera's extrinsic directly (ego -> camera) or as ego -> <camera>_mount -> camera.")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def simulate(scenario_path: str | None, preset: str | None, out_path: str, encoding: str, compression: str,
             jpeg_quality: int, image_format: str, image_size: str | None, duration_s: float | None,
             seed: int | None, republish_s: float, bag_folder: bool, transform_chain: str, quiet: bool) -> None:
    """Render a scenario of scripted calibration faults into an MCAP log with ground truth.

    Images are rendered at the true (perturbed) pose; the calibration and transform topics carry the
    nominal calibration, as a real roadside unit would. Ground truth (true offset per frame, episode
    labels, 3D boxes) goes on /ground_truth/<camera>/... topics; the scenario is stored in the metadata.
    Presets: calm, jitter, drift-yaw, drift-z, remount-step, mixed, two-cameras.
    """
    import sys

    from tqdm import tqdm

    from reco_monitor.scenario import ScenarioError, load_preset, load_scenario
    from reco_monitor.simulate import simulate as run_simulation

    if (scenario_path is None) == (preset is None):
        raise UserError("give exactly one of --scenario FILE or --preset NAME")
    if bag_folder and encoding != "ros2":
        raise UserError("--bag-folder writes a ROS 2 bag: give --encoding ros2")
    if bag_folder and Path(out_path).exists():
        raise UserError(f"{out_path}: already exists; a bag folder is not overwritten")
    try:
        scenario = load_scenario(scenario_path) if scenario_path else load_preset(preset)
        if image_size or duration_s is not None or seed is not None:
            scenario = scenario.with_overrides(image_size=parse_size(image_size) if image_size else None,
                                               duration_s=duration_s, seed=seed)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None
    bar = tqdm(total=scenario.n_frames, unit="frame", disable=quiet, file=sys.stderr, desc=scenario.name)

    def progress(done: int, total: int) -> None:
        bar.update(done - bar.n)

    try:
        result = run_simulation(scenario, out_path, encoding=encoding, compression=compression,
                                jpeg_quality=jpeg_quality, image_format=image_format,
                                republish_s=republish_s if republish_s > 0 else None, progress=progress,
                                bag_folder=bag_folder, transform_chain=transform_chain)
    except OSError as exc:
        raise UserError(f"{out_path}: cannot write: {exc.strerror or exc}") from None
    except ValueError as exc:  # e.g. a video format this PyAV build cannot encode
        raise UserError(str(exc)) from None
    finally:
        bar.close()
    cams = ", ".join(result.cameras)
    click.echo(f"wrote {result.path}: {len(result.cameras)} camera(s) ({cams}), {result.frames_per_camera} frames "
               f"each over {scenario.duration_s:g} s, {result.size_bytes / 1e6:.2f} MB ({encoding}, {compression})")


_EGO_FRAME_HELP = ("Frame the cameras' extrinsics are composed from along the transform tree (default: ego, "
                   "else the first of base_link, map, world above the camera).")


@main.command()
@click.argument("log", type=click.Path())
@click.option("--ego-frame", default=None, help=_EGO_FRAME_HELP)
def info(log: str, ego_frame: str | None) -> None:
    """Describe an MCAP log: cameras, topics (schema, message count), duration, image size and format,
    calibration (camera height above ground, depression angle), ground truth. Uses the MCAP summary when
    there is one and says when it had to scan the file."""
    from reco_monitor.logs import LogError, open_log
    from reco_monitor.logs.describe import describe_log

    try:
        reader = open_log(log, ego_frame=ego_frame)
    except LogError as exc:
        raise UserError(str(exc)) from None
    click.echo(describe_log(reader))



# Exit status of `replay --fail-on-alert` when a camera needs recalibration (1: bad input, 2: usage error).
EXIT_RECALIBRATE = 3


def _table_title(summary: dict) -> str:
    """The line above a replay's table: which log (its file name) and which camera(s) the rows are."""
    cameras = list(summary.get("cameras", {}))
    which = f"camera {cameras[0]}" if len(cameras) == 1 else \
        (f"cameras {', '.join(cameras)}" if cameras else "no cameras")
    return f"== log {Path(str(summary.get('log', '?'))).name}: {which} =="


def _print_summary(summary: dict) -> None:
    from reco.geometry import AXES, AXIS_UNITS

    names = [f"{a}_{AXIS_UNITS[a]}" for a in AXES]
    click.echo(_table_title(summary))
    width = max([len("camera"), *(len(n) for n in summary["cameras"])])
    click.echo(f"{'camera':<{width}} {'frames':>7} {'ok':>6} {'skip':>5}  {'verdict':<13} {'onset_s':>7}  "
               + " ".join(f"{n:>14}" for n in names))
    for name, cam in summary["cameras"].items():
        onset = "" if cam.get("onset_s") is None else f"{cam['onset_s']:.1f}"
        level = cam.get("persistent_offset", {})
        sigma = cam.get("persistent_offset_sigma", {})
        cells = []
        for n in names:
            if n in level and level[n] != 0.0:
                cells.append(f"{level[n]:+.2f}±{sigma.get(n, float('nan')):.2f}")
            else:
                cells.append("-")
        click.echo(f"{name:<{width}} {cam['frames_total']:>7} {cam['frames_processed']:>6} {cam['frames_skipped']:>5}  "
                   f"{cam['verdict']:<13} {onset:>7}  " + " ".join(f"{c:>14}" for c in cells))
        pad = " " * width
        if cam.get("verdict_reason"):
            click.echo(f"{pad} unknown: {cam['verdict_reason']}")
        check = cam.get("calibration")
        if check:
            cells = []
            for n in names:
                axis = check["axes"][n]
                shown = "" if axis["value"] is None or axis["sigma"] is None else \
                    f" {axis['value']:+.2f}±{axis['sigma']:.2f}"
                cells.append(f"{n} {axis['status']}{shown}")
            where = f", {check['domain']}" if check.get("domain") else ""
            click.echo(f"{pad} calibration check ({check['source']}{where}): {check['status']}: " + ", ".join(cells)
                       + (f" ({check['reason']})" if check.get("reason") else ""))
        rms = cam.get("jitter_rms")
        if rms:
            click.echo(f"{pad} jitter RMS: " + ", ".join(f"{n} {v:.2f}" for n, v in rms.items()))
        if isinstance(cam.get("jitter"), str):  # a sampled replay: say so rather than look calm
            click.echo(f"{pad} jitter: {cam['jitter']}; sampled out: {cam.get('frames_sampled_out', 0)} frames")
        if cam.get("skipped_by_reason"):
            click.echo(f"{pad} skipped: " + ", ".join(f"{k} {v}" for k, v in cam["skipped_by_reason"].items()))


@main.command()
@click.argument("logs", nargs=-1, type=click.Path(), required=False)
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Model checkpoint (default: the bundled model, reco/checkpoints/default.pt).")
@click.option("--camera", default=None, help="Only this camera (name / frame id).")
@click.option("--topic", default=None, help="Only the camera of this image topic.")
@click.option("--start", "start_s", type=float, default=None, help="Start, seconds from the log start.")
@click.option("--end", "end_s", type=float, default=None, help="End, seconds from the log start.")
@click.option("--out", "out", type=click.Path(file_okay=False), default=None,
              help="Output folder (several logs: one subfolder per log). Default: ./<log name>.monitor")
@click.option("--overwrite", is_flag=True, help="Replace results already in the output folder.")
@click.option("--resume", is_flag=True,
              help="Continue an interrupted run in the same output folder (finished logs are skipped).")
@click.option("--rrd", "rrd_path", type=click.Path(dir_okay=False), default=None,
              help="Rerun recording file (default: recording.rrd in the output folder).")
@click.option("--spawn", is_flag=True, help="Stream to a spawned Rerun viewer (falls back to a file without one).")
@click.option("--connect", "connect_url", default=None, help="Stream to a running viewer, e.g. "
              "rerun+http://127.0.0.1:9876/proxy")
@click.option("--serve", is_flag=True,
              help="Serve the Rerun web viewer (and its gRPC proxy) during the replay and after it, until Ctrl-C; "
                   "prints the URL to open. Listens on --bind.")
@click.option("--bind", "bind", default=None, metavar="ADDRESS",
              help="Address --serve listens on. Default 127.0.0.1 (this machine only); 0.0.0.0 exposes the "
                   "camera images to the network, on purpose.")
@click.option("--no-rerun", is_flag=True, help="No Rerun recording at all.")
@click.option("--maps-every", type=click.IntRange(0), default=MonitorOptions.maps_every, show_default=True,
              help="Log the BEV displacement maps every N frames per camera (0: never).")
@click.option("--reference-s", type=float, default=None,
              help="Reference window in seconds from the start (default: the first minute, or a quarter of a "
                   "log shorter than four minutes).")
@click.option("--reference", "reference_path", type=click.Path(dir_okay=False), default=None,
              help="Take each camera's reference level from an earlier run's summary.json instead.")
@click.option("--baseline", "baseline_dir", type=click.Path(file_okay=False), default=None,
              help="Measure each camera against its baseline (reco-monitor baseline create): a change since the "
                   "baseline's log is a persistent offset from the first frame. A camera without one, or "
                   "recalibrated since, falls back to the in-log reference (the summary says so).")
@click.option("--registry", "registry_path", type=click.Path(dir_okay=False), default=None,
              help="Append every camera's result to this registry (SQLite; see reco-monitor history).")
@click.option("--tolerance-m", type=float, default=TrackerConfig.displacement_m, show_default=True,
              help="Tolerance: metres of ground displacement at --range-m, converted per axis.")
@click.option("--range-m", type=float, default=TrackerConfig.range_m, show_default=True,
              help="Working range for the tolerance.")
@click.option("--hold-s", type=float, default=TrackerConfig.hold_s, show_default=True,
              help="A shift is persistent once it stays beyond tolerance this long.")
@click.option("--batch-size", type=click.IntRange(1), default=ReplayOptions.batch_size, show_default=True,
              help="Frames per network batch.")
@click.option("--threads", type=click.IntRange(1), default=None, help="Torch threads (default: the checkpoint's).")
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
              help="Convolutions in bfloat16 (about 2x faster where the CPU has AMX / AVX-512 BF16; the pose "
                   "heads stay float32) or float32. auto: bfloat16 where native.")
@click.option("--device", type=click.Choice(DEVICES), default=ReplayOptions.device, show_default=True,
              help="Where the network runs: auto is CUDA when a GPU is available, else the CPU (NMS and the "
                   "estimators stay on the CPU).")
@click.option("--sample-hz", type=click.FloatRange(min=0, min_open=True), default=ReplayOptions.sample_hz,
              help="Run the model and the estimators on about this many frames per second per camera; the "
                   "others are not decoded (video: decoded and dropped). Persistent drift is judged as at the "
                   "full rate; jitter is not assessed. Default: every frame.")
@click.option("--score", is_flag=True, help="Score against the log's ground truth (simulated logs) too.")
@click.option("--estimator", type=click.Choice(ESTIMATORS), default=None,
              help="Offsets from RECO alone (fastest; the bundled model confuses pitch and height), from a "
                   "reference-frame homography (RECO's detections mask moving objects), or both fused per "
                   "axis by their uncertainties. Default: fused; reco with --reference.")
@click.option("--fail-on-alert", is_flag=True,
              help=f"Exit with status {EXIT_RECALIBRATE} when any camera needs recalibration.")
@click.option("--ego-frame", default=None, help=_EGO_FRAME_HELP)
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def replay(logs, checkpoint, camera, topic, start_s, end_s, out, overwrite, resume, rrd_path, spawn, connect_url, serve,
           bind, no_rerun, maps_every, reference_s, reference_path, baseline_dir, registry_path, tolerance_m, range_m,
           hold_s, batch_size, threads, precision, device, sample_hz, score, estimator, fail_on_alert, ego_frame,
           quiet) -> None:
    """Replay MCAP logs through RECO and report each camera's calibration health.

    Per camera: healthy, jitter (transient shaking that returns to nominal), drift (a persistent shift
    during the log that needs recalibration, with the corrected extrinsic), miscalibrated (already off its
    calibration when the log began, by the model's absolute check against its measured error card; also with
    the corrected extrinsic) or unknown (too few processed frames to say). With no LOGS, replays the bundled recordings.
    Writes estimates.parquet, tracks.parquet, episodes.csv, alerts.jsonl, summary.json, corrected
    calibrations and a Rerun recording into the output folder. The offsets the tracker follows are, by
    default, RECO's fused with a reference-frame homography (RECO's own offsets are kept beside them);
    those are measured from each camera's first usable frame, RECO's alone (--estimator reco) from the
    calibration; the tracker measures change against its reference level either way. Exit status: 0 when
    it ran (healthy or not), 1 for bad input, 3 with --fail-on-alert when a camera needs recalibration.
    """
    import json
    import sys

    from tqdm import tqdm

    from reco.device import DeviceError, resolve_device
    from reco.model.checkpoint import CheckpointError
    from reco_monitor.logs import LogError
    from reco_monitor.outputs import (FolderLockedError, OutputError, OutputWriteError, plan_runs,
                                      reference_from_summary, replay_to_dir)
    from reco_monitor.replay import load_replay_model
    from reco_monitor.logs.bags import is_bag_folder
    from reco_monitor.rerun_log import RerunSink

    paths = [Path(p) for p in logs] or _bundled_recordings()
    if not paths:
        raise UserError("no logs given and no bundled recordings found")
    for p in paths:
        if not p.exists():
            raise UserError(f"{p}: no such file")
        if p.is_dir() and not is_bag_folder(p):
            raise UserError(f"{p}: is a folder without a metadata.yaml, not a ROS 2 bag; give the .mcap files in it")
    if sum([spawn, connect_url is not None, serve, no_rerun, rrd_path is not None]) > 1:
        raise UserError("give at most one of --rrd, --spawn, --connect, --serve, --no-rerun")
    if bind is not None and not serve:
        raise UserError("--bind is the address of --serve; give --serve too")
    if rrd_path and len(paths) > 1:
        raise UserError("--rrd names one file; with several logs each recording goes into its log's folder")
    if estimator is None:  # an earlier run's reference levels are the model's, measured from the calibration
        estimator = "reco" if reference_path else "fused"
    if reference_path and estimator != "reco":
        raise UserError(f"--reference needs --estimator reco: {estimator} offsets are measured from this log's "
                        "first frame, not from the calibration")
    if reference_path and baseline_dir:
        raise UserError("give --reference or --baseline, not both")
    if baseline_dir and estimator == "reco":
        click.echo("warning: --baseline with --estimator reco compares the model's levels across logs, which "
                   "carry its bias under each log's light and weather (on simulated logs up to 0.6 deg of pitch "
                   "and 0.85 m of height on a healthy camera); the fused default ties the logs by the scenery",
                   err=True)
    try:
        plans = plan_runs(paths, Path(out) if out is not None else None, resume=resume, overwrite=overwrite)
        reference = reference_from_summary(Path(reference_path)) if reference_path else None
    except OutputError as exc:
        raise UserError(str(exc)) from None
    from reco_monitor.baseline import BaselineError, load_baseline
    from reco_monitor.registry import RegistryError, connect, record_summary

    try:
        baseline = load_baseline(Path(baseline_dir)) if baseline_dir else None
        if registry_path:
            connect(Path(registry_path)).close()
    except (BaselineError, RegistryError) as exc:
        raise UserError(str(exc)) from None
    from reco_monitor.logs import open_log

    for p in paths:  # bad logs fail fast, before the model loads
        try:
            open_log(p, camera, topic, start_s, end_s, ego_frame=ego_frame)
        except LogError as exc:
            raise UserError(str(exc)) from None
    try:
        resolve_device(device)  # --device cuda without a GPU: one line, before the model loads
    except DeviceError as exc:
        raise UserError(str(exc)) from None
    try:
        model = load_replay_model(Path(checkpoint) if checkpoint else None, threads=threads, precision=precision,
                                  device=device)
    except (CheckpointError, ValueError) as exc:
        raise UserError(str(exc)) from None
    options = MonitorOptions(
        ReplayOptions(camera=camera, topic=topic, start_s=start_s, end_s=end_s, batch_size=batch_size,
                      estimator=estimator, device=device, sample_hz=sample_hz),
        TrackerConfig(reference_s=reference_s, hold_s=hold_s, displacement_m=tolerance_m, range_m=range_m),
        reference=reference, maps_every=maps_every, ego_frame=ego_frame, baseline=baseline)
    interactive = sys.stderr.isatty() and not quiet
    any_drift = False
    import signal

    def on_sigterm(signum, frame):  # a polite kill: same path as Ctrl-C, nothing half-written
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_sigterm)
    server = _start_server(bind) if serve else None
    for plan in plans:
        path, out_dir = plan.log, plan.out_dir
        if plan.state == "finished":
            click.echo(f"{path}: already finished in {out_dir}, skipped")
            continue
        sink = None if no_rerun else RerunSink.for_run(
            out_dir, Path(rrd_path) if rrd_path else None, spawn=spawn,
            url=server.grpc_url if server is not None else connect_url)
        bar = tqdm(desc=path.name, unit="frame", disable=not interactive, file=sys.stderr)
        last_echo = [0.0]

        def on_progress(done: int, total: int | None) -> None:
            import time

            if interactive:
                bar.total = total
                bar.n = done
                bar.refresh()
            elif not quiet and time.monotonic() - last_echo[0] > 10:
                last_echo[0] = time.monotonic()
                click.echo(f"{path.name}: {done}/{total or '?'} frames", err=True)

        try:
            summary = replay_to_dir(path, out_dir, model, options, sink, path.stem, on_progress,
                                    resume=plan.state == "resume")
        except (LogError, FolderLockedError, OutputWriteError) as exc:  # OutputWriteError: e.g. a full disk
            raise UserError(str(exc)) from None
        except KeyboardInterrupt:
            click.echo(f"\ninterrupted: {out_dir} is marked incomplete (INCOMPLETE.json); run the same command "
                       "with --resume to continue", err=True)
            if server is not None:
                server.stop()
            sys.exit(130)
        finally:
            bar.close()
        fps = summary.get("frames_per_s") or float("nan")
        via = f" ({estimator})"
        click.echo(f"{path}: {summary['duration_s']:.1f} s, {fps:.1f} frames/s{via} -> {out_dir}")
        for warning in summary["warnings"]:
            click.echo(f"warning: {warning}", err=True)
        for cam, entry in summary["cameras"].items():
            if entry.get("baseline"):
                b = entry["baseline"]
                click.echo(f"{cam}: measured against its baseline (epoch {b['epoch']}, from {b['source_log']}"
                           f"{', ' + b['source_start_utc'] if b.get('source_start_utc') else ''})")
            elif entry.get("baseline_fallback"):
                click.echo(f"{cam}: {entry['baseline_fallback']}", err=True)
        if registry_path:
            try:
                record_summary(Path(registry_path), summary, path.stem, str(path.absolute()), str(out_dir.absolute()))
            except RegistryError as exc:
                raise UserError(str(exc)) from None
        _print_summary(summary)
        for cam, files in summary.get("corrected_calibrations", {}).items():
            click.echo(f"{cam}: needs recalibration; corrected extrinsic in {out_dir / files['json']} and "
                       f"{out_dir / files['mcap']}")
        any_drift = any_drift or bool(summary.get("corrected_calibrations"))
        if score:
            if not summary["has_ground_truth"]:
                click.echo(f"{path}: no ground truth to score against", err=True)
            else:
                _score_dir(out_dir)
    if server is not None:
        _serve_until_interrupted(server)
    if fail_on_alert and any_drift:
        sys.exit(EXIT_RECALIBRATE)


def _start_server(bind: str | None):
    """The Rerun web viewer for --serve, listening on ``bind`` (loopback by default)."""
    from reco_monitor.rerun_server import LOOPBACK, RerunServer, RerunServerConfig, RerunServerError, is_loopback

    config = RerunServerConfig(bind=bind or LOOPBACK)
    if not is_loopback(config.bind):
        click.echo(f"warning: --bind {config.bind}: the web viewer (port {config.web_port}) and its gRPC proxy "
                   f"(port {config.grpc_port}) accept anyone who can reach this machine there, and show them the "
                   "camera images of this replay", err=True)
    try:
        server = RerunServer(config).start()
    except RerunServerError as exc:
        raise UserError(f"--serve: {exc}") from None
    import atexit

    atexit.register(server.stop)  # whatever ends the command, the server process ends with it
    click.echo(f"Rerun web viewer: {server.viewer_url}")
    return server


def _serve_until_interrupted(server) -> None:
    click.echo(f"replay finished; still serving {server.viewer_url} (Ctrl-C to stop)")
    try:
        server.wait()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()


def _bundled_recordings() -> list[Path]:
    from reco_monitor.paths import bundled_recordings

    return bundled_recordings()


def _score_dir(out_dir: Path) -> None:
    import json

    from reco_monitor.outputs import atomic_write
    from reco_monitor.scoring import format_score, load_run_dir, score_run

    try:
        estimates, episodes, truth, durations = load_run_dir(out_dir)
    except (OSError, ValueError, KeyError) as exc:
        raise UserError(f"{out_dir}: not a finished replay with ground truth ({exc})") from None
    result = score_run(estimates, episodes, truth, durations)
    atomic_write(out_dir / "score.json", lambda p: p.write_text(json.dumps(result, indent=2)))
    click.echo(format_score(result))
    click.echo(f"wrote {out_dir / 'score.json'}")


@main.command()
@click.argument("run_dir", type=click.Path(file_okay=False))
def score(run_dir: str) -> None:
    """Score a replay's output folder against the log's ground truth (simulated logs).

    Offset error per axis and region (median, p90) and event metrics as in change-point benchmarks: a
    detected episode is a hit when its onset lies within 5 s of a true onset of the same kind on the same
    axis; precision, recall, F1, detection delay, false alarms per hour. Writes score.json.
    """
    _score_dir(Path(run_dir))


def _print_fleet(table) -> None:
    """The fleet table as text: one line per camera; failed jobs with their error."""
    import pandas as pd

    from reco_monitor.replay import DISPLAY_NAMES

    def cell(value, fmt: str) -> str:
        return "-" if value is None or pd.isna(value) else format(value, fmt)

    logs = list(dict.fromkeys(Path(str(p)).name for p in table["log_path"]))
    cameras = int(table["camera"].notna().sum())
    click.echo(f"== fleet: {cameras} camera(s) of {len(logs)} log(s): {', '.join(logs)} ==")
    width = max([len("camera"), *(len(str(c)) for c in table["camera"].fillna("-"))])
    log_width = max([len("log"), *(len(str(c)) for c in table["log"])])
    click.echo(f"{'camera':<{width}} {'log':<{log_width}} {'status':<6} {'verdict':<13} {'frames':>7} {'ok':>6} "
               f"{'alerts':>6} {'onset_s':>7}  " + " ".join(f"{n:>9}" for n in DISPLAY_NAMES))
    for row in table.itertuples(index=False):
        row = row._asdict()
        offsets = []
        for n in DISPLAY_NAMES:
            v = row[f"persistent_{n}"]
            offsets.append("-" if pd.isna(v) or v == 0.0 else f"{v:+.2f}")
        camera = "-" if pd.isna(row["camera"]) else row["camera"]
        verdict = "-" if pd.isna(row["verdict"]) else row["verdict"]
        click.echo(f"{camera:<{width}} {row['log']:<{log_width}} {row['status']:<6} {verdict:<13} "
                   f"{cell(row['frames_total'], 'd'):>7} {cell(row['frames_processed'], 'd'):>6} "
                   f"{cell(row['alerts'], 'd'):>6} {cell(row['onset_s'], '.1f'):>7}  "
                   + " ".join(f"{c:>9}" for c in offsets))
    for row in table[table["status"] == "error"].itertuples(index=False):
        where = "" if pd.isna(row.camera) else f" (camera {row.camera})"
        text = row.error if str(row.error).startswith(str(row.log_path)) else f"{row.log_path}: {row.error}"
        click.echo(f"error{where}: {text}", err=True)


@main.command()
@click.argument("inputs", nargs=-1, required=True, type=click.Path())
@click.option("--out", "out", type=click.Path(file_okay=False), required=True,
              help="Fleet folder: <log>/<camera>/ (or <log>/ with --per-log) per job, fleet_summary.parquet/.csv.")
@click.option("--engine", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: a process pool on this machine; ray: Ray actors (pip install -e .[fleet]).")
@click.option("--workers", type=click.IntRange(1), default=2, show_default=True,
              help="Worker processes / Ray actors, each holding one model.")
@click.option("--address", default=None,
              help="With --engine ray: an existing Ray cluster, e.g. ray://head:10001 (Ray Client, needs "
                   "pip install 'ray[client]') or auto (the cluster this machine belongs to); its nodes need "
                   "reco-monitor and the checkpoint, logs and --out at the same paths. Default: a local Ray "
                   "with --workers CPUs, shut down at the end.")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Model checkpoint (default: the bundled model).")
@click.option("--per-camera/--per-log", default=True, show_default=True,
              help="One job (and one recording.rrd) per camera of each log, or one per log.")
@click.option("--no-rerun", is_flag=True, help="No Rerun recordings.")
@click.option("--overwrite", is_flag=True, help="Replace results already in the fleet folder.")
@click.option("--threads", type=click.IntRange(1), default=1, show_default=True, help="Torch threads per worker.")
@click.option("--estimator", type=click.Choice(ESTIMATORS), default=ReplayOptions.estimator, show_default=True,
              help="As in reco-monitor replay.")
@click.option("--device", type=click.Choice(DEVICES), default=ReplayOptions.device, show_default=True,
              help="As in reco-monitor replay (every worker; on Ray, auto is resolved on each node).")
@click.option("--sample-hz", type=click.FloatRange(min=0, min_open=True), default=ReplayOptions.sample_hz,
              help="As in reco-monitor replay: about this many frames per second per camera.")
@click.option("--ego-frame", default=None, help=_EGO_FRAME_HELP)
@click.option("--baseline", "baseline_dir", type=click.Path(file_okay=False), default=None,
              help="Measure every camera against this baseline folder. Default: per camera, its earliest log (by "
                   "log start time; after a recalibration, the first log with the new calibration) is its "
                   "baseline, and its later logs are measured against it (per-camera jobs).")
@click.option("--registry", "registry_path", type=click.Path(dir_okay=False), default=None,
              help="The registry every job appends to (default: OUT/registry.sqlite); OUT/history.csv and "
                   "OUT/history.parquet are its history of the fleet's cameras.")
@click.option("-q", "--quiet", is_flag=True, help="No line per finished job.")
def fleet(inputs, out, engine, workers, address, checkpoint, per_camera, no_rerun, overwrite, threads,
          estimator, device, sample_hz, ego_frame, baseline_dir, registry_path, quiet) -> None:
    """Replay many logs in parallel and summarise every camera in one table.

    INPUTS are .mcap logs and folders of them. Each job (a camera of a log, or a log with --per-log) is a
    full replay with its own outputs and Rerun recording; all recordings of a log share its recording id, so
    `rerun OUT/<log>/*/recording.rrd` opens them together. Prints the fleet table and writes it to
    OUT/fleet_summary.parquet and OUT/fleet_summary.csv. A log that cannot be read is a row with status
    "error"; the other jobs still run. Each camera's logs are ordered by log start time and measured against
    a baseline (--baseline, else the camera's earliest log); every result is appended to the registry, and
    OUT/history.csv / OUT/history.parquet hold one row per camera and log in time order, so a change between
    logs is a step there, dated between the two logs. Exit status: 0 when the fleet ran (whatever the
    verdicts), 1 for bad input.
    """
    from reco_monitor.fleet import HISTORY_CSV, SUMMARY_CSV, SUMMARY_PARQUET, FleetError, run_fleet

    if address and engine != "ray":
        raise UserError("--address needs --engine ray")

    def on_job_done(result, done: int, total: int) -> None:
        if not quiet:
            state = "ok" if result.error is None else f"error: {result.error}"
            click.echo(f"[{done}/{total}] {result.job.label}: {state} ({result.seconds:.1f} s)", err=True)

    try:
        table = run_fleet([Path(p) for p in inputs], Path(out), Path(checkpoint) if checkpoint else None,
                          engine=engine, workers=workers, address=address, per_camera=per_camera,
                          rerun=not no_rerun, on_job_done=on_job_done, threads=threads, overwrite=overwrite,
                          options=MonitorOptions(ReplayOptions(estimator=estimator, device=device, sample_hz=sample_hz),
                                                 ego_frame=ego_frame),
                          baseline=Path(baseline_dir) if baseline_dir else None,
                          registry=Path(registry_path) if registry_path else None)
    except (FleetError, OSError) as exc:  # OSError: the fleet table could not be written (a full disk)
        raise UserError(str(exc)) from None
    _print_fleet(table)
    failed = int((table["status"] == "error").sum())
    click.echo(f"wrote {Path(out) / SUMMARY_PARQUET}, {Path(out) / SUMMARY_CSV} and {Path(out) / HISTORY_CSV}"
               + (f" ({failed} failed job(s))" if failed else ""))


@main.group()
def baseline() -> None:
    """Baselines: what later audits of each camera compare against (replay --baseline, fleet --baseline)."""


@baseline.command("create")
@click.argument("logs", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--out", "out", type=click.Path(file_okay=False), required=True,
              help="Baseline folder (baseline.json + keyframes/). An existing one is extended: a camera whose "
                   "calibration changed gets the next epoch.")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Model checkpoint (default: the bundled model).")
@click.option("--camera", default=None, help="Only this camera (name / frame id).")
@click.option("--registry", "registry_path", type=click.Path(dir_okay=False), default=None,
              help="Record each camera's baseline epoch in this registry (its epoch numbering wins).")
@click.option("--threads", type=click.IntRange(1), default=None, help="Torch threads (default: the checkpoint's).")
@click.option("--device", type=click.Choice(DEVICES), default=ReplayOptions.device, show_default=True,
              help="As in reco-monitor replay.")
@click.option("--ego-frame", default=None, help=_EGO_FRAME_HELP)
def baseline_create(logs, out, checkpoint, camera, registry_path, threads, device, ego_frame) -> None:
    """Take each camera's baseline from LOGS (healthy ones): a few keyframes of the static scene chosen for
    texture and spread over the log (moving objects masked), RECO's and the homography's levels, the nominal
    extrinsic and fingerprint, the log and its times. A camera in several logs takes the earliest (by log
    start time)."""
    from reco.device import DeviceError, resolve_device
    from reco.model.checkpoint import CheckpointError
    from reco_monitor.baseline import BASELINE_FILE, BaselineError, load_baseline, save_baseline
    from reco_monitor.baseline_create import create_baseline
    from reco_monitor.logs import LogError
    from reco_monitor.registry import RegistryError, record_baseline
    from reco_monitor.replay import load_replay_model

    out_dir = Path(out)
    try:
        existing = load_baseline(out_dir) if (out_dir / BASELINE_FILE).exists() else None
        resolve_device(device)
        model = load_replay_model(Path(checkpoint) if checkpoint else None, threads=threads, device=device)
        made, summaries = create_baseline([Path(p) for p in logs], model, MonitorOptions(
            ReplayOptions(camera=camera, device=device), ego_frame=ego_frame), existing=existing)
        if registry_path:
            for cb in made.cameras.values():
                if existing is None or existing.cameras.get(cb.camera) is not cb:
                    cb.epoch = record_baseline(Path(registry_path), cb.camera, cb.fingerprint, cb.source_log,
                                               cb.source_start_utc, cb.source_end_utc, str(out_dir.absolute()))
        save_baseline(made, out_dir)
    except (BaselineError, RegistryError, LogError, DeviceError, CheckpointError) as exc:
        raise UserError(str(exc)) from None
    for cb in made.cameras.values():
        if existing is not None and existing.cameras.get(cb.camera) is cb:
            continue
        level = cb.model_level["both"]
        click.echo(f"{cb.camera}: epoch {cb.epoch}, {len(cb.keyframes)} keyframe(s) at "
                   + ", ".join(f"{k.t_s:.1f} s" for k in cb.keyframes)
                   + f" from {cb.source_log} ({cb.source_start_utc}); fingerprint {cb.fingerprint}; model level "
                   + ", ".join(f"{a} {v:+.2f}" for a, v in level.items()))
        if cb.source_verdict not in ("healthy", "jitter"):
            click.echo(f"warning: {cb.camera}: its log's verdict is {cb.source_verdict}; a baseline should come "
                       "from a healthy log", err=True)
    click.echo(f"wrote {out_dir / BASELINE_FILE}")


@main.command()
@click.option("--registry", "registry_path", type=click.Path(dir_okay=False, exists=True), required=True,
              help="The registry (replay --registry, fleet).")
@click.option("--since", default=None, help="Only logs starting at or after this ISO 8601 date or time.")
@click.option("--until", default=None, help="Only logs starting before this ISO 8601 date or time.")
@click.option("--camera", default=None, help="Only this camera.")
@click.option("-o", "--out", "out", type=click.Path(dir_okay=False), default=None,
              help="Write the table to this .csv or .parquet (default: print it).")
def history(registry_path, since, until, camera, out) -> None:
    """Each camera's history across logs from the registry: one row per camera and log in time order, with
    its verdict, per-axis level against its baseline (and sigma) and episodes; a change between logs is a step,
    dated between the two logs (changed_after_utc .. start_utc)."""
    from reco_monitor.registry import LEVEL_NAMES, RegistryError, export_history, history_frame

    try:
        table = history_frame(Path(registry_path), since, until, camera)
        if out:
            export_history(table, Path(out))
            click.echo(f"wrote {out} ({len(table)} row(s))")
            return
    except RegistryError as exc:
        raise UserError(str(exc)) from None
    import pandas as pd

    click.echo(f"{'camera':<12} {'log':<16} {'start_utc':<24} {'verdict':<13} " + " ".join(f"{n:>9}" for n in LEVEL_NAMES))
    for row in table.to_dict("records"):
        levels = ["-" if pd.isna(row[n]) or row[n] == 0.0 else f"{row[n]:+.2f}" for n in LEVEL_NAMES]
        click.echo(f"{row['camera']:<12} {row['log']:<16} {str(row['start_utc']):<24} {str(row['verdict']):<13} "
                   + " ".join(f"{v:>9}" for v in levels)
                   + ("" if pd.isna(row["changed_after_utc"]) else f"  changed after {row['changed_after_utc']}"))


@main.command()
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="RECO checkpoint (default: the bundled model, reco/checkpoints/default.pt).")
@click.option("--estimators", default="reco,homography,fused", show_default=True,
              help="Comma-separated estimators to compare.")
@click.option("--out", "out", type=click.Path(file_okay=False), default="compare", show_default=True,
              help="Folder for compare.csv, compare.json, the cached simulated logs (logs/) and every run (runs/).")
@click.option("--scenario", "scenario_paths", multiple=True, type=click.Path(dir_okay=False),
              help="Scenario TOML file (repeatable); default: the bundled comparison scenarios.")
@click.option("--threads", type=click.IntRange(1), default=None, help="Torch threads (default: the checkpoint's).")
@click.option("-q", "--quiet", is_flag=True, help="No progress lines.")
def compare(checkpoint, estimators, out, scenario_paths, threads, quiet) -> None:
    """Replay simulated scenarios with each estimator and print one comparison table.

    Per estimator and axis: offset error (median, p90, after removing each run's reference bias), coverage,
    persistent-drift precision, recall and delay, false alarms per hour and frames/s; then per estimator and
    scenario the persistent-drift F1. Every figure comes from this one run. The bundled scenarios (480x272,
    10 fps, 40 s): yaw-ramp, heavy-traffic, height-step, strong-jitter, low-texture. Simulated logs are
    cached in OUT/logs. Writes OUT/compare.csv and OUT/compare.json.
    """
    import time

    from reco.model.checkpoint import CheckpointError
    from reco_monitor.compare import compare_estimators, format_comparison, write_comparison
    from reco_monitor.scenario import ScenarioError, load_scenario

    names = [e.strip() for e in estimators.split(",") if e.strip()]
    unknown = [e for e in names if e not in ESTIMATORS]
    if unknown or not names:
        raise UserError(f"--estimators: unknown {', '.join(unknown) or '(none given)'}; choose from "
                        f"{', '.join(ESTIMATORS)}")
    scenarios = None
    if scenario_paths:
        try:
            scenarios = [load_scenario(p) for p in scenario_paths]
        except ScenarioError as exc:
            raise UserError(str(exc)) from None
    last = [0.0, ""]

    def on_progress(stage: str, done: int, total: int | None) -> None:
        if quiet:
            return
        now = time.monotonic()
        if stage != last[1] or now - last[0] > 10:
            click.echo(f"{stage}: {done}/{total or '?'} frames", err=True)
            last[0], last[1] = now, stage

    try:
        table = compare_estimators(scenarios, Path(checkpoint) if checkpoint else None, names, Path(out),
                                   on_progress, threads=threads)
    except CheckpointError as exc:
        raise UserError(str(exc)) from None
    except ValueError as exc:
        raise UserError(str(exc)) from None
    click.echo(format_comparison(table))
    csv_path, json_path = write_comparison(table, Path(out))
    click.echo(f"wrote {csv_path} and {json_path}")


@main.command()
@click.argument("recording", type=click.Path(exists=True, dir_okay=False))
@click.option("-o", "--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Folder for the PNGs (one per tab).")
@click.option("--size", default="1600x1000", show_default=True, help="Browser window WIDTHxHEIGHT.")
@click.option("--load-s", default=15.0, show_default=True, help="Seconds given to the viewer to load the recording.")
@click.option("--chromium", default=None, help="Chromium binary (default: chromium on PATH).")
def snapshot(recording: str, out_dir: str, size: str, load_s: float, chromium: str | None) -> None:
    """Screenshot each tab of a replay's RECORDING.rrd as Rerun's web viewer shows it (headless Chromium)."""
    from reco_monitor.snapshot import SnapshotConfig, SnapshotError
    from reco_monitor.snapshot import snapshot as take

    width, height = parse_size(size)
    try:
        paths = take(recording, out_dir, SnapshotConfig(width=width, height=height, load_s=load_s, chromium=chromium))
    except SnapshotError as exc:
        raise UserError(str(exc)) from None
    for path in paths:
        click.echo(f"wrote {path}")
@main.command()
@click.argument("folder", type=click.Path())
@click.option("-o", "--out", "out_path", type=click.Path(dir_okay=False), default="report.html", show_default=True,
              help="The HTML file to write.")
def report(folder: str, out_path: str) -> None:
    """Write one self-contained HTML report of a replay's output FOLDER or a fleet folder.

    Per camera: the verdict, the absolute calibration check with its uncertainty, the offsets over time with
    the tolerance band and the episodes shaded, the BEV compensation and residual maps and a frame with its
    detections (decoded from the log the run names; said so when the log is gone). A fleet adds one sortable
    table of every camera, worst first, and each camera's history. Images are inlined: the file opens
    anywhere, without network access.
    """
    from reco_monitor.outputs import OutputWriteError
    from reco_monitor.report import ReportError, write_report

    try:
        path = write_report(Path(folder), Path(out_path))
    except (ReportError, OutputWriteError) as exc:
        raise UserError(str(exc)) from None
    click.echo(f"wrote {path}")


@main.command()
@click.option("--seed", type=click.IntRange(0), default=0, show_default=True, help="Draws the matrix (a new seed: a new matrix).")
@click.option("--quick", is_flag=True, help="The fixed small subset (one site, 3x-tolerance yaw/pitch/tz steps, a yaw "
              "burst, a calm log): a few minutes.")
@click.option("--estimators", default=ReplayOptions.estimator, show_default=True,
              help="Comma-separated estimators to replay each log with (reco, homography, fused).")
@click.option("--out", "out", type=click.Path(file_okay=False), default="accuracy", show_default=True,
              help="Folder for accuracy_*.csv, accuracy.json and the cached simulated logs (logs/).")
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="RECO checkpoint (default: the bundled model, reco/checkpoints/default.pt).")
@click.option("--random-sites", type=click.IntRange(0), default=None,
              help=f"Random sites beside the bundled ones (default {MatrixConfig.random_sites}; ignored with --quick).")
@click.option("--random-sloped-every", type=click.IntRange(0), default=MatrixConfig.random_sloped_every,
              show_default=True, help="Every N-th random site stands on a randomly drawn sloped ground profile "
              "(grade break at 30-90 m, +-2-8 %); 0: all random sites flat.")
@click.option("--sites", default=None, help="Comma-separated bundled sites, flat or -sloped (intersection-a-sloped, ...; default: the five flat ones; ignored with --quick).")
@click.option("--repeats", type=click.IntRange(1), default=None,
              help=f"Fresh draws (traffic, noise, sign, onset) of every cell (default {MatrixConfig.seeds}).")
@click.option("--fps", type=click.FloatRange(min=1.0), default=None,
              help=f"Frame rate of the simulated logs (default {MatrixConfig.fps:g}).")
@click.option("--threads", type=click.IntRange(1), default=None,
              help="Torch threads per process (default: the checkpoint's with one worker, 1 with several).")
@click.option("--workers", type=click.IntRange(1), default=1, show_default=True,
              help="Processes to spread the logs over, each with its own model and 1 torch thread unless --threads "
              "says otherwise (on 2 cores: 2, about 1.15x faster than one process with 2 threads).")
@click.option("--only", "only", multiple=True, metavar="REGEX",
              help="Only the cases whose name matches (searched; repeatable), e.g. --only random-1 --only "
                   "'step-t[yz]-3x': the cells an earlier run missed, again. Their tables are written as "
                   "OUT/accuracy_only_*, beside the whole matrix's.")
@click.option("--against", "against", type=click.Path(dir_okay=False, exists=True), default=None,
              help="An earlier accuracy_runs.csv of the same seed: print the runs whose goal verdict changed "
                   "since (fixed / broken).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def accuracy(seed, quick, estimators, out, checkpoint, random_sites, random_sloped_every, sites, repeats, fps, threads,
             workers, only, against, quiet) -> None:
    """Generate the accuracy matrix from a seed, replay and score it, print the confusion matrices.

    Every axis x kind (step, ramp, jitter burst) x magnitude (1x and 3x the axis's tolerance at the site) x
    site (bundled and random), plus calm logs and combined changes; 480x272 logs cached in OUT/logs by their
    scenario's hash. Prints true axis x reported axis for persistent and for transient episodes, then per
    cell recall, false episodes on other axes, level and onset error and whether the goals are met. Writes
    OUT/accuracy_confusion.csv, accuracy_cells.csv, accuracy_runs.csv and accuracy.json.
    """
    import dataclasses
    import sys
    import time

    from tqdm import tqdm

    from reco.model.checkpoint import CheckpointError
    from reco_monitor.accuracy import changed_runs, format_matrix, generate_matrix, quick_config, read_runs_table, \
        run_matrix, score_matrix, select_cases, write_matrix

    names = [e.strip() for e in estimators.split(",") if e.strip()]
    unknown = [e for e in names if e not in ESTIMATORS]
    if unknown or not names:
        raise UserError(f"--estimators: unknown {', '.join(unknown) or '(none given)'}; choose from "
                        f"{', '.join(ESTIMATORS)}")
    config = quick_config() if quick else MatrixConfig()
    if not quick and random_sites is not None:
        config = dataclasses.replace(config, random_sites=random_sites)
    if not quick:
        config = dataclasses.replace(config, random_sloped_every=random_sloped_every)
    if not quick and sites:
        config = dataclasses.replace(config, sites=tuple(s.strip() for s in sites.split(",") if s.strip()))
    if fps is not None:
        config = dataclasses.replace(config, fps=fps)
    if repeats is not None:
        config = dataclasses.replace(config, seeds=repeats)
    previous = None
    if against is not None:  # checked before minutes of replay, not after
        try:
            previous = read_runs_table(Path(against))
        except ValueError as exc:
            raise UserError(str(exc)) from None
    try:
        cases = select_cases(generate_matrix(config, seed), only)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    bars: dict = {}

    def on_progress(stage: str, done: int, total: int) -> None:
        if stage not in bars:
            for bar in bars.values():
                bar.close()
            bars[stage] = tqdm(total=total, desc=stage, unit="log" if stage == "simulate" else "run",
                               disable=quiet, file=sys.stderr)
        bars[stage].update(done - bars[stage].n)

    t0 = time.perf_counter()
    try:
        runs = run_matrix(cases, Path(checkpoint) if checkpoint else None, names, Path(out), on_progress,
                          threads=threads, workers=workers)
    except (CheckpointError, ValueError) as exc:
        raise UserError(str(exc)) from None
    finally:
        for bar in bars.values():
            bar.close()
    score = score_matrix(runs, config)
    score.info.update({"seed": seed, "quick": quick, "estimators": names, "checkpoint": checkpoint,
                       "wall_s": round(time.perf_counter() - t0, 1), "logs": len(cases), "only": list(only)})
    click.echo(format_matrix(score))
    if previous is not None:
        changed = changed_runs(score.runs, previous)
        click.echo(f"\nsince {against}: {(changed['change'] == 'fixed').sum()} fixed, "
                   f"{(changed['change'] == 'broken').sum()} broken")
        if len(changed):
            click.echo(changed.to_string(index=False))
    # a subset's tables go beside the whole matrix's (same folder, same cached logs), not over them
    paths = write_matrix(score, Path(out), cases, stem="accuracy_only" if only else "accuracy")
    click.echo(f"{len(cases)} logs x {len(names)} estimator(s) in {score.info['wall_s'] / 60:.1f} min; wrote "
               + ", ".join(str(p) for p in paths))


if __name__ == "__main__":  # pragma: no cover
    main()

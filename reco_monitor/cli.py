"""`reco-monitor`: the command-line face of the tool. Thin: parse, call the library, print."""

from __future__ import annotations

import click

from reco_monitor import __version__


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

    from reco.data.synthetic import SITES
    from reco_monitor.preview import render_previews

    if site not in SITES:
        raise UserError(f"unknown site {site!r}; bundled sites: {', '.join(SITES)}")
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
def bench_render_cmd(size: str, frames: int) -> None:
    """Synthetic rendering speed per bundled site (frames/s on one core)."""
    import torch

    from reco_monitor.bench import bench_render, machine_description

    torch.set_num_threads(1)
    rows = bench_render(parse_size(size), frames)
    click.echo(f"render benchmark at {size}, {frames} frames per site ({machine_description()})")
    click.echo(f"{'site':<16} {'frames/s':>9} {'objects/frame':>14}")
    for row in rows:
        click.echo(f"{row['site']:<16} {row['fps']:>9.1f} {row['objects_per_frame']:>14.1f}")
    mean = sum(r["fps"] for r in rows) / len(rows)
    click.echo(f"{'mean':<16} {mean:>9.1f}")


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
@click.option("--image-format", type=click.Choice(["jpeg", "png"]), default="jpeg", show_default=True)
@click.option("--image-size", default=None, help="Override the scenario's image size, WIDTHxHEIGHT.")
@click.option("--duration", "duration_s", type=float, default=None, help="Override the scenario's duration, seconds.")
@click.option("--seed", type=int, default=None, help="Override the scenario's seed.")
@click.option("--republish", "republish_s", type=float, default=10.0, show_default=True,
              help="Republish calibration and transforms every this many seconds (0: only at start and changes).")
@click.option("-q", "--quiet", is_flag=True, help="No progress bar.")
def simulate(scenario_path: str | None, preset: str | None, out_path: str, encoding: str, compression: str,
             jpeg_quality: int, image_format: str, image_size: str | None, duration_s: float | None,
             seed: int | None, republish_s: float, quiet: bool) -> None:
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
                                republish_s=republish_s if republish_s > 0 else None, progress=progress)
    except OSError as exc:
        raise UserError(f"{out_path}: cannot write: {exc.strerror or exc}") from None
    finally:
        bar.close()
    cams = ", ".join(result.cameras)
    click.echo(f"wrote {result.path}: {len(result.cameras)} camera(s) ({cams}), {result.frames_per_camera} frames "
               f"each over {scenario.duration_s:g} s, {result.size_bytes / 1e6:.2f} MB ({encoding}, {compression})")


@main.command()
@click.argument("log", type=click.Path(dir_okay=False))
def info(log: str) -> None:
    """Describe an MCAP log: cameras, topics (schema, message count), duration, image size and format,
    calibration (camera height above ground, depression angle), ground truth. Uses the MCAP summary when
    there is one and says when it had to scan the file."""
    from reco_monitor.logs import LogError, open_log

    try:
        reader = open_log(log)
    except LogError as exc:
        raise UserError(str(exc)) from None
    click.echo(reader.describe())


if __name__ == "__main__":  # pragma: no cover
    main()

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


if __name__ == "__main__":  # pragma: no cover
    main()

"""`reco`: train and evaluate the RECO model. Thin: parse, call the library, print."""

from __future__ import annotations

import json
from pathlib import Path

import click

from reco import __version__


class UserError(click.ClickException):
    """A one-line error for bad input (no traceback)."""


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="reco")
def main() -> None:
    """Train and evaluate RECO, the region-aware extrinsic-compensation 3D detector for roadside cameras."""


@main.command()
@click.option("--config", "config_name", default="cpu-default", show_default=True,
              help="A bundled config name (cpu-default, tiny, paper-r50) or a TOML file.")
@click.option("--run-dir", type=click.Path(file_okay=False), default=None,
              help="Run folder (default: runs/<config name>). An existing run is resumed.")
@click.option("--fresh", is_flag=True, help="Ignore an existing last.pt and start again.")
@click.option("--max-minutes", type=float, default=None, help="Stop (after a checkpoint) after this many minutes.")
def train(config_name: str, run_dir: str | None, fresh: bool, max_minutes: float | None) -> None:
    """Train a model; checkpoints every few hundred steps and resumes where it stopped."""
    import sys

    from tqdm import tqdm

    from reco.model.config import load_config
    from reco.train import train as run_training

    try:
        cfg = load_config(config_name)
    except ValueError as exc:
        raise UserError(str(exc)) from None
    out = Path(run_dir or Path("runs") / cfg.name)
    interactive = sys.stderr.isatty()
    render_bar = tqdm(total=cfg.data.train_frames, desc="render", unit="frame", disable=not interactive)
    bar = tqdm(total=cfg.train.steps, desc="train", unit="step", disable=not interactive)

    def on_render(done: int, total: int) -> None:
        render_bar.n = done
        render_bar.refresh()
        if not interactive and done % 500 == 0:
            click.echo(f"rendered {done}/{total} frames", err=True)

    def on_progress(p) -> None:
        bar.n = p.step
        bar.set_postfix(loss=f"{p.losses['total']:.3f}", img_s=f"{p.images_per_s:.1f}")
        if not interactive:
            terms = " ".join(f"{k}={v:.4f}" for k, v in p.losses.items())
            click.echo(f"step {p.step}/{p.total} {terms} images/s={p.images_per_s:.1f}", err=True)

    result = run_training(cfg, out, resume=not fresh, on_progress=on_progress, on_render=on_render,
                          max_seconds=None if max_minutes is None else max_minutes * 60)
    bar.close()
    render_bar.close()
    state = "finished" if result["finished"] else "stopped (resume with the same command)"
    click.echo(f"{state} at step {result['step']} in {result['seconds'] / 60:.1f} min: {out}")


if __name__ == "__main__":  # pragma: no cover
    main()

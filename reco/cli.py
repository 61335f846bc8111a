"""`reco`: train and evaluate the RECO model. Thin: parse, call the library, print."""

from __future__ import annotations

import json
from pathlib import Path

import click

from reco import __version__
from reco.device import DEVICES
from reco.model.config import PRECISIONS
from reco.evaluation.kitti import AP_RULES, DEFAULT_AP_RULE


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
@click.option("--stop-at-step", type=int, default=None, help="Stop (after a checkpoint) at this step of the schedule.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
              help="Override a config value (TOML syntax), e.g. --set train.lambda_offset=0 --set train.steps=500. "
                   "Repeat for several; give --run-dir to keep the run apart from the config's own.")
@click.option("--data", "data_spec", default=None,
              help="Training frames: synthetic, dair:/path/to/DAIR-V2X-I or rope3d:/path/to/Rope3D (their train "
                   "split). Default: the config's data.source.")
@click.option("--device", type=click.Choice(DEVICES), default=None,
              help="Where to train (default: the config's train.device, normally auto: a CUDA GPU if there is "
                   "one). Under torchrun each process takes cuda:LOCAL_RANK.")
@click.option("--workers", type=click.IntRange(0), default=None,
              help="DataLoader worker processes reading and resizing frames (default: the config's train.workers).")
def train(config_name: str, run_dir: str | None, fresh: bool, max_minutes: float | None,
          stop_at_step: int | None, overrides: tuple[str, ...], data_spec: str | None, device: str | None,
          workers: int | None) -> None:
    """Train a model; checkpoints every few hundred steps and resumes where it stopped.

    Several GPUs or machines: launch with torchrun, e.g. `torchrun --nproc-per-node 4 -m reco.cli train ...`
    (train.batch_size is the batch of all processes together; only rank 0 writes and prints)."""
    import sys

    from tqdm import tqdm

    from reco.data.loader import open_source
    from reco.device import DeviceError
    from reco.distributed import from_env
    from reco.model.config import load_config, override_config
    from reco.train import train as run_training, train_device

    extra = [f"data.source={json.dumps(data_spec)}"] if data_spec else []
    extra += [f"train.device={json.dumps(device)}"] if device else []
    extra += [f"train.workers={workers}"] if workers is not None else []
    try:
        cfg = override_config(load_config(config_name), [*overrides, *extra])
        train_device(cfg)
        if cfg.data.source != "synthetic":
            open_source(cfg.data.source, tuple(cfg.model.image_size), "train", cfg.data.split_file)
    except (DeviceError, ValueError) as exc:
        raise UserError(str(exc)) from None
    out = Path(run_dir or Path("runs") / cfg.name)
    main_process = from_env().is_main
    interactive = sys.stderr.isatty() and main_process
    render_bar = tqdm(total=cfg.data.train_frames, desc="render", unit="frame",
                      disable=not interactive or cfg.data.source != "synthetic")
    bar = tqdm(total=cfg.train.steps, desc="train", unit="step", disable=not interactive)

    def on_render(done: int, total: int) -> None:
        render_bar.n = done
        render_bar.refresh()
        if not interactive and main_process and done % 500 == 0:
            click.echo(f"rendered {done}/{total} frames", err=True)

    def on_progress(p) -> None:
        bar.n = p.step
        bar.set_postfix(loss=f"{p.losses['total']:.3f}", img_s=f"{p.images_per_s:.1f}")
        if not interactive and main_process:
            terms = " ".join(f"{k}={v:.4f}" for k, v in p.losses.items())
            click.echo(f"step {p.step}/{p.total} {terms} images/s={p.images_per_s:.1f}", err=True)

    result = run_training(cfg, out, resume=not fresh, on_progress=on_progress, on_render=on_render,
                          max_seconds=None if max_minutes is None else max_minutes * 60, stop_at_step=stop_at_step)
    bar.close()
    render_bar.close()
    state = "finished" if result["finished"] else "stopped (resume with the same command)"
    if main_process:
        click.echo(f"{state} at step {result['step']} in {result['seconds'] / 60:.1f} min: {out}")


def _floats(value: str) -> list[float]:
    try:
        return [float(v) for v in value.split(",") if v.strip()]
    except ValueError:
        raise click.BadParameter(f"expected comma-separated numbers, got {value!r}") from None


def format_results(results: list[dict], markdown: bool = False) -> list[str]:
    """One line per setting: Car AP3D easy/moderate/hard, yaw and z offset error (median) near/far, frames/s."""
    header = ["variant", "perturb", "mean", "sigma", "Car AP3D e/m/h", "yaw err near/far (deg)",
              "tz err near/far (m)", "pitch err near/far (deg)", "fps"]
    rows = []
    for r in results:
        car = r["ap"].get("Car", {})
        err = r["offset_error"]
        rows.append([r["variant"], r["perturb"], f"{r['mean']:.1f}", f"{r['sigma']:.2f}",
                     "/".join(f"{car.get(d, float('nan')):.1f}" for d in ("easy", "moderate", "hard")),
                     f"{err['near']['yaw_deg']['median']:.3f}/{err['far']['yaw_deg']['median']:.3f}",
                     f"{err['near']['tz_m']['median']:.3f}/{err['far']['tz_m']['median']:.3f}",
                     f"{err['near']['pitch_deg']['median']:.3f}/{err['far']['pitch_deg']['median']:.3f}",
                     f"{r['fps']:.1f}"])
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        return lines + ["| " + " | ".join(row) + " |" for row in rows]
    widths = [max(len(h), *(len(row[i]) for row in rows)) if rows else len(h) for i, h in enumerate(header)]
    return ["  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in [header, *rows]]


@main.command()
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Checkpoint file (default: the bundled default model).")
@click.option("--variant", type=click.Choice(["none", "global", "hard", "soft"]), multiple=True,
              help="Compensation variant(s) to evaluate (default: the checkpoint's). Repeat for several.")
@click.option("--data", "data_spec", default="synthetic:val", show_default=True,
              help="synthetic:val (the checkpoint's own validation split: its data seed + 1000), "
                   "synthetic:val:SEED (that split, e.g. to compare models trained on other seeds), "
                   "synthetic:val-sloped[:SEED] (the same frames with every site on sloped ground, a grade profile "
                   "drawn per site), "
                   "dair:/path/to/DAIR-V2X-I or rope3d:/path/to/Rope3D (their val split when the data set has a "
                   "split file, as `reco train --data` finds its train split; else every frame).")
@click.option("--perturb", default="yaw", show_default=True,
              help="Axis with the calibration error (roll, pitch, yaw, tx, ty, tz), 'pitch-roll' (the paper's "
                   "N(1, 1.67) deg on both) or 'none'.")
@click.option("--mean", "means", default="0", show_default=True, help="Comma-separated mean shifts (deg or m).")
@click.option("--sigma", default=0.5, show_default=True, help="Spread of the calibration error (deg or m).")
@click.option("--limit", type=int, default=None, help="Evaluate only the first N frames.")
@click.option("--batch-size", default=8, show_default=True)
@click.option("--out", "out_path", type=click.Path(dir_okay=False), default=None, help="Write results.json here.")
@click.option("--markdown", is_flag=True, help="Print the table as Markdown (as in reco/RESULTS.md).")
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
              help="Convolutions in bfloat16 or float32 (auto: bfloat16 where the CPU runs it natively), as in "
                   "reco-monitor replay.")
@click.option("--ap-rule", type=click.Choice(AP_RULES), default=DEFAULT_AP_RULE, show_default=True,
              help="How AP|R40 samples recall: 'devkit' (the KITTI devkit's kitti_object_eval_python rule, that "
                   "of the paper's and its peers' numbers) or 'exact-curve' (40 recall points on the exact "
                   "precision/recall curve).")
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True,
              help="Where to run the network (auto: a CUDA GPU if there is one).")
def evaluate(checkpoint, variant, data_spec, perturb, means, sigma, limit, batch_size, out_path, markdown,
             precision, ap_rule, device) -> None:
    """AP|R40 (3D IoU; easy/moderate/hard), offset error and frames/s per perturbation setting."""
    import sys

    import torch
    from tqdm import tqdm

    from reco.evaluate import Setting, evaluate as run_evaluation, frames_from_source, validation_frames
    from reco.device import DeviceError, resolve_device
    from reco.geometry import AXES
    from reco.model.checkpoint import CheckpointError, load_model

    if perturb not in (*AXES, "pitch-roll", "none"):
        raise UserError(f"--perturb {perturb!r}: use one of {', '.join(AXES)}, pitch-roll or none")
    try:
        where = resolve_device(device)
        model, cfg, _ = load_model(checkpoint)
        model.to(where).set_precision(precision).optimize_for_inference()
    except (CheckpointError, DeviceError, ValueError) as exc:
        raise UserError(str(exc)) from None
    torch.set_num_threads(cfg.train.threads)
    interactive = sys.stderr.isatty()
    split, _, val_seed = data_spec.partition(":")[2].partition(":")
    if data_spec.startswith("synthetic:") and split in ("val", "val-sloped"):
        val_seed = val_seed or None  # None: the checkpoint's own
        if val_seed is not None and not val_seed.isdigit():
            raise UserError(f"--data {data_spec!r}: the seed after synthetic:{split}: must be a whole number")
        bar = tqdm(desc="render val", unit="frame", disable=not interactive)

        def on_render(done, total):
            bar.total = total
            bar.n = done
            bar.refresh()

        frames = validation_frames(cfg, count=limit, progress=on_render, seed=val_seed,
                                   sloped=split == "val-sloped")
        bar.close()
    else:
        try:
            frames = frames_from_source(data_spec, cfg, limit)
        except ValueError as exc:
            raise UserError(str(exc)) from None
    if perturb == "pitch-roll":  # the paper's fixed draw, N(1, 1.67) deg on pitch and roll
        settings = [Setting(perturb, 1.0, 1.67)]
    elif perturb == "none":
        settings = [Setting(perturb, 0.0, 0.0)]
    else:
        settings = [Setting(perturb, m, sigma) for m in _floats(means)]
    results = []
    for v in (variant or (cfg.model.variant,)):
        bar = tqdm(desc=f"evaluate {v}", unit="frame", disable=not interactive)

        def on_eval(done, total):
            bar.total = total
            bar.n = done
            bar.refresh()

        results += run_evaluation(model, cfg, frames, settings, v, batch_size, progress=on_eval, ap_rule=ap_rule)
        bar.close()
    for line in format_results(results, markdown):
        click.echo(line)
    if out_path:
        payload = {"checkpoint": str(checkpoint or "default"), "data": data_spec, "settings": results}
        Path(out_path).write_text(json.dumps(payload, indent=2))
        click.echo(f"wrote {out_path}")


@main.command()
@click.option("--checkpoint", type=click.Path(dir_okay=False), default=None,
              help="Checkpoint file (default: the bundled default model).")
@click.option("--cameras", type=click.IntRange(2), default=None,
              help="Held-out cameras per domain (training sites, other sites). Default: AbsoluteErrorConfig's.")
@click.option("--frames", type=click.IntRange(1), default=None, help="Frames per camera (traffic at other times).")
@click.option("--seed", type=int, default=None, help="Seed of the held-out cameras.")
@click.option("-o", "--out", "out_path", type=click.Path(dir_okay=False), default=None,
              help="Card file (default: <checkpoint>.card.json beside the checkpoint).")
@click.option("--precision", type=click.Choice(PRECISIONS), default="auto", show_default=True,
              help="As in reco-monitor replay (the card must describe the model as the monitor runs it).")
def card(checkpoint, cameras, frames, seed, out_path, precision) -> None:
    """Measure the model's absolute offset error on held-out cameras and write its error card.

    Each held-out camera stands at a training site (new traffic and times) or at a random site, moved from
    its nominal pose by a drawn offset; the model is handed the nominal calibration, as the monitor hands it a
    camera's. The card stores, per domain and axis, the bias and spread of the log-level error, which
    `reco-monitor replay` uses to say whether a camera is calibrated right (ok / off / uncertain).
    """
    import dataclasses
    import datetime
    import sys

    import torch
    from tqdm import tqdm

    from reco.evaluate import AbsoluteErrorConfig, measure_absolute_error
    from reco.model.card import card_path, save_card
    from reco.model.checkpoint import CheckpointError, default_checkpoint_path, load_model

    path = Path(checkpoint) if checkpoint else default_checkpoint_path()
    try:
        model, cfg, _ = load_model(path)
        model.set_precision(precision).optimize_for_inference()
    except (CheckpointError, ValueError) as exc:
        raise UserError(str(exc)) from None
    torch.set_num_threads(cfg.train.threads)
    config = AbsoluteErrorConfig()
    config = dataclasses.replace(config, **{k: v for k, v in (("cameras", cameras), ("frames_per_camera", frames),
                                                              ("seed", seed)) if v is not None})
    bar = tqdm(desc="held-out cameras", unit="camera", disable=not sys.stderr.isatty())

    def on_progress(done: int, total: int) -> None:
        bar.total = total
        bar.n = done
        bar.refresh()

    domains = measure_absolute_error(model, config, on_progress)
    bar.close()
    out = Path(out_path) if out_path else card_path(path)
    save_card(out, {"checkpoint": path.name, "measured_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(
        timespec="seconds"), "config": dataclasses.asdict(config), "precision": model.precision, "domains": domains})
    for name, domain in domains.items():
        click.echo(f"{name} ({domain['cameras']} cameras, {domain['frames_per_camera']} frames each):")
        for axis, e in domain["axes"].items():
            click.echo(f"  {axis:<10} bias {e['bias']:+.3f}  sigma {e['sigma']:.3f}")
    click.echo(f"wrote {out}")


def _image_size(value: str) -> tuple[int, int]:
    """``WxH`` -> (width, height) pixels, both positive."""
    width, sep, height = value.lower().partition("x")
    if not sep or not width.strip().isdigit() or not height.strip().isdigit() or int(width) < 1 or int(height) < 1:
        raise click.BadParameter(f"expected WIDTHxHEIGHT in pixels, e.g. 1920x1080, got {value!r}")
    return int(width), int(height)


@main.command(name="export")
@click.option("--format", "fmt", type=click.Choice(["dair", "rope3d"]), required=True,
              help="Data-set layout to write: DAIR-V2X-I or Rope3D (read back by reco.data.dair / reco.data.rope3d).")
@click.option("--frames", type=click.IntRange(1), required=True, help="Synthetic frames to render and write.")
@click.option("-o", "--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Output folder.")
@click.option("--seed", type=int, default=None, help="Render seed (default: the default config's data.seed).")
@click.option("--sites", default=None,
              help="mixed, bundled, random or comma-separated bundled site names (<name>-sloped too), optionally "
                   "followed by +sloped or +sloped:SHARE (sites on sloped ground; default: the default config's).")
@click.option("--image-size", "image_size", default="1920x1080", show_default=True,
              callback=lambda ctx, param, value: _image_size(value), help="WIDTHxHEIGHT of the written images (the data sets' own size by default).")
@click.option("--lossless", is_flag=True, help="PNG images (pixels read back exactly) instead of JPEG quality 95.")
@click.option("--val-fraction", type=click.FloatRange(0.0, 1.0), default=0.2, show_default=True,
              help="Share of the frames (the last ones) listed in the val split.")
@click.option("--overwrite", is_flag=True,
              help="Write into a non-empty folder, removing what an earlier export of this format wrote there.")
def export(fmt, frames, out_dir, seed, sites, image_size, lossless, val_fraction, overwrite) -> None:
    """Render synthetic frames and write them as a DAIR-V2X-I or Rope3D data set (calibration = the true pose)."""
    import dataclasses
    import sys

    from tqdm import tqdm

    from reco.data.export import export_frames, remove_export
    from reco.data.training import render_synthetic_frames
    from reco.model.config import load_config

    size = image_size
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise UserError(f"{out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        if not overwrite:
            raise UserError(f"{out} is not empty: choose an empty folder or pass --overwrite")
    cfg = load_config("cpu-default")
    data = dataclasses.replace(cfg.data, **{k: v for k, v in (("seed", seed), ("sites", sites)) if v is not None})
    spread = cfg.train.perturb if data.pose_spread == "perturb" else None  # as `reco train` renders
    interactive = sys.stderr.isatty()

    def bar_callback(bar):
        def on_progress(done: int, total: int) -> None:
            bar.total = total
            bar.n = done
            bar.refresh()
        return on_progress

    with tqdm(total=frames, desc="render", unit="frame", disable=not interactive) as bar:
        try:
            cache = render_synthetic_frames(data, frames, size, data.seed, bar_callback(bar), spread)
        except ValueError as exc:
            raise UserError(str(exc)) from None
    if overwrite and out.is_dir():
        remove_export(out, fmt)  # only once the frames exist: a bad option leaves the old export as it was
    with tqdm(total=frames, desc=f"write {fmt}", unit="frame", disable=not interactive) as bar:
        summary = export_frames(cache, out, fmt, val_fraction=val_fraction, lossless=lossless,
                                progress=bar_callback(bar))
    splits = summary["splits"]
    click.echo(f"wrote {summary['frames']} frames ({splits['train']} train, {splits['val']} val; "
               f"{summary['objects']} objects; {summary['image_format']} images {size[0]}x{size[1]}) "
               f"as {fmt} to {out}")
    for name in ("train", "val"):
        if not splits[name] and (name == "train" or val_fraction > 0):
            click.echo(f"note: the {name} split is empty ({frames} frames, --val-fraction {val_fraction})")
    if summary["dropped_zero_size"]:
        click.echo(f"left out {summary['dropped_zero_size']} zero-size objects (the loaders drop them)")
    click.echo(f"loader root: {summary['loader_root']}; split files: "
               + ", ".join(sorted(set(summary["split_files"].values()))))


if __name__ == "__main__":  # pragma: no cover
    main()

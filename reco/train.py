"""Training: L = L_det + lambda_rep * L_rep (+ lambda_offset * L_offset), AdamW, checkpoints and resume.

A run folder holds ``config.toml`` (what was asked), ``last.pt`` (resume point, written every
``checkpoint_every`` steps), ``model.pt`` (final weights, float16), ``metrics.jsonl`` (one line per logged
step) and the rendered frame caches. Training the same config with the same seed gives the same run.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from reco.data.training import Batch, FrameCache, load_or_render, make_batch
from reco.model.checkpoint import load_checkpoint, save_checkpoint
from reco.model.config import Config
from reco.model.reco import RECO, offset_loss, reprojection_loss

__all__ = ["train", "compute_losses", "TrainProgress"]


@dataclass
class TrainProgress:
    step: int
    total: int
    losses: dict[str, float]
    images_per_s: float


def compute_losses(model: RECO, cfg: Config, batch: Batch) -> dict[str, torch.Tensor]:
    """Every loss term for one batch; ``total`` is the weighted sum that is optimised."""
    images = model.preprocess(batch.images)
    out = model(images, batch.K, batch.T_given)
    losses = model.detection_loss(out, model.targets(batch.boxes_3d, batch.classes))
    image_size = tuple(cfg.model.image_size)
    losses["reprojection"] = reprojection_loss(out, batch.K, batch.T_given, batch.boxes_3d, batch.boxes_2d,
                                               batch.truncation, image_size, cfg.model.variant, cfg.model.tau_m)
    t = cfg.train
    losses["offset"] = offset_loss(out, batch.offset_true, model.region.pose_scale,
                                   torch.tensor(t.offset_axis_weights, dtype=torch.float32))
    losses["total"] = (losses["heatmap"] + losses["regression"] + t.lambda_rep * losses["reprojection"]
                       + t.lambda_offset * losses["offset"])
    return losses


def _lr_at(step: int, cfg: Config) -> float:
    t = cfg.train
    if step < t.warmup_steps:
        return t.lr * (step + 1) / t.warmup_steps
    progress = (step - t.warmup_steps) / max(1, t.steps - t.warmup_steps)
    return t.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def train(cfg: Config, run_dir: Path, resume: bool = True, on_progress: Callable[[TrainProgress], None] | None = None,
          on_render: Callable[[int, int], None] | None = None, cache: FrameCache | None = None,
          max_seconds: float | None = None, stop_at_step: int | None = None) -> dict:
    """Train (or continue training) ``cfg`` in ``run_dir``; returns the final metrics.

    ``max_seconds`` stops early (after a checkpoint) so long runs can be split across sessions;
    ``stop_at_step`` stops (after a checkpoint) at that step of the schedule.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.train.threads)
    torch.manual_seed(cfg.train.seed)
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    if cache is None:
        if cfg.data.source != "synthetic":
            raise ValueError(f"data.source {cfg.data.source!r}: only 'synthetic' training is wired in this version")
        if cfg.data.pose_spread not in ("jitter", "perturb"):
            raise ValueError(f"data.pose_spread must be 'jitter' or 'perturb', got {cfg.data.pose_spread!r}")
        spread = cfg.train.perturb if cfg.data.pose_spread == "perturb" else None
        cache = load_or_render(run_dir / "train_frames.npz", cfg.data, cfg.data.train_frames,
                               tuple(cfg.model.image_size), cfg.data.seed, on_render, spread)
    model = RECO(cfg.model).to(memory_format=torch.channels_last).set_precision(cfg.train.precision)
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay)
    rng = np.random.default_rng(cfg.train.seed)
    step = 0
    last = run_dir / "last.pt"
    if cfg.train.init_from and not (resume and last.exists()):
        model.load_state_dict(load_checkpoint(Path(cfg.train.init_from))["state_dict"])
    if resume and last.exists():
        payload = load_checkpoint(last)
        model.load_state_dict(payload["state_dict"])
        optimizer.load_state_dict(payload["optimizer"])
        rng.bit_generator.state = payload["rng_state"]
        torch.set_rng_state(payload["torch_rng_state"])
        step = int(payload["step"])
    model.train()
    metrics_file = (run_dir / "metrics.jsonl").open("a")
    start = time.perf_counter()
    window_images, window_start = 0, time.perf_counter()
    running: dict[str, float] = {}
    try:
        while step < cfg.train.steps:
            for group in optimizer.param_groups:
                group["lr"] = _lr_at(step, cfg)
            indices = rng.integers(0, len(cache), cfg.train.batch_size)
            batch = make_batch(cache, indices, cfg.train.perturb, rng, given=cfg.train.given,
                               given_scale=cfg.train.given_scale)
            losses = compute_losses(model, cfg, batch)
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            optimizer.step()
            step += 1
            window_images += len(indices)
            for k, v in losses.items():
                running[k] = running.get(k, 0.0) + float(v.detach())
            if step % cfg.train.log_every == 0 or step == cfg.train.steps:
                n = cfg.train.log_every if step % cfg.train.log_every == 0 else step % cfg.train.log_every
                mean = {k: v / n for k, v in running.items()}
                rate = window_images / (time.perf_counter() - window_start)
                metrics_file.write(json.dumps({"step": step, "lr": _lr_at(step - 1, cfg), "images_per_s": rate,
                                               **mean}) + "\n")
                metrics_file.flush()
                if on_progress:
                    on_progress(TrainProgress(step, cfg.train.steps, mean, rate))
                running, window_images, window_start = {}, 0, time.perf_counter()
            out_of_time = (max_seconds is not None and time.perf_counter() - start > max_seconds) or \
                (stop_at_step is not None and step >= stop_at_step)
            if step % cfg.train.checkpoint_every == 0 or step == cfg.train.steps or out_of_time:
                save_checkpoint(last, model, cfg, {"optimizer": optimizer.state_dict(), "step": step,
                                                   "rng_state": rng.bit_generator.state,
                                                   "torch_rng_state": torch.get_rng_state()})
            if out_of_time:
                break
    finally:
        metrics_file.close()
    model.eval()
    if step >= cfg.train.steps:
        save_checkpoint(run_dir / "model.pt", model, cfg, {"step": step}, half=True)
    return {"step": step, "finished": step >= cfg.train.steps, "seconds": time.perf_counter() - start}

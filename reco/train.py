"""Training: L = L_det + lambda_rep * L_rep (+ lambda_offset * L_offset), AdamW, checkpoints and resume.

Frames reach the network through one batching path (reco.data.loader): a frame source (the synthetic cache
or a data set's files), a seeded per-epoch batch sampler and a DataLoader; the calibration error is drawn in
the main process with the run's rng. Under torchrun the run is data-parallel (reco.distributed).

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

from torch.utils.data import Dataset

from reco.data.loader import CacheFrames, StepBatchSampler, make_loader, open_source
from reco.data.training import Batch, FrameCache, load_or_render, perturb_batch
from reco.device import resolve_device
from reco.distributed import Distributed, from_env
from reco.model.checkpoint import load_checkpoint, save_checkpoint
from reco.model.config import Config
from reco.model.head import local_normaliser
from reco.model.reco import RECO, offset_loss, reprojection_loss

__all__ = ["train", "train_device", "compute_losses", "TrainProgress"]


@dataclass
class TrainProgress:
    step: int
    total: int
    losses: dict[str, float]
    images_per_s: float


def compute_losses(model: RECO, cfg: Config, batch: Batch, forward: Callable | None = None,
                   normaliser: Callable[[torch.Tensor], torch.Tensor] = local_normaliser) -> dict[str, torch.Tensor]:
    """Every loss term for one batch; ``total`` is the weighted sum that is optimised.

    ``forward``: what runs the network (the DDP or compiled wrapper of ``model``; ``model`` itself by default).
    ``normaliser``: the divisor of each summed loss given its count (the batch's own count; under DDP the
    joined batch's, see reco.distributed). The batch's tensors are moved to the model's device.
    """
    device = model.mean.device
    forward = forward or model
    images = model.preprocess(batch.images.to(device, non_blocking=True))
    K, T_given = batch.K.to(device), batch.T_given.to(device)
    out = forward(images, K, T_given)
    targets = {k: v.to(device, non_blocking=True) for k, v in model.targets(batch.boxes_3d, batch.classes).items()}
    losses = model.detection_loss(out, targets, normaliser)
    image_size = tuple(cfg.model.image_size)
    losses["reprojection"] = reprojection_loss(out, K, T_given, batch.boxes_3d, batch.boxes_2d,
                                               batch.truncation, image_size, cfg.model.variant, cfg.model.tau_m,
                                               normaliser)
    t = cfg.train
    losses["offset"] = offset_loss(out, batch.offset_true.to(device), model.region.pose_scale,
                                   torch.tensor(t.offset_axis_weights, dtype=torch.float32, device=device))
    losses["total"] = (losses["heatmap"] + losses["regression"] + t.lambda_rep * losses["reprojection"]
                       + t.lambda_offset * losses["offset"])
    return losses


def _lr_at(step: int, cfg: Config) -> float:
    t = cfg.train
    if step < t.warmup_steps:
        return t.lr * (step + 1) / t.warmup_steps
    progress = (step - t.warmup_steps) / max(1, t.steps - t.warmup_steps)
    return t.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def _frame_source(cfg: Config, run_dir: Path, cache: FrameCache | None, source: Dataset | None,
                  on_render: Callable[[int, int], None] | None, dist: Distributed) -> Dataset:
    """The training frames: the given cache or source, the synthetic cache (rendered by rank 0, saved in the
    run folder, read by the others) or the ``dair:`` / ``rope3d:`` set's train split."""
    if source is not None:
        return source
    if cache is not None:
        return CacheFrames(cache)
    if cfg.data.source != "synthetic":
        return open_source(cfg.data.source, tuple(cfg.model.image_size), "train", cfg.data.split_file)
    if cfg.data.pose_spread not in ("jitter", "perturb"):
        raise ValueError(f"data.pose_spread must be 'jitter' or 'perturb', got {cfg.data.pose_spread!r}")
    spread = cfg.train.perturb if cfg.data.pose_spread == "perturb" else None

    def render() -> FrameCache:
        return load_or_render(run_dir / "train_frames.npz", cfg.data, cfg.data.train_frames,
                              tuple(cfg.model.image_size), cfg.data.seed, on_render if dist.is_main else None, spread)

    if dist.is_main:
        frames = render()
        dist.barrier()
    else:
        dist.barrier()
        frames = render()
    return CacheFrames(frames)


def train_device(cfg: Config, dist: Distributed | None = None) -> torch.device:
    """The device ``cfg.train.device`` names for this process (under torchrun: ``cuda:LOCAL_RANK``).

    Raises reco.device.DeviceError (a one-line ValueError) for CUDA without a GPU."""
    dist = dist or from_env()
    device = resolve_device(cfg.train.device)
    if device.type == "cuda" and dist.enabled:
        device = resolve_device(f"cuda:{dist.local_rank}")
    return device


def train(cfg: Config, run_dir: Path, resume: bool = True, on_progress: Callable[[TrainProgress], None] | None = None,
          on_render: Callable[[int, int], None] | None = None, cache: FrameCache | None = None,
          max_seconds: float | None = None, stop_at_step: int | None = None,
          source: Dataset | None = None) -> dict:
    """Train (or continue training) ``cfg`` in ``run_dir``; returns the final metrics.

    Frames come from ``source`` (a Dataset of :class:`reco.data.training.Frame`), else ``cache``, else
    ``cfg.data.source`` (``synthetic``, ``dair:DIR``, ``rope3d:DIR``); all go through one batching path
    (reco.data.loader). Under ``torchrun`` the run is data-parallel (reco.distributed): ``train.batch_size``
    is the joined batch, every process trains its share, only rank 0 writes files and calls the callbacks.
    ``max_seconds`` stops early (after a checkpoint) so long runs can be split across sessions;
    ``stop_at_step`` stops (after a checkpoint) at that step of the schedule. A run resumes from ``last.pt``
    with the same or another number of processes (the batches of a step do not depend on it).
    """
    run_dir = Path(run_dir)
    dist = from_env()
    device = train_device(cfg, dist)
    joined_group = dist.enabled and not torch.distributed.is_initialized()
    dist.setup(device)
    try:
        return _train(cfg, run_dir, resume, on_progress, on_render, cache, max_seconds, stop_at_step, source,
                      dist, device)
    finally:
        if joined_group:
            dist.teardown()


def _train(cfg, run_dir, resume, on_progress, on_render, cache, max_seconds, stop_at_step, source,
           dist: Distributed, device: torch.device) -> dict:
    t = cfg.train
    if dist.is_main:
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))
    torch.set_num_threads(t.threads)
    torch.manual_seed(t.seed)
    frames = _frame_source(cfg, run_dir, cache, source, on_render, dist)
    model = RECO(cfg.model).to(device).to(memory_format=torch.channels_last)
    model.set_precision(t.cuda_precision if device.type == "cuda" else t.precision)
    optimizer = torch.optim.AdamW(model.parameters(), lr=t.lr, weight_decay=t.weight_decay)
    rng = np.random.default_rng(t.seed)
    step = 0
    last = run_dir / "last.pt"
    if t.init_from and not (resume and last.exists()):
        model.load_state_dict(load_checkpoint(Path(t.init_from))["state_dict"])
    if resume and last.exists():
        payload = load_checkpoint(last)
        model.load_state_dict(payload["state_dict"])
        optimizer.load_state_dict(payload["optimizer"])
        rng.bit_generator.state = payload["rng_state"]
        torch.set_rng_state(payload["torch_rng_state"])
        step = int(payload["step"])
    model.train()
    forward = model
    if dist.enabled:
        forward = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)
    if t.compile:
        forward = torch.compile(forward)
    sampler = StepBatchSampler(len(frames), t.batch_size, t.seed, step, t.steps, dist.rank, dist.world_size)
    loader = make_loader(frames, sampler, t.workers, pin_memory=device.type == "cuda",
                         prefetch_batches=t.prefetch_batches, seed=t.seed)
    metrics_file = (run_dir / "metrics.jsonl").open("a") if dist.is_main else None
    start = time.perf_counter()
    window_images, window_start = 0, time.perf_counter()
    running: dict[str, float] = {}
    try:
        for frame_batch in loader:
            for group in optimizer.param_groups:
                group["lr"] = _lr_at(step, cfg)
            batch = perturb_batch(frame_batch, t.perturb, rng, given=t.given, given_scale=t.given_scale,
                                  share=(dist.rank, dist.world_size))
            losses = compute_losses(model, cfg, batch, forward, dist.normaliser)
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            optimizer.step()
            step += 1
            window_images += t.batch_size
            for k, v in losses.items():
                running[k] = running.get(k, 0.0) + float(v.detach())
            if step % t.log_every == 0 or step == t.steps:
                n = t.log_every if step % t.log_every == 0 else step % t.log_every
                names = sorted(running)
                joined = dist.sum(torch.tensor([running[k] for k in names], dtype=torch.float64))
                mean = {k: float(v) / (n * dist.world_size) for k, v in zip(names, joined)}
                mean = {k: mean[k] for k in running}  # the terms in their usual order
                rate = window_images / (time.perf_counter() - window_start)
                if metrics_file is not None:
                    metrics_file.write(json.dumps({"step": step, "lr": _lr_at(step - 1, cfg), "images_per_s": rate,
                                                   **mean}) + "\n")
                    metrics_file.flush()
                if on_progress and dist.is_main:
                    on_progress(TrainProgress(step, t.steps, mean, rate))
                running, window_images, window_start = {}, 0, time.perf_counter()
            out_of_time = stop_at_step is not None and step >= stop_at_step
            if max_seconds is not None:
                out_of_time = dist.any(out_of_time or time.perf_counter() - start > max_seconds)
            if (step % t.checkpoint_every == 0 or step == t.steps or out_of_time) and dist.is_main:
                save_checkpoint(last, model, cfg, {"optimizer": optimizer.state_dict(), "step": step,
                                                   "rng_state": rng.bit_generator.state,
                                                   "torch_rng_state": torch.get_rng_state(),
                                                   "world_size": dist.world_size})
            if out_of_time:
                break
    finally:
        if metrics_file is not None:
            metrics_file.close()
    model.eval()
    if step >= t.steps and dist.is_main:
        save_checkpoint(run_dir / "model.pt", model, cfg, {"step": step}, half=True)
    dist.barrier()
    return {"step": step, "finished": step >= t.steps, "seconds": time.perf_counter() - start,
            "device": str(device), "world_size": dist.world_size}

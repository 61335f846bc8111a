"""One training step's gradients, alone or as one process of a torchrun (DDP, gloo) run.

``python -m torch.distributed.run --nproc-per-node 2 tests/ddp_probe.py OUT.pt`` writes (rank 0) the
all-reduced gradients of one step of the tiny config on four rendered frames, each process holding its half
of the batch; :func:`step_gradients` with ``world_size=1`` computes the gradients of the joined batch in one
process. BatchNorm is in eval mode, so that batch statistics (per process under DDP) do not enter.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from reco.data.loader import StepBatchSampler
from reco.data.training import collate_frames, frames_of, perturb_batch, render_synthetic_frames
from reco.distributed import Distributed, from_env
from reco.model.config import PerturbConfig, load_config
from reco.model.head import local_normaliser
from reco.model.reco import RECO
from reco.train import compute_losses

BATCH = 4


def step_gradients(dist: Distributed, joined_counts: bool = True) -> dict[str, torch.Tensor]:
    """Gradients (name -> tensor) of the total loss of step 0 for this process's share of the batch, averaged
    over the processes by DDP when there are several. ``joined_counts=False`` divides each summed loss by the
    process's own counts (what DDP with per-batch normalised losses would do)."""
    torch.manual_seed(0)
    torch.set_num_threads(1)
    cfg = load_config("tiny")
    cfg.train.batch_size = BATCH
    cfg.train.perturb = PerturbConfig(sigma={"yaw": 1.0, "tz": 0.2}, uniform_fraction=0.0)
    cache = render_synthetic_frames(cfg.data, BATCH, tuple(cfg.model.image_size), seed=3)
    sampler = StepBatchSampler(len(cache), BATCH, seed=0, start_step=0, steps=1, rank=dist.rank,
                               world_size=dist.world_size)
    indices = next(iter(sampler))
    frames = collate_frames([frames_of(cache, i) for i in indices])
    batch = perturb_batch(frames, cfg.train.perturb, np.random.default_rng(0), share=(dist.rank, dist.world_size))
    model = RECO(cfg.model).to(memory_format=torch.channels_last).eval()  # BatchNorm with running statistics (see the module doc)
    forward = torch.nn.parallel.DistributedDataParallel(model) if dist.enabled else model
    normaliser = dist.normaliser if joined_counts else local_normaliser
    losses = compute_losses(model, cfg, batch, forward, normaliser)
    losses["total"].backward()
    return {name: p.grad.detach().clone() for name, p in model.named_parameters() if p.grad is not None}


if __name__ == "__main__":
    dist = from_env()
    dist.setup(torch.device("cpu"))
    joined = step_gradients(dist, joined_counts=True)
    local = step_gradients(dist, joined_counts=False)
    if dist.is_main:
        torch.save({"joined": joined, "local": local, "world_size": dist.world_size}, sys.argv[1])
    dist.teardown()

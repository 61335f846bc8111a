"""Data-parallel training across processes (DDP), launched by ``torchrun``; one process per GPU (or per CPU
slot with gloo, which is how the test suite runs it).

``torchrun --nproc-per-node N -m reco.cli train ...`` sets ``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK`` and the
rendezvous variables; :func:`from_env` reads them (a plain ``python`` run is one process, world size 1).

Loss normalisation. The detection and reprojection losses are sums divided by a count of the batch (peaks,
centre cells, valid instances). Each process sees only its share of the batch, and DDP averages the
gradients over the processes, so dividing by the local count would give a different gradient from the joined
batch's. :meth:`Distributed.normaliser` all-reduces the count instead (and divides by the world size, which
DDP's average undoes): the averaged gradient is exactly that of the joined batch (up to float summation
order). The offset loss is a mean over equally sized shares, which averages to the joined mean as it is.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["Distributed", "from_env"]


@dataclass
class Distributed:
    """This process's place in the run: ``rank`` of ``world_size`` processes, ``local_rank`` on its machine."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        """Rank 0: the only process that writes checkpoints, metrics and the run's files."""
        return self.rank == 0

    def setup(self, device: torch.device) -> None:
        """Join the process group (NCCL on CUDA, gloo on CPU) when there are several processes."""
        if self.enabled and not dist.is_initialized():
            dist.init_process_group("nccl" if device.type == "cuda" else "gloo")

    def teardown(self) -> None:
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def sum(self, values: torch.Tensor) -> torch.Tensor:
        """``values`` summed over the processes (a copy; ``values`` itself when alone)."""
        if not self.enabled:
            return values
        out = values.detach().clone()
        dist.all_reduce(out)
        return out

    def any(self, flag: bool) -> bool:
        """Whether any process says ``flag`` (so that every process stops at the same step)."""
        if not self.enabled:
            return flag
        return bool(self.sum(torch.tensor([1.0 if flag else 0.0])).item() > 0)

    def normaliser(self, count: torch.Tensor) -> torch.Tensor:
        """The divisor of a summed loss for this process's share: max(1, joined count) / world size (see the
        module doc). Every process must call it at the same points (it is a collective)."""
        if not self.enabled:
            return count.clamp(min=1.0)
        return self.sum(count.float()).clamp(min=1.0) / self.world_size


def from_env() -> Distributed:
    """The run's layout from torchrun's environment variables (world size 1 without them)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    return Distributed(int(os.environ.get("RANK", "0")), world, int(os.environ.get("LOCAL_RANK", "0")))

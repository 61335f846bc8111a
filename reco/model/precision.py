"""Compute precision of the heavy convolutions: float32, or bfloat16 where the hardware runs it natively.

On CPUs with AMX / AVX-512 BF16 (Sapphire Rapids and later) and on recent GPUs, bfloat16 convolutions run
about twice as fast as float32 (measured on the 2-core sandbox: backbone 14.1 -> 5.7 ms/frame). The RECO
model uses it only where precision does not matter much (backbone, neck, BEV encoder, detection head); the
pose and boundary heads and the compensated BEV sampling always run in float32, because a yaw offset of
0.05 deg must survive them.
"""

from __future__ import annotations

import torch

from reco.model.config import PRECISIONS

__all__ = ["PRECISIONS", "bf16_supported", "resolve_precision"]


def bf16_supported(device: torch.device | str = "cpu") -> bool:
    """Whether ``device`` runs bfloat16 convolutions natively (not emulated, which is slower than float32)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type != "cpu" or not torch.backends.mkldnn.is_available():
        return False
    # AMX tiles or AVX-512 BF16 dot products; oneDNN's own check also accepts plain AVX-512 (emulated, slower).
    probes = [getattr(torch.cpu, name, None) for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported")]
    try:
        return any(bool(probe()) for probe in probes if probe is not None)
    except RuntimeError:
        return False


def resolve_precision(precision: str, device: torch.device | str = "cpu") -> torch.dtype | None:
    """The autocast dtype for ``precision`` ("auto" | "fp32" | "bf16") on ``device``; None means float32.

    "auto" picks bfloat16 only where it is native. "bf16" on hardware without it raises, rather than
    silently running an emulation slower than float32.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision == "fp32":
        return None
    native = bf16_supported(device)
    if precision == "bf16" and not native:
        raise ValueError(f"precision 'bf16': {torch.device(device)} has no native bfloat16 support; use 'fp32' or 'auto'")
    return torch.bfloat16 if native else None

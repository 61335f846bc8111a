"""Checkpoint files: the model's weights with its config, written atomically, checked when read.

A checkpoint is data, never code: files come from colleagues and the internet, so they are read with torch's
``weights_only`` unpickler, which builds tensors, numbers, strings, lists and dicts and refuses anything else
(a pickle that would call a function is rejected before it runs).
"""

from __future__ import annotations

import os
import pickle
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from reco.model.config import Config, config_from_dict
from reco.model.reco import RECO

__all__ = ["MODEL_VERSION", "CheckpointError", "save_checkpoint", "load_checkpoint", "load_model",
           "default_checkpoint_path"]

#: Bump when a change makes older weights incompatible (layer names or shapes, output conventions).
MODEL_VERSION = 2  # 2: calibration-aware ray channels in the region-aware module
_FORMAT = "reco-checkpoint"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be used; the message names the file and why."""


def save_checkpoint(path: Path, model: RECO, cfg: Config, extra: dict[str, Any] | None = None,
                    half: bool = False) -> None:
    """Write ``path`` atomically (temporary name, then rename). ``half`` stores float weights as float16."""
    state = model.state_dict()
    if half:
        state = {k: (v.half() if v.is_floating_point() else v) for k, v in state.items()}
    payload = {"format": _FORMAT, "model_version": MODEL_VERSION, "config": cfg.to_dict(), "state_dict": state}
    payload.update(extra or {})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """The checkpoint's payload (``format``, ``model_version``, ``config``, ``state_dict``, extras), checked."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else "forbidden content"
        raise CheckpointError(f"{path}: refused, it holds more than weights and settings ({first[:200]})") from None
    except Exception as exc:  # torch raises many types for a damaged file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__})") from None
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        raise CheckpointError(f"{path}: not a RECO checkpoint (no '{_FORMAT}' header)")
    version = payload.get("model_version")
    if version != MODEL_VERSION:
        raise CheckpointError(
            f"{path}: checkpoint is for model version {version}, this reco-monitor runs model version {MODEL_VERSION}"
        )
    return payload


def load_model(path: Path | None = None, variant: str | None = None) -> tuple[RECO, Config, dict[str, Any]]:
    """The model in eval mode from a checkpoint (the bundled default when ``path`` is None)."""
    path = Path(path) if path is not None else default_checkpoint_path()
    payload = load_checkpoint(path)
    cfg = config_from_dict(payload["config"], where=f"{path} config")
    if variant:
        cfg.model.variant = variant
    model = RECO(cfg.model)
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in payload["state_dict"].items()}
    try:
        model.load_state_dict(state)
    except RuntimeError as exc:
        raise CheckpointError(f"{path}: weights do not fit the model ({str(exc).splitlines()[0]})") from None
    model.eval()
    return model, cfg, payload


def default_checkpoint_path() -> Path:
    """The checkpoint shipped with the package (``reco/checkpoints/default.pt``)."""
    path = Path(str(resources.files("reco") / "checkpoints" / "default.pt"))
    if not path.is_file():
        raise CheckpointError(f"{path}: the bundled default checkpoint is missing from this installation")
    return path

"""Shared fixtures: untrained tiny models saved as checkpoints (fast plumbing tests, not accuracy)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from reco.model.checkpoint import save_checkpoint
from reco.model.config import load_config
from reco.model.reco import RECO


def save_untrained_tiny(path, image_size: tuple[int, int] | None = None):
    """An untrained ``tiny`` model (seeded), optionally at another input size, saved at ``path``."""
    torch.manual_seed(0)
    cfg = load_config("tiny")
    if image_size is not None:
        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, image_size=image_size))
    save_checkpoint(path, RECO(cfg.model).eval(), cfg, half=True)
    return path


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """The tiny model at its own input size (160x96)."""
    return save_untrained_tiny(tmp_path_factory.mktemp("ckpt") / "tiny.pt")


@pytest.fixture(scope="session")
def tiny_checkpoint_480(tmp_path_factory):
    """The tiny model at the CPU model's input size (480x272), so the homography sees full detail."""
    return save_untrained_tiny(tmp_path_factory.mktemp("ckpt") / "tiny-480.pt", (480, 272))

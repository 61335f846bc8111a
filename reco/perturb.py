"""The perturbation protocol: calibration errors drawn per axis, as in the RECO paper.

A calibration error leaves the image as captured and changes only the extrinsic handed to the model:
for an image taken at ``T_true`` and an offset ``d``, the model gets ``remove_offset(T_true, d)`` and the
correct prediction is ``d`` (the camera moved by ``d`` away from the calibration it was given).
"""

from __future__ import annotations

import numpy as np
import torch

from reco import geometry
from reco.geometry import AXES
from reco.model.config import PerturbConfig

__all__ = ["sample_offsets", "paper_setting", "calibration_error", "PAPER_PITCH_ROLL"]

_DEG_AXES = {"roll", "pitch", "yaw"}


def _check_axes(values: dict, what: str) -> None:
    unknown = set(values) - set(AXES)
    if unknown:
        raise ValueError(f"perturbation {what}: unknown axis {sorted(unknown)}; axes are {AXES}")


def sample_offsets(rng: np.random.Generator, spec: PerturbConfig, count: int) -> np.ndarray:
    """Draw ``count`` offsets (count, 6) in radians / metres from ``spec`` (degrees / metres)."""
    for what in ("mean", "sigma", "uniform"):
        _check_axes(getattr(spec, what), what)
    out = np.zeros((count, 6))
    for i, axis in enumerate(AXES):
        mean, sigma = spec.mean.get(axis, 0.0), spec.sigma.get(axis, 0.0)
        half = spec.uniform.get(axis, 0.0)
        values = rng.normal(mean, sigma, count) if sigma > 0 else np.full(count, mean)
        if half > 0:
            use_uniform = rng.random(count) < (spec.uniform_fraction if sigma > 0 else 1.0)
            values = np.where(use_uniform, rng.uniform(-half, half, count) + mean, values)
        out[:, i] = np.radians(values) if axis in _DEG_AXES else values
    return out


def paper_setting(axis: str, mean: float, sigma: float) -> PerturbConfig:
    """One test setting of the paper: N(mean, sigma) on one axis (degrees or metres), nothing elsewhere."""
    if axis not in AXES:
        raise ValueError(f"unknown axis {axis!r}; axes are {AXES}")
    return PerturbConfig(mean={axis: mean}, sigma={axis: sigma}, uniform={}, uniform_fraction=0.0)


#: The paper's rotational-robustness setting: pitch and roll from N(1, 1.67) degrees.
PAPER_PITCH_ROLL = PerturbConfig(mean={"pitch": 1.0, "roll": 1.0}, sigma={"pitch": 1.67, "roll": 1.67})


def calibration_error(T_true: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """The extrinsic (…, 4, 4) a model is handed when the camera sits at ``T_true`` but the calibration is off by ``offset``."""
    return geometry.remove_offset(torch.as_tensor(T_true, dtype=torch.float64),
                                  torch.as_tensor(offset, dtype=torch.float64)).numpy()


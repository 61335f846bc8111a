"""Inverse-variance fusion of independent per-axis estimates (e.g. the learned model and the homography estimator)."""

from __future__ import annotations

from typing import Iterable

import numpy as np

__all__ = ["fuse"]


def fuse(estimates: Iterable[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Fuse independent estimates axis by axis, weighting each by its inverse variance.

    Args:
        estimates: ``(value, sigma)`` pairs, each of the same shape (e.g. ``(6,)`` offsets in display units)
            with ``sigma`` the 1-sigma of ``value`` in the same units. An entry whose value is NaN/inf or whose
            sigma is NaN, inf, zero or negative carries no information on that axis and is ignored there.

    Returns:
        ``(value, sigma)``: per axis ``sum(x_i / s_i^2) / sum(1 / s_i^2)`` and ``1 / sqrt(sum(1 / s_i^2))``;
        NaN value and inf sigma on axes no estimate informs (also for an empty list, shape ``(6,)``).
        The fused sigma is never larger than the smallest usable input sigma.

    Raises:
        ValueError: values and sigmas of different shapes, or estimates of different shapes.
    """
    pairs = [(np.asarray(v, np.float64), np.asarray(s, np.float64)) for v, s in estimates]
    if not pairs:
        return np.full(6, np.nan), np.full(6, np.inf)
    shape = pairs[0][0].shape
    for v, s in pairs:
        if v.shape != shape or s.shape != shape:
            raise ValueError(f"every value and sigma must have shape {shape}, got {v.shape} and {s.shape}")
    values = np.stack([v for v, _ in pairs])
    sigmas = np.stack([s for _, s in pairs])
    usable = np.isfinite(values) & np.isfinite(sigmas) & (sigmas > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        weights = np.where(usable, 1.0 / np.where(usable, sigmas, 1.0) ** 2, 0.0)
    total = weights.sum(axis=0)
    informed = total > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(informed, (weights * np.where(usable, values, 0.0)).sum(axis=0) / np.where(informed, total, 1.0), np.nan)
        sigma = np.where(informed, 1.0 / np.sqrt(np.where(informed, total, 1.0)), np.inf)
    return value, sigma

"""RECO's offsets fused with a reference-frame homography, per axis and region, by their uncertainties.

:func:`fuse` is inverse-variance fusion of independent per-axis estimates. :class:`FusedEstimator` applies it
to one camera: the homography's offsets as measured (from its reference frame's pose) and RECO's made relative
to them (minus its level: the median of RECO minus the homography over the reference window, the running
median before the window has passed); with ``FusionConfig.homography_as_measured`` off, each minus its own
median over the window. The homography's 1-sigma is
its reported one times the per-axis ``FusionConfig.homography_sigma_scale``. RECO's 1-sigma is measured from
its disagreement with the homography: ``r`` = 1.4826 median ``|RECO - homography|`` (a robust RMS about zero,
both relative) over the last ``disagreement_frames`` frames that both estimated, or over the last
``disagreement_fast_frames`` of them if larger, and RECO's sigma = max(sqrt(r^2 - sigma_h^2), r / 2, RECO's
frame-to-frame noise over the reference window); its spread over the reference window stands in until
``min_noise_samples`` such frames are in. Disagreement beyond the homography's calibrated sigma is thus put
on RECO: RECO's errors are mostly slow (scene and traffic dependent) and it may under-report a change, which
its noise in a calm reference window cannot show, while true camera vibration, which both see, inflates any
noise measured on one series alone. Disagreements older than ``disagreement_max_age_s`` are forgotten.

Where the homography fails (NaN) on an axis it has measured within the last ``disagreement_max_age_s`` (or
the calibration is younger than that), the frame is NaN on that axis, as in the homography's own series:
RECO's errors are correlated with real changes (on the bundled sites it reads part of a height change as
pitch), which its agreement in calm frames cannot reveal, and a tracker fed the better estimator's sparse
frames does better than one fed gaps filled with a worse one. RECO alone carries the axes the homography has
not measured for that long (unobservable translations, a scene that lost its texture). Where the homography
measures, RECO joins the average only on the channels where its measured sigma is at most the homography's
(there it lowers the noise), and not on a frame where the two differ by more than ``gate_k`` sigmas of their
combined uncertainty (a fast shake that RECO does not follow); elsewhere the homography's value stands alone (even at a third of the weight, a
RECO reading a height step as pitch can lift the homography over the tolerance).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from reco_monitor.estimators.homography import HomographyConfig, HomographyEstimator
from reco_monitor.estimators.masks import detection_boxes_2d
from reco_monitor.tracking import nanmedian_columns

__all__ = ["FusionConfig", "FusedEstimator", "fuse", "finite_medians"]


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


@dataclass(frozen=True)
class FusionConfig:
    """Tuning of :class:`FusedEstimator` (RECO's offsets weighed against the homography's)."""

    #: Per axis (roll, pitch, yaw, tx, ty, tz), the factor that turns the homography's reported 1-sigma into
    #: its measured error. At the network size (480x272) the reported sigma is its configured floor (0.02 deg,
    #: 0.05 m) on almost every frame, overconfident on roll and pitch, pessimistic on yaw and the translations.
    homography_sigma_scale: tuple[float, ...] = (3.0, 2.5, 0.5, 0.2, 0.2, 0.5)
    #: RECO's 1-sigma comes from its disagreement with the homography over the last this many frames that
    #: both estimated ...
    disagreement_frames: int = 100
    #: ... or over the last this many, whichever is larger: a sudden disagreement (a change one of them does
    #: not follow) moves the weight within a few frames ...
    disagreement_fast_frames: int = 10
    #: ... and never from frames older than this (seconds): a homography that stopped working long ago says
    #: nothing about RECO now. Also how long a homography gap stays a gap before RECO alone fills it.
    disagreement_max_age_s: float = 30.0
    #: Moving-object masks from the detections cover at most this fraction of the image, strongest boxes
    #: first: a detector that sees objects everywhere (an untrained or confused model) must not blind the
    #: homography, and in dense traffic unmasked vehicles are only RANSAC outliers.
    max_mask_fraction: float = 0.3
    #: Where both measure, RECO is left out of a frame on which it and the homography differ by more than
    #: this many sigmas of their combined uncertainty.
    gate_k: float = 3.0
    #: Frames needed in a channel before a measured level, noise or disagreement 1-sigma is used.
    min_noise_samples: int = 10
    #: The homography's offsets stand as measured, from its reference frame's pose, and RECO's level is its
    #: median offset from them over the reference window. Otherwise both are made relative to their own
    #: median over the window, which is a running median until the window ends: the frames of the window
    #: are then offset by where that median stood when each came, and the tracker's reference, their median,
    #: by about 0.005 deg of pitch under the accuracy matrix's vibration, which a change at the tolerance
    #: cannot spare.
    homography_as_measured: bool = True


def finite_medians(a: np.ndarray) -> np.ndarray:
    """Column medians (C,) of (N, C) ``a`` ignoring NaN and inf (NaN where a column has none), without warnings."""
    a = np.asarray(a, np.float64)
    if len(a) == 0:
        return np.full(a.shape[1], np.nan)
    return nanmedian_columns(np.where(np.isfinite(a), a, np.nan))[0]


class _ReferenceStats:
    """Level and 1-sigma of a series (channels) over its first ``window_s`` seconds, running until then.

    level: the median; noise: 1.4826 MAD(first differences) / sqrt(2); sigma: the larger of the noise and
    the spread about the level (1.4826 MAD(x - level)); both NaN with fewer than ``min_samples`` finite
    samples in a channel.
    """

    def __init__(self, channels: int, window_s: float, min_samples: int):
        self.window_s = float(window_s)
        self.min_samples = min_samples
        self.t0: float | None = None
        self.fixed = False
        self._rows: list[np.ndarray] = []
        self.level = np.full(channels, np.nan)
        self.noise = np.full(channels, np.nan)
        self.sigma = np.full(channels, np.nan)

    def push(self, t_s: float, x: np.ndarray) -> None:
        if self.fixed:
            return
        if self.t0 is None:
            self.t0 = t_s
        if t_s - self.t0 >= self.window_s:
            self.fixed = True
            self._rows = []
            return
        self._rows.append(np.asarray(x, np.float64).copy())
        rows = np.stack(self._rows)
        self.level = finite_medians(rows)
        spread = 1.4826 * finite_medians(np.abs(rows - self.level))
        if len(rows) > 1:
            diff = np.diff(rows, axis=0)
            noise = 1.4826 * finite_medians(np.abs(diff - finite_medians(diff))) / math.sqrt(2.0)
        else:
            noise = np.full(rows.shape[1], np.nan)
        enough = np.isfinite(rows).sum(axis=0) >= self.min_samples

        def usable(v: np.ndarray) -> np.ndarray:
            return np.where(enough & np.isfinite(v) & (v > 0), v, np.nan)

        self.noise = usable(noise)
        self.sigma = usable(np.fmax(spread, noise))


class FusedEstimator:
    """One camera's reference-frame homography and RECO, fused per axis and region (see the module docstring).

    One instance per camera and calibration: ``K`` (3, 3) and ``T`` (4, 4) are the log's calibration this
    state belongs to (a caller starts a new estimator when they change). ``reference_s``: the window (seconds
    from this calibration's first frame) over which RECO's and the homography's levels are taken. With
    ``homography_only`` the frame's offset is the homography's alone (``near == far``).

    A baseline (an earlier log's reference): ``hom_level`` (6,) what this log's homography (against its own
    first usable frame) reads at the baseline's level pose (:func:`reco_monitor.baseline.match_baseline`
    measures it by matching frames of the log to the baseline's keyframes) and ``reco_level`` (12,) RECO's near
    and far level in the baseline's log. Both levels are then fixed, so every offset is measured from the
    baseline and a change between the two logs is there from the first frame; the noise and the spreads are
    still measured over this log's reference window.
    """

    def __init__(self, K: np.ndarray, T: np.ndarray, reference_s: float, homography: HomographyConfig | None = None,
                 config: FusionConfig | None = None, homography_only: bool = False,
                 hom_level: np.ndarray | None = None, reco_level: np.ndarray | None = None):
        self.config = config or FusionConfig()
        self.homography_only = homography_only
        self.homography = HomographyEstimator(homography or HomographyConfig())
        self.has_reference = False
        self.K, self.T = np.array(K, np.float64), np.array(T, np.float64)
        cfg = self.config
        self.reco = _ReferenceStats(12, reference_s, cfg.min_noise_samples)
        self.hom = _ReferenceStats(6, reference_s, cfg.min_noise_samples)
        # RECO's offset from the homography (near and far), for RECO's level (homography_as_measured)
        self.reco_from_hom = _ReferenceStats(12, reference_s, cfg.min_noise_samples)
        self._reco_level = None if reco_level is None else np.asarray(reco_level, np.float64).reshape(12)
        self._hom_level = None if hom_level is None else np.asarray(hom_level, np.float64).reshape(6)
        self.disagreement: deque = deque(maxlen=cfg.disagreement_frames)  # (t_s, (12,) RECO - homography, relative)
        self.first_t: float | None = None  # this calibration's first frame
        self.last_informed_t = np.full(12, np.nan)  # when the homography last measured each channel

    def matches(self, K: np.ndarray, T: np.ndarray) -> bool:
        """Whether a frame with calibration ``K``, ``T`` belongs to this estimator (same within 1e-9)."""
        return np.allclose(self.T, T, atol=1e-9) and np.allclose(self.K, K, atol=1e-9)

    def step(self, t_s: float, image: np.ndarray, K: np.ndarray, T: np.ndarray, reco_near: np.ndarray,
             reco_far: np.ndarray, detections: dict | None) -> tuple[np.ndarray, np.ndarray, str]:
        """(near, far, homography status) of one usable frame.

        ``image`` (H, W, 3) uint8 at the network size with its intrinsics ``K`` and the log's extrinsic ``T``;
        ``reco_near`` / ``reco_far`` (6,) RECO's offsets in display units (degrees, metres); ``detections``
        RECO's (``boxes_3d`` (N, 7) ego, ``scores`` (N,)), masked out of the homography.
        """
        hcfg = self.homography.config
        boxes = detection_boxes_2d(detections, K, T, (image.shape[1], image.shape[0]), self.config.max_mask_fraction,
                                   hcfg.box_padding_px, hcfg.box_padding_frac)
        if not self.has_reference:
            try:
                self.homography.set_reference(image, K, T, boxes)
                self.has_reference = True
            except ValueError:  # no usable texture in this frame: the next usable frame is tried
                pass
        est = self.homography.estimate(image, K, T, boxes)
        if self.homography_only:
            offset = est.offset.copy() if self._hom_level is None else est.offset - self._hom_level
            return offset, offset.copy(), est.status
        near, far = self.combine(t_s, reco_near, reco_far, est.offset, est.sigma if est.ok else None)
        return near, far, est.status

    def combine(self, t: float, reco_near: np.ndarray, reco_far: np.ndarray, hom_offset: np.ndarray,
                hom_sigma_reported: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The fused (near, far) (6,) each of one frame at ``t`` seconds from RECO's offsets and the homography's
        (display units; the homography's reported sigma, or None where it failed); see the module docstring."""
        cfg = self.config
        if self.first_t is None:
            self.first_t = t
        reco = np.concatenate([np.asarray(reco_near, np.float64), np.asarray(reco_far, np.float64)])
        self.reco.push(t, reco)
        if hom_sigma_reported is None:
            hom_offset, hom_sigma_reported = np.full(6, np.nan), np.full(6, np.inf)
        elif not cfg.homography_as_measured:
            self.hom.push(t, hom_offset)
        if self._hom_level is not None:  # a baseline's
            hom_level = self._hom_level
        else:
            hom_level = np.zeros(6) if cfg.homography_as_measured else self.hom.level
        if self._reco_level is not None:  # a baseline's
            reco_level = self._reco_level
        elif cfg.homography_as_measured:
            self.reco_from_hom.push(t, reco - np.tile(np.asarray(hom_offset, np.float64), 2))
            # RECO on the homography's zero where both have measured; its own median where the homography
            # has not (a camera without texture: RECO alone, relative to its own start)
            reco_level = np.where(np.isfinite(self.reco_from_hom.level), self.reco_from_hom.level, self.reco.level)
        else:
            reco_level = self.reco.level
        reco_rel = reco - reco_level
        hom_rel = np.tile(np.asarray(hom_offset, np.float64) - hom_level, 2)
        hom_sigma = np.tile(np.asarray(cfg.homography_sigma_scale) * np.asarray(hom_sigma_reported, np.float64), 2)
        reco_sigma = self.reco.sigma
        informed = np.isfinite(hom_rel) & np.isfinite(hom_sigma)
        self.last_informed_t = np.where(informed, t, self.last_informed_t)
        # A frame the homography could not measure stays a gap, unless it has not measured that channel for
        # disagreement_max_age_s (since this calibration's first frame, if never): RECO's errors come with real
        # changes (it reads pitch as height and the reverse), which agreement in calm frames cannot reveal,
        # and the tracker copes with sparse frames.
        unmeasured_s = t - np.where(np.isfinite(self.last_informed_t), self.last_informed_t, self.first_t)
        reco_rel = np.where(~informed & (unmeasured_s < cfg.disagreement_max_age_s), np.nan, reco_rel)
        both = np.isfinite(reco_rel) & informed
        if both.any():
            self.disagreement.append((t, np.where(both, reco_rel - hom_rel, np.nan)))
        while self.disagreement and t - self.disagreement[0][0] > cfg.disagreement_max_age_s:
            self.disagreement.popleft()
        proven = np.zeros(12, dtype=bool)
        if self.disagreement:
            d = np.stack([row for _, row in self.disagreement])
            # robust RMS about zero (wander and bias count), over the long window and the last few frames
            rms = np.fmax(1.4826 * finite_medians(np.abs(d)),
                          1.4826 * finite_medians(np.abs(d[-cfg.disagreement_fast_frames:])))
            enough = np.isfinite(d).sum(axis=0) >= cfg.min_noise_samples
            # (a channel the homography did not measure now has no disagreement within the window either,
            # or RECO is a gap there: its sigma does not matter)
            h2 = np.where(informed, hom_sigma, 0.0) ** 2
            measured = np.fmax(np.fmax(np.sqrt(np.clip(rms ** 2 - h2, 0.0, None)), 0.5 * rms), self.reco.noise)
            measured_ok = enough & np.isfinite(measured) & (measured > 0)
            reco_sigma = np.where(measured_ok, measured, reco_sigma)
            proven = measured_ok & informed & (measured <= hom_sigma)
        # Where the homography measures, RECO joins only on the channels where it has recently been measured
        # to be at least as good: averaged in at a third of the weight, a RECO that reads a height step as
        # 0.2 deg of pitch is still enough to lift a homography at 0.1 deg over the tolerance.
        reco_rel = np.where(informed & ~proven, np.nan, reco_rel)
        # ... and not on a frame where the two disagree beyond their combined uncertainty (a fast shake RECO
        # does not follow: averaged in, its steady reading cancels the homography's and the burst is missed)
        with np.errstate(invalid="ignore"):
            apart = np.abs(reco_rel - hom_rel) > cfg.gate_k * np.sqrt(reco_sigma ** 2 + hom_sigma ** 2)
        reco_rel = np.where(informed & apart, np.nan, reco_rel)
        near, _ = fuse([(reco_rel[:6], reco_sigma[:6]), (hom_rel[:6], hom_sigma[:6])])
        far, _ = fuse([(reco_rel[6:], reco_sigma[6:]), (hom_rel[6:], hom_sigma[6:])])
        return near, far

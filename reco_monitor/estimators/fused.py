"""RECO's offsets and a reference-frame homography, per axis and region: the homography where it measures.

:class:`FusedEstimator` makes both relative to their own level (the median over the reference window, the
running median before the window has passed). Where the homography measures a channel, the frame's value is
the homography's alone. RECO does not see changes of the tolerance's size (alone on the accuracy matrix it
finds none at 1x but yaw's), so averaged in, even where its agreement with the homography on calm frames
made it look as good, it pulls every small change towards zero while it lasts: a 0.1 deg pitch ramp over
3 s read 0.02-0.035 deg low for seconds and was missed, where the homography alone found it (measured on the
accuracy matrix, reco_monitor/RESULTS.md). Its errors also come with real changes (it reads part of a height
step as pitch), which agreement in calm frames cannot reveal.

Where the homography fails (NaN) on an axis it has measured within the last ``homography_gap_s`` (or the
calibration is younger than that), the frame is NaN on that axis, as in the homography's own series: a
tracker fed the better estimator's sparse frames does better than one fed gaps filled with a worse one.
RECO alone carries the axes the homography has not measured for that long (unobservable translations, a
scene that lost its texture).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from reco_monitor.estimators.homography import HomographyConfig, HomographyEstimator
from reco_monitor.estimators.masks import detection_boxes_2d
from reco_monitor.tracking import nanmedian_columns

__all__ = ["FusionConfig", "FusedEstimator", "finite_medians"]


@dataclass(frozen=True)
class FusionConfig:
    """Tuning of :class:`FusedEstimator` (RECO's offsets weighed against the homography's)."""

    #: How long (seconds) a channel the homography stopped measuring stays a gap before RECO alone fills it:
    #: a homography that stopped working long ago says nothing about the camera now.
    homography_gap_s: float = 30.0
    #: Moving-object masks from the detections cover at most this fraction of the image, strongest boxes
    #: first: a detector that sees objects everywhere (an untrained or confused model) must not blind the
    #: homography, and in dense traffic unmasked vehicles are only RANSAC outliers.
    max_mask_fraction: float = 0.3


def finite_medians(a: np.ndarray) -> np.ndarray:
    """Column medians (C,) of (N, C) ``a`` ignoring NaN and inf (NaN where a column has none), without warnings."""
    a = np.asarray(a, np.float64)
    if len(a) == 0:
        return np.full(a.shape[1], np.nan)
    return nanmedian_columns(np.where(np.isfinite(a), a, np.nan))[0]


class _ReferenceStats:
    """Level of a series (channels) over its first ``window_s`` seconds: the median of its finite samples
    (NaN in a channel without one), running until the window has passed, then fixed."""

    def __init__(self, channels: int, window_s: float):
        self.window_s = float(window_s)
        self.t0: float | None = None
        self.fixed = False
        self._rows: list[np.ndarray] = []
        self.level = np.full(channels, np.nan)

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
        self.level = finite_medians(np.stack(self._rows))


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
    baseline and a change between the two logs is there from the first frame.
    """

    def __init__(self, K: np.ndarray, T: np.ndarray, reference_s: float, homography: HomographyConfig | None = None,
                 config: FusionConfig | None = None, homography_only: bool = False,
                 hom_level: np.ndarray | None = None, reco_level: np.ndarray | None = None):
        self.config = config or FusionConfig()
        self.homography_only = homography_only
        self.homography = HomographyEstimator(homography or HomographyConfig())
        self.has_reference = False
        self.K, self.T = np.array(K, np.float64), np.array(T, np.float64)
        self.reco = _ReferenceStats(12, reference_s)
        self.hom = _ReferenceStats(6, reference_s)
        self._reco_level = None if reco_level is None else np.asarray(reco_level, np.float64).reshape(12)
        self._hom_level = None if hom_level is None else np.asarray(hom_level, np.float64).reshape(6)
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
        if hom_sigma_reported is not None:
            self.hom.push(t, hom_offset)
        else:
            hom_offset, hom_sigma_reported = np.full(6, np.nan), np.full(6, np.inf)
        reco_level = self.reco.level if self._reco_level is None else self._reco_level
        hom_level = self.hom.level if self._hom_level is None else self._hom_level
        reco_rel = reco - reco_level
        hom_rel = np.tile(np.asarray(hom_offset, np.float64) - hom_level, 2)
        informed = np.isfinite(hom_rel) & np.isfinite(np.tile(np.asarray(hom_sigma_reported, np.float64), 2))
        self.last_informed_t = np.where(informed, t, self.last_informed_t)
        # A frame the homography could not measure stays a gap, unless it has not measured that channel for
        # homography_gap_s (since this calibration's first frame, if never)
        unmeasured_s = t - np.where(np.isfinite(self.last_informed_t), self.last_informed_t, self.first_t)
        fused = np.where(informed, hom_rel, np.where(unmeasured_s >= cfg.homography_gap_s, reco_rel, np.nan))
        return fused[:6], fused[6:]

"""Separate transient jitter from persistent drift in one camera's per-frame offset estimates.

The model gives, per frame, a near-range and a far-range offset ``[roll, pitch, yaw, tx, ty, tz]`` in
display units (degrees, metres; see the project conventions). Those estimates are noisy, now and then wild,
sometimes missing (NaN) and carry a site-dependent constant bias, so every change is measured against a
*reference*: the robust level of the first seconds of the log (:meth:`TrackerConfig.reference_window`: the
first minute, or a quarter of a shorter log), or one passed in from an earlier run
(:meth:`DriftTracker.reference_level`).

Per channel (region near / far / both = mean of the two, times axis; 18 channels, all vectorised):

1. **Pre-filter** (causal Hampel, ``hampel_window_s``): an isolated sample further than ``hampel_k`` robust
   sigmas from the trailing median is replaced by that median ("filtered value"); a second such sample within
   the window is kept, and the first one is given back (the camera is really moving: the onset of a jitter
   burst or a step; a fast shake sampled as +A, 0, -A, 0 never stands out twice in a row, and its first
   swing, the largest, is one frame).
2. **Level**: trailing median of the filtered values over ``level_window_s``. **Transient part** =
   filtered value - level.
3. **Settled level**: a winsorised running mean of the filtered values that restarts whenever the level
   leaves it by more than ``segment_k`` sigmas; it is what a persistent episode reports (precise once the
   camera has stopped moving), except that a segment younger than ``hold_s`` (a wobble at the end of the log)
   does not replace the last one since the episode's onset that held that long (if it ended within ``hold_s``).
4. **Noise sigma** per channel: from the median ``|diff|`` of the first differences of the filtered values
   on calm frames (no transient or excursion under way on the axis), up to ``noise_max_samples`` of them.

Detectors (:mod:`reco_monitor.tracking.detectors`, one object per job) run on the near and far channels
(the "both" channel only supplies the level that a merged episode reports):

* **Persistent** (tolerance band with debounce): the level leaves ``reference +- thr`` with
  ``thr = max(tolerance, level_noise_k * sigma(level - reference))``; a *warn* alert fires at once
  (``warn_fraction`` of ``thr``); if it is still beyond after ``hold_s`` the episode is confirmed and one
  *recalibrate* alert fires per axis. An excursion that comes back within ``thr`` for ``clear_s`` is dropped.
  The onset is dated retrospectively at confirmation from the filtered per-frame values
  (:meth:`DriftTracker._onset`: the earliest frame from which they stay beyond ``onset_fraction`` of the
  change), so a step is dated to its first frame and a ramp near its start; where the values say nothing,
  the last time the level was within ``band_k`` sigmas of the reference, minus half the level window. A
  confirmed episode stays open (``end_s`` None) unless the level returns within ``thr`` for ``hold_s``.
* **Transient** on the transient part: ``amp``, the amplitude of an oscillation with the energy of the
  transient part over ``transient_window_s`` (a trimmed mean of squares, noise removed, so that an outlier
  the pre-filter missed does not count; ~|x| of a short offset) against
  ``max(tolerance, transient_noise_k * sigma)``; the episode closes once ``amp`` has stayed below for
  ``transient_clear_s``. Jitter returns to where it was; a step or a ramp does not, though the trailing
  level's lag makes its first seconds look like a burst. So a finished burst is **reviewed**
  (``review_bursts``, :meth:`DriftTracker._is_level_change`): the filtered values from a level window before
  it, less their best single step or ramp (:func:`~reco_monitor.tracking.robust.transition_residual`), must
  still reach the threshold during the burst, or it is no transient (the change is the persistent
  detector's to judge). A shake also swings to both sides of its rest (``burst_must_swing``): a burst that
  one excursion which comes back explains (:func:`~reco_monitor.tracking.robust.excursion_residual`) and
  that never goes beyond the rest on the other side by ``swing_fraction`` of the threshold is an estimator
  misled for a moment (traffic over the ground it measures), not jitter. With the camera's ground
  displacement basis, a burst must also move the ground (``burst_must_move_ground``): its region's six axes
  seen as its own axis (the others' changes weighted by how much of their ground motion at the working range
  looks like its own) must still reach the threshold, less their best step or ramp; a fit that slides along
  pitch + height + forward position, leaving that ground in place, is no shake. A reviewed burst is jitter even
  where a persistent episode starts (a step during a burst gives both); without the review, a transient that
  overlaps the start of a persistent excursion (the blip a step makes) is dropped when that excursion is
  confirmed.

Near and far episodes of the same kind on the same axis that overlap in time are merged into one with
region "both". Tolerances come from :func:`tolerances_from_geometry` (metres of ground displacement at a
working range, turned into display units per axis), overridable per axis in :class:`TrackerConfig`.

Memory: per-frame output rows are kept (for :meth:`DriftTracker.tracks`, in blocks of 1024 rows; a caller that
streams them takes the full blocks, :meth:`DriftTracker.take_track_rows`); every window
is a bounded deque, and the reference buffer is bounded by the reference window. Cost per update is a few small sorts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
import pandas as pd

from reco.geometry import AXES, AXIS_UNITS
from reco_monitor.tables import DISPLAY_NAMES
from reco_monitor.tracking.detectors import (
    REGIONS,
    AlertConfig,
    AlertRules,
    Burst,
    PersistentConfig,
    PersistentDetector,
    RegionEpisode,
    TrackerAlert,
    TransientConfig,
    TransientDetector,
    confidence,
)
from reco_monitor.tracking.robust import (
    MAD_TO_SIGMA,
    MEDIAN_EFFICIENCY,
    MEDIAN_HALFNORMAL,
    SettledLevel,
    Window,
    excursion_residual,
    nanmedian_columns,
    oscillation_amplitude,
    transition_residual,
)

__all__ = [
    "REGIONS",
    "TrackerConfig",
    "TrackedEpisode",
    "TrackerAlert",
    "DriftTracker",
    "reference_seconds",
]

_NA = len(AXES)
_NCH = len(REGIONS) * _NA  # channel index = region * 6 + axis
_DETECT = 2 * _NA  # near and far channels carry detectors


@dataclass
class TrackerConfig:
    """Every threshold of :class:`DriftTracker` (times in seconds, display units: degrees / metres)."""

    reference_s: float | None = None  # the reference window; None: see reference_window
    reference_max_s: float = 60.0  # the automatic reference window: at most this (the "first healthy minute") ...
    reference_fraction: float = 0.25  # ... or this fraction of a shorter log (its faults need the rest) ...
    reference_min_s: float = 1.0  # ... but at least this
    hold_s: float = 5.0  # a level beyond tolerance this long is persistent (and coming back this long closes it)
    displacement_m: float = 0.3  # tolerance: this much ground displacement ...
    range_m: float = 50.0  # ... at this range (see tolerances_from_geometry)
    tolerance_overrides: dict[str, float] = field(default_factory=dict)  # axis -> display units
    hampel_window_s: float = 1.0  # pre-filter window (trailing)
    hampel_k: float = 5.0  # pre-filter: robust sigmas beyond which a sample is replaced by the median
    level_window_s: float = 3.0  # trailing median that gives the level
    transient_window_s: float = 0.6  # window of the transient amplitude (energy of the transient part)
    transient_trim: float = 0.15  # the largest 15 % of squared transient samples are dropped (surviving outliers;
    # not more: a fast shake sampled as +A, 0, -A, 0 has only half its frames away from rest)
    transient_clear_s: float = 0.5  # a transient ends when its amplitude stayed below threshold this long
    transient_noise_k: float = 2.5  # transient threshold >= this many noise sigmas (amplitude)
    level_noise_k: float = 5.0  # persistent threshold >= this many sigmas of (level - reference)
    detect_fraction: float = 0.85  # persistent threshold >= this fraction of the tolerance: a change of the
    # tolerance itself must be found, and the level of one reads 0.8-1.05 of it (the estimator's level error)
    band_k: float = 2.0  # provisional onset: last time the level was within band_k sigmas of the reference
    onset_fraction: float = 0.3  # dated onset: the per-frame values stay beyond this fraction of the change ...
    onset_stay: float = 0.9  # ... on at least this share of the frames from then to the confirmation ...
    onset_smooth_s: float = 0.5  # ... smoothed by a centred median over this long ...
    onset_lookback_s: float = 20.0  # ... looking back at most this far from the confirmation ...
    onset_gap_s: float = 0.5  # ... and after the last stretch longer than this back within that fraction (a
    # wobble of a second before a small step, then the level back at the reference, is not the step's start)
    segment_k: float = 4.0  # settled level restarts when the level leaves it by this many sigmas
    settle_clip_k: float = 3.0  # settled level: samples are clipped this many noise sigmas from its mean
    clear_s: float = 1.0  # an unconfirmed excursion is dropped after this long back within tolerance
    warn_fraction: float = 1.0  # warn when the level passes this fraction of the persistent threshold ...
    warn_after_s: float = 2.0  # ... and stays beyond it this long (a brief wander of the level is not news)
    merge_gap_s: float = 1.0  # near/far episodes this close in time count as overlapping
    noise_max_samples: int = 600  # noise sigma from up to this many first differences of calm frames per channel
    min_noise_samples: int = 10  # differences needed before the noise sigma (and detection) is used
    min_transient_s: float = 0.5  # shorter excursions of the transient amplitude are noise, not jitter
    review_bursts: bool = True  # a finished burst must still stand out once its best step or ramp is taken out
    review_window_s: float = 30.0  # filtered values kept for that review (a longer burst is not reviewed)
    burst_must_swing: bool = True  # ... and must swing to both sides of its rest: one dip of the estimate that
    # comes back is not a shake (DriftTracker._is_level_change) ...
    swing_fraction: float = 0.5  # ... by at least this fraction of the threshold on the other side (a damped
    # shake's second swing is half its first or more: a damping ratio up to 0.2; steel poles ring far longer)
    burst_must_move_ground: bool = True  # ... and, where the tracker knows the ground's motion per axis
    # (DriftTracker(displacement_basis=...)), the joint motion of all six axes seen as this axis's (its ground
    # displacement projected on the axis's own) must still reach the threshold: an estimator sliding along
    # pitch + height + forward moves this ground hardly at all, though each axis alone moves it by tolerances
    min_measured_share: float = 0.5  # "healthy" needs every axis measured on this share of the frames after the
    # reference window: a view the estimator lost (too few features, a blind axis) has no evidence of health

    def reference_window(self, duration_s: float | None = None) -> float:
        """The reference window in seconds: ``reference_s`` when set; else the first ``reference_max_s`` of a log
        of ``duration_s`` seconds, or ``reference_fraction`` of a shorter one (a 30 s log cannot spare a whole
        minute before its faults), at least ``reference_min_s``; ``reference_max_s`` when the length is unknown."""
        if self.reference_s is not None:
            return float(self.reference_s)
        if duration_s is None:
            return float(self.reference_max_s)
        return float(min(self.reference_max_s, max(duration_s * self.reference_fraction, self.reference_min_s)))

    def transient(self) -> TransientConfig:
        return TransientConfig(clear_s=self.transient_clear_s, min_duration_s=self.min_transient_s)

    def persistent(self) -> PersistentConfig:
        return PersistentConfig(hold_s=self.hold_s, clear_s=self.clear_s, level_noise_k=self.level_noise_k,
                                band_k=self.band_k, onset_lag_s=0.5 * self.level_window_s,
                                merge_gap_s=self.merge_gap_s, detect_fraction=self.detect_fraction,
                                keep_blips=self.review_bursts)

    def alert(self) -> AlertConfig:
        return AlertConfig(warn_fraction=self.warn_fraction, warn_after_s=self.warn_after_s, clear_s=self.clear_s,
                           hold_s=self.hold_s)


def _ground_projection(basis: np.ndarray | None) -> np.ndarray | None:
    """(6, 6) row a: how much of each axis's ground motion, per unit, projects onto axis a's (least squares),
    1 on the diagonal; from a (M, 2, 6) :func:`~reco_monitor.tracking.ground_displacement_basis`. None
    without a basis, an empty one, or one where an axis does not move the ground."""
    if basis is None:
        return None
    basis = np.asarray(basis, dtype=float)
    if basis.ndim != 3 or basis.shape[1:] != (2, _NA):
        raise ValueError(f"displacement_basis must be (M, 2, {_NA}), got {basis.shape}")
    if not np.isfinite(basis).all():
        raise ValueError("displacement_basis must be finite")
    columns = basis.reshape(-1, _NA)
    norms = (columns * columns).sum(axis=0)
    if not len(columns) or (norms <= 1e-18).any():
        return None
    return (columns.T @ columns) / norms[:, None]


def reference_seconds(duration_s: float | None, requested_s: float | None = None) -> float:
    """The reference window of a log of ``duration_s`` seconds: ``requested_s`` when given, else the default
    policy of :meth:`TrackerConfig.reference_window`."""
    return TrackerConfig(reference_s=requested_s).reference_window(duration_s)


@dataclass
class TrackedEpisode:
    """One detected episode (a row of episodes.csv); display units (degrees / metres)."""

    kind: str  # transient | persistent
    axis: str
    region: str  # near | far | both
    start_s: float  # estimated onset
    end_s: float | None  # None while ongoing (persistent episodes stay open)
    peak: float  # max |deviation|: persistent: of the level from the reference; transient: of the transient part
    level: float  # persistent: settled level minus reference (signed); transient: level after it (~0)
    confidence: float  # 0..1: 0.5 at threshold, 1 at twice the threshold
    confirmed_s: float | None  # when the detector decided (persistent); None for transients
    level_sigma: float = 0.0  # 1-sigma uncertainty of level

    @property
    def unit(self) -> str:
        return AXIS_UNITS[self.axis]


_OUTPUT_BLOCK_ROWS = 1024


class _OutputRows:
    """Per-frame output rows of ``width`` float64 values, in blocks of :data:`_OUTPUT_BLOCK_ROWS`: a log of hours
    is a few large arrays, not one small array per frame (those pin heap pages; see frame_results)."""

    def __init__(self, width: int):
        self.width = width
        self._blocks: list[np.ndarray] = []
        self._n = 0  # rows in the last block
        self.handed = 0  # rows handed over by take_full (no longer kept)

    def append(self, row) -> None:
        if not self._blocks or self._n == _OUTPUT_BLOCK_ROWS:
            self._blocks.append(np.empty((_OUTPUT_BLOCK_ROWS, self.width)))
            self._n = 0
        self._blocks[-1][self._n] = row
        self._n += 1

    def __len__(self) -> int:
        return (len(self._blocks) - 1) * _OUTPUT_BLOCK_ROWS + self._n if self._blocks else 0

    def take_full(self) -> np.ndarray | None:
        """(n, width) the rows of every block before the last, handed over and no longer kept (None when there
        is only the last block): the last row stays, and :meth:`array` then holds the rows after them."""
        if len(self._blocks) < 2:
            return None
        full, self._blocks = self._blocks[:-1], self._blocks[-1:]
        self.handed += len(full) * _OUTPUT_BLOCK_ROWS
        return np.concatenate(full)

    @property
    def appended(self) -> int:
        """Rows appended so far, handed over or not (the next row's index)."""
        return self.handed + len(self)

    def full_rows(self) -> int:
        """How many rows :meth:`take_full` would hand over now (those of every block before the last)."""
        return max(len(self._blocks) - 1, 0) * _OUTPUT_BLOCK_ROWS

    def add(self, index: int, column: int, delta: float) -> None:
        """Add ``delta`` to row ``index`` (counted from the first row ever appended), ``column``; nothing if
        that row was already handed over (:meth:`take_full`)."""
        offset = index - self.handed
        if 0 <= offset < len(self):
            self._blocks[offset // _OUTPUT_BLOCK_ROWS][offset % _OUTPUT_BLOCK_ROWS, column] += delta

    def last(self) -> np.ndarray:
        """The last row (a view: copy what you keep)."""
        return self._blocks[-1][self._n - 1]

    def array(self) -> np.ndarray:
        """(n, width) every row so far."""
        if not self._blocks:
            return np.zeros((0, self.width))
        return np.concatenate([*self._blocks[:-1], self._blocks[-1][:self._n]])


class DriftTracker:
    """Online estimator of one camera's persistent drift and transient jitter (see the module docstring).

    Args:
        config: thresholds.
        tolerances: axis -> tolerance in display units (e.g. :func:`tolerances_from_geometry`);
            ``config.tolerance_overrides`` take precedence.
        reference: an earlier run's :meth:`reference_level` (``{"near": {axis: v}, "far": {...}}``, optionally
            "both", "noise" and "sigma", the reference level's own 1-sigma, which widens the persistent band and
            enters the levels' sigma); None: measured over the first ``config.reference_window()`` seconds.
        displacement_basis: (M, 2, 6) how the working-range ground moves per unit offset on each axis
            (:func:`~reco_monitor.tracking.ground_displacement_basis` of the camera's calibration); with it a
            burst must also move the ground (``config.burst_must_move_ground``). None: each axis alone.
    """

    def __init__(
        self,
        config: TrackerConfig,
        tolerances: Mapping[str, float],
        reference: Mapping[str, Mapping[str, float]] | None = None,
        displacement_basis: np.ndarray | None = None,
    ):
        self.config = config
        self._ground_projection = _ground_projection(displacement_basis)
        tol = {**{k: float(v) for k, v in tolerances.items()},
               **{k: float(v) for k, v in config.tolerance_overrides.items()}}
        missing = [a for a in AXES if a not in tol]
        if missing:
            raise ValueError(f"tolerances missing for axes {missing}")
        bad = [a for a in AXES if not (math.isfinite(tol[a]) and tol[a] > 0)]
        if bad:
            raise ValueError(f"tolerances must be finite and positive, got {[(a, tol[a]) for a in bad]}")
        unknown = sorted(set(tol) - set(AXES))
        if unknown:
            raise ValueError(f"unknown axes in tolerances: {unknown}")
        self.tolerances: dict[str, float] = {a: tol[a] for a in AXES}
        self._tol = np.tile(np.array([tol[a] for a in AXES]), len(REGIONS))  # (18,)

        self._ref = np.full(_NCH, np.nan)
        self._ref_sigma = np.zeros(_NCH)
        self._sigma = np.full(_NCH, np.nan)
        self._ref_fixed = False
        self._noise_fixed = False
        self._external_reference = reference is not None
        if reference is not None:
            self._ref = self._parse_reference(reference, "level")
            self._ref_fixed = True
            if "noise" in reference:
                self._sigma = self._parse_reference(reference["noise"], "noise")
                self._noise_fixed = True
            if "sigma" in reference:  # the 1-sigma of the reference level itself (e.g. a baseline's)
                ref_sigma = self._parse_reference(reference["sigma"], "sigma")
                self._ref_sigma = np.where(np.isfinite(ref_sigma) & (ref_sigma > 0), ref_sigma, 0.0)

        c = config
        self._reference_s = c.reference_window()
        self._hampel = Window(c.hampel_window_s)
        self._levelw = Window(c.level_window_s)
        self._energy = Window(c.transient_window_s)
        self._review = Window(c.review_window_s)
        self._t0: float | None = None
        self._t_last: float | None = None
        self._finished = False
        # reference-period buffers (bounded by the reference window)
        self._ref_rows: list[np.ndarray] = []
        self._noise_buf = np.full((max(c.min_noise_samples, c.noise_max_samples), _NCH), np.nan)
        self._noise_n = np.zeros(_NCH, dtype=int)
        self._noise_pushes = 0
        self._prev_clean = np.full(_NCH, np.nan)
        self._last_beyond_t = np.full(_NCH, -math.inf)  # when each channel last stood out of the Hampel band
        # per channel, the last sample the Hampel filter replaced: (t, its filtered row, its transient row, its
        # output row index, raw - replacement), put back if the channel stands out again (_restore_motion)
        self._held_out: list[tuple | None] = [None] * _NCH
        self._n_level = np.zeros(_NCH, dtype=int)
        self._settle = SettledLevel(_NCH, c.segment_k, c.hold_s, c.settle_clip_k)
        # jitter RMS accumulators
        self._tr_sq = np.zeros(_NCH)
        self._tr_n = np.zeros(_NCH)
        # evidence after the reference window: frames fed, and per axis those with an estimate (near or far)
        self._watched_frames = 0
        self._measured_frames = np.zeros(_NA, dtype=int)
        self._last_measured_t = np.full(_NA, np.nan)
        # per-frame output rows
        self._out_t = _OutputRows(1)
        self._out_raw = _OutputRows(_NCH)
        self._out_clean = _OutputRows(_NCH)
        self._out_level = _OutputRows(_NCH)
        # detectors on the near and far channels, and the episodes they found (in the order found)
        self._transient = TransientDetector(c.transient(), _DETECT)
        self._persistent = PersistentDetector(c.persistent(), _NA)
        self._alert_rules = AlertRules(c.alert(), self.tolerances, _NA)
        self._raw_episodes: list[RegionEpisode] = []

    def set_tolerances(self, tolerances: Mapping[str, float]) -> None:
        """Change some axes' tolerances from now on (display units; ``config.tolerance_overrides`` still win):
        when the estimator that carries an axis changes (the fused estimator falls back to RECO after a long
        homography gap, and back)."""
        for axis, value in tolerances.items():
            if axis not in AXES:
                raise ValueError(f"unknown axis {axis!r}")
            if axis in self.config.tolerance_overrides:
                continue
            if not (math.isfinite(float(value)) and float(value) > 0):
                raise ValueError(f"tolerance of {axis} must be finite and positive, got {value}")
            self.tolerances[axis] = float(value)
        self._tol = np.tile(np.array([self.tolerances[a] for a in AXES]), len(REGIONS))
        self._alert_rules.tolerances = dict(self.tolerances)

    # ------------------------------------------------------------------ construction helpers

    @staticmethod
    def _parse_reference(reference: Mapping[str, Mapping[str, float]], what: str) -> np.ndarray:
        out = np.full(_NCH, np.nan)
        for r, region in enumerate(REGIONS[:2]):
            if region not in reference:
                raise ValueError(f"reference {what} needs a {region!r} entry (axis -> value)")
            for a, axis in enumerate(AXES):
                out[r * _NA + a] = float(reference[region][axis])
        if "both" in reference:
            for a, axis in enumerate(AXES):
                out[2 * _NA + a] = float(reference["both"][axis])
        else:
            out[2 * _NA:] = 0.5 * (out[:_NA] + out[_NA:2 * _NA])
        return out

    @classmethod
    def fit(
        cls,
        t_s: np.ndarray,
        near: np.ndarray,
        far: np.ndarray,
        config: TrackerConfig,
        tolerances: Mapping[str, float],
        reference: Mapping[str, Mapping[str, float]] | None = None,
        displacement_basis: np.ndarray | None = None,
    ) -> "DriftTracker":
        """Track a whole series: ``t_s`` (N,), ``near`` and ``far`` (N, 6) display units; then :meth:`finish`."""
        t_s = np.asarray(t_s, dtype=float)
        near = np.asarray(near, dtype=float)
        far = np.asarray(far, dtype=float)
        if near.shape != (len(t_s), _NA) or far.shape != (len(t_s), _NA):
            raise ValueError(f"near and far must be ({len(t_s)}, 6), got {near.shape} and {far.shape}")
        tracker = cls(config, tolerances, reference, displacement_basis)
        for i in range(len(t_s)):
            tracker.update(float(t_s[i]), near[i], far[i])
        tracker.finish(float(t_s[-1]) if len(t_s) else 0.0)
        return tracker

    # ------------------------------------------------------------------ per frame

    def update(self, t_s: float, near: np.ndarray, far: np.ndarray) -> None:
        """Feed one frame: ``near`` and ``far`` (6,) in display units (NaN: the estimate is missing)."""
        if self._finished:
            raise RuntimeError("DriftTracker.update after finish()")
        t = float(t_s)
        if self._t_last is not None and t <= self._t_last:
            raise ValueError(f"t_s must increase: {t} after {self._t_last}")
        near = np.asarray(near, dtype=float).reshape(_NA)
        far = np.asarray(far, dtype=float).reshape(_NA)
        both = np.where(np.isfinite(near) & np.isfinite(far), 0.5 * (near + far),
                        np.where(np.isfinite(near), near, far))
        x = np.concatenate([near, far, both])
        if self._t0 is None:
            self._t0 = t
            self._persistent.fit(t, external_reference=self._external_reference)
        self._t_last = t
        c = self.config
        elapsed = t - self._t0

        # 1. Hampel pre-filter (trailing window, current sample included)
        self._hampel.push(t, x)
        h = self._hampel.array()
        med, _ = nanmedian_columns(h)
        mad, _ = nanmedian_columns(np.abs(h - med))
        scale = MAD_TO_SIGMA * mad
        scale = np.where(np.isfinite(self._sigma), np.maximum(scale, self._sigma), scale)
        beyond = np.isfinite(x) & (np.abs(x - med) > c.hampel_k * scale) & (scale > 0)
        outlier = beyond & (t - self._last_beyond_t > c.hampel_window_s)  # two within the window are motion
        self._last_beyond_t = np.where(beyond, t, self._last_beyond_t)
        clean = np.where(outlier, med, x)
        self._restore_motion(beyond & ~outlier, t)

        # noise and reference from the reference period
        in_reference = elapsed < self._reference_s
        d = clean - self._prev_clean
        self._prev_clean = np.where(np.isfinite(clean), clean, self._prev_clean)
        if not self._noise_fixed:
            self._collect_noise(d)
        if not self._ref_fixed:
            if in_reference:
                self._ref_rows.append(clean)
            else:
                self._fix_reference()

        if not in_reference:
            measured = np.isfinite(both)
            self._watched_frames += 1
            self._measured_frames += measured
            self._last_measured_t = np.where(measured, t, self._last_measured_t)

        # 2. level and transient part
        self._levelw.push(t, clean)
        level, n_level = nanmedian_columns(self._levelw.array())
        tr = clean - level
        self._energy.push(t, tr)
        amp = oscillation_amplitude(self._energy.array(), c.transient_trim, self._sigma)
        sigma_level = MEDIAN_EFFICIENCY * self._sigma / np.sqrt(np.maximum(n_level, 1))
        self._n_level = n_level

        # 3. settled level
        self._settle.update(t, clean, level, sigma_level, self._sigma, self._levelw)

        ok = np.isfinite(tr)
        warm = elapsed >= c.level_window_s
        if warm:
            self._tr_sq += np.where(ok, tr * tr, 0.0)
            self._tr_n += ok

        if c.review_bursts:
            self._review.push(t, clean)
        self._out_t.append(t)
        self._out_raw.append(x)
        self._out_clean.append(clean)
        self._out_level.append(level)
        for ch in np.nonzero(outlier)[0]:
            self._held_out[ch] = (t, clean, tr, self._out_clean.appended - 1, float(x[ch] - med[ch]))

        if not np.isfinite(self._sigma).any() or not warm:
            return
        self._detect_transients(t, tr, amp)
        if self._ref_fixed:
            self._detect_persistent(t, level, sigma_level)

    def _restore_motion(self, motion: np.ndarray, t: float) -> None:
        """Put back the sample the Hampel filter replaced on each channel in ``motion`` (18,) (beyond the band
        again within ``hampel_window_s``): it stood alone when it came, and it was the first of a motion. At
        10 fps a fast shake's first swing, its largest, is one frame; replaced, the shake looked half its size.
        The row objects are those the level, review and reference windows hold, so one change reaches them."""
        for ch in np.nonzero(motion)[0]:
            held, self._held_out[ch] = self._held_out[ch], None
            if held is None or t - held[0] > self.config.hampel_window_s:
                continue
            _, clean_row, transient_row, index, delta = held
            clean_row[ch] += delta
            transient_row[ch] += delta
            self._out_clean.add(index, ch, delta)

    def _collect_noise(self, d: np.ndarray) -> None:
        """Keep first differences of calm frames (no transient or excursion on the axis) until the buffer is full."""
        busy = (self._transient.active | self._persistent.busy).reshape(2, _NA).any(axis=0)
        take = np.isfinite(d) & ~np.tile(busy, len(REGIONS)) & (self._noise_n < self._noise_buf.shape[0])
        if not take.any():
            return
        cols = np.nonzero(take)[0]
        self._noise_buf[self._noise_n[cols], cols] = d[cols]
        self._noise_n[cols] += 1
        self._noise_pushes += 1
        few = self._noise_n < 5 * self.config.min_noise_samples
        if few.any() or self._noise_pushes % 10 == 0:
            self._update_noise()

    def _update_noise(self) -> None:
        med, n = nanmedian_columns(np.abs(self._noise_buf))
        sigma = med / (MEDIAN_HALFNORMAL * math.sqrt(2.0))
        ok = (n >= self.config.min_noise_samples) & np.isfinite(sigma)
        self._sigma = np.where(ok, np.maximum(sigma, 1e-9), self._sigma)

    def _fix_reference(self) -> None:
        rows = np.asarray(self._ref_rows) if self._ref_rows else np.full((1, _NCH), np.nan)
        ref, n = nanmedian_columns(rows)
        self._ref = ref
        sigma = np.where(np.isfinite(self._sigma), self._sigma, 0.0)
        self._ref_sigma = MEDIAN_EFFICIENCY * sigma / np.sqrt(np.maximum(n, 1))
        self._ref_fixed = True
        self._ref_rows = []

    def _provisional_reference(self) -> np.ndarray:
        if self._ref_fixed:
            return self._ref
        if not self._ref_rows:
            return np.full(_NCH, np.nan)
        return nanmedian_columns(np.asarray(self._ref_rows))[0]

    def _settled(self, ch: int, since_s: float = -math.inf) -> tuple[float, float]:
        """Settled level minus reference of channel ``ch`` and its 1-sigma uncertainty.

        The current segment's, unless it is younger than ``hold_s`` and a segment that held at least that long
        began at or after ``since_s`` (the episode's onset) and ended less than ``hold_s`` ago: a wobble at the
        end of a log then does not replace the level the camera sat at.
        """
        # (a segment starts with its level window's samples: one the onset began can start that much before it)
        mean, n = self._settle.mean(ch, self._t_last, since_s - self.config.level_window_s)
        if n <= 0:
            return float("nan"), float("nan")
        sig = self._sigma[ch] if np.isfinite(self._sigma[ch]) else 0.0
        return float(mean - self._ref[ch]), float(math.hypot(sig / math.sqrt(n), self._ref_sigma[ch]))

    def _onset(self, ch: int, t: float, dev: float, provisional: float) -> float:
        """When the change confirmed now on channel ``ch`` (level - reference ``dev``) began, read off the
        filtered per-frame values rather than the trailing level (whose lag and whose wander in a tight band
        date a step seconds early): the earliest frame, within ``onset_lookback_s``, from which the values
        smoothed over ``onset_smooth_s`` stay beyond ``onset_fraction`` of ``dev`` (from the reference, on its
        side) on at least ``onset_stay`` of the frames up to now, and not before the last stretch of more than
        ``onset_gap_s`` within it. A step is dated to its first frame, a ramp
        to the time it passed that fraction (its start plus that fraction of its length). NaN when the
        values say nothing (the provisional onset stands)."""
        c = self.config
        if not math.isfinite(dev) or dev == 0.0:
            return float("nan")
        times = self._out_t.array()[:, 0]
        keep = times >= t - c.onset_lookback_s
        times = times[keep]
        y = math.copysign(1.0, dev) * (self._out_clean.array()[keep, ch] - self._ref[ch])
        if len(times) < 3:
            return float("nan")
        half = max(1, int(round(0.5 * c.onset_smooth_s / max(np.median(np.diff(times)), 1e-6))))
        yf = np.where(np.isfinite(y), y, np.nan)
        pad = np.pad(yf, half, mode="edge")
        win = np.lib.stride_tricks.sliding_window_view(pad, 2 * half + 1)
        smooth, _ = nanmedian_columns(win.T)
        beyond = (smooth > c.onset_fraction * abs(dev)).astype(float)
        beyond[~np.isfinite(smooth)] = np.nan
        # share of the frames from i to now that are beyond (finite ones only)
        finite = np.isfinite(beyond)
        cnt = np.cumsum(finite[::-1])[::-1]
        hit = np.cumsum(np.where(finite, beyond, 0.0)[::-1])[::-1]
        with np.errstate(divide="ignore", invalid="ignore"):
            share = np.where(cnt > 0, hit / np.maximum(cnt, 1), 0.0)
        ok = (share >= c.onset_stay) & (beyond == 1.0)
        # stretches of consecutive frames back within the fraction: the onset comes after the last long one
        edges = np.diff(np.r_[0, (np.isfinite(beyond) & (beyond == 0.0)).astype(int), 0])
        starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0] - 1
        long_ends = ends[times[ends] - times[starts] > c.onset_gap_s]
        if len(long_ends):
            ok[: long_ends[-1] + 1] = False
        if not ok.any():
            return float("nan")
        return float(times[int(np.argmax(ok))])

    # ------------------------------------------------------------------ detectors

    def _detect_transients(self, t: float, tr: np.ndarray, amp: np.ndarray) -> None:
        thr = self._transient_thresholds()[:_DETECT]
        for burst in self._transient.update(t, tr, amp, thr):
            self._record_transient(burst)

    def _transient_thresholds(self) -> np.ndarray:
        """(18,) the transient threshold per channel: the tolerance, or ``transient_noise_k`` noise sigmas."""
        return np.maximum(self._tol, self.config.transient_noise_k * self._sigma)

    def _record_transient(self, burst: Burst) -> None:
        """A finished burst -> a transient episode, recorded unless the persistent detector holds or drops it."""
        ch = burst.channel
        region, axis = divmod(ch, _NA)
        if self.config.review_bursts and self._is_level_change(burst):
            return
        ref = self._provisional_reference()
        lvl = self._levelw.array()
        level = nanmedian_columns(lvl)[0] if len(lvl) else np.full(_NCH, np.nan)
        ep = RegionEpisode(
            kind="transient", axis=axis, region=region, start_s=burst.start_s, end_s=burst.end_s,
            peak=burst.peak, level=float(level[ch] - ref[ch]), level_sigma=0.0,
            level_both=float(level[2 * _NA + axis] - ref[2 * _NA + axis]), level_both_sigma=0.0,
            confidence=confidence(burst.amp_max / burst.threshold),
        )
        self._raw_episodes.extend(self._persistent.admit(ep))

    def _is_level_change(self, burst: Burst) -> bool:
        """Whether a finished burst is one change of the level, or one excursion that returns, rather than
        jitter. The filtered values from a level window before the burst to now are judged (a burst that
        began before the review window is not: False):

        * a step or a ramp that does not return is not a transient, though the trailing level's lag makes it
          look like one until the level catches up: less their best single transition
          (:func:`transition_residual`), the values must still reach the burst's threshold (the same sliding
          amplitude) somewhere in the burst;
        * with ``burst_must_swing``, a shaking camera swings to both sides of its rest, while a single dip or
          bump that comes back (an estimator misled for a second by traffic over its ground) does not: a
          burst that the best single excursion of the values explains (:func:`excursion_residual`: the
          residual stays within the threshold) and that never goes beyond the rest on the other side by
          ``swing_fraction`` of the threshold is no transient either.
        """
        c = self.config
        times = np.asarray(self._review.t)
        first = burst.start_s - c.level_window_s
        if not len(times) or times[0] > first + 1e-9:
            return False
        keep = times >= first - 1e-9
        times = times[keep]
        review = self._review.array()[keep]
        values = review[:, burst.channel]
        after_change = transition_residual(times, values)[0]
        if self._burst_amplitude(burst, times, after_change) <= burst.threshold:
            return True
        if c.burst_must_move_ground and self._ground_projection is not None:
            seen = self._as_ground_motion(burst, review, times)
            if self._burst_amplitude(burst, times, transition_residual(times, seen)[0]) <= burst.threshold:
                return True
        # (one excursion after the best transition was also tried: with two components, a shake of twice the
        # tolerance whose second swing is half its first was explained away; reco_monitor/RESULTS.md)
        return c.burst_must_swing and self._is_one_excursion(burst, times, values)

    def _as_ground_motion(self, burst: Burst, review: np.ndarray, times: np.ndarray) -> np.ndarray:
        """The joint motion of the burst's region (six axes) in ``review`` (n, 18: the review window's filtered
        values at ``times``) as the burst's axis would have to move to displace the working-range ground the
        same way (least squares on the ground displacement): the axis's own values plus the other axes' changes
        from their rest before the burst, weighted by how much of their ground motion looks like this axis's.
        NaN where the axis itself has no value."""
        region, axis = divmod(burst.channel, _NA)
        values = review[:, region * _NA:(region + 1) * _NA]
        before = times < burst.start_s - 1e-9
        rest = nanmedian_columns(values[before] if before.any() else values)[0]
        change = np.nan_to_num(values - rest, nan=0.0)
        weights = self._ground_projection[axis].copy()
        weights[axis] = 0.0
        return values[:, axis] + change @ weights

    def _is_one_excursion(self, burst: Burst, times: np.ndarray, values: np.ndarray) -> bool:
        """Whether the best single excursion of ``values`` explains the burst (the residual stays within its
        threshold) and the values never go beyond the rest on the other side by ``swing_fraction`` of it."""
        residual, (_, _, rest, level) = excursion_residual(times, values)
        if not np.isfinite(rest - level) or self._burst_amplitude(burst, times, residual) > burst.threshold:
            return False
        other_side = np.clip(np.sign(rest - level) * (values - rest), 0.0, None)  # beyond the rest, away from it
        return self._burst_amplitude(burst, times, other_side) < self.config.swing_fraction * burst.threshold

    def _burst_amplitude(self, burst: Burst, times: np.ndarray, residual: np.ndarray) -> float:
        """The largest sliding transient amplitude of ``residual`` (at ``times``) within the burst."""
        c = self.config
        sigma = self._sigma[burst.channel:burst.channel + 1]
        sigma = np.where(np.isfinite(sigma), sigma, 0.0)
        amp_max = 0.0
        for j in np.nonzero((times >= burst.start_s - 1e-9) & (times <= burst.end_s + 1e-9))[0]:
            window = residual[(times > times[j] - c.transient_window_s) & (times <= times[j])]
            amp = oscillation_amplitude(window[:, None], c.transient_trim, sigma)[0]
            if np.isfinite(amp):
                amp_max = max(amp_max, float(amp))
        return amp_max

    def _detect_persistent(self, t: float, level: np.ndarray, sigma_level: np.ndarray) -> None:
        dev = level - self._ref
        sd = np.sqrt(sigma_level**2 + self._ref_sigma**2)
        record, confirmed = self._persistent.update(t, dev, sd, self._tol, self._settled, self._onset)
        self._raw_episodes.extend(record)
        for conf in confirmed:
            self._alert_rules.recalibrate(t, conf)
        self._alert_rules.update(t, dev, self._persistent.threshold, self._persistent.persistent)

    # ------------------------------------------------------------------ end of log

    def finish(self, t_end_s: float) -> None:
        """Close open transients at ``t_end_s``, drop undecided excursions, finalise persistent levels."""
        if self._finished:
            return
        if not self._ref_fixed and self._ref_rows:
            self._fix_reference()
        thr = self._transient_thresholds()[:_DETECT]
        for burst in self._transient.finish(t_end_s, thr):
            self._record_transient(burst)
        self._raw_episodes.extend(self._persistent.finish(self._settled))
        self._finished = True

    # ------------------------------------------------------------------ results

    @property
    def episodes(self) -> list[TrackedEpisode]:
        """Detected episodes, near/far overlaps on one axis merged into region "both", by start time."""
        gap = self.config.merge_gap_s
        out: list[TrackedEpisode] = []
        groups: dict[tuple[str, int], list[RegionEpisode]] = {}
        for ep in self._raw_episodes:
            groups.setdefault((ep.kind, ep.axis), []).append(ep)
        for (kind, axis), eps in groups.items():
            eps = sorted(eps, key=lambda e: e.start_s)
            clusters: list[list[RegionEpisode]] = []
            cluster_end = -math.inf
            for ep in eps:
                end = math.inf if ep.end_s is None else ep.end_s
                if clusters and ep.start_s <= cluster_end + gap:
                    clusters[-1].append(ep)
                    cluster_end = max(cluster_end, end)
                else:
                    clusters.append([ep])
                    cluster_end = end
            for cl in clusters:
                out.append(self._merge(kind, axis, cl))
        out.sort(key=lambda e: (e.start_s, AXES.index(e.axis)))
        return out

    @staticmethod
    def _merge(kind: str, axis: int, cl: list[RegionEpisode]) -> TrackedEpisode:
        regions = {ep.region for ep in cl}
        both = len(regions) > 1
        ends = [ep.end_s for ep in cl]
        end = None if any(e is None for e in ends) else max(ends)
        # the level of the most recent member (open ones are refreshed every frame)
        last = max(cl, key=lambda e: (e.end_s is None, e.end_s or 0.0, e.start_s))
        confirmed = [ep.confirmed_s for ep in cl if ep.confirmed_s is not None]
        return TrackedEpisode(
            kind=kind, axis=AXES[axis], region="both" if both else REGIONS[cl[0].region],
            start_s=min(ep.start_s for ep in cl), end_s=end, peak=max(ep.peak for ep in cl),
            level=last.level_both if both else last.level,
            confidence=max(ep.confidence for ep in cl),
            confirmed_s=min(confirmed) if confirmed else None,
            level_sigma=last.level_both_sigma if both else last.level_sigma,
        )

    @property
    def alerts(self) -> list[TrackerAlert]:
        """Alerts in time order: recalibrate once per persistent episode, warn at most once per excursion."""
        return list(self._alert_rules.alerts)

    def persistent_offset(self) -> tuple[np.ndarray, np.ndarray]:
        """(6,) level minus reference of the open persistent episode per axis (0 where none) and (6,) 1-sigma."""
        offset = np.zeros(_NA)
        sigma = np.zeros(_NA)
        for ep in self.episodes:
            if ep.kind == "persistent" and ep.end_s is None and math.isfinite(ep.level):
                a = AXES.index(ep.axis)
                offset[a] = ep.level
                sigma[a] = ep.level_sigma if math.isfinite(ep.level_sigma) else 0.0
        return offset, sigma

    def current_level(self) -> dict[str, np.ndarray] | None:
        """The latest tracked level per region ("near", "far", "both"; (6,) display units), None before any frame."""
        if not len(self._out_level):
            return None
        level = self._out_level.last()
        return {r: level[i * _NA:(i + 1) * _NA].copy() for i, r in enumerate(REGIONS)}

    def take_track_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """The per-frame output rows in full blocks of 1024, oldest first, handed over and no longer kept: (t (n,),
        value, filtered, level (n, 18)), or None while there is no full block. :meth:`tracks` then holds only the
        rows after them, and ``tracks(rows)`` turns taken rows into the same table (for a caller that keeps
        them on disk: reco_monitor.streaming; the numbers are not changed). Blocks wait while a row in them may
        still be given back by the pre-filter (:meth:`_restore_motion`), so taken rows are final."""
        if self._t_last is not None:
            window_s = self.config.hampel_window_s
            for ch, held in enumerate(self._held_out):
                if held is not None and held[0] + window_s <= self._t_last:
                    self._held_out[ch] = None  # no later frame is within the window of it
        first_kept = self._out_clean.handed + self._out_clean.full_rows()
        if any(held is not None and held[3] < first_kept for held in self._held_out):
            return None
        t = self._out_t.take_full()
        if t is None:
            return None
        return t[:, 0], self._out_raw.take_full(), self._out_clean.take_full(), self._out_level.take_full()

    def tracks(self, rows: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None) -> pd.DataFrame:
        """Per frame, axis and region: t_s, axis, region, value (input), filtered, level, transient, reference.

        The rows the tracker still holds (all of them unless :meth:`take_track_rows` took some), or ``rows``
        as it returned them; the reference column is the current reference either way."""
        if rows is None:
            n = len(self._out_t)
            if n == 0:
                return pd.DataFrame({k: pd.Series(dtype=float) for k in ("t_s", "value", "filtered", "level",
                                                                            "transient", "reference")}
                                    ).assign(axis=[], region=[])
            t_s, raw, clean, level = self._out_t.array()[:, 0], self._out_raw.array(), self._out_clean.array(), \
                self._out_level.array()
        else:
            t_s, raw, clean, level = rows
            n = len(t_s)
        ref = self._provisional_reference()
        axes = np.array(AXES * len(REGIONS))
        regions = np.repeat(np.array(REGIONS), _NA)
        return pd.DataFrame({
            "t_s": np.repeat(t_s, _NCH),
            "axis": np.tile(axes, n),
            "region": np.tile(regions, n),
            "value": raw.reshape(-1),
            "filtered": clean.reshape(-1),
            "level": level.reshape(-1),
            "transient": (clean - level).reshape(-1),
            "reference": np.tile(ref, n),
        })

    def verdict(self) -> str:
        """"drift" if any persistent episode, else "jitter" if any transient one, else "healthy" when every axis
        was measured enough to say so (:meth:`unmeasured_axes`), else "unknown" (:meth:`evidence_gap` says why)."""
        kinds = {ep.kind for ep in self._raw_episodes}
        if "persistent" in kinds:
            return "drift"
        if "transient" in kinds:
            return "jitter"
        return "unknown" if self.unmeasured_axes() else "healthy"

    def evidence_gap(self) -> str | None:
        """Why the axes of :meth:`unmeasured_axes` give no evidence of health (None when there are none): their
        measured frames and when they were last measured."""
        unmeasured = self.unmeasured_axes()
        if not unmeasured:
            return None
        least = int(min(self._measured_frames[DISPLAY_NAMES.index(a)] for a in unmeasured))
        last = self._last_measured_t[[DISPLAY_NAMES.index(a) for a in unmeasured]]
        since = f"last at {np.nanmax(last):.1f} s" if np.isfinite(last).any() else "never"
        return (f"{', '.join(unmeasured)} measured on as few as {least} of the {self._watched_frames} frames after "
                f"the reference window ({since}); healthy needs {self.config.min_measured_share:.0%} of them")

    def coverage(self) -> dict:
        """The evidence after the reference window: ``frames`` fed, and per axis (display names) the frames with
        an estimate (``measured``) and the time of the last one (``last_measured_s``, None: never)."""
        return {"frames": int(self._watched_frames),
                "measured": {n: int(v) for n, v in zip(DISPLAY_NAMES, self._measured_frames)},
                "last_measured_s": {n: (float(v) if np.isfinite(v) else None)
                                    for n, v in zip(DISPLAY_NAMES, self._last_measured_t)}}

    def unmeasured_axes(self) -> list[str]:
        """Display names of the axes measured on fewer than ``min_measured_share`` of the frames after the
        reference window (none before ``min_noise_samples`` such frames)."""
        n = self._watched_frames
        if n < self.config.min_noise_samples:
            return []
        short = self._measured_frames < self.config.min_measured_share * n
        return [name for name, s in zip(DISPLAY_NAMES, short) if s]

    def jitter_rms(self) -> np.ndarray:
        """(6,) RMS of the transient part (filtered - level) of the combined near/far series, noise included."""
        ch = slice(2 * _NA, 3 * _NA)
        n = self._tr_n[ch]
        return np.where(n > 0, np.sqrt(self._tr_sq[ch] / np.maximum(n, 1)), np.nan)

    def noise_sigma(self) -> np.ndarray:
        """(3, 6) per-frame noise sigma estimate per region (near, far, both) and axis."""
        return self._sigma.reshape(len(REGIONS), _NA).copy()

    def thresholds(self) -> dict[str, np.ndarray]:
        """(3, 6) effective thresholds per region and axis right now: persistent (level) and transient."""
        sigma_level = MEDIAN_EFFICIENCY * self._sigma / np.sqrt(np.maximum(self._n_level, 1))
        sd = np.sqrt(sigma_level**2 + self._ref_sigma**2)
        persistent = self._persistent.thresholds(self._tol, sd)
        transient = self._transient_thresholds()
        return {"persistent": persistent.reshape(3, _NA), "transient": transient.reshape(3, _NA)}

    def reference_level(self) -> dict:
        """The reference in the form ``reference=`` accepts: {"near"|"far"|"both": {axis: v}, "noise": {...}}."""
        ref = self._provisional_reference()
        out: dict = {}
        for r, region in enumerate(REGIONS):
            out[region] = {axis: float(ref[r * _NA + a]) for a, axis in enumerate(AXES)}
        out["noise"] = {region: {axis: float(self._sigma[r * _NA + a]) for a, axis in enumerate(AXES)}
                        for r, region in enumerate(REGIONS)}
        return out

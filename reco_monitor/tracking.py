"""Separate transient jitter from persistent drift in one camera's per-frame offset estimates.

The model gives, per frame, a near-range and a far-range offset ``[roll, pitch, yaw, tx, ty, tz]`` in
display units (degrees, metres; see the project conventions). Those estimates are noisy, now and then wild,
sometimes missing (NaN) and carry a site-dependent constant bias, so every change is measured against a
*reference*: the robust level of the first ``reference_s`` seconds, or one passed in from an earlier run
(:meth:`DriftTracker.reference_level`).

Per channel (region near / far / both = mean of the two, times axis; 18 channels, all vectorised):

1. **Pre-filter** (causal Hampel, ``hampel_window_s``): an isolated sample further than ``hampel_k`` robust
   sigmas from the trailing median is replaced by that median ("filtered value"); a second such sample within
   the window is kept (the camera is really moving: the onset of a jitter burst or a step; a fast shake
   sampled as +A, 0, -A, 0 never stands out twice in a row).
2. **Level**: trailing median of the filtered values over ``level_window_s``. **Transient part** =
   filtered value - level.
3. **Settled level**: a winsorised running mean of the filtered values that restarts whenever the level
   leaves it by more than ``segment_k`` sigmas; it is what a persistent episode reports (precise once the
   camera has stopped moving), except that a segment younger than ``hold_s`` (a wobble at the end of the log)
   does not replace the last one since the episode's onset that held that long (if it ended within ``hold_s``).
4. **Noise sigma** per channel: from the first differences of the filtered values in the reference period
   (lower quartile of ``|diff|``, so a jitter burst inside the reference inflates it little).

Detectors run on the near and far channels (the "both" channel only supplies the level that a merged
episode reports):

* **Persistent** (tolerance band with debounce): the level leaves ``reference +- thr`` with
  ``thr = max(tolerance, level_noise_k * sigma(level - reference))``; a *warn* alert fires at once
  (``warn_fraction`` of ``thr``); if it is still beyond after ``hold_s`` the episode is confirmed and one
  *recalibrate* alert fires per axis. An excursion that comes back within ``thr`` for ``clear_s`` is dropped.
  The onset is found retrospectively: the last time the level was within ``band_k`` sigmas of the reference,
  minus half the level window (the trailing median's lag). A confirmed episode stays open (``end_s`` None)
  unless the level returns within ``thr`` for ``hold_s``.
* **Transient** on the transient part: ``amp``, the amplitude of an oscillation with the energy of the
  transient part over ``transient_window_s`` (a trimmed mean of squares, noise removed, so that an outlier
  the pre-filter missed does not count; ~|x| of a short offset) against
  ``max(tolerance, transient_noise_k * sigma)``; the episode closes once ``amp`` has stayed below for
  ``transient_clear_s``. A transient that overlaps the start of a persistent excursion (the blip a step makes
  before the trailing level catches up) is dropped when that excursion is confirmed.

Near and far episodes of the same kind on the same axis that overlap in time are merged into one with
region "both". Tolerances come from :func:`tolerances_from_geometry` (metres of ground displacement at a
working range, turned into display units per axis), overridable per axis in :class:`TrackerConfig`.

Memory: per-frame output rows are kept (for :meth:`DriftTracker.tracks`, in blocks of 1024 rows); every window
is a bounded deque, and the reference buffer is bounded by ``reference_s``. Cost per update is a few small sorts.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Mapping

import numpy as np
import pandas as pd

from reco.geometry import AXES, AXIS_UNITS, ROTATION_AXES

__all__ = [
    "REGIONS",
    "TrackerConfig",
    "TrackedEpisode",
    "TrackerAlert",
    "DriftTracker",
    "tolerances_from_geometry",
]

#: Regions of the per-frame channels, in storage order ("both" = mean of near and far).
REGIONS: tuple[str, ...] = ("near", "far", "both")
_NA = len(AXES)
_NCH = len(REGIONS) * _NA  # channel index = region * 6 + axis
_DETECT = 2 * _NA  # near and far channels carry detectors
_MEDIAN_EFF = math.sqrt(math.pi / 2.0)  # sd of a median / sd of a mean, Gaussian noise
_MEDIAN_HALFNORMAL = 0.67448975  # median of |N(0, 1)|
_MAX_RATE_HZ = 200.0  # hard bound on window lengths (samples per second)

_IDLE, _EXCURSION, _PERSISTENT = 0, 1, 2


@dataclass
class TrackerConfig:
    """Every threshold of :class:`DriftTracker` (times in seconds, display units: degrees / metres)."""

    reference_s: float = 60.0  # the reference is the robust level of the first reference_s seconds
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
    band_k: float = 2.0  # onset: last time the level was within band_k sigmas of the reference
    segment_k: float = 4.0  # settled level restarts when the level leaves it by this many sigmas
    clear_s: float = 1.0  # an unconfirmed excursion is dropped after this long back within tolerance
    warn_fraction: float = 1.0  # warn when the level passes this fraction of the persistent threshold ...
    warn_after_s: float = 2.0  # ... and stays beyond it this long (a brief wander of the level is not news)
    merge_gap_s: float = 1.0  # near/far episodes this close in time count as overlapping
    noise_max_samples: int = 600  # noise sigma from up to this many first differences of calm frames per channel
    min_noise_samples: int = 10  # differences needed before the noise sigma (and detection) is used
    min_transient_s: float = 0.5  # shorter excursions of the transient amplitude are noise, not jitter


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


@dataclass
class TrackerAlert:
    """One alert (a line of alerts.jsonl; the replay adds the camera and the corrected extrinsic)."""

    t_s: float
    severity: str  # warn | recalibrate
    axis: str
    magnitude: float  # signed level minus reference at t_s, display units
    unit: str
    message: str


@dataclass
class _RawEpisode:
    kind: str
    axis: int
    region: int  # 0 near, 1 far
    start_s: float
    end_s: float | None
    peak: float
    level: float
    level_sigma: float
    level_both: float
    level_both_sigma: float
    confidence: float
    confirmed_s: float | None = None


def nanmedian_columns(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column medians ignoring NaN (NaN where a column has none) and the finite counts; no warnings."""
    s = np.sort(a, axis=0)  # NaN sort last
    n = np.isfinite(a).sum(axis=0)
    cols = np.arange(a.shape[1])
    lo = np.maximum((n - 1) // 2, 0)
    hi = np.maximum(n // 2, 0)
    med = 0.5 * (s[lo, cols] + s[hi, cols])
    return np.where(n > 0, med, np.nan), n


def _keep_count(n: np.ndarray | int, trim: float) -> np.ndarray:
    return np.maximum(np.asarray(n) - np.ceil(trim * np.asarray(n)).astype(int), 1)


@lru_cache(maxsize=64)
def _trim_constants(trim: float, n_max: int = 64, draws: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """E[trimmed mean of z^2] for n = 0..n_max samples: z ~ N(0, 1) (noise) and z = sin(uniform phase) (an
    oscillation of unit amplitude); Monte Carlo with a fixed seed, so deterministic."""
    rng = np.random.default_rng(12345)
    noise = np.ones(n_max + 1)
    sine = np.full(n_max + 1, 0.5)
    for n in range(1, n_max + 1):
        keep = int(_keep_count(n, trim))
        z = np.sort(rng.standard_normal((draws, n)) ** 2, axis=1)[:, :keep]
        s = np.sort(np.sin(rng.uniform(0, 2 * np.pi, (draws, n))) ** 2, axis=1)[:, :keep]
        noise[n], sine[n] = z.mean(), s.mean()
    return noise, sine


def _transient_amplitude(a: np.ndarray, trim: float, sigma: np.ndarray) -> np.ndarray:
    """Amplitude of the oscillation whose trimmed mean square (the largest ``trim`` of the finite squares
    dropped, so that a few outliers do not count) matches that of the columns of ``a``, noise ``sigma`` removed."""
    sq = np.where(np.isfinite(a), a * a, np.inf)
    sq.sort(axis=0)
    n = np.isfinite(sq).sum(axis=0)
    keep = _keep_count(n, trim)
    cs = np.cumsum(np.where(np.isfinite(sq), sq, 0.0), axis=0)
    tm = cs[np.minimum(keep, len(a)) - 1, np.arange(a.shape[1])] / keep
    noise, sine = _trim_constants(float(trim))
    idx = np.minimum(n, len(noise) - 1)
    amp = np.sqrt(np.maximum(tm - noise[idx] * sigma**2, 0.0) / sine[idx])
    return np.where(n > 0, amp, np.nan)


def _confidence(ratio: float) -> float:
    if not math.isfinite(ratio):
        return 0.0
    return float(min(1.0, max(0.0, 0.5 * ratio)))


class _Window:
    """Trailing time window of (18,) rows, bounded in time and in length."""

    def __init__(self, seconds: float):
        self.seconds = float(seconds)
        self.t: deque[float] = deque(maxlen=max(2, int(math.ceil(seconds * _MAX_RATE_HZ)) + 1))
        self.rows: deque[np.ndarray] = deque(maxlen=self.t.maxlen)

    def push(self, t: float, row: np.ndarray) -> None:
        self.t.append(t)
        self.rows.append(row)
        while self.t and self.t[0] <= t - self.seconds:
            self.t.popleft()
            self.rows.popleft()

    def array(self) -> np.ndarray:
        return np.asarray(self.rows)


_OUTPUT_BLOCK_ROWS = 1024


class _OutputRows:
    """Per-frame output rows of ``width`` float64 values, in blocks of :data:`_OUTPUT_BLOCK_ROWS`: a log of hours
    is a few large arrays, not one small array per frame (those pin heap pages; see frame_results)."""

    def __init__(self, width: int):
        self.width = width
        self._blocks: list[np.ndarray] = []
        self._n = 0  # rows in the last block

    def append(self, row) -> None:
        if not self._blocks or self._n == _OUTPUT_BLOCK_ROWS:
            self._blocks.append(np.empty((_OUTPUT_BLOCK_ROWS, self.width)))
            self._n = 0
        self._blocks[-1][self._n] = row
        self._n += 1

    def __len__(self) -> int:
        return (len(self._blocks) - 1) * _OUTPUT_BLOCK_ROWS + self._n if self._blocks else 0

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
            "both" and "noise"); None: measured over the first ``config.reference_s`` seconds.
    """

    def __init__(
        self,
        config: TrackerConfig,
        tolerances: Mapping[str, float],
        reference: Mapping[str, Mapping[str, float]] | None = None,
    ):
        self.config = config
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
        if reference is not None:
            self._ref = self._parse_reference(reference, "level")
            self._ref_fixed = True
            if "noise" in reference:
                self._sigma = self._parse_reference(reference["noise"], "noise")
                self._noise_fixed = True

        c = config
        self._hampel = _Window(c.hampel_window_s)
        self._levelw = _Window(c.level_window_s)
        self._energy = _Window(c.transient_window_s)
        self._t0: float | None = None
        self._t_last: float | None = None
        self._finished = False
        # reference-period buffers (bounded by reference_s)
        self._ref_rows: list[np.ndarray] = []
        self._noise_buf = np.full((max(c.min_noise_samples, c.noise_max_samples), _NCH), np.nan)
        self._noise_n = np.zeros(_NCH, dtype=int)
        self._noise_pushes = 0
        self._prev_clean = np.full(_NCH, np.nan)
        self._last_beyond_t = np.full(_NCH, -math.inf)  # when each channel last stood out of the Hampel band
        self._n_level = np.zeros(_NCH, dtype=int)
        # settled level (winsorised running mean that restarts on level changes)
        self._seg_sum = np.zeros(_NCH)
        self._seg_n = np.zeros(_NCH)
        self._seg_t0 = np.full(_NCH, np.nan)  # when the current segment began
        # the last segment that lasted at least hold_s (what a short wobble at the end must not replace)
        self._stable_sum = np.zeros(_NCH)
        self._stable_n = np.zeros(_NCH)
        self._stable_t0 = np.full(_NCH, np.nan)
        self._stable_end = np.full(_NCH, np.nan)
        # jitter RMS accumulators
        self._tr_sq = np.zeros(_NCH)
        self._tr_n = np.zeros(_NCH)
        # per-frame output rows
        self._out_t = _OutputRows(1)
        self._out_raw = _OutputRows(_NCH)
        self._out_clean = _OutputRows(_NCH)
        self._out_level = _OutputRows(_NCH)
        # detector state, near and far channels
        n = _DETECT
        self._state = np.zeros(n, dtype=int)
        self._last_in_band = np.full(n, np.nan)
        self._exc_cross = np.full(n, np.nan)
        self._exc_onset = np.full(n, np.nan)
        self._exc_peak = np.zeros(n)
        self._last_beyond = np.full(n, np.nan)
        self._open_persistent: list[_RawEpisode | None] = [None] * n
        self._pending: list[list[_RawEpisode]] = [[] for _ in range(n)]
        self._tr_active = np.zeros(n, dtype=bool)
        self._tr_start = np.full(n, np.nan)
        self._tr_last_above = np.full(n, np.nan)
        self._tr_peak = np.zeros(n)
        self._tr_amp_max = np.zeros(n)
        self._raw_episodes: list[_RawEpisode] = []
        # alerts, per axis
        self._alerts: list[TrackerAlert] = []
        self._axis_warned = np.zeros(_NA, dtype=bool)
        self._axis_over_since: dict[int, float] = {}  # axis -> since when its level is beyond the warn threshold
        self._axis_last_warn_level = np.full(_NA, np.nan)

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
    ) -> "DriftTracker":
        """Track a whole series: ``t_s`` (N,), ``near`` and ``far`` (N, 6) display units; then :meth:`finish`."""
        t_s = np.asarray(t_s, dtype=float)
        near = np.asarray(near, dtype=float)
        far = np.asarray(far, dtype=float)
        if near.shape != (len(t_s), _NA) or far.shape != (len(t_s), _NA):
            raise ValueError(f"near and far must be ({len(t_s)}, 6), got {near.shape} and {far.shape}")
        tracker = cls(config, tolerances, reference)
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
        both = np.where(np.isfinite(near) & np.isfinite(far), 0.5 * (near + far), np.where(np.isfinite(near), near, far))
        x = np.concatenate([near, far, both])
        if self._t0 is None:
            self._t0 = t
        self._t_last = t
        c = self.config
        elapsed = t - self._t0

        # 1. Hampel pre-filter (trailing window, current sample included)
        self._hampel.push(t, x)
        h = self._hampel.array()
        med, _ = nanmedian_columns(h)
        mad, _ = nanmedian_columns(np.abs(h - med))
        scale = 1.4826 * mad
        scale = np.where(np.isfinite(self._sigma), np.maximum(scale, self._sigma), scale)
        beyond = np.isfinite(x) & (np.abs(x - med) > c.hampel_k * scale) & (scale > 0)
        outlier = beyond & (t - self._last_beyond_t > c.hampel_window_s)  # two within the window are motion
        self._last_beyond_t = np.where(beyond, t, self._last_beyond_t)
        clean = np.where(outlier, med, x)

        # noise and reference from the reference period
        in_reference = elapsed < c.reference_s
        d = clean - self._prev_clean
        self._prev_clean = np.where(np.isfinite(clean), clean, self._prev_clean)
        if not self._noise_fixed:
            self._collect_noise(d)
        if not self._ref_fixed:
            if in_reference:
                self._ref_rows.append(clean)
            else:
                self._fix_reference()

        # 2. level and transient part
        self._levelw.push(t, clean)
        level, n_level = nanmedian_columns(self._levelw.array())
        tr = clean - level
        self._energy.push(t, tr)
        amp = _transient_amplitude(self._energy.array(), c.transient_trim, self._sigma)
        sigma_level = _MEDIAN_EFF * self._sigma / np.sqrt(np.maximum(n_level, 1))
        self._n_level = n_level

        # 3. settled level
        self._update_segment(t, clean, level, sigma_level)

        ok = np.isfinite(tr)
        warm = elapsed >= c.level_window_s
        if warm:
            self._tr_sq += np.where(ok, tr * tr, 0.0)
            self._tr_n += ok

        self._out_t.append(t)
        self._out_raw.append(x)
        self._out_clean.append(clean)
        self._out_level.append(level)

        if not np.isfinite(self._sigma).any() or not warm:
            return
        self._detect_transients(t, tr, amp, level)
        if self._ref_fixed:
            self._detect_persistent(t, level, sigma_level)

    def _collect_noise(self, d: np.ndarray) -> None:
        """Keep first differences of calm frames (no transient or excursion on the axis) until the buffer is full."""
        busy = (self._tr_active | (self._state != _IDLE)).reshape(2, _NA).any(axis=0)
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
        sigma = med / (_MEDIAN_HALFNORMAL * math.sqrt(2.0))
        ok = (n >= self.config.min_noise_samples) & np.isfinite(sigma)
        self._sigma = np.where(ok, np.maximum(sigma, 1e-9), self._sigma)

    def _fix_reference(self) -> None:
        rows = np.asarray(self._ref_rows) if self._ref_rows else np.full((1, _NCH), np.nan)
        ref, n = nanmedian_columns(rows)
        self._ref = ref
        sigma = np.where(np.isfinite(self._sigma), self._sigma, 0.0)
        self._ref_sigma = _MEDIAN_EFF * sigma / np.sqrt(np.maximum(n, 1))
        self._ref_fixed = True
        self._ref_rows = []

    def _provisional_reference(self) -> np.ndarray:
        if self._ref_fixed:
            return self._ref
        if not self._ref_rows:
            return np.full(_NCH, np.nan)
        return nanmedian_columns(np.asarray(self._ref_rows))[0]

    def _update_segment(self, t: float, clean: np.ndarray, level: np.ndarray, sigma_level: np.ndarray) -> None:
        c = self.config
        self._seg_t0 = np.where(np.isnan(self._seg_t0), t, self._seg_t0)
        have = self._seg_n > 0
        mean = np.where(have, self._seg_sum / np.maximum(self._seg_n, 1), np.nan)
        sig = self._sigma
        x = clean
        clip = have & np.isfinite(sig)
        x = np.where(clip, np.clip(x, mean - 3 * np.where(clip, sig, 0), mean + 3 * np.where(clip, sig, 0)), x)
        ok = np.isfinite(x)
        self._seg_sum += np.where(ok, x, 0.0)
        self._seg_n += ok
        mean = np.where(self._seg_n > 0, self._seg_sum / np.maximum(self._seg_n, 1), np.nan)
        spread = c.segment_k * np.sqrt(sigma_level**2 + sig**2 / np.maximum(self._seg_n, 1))
        restart = np.isfinite(spread) & np.isfinite(level) & (np.abs(level - mean) > spread)
        if restart.any():
            held = restart & (t - self._seg_t0 >= c.hold_s)
            self._stable_sum = np.where(held, self._seg_sum, self._stable_sum)
            self._stable_n = np.where(held, self._seg_n, self._stable_n)
            self._stable_t0 = np.where(held, self._seg_t0, self._stable_t0)
            self._stable_end = np.where(held, t, self._stable_end)
            w = self._levelw.array()
            fin = np.isfinite(w)
            self._seg_sum = np.where(restart, np.where(fin, w, 0.0).sum(axis=0), self._seg_sum)
            self._seg_n = np.where(restart, fin.sum(axis=0), self._seg_n)
            self._seg_t0 = np.where(restart, self._levelw.t[0], self._seg_t0)

    def _settled(self, ch: int, since_s: float = -math.inf) -> tuple[float, float]:
        """Settled level minus reference of channel ``ch`` and its 1-sigma uncertainty.

        The current segment's, unless it is younger than ``hold_s`` and a segment that held at least that long
        began at or after ``since_s`` (the episode's onset) and ended less than ``hold_s`` ago: a wobble at the
        end of a log then does not replace the level the camera sat at.
        """
        n, total = self._seg_n[ch], self._seg_sum[ch]
        hold = self.config.hold_s
        recent = self._t_last is not None and self._t_last - self._stable_end[ch] < hold
        young = self._t_last is not None and self._t_last - self._seg_t0[ch] < hold
        if young and recent and self._stable_n[ch] > 0 and self._stable_t0[ch] >= since_s:
            n, total = self._stable_n[ch], self._stable_sum[ch]
        if n <= 0:
            return float("nan"), float("nan")
        mean = total / n
        sig = self._sigma[ch] if np.isfinite(self._sigma[ch]) else 0.0
        return float(mean - self._ref[ch]), float(math.hypot(sig / math.sqrt(n), self._ref_sigma[ch]))

    # ------------------------------------------------------------------ detectors

    def _detect_transients(self, t: float, tr: np.ndarray, amp: np.ndarray, level: np.ndarray) -> None:
        c = self.config
        thr = np.maximum(self._tol[:_DETECT], c.transient_noise_k * self._sigma[:_DETECT])
        for ch in range(_DETECT):
            a = amp[ch]
            if not np.isfinite(a):
                continue
            above = a > thr[ch]
            if not self._tr_active[ch]:
                if above:
                    self._tr_active[ch] = True
                    self._tr_start[ch] = t
                    self._tr_last_above[ch] = t
                    self._tr_peak[ch] = abs(tr[ch]) if np.isfinite(tr[ch]) else 0.0
                    self._tr_amp_max[ch] = a
                continue
            if np.isfinite(tr[ch]):
                self._tr_peak[ch] = max(self._tr_peak[ch], abs(tr[ch]))
            self._tr_amp_max[ch] = max(self._tr_amp_max[ch], a)
            if above:
                self._tr_last_above[ch] = t
            elif t - self._tr_last_above[ch] >= c.transient_clear_s:
                self._close_transient(ch, float(self._tr_last_above[ch]), float(thr[ch]))

    def _close_transient(self, ch: int, end_s: float, thr: float) -> None:
        self._tr_active[ch] = False
        if end_s - self._tr_start[ch] < self.config.min_transient_s:
            return
        region, axis = divmod(ch, _NA)
        ref = self._provisional_reference()
        lvl = self._levelw.array()
        level = nanmedian_columns(lvl)[0] if len(lvl) else np.full(_NCH, np.nan)
        ep = _RawEpisode(
            kind="transient", axis=axis, region=region, start_s=float(self._tr_start[ch]), end_s=end_s,
            peak=float(self._tr_peak[ch]), level=float(level[ch] - ref[ch]), level_sigma=0.0,
            level_both=float(level[2 * _NA + axis] - ref[2 * _NA + axis]), level_both_sigma=0.0,
            confidence=_confidence(self._tr_amp_max[ch] / thr),
        )
        if self._state[ch] == _EXCURSION:
            self._pending[ch].append(ep)  # decided when the excursion is confirmed or dropped
            return
        op = self._open_persistent[ch]
        if op is not None and ep.start_s <= (op.confirmed_s or op.start_s) and ep.end_s >= op.start_s - self.config.merge_gap_s:
            return  # the blip of the step that started this persistent episode
        self._raw_episodes.append(ep)

    def _detect_persistent(self, t: float, level: np.ndarray, sigma_level: np.ndarray) -> None:
        c = self.config
        dev = level - self._ref
        sd = np.sqrt(sigma_level**2 + self._ref_sigma**2)
        thr = np.maximum(self._tol, c.level_noise_k * sd)
        band = c.band_k * sd
        lag = 0.5 * c.level_window_s
        for ch in range(_DETECT):
            dv = dev[ch]
            if not np.isfinite(dv):
                continue
            beyond = abs(dv) > thr[ch]
            state = self._state[ch]
            if state == _IDLE:
                if abs(dv) <= band[ch] or not np.isfinite(self._last_in_band[ch]):
                    self._last_in_band[ch] = t
                if beyond:
                    self._state[ch] = _EXCURSION
                    self._exc_cross[ch] = t
                    self._exc_onset[ch] = min(t, max(self._last_in_band[ch] - lag, self._t0))
                    self._exc_peak[ch] = abs(dv)
                    self._last_beyond[ch] = t
            elif state == _EXCURSION:
                if beyond:
                    self._last_beyond[ch] = t
                    self._exc_peak[ch] = max(self._exc_peak[ch], abs(float(dv)))
                    if t - self._exc_cross[ch] >= c.hold_s:
                        self._confirm(ch, t, dv, thr[ch])
                elif t - self._last_beyond[ch] >= c.clear_s:
                    self._state[ch] = _IDLE
                    self._last_in_band[ch] = t
                    self._raw_episodes.extend(self._pending[ch])
                    self._pending[ch] = []
            else:  # persistent
                ep = self._open_persistent[ch]
                if beyond:
                    self._last_beyond[ch] = t
                    ep.peak = float(max(ep.peak, abs(dv)))
                    self._refresh_level(ep, ch)
                    ep.confidence = max(ep.confidence, _confidence(abs(ep.level) / thr[ch]))
                elif t - self._last_beyond[ch] >= c.hold_s:
                    ep.end_s = float(self._last_beyond[ch])
                    self._open_persistent[ch] = None
                    self._state[ch] = _IDLE
                    self._last_in_band[ch] = t
        self._alerts_for_axes(t, dev, thr)

    def _refresh_level(self, ep: _RawEpisode, ch: int) -> None:
        ep.level, ep.level_sigma = self._settled(ch, ep.start_s)
        ep.level_both, ep.level_both_sigma = self._settled(2 * _NA + ep.axis, ep.start_s)

    def _confirm(self, ch: int, t: float, dev: float, thr: float) -> None:
        region, axis = divmod(ch, _NA)
        other = ch + _NA if region == 0 else ch - _NA
        ep = _RawEpisode(
            kind="persistent", axis=axis, region=region, start_s=float(self._exc_onset[ch]), end_s=None,
            peak=float(self._exc_peak[ch]), level=float(dev), level_sigma=0.0, level_both=float(dev),
            level_both_sigma=0.0, confidence=0.0, confirmed_s=t,
        )
        self._refresh_level(ep, ch)
        ep.confidence = _confidence(abs(ep.level) / thr)
        self._raw_episodes.append(ep)
        self._open_persistent[ch] = ep
        self._state[ch] = _PERSISTENT
        self._pending[ch] = []  # blips of the change itself
        if self._state[other] != _PERSISTENT:
            name = AXES[axis]
            unit = AXIS_UNITS[name]
            self._alerts.append(TrackerAlert(
                t_s=t, severity="recalibrate", axis=name, magnitude=float(dev), unit=unit,
                message=(f"{name} moved {dev:+.3g} {unit} from the reference since {ep.start_s:.1f} s "
                         f"(tolerance {self.tolerances[name]:.3g} {unit}, held {self.config.hold_s:g} s): recalibrate"),
            ))

    def _alerts_for_axes(self, t: float, dev: np.ndarray, thr: np.ndarray) -> None:
        c = self.config
        for axis in range(_NA):
            chans = (axis, axis + _NA)
            if any(self._state[ch] == _PERSISTENT for ch in chans):
                continue
            over = [ch for ch in chans if np.isfinite(dev[ch]) and abs(dev[ch]) > c.warn_fraction * thr[ch]]
            if over:
                self._axis_last_warn_level[axis] = t
                since = self._axis_over_since.setdefault(axis, t)
                if not self._axis_warned[axis] and t - since >= c.warn_after_s:
                    self._axis_warned[axis] = True
                    ch = max(over, key=lambda k: abs(dev[k]))
                    name = AXES[axis]
                    unit = AXIS_UNITS[name]
                    self._alerts.append(TrackerAlert(
                        t_s=t, severity="warn", axis=name, magnitude=float(dev[ch]), unit=unit,
                        message=(f"{name} level {dev[ch]:+.3g} {unit} from the reference ({REGIONS[ch // _NA]}), "
                                 f"beyond {c.warn_fraction * thr[ch]:.3g} {unit}; not yet confirmed"),
                    ))
            else:
                self._axis_over_since.pop(axis, None)
                if self._axis_warned[axis] and t - self._axis_last_warn_level[axis] >= c.clear_s:
                    self._axis_warned[axis] = False

    # ------------------------------------------------------------------ end of log

    def finish(self, t_end_s: float) -> None:
        """Close open transients at ``t_end_s``, drop undecided excursions, finalise persistent levels."""
        if self._finished:
            return
        if not self._ref_fixed and self._ref_rows:
            self._fix_reference()
        thr = np.maximum(self._tol[:_DETECT], self.config.transient_noise_k * self._sigma[:_DETECT])
        for ch in range(_DETECT):
            if self._tr_active[ch]:
                self._close_transient(ch, float(max(t_end_s, self._tr_last_above[ch])), float(thr[ch]))
            # an excursion still undecided never came back: not a transient; its blips go with it
            self._pending[ch] = []
            ep = self._open_persistent[ch]
            if ep is not None:
                self._refresh_level(ep, ch)
        self._finished = True

    # ------------------------------------------------------------------ results

    @property
    def episodes(self) -> list[TrackedEpisode]:
        """Detected episodes, near/far overlaps on one axis merged into region "both", by start time."""
        gap = self.config.merge_gap_s
        out: list[TrackedEpisode] = []
        groups: dict[tuple[str, int], list[_RawEpisode]] = {}
        for ep in self._raw_episodes:
            groups.setdefault((ep.kind, ep.axis), []).append(ep)
        for (kind, axis), eps in groups.items():
            eps = sorted(eps, key=lambda e: e.start_s)
            clusters: list[list[_RawEpisode]] = []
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
    def _merge(kind: str, axis: int, cl: list[_RawEpisode]) -> TrackedEpisode:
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
        return list(self._alerts)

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

    def tracks(self) -> pd.DataFrame:
        """Per frame, axis and region: t_s, axis, region, value (input), filtered, level, transient, reference."""
        n = len(self._out_t)
        if n == 0:
            return pd.DataFrame({k: pd.Series(dtype=float) for k in ("t_s", "value", "filtered", "level", "transient",
                                                                        "reference")}).assign(axis=[], region=[])
        raw = self._out_raw.array()
        clean = self._out_clean.array()
        level = self._out_level.array()
        ref = self._provisional_reference()
        axes = np.array(AXES * len(REGIONS))
        regions = np.repeat(np.array(REGIONS), _NA)
        return pd.DataFrame({
            "t_s": np.repeat(self._out_t.array()[:, 0], _NCH),
            "axis": np.tile(axes, n),
            "region": np.tile(regions, n),
            "value": raw.reshape(-1),
            "filtered": clean.reshape(-1),
            "level": level.reshape(-1),
            "transient": (clean - level).reshape(-1),
            "reference": np.tile(ref, n),
        })

    def verdict(self) -> str:
        """"drift" if any persistent episode, else "jitter" if any transient one, else "healthy"."""
        kinds = {ep.kind for ep in self._raw_episodes}
        if "persistent" in kinds:
            return "drift"
        if "transient" in kinds:
            return "jitter"
        return "healthy"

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
        sigma_level = _MEDIAN_EFF * self._sigma / np.sqrt(np.maximum(self._n_level, 1))
        sd = np.sqrt(sigma_level**2 + self._ref_sigma**2)
        persistent = np.maximum(self._tol, self.config.level_noise_k * sd)
        transient = np.maximum(self._tol, self.config.transient_noise_k * self._sigma)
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


# ----------------------------------------------------------------------------- tolerances


def tolerances_from_geometry(
    K,
    T_nominal,
    image_size: tuple[int, int] | None,
    displacement_m: float = 0.3,
    range_m: float = 50.0,
    overrides: Mapping[str, float] | None = None,
    # The lower bounds are the resolution of the per-frame estimators: below about 0.1 deg / 0.03 m the tracked
    # level of the bundled model wanders with the traffic on a calm log (pitch of a low-depression camera would
    # otherwise get 0.05 deg at 50 m).
    rotation_bounds_deg: tuple[float, float] = (0.1, 2.0),
    translation_bounds_m: tuple[float, float] = (0.03, 1.0),
    # Height is the bundled model's noisiest axis: with passing traffic its tracked tz level wanders by up to
    # 0.11-0.15 m on calm logs (measured with the stage-4 model; 0.06 m for stage 3), so smaller height
    # changes cannot be confirmed; 0.12 still let a 20 s calm log read as a -0.11 m drift (5 s reference).
    min_height_m: float = 0.15,
    half_width_m: float = 10.0,
) -> dict[str, float]:
    """Per-axis tolerance (display units) that moves the ground by ``displacement_m`` at ``range_m``.

    For each axis a small offset is applied to the nominal pose and the ground displacement field
    (:func:`reco.geometry.ground_displacement`, image taken at the moved pose, read with the nominal one) is
    evaluated on the visible ground cells at ``range_m +- 2.5 m`` ahead and up to ``half_width_m`` to either
    side (the road at the working range; ego x is the viewing direction); the 90th percentile of the
    displacement per unit offset gives the sensitivity and ``tolerance = displacement_m / sensitivity``. The
    width matters for roll, which barely moves the ground straight ahead but moves it to the sides (1 deg of
    roll shifts a point 10 m off-centre at 50 m by about a metre). Where no cell there is visible the visible
    cells closest in range are used; an axis that does not move the ground there (zero sensitivity) gets the
    upper bound. Each tolerance is clamped to
    ``rotation_bounds_deg`` / ``translation_bounds_m`` (``tz`` at least ``min_height_m``); ``overrides`` (axis ->
    display units) win.

    Args:
        K: (3, 3) intrinsics (numpy or torch). T_nominal: (4, 4) ego->camera extrinsic.
        image_size: ``(width, height)`` pixels (None: the image is unbounded).
    """
    import torch

    from reco.geometry import apply_offset, ground_displacement

    if displacement_m <= 0 or range_m <= 0:
        raise ValueError(f"displacement_m and range_m must be positive, got {displacement_m}, {range_m}")
    K_t = torch.as_tensor(np.asarray(K, dtype=np.float64))
    T_t = torch.as_tensor(np.asarray(T_nominal, dtype=np.float64))
    step = 0.5  # m, cell spacing
    xs = torch.arange(max(step / 2, range_m - 30.0), range_m + 30.0 + 1e-9, step, dtype=torch.float64)
    if half_width_m <= 0:
        raise ValueError(f"half_width_m must be positive, got {half_width_m}")
    ys = torch.arange(-half_width_m + step / 2, half_width_m, step, dtype=torch.float64)
    gx, gy = torch.meshgrid(xs, ys, indexing="ij")
    rng = torch.sqrt(gx**2 + gy**2)
    near_point = (gx - range_m).abs() <= 2.5
    deltas = {"deg": math.radians(0.1), "m": 0.02}
    out: dict[str, float] = {}
    for a, axis in enumerate(AXES):
        unit = AXIS_UNITS[axis]
        delta = deltas[unit]
        offset = torch.zeros(6, dtype=torch.float64)
        offset[a] = delta
        field_m = ground_displacement(K_t, apply_offset(T_t, offset), T_t, xs, ys, image_size)
        visible = torch.isfinite(field_m)
        pick = visible & near_point
        if not bool(pick.any()) and bool(visible.any()):
            dist = torch.where(visible, (rng - range_m).abs(), torch.full_like(rng, math.inf))
            pick = visible & (dist <= dist[visible].min() + 2.5)
        if bool(pick.any()):
            per_rad_or_m = float(torch.quantile(field_m[pick], 0.9)) / delta
        else:
            per_rad_or_m = 0.0
        lo, hi = rotation_bounds_deg if axis in ROTATION_AXES else translation_bounds_m
        if axis == "tz":
            lo = max(lo, min_height_m)
        if per_rad_or_m <= 1e-12 or not math.isfinite(per_rad_or_m):
            tol = hi
        else:
            tol = displacement_m / per_rad_or_m
            if axis in ROTATION_AXES:
                tol = math.degrees(tol)
        out[axis] = float(min(hi, max(lo, tol)))
    if overrides:
        for axis, value in overrides.items():
            if axis not in AXES:
                raise ValueError(f"unknown axis {axis!r} in overrides")
            out[axis] = float(value)
    return out

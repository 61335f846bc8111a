"""The drift tracker's detectors: persistent shifts of the level, transient bursts, and the alerts.

Each is a small online estimator over the near and far channels (channel = region * 6 + axis, regions in
:data:`REGIONS` order): build it with its config, ``fit(...)`` starts it (and returns it), ``update(...)``
feeds one frame and returns what it decided on that frame, accessors give its state. They share nothing
but what is passed in: the tracker (:mod:`reco_monitor.tracking.tracker`) computes the levels, the
transient part and the noise and hands each detector the numbers it needs. Display units throughout
(degrees / metres), times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from reco.geometry import AXES, AXIS_UNITS

__all__ = [
    "REGIONS",
    "RegionEpisode",
    "confidence",
    "TransientConfig",
    "Burst",
    "TransientDetector",
    "PersistentConfig",
    "Confirmation",
    "PersistentDetector",
    "TrackerAlert",
    "AlertConfig",
    "AlertRules",
]

#: Regions of the per-frame channels, in storage order ("both" = mean of near and far).
REGIONS: tuple[str, ...] = ("near", "far", "both")
_NA = len(AXES)

_IDLE, _EXCURSION, _PERSISTENT = 0, 1, 2

#: settled(channel, since_s) -> (settled level minus reference, its 1-sigma); see DriftTracker.
Settled = Callable[[int, float], "tuple[float, float]"]


def confidence(ratio: float) -> float:
    """0..1 from |value| / threshold: 0.5 at the threshold, 1 at twice it (0 for a non-finite ratio)."""
    if not math.isfinite(ratio):
        return 0.0
    return float(min(1.0, max(0.0, 0.5 * ratio)))


@dataclass
class RegionEpisode:
    """One episode on one region's channel (near or far), before near/far overlaps are merged."""

    kind: str  # transient | persistent
    axis: int
    region: int  # 0 near, 1 far
    start_s: float
    end_s: float | None
    peak: float
    level: float
    level_sigma: float
    level_both: float  # the "both" channel's level, reported when near and far merge
    level_both_sigma: float
    confidence: float
    confirmed_s: float | None = None


# ----------------------------------------------------------------------------- transient


@dataclass(frozen=True)
class TransientConfig:
    clear_s: float  # a burst ends when its amplitude stayed below threshold this long
    min_duration_s: float  # shorter bursts are noise


@dataclass(frozen=True)
class Burst:
    """A finished transient burst on one channel: ``amp_max`` and ``threshold`` give its confidence."""

    channel: int
    start_s: float
    end_s: float
    peak: float  # max |transient part| during the burst
    amp_max: float  # max oscillation amplitude during the burst
    threshold: float


class TransientDetector:
    """Bursts of the transient amplitude above a per-channel threshold, closed after ``clear_s`` below it."""

    def __init__(self, config: TransientConfig, n_channels: int):
        self.config = config
        self.n_channels = n_channels
        self.fit()

    def fit(self) -> "TransientDetector":
        """Start (again) with no burst open."""
        n = self.n_channels
        self._active = np.zeros(n, dtype=bool)
        self._start = np.full(n, np.nan)
        self._last_above = np.full(n, np.nan)
        self._peak = np.zeros(n)
        self._amp_max = np.zeros(n)
        return self

    @property
    def active(self) -> np.ndarray:
        """(n_channels,) bool: a burst is open."""
        return self._active

    def update(self, t: float, transient: np.ndarray, amp: np.ndarray, threshold: np.ndarray) -> list[Burst]:
        """One frame: ``transient`` part and its amplitude ``amp`` against ``threshold`` (each (>= n_channels,));
        returns the bursts that ended, long enough to count, in channel order."""
        out: list[Burst] = []
        for ch in range(self.n_channels):
            a = amp[ch]
            if not np.isfinite(a):
                continue
            above = a > threshold[ch]
            if not self._active[ch]:
                if above:
                    self._active[ch] = True
                    self._start[ch] = t
                    self._last_above[ch] = t
                    self._peak[ch] = abs(transient[ch]) if np.isfinite(transient[ch]) else 0.0
                    self._amp_max[ch] = a
                continue
            if np.isfinite(transient[ch]):
                self._peak[ch] = max(self._peak[ch], abs(transient[ch]))
            self._amp_max[ch] = max(self._amp_max[ch], a)
            if above:
                self._last_above[ch] = t
            elif t - self._last_above[ch] >= self.config.clear_s:
                self._close(ch, float(self._last_above[ch]), float(threshold[ch]), out)
        return out

    def finish(self, t_end_s: float, threshold: np.ndarray) -> list[Burst]:
        """Close the open bursts at ``t_end_s`` (or their last frame above threshold, if later)."""
        out: list[Burst] = []
        for ch in range(self.n_channels):
            if self._active[ch]:
                self._close(ch, float(max(t_end_s, self._last_above[ch])), float(threshold[ch]), out)
        return out

    def _close(self, ch: int, end_s: float, threshold: float, out: list[Burst]) -> None:
        self._active[ch] = False
        if end_s - self._start[ch] < self.config.min_duration_s:
            return
        out.append(Burst(ch, float(self._start[ch]), end_s, float(self._peak[ch]), self._amp_max[ch], threshold))


# ----------------------------------------------------------------------------- persistent


@dataclass(frozen=True)
class PersistentConfig:
    hold_s: float  # beyond the threshold this long confirms; back within it this long ends the episode
    clear_s: float  # an unconfirmed excursion back within the threshold this long is dropped
    level_noise_k: float  # threshold >= this many sigmas of (level - reference)
    band_k: float  # onset: the last time the level was within band_k sigmas of the reference ...
    onset_lag_s: float  # ... minus this (the trailing level's lag)
    merge_gap_s: float  # a transient ending this close before a persistent onset is that step's blip
    detect_fraction: float = 1.0  # the threshold is this fraction of the tolerance (or the noise's, if larger)
    keep_blips: bool = False  # ... unless the tracker reviewed it (a burst that is not the step): recorded too


@dataclass(frozen=True)
class Confirmation:
    """A persistent episode confirmed on this frame; ``first_on_axis``: the other region was not persistent."""

    channel: int
    episode: RegionEpisode
    deviation: float
    first_on_axis: bool


class PersistentDetector:
    """Tolerance band with debounce on the level minus the reference, per near / far channel.

    Idle -> excursion when the deviation passes the threshold; excursion -> persistent after ``hold_s``
    beyond (or back to idle after ``clear_s`` within); a persistent episode ends after ``hold_s`` within.
    Transient episodes that end during an excursion wait here (:meth:`admit`) until it is decided.
    """

    def __init__(self, config: PersistentConfig, n_axes: int = _NA):
        self.config = config
        self.n_axes = n_axes
        self.n_channels = 2 * n_axes
        self.fit(0.0)

    def fit(self, t0_s: float, external_reference: bool = False) -> "PersistentDetector":
        """Start (again) at log time ``t0_s`` (no onset is placed before it), every channel idle.

        ``external_reference``: the reference comes from elsewhere (an earlier log, a baseline), so the level
        may be off it from the first frame: a channel that has never been within the band dates its onset at
        ``t0_s``. Otherwise the reference is this log's own start, and a channel's first assessed frame counts
        as within the band."""
        n = self.n_channels
        self._t0 = t0_s
        self._external = external_reference
        self._state = np.zeros(n, dtype=int)
        self._last_in_band = np.full(n, np.nan)
        self._exc_cross = np.full(n, np.nan)
        self._exc_onset = np.full(n, np.nan)
        self._exc_peak = np.zeros(n)
        self._last_beyond = np.full(n, np.nan)
        self._open: list[RegionEpisode | None] = [None] * n
        self._pending: list[list[RegionEpisode]] = [[] for _ in range(n)]
        self.threshold = np.full(n, np.nan)
        return self

    @property
    def busy(self) -> np.ndarray:
        """(n_channels,) bool: an excursion or a persistent episode is under way."""
        return self._state != _IDLE

    @property
    def persistent(self) -> np.ndarray:
        """(n_channels,) bool: a confirmed episode is open."""
        return self._state == _PERSISTENT

    def thresholds(self, tolerance: np.ndarray, sd: np.ndarray) -> np.ndarray:
        """Threshold on |level - reference|: ``detect_fraction`` of the tolerance, or ``level_noise_k`` sigmas
        ``sd`` if larger."""
        return np.maximum(self.config.detect_fraction * tolerance, self.config.level_noise_k * sd)

    def admit(self, episode: RegionEpisode) -> list[RegionEpisode]:
        """A finished transient on ``episode``'s channel: [episode] to record now, [] when it waits for the
        excursion under way or is the blip of the step that started the open persistent episode."""
        ch = episode.region * self.n_axes + episode.axis
        if self._state[ch] == _EXCURSION:
            self._pending[ch].append(episode)  # decided when the excursion is confirmed or dropped
            return []
        op = self._open[ch]
        if op is not None and not self.config.keep_blips and episode.start_s <= (op.confirmed_s or op.start_s) and \
                episode.end_s >= op.start_s - self.config.merge_gap_s:
            return []
        return [episode]

    def update(self, t: float, deviation: np.ndarray, sd: np.ndarray, tolerance: np.ndarray,
               settled: Settled, onset: Callable[[int, float, float, float], float] | None = None
               ) -> tuple[list[RegionEpisode], list[Confirmation]]:
        """One frame: ``deviation`` = level - reference, ``sd`` its 1-sigma, ``tolerance`` (each (>= 2 * n_axes,),
        the "both" channels after near and far). Returns the episodes to record (in order: confirmed ones and the
        transients released by a dropped excursion) and the confirmations; :attr:`threshold` is this frame's.
        ``onset(channel, t, deviation, provisional onset)``: the dated onset of an excursion confirmed now (the
        tracker reads it off the per-frame values); None: the provisional one (band exit minus the lag)."""
        c = self.config
        thr = self.thresholds(tolerance, sd)
        self.threshold = thr
        band = c.band_k * sd
        record: list[RegionEpisode] = []
        confirmed: list[Confirmation] = []
        for ch in range(self.n_channels):
            dv = deviation[ch]
            if not np.isfinite(dv):
                continue
            beyond = abs(dv) > thr[ch]
            state = self._state[ch]
            if state == _IDLE:
                if abs(dv) <= band[ch] or (not np.isfinite(self._last_in_band[ch]) and not self._external):
                    self._last_in_band[ch] = t
                if beyond:
                    self._state[ch] = _EXCURSION
                    self._exc_cross[ch] = t
                    last_in = self._last_in_band[ch]
                    self._exc_onset[ch] = (self._t0 if not np.isfinite(last_in)
                                           else min(t, max(last_in - c.onset_lag_s, self._t0)))
                    self._exc_peak[ch] = abs(dv)
                    self._last_beyond[ch] = t
            elif state == _EXCURSION:
                if beyond:
                    self._last_beyond[ch] = t
                    self._exc_peak[ch] = max(self._exc_peak[ch], abs(float(dv)))
                    if t - self._exc_cross[ch] >= c.hold_s:
                        if onset is not None:
                            dated = onset(ch, t, float(dv), float(self._exc_onset[ch]))
                            if np.isfinite(dated):
                                self._exc_onset[ch] = max(float(dated), self._t0)
                        conf = self._confirm(ch, t, dv, thr[ch], settled)
                        record.append(conf.episode)
                        if self.config.keep_blips:  # reviewed bursts: jitter around the step, not its blip
                            record.extend(self._pending[ch])
                        self._pending[ch] = []
                        confirmed.append(conf)
                elif t - self._last_beyond[ch] >= c.clear_s:
                    self._state[ch] = _IDLE
                    self._last_in_band[ch] = t
                    record.extend(self._pending[ch])
                    self._pending[ch] = []
            else:  # persistent
                ep = self._open[ch]
                if beyond:
                    self._last_beyond[ch] = t
                    ep.peak = float(max(ep.peak, abs(dv)))
                    self._refresh_level(ep, ch, settled)
                    ep.confidence = max(ep.confidence, confidence(abs(ep.level) / thr[ch]))
                elif t - self._last_beyond[ch] >= c.hold_s:
                    ep.end_s = float(self._last_beyond[ch])
                    self._open[ch] = None
                    self._state[ch] = _IDLE
                    self._last_in_band[ch] = t
        return record, confirmed

    def finish(self, settled: Settled) -> list[RegionEpisode]:
        """End of the log: undecided excursions never came back (not transients: their blips are dropped, or
        recorded when reviewed, ``keep_blips``: returned); the open episodes take their final settled level."""
        record: list[RegionEpisode] = []
        for ch in range(self.n_channels):
            if self.config.keep_blips:
                record.extend(self._pending[ch])
            self._pending[ch] = []
            ep = self._open[ch]
            if ep is not None:
                self._refresh_level(ep, ch, settled)
        return record

    def _refresh_level(self, ep: RegionEpisode, ch: int, settled: Settled) -> None:
        ep.level, ep.level_sigma = settled(ch, ep.start_s)
        ep.level_both, ep.level_both_sigma = settled(2 * self.n_axes + ep.axis, ep.start_s)

    def _confirm(self, ch: int, t: float, dev: float, thr: float, settled: Settled) -> Confirmation:
        region, axis = divmod(ch, self.n_axes)
        other = ch + self.n_axes if region == 0 else ch - self.n_axes
        ep = RegionEpisode(
            kind="persistent", axis=axis, region=region, start_s=float(self._exc_onset[ch]), end_s=None,
            peak=float(self._exc_peak[ch]), level=float(dev), level_sigma=0.0, level_both=float(dev),
            level_both_sigma=0.0, confidence=0.0, confirmed_s=t,
        )
        self._refresh_level(ep, ch, settled)
        ep.confidence = confidence(abs(ep.level) / thr)
        self._open[ch] = ep
        self._state[ch] = _PERSISTENT
        return Confirmation(ch, ep, dev, self._state[other] != _PERSISTENT)


# ----------------------------------------------------------------------------- alerts


@dataclass
class TrackerAlert:
    """One alert (a line of alerts.jsonl; the replay adds the camera and the corrected extrinsic)."""

    t_s: float
    severity: str  # warn | recalibrate
    axis: str
    magnitude: float  # signed level minus reference at t_s, display units
    unit: str
    message: str


@dataclass(frozen=True)
class AlertConfig:
    warn_fraction: float  # warn when the level passes this fraction of the persistent threshold ...
    warn_after_s: float  # ... and stays beyond it this long
    clear_s: float  # a warned axis may warn again after its level stayed within this long
    hold_s: float  # quoted in the recalibrate message


class AlertRules:
    """Per axis: one *recalibrate* alert per confirmed persistent episode, at most one *warn* per excursion;
    ``tolerances`` (axis -> display units) are quoted in the messages."""

    def __init__(self, config: AlertConfig, tolerances: Mapping[str, float], n_axes: int = _NA):
        self.config = config
        self.tolerances = dict(tolerances)
        self.n_axes = n_axes
        self.fit()

    def fit(self) -> "AlertRules":
        """Start (again) with no alerts."""
        self._alerts: list[TrackerAlert] = []
        self._warned = np.zeros(self.n_axes, dtype=bool)
        self._over_since: dict[int, float] = {}  # axis -> since when its level is beyond the warn threshold
        self._last_warn_level = np.full(self.n_axes, np.nan)
        return self

    @property
    def alerts(self) -> list[TrackerAlert]:
        """Every alert so far, in time order."""
        return self._alerts

    def recalibrate(self, t: float, confirmation: Confirmation) -> None:
        """The recalibrate alert of a confirmation that is the first on its axis."""
        if not confirmation.first_on_axis:
            return
        name = AXES[confirmation.episode.axis]
        unit = AXIS_UNITS[name]
        dev = confirmation.deviation
        self._alerts.append(TrackerAlert(
            t_s=t, severity="recalibrate", axis=name, magnitude=float(dev), unit=unit,
            message=(f"{name} moved {dev:+.3g} {unit} from the reference since {confirmation.episode.start_s:.1f} s "
                     f"(tolerance {self.tolerances[name]:.3g} {unit}, held {self.config.hold_s:g} s): recalibrate"),
        ))

    def update(self, t: float, deviation: np.ndarray, threshold: np.ndarray, persistent: np.ndarray) -> None:
        """Warn alerts of one frame: ``deviation`` and ``threshold`` per channel, ``persistent`` (2 * n_axes,)
        bool (an axis with a confirmed episode does not warn)."""
        c = self.config
        for axis in range(self.n_axes):
            chans = (axis, axis + self.n_axes)
            if any(persistent[ch] for ch in chans):
                continue
            over = [ch for ch in chans
                    if np.isfinite(deviation[ch]) and abs(deviation[ch]) > c.warn_fraction * threshold[ch]]
            if over:
                self._last_warn_level[axis] = t
                since = self._over_since.setdefault(axis, t)
                if not self._warned[axis] and t - since >= c.warn_after_s:
                    self._warned[axis] = True
                    ch = max(over, key=lambda k: abs(deviation[k]))
                    name = AXES[axis]
                    unit = AXIS_UNITS[name]
                    dv = deviation[ch]
                    self._alerts.append(TrackerAlert(
                        t_s=t, severity="warn", axis=name, magnitude=float(dv), unit=unit,
                        message=(f"{name} level {dv:+.3g} {unit} from the reference ({REGIONS[ch // self.n_axes]}), "
                                 f"beyond {c.warn_fraction * threshold[ch]:.3g} {unit}; not yet confirmed"),
                    ))
            else:
                self._over_since.pop(axis, None)
                if self._warned[axis] and t - self._last_warn_level[axis] >= c.clear_s:
                    self._warned[axis] = False

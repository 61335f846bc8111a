"""Robust statistics for the drift tracker: NaN-aware column medians, trimmed mean squares, trailing windows.

Everything works on columns (one column per channel) so that the tracker's 18 channels are one call.
"""

from __future__ import annotations

import math
from collections import deque
from functools import lru_cache

import numpy as np

__all__ = [
    "MEDIAN_EFFICIENCY",
    "MEDIAN_HALFNORMAL",
    "MAD_TO_SIGMA",
    "nanmedian_columns",
    "keep_count",
    "oscillation_amplitude",
    "transition_residual",
    "excursion_residual",
    "Window",
    "SettledLevel",
]

#: sd of a median / sd of a mean of the same samples, Gaussian noise.
MEDIAN_EFFICIENCY = math.sqrt(math.pi / 2.0)
#: median of |N(0, 1)|.
MEDIAN_HALFNORMAL = 0.67448975
#: median absolute deviation -> sigma, Gaussian noise.
MAD_TO_SIGMA = 1.4826


def nanmedian_columns(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Column medians ignoring NaN (NaN where a column has none) and the finite counts; no warnings.

    ``a`` (n, m) -> medians (m,), counts (m,) int.
    """
    s = np.sort(a, axis=0)  # NaN sort last
    n = np.isfinite(a).sum(axis=0)
    cols = np.arange(a.shape[1])
    lo = np.maximum((n - 1) // 2, 0)
    hi = np.maximum(n // 2, 0)
    med = 0.5 * (s[lo, cols] + s[hi, cols])
    return np.where(n > 0, med, np.nan), n


def keep_count(n: np.ndarray | int, trim: float) -> np.ndarray:
    """How many of ``n`` sorted samples a trimmed statistic keeps: the largest ``ceil(trim * n)`` dropped, >= 1."""
    return np.maximum(np.asarray(n) - np.ceil(trim * np.asarray(n)).astype(int), 1)


@lru_cache(maxsize=64)
def _trim_constants(trim: float, n_max: int = 64, draws: int = 4000) -> tuple[np.ndarray, np.ndarray]:
    """E[trimmed mean of z^2] for n = 0..n_max samples: z ~ N(0, 1) (noise) and z = sin(uniform phase) (an
    oscillation of unit amplitude); Monte Carlo with a fixed seed, so deterministic."""
    rng = np.random.default_rng(12345)
    noise = np.ones(n_max + 1)
    sine = np.full(n_max + 1, 0.5)
    for n in range(1, n_max + 1):
        keep = int(keep_count(n, trim))
        z = np.sort(rng.standard_normal((draws, n)) ** 2, axis=1)[:, :keep]
        s = np.sort(np.sin(rng.uniform(0, 2 * np.pi, (draws, n))) ** 2, axis=1)[:, :keep]
        noise[n], sine[n] = z.mean(), s.mean()
    return noise, sine


def oscillation_amplitude(a: np.ndarray, trim: float, sigma: np.ndarray) -> np.ndarray:
    """Amplitude of the oscillation whose trimmed mean square matches that of the columns of ``a``.

    The largest ``trim`` of the finite squares are dropped (a few outliers do not count) and the noise
    ``sigma`` (m,) is removed. ``a`` (n, m) -> (m,), NaN where a column has no finite sample.
    """
    sq = np.where(np.isfinite(a), a * a, np.inf)
    sq.sort(axis=0)
    n = np.isfinite(sq).sum(axis=0)
    keep = keep_count(n, trim)
    cs = np.cumsum(np.where(np.isfinite(sq), sq, 0.0), axis=0)
    tm = cs[np.minimum(keep, len(a)) - 1, np.arange(a.shape[1])] / keep
    noise, sine = _trim_constants(float(trim))
    idx = np.minimum(n, len(noise) - 1)
    amp = np.sqrt(np.maximum(tm - noise[idx] * sigma**2, 0.0) / sine[idx])
    return np.where(n > 0, amp, np.nan)


def _finite_samples(t, y) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask (n,) of the finite samples, their times, their values) of a series ``t``, ``y`` (n,) each."""
    t = np.asarray(t, dtype=float)
    y = np.asarray(y, dtype=float)
    if y.ndim != 1 or t.shape != y.shape:
        raise ValueError(f"t and y must be (n,) of one length, got {t.shape} and {y.shape}")
    ok = np.isfinite(y) & np.isfinite(t)
    return ok, t[ok], y[ok]


def transition_residual(t: np.ndarray, y: np.ndarray, min_side: int = 3, max_times: int = 64
                        ) -> tuple[np.ndarray, tuple[float, float]]:
    """What is left of a series once its best single change of level is taken out (least squares).

    The change is a *transition*: one level up to a start time, another from an end time on, a straight line
    between them (a step when start = end, a ramp otherwise); both times are sample times, with at least
    ``min_side`` finite samples before the start and from the end on. On a series longer than ``max_times``
    samples the start and end are tried on every few samples only (at most ``max_times`` of them), which
    bounds the cost at ``max_times**2 / 2`` candidates. A series with too few samples for two sides is
    returned minus its mean, with the transition at its first sample.

    Args:
        t: (n,) sample times in seconds, increasing. y: (n,) values (NaN ignored, and NaN in the result).

    Returns:
        residual (n,), and (start_s, end_s) of the transition found.
    """
    ok, tv, v = _finite_samples(t, y)
    n = len(v)
    out = np.full(len(ok), np.nan)
    if n == 0:
        return out, (float("nan"), float("nan"))
    if n < 2 * min_side:
        out[ok] = v - v.mean()
        return out, (float(tv[0]), float(tv[0]))
    # candidate start / end samples: every one, or every stride-th of a long series (the cost is candidates x n),
    # then every one near the best of those
    stride = max(1, int(math.ceil(n / max_times)))
    times_i = np.arange(min_side, n - min_side + 1, stride)
    si, ei = np.triu_indices(len(times_i))  # every start <= end
    fit = _best_transition(tv, v, times_i[si], times_i[ei])
    if stride > 1:
        near = np.arange(-stride, stride + 1)
        s0, e0 = fit[0] + near, fit[1] + near
        starts, ends = (g.ravel() for g in np.meshgrid(s0, e0, indexing="ij"))
        keep = (starts >= min_side) & (ends <= n - min_side) & (starts <= ends)
        fit = _best_transition(tv, v, starts[keep], ends[keep])
    start, end, level = fit
    out[ok] = v - level
    return out, (float(tv[start]), float(tv[end]))


def excursion_residual(t: np.ndarray, y: np.ndarray, min_side: int = 3, min_inside: int = 2
                       ) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """What is left of a series once its best single excursion that returns is taken out (least squares).

    The excursion is one level inside ``[start, end)`` and another outside it, with at least ``min_side``
    finite samples before the start and from the end on, and at least ``min_inside`` inside: a dip or a bump
    of the series that comes back to where it was. A shaking camera swings to both sides, several times; one
    such model leaves its other swings in the residual.

    Args:
        t: (n,) sample times in seconds, increasing. y: (n,) values (NaN ignored, and NaN in the result).

    Returns:
        residual (n,), and (start_s, end_s, rest, level) of the excursion found: its times and the levels
        outside and inside it (a series too short for one: the series minus its mean, NaN times, the mean
        as both levels).
    """
    ok, tv, v = _finite_samples(t, y)
    n = len(v)
    out = np.full(len(ok), np.nan)
    if n < 2 * min_side + min_inside:
        mean = float(v.mean()) if n else float("nan")
        out[ok] = v - mean
        return out, (float("nan"), float("nan"), mean, mean)
    csum = np.concatenate([[0.0], np.cumsum(v)])
    starts, ends = np.meshgrid(np.arange(min_side, n - min_side - min_inside + 1),
                               np.arange(min_side + min_inside, n - min_side + 1), indexing="ij")
    keep = ends - starts >= min_inside
    starts, ends = starts[keep], ends[keep]
    inside_n = (ends - starts).astype(float)
    inside = csum[ends] - csum[starts]
    outside = csum[n] - inside
    # the fit's reduction of the sum of squares about zero: sum_in^2 / n_in + sum_out^2 / n_out
    best = int(np.argmax(inside**2 / inside_n + outside**2 / (n - inside_n)))
    s, e = int(starts[best]), int(ends[best])
    rest, level = float(outside[best] / (n - inside_n[best])), float(inside[best] / inside_n[best])
    fitted = np.full(n, rest)
    fitted[s:e] = level
    out[ok] = v - fitted
    return out, (float(tv[s]), float(tv[e]), rest, level)


def _best_transition(tv: np.ndarray, v: np.ndarray, starts: np.ndarray, ends: np.ndarray
                     ) -> tuple[int, int, np.ndarray]:
    """Of the candidate (start, end) sample pairs, the least-squares transition: (start, end, fitted (n,))."""
    t0 = tv[starts][:, None]
    span = np.maximum(tv[ends] - tv[starts], 1e-12)[:, None]
    # the share of the change done by each sample: 0 before the start, 1 from the end on (a step: at the start)
    done = np.where(tv[ends][:, None] > tv[starts][:, None], np.clip((tv[None, :] - t0) / span, 0.0, 1.0),
                    (tv[None, :] >= t0).astype(float))
    # level a before, b after: y ~ a (1 - done) + b done; the 2 x 2 normal equations per candidate
    f0, f1 = 1.0 - done, done
    s00, s01, s11 = (f0 * f0).sum(1), (f0 * f1).sum(1), (f1 * f1).sum(1)
    r0, r1 = f0 @ v, f1 @ v
    det = s00 * s11 - s01 * s01
    a = (s11 * r0 - s01 * r1) / det
    b = (s00 * r1 - s01 * r0) / det
    fitted = a[:, None] * f0 + b[:, None] * f1
    best = int(np.argmin(((v[None, :] - fitted) ** 2).sum(1)))
    return int(starts[best]), int(ends[best]), fitted[best]


class Window:
    """Trailing time window of rows: those newer than ``seconds`` before the latest push.

    Bounded in length too (``max_rate_hz`` samples per second), so a burst of frames cannot grow it.
    """

    def __init__(self, seconds: float, max_rate_hz: float = 200.0):
        self.seconds = float(seconds)
        self.t: deque[float] = deque(maxlen=max(2, int(math.ceil(seconds * max_rate_hz)) + 1))
        self.rows: deque[np.ndarray] = deque(maxlen=self.t.maxlen)

    def push(self, t: float, row: np.ndarray) -> None:
        self.t.append(t)
        self.rows.append(row)
        while self.t and self.t[0] <= t - self.seconds:
            self.t.popleft()
            self.rows.popleft()

    def __len__(self) -> int:
        return len(self.t)

    def array(self) -> np.ndarray:
        """(n, m) the rows in the window, oldest first."""
        return np.asarray(self.rows)


class SettledLevel:
    """Per channel, a winsorised running mean of the samples that restarts whenever the level leaves it.

    Samples beyond ``clip_k`` noise sigmas of the running mean are clipped there; when the level (a trailing
    median) leaves the mean by more than ``segment_k`` sigmas a new segment starts from the level window's
    samples. The last segment that lasted at least ``hold_s`` is remembered, so that a short wobble at the end
    of a log need not replace the level the camera sat at (:meth:`mean`).
    """

    def __init__(self, n_channels: int, segment_k: float, hold_s: float, clip_k: float = 3.0):
        self.segment_k = segment_k
        self.hold_s = hold_s
        self.clip_k = clip_k
        self._sum = np.zeros(n_channels)
        self._n = np.zeros(n_channels)
        self._t0 = np.full(n_channels, np.nan)  # when the current segment began
        self._stable_sum = np.zeros(n_channels)
        self._stable_n = np.zeros(n_channels)
        self._stable_t0 = np.full(n_channels, np.nan)
        self._stable_end = np.full(n_channels, np.nan)

    def update(self, t: float, x: np.ndarray, level: np.ndarray, sigma_level: np.ndarray, sigma: np.ndarray,
               window: Window) -> None:
        """One frame: samples ``x``, ``level`` with its 1-sigma ``sigma_level``, per-sample noise ``sigma`` (each
        (n_channels,), NaN where unknown) and the level's ``window`` (its samples start a new segment)."""
        self._t0 = np.where(np.isnan(self._t0), t, self._t0)
        have = self._n > 0
        mean = np.where(have, self._sum / np.maximum(self._n, 1), np.nan)
        clip = have & np.isfinite(sigma)
        k = self.clip_k
        x = np.where(clip, np.clip(x, mean - k * np.where(clip, sigma, 0), mean + k * np.where(clip, sigma, 0)), x)
        ok = np.isfinite(x)
        self._sum += np.where(ok, x, 0.0)
        self._n += ok
        mean = np.where(self._n > 0, self._sum / np.maximum(self._n, 1), np.nan)
        spread = self.segment_k * np.sqrt(sigma_level**2 + sigma**2 / np.maximum(self._n, 1))
        restart = np.isfinite(spread) & np.isfinite(level) & (np.abs(level - mean) > spread)
        if restart.any():
            held = restart & (t - self._t0 >= self.hold_s)
            self._stable_sum = np.where(held, self._sum, self._stable_sum)
            self._stable_n = np.where(held, self._n, self._stable_n)
            self._stable_t0 = np.where(held, self._t0, self._stable_t0)
            self._stable_end = np.where(held, t, self._stable_end)
            w = window.array()
            fin = np.isfinite(w)
            self._sum = np.where(restart, np.where(fin, w, 0.0).sum(axis=0), self._sum)
            self._n = np.where(restart, fin.sum(axis=0), self._n)
            self._t0 = np.where(restart, window.t[0], self._t0)

    def mean(self, ch: int, t_last: float | None, since_s: float = -math.inf) -> tuple[float, float]:
        """(mean, samples) of channel ``ch`` at time ``t_last``; (NaN, 0) before any sample.

        The current segment's, unless it is younger than ``hold_s`` and a segment that held at least that long
        began at or after ``since_s`` and ended less than ``hold_s`` before ``t_last``.
        """
        n, total = self._n[ch], self._sum[ch]
        recent = t_last is not None and t_last - self._stable_end[ch] < self.hold_s
        young = t_last is not None and t_last - self._t0[ch] < self.hold_s
        if young and recent and self._stable_n[ch] > 0 and self._stable_t0[ch] >= since_s:
            n, total = self._stable_n[ch], self._stable_sum[ch]
        if n <= 0:
            return float("nan"), 0.0
        return total / n, n

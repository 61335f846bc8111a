"""Ground that is not a plane: a site's height field z = h(x, y) and exact ray casting against it.

The ego frame stays the project's (see the README's conventions): origin on the ground below the camera, x along
the camera's heading, y left, z up, and the ground is z = 0 *at the camera's foot*. A :class:`GroundProfile`
keeps h == 0 exactly over a flat zone (every x up to its first grade break, so the foot, the nominal calibration's
local plane and everything near the camera are unchanged), then bends the ground along x with parabolic vertical
curves (sags where the grade rises, crests where it falls) and grows in a cross slope and a road camber.

Everything here is pure and batched (NumPy); lengths are metres, grades percent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["GroundProfile", "GroundCast", "ground_height_m", "cast_rays_to_ground", "hides_ground",
           "random_ground_profile"]

_MAX_CHANGES = 4
_MAX_GRADE_PCT = 15.0
_MAX_LATERAL_PCT = 8.0


@dataclass(frozen=True)
class GroundProfile:
    """The shape of a site's ground beyond its flat zone (see the module doc).

    Attributes:
        breaks_m: ego x (metres) where each vertical curve starts, increasing; the first is the grade break: the
            ground is exactly z = 0 for x <= ``breaks_m[0]``.
        grades_pct: the grade after each vertical curve (percent; + rises away from the camera). A rise in grade
            is a sag, a fall a crest.
        curve_m: length along x of each vertical curve (metres): the grade changes linearly over it (a parabolic
            vertical curve), so the height and its slope are continuous.
        cross_slope_pct: lateral grade (percent; + rises to the left, ego +y), measured from y = 0.
        camber_pct: the road's crown: the cross fall grows linearly from 0 on the road's centre line to
            ``camber_pct`` at its edges (parabolic crown); level beyond the edges.
        lateral_run_m: the cross slope and the camber grow in (smoothstep) over this length beyond the grade
            break, so that h stays 0 over the flat zone and continuous everywhere.
    """

    breaks_m: tuple[float, ...] = (50.0,)
    grades_pct: tuple[float, ...] = (4.0,)
    curve_m: tuple[float, ...] = (30.0,)
    cross_slope_pct: float = 0.0
    camber_pct: float = 0.0
    lateral_run_m: float = 30.0

    def __post_init__(self) -> None:
        for name in ("breaks_m", "grades_pct", "curve_m"):
            value = getattr(self, name)
            if isinstance(value, list):
                object.__setattr__(self, name, tuple(float(v) for v in value))
            value = getattr(self, name)
            if not isinstance(value, tuple) or not all(_is_number(v) for v in value):
                raise ValueError(f"ground profile {name} must be a tuple of finite numbers, got {value!r}")
        n = len(self.breaks_m)
        if not 1 <= n <= _MAX_CHANGES or len(self.grades_pct) != n or len(self.curve_m) != n:
            raise ValueError(f"ground profile: breaks_m, grades_pct and curve_m need the same length, 1 to "
                             f"{_MAX_CHANGES}; got {len(self.breaks_m)}, {len(self.grades_pct)}, {len(self.curve_m)}")
        if self.breaks_m[0] < 5.0:
            raise ValueError(f"ground profile: the grade break {self.breaks_m[0]} m must be at least 5 m ahead "
                             "(the flat zone holds the camera's foot)")
        if any(c <= 0 for c in self.curve_m):
            raise ValueError(f"ground profile: curve_m must be positive, got {self.curve_m}")
        for i in range(1, n):
            if self.breaks_m[i] < self.breaks_m[i - 1] + self.curve_m[i - 1]:
                raise ValueError(f"ground profile: vertical curve {i} starts at {self.breaks_m[i]} m, inside the one "
                                 f"before it ({self.breaks_m[i - 1]} + {self.curve_m[i - 1]} m)")
        if any(abs(g) > _MAX_GRADE_PCT for g in self.grades_pct):
            raise ValueError(f"ground profile: grades_pct {self.grades_pct} outside +-{_MAX_GRADE_PCT:g} %")
        for name in ("cross_slope_pct", "camber_pct"):
            value = getattr(self, name)
            if not _is_number(value) or abs(value) > _MAX_LATERAL_PCT:
                raise ValueError(f"ground profile: {name} {value!r} must be a number within +-{_MAX_LATERAL_PCT:g} %")
        if not _is_number(self.lateral_run_m) or self.lateral_run_m <= 0:
            raise ValueError(f"ground profile: lateral_run_m must be positive, got {self.lateral_run_m!r}")

    @property
    def break_m(self) -> float:
        """Ego x (metres) where the flat zone ends and the first grade change starts."""
        return self.breaks_m[0]


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def ground_height_m(profile: GroundProfile, x_m, y_m, road_y_m: float = 0.0,
                    road_half_width_m: float = 7.0) -> np.ndarray:
    """Ground height z = h(x, y) (metres, ego frame) of ``profile`` at points (``x_m``, ``y_m``).

    ``x_m``, ``y_m``: arrays of any broadcastable shapes (metres); the result has the broadcast shape and the
    inputs' float dtype (float32 stays float32). ``road_y_m``, ``road_half_width_m``: the road's centre line
    (ego y) and half width, where the camber's crown lies. Exactly 0 for x <= ``profile.break_m``.
    """
    if not isinstance(profile, GroundProfile):
        raise TypeError(f"profile must be a GroundProfile, got {type(profile).__name__}")
    if road_half_width_m <= 0:
        raise ValueError(f"road_half_width_m must be positive, got {road_half_width_m}")
    x, y = np.broadcast_arrays(np.asarray(x_m), np.asarray(y_m))
    dtype = np.result_type(x.dtype, y.dtype, np.float32)
    x, y = x.astype(dtype, copy=False), y.astype(dtype, copy=False)
    f = dtype.type
    h = np.zeros(x.shape, dtype)
    previous = 0.0
    for start, length, grade in zip(profile.breaks_m, profile.curve_m, profile.grades_pct):
        u = np.maximum(x - f(start), f(0.0))
        ramp = np.where(u < f(length), u * u * f(0.5 / length), u - f(0.5 * length))  # integral of a grade ramp
        h += f((grade - previous) / 100.0) * ramp
        previous = grade
    if profile.cross_slope_pct or profile.camber_pct:
        s = np.clip((x - f(profile.break_m)) * f(1.0 / profile.lateral_run_m), f(0.0), f(1.0))
        weight = s * s * (f(3.0) - f(2.0) * s)
        d = np.minimum(np.abs(y - f(road_y_m)), f(road_half_width_m))
        lateral = f(profile.cross_slope_pct / 100.0) * y - f(profile.camber_pct / 200.0 / road_half_width_m) * d * d
        h += weight * lateral
    return h


@dataclass(frozen=True)
class GroundCast:
    """How :func:`cast_rays_to_ground` finds a ray's first hit of the surface.

    Attributes:
        step_m: horizontal march step near the grade break (metres).
        step_growth: the step grows to this fraction of the horizontal distance from the ray's origin (far pixels
            cover metres of ground; the surface's vertical curves are tens of metres long). A step finds the
            crossing it brackets; a ray that enters and leaves the ground within one step (a crest hiding ground,
            which :func:`hides_ground` rules out for the drawn and bundled profiles) can be missed.
        max_range_m: horizontal distance after which a ray that has not met the ground is a miss.
        refine_iterations: regula falsi (Illinois) steps on the bracketing march step.
        polish_iterations: secant steps from a guess (``t_guess``) before a ray is accepted without a march.
        tolerance_m: a guessed ray is accepted when its height above the surface is within this (metres).
        coarse_px: the renderer casts every ``coarse_px``-th pixel with the march and the others from the
            interpolated inverse depth of those (exact on planar pieces), polished (1: march every pixel).
    """

    step_m: float = 2.0
    step_growth: float = 0.25
    max_range_m: float = 400.0
    refine_iterations: int = 10
    polish_iterations: int = 3
    tolerance_m: float = 1e-4
    coarse_px: int = 4

    def __post_init__(self) -> None:
        if not (self.step_m > 0 and self.step_growth >= 0 and self.max_range_m > 0 and self.refine_iterations >= 1
                and self.polish_iterations >= 1 and self.tolerance_m > 0 and self.coarse_px >= 1):
            raise ValueError(f"GroundCast needs positive step_m, max_range_m and tolerance_m, step_growth >= 0 and "
                             f"refine_iterations, polish_iterations and coarse_px >= 1, got {self}")


def cast_rays_to_ground(origin_m: np.ndarray, directions: np.ndarray,
                        height_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], flat_until_x_m: float,
                        cast: GroundCast = GroundCast(), t_guess: np.ndarray | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The first intersection of rays with the surface z = ``height_fn(x, y)``.

    Args:
        origin_m: (3,) the rays' common origin (the camera's optical centre), ego metres; above the ground.
        directions: (N, 3) ray directions in the ego frame (any length, not all zero).
        height_fn: batched h(x (M,), y (M,)) -> (M,) metres; must be exactly 0 for x <= ``flat_until_x_m``.
        flat_until_x_m: where the flat zone ends (metres, ego x).
        cast: march and refinement settings.
        t_guess: optional (N,) starting guesses of t (NaN: none): a ray outside the flat zone with a guess is
            polished by secant steps and accepted when it ends within ``cast.tolerance_m`` of the surface, inside
            the march's range; the others march. The surface must then hide none of itself from the origin
            (:func:`hides_ground`), or a polished ray may land on a farther crossing.

    Returns:
        t (N,) float64: the hit is ``origin_m + t * directions`` (NaN where the ray misses within
        ``cast.max_range_m``), and hit (N,) bool. Rays whose z = 0 crossing lies in the flat zone are solved in
        closed form (exactly the plane's answer); the others march from the flat zone's edge (horizontal steps
        of ``max(step_m, step_growth * distance)``, up to ``max_range_m``) and refine the bracketing step.
    """
    origin = np.asarray(origin_m, np.float64).reshape(3)
    d = np.asarray(directions, np.float64)
    if d.ndim != 2 or d.shape[1] != 3:
        raise ValueError(f"directions must be (N, 3), got {d.shape}")
    if not np.all(np.isfinite(origin)) or not np.all(np.isfinite(d)):
        raise ValueError("origin_m and directions must be finite")
    ox, oy, oz = origin
    if oz <= float(np.asarray(height_fn(np.array([ox]), np.array([oy])))[0]):
        raise ValueError(f"the rays' origin {origin} is not above the ground")
    n = len(d)
    t = np.full(n, np.nan)
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_flat = np.where(dz < 0, -oz / dz, np.inf)
    x_flat = ox + t_flat * d[:, 0]
    in_flat = (dz < 0) & (x_flat <= flat_until_x_m) & (ox <= flat_until_x_m)
    t[in_flat] = t_flat[in_flat]
    # The others leave the flat zone (or start outside it) above the ground: march from there.
    leaves = ~in_flat & ((d[:, 0] > 0) | (ox > flat_until_x_m))
    idx = np.nonzero(leaves)[0]
    if len(idx) and t_guess is not None:
        guess = np.asarray(t_guess, np.float64).reshape(-1)
        if guess.shape != (n,):
            raise ValueError(f"t_guess must be ({n},), got {guess.shape}")
        polished, ok = _polish(origin, d[idx], guess[idx], height_fn, cast,
                               _flat_zone_exit(origin, d[idx], flat_until_x_m))
        t[idx[ok]] = polished[ok]
        idx = idx[~ok]
    if len(idx):
        dd = d[idx]
        speed = np.hypot(dd[:, 0], dd[:, 1])  # horizontal metres per unit t
        speed = np.maximum(speed, 1e-12)
        t0 = _flat_zone_exit(origin, dd, flat_until_x_m)

        def above(ts: np.ndarray, rows: np.ndarray) -> np.ndarray:  # ray height above the ground
            p = origin + ts[:, None] * dd[rows]
            return p[:, 2] - np.asarray(height_fn(p[:, 0], p[:, 1]), np.float64)

        a = t0.copy()
        fa = above(a, np.arange(len(idx)))
        b = np.full(len(idx), np.nan)
        fb = np.full(len(idx), np.nan)
        active = np.nonzero(fa > 0)[0]
        b[fa <= 0], fb[fa <= 0] = a[fa <= 0], fa[fa <= 0]  # on the edge already (numerically)
        while len(active):
            s = a[active] * speed[active]
            step = np.maximum(cast.step_m, cast.step_growth * s)
            t_next = np.minimum(a[active] + step / speed[active], cast.max_range_m / speed[active])
            f_next = above(t_next, active)
            crossed = f_next <= 0
            hit_rows = active[crossed]
            b[hit_rows], fb[hit_rows] = t_next[crossed], f_next[crossed]
            go = ~crossed & (t_next * speed[active] < cast.max_range_m * (1.0 - 1e-12))
            a[active[go]], fa[active[go]] = t_next[go], f_next[go]
            active = active[go]
        found = np.nonzero(np.isfinite(b))[0]
        if len(found):
            lo, hi, flo, fhi = a[found], b[found], fa[found], fb[found]
            side = np.zeros(len(found), np.int8)
            for _ in range(cast.refine_iterations):  # Illinois: f(lo) > 0 >= f(hi)
                denom = flo - fhi
                tm = np.where(denom > 0, hi + fhi * (hi - lo) / np.where(denom > 0, denom, 1.0), hi)
                fm = above(tm, found)
                right = fm <= 0
                hi, fhi = np.where(right, tm, hi), np.where(right, fm, fhi)
                lo, flo = np.where(right, lo, tm), np.where(right, flo, fm)
                flo = np.where(right & (side == 1), flo * 0.5, flo)
                fhi = np.where(~right & (side == -1), fhi * 0.5, fhi)
                side = np.where(right, 1, -1).astype(np.int8)
            denom = flo - fhi
            t[idx[found]] = np.where(denom > 0, hi + fhi * (hi - lo) / np.where(denom > 0, denom, 1.0), hi)
    return t, np.isfinite(t)


def _flat_zone_exit(origin: np.ndarray, d: np.ndarray, flat_until_x_m: float) -> np.ndarray:
    """(N,) t where rays (N, 3) from ``origin`` (3,) cross x = ``flat_until_x_m`` (0 when they start beyond it)."""
    ox = origin[0]
    if ox >= flat_until_x_m:
        return np.zeros(len(d))
    return (flat_until_x_m - ox) / np.where(d[:, 0] > 0, d[:, 0], 1.0)


def _polish(origin: np.ndarray, d: np.ndarray, guess: np.ndarray, height_fn, cast: GroundCast,
            t_min: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Secant steps on the ray's height above the surface from ``guess`` (N,); (t (N,), accepted (N,) bool)."""
    speed = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    ok = np.isfinite(guess) & (guess > t_min) & (guess * speed < cast.max_range_m)
    t = np.where(ok, guess, np.nan)
    rows = np.nonzero(ok)[0]
    if not len(rows):
        return t, ok

    dx, dy, dz = d[rows, 0], d[rows, 1], d[rows, 2]

    def above(ts):
        return origin[2] + ts * dz - np.asarray(height_fn(origin[0] + ts * dx, origin[1] + ts * dy), np.float64)

    t1 = t[rows]
    t0 = t1 * (1.0 - 1e-3)
    f0, f1 = above(t0), above(t1)
    for _ in range(cast.polish_iterations):
        denom = f1 - f0
        safe = np.abs(denom) > 1e-15
        t2 = np.where(safe, t1 - f1 * (t1 - t0) / np.where(safe, denom, 1.0), t1)
        t0, f0 = t1, f1
        t1, f1 = t2, above(t2)
    good = (np.abs(f1) <= cast.tolerance_m) & (t1 > t_min[rows]) & (t1 * speed[rows] <= cast.max_range_m)
    t[rows] = np.where(good, t1, np.nan)
    ok[rows] = good
    return t, ok


def hides_ground(profile: GroundProfile, camera_height_m: float, road_y_m: float = 0.0,
                 road_half_width_m: float = 7.0, range_m: float = 200.0, half_fov_deg: float = 30.0) -> bool:
    """Whether ``profile`` seen from a camera ``camera_height_m`` over the foot hides part of the ground behind a
    crest (within ``range_m`` horizontally and +-``half_fov_deg`` of the heading): along every horizontal ray from
    the foot, the elevation angle of the ground must not fall with distance. The painter's renderer draws the
    ground first and the boxes over it, so a site must not hide ground (it would not hide the boxes behind it)."""
    if camera_height_m <= 0:
        raise ValueError(f"camera_height_m must be positive, got {camera_height_m}")
    r = np.arange(2.0, range_m, 0.5)
    phi = np.radians(np.linspace(-half_fov_deg, half_fov_deg, 31))
    x, y = r[None, :] * np.cos(phi)[:, None], r[None, :] * np.sin(phi)[:, None]
    h = ground_height_m(profile, x, y, road_y_m, road_half_width_m)
    slope = (h - camera_height_m) / r[None, :]  # tangent of the elevation angle of each ground point
    return bool((np.diff(slope, axis=1) < -1e-9).any())


def random_ground_profile(rng: np.random.Generator, camera_height_m: float, road_y_m: float = 0.0,
                          road_half_width_m: float = 7.0, height_margin_m: float = 0.5) -> GroundProfile:
    """A plausible profile: a grade break at 30-90 m, a first grade of +-2-8 %, maybe a second change 40-120 m
    further (a crest or a sag), a cross slope up to +-2 % and a camber of 0-2.5 % growing in over 40-80 m. A draw
    that would hide ground from a camera ``camera_height_m - height_margin_m`` high (:func:`hides_ground`; the
    margin for frames taken with the camera lowered) has its grades, cross slope and camber halved until it does
    not (no extra draws: the same rng state gives the same profile)."""
    if camera_height_m - height_margin_m <= 0:
        raise ValueError(f"camera_height_m {camera_height_m} must exceed height_margin_m {height_margin_m}")
    break_m = float(rng.uniform(30.0, 90.0))
    first = float(rng.uniform(2.0, 8.0)) * float(rng.choice([-1.0, 1.0]))
    curve = float(rng.uniform(20.0, 60.0))
    breaks, grades, curves = [break_m], [first], [curve]
    if rng.random() < 0.5:
        second_start = break_m + curve + float(rng.uniform(20.0, 60.0))
        second = float(np.clip(first + float(rng.uniform(3.0, 9.0)) * float(rng.choice([-1.0, 1.0])), -8.0, 8.0))
        breaks.append(second_start)
        grades.append(second)
        curves.append(float(rng.uniform(20.0, 60.0)))
    cross = float(rng.uniform(-2.0, 2.0))
    camber = float(rng.uniform(0.0, 2.5))
    run = float(rng.uniform(40.0, 80.0))
    profile = GroundProfile(tuple(breaks), tuple(grades), tuple(curves), cross, camber, run)
    for _ in range(12):
        if not hides_ground(profile, camera_height_m - height_margin_m, road_y_m, road_half_width_m):
            break
        grades, cross, camber = [g * 0.5 for g in grades], cross * 0.5, camber * 0.5
        profile = GroundProfile(tuple(breaks), tuple(grades), tuple(curves), cross, camber, run)
    return profile

"""Scenario files: scripted calibration faults for the simulator, as per-frame true offsets and episode labels.

A scenario is a TOML file (or a bundled preset, ``reco_monitor/presets/*.toml``)::

    name = "mixed"                   # optional
    description = "..."              # optional
    duration_s = 120
    fps = 10
    seed = 7
    site = "intersection-a"          # a bundled site, or a [site] table: name = "...", plus overrides
    image_size = [1920, 1080]

    [[perturbation]]
    kind = "jitter"                  # transient: damped oscillation that returns to nominal
    axis = "yaw"                     # roll | pitch | yaw | tx | ty | tz
    start_s = 20.0
    duration_s = 3.0                 # or end_s
    amplitude = 1.5                  # peak; degrees for rotations, metres for translations
    frequency_hz = 2.0

    [[perturbation]]
    kind = "ramp"                    # persistent: linear from start_s to end_s, then holds
    axis = "yaw"
    start_s = 40.0
    end_s = 70.0                     # or duration_s
    amplitude = 1.0

    [[perturbation]]
    kind = "step"                    # persistent: an impact or a remount, from start_s on
    axis = "tz"
    start_s = 90.0
    amplitude = -0.3

    [noise]                          # per-frame Gaussian vibration on top of everything
    axes = ["yaw", "pitch", "tz"]
    sigma = [0.05, 0.03, 0.01]       # same units as amplitude; or one number for every axis

    [[recalibration]]                # optional: the unit is recalibrated (its nominal becomes the
    at_s = 100.0                     # persistent true pose at that moment); rare

    [lens]                           # optional: lens distortion (reco.lenses); default a pinhole
    model = "plumb_bob"              # plumb_bob | rational_polynomial | kannala_brandt (equidistant)
    coefficients = [-0.25, 0.08, 0.0, 0.0, 0.0]   # D as calibrations carry it
    in_calibration = true            # false: the image is distorted but the calibration says D = 0
                                     # (a recorder that drops D: what ignoring the lens costs)

    start_utc = "2026-12-14T07:30:00Z"   # optional, top level (before any table): the wall-clock time of the
                                     # first frame, ISO 8601 with a time zone (Z or +01:00; a TOML date-time
                                     # with an offset works too; a naive time is an error). Every MCAP log and
                                     # publish time and header stamp is start_utc + t_s. Default: 2026-01-01T00:00:00Z

    [appearance]                     # optional: light and weather of the images (reco.data.synthetic.Appearance)
    sun_elevation_deg = 12           # 0..90. Setting either sun angle shades the faces by that sun and casts
    sun_azimuth_deg = 70             # shadows of buildings, poles, sign arms and traffic on the ground;
                                     # azimuth -360..360, counter-clockwise from the site's ego x seen from
                                     # above (the camera's heading when the site's yaw_deg is 0, else the road
                                     # axis): 0 = the sun faces the camera, 180 = behind it, 90 = on its left.
                                     # Neither set: the site's sun shades the faces, no cast shadows (today's look)
    brightness = 0.9                 # (0, 4]: scales the radiance before the sensor clips; 1.0 = today's
    color_temperature_k = 4500       # 1500..15000: light colour under a fixed 6500 K white balance (neutral);
                                     # lower is warmer (orange), higher bluer
    wet = false                      # a wet road: darker, more saturated asphalt mirroring sky, buildings and
                                     # traffic (Fresnel-weighted, smeared into vertical streaks)
    dusk = false                     # low light (x0.16), dark sky, sensor noise x2.5, headlights/taillights
                                     # on the traffic with their beams on the road

Several cameras: a ``[[camera]]`` list; each has ``name`` and its own ``site`` (string or table: the pose
is set by the site overrides ``height_m``, ``depression_deg``, ``yaw_deg``, ``roll_deg``, ...),
``[[camera.perturbation]]``, ``[camera.noise]``, ``[[camera.recalibration]]``, ``[camera.lens]`` (default the
top-level ``[lens]``), ``[camera.appearance]`` (its keys replace the top-level ``[appearance]``'s one by one; the
sun azimuth is in the site's ego frame, so cameras of one site that differ only in ``yaw_deg`` share a sun)
and optional ``seed``
(the traffic seed; cameras of one site with the same seed see the same traffic). A top-level ``site``
is the default for cameras without one; top-level perturbations, noise and recalibrations are not
allowed next to ``[[camera]]``.

Semantics (all deterministic for a given file):

* Frame ``i`` is at ``t_s = i / fps`` for ``0 <= t_s < duration_s``; its log time is ``start_utc + t_s``.
* An ``[appearance]`` whose values are all defaults (brightness 1, 6500 K, dry, not dusk, no sun angle) renders
  exactly the plain renderer's images (byte for byte); ``Scenario.start_utc`` / ``start_ns`` and
  ``CameraScenario.appearance`` (None for today's look) carry the values.
* Perturbations add up per axis. Values are in display units (deg, m) until converted with
  :meth:`CameraTimeline.offset_rad_m`.
* jitter: ``A * env(tau) * sin(2 pi f tau)``, ``tau = t - start_s`` in ``[0, duration_s]``, with
  ``env(tau) = (exp(-k tau) - exp(-k D)) / (1 - exp(-k D))``, ``k = ln(20) / D``: the exponential decays to
  5 % by the end and the offset tapers to exactly 0 there. The result is scaled so that its peak
  ``|offset|`` is exactly ``|amplitude|``.
* ramp: ``A * clip((t - start_s) / (end_s - start_s), 0, 1)`` from ``start_s``; holds afterwards.
* step: ``A`` from ``start_s`` on.
* noise: ``N(0, sigma)`` per frame and axis, from ``numpy.random.default_rng([seed, camera_index])``.
* recalibration at ``r``: the calibration the unit believes in becomes the true pose made of the
  persistent perturbations at ``r`` (no jitter, no noise); the true offset is measured from it afterwards
  and the persistent episodes that started at or before ``r`` are closed. It may not fall inside a ramp.

Episode labels (ground truth): each jitter is a *transient* episode, active on ``[start_s, end_s]``; each
ramp or step is a *persistent* episode, active from ``start_s`` on (until a recalibration closes it).
``end_s`` of a persistent episode is when the camera stops moving (ramp end; for a step ``start_s``).
"""

from __future__ import annotations

import datetime
import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from reco.geometry import AXES, AXIS_UNITS, ROTATION_AXES
from reco.lenses import Lens, LensError
from reco_monitor.episodes import Episode

__all__ = [
    "ScenarioError",
    "Episode",
    "Perturbation",
    "CameraScenario",
    "CameraTimeline",
    "Scenario",
    "load_scenario",
    "load_preset",
    "parse_scenario",
    "list_presets",
    "preset_path",
    "JITTER_END_FRACTION",
]

#: Envelope of a jitter at the end of its window before the taper (the decay rate follows from it).
JITTER_END_FRACTION = 0.05

_KINDS = ("jitter", "ramp", "step")
_TOP_KEYS = {"name", "description", "duration_s", "fps", "seed", "site", "image_size", "perturbation", "noise",
             "recalibration", "camera", "lens", "start_utc", "appearance"}
_CAMERA_KEYS = {"name", "site", "seed", "perturbation", "noise", "recalibration", "lens", "appearance"}
_APPEARANCE_KEYS = {"sun_elevation_deg", "sun_azimuth_deg", "brightness", "color_temperature_k", "wet", "dusk"}
#: Latest log end ``start_utc + duration_s`` may reach: ROS 2 stamps count seconds in an int32.
_LATEST_UTC = datetime.datetime(2038, 1, 19, 3, 14, 7, tzinfo=datetime.timezone.utc)
_EPOCH = datetime.datetime(1970, 1, 1, tzinfo=datetime.timezone.utc)
_LENS_KEYS = {"model", "coefficients", "in_calibration"}
_PERTURBATION_KEYS = {"kind", "axis", "start_s", "duration_s", "end_s", "amplitude", "frequency_hz"}
_NOISE_KEYS = {"axes", "sigma"}
_RECALIBRATION_KEYS = {"at_s"}
_DEFAULT_SITE = "intersection-a"
_DEFAULT_IMAGE_SIZE = (1920, 1080)


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message is one line: ``FILE: KEY: problem``."""


# ----------------------------------------------------------------------------- episodes and perturbations


@dataclass(frozen=True)
class Perturbation:
    """One scripted motion of one axis (see the module docstring for the formulas).

    Attributes:
        kind: "jitter", "ramp" or "step".
        axis: one of ``AXES``.
        start_s: start, seconds from the log start.
        end_s: end of the jitter window or of the ramp; None for a step.
        amplitude: degrees for rotations, metres for translations (jitter: peak; ramp/step: final value).
        frequency_hz: jitter oscillation frequency (0 for ramps and steps).
    """

    kind: str
    axis: str
    start_s: float
    end_s: float | None
    amplitude: float
    frequency_hz: float = 0.0

    @property
    def persistent(self) -> bool:
        return self.kind != "jitter"

    @property
    def axis_index(self) -> int:
        return AXES.index(self.axis)

    def values(self, t_s: np.ndarray) -> np.ndarray:
        """Offset of ``axis`` in display units (deg or m) at times ``t_s`` (any shape, seconds)."""
        t = np.asarray(t_s, dtype=np.float64)
        tau = t - self.start_s
        if self.kind == "step":
            return np.where(tau >= 0, self.amplitude, 0.0)
        assert self.end_s is not None
        length = self.end_s - self.start_s
        if self.kind == "ramp":
            return self.amplitude * np.clip(tau / length, 0.0, 1.0) * (tau >= 0)
        inside = (tau >= 0) & (tau <= length)
        return np.where(inside, self.amplitude * _jitter_shape(np.clip(tau, 0.0, length), length,
                                                                 self.frequency_hz), 0.0)

    def episode(self) -> Episode:
        if self.kind == "jitter":
            assert self.end_s is not None
            return Episode("transient", self.axis, self.start_s, self.end_s, "jitter", self.amplitude)
        end = self.start_s if self.end_s is None else self.end_s
        return Episode("persistent", self.axis, self.start_s, end, self.kind, self.amplitude)


def _jitter_envelope(tau: np.ndarray, length_s: float) -> np.ndarray:
    k = math.log(1.0 / JITTER_END_FRACTION) / length_s
    end = math.exp(-k * length_s)
    return (np.exp(-k * tau) - end) / (1.0 - end)


def _jitter_peak(length_s: float, frequency_hz: float) -> float:
    # Fine grid: the peak of env * sin is found numerically so that `amplitude` is the true peak.
    tau = np.linspace(0.0, length_s, 20001)
    return float(np.max(np.abs(_jitter_envelope(tau, length_s) * np.sin(2 * math.pi * frequency_hz * tau))))


def _jitter_shape(tau: np.ndarray, length_s: float, frequency_hz: float) -> np.ndarray:
    """Unit-peak damped oscillation on ``[0, length_s]`` that is exactly 0 at both ends."""
    raw = _jitter_envelope(tau, length_s) * np.sin(2 * math.pi * frequency_hz * tau)
    return raw / _jitter_peak(length_s, frequency_hz)


# ----------------------------------------------------------------------------- cameras and timelines


@dataclass(frozen=True)
class CameraScenario:
    """The scripted life of one camera.

    Attributes:
        name: camera name (also its frame id in logs).
        index: position in the scenario's camera list (seeds its noise).
        site_name: bundled site the camera stands at.
        site_overrides: replaced ``Site`` fields (the ``[site]`` table), e.g. ``{"height_m": 8.0}``.
        seed: traffic seed of the synthetic world.
        noise_seed: seed of the per-frame noise (``[scenario seed, camera index]``).
        perturbations: the scripted motions.
        noise_sigma: (6,) per-axis sigma in display units (0 where the axis has no noise).
        recalibrations_s: sorted times of recalibrations.
        lens: the lens its images are rendered through (None: a pinhole).
        lens_in_calibration: whether its calibration messages carry the lens (False: D = 0 is written).
        appearance: light and weather of its images (``reco.data.synthetic.Appearance``; the top-level
            ``[appearance]`` with the camera's ``[camera.appearance]`` keys over it); None: today's look.
    """

    name: str
    index: int
    site_name: str
    site_overrides: Mapping[str, Any]
    seed: int
    noise_seed: tuple[int, int]
    perturbations: tuple[Perturbation, ...]
    noise_sigma: tuple[float, ...]
    recalibrations_s: tuple[float, ...] = ()
    lens: Lens | None = None
    lens_in_calibration: bool = True
    appearance: Any = None  # reco.data.synthetic.Appearance | None (imported lazily, as the sites are)

    def make_site(self):
        """The ``reco.data.synthetic.Site`` of this camera."""
        from reco.data.synthetic import bundled_site, site_with_overrides

        if not self.site_overrides:
            return bundled_site(self.site_name)
        return site_with_overrides(self.site_name, dict(self.site_overrides))

    def episodes(self) -> tuple[Episode, ...]:
        """All episodes of this camera, in start order, with recalibrations applied (``closed_s``)."""
        out = []
        for p in sorted(self.perturbations, key=lambda p: (p.start_s, AXES.index(p.axis))):
            ep = p.episode()
            if ep.kind == "persistent":
                closing = [r for r in self.recalibrations_s if r >= ep.start_s]
                if closing:
                    ep = Episode(ep.kind, ep.axis, ep.start_s, ep.end_s, ep.source, ep.amplitude, closing[0])
            out.append(ep)
        return tuple(out)

    def episodes_at(self, t_s: float) -> tuple[Episode, ...]:
        """The episodes in progress at ``t_s``."""
        return tuple(ep for ep in self.episodes() if ep.active(t_s))

    def perturbation_display(self, t_s: np.ndarray, persistent_only: bool = False) -> np.ndarray:
        """(N, 6) summed perturbations (no noise), degrees / metres, at times ``t_s`` (N,)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        out = np.zeros((len(t), 6))
        for p in self.perturbations:
            if persistent_only and not p.persistent:
                continue
            out[:, p.axis_index] += p.values(t)
        return out

    def noise_display(self, n_frames: int) -> np.ndarray:
        """(n_frames, 6) per-frame Gaussian noise, degrees / metres (deterministic)."""
        rng = np.random.default_rng(list(self.noise_seed))
        sigma = np.asarray(self.noise_sigma, dtype=np.float64)
        return rng.standard_normal((n_frames, 6)) * sigma

    def nominal_display(self, t_s: np.ndarray) -> np.ndarray:
        """(N, 6) offset of the calibration the unit believes in at ``t_s``, from the original nominal.

        Zero until the first recalibration; afterwards the persistent perturbations at the latest
        recalibration at or before ``t_s``. Degrees / metres.
        """
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        out = np.zeros((len(t), 6))
        if not self.recalibrations_s:
            return out
        at = np.asarray(self.recalibrations_s)
        values = self.perturbation_display(at, persistent_only=True)  # (R, 6)
        which = np.searchsorted(at, t, side="right") - 1
        has = which >= 0
        out[has] = values[which[has]]
        return out


@dataclass(frozen=True)
class CameraTimeline:
    """Per-frame truth of one camera over a scenario (small arrays: 6 numbers a frame).

    Attributes:
        t_s: (N,) frame times, seconds from the log start.
        offset_display: (N, 6) pose of the camera from the *original* nominal (what the renderer takes),
            perturbations plus noise, degrees / metres.
        nominal_display: (N, 6) offset of the calibration in force from the original nominal
            (non-zero only after a recalibration), degrees / metres.
    """

    camera: CameraScenario
    t_s: np.ndarray
    offset_display: np.ndarray
    nominal_display: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    def offset_rad_m(self, i: int) -> np.ndarray:
        """(6,) render offset of frame ``i`` from the original nominal, radians / metres."""
        return _to_rad_m(self.offset_display[i])

    def nominal_rad_m(self, i: int) -> np.ndarray:
        """(6,) offset of the calibration in force at frame ``i`` from the original nominal, radians / metres."""
        return _to_rad_m(self.nominal_display[i])

    def nominal_changes(self) -> list[int]:
        """Frame indices where the calibration in force changes (the first frame is not included)."""
        changed = np.any(np.diff(self.nominal_display, axis=0) != 0, axis=1)
        return [int(i) + 1 for i in np.flatnonzero(changed)]

    def episodes_at(self, i: int) -> tuple[Episode, ...]:
        return self.camera.episodes_at(float(self.t_s[i]))


def _to_rad_m(display: np.ndarray) -> np.ndarray:
    out = np.array(display, dtype=np.float64, copy=True)
    out[..., :3] = np.radians(out[..., :3])
    return out


@dataclass(frozen=True)
class Scenario:
    """A parsed, validated scenario.

    Attributes:
        name: scenario name (the file stem when the file has none).
        description: free text.
        duration_s: length of the log, seconds.
        fps: frames per second of every camera.
        seed: scenario seed.
        image_size: ``(width, height)`` pixels.
        cameras: one entry per camera.
        source: where it came from (a path, or ``preset:NAME``).
        text: the TOML text (stored in the log's metadata).
        start_utc: wall-clock time of the first frame (an aware UTC datetime); None: the simulator's fixed
            default (``reco_monitor.simulate.BASE_TIME_NS``, 2026-01-01T00:00:00Z).
    """

    name: str
    description: str
    duration_s: float
    fps: float
    seed: int
    image_size: tuple[int, int]
    cameras: tuple[CameraScenario, ...]
    source: str = "<string>"
    text: str = field(default="", repr=False)
    start_utc: datetime.datetime | None = None

    @property
    def start_ns(self) -> int | None:
        """``start_utc`` in nanoseconds since the Unix epoch (exact to the microsecond); None without one."""
        if self.start_utc is None:
            return None
        return ((self.start_utc - _EPOCH) // datetime.timedelta(microseconds=1)) * 1000

    @property
    def n_frames(self) -> int:
        """Frames per camera: every ``i / fps`` below ``duration_s``."""
        return int(math.ceil(self.duration_s * self.fps - 1e-9))

    def frame_times_s(self) -> np.ndarray:
        """(n_frames,) frame times in seconds from the log start."""
        return np.arange(self.n_frames, dtype=np.float64) / self.fps

    def camera(self, name: str) -> CameraScenario:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"no camera {name!r} in scenario {self.name!r}; cameras: {[c.name for c in self.cameras]}")

    def timeline(self, camera: str | CameraScenario) -> CameraTimeline:
        """Per-frame offsets of one camera (deterministic)."""
        cam = self.camera(camera) if isinstance(camera, str) else camera
        t = self.frame_times_s()
        offset = cam.perturbation_display(t) + cam.noise_display(len(t))
        return CameraTimeline(cam, t, offset, cam.nominal_display(t))

    def with_overrides(self, *, duration_s: float | None = None, image_size: tuple[int, int] | None = None,
                       seed: int | None = None) -> "Scenario":
        """The same scenario with some top-level values replaced, in its TOML text too (re-validated)."""
        text = self.text
        if duration_s is not None:
            text = _set_top_level(text, "duration_s", repr(float(duration_s)))
        if image_size is not None:
            text = _set_top_level(text, "image_size", f"[{int(image_size[0])}, {int(image_size[1])}]")
        if seed is not None:
            text = _set_top_level(text, "seed", str(int(seed)))
        return parse_scenario(text, self.source, default_name=self.name)


def _set_top_level(text: str, key: str, value: str) -> str:
    """TOML text with the top-level ``key = value`` replaced (or added before the first table)."""
    lines = text.splitlines()
    first_table = next((i for i, line in enumerate(lines) if line.lstrip().startswith("[")), len(lines))
    pattern = re.compile(rf"^\s*{re.escape(key)}\s*=")
    for i in range(first_table):
        if pattern.match(lines[i]):
            lines[i] = f"{key} = {value}  # overridden"
            break
    else:
        lines.insert(first_table, f"{key} = {value}  # overridden")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------- loading


def list_presets() -> list[str]:
    """Names of the bundled scenarios (``reco_monitor/presets/*.toml``)."""
    folder = resources.files("reco_monitor") / "presets"
    return sorted(p.name[: -len(".toml")] for p in folder.iterdir() if p.name.endswith(".toml"))


def preset_path(name: str) -> Path:
    path = Path(str(resources.files("reco_monitor") / "presets" / f"{name}.toml"))
    if not path.is_file():
        raise ScenarioError(f"unknown preset {name!r}; bundled presets: {', '.join(list_presets())}")
    return path


def load_preset(name: str) -> Scenario:
    """A bundled scenario by name (``calm``, ``jitter``, ``drift-yaw``, ...)."""
    path = preset_path(name)
    return parse_scenario(path.read_text(encoding="utf-8"), source=f"preset:{name}", default_name=name)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file; raises :class:`ScenarioError` with a one-line message."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return parse_scenario(text, source=str(path), default_name=path.stem)


def parse_scenario(text: str, source: str = "<string>", default_name: str = "scenario") -> Scenario:
    """Parse and validate scenario TOML text; ``source`` names it in error messages."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return _build(data, source, text, default_name=default_name)


# ----------------------------------------------------------------------------- validation


class _Checker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, problem: str) -> None:
        raise ScenarioError(f"{self.source}: {key}: {problem}")

    def table(self, key: str, value: Any, allowed: set[str]) -> Mapping[str, Any]:
        if not isinstance(value, Mapping):
            self.fail(key, f"must be a table, got {_type_name(value)}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            where = f"{key}.{unknown[0]}" if key else unknown[0]
            self.fail(where, f"unknown key (allowed here: {', '.join(sorted(allowed))})")
        return value

    def number(self, key: str, value: Any, *, positive: bool = False, non_negative: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            self.fail(key, f"must be a number, got {_type_name(value)}")
        x = float(value)
        if not math.isfinite(x):
            self.fail(key, f"must be finite, got {value}")
        if positive and x <= 0:
            self.fail(key, f"must be positive, got {value}")
        if non_negative and x < 0:
            self.fail(key, f"must not be negative, got {value}")
        return x

    def integer(self, key: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(key, f"must be an integer, got {_type_name(value)}")
        return int(value)

    def string(self, key: str, value: Any) -> str:
        if not isinstance(value, str):
            self.fail(key, f"must be a string, got {_type_name(value)}")
        return value

    def axis(self, key: str, value: Any) -> str:
        name = self.string(key, value)
        if name not in AXES:
            self.fail(key, f"unknown axis {name!r} (roll|pitch|yaw|tx|ty|tz)")
        return name

    def array_of_tables(self, key: str, value: Any) -> list[Mapping[str, Any]]:
        if isinstance(value, Mapping):
            self.fail(key, f"must be an array of tables: write [[{key}]], not [{key}]")
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            self.fail(key, f"must be an array of tables ([[{key}]])")
        return value


def _type_name(value: Any) -> str:
    return {bool: "a boolean", str: "a string", int: "an integer", float: "a number", list: "an array"}.get(
        type(value), "a table" if isinstance(value, Mapping) else type(value).__name__)


def _site_catalogue() -> tuple[Mapping[str, Any], set[str]]:
    from reco.data.synthetic import SITES, SLOPED_SITES, Site

    return {**SITES, **SLOPED_SITES}, set(Site.__dataclass_fields__) - {"name"}


def _parse_site(check: _Checker, key: str, value: Any) -> tuple[str, dict[str, Any]]:
    sites, fields = _site_catalogue()
    if isinstance(value, str):
        name, overrides = value, {}
    elif isinstance(value, Mapping):
        check.table(key, value, fields | {"name"})
        name = check.string(f"{key}.name", value.get("name", _DEFAULT_SITE))
        overrides = {k: v for k, v in value.items() if k != "name"}
    else:
        check.fail(key, f"must be a site name or a table, got {_type_name(value)}")
    if name not in sites:
        check.fail(key if isinstance(value, str) else f"{key}.name",
                   f"unknown site {name!r} (bundled: {', '.join(sites)})")
    if overrides:
        from reco.data.synthetic import site_with_overrides

        try:
            site_with_overrides(name, overrides)
        except (TypeError, ValueError) as exc:
            check.fail(key, str(exc))
    return name, overrides


def _parse_perturbation(check: _Checker, key: str, value: Any, duration_s: float) -> Perturbation:
    p = check.table(key, value, _PERTURBATION_KEYS)
    if "kind" not in p:
        check.fail(f"{key}.kind", "missing (jitter|ramp|step)")
    kind = check.string(f"{key}.kind", p["kind"])
    if kind not in _KINDS:
        check.fail(f"{key}.kind", f"unknown kind {kind!r} (jitter|ramp|step)")
    for required in ("axis", "start_s", "amplitude"):
        if required not in p:
            check.fail(f"{key}.{required}", "missing")
    axis = check.axis(f"{key}.axis", p["axis"])
    start = check.number(f"{key}.start_s", p["start_s"], non_negative=True)
    if start >= duration_s:
        check.fail(f"{key}.start_s", f"{start:g} s is not before the end of the scenario ({duration_s:g} s)")
    amplitude = check.number(f"{key}.amplitude", p["amplitude"])
    unit = AXIS_UNITS[axis]
    if axis in ROTATION_AXES and abs(amplitude) > 45.0:
        check.fail(f"{key}.amplitude", f"{amplitude:g} {unit} is not a calibration fault (at most 45 deg)")
    end: float | None = None
    if kind == "step":
        for bad in ("duration_s", "end_s", "frequency_hz"):
            if bad in p:
                check.fail(f"{key}.{bad}", "a step has no end or frequency (it is persistent)")
    else:
        if "duration_s" in p and "end_s" in p:
            check.fail(key, "give duration_s or end_s, not both")
        if "duration_s" in p:
            end = start + check.number(f"{key}.duration_s", p["duration_s"], positive=True)
        elif "end_s" in p:
            end = check.number(f"{key}.end_s", p["end_s"])
            if end <= start:
                check.fail(f"{key}.end_s", f"{end:g} s must be after start_s ({start:g} s)")
        else:
            check.fail(f"{key}.duration_s", f"missing (a {kind} needs duration_s or end_s)")
    frequency = 0.0
    if kind == "jitter":
        if "frequency_hz" not in p:
            check.fail(f"{key}.frequency_hz", "missing (a jitter needs its oscillation frequency)")
        frequency = check.number(f"{key}.frequency_hz", p["frequency_hz"], positive=True)
    elif "frequency_hz" in p:
        check.fail(f"{key}.frequency_hz", f"only a jitter has a frequency, not a {kind}")
    return Perturbation(kind, axis, start, end, amplitude, frequency)


def _parse_noise(check: _Checker, key: str, value: Any) -> tuple[float, ...]:
    n = check.table(key, value, _NOISE_KEYS)
    axes_value = n.get("axes", list(AXES))
    if not isinstance(axes_value, list) or not axes_value:
        check.fail(f"{key}.axes", "must be a non-empty array of axis names")
    axes = [check.axis(f"{key}.axes[{i}]", a) for i, a in enumerate(axes_value)]
    if len(set(axes)) != len(axes):
        check.fail(f"{key}.axes", "lists an axis twice")
    if "sigma" not in n:
        check.fail(f"{key}.sigma", "missing")
    sigma_value = n["sigma"]
    if isinstance(sigma_value, list):
        if len(sigma_value) != len(axes):
            check.fail(f"{key}.sigma", f"has {len(sigma_value)} values for {len(axes)} axes")
        sigmas = [check.number(f"{key}.sigma[{i}]", s, non_negative=True) for i, s in enumerate(sigma_value)]
    else:
        sigmas = [check.number(f"{key}.sigma", sigma_value, non_negative=True)] * len(axes)
    out = [0.0] * 6
    for axis, sigma in zip(axes, sigmas):
        out[AXES.index(axis)] = sigma
    return tuple(out)


def _parse_recalibrations(check: _Checker, key: str, value: Any, duration_s: float,
                          perturbations: Sequence[Perturbation]) -> tuple[float, ...]:
    times = []
    for i, item in enumerate(check.array_of_tables(key, value)):
        r = check.table(f"{key}[{i}]", item, _RECALIBRATION_KEYS)
        if "at_s" not in r:
            check.fail(f"{key}[{i}].at_s", "missing")
        at = check.number(f"{key}[{i}].at_s", r["at_s"], positive=True)
        if at >= duration_s:
            check.fail(f"{key}[{i}].at_s", f"{at:g} s is not before the end of the scenario ({duration_s:g} s)")
        for p in perturbations:
            if p.kind == "ramp" and p.end_s is not None and p.start_s < at < p.end_s:
                check.fail(f"{key}[{i}].at_s", f"{at:g} s falls inside the {p.axis} ramp "
                           f"{p.start_s:g}-{p.end_s:g} s (recalibrate after it ends)")
        times.append(at)
    if len(set(times)) != len(times):
        check.fail(key, "two recalibrations at the same time")
    return tuple(sorted(times))


def _parse_camera_body(check: _Checker, prefix: str, body: Mapping[str, Any], duration_s: float
                       ) -> tuple[tuple[Perturbation, ...], tuple[float, ...], tuple[float, ...]]:
    key = f"{prefix}perturbation"
    perturbations = tuple(
        _parse_perturbation(check, f"{key}[{i}]", p, duration_s)
        for i, p in enumerate(check.array_of_tables(key, body.get("perturbation", [])))
    )
    sigma = _parse_noise(check, f"{prefix}noise", body["noise"]) if "noise" in body else (0.0,) * 6
    recal = _parse_recalibrations(check, f"{prefix}recalibration", body.get("recalibration", []), duration_s,
                                  perturbations)
    return perturbations, sigma, recal


def _parse_lens(check: _Checker, key: str, value: Any) -> tuple[Lens | None, bool]:
    """``(lens, in_calibration)`` of a ``[lens]`` table; all-zero coefficients of a pinhole model: no lens."""
    t = check.table(key, value, _LENS_KEYS)
    if "model" not in t:
        check.fail(f"{key}.model", "missing")
    model = check.string(f"{key}.model", t["model"])
    coefficients = t.get("coefficients", [])
    if not isinstance(coefficients, list):
        check.fail(f"{key}.coefficients", f"must be an array of numbers, got {_type_name(coefficients)}")
    coeffs = tuple(check.number(f"{key}.coefficients[{i}]", c) for i, c in enumerate(coefficients))
    in_calibration = t.get("in_calibration", True)
    if not isinstance(in_calibration, bool):
        check.fail(f"{key}.in_calibration", f"must be true or false, got {_type_name(in_calibration)}")
    try:
        lens = Lens(model, coeffs)
    except LensError as exc:
        check.fail(key, str(exc))
    if not lens.is_fisheye and not any(coeffs):
        return None, in_calibration
    return lens, in_calibration


def _parse_start_utc(check: _Checker, value: Any, duration_s: float) -> datetime.datetime:
    """``start_utc``: an ISO 8601 string (or a TOML date-time) with a time zone, as an aware UTC datetime."""
    if isinstance(value, str):
        text = value.strip()
        try:
            when = datetime.datetime.fromisoformat(text[:-1] + "+00:00" if text[-1:] in ("Z", "z") else text)
        except ValueError:
            check.fail("start_utc", f"{value!r} is not an ISO 8601 date-time (e.g. \"2026-12-14T07:30:00Z\")")
    elif isinstance(value, datetime.datetime):
        when = value
    else:
        check.fail("start_utc", f"must be an ISO 8601 date-time string such as \"2026-12-14T07:30:00Z\", "
                   f"got {_type_name(value)}")
    if when.tzinfo is None or when.utcoffset() is None:
        check.fail("start_utc", f"{value!s} has no time zone: add Z (UTC) or an offset such as +01:00")
    when = when.astimezone(datetime.timezone.utc)
    if when < _EPOCH or when + datetime.timedelta(seconds=duration_s) > _LATEST_UTC:
        check.fail("start_utc", f"{when.isoformat()} puts the log outside 1970-01-01 .. 2038-01-19 UTC "
                   "(ROS 2 stamps count int32 seconds)")
    return when


def _parse_appearance_table(check: _Checker, key: str, value: Any) -> dict[str, Any]:
    """The validated keys of one ``[appearance]`` table (only those it sets)."""
    from reco.data.synthetic import APPEARANCE_RANGES

    t = check.table(key, value, _APPEARANCE_KEYS)
    out: dict[str, Any] = {}
    for name, item in t.items():
        where = f"{key}.{name}"
        if name in ("wet", "dusk"):
            if not isinstance(item, bool):
                check.fail(where, f"must be true or false, got {_type_name(item)}")
            out[name] = item
            continue
        x = check.number(where, item)
        lo, hi = APPEARANCE_RANGES[name]
        if name == "brightness" and not 0 < x <= hi:
            check.fail(where, f"{x:g} outside (0, {hi:g}] (1.0 is the default light)")
        elif not lo <= x <= hi:
            unit = {"sun_elevation_deg": "deg", "sun_azimuth_deg": "deg", "color_temperature_k": "K"}[name]
            check.fail(where, f"{x:g} {unit} outside [{lo:g}, {hi:g}]")
        out[name] = x
    return out


def _appearance(values: Mapping[str, Any]):
    """An ``Appearance`` of validated keys; None when they render today's images."""
    from reco.data.synthetic import Appearance

    appearance = Appearance(**values)
    return None if appearance.is_default else appearance


def _build(data: Mapping[str, Any], source: str, text: str, default_name: str) -> Scenario:
    check = _Checker(source)
    check.table("", data, _TOP_KEYS)
    for required in ("duration_s", "fps"):
        if required not in data:
            check.fail(required, "missing")
    duration = check.number("duration_s", data["duration_s"], positive=True)
    fps = check.number("fps", data["fps"], positive=True)
    if fps > 1000:
        check.fail("fps", f"{fps:g} is not a camera frame rate (at most 1000)")
    if duration * fps > 10_000_000:
        check.fail("duration_s", f"{duration:g} s at {fps:g} fps is more than 10 million frames")
    seed = check.integer("seed", data.get("seed", 0))
    size_value = data.get("image_size", list(_DEFAULT_IMAGE_SIZE))
    if (not isinstance(size_value, list) or len(size_value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in size_value)):
        check.fail("image_size", "must be [width, height] in pixels (two integers)")
    width, height = int(size_value[0]), int(size_value[1])
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        check.fail("image_size", f"{width}x{height} outside 16..8192 pixels")
    name = check.string("name", data.get("name", default_name))
    description = check.string("description", data.get("description", ""))

    start_utc = _parse_start_utc(check, data["start_utc"], duration) if "start_utc" in data else None
    cameras: list[CameraScenario] = []
    default_lens = _parse_lens(check, "lens", data["lens"]) if "lens" in data else (None, True)
    default_look = _parse_appearance_table(check, "appearance", data["appearance"]) if "appearance" in data else {}
    if "camera" in data:
        for bad in ("perturbation", "noise", "recalibration"):
            if bad in data:
                check.fail(bad, "not allowed at the top level next to [[camera]]: put it inside each camera")
        default_site = data.get("site", _DEFAULT_SITE)
        entries = check.array_of_tables("camera", data["camera"])
        if not entries:
            check.fail("camera", "lists no camera")
        for i, entry in enumerate(entries):
            prefix = f"camera[{i}]."
            body = check.table(f"camera[{i}]", entry, _CAMERA_KEYS)
            if "name" not in body:
                check.fail(f"camera[{i}].name", "missing")
            cam_name = _camera_name(check, f"camera[{i}].name", body["name"])
            if any(c.name == cam_name for c in cameras):
                check.fail(f"camera[{i}].name", f"camera {cam_name!r} is listed twice")
            site_name, overrides = _parse_site(check, f"camera[{i}].site", body.get("site", default_site))
            cam_seed = check.integer(f"camera[{i}].seed", body.get("seed", seed))
            perturbations, sigma, recal = _parse_camera_body(check, prefix, body, duration)
            lens = _parse_lens(check, f"camera[{i}].lens", body["lens"]) if "lens" in body else default_lens
            look = dict(default_look)
            if "appearance" in body:
                look.update(_parse_appearance_table(check, f"camera[{i}].appearance", body["appearance"]))
            cameras.append(CameraScenario(cam_name, i, site_name, overrides, cam_seed, (seed, i), perturbations,
                                          sigma, recal, *lens, _appearance(look)))
    else:
        site_name, overrides = _parse_site(check, "site", data.get("site", _DEFAULT_SITE))
        perturbations, sigma, recal = _parse_camera_body(check, "", data, duration)
        cameras.append(CameraScenario("cam0", 0, site_name, overrides, seed, (seed, 0), perturbations, sigma, recal,
                                      *default_lens, _appearance(default_look)))
    return Scenario(name, description, duration, fps, seed, (width, height), tuple(cameras), source, text,
                    start_utc)


def _camera_name(check: _Checker, key: str, value: Any) -> str:
    name = check.string(key, value)
    if not name or not all(c.isalnum() or c in "_-" for c in name):
        check.fail(key, f"{name!r} must be letters, digits, '_' or '-' (it becomes a frame id and topic)")
    return name

"""The accuracy matrix (issue 19): how well the monitor tells which axis moved, and how, on many simulated logs.

One instrument, four steps:

* :func:`generate_matrix` draws a matrix of single-camera scenarios from a seed: every axis x perturbation
  kind (step, ramp, jitter burst) x magnitude (1x and 3x the axis's tracker tolerance at the site's own
  geometry, :func:`reco_monitor.tracking.tolerances_from_geometry`) x site (the bundled sites and random ones:
  pole heights 4-12 m, depressions 6-20 deg, with and without buildings, light and heavy traffic) x fresh
  seeds, plus calm logs and combined changes (pitch then height, yaw with tx, a yaw step during a yaw burst).
  Each is written as scenario TOML and parsed by :func:`reco_monitor.scenario.parse_scenario`, so the
  project's own simulator makes the logs and every case carries its truth (axis, kind, magnitude, onset).
* :func:`run_matrix` simulates each case (short 480x272 logs, cached by the scenario text's hash with
  :mod:`reco_monitor.compare`'s cache) and replays it with each estimator through
  :func:`reco_monitor.monitor.monitor_log` (the replay's defaults, no Rerun), keeping the episodes.
* :func:`score_matrix` turns the runs into tables (:class:`MatrixScore`):

  - the **confusion matrix**, true axis x reported axis, separately for persistent and transient episodes:
    a log counts once in the row of its true axis of that kind ("none" when it has no true episode of that
    kind: calm logs, and the jitter logs in the persistent matrix) and once in each column of an axis on which
    the tracker opened an episode of that kind ("none" when it opened none). Logs with two true axes of one
    kind (the combined pitch-then-height and yaw-with-tx) are left out of that kind's matrix (a row would be
    ambiguous); they are scored in the per-cell table.
  - **per cell** (kind, axis, magnitude; or calm; or a combined case): logs, true episodes, recall (a true
    episode is found when a reported episode of the same kind and axis starts within ``margin_s`` of it,
    each used once, as :mod:`reco_monitor.scoring` matches), false episodes on other axes (reported on an
    axis with no true episode in that log, persistent and transient counted apart), unmatched persistent
    episodes (any axis: a burst read as drift, a duplicate), level error (reported persistent level - true
    final offset, over found persistent episodes) and onset error (reported start - true start: a step's time,
    a ramp's start), and how many logs meet the goals (below).
  - one row per run with its episodes and, when it misses a goal, why.

* :func:`format_matrix` prints them; :func:`write_matrix` writes ``accuracy_*.csv`` and ``accuracy.json``.

The goals a log is held to (those of ``tests/test_replay_accuracy.py``, :class:`MatrixConfig` fields): every
true persistent change is found as persistent on its axis, dated within ``onset_goal_s`` and measured within
``level_goal_deg`` / ``level_goal_m``, with no persistent episode on any other axis; every burst is found as
transient on its axis and raises no persistent episode; a calm log raises nothing. 1x-tolerance cells sit at
the tracker's threshold, so they show where detection starts; the goals are checked on them too.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import pandas as pd

from reco.geometry import AXES, ROTATION_AXES
from reco_monitor.compare import cached_log, jsonable
from reco_monitor.episodes import Episode
from reco_monitor.replay import ESTIMATORS
from reco_monitor.scenario import Scenario, parse_scenario
from reco_monitor.tracking import TrackerConfig

__all__ = ["MatrixConfig", "MatrixCase", "MatrixRun", "MatrixScore", "KINDS", "COMBINED", "generate_matrix",
           "select_cases", "read_runs_table", "changed_runs", "run_matrix", "score_matrix", "issue_goals", "format_matrix",
           "write_matrix", "tolerances_for_site", "quick_config"]

#: Perturbation kinds of the matrix cells (the scenario file's ``kind``).
KINDS: tuple[str, ...] = ("step", "ramp", "jitter")
#: The combined-change cases: pitch then height on one camera, yaw with tx at once, a yaw step during a burst.
COMBINED: tuple[str, ...] = ("pitch-then-tz", "yaw-with-tx", "step-in-burst")
_EPISODE_KINDS = ("persistent", "transient")


@dataclass(frozen=True)
class MatrixConfig:
    """What :func:`generate_matrix` draws and how :func:`score_matrix` judges it.

    Attributes:
        axes, kinds, multiples: the cells' product: axis x kind x magnitude (a multiple of the axis's tolerance).
        cells: an explicit list of ``(kind, axis, multiple)`` instead of the product (the quick subset).
        sites: the bundled sites (``reco.data.synthetic.SITES`` names, or their ``-sloped`` siblings in
            ``SLOPED_SITES``: ground that is not a plane) in the matrix.
        random_sites: how many random sites to add; each is a bundled site's layout with a random pole height
            in ``height_range_m``, depression in ``depression_range_deg``, and buildings / traffic cycling
            through (with, light), (without, heavy), (without, light), (with, heavy) so both appear.
        random_sloped_every: every this-many-th random site (the 2nd, 4th, ... with 2) stands on a ground profile
            drawn by :func:`reco.data.ground.random_ground_profile` (a grade break at 30-90 m, grades of
            +-2-8 %, cross slope, camber) instead of the plane; 0: all flat. The profiles come from their own
            random stream, so the flat sites, onsets and signs of a seed are those drawn without them.
        light_traffic, heavy_traffic: vehicles per lane (``Site.traffic_per_lane``) of light and heavy traffic.
        seeds: fresh repetitions of every cell (a new traffic / noise seed, sign, onset each).
        calm: calm logs per site and repetition; combined: the :data:`COMBINED` cases per site and repetition.
        duration_s, fps, image_size: the simulated logs (short and small: the CPU model's input size). 10 fps,
            not 5: at 5 fps the tracker's transient detector (0.6 s energy window, 1 s Hampel filter) sees a
            1-1.5 Hz burst in too few samples and misses it (measured: the quick yaw burst, seed 7, is missed
            at 5 fps and found at 10), so a 5 fps matrix would measure the log rate, not the algorithm.
        onset_fraction: the onset is drawn in this fraction range of the log (after the tracker's reference
            window, the first quarter of a short log; early enough for the hold before the end).
        ramp_s, jitter_s, jitter_hz: a ramp's length, a burst's length and its frequency range (below the
            Nyquist frequency of ``fps``).
        noise_axes, noise_sigma: per-frame vibration on every log (as the compare scenarios).
        displacement_m, range_m: the tolerance definition (the tracker's defaults).
        margin_s: a reported episode matches a true one starting within this (as ``reco-monitor score``).
        onset_goal_s, level_goal_deg, level_goal_m: the goals (module docstring).
    """

    axes: tuple[str, ...] = AXES
    kinds: tuple[str, ...] = KINDS
    multiples: tuple[float, ...] = (1.0, 3.0)
    cells: tuple[tuple[str, str, float], ...] | None = None
    sites: tuple[str, ...] = ("intersection-a", "intersection-b", "highway-c", "junction-d", "boulevard-e")
    random_sites: int = 2
    random_sloped_every: int = 2
    height_range_m: tuple[float, float] = (4.0, 12.0)
    depression_range_deg: tuple[float, float] = (6.0, 20.0)
    light_traffic: float = 3.0
    heavy_traffic: float = 20.0
    seeds: int = 1
    calm: int = 1
    combined: tuple[str, ...] = COMBINED
    duration_s: float = 20.0
    fps: float = 10.0
    image_size: tuple[int, int] = (480, 272)
    onset_fraction: tuple[float, float] = (0.33, 0.42)
    ramp_s: float = 3.0
    jitter_s: float = 2.5
    jitter_hz: tuple[float, float] = (1.0, 1.5)
    noise_axes: tuple[str, ...] = ("roll", "pitch", "yaw", "tz")
    noise_sigma: tuple[float, ...] = (0.01, 0.02, 0.02, 0.003)
    #: the estimator whose tolerances (its height floor, reco_monitor.tracking.HEIGHT_FLOOR_M) size the cells:
    #: the default one; another estimator's 1x height cells then sit below or above its own tolerance
    tolerance_estimator: str = "fused"
    displacement_m: float = TrackerConfig.displacement_m
    range_m: float = TrackerConfig.range_m
    margin_s: float = 5.0
    onset_goal_s: float = 5.0  # no later than this after the true start ...
    onset_early_goal_s: float = 1.0  # ... and no earlier than this before it
    level_goal_deg: float = 0.1  # level error at most max(this, level_goal_fraction x |true change|) ...
    level_goal_m: float = 0.05
    level_goal_fraction: float = 0.1
    false_transients_per_10min: float = 1.0  # goal: unmatched transient episodes per 10 minutes of log

    def noise_sigma_by_axis(self) -> np.ndarray:
        """(6,) the per-frame vibration's 1-sigma on each axis of ``AXES`` (display units, deg / m; 0 where
        ``noise_axes`` has none)."""
        sigma = np.zeros(len(AXES))
        for axis, value in zip(self.noise_axes, self.noise_sigma):
            sigma[AXES.index(axis)] = value
        return sigma

    def cell_list(self) -> tuple[tuple[str, str, float], ...]:
        """The ``(kind, axis, multiple)`` cells drawn per site and repetition."""
        if self.cells is not None:
            return tuple(self.cells)
        return tuple((k, a, float(m)) for k in self.kinds for a in self.axes for m in self.multiples)

    def level_goal(self, axis: str, amplitude: float = 0.0) -> float:
        floor = self.level_goal_deg if axis in ROTATION_AXES else self.level_goal_m
        return max(floor, self.level_goal_fraction * abs(float(amplitude)))


def quick_config() -> MatrixConfig:
    """The fixed small subset for the test suite (``--quick``): one site, yaw / pitch / tz steps and a yaw burst
    at 3x tolerance and a calm log (the default 20 s at 10 fps); a few minutes with the bundled model on 2 cores."""
    return MatrixConfig(cells=(("step", "yaw", 3.0), ("step", "pitch", 3.0), ("step", "tz", 3.0),
                               ("jitter", "yaw", 3.0)),
                        sites=("intersection-a",), random_sites=0, calm=1, combined=())


@dataclass(frozen=True)
class MatrixCase:
    """One simulated log of the matrix and its truth.

    Attributes:
        name: unique, readable (``s7-intersection-a-step-yaw-3x-r0``).
        scenario: the parsed scenario (its ``text`` is the TOML the simulator gets).
        site: the site label (a bundled name, or ``random-<i>``); site_info: its height, depression, buildings,
            traffic.
        cell: the cell label: ``"<kind> <axis> <multiple>x"``, ``"calm"`` or ``"combined <case>"``.
        kind, axis, multiple: the cell's (None for calm and combined).
        truth: the true episodes (:class:`reco_monitor.episodes.Episode`: kind, axis, onset, amplitude).
        tolerances: the site's tracker tolerances per axis (display units) the magnitudes come from.
    """

    name: str
    scenario: Scenario
    site: str
    site_info: dict
    cell: str
    kind: str | None
    axis: str | None
    multiple: float | None
    truth: tuple[Episode, ...]
    tolerances: dict


@dataclass
class MatrixRun:
    """One case replayed with one estimator: the episodes the tracker opened (``MonitorResult.episodes_frame``),
    the replay's wall time and the tolerances the monitor itself used (to check them against the case's)."""

    case: MatrixCase
    estimator: str
    episodes: pd.DataFrame
    seconds: float = float("nan")
    tolerances: dict = field(default_factory=dict)


@dataclass
class MatrixScore:
    """:func:`score_matrix`'s tables (module docstring): ``confusion`` (estimator, kind, true_axis, logs, one
    column per reported axis and "none"), ``cells`` (per estimator and cell) and ``runs`` (per run)."""

    confusion: pd.DataFrame
    cells: pd.DataFrame
    runs: pd.DataFrame
    config: MatrixConfig = field(default_factory=MatrixConfig)
    info: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------- generating


def tolerances_for_site(site, config: MatrixConfig) -> dict[str, float]:
    """The tracker's per-axis tolerances (display units) at ``site``'s geometry and the matrix's image size, with
    the height floor of ``config.tolerance_estimator``."""
    from reco.data.synthetic import intrinsics_for
    from reco.geometry import nominal_extrinsic
    from reco_monitor.tracking import height_floor_m, tolerances_from_geometry

    K = intrinsics_for(site, config.image_size)
    T = nominal_extrinsic(site.height_m, math.radians(site.depression_deg), math.radians(site.yaw_deg),
                          math.radians(site.roll_deg)).numpy()
    return tolerances_from_geometry(K, T, config.image_size, config.displacement_m, config.range_m,
                                    min_height_m=height_floor_m(config.tolerance_estimator))


def _sites(config: MatrixConfig, rng: np.random.Generator, seed: int) -> list[tuple[str, str, dict]]:
    """(label, bundled base name, overrides) per site of the matrix."""
    from reco.data.synthetic import SITES, bundled_site

    out = []
    for name in config.sites:
        bundled_site(name)  # a flat or -sloped bundled site, or ValueError naming them
        out.append((name, name, {}))
    combos = [(True, config.light_traffic), (False, config.heavy_traffic), (False, config.light_traffic),
              (True, config.heavy_traffic)]
    bases = sorted(SITES)
    for i in range(config.random_sites):
        buildings, traffic = combos[i % len(combos)]
        overrides = {
            "height_m": round(float(rng.uniform(*config.height_range_m)), 2),
            "depression_deg": round(float(rng.uniform(*config.depression_range_deg)), 2),
            "buildings": buildings,
            "traffic_per_lane": traffic,
        }
        base = str(bases[int(rng.integers(len(bases)))])
        if config.random_sloped_every and (i + 1) % config.random_sloped_every == 0:
            overrides["ground"] = _drawn_ground(base, overrides, seed, i)
        out.append((f"random-{i}", base, overrides))
    return out


def _drawn_ground(base: str, overrides: dict, seed: int, index: int) -> dict:
    """A random ground profile (as a scenario's ``ground`` table) for random site ``index`` of matrix ``seed``."""
    from reco.data.ground import random_ground_profile
    from reco.data.synthetic import site_with_overrides

    site = site_with_overrides(base, overrides)
    profile = random_ground_profile(np.random.default_rng([int(seed), 21, int(index)]), site.height_m,
                                    site.road_offset_m, site.road_half_width_m)
    return {k: [round(float(x), 3) for x in v] if isinstance(v, tuple) else round(float(v), 3)
            for k, v in dataclasses.asdict(profile).items()}


def _toml_value(v) -> str:
    if isinstance(v, dict):  # an inline table (a ground profile)
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    return repr(float(v)) if isinstance(v, float) else str(v)


def _perturbation(kind: str, axis: str, start_s: float, amplitude: float, config: MatrixConfig,
                  rng: np.random.Generator) -> str:
    lines = ["", "[[perturbation]]", f'kind = "{kind}"', f'axis = "{axis}"', f"start_s = {start_s:.2f}"]
    if kind == "ramp":
        lines.append(f"end_s = {start_s + config.ramp_s:.2f}")
    elif kind == "jitter":
        lines.append(f"duration_s = {config.jitter_s:.2f}")
        lines.append(f"frequency_hz = {float(rng.uniform(*config.jitter_hz)):.2f}")
    lines.append(f"amplitude = {amplitude:.4f}")
    return "\n".join(lines) + "\n"


def _amplitude(axis: str, multiple: float, tolerances: dict, rng: np.random.Generator) -> float:
    sign = 1.0 if rng.random() < 0.5 else -1.0
    return sign * multiple * float(tolerances[axis])


def generate_matrix(config: MatrixConfig | None = None, seed: int = 0) -> list[MatrixCase]:
    """The matrix of cases for ``seed`` (deterministic per seed; another seed draws new sites, signs, onsets,
    burst frequencies and traffic / noise seeds). See the module docstring for what it covers."""
    from reco.data.synthetic import site_with_overrides

    config = config or MatrixConfig()
    bad = [k for k, a, _ in config.cell_list() if k not in KINDS] + \
          [a for _, a, _ in config.cell_list() if a not in AXES] + [c for c in config.combined if c not in COMBINED]
    if bad:
        raise ValueError(f"unknown kind, axis or combined case {bad}; kinds {KINDS}, axes {AXES}, combined {COMBINED}")
    rng = np.random.default_rng([int(seed), 19])
    cases: list[MatrixCase] = []
    noise = ("\n[noise]\naxes = [" + ", ".join(f'"{a}"' for a in config.noise_axes) + "]\nsigma = ["
             + ", ".join(f"{s:g}" for s in config.noise_sigma) + "]\n")
    width, height = config.image_size
    for label, base, overrides in _sites(config, rng, seed):
        site = site_with_overrides(base, overrides)
        tol = tolerances_for_site(site, config)
        info = {"base": base, "height_m": site.height_m, "depression_deg": site.depression_deg,
                "buildings": site.buildings, "traffic_per_lane": site.traffic_per_lane,
                "grade_break_m": site.grade_break_m}
        site_toml = ("{ " + ", ".join([f'name = "{base}"'] + [f"{k} = {_toml_value(v)}" for k, v in overrides.items()])
                     + " }") if overrides else f'"{base}"'
        for rep in range(config.seeds):
            jobs: list[tuple[str, str | None, str | None, float | None]] = \
                [(f"{k} {a} {m:g}x", k, a, m) for k, a, m in config.cell_list()]
            jobs += [("calm", None, None, None)] * config.calm
            jobs += [(f"combined {c}", "combined", c, None) for c in config.combined]
            calm_i = 0
            for cell, kind, axis, multiple in jobs:
                d = config.duration_s
                onset = round(float(rng.uniform(*config.onset_fraction)) * d, 2)
                body = ""
                if kind in KINDS:
                    body = _perturbation(kind, axis, onset, _amplitude(axis, multiple, tol, rng), config, rng)
                elif kind == "combined" and axis == "pitch-then-tz":
                    later = round(onset + 0.2 * d, 2)
                    body = (_perturbation("step", "pitch", onset, _amplitude("pitch", 3.0, tol, rng), config, rng)
                            + _perturbation("step", "tz", later, _amplitude("tz", 3.0, tol, rng), config, rng))
                elif kind == "combined" and axis == "yaw-with-tx":
                    body = (_perturbation("step", "yaw", onset, _amplitude("yaw", 3.0, tol, rng), config, rng)
                            + _perturbation("step", "tx", onset, _amplitude("tx", 3.0, tol, rng), config, rng))
                elif kind == "combined":  # step-in-burst: a yaw step half-way through a yaw burst
                    body = (_perturbation("jitter", "yaw", onset, _amplitude("yaw", 3.0, tol, rng), config, rng)
                            + _perturbation("step", "yaw", round(onset + config.jitter_s / 2, 2),
                                            _amplitude("yaw", 3.0, tol, rng), config, rng))
                slug = cell.replace(" ", "-")
                if kind is None:
                    slug += f"{calm_i}" if config.calm > 1 else ""
                    calm_i += 1
                name = f"s{seed}-{label}-{slug}-r{rep}"
                text = (f'name = "{name}"\ndescription = "accuracy matrix seed {seed}: {cell} at {label}"\n'
                        f"seed = {int(rng.integers(1, 2**31 - 1))}\nsite = {site_toml}\n"
                        f"image_size = [{width}, {height}]\nfps = {config.fps:g}\nduration_s = {d:g}\n"
                        + body + noise)
                scenario = parse_scenario(text, source=f"accuracy:{name}", default_name=name)
                truth = tuple(scenario.cameras[0].episodes())
                is_cell = kind in KINDS
                cases.append(MatrixCase(name, scenario, label, info, cell, kind if is_cell else None,
                                        axis if is_cell else None, multiple, truth, dict(tol)))
    return cases


# ----------------------------------------------------------------------------- running


def select_cases(cases: Sequence[MatrixCase], patterns: Sequence[str]) -> list[MatrixCase]:
    """The cases whose name matches any of ``patterns`` (regular expressions, searched anywhere in the name:
    ``random-1``, ``step-t[yz]-3x``), in their order; every case when ``patterns`` is empty.

    Raises:
        ValueError: a pattern is not a regular expression, or no case matches one (a typo would otherwise
            replay nothing, or everything).
    """
    import re

    if not patterns:
        return list(cases)
    compiled = []
    for pattern in patterns:
        try:
            compiled.append(re.compile(pattern))
        except re.error as exc:
            raise ValueError(f"{pattern!r} is not a regular expression: {exc}") from None
    unmatched = [p.pattern for p in compiled if not any(p.search(c.name) for c in cases)]
    if unmatched:
        raise ValueError(f"no case of this matrix matches {', '.join(repr(p) for p in unmatched)} (names look "
                         f"like {cases[0].name if cases else '(none)'})")
    return [c for c in cases if any(p.search(c.name) for p in compiled)]


_RUN_KEYS = ("estimator", "case", "goal", "why")  # what changed_runs compares an earlier runs table by


def _check_runs_table(table: pd.DataFrame) -> None:
    missing = set(_RUN_KEYS) - set(table.columns)
    if missing:
        raise ValueError(f"the earlier runs table lacks the column(s) {', '.join(sorted(missing))}")


def read_runs_table(path: Path) -> pd.DataFrame:
    """An earlier ``accuracy_runs.csv``, checked to carry what :func:`changed_runs` compares (before any log is
    replayed against it). Raises ValueError naming the file when it is not such a table."""
    try:
        table = pd.read_csv(path)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a runs table ({exc})") from None
    try:
        _check_runs_table(table)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return table


def changed_runs(runs: pd.DataFrame, previous: pd.DataFrame) -> pd.DataFrame:
    """The runs (``MatrixScore.runs`` rows) whose goal verdict differs from the same run in ``previous`` (an
    earlier ``accuracy_runs.csv`` of the same seed: same case names), with columns estimator, case, before
    ("ok" or the earlier ``why``), after, change ("fixed" | "broken"). Runs absent from ``previous`` are left
    out."""
    columns = ["estimator", "case", "before", "after", "change"]
    _check_runs_table(previous)
    old = {(r.estimator, r.case): r for r in previous.itertuples(index=False)}
    rows = []
    for r in runs.itertuples(index=False):
        o = old.get((r.estimator, r.case))
        if o is None or bool(o.goal) == bool(r.goal):
            continue
        rows.append({"estimator": r.estimator, "case": r.case, "before": "ok" if o.goal else str(o.why),
                     "after": "ok" if r.goal else str(r.why), "change": "fixed" if r.goal else "broken"})
    return pd.DataFrame(rows, columns=columns)


def _replay_case(model, case: MatrixCase, log_path: Path, estimators: Sequence[str], threads: int | None,
                 batch_size: int, tracker: TrackerConfig | None, homography) -> list[MatrixRun]:
    """One case's simulated log replayed with each estimator (the replay defaults, no Rerun)."""
    from reco_monitor.logs import open_log
    from reco_monitor.monitor import MonitorOptions, monitor_log
    from reco_monitor.replay import ReplayOptions

    runs = []
    for est in estimators:
        replay = ReplayOptions(batch_size=batch_size, threads=threads, estimator=est)
        if homography is not None:
            replay = dataclasses.replace(replay, homography=homography)
        options = MonitorOptions(replay, tracker or TrackerConfig(), maps_every=0)
        t0 = time.perf_counter()
        result = monitor_log(open_log(log_path), model, options)
        segment = result.current(result.cameras[0]) if result.cameras else None
        runs.append(MatrixRun(case, est, result.episodes_frame(), time.perf_counter() - t0,
                              dict(segment.tolerances) if segment is not None else {}))
    return runs


_WORKER_MODEL = None  # a pool worker's model, loaded once by _worker_init


def _worker_init(checkpoint: Path | None, threads: int) -> None:
    global _WORKER_MODEL
    from reco_monitor.replay import load_replay_model

    _WORKER_MODEL = load_replay_model(checkpoint, threads=threads)


def _worker_simulate(case: MatrixCase, logs_dir: Path) -> Path:
    return cached_log(case.scenario, case.name, logs_dir, None)


def _worker_replay(case: MatrixCase, log_path: Path, estimators: Sequence[str], threads: int, batch_size: int,
                   tracker: TrackerConfig | None, homography) -> list[MatrixRun]:
    assert _WORKER_MODEL is not None, "the pool initializer did not run"
    return _replay_case(_WORKER_MODEL, case, log_path, estimators, threads, batch_size, tracker, homography)


def run_matrix(
    cases: Sequence[MatrixCase],
    checkpoint: Path | None = None,
    estimators: Sequence[str] = ("fused",),
    work_dir: Path | None = None,
    on_progress: Callable[[str, int, int], None] | None = None,
    threads: int | None = None,
    batch_size: int = 8,
    tracker: TrackerConfig | None = None,
    homography=None,
    workers: int = 1,
) -> list[MatrixRun]:
    """Simulate every case (cached in ``work_dir/logs`` by the scenario text's hash; None: a temporary folder)
    and replay it with each estimator (:func:`reco_monitor.monitor.monitor_log`, the replay defaults, no
    Rerun; ``tracker`` and ``homography``, a :class:`~reco_monitor.estimators.HomographyConfig`, replace the
    defaults); ``on_progress(stage, done, total)`` after each simulation ("simulate") and each case's replays
    ("replay"), counting cases (simulate) and runs (replay).

    ``workers`` > 1 spreads the cases over that many processes ("spawn"), each with its own model and
    ``threads`` torch threads (default 1 there): most of a replay's work outside the network (simulation,
    decoding, the homography) runs on one core, so processes use the cores better than torch threads do. The
    runs come back in the cases' order; they equal a single process's up to the network's floating-point
    reductions under another thread count (levels differ by about 1e-6)."""
    import tempfile

    from reco_monitor.replay import load_replay_model

    estimators = list(dict.fromkeys(estimators))
    bad = [e for e in estimators if e not in ESTIMATORS]
    if bad or not estimators:
        raise ValueError(f"estimators must be some of {', '.join(ESTIMATORS)}, got {list(estimators)}")
    if int(workers) < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise ValueError("two matrix cases share a name")
    temp = None
    if work_dir is None:
        temp = tempfile.TemporaryDirectory(prefix="reco-accuracy-")
        work_dir = Path(temp.name)
    logs_dir = Path(work_dir) / "logs"
    try:
        if workers == 1 or len(cases) <= 1:
            # the model first: a bad checkpoint is refused before minutes of simulation
            model = load_replay_model(Path(checkpoint) if checkpoint else None, threads=threads)
            logs = []
            for i, case in enumerate(cases):
                logs.append(cached_log(case.scenario, case.name, logs_dir, None))
                if on_progress is not None:
                    on_progress("simulate", i + 1, len(cases))
            runs: list[MatrixRun] = []
            total = len(cases) * len(estimators)
            for case, log_path in zip(cases, logs):
                runs += _replay_case(model, case, log_path, estimators, threads, batch_size, tracker, homography)
                if on_progress is not None:
                    on_progress("replay", len(runs), total)
            return runs
        return _run_parallel(cases, checkpoint, estimators, logs_dir, on_progress, threads or 1, batch_size,
                             tracker, homography, min(int(workers), len(cases)))
    finally:
        if temp is not None:
            temp.cleanup()


def _run_parallel(cases, checkpoint, estimators, logs_dir, on_progress, threads, batch_size, tracker, homography,
                  workers) -> list[MatrixRun]:
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from reco_monitor.replay import load_replay_model

    total = len(cases) * len(estimators)
    checkpoint = Path(checkpoint) if checkpoint else None
    load_replay_model(checkpoint, threads=threads)  # a bad checkpoint fails here with its own error, not in a pool
    context = multiprocessing.get_context("spawn")  # fork is unsafe with torch's threads
    with ProcessPoolExecutor(workers, mp_context=context) as pool:
        futures = {pool.submit(_worker_simulate, case, logs_dir): i for i, case in enumerate(cases)}
        logs: dict[int, Path] = {}
        for future in as_completed(futures):
            logs[futures[future]] = future.result()
            if on_progress is not None:
                on_progress("simulate", len(logs), len(cases))
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_worker_init,
                             initargs=(checkpoint, threads)) as pool:
        futures = {pool.submit(_worker_replay, case, logs[i], estimators, threads, batch_size, tracker, homography): i
                   for i, case in enumerate(cases)}
        per_case: dict[int, list[MatrixRun]] = {}
        done = 0
        for future in as_completed(futures):
            per_case[futures[future]] = future.result()
            done += len(estimators)
            if on_progress is not None:
                on_progress("replay", done, total)
    return [run for i in range(len(cases)) for run in per_case[i]]


# ----------------------------------------------------------------------------- scoring


def _match(reported: pd.DataFrame, truth: list[Episode], margin_s: float) -> list[tuple[int, int]]:
    """Greedy one-to-one (reported index, truth index) pairs: same kind and axis, onsets within ``margin_s``,
    closest first (the rule of :mod:`reco_monitor.scoring`)."""
    pairs = []
    for i, r in reported.iterrows():
        for j, t in enumerate(truth):
            if r["kind"] == t.kind and r["axis"] == t.axis:
                gap = abs(float(r["start_s"]) - t.start_s)
                if gap <= margin_s:
                    pairs.append((gap, i, j))
    pairs.sort(key=lambda p: p[0])
    used_r, used_t, out = set(), set(), []
    for _, i, j in pairs:
        if i not in used_r and j not in used_t:
            used_r.add(i)
            used_t.add(j)
            out.append((i, j))
    return out


def _score_run(run: MatrixRun, config: MatrixConfig) -> dict:
    episodes = run.episodes if run.episodes is not None else pd.DataFrame()
    if not len(episodes):
        episodes = pd.DataFrame(columns=["kind", "axis", "start_s", "level"])
    episodes = episodes.reset_index(drop=True)
    truth = list(run.case.truth)
    matches = _match(episodes, truth, config.margin_s)
    true_axes = {t.axis for t in truth}
    level_err, onset_err, reasons = [], [], []
    level_ok = onset_ok = 0
    found = [False] * len(truth)
    for i, j in matches:
        t = truth[j]
        found[j] = True
        onset = float(episodes.loc[i, "start_s"]) - t.start_s
        onset_err.append(onset)
        if t.kind == "persistent":
            err = float(episodes.loc[i, "level"]) - t.amplitude
            level_err.append(err)
            if abs(err) > config.level_goal(t.axis, t.amplitude) + 1e-12:
                reasons.append(f"{t.axis} level off by {err:+.3f} {t.unit}")
            else:
                level_ok += 1
            if onset > config.onset_goal_s + 1e-12 or onset < -config.onset_early_goal_s - 1e-12:
                reasons.append(f"{t.axis} onset off by {onset:+.1f} s")
            else:
                onset_ok += 1
    for t, hit in zip(truth, found):
        if not hit:
            reasons.append(f"{t.kind} {t.axis} missed")
    matched = {i for i, _ in matches}
    persistent = episodes[episodes["kind"] == "persistent"]
    transient = episodes[episodes["kind"] == "transient"]
    unmatched_p = [i for i in persistent.index if i not in matched]
    other_p = [i for i in persistent.index if persistent.loc[i, "axis"] not in true_axes]
    other_t = [i for i in transient.index if transient.loc[i, "axis"] not in true_axes]
    unmatched_t = [i for i in transient.index if i not in matched]
    for i in unmatched_p:
        reasons.append(f"false persistent {episodes.loc[i, 'axis']}")
    if not truth and len(transient):
        reasons.append("transient on a calm log: " + ",".join(sorted(set(transient["axis"]))))
    reported = {k: sorted(set(episodes.loc[episodes["kind"] == k, "axis"])) for k in _EPISODE_KINDS}
    return {
        "estimator": run.estimator, "case": run.case.name, "cell": run.case.cell, "site": run.case.site,
        "true": [(t.kind, t.axis, t.source, t.start_s, t.amplitude) for t in truth],
        "true_persistent": sorted({t.axis for t in truth if t.kind == "persistent"}),
        "true_transient": sorted({t.axis for t in truth if t.kind == "transient"}),
        "reported_persistent": reported["persistent"], "reported_transient": reported["transient"],
        "true_episodes": len(truth), "found": int(sum(found)),
        "false_persistent_other_axes": len(other_p), "false_transient_other_axes": len(other_t),
        "unmatched_persistent": len(unmatched_p), "unmatched_transient": len(unmatched_t),
        "duration_s": float(run.case.scenario.duration_s),
        "level_errors": level_err, "onset_errors": onset_err, "level_ok": level_ok, "onset_ok": onset_ok,
        "false_persistent_axes": len(set(reported["persistent"]) - {t.axis for t in truth if t.kind == "persistent"}),
        "goal": not reasons, "why": "; ".join(reasons), "seconds": run.seconds,
        "tolerances_agree": (all(abs(run.tolerances[a] - run.case.tolerances[a]) <= 1e-6 for a in AXES)
                             if run.tolerances else None),
        "episodes": episodes[[c for c in ("kind", "axis", "region", "start_s", "end_s", "level", "peak")
                              if c in episodes.columns]].to_dict(orient="records"),
    }


def _confusion(rows: list[dict], estimators: list[str]) -> pd.DataFrame:
    labels = list(AXES) + ["none"]
    records = []
    for est in estimators:
        mine = [r for r in rows if r["estimator"] == est]
        for kind in _EPISODE_KINDS:
            counts = {a: {b: 0 for b in labels} for a in labels}
            logs = dict.fromkeys(labels, 0)
            for r in mine:
                true = r[f"true_{kind}"]
                if len(true) > 1:
                    continue
                row = true[0] if true else "none"
                logs[row] += 1
                reported = r[f"reported_{kind}"] or ["none"]
                for axis in reported:
                    counts[row][axis] += 1
            for a in labels:
                records.append({"estimator": est, "kind": kind, "true_axis": a, "logs": logs[a], **counts[a]})
    return pd.DataFrame.from_records(records, columns=["estimator", "kind", "true_axis", "logs"] + labels)


def _mean(values) -> float:
    return float(np.mean(values)) if len(values) else float("nan")


def _max_abs(values) -> float:
    return float(np.max(np.abs(values))) if len(values) else float("nan")


def _cells(rows: list[dict], estimators: list[str]) -> pd.DataFrame:
    records = []
    for est in estimators:
        mine = [r for r in rows if r["estimator"] == est]
        for cell in dict.fromkeys(r["cell"] for r in mine):
            rs = [r for r in mine if r["cell"] == cell]
            true = sum(r["true_episodes"] for r in rs)
            level = [e for r in rs for e in r["level_errors"]]
            onset = [e for r in rs for e in r["onset_errors"]]
            records.append({
                "estimator": est, "cell": cell, "logs": len(rs), "true_episodes": true,
                "found": sum(r["found"] for r in rs),
                "recall": sum(r["found"] for r in rs) / true if true else float("nan"),
                "false_persistent_other_axes": sum(r["false_persistent_other_axes"] for r in rs),
                "false_transient_other_axes": sum(r["false_transient_other_axes"] for r in rs),
                "unmatched_persistent": sum(r["unmatched_persistent"] for r in rs),
                "unmatched_transient": sum(r["unmatched_transient"] for r in rs),
                "level_err_mean": _mean(level), "level_err_max_abs": _max_abs(level),
                "onset_err_mean_s": _mean(onset), "onset_err_max_abs_s": _max_abs(onset),
                "goal_logs": sum(r["goal"] for r in rs), "goal_met": all(r["goal"] for r in rs),
            })
    return pd.DataFrame.from_records(records)


def score_matrix(runs: Sequence[MatrixRun], config: MatrixConfig | None = None) -> MatrixScore:
    """The confusion matrices, the per-cell table and the per-run table of ``runs`` (module docstring)."""
    config = config or MatrixConfig()
    rows = [_score_run(r, config) for r in runs]
    estimators = list(dict.fromkeys(r.estimator for r in runs))
    table = pd.DataFrame.from_records([{k: v for k, v in r.items() if k != "episodes"} for r in rows])
    table.attrs["episodes"] = {f"{r['case']}/{r['estimator']}": r["episodes"] for r in rows}
    return MatrixScore(_confusion(rows, estimators), _cells(rows, estimators), table, config)


def issue_goals(score: MatrixScore) -> pd.DataFrame:
    """The done-when checks of issue 19 per estimator, from the runs: (estimator, goal, value, bound, met).

    * ``recall persistent 3x <axis>``: steps and ramps at 3x tolerance found on their axis (bound 1.0);
    * ``recall persistent 1x <axis>`` for rotations and tz (bound 0.9);
    * ``persistent on an axis that did not move``: logs x axes with a persistent episode and no true persistent
      change there, whole matrix (bound 0);
    * ``false transients per 10 min``: transient episodes matched to no true burst, per 10 minutes of log (bound
      ``false_transients_per_10min``);
    * ``level within goal`` / ``onset within goal``: share of the found persistent changes (bound 1.0);
    * ``recall burst 3x <axis>``: bursts at 3x tolerance found as transient on their axis (bound 0.9);
    * ``calm logs with an episode`` (bound 0).
    """
    cfg = score.config
    runs = score.runs
    records = []
    if not len(runs):
        return pd.DataFrame(columns=["estimator", "goal", "value", "bound", "met"])
    for est, rs in runs.groupby("estimator", sort=False):
        def add(goal, value, bound, at_least):
            met = (value >= bound - 1e-12) if at_least else (value <= bound + 1e-12)
            records.append({"estimator": est, "goal": goal, "value": float(value), "bound": float(bound),
                            "met": bool(met) if math.isfinite(float(value)) else None})

        for multiple, axes, bound in ((3.0, AXES, 1.0), (1.0, ("roll", "pitch", "yaw", "tz"), 0.9)):
            for axis in axes:
                cells = [f"{k} {axis} {multiple:g}x" for k in ("step", "ramp")]
                part = rs[rs["cell"].isin(cells)]
                if len(part):
                    add(f"recall persistent {multiple:g}x {axis}", part["found"].sum() / part["true_episodes"].sum(),
                        bound, True)
        add("persistent on an axis that did not move", rs["false_persistent_axes"].sum(), 0, False)
        minutes = rs["duration_s"].sum() / 60.0
        add("false transients per 10 min", 10.0 * rs["unmatched_transient"].sum() / minutes if minutes else math.nan,
            cfg.false_transients_per_10min, False)
        found_p = sum(len(x) for x in rs["level_errors"])
        if found_p:
            add("level within goal (share of found drifts)", rs["level_ok"].sum() / found_p, 1.0, True)
            add("onset within goal (share of found drifts)", rs["onset_ok"].sum() / found_p, 1.0, True)
        for axis in AXES:
            part = rs[rs["cell"] == f"jitter {axis} 3x"]
            if len(part):
                add(f"recall burst 3x {axis}", part["found"].sum() / part["true_episodes"].sum(), 0.9, True)
        calm = rs[rs["cell"] == "calm"]
        if len(calm):
            add("calm logs with an episode", int(sum(bool(a or b) for a, b in zip(calm["reported_persistent"],
                                                                                  calm["reported_transient"]))),
                0, False)
    return pd.DataFrame.from_records(records, columns=["estimator", "goal", "value", "bound", "met"])


# ----------------------------------------------------------------------------- reporting


def _f(x, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, (bool, np.bool_)):
        return "yes" if x else "NO"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{x:+.{digits}f}" if digits >= 0 else f"{x:g}"


def _abs(x, digits: int) -> str:
    return "-" if x is None or not math.isfinite(float(x)) else f"{float(x):.{digits}f}"


def format_matrix(score: MatrixScore) -> str:
    """The printable report: per estimator the two confusion matrices, then the per-cell table, then the runs
    that miss a goal."""
    labels = list(AXES) + ["none"]
    lines = []
    for est in dict.fromkeys(score.confusion["estimator"]):
        for kind in _EPISODE_KINDS:
            part = score.confusion[(score.confusion["estimator"] == est) & (score.confusion["kind"] == kind)]
            part = part[part["logs"] > 0]
            lines.append(f"{est}: {kind} episodes, true axis (rows, logs) x reported axis (logs with an episode "
                         f"there; none: no {kind} episode)")
            lines.append(f"{'true':<7}{'logs':>5}" + "".join(f"{b:>7}" for b in labels))
            for _, r in part.iterrows():
                lines.append(f"{r['true_axis']:<7}{r['logs']:>5}" + "".join(f"{int(r[b]):>7}" for b in labels))
            lines.append("")
    lines.append("Per cell (recall: true episodes found on their axis and kind within "
                 f"{score.config.margin_s:g} s; FP other: episodes on axes with no truth; level and onset errors "
                 "are reported - true, deg or m / s: mean and largest |error|; goal: logs meeting the goals)")
    lines.append(f"{'estimator':<11}{'cell':<28}{'logs':>5}{'recall':>7}{'FP p':>5}{'FP t':>5}{'unm p':>6}"
                 f"{'level mean':>11}{'level max':>10}{'onset mean':>11}{'onset max':>10}{'goal':>6}")
    for _, r in score.cells.iterrows():
        lines.append(f"{r['estimator']:<11}{r['cell']:<28}{r['logs']:>5}{_abs(r['recall'], 2):>7}"
                     f"{r['false_persistent_other_axes']:>5}{r['false_transient_other_axes']:>5}"
                     f"{r['unmatched_persistent']:>6}{_f(r['level_err_mean'], 3):>11}"
                     f"{_abs(r['level_err_max_abs'], 3):>10}{_f(r['onset_err_mean_s'], 1):>11}"
                     f"{_abs(r['onset_err_max_abs_s'], 1):>10}{r['goal_logs']:>3}/{r['logs']:<2}")
    goals = issue_goals(score)
    if len(goals):
        lines.append("")
        lines.append("Issue 19's goals (value, bound, met)")
        for _, g in goals.iterrows():
            met = "-" if g["met"] is None else ("yes" if g["met"] else "NO")
            lines.append(f"{g['estimator']:<11}{g['goal']:<46}{g['value']:>8.2f}{g['bound']:>7.2f}  {met}")
    missed = score.runs[~score.runs["goal"]] if len(score.runs) else score.runs
    lines.append("")
    if len(missed):
        lines.append(f"{len(missed)} of {len(score.runs)} runs miss a goal:")
        for _, r in missed.iterrows():
            lines.append(f"  {r['estimator']:<11}{r['case']}: {r['why']}")
    else:
        lines.append(f"all {len(score.runs)} runs meet the goals")
    return "\n".join(lines)


def write_matrix(score: MatrixScore, out_dir: Path, cases: Sequence[MatrixCase] = (),
                 stem: str = "accuracy") -> list[Path]:
    """``accuracy_confusion.csv``, ``accuracy_cells.csv``, ``accuracy_runs.csv``, ``accuracy_goals.csv`` and
    ``accuracy.json`` (all the tables, every run's episodes, the config and the cases' scenario TOML) in
    ``out_dir``; ``stem`` replaces "accuracy" in the names (a subset's tables beside the whole matrix's)."""
    if not stem or not all(ch.isalnum() or ch in "-_" for ch in stem):
        raise ValueError(f"stem must be letters, digits, - and _, got {stem!r}")
    from reco_monitor.outputs import atomic_write

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, table in (("confusion", score.confusion), ("cells", score.cells), ("runs", score.runs),
                        ("goals", issue_goals(score))):
        path = out_dir / f"{stem}_{name}.csv"
        atomic_write(path, lambda p, t=table: t.to_csv(p, index=False))
        paths.append(path)
    doc = {"config": asdict(score.config), "info": score.info,
           "confusion": score.confusion.to_dict(orient="records"), "cells": score.cells.to_dict(orient="records"),
           "goals": issue_goals(score).to_dict(orient="records"),
           "runs": score.runs.to_dict(orient="records"), "episodes": score.runs.attrs.get("episodes", {}),
           "cases": {c.name: {"site": c.site, "site_info": c.site_info, "cell": c.cell,
                              "tolerances": c.tolerances, "toml": c.scenario.text} for c in cases}}
    text = json.dumps(jsonable(doc), indent=2)
    path = out_dir / f"{stem}.json"
    atomic_write(path, lambda p: p.write_text(text))
    paths.append(path)
    return paths

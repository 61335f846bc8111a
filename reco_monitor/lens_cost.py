"""What a lens costs the monitor: one drift seen by a pinhole camera, through a lens the tool undoes, and
through the same lens with ``D`` left out of the calibration (what the tool did before it read ``D``).

Each case simulates a short log (:data:`DRIFTS`, 480x272, the bundled presets' noise) with the project's
simulator and replays it with the bundled model and the default estimator (fused). The figures of the
README's lens table come from::

    python -m reco_monitor.lens_cost          # about 10 replays of 30 s: several minutes on two cores

The library part (:func:`lens_case_scenario`, :func:`measure_case`) is what the slow tests use.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from reco.lenses import Lens

__all__ = ["DRIFTS", "LENSES", "CASES", "CaseResult", "lens_case_scenario", "measure_case", "measure_all"]

#: The drifts measured: name -> (axis, step amplitude in deg / m, site, seed). A step at 40 % of the log.
#: The height step is at intersection-b, the site of the height-step accuracy test (test_replay_accuracy.py):
#: at highway-c (the drift-z preset's site) the fused estimator splits a height step seen through a lens
#: between tz and pitch (see the README's lens section).
DRIFTS = {"yaw step": ("yaw", 1.0, "intersection-b", 31), "height step": ("tz", -0.3, "intersection-b", 32)}
#: The lenses: a strong barrel plumb_bob (about 20 px at the corners of 480x272) and an equidistant fisheye.
LENSES = {"plumb_bob": Lens("plumb_bob", (-0.25, 0.08, 0.0, 0.0, 0.0)),
          "fisheye": Lens("kannala_brandt", (-0.05, 0.01, 0.0, 0.0))}
#: How the calibration carries the lens: "pinhole" (no lens), "handled" (D written and undone), "ignored"
#: (the image is distorted, the calibration says D = 0).
CASES = ("pinhole", "handled", "ignored")
DURATION_S = 30.0
FPS = 8
STEP_AT_S = 12.0

_HEADER = """
duration_s = {duration}
fps = {fps}
seed = {seed}
site = "{site}"
image_size = [480, 272]
[noise]
axes = ["pitch", "yaw", "tz"]
sigma = [0.02, 0.02, 0.003]
[[perturbation]]
kind = "step"
axis = "{axis}"
start_s = {start}
amplitude = {amplitude}
"""


def lens_case_scenario(drift: str, lens: Lens | None, case: str) -> str:
    """The scenario TOML of one case: ``drift`` a key of :data:`DRIFTS`, ``case`` one of :data:`CASES`."""
    axis, amplitude, site, seed = DRIFTS[drift]
    text = _HEADER.format(duration=DURATION_S, fps=FPS, seed=seed, site=site, axis=axis, start=STEP_AT_S,
                          amplitude=amplitude)
    if case == "pinhole" or lens is None:
        return text
    coefficients = ", ".join(repr(c) for c in lens.coefficients)
    return text + (f'[lens]\nmodel = "{lens.model}"\ncoefficients = [{coefficients}]\n'
                   f'in_calibration = {"true" if case == "handled" else "false"}\n')


@dataclass(frozen=True)
class CaseResult:
    """One replay: the camera's verdict, the persistent level found on the drifted axis (NaN: none) and its
    error from the truth (deg / m), and the persistent episodes raised on other axes."""

    drift: str
    lens: str
    case: str
    verdict: str
    level: float
    error: float
    other_axes: tuple[str, ...]


def measure_case(model, drift: str, lens_name: str, case: str, workdir: str | Path) -> CaseResult:
    """Simulate and replay one case (see the module docstring) in ``workdir``."""
    from reco_monitor.logs import open_log
    from reco_monitor.monitor import MonitorOptions, monitor_log
    from reco_monitor.replay import ReplayOptions
    from reco_monitor.scenario import parse_scenario
    from reco_monitor.simulate import simulate

    axis, amplitude, _, _ = DRIFTS[drift]
    lens = LENSES.get(lens_name)
    name = f"{drift.replace(' ', '-')}-{lens_name}-{case}"
    path = Path(workdir) / f"{name}.mcap"
    simulate(parse_scenario(lens_case_scenario(drift, lens, case), f"{name}.toml"), path, jpeg_quality=70)
    result = monitor_log(open_log(path), model, MonitorOptions(ReplayOptions(batch_size=8), maps_every=0))
    episodes = result.episodes_frame()
    persistent = episodes[episodes["kind"] == "persistent"]
    found = persistent[persistent["axis"] == axis]
    level = float(found["level"].iloc[-1]) if len(found) else float("nan")
    others = tuple(sorted(set(persistent["axis"]) - {axis}))
    return CaseResult(drift, lens_name, case, result.verdict("cam0"), level, abs(level - amplitude), others)


def measure_all(model, workdir: str | Path) -> list[CaseResult]:
    """Every drift: the pinhole case once, then every lens handled and ignored."""
    rows = []
    for drift in DRIFTS:
        rows.append(measure_case(model, drift, "none", "pinhole", workdir))
        for lens_name in LENSES:
            for case in ("handled", "ignored"):
                rows.append(measure_case(model, drift, lens_name, case, workdir))
    return rows


def _table(rows: list[CaseResult]) -> str:
    lines = ["| drift | lens | calibration | verdict | level found | level error | persistent on other axes |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        unit = "deg" if DRIFTS[r.drift][0] == "yaw" else "m"
        level = "none" if np.isnan(r.level) else f"{r.level:+.3f} {unit}"
        error = "-" if np.isnan(r.error) else f"{r.error:.3f} {unit}"
        case = {"pinhole": "pinhole", "handled": "D written (handled)", "ignored": "D = 0 (lens ignored)"}[r.case]
        lines.append(f"| {r.drift} ({DRIFTS[r.drift][1]:+g}) | {r.lens} | {case} | {r.verdict} | {level} | {error} "
                     f"| {', '.join(r.other_axes) or 'none'} |")
    return "\n".join(lines)


if __name__ == "__main__":  # the script that makes the README table
    from reco_monitor.replay import load_replay_model

    with tempfile.TemporaryDirectory() as tmp:
        print(_table(measure_all(load_replay_model(None, threads=2), tmp)))

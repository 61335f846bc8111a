"""Compare the offset estimators ("reco", "homography", "fused") on simulated scenarios, all in one run.

:func:`compare_estimators` simulates each scenario (cached in ``work_dir``), replays it with each estimator
exactly as ``reco-monitor replay --estimator E --no-rerun`` does (same drift tracker, same defaults), scores
every run against the simulator's ground truth (:func:`reco_monitor.scoring.score_run`) and returns one table
(a ``pandas.DataFrame``, one row per line of the printed table):

* ``scenario == "all"``: one row per estimator and axis, over every scenario together: offset error
  (``|est - true - bias|``, the bias being each run's median over its reference part, as ``score_run``'s
  "debiased" error) median and p90 for the near and far regions over frames whose estimate is finite,
  ``coverage`` (the fraction of usable frames with a finite estimate: the homography fails on some),
  persistent-drift precision, recall, F1 and mean onset delay on that axis (undefined, NaN, where the axis
  has no true or no detected episode), persistent false alarms per hour of log, and the estimator's
  frames/s (whole replay: decode, RECO, estimator, tracker).
* ``axis == "all"``: one row per estimator and scenario: the same persistent-drift figures over every axis
  (as ``score_run`` reports them), transient F1, false alarms per hour and frames/s of that run.

``table.attrs["runs"]`` holds every run's score and summary figures, ``table.attrs["scenarios"]`` the
scenarios' descriptions and TOML; :func:`write_comparison` writes ``compare.csv`` and ``compare.json``.

The bundled scenarios (:data:`SCENARIOS`, 480x272 at 10 fps, 40 s each, the size the CPU model sees) are
chosen so that each estimator has one it should win:

* ``yaw-ramp``: the plain case, +1 deg of yaw drift over 12 s at an ordinary intersection.
* ``heavy-traffic``: the same drift under four lanes each way of dense traffic, with pedestrians and
  cyclists, and no buildings: vehicles hide most of the ground, which is all the static texture there is
  (favours RECO; the homography loses its features under the masked vehicles).
* ``height-step``: the camera drops 0.3 m at 15 s. Pure rotation moves every point alike; a height change
  only shows as ground parallax, which a rotation-only homography cannot see and which is a weak, partly
  rotation-like signal for the 6-DoF homography fit (favours RECO, which was trained on height offsets).
* ``strong-jitter``: continuous vibration (0.08 deg per frame) and bursts of up to 2 deg on every rotation
  axis, over a small persistent pitch drift (+0.3 deg over 14 s) (favours the homography: exact per frame).
* ``low-texture``: a dark (brightness 0.25) highway without buildings. The synthetic Site has no texture
  knob; darkness brings the asphalt grain and the markings down to the sensor noise, which is what a
  low-texture scene does to feature matching (favours RECO), with +1 deg of yaw drift.

Every scenario has its events after the reference window (the first quarter, 10 s), as the tracker assumes.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import tempfile
import time
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
import pandas as pd

from reco.geometry import AXES, AXIS_UNITS
from reco_monitor.frame_results import joined
from reco_monitor.replay import ESTIMATORS
from reco_monitor.scenario import Scenario, parse_scenario

__all__ = ["SCENARIOS", "bundled_scenarios", "cached_log", "jsonable", "compare_estimators", "format_comparison", "write_comparison",
           "fused_shortfalls", "TABLE_COLUMNS"]

_HEADER = """image_size = [480, 272]
fps = 10
duration_s = 40
"""

#: The bundled comparison scenarios: name -> TOML text (see the module docstring).
SCENARIOS: dict[str, str] = {
    "yaw-ramp": '''name = "yaw-ramp"
description = "Plain persistent yaw drift: +1.0 deg from 12 s to 24 s at an ordinary intersection."
seed = 31
site = "intersection-b"
''' + _HEADER + '''
[[perturbation]]
kind = "ramp"
axis = "yaw"
start_s = 12.0
end_s = 24.0
amplitude = 1.0

[noise]
axes = ["roll", "pitch", "yaw", "tz"]
sigma = [0.01, 0.02, 0.02, 0.003]
''',
    "heavy-traffic": '''name = "heavy-traffic"
description = "Yaw drift +1.0 deg (12-24 s) under dense traffic on 4 lanes each way, no buildings: the ground is hidden."
seed = 32
site = { name = "intersection-a", lanes_per_direction = 4, road_offset_m = 0.0, traffic_per_lane = 40.0, pedestrians = 40, cyclists = 12, buildings = false }
''' + _HEADER + '''
[[perturbation]]
kind = "ramp"
axis = "yaw"
start_s = 12.0
end_s = 24.0
amplitude = 1.0

[noise]
axes = ["roll", "pitch", "yaw", "tz"]
sigma = [0.01, 0.02, 0.02, 0.003]
''',
    "height-step": '''name = "height-step"
description = "Height step: the camera drops 0.3 m at 15 s (ground parallax only; no rotation)."
seed = 33
site = "intersection-a"
''' + _HEADER + '''
[[perturbation]]
kind = "step"
axis = "tz"
start_s = 15.0
amplitude = -0.3

[noise]
axes = ["roll", "pitch", "yaw", "tz"]
sigma = [0.01, 0.02, 0.02, 0.003]
''',
    "strong-jitter": '''name = "strong-jitter"
description = "Vibration 0.08 deg/frame and jitter bursts up to 2 deg on every rotation, over a +0.3 deg pitch drift (14-28 s)."
seed = 34
site = "junction-d"
''' + _HEADER + '''
[[perturbation]]
kind = "jitter"
axis = "yaw"
start_s = 11.0
duration_s = 3.0
amplitude = 2.0
frequency_hz = 2.0

[[perturbation]]
kind = "jitter"
axis = "roll"
start_s = 18.0
duration_s = 3.0
amplitude = 2.0
frequency_hz = 1.5

[[perturbation]]
kind = "jitter"
axis = "pitch"
start_s = 24.0
duration_s = 2.0
amplitude = 1.5
frequency_hz = 3.0

[[perturbation]]
kind = "jitter"
axis = "yaw"
start_s = 33.0
duration_s = 3.0
amplitude = 2.0
frequency_hz = 2.5

[[perturbation]]
kind = "ramp"
axis = "pitch"
start_s = 14.0
end_s = 28.0
amplitude = 0.3

[noise]
axes = ["roll", "pitch", "yaw", "tz"]
sigma = [0.08, 0.08, 0.08, 0.005]
''',
    "low-texture": '''name = "low-texture"
description = "Yaw drift +1.0 deg (12-24 s) on a dark highway without buildings: texture near the sensor noise."
seed = 35
site = { name = "highway-c", brightness = 0.25, lanes_per_direction = 2 }
''' + _HEADER + '''
[[perturbation]]
kind = "ramp"
axis = "yaw"
start_s = 12.0
end_s = 24.0
amplitude = 1.0

[noise]
axes = ["roll", "pitch", "yaw", "tz"]
sigma = [0.01, 0.02, 0.02, 0.003]
''',
}

#: Columns of the table :func:`compare_estimators` returns, in order.
TABLE_COLUMNS: tuple[str, ...] = (
    "estimator", "scenario", "axis", "unit", "frames", "coverage",
    "near_err_median", "near_err_p90", "far_err_median", "far_err_p90",
    "persistent_true", "persistent_detected", "persistent_hits", "precision", "recall", "f1", "delay_s",
    "confirm_delay_s", "false_alarms_per_h", "transient_f1", "frames_per_s",
)

ScenarioSpec = Scenario | tuple[str, str]


def bundled_scenarios() -> list[Scenario]:
    """The bundled comparison scenarios, parsed."""
    return [parse_scenario(text, source=f"compare:{name}", default_name=name) for name, text in SCENARIOS.items()]


def _labelled(scenarios: Iterable[ScenarioSpec]) -> list[tuple[str, Scenario]]:
    out, seen = [], set()
    for spec in scenarios:
        if isinstance(spec, Scenario):
            label, scenario = spec.name, spec
        else:
            label, text = spec
            scenario = parse_scenario(text, source=f"compare:{label}", default_name=label)
        label = str(label)
        if label in seen:
            raise ValueError(f"two scenarios are called {label!r}; give each a distinct name")
        if label == "all":
            raise ValueError("a scenario may not be called 'all' (that labels the all-scenario rows)")
        seen.add(label)
        out.append((label, scenario))
    if not out:
        raise ValueError("no scenarios to compare")
    return out


def cached_log(scenario: Scenario, label: str, logs_dir: Path, progress: Callable | None) -> Path:
    """The simulated log of ``scenario`` in ``logs_dir``, simulated once and kept under a hash of the scenario
    (its text, seed, the tool's version and the renderer's)."""
    from reco.data.synthetic import RENDERER_VERSION
    from reco_monitor import __version__
    from reco_monitor.simulate import simulate

    text = f"{__version__}\n{RENDERER_VERSION}\n{scenario.seed}\n{scenario.text}"
    key = hashlib.sha1(text.encode()).hexdigest()[:12]
    safe = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in label)
    path = logs_dir / f"{safe}-{key}.mcap"
    if not path.exists():
        logs_dir.mkdir(parents=True, exist_ok=True)
        simulate(scenario, path, progress=progress)
    return path


def _debiased_errors(estimates: pd.DataFrame, duration_s: dict[str, float]) -> dict[tuple[str, str], np.ndarray]:
    """|est - true - bias| per (region, axis) over usable frames with finite values (score_run's "debiased")."""
    out: dict[tuple[str, str], np.ndarray] = {}
    est = estimates[estimates["status"] == "ok"] if "status" in estimates.columns else estimates
    for region in ("near", "far"):
        for axis in AXES:
            col, true_col = f"{region}_{axis}_{AXIS_UNITS[axis]}", f"true_{axis}_{AXIS_UNITS[axis]}"
            parts = []
            if col in est.columns and true_col in est.columns:
                for camera, rows in est.groupby("camera", sort=True):
                    err = rows[col].to_numpy(float) - rows[true_col].to_numpy(float)
                    t = rows["t_s"].to_numpy(float)
                    dur = float(duration_s.get(camera, t.max() if len(t) else 0.0))
                    ref = err[(t < t.min() + min(60.0, dur / 4.0)) & np.isfinite(err)] if len(t) else err[:0]
                    bias = float(np.median(ref)) if len(ref) else 0.0
                    parts.append(np.abs(err - bias))
            out[(region, axis)] = joined(parts, np.zeros(0))
    return out


def _stats(values: np.ndarray) -> tuple[float, float]:
    v = values[np.isfinite(values)]
    if not len(v):
        return float("nan"), float("nan")
    return float(np.median(v)), float(np.percentile(v, 90))


def _persistent(score: dict) -> dict:
    return score["events"]["persistent"]


def _nan(x) -> float:
    return float("nan") if x is None else float(x)


def compare_estimators(
    scenarios: Sequence[ScenarioSpec] | None = None,
    checkpoint: Path | None = None,
    estimators: Sequence[str] = ESTIMATORS,
    work_dir: Path | None = None,
    on_progress: Callable[[str, int, int | None], None] | None = None,
    threads: int | None = None,
    batch_size: int = 8,
    tracker=None,
) -> pd.DataFrame:
    """Simulate, replay with each estimator and score every scenario; the comparison table (module docstring).

    Args:
        scenarios: :class:`~reco_monitor.scenario.Scenario` objects or ``(name, TOML text)`` pairs; None: the
            bundled :data:`SCENARIOS`.
        checkpoint: the RECO checkpoint (None: the bundled default model).
        estimators: any of :data:`reco_monitor.replay.ESTIMATORS`.
        work_dir: simulated logs are cached in ``work_dir/logs`` and each run's outputs written to
            ``work_dir/runs/<scenario>/<estimator>``; None: a temporary folder, removed afterwards.
        on_progress: called as ``on_progress(stage, done, total)``, stage "simulate <scenario>" or
            "<scenario>/<estimator>", with frames done and the total.
        threads: torch threads, and OpenCV's outside the replays (which run it on one thread); None: the
            checkpoint's setting.
        batch_size: frames per model batch.
        tracker: a :class:`~reco_monitor.tracking.TrackerConfig` (None: the replay defaults).

    Raises:
        ValueError: an unknown estimator, no scenarios or duplicate scenario names.
    """
    from reco_monitor.monitor import MonitorOptions
    from reco_monitor.outputs import replay_to_dir
    from reco_monitor.replay import ReplayOptions, load_replay_model
    from reco_monitor.scoring import load_run_dir, score_run
    from reco_monitor.tracking import TrackerConfig

    estimators = list(dict.fromkeys(estimators))
    bad = [e for e in estimators if e not in ESTIMATORS]
    if bad or not estimators:
        raise ValueError(f"estimators must be some of {', '.join(ESTIMATORS)}, got {list(estimators)}")
    labelled = _labelled(bundled_scenarios() if scenarios is None else scenarios)
    if threads is not None:
        import cv2

        cv2.setNumThreads(int(threads))
    temp = None
    if work_dir is None:
        temp = tempfile.TemporaryDirectory(prefix="reco-compare-")
        work_dir = Path(temp.name)
    work_dir = Path(work_dir)
    try:
        logs = {}
        for label, scenario in labelled:
            stage = f"simulate {label}"
            logs[label] = cached_log(scenario, label, work_dir / "logs", None if on_progress is None else
                                      (lambda done, total, s=stage: on_progress(s, done, total)))
        model = load_replay_model(Path(checkpoint) if checkpoint else None, threads=threads)
        runs: dict[str, dict[str, dict]] = {}
        data: dict[tuple[str, str], tuple] = {}
        for label, _ in labelled:
            for est in estimators:
                out = work_dir / "runs" / label / est
                if out.exists():
                    shutil.rmtree(out)
                options = MonitorOptions(ReplayOptions(batch_size=batch_size, threads=threads, estimator=est),
                                         tracker or TrackerConfig(), maps_every=0)
                stage = f"{label}/{est}"
                t0 = time.perf_counter()
                summary = replay_to_dir(logs[label], out, model, options, None, None, None if on_progress is None
                                        else (lambda done, total, s=stage: on_progress(s, done, total)))
                wall = time.perf_counter() - t0
                estimates, episodes, truth, durations = load_run_dir(out)
                score = score_run(estimates, episodes, truth, durations)
                (out / "score.json").write_text(json.dumps(score, indent=2))
                frames = sum(c["frames_total"] for c in summary["cameras"].values())
                runs.setdefault(label, {})[est] = {
                    "score": score, "frames": frames, "seconds": summary["seconds"], "wall_s": wall,
                    "frames_per_s": summary.get("frames_per_s"), "model_frames_per_s": summary.get("model_frames_per_s"),
                    "out_dir": str(out),
                }
                data[(label, est)] = (estimates, episodes, truth, durations)
        table = _table(labelled, estimators, runs, data)
    finally:
        if temp is not None:
            temp.cleanup()
    table.attrs["runs"] = runs
    table.attrs["scenarios"] = {label: {"description": s.description, "toml": s.text} for label, s in labelled}
    table.attrs["checkpoint"] = None if checkpoint is None else str(checkpoint)
    return table


def _table(labelled, estimators, runs, data) -> pd.DataFrame:
    from reco_monitor.scoring import score_run

    rows = []
    for est in estimators:
        frames = sum(runs[label][est]["frames"] for label, _ in labelled)
        seconds = sum(runs[label][est]["seconds"] for label, _ in labelled)
        fps = frames / seconds if seconds else float("nan")
        # every scenario's run pooled: cameras renamed "<scenario>/<camera>" so that matching stays per run
        errors: dict[tuple[str, str], list[np.ndarray]] = {}
        finite: dict[str, list[np.ndarray]] = {}
        eps, trs, durations = [], [], {}
        for label, _ in labelled:
            estimates, episodes, truth, dur = data[(label, est)]
            for key, values in _debiased_errors(estimates, dur).items():
                errors.setdefault(key, []).append(values)
            ok = estimates[estimates["status"] == "ok"]
            for axis in AXES:
                col = f"near_{axis}_{AXIS_UNITS[axis]}"
                finite.setdefault(axis, []).append(np.isfinite(ok[col].to_numpy(float)) if col in ok else np.zeros(0, bool))
            for frame, target in ((episodes, eps), (truth, trs)):
                if len(frame):
                    frame = frame.copy()
                    frame["camera"] = label + "/" + frame["camera"].astype(str)
                    target.append(frame)
            durations.update({f"{label}/{c}": d for c, d in dur.items()})
        ep_all = pd.concat(eps, ignore_index=True) if eps else pd.DataFrame(columns=["camera", "kind", "axis", "start_s"])
        tr_all = pd.concat(trs, ignore_index=True) if trs else pd.DataFrame(columns=["camera", "kind", "axis", "start_s"])
        for axis in AXES:
            ep_a = ep_all[ep_all["axis"] == axis] if len(ep_all) else ep_all
            tr_a = tr_all[tr_all["axis"] == axis] if len(tr_all) else tr_all
            ev = _persistent(score_run(None, ep_a, tr_a, durations))
            precision = ev["precision"] if ev["detected"] else float("nan")
            recall = ev["recall"] if ev["true"] else float("nan")
            f1 = ev["f1"] if ev["detected"] and ev["true"] else float("nan")
            near_med, near_p90 = _stats(np.concatenate(errors[("near", axis)]))
            far_med, far_p90 = _stats(np.concatenate(errors[("far", axis)]))
            fin = np.concatenate(finite[axis])
            rows.append({
                "estimator": est, "scenario": "all", "axis": axis, "unit": AXIS_UNITS[axis], "frames": frames,
                "coverage": float(fin.mean()) if len(fin) else float("nan"),
                "near_err_median": near_med, "near_err_p90": near_p90, "far_err_median": far_med, "far_err_p90": far_p90,
                "persistent_true": ev["true"], "persistent_detected": ev["detected"], "persistent_hits": ev["hits"],
                "precision": precision, "recall": recall, "f1": f1, "delay_s": ev["mean_delay_s"],
                "confirm_delay_s": ev["mean_confirm_delay_s"], "false_alarms_per_h": ev["false_alarms_per_hour"],
                "transient_f1": float("nan"), "frames_per_s": fps,
            })
        for label, _ in labelled:
            run = runs[label][est]
            ev = _persistent(run["score"])
            rows.append({
                "estimator": est, "scenario": label, "axis": "all", "unit": "", "frames": run["frames"],
                "coverage": float("nan"), "near_err_median": float("nan"), "near_err_p90": float("nan"),
                "far_err_median": float("nan"), "far_err_p90": float("nan"),
                "persistent_true": ev["true"], "persistent_detected": ev["detected"], "persistent_hits": ev["hits"],
                "precision": ev["precision"], "recall": ev["recall"], "f1": ev["f1"], "delay_s": ev["mean_delay_s"],
                "confirm_delay_s": ev["mean_confirm_delay_s"], "false_alarms_per_h": ev["false_alarms_per_hour"],
                "transient_f1": run["score"]["events"]["transient"]["f1"], "frames_per_s": _nan(run["frames_per_s"]),
            })
    return pd.DataFrame.from_records(rows, columns=list(TABLE_COLUMNS))


def fused_shortfalls(table: pd.DataFrame) -> list[dict]:
    """Scenarios where "fused" has a lower persistent-drift F1 than the better of "reco" and "homography"."""
    out = []
    per = table[table["axis"] == "all"]
    for scenario, rows in per.groupby("scenario", sort=False):
        f1 = dict(zip(rows["estimator"], rows["f1"]))
        if "fused" not in f1 or not ({"reco", "homography"} & set(f1)):
            continue
        best = max(f1[e] for e in ("reco", "homography") if e in f1)
        if f1["fused"] < best - 1e-9:
            out.append({"scenario": scenario, "fused_f1": f1["fused"], "best_f1": best,
                        "best": [e for e in ("reco", "homography") if e in f1 and f1[e] == best]})
    return out


def _f(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    return f"{x:.{digits}g}"


def format_comparison(table: pd.DataFrame) -> str:
    """The printable comparison: per estimator and axis, then per estimator and scenario."""
    lines = ["Per estimator and axis, all scenarios (error: |est - true - reference bias|, finite frames; "
             "coverage: finite fraction; persistent drift on that axis)"]
    head = (f"{'estimator':<11}{'axis':<6}{'unit':<5}{'cover':>6}{'near med':>9}{'near p90':>9}{'far med':>9}"
            f"{'far p90':>9}{'true':>5}{'det':>5}{'prec':>6}{'recall':>7}{'delay s':>8}{'FA/h':>7}{'frames/s':>9}")
    lines.append(head)
    by_axis = table[table["scenario"] == "all"]
    for _, r in by_axis.iterrows():
        lines.append(f"{r['estimator']:<11}{r['axis']:<6}{r['unit']:<5}{_f(r['coverage'], 2):>6}"
                     f"{_f(r['near_err_median']):>9}{_f(r['near_err_p90']):>9}{_f(r['far_err_median']):>9}"
                     f"{_f(r['far_err_p90']):>9}{_f(r['persistent_true']):>5}{_f(r['persistent_detected']):>5}"
                     f"{_f(r['precision'], 2):>6}{_f(r['recall'], 2):>7}{_f(r['delay_s']):>8}"
                     f"{_f(r['false_alarms_per_h']):>7}{_f(r['frames_per_s']):>9}")
    lines.append("")
    lines.append("Per estimator and scenario (persistent drift, every axis; transient F1 for the jitter)")
    lines.append(f"{'scenario':<15}{'estimator':<11}{'true':>5}{'det':>5}{'hits':>5}{'prec':>6}{'recall':>7}{'F1':>6}"
                 f"{'delay s':>8}{'confirm s':>10}{'FA/h':>7}{'trans F1':>9}{'frames/s':>9}")
    per = table[table["axis"] == "all"]
    for scenario in dict.fromkeys(per["scenario"]):
        for _, r in per[per["scenario"] == scenario].iterrows():
            lines.append(f"{scenario:<15}{r['estimator']:<11}{_f(r['persistent_true']):>5}"
                         f"{_f(r['persistent_detected']):>5}{_f(r['persistent_hits']):>5}{_f(r['precision'], 2):>6}"
                         f"{_f(r['recall'], 2):>7}{_f(r['f1'], 2):>6}{_f(r['delay_s']):>8}"
                         f"{_f(r['confirm_delay_s']):>10}{_f(r['false_alarms_per_h']):>7}{_f(r['transient_f1'], 2):>9}"
                         f"{_f(r['frames_per_s']):>9}")
    short = fused_shortfalls(table)
    if {"fused", "reco", "homography"} <= set(table["estimator"]):
        lines.append("")
        if short:
            lines.append("fused below the better of reco and homography on persistent-drift F1: " + ", ".join(
                f"{s['scenario']} ({s['fused_f1']:.2f} < {s['best_f1']:.2f}, {'/'.join(s['best'])})" for s in short))
        else:
            lines.append("fused is at least as good as the better of reco and homography on every scenario's "
                         "persistent-drift F1")
    return "\n".join(lines)


def jsonable(x):
    """``x`` with NumPy scalars as Python ones, tuples as lists, keys as strings and non-finite floats as None
    (what ``json.dumps`` takes and any JSON reader parses)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(float(x)) else None
    return x


def write_comparison(table: pd.DataFrame, out_dir: Path) -> tuple[Path, Path]:
    """``compare.csv`` (the table) and ``compare.json`` (the table, every run's score, the scenarios)."""
    from reco_monitor.outputs import atomic_write

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out_dir / "compare.csv", out_dir / "compare.json"
    atomic_write(csv_path, lambda p: table.to_csv(p, index=False))
    doc = {"table": table.to_dict(orient="records"), "fused_shortfalls": fused_shortfalls(table),
           "checkpoint": table.attrs.get("checkpoint"), "runs": table.attrs.get("runs", {}),
           "scenarios": table.attrs.get("scenarios", {})}
    text = json.dumps(jsonable(doc), indent=2)
    atomic_write(json_path, lambda p: p.write_text(text))
    return csv_path, json_path

"""Score a replay run against the simulator's ground truth: offset errors and event detection.

Offset error (per axis and region, display units: degrees / metres), over frames whose status is "ok" and
whose estimate and truth are finite:

* ``raw``: ``|est - true|``;
* ``debiased``: ``|est - true - bias|`` with ``bias`` per camera, axis and region = the median of
  ``est - true`` over that camera's reference part (the first ``reference_s`` seconds, by default
  ``min(60, duration / 4)``, as the replay uses). The model's site-dependent constant bias is what the
  drift tracker removes with its reference, so this is the error that matters for change detection.

Both report the median and the 90th percentile.

Events, as in change-point benchmarks (TCPD), separately for "persistent" and "transient": a detected episode
is a hit when its onset lies within ``margin_s`` of the onset of a true episode of the same kind, axis and
camera, each true episode used at most once (greedy by closeness); precision, recall, F1, mean detection delay
(detected onset - true onset over hits; for persistent episodes also ``confirmed_s - true start``), and false
alarms per hour (unmatched detections / total hours of log).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping

import numpy as np
import pandas as pd

from reco.geometry import AXES, AXIS_UNITS

__all__ = ["score_run", "load_run_dir", "format_score", "KINDS"]

KINDS: tuple[str, ...] = ("persistent", "transient")
_REGIONS = ("near", "far")


def _column(region: str, axis: str) -> str:
    return f"{region}_{axis}_{AXIS_UNITS[axis]}"


def _nan_stats(values: np.ndarray) -> dict[str, float]:
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return {"median": float("nan"), "p90": float("nan"), "n": 0}
    return {"median": float(np.median(values)), "p90": float(np.percentile(values, 90)), "n": int(len(values))}


def _offset_errors(estimates: pd.DataFrame, duration_s: Mapping[str, float], reference_s: float | None) -> dict:
    out: dict = {"raw": {}, "debiased": {}}
    if estimates is None or len(estimates) == 0:
        return out
    est = estimates
    if "status" in est.columns:
        est = est[est["status"] == "ok"]
    for region in _REGIONS:
        for axis in AXES:
            col, true_col = _column(region, axis), f"true_{axis}_{AXIS_UNITS[axis]}"
            key = f"{region}_{axis}"
            if col not in est.columns or true_col not in est.columns:
                continue
            raw_all, deb_all = [], []
            for camera, rows in est.groupby("camera", sort=True):
                err = rows[col].to_numpy(float) - rows[true_col].to_numpy(float)
                t = rows["t_s"].to_numpy(float)
                dur = float(duration_s.get(camera, t.max() if len(t) else 0.0))
                ref_s = reference_s if reference_s is not None else min(60.0, dur / 4.0)
                ref = err[(t < t.min() + ref_s) & np.isfinite(err)] if len(t) else err[:0]
                bias = float(np.median(ref)) if len(ref) else 0.0
                raw_all.append(np.abs(err))
                deb_all.append(np.abs(err - bias))
            out["raw"][key] = _nan_stats(np.concatenate(raw_all) if raw_all else np.array([]))
            out["debiased"][key] = _nan_stats(np.concatenate(deb_all) if deb_all else np.array([]))
    return out


def _match(detected: pd.DataFrame, truth: pd.DataFrame, margin_s: float) -> list[tuple[int, int]]:
    """Greedy one-to-one matching of detected to true onsets within ``margin_s`` (closest pairs first)."""
    pairs = []
    for i, d in detected.iterrows():
        for j, tr in truth.iterrows():
            gap = abs(float(d["start_s"]) - float(tr["start_s"]))
            if gap <= margin_s:
                pairs.append((gap, i, j))
    pairs.sort(key=lambda p: p[0])
    used_d, used_t, matches = set(), set(), []
    for _, i, j in pairs:
        if i in used_d or j in used_t:
            continue
        used_d.add(i)
        used_t.add(j)
        matches.append((i, j))
    return matches


def _event_metrics(episodes: pd.DataFrame, truth: pd.DataFrame, kind: str, hours: float, margin_s: float) -> dict:
    det = episodes[episodes["kind"] == kind] if len(episodes) else episodes
    tru = truth[truth["kind"] == kind] if len(truth) else truth
    hits, delays, confirm_delays = 0, [], []
    for (camera, axis), d in det.groupby(["camera", "axis"]) if len(det) else []:
        t = tru[(tru["camera"] == camera) & (tru["axis"] == axis)]
        for i, j in _match(d, t, margin_s):
            hits += 1
            delays.append(float(d.loc[i, "start_s"]) - float(t.loc[j, "start_s"]))
            if kind == "persistent" and "confirmed_s" in d.columns:
                c = d.loc[i, "confirmed_s"]
                if c is not None and not (isinstance(c, float) and math.isnan(c)):
                    confirm_delays.append(float(c) - float(t.loc[j, "start_s"]))
    n_det, n_true = len(det), len(tru)
    precision = hits / n_det if n_det else (1.0 if n_true == 0 else 0.0)
    recall = hits / n_true if n_true else (1.0 if n_det == 0 else 0.0)
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    out = {
        "detected": n_det, "true": n_true, "hits": hits, "precision": precision, "recall": recall, "f1": f1,
        "mean_delay_s": float(np.mean(delays)) if delays else float("nan"),
        "false_alarms": n_det - hits,
        "false_alarms_per_hour": (n_det - hits) / hours if hours > 0 else float("nan"),
    }
    if kind == "persistent":
        out["mean_confirm_delay_s"] = float(np.mean(confirm_delays)) if confirm_delays else float("nan")
    return out


def score_run(
    estimates: pd.DataFrame,
    episodes: pd.DataFrame,
    truth_episodes: pd.DataFrame,
    duration_s: Mapping[str, float],
    margin_s: float = 5.0,
    reference_s: float | None = None,
) -> dict:
    """Score one run (see the module docstring). Returns {"offset_error": {"raw"|"debiased": {region_axis:
    {median, p90, n}}}, "events": {"persistent"|"transient": {...}}, "hours": float, "margin_s": float}."""
    hours = float(sum(duration_s.values())) / 3600.0
    cols = ["camera", "kind", "axis", "start_s"]
    episodes = episodes if episodes is not None and len(episodes) else pd.DataFrame(columns=cols + ["confirmed_s"])
    truth_episodes = truth_episodes if truth_episodes is not None and len(truth_episodes) else pd.DataFrame(columns=cols)
    for name, frame in (("episodes", episodes), ("truth_episodes", truth_episodes)):
        missing = [c for c in cols if c not in frame.columns]
        if missing:
            raise ValueError(f"{name} lacks columns {missing}")
    episodes = episodes.reset_index(drop=True)
    truth_episodes = truth_episodes.reset_index(drop=True)
    return {
        "offset_error": _offset_errors(estimates, duration_s, reference_s),
        "events": {kind: _event_metrics(episodes, truth_episodes, kind, hours, margin_s) for kind in KINDS},
        "hours": hours,
        "margin_s": float(margin_s),
    }


def load_run_dir(run_dir: str | Path) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame, dict[str, float]]:
    """Read a replay output folder: estimates.parquet, episodes.csv, ground_truth_episodes.csv, summary.json."""
    run_dir = Path(run_dir)
    estimates = pd.read_parquet(run_dir / "estimates.parquet")

    def _csv(name: str) -> pd.DataFrame:
        path = run_dir / name
        if not path.exists() or path.stat().st_size == 0:
            return pd.DataFrame()
        try:
            return pd.read_csv(path)
        except pd.errors.EmptyDataError:
            return pd.DataFrame()

    episodes = _csv("episodes.csv")
    truth = _csv("ground_truth_episodes.csv")
    summary = json.loads((run_dir / "summary.json").read_text())
    duration = {str(name): float(info["duration_s"]) for name, info in summary.get("cameras", {}).items()}
    return estimates, episodes, truth, duration


def _fmt(x: float, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{digits}g}" if isinstance(x, float) else str(x)


def format_score(score: dict) -> str:
    """A printable table of :func:`score_run`'s result."""
    lines = [f"Offset error (|est - true|; debiased = minus each camera's reference-part median bias)"]
    header = f"{'axis':<6} {'unit':<4} " + " ".join(f"{h:>11}" for h in (
        "near med", "near p90", "far med", "far p90", "near med*", "near p90*", "far med*", "far p90*"))
    lines.append(header)
    err = score.get("offset_error", {})
    for axis in AXES:
        vals = []
        for kind in ("raw", "debiased"):
            for region in _REGIONS:
                st = err.get(kind, {}).get(f"{region}_{axis}", {})
                vals += [st.get("median", float("nan")), st.get("p90", float("nan"))]
        lines.append(f"{axis:<6} {AXIS_UNITS[axis]:<4} " + " ".join(f"{_fmt(v):>11}" for v in vals))
    lines.append("(* debiased)")
    lines.append("")
    lines.append(f"Events (hit: onset within {score.get('margin_s', float('nan')):g} s of a true onset, same kind, "
                 f"axis and camera; {score.get('hours', 0.0) * 60:.1f} min of log)")
    lines.append(f"{'kind':<11} {'true':>5} {'det':>5} {'hits':>5} {'prec':>6} {'recall':>6} {'F1':>6} "
                 f"{'delay s':>8} {'confirm s':>9} {'FA/h':>7}")
    for kind in KINDS:
        ev = score.get("events", {}).get(kind, {})
        lines.append(
            f"{kind:<11} {ev.get('true', 0):>5} {ev.get('detected', 0):>5} {ev.get('hits', 0):>5} "
            f"{_fmt(ev.get('precision')):>6} {_fmt(ev.get('recall')):>6} {_fmt(ev.get('f1')):>6} "
            f"{_fmt(ev.get('mean_delay_s')):>8} {_fmt(ev.get('mean_confirm_delay_s', float('nan'))):>9} "
            f"{_fmt(ev.get('false_alarms_per_hour')):>7}"
        )
    return "\n".join(lines)

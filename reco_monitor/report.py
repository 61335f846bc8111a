"""``reco-monitor report``: one self-contained HTML page a person reads, built from what runs wrote.

Input is a replay's output folder (``summary.json`` and the tables beside it, see :mod:`reco_monitor.outputs`)
or a fleet folder (``fleet_summary.parquet`` / ``.csv`` and its per-job run folders, see
:mod:`reco_monitor.fleet`). Per camera the page shows its verdict, the absolute calibration check with its
uncertainty, the offsets over time with the tolerance band and the episodes shaded, the BEV compensation and
residual ground-displacement maps and a frame with the stored detections drawn; a fleet page adds one
sortable table of every camera (worst first) and each camera's history.

Everything is inline: plots are matplotlib figures (Agg canvas, no pyplot state) rendered to base64 PNG,
the frame a base64 JPEG, the CSS and the few lines of JavaScript that sort the table are in the page. No
network resource is referenced.

What runs do not store is recomputed: the BEV maps from the stored offsets
(:func:`reco_monitor.displacement.displacement_maps`, with the log's intrinsics), and the frame image is
decoded from the log named in ``summary.json`` (when the log is gone, the page says so).

The library never prints: :func:`build_report` returns the HTML, :func:`write_report` writes it; errors
are :class:`ReportError` with one line naming the folder and what is missing.
"""

from __future__ import annotations

import base64
import datetime
import html
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from reco.geometry import AXES, AXIS_UNITS
from reco.model.config import ModelConfig
from reco_monitor.tables import DISPLAY_NAMES

__all__ = ["ReportConfig", "ReportError", "build_report", "write_report", "report_kind", "HISTORY_FILE",
           "VERDICT_ORDER"]

#: The fleet's per-camera history table (written by the fleet beside its summary, when it keeps one).
HISTORY_FILE = "history.csv"
#: Verdicts worst first: the fleet table's default order.
VERDICT_ORDER: tuple[str, ...] = ("miscalibrated", "drift", "error", "jitter", "unknown", "healthy")
VERDICT_COLORS = {"miscalibrated": "#8e44ad", "drift": "#c0392b", "error": "#7f8c8d", "jitter": "#e67e22",
                  "unknown": "#95a5a6", "healthy": "#27ae60"}
_FLEET_FILES = ("fleet_summary.parquet", "fleet_summary.csv")
_FRAME_WINDOW_S = 0.5  # the log is read this far either side of the frame shown


class ReportError(ValueError):
    """A folder the report cannot be built from; the message is one line naming it and what is missing."""


@dataclass(frozen=True)
class ReportConfig:
    """Tunables of the report.

    dpi, width_in: figure resolution and width (inches). bev_max_m: top of the BEV maps' colour scale
    (metres of ground displacement). bev_cell_m: BEV cell size. tau_m, variant: the model's region gate
    used to recompute the compensation map (runs do not store it; the default is the bundled model's).
    frame_width_px: width of the frame image. jpeg_quality: of that image. max_points: frames drawn per
    offset series at most (a longer log is thinned to every n-th frame). fleet_sections: a fleet page
    also holds every run's full camera section (not only the table and the histories).
    """

    dpi: int = 80
    width_in: float = 11.0
    bev_max_m: float = 2.0
    bev_cell_m: float = 1.0
    tau_m: float = ModelConfig.tau_m
    variant: str = ModelConfig.variant
    frame_width_px: int = 720
    jpeg_quality: int = 80
    max_points: int = 20000
    fleet_sections: bool = True


# ----------------------------------------------------------------------------- reading runs


@dataclass
class _Run:
    folder: Path
    summary: dict
    estimates: pd.DataFrame
    episodes: pd.DataFrame
    alerts: list[dict]

    @property
    def log_name(self) -> str:
        return Path(str(self.summary.get("log", "?"))).name


def report_kind(path: Path) -> str:
    """``"run"`` or ``"fleet"``; raises :class:`ReportError` for a folder that is neither."""
    path = Path(path)
    if not path.exists():
        raise ReportError(f"{path}: no such folder")
    if not path.is_dir():
        raise ReportError(f"{path}: not a folder; give a replay's output folder or a fleet folder")
    if (path / "summary.json").is_file():
        return "run"
    if any((path / f).is_file() for f in _FLEET_FILES):
        return "fleet"
    if (path / "INCOMPLETE.json").exists():
        raise ReportError(f"{path}: an unfinished run (INCOMPLETE.json, no summary.json); finish it with "
                          "`reco-monitor replay ... --resume` first")
    raise ReportError(f"{path}: neither a run (no summary.json) nor a fleet output (no fleet_summary.parquet "
                      "or fleet_summary.csv)")


def _load_run(folder: Path) -> _Run:
    folder = Path(folder)
    try:
        summary = json.loads((folder / "summary.json").read_text())
        if not isinstance(summary.get("cameras"), dict):
            raise KeyError("cameras")
    except (OSError, ValueError, KeyError, AttributeError) as exc:
        raise ReportError(f"{folder}: summary.json is not a reco-monitor summary ({exc})") from None
    if not (folder / "estimates.parquet").is_file():
        raise ReportError(f"{folder}: a run without estimates.parquet (its per-frame offsets)")
    estimates = pd.read_parquet(folder / "estimates.parquet")
    episodes = pd.DataFrame()
    if (folder / "episodes.csv").is_file():
        try:
            episodes = pd.read_csv(folder / "episodes.csv")
        except pd.errors.EmptyDataError:
            pass
    alerts = []
    if (folder / "alerts.jsonl").is_file():
        alerts = [json.loads(line) for line in (folder / "alerts.jsonl").read_text().splitlines() if line.strip()]
    return _Run(folder, summary, estimates, episodes, alerts)


def _frame_detections(run: _Run, camera: str, frame: int) -> pd.DataFrame | None:
    """The stored detections of one frame (only those rows are read), or None without detections.parquet."""
    path = run.folder / "detections.parquet"
    if not path.is_file():
        return None
    return pd.read_parquet(path, filters=[("camera", "==", camera), ("frame", "==", int(frame))])


def _log_path(run: _Run) -> Path | None:
    """The log the run replayed, where it still is: as written (absolute, or relative to here), else relative
    to the run folder's ancestors."""
    raw = Path(str(run.summary.get("log", "")))
    if not str(raw):
        return None
    candidates = [raw] if raw.is_absolute() else [raw, *(p / raw for p in run.folder.resolve().parents)]
    return next((p for p in candidates if p.exists()), None)


# ----------------------------------------------------------------------------- figures


def _figure(config: ReportConfig, height_in: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(config.width_in, height_in), dpi=config.dpi, layout="constrained")


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _img(data_b64: str, alt: str, mime: str = "image/png", cls: str = "plot") -> str:
    return f'<img class="{cls}" alt="{html.escape(alt)}" src="data:{mime};base64,{data_b64}">'


def _missing(text: str) -> str:
    return f'<p class="missing">{html.escape(text)}</p>'


def _camera_rows(run: _Run, camera: str) -> pd.DataFrame:
    est = run.estimates
    rows = est[est["camera"].astype(str) == camera]
    return rows.sort_values("t_s")


def _offsets_plot(run: _Run, camera: str, cam: dict, config: ReportConfig) -> str | None:
    rows = _camera_rows(run, camera)
    ok = rows[rows["status"] == "ok"]
    if ok.empty:
        return None
    if len(ok) > config.max_points:  # a long log: every n-th frame (the episodes and alerts are drawn in full)
        ok = ok.iloc[::math.ceil(len(ok) / config.max_points)]
    fig = _figure(config, 6.2)
    axes = fig.subplots(3, 2, sharex=True).T.reshape(-1)  # rotations left, translations right
    reference = (cam.get("reference") or {}).get("both", {})
    tolerances = cam.get("tolerances", {})
    duration = float(cam.get("duration_s") or run.summary.get("duration_s") or ok["t_s"].max())
    episodes = run.episodes
    if not episodes.empty and "camera" in episodes:
        episodes = episodes[episodes["camera"].astype(str) == camera]
    alerts = [a for a in run.alerts if str(a.get("camera")) == camera]
    for ax, axis, name in zip(axes, AXES, DISPLAY_NAMES):
        ref = float(reference.get(axis, 0.0))
        tol = tolerances.get(name)
        if tol is not None and math.isfinite(tol):
            ax.axhspan(ref - tol, ref + tol, color="#2ecc71", alpha=0.15, lw=0,
                       label="reference ± tolerance")
        ax.axhline(ref, color="#27ae60", lw=0.8)
        if not episodes.empty:
            for ep in episodes[episodes["axis"] == axis].itertuples(index=False):
                end = duration if pd.isna(ep.end_s) else float(ep.end_s)
                color = "#e74c3c" if ep.kind == "persistent" else "#f39c12"
                ax.axvspan(float(ep.start_s), end, color=color, alpha=0.18, lw=0, label=f"{ep.kind} episode")
        for column, style, label in ((f"near_{name}", dict(color="#2980b9", lw=0.9), "near"),
                                     (f"far_{name}", dict(color="#8e44ad", lw=0.9, alpha=0.8), "far"),
                                     (f"true_{name}", dict(color="black", lw=1.0, ls="--"), "true (simulated)")):
            if column in ok:
                ax.plot(ok["t_s"], ok[column], label=label, **style)
        for a in alerts:
            if a.get("axis") == axis and a.get("t_s") is not None:
                ax.axvline(float(a["t_s"]), color="#c0392b" if a.get("severity") == "recalibrate" else "#e67e22",
                           ls=":", lw=1.2, label=f"alert ({a.get('severity')})")
        for t in cam.get("calibration_changes_s") or []:
            ax.axvline(float(t), color="grey", lw=1.0, ls="-.", label="calibration change")
        ax.set_ylabel(f"{axis} ({AXIS_UNITS[axis]})")
        ax.grid(alpha=0.3)
    for ax in (axes[2], axes[5]):
        ax.set_xlabel("time from log start (s)")
    handles: dict = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncol=min(len(handles), 6),
               fontsize="small")
    return _png(fig)


def _calibration_plot(check: dict, config: ReportConfig) -> str | None:
    names = [n for n in DISPLAY_NAMES if n in check.get("axes", {})]
    values, sigmas, colors = [], [], []
    for n in names:
        a = check["axes"][n]
        tol = a.get("tolerance") or float("nan")
        values.append(np.nan if a.get("value") is None else a["value"] / tol)
        sigmas.append(0.0 if a.get("sigma") is None else a["sigma"] / tol)
        colors.append({"ok": "#27ae60", "off": "#c0392b"}.get(a.get("status"), "#7f8c8d"))
    if not names or not np.isfinite(values).any():
        return None
    fig = _figure(config, 2.4)
    ax = fig.subplots()
    y = np.arange(len(names))[::-1]
    ax.axvspan(-1, 1, color="#2ecc71", alpha=0.15, lw=0, label="within tolerance")
    ax.axvline(0, color="#27ae60", lw=0.8)
    for yi, v, s, c in zip(y, values, sigmas, colors):
        if np.isfinite(v):
            ax.errorbar([v], [yi], xerr=[[s], [s]], fmt="o", color=c, capsize=4)
    ax.set_yticks(y, names)
    ax.set_xlabel("offset from the calibration, in tolerances (value ± 1 sigma; green: ok, red: off, grey: uncertain)")
    ax.grid(alpha=0.3, axis="x")
    return _png(fig)


def _key_frame(run: _Run, camera: str) -> pd.Series | None:
    """The frame shown (image and BEV maps): the last processed frame with detections (else the last one)."""
    ok = _camera_rows(run, camera)
    ok = ok[ok["status"] == "ok"]
    if ok.empty:
        return None
    with_dets = ok[ok["detections"] > 0] if "detections" in ok else ok.iloc[0:0]
    return (with_dets if not with_dets.empty else ok).iloc[-1]


def _row_offsets(row: pd.Series, prefix: str) -> np.ndarray | None:
    cols = [f"{prefix}_{n}" for n in DISPLAY_NAMES]
    if not all(c in row.index for c in cols):
        return None
    v = row[cols].to_numpy(np.float64)
    return v if np.isfinite(v).all() else None


def _boundaries(row: pd.Series) -> np.ndarray:
    if "boundary_m" in row.index:
        return np.array([row["boundary_m"]], np.float64)
    cols = sorted((c for c in row.index if c.startswith("boundary_") and c.endswith("_m")),
                  key=lambda c: int(c.split("_")[1]))
    return row[cols].to_numpy(np.float64) if cols else np.zeros(0)


def _model_offsets(row: pd.Series) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The offsets the model compensated with (RECO's own when another estimator fed the tracker)."""
    near, far = _row_offsets(row, "reco_near"), _row_offsets(row, "reco_far")
    if near is None:
        near, far = _row_offsets(row, "near"), _row_offsets(row, "far")
    return near, far


def _read_frame(log: Path, camera: str, t_s: float):
    """The log frame of ``camera`` closest to ``t_s`` (an :class:`~reco_monitor.logs.LogFrame`), or None."""
    from reco_monitor.logs import open_log

    # only a window around it is read (the reader pairs it with the calibration in force all the same)
    reader = open_log(log, camera, None, max(0.0, t_s - _FRAME_WINDOW_S), t_s + _FRAME_WINDOW_S)
    best = None
    for frame in reader.iter_frames():
        if frame.camera != camera:
            continue
        if best is None or abs(frame.t_s - t_s) < abs(best.t_s - t_s):
            best = frame
        if frame.t_s > t_s + 1e-6:
            break
    return best


def _bev_plot(maps: dict, grid, config: ReportConfig) -> str:
    import matplotlib as mpl

    names = [n for n in ("noisy", "compensation", "residual") if n in maps]
    titles = {"noisy": "uncompensated (true vs nominal)", "compensation": "compensation (model vs nominal)",
              "residual": "residual (true vs compensated)"}
    fig = _figure(config, 4.2)
    axes = np.atleast_1d(fig.subplots(1, len(names), sharey=True))
    cmap = mpl.colormaps["viridis"].with_extremes(bad="#bbbbbb")
    half = grid.cell_m / 2
    extent = (grid.ys[0] - half, grid.ys[-1] + half, grid.xs[0] - half, grid.xs[-1] + half)
    image = None
    for ax, name in zip(axes, names):
        image = ax.imshow(np.ma.masked_invalid(maps[name]), origin="lower", extent=extent, cmap=cmap, vmin=0.0,
                          vmax=config.bev_max_m, aspect="equal", interpolation="nearest")
        ax.invert_xaxis()  # +y (left) on the left, as seen from above looking forward
        ax.set_title(titles[name], fontsize="medium")
        ax.set_xlabel("y, left (m)")
    axes[0].set_ylabel("x, forward (m)")
    fig.colorbar(image, ax=list(axes), label="ground displacement (m); grey: not seen", shrink=0.9)
    return _png(fig)


def _frame_section(run: _Run, camera: str, cam: dict, config: ReportConfig) -> tuple[str, str]:
    """(frame HTML, BEV HTML) for the camera's key frame."""
    import cv2

    from reco.geometry_np import apply_offset, offset_from_display
    from reco.visualize import draw_boxes_3d
    from reco_monitor.displacement import DisplacementGrid, displacement_maps
    from reco_monitor.logs import LogError

    row = _key_frame(run, camera)
    if row is None:
        text = "no processed frame: nothing to show"
        return _missing(text), _missing(text)
    t_s = float(row["t_s"])
    log = _log_path(run)
    if log is None:
        text = (f"the log {run.summary.get('log')} is not there any more: no frame image, and the BEV maps need "
                "its intrinsics")
        return _missing(text), _missing(text)
    try:
        frame = _read_frame(log, camera, t_s)
        if frame is None or frame.K is None or frame.T_nominal is None:
            raise LogError(f"no usable frame of camera {camera!r} near {t_s:.2f} s")
        sample = frame.decode()
    except (LogError, OSError, ValueError) as exc:
        text = f"{log}: the frame at {t_s:.2f} s could not be read ({exc})"
        return _missing(text), _missing(text)
    near, far = _model_offsets(row)
    bounds = _boundaries(row)
    T = np.asarray(frame.T_nominal, np.float64)
    # BEV maps: recomputed from the stored offsets with the log's geometry
    grid = DisplacementGrid(cell_m=config.bev_cell_m)
    if near is None:
        bev = _missing("this frame has no model offsets: no compensation map")
    else:
        truth = _row_offsets(row, "true")
        maps = displacement_maps(frame.K, T, frame.image_size, near, far, bounds, config.tau_m, config.variant,
                                 truth, grid)
        note = "" if truth is not None else \
            "<p class=\"note\">The log has no ground truth: the residual map needs the true offset and is not shown.</p>"
        bev = (_img(_bev_plot(maps, grid, config), f"BEV displacement maps of {camera}")
               + f'<p class="note">Frame {int(row["frame"])} at {t_s:.2f} s; the model\'s near / far offsets, '
                 f'region boundary {", ".join(f"{b:.1f} m" for b in bounds) or "none"} ({config.variant} gate, '
                 f'tau {config.tau_m:g} m).</p>' + note)
    # the frame with the stored detections, drawn with the poses the model compensated with
    image = np.ascontiguousarray(sample.image)
    K = np.asarray(sample.K, np.float64)
    mine = _frame_detections(run, camera, int(row["frame"]))
    count = 0
    if mine is not None:
        count = len(mine)
        if count:
            boxes = mine[["x_m", "y_m", "z_m", "w_m", "h_m", "l_m", "yaw_rad"]].to_numpy(np.float64)
            classes = mine["class"].astype(str).to_numpy()
            T_near = apply_offset(T, offset_from_display(near)) if near is not None else T
            T_far = apply_offset(T, offset_from_display(far)) if far is not None else T_near
            is_far = np.hypot(boxes[:, 0], boxes[:, 1]) >= (bounds[0] if bounds.size else 0.0)
            image = draw_boxes_3d(image, boxes[~is_far], K, T_near, classes[~is_far])
            image = draw_boxes_3d(image, boxes[is_far], K, T_far, classes[is_far])
    h, w = image.shape[:2]
    scale = min(1.0, config.frame_width_px / w)
    if scale < 1.0:
        image = cv2.resize(image, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(config.jpeg_quality)])
    frame_html = (_img(base64.b64encode(buf.tobytes()).decode("ascii"), f"frame of {camera} with detections",
                       "image/jpeg", "frame")
                  + f'<p class="note">{html.escape(log.name)}, frame {int(row["frame"])} at {t_s:.2f} s: {count} '
                    f'detection(s) as stored in detections.parquet.</p>')
    return frame_html, bev


# ----------------------------------------------------------------------------- HTML pieces


def _fmt(value, spec: str = ".2f", empty: str = "-") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return empty
    try:
        return format(value, spec)
    except (TypeError, ValueError):
        return html.escape(str(value))


def _badge(verdict: str) -> str:
    color = VERDICT_COLORS.get(verdict, "#7f8c8d")
    return f'<span class="verdict" style="background:{color}">{html.escape(verdict)}</span>'


def _worst_ratio(cam: dict) -> float:
    """The camera's largest persistent offset in tolerances (0 when calm)."""
    level, tol = cam.get("persistent_offset") or {}, cam.get("tolerances") or {}
    ratios = [abs(level[n]) / tol[n] for n in DISPLAY_NAMES if n in level and tol.get(n)]
    return max(ratios, default=0.0)


def _calibration_html(cam: dict, config: ReportConfig) -> str:
    check = cam.get("calibration")
    if not check:
        return _missing("no absolute calibration check in this run")
    head = (f'<p>Status <b>{html.escape(str(check.get("status")))}</b> (source {html.escape(str(check.get("source")))}'
            + (f', domain {html.escape(str(check["domain"]))}' if check.get("domain") else "")
            + (f', {check["frames"]} frames' if check.get("frames") is not None else "") + ")"
            + (f': {html.escape(str(check["reason"]))}' if check.get("reason") else "") + "</p>")
    rows = "".join(
        f"<tr><td>{html.escape(n)}</td><td>{_fmt(a.get('value'), '+.3f')}</td><td>{_fmt(a.get('sigma'), '.3f')}</td>"
        f"<td>{_fmt(a.get('tolerance'), '.3f')}</td><td class=\"st-{html.escape(str(a.get('status')))}\">"
        f"{html.escape(str(a.get('status')))}</td></tr>"
        for n, a in check.get("axes", {}).items())
    table = ("<table class=\"small\"><tr><th>axis</th><th>value</th><th>sigma</th><th>tolerance</th><th>status</th></tr>"
             f"{rows}</table>")
    plot = _calibration_plot(check, config)
    return head + '<div class="row">' + table + (_img(plot, "calibration check") if plot else "") + "</div>"


def _facts_html(run: _Run, camera: str, cam: dict) -> str:
    level, sigma = cam.get("persistent_offset") or {}, cam.get("persistent_offset_sigma") or {}
    offsets = ", ".join(f"{n} {level[n]:+.3f} ± {sigma.get(n, float('nan')):.3f}" for n in DISPLAY_NAMES
                        if level.get(n))
    corrected = (run.summary.get("corrected_calibrations") or {}).get(camera)
    alerts = [a for a in run.alerts if str(a.get("camera")) == camera]
    facts = [
        ("log", f"{html.escape(run.log_name)} <span class=\"dim\">({html.escape(str(run.summary.get('log')))})</span>"),
        ("run folder", html.escape(str(run.folder))),
        ("estimator", html.escape(str(run.summary.get("estimator", "?")))),
        ("frames", f"{cam.get('frames_total')} total, {cam.get('frames_processed')} processed, "
                   f"{cam.get('frames_skipped')} skipped"
                   + ("" if not cam.get("skipped_by_reason") else " (" + ", ".join(
                       f"{html.escape(str(k))} {v}" for k, v in cam["skipped_by_reason"].items()) + ")")),
        ("duration", f"{_fmt(cam.get('duration_s'), '.1f')} s"),
        ("onset of drift", "-" if cam.get("onset_s") is None else f"{cam['onset_s']:.1f} s"),
        ("persistent offset", html.escape(offsets) or "none"),
        ("transient episodes", str(cam.get("transient_episodes", "-"))),
        ("jitter RMS", html.escape(", ".join(f"{n} {v:.3f}" for n, v in (cam.get("jitter_rms") or {}).items()))
         or html.escape(str(cam.get("jitter", "-")))),
        ("alerts", str(len(alerts))),
    ]
    if corrected:
        facts.append(("corrected extrinsic", html.escape(f"{corrected.get('json')}, {corrected.get('mcap')}")))
    body = "".join(f"<tr><th>{k}</th><td>{v}</td></tr>" for k, v in facts)
    alert_list = "".join(f"<li>{_fmt(a.get('t_s'), '.1f')} s, {html.escape(str(a.get('severity')))}: "
                         f"{html.escape(str(a.get('message')))}</li>" for a in alerts)
    return f'<table class="facts">{body}</table>' + (f"<ul class=\"alerts\">{alert_list}</ul>" if alert_list else "")


def _camera_section(run: _Run, camera: str, anchor: str, config: ReportConfig) -> str:
    cam = run.summary["cameras"][camera]
    verdict = str(cam.get("verdict", "unknown"))
    reason = f'<p class="reason">{html.escape(cam["verdict_reason"])}</p>' if cam.get("verdict_reason") else ""
    offsets = _offsets_plot(run, camera, cam, config)
    frame_html, bev_html = _frame_section(run, camera, cam, config)
    return (
        f'<section class="camera" id="{anchor}" data-camera="{html.escape(camera)}" '
        f'data-log="{html.escape(run.log_name)}" data-verdict="{html.escape(verdict)}">'
        f"<h2>{html.escape(camera)} <span class=\"dim\">· {html.escape(run.log_name)}</span> {_badge(verdict)}</h2>"
        + reason + _facts_html(run, camera, cam)
        + "<h3>Calibration check (absolute, against the model's error card)</h3>" + _calibration_html(cam, config)
        + "<h3>Offsets over time</h3>"
        + (_img(offsets, f"offsets of {camera} over time") if offsets else _missing("no processed frames"))
        + '<p class="note">Near / far offsets the tracker followed; green: its reference level ± the tolerance; '
          "shaded: episodes (red persistent, orange transient); dotted: alerts.</p>"
        + "<h3>BEV ground displacement</h3>" + bev_html
        + "<h3>Frame with detections</h3>" + frame_html
        + "</section>")


_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:0 auto;max-width:1180px;padding:1em 1.5em;
color:#222;background:#fafafa}
h1{margin-bottom:.2em} h2{margin:0 0 .4em} h3{margin:1.1em 0 .4em;font-size:1.05em;color:#444}
section.camera{background:#fff;border:1px solid #ddd;border-radius:6px;padding:1em 1.2em;margin:1.2em 0}
.verdict{color:#fff;border-radius:4px;padding:.1em .5em;font-size:.8em;vertical-align:middle}
.dim{color:#888;font-weight:normal} .note{color:#666;font-size:.85em;margin:.2em 0}
.missing{color:#a94442;background:#f2dede;padding:.4em .6em;border-radius:4px}
.reason{color:#8a6d3b} img.plot{max-width:100%;display:block} img.frame{max-width:100%;border:1px solid #ccc}
table{border-collapse:collapse;font-size:.9em} td,th{padding:.2em .6em;border-bottom:1px solid #eee;text-align:left}
table.facts th{color:#555;font-weight:600;white-space:nowrap} .row{display:flex;gap:1em;align-items:center;flex-wrap:wrap}
.row img.plot{flex:1;min-width:420px} .st-off{color:#c0392b;font-weight:600} .st-ok{color:#27ae60}
table.sortable th{cursor:pointer;background:#eee;position:sticky;top:0} table.sortable th:hover{background:#ddd}
table.sortable td.num{text-align:right;font-variant-numeric:tabular-nums}
ul.alerts{font-size:.85em;color:#555}
"""

_SORT_JS = """
document.querySelectorAll('table.sortable').forEach(function (table) {
  table.querySelectorAll('th').forEach(function (th, i) {
    th.addEventListener('click', function () {
      var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
      var dir = th.dataset.dir === 'asc' ? 'desc' : 'asc';
      table.querySelectorAll('th').forEach(function (h) { delete h.dataset.dir; });
      th.dataset.dir = dir;
      function key(r) { var c = r.cells[i], v = c.dataset.sort !== undefined ? c.dataset.sort : c.textContent;
        var n = parseFloat(v); return isNaN(n) ? v : n; }
      rows.sort(function (a, b) { var x = key(a), y = key(b);
        var c = (typeof x === 'number' && typeof y === 'number') ? x - y : String(x).localeCompare(String(y));
        return dir === 'asc' ? c : -c; });
      rows.forEach(function (r) { body.appendChild(r); });
    });
  });
});
"""


def _page(title: str, subtitle: str, body: str) -> str:
    from reco_monitor import __version__

    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>"
            f"<h1>{html.escape(title)}</h1><p class=\"dim\">{subtitle} · reco-monitor {__version__} · {now}</p>"
            f"{body}<script>{_SORT_JS}</script></body></html>\n")


def _legend() -> str:
    return ('<p class="note">Verdicts: ' + " ".join(_badge(v) for v in VERDICT_ORDER if v != "error")
            + " — drift: moved during the log (recalibrate); miscalibrated: already off its calibration at the "
              "start; jitter: transient shaking; unknown: too few processed frames.</p>")


# ----------------------------------------------------------------------------- run and fleet pages


def _run_page(folder: Path, config: ReportConfig) -> str:
    run = _load_run(folder)
    cameras = list(run.summary["cameras"])
    summary_rows = "".join(
        f'<tr><td><a href="#cam-{i}">{html.escape(c)}</a></td><td>{_badge(str(run.summary["cameras"][c].get("verdict")))}'
        f"</td><td>{html.escape(str(run.summary['cameras'][c].get('verdict_reason') or ''))}</td></tr>"
        for i, c in enumerate(cameras))
    body = (_legend() + f"<table><tr><th>camera</th><th>verdict</th><th></th></tr>{summary_rows}</table>"
            + "".join(_camera_section(run, c, f"cam-{i}", config) for i, c in enumerate(cameras))
            + ("" if cameras else _missing("this run has no cameras")))
    subtitle = (f"run {html.escape(str(folder))} · log {html.escape(run.log_name)} · "
                f"{_fmt(run.summary.get('duration_s'), '.1f')} s · estimator {html.escape(str(run.summary.get('estimator')))}")
    return _page(f"Calibration report: {run.log_name}", subtitle, body)


def _fleet_table(folder: Path) -> pd.DataFrame:
    for name in _FLEET_FILES:
        path = folder / name
        if path.is_file():
            try:
                return pd.read_parquet(path) if name.endswith(".parquet") else pd.read_csv(path)
            except (OSError, ValueError) as exc:
                raise ReportError(f"{path}: not a readable fleet table ({exc})") from None
    raise ReportError(f"{folder}: no fleet_summary.parquet or fleet_summary.csv")


def _fleet_runs(folder: Path) -> list[_Run]:
    """Every finished run under the fleet folder (``<log>/`` or ``<log>/<camera>/``), in folder order."""
    found = sorted({p.parent for p in [*folder.glob("*/summary.json"), *folder.glob("*/*/summary.json")]})
    return [_load_run(p) for p in found]


def _log_start(run: _Run) -> float | None:
    """The log's first message time (seconds since the epoch), when the log is still there."""
    from reco_monitor.logs import LogError, open_log

    log = _log_path(run)
    if log is None:
        return None
    try:
        return open_log(log).start_ns / 1e9
    except (LogError, OSError, ValueError):
        return None


def _history_plot(camera: str, history: pd.DataFrame | None, runs: list[tuple[_Run, dict]],
                  config: ReportConfig) -> tuple[str | None, str]:
    """A camera's levels per axis over its logs: from history.csv when the fleet keeps one, else from the runs."""
    fig = _figure(config, 4.4)
    axes = fig.subplots(2, 3, sharex=True).reshape(-1)
    tolerances = next((cam.get("tolerances") for _, cam in reversed(runs) if cam.get("tolerances")), {}) or {}
    if history is not None:
        rows = history[history["camera"].astype(str) == camera].copy()
        if rows.empty:
            return None, f"{HISTORY_FILE} has no rows of this camera"
        rows["_t"] = pd.to_datetime(rows["start_utc"], utc=True, errors="coerce")
        rows = rows.sort_values("_t")
        x = rows["_t"].dt.tz_localize(None)
        verdicts = rows["verdict"].astype(str).tolist()
        values = {n: rows[n].to_numpy(np.float64) if n in rows else np.full(len(rows), np.nan) for n in DISPLAY_NAMES}
        sigmas = {n: rows[f"{n}_sigma"].to_numpy(np.float64) if f"{n}_sigma" in rows else np.zeros(len(rows))
                  for n in DISPLAY_NAMES}
        note = f"from {HISTORY_FILE}: one point per log at its start (UTC), ± 1 sigma"
        labels = None
    else:
        ordered = sorted(runs, key=lambda rc: (_log_start(rc[0]) or math.inf, rc[0].log_name))
        x = np.arange(len(ordered))
        verdicts = [str(cam.get("verdict")) for _, cam in ordered]
        values = {n: np.array([(cam.get("persistent_offset") or {}).get(n, np.nan) for _, cam in ordered], np.float64)
                  for n in DISPLAY_NAMES}
        sigmas = {n: np.array([(cam.get("persistent_offset_sigma") or {}).get(n, 0.0) for _, cam in ordered],
                              np.float64) for n in DISPLAY_NAMES}
        labels = [run.log_name for run, _ in ordered]
        note = (f"no {HISTORY_FILE} in the fleet folder: the persistent level each log's run settled on (± 1 sigma), "
                "logs in time order")
    colors = [VERDICT_COLORS.get(v, "#7f8c8d") for v in verdicts]
    for ax, axis, name in zip(axes, AXES, DISPLAY_NAMES):
        tol = tolerances.get(name)
        if tol:
            ax.axhspan(-tol, tol, color="#2ecc71", alpha=0.15, lw=0)
        ax.plot(x, values[name], color="#999", lw=0.8)
        ax.errorbar(x, values[name], yerr=np.nan_to_num(sigmas[name]), fmt="none", ecolor="#555", capsize=3)
        ax.scatter(x, values[name], c=colors, zorder=3, s=30)
        ax.set_title(f"{axis} ({AXIS_UNITS[axis]})", fontsize="medium")
        ax.grid(alpha=0.3)
        if labels is not None:
            ax.set_xticks(x, labels, rotation=30, ha="right", fontsize="small")
        else:
            from matplotlib.dates import AutoDateLocator, ConciseDateFormatter

            if ax is axes[0]:  # the axes share their x ticker
                locator = AutoDateLocator(minticks=2, maxticks=6)
                ax.xaxis.set_major_locator(locator)
                ax.xaxis.set_major_formatter(ConciseDateFormatter(locator))
            ax.tick_params(axis="x", labelsize="small")
    return _png(fig), note


def _fleet_page(folder: Path, config: ReportConfig) -> str:
    table = _fleet_table(folder)
    runs = _fleet_runs(folder)
    by_key: dict[tuple[str, str], tuple[_Run, str]] = {}
    for run in runs:
        rel = run.folder.relative_to(folder).parts
        for camera in run.summary["cameras"]:
            by_key[(rel[0], camera)] = (run, camera)
    history = None
    if (folder / HISTORY_FILE).is_file():
        try:
            history = pd.read_csv(folder / HISTORY_FILE)
        except (OSError, ValueError) as exc:
            raise ReportError(f"{folder / HISTORY_FILE}: not a readable history table ({exc})") from None
        if not {"camera", "start_utc"} <= set(history.columns):
            raise ReportError(f"{folder / HISTORY_FILE}: needs the columns camera and start_utc")
    # one entry per table row; rows whose run folder is there get a section
    entries = []
    for i, row in enumerate(table.to_dict("records")):
        camera = None if pd.isna(row.get("camera")) else str(row["camera"])
        log = str(row.get("log"))
        status = str(row.get("status", "ok"))
        verdict = "error" if status == "error" else str(row.get("verdict"))
        found = by_key.get((log, camera)) if camera is not None else None
        cam = found[0].summary["cameras"][camera] if found else {}
        entries.append({"row": row, "camera": camera, "log": log, "verdict": verdict, "run": found,
                        "ratio": _worst_ratio(cam), "anchor": f"cam-{i}"})
    rank = {v: i for i, v in enumerate(VERDICT_ORDER)}
    entries.sort(key=lambda e: (rank.get(e["verdict"], len(rank)), -e["ratio"], e["camera"] or "", e["log"]))

    def num(value, spec, zero: str | None = None):
        missing = value is None or pd.isna(value)
        sort = "" if missing else f' data-sort="{float(value)}"'
        shown = zero if zero is not None and not missing and float(value) == 0.0 else \
            _fmt(None if missing else value, spec)
        return f'<td class="num"{sort}>{shown}</td>'

    head = ["camera", "log", "verdict", "worst (× tolerance)", "frames", "processed", "alerts", "onset (s)",
            *DISPLAY_NAMES]
    body_rows = []
    for e in entries:
        row = e["row"]
        name = html.escape(e["camera"] or "-")
        link = f'<a href="#{e["anchor"]}">{name}</a>' if e["run"] and config.fleet_sections else name
        verdict_cell = f'<td data-sort="{rank.get(e["verdict"], len(rank))}">{_badge(e["verdict"])}' + (
            f' <span class="dim">{html.escape(str(row.get("error")))}</span>' if e["verdict"] == "error" else "") + "</td>"
        body_rows.append(
            f'<tr data-camera="{name}" data-log="{html.escape(e["log"])}"><td>{link}</td><td>{html.escape(e["log"])}</td>'
            + verdict_cell + num(e["ratio"] if e["run"] else None, ".2f")
            + num(row.get("frames_total"), ".0f") + num(row.get("frames_processed"), ".0f")
            + num(row.get("alerts"), ".0f") + num(row.get("onset_s"), ".1f")
            + "".join(num(row.get(f"persistent_{n}"), "+.2f", "-") for n in DISPLAY_NAMES) + "</tr>")
    fleet_html = ('<table class="sortable" id="fleet-table"><thead><tr>' + "".join(f"<th>{html.escape(h)}</th>" for h in head)
                  + "</tr></thead><tbody>" + "".join(body_rows) + "</tbody></table>"
                  + '<p class="note">Worst first (verdict, then the largest persistent offset in tolerances); click a '
                    "column to sort by it. Offsets: the persistent level each run settled on (deg / m).</p>")
    # each camera's history
    cameras = list(dict.fromkeys(e["camera"] for e in entries if e["camera"] is not None))
    history_html = []
    for i, camera in enumerate(cameras):
        own = [(run, run.summary["cameras"][camera]) for (log, cam), (run, _) in by_key.items() if cam == camera]
        plot, note = _history_plot(camera, history, own, config)
        history_html.append(f'<section class="history" id="history-{i}" data-camera="{html.escape(camera)}">'
                            f"<h3>{html.escape(camera)}</h3>"
                            + (_img(plot, f"history of {camera}") if plot else "")
                            + f'<p class="note">{html.escape(note)}</p></section>')
    sections = ""
    if config.fleet_sections:
        sections = "<h2>Cameras</h2>" + "".join(_camera_section(e["run"][0], e["camera"], e["anchor"], config)
                                                for e in entries if e["run"])
    logs = sorted({e["log"] for e in entries})
    body = (_legend() + "<h2>Fleet</h2>" + fleet_html + "<h2>History per camera</h2>" + "".join(history_html)
            + sections)
    subtitle = f"fleet {html.escape(str(folder))} · {len(entries)} camera row(s) of {len(logs)} log(s)"
    return _page("Fleet calibration report", subtitle, body)


def build_report(path: Path, config: ReportConfig | None = None) -> str:
    """The report of a run or fleet folder as one self-contained HTML page. Raises :class:`ReportError`."""
    config = config or ReportConfig()
    path = Path(path)
    kind = report_kind(path)
    return _run_page(path, config) if kind == "run" else _fleet_page(path, config)


def write_report(path: Path, out: Path, config: ReportConfig | None = None) -> Path:
    """Build the report of ``path`` and write it to ``out`` (atomically); returns ``out``."""
    from reco_monitor.outputs import atomic_write

    text = build_report(path, config)
    out = Path(out)
    atomic_write(out, lambda p: p.write_text(text, encoding="utf-8"))
    return out

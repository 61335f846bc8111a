"""One monitoring run over one log: model -> per-camera drift trackers -> Rerun -> result tables.

:func:`monitor_log` is what ``reco-monitor replay`` runs for each log. It streams the frames through the
model (:mod:`reco_monitor.replay`), feeds every camera's :class:`~reco_monitor.tracking.DriftTracker`,
streams images, detections, offsets, displacement maps and events to an optional
:class:`~reco_monitor.rerun_log.RerunLogger`, and returns a :class:`MonitorResult` that
:mod:`reco_monitor.outputs` writes to disk.

A calibration that changes mid-log is a real recalibration: that camera's tracker is finished and a new one
starts with a fresh reference (a new *segment*); the summary lists the changes.

The tracker is the same whichever estimator made the offsets (``ReplayOptions.estimator``: "reco",
"homography" or "fused"); it measures change against its reference level, so the homography's offsets from
the first frame and RECO's from the calibration need no conversion. The replay is given the tracker's
reference window (the fused estimator measures RECO's reference level and noise over it).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import pandas as pd
import torch

from reco.geometry import AXES, AXIS_UNITS, apply_offset, offset_from_display
from reco.model.reco import RECO
from reco.model.card import ImageAppearance, domain_for
from reco_monitor.baseline import calibration_fingerprint, utc_from_ns
from reco_monitor.calibration_check import AbsoluteCheckConfig, CalibrationCheck, check_calibration
from reco_monitor.displacement import DisplacementGrid, displacement_maps, gate_profile
from reco_monitor.logs.reader import LogFrame, LogReader
from reco_monitor.pipeline import SAMPLED_OUT
from reco_monitor.replay import DISPLAY_NAMES, FrameResult, LogRun, ReplayOptions, replay_frames
from reco_monitor.estimators import FusionConfig
from reco_monitor.tracking import (DriftTracker, TrackedEpisode, TrackerConfig, ground_displacement_basis,
                                   height_floor_m, tolerances_from_geometry)

__all__ = ["MonitorOptions", "CameraSegment", "MonitorResult", "monitor_log", "jitter_not_assessed"]


@dataclass
class MonitorOptions:
    replay: ReplayOptions = field(default_factory=ReplayOptions)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)  # its reference window applies to the replay too
    reference: dict[str, dict] | None = None  # camera -> DriftTracker.reference_level() of an earlier run
    #: A reco_monitor.baseline.Baseline: the cameras whose calibration it matches are measured against it (the
    #: estimators' references and levels, the tracker's reference), from the first frame; the others fall back
    #: to the in-log reference, which their summary says.
    baseline: object | None = None
    maps_every: int = 10  # displacement maps to Rerun every N frames per camera (0: never)
    ego_frame: str | None = None  # frame the extrinsics are composed from (logs.transforms); None: ego or common names
    calibration: AbsoluteCheckConfig = field(default_factory=AbsoluteCheckConfig)  # the model's absolute check


@dataclass
class CameraSegment:
    """One calibration of one camera and the tracker that watched it."""

    camera: str
    start_s: float
    K: np.ndarray
    T_nominal: np.ndarray
    image_size: tuple[int, int]
    tolerances: dict[str, float]
    tracker: DriftTracker
    end_s: float | None = None
    reference_source: str = "in-log"  # "baseline": measured against MonitorOptions.baseline
    baseline: object | None = None  # the reco_monitor.baseline.BaselineMatch used ("baseline"), else None
    baseline_fallback: str | None = None  # a baseline was given but does not apply: why
    track_spool: object | None = None  # reco_monitor.streaming.TrackSpool: the tracker's rows on disk (streamed)
    carrier: str = "fused"  # "fused": the homography's floors apply; "reco": RECO carries after a long gap
    homography_ok_s: float | None = None  # the homography's last ok frame (fused)

    def corrected_extrinsic(self, absolute_display: np.ndarray | None = None) -> np.ndarray:
        """The ego -> camera extrinsic that the evidence supports: the nominal one moved by the persistent
        offsets, plus ``absolute_display`` (6,) deg / m, how far off the calibration already was (the absolute
        check's axes that are off)."""
        level, _ = self.tracker.persistent_offset()
        level = np.asarray(level, dtype=np.float64)
        if absolute_display is not None:
            level = level + np.asarray(absolute_display, np.float64)
        offset = offset_from_display(torch.from_numpy(level))
        return apply_offset(torch.from_numpy(self.T_nominal), offset).numpy()


@dataclass
class MonitorResult:
    log: Path
    run: LogRun
    segments: dict[str, list[CameraSegment]]
    truth_episodes: pd.DataFrame
    regions: int
    reference_s: float
    rerun_warnings: list[str] = field(default_factory=list)
    damage: dict = field(default_factory=dict)  # what the reader lost to a damaged log (bytes, frames)
    calibration: dict[str, CalibrationCheck] = field(default_factory=dict)  # camera -> the absolute check
    min_frames: int = AbsoluteCheckConfig.min_frames  # processed frames a verdict needs
    baseline_given: bool = False  # MonitorOptions.baseline was set

    @property
    def cameras(self) -> list[str]:
        return list(self.run.cameras)

    def current(self, camera: str) -> CameraSegment | None:
        segs = self.segments.get(camera) or []
        return segs[-1] if segs else None

    def verdict(self, camera: str) -> str:
        """unknown | healthy | jitter | drift | miscalibrated.

        drift: the camera moved during the log and needs a recalibration; miscalibrated: it was already off its
        calibration when the log began (the absolute check); unknown: too few processed frames to say anything,
        or nothing would be found but some axis was measured on too few frames to call the camera healthy
        (``TrackerConfig.min_measured_share``; :meth:`verdict_reason` says why). No verdict without evidence.
        """
        if self.verdict_reason(camera) is not None:
            return "unknown"
        verdict = self.current(camera).tracker.verdict()
        if verdict != "drift" and self._check_is_off(camera):
            return "miscalibrated"
        return verdict

    def verdict_reason(self, camera: str) -> str | None:
        """Why the camera's verdict is unknown, or None when there is a verdict."""
        processed = self.run.cameras[camera].frames_processed if camera in self.run.cameras else 0
        if processed == 0:
            return "no frame was processed"
        seg = self.current(camera)
        if seg is None or processed < self.min_frames:
            return f"only {processed} processed frame(s); a verdict needs at least {self.min_frames}"
        if seg.tracker.verdict() == "unknown" and not self._check_is_off(camera):
            return seg.tracker.evidence_gap()  # an axis measured too rarely to call the camera healthy
        return None

    def _check_is_off(self, camera: str) -> bool:
        check = self.calibration.get(camera)
        return check is not None and check.status == "off"

    def needs_recalibration(self) -> list[str]:
        return [c for c in self.cameras if self.verdict(c) in ("drift", "miscalibrated")]

    def corrected_extrinsic(self, camera: str) -> np.ndarray:
        """The corrected ego -> camera extrinsic of a camera's current calibration: the in-log persistent offsets
        and, where the absolute check found the calibration off, those axes too."""
        check = self.calibration.get(camera)
        absolute = check.offset_display() if check is not None and check.status == "off" else None
        return self.current(camera).corrected_extrinsic(absolute)

    def episodes_frame(self) -> pd.DataFrame:
        return episodes_table((camera, seg.tracker) for camera, segs in self.segments.items() for seg in segs)

    def tracks_parts(self):
        """The tracks table in parts, in its order (camera by camera, segment by segment): the rows a segment's
        tracker handed to its spool (a block of 1024 frames at a time), then those it still holds."""
        for camera, segs in self.segments.items():
            for seg in segs:
                spooled = seg.track_spool.blocks() if seg.track_spool is not None else ()
                parts = itertools.chain((seg.tracker.tracks(rows) for rows in spooled), (seg.tracker.tracks(),))
                for t in parts:  # one at a time: a spooled log of hours is never in memory whole
                    if len(t):
                        t.insert(0, "camera", camera)
                        yield t

    def tracks_frame(self) -> pd.DataFrame:
        parts = list(self.tracks_parts())
        if not parts:
            return pd.DataFrame(columns=["camera", "t_s", "axis", "region", "value", "level", "transient",
                                         "reference"])
        return pd.concat(parts, ignore_index=True)

    def alerts(self) -> list[dict]:
        """Every alert in time order; a recalibrate alert carries the corrected extrinsic (4x4, ego -> camera)."""
        out = []
        for camera, segs in self.segments.items():
            check = self.calibration.get(camera)
            if check is not None and check.status == "off" and self.verdict_reason(camera) is None:
                out.append(_calibration_alert(camera, check, segs[-1].start_s + self.reference_s,
                                              self.corrected_extrinsic(camera)))
            for seg in segs:
                corrected = self.corrected_extrinsic(camera) if seg is segs[-1] else seg.corrected_extrinsic()
                for a in seg.tracker.alerts:
                    item = {"t_s": a.t_s, "camera": camera, "severity": a.severity, "axis": a.axis,
                            "magnitude": a.magnitude, "unit": a.unit, "message": a.message}
                    if a.severity == "recalibrate":
                        item["corrected_extrinsic"] = corrected.tolist()
                    out.append(item)
        return sorted(out, key=lambda a: (a["t_s"], a["camera"]))


def episodes_table(trackers: Iterable[tuple[str, DriftTracker]]) -> pd.DataFrame:
    """The rows of episodes.csv: every episode of each (camera, tracker), by camera, start and axis."""
    rows = []
    for camera, tracker in trackers:
        for ep in tracker.episodes:
            rows.append({"camera": camera, "kind": ep.kind, "axis": ep.axis, "region": ep.region,
                         "start_s": ep.start_s, "end_s": ep.end_s, "peak": ep.peak, "level": ep.level,
                         "confidence": ep.confidence, "confirmed_s": ep.confirmed_s, "unit": AXIS_UNITS[ep.axis]})
    columns = ["camera", "kind", "axis", "region", "start_s", "end_s", "peak", "level", "confidence",
               "confirmed_s", "unit"]
    frame = pd.DataFrame.from_records(rows, columns=columns)
    return frame.sort_values(["camera", "start_s", "axis"], kind="stable").reset_index(drop=True)


def _calibration_alert(camera: str, check: CalibrationCheck, t_s: float, corrected: np.ndarray) -> dict:
    """The recalibrate alert of a camera whose calibration the absolute check found off."""
    parts = [f"{name} {a.value:+.2f} ± {a.sigma:.2f}" for name, a in check.axes.items() if a.status == "off"]
    worst = max(check.off_axes, key=lambda n: abs(check.axes[n].value) / check.axes[n].tolerance)
    axis, unit = worst.rsplit("_", 1)
    return {"t_s": t_s, "camera": camera, "severity": "recalibrate", "axis": axis,
            "magnitude": check.axes[worst].value, "unit": unit,
            "message": f"{camera} is off its calibration since the log began (the model's absolute check): "
                       + ", ".join(parts),
            "corrected_extrinsic": corrected.tolist()}


def _truth_episode_rows(camera: str, frame: LogFrame, seen: set) -> list[dict]:
    rows = []
    for ep in frame.episodes:
        key = (camera, ep.kind, ep.axis, ep.start_s, ep.source)
        if key not in seen:
            seen.add(key)
            rows.append({"camera": camera, "kind": ep.kind, "axis": ep.axis, "start_s": ep.start_s,
                         "end_s": ep.end_s, "source": ep.source, "amplitude": ep.amplitude})
    return rows


class _Monitor:
    """The per-frame callback of a run: trackers, truth episodes and Rerun."""

    def __init__(self, model: RECO, options: MonitorOptions, reader: LogReader, rerun, reference_s: float,
                 baseline_matches: dict | None = None, track_spool_dir: Path | None = None):
        self.model = model
        self.baseline_matches = baseline_matches  # camera -> reco_monitor.baseline.BaselineMatch
        self.track_spool_dir = track_spool_dir
        self.options = options
        self.rerun = rerun
        self.reference_s = reference_s
        self.segments: dict[str, list[CameraSegment]] = {}
        self.truth_rows: list[dict] = []
        self._truth_seen: set = set()
        self._alerts_sent: dict[int, int] = {}
        self._frames_logged: dict[str, int] = {}
        self.variant = options.replay.variant or model.cfg.variant
        self.grid = DisplacementGrid()
        self._gate_ranges = np.linspace(0.0, float(model.cfg.bev_x_m[1]), 141)

    def _segment(self, result: FrameResult, frame: LogFrame) -> CameraSegment:
        segs = self.segments.setdefault(result.camera, [])
        seg = segs[-1] if segs else None
        if seg is not None and np.allclose(seg.T_nominal, frame.T_nominal, atol=1e-9) and \
                np.allclose(seg.K, frame.K, atol=1e-9):
            return seg
        if seg is not None:  # a recalibration: the old reference no longer applies
            seg.tracker.finish(result.t_s)
            seg.end_s = result.t_s
            if self.rerun is not None:
                self.rerun.log_event(result.camera, result.t_s, "WARN",
                                     f"calibration changed at {result.t_s:.1f} s: tracking restarts with a new "
                                     "reference")
        # the floors of the estimator that carries each axis (the homography's in "fused" while it measures)
        tolerances = tolerances_from_geometry(frame.K, frame.T_nominal, frame.image_size,
                                              self.options.tracker.displacement_m, self.options.tracker.range_m,
                                              min_height_m=height_floor_m(self.options.replay.estimator))
        tolerances.update(self.options.tracker.tolerance_overrides)
        cfg = self.options.tracker
        reference = None
        if not segs and self.options.reference:  # an earlier run's reference applies to the first calibration
            reference = self.options.reference.get(result.camera)
        cb, fallback = None, None
        if self.baseline_matches is not None:
            match = self.baseline_matches.get(result.camera)
            cb = None if match is None else match.applies(frame.K, frame.T_nominal, frame.image_size)
            if cb is None:
                fallback = (match.reason if match is not None and match.reason else
                            self.options.baseline.for_camera(result.camera, frame.K, frame.T_nominal,
                                                             frame.image_size)[1])
        if cb is not None:
            # the classical estimators measure from the baseline already (reco_monitor.replay); RECO alone is
            # measured from the calibration, so its reference is the baseline's model level
            reference = (dict(cb.model_level) if self.options.replay.estimator == "reco"
                         else {r: {a: 0.0 for a in AXES} for r in ("near", "far", "both")})
            sigma = self.baseline_matches[result.camera].reference_sigma()
            if sigma is not None:  # how well this log was tied to the baseline's keyframes
                reference["sigma"] = sigma
        cfg = dataclasses.replace(cfg, reference_s=self.reference_s)
        basis = ground_displacement_basis(frame.K, frame.T_nominal, frame.image_size, self.options.tracker.range_m)
        tracker = DriftTracker(cfg, tolerances, reference, displacement_basis=basis)
        seg = CameraSegment(result.camera, result.t_s, frame.K.copy(), frame.T_nominal.copy(), frame.image_size,
                            tolerances, tracker, reference_source="in-log" if cb is None else "baseline",
                            baseline=None if cb is None else self.baseline_matches[result.camera],
                            baseline_fallback=fallback)
        if self.track_spool_dir is not None:
            from reco_monitor.streaming import TrackSpool

            n = sum(len(v) for v in self.segments.values())
            seg.track_spool = TrackSpool(Path(self.track_spool_dir) / f"tracks-{n:05d}.f64")
        segs.append(seg)
        if self.rerun is not None:
            self.rerun.log_camera(result.camera, frame.K, frame.T_nominal, frame.image_size)
        return seg

    def _carrier(self, seg: CameraSegment, result: FrameResult) -> None:
        """The fused estimator hands an axis to RECO after ``disagreement_max_age_s`` without a homography
        measurement (the whole segment so far, or since its last ok frame): from then on RECO's height floor
        applies, and the homography's again once it measures."""
        if self.options.replay.estimator != "fused":
            return
        fusion = self.options.replay.fusion or FusionConfig()
        if result.estimator_status == "ok":
            seg.homography_ok_s = result.t_s
        since = seg.homography_ok_s if seg.homography_ok_s is not None else seg.start_s
        carrier = "reco" if result.t_s - since >= fusion.disagreement_max_age_s else "fused"
        if carrier != seg.carrier:
            seg.carrier = carrier
            tol = tolerances_from_geometry(seg.K, seg.T_nominal, seg.image_size, self.options.tracker.displacement_m,
                                           self.options.tracker.range_m, min_height_m=height_floor_m(carrier))
            seg.tracker.set_tolerances({"tz": tol["tz"]})
            seg.tolerances = dict(seg.tracker.tolerances)

    def __call__(self, result: FrameResult, frame: LogFrame) -> None:
        if frame.truth is not None:
            self.truth_rows += _truth_episode_rows(result.camera, frame, self._truth_seen)
        if result.status != "ok":
            if self.rerun is not None and result.status != SAMPLED_OUT:  # left out on purpose: no event
                self.rerun.log_event(result.camera, result.t_s, "WARN", f"frame {result.frame} skipped: "
                                     f"{result.status}")
            return
        seg = self._segment(result, frame)
        tracker = seg.tracker
        self._carrier(seg, result)
        tracker.update(result.t_s, result.near, result.far)
        if seg.track_spool is not None:
            seg.track_spool.take(tracker)
        if self.rerun is None:
            return
        current = tracker.current_level()
        level = None if current is None else current["both"]
        truth_boxes = None
        if frame.truth is not None and frame.truth.boxes is not None:
            truth_boxes = frame.truth.boxes.get("boxes_3d")
        image, media_type = frame.display_image()  # with a lens: undistorted, as the model and the overlay see it
        self.rerun.log_frame(result.camera, result.frame, result.t_s, image, media_type, frame.K, frame.T_nominal,
                             frame.image_size, result.near, result.far, result.boundaries_m, result.detections,
                             result.truth, truth_boxes, level, result.model_near, result.model_far)
        n = self._frames_logged.get(result.camera, 0)
        self._frames_logged[result.camera] = n + 1
        if self.options.maps_every and n % self.options.maps_every == 0:
            # the maps show the model's compensation (its own offsets, whichever estimator feeds the tracker)
            comp_near, comp_far = ((result.near, result.far) if result.model_near is None
                                   else (result.model_near, result.model_far))
            maps = displacement_maps(frame.K, frame.T_nominal, frame.image_size, comp_near, comp_far,
                                     result.boundaries_m, self.model.cfg.tau_m, self.variant, result.truth,
                                     self.grid)
            self.rerun.log_maps(result.camera, result.frame, result.t_s, maps, self.grid)
            weights = gate_profile(result.boundaries_m, self.model.cfg.tau_m, self.variant, self._gate_ranges)
            self.rerun.log_gate_profile(result.camera, result.frame, result.t_s, self._gate_ranges, weights)
        self._send_new_alerts(result.camera, tracker)

    def _send_new_alerts(self, camera: str, tracker: DriftTracker) -> None:
        """Log to Rerun the tracker's alerts that have not been logged yet."""
        sent = self._alerts_sent.get(id(tracker), 0)
        for alert in tracker.alerts[sent:]:
            level_name = "ERROR" if alert.severity == "recalibrate" else "WARN"
            self.rerun.log_event(camera, alert.t_s, level_name, f"{alert.severity}: {alert.message}")
        self._alerts_sent[id(tracker)] = len(tracker.alerts)

    def _send_spans(self, camera: str, segs: list[CameraSegment], duration_s: float) -> None:
        """Log to Rerun, per calibration segment, the tolerance band (the "both" reference +- its persistent
        threshold) and the episodes as spans at reference + level; then the camera's verdict."""
        for seg in segs:
            end_s = seg.end_s if seg.end_s is not None else duration_s
            ref = seg.tracker.reference_level()["both"]
            reference = np.array([ref[a] for a in AXES])
            self.rerun.log_tolerance_band(camera, seg.start_s, end_s, reference,
                                          seg.tracker.thresholds()["persistent"][2])
            for ep in seg.tracker.episodes:
                value = ref[ep.axis] + (ep.level if ep.kind == "persistent" else 0.0)
                self.rerun.log_episode(camera, ep.kind, ep.axis, ep.start_s,
                                       end_s if ep.end_s is None else ep.end_s, value)
        tracker = segs[-1].tracker
        persistent = [e for e in tracker.episodes if e.kind == "persistent"]
        lines = [f"{e.axis} ({e.region}) from {e.start_s:.1f} s: level {e.level:+.2f} {AXIS_UNITS[e.axis]}"
                 for e in persistent]
        transients = sum(e.kind == "transient" for e in tracker.episodes)
        lines.append(f"{transients} transient episode(s); {len(segs) - 1} recalibration(s)")
        verdict = tracker.verdict()
        if verdict == "unknown":
            lines.append(tracker.evidence_gap())
        self.rerun.log_verdict(camera, verdict, lines)

    def finish(self, duration_s: float) -> None:
        for camera, segs in self.segments.items():
            if segs:
                seg = segs[-1]
                seg.tracker.finish(duration_s)
                if self.rerun is not None:
                    self._send_new_alerts(camera, seg.tracker)
                    self._send_spans(camera, segs, duration_s)
                    for ep in seg.tracker.episodes:
                        end = "ongoing" if ep.end_s is None else f"{ep.end_s:.1f} s"
                        self.rerun.log_event(camera, ep.start_s, "WARN" if ep.kind == "persistent" else "INFO",
                                             f"{ep.kind} episode on {ep.axis} ({ep.region}): {ep.start_s:.1f} s .. "
                                             f"{end}, peak {ep.peak:.2f} {AXIS_UNITS[ep.axis]}, level "
                                             f"{ep.level:+.2f} {AXIS_UNITS[ep.axis]}")


def monitor_log(
    reader: LogReader,
    model: RECO,
    options: MonitorOptions,
    rerun=None,
    on_progress: Callable[[int, int | None], None] | None = None,
    precomputed: dict | None = None,
    rows: list | None = None,
    track_spool_dir: Path | None = None,
    state=None,
) -> MonitorResult:
    """Replay one opened log through ``model`` and the drift trackers; ``rerun`` is an optional RerunLogger.

    ``precomputed``, ``rows`` and ``state``: see :func:`reco_monitor.replay.replay_frames` (resuming
    interrupted runs).
    ``track_spool_dir``: the trackers' per-frame rows go to files there as they fill (``CameraSegment.
    track_spool``, :mod:`reco_monitor.streaming`) instead of staying in memory; None keeps them in memory.
    """
    reference_s = options.tracker.reference_window(reader.duration_s)  # once per run: trackers and replay
    matches = None
    if options.baseline is not None:  # which cameras it applies to, tied to this log's images, before the replay
        from reco_monitor.baseline import match_baseline

        matches = match_baseline(reader, options.baseline, tuple(model.cfg.image_size), options.replay.estimator,
                                 options.replay.homography)
    monitor = _Monitor(model, options, reader, rerun, reference_s, matches, track_spool_dir)
    if rerun is not None:
        rerun.send_blueprint([c.name for c in reader.cameras])
    run = replay_frames(reader, model, options.replay, monitor, on_progress, precomputed, rows,
                        reference_s=reference_s, baseline=matches, state=state)
    monitor.finish(max(run.duration_s, run.latest_t_s()))
    truth = pd.DataFrame.from_records(monitor.truth_rows, columns=["camera", "kind", "axis", "start_s", "end_s",
                                                                   "source", "amplitude"])
    damage = {"damaged": bool(reader.damaged), "lost_bytes": reader.lost_bytes, "lost_frames": reader.lost_frames,
              "undecodable_messages": int(getattr(reader, "undecodable_messages", 0))}
    checks = {camera: _absolute_check(run, segs[-1], reference_s, getattr(model, "card", None),
                                      options.calibration)
              for camera, segs in monitor.segments.items() if segs}
    if rerun is not None:
        for camera, check in checks.items():
            text = ", ".join(f"{n} {a.status}" + ("" if a.value is None or a.sigma is None else
                                                  f" ({a.value:+.2f} ± {a.sigma:.2f})") for n, a in check.axes.items())
            rerun.log_event(camera, monitor.segments[camera][-1].start_s + reference_s,
                            "ERROR" if check.status == "off" else "INFO", f"calibration check: {check.status}: {text}")
    return MonitorResult(Path(reader.path), run, monitor.segments, truth, int(model.cfg.regions), reference_s,
                         list(getattr(rerun, "warnings", []) or []), damage, checks, options.calibration.min_frames,
                         options.baseline is not None)


def _absolute_check(run: LogRun, seg: CameraSegment, reference_s: float, card: dict | None,
                    config: AbsoluteCheckConfig) -> CalibrationCheck:
    """The absolute check of one camera's current calibration over its reference window: RECO's own offsets
    (the mean of near and far), as the model read them from the calibration."""
    near, far = run.model_offsets(seg.camera, seg.start_s, seg.start_s + reference_s)
    cam = run.cameras.get(seg.camera)
    colours = [s[1:] for s in (cam.appearance if cam is not None else [])
               if seg.start_s <= s[0] < seg.start_s + reference_s]
    appearance = ImageAppearance.median_of(np.array(colours)) if colours else None
    return check_calibration(0.5 * (near + far), seg.tolerances,
                             domain_for(card, seg.K, seg.T_nominal, seg.image_size, appearance), config)


def _model_reference(run: LogRun, camera: str, start_s: float, reference_s: float) -> dict | None:
    """RECO's own reference levels (medians of its near/far offsets over the reference window of the camera's
    calibration starting at ``start_s``), in the form ``DriftTracker(reference=...)`` takes; None without any."""
    near, far = run.model_offsets(camera, start_s, start_s + reference_s)
    if not len(near):
        return None
    levels = {"near": np.nanmedian(near, axis=0), "far": np.nanmedian(far, axis=0),
              "both": np.nanmedian(0.5 * (near + far), axis=0)}
    return {region: {axis: float(v[a]) for a, axis in enumerate(AXES)} for region, v in levels.items()}


def jitter_not_assessed(sample_hz: float) -> str:
    """What a sampled replay's summary says of jitter: transient detection needs the full frame rate (a
    shake of a second or two falls between samples), so a sampled replay reports no jitter RMS and no calm."""
    return f"not assessed at {sample_hz:g} Hz"


def summary_dict(result: MonitorResult) -> dict:
    """summary.json: per camera frame counts, verdict, jitter RMS, persistent offsets with uncertainty, onset."""
    run = result.run
    cameras = {}
    for name, cam in run.cameras.items():
        seg = result.current(name)
        entry: dict = {
            "frames_total": cam.frames_total,
            "frames_processed": cam.frames_processed,
            "frames_skipped": sum(cam.skipped.values()),
            "skipped_by_reason": dict(sorted(cam.skipped.items())),
            "duration_s": run.duration_s,
            "verdict": result.verdict(name),
            "verdict_reason": result.verdict_reason(name),
            "calibration_changes_s": cam.calibration_changes,
            "reference_s": result.reference_s,
        }
        if run.sample_hz is not None:  # a sampled replay: its frames apart, and transients not assessed
            entry["frames_sampled_out"] = cam.sampled_out
            entry["jitter"] = jitter_not_assessed(run.sample_hz)
        if seg is not None:
            level, sigma = seg.tracker.persistent_offset()
            rms = seg.tracker.jitter_rms()
            jitter = {"jitter_rms": {n: float(v) for n, v in zip(DISPLAY_NAMES, rms)}} if run.sample_hz is None else {}
            persistent = [e for e in seg.tracker.episodes if e.kind == "persistent"]
            onset = min((e.start_s for e in persistent), default=None)
            entry.update({
                **jitter,  # a sampled replay has no jitter RMS (see jitter_not_assessed)
                "persistent_offset": {n: float(v) for n, v in zip(DISPLAY_NAMES, level)},
                "persistent_offset_sigma": {n: float(v) for n, v in zip(DISPLAY_NAMES, sigma)},
                "onset_s": onset,
                "drift_axes": sorted({e.axis for e in persistent}, key=AXES.index),
                "transient_episodes": sum(e.kind == "transient" for e in seg.tracker.episodes),
                "tolerances": {f"{a}_{AXIS_UNITS[a]}": float(seg.tolerances[a]) for a in AXES},
                "nominal_extrinsic": seg.T_nominal.tolist(),
                "calibration_fingerprint": calibration_fingerprint(seg.K, seg.T_nominal, seg.image_size),
                "reference_source": seg.reference_source,
                "reference": seg.tracker.reference_level(),
                "coverage": seg.tracker.coverage(),
            })
            if seg.baseline is not None:
                entry["baseline"] = seg.baseline.info()
            elif result.baseline_given:
                entry["baseline_fallback"] = seg.baseline_fallback
            if run.estimator != "reco":  # what a later --reference run (on the model alone) must start from
                entry["model_reference"] = _model_reference(run, name, seg.start_s, result.reference_s)
            check = result.calibration.get(name)
            if check is not None:
                entry["calibration"] = check.to_dict()
            if entry["verdict"] in ("drift", "miscalibrated"):
                entry["corrected_extrinsic"] = result.corrected_extrinsic(name).tolist()
        cameras[name] = entry
    return {
        "log": str(result.log),
        "start_utc": utc_from_ns(run.start_ns),  # the log's wall clock
        "end_utc": utc_from_ns(run.end_ns),
        "duration_s": run.duration_s,
        "seconds": run.seconds,
        "frames_per_s": (sum(c.frames_total for c in run.cameras.values()) / run.seconds) if run.seconds else None,
        "model_frames_per_s": None if math.isnan(run.model_fps) else run.model_fps,
        "warnings": run.warnings + result.rerun_warnings,
        "damage": result.damage,
        "has_ground_truth": run.has_ground_truth,
        "estimator": run.estimator,
        "estimator_seconds": run.estimator_seconds,  # in the homography and the fusion (0 for reco)
        **({} if run.sample_hz is None else {"sample_hz": run.sample_hz}),
        "cameras": cameras,
    }

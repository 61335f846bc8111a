"""Taking baselines from logs (``reco-monitor baseline create``): each log is replayed, then keyframes chosen.

What a baseline holds, its files and how a replay measures against it: :mod:`reco_monitor.baseline`. This
module sits above :mod:`reco_monitor.monitor` (it replays the logs), which uses :mod:`reco_monitor.baseline`.
The library never prints.
"""

from __future__ import annotations

import datetime
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from reco.geometry import AXES
from reco_monitor.baseline import (KEYFRAME_DIR, Baseline, CameraBaseline, Keyframe, calibration_fingerprint)
from reco_monitor.names import safe_file_name

__all__ = ["BaselineConfig", "create_baseline", "next_epoch"]

_REGIONS = ("near", "far", "both")


@dataclass(frozen=True)
class BaselineConfig:
    keyframes: int = 3  # one per equal slice of the log
    candidates_per_slice: int = 4  # frames tried per slice (decoded and described)
    episode_margin_s: float = 1.0  # candidates keep this far from any episode
    level_window_s: float = 1.0  # a keyframe's pose: the homography's median within this of it


def create_baseline(logs: Sequence[str | Path], model, options=None, config: BaselineConfig | None = None,
                    existing: Baseline | None = None, on_progress=None) -> tuple[Baseline, dict[str, dict]]:
    """Baselines of every camera in ``logs``: each camera from the earliest log (by start time) it is in.

    Each log is replayed once with the homography estimator against its first frame (RECO's offsets beside
    it), which gives the levels, the episodes to keep the keyframes away from, and the detections that mask
    moving objects; the chosen keyframes are then decoded again. ``existing``: a baseline to extend; a camera
    whose fingerprint differs from its entry there gets the next epoch (the old one listed in
    ``previous_epochs``), one with the same fingerprint keeps its epoch and is retaken.
    Returns ``(baseline, summaries)``: the log path -> the in-log replay's summary dictionary.
    """
    import dataclasses

    from reco_monitor.logs import open_log
    from reco_monitor.monitor import MonitorOptions, monitor_log, summary_dict

    config = config or BaselineConfig()
    options = options or MonitorOptions()
    options = dataclasses.replace(options, replay=dataclasses.replace(options.replay, estimator="homography"),
                                  reference=None, baseline=None, maps_every=0)
    opened = []
    for log in map(Path, logs):
        reader = open_log(log, options.replay.camera, options.replay.topic, options.replay.start_s,
                          options.replay.end_s, ego_frame=options.ego_frame)
        opened.append((reader.start_ns, str(log), log))
    baseline = Baseline(dict(existing.cameras) if existing is not None else {})
    taken: set[str] = set()
    summaries = {}
    for _, _, log in sorted(opened):
        reader = open_log(log, options.replay.camera, options.replay.topic, options.replay.start_s,
                          options.replay.end_s, ego_frame=options.ego_frame)
        result = monitor_log(reader, model, options, on_progress=on_progress)
        summary = summary_dict(result)
        summaries[str(log)] = summary
        for camera in result.cameras:
            if camera in taken or result.current(camera) is None:
                continue
            cb = _camera_baseline(log, camera, result, summary, model, options, config)
            if cb is None:
                continue
            baseline.cameras[camera] = next_epoch(baseline.cameras.get(camera), cb)
            taken.add(camera)
    return baseline, summaries


def next_epoch(old: CameraBaseline | None, new: CameraBaseline) -> CameraBaseline:
    """``new`` numbered after the camera's ``old`` baseline: the same fingerprint keeps its epoch (a retake),
    another one (the camera was recalibrated) is the next epoch, the old one listed in ``previous_epochs``."""
    if old is None:
        return new
    if old.fingerprint == new.fingerprint:
        new.epoch, new.previous_epochs = old.epoch, list(old.previous_epochs)
    else:
        new.epoch = old.epoch + 1
        new.previous_epochs = [*old.previous_epochs, {
            "epoch": old.epoch, "fingerprint": old.fingerprint, "source_log": old.source_log,
            "source_start_utc": old.source_start_utc, "created_utc": old.created_utc}]
    return new


def _camera_baseline(log: Path, camera: str, result, summary: dict, model, options, config: BaselineConfig
                     ) -> CameraBaseline | None:
    from reco_monitor.estimators import FusionConfig, HomographyConfig, HomographyEstimator
    from reco_monitor.estimators.fused import finite_medians
    from reco_monitor.estimators.masks import detection_boxes_2d
    from reco_monitor.logs import open_log
    from reco_monitor.pipeline import PipelineConfig, _prepare

    seg = result.current(camera)
    rows = [r for r in result.run.rows if r.camera == camera and r.status == "ok"
            and r.t_s >= seg.start_s and r.model_near is not None]  # the camera's current calibration
    if not rows:
        return None
    model_near = np.stack([r.model_near for r in rows])
    model_far = np.stack([r.model_far for r in rows])
    levels = {"near": finite_medians(model_near), "far": finite_medians(model_far),
              "both": finite_medians(0.5 * (model_near + model_far))}
    t = np.array([r.t_s for r in rows])
    hom = np.stack([r.near if r.estimator_status == "ok" else np.full(6, np.nan) for r in rows])
    hom_level = finite_medians(hom)
    busy = [(e.start_s, math.inf if e.end_s is None else e.end_s) for e in seg.tracker.episodes]
    calm = [i for i, r in enumerate(rows) if r.estimator_status == "ok" and not any(
        a - config.episode_margin_s <= r.t_s <= b + config.episode_margin_s for a, b in busy)]
    if not calm:
        calm = [i for i, r in enumerate(rows) if r.estimator_status == "ok"]
    if not calm:  # the homography never measured this camera: no scene to keep
        return None
    # candidates: per equal time slice of the calm frames, a few evenly spaced ones
    t0, t1 = t[calm[0]], t[calm[-1]]
    edges = np.linspace(t0, t1 + 1e-9, config.keyframes + 1)
    slices = []
    for k in range(config.keyframes):
        members = [i for i in calm if edges[k] <= t[i] < edges[k + 1]]
        if members:
            pick = np.unique(np.linspace(0, len(members) - 1, config.candidates_per_slice).round().astype(int))
            slices.append([members[j] for j in pick])
    wanted = {rows[i].frame: i for s in slices for i in s}
    hcfg = options.replay.homography or HomographyConfig()
    fcfg = options.replay.fusion or FusionConfig()
    target = tuple(model.cfg.image_size)
    images: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]] = {}
    reader = open_log(log, camera, None, options.replay.start_s, options.replay.end_s, ego_frame=options.ego_frame)
    for frame in reader.iter_frames():
        if frame.camera != camera or frame.index not in wanted:
            continue
        p = _prepare(frame, target, frozenset(), PipelineConfig.reduced_decode_slack)
        if p.status != "ok":
            continue
        row = rows[wanted[frame.index]]
        size = (p.image.shape[1], p.image.shape[0])
        boxes = detection_boxes_2d(row.detections, p.K, frame.T_nominal, size, fcfg.max_mask_fraction,
                                   hcfg.box_padding_px, hcfg.box_padding_frac)
        est = HomographyEstimator(hcfg)
        try:
            est.set_reference(p.image, p.K, frame.T_nominal, boxes)
        except ValueError:  # too little static texture
            continue
        images[frame.index] = (p.image, p.K.copy(), frame.T_nominal.copy(), boxes, est.reference_features)
    keyframes = []
    safe = safe_file_name(camera)
    for members in slices:
        scored = [(images[rows[i].frame][4], -i, i) for i in members if rows[i].frame in images]
        if not scored:
            continue
        _, _, i = max(scored)
        image, K, T, boxes, features = images[rows[i].frame]
        near_t = np.abs(t - t[i]) <= config.level_window_s
        pose = finite_medians(hom[near_t])
        level = np.where(np.isfinite(hom_level - pose), hom_level - pose, 0.0)
        keyframes.append(Keyframe(f"{KEYFRAME_DIR}/{safe}-{len(keyframes)}.png", float(t[i]), K, T, boxes,
                                  int(features), level, image))
    if not keyframes:
        return None
    start_utc, end_utc = summary.get("start_utc"), summary.get("end_utc")
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    return CameraBaseline(
        camera=camera, fingerprint=calibration_fingerprint(seg.K, seg.T_nominal, seg.image_size), K=seg.K.copy(),
        T_nominal=seg.T_nominal.copy(), image_size=tuple(int(s) for s in seg.image_size), source_log=str(log),
        source_start_utc=start_utc, source_end_utc=end_utc, created_utc=now, source_verdict=result.verdict(camera),
        model_level={r: {a: float(levels[r][k]) for k, a in enumerate(AXES)} for r in _REGIONS},
        keyframes=keyframes)



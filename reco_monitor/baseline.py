"""Baselines: what later audits of a camera compare against, taken from an earlier (healthy) log.

Per camera - identified by its frame id, its calibration by :func:`calibration_fingerprint` (a hash of the
nominal K, T and image size, rounded) - a :class:`CameraBaseline` holds

* a few **keyframes**: network-size images of the static scene from the log, chosen for texture (keypoints on
  static structure, moving objects masked by RECO's detections) and spread over the log (one per equal slice
  of it, from frames outside any episode), each with its intrinsics, extrinsic and the 2D boxes masked;
* the **levels** of each estimator over the log: RECO's own offsets (median near, far and both; display units)
  and, per keyframe, the homography's reading of the log's level pose against that keyframe (how far the
  keyframe's frame sat from the log's median pose; about 0 for a still camera);
* the nominal extrinsic, the log it came from, its start and end time, the verdict of that log, and the
  baseline **epoch**: 1 for a camera's first baseline, one more each time the camera's nominal calibration
  changed (it was recalibrated; the earlier epochs are listed in ``previous_epochs``).

Taking a baseline from a log (which replays it) is :func:`reco_monitor.baseline_create.create_baseline`.
``replay --baseline DIR`` measures each frame against it (:mod:`reco_monitor.monitor`): the homography's
reference is the stored keyframe that matches the first frames best, RECO's offsets are taken relative to the
baseline's model level, and the tracker's reference is the baseline itself, so a change between the two logs
is a persistent offset from the first frame. A camera without a baseline, or whose calibration fingerprint
differs from its baseline's, falls back to the in-log reference (and the model's absolute check), and the
summary says so.

On disk (:func:`save_baseline` / :func:`load_baseline`): a folder with ``baseline.json`` (``schema_version``
:data:`SCHEMA_VERSION`, ``cameras``: frame id -> entry) and ``keyframes/<safe camera name>-<i>.png`` (names
made safe by :mod:`reco_monitor.names`: frame ids come from strangers). Loading validates everything (one-line
:class:`BaselineError` naming the file and what is wrong) and never unpickles. The library never prints.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from reco.geometry import AXES

__all__ = ["SCHEMA_VERSION", "BASELINE_FILE", "KEYFRAME_DIR", "BaselineError", "Keyframe", "CameraBaseline",
           "Baseline", "BaselineMatch", "match_baseline", "calibration_fingerprint", "save_baseline",
           "load_baseline", "utc_from_ns"]

SCHEMA_VERSION = 1
BASELINE_FILE = "baseline.json"
KEYFRAME_DIR = "keyframes"
_REGIONS = ("near", "far", "both")


class BaselineError(ValueError):
    """A baseline that cannot be made or read; the message is one line naming the file and the problem."""


def utc_from_ns(t_ns: int | None) -> str | None:
    """An MCAP log time (ns since the epoch) as ISO 8601 UTC to the microsecond (``2026-12-14T07:30:00Z``, as
    summary.json writes it), None for None."""
    if t_ns is None:
        return None
    when = datetime.datetime(1970, 1, 1, tzinfo=datetime.timezone.utc) + datetime.timedelta(microseconds=int(t_ns) // 1000)
    return when.isoformat().replace("+00:00", "Z")


def calibration_fingerprint(K: np.ndarray, T: np.ndarray, image_size: Sequence[int]) -> str:
    """16 hex digits of a SHA-256 over the nominal calibration, rounded (K to 1e-3 px, T to 1e-6) so that
    the float noise of a re-encoded calibration does not start a new epoch while any real recalibration does."""
    K = np.round(np.asarray(K, np.float64), 3) + 0.0  # + 0.0: no negative zero
    T = np.round(np.asarray(T, np.float64), 6) + 0.0
    text = json.dumps({"K": K.tolist(), "T": T.tolist(), "size": [int(s) for s in image_size]}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class Keyframe:
    """One stored reference image of the static scene (network size) and what it was taken with."""

    file: str  # relative to the baseline folder
    t_s: float  # seconds from its log's start
    K: np.ndarray  # (3, 3) intrinsics of ``image``
    T: np.ndarray  # (4, 4) ego -> camera extrinsic (the nominal one of its log)
    boxes_2d: np.ndarray  # (N, 4) moving objects masked (x1, y1, x2, y2 pixels of ``image``)
    features: int  # keypoints on static structure
    level: np.ndarray  # (6,) display units: the log's level pose as the homography reads it against this keyframe
    image: np.ndarray | None = field(default=None, repr=False)  # (H, W, 3) uint8 RGB


@dataclass
class CameraBaseline:
    camera: str
    fingerprint: str
    K: np.ndarray  # (3, 3) the log's intrinsics at ``image_size``
    T_nominal: np.ndarray  # (4, 4)
    image_size: tuple[int, int]
    source_log: str
    source_start_utc: str | None
    source_end_utc: str | None
    created_utc: str
    source_verdict: str
    model_level: dict[str, dict[str, float]]  # "near" | "far" | "both" -> axis -> value (display units)
    keyframes: list[Keyframe]
    epoch: int = 1
    previous_epochs: list[dict] = field(default_factory=list)  # fingerprint, source_log, source_start_utc, epoch

    def matches(self, K: np.ndarray, T: np.ndarray, image_size: Sequence[int]) -> bool:
        """Whether a log's calibration is this baseline's (the same fingerprint)."""
        return calibration_fingerprint(K, T, image_size) == self.fingerprint

    def model_level_array(self) -> np.ndarray:
        """(12,) RECO's near then far level (display units), as the fused estimator orders its channels."""
        return np.array([self.model_level[r][a] for r in ("near", "far") for a in AXES], np.float64)

    def info(self) -> dict:
        """What a replay's summary.json says of the baseline it used."""
        return {"epoch": self.epoch, "fingerprint": self.fingerprint, "source_log": self.source_log,
                "source_start_utc": self.source_start_utc, "source_end_utc": self.source_end_utc,
                "keyframes": len(self.keyframes)}


@dataclass
class Baseline:
    cameras: dict[str, CameraBaseline] = field(default_factory=dict)
    path: Path | None = None

    def for_camera(self, camera: str, K: np.ndarray | None, T: np.ndarray | None,
                   image_size: Sequence[int] | None) -> tuple[CameraBaseline | None, str | None]:
        """``(the camera's baseline, None)`` when it applies to this calibration, else ``(None, why not)``."""
        cb = self.cameras.get(camera)
        if cb is None:
            return None, "no baseline for this camera: measured against the log's own first window"
        if K is None or T is None or image_size is None or not cb.matches(K, T, image_size):
            return None, (f"recalibrated: the nominal calibration differs from the baseline's (epoch {cb.epoch}); "
                          f"a new baseline epoch starts, measured against the log's own first window")
        return cb, None


@dataclass
class BaselineMatch:
    """How one camera of a log relates to its baseline (:func:`match_baseline`).

    ``baseline`` the camera's baseline when it applies, else None and ``reason`` says why (the summary's
    ``baseline_fallback``). ``hom_level`` (6,) display units: what this log's homography, against its own first
    usable frame, reads at the baseline's level pose (NaN on an axis no match measured; None for RECO alone);
    ``matched`` of ``tried`` (frame, keyframe) pairs gave it.
    """

    camera: str
    baseline: CameraBaseline | None
    reason: str | None = None
    hom_level: np.ndarray | None = None
    hom_level_sigma: np.ndarray | None = None  # (6,) its 1-sigma (the pairs' spread over their number)
    matched: int = 0
    tried: int = 0

    def reference_sigma(self) -> dict | None:
        """``hom_level_sigma`` as a tracker reference's "sigma" entry (None for RECO alone)."""
        if self.hom_level_sigma is None:
            return None
        s = {a: float(v) if math.isfinite(v) else 0.0 for a, v in zip(AXES, self.hom_level_sigma)}
        return {r: dict(s) for r in _REGIONS}

    def applies(self, K, T, image_size) -> CameraBaseline | None:
        """The baseline when it applies to a frame of calibration ``K``, ``T``, ``image_size`` (a calibration
        that changed mid-log does not), else None."""
        if self.baseline is None or K is None or T is None or image_size is None:
            return None
        return self.baseline if self.baseline.matches(K, T, image_size) else None

    def info(self) -> dict:
        out = {} if self.baseline is None else self.baseline.info()
        out.update({"matched_pairs": self.matched, "tried_pairs": self.tried})
        if self.hom_level is not None:
            def shown(values):
                return dict(zip(display_names(), [None if not math.isfinite(v) else float(v) for v in values]))

            out["homography_level"] = shown(self.hom_level)
            out["homography_level_sigma"] = shown(self.hom_level_sigma)
        return out


def match_baseline(reader, baseline: Baseline, target: tuple[int, int], estimator: str = "fused",
                   homography=None, samples: int = 12, min_pairs: int = 3) -> dict[str, BaselineMatch]:
    """Per camera of an open log, whether and how its baseline applies (before the replay, which then measures
    against it from the first frame).

    A camera applies when its first usable frame's calibration has the baseline's fingerprint. For the
    classical estimators the log's images must also be tied to the baseline's keyframes: ``samples`` frames
    spread over the log are each estimated against every keyframe and against the log's own first usable frame
    (the reference the replay's homography keeps), and per axis the median over the (frame, keyframe) pairs
    that both succeeded of ``against keyframe - keyframe level - against first frame`` is how far the first
    frame sat from the baseline's level pose. The frame-to-frame estimate within the log stays as precise as
    without a baseline; only this one offset comes from matching across logs (another day, other light, other
    traffic), which fails far more often, so many pairs are pooled. Fewer than ``min_pairs`` pairs: the camera
    falls back to the in-log reference, and says so.
    """
    import dataclasses

    from reco_monitor.estimators import HomographyConfig, HomographyEstimator
    from reco_monitor.pipeline import PipelineConfig, _prepare

    hcfg = dataclasses.replace(homography or HomographyConfig(), track_from_previous=False)  # frames far apart
    out: dict[str, BaselineMatch] = {}
    state: dict[str, dict] = {}
    counts = {c.name: c.image_count for c in reader.cameras}
    for frame in reader.iter_frames():
        cam = frame.camera
        if cam in out and cam not in state:
            continue  # decided
        if cam not in out:
            if not frame.usable:
                continue
            cb, reason = baseline.for_camera(cam, frame.K, frame.T_nominal, frame.image_size)
            out[cam] = BaselineMatch(cam, cb, reason)
            if cb is None or estimator == "reco":
                continue
            refs = []
            for kf in cb.keyframes:
                est = HomographyEstimator(hcfg)
                try:
                    est.set_reference(kf.image, kf.K, kf.T, kf.boxes_2d)
                except ValueError:
                    continue
                refs.append((est, kf.level))
            stride = max(1, int(counts.get(cam) or samples) // samples)
            state[cam] = {"first": None, "refs": refs, "stride": stride, "pairs": [], "tried": 0}
        st = state[cam]
        if st["first"] is not None and frame.index % st["stride"] != 0:
            continue
        p = _prepare(frame, target, frozenset(), PipelineConfig.reduced_decode_slack)
        if p.status != "ok":
            continue
        if st["first"] is None:
            est = HomographyEstimator(hcfg)
            try:
                est.set_reference(p.image, p.K, frame.T_nominal, None)
            except ValueError:
                continue  # as the replay's estimator: the next usable frame is tried
            st["first"] = est
            own = np.zeros(6)
        else:
            r = st["first"].estimate(p.image, p.K, frame.T_nominal, None)
            if not r.ok:
                continue
            own = r.offset
        for est, level in st["refs"]:
            st["tried"] += 1
            r = est.estimate(p.image, p.K, frame.T_nominal, None)
            if r.ok:
                st["pairs"].append(r.offset - level - own)
                st.setdefault("frames", set()).add(frame.index)
    for cam, st in state.items():
        m = out[cam]
        m.matched, m.tried = len(st["pairs"]), st["tried"]
        if m.matched < min_pairs:
            m.reason = (f"the baseline's keyframes (epoch {m.baseline.epoch}) do not match this log's images "
                        f"({m.matched} of {m.tried} frame-keyframe pairs, {min_pairs} needed): measured "
                        "against the log's own first window")
            m.baseline = None
            continue
        from reco_monitor.estimators.fused import finite_medians

        pairs = np.stack(st["pairs"])
        m.hom_level = -finite_medians(pairs)
        # 1-sigma of the median: the pairs' robust spread over the number of distinct frames (the pairs of one
        # frame share its noise, so they are not independent)
        n = min(len(st.get("frames", ())), len(pairs))
        spread = 1.4826 * finite_medians(np.abs(pairs + m.hom_level))
        m.hom_level_sigma = 1.2533 * spread / np.sqrt(max(n, 1))
    return out


# ----------------------------------------------------------------------------- files


def save_baseline(baseline: Baseline, folder: str | Path) -> Path:
    """Write ``baseline`` into ``folder`` (keyframes first, ``baseline.json`` last, each atomically)."""
    from reco_monitor.outputs import atomic_write

    folder = Path(folder)
    cameras = {}
    for camera, cb in baseline.cameras.items():
        frames = []
        for kf in cb.keyframes:
            if kf.image is None:
                raise BaselineError(f"{folder / kf.file}: keyframe of {camera!r} has no image to save")
            ok, buf = cv2.imencode(".png", cv2.cvtColor(kf.image, cv2.COLOR_RGB2BGR))
            if not ok:
                raise BaselineError(f"{folder / kf.file}: OpenCV could not encode the keyframe")
            atomic_write(folder / kf.file, lambda p, b=buf: p.write_bytes(b.tobytes()))
            frames.append({"file": kf.file, "t_s": kf.t_s, "K": kf.K.tolist(), "T": kf.T.tolist(),
                           "boxes_2d": np.asarray(kf.boxes_2d, np.float64).reshape(-1, 4).tolist(),
                           "features": kf.features, "homography_level": dict(zip(display_names(), kf.level.tolist()))})
        cameras[camera] = {
            "camera": camera, "fingerprint": cb.fingerprint, "epoch": cb.epoch, "previous_epochs": cb.previous_epochs,
            "K": cb.K.tolist(), "T_nominal": cb.T_nominal.tolist(), "image_size": list(cb.image_size),
            "source_log": cb.source_log, "source_start_utc": cb.source_start_utc,
            "source_end_utc": cb.source_end_utc, "created_utc": cb.created_utc, "source_verdict": cb.source_verdict,
            "model_level": cb.model_level, "keyframes": frames}
    doc = {"schema_version": SCHEMA_VERSION, "kind": "reco-monitor baseline", "cameras": cameras}
    atomic_write(folder / BASELINE_FILE, lambda p: p.write_text(json.dumps(doc, indent=2)))
    baseline.path = folder
    return folder


def display_names() -> list[str]:
    from reco.geometry import AXIS_UNITS

    return [f"{a}_{AXIS_UNITS[a]}" for a in AXES]


def _matrix(where: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise BaselineError(f"{where}: not a {shape[0]}x{shape[1]} matrix of numbers") from None
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise BaselineError(f"{where}: not a finite {shape[0]}x{shape[1]} matrix")
    return m


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise BaselineError(f"{where}: not a finite number")
    return float(value)


def load_baseline(folder: str | Path) -> Baseline:
    """Read and validate a baseline folder (see the module docstring); raises :class:`BaselineError`."""
    folder = Path(folder)
    path = folder / BASELINE_FILE
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise BaselineError(f"{path}: no such file (is {folder} a baseline folder?)") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise BaselineError(f"{path}: not readable JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("cameras"), dict):
        raise BaselineError(f"{path}: not a reco-monitor baseline (no cameras table)")
    version = doc.get("schema_version")
    if version != SCHEMA_VERSION:
        raise BaselineError(f"{path}: schema_version {version!r}, this reco-monitor reads {SCHEMA_VERSION}")
    root = folder.resolve()
    cameras = {}
    for camera, e in doc["cameras"].items():
        where = f"{path}: camera {camera!r}"
        if not isinstance(e, dict):
            raise BaselineError(f"{where}: not a table")
        try:
            K = _matrix(f"{where}: K", e["K"], (3, 3))
            T = _matrix(f"{where}: T_nominal", e["T_nominal"], (4, 4))
            size = e["image_size"]
            if not (isinstance(size, list) and len(size) == 2 and all(isinstance(s, int) and s > 0 for s in size)):
                raise BaselineError(f"{where}: image_size is not [width, height]")
            fingerprint = str(e["fingerprint"])
            if calibration_fingerprint(K, T, size) != fingerprint:
                raise BaselineError(f"{where}: fingerprint does not match its K, T_nominal and image_size")
            level = e["model_level"]
            if not isinstance(level, dict):
                raise BaselineError(f"{where}: model_level is not a table")
            model_level = {r: {a: _number(f"{where}: model_level.{r}.{a}", (level.get(r) or {}).get(a))
                               for a in AXES} for r in _REGIONS}
            epoch = e["epoch"]
            if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 1:
                raise BaselineError(f"{where}: epoch is not a positive integer")
            frames = []
            if not isinstance(e["keyframes"], list) or not e["keyframes"]:
                raise BaselineError(f"{where}: no keyframes")
            for k, f in enumerate(e["keyframes"]):
                kwhere = f"{where}: keyframe {k}"
                name = f.get("file") if isinstance(f, dict) else None
                if not isinstance(name, str):
                    raise BaselineError(f"{kwhere}: no file name")
                file = (folder / name)
                if not file.resolve().is_relative_to(root) or ".." in Path(name).parts or Path(name).is_absolute():
                    raise BaselineError(f"{kwhere}: file {name!r} is outside the baseline folder")
                if not file.is_file():
                    raise BaselineError(f"{file}: keyframe of {camera!r} is missing")
                image = cv2.imread(str(file), cv2.IMREAD_COLOR)
                if image is None:
                    raise BaselineError(f"{file}: not a readable PNG image")
                boxes = np.asarray(f.get("boxes_2d", []), np.float64).reshape(-1, 4) if f.get("boxes_2d") else np.zeros((0, 4))
                if not np.all(np.isfinite(boxes)):
                    raise BaselineError(f"{kwhere}: boxes_2d are not finite")
                hl = f.get("homography_level")
                if not isinstance(hl, dict):
                    raise BaselineError(f"{kwhere}: homography_level is not a table")
                frames.append(Keyframe(name, _number(f"{kwhere}: t_s", f.get("t_s")),
                                       _matrix(f"{kwhere}: K", f.get("K"), (3, 3)),
                                       _matrix(f"{kwhere}: T", f.get("T"), (4, 4)), boxes,
                                       int(_number(f"{kwhere}: features", f.get("features"))),
                                       np.array([_number(f"{kwhere}: homography_level.{n}", hl.get(n))
                                                 for n in display_names()]),
                                       cv2.cvtColor(image, cv2.COLOR_BGR2RGB)))
            cameras[camera] = CameraBaseline(
                camera=str(camera), fingerprint=fingerprint, K=K, T_nominal=T, image_size=(size[0], size[1]),
                source_log=str(e.get("source_log")), source_start_utc=e.get("source_start_utc"),
                source_end_utc=e.get("source_end_utc"), created_utc=str(e.get("created_utc")),
                source_verdict=str(e.get("source_verdict")), model_level=model_level, keyframes=frames,
                epoch=epoch, previous_epochs=list(e.get("previous_epochs") or []))
        except KeyError as exc:
            raise BaselineError(f"{where}: missing {exc.args[0]!r}") from None
        except (TypeError, AttributeError, ValueError) as exc:
            if isinstance(exc, BaselineError):
                raise
            raise BaselineError(f"{where}: malformed entry ({exc})") from None
    return Baseline(cameras, folder)

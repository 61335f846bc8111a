"""What a replay holds between frames beyond its saved rows, saved so that ``--resume`` starts where it stopped.

A replay's per-frame rows are saved as partial results every few hundred frames (:mod:`reco_monitor.outputs`).
The rows alone do not let a resumed run skip those frames when an image estimator runs: the homography's
reference frames, held explanation and tracks, and the fusion's levels and noise, are built from every frame
it saw. :class:`ReplayState` is that state: per camera the :class:`~reco_monitor.estimators.FusedEstimator`
and the mean colours of the absolute check's window, and per camera the last frame whose effect it includes.
Saved beside the partial results (:func:`save_replay_state`, at the same moments, between two batches, when
nothing is half-way through a frame), it lets a resumed run take the frames it covers as they were saved,
without decoding them or stepping any estimator through them; only the drift trackers see them again, from
the saved rows, which is cheap.

The file is data, never code: an ``.npz`` of plain arrays read with ``allow_pickle=False`` and a JSON
document for the structure. Objects are rebuilt only from an allow-list of the project's own classes
(:data:`RESTORABLE`); dataclasses (the configurations) go through their constructors, so their checks run. A state
that is missing, damaged, of another format or of a replay with other settings (:func:`state_fingerprint`)
is not used: the resumed run then steps the estimators through the saved frames again, as before (slower,
same outputs).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import zipfile
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["ReplayState", "save_replay_state", "load_replay_state", "state_fingerprint", "encode_state",
           "decode_state", "StateFormatError", "STATE_FILE"]

STATE_FILE = "replay_state.npz"
_FORMAT = 1


class StateFormatError(ValueError):
    """A saved replay state that cannot be rebuilt (damaged, another format, a class not on the allow-list)."""


@dataclass
class ReplayState:
    """A replay's state beyond its rows, kept up to date by :func:`reco_monitor.replay.replay_frames`.

    ``estimators``: camera -> its current FusedEstimator (image estimators only; empty for "reco").
    ``appearance``: camera -> (t_s, mean R, G, B) of the frames in its calibration's first window
    (:attr:`reco_monitor.replay.CameraRun.appearance`). ``covered``: camera -> the index of its last frame
    whose effect the state includes. ``rows``: the results made up to that point (all cameras).
    ``fingerprint``: the settings the state belongs to (:func:`state_fingerprint`).
    """

    fingerprint: str = ""
    estimators: dict = field(default_factory=dict)
    appearance: dict = field(default_factory=dict)
    covered: dict = field(default_factory=dict)
    rows: int = 0

    def reset(self, fingerprint: str) -> None:
        """Empty this state for a replay with ``fingerprint`` (nothing covered)."""
        self.fingerprint, self.estimators, self.appearance, self.covered, self.rows = fingerprint, {}, {}, {}, 0

    def covers(self, camera: str, frame: int) -> bool:
        """Whether the frame ``frame`` of ``camera`` is already in this state."""
        last = self.covered.get(camera)
        return last is not None and frame <= last


def state_fingerprint(options, reference_s: float, cameras) -> str:
    """A digest of what a replay's state depends on: the estimator and its configurations, the sample rate,
    the reference window (seconds) and the log's cameras. A state saved under other settings is not used."""
    from reco_monitor.estimators import FusionConfig, HomographyConfig

    # None stands for the defaults: the same settings as the defaults spelled out
    homography, fusion = options.homography or HomographyConfig(), options.fusion or FusionConfig()
    parts = {"estimator": options.estimator, "homography": repr(homography), "fusion": repr(fusion),
             "sample_hz": repr(options.sample_hz), "reference_s": repr(float(reference_s)),
             "cameras": sorted(str(c) for c in cameras), "format": _FORMAT}
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def _restorable() -> dict[str, type]:
    from reco_monitor.estimators.fused import FusedEstimator, FusionConfig, _ReferenceStats
    from reco_monitor.estimators.homography import HomographyConfig, HomographyEstimator, _Frame, _Reference

    classes = {c.__name__: c for c in (ReplayState, FusedEstimator, FusionConfig, _ReferenceStats, HomographyEstimator,
                                       HomographyConfig, _Frame, _Reference)}
    assert tuple(classes) == RESTORABLE
    return classes


#: The classes a saved state may rebuild (by name); any other name in a file is refused.
RESTORABLE: tuple[str, ...] = ("ReplayState", "FusedEstimator", "FusionConfig", "_ReferenceStats",
                               "HomographyEstimator", "HomographyConfig", "_Frame", "_Reference")


def encode_state(obj) -> tuple[dict, dict[str, np.ndarray]]:
    """(JSON-able structure, arrays by name) of ``obj``: None, bools, ints, floats, strings, lists, tuples,
    deques, dicts, NumPy arrays and scalars, and instances of :data:`RESTORABLE` classes (their
    ``__getstate__``). An array held in several places is stored once and comes back as one object.

    Raises:
        TypeError: a value of any other type (an object array, a class not on the allow-list).
    """
    arrays: dict[str, np.ndarray] = {}
    seen: dict[int, str] = {}
    classes = _restorable()

    def array_ref(a: np.ndarray) -> str:
        key = seen.get(id(a))
        if key is None:
            if a.dtype.hasobject:
                raise TypeError(f"an object array cannot be saved in a replay state (dtype {a.dtype})")
            key = seen[id(a)] = f"a{len(arrays)}"
            arrays[key] = a
        return key

    def enc(v):
        if v is None or isinstance(v, (bool, str)):
            return v
        if isinstance(v, np.ndarray):
            return {"__array__": array_ref(v)}
        if isinstance(v, np.generic):  # kept a NumPy scalar: its arithmetic (division by zero) is not Python's
            return {"__scalar__": array_ref(np.asarray(v))}
        if isinstance(v, (int, float)):
            return v
        if isinstance(v, list):
            return [enc(x) for x in v]
        if isinstance(v, tuple):
            return {"__tuple__": [enc(x) for x in v]}
        if isinstance(v, deque):
            return {"__deque__": [enc(x) for x in v], "maxlen": v.maxlen}
        if isinstance(v, dict):
            return {"__dict__": [[enc(k), enc(x)] for k, x in v.items()]}
        name = type(v).__name__
        if classes.get(name) is type(v):
            state = v.__getstate__()
            if not isinstance(state, dict):
                raise TypeError(f"{name}.__getstate__ must give a dict")
            return {"__object__": name, "state": {k: enc(x) for k, x in state.items()}}
        raise TypeError(f"a {type(v).__module__}.{type(v).__qualname__} cannot be saved in a replay state")

    return enc(obj), arrays


def decode_state(doc, arrays: dict[str, np.ndarray]):
    """The object :func:`encode_state` described (``arrays`` its arrays by name).

    Raises:
        StateFormatError: an unknown marker, a missing array, a class not on the allow-list, or fields its
            class refuses.
    """
    classes = _restorable()
    built: dict[str, np.ndarray] = {}

    def array(key) -> np.ndarray:
        if not isinstance(key, str) or key not in arrays:
            raise StateFormatError(f"the state refers to an array {key!r} it does not hold")
        if key not in built:
            built[key] = np.array(arrays[key])  # writable, owned: the estimators update some in place
        return built[key]

    def dec(v):
        if v is None or isinstance(v, (bool, int, float, str)):
            return v
        if isinstance(v, list):
            return [dec(x) for x in v]
        if not isinstance(v, dict) or not v:
            raise StateFormatError(f"unexpected value in the state: {type(v).__name__}")
        if "__array__" in v:
            return array(v["__array__"])
        if "__scalar__" in v:
            return array(v["__scalar__"])[()]
        if "__tuple__" in v:
            return tuple(dec(x) for x in _list(v["__tuple__"]))
        if "__deque__" in v:
            maxlen = v.get("maxlen")
            if maxlen is not None and not (isinstance(maxlen, int) and maxlen >= 0):
                raise StateFormatError(f"a deque's maxlen must be a non-negative integer, got {maxlen!r}")
            return deque((dec(x) for x in _list(v["__deque__"])), maxlen)
        if "__dict__" in v:
            out = {}
            for pair in _list(v["__dict__"]):
                if not (isinstance(pair, list) and len(pair) == 2):
                    raise StateFormatError("a dictionary entry must be a [key, value] pair")
                key = dec(pair[0])
                try:
                    out[key] = dec(pair[1])
                except TypeError as exc:  # an unhashable key
                    raise StateFormatError(f"a dictionary key cannot be {type(key).__name__}") from exc
            return out
        if "__object__" in v:
            name = v["__object__"]
            cls = classes.get(name) if isinstance(name, str) else None
            if cls is None:
                raise StateFormatError(f"the state names a class that is not restorable: {name!r}")
            state = v.get("state")
            if not isinstance(state, dict):
                raise StateFormatError(f"the state of a {name} must be a mapping")
            fields = {str(k): dec(x) for k, x in state.items()}
            try:
                if dataclasses.is_dataclass(cls):
                    return cls(**fields)  # configurations and records: through their own checks
                obj = cls.__new__(cls)
                if hasattr(cls, "__setstate__"):
                    obj.__setstate__(fields)
                else:
                    obj.__dict__.update(fields)
                return obj
            except Exception as exc:  # its constructor's own checks, or OpenCV refusing a saved setting
                raise StateFormatError(f"the saved {name} is refused: {exc}") from exc
        raise StateFormatError(f"unknown entry in the state: {sorted(v)[:3]}")

    return dec(doc)


def _list(v) -> list:
    if not isinstance(v, list):
        raise StateFormatError(f"expected a list in the state, got {type(v).__name__}")
    return v


def save_replay_state(path: Path, state: ReplayState) -> None:
    """Write ``state`` to ``path`` (an .npz: the arrays, and the structure as JSON bytes). Not atomic by
    itself: :mod:`reco_monitor.outputs` writes it under a temporary name and renames it.

    Raises:
        TypeError: the state holds a value :func:`encode_state` cannot save (a programming error).
        OSError: the file cannot be written.
    """
    doc, arrays = encode_state(state)
    meta = np.frombuffer(json.dumps({"format": _FORMAT, "state": doc}).encode(), np.uint8)
    with open(path, "wb") as fh:
        np.savez(fh, __meta__=meta, **arrays)


def load_replay_state(path: Path) -> ReplayState | None:
    """The state saved at ``path`` (None when there is no file). Whether it belongs to the replay that reads
    it is :func:`reco_monitor.replay.replay_frames`'s to decide (its fingerprint and its row count).

    Raises:
        StateFormatError: the file exists but is damaged or cannot be rebuilt, naming the file.
    """
    path = Path(path)
    if not path.exists():
        return None
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        meta = json.loads(bytes(arrays.pop("__meta__")).decode())
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, UnicodeDecodeError) as exc:
        raise StateFormatError(f"{path}: not a readable replay state ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else None
        raise StateFormatError(f"{path}: a replay state of another format ({found!r}, this version reads {_FORMAT})")
    try:
        state = decode_state(meta.get("state"), arrays)
    except StateFormatError as exc:
        raise StateFormatError(f"{path}: {exc}") from exc
    except RecursionError as exc:
        raise StateFormatError(f"{path}: the state is nested too deeply") from exc
    if not isinstance(state, ReplayState):
        raise StateFormatError(f"{path}: the file does not hold a replay state")
    return state

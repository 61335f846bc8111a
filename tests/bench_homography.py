"""CPU per frame of the homography estimator on a replay's own inputs, and whether two versions agree; not a test.

    python tests/bench_homography.py record LOG CALLS.npz [END_S] [SAMPLE_HZ]
    python tests/bench_homography.py play CALLS.npz [OUT.npz]
    python tests/bench_homography.py compare A.npz B.npz

``record`` replays LOG with the default (fused) estimator and keeps every call the replay makes to a
HomographyEstimator (set_reference / update_reference / estimate, with its image, K, T and boxes), up to
END_S seconds of log, optionally sampled at SAMPLE_HZ. ``play`` makes the same calls on fresh estimators of
this checkout, prints the process CPU time per call (one thread) and saves each call's status, offset and
sigma. ``compare`` prints how many statuses differ and the largest offset difference between two plays (of
two checkouts: ``git stash`` in between). The figures are in the README, "Fleet scale".
"""
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from reco_monitor.estimators import homography as H

_CALLS = ("set_reference", "update_reference", "estimate")


def record(log: str, out: str, end_s: float | None = None, sample_hz: float | None = None) -> None:
    from reco_monitor.monitor import MonitorOptions
    from reco_monitor.outputs import replay_to_dir
    from reco_monitor.replay import ReplayOptions, load_replay_model

    calls, ids = [], {}
    originals = {name: getattr(H.HomographyEstimator, name) for name in _CALLS}

    def recorded(name):
        def call(self, image, K, T, boxes_2d=None):
            calls.append((ids.setdefault(id(self), len(ids)), name, image.copy(), np.array(K, np.float64),
                          np.array(T, np.float64), None if boxes_2d is None else np.array(boxes_2d, np.float64)))
            return originals[name](self, image, K, T, boxes_2d)
        return call

    for name in _CALLS:
        setattr(H.HomographyEstimator, name, recorded(name))
    work = Path(tempfile.mkdtemp(prefix="bench-homography-"))
    try:
        replay_to_dir(Path(log), work / "out", load_replay_model(None),
                      MonitorOptions(ReplayOptions(end_s=end_s, sample_hz=sample_hz), maps_every=0))
    finally:
        for name, fn in originals.items():
            setattr(H.HomographyEstimator, name, fn)
        shutil.rmtree(work, ignore_errors=True)
    arrays = {}
    for i, (owner, name, image, K, T, boxes) in enumerate(calls):
        arrays[f"{i}_meta"] = np.array([owner, _CALLS.index(name)])
        arrays[f"{i}_image"], arrays[f"{i}_K"], arrays[f"{i}_T"] = image, K, T
        if boxes is not None:
            arrays[f"{i}_boxes"] = boxes
    np.savez_compressed(out, count=np.array(len(calls)), **arrays)
    print(f"{len(calls)} calls recorded to {out}")


def play(calls_path: str, out: str | None = None) -> None:
    import cv2

    cv2.setNumThreads(1)
    data = np.load(calls_path, allow_pickle=False)
    estimators, statuses, offsets, sigmas = {}, [], [], []
    seconds, timed = 0.0, 0
    for i in range(int(data["count"])):
        owner, which = (int(v) for v in data[f"{i}_meta"])
        name = _CALLS[which]
        boxes = data[f"{i}_boxes"] if f"{i}_boxes" in data else None
        args = (data[f"{i}_image"], data[f"{i}_K"], data[f"{i}_T"], boxes)
        est = estimators.setdefault(owner, H.HomographyEstimator())
        start = time.process_time()
        try:
            result = getattr(est, name)(*args)
        except ValueError:
            result = None
        seconds += time.process_time() - start
        timed += name != "set_reference"
        ok = result is not None
        statuses.append(result.status if ok else "-")
        offsets.append(np.asarray(result.offset, np.float64) if ok else np.full(6, np.nan))
        sigmas.append(np.asarray(result.sigma, np.float64) if ok else np.full(6, np.nan))
    print(f"{timed} estimates, {1000 * seconds / max(timed, 1):.2f} ms CPU each (one thread)")
    if out:
        np.savez(out, statuses=np.array(statuses), offsets=np.array(offsets), sigmas=np.array(sigmas))


def compare(a_path: str, b_path: str) -> None:
    a, b = np.load(a_path), np.load(b_path)
    differ = int((a["statuses"] != b["statuses"]).sum())
    both = np.isfinite(a["offsets"]) & np.isfinite(b["offsets"])
    nan_differ = int((np.isfinite(a["offsets"]) != np.isfinite(b["offsets"])).sum())
    largest = float(np.abs(a["offsets"] - b["offsets"])[both].max()) if both.any() else 0.0
    print(f"{len(a['statuses'])} calls: statuses differ in {differ}, NaN patterns in {nan_differ}, "
          f"largest offset difference {largest:.3g} (deg / m)")


if __name__ == "__main__":
    command, *rest = sys.argv[1:] or ["help"]
    if command == "record":
        record(rest[0], rest[1], float(rest[2]) if len(rest) > 2 else None, float(rest[3]) if len(rest) > 3 else None)
    elif command == "play":
        play(rest[0], rest[1] if len(rest) > 1 else None)
    elif command == "compare":
        compare(rest[0], rest[1])
    else:
        print(__doc__)

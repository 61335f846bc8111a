"""CPU per frame of the homography estimator on a replay's own inputs, and whether two versions agree; not a test.

    python tests/bench_homography.py record LOG CALLS.npz [END_S] [SAMPLE_HZ]
    python tests/bench_homography.py play CALLS.npz [OUT.npz] [FIELD=VALUE ...]
    python tests/bench_homography.py compare A.npz B.npz
    python tests/bench_homography.py levels CALLS.npz ONSET_S [FIELD=VALUE ...]
    python tests/bench_homography.py rendered SITE AXIS AMOUNT [FIELD=VALUE ...]
    python tests/bench_homography.py steps AXIS AMOUNT [FIELD=VALUE ...]
    python tests/bench_homography.py truth CALLS.npz RUN_DIR [FIELD=VALUE ...]

``record`` replays LOG with the default (fused) estimator and keeps every call the replay makes to a
HomographyEstimator (set_reference / update_reference / estimate, with its image, K, T and boxes), up to
END_S seconds of log, optionally sampled at SAMPLE_HZ. ``play`` makes the same calls on fresh estimators of
this checkout (configured by the given :class:`HomographyConfig` fields, as ``levels``), prints the process CPU time per call (one thread) and saves each call's status, offset and
sigma. ``compare`` prints how many statuses differ and the largest offset difference between two plays (of
two checkouts: ``git stash`` in between). The figures are in reco_monitor/RESULTS.md, "Fleet scale".
``levels`` plays the calls of a log with one change at ONSET_S (log seconds, frames at the recorded rate, 10 fps for the accuracy
matrix) through estimators configured with the given :class:`HomographyConfig` fields (JSON values:
``hold_prior_m=1.0``, ``reacquire_steps_m=[0.3,0.6]``) and prints each axis's change of level (median from
2 s after the onset on, minus the median up to 0.5 s before it; deg / m) and the spread after: which axes a
step is read on, and whether a setting moves it, in seconds instead of a replay's minutes
(reco_monitor/RESULTS.md, "Where the
remaining misses come from"). ``rendered`` needs no log: it renders 12 s of a bundled site at 10 fps and
480x272 (traffic seed 11) with the accuracy matrix's per-frame pose noise and a step of AMOUNT (deg / m) on
AXIS at 5 s, reads it with the homography given the ground-truth 2D boxes (no detector), and prints the
step's reading per axis and the correlation of the per-frame errors of pitch and tz, and of tx and tz,
before the step. ``steps`` does the same on the five bundled sites x traffic seeds 21-24 (14 s each, a step
of AMOUNT on AXIS at 6 s; two processes) and prints, per log and averaged, each axis's per-frame error sd
before the step, the step's reading on its axis and the others' (medians from 1.5 s after it, minus those
before it), and the RMS of both over the 20 logs (reco_monitor/RESULTS.md, "Eleventh stop"). ``truth`` plays
the calls recorded from a simulated log (``record``) against the truth of that log's replay (RUN_DIR: a folder
with its partial results, as ``tests/accuracy_rescore.py record`` keeps them under OUT/runs/<case>) and prints
per axis the error of the change's reading (the median of the last 6 s minus that of the first 4 s, against
the truth's) and the per-frame error's sd over the first 4 s (reco_monitor/RESULTS.md, "Twelfth stop").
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


def _recorded_calls(calls_path: str, config: H.HomographyConfig | None = None):
    """The recorded calls in order, each as (name, the bound method of its owner's estimator of this checkout,
    its arguments); one estimator (``config``) per recorded owner."""
    import cv2

    cv2.setNumThreads(1)
    data = np.load(calls_path, allow_pickle=False)
    estimators = {}
    for i in range(int(data["count"])):
        owner, which = (int(v) for v in data[f"{i}_meta"])
        name = _CALLS[which]
        boxes = data[f"{i}_boxes"] if f"{i}_boxes" in data else None
        est = estimators.setdefault(owner, H.HomographyEstimator(config))
        yield name, getattr(est, name), (data[f"{i}_image"], data[f"{i}_K"], data[f"{i}_T"], boxes)


def play(calls_path: str, out: str | None = None, fields: list[str] = ()) -> None:
    statuses, offsets, sigmas = [], [], []
    seconds, timed = 0.0, 0
    for name, call, args in _recorded_calls(calls_path, H.HomographyConfig(**_overrides(fields))):
        start = time.process_time()
        try:
            result = call(*args)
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


def _played_offsets(calls_path: str, fields: list[str]) -> np.ndarray:
    """(N, 6) the offset of each recorded ``estimate`` call played again (display units; NaN where not ok),
    by estimators configured with the :class:`HomographyConfig` fields; a call that raises ValueError (a
    reference without texture) is skipped as the replay skips it."""
    offsets = []
    for name, call, args in _recorded_calls(calls_path, H.HomographyConfig(**_overrides(fields))):
        try:
            result = call(*args)
        except ValueError:
            result = None
        if name == "estimate":
            ok = result is not None and result.status == "ok"
            offsets.append(np.asarray(result.offset, np.float64) if ok else np.full(6, np.nan))
    return np.array(offsets).reshape(-1, 6)


def levels(calls_path: str, onset_s: float, fields: list[str], fps: float = 10.0) -> None:
    from reco.geometry import AXES

    overrides = _overrides(fields)
    o = _played_offsets(calls_path, fields)
    t = (np.arange(len(o)) + 1) / fps  # the first frame is the reference
    before, after = o[t < onset_s - 0.5], o[t > onset_s + 2.0]
    if not len(before) or not len(after):
        raise SystemExit(f"{calls_path}: no estimates before and after {onset_s} s")
    change = np.nanmedian(after, axis=0) - np.nanmedian(before, axis=0)
    spread = np.nanstd(after, axis=0)
    print(" ".join(f"{a}={c:+.3f}" for a, c in zip(AXES, change)),
          "| spread after", " ".join(f"{v:.3f}" for v in spread), "|", overrides or "defaults")


def _overrides(fields: list[str]) -> dict:
    import json

    overrides = {}
    for item in fields:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"{item!r}: expected FIELD=VALUE")
        overrides[name] = json.loads(value)
    return overrides


def _read_rendered(world, est, rng, axis: str, amount: float, n_frames: int, onset: int, fps: float = 10.0):
    """``n_frames`` frames of ``world`` at ``fps``, each moved by the accuracy matrix's per-frame vibration (a
    normal draw of ``rng``; none on frame 0) plus a step of ``amount`` (deg / m) on ``axis`` from frame
    ``onset`` on, read by ``est`` against frame 0: (frame indices (N,), readings (N, 6) NaN where not ok,
    truths (N, 6)), display units."""
    from reco.geometry import AXES
    from reco.geometry_np import offset_from_display
    from reco_monitor.accuracy import MatrixConfig

    noise = offset_from_display(MatrixConfig().noise_sigma_by_axis())  # library units
    display_step = np.zeros(6)
    display_step[AXES.index(axis)] = amount
    step = offset_from_display(display_step)
    rows = []
    for i in range(n_frames):
        offset = (rng.normal(0.0, 1.0, 6) * noise if i else np.zeros(6)) + (step if i >= onset else 0.0)
        sample = world.render(i / fps, offset)
        if i == 0:
            est.set_reference(sample.image, sample.K, sample.T_nominal, sample.boxes_2d)
            continue
        result = est.estimate(sample.image, sample.K, sample.T_nominal, sample.boxes_2d)
        read = np.asarray(result.offset, np.float64) if result.status == "ok" else np.full(6, np.nan)
        rows.append((i, read, np.r_[np.degrees(offset[:3]), offset[3:]]))
    return (np.array([i for i, _, _ in rows]), np.array([r for _, r, _ in rows]),
            np.array([t for _, _, t in rows]))


def rendered(site: str, axis: str, amount: float, fields: list[str]) -> None:
    import cv2

    from reco.data.synthetic import SyntheticWorld
    from reco.geometry import AXES

    cv2.setNumThreads(1)
    config = H.HomographyConfig(**_overrides(fields))
    world = SyntheticWorld(site, seed=11)
    onset = 50
    frames, read, truth = _read_rendered(world, H.HomographyEstimator(config), np.random.default_rng(3), axis,
                                         amount, 120, onset)
    e = read - truth
    before, after = e[frames < onset - 2], e[frames > onset + 10]
    change = np.nanmedian(after, axis=0) - np.nanmedian(before, axis=0)
    change[AXES.index(axis)] += amount
    fin = np.isfinite(before).all(axis=1)
    corr = np.corrcoef(before[fin].T)
    print(f"{site}, {axis} {amount:+g} read as", " ".join(f"{n}={c:+.3f}" for n, c in zip(AXES, change)),
          f"| errors before it: corr(pitch, tz) {corr[1, 5]:+.2f}, corr(tx, tz) {corr[3, 5]:+.2f}, {fin.sum()} frames")


def _rendered_step(args) -> tuple:
    """One log of ``steps``: (site, traffic seed, per-axis error sd before the step, per-axis change read)."""
    import cv2

    from reco.data.synthetic import SyntheticWorld

    site, traffic_seed, axis, amount, fields = args
    cv2.setNumThreads(1)
    world = SyntheticWorld(site, seed=traffic_seed)
    est = H.HomographyEstimator(H.HomographyConfig(**_overrides(fields)))
    onset = 60
    index, read, truth = _read_rendered(world, est, np.random.default_rng(traffic_seed + 100), axis, amount, 140,
                                        onset)
    before, after = index < onset - 1, index > onset + 15
    sd = np.nanstd((read - truth)[before], axis=0)
    change = np.nanmedian(read[after], axis=0) - np.nanmedian(read[before], axis=0)
    return site, traffic_seed, sd, change


def steps(axis: str, amount: float, fields: list[str]) -> None:
    from concurrent.futures import ProcessPoolExecutor

    from reco.data.synthetic import SITES
    from reco.geometry import AXES

    jobs = [(site, seed, axis, amount, fields) for site in SITES for seed in (21, 22, 23, 24)]
    with ProcessPoolExecutor(2) as pool:
        results = list(pool.map(_rendered_step, jobs))
    a = AXES.index(axis)
    for site, seed, sd, change in results:
        others = " ".join(f"{n}={c:+.3f}" for j, (n, c) in enumerate(zip(AXES, change)) if j != a)
        print(f"{site:15s} {seed}  sd " + " ".join(f"{v:.4f}" for v in sd) + f" | {axis} {change[a]:+.3f}  {others}")
    sds = np.array([r[2] for r in results])
    changes = np.array([r[3] for r in results])
    leaks = np.sqrt(np.mean(np.delete(changes, a, axis=1) ** 2, axis=0))
    print(f"mean per-frame error sd ({', '.join(AXES)}): " + " ".join(f"{v:.4f}" for v in sds.mean(axis=0)))
    print(f"{axis} {amount:+g} read with RMS error {np.sqrt(np.mean((changes[:, a] - amount) ** 2)):.4f}; RMS on the "
          "other axes " + " ".join(f"{n}={v:.4f}" for n, v in zip([n for j, n in enumerate(AXES) if j != a], leaks)),
          fields or "")


def truth(calls_path: str, run_dir: str, fields: list[str]) -> None:
    import pandas as pd

    from reco.geometry import AXES
    from reco_monitor.outputs import PARTIAL_DIR

    offsets = _played_offsets(calls_path, fields)
    parts = sorted((Path(run_dir) / PARTIAL_DIR).glob("*.parquet"))
    if not parts:
        raise SystemExit(f"{run_dir}: no partial results ({PARTIAL_DIR}/*.parquet)")
    rows = pd.concat([pd.read_parquet(p, columns=["t_s", "truth"]) for p in parts])
    n = min(len(offsets), len(rows))
    est, t = offsets[:n], rows["t_s"].to_numpy()[:n]
    true = np.stack(rows["truth"].to_numpy()[:n])
    error = est - (true - true[0])  # the homography measures from its reference frame, the first
    before, after = t < 4.0, t > t.max() - 6.0
    change = (np.nanmedian(est[after], axis=0) - np.nanmedian(est[before], axis=0)
              - (np.median(true[after], axis=0) - np.median(true[before], axis=0)))
    sd = np.nanstd(error[before] - np.nanmedian(error[before], axis=0), axis=0)
    print("change read minus true:", " ".join(f"{a}={c:+.4f}" for a, c in zip(AXES, change)),
          "| per-frame error sd:", " ".join(f"{v:.4f}" for v in sd), "|", _overrides(fields) or "defaults")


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
        out = rest[1] if len(rest) > 1 and "=" not in rest[1] else None
        play(rest[0], out, [item for item in rest[1:] if "=" in item])
    elif command == "compare":
        compare(rest[0], rest[1])
    elif command == "levels":
        levels(rest[0], float(rest[1]), rest[2:])
    elif command == "rendered":
        rendered(rest[0], rest[1], float(rest[2]), rest[3:])
    elif command == "steps":
        steps(rest[0], float(rest[1]), rest[2:])
    elif command == "truth":
        truth(rest[0], rest[1], rest[2:])
    else:
        print(__doc__)

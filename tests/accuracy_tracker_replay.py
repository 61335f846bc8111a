"""The accuracy subset's tracker alone, for comparing tracker rules (issue 19); not a test.

    python tests/accuracy_tracker_replay.py record SEED OUT          # replay the subset once (as accuracy_subset.py),
                                                                     # keeping every tracker's inputs
    python tests/accuracy_tracker_replay.py score SEED OUT [k=v ...] # re-run only the trackers, TrackerConfig
                                                                     # fields overridden (review_bursts=0, ...)
    python tests/accuracy_tracker_replay.py levels SEED OUT [k=v ...] # per log: the moved axes' level / truth
                                                                     # and the largest level on an unmoved axis

``record`` replays the cells of ``tests/accuracy_subset.py`` with the default estimator and keeps, per log, what
each DriftTracker was given (its config, tolerances, reference and every update / set_tolerances / finish) in
``OUT/tracker_inputs.pkl``; ``score`` feeds those inputs to trackers built with the overrides and prints the
matrix's tables (seconds, not the replay's minutes). The pickle is this script's own output: load only your own.
The figures are in the README, "A step is not jitter".
"""
import dataclasses
import pickle
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy_subset as sub  # noqa: E402
import reco_monitor.monitor as mon  # noqa: E402
from reco_monitor.accuracy import MatrixRun, format_matrix, run_matrix, score_matrix  # noqa: E402
from reco_monitor.monitor import episodes_table  # noqa: E402
from reco_monitor.tracking import TrackerConfig, DriftTracker  # noqa: E402

RECORDS = []  # every tracker's inputs, in the order the trackers were made


class Recording(DriftTracker):
    def __init__(self, config, tolerances, reference=None):
        super().__init__(config, tolerances, reference)
        self._rec = {"config": config, "tolerances": dict(tolerances), "reference": reference, "calls": []}
        RECORDS.append(self._rec)

    def update(self, t_s, near, far):
        self._rec["calls"].append(("u", float(t_s), np.array(near, float), np.array(far, float)))
        super().update(t_s, near, far)

    def set_tolerances(self, tolerances):
        self._rec["calls"].append(("tol", dict(tolerances)))
        super().set_tolerances(tolerances)

    def finish(self, t_end_s):
        self._rec["calls"].append(("finish", float(t_end_s)))
        super().finish(t_end_s)


def record(seed, out):
    mon.DriftTracker = Recording
    config, cases = sub.subset(seed)
    per_case = {}
    marks = [0]

    def progress(stage, done, total):
        print(stage, done, total, file=sys.stderr, flush=True)
        if stage == "replay":
            per_case[cases[done - 1].name] = RECORDS[marks[0]:]
            marks[0] = len(RECORDS)
    t0 = time.time()
    runs = run_matrix(cases, None, ["fused"], Path(out), progress)
    score = score_matrix(runs, config)
    print(format_matrix(score))
    with open(Path(out) / "tracker_inputs.pkl", "wb") as f:
        pickle.dump(per_case, f)
    print(f"{(time.time() - t0) / 60:.1f} min")


def replay(rec, overrides):
    cfg = dataclasses.replace(rec["config"], **overrides)
    tr = DriftTracker(cfg, rec["tolerances"], rec["reference"])
    t_last = 0.0
    for c in rec["calls"]:
        if c[0] == "u":
            t_last = c[1]
            tr.update(c[1], c[2], c[3])
        elif c[0] == "tol":
            tr.set_tolerances(c[1])
        else:
            tr.finish(c[1])
    tr.finish(t_last)  # a no-op after the recorded finish
    return tr


def score(seed, out, overrides, verbose=True):
    config, cases = sub.subset(seed)
    with open(Path(out) / "tracker_inputs.pkl", "rb") as f:
        per_case = pickle.load(f)
    runs = []
    for case in cases:
        trackers = [replay(rec, overrides) for rec in per_case[case.name]]
        tol = dict(trackers[-1].tolerances) if trackers else {}
        runs.append(MatrixRun(case, "fused", episodes_table(("c", tr) for tr in trackers), 0.0, tol))
    sc = score_matrix(runs, config)
    if verbose:
        print(format_matrix(sc))
    return sc


def _held_for(t: np.ndarray, dev: np.ndarray, hold_s: float) -> float:
    """The largest value that ``dev`` (one sign at a time) stays beyond for ``hold_s`` seconds in a row."""
    best = 0.0
    for sign in (1.0, -1.0):
        y = sign * dev
        for i in range(len(t)):
            j = int(np.searchsorted(t, t[i] - hold_s))
            if t[i] - t[j] < hold_s - 0.15:
                continue
            window = y[j:i + 1][np.isfinite(y[j:i + 1])]
            if len(window):
                best = max(best, float(window.min()))
    return best


def levels(seed, out, overrides):
    """Per log: each moved axis's held level in tolerances (a 3x step should read 3) and the two largest held
    levels on axes that did not move (a persistent episode there needs one beyond the detect fraction)."""
    from reco_monitor.tracking.tracker import AXES
    config, cases = sub.subset(seed)
    with open(Path(out) / "tracker_inputs.pkl", "rb") as f:
        per_case = pickle.load(f)
    for case in cases:
        moved = {e.axis for e in case.truth if e.kind == "persistent"}
        for rec in per_case[case.name]:
            tr = replay(rec, overrides)
            t = tr._out_t.array()[:, 0]
            level = tr._out_level.array()
            held = np.array([max(_held_for(t, level[:, ch] - tr._ref[ch], tr.config.hold_s)
                                 for ch in (a, len(AXES) + a)) / tr.tolerances[name]
                             for a, name in enumerate(AXES)])
            on = " ".join(f"{a}={held[AXES.index(a)]:.2f}" for a in sorted(moved))
            off = sorted(((held[i], a) for i, a in enumerate(AXES) if a not in moved), reverse=True)[:2]
            print(f"{case.name:48s} moved [{on:22s}] unmoved " + " ".join(f"{a}={v:.2f}" for v, a in off))


def parse(kv):
    out = {}
    for s in kv:
        k, v = s.split("=")
        d = getattr(TrackerConfig(), k)
        out[k] = (v in ("1", "True", "true")) if isinstance(d, bool) else (type(d)(v) if d is not None else float(v))
    return out


if __name__ == "__main__":
    if len(sys.argv) < 4 or sys.argv[1] not in ("record", "score", "levels"):
        print(__doc__)
        sys.exit(2)
    if sys.argv[1] == "record":
        record(int(sys.argv[2]), sys.argv[3])
    elif sys.argv[1] == "levels":
        levels(int(sys.argv[2]), sys.argv[3], parse(sys.argv[4:]))
    else:
        score(int(sys.argv[2]), sys.argv[3], parse(sys.argv[4:]))

"""The accuracy matrix's tracker alone, for comparing tracker rules (issue 19); not a test.

    python tests/accuracy_tracker_replay.py record SEED OUT [--only REGEX ...] [--part I/N]
    python tests/accuracy_tracker_replay.py score SEED OUT [k=v ...]   # re-run only the trackers, TrackerConfig
                                                                       # fields overridden (review_bursts=0, ...)
    python tests/accuracy_tracker_replay.py levels SEED OUT [k=v ...]  # per log: the moved axes' level / truth
                                                                       # and the largest level on an unmoved axis

``record`` replays, with the default estimator, the cells of ``tests/accuracy_subset.py``, or with ``--only``
the cases of the whole matrix of SEED whose names match a regular expression (as ``reco-monitor accuracy
--only``), and keeps, per log, what each DriftTracker was given (its config, tolerances, reference and every
update / set_tolerances / finish) in ``OUT/tracker_inputs_I.pkl``; ``--part I/N`` replays every N-th of those
cases from the I-th (0-based; run N of them at once, one per core, into the same OUT). ``score`` and ``levels``
read every part in OUT and feed those inputs to trackers built with the overrides: ``score`` prints the matrix's
tables (seconds, not the replay's minutes). The selection is kept in ``OUT/tracker_cases.json``. The pickles
are this script's own output: load only your own. The figures are in reco_monitor/RESULTS.md, "A step is not
jitter" and
"Where the remaining misses come from".
"""
import dataclasses
import glob
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import accuracy_subset as sub  # noqa: E402
import reco_monitor.monitor as mon  # noqa: E402
from reco_monitor.accuracy import (MatrixConfig, MatrixRun, format_matrix, generate_matrix, run_matrix,  # noqa: E402
                                   score_matrix, select_cases)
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


def selection(seed, only=()):
    """(MatrixConfig, cases): the subset's, or the whole matrix's cases matching ``only``."""
    if not only:
        return sub.subset(seed)
    config = MatrixConfig()
    return config, select_cases(generate_matrix(config, seed), only)


def recorded(seed, out):
    """(MatrixConfig, cases, {case name: tracker inputs}) of what ``record`` kept in ``out``."""
    out = Path(out)
    kept = out / "tracker_cases.json"
    only = json.loads(kept.read_text())["only"] if kept.exists() else []
    per_case = {}
    for path in sorted(glob.glob(str(out / "tracker_inputs*.pkl"))):
        with open(path, "rb") as f:
            per_case.update(pickle.load(f))
    config, cases = selection(seed, only)
    return config, [c for c in cases if c.name in per_case], per_case


def record(seed, out, only=(), part=(0, 1)):
    mon.DriftTracker = Recording
    config, cases = selection(seed, only)
    cases = cases[part[0]::part[1]]
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "tracker_cases.json").write_text(json.dumps({"seed": seed, "only": list(only)}))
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
    with open(Path(out) / f"tracker_inputs_{part[0]}.pkl", "wb") as f:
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
    config, cases, per_case = recorded(seed, out)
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
    config, cases, per_case = recorded(seed, out)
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
        rest, only, part = sys.argv[4:], [], (0, 1)
        while rest:
            flag, value, rest = rest[0], rest[1] if len(rest) > 1 else "", rest[2:]
            if flag == "--only" and value:
                only.append(value)
            elif flag == "--part" and "/" in value:
                part = tuple(int(v) for v in value.split("/"))
            else:
                sys.exit(f"unknown option {flag!r} (--only REGEX, --part I/N)")
        record(int(sys.argv[2]), sys.argv[3], only, part)
    elif sys.argv[1] == "levels":
        levels(int(sys.argv[2]), sys.argv[3], parse(sys.argv[4:]))
    else:
        score(int(sys.argv[2]), sys.argv[3], parse(sys.argv[4:]))

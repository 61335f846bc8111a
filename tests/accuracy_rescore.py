"""The accuracy matrix's trackers re-run on saved replays, for comparing tracker rules (issue 19); not a test.

    python tests/accuracy_rescore.py record SEED OUT [--only REGEX ...] [--workers N]
    python tests/accuracy_rescore.py score SEED OUT [--only REGEX ...] [FIELD=VALUE ...]

``record`` replays each case of the matrix of SEED (``reco-monitor accuracy``'s cases, ``--only`` as there; logs
cached in OUT/logs) with the default estimator, and keeps what a resumed replay starts from: the per-frame
results (``reco_monitor.outputs.save_partial``) and the replay state that covers all of them
(``reco_monitor.replay_state``), in OUT/runs/<case>/. A case already there is not replayed again. ``score``
resumes every saved case with the :class:`~reco_monitor.tracking.TrackerConfig` fields overridden (JSON
values: ``burst_must_swing=false``, ``swing_fraction=0.4``): the state covers every frame, so only the trackers
run (about a second a log instead of half a minute), and prints the matrix's tables, written to
OUT/score_<fields>/ as ``reco-monitor accuracy`` writes them. With the fields a replay uses, the scores equal
the whole replay's (checked on 106 logs of seed 1213 against ``reco-monitor accuracy``). A case saved under
other estimator settings (a new ``HomographyConfig`` field changes the state's fingerprint) is replayed
again with this checkout's estimator, about 12 s a log; ``score`` says how many. The figures are in
reco_monitor/RESULTS.md, "A shake swings both ways".
"""
import json
import multiprocessing
import sys
import time
from pathlib import Path

_MODEL = None


def _cases(seed: int, patterns: list[str]):
    from reco_monitor.accuracy import generate_matrix, select_cases

    cases = generate_matrix(seed=seed)
    return select_cases(cases, patterns) if patterns else cases


def _run_dir(out: Path, case) -> Path:
    from reco_monitor.names import safe_file_name

    return out / "runs" / safe_file_name(case.name)


def _init() -> None:
    global _MODEL
    from reco_monitor.replay import load_replay_model

    _MODEL = load_replay_model(None, threads=1)


def _options(tracker=None):
    from reco_monitor.monitor import MonitorOptions
    from reco_monitor.replay import ReplayOptions
    from reco_monitor.tracking import TrackerConfig

    return MonitorOptions(ReplayOptions(threads=1), tracker or TrackerConfig(), maps_every=0)


def _record_one(args) -> str:
    from reco_monitor.compare import cached_log
    from reco_monitor.logs import open_log
    from reco_monitor.monitor import monitor_log
    from reco_monitor.outputs import PARTIAL_DIR, atomic_write, save_partial
    from reco_monitor.replay_state import STATE_FILE, ReplayState, save_replay_state

    case, out = args
    run_dir = _run_dir(out, case)
    if (run_dir / PARTIAL_DIR / STATE_FILE).exists():
        return f"{case.name} (saved before)"
    log = cached_log(case.scenario, case.name, out / "logs", None)
    rows, state = [], ReplayState()
    monitor_log(open_log(log), _MODEL, _options(), rows=rows, state=state)
    save_partial(run_dir, rows)
    (run_dir / "log.txt").write_text(str(log))
    # last: a case is saved once this exists
    atomic_write(run_dir / PARTIAL_DIR / STATE_FILE, lambda path: save_replay_state(path, state))
    return case.name


def record(seed: int, out: Path, patterns: list[str], workers: int) -> None:
    cases = _cases(seed, patterns)
    start = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(workers, initializer=_init) as pool:
        for i, name in enumerate(pool.imap_unordered(_record_one, [(c, out) for c in cases])):
            print(f"[{i + 1}/{len(cases)}] {name} ({time.perf_counter() - start:.0f} s)", flush=True)


def score(seed: int, out: Path, patterns: list[str], fields: list[str]) -> None:
    from reco_monitor.accuracy import MatrixRun, format_matrix, score_matrix, write_matrix
    from reco_monitor.logs import open_log
    from reco_monitor.monitor import monitor_log
    from reco_monitor.outputs import PARTIAL_DIR, load_partial
    from reco_monitor.replay import load_replay_model
    from reco_monitor.replay_state import STATE_FILE, load_replay_state
    from reco_monitor.tracking import TrackerConfig

    tracker = TrackerConfig(**{k: json.loads(v) for k, v in (f.split("=", 1) for f in fields)})
    model = load_replay_model(None, threads=1)
    runs, start, stale = [], time.perf_counter(), 0
    for case in _cases(seed, patterns):
        run_dir = _run_dir(out, case)
        state = load_replay_state(run_dir / PARTIAL_DIR / STATE_FILE)
        if state is None:
            continue
        log = Path((run_dir / "log.txt").read_text())
        saved_under = state.fingerprint
        result = monitor_log(open_log(log), model, _options(tracker), precomputed=load_partial(run_dir), state=state)
        stale += state.fingerprint != saved_under  # saved under other estimator settings: replayed again
        segment = result.current(result.cameras[0]) if result.cameras else None
        runs.append(MatrixRun(case, "fused", result.episodes_frame(), 0.0,
                              dict(segment.tolerances) if segment is not None else {}))
    matrix = score_matrix(runs)
    print(f"{len(runs)} saved replays re-scored in {time.perf_counter() - start:.0f} s, tracker {fields or 'defaults'}")
    if stale:
        print(f"{stale} of them were saved under other estimator settings (a HomographyConfig or FusionConfig of "
              "another checkout): their estimators ran again with this checkout's, about 12 s a log")
    print(format_matrix(matrix))
    write_matrix(matrix, out / ("score_" + ("_".join(f.replace("=", "-") for f in fields) or "defaults")))


def main(argv: list[str]) -> None:
    if len(argv) < 3 or argv[0] not in ("record", "score"):
        sys.exit(__doc__)
    command, seed, out = argv[0], int(argv[1]), Path(argv[2])
    patterns, fields, workers, rest = [], [], 2, argv[3:]
    while rest:
        arg = rest.pop(0)
        if arg == "--only":
            patterns.append(rest.pop(0))
        elif arg == "--workers":
            workers = int(rest.pop(0))
        else:
            fields.append(arg)
    if command == "record":
        record(seed, out, patterns, workers)
    else:
        score(seed, out, patterns, fields)


if __name__ == "__main__":
    main(sys.argv[1:])

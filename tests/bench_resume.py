"""Time a replay whole against one interrupted half-way and resumed (default estimator); not a test.

    python tests/bench_resume.py LOG WORK_DIR [SAVE_EVERY_FRAMES]

Replays LOG into WORK_DIR/full, then into WORK_DIR/cut stopped at half its frames (as Ctrl-C stops it) and
resumed; prints both times, the size of the saved replay state and the time its saves took, and checks that
the resumed run's tables equal the whole run's. SAVE_EVERY_FRAMES (default the replay's 500) sets how often the
partial results and the state are saved, so that a short log has a state at its half. The figures are in the
README ("Replaying logs").
"""
import shutil
import sys
import time
from pathlib import Path

import pandas as pd

import reco_monitor.outputs as outputs
import reco_monitor.replay_state as replay_state
from reco_monitor.monitor import MonitorOptions
from reco_monitor.outputs import replay_to_dir
from reco_monitor.replay import ReplayOptions, load_replay_model


def main(log: Path, work: Path, save_every: int | None = None) -> None:
    if save_every is not None:
        outputs._PARTIAL_EVERY = save_every
    saves = []
    save = replay_state.save_replay_state

    def timed_save(path, state):
        t0 = time.perf_counter()
        save(path, state)
        saves.append((time.perf_counter() - t0, Path(path).stat().st_size, state.rows))

    outputs.save_replay_state = timed_save
    shutil.rmtree(work, ignore_errors=True)
    model = load_replay_model(None)
    options = MonitorOptions(ReplayOptions(), maps_every=0)
    wall, cpu = time.perf_counter(), time.process_time()
    replay_to_dir(log, work / "full", model, options)
    print(f"whole: {time.perf_counter() - wall:.1f} s wall, {time.process_time() - cpu:.1f} s CPU")
    frames = len(pd.read_parquet(work / "full" / "estimates.parquet"))

    whole_saves = len(saves)
    stopped_at = [0]

    def interrupt(done, total):
        if save_every is None:  # at half the frames
            stop = done >= frames // 2
        else:  # just after the first state saved past half the frames
            stop = len(saves) > whole_saves and saves[-1][2] >= frames // 2
        if stop:
            stopped_at[0] = done
            raise KeyboardInterrupt

    try:
        replay_to_dir(log, work / "cut", model, options, on_progress=interrupt)
    except KeyboardInterrupt:
        pass
    if saves:
        print(f"replay state: {len(saves)} saves, {1000 * sum(s[0] for s in saves) / len(saves):.1f} ms each, "
              f"{saves[-1][1] / 1e6:.2f} MB the last")
    wall, cpu = time.perf_counter(), time.process_time()
    replay_to_dir(log, work / "cut", model, options, resume=True)
    print(f"resumed after {stopped_at[0]} of {frames} frames: {time.perf_counter() - wall:.1f} s wall, "
          f"{time.process_time() - cpu:.1f} s CPU")
    for name in ("estimates.parquet", "detections.parquet", "tracks.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(work / "cut" / name), pd.read_parquet(work / "full" / name),
                                      check_exact=True)
    print("the resumed run's tables equal the whole run's")


if __name__ == "__main__":
    if len(sys.argv) not in (3, 4):
        sys.exit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3]) if len(sys.argv) == 4 else None)

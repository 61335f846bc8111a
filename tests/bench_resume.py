"""Time a replay whole against one interrupted half-way and resumed (default estimator); not a test.

    python tests/bench_resume.py LOG WORK_DIR

Replays LOG into WORK_DIR/full, then into WORK_DIR/cut stopped at half its frames (as Ctrl-C stops it) and
resumed; prints both times and checks that the resumed run's tables equal the whole run's. The figures are in
the README ("Replaying logs").
"""
import shutil
import sys
import time
from pathlib import Path

import pandas as pd

from reco_monitor.monitor import MonitorOptions
from reco_monitor.outputs import replay_to_dir
from reco_monitor.replay import ReplayOptions, load_replay_model


def main(log: Path, work: Path) -> None:
    shutil.rmtree(work, ignore_errors=True)
    model = load_replay_model(None)
    options = MonitorOptions(ReplayOptions(), maps_every=0)
    wall, cpu = time.perf_counter(), time.process_time()
    replay_to_dir(log, work / "full", model, options)
    print(f"whole: {time.perf_counter() - wall:.1f} s wall, {time.process_time() - cpu:.1f} s CPU")
    frames = len(pd.read_parquet(work / "full" / "estimates.parquet"))

    def interrupt(done, total):
        if done >= frames // 2:
            raise KeyboardInterrupt

    try:
        replay_to_dir(log, work / "cut", model, options, on_progress=interrupt)
    except KeyboardInterrupt:
        pass
    wall, cpu = time.perf_counter(), time.process_time()
    replay_to_dir(log, work / "cut", model, options, resume=True)
    print(f"resumed after {frames // 2} of {frames} frames: {time.perf_counter() - wall:.1f} s wall, "
          f"{time.process_time() - cpu:.1f} s CPU")
    for name in ("estimates.parquet", "detections.parquet", "tracks.parquet"):
        pd.testing.assert_frame_equal(pd.read_parquet(work / "cut" / name), pd.read_parquet(work / "full" / name),
                                      check_exact=True)
    print("the resumed run's tables equal the whole run's")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]))

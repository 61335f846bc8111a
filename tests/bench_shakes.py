"""How often the drift tracker finds the simulator's shake, by peak and frequency; not a test.

    python tests/bench_shakes.py [FIELD=VALUE ...]

Feeds :class:`~reco_monitor.tracking.DriftTracker` the tests' precise series (the homography's kind of
estimate: a small bias and noise of a hundredth of a unit, 10 fps, 40 s; seeds 5-14) with the simulator's
damped shake (2.5 s, at 20 s) on each axis, peaks of 1.5, 2 and 3 times the axis's tolerance (the tests'
typical pole) at 1-3 Hz, and prints per peak and frequency how many of the 60 series (6 axes x 10 seeds) give
exactly one transient episode on the shaken axis. ``FIELD=VALUE``: :class:`~reco_monitor.tracking.TrackerConfig`
fields (JSON values, e.g. ``min_transient_s=0.3``). The tracker gets the pole's ground displacement basis, as
the monitor gives it. The figures are in reco_monitor/RESULTS.md, "The first
swing given back".
"""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from test_tracking import add, damped_jitter, precise_series, typical_pole  # noqa: E402

from reco.geometry import AXES  # noqa: E402
from reco_monitor.tracking import (  # noqa: E402
    DriftTracker,
    TrackerConfig,
    ground_displacement_basis,
    tolerances_from_geometry,
)

PEAKS = (1.5, 2.0, 3.0)
FREQUENCIES_HZ = (1.0, 1.5, 2.0, 2.5, 3.0)
SEEDS = range(5, 15)


def main(fields: list[str]) -> None:
    overrides = {k: json.loads(v) for k, v in (f.split("=", 1) for f in fields)}
    config = TrackerConfig(reference_s=10.0, **overrides)
    tolerances = tolerances_from_geometry(*typical_pole())
    basis = ground_displacement_basis(*typical_pole())  # as the monitor gives it
    print("peak / tolerance  " + "  ".join(f"{f:g} Hz".rjust(7) for f in FREQUENCIES_HZ), overrides or "")
    for peak in PEAKS:
        cells = []
        for frequency_hz in FREQUENCIES_HZ:
            found = total = 0
            for axis in AXES:
                for seed in SEEDS:
                    t, near, far = precise_series(40.0, seed)
                    add(near, far, AXES.index(axis), damped_jitter(t, 20.0, 2.5, peak * tolerances[axis], frequency_hz))
                    tracker = DriftTracker.fit(t, near, far, config, tolerances, displacement_basis=basis)
                    found += [(e.kind, e.axis) for e in tracker.episodes] == [("transient", axis)]
                    total += 1
            cells.append(f"{found}/{total}".rjust(7))
        print(f"{peak:g}x".ljust(17) + "  ".join(cells))


if __name__ == "__main__":
    main(sys.argv[1:])

"""The accuracy matrix's development subset (issue 19), for comparing two estimator versions; not a test.

    python tests/accuracy_subset.py SEED OUT [SITES] [RANDOM_SITES] [RANDOM_SLOPED_EVERY] [ONLY_SITE]

Replays, with the default estimator, the cells the verdicts depend on most, on intersection-a and one random
site (default): steps of every axis at 3x the tolerance, pitch / ty / tz ramps and roll / pitch / tz bursts at
3x, pitch / yaw / tz steps at 1x, a calm log and the three combined cases per site: 38 logs, 20 s at 480x272
and 10 fps, cached in OUT/logs by scenario hash (as ``reco-monitor accuracy``, which runs the whole matrix).
Prints and writes the same tables. The figures are in the README, "Tracked frames". RANDOM_SLOPED_EVERY is
``MatrixConfig.random_sloped_every`` (0: every random site flat; default 2); ONLY_SITE keeps one site's logs
(``random-1``: the second random site, sloped by default, so ``... "" 2 2 random-1`` against ``... "" 2 0
random-1`` compares one site on sloped and on flat ground).
"""
import sys
import time
from pathlib import Path

from reco_monitor.accuracy import MatrixConfig, format_matrix, generate_matrix, run_matrix, score_matrix, write_matrix

CELLS = tuple([("step", axis, 3.0) for axis in ("roll", "pitch", "yaw", "tx", "ty", "tz")]
              + [("ramp", axis, 3.0) for axis in ("pitch", "ty", "tz")]
              + [("jitter", axis, 3.0) for axis in ("roll", "pitch", "tz")]
              + [("step", axis, 1.0) for axis in ("pitch", "yaw", "tz")])


def subset(seed: int, sites: tuple[str, ...] = ("intersection-a",), random_sites: int = 1,
           random_sloped_every: int = MatrixConfig.random_sloped_every, only_site: str | None = None):
    """(MatrixConfig, cases) of the subset for ``seed``."""
    config = MatrixConfig(cells=CELLS, sites=sites, random_sites=random_sites, random_sloped_every=random_sloped_every)
    cases = generate_matrix(config, seed)
    return config, [c for c in cases if only_site is None or c.site == only_site]


def main(seed: int, out: Path, sites: tuple[str, ...], random_sites: int, random_sloped_every: int,
         only_site: str | None) -> None:
    config, cases = subset(seed, sites, random_sites, random_sloped_every, only_site)
    start = time.perf_counter()
    runs = run_matrix(cases, None, ["fused"], out,
                      lambda stage, done, total: print(f"{stage} {done}/{total}", file=sys.stderr, flush=True))
    score = score_matrix(runs, config)
    print(format_matrix(score))
    write_matrix(score, out, cases)
    print(f"{len(cases)} logs in {(time.perf_counter() - start) / 60:.1f} min")


if __name__ == "__main__":
    if len(sys.argv) < 3:
        print(__doc__)
        sys.exit(2)
    main(int(sys.argv[1]), Path(sys.argv[2]),
         tuple(s for s in sys.argv[3].split(",") if s) if len(sys.argv) > 3 else ("intersection-a",),
         int(sys.argv[4]) if len(sys.argv) > 4 else 1,
         int(sys.argv[5]) if len(sys.argv) > 5 else MatrixConfig.random_sloped_every,
         sys.argv[6] if len(sys.argv) > 6 else None)

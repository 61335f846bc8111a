"""The accuracy matrix's development subset (issue 19), for comparing two estimator versions; not a test.

    python tests/accuracy_subset.py SEED OUT [SITES] [RANDOM_SITES] [RANDOM_SLOPED_EVERY] [ONLY_SITE] [homography.K=V ...]

Replays, with the default estimator, the cells the verdicts depend on most, on intersection-a and one random
site (default): steps of every axis at 3x the tolerance, pitch / ty / tz ramps and roll / pitch / tz bursts at
3x, pitch / yaw / tz steps at 1x, a calm log and the three combined cases per site: 38 logs, 20 s at 480x272
and 10 fps, cached in OUT/logs by scenario hash (as ``reco-monitor accuracy``, which runs the whole matrix).
Prints and writes the same tables. The figures are in reco_monitor/RESULTS.md, "Tracked frames".
RANDOM_SLOPED_EVERY is ``MatrixConfig.random_sloped_every`` (0: every random site flat; default 2); ONLY_SITE
keeps one site's logs (``random-1``: the second random site, sloped by default, so ``... "" 2 2 random-1`` against ``... "" 2 0
random-1`` compares one site on sloped and on flat ground). ``homography.K=V`` sets a
:class:`~reco_monitor.estimators.HomographyConfig` field (``homography.max_image_side=240``: the homography at
half the network size), to compare an estimator setting on the same logs.
"""
import json
import sys
import time
from pathlib import Path

from reco_monitor.estimators import HomographyConfig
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
         only_site: str | None, homography: dict) -> None:
    config, cases = subset(seed, sites, random_sites, random_sloped_every, only_site)
    start = time.perf_counter()
    runs = run_matrix(cases, None, ["fused"], out,
                      lambda stage, done, total: print(f"{stage} {done}/{total}", file=sys.stderr, flush=True),
                      homography=HomographyConfig(**homography) if homography else None)
    score = score_matrix(runs, config)
    print(format_matrix(score))
    write_matrix(score, out, cases)
    print(f"{len(cases)} logs in {(time.perf_counter() - start) / 60:.1f} min")


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("homography.")]
    settings = dict(a[len("homography."):].split("=", 1) for a in sys.argv[1:] if a.startswith("homography."))
    if len(args) < 2:
        print(__doc__)
        sys.exit(2)
    main(int(args[0]), Path(args[1]),
         tuple(s for s in args[2].split(",") if s) if len(args) > 2 else ("intersection-a",),
         int(args[3]) if len(args) > 3 else 1,
         int(args[4]) if len(args) > 4 else MatrixConfig.random_sloped_every,
         (args[5] or None) if len(args) > 5 else None,
         {k: json.loads(v) for k, v in settings.items()})

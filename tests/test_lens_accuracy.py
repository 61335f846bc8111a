"""Through a lens the monitor gives the pinhole camera's answers: a yaw step of 1 deg and a height step of
-0.3 m, seen through a strong barrel plumb_bob lens (k1 -0.25, k2 0.08) and through an equidistant fisheye,
give the pinhole log's verdict, on the same axis and no other, measured within 0.15 deg / 0.08 m.
Bundled model, default estimator (fused), 480x272, 30 s at 8 fps, the step at 12 s (reco_monitor.lens_cost;
the README's lens table shows the same logs with D left out of the calibration)."""

from __future__ import annotations

import pytest

from reco_monitor.lens_cost import DRIFTS, measure_case
from reco_monitor.replay import load_replay_model

LEVEL_TOL = {"yaw": 0.15, "tz": 0.08}  # deg, m: the product's goals


@pytest.fixture(scope="module")
def model():
    return load_replay_model(None, threads=2)


@pytest.fixture(scope="module")
def pinhole(model, tmp_path_factory):
    """The pinhole case of each drift, measured once per module."""
    cache = {}

    def get(drift):
        if drift not in cache:
            cache[drift] = measure_case(model, drift, "none", "pinhole", tmp_path_factory.mktemp("pinhole"))
        return cache[drift]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("lens", ["plumb_bob", "fisheye"])
@pytest.mark.parametrize("drift", list(DRIFTS))
def test_a_drift_through_a_lens_gets_the_pinhole_verdict_and_level(model, pinhole, tmp_path, drift, lens):
    axis = DRIFTS[drift][0]
    reference = pinhole(drift)
    got = measure_case(model, drift, lens, "handled", tmp_path)
    assert reference.verdict == "drift" and reference.other_axes == (), reference
    assert got.verdict == reference.verdict, got
    assert got.other_axes == reference.other_axes, got
    assert got.error <= LEVEL_TOL[axis], got

"""reco-monitor snapshot: a small recording opened in Rerun's real web viewer (headless Chromium), one PNG a tab.

Slow (the viewer is WebAssembly rendered on the CPU); skipped where Chromium or Playwright is missing
(`.ci/run` installs Debian's chromium)."""

import math

import numpy as np
import pytest

from reco import geometry as g
from reco_monitor.displacement import DisplacementGrid
from reco_monitor.rerun_log import NO_DATA_RGBA, RerunLogger
from reco_monitor.snapshot import find_chromium

pytestmark = pytest.mark.slow

K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
SIZE = (640, 480)
T = g.nominal_extrinsic(6.0, 12 * math.pi / 180).numpy()


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    if find_chromium() is None:
        pytest.skip("no Chromium on PATH (apt-get install chromium)")
    pytest.importorskip("playwright.sync_api", reason="Playwright's Python package is not installed")
    from PIL import Image

    from reco_monitor.snapshot import SnapshotConfig, snapshot

    tmp = tmp_path_factory.mktemp("snap")
    rrd = tmp / "recording.rrd"
    grid = np.full((40, 40), np.nan, np.float32)  # mostly outside the view: no data
    grid[20:, 10:30] = 0.3
    with RerunLogger(rrd, "snap") as logger:
        logger.send_blueprint(["cam0"])
        for i in range(20):
            logger.log_frame("cam0", i, 0.1 * i, None, "image/jpeg", K, T, SIZE, np.zeros(6), np.zeros(6), [20.0], None)
            logger.log_event("cam0", 0.1 * i, "WARN" if i % 2 else "INFO", f"event number {i}")
        logger.log_maps("cam0", 19, 1.9, {"noisy": grid, "compensation": grid, "residual": grid}, DisplacementGrid())
    paths = snapshot(rrd, tmp / "png", SnapshotConfig(width=1200, height=800, load_s=8.0, tab_s=4.0))
    return {p.name: np.asarray(Image.open(p).convert("RGB")).astype(int) for p in paths}


def test_one_png_per_tab(shots):
    assert sorted(shots) == ["00-cam0.png", "01-world_3D-c45ee5d8.png"]


def test_masked_bev_cells_are_grey_not_the_colormaps_maximum(shots):
    img = shots["00-cam0.png"]
    grey = (np.abs(img - np.array(NO_DATA_RGBA[:3])).max(-1) <= 3).sum()
    yellow = (np.abs(img - np.array([253, 231, 37])).max(-1) <= 30).sum()  # viridis at 1.0
    assert grey > 5000  # the masked cells of three maps
    assert yellow < grey / 5  # only the scale's end is the maximum colour


def test_the_events_panel_shows_text_rows(shots):
    img = shots["00-cam0.png"]
    h, w = img.shape[:2]
    rows = img[int(0.80 * h):int(0.93 * h), : int(0.3 * w)]  # below the events header, bottom left
    dark = (rows.mean(-1) < 110).sum()
    assert dark > 200, "no text below the events list's header"

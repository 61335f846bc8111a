"""The synthetic world's polygons (vehicles, buildings, windows): edges that move with the camera by fractions of
a pixel, as a real camera's do, and simulated logs cached under the renderer that drew them."""
import numpy as np
import pytest

import reco.data.synthetic as synthetic
from reco.data.synthetic import _fill


def _covered_width(left_px: float, antialias: bool, dtype) -> float:
    """Pixels covered along a row of a square from ``left_px`` to 20 px drawn on a black image."""
    img = np.zeros((30, 30, 3), dtype)
    square = np.array([[left_px, 5.0], [20.0, 5.0], [20.0, 25.0], [left_px, 25.0]])
    _fill(img, square, (255.0, 255.0, 255.0), antialias=antialias)
    return float(img[15, :, 0].astype(np.float64).sum() / 255.0)


@pytest.mark.parametrize("dtype", [np.uint8, np.float32])
def test_an_anti_aliased_edge_moved_by_a_quarter_pixel_moves_the_filled_area_by_about_as_much(dtype):
    widths = [_covered_width(10.0 + 0.25 * k, True, dtype) for k in range(5)]
    steps = -np.diff(widths)
    assert np.all(np.abs(steps - 0.25) < 0.12), widths


def test_an_aliased_edge_moves_in_whole_pixels():
    """What renderer 1 drew (and the id buffer still does: boxes and occlusion count whole pixels)."""
    widths = [_covered_width(10.0 + 0.25 * k, False, np.uint8) for k in range(5)]
    assert set(np.round(-np.diff(widths), 6)) <= {0.0, 1.0} and widths[0] != widths[-1], widths


def test_float_and_8_bit_images_take_the_same_anti_aliased_edges():
    """The lit path draws on a float image through an 8-bit coverage mask; the plain path on 8-bit directly."""
    for left in (10.0, 10.3, 10.6):
        assert abs(_covered_width(left, True, np.float32) - _covered_width(left, True, np.uint8)) < 0.05


def test_simulated_logs_are_cached_under_the_renderer_version(tmp_path, monkeypatch):
    from reco_monitor import compare
    from reco_monitor.scenario import parse_scenario

    scenario = parse_scenario('duration_s = 0.2\nfps = 5\nsite = "intersection-a"\nimage_size = [96, 54]\n')
    first = compare.cached_log(scenario, "calm", tmp_path, None)
    assert compare.cached_log(scenario, "calm", tmp_path, None) == first  # cached: not simulated again
    monkeypatch.setattr(synthetic, "RENDERER_VERSION", synthetic.RENDERER_VERSION + 1)
    other = compare.cached_log(scenario, "calm", tmp_path, None)
    assert other != first and other.exists()

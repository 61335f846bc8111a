"""Ground that is not a plane (issue 21): the height field, the ray-cast renderer, objects on the surface,
flat sites byte for byte unchanged, and the ``synthetic:val-sloped`` split."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from reco import geometry
from reco.cli import main
from reco.data.ground import GroundCast, GroundProfile, cast_rays_to_ground, ground_height_m, hides_ground
from reco.data.synthetic import (SITES, SLOPED_SITES, Appearance, SyntheticWorld, _Camera, _ground_texture,
                                 _RayGeometry,
                                 _structures, bundled_site, flat_variant, random_site, site_ground_height_m,
                                 sloped_variant)
from reco.data.training import parse_sites, render_synthetic_frames, site_for_frame
from reco.model.config import DataConfig

OFFSET = np.array([0.002, -0.001, 0.003, 0.05, 0.0, -0.02])

#: Frames of flat sites as the renderer drew them before sloped ground (main at 86a803d), redrawn under
#: RENDERER_VERSION 2 (anti-aliased polygons; the boxes unchanged): 160x90, seed 3, t = 1.5 s, OFFSET,
#: per bundled flat site, intersection-a under sun, wet and dusk, and random_site(default_rng(5), "r5"); and
#: render_synthetic_frames(DataConfig(sites="bundled"), 12, (96, 54), seed=3). Made on one machine: another's
#: floating point may round a few pixels the other way, so frames are compared within that, not by hash (a
#: renderer change moves far more).
REFERENCE = Path(__file__).parent / "data" / "flat_renders_r2.npz"  # RENDERER_VERSION 2
#: sha256 of repr(random_site(default_rng(5), "r5")) on main at 86a803d (the repr seeds a site's world).
GOLDEN_RANDOM_REPR = "4f13c5fda29dd99711763651c183ae3e82ac409c2a12337b12dba5e95fd0c365"


@pytest.fixture(scope="module")
def reference():
    with np.load(REFERENCE) as data:
        return {k: data[k] for k in data.files}


def _assert_same_image(image: np.ndarray, want: np.ndarray) -> None:
    """Equal up to floating-point rounding on another machine: at most 1 % of the values differ, by at most 2
    grey levels on average there (measured: the same bytes on the machine that made the reference)."""
    assert image.shape == want.shape and image.dtype == want.dtype
    diff = np.abs(image.astype(np.int16) - want.astype(np.int16))
    assert (diff > 0).mean() <= 0.01, f"{(diff > 0).mean():.2%} of the values differ"
    if (diff > 0).any():
        assert diff[diff > 0].mean() <= 2.0


def _assert_same_render(sample, reference: dict, key: str) -> None:
    _assert_same_image(sample.image, reference[key + "/image"])
    assert list(sample.classes) == list(reference[key + "/classes"])
    for name in ("boxes_3d", "boxes_2d", "truncation", "occlusion"):
        np.testing.assert_allclose(np.asarray(getattr(sample, name), np.float64),
                                   reference[key + "/" + name].astype(np.float64), atol=1e-4, err_msg=name)


# ----------------------------------------------------------------------------- flat sites: unchanged


@pytest.mark.parametrize("name", list(SITES))
def test_flat_bundled_sites_render_what_they_rendered_before_sloped_ground(name, reference):
    _assert_same_render(SyntheticWorld(name, image_size=(160, 90), seed=3).render(1.5, OFFSET), reference, name)


def test_flat_site_under_an_appearance_and_a_random_site_render_what_they_rendered_before(reference):
    lit = Appearance(sun_elevation_deg=30.0, wet=True, dusk=True)
    sample = SyntheticWorld("intersection-a", image_size=(160, 90), seed=3, appearance=lit).render(1.5, OFFSET)
    _assert_same_render(sample, reference, "intersection-a/sun-wet-dusk")
    site = random_site(np.random.default_rng(5), "r5")
    assert site.ground is None
    assert hashlib.sha256(repr(site).encode()).hexdigest() == GOLDEN_RANDOM_REPR
    _assert_same_render(SyntheticWorld(site, image_size=(160, 90), seed=3).render(1.5, OFFSET), reference, "random-5")


def test_training_frames_of_flat_sites_are_unchanged(reference):
    cache = render_synthetic_frames(DataConfig(sites="bundled"), 12, (96, 54), seed=3)
    _assert_same_image(cache.images, reference["training/images"])
    np.testing.assert_allclose(cache.T_true, reference["training/T_true"], atol=1e-9)
    np.testing.assert_allclose(np.concatenate(cache.boxes_3d), reference["training/boxes_3d"], atol=1e-6)


def test_a_zero_height_field_renders_what_the_flat_path_renders():
    """The height-field path with h == 0 everywhere (the cast, the remap) against the plane's homography."""
    flat = SITES["intersection-a"]
    zero = sloped_variant(flat, GroundProfile(breaks_m=(20.0,), grades_pct=(0.0,), curve_m=(30.0,)))
    a = SyntheticWorld(flat, image_size=(240, 136), seed=2).render(3.0, OFFSET)
    b = SyntheticWorld(zero, image_size=(240, 136), seed=2).render(3.0, OFFSET)
    np.testing.assert_array_equal(a.boxes_3d, b.boxes_3d)
    np.testing.assert_array_equal(a.boxes_2d, b.boxes_2d)
    np.testing.assert_array_equal(a.occlusion, b.occlusion)
    diff = np.abs(a.image.astype(np.int16) - b.image.astype(np.int16)).max(axis=2)
    # Away from the horizon: the rounding of remap against warpPerspective. At the horizon the cast's range
    # (400 m) and its pixel-centre convention (that of the warp, half a pixel off the plane's sky test) differ.
    rays = _RayGeometry(_Camera(a.K, SyntheticWorld(flat, image_size=(240, 136)).T_nominal), (240, 136))
    horizon = (rays.dz > -0.02) & (rays.dz < 0.01)
    assert diff[~horizon].mean() < 0.3 and diff[~horizon].max() <= 2
    assert diff.mean() < 0.5


# ----------------------------------------------------------------------------- the height field

PROFILE = GroundProfile(breaks_m=(40.0, 100.0), grades_pct=(5.0, -2.0), curve_m=(30.0, 40.0),
                        cross_slope_pct=1.0, camber_pct=2.0, lateral_run_m=20.0)


def test_flat_zone_is_exactly_zero_up_to_the_break():
    x = np.linspace(-5.0, 40.0, 181)[:, None]
    y = np.linspace(-60.0, 60.0, 41)[None, :]
    h = ground_height_m(PROFILE, x, y, road_y_m=-2.0, road_half_width_m=7.0)
    assert h.shape == (181, 41) and np.all(h == 0.0)
    assert ground_height_m(PROFILE, np.float32(50.0), np.float32(0.0)).dtype == np.float32


def test_grades_at_given_distances_follow_the_vertical_curves():
    x = np.array([55.0, 70.0, 100.0, 120.0, 140.0, 160.0])
    h = ground_height_m(dataclasses.replace(PROFILE, cross_slope_pct=0.0, camber_pct=0.0), x, np.zeros(6))
    # First curve 40-70 m to +5 %: u^2 / 2L; then straight; second 100-140 m to -2 %.
    first = np.array([0.05 * 15 ** 2 / 60, 0.05 * 15, 0.05 * 15 + 1.5, 0.05 * 15 + 2.5, 0.05 * 15 + 3.5,
                      0.05 * 15 + 4.5])
    second = -0.07 * np.array([0.0, 0.0, 0.0, 20 ** 2 / 80, 40 - 20, 60 - 20])
    np.testing.assert_allclose(h, first + second, atol=1e-12)
    far = np.array([200.0, 201.0])  # after the last curve the grade is -2 %
    assert np.diff(ground_height_m(PROFILE, far, np.zeros(2)))[0] == pytest.approx(-0.02, abs=1e-9)


def test_height_and_slope_are_continuous():
    x = np.arange(0.0, 200.0, 0.01)
    for y in (-12.0, -2.0, 0.0, 5.0, 30.0):
        h = ground_height_m(PROFILE, x, np.full_like(x, y), road_y_m=-2.0, road_half_width_m=7.0)
        slope = np.diff(h) / 0.01
        assert np.abs(np.diff(h)).max() < 0.01 * 0.2  # no step: |dh| <= max slope * dx
        assert np.abs(np.diff(slope)).max() < 1e-3  # C1 along x: grades change over the vertical curves
    # Across: cross slope and camber only beyond the run-in; the crown is the road's highest line.
    yy = np.linspace(-30, 30, 601)
    across = ground_height_m(PROFILE, np.full_like(yy, 150.0), yy, road_y_m=-2.0, road_half_width_m=7.0)
    along = ground_height_m(dataclasses.replace(PROFILE, cross_slope_pct=0.0, camber_pct=0.0), 150.0, 0.0)
    expected = along + 0.01 * yy - 0.02 / (2 * 7.0) * np.minimum(np.abs(yy + 2.0), 7.0) ** 2
    np.testing.assert_allclose(across, expected, atol=1e-12)


def test_profiles_refuse_bad_values():
    with pytest.raises(ValueError, match="at least 5 m"):
        GroundProfile(breaks_m=(2.0,))
    with pytest.raises(ValueError, match="same length"):
        GroundProfile(breaks_m=(40.0, 90.0), grades_pct=(3.0,), curve_m=(20.0,))
    with pytest.raises(ValueError, match="inside the one before"):
        GroundProfile(breaks_m=(40.0, 50.0), grades_pct=(3.0, 0.0), curve_m=(20.0, 20.0))
    with pytest.raises(ValueError, match="grades_pct"):
        GroundProfile(grades_pct=(30.0,))
    with pytest.raises(ValueError, match="ground must be"):
        dataclasses.replace(SITES["intersection-a"], ground="steep")


def test_a_tall_crest_hides_ground_and_no_bundled_or_drawn_profile_does():
    hiding = GroundProfile(breaks_m=(80.0,), grades_pct=(-8.0,), curve_m=(30.0,))
    assert hides_ground(hiding, 4.5)
    with pytest.raises(ValueError, match="hides ground"):
        SyntheticWorld(sloped_variant(dataclasses.replace(SITES["junction-d"], height_m=4.5), hiding))
    assert not hides_ground(GroundProfile(breaks_m=(80.0,), grades_pct=(8.0,), curve_m=(30.0,)), 4.5)
    for site in SLOPED_SITES.values():
        assert not hides_ground(site.ground, site.height_m, site.road_offset_m, site.road_half_width_m)
    for i in range(30):
        site = site_for_frame(i, 11, "bundled+sloped") if i < 5 else random_site(np.random.default_rng(i), sloped=True)
        assert not hides_ground(site.ground, site.height_m, site.road_offset_m, site.road_half_width_m)
        assert 30.0 <= site.ground.break_m <= 90.0


# ----------------------------------------------------------------------------- ray casting and the render


def test_cast_rays_meet_the_surface_and_flat_zone_rays_equal_the_plane():
    rng = np.random.default_rng(0)
    d = np.c_[np.ones(4000), rng.uniform(-0.6, 0.6, 4000), rng.uniform(-0.3, 0.08, 4000)]
    origin = np.array([0.1, -0.2, 6.5])

    def h(x, y):
        return ground_height_m(PROFILE, x, y, -2.0, 7.0)

    t, hit = cast_rays_to_ground(origin, d, h, PROFILE.break_m)
    p = origin + t[hit, None] * d[hit]
    assert np.abs(p[:, 2] - h(p[:, 0], p[:, 1])).max() < 1e-4
    plane = -origin[2] / d[:, 2]
    flat = (d[:, 2] < 0) & (origin[0] + plane * d[:, 0] <= PROFILE.break_m)
    assert flat.sum() > 500 and np.array_equal(t[flat], plane[flat])
    # A miss is a ray still above the ground at the end of the march's range (400 m horizontally).
    miss = ~hit
    end = origin + (400.0 / np.hypot(d[miss, 0], d[miss, 1]))[:, None] * d[miss]
    assert miss.sum() > 10 and (end[:, 2] > h(end[:, 0], end[:, 1])).all()
    # The first crossing: nothing of the ray before its hit is under the ground.
    s = np.linspace(0.0, 1.0, 50)[None, :, None] * (t[hit, None, None] * d[hit, None, :]) + origin
    assert (s[..., 2] - h(s[..., 0], s[..., 1]) > -1e-4).all()
    # Polished from guesses: the same hits.
    t2, hit2 = cast_rays_to_ground(origin, d, h, PROFILE.break_m, t_guess=np.where(hit, t * 1.01, np.nan))
    assert np.array_equal(hit, hit2) and np.allclose(t2[hit], t[hit], atol=1e-5)


@pytest.mark.parametrize("name", ["intersection-a-sloped", "boulevard-e-sloped"])
def test_the_fast_cast_matches_a_fine_march_of_every_pixel(name):
    fast = SyntheticWorld(name, image_size=(240, 136))
    fine = SyntheticWorld(name, image_size=(240, 136), ground_cast=GroundCast(0.25, 0.005, 400.0, 30, coarse_px=1))
    cam = _Camera(fast.K, fast.T_nominal)
    a, b = fast._surface_view(cam), fine._surface_view(cam)
    assert a.band == b.band > 0
    assert np.array_equal(a.hit, b.hit) and np.array_equal(a.sky, b.sky)
    assert np.abs(a.map_col - b.map_col)[a.hit].max() < 0.01  # texture cells (6 cm)
    assert np.abs(a.map_row - b.map_row)[a.hit].max() < 0.01


def test_a_painted_edge_beyond_the_break_shows_where_the_surface_point_projects():
    """The far edge of the cross road (asphalt -> sidewalk at x = 55 m) left of the main road, 2 m up a grade."""
    site = sloped_variant(SITES["intersection-a"], GroundProfile(breaks_m=(20.0,), grades_pct=(8.0,), curve_m=(20.0,),
                                                                 cross_slope_pct=2.0))
    world = SyntheticWorld(site, image_size=(960, 544))
    cam = _Camera(world.K, world.T_nominal)
    image = world._render_surface(cam, world._surface_view(cam)).astype(np.float64).mean(axis=2)
    x_edge, y = 55.0, 10.0
    z = float(site_ground_height_m(site, x_edge, y))
    assert z > 2.0

    def project(point):
        u, v = cam.pix(cam.to_cam(np.array([point])))[0]
        return u, v

    u, v_surface = project([x_edge, y, z])
    _, v_plane = project([x_edge, y, 0.0])
    assert v_plane - v_surface > 10  # the grade lifts the edge by many rows
    column = image[:, int(round(u))]
    rows = np.arange(int(v_surface) - 5, int(v_surface) + 6)  # the sidewalk beyond is 3 m (about 8 rows) deep
    asphalt, concrete = column[rows[-1]], column[rows[0]]  # nearer (below): asphalt; farther (above): sidewalk
    assert concrete - asphalt > 30
    mid = 0.5 * (asphalt + concrete)
    crossing = rows[:-1][(column[rows[:-1]] >= mid) & (column[rows[1:]] < mid)]
    assert len(crossing) and np.min(np.abs(crossing + 0.5 - v_surface)) < 1.5


def test_boxes_stand_on_the_surface():
    site = SLOPED_SITES["intersection-a-sloped"]
    world = SyntheticWorld(site, image_size=(480, 272), seed=4)
    beyond = 0
    for time_s in (0.0, 7.0, 21.0):
        sample = world.render(time_s, OFFSET)
        b = sample.boxes_3d
        ground = site_ground_height_m(site, b[:, 0], b[:, 1])
        np.testing.assert_allclose(b[:, 2], ground + b[:, 4] / 2, atol=1e-12)  # centre z = h(x, y) + half height
        beyond += int((ground > 0.3).sum())
        # The bottom centre of each box projects onto a pixel whose ray (at the frame's true pose) meets the
        # surface at that point.
        T_true = geometry.apply_offset(torch.from_numpy(world.T_nominal), torch.from_numpy(OFFSET)).numpy()
        cam = _Camera(world.K, T_true)
        bottom = np.c_[b[:, :2], ground]
        pix = cam.pix(cam.to_cam(bottom))
        rays = np.c_[pix, np.ones(len(pix))] @ (cam.R.T @ np.linalg.inv(cam.K)).T
        t, hit = cast_rays_to_ground(cam.center, rays, lambda x, y: site_ground_height_m(site, x, y),
                                     site.ground.break_m)
        assert hit.all()
        np.testing.assert_allclose(cam.center + t[:, None] * rays, bottom, atol=1e-3)
    assert beyond >= 3  # some of them up the grade
    flat = _structures(flat_variant(site))
    for lifted, base in zip(_structures(site), flat):
        foot = lifted.corners[:4]
        under = site_ground_height_m(site, foot[:, 0], foot[:, 1])
        lift = lifted.center[2] - base.center[2]
        if lifted.windows:  # a building: its base at the lowest ground under its footprint (corners, centre)
            centre = float(site_ground_height_m(site, lifted.center[0], lifted.center[1]))
            assert lift == pytest.approx(min(under.min(), centre), abs=1e-12)
            assert (foot[:, 2] <= under + 1e-9).all()
        elif base.size_wlh[2] >= 1.0:  # a pole: on the ground at its foot
            assert lift == pytest.approx(float(site_ground_height_m(site, base.center[0], base.center[1])))


def test_sloped_frames_under_appearances_render():
    lit = Appearance(sun_elevation_deg=25.0, wet=True, dusk=True)
    sample = SyntheticWorld("highway-c-sloped", image_size=(160, 90), seed=1, appearance=lit).render(2.0)
    assert sample.image.shape == (90, 160, 3) and sample.image.std() > 3


# ----------------------------------------------------------------------------- sites and specs


def test_sloped_siblings_share_the_flat_world_and_expose_their_break():
    for name, site in SLOPED_SITES.items():
        flat = SITES[name.removesuffix("-sloped")]
        assert flat_variant(site) == flat and bundled_site(name) is site
        assert site.grade_break_m == site.ground.break_m and flat.grade_break_m is None
        assert _ground_texture(site) is _ground_texture(flat)
    tilted = sloped_variant(dataclasses.replace(SITES["highway-c"], yaw_deg=20.0), PROFILE)
    assert tilted.grade_break_m == pytest.approx(40.0 / np.cos(np.radians(20.0)))
    drawn = random_site(np.random.default_rng(9), "r9", sloped=True)
    assert dataclasses.replace(drawn, ground=None) == random_site(np.random.default_rng(9), "r9")


def test_sloped_site_specs_parse():
    assert parse_sites("bundled") == ("bundled", 0.0)
    assert parse_sites("bundled+sloped") == ("bundled", 1.0)
    assert parse_sites("mixed+sloped:0.25") == ("mixed", 0.25)
    for bad in ("+sloped", "bundled+sloped:2", "bundled+sloped0.5", "bundled+sloped:x"):
        with pytest.raises(ValueError):
            parse_sites(bad)
    assert site_for_frame(3, 7, "junction-d-sloped,highway-c").name == "highway-c"
    assert site_for_frame(2, 7, "junction-d-sloped,highway-c") is SLOPED_SITES["junction-d-sloped"]
    shares = [site_for_frame(10 * g, 7, "random+sloped:0.5").ground is not None for g in range(40)]
    assert 8 < sum(shares) < 32


def test_val_sloped_renders_the_flat_split_on_sloped_ground(tiny_checkpoint, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path))
    flat = render_synthetic_frames(DataConfig(sites="bundled"), 3, (96, 54), seed=5)
    sloped = render_synthetic_frames(DataConfig(sites="bundled+sloped"), 3, (96, 54), seed=5)
    assert np.array_equal(flat.T_true, sloped.T_true) and not np.array_equal(flat.images, sloped.images)
    out = tmp_path / "results.json"
    args = ["evaluate", "--checkpoint", str(tiny_checkpoint), "--data", "synthetic:val-sloped:1234", "--limit", "2",
            "--perturb", "none", "--precision", "fp32", "--out", str(out)]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["data"] == "synthetic:val-sloped:1234"
    assert list((tmp_path / ".cache" / "reco-monitor").glob("val-*+sloped-1234-2-*.npz"))
    bad = CliRunner().invoke(main, ["evaluate", "--checkpoint", str(tiny_checkpoint), "--data",
                                    "synthetic:val-sloped:abc", "--limit", "2"])
    assert bad.exit_code != 0 and "whole number" in bad.output


def test_scenarios_take_sloped_sites_and_a_ground_table():
    from reco_monitor.scenario import parse_scenario

    base = 'duration_s = 1\nfps = 2\nseed = 1\nimage_size = [160, 90]\n'
    named = parse_scenario(base + 'site = "junction-d-sloped"\n', "named.toml")
    assert named.cameras[0].make_site() is SLOPED_SITES["junction-d-sloped"]
    table = parse_scenario(base + '[site]\nname = "intersection-a"\n'
                           'ground = { breaks_m = [40.0], grades_pct = [5.0], curve_m = [30.0] }\n', "table.toml")
    site = table.cameras[0].make_site()
    assert site.ground == GroundProfile(breaks_m=(40.0,), grades_pct=(5.0,), curve_m=(30.0,))
    assert flat_variant(site) == SITES["intersection-a"]


def test_monitor_cli_renders_and_benches_sloped_sites(tmp_path):
    from reco_monitor.bench import bench_render
    from reco_monitor.cli import main as monitor

    result = CliRunner().invoke(monitor, ["render", "--site", "junction-d-sloped", "--frames", "1", "--size", "160x90",
                                          "-o", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert list(tmp_path.glob("junction-d-sloped_0_000.png"))
    rows = bench_render((96, 54), frames=1, sloped=True)
    assert [r["site"] for r in rows] == [n for flat in SITES for n in (flat, flat + "-sloped")]
    assert all(r["fps"] > 0 for r in rows)

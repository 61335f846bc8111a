"""Reference-image homography estimator on the synthetic world (conventions: yaw > 0 left, pitch > 0 down, tz > 0 up)."""

import math

import cv2
import numpy as np
import pytest
import torch

from reco import geometry
from reco.data.synthetic import SyntheticWorld
from reco_monitor.estimators import HomographyConfig, HomographyEstimator
from reco_monitor.estimators import homography as hmod

cv2.setNumThreads(1)
SIZE = (640, 360)
ROT_TOL_DEG = 0.05


def offset(roll=0.0, pitch=0.0, yaw=0.0, tx=0.0, ty=0.0, tz=0.0):
    """(display (deg/m), library (rad/m)) offsets."""
    display = np.array([roll, pitch, yaw, tx, ty, tz], np.float64)
    return display, np.r_[np.radians(display[:3]), display[3:]]


_WORLDS: dict = {}


def world_and_estimator(site):
    if site not in _WORLDS:
        world = SyntheticWorld(site, image_size=SIZE, seed=0)
        ref = world.render(0.0)
        est = HomographyEstimator()
        est.set_reference(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
        _WORLDS[site] = (world, est, ref)
    return _WORLDS[site]


def run(site, time_s, **axes):
    world, est, _ = world_and_estimator(site)
    want, rad = offset(**axes)
    sample = world.render(time_s, rad)
    return est.estimate(sample.image, sample.K, sample.T_nominal, sample.boxes_2d), want


@pytest.mark.parametrize("site", ["intersection-b", "junction-d"])
@pytest.mark.parametrize("time_s", [0.0, 3.0])  # 3 s: the traffic has moved; vehicles are masked by their boxes
@pytest.mark.parametrize("axes", [{"yaw": 1.0}, {"pitch": -0.7}])
def test_pure_rotation_is_recovered(site, time_s, axes):
    result, want = run(site, time_s, **axes)
    assert result.status == "ok", result
    assert result.inliers >= 50
    np.testing.assert_allclose(result.offset[:3], want[:3], atol=ROT_TOL_DEG)
    assert np.all(np.abs(result.offset[3:]) < 0.05)
    assert np.all(np.isfinite(result.sigma)) and np.all(result.sigma > 0)


def test_pure_rotation_at_the_building_heavy_intersection_a():
    for axes in ({"yaw": 1.0}, {"pitch": -0.7}):
        result, want = run("intersection-a", 3.0, **axes)
        assert result.status == "ok"
        np.testing.assert_allclose(result.offset[1:3], want[1:3], atol=ROT_TOL_DEG)
        assert abs(result.offset[0]) < 0.1  # roll (about the near-optical axis) is the weakest rotation here


@pytest.mark.parametrize("site", ["intersection-b", "junction-d"])
@pytest.mark.parametrize("tz", [-0.3, 0.3])
def test_height_change_is_seen_as_height_not_rotation(site, tz):
    result, want = run(site, 3.0, tz=tz)
    assert result.status == "ok"
    assert result.offset[5] == pytest.approx(tz, abs=0.06)
    assert np.sign(result.offset[5]) == np.sign(tz)
    assert np.all(np.abs(result.offset[1:3]) < ROT_TOL_DEG)
    assert abs(result.offset[0]) < 0.08  # roll, about the near-optical axis, is the weakest rotation


def test_signs_follow_the_conventions():
    left, _ = run("junction-d", 0.0, yaw=0.5)
    up, _ = run("junction-d", 0.0, tz=0.2)
    down, _ = run("junction-d", 0.0, pitch=0.5)
    assert left.offset[2] > 0.4  # camera turned left -> yaw > 0
    assert up.offset[5] > 0.1  # camera raised -> tz > 0
    assert down.offset[1] > 0.4  # camera tilted down -> pitch > 0


def _degenerate(image_fn):
    world, est, ref = world_and_estimator("junction-d")
    image = image_fn(world.render(0.0).image)
    return est.estimate(image, ref.K, ref.T_nominal, None)


@pytest.mark.parametrize("name, image_fn", [
    ("black", lambda im: np.zeros_like(im)),
    ("grey", lambda im: np.full_like(im, 128)),
    ("blur", lambda im: cv2.GaussianBlur(im, (0, 0), 12.0)),
    ("noise", lambda im: np.random.default_rng(0).integers(0, 256, im.shape, dtype=np.uint8)),
])
def test_degenerate_frames_are_flagged_never_zero(name, image_fn):
    result = _degenerate(image_fn)
    assert result.status != "ok", name
    assert result.status in hmod.STATUSES
    assert np.all(np.isnan(result.offset)) and np.all(np.isinf(result.sigma))


def test_no_reference_and_bad_references():
    world, _, ref = world_and_estimator("junction-d")
    est = HomographyEstimator()
    result = est.estimate(ref.image, ref.K, ref.T_nominal)
    assert result.status == "no_reference" and np.all(np.isnan(result.offset))
    with pytest.raises(ValueError):
        est.set_reference(np.zeros_like(ref.image), ref.K, ref.T_nominal)
    with pytest.raises(ValueError):
        est.set_reference(ref.image[..., 0], ref.K, ref.T_nominal)


def test_the_reference_against_itself_is_zero():
    _, est, ref = world_and_estimator("intersection-b")
    result = est.estimate(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
    assert result.status == "ok"
    assert np.all(np.abs(result.offset[:3]) < 0.01) and np.all(np.abs(result.offset[3:]) < 0.01)


def test_sky_and_boxes_are_masked():
    world, est, ref = world_and_estimator("intersection-a")
    mask = est.static_mask(SIZE, 1.0, ref.K, ref.T_nominal, ref.boxes_2d)
    x1, y1, x2, y2 = ref.boxes_2d[np.argmax((ref.boxes_2d[:, 2] - ref.boxes_2d[:, 0]))]
    assert mask[int((y1 + y2) / 2), int((x1 + x2) / 2)] == 0
    # Without boxes: a direction 2 deg above the horizon straight ahead is sky, 3 deg below is kept.
    mask = est.static_mask(SIZE, 1.0, ref.K, ref.T_nominal, None)
    T = torch.from_numpy(ref.T_nominal)
    for elevation, expected in ((2.0, 0), (-3.0, 255)):  # inside the image (half FOV ~15 deg, depression 12)
        p, _ = geometry.project(torch.tensor([[1000.0, 0.0, 6.5 + 1000 * math.tan(math.radians(elevation))]],
                                             dtype=torch.float64), torch.from_numpy(ref.K), T)
        u, v = p[0].numpy()
        assert 0 <= u < SIZE[0] and 0 <= v < SIZE[1]
        assert mask[int(round(v)), int(round(u))] == expected
    rays, _ = est.ground_rays(est.reference_points, ref.K, ref.T_nominal)
    assert np.degrees(np.arcsin(rays[:, 2])).max() < est.config.sky_margin_deg + 0.5


def test_numpy_model_matches_reco_geometry():
    rng = np.random.default_rng(1)
    d = np.r_[np.radians(rng.normal(0, 1, 3)), rng.normal(0, 0.3, 3)]
    _, est, ref = world_and_estimator("junction-d")
    pix = np.array([[100.0, 300.0], [320.0, 200.0], [600.0, 250.0]])
    rays, inv_depth = est.ground_rays(pix, ref.K, ref.T_nominal)
    ground, _ = geometry.backproject_to_ground(torch.from_numpy(pix), torch.from_numpy(ref.K), torch.from_numpy(ref.T_nominal))
    T_new = geometry.apply_offset(torch.from_numpy(ref.T_nominal), torch.from_numpy(d))
    want, _ = geometry.project(ground, torch.from_numpy(ref.K), T_new)
    got = est.predict_pixels(d, rays, inv_depth, ref.K, ref.T_nominal)
    np.testing.assert_allclose(got, want.numpy(), atol=1e-6)


def test_the_projection_jacobian_is_the_derivative_of_the_pixels_for_many_offsets_and_depths():
    """The Gauss-Newton fits and the pair search use the analytic Jacobian: it must match central differences
    of the pixels, per offset of a batch, for features on the ground, off it and at infinity (inverse depth 0)."""
    _, est, ref = world_and_estimator("junction-d")
    rays, inv_depth = est.ground_rays(est.reference_points[:60], ref.K, ref.T_nominal)
    inv_depth = inv_depth.copy()
    inv_depth[::3] = 0.0  # at infinity
    inv_depth[1::3] *= 2.0  # nearer than the ground
    offsets = np.random.default_rng(5).normal(0, [0.01, 0.01, 0.01, 0.3, 0.3, 0.3], (4, 6))
    pix, jac = hmod._project_with_jacobian(offsets, rays, inv_depth, ref.K, ref.T_nominal)
    assert pix.shape == (4, 60, 2) and jac.shape == (4, 60, 2, 6)
    np.testing.assert_allclose(pix, hmod._project(hmod._camera_rotations(offsets, ref.T_nominal), offsets[:, 3:],
                                                  rays, inv_depth, ref.K), rtol=1e-12)
    step = np.array([1e-6] * 3 + [1e-5] * 3)
    for k in range(6):
        plus, minus = offsets.copy(), offsets.copy()
        plus[:, k] += step[k]
        minus[:, k] -= step[k]
        numeric = (np.stack([est.predict_pixels(d, rays, inv_depth, ref.K, ref.T_nominal) for d in plus])
                   - np.stack([est.predict_pixels(d, rays, inv_depth, ref.K, ref.T_nominal) for d in minus])) / (2 * step[k])
        np.testing.assert_allclose(jac[..., k], numeric, rtol=1e-5, atol=1e-4 * np.abs(jac[..., k]).max())
    one_pix, one_jac = est.predict_pixels_with_jacobian(offsets[2], rays, inv_depth, ref.K, ref.T_nominal)
    np.testing.assert_allclose(one_jac, jac[2], rtol=1e-12)
    np.testing.assert_allclose(one_pix, pix[2], rtol=1e-12)


def test_a_feature_behind_the_moved_camera_has_no_pixel_and_no_jacobian():
    _, est, ref = world_and_estimator("junction-d")
    rays, inv_depth = est.ground_rays(est.reference_points[:5], ref.K, ref.T_nominal)
    d = np.zeros((1, 6))
    d[0, 3] = 2.0 / inv_depth[0]  # the camera moved forward past the first feature
    pix, jac = hmod._project_with_jacobian(d, rays, inv_depth, ref.K, ref.T_nominal)
    assert np.isnan(pix[0, 0]).all() and np.isnan(jac[0, 0]).all()
    still = hmod._project_with_jacobian(np.zeros((1, 6)), rays, inv_depth, ref.K, ref.T_nominal)
    assert np.isfinite(still[0]).all() and np.isfinite(still[1]).all()  # the same features before the move


def test_update_reference_accumulates_healthy_frames_only():
    world = SyntheticWorld("junction-d", image_size=SIZE, seed=0)
    ref = world.render(0.0)
    est = HomographyEstimator(HomographyConfig())
    est.set_reference(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
    n0 = est.reference_corners
    for t in (1.0, 2.0):
        s = world.render(t)
        assert est.update_reference(s.image, s.K, s.T_nominal, s.boxes_2d).ok
    assert est.update_reference(np.zeros_like(ref.image), ref.K, ref.T_nominal).status != "ok"
    assert 0 < est.reference_corners <= n0
    result, want = run_with(est, world, 3.0, yaw=1.0)
    assert result.ok and abs(result.offset[2] - 1.0) < ROT_TOL_DEG


def run_with(est, world, time_s, **axes):
    want, rad = offset(**axes)
    s = world.render(time_s, rad)
    return est.estimate(s.image, s.K, s.T_nominal, s.boxes_2d), want


def test_orb_fallback_works():
    world = SyntheticWorld("junction-d", image_size=SIZE, seed=0)
    ref = world.render(0.0)
    est = HomographyEstimator(HomographyConfig(feature="orb"))
    est.set_reference(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
    result, want = run_with(est, world, 0.0, yaw=1.0)
    assert result.ok
    np.testing.assert_allclose(result.offset[:3], want[:3], atol=ROT_TOL_DEG)


def test_a_sequence_is_tracked_from_the_previous_frame_without_descriptors_and_gives_the_same_offsets():
    world = SyntheticWorld("intersection-b", image_size=SIZE, seed=0)
    ref = world.render(0.0)
    frames = [world.render(0.1 * i, offset(yaw=0.01 * i, tz=-0.005 * i)[1]) for i in range(1, 13)]
    frames.append(world.render(1.3, offset(yaw=1.5)[1]))  # a sudden 1.4 deg jump: the descriptors re-seed

    def estimates(track: bool):
        est = HomographyEstimator(HomographyConfig(track_from_previous=track))
        est.set_reference(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
        before = est.described_frames
        out = [est.estimate(s.image, s.K, s.T_nominal, s.boxes_2d) for s in frames]
        return out, est.described_frames - before

    tracked, described_tracked = estimates(True)
    every_frame, described_every = estimates(False)
    assert described_every == len(frames)
    assert described_tracked <= 5  # the first frame, the jump, and a few re-seeds as the camera moves away
    for a, b in zip(tracked, every_frame):  # as close as the estimator's own 1-sigma floor (0.02 deg / 0.05 m)
        assert a.ok and b.ok
        np.testing.assert_allclose(a.offset[:3], b.offset[:3], atol=0.02)
        np.testing.assert_allclose(a.offset[3:], b.offset[3:], atol=0.02)
    for i, a in enumerate(tracked[:-1], start=1):
        want = offset(yaw=0.01 * i, tz=-0.005 * i)[0]
        np.testing.assert_allclose(a.offset, want, atol=ROT_TOL_DEG)
    assert abs(tracked[-1].offset[2] - 1.5) < ROT_TOL_DEG


def _scene_for_batched_search():
    """Reference features of a rendered junction, their pixels seen after a height + pitch change (with noise),
    and the estimator: the inputs of the support and pair searches."""
    _, est, ref = world_and_estimator("junction-d")
    rays, inv_depth = est.ground_rays(est.reference_points, ref.K, ref.T_nominal)
    true_d = np.r_[np.radians([0.0, 0.15, 0.0]), 0.0, 0.0, -0.3]
    rng = np.random.default_rng(3)
    p_cur = est.predict_pixels(true_d, rays, inv_depth, ref.K, ref.T_nominal) + rng.normal(0, 0.3, (len(rays), 2))
    return est, ref, rays, inv_depth, p_cur


def test_supports_and_free_depths_of_many_offsets_equal_one_at_a_time():
    est, ref, rays, w0, p_cur = _scene_for_batched_search()
    offsets = np.random.default_rng(4).normal(0, 0.01, (7, 6))
    together = est._supports(offsets, rays, w0, p_cur, ref.K, ref.T_nominal, 1.0)
    alone = [est._support(d, rays, w0, p_cur, ref.K, ref.T_nominal, 1.0) for d in offsets]
    np.testing.assert_allclose(together, alone, rtol=1e-12)
    depths = est._free_depths(offsets, rays, w0, p_cur, ref.K, ref.T_nominal, 0.3)
    for d, row in zip(offsets, depths):
        np.testing.assert_allclose(row, est._free_depth(d, rays, w0, p_cur, ref.K, ref.T_nominal, 0.3), rtol=1e-12)


@pytest.mark.parametrize("joint", [True, False])
def test_structure_taken_at_infinity_but_80_m_away_does_not_turn_a_height_change_into_pitch(joint):
    """Features the reference puts at infinity (above the horizon) really on building faces 80 m away move
    under a height change; holding them at infinity, the fit reads part of the change as pitch. Solving
    their depth with the offset (``far_depth_joint``) leaves the pitch at zero and the height whole."""
    _, est0, ref = world_and_estimator("highway-c")  # its horizon is in view
    est = HomographyEstimator(HomographyConfig(far_depth_joint=joint))
    K, T = ref.K, ref.T_nominal
    u, v = np.meshgrid(np.linspace(10, SIZE[0] - 10, 24), np.linspace(10, SIZE[1] - 10, 14))
    rays, inv_depth = est0.ground_rays(np.column_stack([u.ravel(), v.ravel()]), K, T)  # the image, every 26 px
    far = inv_depth == 0
    assert far.sum() >= 30 and (~far).sum() >= 30
    true_depth = np.where(far, 1.0 / 80.0, inv_depth)
    true_d = np.r_[0.0, 0.0, 0.0, 0.0, 0.0, -0.2]
    p_cur = est.predict_pixels(true_d, rays, true_depth, K, T)
    ok = np.isfinite(p_cur).all(axis=1)
    d, cov, converged = est._gauss_newton(np.zeros(6), rays[ok], inv_depth[ok], p_cur[ok], K, T, huber=0.75)
    assert converged
    pitch_deg, tz_m = math.degrees(d[1]), d[5]
    if joint:
        assert abs(pitch_deg) < 0.01 and abs(tz_m + 0.2) < 0.005
    else:  # the bias this protects against, on the same features
        assert abs(pitch_deg) > 0.03


@pytest.mark.parametrize("joint_beyond_m", [60.0, 0.0])
def test_walls_the_ground_puts_far_behind_them_do_not_turn_a_sideways_step_into_yaw(joint_beyond_m):
    """Corners below the horizon on building walls 80 m away get the depth where their rays meet the ground,
    100-250 m behind the walls. Under a 0.9 m sideways step they move more than that depth says, and a fit
    that holds them there reads part of the step as yaw. Solving their depth with the offset, at most the
    ground's (``far_ground_joint_m``), reads the step whole; the near ground decides it."""
    _, est0, ref = world_and_estimator("boulevard-e")  # 10 deg down: much of its view is far
    est = HomographyEstimator(HomographyConfig(far_ground_joint_m=joint_beyond_m))
    K, T = ref.K, ref.T_nominal
    u, v = np.meshgrid(np.linspace(10, SIZE[0] - 10, 24), np.linspace(10, SIZE[1] - 10, 14))
    rays, inv_depth = est0.ground_rays(np.column_stack([u.ravel(), v.ravel()]), K, T)
    ground_m = np.where(inv_depth > 0, 1.0 / np.maximum(inv_depth, 1e-12), np.inf)
    walls = (ground_m > 100.0) & (ground_m < 250.0)
    near = ground_m < 60.0
    assert walls.sum() >= 20 and near.sum() >= 20
    keep = walls | near
    true_depth = np.where(walls, 1.0 / 80.0, inv_depth)
    true_d = offset(ty=-0.9)[1]
    p_cur = est.predict_pixels(true_d, rays, true_depth, K, T)
    ok = keep & np.isfinite(p_cur).all(axis=1)
    d, cov, converged = est._gauss_newton(np.zeros(6), rays[ok], inv_depth[ok], p_cur[ok], K, T, huber=0.75)
    assert converged
    yaw_deg, ty_m = math.degrees(d[2]), d[4]
    if joint_beyond_m:
        assert abs(yaw_deg) < 0.02 and abs(ty_m + 0.9) < 0.02, (yaw_deg, ty_m)
    else:  # the bias this protects against, on the same features
        assert abs(yaw_deg) > 0.05, (yaw_deg, ty_m)


def test_pair_search_evaluated_in_sweeps_is_the_one_move_at_a_time_search():
    est, ref, rays, w0, p_cur = _scene_for_batched_search()
    K, T = ref.K, ref.T_nominal
    start = np.zeros(6)  # a rotation-only reading of the height change: the search must move it
    score = est._support(start, rays, w0, p_cur, K, T, 1.0)

    def one_at_a_time():
        best, best_s = start.copy(), score
        for scale_m in (0.4, 0.2, 0.1, 0.05, 0.025):
            improved = True
            while improved:
                improved = False
                for ri, ti in est._CONFUSED_PAIRS:
                    for dt in (scale_m, -scale_m):
                        for keep in (None, "far", "near"):
                            x = best.copy()
                            x[ti] += dt
                            if keep:
                                x[ri] += est._compensating_rotations(best, x[None], np.array([ri]), rays, w0, K, T,
                                                                     keep)[0]
                            sc = est._support(x, rays, w0, p_cur, K, T, 1.0)
                            if sc > best_s + 1e-6:
                                best, best_s, improved = x, sc, True
        return best if best_s > score else None

    want = one_at_a_time()
    got = est._pair_search(start, rays, w0, p_cur, K, T, 1.0, score)
    assert want is not None and got is not None
    np.testing.assert_allclose(got, want, atol=1e-12)
    # it climbed; from a start that explains no feature that is the nearest supported explanation, not
    # necessarily the truth (measured: 107 against the truth's 261, at pitch +1.7 deg and height +0.125 m)
    assert est._support(got, rays, w0, p_cur, K, T, 1.0) > score + 50


def _tracked_sequence(config: HomographyConfig, site: str, offsets: list[np.ndarray], time_step_s: float = 0.1):
    """Estimates of ``offsets`` (library units) rendered one frame after another (traffic moving), against a
    reference at t = 0, and the estimator."""
    world = SyntheticWorld(site, image_size=SIZE, seed=0)
    ref = world.render(0.0)
    est = HomographyEstimator(config)
    est.set_reference(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
    results = []
    for i, d in enumerate(offsets, start=1):
        s = world.render(time_step_s * i, d)
        results.append(est.estimate(s.image, s.K, s.T_nominal, s.boxes_2d))
    return results, est


def test_calm_tracked_frames_keep_the_held_explanation_without_the_full_search():
    still = [offset(pitch=0.3)[1]] * 10  # the camera moved once, then stays
    held, est = _tracked_sequence(HomographyConfig(), "intersection-b", still)
    assert all(r.ok for r in held)
    assert est.searched_frames <= 3  # the first frame and a re-seed or two; the rest kept the held explanation
    every, est_every = _tracked_sequence(HomographyConfig(hold_on_tracks=False), "intersection-b", still)
    assert est_every.searched_frames == len(still)
    for r in held:
        np.testing.assert_allclose(r.offset, offset(pitch=0.3)[0], atol=0.05)
    # held frames do not hop between explanations: the estimates stay as steady as the full search's or steadier
    spread_held = np.ptp(np.stack([r.offset for r in held]), axis=0)
    spread_every = np.ptp(np.stack([r.offset for r in every]), axis=0)
    assert np.all(spread_held <= spread_every + 0.01)


def test_a_step_on_a_tracked_sequence_ends_the_hold_and_is_measured_as_height():
    frames = [offset()[1]] * 5 + [offset(tz=-0.3)[1]] * 5
    results, est = _tracked_sequence(HomographyConfig(), "intersection-b", frames)
    assert all(r.ok for r in results)
    assert est.searched_frames >= 2  # the step ended the hold
    for r in results[6:]:
        assert abs(r.offset[5] + 0.3) < 0.05, r.offset
        assert abs(r.offset[1]) < 0.05, r.offset  # not read as pitch



def test_tracks_seeded_by_the_explanation_follow_a_move_a_stale_homography_loses():
    """After a yaw and a sideways move, LK at full resolution from where the explanation puts each corner finds
    them; from the last homography (here the identity) it does not. Seeded from both, it keeps most of them."""
    world, est, ref = world_and_estimator("intersection-b")
    moved = offset(yaw=1.0, ty=0.6)[1]
    s = world.render(0.0, moved)
    frame = est._prepare(s.image, s.K, s.T_nominal, s.boxes_2d)
    reference = est._reference
    truth = est._model_pixels(reference, moved)

    def found(**kw):
        idx, pixels = est._track(reference, frame, np.eye(3), levels=0, **kw)
        return int((np.linalg.norm(pixels - truth[idx], axis=1) < 1.0).sum())

    stale, seeded, both = found(), found(seeds=truth), found(seeds=truth, both=True)
    assert seeded >= 5 * stale
    assert both >= 0.8 * seeded


def _held_explanation_slid_to_yaw(reacquire_ground: bool, **config) -> tuple[list[np.ndarray], HomographyEstimator]:
    """Frames of a 0.9 m sideways step at intersection-a (480x272) after a held explanation that slid to a
    rotation (yaw -0.45 deg with ty -0.3 m: what the matrix's ty step was read as before, the near ground
    lost and the building faces explained by a yaw): the estimates (display units) and the estimator, configured
    by ``config`` (HomographyConfig fields) beside ``reacquire_ground``."""
    world = SyntheticWorld("intersection-a", image_size=(480, 272), seed=0)
    ref = world.render(0.0)
    est = HomographyEstimator(HomographyConfig(reacquire_ground=reacquire_ground, **config))
    est.set_reference(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
    for i in range(1, 4):  # calm tracked frames: the near ground agrees with the held explanation
        s = world.render(0.1 * i)
        assert est.estimate(s.image, s.K, s.T_nominal, s.boxes_2d).ok
    est._last_d = np.r_[0.0, 0.0, math.radians(-0.45), 0.0, -0.3, 0.0]
    results = []
    for i in range(4, 7):
        s = world.render(0.1 * i, offset(ty=-0.9)[1])
        results.append(est.estimate(s.image, s.K, s.T_nominal, s.boxes_2d).offset)
    return results, est


def test_near_ground_that_stops_agreeing_is_reacquired_and_a_sideways_step_is_not_held_as_yaw():
    """LK cannot follow the near ground 20-45 px from where the wrong explanation seeds it, so the far structure
    (which the yaw explains) keeps it; the re-acquisition finds where a sideways candidate puts the ground."""
    reacquired, est = _held_explanation_slid_to_yaw(True)
    assert est.reacquired_frames >= 1
    for ty_yaw in reacquired:
        assert abs(ty_yaw[4] + 0.9) < 0.12 and abs(ty_yaw[2]) < 0.16, ty_yaw
    # without it, with the far structure held at infinity (whose parallax a yaw explains) and no ground check,
    # the first frame keeps much of the rotation: outside the bounds above (measured: yaw -0.21 deg, ty -0.75 m)
    held, est_off = _held_explanation_slid_to_yaw(False, far_depth_joint=False, ground_check=False)
    assert est_off.reacquired_frames == 0
    assert abs(held[0][4] + 0.9) > 0.12 and abs(held[0][2]) > 0.16, held[0]


def test_the_near_ground_s_alignment_judges_a_sideways_step_that_the_features_read_as_yaw():
    """The same held yaw, without the re-acquisition and with the far structure at infinity: the matched
    features support the yaw, but the hypotheses disagree and the reference's near ground, laid onto the frame
    by each, aligns only under the sideways step."""
    judged, est = _held_explanation_slid_to_yaw(False, far_depth_joint=False)
    assert est.reacquired_frames == 0
    for ty_yaw in judged:
        assert abs(ty_yaw[4] + 0.9) < 0.12 and abs(ty_yaw[2]) < 0.16, ty_yaw


def _shaken_feature_poor_view(config: HomographyConfig, frames: int = 30) -> list[tuple[float, object]]:
    """(true roll, estimate) over a 1 deg, 2.5 Hz roll shake at 10 fps on boulevard-e's layout without buildings
    and under heavy traffic (the matrix's random-1): road and lane edges only, about 70 corners tracked per
    calm frame."""
    from reco.data.synthetic import site_with_overrides

    site = site_with_overrides("boulevard-e", {"buildings": False, "traffic_per_lane": 20.0, "height_m": 8.93,
                                               "depression_deg": 19.7})
    world = SyntheticWorld(site, image_size=(480, 272), seed=3)
    ref = world.render(0.0)
    est = HomographyEstimator(config)
    est.set_reference(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
    out = []
    for i in range(1, frames + 1):
        t = 0.1 * i
        roll = 0.0 if i <= 4 else 1.0 * math.sin(2 * math.pi * 2.5 * (t - 0.45))  # calm, then the shake
        sample = world.render(t, offset(roll=roll)[1])
        out.append((roll, est.estimate(sample.image, sample.K, sample.T_nominal, sample.boxes_2d)))
    return out


def _followed(frames) -> tuple[int, int]:
    """(shaken frames measured within 0.1 deg of the true roll, shaken frames)."""
    shaken = [(roll, r) for roll, r in frames if abs(roll) > 0.3]
    return sum(r.ok and abs(r.offset[0] - roll) < 0.1 for roll, r in shaken), len(shaken)


@pytest.fixture(scope="module")
def shake_followed_by_default() -> tuple[int, int]:
    """:func:`_followed` of the shaken feature-poor view under the default estimator (both tests below)."""
    return _followed(_shaken_feature_poor_view(HomographyConfig()))


def test_a_shake_on_a_view_with_little_texture_is_followed_frame_by_frame(shake_followed_by_default):
    followed, shaken = shake_followed_by_default
    assert followed >= 0.9 * shaken, (followed, shaken)


def test_the_fallback_re_tracks_from_its_coarse_homography_at_full_resolution(shake_followed_by_default):
    # tracked over the coarse levels only, and held to twice the inliers the descriptors need, the fallback
    # keeps too few tracks on this view and most of the shake goes unmeasured
    coarse_only = HomographyConfig(fallback_seed_inliers=40, fallback_refine_levels=2)
    followed_coarse, shaken = _followed(_shaken_feature_poor_view(coarse_only))
    followed, _ = shake_followed_by_default
    assert followed_coarse < 0.7 * shaken <= followed, (followed_coarse, followed, shaken)


def test_a_switch_of_explanation_needs_the_near_ground_on_both_sides():
    """Alignments (whole ground, nearer half's left, right) as the matrix's junction-d ty step showed them
    while a truck that no box masked covered the bottom of the image: the wild explanation aligned better
    overall by chance, and neither aligned the near halves, so the ground supports no switch. A side that
    neither sees (NaN) does not decide; the whole ground must be seen."""
    def supports(new, held):
        return HomographyEstimator._ground_prefers(new, held, every_side=False)

    covered_wild, covered_held = np.array([0.29, -0.01, 0.01]), np.array([0.18, 0.01, -0.03])
    assert not supports(covered_wild, covered_held)
    assert supports(np.array([0.79, 1.0, 0.99]), np.array([0.68, 0.34, 0.96]))  # the step, once the road shows
    assert supports(np.array([0.84, np.nan, 0.99]), np.array([0.38, np.nan, 0.19]))
    assert not supports(np.array([0.84, np.nan, np.nan]), np.array([0.38, np.nan, np.nan]))
    assert not supports(np.array([np.nan, 0.9, 0.9]), np.array([np.nan, 0.1, 0.1]))
    # higher everywhere, but not seen: correlations near zero are noise (random-1, heavy traffic after a step)
    assert not HomographyEstimator._ground_prefers(np.array([0.42, 0.05, 0.01]), np.array([0.36, -0.07, -0.16]),
                                                   every_side=False,
                                                   least=HomographyConfig().ground_check_min_alignment)


def test_a_side_of_road_that_neither_explanation_aligns_cannot_refuse_a_switch():
    """Boulevard-e after a 0.15 m height step (seed 3571): the new explanation aligns the whole ground and the
    left half well, the right half shows no usable texture under either. Judged as seen, that side refused
    every frame to the end of the log (130 frames without an estimate); it is no evidence either way."""
    least = HomographyConfig().ground_check_min_alignment
    new, held = np.array([0.69, 0.59, 0.11]), np.array([0.39, 0.41, 0.03])
    assert HomographyEstimator._ground_prefers(new, held, every_side=False, least=least)
    # ... but it cannot support one either: the other side must be seen and prefer the new explanation
    assert not HomographyEstimator._ground_prefers(np.array([0.69, 0.45, 0.11]), np.array([0.39, 0.41, 0.03]),
                                                   every_side=False, least=least)
    assert not HomographyEstimator._ground_prefers(np.array([0.69, 0.39, 0.11]), np.array([0.39, 0.59, 0.03]),
                                                   every_side=False, least=least)


def test_a_side_whose_lane_lines_run_along_the_move_is_blind_to_it():
    """Junction-d's road markings run along ego x: the reference's near ground moved by the pixels between a
    0.5 m forward move and none still correlates with itself on both sides (it slides along the lines), while
    a 0.3 m sideways move or a 0.15 m height change decorrelates it."""
    world, est, _ = world_and_estimator("junction-d")
    ref = est._reference
    assert est._sides_blind(ref, offset(tx=0.5)[1], np.zeros(6)).all()
    assert not est._sides_blind(ref, offset(ty=0.3)[1], np.zeros(6)).any()
    assert not est._sides_blind(ref, offset(tz=0.15)[1], np.zeros(6)).any()


def test_where_every_side_is_blind_to_a_switch_the_whole_ground_decides():
    """Junction-d's 3x forward shake (seed 3571), a frame 0.57 m forward of the held explanation: the left half
    aligns both at 0.98 (its lane lines slide along the move), the right half neither; the whole ground prefers
    the new one, 0.76 against 0.53. Without knowing the left is blind the switch was refused on 5 frames of the
    shake's 8 and the shake went unreported."""
    least = HomographyConfig().ground_check_min_alignment
    new, held = np.array([0.764, 0.981, -0.032]), np.array([0.532, 0.982, 0.003])
    assert not HomographyEstimator._ground_prefers(new, held, every_side=False, least=least)
    both = np.array([True, True])
    assert HomographyEstimator._ground_prefers(new, held, every_side=False, least=least, blind=both)
    # the whole ground still has to prefer it, and a side that can tell and disagrees still refuses
    assert not HomographyEstimator._ground_prefers(held, new, every_side=False, least=least, blind=both)
    assert not HomographyEstimator._ground_prefers(np.array([0.764, 0.60, 0.70]), np.array([0.532, 0.62, 0.10]),
                                                   every_side=False, least=least, blind=np.array([False, True]))


def test_a_near_ground_covered_by_an_unmasked_vehicle_aligns_under_no_explanation():
    """A flat-coloured object across the lower 55 % of a frame after a 0.9 m sideways step, without a box: the
    near ground's halves align neither the truth nor a wild explanation (what 25 features on the far structure
    and the object's edge gave in the matrix), so the wild one cannot take over; uncovered, the same frame
    supports the switch from that wild explanation to the truth."""
    world, est, _ = world_and_estimator("junction-d")
    truth = offset(ty=-0.9)[1]
    wild = offset(roll=-0.19, pitch=-0.36, yaw=-2.96, tx=0.65, ty=0.24, tz=-0.34)[1]
    sample = world.render(3.0, truth)
    covered = sample.image.copy()
    rows = slice(int(0.45 * covered.shape[0]), None)
    noise = np.random.default_rng(0).normal(0.0, 3.0, covered[rows].shape)
    covered[rows] = np.clip(np.array([196.0, 160.0, 40.0]) + noise, 0, 255).astype(np.uint8)

    def alignments(image, offsets):
        frame = est._prepare(image, sample.K, sample.T_nominal, sample.boxes_2d)
        return est._ground_alignments(est._reference, frame, est._band_pass(frame.gray), np.stack(offsets))

    wild_covered, truth_covered = alignments(covered, [wild, truth])
    assert np.all(np.abs(wild_covered[1:]) < 0.15) and np.all(np.abs(truth_covered[1:]) < 0.15)
    assert not est._ground_prefers(wild_covered, truth_covered, every_side=False)
    truth_seen, wild_seen = alignments(sample.image, [truth, wild])
    assert np.all(truth_seen > 0.9) and est._ground_prefers(truth_seen, wild_seen, every_side=False)


def test_the_band_pass_of_a_flat_image_is_zero_up_to_its_last_row_and_column():
    """The coarse blur is taken at half resolution: the last row and column of an even-sized image fall half a
    pixel past it, and must read its edge, not 0 (the near ground is at the bottom of the image)."""
    est = HomographyEstimator()
    band = est._band_pass(np.full((272, 480), 117, np.uint8))
    v, u = np.mgrid[0:272, 0:480].astype(np.float64)
    assert np.abs(est._band_at(band, u.ravel(), v.ravel())).max() < 1e-3


def test_the_near_ground_aligns_best_at_the_true_offset():
    """The reference's near ground laid onto a frame pitched by -0.7 deg: the alignment peaks there, within
    0.02 deg, and falls off to both sides."""
    world, est, _ = world_and_estimator("junction-d")
    want, rad = offset(pitch=-0.7)
    sample = world.render(0.0, rad)
    frame = est._prepare(sample.image, sample.K, sample.T_nominal, sample.boxes_2d)
    band = est._band_pass(frame.gray)
    pitches = np.arange(-0.9, -0.495, 0.01)
    tried = np.repeat(rad[None], len(pitches), axis=0)
    tried[:, 1] = np.radians(pitches)
    scores = est._ground_alignments(est._reference, frame, band, tried)[:, 0]
    assert abs(pitches[int(np.argmax(scores))] - -0.7) <= 0.02
    assert scores.max() > 0.95 and scores[0] < scores.max() - 0.05 and scores[-1] < scores.max() - 0.05


def _calm_height_errors(config: HomographyConfig, site: str, frames: int = 60) -> np.ndarray:
    """Per-frame height errors (m) of a calm camera shaken by the accuracy matrix's per-frame vibration
    (480x272, traffic moving), frame after frame against the first."""
    from reco.geometry_np import offset_from_display
    from reco_monitor.accuracy import MatrixConfig

    sigma = MatrixConfig().noise_sigma_by_axis()
    rng = np.random.default_rng(3)
    world = SyntheticWorld(site, image_size=(480, 272), seed=11)
    ref = world.render(0.0)
    est = HomographyEstimator(config)
    est.set_reference(ref.image, ref.K, ref.T_nominal, ref.boxes_2d)
    errors = []
    for i in range(1, frames):
        d = offset_from_display(rng.normal(0.0, 1.0, 6) * sigma)
        s = world.render(i / 10.0, d)
        r = est.estimate(s.image, s.K, s.T_nominal, s.boxes_2d)
        if r.ok:
            errors.append(r.offset[5] - d[5])
    return np.array(errors)


@pytest.mark.slow
def test_the_near_ground_holds_a_calm_camera_s_height_where_the_features_leave_it_loose():
    """boulevard-e's features leave the pitch / height ridge loosely held (far structure of unknown depth): the
    per-frame fits of a calm, vibrating camera slide along it. Moved to where the near ground aligns best, the
    height's per-frame error scatters less (measured: 0.0165 against 0.0209 m; 0.017 against 0.031 m on the
    renderer before anti-aliased polygons, whose edges jumped a pixel at a time)."""
    along = _calm_height_errors(HomographyConfig(), "boulevard-e")
    loose = _calm_height_errors(HomographyConfig(ground_ridge=False), "boulevard-e")
    assert len(along) >= 50 and len(loose) >= 50
    assert np.std(along) < 0.85 * np.std(loose), (np.std(along), np.std(loose))
    assert np.std(along) < 0.025 and abs(np.median(along)) < 0.02


@pytest.mark.parametrize("bad", [{"ground_ridge_steps_m": ()}, {"ground_ridge_steps_m": (0.04, 0.0)},
                                 {"ground_ridge_range_m": 0.0}, {"ground_ridge_max_samples": 0}])
def test_a_ridge_setting_that_cannot_search_is_refused(bad):
    with pytest.raises(ValueError, match="ground_ridge"):
        HomographyConfig(**bad)


@pytest.mark.parametrize("bad", [{"lk_iterations": 0}, {"lk_epsilon_px": 0.0}, {"lk_epsilon_px": -0.01}])
def test_an_lk_stopping_rule_that_never_tracks_is_refused(bad):
    with pytest.raises(ValueError, match="lk_"):
        HomographyConfig(**bad)


def test_the_backward_lk_pass_on_the_surviving_tracks_keeps_every_track_a_full_pass_keeps():
    """The forward-backward check runs only for tracks found on static structure; LK tracks each point on its
    own, so the valid tracks and their positions are those of a backward pass over every corner."""
    world, est, _ = world_and_estimator("intersection-a")
    ref = est._reference
    sample = world.render(2.0, offset(yaw=0.3, tz=0.1)[1])  # traffic has moved: some tracks land on vehicles
    frame = est._prepare(sample.image, sample.K, sample.T_nominal, sample.boxes_2d)
    s = frame.scale
    p0 = ((ref.corners + 0.5) * s - 0.5).astype(np.float32)
    ok, p1, fb = est._lk(ref.frame.gray, frame, p0, p0.copy(), 2)
    win, crit = (est.config.lk_window_px,) * 2, est._lk_criteria()
    q1, st, _ = cv2.calcOpticalFlowPyrLK(ref.frame.gray, frame.gray, p0, p0.copy(), winSize=win, maxLevel=2,
                                         criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    qb, st_b, _ = cv2.calcOpticalFlowPyrLK(frame.gray, ref.frame.gray, q1, p0.copy(), winSize=win, maxLevel=2,
                                           criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    full_fb = np.linalg.norm(qb - p0, axis=1)
    full_ok = ((st.ravel() == 1) & (st_b.ravel() == 1) & (full_fb < est.config.lk_fb_max_px)
               & hmod._on_static_structure(frame, q1))
    assert 0 < ok.sum() < len(ok) and (~hmod._on_static_structure(frame, q1)).any()
    np.testing.assert_array_equal(ok, full_ok)
    np.testing.assert_array_equal(p1, q1)
    np.testing.assert_array_equal(fb[ok], full_fb[ok])


@pytest.mark.parametrize("value", [0.0, -0.5, 1.5])
def test_a_blind_correlation_outside_0_1_is_refused(value):
    with pytest.raises(ValueError, match="ground_check_blind_correlation"):
        HomographyConfig(ground_check_blind_correlation=value)


def test_the_aperture_whitening_keeps_a_corner_s_strong_direction_and_damps_an_edge_s_along_it():
    """A corner pins both directions of its track (whitening about the identity); a point on a vertical edge
    pins only the horizontal one: its vertical residual keeps sqrt(aperture_min_ratio) of its weight."""
    gray = np.zeros((120, 160), np.uint8)
    gray[:, 80:] = 200  # a vertical edge at x = 80
    gray[20:50, 20:50] = 200  # a square: a corner at (20, 20)
    est = HomographyEstimator(HomographyConfig(aperture_weights=True, aperture_min_ratio=0.01))
    frame = hmod._Frame(np.zeros((0, 2)), None, 10.0, 1.0, (160, 120), gray, None)
    w = est._aperture_whitening(frame, np.array([[79.5, 90.0], [20.0, 20.0]]))
    np.testing.assert_allclose(w[0], [[1.0, 0.0], [0.0, 0.1]], atol=1e-6)  # across the edge, along it
    np.testing.assert_allclose(w[1], np.eye(2), atol=0.35)
    assert np.linalg.eigvalsh(w[1]).min() > 0.6
    assert HomographyEstimator()._aperture_whitening(frame, np.array([[79.5, 90.0]])) is None  # off by default


def test_whitening_by_the_identity_is_the_unweighted_fit():
    world, est, ref = world_and_estimator("intersection-b")
    _, rad = offset(pitch=0.3, tz=0.1)
    r = est._reference
    rays, w0 = r.corner_rays, r.corner_inv_depth
    p = est.predict_pixels(rad, rays, w0, r.K, r.T) + np.random.default_rng(0).normal(0, 0.2, (len(rays), 2))
    ok = np.isfinite(p).all(axis=1)
    plain = est._gauss_newton(np.zeros(6), rays[ok], w0[ok], p[ok], r.K, r.T, 0.75)
    eye = est._gauss_newton(np.zeros(6), rays[ok], w0[ok], p[ok], r.K, r.T, 0.75,
                            whitening=np.repeat(np.eye(2)[None], ok.sum(), axis=0))
    np.testing.assert_allclose(eye[0], plain[0], atol=1e-12)
    np.testing.assert_allclose(eye[1], plain[1], rtol=1e-9)

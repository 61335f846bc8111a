"""Inference speed-ups change speed, not results: folded BatchNorm, bfloat16 convolutions, reduced JPEG decode."""

import dataclasses
import os
import threading

import numpy as np
import pytest
import torch

from reco.data.training import make_batch, render_synthetic_frames
from reco.model import precision
from reco.model.config import PerturbConfig, load_config
from reco.model.inference import fold_batchnorm
from reco.model.reco import RECO
from reco_monitor.logs.reader import LogFrame
from reco_monitor.pipeline import PipelineConfig, frame_batches, in_background, reduction_for


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


@pytest.fixture(scope="module")
def batch(cfg):
    frames = render_synthetic_frames(cfg.data, 2, tuple(cfg.model.image_size), seed=5)
    return make_batch(frames, np.arange(2), PerturbConfig(sigma={"yaw": 1.0}), np.random.default_rng(0))


def trained_looking_model(cfg) -> RECO:
    """An untrained model whose BatchNorms hold non-trivial statistics (as a trained one would)."""
    torch.manual_seed(0)
    model = RECO(cfg.model)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    with torch.no_grad():  # the pose head starts at zero; give it weights so offsets depend on the features
        model.region.pose_head.weight.normal_(0, 0.05)
    return model.eval()


def test_folding_batchnorm_keeps_the_outputs(cfg, batch):
    model = trained_looking_model(cfg)
    images = model.preprocess(batch.images)
    with torch.inference_mode():
        before = model(images, batch.K, batch.T_given)
    folded = model.optimize_for_inference()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    with torch.inference_mode():
        after = folded(images, batch.K, batch.T_given)
    assert torch.count_nonzero(before.offsets) > 0
    torch.testing.assert_close(after.offsets, before.offsets, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(after.heatmap, before.heatmap, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(after.regression, before.regression, atol=1e-4, rtol=1e-4)


def test_a_folded_model_refuses_training_and_folding_needs_eval_mode(cfg):
    with pytest.raises(ValueError, match="eval mode"):
        fold_batchnorm(RECO(cfg.model).train())
    folded = RECO(cfg.model).eval().optimize_for_inference()
    with pytest.raises(RuntimeError, match="cannot be trained"):
        folded.train()


def test_precision_names_resolve_and_bf16_is_refused_where_not_native(monkeypatch):
    assert precision.resolve_precision("fp32") is None
    with pytest.raises(ValueError, match="precision must be one of"):
        precision.resolve_precision("fp16")
    monkeypatch.setattr(precision, "bf16_supported", lambda device="cpu": False)
    assert precision.resolve_precision("auto") is None
    with pytest.raises(ValueError, match="no native bfloat16"):
        precision.resolve_precision("bf16")
    monkeypatch.setattr(precision, "bf16_supported", lambda device="cpu": True)
    assert precision.resolve_precision("auto") is torch.bfloat16


@pytest.mark.skipif(not precision.bf16_supported(), reason="this CPU has no native bfloat16")
def test_bf16_convolutions_keep_the_pose_heads_in_float32(cfg, batch):
    model = trained_looking_model(cfg)
    images = model.preprocess(batch.images)
    with torch.inference_mode():
        reference = model.set_precision("fp32")(images, batch.K, batch.T_given)
        low = model.set_precision("bf16")(images, batch.K, batch.T_given)
    assert low.offsets.dtype == low.heatmap.dtype == torch.float32
    # bfloat16 features move the offsets by a small fraction of their size, never by a unit change
    scale = reference.offsets.abs().max()
    assert float((low.offsets - reference.offsets).abs().max()) < 0.05 * float(scale)


def _jpeg_frame(width, height, fmt="jpeg"):
    return LogFrame(camera="cam", index=0, t_s=0.0, log_time_ns=0, topic="/cam", data=b"", format=fmt,
                    K=np.eye(3), image_size=(width, height), T_nominal=np.eye(4), calibration_t_s=0.0,
                    transform_t_s=0.0, status="ok", truth=None)


def test_jpeg_decodes_at_the_cheapest_reduction_that_still_covers_the_input():
    assert reduction_for(_jpeg_frame(1920, 1080), (480, 272)) == 4  # 480x270: 2 rows short, within the slack
    assert reduction_for(_jpeg_frame(1920, 1080), (960, 540)) == 2
    assert reduction_for(_jpeg_frame(3840, 2160), (480, 272)) == 8
    assert reduction_for(_jpeg_frame(1600, 900), (480, 272)) == 2  # 400x225 would be far too small
    assert reduction_for(_jpeg_frame(480, 272), (480, 272)) == 1
    assert reduction_for(_jpeg_frame(1920, 1080, "png"), (480, 272)) == 1


def test_the_samplers_grid_projection_equals_projecting_every_point(cfg, batch):
    from reco import geometry

    model = trained_looking_model(cfg)
    sampler = model.sampler
    offsets = torch.tensor([[[0.01, -0.02, 0.03, 0.1, -0.2, 0.3], [-0.02, 0.01, -0.01, 0.0, 0.1, -0.2]]] * 2)
    boundaries = torch.tensor([[18.0], [23.0]])
    pixels, depth, weights = sampler.geometry_for(batch.K, batch.T_given, offsets, boundaries, "soft")
    T_regions = geometry.apply_offset(batch.T_given[:, None].float(), offsets)
    points = sampler.sample_points().reshape(-1, 3)
    expected_px, expected_depth = geometry.project(points.expand(2, 2, -1, 3), batch.K[:, None].float(), T_regions)
    j, (hb, wb) = sampler.num_heights, sampler.bev_shape
    w = weights.permute(0, 3, 1, 2)[:, :, None].expand(-1, -1, j, -1, -1).reshape(2, 2, -1)  # (B, k, J*Hb*Wb)
    blended_px = (expected_px * w[..., None]).sum(1).view(2, j, hb, wb, 2).permute(0, 4, 1, 2, 3)
    blended_depth = (expected_depth * w).sum(1).view(2, j, hb, wb)
    torch.testing.assert_close(depth, blended_depth, atol=1e-3, rtol=1e-5)
    in_front = blended_depth > 0.5
    torch.testing.assert_close(pixels[:, 0][in_front], blended_px[:, 0][in_front], atol=0.05, rtol=1e-4)
    torch.testing.assert_close(pixels[:, 1][in_front], blended_px[:, 1][in_front], atol=0.05, rtol=1e-4)


@pytest.mark.skipif(not hasattr(os, "getpriority") or not hasattr(threading, "get_native_id"),
                    reason="per-thread priorities are a Linux feature")
def test_the_decode_thread_runs_at_a_lower_priority_than_the_model():
    seen = {}

    def frames():  # a generator is run by the decode thread
        seen["decode"] = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
        return
        yield

    before = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert list(frame_batches(frames(), (480, 272), 4, 2)) == []
    assert seen["decode"] == PipelineConfig().decode_thread_nice
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == before  # the model's thread is untouched


def _nms_comparing_all_pairs(boxes, scores, iou_threshold, classes):
    """Greedy NMS within each class with the exact IoU of every pair (the reference for the fast one)."""
    from reco.evaluation.iou import rotated_bev_iou

    order = np.lexsort((np.arange(len(scores)), classes, -scores))
    iou = rotated_bev_iou(boxes[order], boxes[order]) * (classes[order][:, None] == classes[order][None, :])
    keep, suppressed = [], np.zeros(len(order), bool)
    for a in range(len(order)):
        if not suppressed[a]:
            keep.append(order[a])
            suppressed |= iou[a] > iou_threshold
    return np.array(keep, np.int64)


def test_nms_compares_only_neighbours_and_keeps_what_comparing_every_pair_keeps():
    from reco.model.head import rotated_nms

    rng = np.random.default_rng(0)
    for trial in range(200):
        n = int(rng.integers(0, 40))
        spread_m = 60.0 if trial % 2 else 8.0  # scattered traffic, and a crowd where most boxes overlap
        boxes = np.column_stack([rng.uniform(0, spread_m, n), rng.uniform(-8, 8, n), np.zeros(n),
                                 rng.uniform(1.5, 2.5, n), np.full(n, 1.5), rng.uniform(3, 6, n),
                                 rng.uniform(-3, 3, n)])
        scores = np.round(rng.random(n), 2)  # ties, as bfloat16 heads give
        classes = rng.integers(0, 3, n)
        for threshold in (0.1, 0.5):
            assert np.array_equal(rotated_nms(boxes, scores, threshold, classes),
                                  _nms_comparing_all_pairs(boxes, scores, threshold, classes))


def test_decode_is_the_tensor_half_then_the_numpy_half(cfg, batch):
    model = trained_looking_model(cfg)
    with torch.inference_mode():
        out = model(model.preprocess(batch.images), batch.K, batch.T_given)
        whole = model.decode(out)
        halves = model.select_detections(model.detection_candidates(out))
    for a, b in zip(whole, halves):
        assert np.array_equal(a["boxes_3d"], b["boxes_3d"]) and np.array_equal(a["scores"], b["scores"])
        assert list(a["classes"]) == list(b["classes"])


def test_the_pose_fits_analytic_jacobian_equals_finite_differences():
    from reco_monitor.estimators.homography import HomographyEstimator

    rng = np.random.default_rng(1)
    K = np.array([[500.0, 0.0, 240.0], [0.0, 500.0, 136.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # looking along ego x
    T[:3, 3] = -T[:3, :3] @ np.array([0.0, 0.0, 6.0])
    rays = np.column_stack([rng.uniform(2, 4, 50), rng.normal(size=50), rng.normal(size=50) - 0.5])
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    inv_depth = rng.uniform(0.0, 0.1, 50)
    d = np.array([0.01, -0.02, 0.03, 0.2, -0.1, 0.3])
    pixels, jacobian = HomographyEstimator.predict_pixels_with_jacobian(d, rays, inv_depth, K, T)
    np.testing.assert_allclose(pixels, HomographyEstimator.predict_pixels(d, rays, inv_depth, K, T), rtol=1e-12)
    for k in range(6):
        step = np.zeros(6)
        step[k] = 1e-7
        central = (HomographyEstimator.predict_pixels(d + step, rays, inv_depth, K, T)
                   - HomographyEstimator.predict_pixels(d - step, rays, inv_depth, K, T)) / 2e-7
        np.testing.assert_allclose(jacobian[:, :, k], central, atol=1e-5 * max(1.0, np.abs(central).max()))


def test_column_medians_ignore_nan_and_inf_exactly_as_numpy_median():
    from reco_monitor.estimators.fused import finite_medians

    rng = np.random.default_rng(2)
    for n in (0, 1, 2, 3, 10, 101):
        a = rng.normal(size=(n, 12))
        a[rng.random(a.shape) < 0.3] = np.nan
        if n:
            a[:, 3] = np.nan
            a[0, 4] = np.inf
        expected = [float(np.median(c[np.isfinite(c)])) if np.isfinite(c).any() else np.nan for c in a.T]
        np.testing.assert_array_equal(finite_medians(a), np.array(expected))


def test_a_background_stage_keeps_order_raises_here_and_stops_its_source_when_closed():
    assert list(in_background(iter(range(50)), 2, "test")) == list(range(50))

    def failing():
        yield 1
        raise RuntimeError("decoder broke")

    with pytest.raises(RuntimeError, match="decoder broke"):
        list(in_background(failing(), 2, "test"))

    closed = threading.Event()

    def endless():
        try:
            i = 0
            while True:
                yield i
                i += 1
        finally:
            closed.set()

    stage = in_background(endless(), 2, "test")
    assert next(stage) == 0
    stage.close()
    assert closed.wait(5.0)  # the source generator was closed, not left blocked on a full queue

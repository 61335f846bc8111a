"""The RECO model: shapes, gradient paths, the reprojection loss, variant equivalences, overfitting, checkpoints."""

import math

import numpy as np
import pytest
import torch

from reco import geometry
from reco.data.training import make_batch, render_synthetic_frames
from reco.model.backbone import ResNet
from reco.model.checkpoint import CheckpointError, MODEL_VERSION, load_model, save_checkpoint
from reco.model.config import PerturbConfig, load_config
from reco.model.reco import RECO, RecoOutput, offset_loss, reprojection_loss
from reco.train import compute_losses, train

DEG = math.pi / 180


@pytest.fixture(scope="module")
def cfg():
    return load_config("tiny")


@pytest.fixture(scope="module")
def frames(cfg):
    return render_synthetic_frames(cfg.data, 4, tuple(cfg.model.image_size), seed=3)


def batch_for(frames, offsets=None, perturb=None):
    rng = np.random.default_rng(0)
    return make_batch(frames, np.arange(len(frames)), perturb or PerturbConfig(), rng, offsets)


def test_backbone_keys_match_torchvision_resnets():
    r18 = ResNet(18).state_dict()
    assert len(r18) == 120  # torchvision's resnet18 state_dict has 122 entries: these plus fc.weight, fc.bias
    assert r18["layer2.0.downsample.0.weight"].shape == (128, 64, 1, 1)
    assert r18["layer4.1.bn2.running_var"].shape == (512,)
    r50 = ResNet(50).state_dict()
    assert len(r50) == 318  # torchvision's resnet50: 320 with fc
    assert r50["layer1.0.conv3.weight"].shape == (256, 64, 1, 1)
    assert r50["layer3.5.bn3.weight"].shape == (1024,)
    assert ResNet(18, width=0.5).state_dict()["conv1.weight"].shape == (32, 3, 7, 7)


def test_output_shapes(cfg, frames):
    model = RECO(cfg.model).eval()
    batch = batch_for(frames)
    with torch.no_grad():
        out = model(model.preprocess(batch.images), batch.K, batch.T_given)
    hb, wb = model.sampler.bev_shape
    assert out.heatmap.shape == (4, 3, hb, wb)
    assert out.regression.shape == (4, 8, hb, wb)
    assert out.offsets.shape == (4, 2, 6)
    assert out.boundaries.shape == (4, 1)
    assert out.gates.shape == (4, hb, wb, 2)
    assert torch.allclose(out.gates.sum(-1), torch.ones(4, hb, wb))
    # Untrained heads start at no offset and the prior boundary.
    assert torch.all(out.offsets == 0) and torch.allclose(out.boundaries, torch.tensor(20.0))
    detections = model.decode(out)
    assert len(detections) == 4 and detections[0]["boxes_3d"].shape[1] == 7


def test_k_regions_partition_the_range():
    cfg = load_config("tiny")
    cfg.model.regions = 3
    cfg.model.boundary_priors_m = (15.0, 35.0)
    model = RECO(cfg.model).eval()
    frames_ = render_synthetic_frames(cfg.data, 2, tuple(cfg.model.image_size), seed=1)
    batch = batch_for(frames_)
    with torch.no_grad():
        out = model(model.preprocess(batch.images), batch.K, batch.T_given)
    assert out.offsets.shape == (2, 3, 6) and out.boundaries.shape == (2, 2)
    assert torch.all(out.boundaries[:, 1] >= out.boundaries[:, 0])
    assert torch.allclose(out.gates.sum(-1), torch.ones_like(out.gates[..., 0]))


def test_detection_loss_alone_trains_the_offsets_and_the_boundary(cfg, frames):
    model = RECO(cfg.model).train()
    batch = batch_for(frames, offsets=np.tile([0, 0, 1.5 * DEG, 0, 0, 0.2], (4, 1)))
    # Perturb the heads away from their zero init so the gradient reaches the latent too.
    torch.nn.init.normal_(model.region.pose_head.weight, std=0.01)
    torch.nn.init.normal_(model.region.boundary_head.weight, std=0.01)
    images = model.preprocess(batch.images)
    out = model(images, batch.K, batch.T_given)
    out.offsets.retain_grad()
    out.boundaries.retain_grad()
    losses = model.detection_loss(out, model.targets(batch.boxes_3d, batch.classes))
    (losses["heatmap"] + losses["regression"]).backward()
    assert out.offsets.grad.abs().sum() > 0
    assert out.boundaries.grad.abs().sum() > 0
    assert model.region.pose_head.weight.grad.abs().sum() > 0
    assert model.region.boundary_head.weight.grad.abs().sum() > 0


def _output_with(offsets, boundaries, hb=1, wb=1):
    b, k = offsets.shape[:2]
    return RecoOutput(torch.zeros(b, 3, hb, wb), torch.zeros(b, 8, hb, wb), offsets, boundaries,
                      torch.zeros(b, hb, wb, k))


def test_reprojection_loss_is_zero_when_the_compensation_equals_the_truth(cfg, frames):
    d = np.tile([0.5 * DEG, -1.0 * DEG, 2.0 * DEG, 0.1, -0.1, 0.3], (4, 1))
    batch = batch_for(frames, offsets=d)
    assert sum(len(b) for b in batch.boxes_3d) > 0
    args = (batch.K, batch.T_given, batch.boxes_3d, batch.boxes_2d, batch.truncation, tuple(cfg.model.image_size))
    exact = _output_with(torch.from_numpy(d).float()[:, None].expand(4, 2, 6), torch.full((4, 1), 20.0))
    assert reprojection_loss(exact, *args, "soft", 0.5).item() < 1e-8
    uncompensated = _output_with(torch.zeros(4, 2, 6), torch.full((4, 1), 20.0))
    assert reprojection_loss(uncompensated, *args, "soft", 0.5).item() > 1e-4
    assert reprojection_loss(exact, *args, "none", 0.5).item() > 1e-4


def test_variants_agree_where_they_must(cfg, frames):
    model = RECO(cfg.model).eval()
    batch = batch_for(frames, offsets=np.tile([0, 0.5 * DEG, 1.0 * DEG, 0, 0, 0.1], (4, 1)))
    sampler = model.sampler
    with torch.no_grad():
        features = model.bev_reduce(model.neck(model.backbone(model.preprocess(batch.images))))
        same = torch.tensor([0.0, 0.01, 0.02, 0.0, 0.0, 0.1]).expand(4, 2, 6)
        different = same.clone()
        different[:, 1, 2] = -0.03
        b = torch.full((4, 1), 25.0)
        soft_same = sampler(features, batch.K, batch.T_given, same, b, "soft")[0]
        glob = sampler(features, batch.K, batch.T_given, same, b, "global")[0]
        hard_same = sampler(features, batch.K, batch.T_given, same, b, "hard")[0]
        assert torch.allclose(soft_same, glob, atol=1e-5) and torch.allclose(hard_same, glob, atol=1e-5)
        zero = sampler(features, batch.K, batch.T_given, torch.zeros(4, 2, 6), b, "soft")[0]
        none = sampler(features, batch.K, batch.T_given, different, b, "none")[0]
        assert torch.allclose(zero, none, atol=1e-5)
        sampler.tau_m = 1e-4
        soft_sharp = sampler(features, batch.K, batch.T_given, different, b, "soft")[0]
        sampler.tau_m = cfg.model.tau_m
        hard = sampler(features, batch.K, batch.T_given, different, b, "hard")[0]
        assert torch.allclose(soft_sharp, hard, atol=1e-4)
        assert not torch.allclose(hard, glob, atol=1e-4)


@pytest.mark.slow
def test_tiny_config_overfits_a_handful_of_frames(cfg, frames, tmp_path):
    cfg = load_config("tiny")
    cfg.train.steps = 70
    cfg.train.perturb = PerturbConfig(sigma={"yaw": 1.0}, uniform_fraction=0.0)
    torch.manual_seed(0)
    model = RECO(cfg.model)
    first = compute_losses(model, cfg, batch_for(frames, perturb=cfg.train.perturb))
    result = train(cfg, tmp_path, resume=False, cache=frames)
    assert result["finished"]
    trained, _, _ = load_model(tmp_path / "model.pt")
    trained.train()  # batch statistics, as during training
    with torch.no_grad():
        last = compute_losses(trained, cfg, batch_for(frames, perturb=cfg.train.perturb))
    assert last["heatmap"].item() < 0.5 * first["heatmap"].item()
    assert last["regression"].item() < 0.5 * first["regression"].item()


@pytest.mark.slow
def test_training_resumes_from_its_last_checkpoint(cfg, frames, tmp_path):
    cfg = load_config("tiny")
    cfg.train.steps = 20
    cfg.train.checkpoint_every = 10
    train(cfg, tmp_path, resume=False, cache=frames, max_seconds=0.0)  # stops after its first step
    stopped = torch.load(tmp_path / "last.pt", weights_only=False)["step"]
    assert 1 <= stopped < 20 and not (tmp_path / "model.pt").exists()
    result = train(cfg, tmp_path, resume=True, cache=frames)
    assert result["finished"] and result["step"] == 20


def test_checkpoint_round_trip_and_version_mismatch(cfg, tmp_path):
    model = RECO(cfg.model).eval()
    path = tmp_path / "m.pt"
    save_checkpoint(path, model, cfg, half=True)
    loaded, loaded_cfg, _ = load_model(path)
    assert loaded_cfg.model.image_size == cfg.model.image_size
    payload = torch.load(path, weights_only=False)
    payload["model_version"] = MODEL_VERSION + 5
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=rf"model version {MODEL_VERSION + 5}.*model version {MODEL_VERSION}"):
        load_model(path)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_model(tmp_path / "junk.pt")


def test_calibration_error_batches_hand_the_model_the_wrong_extrinsic(frames):
    d = np.tile([0, 0, 2.0 * DEG, 0, 0, -0.3], (4, 1))
    batch = batch_for(frames, offsets=d)
    moved = geometry.apply_offset(batch.T_given.double(), torch.from_numpy(d))
    assert torch.allclose(moved, torch.from_numpy(frames.T_true), atol=1e-5)


def test_offset_loss_axis_weights_scale_each_axis_and_all_ones_is_the_plain_loss():
    scale = torch.tensor([0.035, 0.035, 0.05, 0.5, 0.5, 1.0])
    truth = torch.zeros(3, 6)
    error = torch.zeros(3, 2, 6)
    error[..., 5] = 0.4  # a height error alone (metres)
    out = _output_with(error, torch.full((3, 1), 20.0))
    plain = offset_loss(out, truth, scale)
    assert torch.allclose(offset_loss(out, truth, scale, torch.ones(6)), plain)
    tz_x3 = offset_loss(out, truth, scale, torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0, 3.0]))
    assert torch.allclose(tz_x3, 3 * plain)
    assert offset_loss(out, truth, scale, torch.tensor([1.0, 5.0, 1.0, 1.0, 1.0, 0.0])).item() == 0.0
    with pytest.raises(ValueError, match="shape"):
        offset_loss(out, truth, scale, torch.ones(5))


def test_train_config_refuses_bad_offset_axis_weights():
    from reco.model.config import override_config

    with pytest.raises(ValueError, match="offset_axis_weights"):
        override_config(load_config("tiny"), ["train.offset_axis_weights=[1, 1, 1]"])
    with pytest.raises(ValueError, match="offset_axis_weights"):
        override_config(load_config("tiny"), ["train.offset_axis_weights=[1, 1, 1, 1, 1, -1]"])

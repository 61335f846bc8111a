"""The RECO model: backbone -> H_I -> region-aware offsets and boundaries -> compensated BEV -> detections."""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from reco import geometry
from reco.model.backbone import FPNNeck, ResNet
from reco.model.bev import CompensatedBEVSampler, region_weights
from reco.model.config import VARIANTS, ModelConfig
from reco.model.head import (CenterHead, build_targets, detection_candidates, focal_loss, local_normaliser,
                             regression_loss, select_detections)
from reco.model.precision import resolve_precision
from reco.model.region import RegionAwareModule

__all__ = ["RECO", "RecoOutput", "reprojection_loss", "offset_loss"]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class RecoOutput:
    heatmap: torch.Tensor  # (B, C, Hb, Wb) logits
    regression: torch.Tensor  # (B, 8, Hb, Wb)
    offsets: torch.Tensor  # (B, k, 6) rad/m, the camera's motion away from the given calibration per region
    boundaries: torch.Tensor  # (B, k-1) metres
    gates: torch.Tensor  # (B, Hb, Wb, k) region weights on the BEV grid


class RECO(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = ResNet(cfg.backbone_depth, cfg.backbone_width)
        self.neck = FPNNeck(self.backbone.out_channels, cfg.feature_channels)
        self.region = RegionAwareModule(cfg, cfg.feature_channels)
        self.bev_reduce = nn.Sequential(nn.Conv2d(cfg.feature_channels, cfg.bev_channels, 1, bias=False),
                                        nn.BatchNorm2d(cfg.bev_channels), nn.ReLU(inplace=True))
        self.sampler = CompensatedBEVSampler(cfg)
        layers = []
        for _ in range(cfg.bev_encoder_layers):
            layers += [nn.Conv2d(cfg.bev_channels, cfg.bev_channels, 3, padding=1, bias=False),
                       nn.BatchNorm2d(cfg.bev_channels), nn.ReLU(inplace=True)]
        self.bev_encoder = nn.Sequential(*layers)
        self.head = CenterHead(cfg.bev_channels, len(cfg.classes))
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.autocast_dtype: torch.dtype | None = None  # see set_precision
        self.inference_only = False  # see optimize_for_inference

    def set_precision(self, precision: str) -> "RECO":
        """"fp32", "bf16" or "auto" (bf16 where native) for the convolutions; see reco.model.precision."""
        self.autocast_dtype = resolve_precision(precision, self.mean.device)
        return self

    @property
    def precision(self) -> str:
        """The precision the convolutions run in: "fp32" or "bf16" (what "auto" resolved to)."""
        return "fp32" if self.autocast_dtype is None else "bf16"

    def optimize_for_inference(self) -> "RECO":
        """Eval mode with BatchNorm folded into the convolutions and channels-last weights (same outputs up to
        float rounding, faster); the model can no longer be trained. See reco.model.inference."""
        from reco.model.inference import fold_batchnorm

        fold_batchnorm(self.eval())
        self.inference_only = True
        return self.to(memory_format=torch.channels_last)

    def train(self, mode: bool = True) -> "RECO":
        if mode and self.inference_only:
            raise RuntimeError("this model was optimised for inference (BatchNorm folded) and cannot be trained")
        return super().train(mode)

    def _low_precision(self):
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        return torch.autocast(self.mean.device.type, dtype=self.autocast_dtype)

    def preprocess(self, images_uint8: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 RGB at the network size -> normalised (B, 3, H, W) float."""
        x = images_uint8.permute(0, 3, 1, 2).float()  # (B, H, W, 3) memory is already channels-last
        # one fused pass: x / 255 / std - mean / std
        x = torch.addcmul(-self.mean / self.std, x, 1.0 / (255.0 * self.std))
        return x.contiguous(memory_format=torch.channels_last)

    def forward(self, images: torch.Tensor, K: torch.Tensor, T: torch.Tensor, variant: str | None = None) -> RecoOutput:
        """Args: images (B, 3, H, W) normalised (see :meth:`preprocess`); K (B, 3, 3) at the network size;
        T (B, 4, 4) nominal ego->camera; variant overrides the config's compensation variant."""
        variant = variant or self.cfg.variant
        if variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {variant!r}")
        with self._low_precision():
            features = self.neck(self.backbone(images))
            bev_features = self.bev_reduce(features)
        # The pose heads and the compensated sampling stay in float32 (see reco.model.precision).
        offsets, boundaries = self.region(features.float(), K, T)
        bev, gates = self.sampler(bev_features.float(), K, T, offsets, boundaries, variant)
        with self._low_precision():
            heatmap, regression = self.head(self.bev_encoder(bev))
        return RecoOutput(heatmap.float().contiguous(), regression.float().contiguous(), offsets, boundaries, gates)

    # ------------------------------------------------------------------ training

    def targets(self, boxes_list, classes_list) -> dict:
        return build_targets(boxes_list, classes_list, self.cfg.classes, self.cfg.bev_x_m, self.cfg.bev_y_m,
                             self.cfg.bev_cell_m, self.sampler.bev_shape)

    def detection_loss(self, out: RecoOutput, targets: dict, normaliser=local_normaliser) -> dict[str, torch.Tensor]:
        """Heatmap and regression losses; ``normaliser`` turns each summed loss's count into its divisor (see
        reco.model.head.focal_loss: the batch's own count by default, the joined batch's under DDP)."""
        return {"heatmap": focal_loss(out.heatmap, targets["heatmap"], normaliser=normaliser),
                "regression": regression_loss(out.regression, targets, normaliser) * 2.0}

    # ------------------------------------------------------------------ inference

    def decode(self, out: RecoOutput) -> list[dict]:
        """Per sample: ``boxes_3d`` (N, 7) ego frame, ``scores`` (N,), ``classes`` (N,) names."""
        return self.select_detections(self.detection_candidates(out))

    def detection_candidates(self, out: RecoOutput) -> list[tuple]:
        """The tensor half of :meth:`decode` (heatmap peaks as NumPy boxes, scores, class indices)."""
        cfg = self.cfg
        return detection_candidates(out.heatmap.detach().float().cpu(), out.regression.detach().float().cpu(),
                                    cfg.bev_x_m, cfg.bev_y_m, cfg.bev_cell_m, cfg.max_detections, cfg.score_threshold)

    def select_detections(self, candidates: list[tuple]) -> list[dict]:
        """The NumPy half of :meth:`decode` (NMS per class)."""
        return select_detections(candidates, self.cfg.classes, self.cfg.nms_iou)


def _pad_boxes(boxes_list, boxes2d_list, truncation_list, device):
    m = max([len(b) for b in boxes_list] + [1])
    b = len(boxes_list)
    boxes = torch.zeros(b, m, 7)
    boxes[..., 3:6] = 1.0
    boxes2d = torch.zeros(b, m, 4)
    mask = torch.zeros(b, m, dtype=torch.bool)
    for s, (bx, b2, tr) in enumerate(zip(boxes_list, boxes2d_list, truncation_list)):
        n = len(bx)
        if n:
            boxes[s, :n] = torch.as_tensor(bx, dtype=torch.float32)
            boxes2d[s, :n] = torch.as_tensor(b2, dtype=torch.float32)
            mask[s, :n] = torch.as_tensor(np.asarray(tr) < 0.5)
    return boxes.to(device), boxes2d.to(device), mask.to(device)


def _corners(boxes: torch.Tensor) -> torch.Tensor:
    """(..., 7) -> (..., 8, 3) corners, in the order of reco.boxes.box_corners (differentiable torch twin)."""
    x, y, z, w, h, l, yaw = boxes.unbind(-1)
    dx = boxes.new_tensor([0.5, 0.5, -0.5, -0.5] * 2)
    dy = boxes.new_tensor([0.5, -0.5, -0.5, 0.5] * 2)
    dz = boxes.new_tensor([-0.5] * 4 + [0.5] * 4)
    c, s = torch.cos(yaw)[..., None], torch.sin(yaw)[..., None]
    px = x[..., None] + c * dx * l[..., None] - s * dy * w[..., None]
    py = y[..., None] + s * dx * l[..., None] + c * dy * w[..., None]
    pz = z[..., None] + dz * h[..., None]
    return torch.stack([px, py, pz], -1)


def reprojection_loss(out: RecoOutput, K: torch.Tensor, T: torch.Tensor, boxes_list, boxes2d_list, truncation_list,
                      image_size: tuple[int, int], variant: str, tau_m: float,
                      normaliser=local_normaliser) -> torch.Tensor:
    """Squared L2 between the 2D boxes of the GT 3D boxes projected through the compensated projection and
    the 2D annotations, in image-normalised units (resolution independent), summed over valid instances and
    divided by ``normaliser(number of valid instances)`` (the mean by default; see reco.model.head.focal_loss).

    The compensated projection of an object is the gated blend (at the object's ground range) of its
    corners projected through each region's corrected extrinsic.
    """
    boxes, boxes2d, mask = _pad_boxes(boxes_list, boxes2d_list, truncation_list, K.device)
    offsets = out.offsets
    if variant == "none":
        offsets = torch.zeros_like(offsets[:, :1])
    elif variant == "global":
        offsets = offsets[:, :1]
    T_regions = geometry.apply_offset(T[:, None].float(), offsets)  # (B, k, 4, 4)
    b, m = boxes.shape[:2]
    k = T_regions.shape[1]
    corners = _corners(boxes).reshape(b, 1, m * 8, 3).expand(b, k, m * 8, 3)
    pixels, depth = geometry.project(corners, K[:, None].float(), T_regions)  # (B, k, M*8, 2)
    weights = region_weights(torch.hypot(boxes[..., 0], boxes[..., 1]), out.boundaries, variant, tau_m)  # (B, M, k)
    if weights.shape[-1] != k:
        weights = weights.sum(-1, keepdim=True)
    pixels = pixels.view(b, k, m, 8, 2)
    blended = (pixels * weights.permute(0, 2, 1)[..., None, None]).sum(1)  # (B, M, 8, 2)
    in_front = (depth.view(b, k, m, 8) > 0.5).all(-1).all(1)
    valid = mask & in_front
    divisor = normaliser(valid.sum().float())  # before any early return: under DDP every process joins the count
    if not bool(valid.any()):
        return out.offsets.sum() * 0.0
    width, height = image_size
    scale = blended.new_tensor([width, height])
    lo = blended.min(2).values / scale
    hi = blended.max(2).values / scale
    pred = torch.cat([lo, hi], -1).clamp(0.0, 1.0)  # the annotations are clipped to the image too
    target = boxes2d / torch.cat([scale, scale])
    return ((pred - target) ** 2).sum(-1)[valid].sum() / divisor


def offset_loss(out: RecoOutput, offset_true: torch.Tensor, pose_scale: torch.Tensor,
                axis_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Smooth-L1 between every region's offset and the injected perturbation, per axis in units of pose_scale.

    ``axis_weights`` (6,), ordered [roll, pitch, yaw, tx, ty, tz], scales each axis's term (default all 1); the
    mean is over batch, regions and axes either way, so all-ones weights give the unweighted loss.
    """
    diff = (out.offsets - offset_true[:, None, :].float()) / pose_scale
    per_axis = F.smooth_l1_loss(diff, torch.zeros_like(diff), beta=0.1, reduction="none")
    if axis_weights is not None:
        if axis_weights.shape != (6,):
            raise ValueError(f"axis_weights must have shape (6,), got {tuple(axis_weights.shape)}")
        per_axis = per_axis * axis_weights.to(per_axis)
    return per_axis.mean()

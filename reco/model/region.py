"""The region-aware module: latent Z from the image features and the nominal calibration, then the range
boundaries (residual form) and one 6-DoF offset per region.

A yaw change is mostly a sideways shift of the image, which a translation-invariant pooled feature cannot
see; the module therefore pools H_I onto a coarse grid with coordinate channels and flattens it, so that
*where* a line or the horizon sits is part of Z.

The coordinate channels are *calibration-aware*: besides the normalised pixel position, every feature pixel
carries the elevation and azimuth of its viewing ray in the ego frame under the given calibration, and the
log ground distance where that ray meets the ground. An offset then shows up locally, as image content
disagreeing with those channels (the horizon off the zero-elevation line, lanes off their expected azimuth,
objects too large for their expected distance), rather than as a small difference between two global
numbers that the network would have to learn to subtract.
"""

from __future__ import annotations

import torch
from torch import nn

from reco.model.config import ModelConfig

__all__ = ["RegionAwareModule", "camera_encoding"]


def camera_encoding(K: torch.Tensor, T: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """(B, 14) description of the nominal calibration: rotation (9), camera height / 10 m, normalised K (4)."""
    width, height = image_size
    rotation = T[:, :3, :3].reshape(-1, 9)
    center_z = -(T[:, :3, :3].transpose(1, 2) @ T[:, :3, 3:])[:, 2, 0]
    k = torch.stack([K[:, 0, 0] / width, K[:, 1, 1] / height, K[:, 0, 2] / width - 0.5, K[:, 1, 2] / height - 0.5], 1)
    return torch.cat([rotation, (center_z / 10.0)[:, None], k], dim=1)


RAY_CHANNELS = 6


def ray_channels(x: torch.Tensor, K: torch.Tensor, T: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """(B, 6, h, w) per feature pixel: normalised x, y; ray elevation and azimuth in the ego frame (radians x 10)
    under the given calibration; log10 of the ground distance / 10 m (0 above the horizon); below-horizon flag.

    Args: x (B, C, h, w) a feature map of the image of ``image_size`` (width, height); K (B, 3, 3), T (B, 4, 4).
    """
    b, _, h, w = x.shape
    width, height = image_size
    dtype, device = torch.float32, x.device
    ys = torch.linspace(-1, 1, h, dtype=dtype, device=device).view(1, 1, h, 1).expand(b, 1, h, w)
    xs = torch.linspace(-1, 1, w, dtype=dtype, device=device).view(1, 1, 1, w).expand(b, 1, h, w)
    u = (torch.arange(w, dtype=dtype, device=device) + 0.5) * (width / w)
    v = (torch.arange(h, dtype=dtype, device=device) + 0.5) * (height / h)
    pix = torch.stack([u.view(1, w).expand(h, w), v.view(h, 1).expand(h, w), torch.ones(h, w, dtype=dtype,
                                                                                        device=device)], -1)
    rays_cam = pix.view(1, -1, 3) @ torch.linalg.inv(K.float()).transpose(1, 2)  # (B, hw, 3)
    R = T[:, :3, :3].float()
    rays = rays_cam @ R  # R^T ray, row-vector form: camera -> ego directions
    horizontal = torch.linalg.vector_norm(rays[..., :2], dim=-1).clamp_min(1e-6)
    elevation = torch.atan2(rays[..., 2], horizontal)
    azimuth = torch.atan2(rays[..., 1], rays[..., 0])
    height_m = -(R.transpose(1, 2) @ T[:, :3, 3:].float())[:, 2]  # (B, 1) camera centre z
    below = elevation < -1e-3
    distance = height_m / torch.tan(-elevation).clamp_min(1e-3)
    log_distance = torch.where(below, torch.log10(distance.clamp(1.0, 1000.0) / 10.0), torch.zeros_like(distance))
    maps = torch.stack([elevation * 10.0, azimuth * 10.0, log_distance, below.to(dtype)], 1).view(b, 4, h, w)
    return torch.cat([xs, ys, maps], dim=1).to(x.dtype)


class RegionAwareModule(nn.Module):
    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__()
        mid = 64
        self.reduce = nn.Sequential(
            nn.Conv2d(in_channels + RAY_CHANNELS, mid, 3, 2, 1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
            nn.Conv2d(mid + 0, mid, 3, 2, 1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
        )
        self.pool = nn.AdaptiveAvgPool2d(tuple(cfg.pose_grid))
        rows, cols = cfg.pose_grid
        self.image_fc = nn.Sequential(nn.Linear(mid * rows * cols, cfg.latent_dim), nn.ReLU(inplace=True))
        self.camera_fc = nn.Sequential(nn.Linear(14, 64), nn.ReLU(inplace=True))
        self.fuse = nn.Sequential(
            nn.Linear(cfg.latent_dim + 64, cfg.latent_dim), nn.ReLU(inplace=True),
            nn.Linear(cfg.latent_dim, cfg.latent_dim), nn.ReLU(inplace=True),
        )
        self.regions = cfg.regions
        self.pose_head = nn.Linear(cfg.latent_dim, 6 * cfg.regions)
        self.boundary_head = nn.Linear(cfg.latent_dim, max(cfg.regions - 1, 1))
        # Start at "no offset" and the prior boundaries, so early training sees the nominal geometry.
        for head in (self.pose_head, self.boundary_head):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        self.register_buffer("pose_scale", torch.tensor(cfg.pose_scale, dtype=torch.float32), persistent=False)
        self.register_buffer("boundary_priors", torch.tensor(cfg.boundary_priors_m or (0.0,), dtype=torch.float32),
                             persistent=False)
        self.boundary_range_m = cfg.boundary_range_m
        self.image_size = tuple(cfg.image_size)

    def forward(self, features: torch.Tensor, K: torch.Tensor, T: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Offsets (B, k, 6) rad/m and boundaries (B, k-1) m from H_I (B, C, h, w) and the nominal K, T."""
        x = self.reduce(torch.cat([features, ray_channels(features, K, T, self.image_size)], dim=1))
        z_image = self.image_fc(self.pool(x).flatten(1))
        z_camera = self.camera_fc(camera_encoding(K.float(), T.float(), self.image_size))
        z = self.fuse(torch.cat([z_image, z_camera], dim=1))
        offsets = self.pose_head(z).view(-1, self.regions, 6) * self.pose_scale
        boundaries = self.boundary_priors + self.boundary_range_m * torch.tanh(self.boundary_head(z))
        if self.regions == 1:
            boundaries = boundaries[:, :0]
        else:
            # Keep boundaries increasing so the gates partition the range (k > 2).
            boundaries = torch.cummax(boundaries, dim=1).values
        return offsets, boundaries

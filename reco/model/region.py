"""The region-aware module: latent Z from the image features and the nominal calibration, then the range
boundaries (residual form) and one 6-DoF offset per region.

A yaw change is mostly a sideways shift of the image, which a translation-invariant pooled feature cannot
see; the module therefore pools H_I onto a coarse grid with coordinate channels and flattens it, so that
*where* a line or the horizon sits is part of Z.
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


def _coords(x: torch.Tensor) -> torch.Tensor:
    b, _, h, w = x.shape
    ys = torch.linspace(-1, 1, h, dtype=x.dtype, device=x.device).view(1, 1, h, 1).expand(b, 1, h, w)
    xs = torch.linspace(-1, 1, w, dtype=x.dtype, device=x.device).view(1, 1, 1, w).expand(b, 1, h, w)
    return torch.cat([xs, ys], dim=1)


class RegionAwareModule(nn.Module):
    def __init__(self, cfg: ModelConfig, in_channels: int):
        super().__init__()
        mid = 64
        self.reduce = nn.Sequential(
            nn.Conv2d(in_channels + 2, mid, 3, 2, 1, bias=False), nn.BatchNorm2d(mid), nn.ReLU(inplace=True),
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
        x = self.reduce(torch.cat([features, _coords(features)], dim=1))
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

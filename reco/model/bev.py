"""Soft compensation projection: BEV features sampled through the gated blend of per-region geometries.

For every BEV cell centre at several heights above the ground, each region's corrected extrinsic
``apply_offset(T, d_region)`` gives a sampling position in the image; the positions (and depths) are
blended with the range gates ``g = sigmoid((r - b) / tau)``:  ``G'' = (1 - g) G_near + g G_far`` for k = 2.
H_I is sampled bilinearly at G'' and averaged over heights with a validity weight (in front of the camera,
inside the image), divided by the weight sum plus epsilon. Every step is differentiable with respect to
the offsets and the boundaries, so the detection loss trains them too.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from reco import geometry
from reco.model.config import ModelConfig

__all__ = ["CompensatedBEVSampler", "region_weights"]

_MIN_DEPTH_M = 0.5


def region_weights(range_m: torch.Tensor, boundaries_m: torch.Tensor, variant: str, tau_m: float) -> torch.Tensor:
    """(B, ..., k) weights of each region at ``range_m`` (B, ...) for a compensation variant."""
    if variant in ("none", "global") or boundaries_m.shape[-1] == 0:
        return torch.ones(*range_m.shape, 1, dtype=range_m.dtype, device=range_m.device)
    if variant == "hard":
        return geometry.hard_gate(range_m, boundaries_m)
    return geometry.soft_gate(range_m, boundaries_m, tau_m)


class CompensatedBEVSampler(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        xs, ys = geometry.bev_cell_centers(tuple(cfg.bev_x_m), tuple(cfg.bev_y_m), cfg.bev_cell_m)
        heights = torch.tensor(cfg.sample_heights_m, dtype=torch.float32)
        gx, gy = torch.meshgrid(xs, ys, indexing="ij")
        points = torch.stack([gx[..., None].expand(-1, -1, len(heights)), gy[..., None].expand(-1, -1, len(heights)),
                              heights.expand(*gx.shape, -1)], dim=-1)  # (Hb, Wb, J, 3)
        self.register_buffer("points", points.reshape(-1, 3), persistent=False)
        self.register_buffer("cell_range", geometry.bev_range(xs, ys), persistent=False)
        self.bev_shape = (len(xs), len(ys))
        self.num_heights = len(heights)
        self.image_size = tuple(cfg.image_size)
        self.tau_m = cfg.tau_m

    def geometry_for(self, K, T, offsets, boundaries, variant):
        """Blended pixel positions (B, N, 2), blended depth (B, N) and gate weights (B, Hb, Wb, k)."""
        if variant == "none":
            offsets = torch.zeros_like(offsets[:, :1])
        elif variant == "global":
            offsets = offsets[:, :1]
        T_regions = geometry.apply_offset(T[:, None].float(), offsets.float())  # (B, k, 4, 4)
        k_regions = T_regions.shape[1]
        pixels, depth = geometry.project(self.points.expand(T.shape[0], k_regions, -1, 3), K[:, None].float(),
                                         T_regions)
        weights = region_weights(self.cell_range.expand(T.shape[0], -1, -1), boundaries, variant, self.tau_m)
        w = weights[..., None, :].expand(-1, -1, -1, self.num_heights, -1).reshape(T.shape[0], -1, weights.shape[-1])
        w = w.permute(0, 2, 1)  # (B, k, N)
        if w.shape[1] != k_regions:  # a single offset for every region
            w = w.sum(1, keepdim=True)
        blended_pixels = (pixels * w[..., None]).sum(1)
        blended_depth = (depth * w).sum(1)
        return blended_pixels, blended_depth, weights

    def forward(self, features: torch.Tensor, K: torch.Tensor, T: torch.Tensor, offsets: torch.Tensor,
                boundaries: torch.Tensor, variant: str) -> tuple[torch.Tensor, torch.Tensor]:
        """BEV features (B, C, Hb, Wb) and gate weights (B, Hb, Wb, k).

        Args:
            features: H_I (B, C, h, w) covering the whole network input image.
            K: (B, 3, 3) intrinsics at the network input size. T: (B, 4, 4) nominal ego->camera.
            offsets: (B, k, 6) rad/m. boundaries: (B, k-1) metres. variant: none | global | hard | soft.
        """
        b = features.shape[0]
        pixels, depth, weights = self.geometry_for(K, T, offsets, boundaries, variant)
        width, height = self.image_size
        u, v = pixels[..., 0], pixels[..., 1]
        valid = (depth > _MIN_DEPTH_M) & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
        grid = torch.stack([2 * u / width - 1, 2 * v / height - 1], dim=-1)
        grid = torch.where(valid[..., None], grid, torch.full_like(grid, -2.0))  # far outside: zeros, no NaN
        hb, wb = self.bev_shape
        grid = grid.view(b, hb * wb, self.num_heights, 2).to(features.dtype)
        sampled = F.grid_sample(features.contiguous(), grid, mode="bilinear", padding_mode="zeros",
                                align_corners=False)
        # Invalid points sample zeros already (grid far outside), so the validity weight only normalises.
        valid_count = valid.view(b, 1, hb * wb, self.num_heights).to(features.dtype).sum(-1)
        bev = sampled.sum(-1) / (valid_count + 1e-6)
        return bev.view(b, -1, hb, wb), weights

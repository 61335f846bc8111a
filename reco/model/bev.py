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
        self.register_buffer("xs", xs.float(), persistent=False)  # (Hb,) cell centres along x (rows), m
        self.register_buffer("ys", ys.float(), persistent=False)  # (Wb,) along y (columns), m
        self.register_buffer("heights", torch.tensor(cfg.sample_heights_m, dtype=torch.float32), persistent=False)
        self.register_buffer("cell_range", geometry.bev_range(xs, ys), persistent=False)
        self.bev_shape = (len(xs), len(ys))
        self.num_heights = len(cfg.sample_heights_m)
        self.image_size = tuple(cfg.image_size)
        self.tau_m = cfg.tau_m

    def sample_points(self) -> torch.Tensor:
        """(J, Hb, Wb, 3) ego-frame sample points: every BEV cell centre at every sample height, metres."""
        j, (hb, wb) = self.num_heights, self.bev_shape
        return torch.stack([self.xs.view(1, hb, 1).expand(j, hb, wb), self.ys.view(1, 1, wb).expand(j, hb, wb),
                            self.heights.view(j, 1, 1).expand(j, hb, wb)], dim=-1)

    def geometry_for(self, K, T, offsets, boundaries, variant):
        """Blended pixel positions (B, 2, J, Hb, Wb), blended depth (B, J, Hb, Wb) and gate weights (B, Hb, Wb, k).

        Equal to :func:`reco.geometry.project` of :meth:`sample_points` through each region's corrected
        extrinsic, blended with the gates; but the points form a regular grid, so each projective coordinate
        ``P[r] . (x, y, z, 1)`` is a sum of one term per grid axis, built by broadcasting three short vectors
        instead of multiplying a matrix into every point (5x less memory traffic).
        """
        if variant == "none":
            offsets = torch.zeros_like(offsets[:, :1])
        elif variant == "global":
            offsets = offsets[:, :1]
        T_regions = geometry.apply_offset(T[:, None].float(), offsets.float())  # (B, k, 4, 4)
        P = K[:, None].float() @ T_regions[..., :3, :]  # (B, k, 3, 4)
        j, (hb, wb) = self.num_heights, self.bev_shape
        weights = region_weights(self.cell_range.expand(T.shape[0], -1, -1), boundaries, variant, self.tau_m)
        w = weights if weights.shape[-1] == P.shape[1] else weights.sum(-1, keepdim=True)  # one offset for all
        w = w.permute(0, 3, 1, 2)[:, :, None]  # (B, k, 1, Hb, Wb): the same gate at every height
        # One region at a time, accumulated: the (B, k, 3, J, Hb, Wb) stack of every region's coordinates
        # does not fit the caches where one region's does (soft, k = 2: 2.2 -> 0.6 ms per frame).
        blended_pixels = blended_depth = None
        for r in range(P.shape[1]):
            col = P[:, r, :, :, None, None, None]  # (B, 3, 4, 1, 1, 1)
            uvw = (col[:, :, 0] * self.xs.view(1, hb, 1) + col[:, :, 1] * self.ys.view(1, 1, wb)) \
                + (col[:, :, 2] * self.heights.view(j, 1, 1) + col[:, :, 3])  # (B, 3, J, Hb, Wb)
            depth = uvw[:, 2]
            safe = torch.where(depth.abs() < 1e-6, 1e-6, depth)
            w_r = w[:, r]  # (B, 1, Hb, Wb)
            pixels = uvw[:, :2] * (w_r / safe)[:, None]  # (B, 2, J, Hb, Wb), weighted
            if blended_pixels is None:
                blended_pixels, blended_depth = pixels, depth * w_r
            else:
                blended_pixels = blended_pixels + pixels
                blended_depth = blended_depth + depth * w_r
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
        u, v = pixels[:, 0], pixels[:, 1]  # (B, J, Hb, Wb)
        valid = (depth > _MIN_DEPTH_M) & (u >= 0) & (u <= width) & (v >= 0) & (v <= height)
        grid = torch.stack([2 * u / width - 1, 2 * v / height - 1], dim=-1)
        grid = torch.where(valid[..., None], grid, torch.full_like(grid, -2.0))  # far outside: zeros, no NaN
        hb, wb = self.bev_shape
        # Heights outermost: grid_sample then writes J contiguous planes, summed without a strided reduction.
        grid = grid.view(b, self.num_heights, hb * wb, 2).to(features.dtype)
        sampled = F.grid_sample(features.contiguous(), grid, mode="bilinear", padding_mode="zeros",
                                align_corners=False)  # (B, C, J, Hb*Wb)
        # Invalid points sample zeros already (grid far outside), so the validity weight only normalises.
        valid_count = valid.view(b, 1, self.num_heights, hb * wb).to(features.dtype).sum(2)
        bev = sampled.sum(2) / (valid_count + 1e-6)
        return bev.view(b, -1, hb, wb), weights

"""CenterPoint-style dense BEV detection: class heatmaps and per-cell box regression.

Regression channels per cell: ``dx, dy`` (centre inside the cell, in cells), ``z`` (m), ``log w, log h,
log l`` (m), ``sin yaw, cos yaw``. Targets are Gaussian peaks at the cells holding box centres; the loss
is the Gaussian focal loss of CornerNet/CenterPoint plus L1 at the peaks. Decoding keeps 3x3 local maxima,
takes the top scores and removes overlaps with an exact rotated-BEV-IoU NMS.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from reco.evaluation.iou import rotated_bev_iou_pairs

__all__ = ["CenterHead", "build_targets", "focal_loss", "decode_detections", "detection_candidates",
           "select_detections", "rotated_nms", "REG_CHANNELS"]

REG_CHANNELS = 8


def _conv(in_ch: int, out_ch: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, padding=1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU(inplace=True))


class CenterHead(nn.Module):
    def __init__(self, in_channels: int, num_classes: int, mid_channels: int = 32):
        super().__init__()
        self.shared = _conv(in_channels, mid_channels)
        self.heatmap = nn.Sequential(_conv(mid_channels, mid_channels), nn.Conv2d(mid_channels, num_classes, 1))
        self.regression = nn.Sequential(_conv(mid_channels, mid_channels), nn.Conv2d(mid_channels, REG_CHANNELS, 1))
        nn.init.constant_(self.heatmap[-1].bias, -2.19)  # prior probability 0.1, as in CenterNet

    def forward(self, bev: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = self.shared(bev)
        return self.heatmap(x), self.regression(x)


def _gaussian_radius(length_cells: float, width_cells: float, min_overlap: float = 0.1) -> float:
    """CenterNet's radius such that a box displaced within it keeps IoU >= min_overlap with the truth."""
    h, w = length_cells, width_cells
    b1, c1 = h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + math.sqrt(b1**2 - 4 * c1)) / 2
    b2, c2 = 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + math.sqrt(b2**2 - 16 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + math.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return min(r1, r2, r3)


def build_targets(boxes_list, classes_list, class_names, bev_x_m, bev_y_m, cell_m, bev_shape, max_objects=128):
    """Dense targets for a batch.

    Args:
        boxes_list: per sample (N_i, 7) numpy boxes in the ego frame. classes_list: per sample (N_i,) names.

    Returns:
        dict of tensors: heatmap (B, C, Hb, Wb), index (B, M) flat cell index, regression (B, M, 8), mask (B, M).
    """
    hb, wb = bev_shape
    b = len(boxes_list)
    heat = np.zeros((b, len(class_names), hb, wb), np.float32)
    index = np.zeros((b, max_objects), np.int64)
    reg = np.zeros((b, max_objects, REG_CHANNELS), np.float32)
    mask = np.zeros((b, max_objects), np.float32)
    lookup = {c: i for i, c in enumerate(class_names)}
    rows = np.arange(hb)[:, None]
    cols = np.arange(wb)[None, :]
    for s, (boxes, classes) in enumerate(zip(boxes_list, classes_list)):
        m = 0
        for box, cls in zip(boxes, classes):
            if cls not in lookup or m >= max_objects:
                continue
            x, y, z, w, h, l, yaw = box
            fx, fy = (x - bev_x_m[0]) / cell_m, (y - bev_y_m[0]) / cell_m
            i, j = int(math.floor(fx)), int(math.floor(fy))
            if not (0 <= i < hb and 0 <= j < wb):
                continue
            radius = max(1.0, _gaussian_radius(l / cell_m, w / cell_m))
            sigma = (2 * radius + 1) / 6
            r = int(math.ceil(radius))
            i0, i1, j0, j1 = max(0, i - r), min(hb, i + r + 1), max(0, j - r), min(wb, j + r + 1)
            g = np.exp(-((rows[i0:i1] - i) ** 2 + (cols[:, j0:j1] - j) ** 2) / (2 * sigma**2))
            c = lookup[cls]
            np.maximum(heat[s, c, i0:i1, j0:j1], g, out=heat[s, c, i0:i1, j0:j1])
            index[s, m] = i * wb + j
            reg[s, m] = [fx - i, fy - j, z, math.log(w), math.log(h), math.log(l), math.sin(yaw), math.cos(yaw)]
            mask[s, m] = 1.0
            m += 1
    return {"heatmap": torch.from_numpy(heat), "index": torch.from_numpy(index), "regression": torch.from_numpy(reg),
            "mask": torch.from_numpy(mask)}


def local_normaliser(count: torch.Tensor) -> torch.Tensor:
    """The divisor of a summed loss: the batch's own count, at least 1 (see :func:`focal_loss`)."""
    return count.clamp(min=1.0)


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0,
               normaliser=local_normaliser) -> torch.Tensor:
    """Gaussian focal loss (CornerNet), summed and divided by ``normaliser(number of peaks)``.

    ``normaliser`` maps the batch's count (a 0-d float tensor) to the divisor; the default is the count itself
    (at least 1). Data-parallel training passes one that all-reduces the count over the processes (divided by
    the world size), so that the averaged gradient is that of the joined batch (see reco.distributed).
    """
    prob = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1.0 - pos
    pos_loss = -torch.log(prob) * (1 - prob) ** alpha * pos
    neg_loss = -torch.log(1 - prob) * prob**alpha * (1 - target) ** beta * neg
    return (pos_loss.sum() + neg_loss.sum()) / normaliser(pos.sum().detach())


def regression_loss(regression: torch.Tensor, targets: dict, normaliser=local_normaliser) -> torch.Tensor:
    """L1 between predicted and target regression at the centre cells, summed and divided by
    ``normaliser(centre cells x channels)`` (see :func:`focal_loss`)."""
    b, ch = regression.shape[:2]
    flat = regression.view(b, ch, -1).transpose(1, 2)  # (B, cells, 8)
    pred = flat.gather(1, targets["index"][..., None].expand(-1, -1, ch))
    mask = targets["mask"][..., None]
    return (F.l1_loss(pred, targets["regression"], reduction="none") * mask).sum() / normaliser((mask.sum() * ch).detach())


def rotated_nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float,
                classes: np.ndarray | None = None) -> np.ndarray:
    """Greedy rotated-BEV NMS within each class: indices of ``boxes`` (N, 7) kept, highest score first (ties:
    lower class, then lower index; bfloat16 heads tie often)."""
    order = np.lexsort((np.arange(len(scores)), np.zeros(len(scores)) if classes is None else classes, -scores))
    if len(order) == 0:
        return np.zeros(0, np.int64)
    ranked = boxes[order]
    # Rectangles whose circumscribed circles do not meet cannot overlap: only boxes with such a neighbour of
    # their class are compared exactly (in a frame of scattered vehicles, none).
    radius = 0.5 * np.hypot(ranked[:, 3], ranked[:, 5])
    gap = np.hypot(ranked[:, None, 0] - ranked[None, :, 0], ranked[:, None, 1] - ranked[None, :, 1])
    near = gap < radius[:, None] + radius[None, :]
    if classes is not None:
        ranked_classes = np.asarray(classes)[order]
        near &= ranked_classes[:, None] == ranked_classes[None, :]
    # Greedy suppression only looks from a box to the lower-ranked ones: one IoU per near pair i < j.
    first, second = np.nonzero(np.triu(near, 1))
    if len(first) == 0:
        return order.astype(np.int64)
    overlaps = np.zeros((len(order), len(order)), bool)
    overlaps[first, second] = rotated_bev_iou_pairs(ranked[first], ranked[second]) > iou_threshold
    keep = []
    suppressed = np.zeros(len(order), bool)
    for a in range(len(order)):
        if suppressed[a]:
            continue
        keep.append(order[a])
        suppressed |= overlaps[a]
    return np.array(keep, np.int64)


def detection_candidates(heatmap: torch.Tensor, regression: torch.Tensor, bev_x_m, bev_y_m, cell_m,
                         max_detections: int = 100, score_threshold: float = 0.1
                         ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per sample, the heatmap peaks above ``score_threshold`` before NMS: ``boxes`` (N, 7) ego frame, float64,
    ``scores`` (N,) and class indices (N,). Tensor work only, batched (see :func:`select_detections`)."""
    b, c, hb, wb = heatmap.shape
    prob = torch.sigmoid(heatmap)
    peaks = prob * (F.max_pool2d(prob, 3, 1, 1) == prob)
    scores, flat = peaks.view(b, -1).topk(min(max_detections, c * hb * wb))  # (B, k)
    cell = flat % (hb * wb)
    i, j = (cell // wb).float(), (cell % wb).float()
    reg = regression.reshape(b, REG_CHANNELS, -1).gather(2, cell[:, None, :].expand(-1, REG_CHANNELS, -1))
    x = bev_x_m[0] + (i + reg[:, 0]) * cell_m
    y = bev_y_m[0] + (j + reg[:, 1]) * cell_m
    size = torch.exp(reg[:, 3:6].clamp(-5, 5))
    yaw = torch.atan2(reg[:, 6], reg[:, 7])
    boxes = torch.stack([x, y, reg[:, 2], size[:, 0], size[:, 1], size[:, 2], yaw], 2).numpy().astype(np.float64)
    scores_np = scores.numpy().astype(np.float64)
    classes = (flat // (hb * wb)).numpy()
    keep = scores.numpy() >= score_threshold
    return [(boxes[s][keep[s]], scores_np[s][keep[s]], classes[s][keep[s]]) for s in range(b)]


def select_detections(candidates: list[tuple[np.ndarray, np.ndarray, np.ndarray]], class_names,
                      nms_iou: float = 0.1) -> list[dict]:
    """Per sample of :func:`detection_candidates`: ``boxes_3d`` (N, 7) ego frame, ``scores`` (N,), ``classes``
    (N,) names, after rotated-BEV NMS within each class (NumPy only)."""
    out = []
    for boxes, scores, classes in candidates:
        kept = rotated_nms(boxes, scores, nms_iou, classes)
        out.append({"boxes_3d": boxes[kept].reshape(-1, 7), "scores": scores[kept],
                    "classes": np.array([class_names[q] for q in classes[kept]], dtype=object)})
    return out


def decode_detections(heatmap: torch.Tensor, regression: torch.Tensor, class_names, bev_x_m, bev_y_m, cell_m,
                      max_detections: int = 100, score_threshold: float = 0.1, nms_iou: float = 0.1) -> list[dict]:
    """Per sample: ``boxes_3d`` (N, 7) ego frame, ``scores`` (N,), ``classes`` (N,) names."""
    return select_detections(detection_candidates(heatmap, regression, bev_x_m, bev_y_m, cell_m, max_detections,
                                                  score_threshold), class_names, nms_iou)

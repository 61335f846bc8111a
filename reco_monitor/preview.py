"""Preview pictures of the synthetic world with the annotations drawn, for a person to look at."""

from __future__ import annotations

import numpy as np
import torch

from reco import geometry
from reco.data.synthetic import SyntheticWorld
from reco.sample import Sample
from reco.visualize import draw_boxes_2d, draw_boxes_3d

__all__ = ["annotated_image", "render_previews"]


def annotated_image(sample: Sample, draw_2d: bool = True) -> np.ndarray:
    """The sample's image with its 3D boxes projected through the pose that took the image.

    For a perturbed sample (``offset_true`` set) the boxes are drawn with the true pose, so they sit on
    the objects; drawing them with ``T_nominal`` would show the calibration error instead.
    """
    T = sample.T_nominal
    if sample.offset_true is not None:
        T = geometry.apply_offset(torch.from_numpy(T), torch.from_numpy(sample.offset_true)).numpy()
    out = draw_boxes_2d(sample.image, sample.boxes_2d, color=(235, 235, 235)) if draw_2d else sample.image
    return draw_boxes_3d(out, sample.boxes_3d, sample.K, T, sample.classes)


def render_previews(
    site: str, seed: int, count: int, image_size: tuple[int, int], interval_s: float = 2.0,
    offset_display: np.ndarray | None = None,
) -> list[tuple[Sample, np.ndarray]]:
    """``count`` frames ``interval_s`` apart, each with its annotated picture.

    Args:
        offset_display: optional (6,) offset in degrees / metres applied to the true pose.
    """
    world = SyntheticWorld(site, image_size=image_size, seed=seed)
    offset = None
    if offset_display is not None:
        offset = geometry.offset_from_display(torch.as_tensor(offset_display, dtype=torch.float64)).numpy()
    out = []
    for i in range(count):
        sample = world.render(i * interval_s, offset)
        out.append((sample, annotated_image(sample)))
    return out

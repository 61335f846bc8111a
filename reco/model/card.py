"""A checkpoint's measured absolute error: what its offsets can say about a camera's calibration on their own.

The model estimates how far the camera that took an image has moved from the extrinsic it is handed. Over a
log the frames' estimates average out traffic, but not the model's error for that camera and scene, which
stays the same from frame to frame. The card holds that error, per axis, measured on held-out cameras whose
true offset is known: the bias (median over cameras of the log-level error) and the spread (RMS about the
bias), separately for the sites the model was trained on (matched by the camera's height, depression and
focal length) and for other sites. It is JSON beside the checkpoint (``<name>.card.json``): data, never code.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["CARD_FORMAT", "CameraFingerprint", "ImageAppearance", "DomainMatch", "card_path", "load_card", "save_card",
           "domain_for"]

CARD_FORMAT = "reco-error-card"
#: How close a camera's geometry must be to a training site's to be judged with that site's error.
MATCH_HEIGHT_M = 0.3
MATCH_DEPRESSION_DEG = 1.5
MATCH_FOCAL_FRACTION = 0.03
#: The project's ego frame has x along the camera's heading, and every measured camera had that heading: a
#: calibration whose optical axis points elsewhere in its ego frame is outside what any card measured.
MATCH_HEADING_DEG = 1.5
#: Focal lengths are compared at this image width (the synthetic world's full size).
REFERENCE_WIDTH_PX = 1920
#: How far (a fraction of the value) a log's image statistics may lie outside the range a card's domain
#: measured and still be judged with that domain's error: traffic alone moves them by a few per cent.
MATCH_APPEARANCE_FRACTION = 0.05


@dataclass(frozen=True)
class CameraFingerprint:
    """What identifies a camera installation's geometry: height above ground (m), depression of the optical
    axis below the horizon (deg), focal length at :data:`REFERENCE_WIDTH_PX` pixels wide, and the heading of
    the optical axis in the ego frame (deg from ego x, left positive)."""

    height_m: float
    depression_deg: float
    focal_px: float
    heading_deg: float = 0.0

    @classmethod
    def of(cls, K: np.ndarray, T: np.ndarray, image_size: tuple[int, int]) -> "CameraFingerprint":
        """From intrinsics ``K`` (3, 3) at ``image_size`` (width, height) and the ego -> camera ``T`` (4, 4)."""
        K, T = np.asarray(K, np.float64), np.asarray(T, np.float64)
        centre = -T[:3, :3].T @ T[:3, 3]
        axis = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])  # optical axis in the ego frame
        depression = math.degrees(math.asin(float(np.clip(-axis[2], -1.0, 1.0))))
        heading = math.degrees(math.atan2(float(axis[1]), float(axis[0])))
        return cls(float(centre[2]), depression, float(K[0, 0]) * REFERENCE_WIDTH_PX / float(image_size[0]),
                   heading)

    def describe(self) -> str:
        return (f"height {self.height_m:.2f} m, depression {self.depression_deg:.1f} deg, focal "
                f"{self.focal_px:.0f} px at {REFERENCE_WIDTH_PX} wide, heading {self.heading_deg:+.1f} deg")

    def matches(self, other: "CameraFingerprint") -> bool:
        return (abs(self.height_m - other.height_m) <= MATCH_HEIGHT_M
                and abs(self.depression_deg - other.depression_deg) <= MATCH_DEPRESSION_DEG
                and abs(self.focal_px - other.focal_px) <= MATCH_FOCAL_FRACTION * other.focal_px
                and abs(self.heading_deg - other.heading_deg) <= MATCH_HEADING_DEG)

    def within(self, covers: dict[str, list[float]]) -> bool:
        """Inside the ranges a card's domain measured (``{"height_m": [lo, hi], ...}``; heading within
        :data:`MATCH_HEADING_DEG` of the range)."""
        for name, (lo, hi) in covers.items():
            value = getattr(self, name)
            margin = MATCH_HEADING_DEG if name == "heading_deg" else 0.0
            if not lo - margin <= value <= hi + margin:
                return False
        return True


@dataclass(frozen=True)
class ImageAppearance:
    """What a camera's images look like, in the statistics the model's error depends on: mean luma (0-1, Rec.
    601 weights) and the white balance as mean red / mean green and mean blue / mean green. The bundled model
    was trained at one lighting; its absolute error under other light (a warm sunset, a wet road, dusk) was not
    measured, so a card records the range of these its held-out cameras spanned."""

    luma: float
    red_over_green: float
    blue_over_green: float

    #: The statistics' names, in the card's ``appearance`` ranges.
    NAMES = ("luma", "red_over_green", "blue_over_green")

    @classmethod
    def of(cls, images: np.ndarray, stride: int = 4) -> "ImageAppearance":
        """From RGB uint8 images (H, W, 3) or (N, H, W, 3), every ``stride``-th pixel per side (speed); over N
        images, the median of each image's statistics."""
        images = np.asarray(images)
        if images.ndim == 3:
            images = images[None]
        if images.ndim != 4 or images.shape[-1] != 3:
            raise ValueError(f"images must be (H, W, 3) or (N, H, W, 3) RGB, got shape {images.shape}")
        return cls.median_of(np.stack([cls.mean_rgb(image, stride) for image in images]))

    @staticmethod
    def mean_rgb(image: np.ndarray, stride: int = 4) -> np.ndarray:
        """(3,) mean R, G, B (0-255) of one (H, W, 3) image over every ``stride``-th pixel per side."""
        return np.asarray(image)[::stride, ::stride].reshape(-1, 3).mean(axis=0, dtype=np.float64)

    @classmethod
    def median_of(cls, rgb_means: np.ndarray) -> "ImageAppearance":
        """From per-image mean R, G, B (N, 3) on a 0-255 scale: the median of each image's statistics."""
        rgb = np.asarray(rgb_means, np.float64).reshape(-1, 3)
        green = np.maximum(rgb[:, 1], 1e-6)
        luma = (0.299 * rgb[:, 0] + 0.587 * rgb[:, 1] + 0.114 * rgb[:, 2]) / 255.0
        return cls(float(np.median(luma)), float(np.median(rgb[:, 0] / green)), float(np.median(rgb[:, 2] / green)))

    def describe(self) -> str:
        return f"luma {self.luma:.2f}, R/G {self.red_over_green:.2f}, B/G {self.blue_over_green:.2f}"

    def outside(self, ranges: dict[str, list[float]]) -> list[str]:
        """The statistics outside ``ranges`` (``{"luma": [lo, hi], ...}``) by more than
        :data:`MATCH_APPEARANCE_FRACTION` of their value."""
        out = []
        for name in self.NAMES:
            if name not in ranges:
                continue
            lo, hi = ranges[name]
            value = getattr(self, name)
            margin = MATCH_APPEARANCE_FRACTION * abs(value)
            if not lo - margin <= value <= hi + margin:
                out.append(name)
        return out


@dataclass(frozen=True)
class DomainMatch:
    """The card's domain that judges a camera (``name`` and ``domain``), or None with the ``reason``."""

    name: str | None
    domain: dict[str, Any] | None
    reason: str | None = None


def card_path(checkpoint: Path) -> Path:
    """``reco/checkpoints/default.pt`` -> ``reco/checkpoints/default.card.json``."""
    checkpoint = Path(checkpoint)
    return checkpoint.with_name(checkpoint.stem + ".card.json")


def save_card(path: Path, card: dict[str, Any]) -> None:
    path = Path(path)
    path.write_text(json.dumps({"format": CARD_FORMAT, **card}, indent=2) + "\n", encoding="utf-8")


def load_card(path: Path) -> dict[str, Any] | None:
    """The card at ``path``, or None when there is none or it is not one (a check then has no error model)."""
    path = Path(path)
    try:
        card = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(card, dict) or card.get("format") != CARD_FORMAT or not isinstance(card.get("domains"), dict):
        return None
    return card


def domain_for(card: dict[str, Any] | None, K: np.ndarray, T: np.ndarray,
               image_size: tuple[int, int], appearance: ImageAppearance | None = None) -> DomainMatch:
    """The card's domain that applies to this camera: a training site it matches, else ``other_sites`` when
    the camera is inside the ranges that domain measured; none (with the reason) otherwise or without a card.
    With the camera's ``appearance``, a domain that recorded the appearance of its held-out images applies only
    to images that look like them (a card without that record judges any image, as before)."""
    if card is None:
        return DomainMatch(None, None, "no error card for this checkpoint (reco card makes one)")
    fingerprint = CameraFingerprint.of(K, T, image_size)
    domains = card["domains"]
    match = None
    for name, domain in domains.items():
        for site in domain.get("sites", []):
            if fingerprint.matches(CameraFingerprint(site["height_m"], site["depression_deg"], site["focal_px"],
                                                     site.get("heading_deg", 0.0))):
                match = DomainMatch(name, domain)
                break
        if match is not None:
            break
    other = domains.get("other_sites")
    if match is None and other is not None and fingerprint.within(other.get("covers", {})):
        match = DomainMatch("other_sites", other)
    if match is None:
        return DomainMatch(None, None, f"the camera's geometry ({fingerprint.describe()}) is outside what the "
                                       "model's error card measured")
    ranges = match.domain.get("appearance")
    if appearance is not None and isinstance(ranges, dict) and appearance.outside(ranges):
        measured = ", ".join(f"{n} {lo:.2f}-{hi:.2f}" for n, (lo, hi) in ranges.items())
        return DomainMatch(None, None, f"the images' appearance ({appearance.describe()}) is outside what the "
                                       f"model's error card measured ({measured}): its error under this light "
                                       "is unknown")
    return match

"""Training and validation frames for the model, and the calibration-error batches drawn from them.

Synthetic frames are rendered once into an in-memory cache (saved beside the run so a resumed run does not
render again) at the network's input size. Each frame's image is taken at a true pose ``T_true`` around its
site's nominal ``T_site``. Two ways to hand the model a calibration (``make_batch``'s ``given``):

* ``"error"`` (the paper's protocol, used by evaluation): a fresh calibration error ``d`` is sampled and the
  model is handed ``remove_offset(T_true, d)``: the image stays, only the extrinsic changes, the target is ``d``.
* ``"independent"`` (training the monitor's model): the calibration ``apply_offset(T_site, c)`` is drawn
  independently of the image pose, and the target is the offset from it to ``T_true``. When the image pose
  spread is narrow, the "error" protocol lets a network read ``d`` off the given extrinsic alone (the true
  poses cluster around the site's), which a monitor with one fixed calibration cannot use: its image moves,
  its calibration does not. Rendering with a wide pose spread and an independent calibration closes that
  shortcut: the target can only be met by reading the pose from the image.

Sites mix the bundled installations with random ones, so the network must read the pose from the image
rather than memorise one site.

``data.sites`` (:func:`site_for_frame`): ``random``, ``bundled``, ``mixed`` or a comma-separated list of site names
(``<name>-sloped`` for a bundled site's sloped sibling), optionally followed by ``+sloped`` (every site on
sloped ground: a profile drawn per site, ``reco.data.ground.random_ground_profile``) or ``+sloped:SHARE`` (that
share of the sites, 0-1). A sloped site keeps its flat sibling's texture, buildings and traffic, and every other
draw (times, poses) is the same: ``bundled+sloped`` renders the frames of ``bundled`` on sloped ground.
"""

from __future__ import annotations

import zipfile
import zlib

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from reco import geometry
from reco.data.ground import random_ground_profile
from reco.data.synthetic import SITES, Site, SyntheticWorld, bundled_site, random_site, sloped_variant
from reco.model.config import DataConfig, PerturbConfig
from reco.perturb import calibration_error, sample_offsets
from reco.sample import Sample

__all__ = ["FrameCache", "render_synthetic_frames", "load_or_render", "Frame", "FrameBatch", "collate_frames",
           "frames_of", "Batch", "perturb_batch", "make_batch", "site_for_frame", "parse_sites", "SLOPED_TAG"]

_FRAMES_PER_RANDOM_SITE = 10
_BUNDLED_SHARE = 0.3
_PROFILE_STREAM = 0x5107E  # the sloped profiles' own rng stream (the site draws are untouched)

#: ``data.sites`` suffix that puts the sites on sloped ground (``+sloped`` or ``+sloped:SHARE``).
SLOPED_TAG = "+sloped"


@dataclass
class FrameCache:
    """Frames at the network size: images (N, H, W, 3) uint8, K (N, 3, 3), T_true (N, 4, 4) (the pose the image
    was taken at), annotations, and T_site (N, 4, 4) (the site's nominal calibration; T_true when unknown)."""

    images: np.ndarray
    K: np.ndarray
    T_true: np.ndarray
    boxes_3d: list[np.ndarray]
    classes: list[np.ndarray]
    boxes_2d: list[np.ndarray]
    truncation: list[np.ndarray]
    occlusion: list[np.ndarray]
    T_site: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.T_site is None:
            self.T_site = self.T_true

    def __len__(self) -> int:
        return len(self.images)

    def save(self, path: Path) -> None:
        tmp = path.with_suffix(".tmp.npz")
        counts = np.array([len(b) for b in self.boxes_3d])
        np.savez(tmp, images=self.images, K=self.K, T_true=self.T_true, T_site=self.T_site, counts=counts,
                 boxes_3d=np.concatenate(self.boxes_3d + [np.zeros((0, 7))]),
                 classes=np.concatenate([c.astype(str) for c in self.classes] + [np.zeros(0, str)]),
                 boxes_2d=np.concatenate(self.boxes_2d + [np.zeros((0, 4))]),
                 truncation=np.concatenate(self.truncation + [np.zeros(0)]),
                 occlusion=np.concatenate(self.occlusion + [np.zeros(0, np.int64)]))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> "FrameCache":
        with np.load(path, allow_pickle=False) as z:
            splits = np.cumsum(z["counts"])[:-1]
            return cls(z["images"], z["K"], z["T_true"], np.split(z["boxes_3d"], splits),
                       [c.astype(object) for c in np.split(z["classes"], splits)], np.split(z["boxes_2d"], splits),
                       np.split(z["truncation"], splits), np.split(z["occlusion"], splits),
                       z["T_site"] if "T_site" in z.files else None)

    @classmethod
    def from_samples(cls, samples: list[Sample], T_true: list[np.ndarray]) -> "FrameCache":
        return cls(np.stack([s.image for s in samples]), np.stack([s.K for s in samples]), np.stack(T_true),
                   [s.boxes_3d for s in samples], [s.classes for s in samples], [s.boxes_2d for s in samples],
                   [s.truncation for s in samples], [s.occlusion for s in samples],
                   np.stack([s.T_nominal for s in samples]))


def parse_sites(sites: str) -> tuple[str, float]:
    """``data.sites`` -> (the site selection without its sloped suffix, the share of sites on sloped ground 0-1)."""
    base, tag, share = sites.partition(SLOPED_TAG)
    if not tag:
        return sites, 0.0
    if not base:
        raise ValueError(f"data.sites {sites!r}: {SLOPED_TAG} follows a site selection, e.g. bundled{SLOPED_TAG}")
    if not share:
        return base, 1.0
    try:
        value = float(share.removeprefix(":")) if share.startswith(":") else float("nan")
    except ValueError:
        value = float("nan")
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"data.sites {sites!r}: after {SLOPED_TAG} give nothing or :SHARE with 0 <= SHARE <= 1")
    return base, value


def site_for_frame(index: int, seed: int, sites: str) -> Site:
    """The site of frame ``index`` of a synthetic split rendered with ``seed`` and ``data.sites`` = ``sites``
    (see the module doc). A sloped site's profile is drawn from its own stream keyed by (seed, site name): per
    site, the same for every frame of it."""
    base, share = parse_sites(sites)
    site = _site_for(index, seed, base)
    if share <= 0.0 or site.ground is not None:
        return site
    rng = np.random.default_rng((seed, zlib.crc32(site.name.encode()), _PROFILE_STREAM))
    if share < 1.0 and rng.random() >= share:
        return site
    profile = random_ground_profile(rng, site.height_m, site.road_offset_m, site.road_half_width_m)
    return sloped_variant(site, profile)


def _site_for(index: int, seed: int, sites: str):
    if sites == "bundled":
        names = list(SITES)
        return SITES[names[index % len(names)]]
    if sites not in ("random", "mixed"):
        names = [n.strip() for n in sites.split(",")]
        found = []
        for n in names:
            try:
                found.append(bundled_site(n))
            except ValueError:
                found.append(None)
        unknown = [n for n, f in zip(names, found) if f is None]
        if unknown:
            raise ValueError(f"data.sites: unknown site(s) {unknown}; bundled: {', '.join(SITES)} (and their "
                             "-sloped variants)")
        return found[index % len(found)]
    group = index // _FRAMES_PER_RANDOM_SITE
    if sites == "mixed" and (group * 0.618034) % 1.0 < _BUNDLED_SHARE:
        names = list(SITES)
        return SITES[names[group % len(names)]]
    return random_site(np.random.default_rng((seed, group)), name=f"random-{seed}-{group}")


def render_synthetic_frames(cfg: DataConfig, count: int, image_size: tuple[int, int], seed: int,
                            progress: Callable[[int, int], None] | None = None,
                            pose_spread: PerturbConfig | None = None) -> FrameCache:
    """``count`` frames of the synthetic world at ``image_size`` with true-pose jitter (see module doc).

    The true pose is drawn from ``pose_spread`` when given, else N(0, ``cfg.pose_jitter_deg/_m``) per axis.
    """
    rng = np.random.default_rng((seed, 1))
    samples, poses = [], []
    world = None
    parse_sites(cfg.sites)  # a bad selection fails before anything renders
    for i in range(count):
        site = site_for_frame(i, seed, cfg.sites)
        traffic_seed = int(seed * 100_003 + i // _FRAMES_PER_RANDOM_SITE)
        if world is None or world.site != site or world.seed != traffic_seed:
            world = SyntheticWorld(site, image_size=image_size, seed=traffic_seed)
        if pose_spread is not None:
            jitter = sample_offsets(rng, pose_spread, 1)[0]
        else:
            jitter = np.concatenate([np.radians(rng.normal(0, cfg.pose_jitter_deg, 3)),
                                     rng.normal(0, cfg.pose_jitter_m, 3)])
        sample = world.render(float(rng.uniform(0, 600)), jitter)
        samples.append(sample)
        poses.append(geometry.apply_offset(torch.from_numpy(sample.T_nominal), torch.from_numpy(jitter)).numpy())
        if progress:
            progress(i + 1, count)
    return FrameCache.from_samples(samples, poses)


def load_or_render(path: Path, cfg: DataConfig, count: int, image_size, seed: int, progress=None,
                   pose_spread: PerturbConfig | None = None) -> FrameCache:
    """The cached frames at ``path`` if they match, else render them (and save them there). A cache that is
    not one (damaged, or holding anything but plain arrays: it is never unpickled) is rendered again."""
    if path.exists():
        try:
            cache = FrameCache.load(path)
        except (ValueError, KeyError, OSError, zipfile.BadZipFile, EOFError):
            cache = None
        if cache is not None and len(cache) == count and cache.images.shape[2] == image_size[0] and cache.images.shape[1] == image_size[1]:
            return cache
    cache = render_synthetic_frames(cfg, count, image_size, seed, progress, pose_spread)
    path.parent.mkdir(parents=True, exist_ok=True)
    cache.save(path)
    return cache


@dataclass
class Frame:
    """One training frame at the network size, as a frame source hands it to the batcher.

    image (H, W, 3) uint8; K (3, 3) pixels at that size; T_true (4, 4) ego->camera pose the image was taken at;
    T_site (4, 4) the site's nominal calibration (T_true when unknown, as for a data set's frames);
    annotations as in :class:`reco.sample.Sample`.
    """

    image: np.ndarray
    K: np.ndarray
    T_true: np.ndarray
    T_site: np.ndarray
    boxes_3d: np.ndarray
    classes: np.ndarray
    boxes_2d: np.ndarray
    truncation: np.ndarray
    occlusion: np.ndarray

    @classmethod
    def of_sample(cls, sample: Sample) -> "Frame":
        """A data set's sample (already at the network size): its calibration is taken as the truth."""
        return cls(sample.image, sample.K, sample.T_nominal, sample.T_nominal, sample.boxes_3d, sample.classes,
                   sample.boxes_2d, sample.truncation, sample.occlusion)


def frames_of(cache: FrameCache, index: int) -> Frame:
    """Frame ``index`` of an in-memory cache."""
    return Frame(cache.images[index], cache.K[index], cache.T_true[index], cache.T_site[index],
                 cache.boxes_3d[index], cache.classes[index], cache.boxes_2d[index], cache.truncation[index],
                 cache.occlusion[index])


@dataclass
class FrameBatch:
    """Frames stacked for one step (before a calibration is drawn): images (B, H, W, 3) uint8, K (B, 3, 3)
    float64, T_true and T_site (B, 4, 4) float64, annotations per frame."""

    images: torch.Tensor
    K: torch.Tensor
    T_true: torch.Tensor
    T_site: torch.Tensor
    boxes_3d: list[np.ndarray]
    classes: list[np.ndarray]
    boxes_2d: list[np.ndarray]
    truncation: list[np.ndarray]
    occlusion: list[np.ndarray]

    def __len__(self) -> int:
        return len(self.images)

    def pin_memory(self) -> "FrameBatch":
        """Page-locked images (the DataLoader calls this with ``pin_memory=True``), for asynchronous copies."""
        self.images = self.images.pin_memory()
        return self


def collate_frames(frames: list[Frame]) -> FrameBatch:
    """Stack frames into a :class:`FrameBatch` (the DataLoader's ``collate_fn``; runs in its workers)."""
    return FrameBatch(
        images=torch.from_numpy(np.stack([f.image for f in frames])),
        K=torch.from_numpy(np.stack([f.K for f in frames]).astype(np.float64)),
        T_true=torch.from_numpy(np.stack([f.T_true for f in frames]).astype(np.float64)),
        T_site=torch.from_numpy(np.stack([f.T_site for f in frames]).astype(np.float64)),
        boxes_3d=[f.boxes_3d for f in frames], classes=[f.classes for f in frames],
        boxes_2d=[f.boxes_2d for f in frames], truncation=[f.truncation for f in frames],
        occlusion=[f.occlusion for f in frames])


@dataclass
class Batch:
    images: torch.Tensor  # (B, H, W, 3) uint8
    K: torch.Tensor  # (B, 3, 3)
    T_given: torch.Tensor  # (B, 4, 4) the (wrong) calibration handed to the model
    offset_true: torch.Tensor  # (B, 6) rad/m: what the model should predict
    boxes_3d: list[np.ndarray]
    classes: list[np.ndarray]
    boxes_2d: list[np.ndarray]
    truncation: list[np.ndarray]
    occlusion: list[np.ndarray]


def perturb_batch(frames: FrameBatch, perturb: PerturbConfig, rng: np.random.Generator,
                  offsets: np.ndarray | None = None, given: str = "error", given_scale: float = 1.0,
                  share: tuple[int, int] = (0, 1)) -> Batch:
    """Draw a calibration per frame of ``frames`` (see the module doc for ``given``) and hand back the batch.

    ``"error"``: calibration error ``d`` ~ ``perturb`` (or the given ``offsets`` (B, 6) rad/m), target ``d``.
    ``"independent"``: calibration ``apply_offset(T_site, c)``, ``c`` ~ ``perturb`` scaled by ``given_scale``,
    target the offset from it to ``T_true``.
    ``share = (rank, world_size)``: ``frames`` are share ``rank`` of a joined batch of ``world_size`` equal
    shares; the draw is made for the joined batch and this share's rows kept, so every process of a
    data-parallel run draws what one process training the joined batch would (and their rngs stay equal).
    """
    rank, world = share
    n = len(frames)
    rows = slice(rank * n, (rank + 1) * n)
    if given == "independent":
        c = sample_offsets(rng, perturb, n * world)[rows] * given_scale
        T_given = geometry.apply_offset(frames.T_site.double(), torch.from_numpy(c)).numpy()
        d = geometry.relative_offset(torch.from_numpy(T_given), frames.T_true.double()).numpy()
    elif given == "error":
        d = sample_offsets(rng, perturb, n * world)[rows] if offsets is None else np.asarray(offsets, np.float64)
        T_given = calibration_error(frames.T_true.numpy(), d)
    else:
        raise ValueError(f"given must be 'error' or 'independent', got {given!r}")
    return Batch(images=frames.images, K=frames.K.float(), T_given=torch.from_numpy(T_given).float(),
                 offset_true=torch.from_numpy(d).float(), boxes_3d=frames.boxes_3d, classes=frames.classes,
                 boxes_2d=frames.boxes_2d, truncation=frames.truncation, occlusion=frames.occlusion)


def make_batch(cache: FrameCache, indices: np.ndarray, perturb: PerturbConfig, rng: np.random.Generator,
               offsets: np.ndarray | None = None, given: str = "error", given_scale: float = 1.0) -> Batch:
    """A batch of the cache's frames ``indices`` with a fresh calibration per frame (:func:`perturb_batch`)."""
    frames = collate_frames([frames_of(cache, int(i)) for i in np.asarray(indices)])
    return perturb_batch(frames, perturb, rng, offsets, given, given_scale)

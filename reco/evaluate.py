"""Evaluation with the paper's protocol: AP|R40 per perturbation setting, offset estimation error, frames/s.

A setting draws one calibration error per frame, N(mean, sigma) on one axis (degrees or metres), or the
paper's pitch/roll setting (both N(1, 1.67) degrees). The image stays; the model gets the wrong extrinsic.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from reco.data.training import FrameCache, load_or_render, make_batch
from reco.evaluation.kitti import DEFAULT_AP_RULE, evaluate_detections
from reco.geometry import AXES, AXIS_UNITS
from reco.model.card import CameraFingerprint
from reco.model.config import Config, PerturbConfig
from reco.model.reco import RECO
from reco.perturb import PAPER_PITCH_ROLL, paper_setting
from reco.sample import resize_sample

__all__ = ["Setting", "evaluate", "validation_frames", "frames_from_source", "predict", "AbsoluteErrorConfig",
           "measure_absolute_error"]

_DEG = 180.0 / math.pi


@dataclass(frozen=True)
class Setting:
    perturb: str  # an axis name, "pitch-roll", or "none"
    mean: float
    sigma: float

    def spec(self) -> PerturbConfig:
        if self.perturb == "pitch-roll":
            return PAPER_PITCH_ROLL
        if self.perturb == "none":
            return PerturbConfig()
        return paper_setting(self.perturb, self.mean, self.sigma)


VAL_SEED_OFFSET = 1000  # the validation split of a config is rendered with data.seed + this


def validation_frames(cfg: Config, count: int | None = None, cache_dir: Path | None = None,
                      progress: Callable[[int, int], None] | None = None, seed: int | None = None,
                      sloped: bool = False) -> FrameCache:
    """The synthetic validation split: the training recipe with a disjoint seed (new traffic, new random sites).

    ``seed``: render with this seed instead of ``cfg.data.seed + VAL_SEED_OFFSET``, so that models trained
    on different seeds are compared on the same frames.
    ``sloped``: the same split with every site on sloped ground (``data.sites`` + ``+sloped``, a profile drawn
    per site; ``synthetic:val-sloped``): the same traffic, times and poses as the flat split, frame for frame.
    """
    if sloped:
        from reco.data.training import SLOPED_TAG, parse_sites

        base, _ = parse_sites(cfg.data.sites)
        cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, sites=base + SLOPED_TAG))
    count = count or cfg.data.val_frames
    size = tuple(cfg.model.image_size)
    seed = cfg.data.seed + VAL_SEED_OFFSET if seed is None else int(seed)
    cache_dir = Path(cache_dir or Path.home() / ".cache" / "reco-monitor")
    name = f"val-{cfg.data.sites}-{seed}-{count}-{size[0]}x{size[1]}-{cfg.data.pose_jitter_deg}-{cfg.data.pose_jitter_m}.npz"
    return load_or_render(cache_dir / name, cfg.data, count, size, seed, progress)


def frames_from_source(source: str, cfg: Config, limit: int | None = None, split: str = "auto") -> FrameCache:
    """Frames of a public data set (``dair:/root`` or ``rope3d:/root``) at the network size; its calibration is
    the truth.

    ``split``: "val" or "train" (the data set's own split, found as training finds it:
    reco.data.loader.open_source), "all" (every frame the loader lists) or "auto" (the val split when the
    data set has a split file, else every frame).
    """
    from reco.data.loader import DatasetFrames, SplitNotFound, open_source

    kind, _, root = source.partition(":")
    if kind not in ("dair", "rope3d"):
        raise ValueError(f"unknown data source {source!r}; use synthetic:val, dair:/path or rope3d:/path")
    size = tuple(cfg.model.image_size)
    frames = None
    if split != "all":
        try:
            frames = open_source(source, size, "val" if split == "auto" else split, cfg.data.split_file)
        except SplitNotFound:
            if split != "auto":
                raise
    if frames is None:
        if kind == "dair":
            from reco.data.dair import DairV2XI

            dataset = DairV2XI(root)
        else:
            from reco.data.rope3d import Rope3D

            dataset = Rope3D(root)
        frames = DatasetFrames(dataset, size)
    samples = [frames.dataset[i] for i in range(min(len(frames), limit or len(frames)))]
    samples = [resize_sample(s, size) for s in samples]
    return FrameCache.from_samples(samples, [s.T_nominal for s in samples])


@torch.inference_mode()
def predict(model: RECO, images_uint8: torch.Tensor, K: torch.Tensor, T: torch.Tensor, variant: str | None = None):
    """Detections (list of dicts), offsets (B, k, 6) rad/m and boundaries (B, k-1) m for one batch (CPU
    tensors; the inputs are moved to the model's device)."""
    device = model.mean.device
    out = model(model.preprocess(images_uint8.to(device)), K.to(device), T.to(device), variant)
    return model.decode(out), out.offsets.float().cpu(), out.boundaries.float().cpu()


def _offset_errors(estimates: np.ndarray, truth: np.ndarray) -> dict:
    """estimates (N, k, 6), truth (N, 6) rad/m -> {near|far: {yaw_deg: {median, p90}}} in degrees / metres."""
    regions = {"near": estimates[:, 0], "far": estimates[:, -1]}
    out = {}
    for name, est in regions.items():
        err = np.abs(est - truth)
        entry = {}
        for i, axis in enumerate(AXES):
            e = err[:, i] * (_DEG if AXIS_UNITS[axis] == "deg" else 1.0)
            entry[f"{axis}_{AXIS_UNITS[axis]}"] = {"median": float(np.median(e)), "p90": float(np.percentile(e, 90))}
        out[name] = entry
    return out


def evaluate(model: RECO, cfg: Config, frames: FrameCache, settings: list[Setting], variant: str | None = None,
             batch_size: int = 8, seed: int = 0, progress: Callable[[int, int], None] | None = None,
             ap_rule: str = DEFAULT_AP_RULE) -> list[dict]:
    """One result dict per setting (the ``settings`` entries of results.json).

    ``ap_rule``: how AP|R40 samples recall, ``"devkit"`` (the KITTI devkit's rule, that of the published
    numbers) or ``"exact-curve"``; see ``reco.evaluation.average_precision_r40``. Recorded in each result.
    """
    variant = variant or cfg.model.variant
    model.eval()
    results = []
    total = len(settings) * len(frames)
    done = 0
    for index, setting in enumerate(settings):
        rng = np.random.default_rng((seed, index))
        pairs, estimates, truths = [], [], []
        elapsed = 0.0
        for start in range(0, len(frames), batch_size):
            idx = np.arange(start, min(start + batch_size, len(frames)))
            batch = make_batch(frames, idx, setting.spec(), rng)
            t0 = time.perf_counter()
            detections, offsets, _ = predict(model, batch.images, batch.K, batch.T_given, variant)
            elapsed += time.perf_counter() - t0
            for j, det in enumerate(detections):
                gt = {"boxes_3d": batch.boxes_3d[j], "classes": batch.classes[j], "boxes_2d": batch.boxes_2d[j],
                      "truncation": batch.truncation[j], "occlusion": batch.occlusion[j]}
                pairs.append((gt, det))
            estimates.append(offsets.numpy())
            truths.append(batch.offset_true.numpy())
            done += len(idx)
            if progress:
                progress(done, total)
        est = np.concatenate(estimates).astype(np.float64)
        if variant == "none":
            est = np.zeros_like(est)
        elif variant == "global":
            est = est[:, :1]
        ap = evaluate_detections(pairs, classes=tuple(cfg.model.classes), ap_rule=ap_rule)
        results.append({
            "perturb": setting.perturb, "mean": setting.mean, "sigma": setting.sigma, "variant": variant,
            "frames": len(frames), "ap": ap, "ap_rule": ap_rule,
            "offset_error": _offset_errors(est, np.concatenate(truths).astype(np.float64)),
            "fps": len(frames) / elapsed if elapsed > 0 else float("nan"),
            "precision": model.precision,
        })
    return results


@dataclass(frozen=True)
class AbsoluteErrorConfig:
    """How :func:`measure_absolute_error` draws its held-out cameras.

    cameras: per domain (the training sites, other random sites). frames_per_camera: images of one camera at
    different times (traffic), whose median estimate is the camera's log-level reading. offset_sigma: the
    spread of the true offsets drawn per camera, display units (roll, pitch, yaw deg; tx, ty, tz m).
    """

    cameras: int = 40
    frames_per_camera: int = 10
    seed: int = 20261216
    offset_sigma: tuple[float, ...] = (1.0, 1.0, 1.5, 0.2, 0.2, 0.3)
    frame_spacing_s: float = 3.0


def _held_out_cameras(config: AbsoluteErrorConfig, size: tuple[int, int]) -> Iterator[tuple]:
    """The card's held-out cameras in order: (domain, world, truth (6,) deg / m, frames), frames rendered at the
    drawn offset; one seeded draw, so the error and the appearance of a card come from the same images."""
    from reco.data.synthetic import SITES, SyntheticWorld, random_site

    rng = np.random.default_rng(config.seed)
    sigma = np.asarray(config.offset_sigma, np.float64)
    bundled = list(SITES.values())
    for domain in ("training_sites", "other_sites"):
        for i in range(config.cameras):
            site = bundled[i % len(bundled)] if domain == "training_sites" else random_site(rng, f"held-out-{i}")
            world = SyntheticWorld(site, image_size=size, seed=int(rng.integers(10_000, 1_000_000)))
            truth = rng.normal(0.0, 1.0, 6) * sigma
            offset = np.r_[np.radians(truth[:3]), truth[3:]]
            frames = [world.render(config.frame_spacing_s * j + float(rng.uniform(0.0, 1.0)), offset)
                      for j in range(config.frames_per_camera)]
            yield domain, world, truth, frames


def _appearance_ranges(appearances: list) -> dict[str, list[float]]:
    """``{"luma": [lo, hi], ...}`` over cameras' :class:`reco.model.card.ImageAppearance`."""
    from reco.model.card import ImageAppearance

    return {n: [min(getattr(a, n) for a in appearances), max(getattr(a, n) for a in appearances)]
            for n in ImageAppearance.NAMES}


def measure_card_appearance(config: AbsoluteErrorConfig, image_size: tuple[int, int],
                            progress: Callable[[int, int], None] | None = None) -> dict[str, dict]:
    """Per card domain, the range of image appearance its held-out cameras spanned (what
    :func:`measure_absolute_error` records as each domain's ``appearance``), from the renders alone."""
    from reco.model.card import ImageAppearance

    found: dict[str, list] = {}
    for done, (domain, _, _, frames) in enumerate(_held_out_cameras(config, tuple(image_size)), start=1):
        found.setdefault(domain, []).append(ImageAppearance.of(np.stack([f.image for f in frames])))
        if progress is not None:
            progress(done, 2 * config.cameras)
    return {domain: _appearance_ranges(appearances) for domain, appearances in found.items()}


def measure_absolute_error(model: RECO, config: AbsoluteErrorConfig = AbsoluteErrorConfig(),
                           progress: Callable[[int, int], None] | None = None) -> dict:
    """The model's log-level absolute offset error per axis on held-out cameras (a card's ``domains``).

    Each camera stands at a site (a training site with new traffic and times, or a random site), moved from its
    nominal pose by a drawn offset; the model is handed the nominal extrinsic for every frame, as a monitor
    hands it a camera's calibration. The camera's reading is the median over its frames of the mean of the
    near and far offsets; its error is reading - truth. Per domain and axis: ``bias`` (median error over
    cameras) and ``sigma`` (RMS of error - bias), degrees / metres; and the range of the cameras' image
    appearance (:class:`reco.model.card.ImageAppearance`), outside which the error was not measured.
    """
    from reco.data.synthetic import SITES, SyntheticWorld
    from reco.model.card import ImageAppearance

    size = tuple(model.cfg.image_size)
    names = [f"{a}_{AXIS_UNITS[a]}" for a in AXES]
    total = 2 * config.cameras
    errors: dict[str, list] = {}
    fingerprints: dict[str, list] = {}
    appearances: dict[str, list] = {}
    for done, (domain, world, truth, frames) in enumerate(_held_out_cameras(config, size), start=1):
        fingerprints.setdefault(domain, []).append(CameraFingerprint.of(world.K, world.T_nominal, size))
        images = np.stack([f.image for f in frames])
        appearances.setdefault(domain, []).append(ImageAppearance.of(images))
        with torch.inference_mode():
            out = model(model.preprocess(torch.from_numpy(images)),
                        torch.from_numpy(np.stack([f.K for f in frames])).float(),
                        torch.from_numpy(np.stack([f.T_nominal for f in frames])).float())
        est = out.offsets.double().numpy()
        both = 0.5 * (est[:, 0] + est[:, -1])
        both[:, :3] *= _DEG
        errors.setdefault(domain, []).append(np.median(both, axis=0) - truth)
        if progress is not None:
            progress(done, total)
    domains = {}
    for domain in ("training_sites", "other_sites"):
        errs = np.stack(errors[domain])
        bias = np.median(errs, axis=0)
        spread = np.sqrt(np.mean((errs - bias) ** 2, axis=0))
        domains[domain] = {
            "cameras": config.cameras, "frames_per_camera": config.frames_per_camera,
            "axes": {n: {"bias": float(b), "sigma": float(s)} for n, b, s in zip(names, bias, spread)},
            "appearance": _appearance_ranges(appearances[domain]),
        }
        if domain == "training_sites":
            views = [SyntheticWorld(site, image_size=size) for site in SITES.values()]
            domains[domain]["sites"] = [
                {"name": view.site.name, **dataclasses.asdict(CameraFingerprint.of(view.K, view.T_nominal, size))}
                for view in views]
        else:  # the ranges these cameras spanned: a camera outside them is not judged with this error
            domains[domain]["covers"] = {
                name: [min(getattr(f, name) for f in fingerprints[domain]),
                       max(getattr(f, name) for f in fingerprints[domain])]
                for name in ("height_m", "depression_deg", "focal_px", "heading_deg")}
    return domains

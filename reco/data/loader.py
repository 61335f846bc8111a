"""The one batching path of training: a frame source, a seeded batch sampler, a DataLoader.

* Frame sources are ``torch.utils.data.Dataset`` s of :class:`reco.data.training.Frame` at the network size:
  :class:`CacheFrames` over the in-memory synthetic :class:`FrameCache`, :class:`DatasetFrames` over the
  files of a DAIR-V2X-I or Rope3D set (read, decoded, undistorted and resized to the network size in the
  DataLoader's worker processes). :func:`open_source` turns ``dair:DIR`` / ``rope3d:DIR`` into one, with the
  data set's own train / val split.
* :class:`StepBatchSampler` hands out the frame indices of each optimiser step: epoch ``e`` visits the frames
  in the order ``default_rng((seed, e)).permutation(N)``, ``N // B`` steps of ``B`` frames (the rest of the
  permutation is dropped; with fewer than ``B`` frames, one step of the permutation repeated). The batch of
  step ``s`` depends only on the seed and ``s``: a resumed run, or one with another number of processes or
  workers, sees the same frames. Under DDP, process ``r`` of ``W`` takes rows ``r*B/W .. (r+1)*B/W``.
* The calibration error is drawn by the trainer in the main process with the run's rng
  (:func:`reco.data.training.perturb_batch`), never in a worker: worker count never changes the numbers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from reco.data.training import Frame, FrameCache, collate_frames, frames_of
from reco.sample import resize_sample

__all__ = ["SplitNotFound", "CacheFrames", "DatasetFrames", "StepBatchSampler", "open_source", "make_loader", "DAIR_SPLIT_FILES",
           "ROPE3D_SPLIT_FILES"]

#: Where ``dair:DIR`` looks for its split JSON (``{"train": [ids], "val": [ids]}``), relative to DIR.
DAIR_SPLIT_FILES = ("single-infrastructure-split-data.json", "split_datas/single-infrastructure-split-data.json")
#: Where ``rope3d:DIR`` looks for its split lists (``{split}`` is train or val), relative to DIR.
ROPE3D_SPLIT_FILES = ("ImageSets/{split}.txt", "{split}.txt", "split/{split}.txt")


class SplitNotFound(ValueError):
    """A data set folder without the split asked for (no split file, no split sub-folder)."""


class CacheFrames(Dataset):
    """The frames of an in-memory :class:`FrameCache` (already at the network size)."""

    def __init__(self, cache: FrameCache) -> None:
        self.cache = cache

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, index: int) -> Frame:
        return frames_of(self.cache, int(index))


class DatasetFrames(Dataset):
    """A data set's samples (``DairV2XI`` or ``Rope3D``) read and resized to ``image_size`` (width, height) on
    access, i.e. in the DataLoader's workers. Its calibration is the truth: ``T_true = T_site = T_nominal``."""

    def __init__(self, dataset, image_size: tuple[int, int]) -> None:
        self.dataset = dataset
        self.image_size = (int(image_size[0]), int(image_size[1]))

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> Frame:
        return Frame.of_sample(resize_sample(self.dataset[int(index)], self.image_size))


def _find(root: Path, candidates: tuple[str, ...], split: str) -> Path | None:
    for name in candidates:
        path = root / name.format(split=split)
        if path.is_file():
            return path
    return None


def open_source(source: str, image_size: tuple[int, int], split: str = "train", split_file: str = "") -> DatasetFrames:
    """``dair:DIR`` or ``rope3d:DIR`` -> its ``split`` ("train" or "val") as a frame source at ``image_size``.

    The split comes from ``split_file`` when given, else from the data set's folder: DAIR-V2X-I's split JSON
    (:data:`DAIR_SPLIT_FILES`), Rope3D's id lists (:data:`ROPE3D_SPLIT_FILES`, in DIR or DIR/training, as
    ``reco export --format rope3d`` writes them) or, for Rope3D, the release's ``training`` / ``validation``
    sub-folders. Raises ValueError when the source is not found (:class:`SplitNotFound` when only its split is not).
    """
    kind, sep, root_text = source.partition(":")
    if not sep or not root_text or kind not in ("dair", "rope3d"):
        raise ValueError(f"data source {source!r}: use synthetic, dair:/path/to/DAIR-V2X-I or rope3d:/path/to/Rope3D")
    if split not in ("train", "val"):
        raise ValueError(f"split must be 'train' or 'val', got {split!r}")
    root = Path(root_text)
    if not root.is_dir():
        raise ValueError(f"data source {source!r}: {root} is not a folder")
    if kind == "dair":
        from reco.data.dair import DairV2XI

        path = Path(split_file) if split_file else _find(root, DAIR_SPLIT_FILES, split)
        if path is None:
            raise SplitNotFound(f"data source {source!r}: no split file ({', '.join(DAIR_SPLIT_FILES)} in {root}); "
                             "set data.split_file")
        try:
            dataset = DairV2XI(root, split=split, split_file=path)
        except ValueError as exc:
            if "plain list" not in str(exc):
                raise
            dataset = DairV2XI(root, split_file=path)  # a plain id list named by data.split_file: that split
    else:
        from reco.data.rope3d import Rope3D

        # The release keeps its frames in training/ (and validation/); an exported set lists its train and
        # val ids in training/{train,val}.txt. DIR may be the release root or the folder holding label_2.
        bases = [b for b in (root, root / "training") if (b / "label_2").is_dir()]
        sub = root / ("training" if split == "train" else "validation")
        found = [(b, _find(b, ROPE3D_SPLIT_FILES, split)) for b in bases]
        found = [(b, p) for b, p in found if p is not None]
        if split_file:
            if not bases:
                raise ValueError(f"data source {source!r}: no label_2 folder in {root} or {root / 'training'}")
            dataset = Rope3D(bases[0], split_file=Path(split_file))
        elif found:
            dataset = Rope3D(found[0][0], split_file=found[0][1])
        elif (sub / "label_2").is_dir():
            dataset = Rope3D(sub)
        else:
            raise SplitNotFound(f"data source {source!r}: no {split} split ({', '.join(ROPE3D_SPLIT_FILES)} in "
                             f"{root} or {root / 'training'}, or a {sub.name}/ folder); set data.split_file")
    if len(dataset) == 0:
        raise ValueError(f"data source {source!r}: the {split} split holds no frames")
    return DatasetFrames(dataset, image_size)


class StepBatchSampler(Sampler[list[int]]):
    """Frame indices of steps ``start_step .. steps - 1`` (see the module doc), this process's share of each.

    Args:
        frames: N, the frame source's length. batch_size: B, the joined batch of one step (all processes).
        seed: the shuffling seed. rank, world_size: this process's share (B must divide by world_size).
    """

    def __init__(self, frames: int, batch_size: int, seed: int, start_step: int, steps: int,
                 rank: int = 0, world_size: int = 1) -> None:
        if frames < 1:
            raise ValueError("no frames to train on")
        if batch_size % world_size:
            raise ValueError(f"train.batch_size {batch_size} does not divide by the {world_size} processes")
        self.frames, self.batch_size, self.seed = frames, batch_size, seed
        self.start_step, self.steps, self.rank, self.world_size = start_step, steps, rank, world_size
        self.steps_per_epoch = max(1, frames // batch_size)

    def joined_batch(self, step: int) -> np.ndarray:
        """(B,) frame indices of ``step`` for all processes together."""
        epoch, within = divmod(step, self.steps_per_epoch)
        order = np.random.default_rng((self.seed, epoch)).permutation(self.frames)
        if self.frames < self.batch_size:
            return np.resize(order, self.batch_size)
        return order[within * self.batch_size:(within + 1) * self.batch_size]

    def __len__(self) -> int:
        return max(0, self.steps - self.start_step)

    def __iter__(self):
        share = self.batch_size // self.world_size
        for step in range(self.start_step, self.steps):
            yield self.joined_batch(step)[self.rank * share:(self.rank + 1) * share].tolist()


def _one_thread(worker_id: int) -> None:
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def make_loader(source: Dataset, sampler: StepBatchSampler, workers: int = 0, pin_memory: bool = False,
                prefetch_batches: int = 2, seed: int = 0) -> DataLoader:
    """The DataLoader of a run: one :class:`FrameBatch` per step, ``workers`` processes reading ahead.

    Its own seeded generator keeps it off torch's global RNG (nothing random happens in the workers).
    Workers are started from a fresh ``forkserver`` process, not forked from the trainer: a child forked from a
    process whose OpenMP or OpenCV thread pools have run can deadlock in them (seen with OpenCV). Each worker
    runs OpenCV and torch on one thread: the workers are the parallelism. An in-memory :class:`CacheFrames`
    is always read in the trainer (workers would only copy it).
    """
    if isinstance(source, CacheFrames):
        workers = 0
    extra = {"prefetch_factor": prefetch_batches, "worker_init_fn": _one_thread,
             "multiprocessing_context": "forkserver"} if workers > 0 else {}
    return DataLoader(source, batch_sampler=sampler, num_workers=workers, collate_fn=collate_frames,
                      pin_memory=pin_memory, generator=torch.Generator().manual_seed(seed), **extra)

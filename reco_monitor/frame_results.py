"""A replay's per-frame results, and the compact store that holds a whole log of them.

A log of hours yields hundreds of thousands of :class:`FrameResult` rows, each with half a dozen (6,) offset
arrays and a detections dict. Held as objects, those are millions of small allocations scattered between the
pipeline's large transient buffers, and the heap pages they pin stay resident. :class:`FrameResultStore` packs
every :data:`BLOCK_ROWS` appended rows into one block of column arrays and gives back equal rows (views into
the block) when read. Given a folder, it writes each block there (``.npz`` of plain arrays) as soon as it is
packed and holds none in memory, so what a replay holds does not grow with the log (README, "Benchmarks").
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

__all__ = ["FrameResult", "FrameResultStore", "BLOCK_ROWS", "joined"]

#: Rows per packed block: large enough that a block's arrays are few large allocations, small enough that the
#: unpacked tail stays small.
BLOCK_ROWS = 256


@dataclass
class FrameResult:
    """One camera frame's row of estimates.parquet."""

    camera: str
    frame: int
    t_s: float
    status: str
    near: np.ndarray | None = None  # (6,) degrees / metres
    far: np.ndarray | None = None
    boundaries_m: np.ndarray | None = None
    detections: dict | None = None
    truth: np.ndarray | None = None  # (6,) degrees / metres
    estimator_status: str | None = None  # homography / fused: the homography's status of this frame
    model_near: np.ndarray | None = None  # homography / fused: RECO's own near offset (near/far are the estimator's)
    model_far: np.ndarray | None = None


_SCALARS = ("camera", "frame", "t_s", "status", "estimator_status")
_VECTORS = ("near", "far", "boundaries_m", "truth", "model_near", "model_far")
_DETECTION_KEYS = ("boxes_3d", "scores", "classes")
assert {f.name for f in fields(FrameResult)} == {*_SCALARS, *_VECTORS, "detections"}


def joined(parts: list, empty: np.ndarray) -> np.ndarray:
    """``parts`` concatenated along the first axis, or ``empty`` when there are none."""
    return np.concatenate(parts) if parts else empty


def _pack_vectors(values: list) -> tuple[np.ndarray, np.ndarray] | list:
    """(rows (n, L), present (n,)) for arrays of one shape and dtype (or None); the list itself otherwise."""
    present = np.array([v is not None for v in values], dtype=bool)
    arrays = [np.asarray(v) for v in values if v is not None]
    if not arrays:
        return np.zeros((len(values), 0)), present
    first = arrays[0]
    if first.ndim != 1 or any(a.shape != first.shape or a.dtype != first.dtype for a in arrays):
        return list(values)
    rows = np.zeros((len(values), first.shape[0]), dtype=first.dtype)
    if present.any():
        rows[present] = np.stack(arrays)
    return rows, present


def _pack_detections(values: list) -> dict | list:
    """Concatenated detections of a block with per-row offsets; the list itself when not of one layout."""
    present = np.array([d is not None for d in values], dtype=bool)
    dets = [d for d in values if d is not None]
    if not dets:
        return {"present": present, "start": np.zeros(len(values) + 1, np.int64)}
    if any(not isinstance(d, dict) or tuple(d) != _DETECTION_KEYS for d in dets):
        return list(values)
    boxes = [np.asarray(d["boxes_3d"]) for d in dets]
    scores = [np.asarray(d["scores"]) for d in dets]
    classes = [np.asarray(d["classes"]) for d in dets]
    same = all(b.ndim == 2 and b.shape[1] == 7 and b.dtype == boxes[0].dtype for b in boxes) and \
        all(s.ndim == 1 and s.dtype == scores[0].dtype and len(s) == len(b) for s, b in zip(scores, boxes)) and \
        all(c.ndim == 1 and c.dtype == object and len(c) == len(b) for c, b in zip(classes, boxes))
    if not same:
        return list(values)
    counts = np.zeros(len(values), np.int64)
    counts[present] = [len(b) for b in boxes]
    return {"present": present, "start": np.concatenate([[0], np.cumsum(counts)]),
            "boxes_3d": np.concatenate(boxes), "scores": np.concatenate(scores),
            "classes": np.concatenate(classes)}


class _Block:
    """:data:`BLOCK_ROWS` (or fewer) rows as column arrays."""

    def __init__(self, rows: Sequence[FrameResult]):
        self.n = len(rows)
        self.scalars = {name: np.array([getattr(r, name) for r in rows], dtype=object)
                        for name in ("camera", "status", "estimator_status")}
        self.scalars["frame"] = np.array([r.frame for r in rows], dtype=np.int64)
        self.scalars["t_s"] = np.array([r.t_s for r in rows], dtype=np.float64)
        self.vectors = {name: _pack_vectors([getattr(r, name) for r in rows]) for name in _VECTORS}
        self.detections = _pack_detections([r.detections for r in rows])

    def _vector(self, name: str, i: int):
        packed = self.vectors[name]
        if isinstance(packed, list):
            return packed[i]
        values, present = packed
        return values[i] if present[i] else None

    def _detections(self, i: int):
        packed = self.detections
        if isinstance(packed, list):
            return packed[i]
        if not packed["present"][i]:
            return None
        a, b = packed["start"][i], packed["start"][i + 1]
        return {key: packed[key][a:b] for key in _DETECTION_KEYS}

    def has(self, name: str) -> np.ndarray:
        """(n,) bool: the rows that carry the vector field ``name``."""
        packed = self.vectors[name]
        if isinstance(packed, list):
            return np.array([v is not None for v in packed], dtype=bool)
        return packed[1].copy()

    def matrix(self, name: str, width: int) -> np.ndarray:
        """(n, width) float64 of a vector field, NaN in the rows without it."""
        out = np.full((self.n, width), np.nan)
        packed = self.vectors[name]
        if isinstance(packed, list):
            for i, v in enumerate(packed):
                if v is not None:
                    v = np.asarray(v, np.float64).reshape(-1)[:width]
                    out[i, :len(v)] = v
            return out
        values, present = packed
        k = min(width, values.shape[1])
        if k and present.any():
            out[present, :k] = values[present, :k]
        return out

    def detection_counts(self) -> np.ndarray:
        """(n,) int64 detections per row (0 where none)."""
        packed = self.detections
        if isinstance(packed, list):
            return np.array([0 if d is None else len(d["scores"]) for d in packed], np.int64)
        return np.diff(packed["start"])

    def detection_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """counts (n,) int64, boxes (M, 7) float64, scores (M,) float64 and classes (M,) names of the block."""
        counts = self.detection_counts()
        packed = self.detections
        if isinstance(packed, list):
            dets = [d for d in packed if d is not None and len(d["scores"])]
            parts = ([np.asarray(d["boxes_3d"], np.float64).reshape(-1, 7) for d in dets],
                     [np.asarray(d["scores"], np.float64).reshape(-1) for d in dets],
                     [np.array([str(c) for c in d["classes"]], dtype=object) for d in dets])
        else:
            parts = (([np.asarray(packed["boxes_3d"], np.float64).reshape(-1, 7)],
                      [np.asarray(packed["scores"], np.float64)], [packed["classes"]]) if "boxes_3d" in packed
                     else ([], [], []))
        return (counts, joined(parts[0], np.zeros((0, 7))), joined(parts[1], np.zeros(0)),
                joined(parts[2], np.zeros(0, dtype=object)))

    def spillable(self) -> bool:
        """True when every column is a plain array (a block with rows of mixed layouts stays in memory)."""
        return not isinstance(self.detections, list) and not any(isinstance(v, list) for v in self.vectors.values())

    def save(self, path: Path) -> None:
        """Write the block as ``.npz`` of plain arrays: data only, read back without pickle."""
        arrays: dict[str, np.ndarray] = {"n": np.array(self.n)}
        for name, values in self.scalars.items():
            if values.dtype == object:  # str or None: strings plus a mask, never object arrays on disk
                present = np.array([v is not None for v in values], dtype=bool)
                arrays[f"scalar.{name}.present"] = present
                arrays[f"scalar.{name}"] = np.array(["" if v is None else str(v) for v in values], dtype=str)
            else:
                arrays[f"scalar.{name}"] = values
        for name, (rows, present) in self.vectors.items():
            arrays[f"vector.{name}.rows"], arrays[f"vector.{name}.present"] = rows, present
        for key, values in self.detections.items():
            arrays[f"detections.{key}"] = values.astype(str) if values.dtype == object else values
        with open(path, "wb") as f:
            np.savez(f, **arrays)

    @classmethod
    def load(cls, path: Path) -> "_Block":
        """The block written by :meth:`save`; a file holding anything but plain arrays is refused."""
        block = cls.__new__(cls)
        with np.load(path, allow_pickle=False) as z:
            block.n = int(z["n"])
            block.scalars, block.vectors, block.detections = {}, {}, {}
            for name in ("camera", "status", "estimator_status"):
                present = z[f"scalar.{name}.present"]
                block.scalars[name] = np.array([str(v) if p else None for v, p in zip(z[f"scalar.{name}"], present)],
                                               dtype=object)
            block.scalars["frame"] = z["scalar.frame"].astype(np.int64)
            block.scalars["t_s"] = z["scalar.t_s"].astype(np.float64)
            for name in _VECTORS:
                block.vectors[name] = (z[f"vector.{name}.rows"], z[f"vector.{name}.present"])
            for key in ("present", "start", *_DETECTION_KEYS):
                if f"detections.{key}" in z:
                    values = z[f"detections.{key}"]
                    block.detections[key] = values.astype(object) if values.dtype.kind == "U" else values
        return block

    def row(self, i: int) -> FrameResult:
        s = self.scalars
        return FrameResult(str(s["camera"][i]), int(s["frame"][i]), float(s["t_s"][i]), s["status"][i],
                           self._vector("near", i), self._vector("far", i), self._vector("boundaries_m", i),
                           self._detections(i), self._vector("truth", i), s["estimator_status"][i],
                           self._vector("model_near", i), self._vector("model_far", i))


class FrameResultStore(Sequence):
    """The rows of a replay in append order, packed into column blocks (see the module docstring).

    A list-like sequence: ``append``, ``len``, iteration, indexing and slicing give :class:`FrameResult` rows
    equal to those appended (once packed, their arrays are views into the store's blocks). With
    ``spill_dir`` every packed block is written to a file there (``block-000000.npz``, plain arrays, loaded
    without pickle) and read back when needed, one block at a time; the folder is the caller's to create and
    remove. A block whose rows do not share one layout (never in a replay) stays in memory.
    """

    def __init__(self, rows: Iterable[FrameResult] = (), spill_dir: Path | None = None,
                 on_block: Callable[[_Block], None] | None = None):
        self._on_block = on_block  # sees every block as it is packed (streamed outputs, reco_monitor.streaming)
        self._blocks: list[_Block | Path] = []  # every block holds BLOCK_ROWS rows (a Path: spilled to that file)
        self._tail: list[FrameResult] = []
        self._len = 0
        self._spill_dir = None if spill_dir is None else Path(spill_dir)
        self._loaded: tuple[int, _Block] | None = None  # the spilled block read last
        for r in rows:
            self.append(r)

    def append(self, row: FrameResult) -> None:
        self._tail.append(row)
        self._len += 1
        if len(self._tail) >= BLOCK_ROWS:
            block = _Block(self._tail[:BLOCK_ROWS])
            if self._on_block is not None:
                self._on_block(block)
            if self._spill_dir is not None and block.spillable():
                path = self._spill_dir / f"block-{len(self._blocks):06d}.npz"
                block.save(path)
                block = path
            # only now: interrupted while writing, the rows stay in the tail (the file is written again)
            self._blocks.append(block)
            self._tail = self._tail[BLOCK_ROWS:]

    def _block(self, k: int) -> _Block:
        block = self._blocks[k]
        if not isinstance(block, Path):
            return block
        if self._loaded is None or self._loaded[0] != k:
            self._loaded = (k, _Block.load(block))
        return self._loaded[1]

    def __len__(self) -> int:
        return self._len

    def __iter__(self) -> Iterator[FrameResult]:
        for k in range(len(self._blocks)):
            block = self._block(k)
            for i in range(block.n):
                yield block.row(i)
        yield from list(self._tail)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(self._len))]
        i = int(index)
        if i < 0:
            i += self._len
        if not 0 <= i < self._len:
            raise IndexError("FrameResultStore index out of range")
        packed = len(self._blocks) * BLOCK_ROWS
        if i >= packed:
            return self._tail[i - packed]
        return self._block(i // BLOCK_ROWS).row(i % BLOCK_ROWS)

    def tail_block(self) -> _Block | None:
        """The rows not yet packed, as one block (None when there are none): what ``on_block`` has not seen."""
        return _Block(self._tail) if self._tail else None

    def blocks(self) -> Iterator[_Block]:
        """The rows as column blocks, in order (the unpacked tail packed for the occasion)."""
        for k in range(len(self._blocks)):
            yield self._block(k)
        if self._tail:
            yield _Block(self._tail)

"""The compact store of a replay's rows gives back exactly the rows appended to it; the heap trim runs."""

from pathlib import Path

import numpy as np
import pytest

from reco_monitor.frame_results import BLOCK_ROWS, FrameResult, FrameResultStore


def _row(i: int, rng: np.random.Generator) -> FrameResult:
    if i % 7 == 3:  # a skipped frame: no offsets, no detections
        return FrameResult("cam1", i, 0.1 * i, "undecodable_image")
    n = int(rng.integers(0, 5))
    detections = {"boxes_3d": rng.normal(size=(n, 7)), "scores": rng.uniform(size=n).astype(np.float32),
                  "classes": np.array(["Car", "Pedestrian", "Cyclist", "Car", "Bus"][:n], dtype=object)}
    return FrameResult("cam0" if i % 2 else "cam1", i, 0.1 * i, "ok", rng.normal(size=6), rng.normal(size=6),
                       rng.uniform(20, 60, size=1), detections, None if i % 5 else rng.normal(size=6),
                       None if i % 3 else "ok", rng.normal(size=6), rng.normal(size=6))


def _assert_same(a: FrameResult, b: FrameResult) -> None:
    assert (a.camera, a.frame, a.t_s, a.status, a.estimator_status) == (b.camera, b.frame, b.t_s, b.status,
                                                                          b.estimator_status)
    for name in ("near", "far", "boundaries_m", "truth", "model_near", "model_far"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert (a.detections is None) == (b.detections is None)
    if a.detections is not None:
        assert list(a.detections) == list(b.detections)
        for key in a.detections:
            x, y = np.asarray(a.detections[key]), np.asarray(b.detections[key])
            assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), key


def test_rows_come_back_equal_across_packed_blocks_and_the_tail():
    rng = np.random.default_rng(0)
    rows = [_row(i, rng) for i in range(2 * BLOCK_ROWS + 37)]
    store = FrameResultStore()
    for r in rows:
        store.append(r)
    assert len(store) == len(rows)
    for a, b in zip(rows, store, strict=True):
        _assert_same(a, b)
    for i in (0, BLOCK_ROWS - 1, BLOCK_ROWS, 2 * BLOCK_ROWS + 36, -1):
        _assert_same(rows[i], store[i])
    tail = store[BLOCK_ROWS - 3:]  # slices span blocks, as the partial-results saver reads them
    assert len(tail) == len(rows) - BLOCK_ROWS + 3
    for a, b in zip(rows[BLOCK_ROWS - 3:], tail, strict=True):
        _assert_same(a, b)
    with pytest.raises(IndexError):
        store[len(rows)]


def test_rows_of_mixed_shapes_are_kept_as_they_are():
    rng = np.random.default_rng(1)
    rows = [_row(i, rng) for i in range(BLOCK_ROWS)]
    rows[5].boundaries_m = np.array([20.0, 45.0])  # another region count than the rest
    rows[6].detections = {"boxes_3d": np.zeros((1, 7)), "scores": np.ones(1)}  # no classes
    store = FrameResultStore(rows)
    for a, b in zip(rows, store, strict=True):
        _assert_same(a, b)


def test_a_block_of_mixed_layouts_is_not_spilled_and_comes_back_equal(tmp_path):
    rng = np.random.default_rng(2)
    rows = [_row(i, rng) for i in range(BLOCK_ROWS)]
    rows[6].detections = {"boxes_3d": np.zeros((1, 7)), "scores": np.ones(1)}  # no classes: no plain-array form
    store = FrameResultStore(rows, spill_dir=tmp_path)
    assert list(tmp_path.iterdir()) == []
    for a, b in zip(rows, store, strict=True):
        _assert_same(a, b)


def test_a_store_with_a_folder_keeps_its_packed_blocks_there_and_gives_back_the_same_rows(tmp_path):
    rng = np.random.default_rng(3)
    rows = [_row(i, rng) for i in range(3 * BLOCK_ROWS + 5)]
    store = FrameResultStore(rows, spill_dir=tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["block-000000.npz", "block-000001.npz", "block-000002.npz"]
    assert all(isinstance(b, Path) for b in store._blocks)  # nothing of the packed blocks held in memory
    for a, b in zip(rows, store, strict=True):
        _assert_same(a, b)
    for i in (0, BLOCK_ROWS + 1, 3 * BLOCK_ROWS + 4, 2 * BLOCK_ROWS - 1, 5):  # back and forth across blocks
        _assert_same(rows[i], store[i])
    in_memory = list(FrameResultStore(rows).blocks())
    spilled = list(store.blocks())
    assert len(spilled) == len(in_memory) == 4
    for a, b in zip(in_memory, spilled):
        assert np.array_equal(a.matrix("near", 6), b.matrix("near", 6), equal_nan=True)
        for x, y in zip(a.detection_arrays(), b.detection_arrays()):
            assert np.array_equal(x, y)


def test_a_block_interrupted_while_written_keeps_its_rows(tmp_path, monkeypatch):
    rng = np.random.default_rng(4)
    rows = [_row(i, rng) for i in range(BLOCK_ROWS + 1)]
    store = FrameResultStore(rows[:BLOCK_ROWS - 1], spill_dir=tmp_path)
    savez = np.savez

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(np, "savez", interrupted)
    with pytest.raises(KeyboardInterrupt):
        store.append(rows[BLOCK_ROWS - 1])  # Ctrl-C while the block's file is written
    assert len(store) == BLOCK_ROWS and len(store[:]) == BLOCK_ROWS  # nothing lost for the partial results
    monkeypatch.setattr(np, "savez", savez)
    store.append(rows[BLOCK_ROWS])  # the next append writes the block after all
    assert [p.name for p in tmp_path.iterdir()] == ["block-000000.npz"]
    for a, b in zip(rows, store, strict=True):
        _assert_same(a, b)
    for i in (0, BLOCK_ROWS - 1, BLOCK_ROWS):
        _assert_same(rows[i], store[i])


def test_the_column_views_of_a_block_match_its_rows():
    rng = np.random.default_rng(2)
    rows = [_row(i, rng) for i in range(50)]
    (block,) = FrameResultStore(rows).blocks()
    near = block.matrix("near", 6)
    for r, values in zip(rows, near):
        assert np.array_equal(values, r.near) if r.near is not None else np.isnan(values).all()
    counts, boxes, scores, classes = block.detection_arrays()
    assert list(counts) == [0 if r.detections is None else len(r.detections["scores"]) for r in rows]
    assert boxes.shape == (counts.sum(), 7) and scores.dtype == np.float64 and len(classes) == counts.sum()


def test_free_heap_pages_are_given_back_where_glibc_runs():
    import platform

    from reco_monitor.heap import release_free_heap

    gave_back = release_free_heap()
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        assert gave_back is True
    else:
        assert gave_back is False


class _RunsCode:
    """Unpickling this calls ``open(marker, "w")``: a stand-in for ``os.system`` that a test can observe."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_a_planted_spill_file_runs_no_code(tmp_path):
    spill, marker = tmp_path / "rows_in_progress", tmp_path / "code-ran"
    spill.mkdir()
    rng = np.random.default_rng(5)
    store = FrameResultStore([_row(i, rng) for i in range(BLOCK_ROWS)], spill_dir=spill)
    planted = spill / "block-000000.npz"
    assert planted.is_file()
    # a stranger swaps the block for one whose arrays are pickled objects
    np.savez(planted, n=np.array([_RunsCode(marker)], dtype=object))
    with pytest.raises(ValueError):  # numpy refuses object arrays without allow_pickle
        store[0]
    assert not marker.exists()
    # and a pickle file with the block's name is refused the same way
    import pickle

    planted.write_bytes(pickle.dumps(_RunsCode(marker)))
    with pytest.raises((ValueError, OSError)):
        list(store)
    assert not marker.exists()

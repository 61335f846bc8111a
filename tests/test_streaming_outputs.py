"""Outputs that stream: estimates, detections and tracks written while the replay runs (reco_monitor.streaming).

What is protected: the streamed files read back exactly (``assert_frame_equal``) as the tables built whole
from the same run, with several row groups and the trackers' rows spooled to disk and read back (the block
sizes are made small here so that a short log crosses many of them), over two cameras; a string column
without a value in its first chunk, or in the whole file, reads back as the whole table's; an interrupted
run leaves no result file and no temporary file, and its resumed run gives the same files.
"""

from __future__ import annotations

import pandas as pd
import pyarrow.parquet as pq
import pytest
from pandas.testing import assert_frame_equal

import reco_monitor.frame_results as frame_results
import reco_monitor.tracking.tracker as tracker_module
from reco_monitor.logs import open_log
from reco_monitor.monitor import MonitorOptions, monitor_log
from reco_monitor.outputs import replay_to_dir
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from reco_monitor.streaming import OutputStreams, ParquetStream
from reco_monitor.tracking import TrackerConfig

TWO_CAMERAS = """
duration_s = 6
fps = 10
seed = 6
site = "intersection-b"
image_size = [320, 180]

[[camera]]
name = "cam0"

[[camera.perturbation]]
kind = "step"
axis = "yaw"
start_s = 3.0
amplitude = 1.0

[[camera]]
name = "cam1"
site = { name = "intersection-b", yaw_deg = -20.0, depression_deg = 14.0 }
"""


@pytest.fixture(scope="module")
def two_camera_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("streaming") / "two.mcap"
    simulate(parse_scenario(TWO_CAMERAS, "two.toml"), path, jpeg_quality=70)
    return path


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_replay_model(tiny_checkpoint, threads=1)


@pytest.fixture
def small_blocks(monkeypatch):
    """Blocks of 16 rows, trackers handing over 8 frames at a time, row groups of about 40 rows."""
    monkeypatch.setattr(frame_results, "BLOCK_ROWS", 16)
    monkeypatch.setattr(tracker_module, "_OUTPUT_BLOCK_ROWS", 8)
    monkeypatch.setattr(OutputStreams, "FILES", tuple((name, 40) for name, _ in OutputStreams.FILES))


def options(estimator: str) -> MonitorOptions:
    return MonitorOptions(ReplayOptions(batch_size=4, estimator=estimator), TrackerConfig(hold_s=1.0), maps_every=0)


@pytest.mark.parametrize("estimator", ["reco", "fused"])
def test_streamed_files_equal_the_tables_built_whole(two_camera_log, model, tmp_path, small_blocks, estimator):
    whole = monitor_log(open_log(two_camera_log), model, options(estimator))  # rows and tracks in memory
    out = tmp_path / "out"
    replay_to_dir(two_camera_log, out, model, options(estimator))
    expected = {"estimates.parquet": whole.run.estimates_frame(whole.regions),
                "detections.parquet": whole.run.detections_frame(), "tracks.parquet": whole.tracks_frame()}
    assert len(expected["estimates.parquet"]) == 120 and set(expected["tracks.parquet"]["camera"]) == {"cam0", "cam1"}
    for name, table in expected.items():
        assert_frame_equal(pd.read_parquet(out / name), table, check_exact=True)
        if len(table) > 40:
            assert pq.ParquetFile(out / name).num_row_groups > 1  # written as it went, not whole
    assert not list(out.rglob("*.tmp")) and not (out / "rows_in_progress").exists()


def test_a_string_column_without_values_reads_back_as_the_whole_table(tmp_path):
    chunks = [pd.DataFrame({"frame": [0, 1], "estimator_status": [None, None], "x": [0.5, float("nan")]}),
              pd.DataFrame({"frame": [2, 3], "estimator_status": ["ok", None], "x": [1.5, 2.5]})]
    for parts, name in ((chunks, "some.parquet"), (chunks[:1], "none.parquet")):
        stream = ParquetStream(tmp_path / name, row_group_rows=2)
        for part in parts:
            stream.write(part)
        stream.commit(lambda: None)
        whole = pd.concat(parts, ignore_index=True)
        whole.to_parquet(tmp_path / f"whole-{name}", index=False)
        assert_frame_equal(pd.read_parquet(tmp_path / name), pd.read_parquet(tmp_path / f"whole-{name}"),
                           check_exact=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["none.parquet", "some.parquet", "whole-none.parquet",
                                                          "whole-some.parquet"]


@pytest.mark.parametrize("estimator", ["reco", "fused"])
def test_an_interrupted_run_leaves_no_result_file_and_resumes_to_the_same_files(two_camera_log, model, tmp_path,
                                                                                small_blocks, monkeypatch, estimator):
    reference = tmp_path / "reference"
    replay_to_dir(two_camera_log, reference, model, options(estimator))
    out = tmp_path / "out"

    def interrupt(done, total):
        if done >= 60:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        replay_to_dir(two_camera_log, out, model, options(estimator), on_progress=interrupt)
    names = {p.name for p in out.iterdir()}
    assert "INCOMPLETE.json" in names and not names & {"estimates.parquet", "detections.parquet", "tracks.parquet"}
    assert not list(out.rglob("*.tmp"))
    inferred = []
    forward = model.forward

    def counted(images, *args, **kwargs):
        inferred.append(len(images))
        return forward(images, *args, **kwargs)

    monkeypatch.setattr(model, "forward", counted)
    replay_to_dir(two_camera_log, out, model, options(estimator), resume=True)
    # the network runs on the frames the interrupted run had not reached, with the fused estimator too (which
    # sees every frame again, with the saved network outputs)
    assert sum(inferred) == 120 - 60
    for name in ("estimates.parquet", "detections.parquet", "tracks.parquet"):
        assert_frame_equal(pd.read_parquet(out / name), pd.read_parquet(reference / name), check_exact=True)

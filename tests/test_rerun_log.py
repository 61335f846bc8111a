"""RerunLogger: write a short replay of two cameras to .rrd files, read them back headless and check the layout."""

import math
import socket
from collections import Counter

import cv2
import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
import torch
from rerun.chunk import RrdReader

from reco import geometry as g
from reco_monitor.displacement import DisplacementGrid, displacement_maps, gate_profile
from reco_monitor.rerun_log import (NO_DATA_RGBA, SERIES_NAMES, CameraGeometry, RerunLogger, RerunSink, clip_segments,
                                    tab_names)

CAMERAS = ("cam_a", "cam_b")
FRAMES = 5
K = np.array([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]])
SIZE = (640, 480)
T = g.nominal_extrinsic(6.0, 12 * math.pi / 180).numpy()
GRID = DisplacementGrid(cell_m=4.0)


@pytest.fixture(autouse=True)
def strict():
    rr.set_strict_mode(True)  # a bad logging call raises instead of warning
    yield
    rr.set_strict_mode(False)


def jpeg(i: int) -> bytes:
    img = np.full((SIZE[1], SIZE[0], 3), 40 * i % 255, np.uint8)
    cv2.putText(img, str(i), (50, 200), cv2.FONT_HERSHEY_SIMPLEX, 4, (255, 255, 255), 5)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    return buf.tobytes()


def detections():
    boxes = np.array([[25.0, 2.0, 0.8, 1.8, 1.6, 4.2, 0.3], [12.0, -3.0, 0.85, 0.6, 1.7, 0.6, 0.0],
                      [70.0, 5.0, 1.5, 2.5, 3.0, 10.0, 1.2]])
    return {"boxes_3d": boxes, "scores": np.array([0.9, 0.4, 0.7]), "classes": np.array(["Car", "Pedestrian", "Big Vehicle"])}


def write_replay(logger: RerunLogger, frames: int = FRAMES):
    logger.send_blueprint(list(CAMERAS))
    for cam in CAMERAS:
        logger.log_camera(cam, K, T, SIZE)
    r = np.linspace(0.0, 140.0, 71)
    for i in range(frames):
        for j, cam in enumerate(CAMERAS):
            near = np.array([0.1, 0.2, 0.3 + 0.01 * i, 0.01, 0.0, 0.02])
            far = near + 0.05
            truth = np.array([0.1, 0.25, 0.35, 0.0, 0.0, 0.0])
            t_s = 0.1 * i + 0.01 * j
            logger.log_frame(cam, i, t_s, jpeg(i), "image/jpeg", K, T, SIZE, near, far, np.array([20.0]), detections(),
                             truth_offset=truth, truth_boxes=detections()["boxes_3d"][:2], level={"level": far - 0.01})
            if i % 2 == 0:
                maps = displacement_maps(K, T, SIZE, near, far, [20.0], 0.5, "soft", truth, GRID)
                logger.log_maps(cam, i, t_s, maps, GRID)
                logger.log_gate_profile(cam, i, t_s, r, gate_profile([20.0], 0.5, "soft", r))
        logger.log_event("cam_a", 0.1 * i, "WARN" if i == 3 else "INFO", f"frame {i}")


def read_rows(path) -> tuple[Counter, Counter, dict]:
    temporal, static, schemas = Counter(), Counter(), {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        (static if chunk.is_static else temporal)[chunk.entity_path] += batch.num_rows
        schemas.setdefault(chunk.entity_path, set()).update(batch.schema.names)
        if not chunk.is_static:
            schemas.setdefault(("batches", chunk.entity_path), []).append(batch)
    return temporal, static, schemas


def test_replay_round_trips_through_an_rrd(tmp_path):
    path = tmp_path / "replay.rrd"
    with RerunLogger(RerunSink("rrd", path=path), "replay-42") as logger:
        write_replay(logger)
    assert logger.path == path and logger.warnings == [] and logger.sink_used == "rrd"

    reader = RrdReader(path)
    (rec,) = reader.recordings()
    assert rec.application_id == "reco-monitor" and rec.recording_id == "replay-42"
    assert len(reader.blueprints()) == 1

    temporal, static, schemas = read_rows(path)
    assert static["/world"] == 1
    for cam in CAMERAS:
        assert static[f"/world/{cam}"] == 1  # calibration sent once, not per frame
        assert {"Pinhole:image_from_camera", "Transform3D:translation"} <= schemas[f"/world/{cam}"]
        base = f"/cameras/{cam}"
        for path_, rows in [(f"{base}/image", FRAMES), (f"{base}/image/detections", FRAMES),
                            (f"/world/detections/{cam}", FRAMES), (f"/world/ground_truth/{cam}", FRAMES),
                            (f"{base}/boundary_m", FRAMES), (f"{base}/gate/near", 3), (f"{base}/gate/far", 3)]:
            assert temporal[path_] == rows, path_
        for group in ("near", "far", "truth", "level"):
            for leaf in SERIES_NAMES:
                series = f"{base}/offsets/{group}/{leaf}"
                assert temporal[series] == FRAMES, series  # one scalar row per frame per series
                assert static[series] == 1, series  # SeriesLines styling, once
                assert {"frame", "log_time", "Scalars:scalars"} <= schemas[series]
        for name in ("noisy", "compensation", "residual"):
            assert temporal[f"{base}/bev/{name}"] == 3
            assert "DepthImage:depth_range" in schemas[f"{base}/bev/{name}"]
        assert "EncodedImage:blob" in schemas[f"{base}/image"]
    assert temporal["/cameras/cam_a/events"] == FRAMES
    assert "/cameras/cam_b/events" not in temporal

    # Timelines: "frame" is a sequence, "log_time" a duration in seconds from the log's start.
    batches = schemas[("batches", "/cameras/cam_b/offsets/near/yaw_deg")]
    frames = np.concatenate([b.column("frame").to_numpy() for b in batches])
    assert sorted(frames.tolist()) == list(range(FRAMES))
    log_time = batches[0].schema.field("log_time").type
    assert pa.types.is_duration(log_time)
    times = np.concatenate([b.column("log_time").cast(pa.int64()).to_numpy() for b in batches])
    np.testing.assert_allclose(np.sort(times) / 1e9, 0.1 * np.arange(FRAMES) + 0.01, atol=1e-6)


def test_boxes_and_projection_follow_the_box_convention(tmp_path):
    path = tmp_path / "boxes.rrd"
    det = detections()
    with RerunLogger(path, "boxes") as logger:
        logger.log_frame("cam", 0, 0.0, None, "image/jpeg", K, T, SIZE, np.zeros(6), np.zeros(6), [20.0], det)
    _, _, schemas = read_rows(path)
    (batch,) = schemas[("batches", "/world/detections/cam")]
    half = np.array(batch.column("Boxes3D:half_sizes").to_pylist()[0])
    np.testing.assert_allclose(half, det["boxes_3d"][:, [5, 3, 4]] / 2)  # (l, w, h) / 2 along (heading, left, up)
    quat = np.array(batch.column("Boxes3D:quaternions").to_pylist()[0])
    yaw = det["boxes_3d"][:, 6]
    np.testing.assert_allclose(quat, np.stack([0 * yaw, 0 * yaw, np.sin(yaw / 2), np.cos(yaw / 2)], 1), atol=1e-7)
    (strips,) = schemas[("batches", "/cameras/cam/image/detections")]
    segs = np.array(strips.column("LineStrips2D:strips").to_pylist()[0])  # (M, 2, 2)
    assert segs.shape[1:] == (2, 2) and len(segs) == 3 * 14  # 12 edges + the heading cross, all in front
    from reco.boxes import box_corners

    pix, _ = g.project(torch.from_numpy(box_corners(det["boxes_3d"][:1])), torch.from_numpy(K), torch.from_numpy(T))
    np.testing.assert_allclose(segs[0], pix[0, [0, 1]].numpy(), atol=1e-2)


def test_level_series_names(tmp_path):
    path = tmp_path / "level.rrd"
    with RerunLogger(path, "level") as logger:
        for i, level in enumerate([np.ones(6), {"near": np.ones(6), "far": np.zeros(6)}]):
            logger.log_frame("cam", i, 0.1 * i, None, "image/jpeg", K, T, SIZE, np.zeros(6), np.zeros(6), [20.0], None,
                             level=level)
    temporal, _, _ = read_rows(path)
    assert temporal["/cameras/cam/offsets/level/yaw_deg"] == 1
    assert temporal["/cameras/cam/offsets/level_near/yaw_deg"] == 1 and temporal["/cameras/cam/offsets/level_far/tz_m"] == 1
    assert temporal["/cameras/cam/offsets/near/yaw_deg"] == 2  # the estimates are not mixed with the levels


def test_recordings_of_one_replay_share_the_recording_id(tmp_path):
    for part in ("a", "b"):
        with RerunLogger(RerunSink("rrd", path=tmp_path / f"{part}.rrd"), "same-replay") as logger:
            logger.log_event("cam", 0.0, "INFO", part)
    ids = {RrdReader(tmp_path / f"{p}.rrd").recordings()[0].recording_id for p in ("a", "b")}
    assert ids == {"same-replay"}


def test_spawn_without_a_display_falls_back_to_a_file(tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    logger = RerunLogger(RerunSink("spawn", timeout_s=1.0), "headless", outputs_dir=tmp_path)
    with logger:
        write_replay(logger, frames=2)
    assert logger.sink_used == "rrd" and logger.path == tmp_path / "headless.rrd"
    assert len(logger.warnings) == 1 and "display" in logger.warnings[0] and str(logger.path) in logger.warnings[0]
    temporal, _, _ = read_rows(logger.path)
    assert temporal["/cameras/cam_a/offsets/far/yaw_deg"] == 2


def test_spawn_without_a_viewer_binary_falls_back_to_the_given_path(tmp_path, monkeypatch):
    monkeypatch.setenv("DISPLAY", ":0")  # pretend there is a display: the missing binary must still be caught
    target = tmp_path / "out" / "fallback.rrd"
    sink = RerunSink("spawn", path=target, executable_path=str(tmp_path / "no-such-rerun"), timeout_s=1.0)
    with RerunLogger(sink, "nobinary") as logger:
        logger.log_event("cam", 0.0, "ERROR", "x")
    assert logger.path == target and target.exists()
    assert "no viewer binary" in logger.warnings[0]


def test_connect_to_nothing_falls_back_to_a_file(tmp_path):
    with socket.socket() as s:  # a free local port, closed again: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    sink = RerunSink("connect", url=f"rerun+http://127.0.0.1:{port}/proxy", timeout_s=0.5)
    with RerunLogger(sink, "noviewer", outputs_dir=tmp_path) as logger:
        logger.log_event("cam", 0.0, "INFO", "x")
    assert logger.path == tmp_path / "noviewer.rrd" and logger.path.exists()
    assert "nothing listens" in logger.warnings[0]


def test_sink_validation():
    with pytest.raises(ValueError):
        RerunSink("bogus")
    with pytest.raises(ValueError):
        RerunSink("rrd")


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # read while still open: no footer yet
def test_the_stream_is_written_as_the_replay_goes(tmp_path):
    # A long replay flushes the SDK's queues every few frames: they must not hold the log until the end.
    path = tmp_path / "live.rrd"
    logger = RerunLogger(RerunSink("rrd", path=path), "live", stream_flush_frames=4)
    try:
        write_replay(logger, frames=4)  # 8 frames, two cameras: flushed twice
        images = sum(chunk.to_record_batch().num_rows for chunk in RrdReader(path).stream()
                     if chunk.entity_path.endswith("/image"))
        assert images == 8
    finally:
        logger.close()


def test_a_file_gets_few_large_chunks_a_viewer_short_ones(tmp_path):
    # Every chunk costs the SDK an index entry until the file is closed: a file's series go out in long batches.
    path = tmp_path / "chunks.rrd"
    with RerunLogger(RerunSink("rrd", path=path), "chunks", stream_flush_frames=0) as logger:
        write_replay(logger, frames=20)  # 40 log_frame calls
    assert logger.series_batch_frames == 100
    series = "/cameras/cam_a/offsets/near/yaw_deg"
    temporal = [c for c in RrdReader(path).stream() if c.entity_path == series and not c.is_static]
    assert len(temporal) == 1 and temporal[0].to_record_batch().num_rows == 20
    live = RerunLogger(RerunSink("connect", url="rerun+http://127.0.0.1:1/proxy", timeout_s=0.1), "live-chunks",
                       outputs_dir=tmp_path)
    live.close()
    assert live.series_batch_frames == 16  # asked for a viewer, even where it fell back to a file


def test_overlays_never_reach_outside_the_image(tmp_path):
    # A car 6 m ahead and 4 m to the side is partly out of frame: its edges stop at the image border.
    det = {"boxes_3d": np.array([[6.0, 4.0, 0.8, 1.8, 1.6, 4.2, 0.0], [25.0, 2.0, 0.8, 1.8, 1.6, 4.2, 0.3]]),
           "scores": np.array([0.9, 0.8]), "classes": np.array(["Car", "Car"])}
    path = tmp_path / "clip.rrd"
    with RerunLogger(path, "clip") as logger:
        logger.log_frame("cam", 0, 0.0, None, "image/jpeg", K, T, SIZE, np.zeros(6), np.zeros(6), [20.0], det)
    _, _, schemas = read_rows(path)
    (strips,) = schemas[("batches", "/cameras/cam/image/detections")]
    segs = np.array(strips.column("LineStrips2D:strips").to_pylist()[0])
    assert len(segs) > 14  # the far car whole, the near one in part
    assert (segs[..., 0] >= -1e-3).all() and (segs[..., 0] <= SIZE[0] + 1e-3).all()
    assert (segs[..., 1] >= -1e-3).all() and (segs[..., 1] <= SIZE[1] + 1e-3).all()


def test_clip_segments_keeps_inside_cuts_crossing_drops_outside():
    seg = np.array([[[10, 10], [20, 20]], [[-10, 5], [10, 5]], [[-10, -10], [-5, -20]]], dtype=float)
    out, keep = clip_segments(seg, 100, 50)
    assert keep.tolist() == [True, True, False]
    np.testing.assert_allclose(out[0], seg[0])
    np.testing.assert_allclose(out[1], [[0, 5], [10, 5]])


def test_bev_cells_without_data_are_covered_by_a_grey_mask_sent_when_it_changes(tmp_path):
    path = tmp_path / "maps.rrd"
    grid = np.full((6, 8), np.nan, np.float32)
    grid[2:, 2:6] = 0.5
    with RerunLogger(path, "maps") as logger:
        for i in range(3):
            logger.log_maps("cam", i, 0.1 * i, {"noisy": grid}, GRID)
    temporal, static, schemas = read_rows(path)
    assert temporal["/cameras/cam/bev/noisy"] == 3
    assert temporal["/cameras/cam/bev/noisy/no_data"] == 1  # the same mask: sent once
    (batch,) = schemas[("batches", "/cameras/cam/bev/noisy/no_data")]
    assert "Image:buffer" in batch.schema.names
    rgba = np.asarray(batch.column("Image:buffer").to_pylist()[0], dtype=np.uint8).reshape(6, 8, 4)
    shown = grid[::-1, ::-1]  # as the map is drawn: forward up, left left
    assert (rgba[np.isnan(shown)] == NO_DATA_RGBA).all() and (rgba[~np.isnan(shown), 3] == 0).all()
    assert static["/cameras/cam/bev_scale"] == 1 and static["/cameras/cam/bev_scale/ticks"] == 1


def test_tolerance_band_and_episode_spans_are_series_in_the_offset_plots(tmp_path):
    path = tmp_path / "band.rrd"
    with RerunLogger(path, "band") as logger:
        for i in range(10):
            logger.log_frame("cam", i, 1.0 * i, None, "image/jpeg", K, T, SIZE, np.zeros(6), np.zeros(6), [20.0], None)
        logger.log_tolerance_band("cam", 0.0, 9.0, np.zeros(6), np.full(6, 0.2))
        logger.log_episode("cam", "persistent", "yaw", 4.0, 9.0, 0.6)
        logger.log_verdict("cam", "drift", ["yaw from 4.0 s"])
    temporal, static, schemas = read_rows(path)
    for group in ("band_low", "band_high"):
        assert temporal[f"/cameras/cam/offsets/{group}/yaw_deg"] == 2
    span = "/cameras/cam/offsets/episodes/yaw_deg/persistent_0"
    assert temporal[span] == 2 and static[span] == 1
    (batch,) = schemas[("batches", span)]
    assert batch.column("frame").to_pylist() == [4, 9]  # the frames logged at the span's start and end
    assert static["/cameras/cam/verdict"] == 1


def test_one_layout_sent_once_a_calibration_is_known(tmp_path):
    assert tab_names(["a"]) == ["a", "world (3D)"]
    assert tab_names(["a", "b"]) == ["overview", "a", "b", "world (3D)"]
    path = tmp_path / "bp.rrd"
    with RerunLogger(path, "bp") as logger:
        logger.send_blueprint(["cam"])
        assert logger._blueprint_pending is not None  # waits for the image size and the camera pose
        logger.log_camera("cam", K, T, SIZE)
        assert logger._blueprint_pending is None
    assert len(RrdReader(path).blueprints()) == 1
    eye = CameraGeometry.from_extrinsic(T, SIZE).eye()
    assert eye is not None

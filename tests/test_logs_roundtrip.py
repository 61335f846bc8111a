"""simulate -> MCAP -> reader: every frame back with its calibration, extrinsic and ground truth, in all encodings."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from reco.data.synthetic import SyntheticWorld
from reco.geometry import apply_offset, camera_height_and_depression, relative_offset
from reco_monitor.logs import LogError, LogWriter, open_log
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import BASE_TIME_NS, encode_image, simulate

TINY = """
name = "tiny"
duration_s = 3
fps = 10
seed = 11
site = "junction-d"
image_size = [160, 90]

[[perturbation]]
kind = "jitter"
axis = "yaw"
start_s = 0.5
duration_s = 1.0
amplitude = 1.0
frequency_hz = 2.0

[[perturbation]]
kind = "step"
axis = "tz"
start_s = 1.2
amplitude = -0.2

[[recalibration]]
at_s = 2.0

[noise]
axes = ["pitch"]
sigma = [0.02]
"""


@pytest.fixture(scope="module")
def tiny():
    return parse_scenario(TINY, source="tiny.toml")


@pytest.fixture(scope="module")
def logs(tiny, tmp_path_factory):
    folder = tmp_path_factory.mktemp("logs")
    return {enc: simulate(tiny, folder / f"tiny_{enc}.mcap", encoding=enc, republish_s=1.0).path
            for enc in ("protobuf", "json", "ros2")}


def _world(scenario):
    cam = scenario.cameras[0]
    return SyntheticWorld(cam.make_site(), image_size=scenario.image_size, seed=cam.seed, camera=cam.name)


def test_every_frame_with_its_calibration_and_ground_truth(tiny, logs):
    world = _world(tiny)
    timeline = tiny.timeline("cam0")
    T0 = torch.from_numpy(world.T_nominal)
    reader = open_log(logs["protobuf"])
    assert reader.used_summary and not reader.warnings
    assert [c.name for c in reader.cameras] == ["cam0"]
    assert reader.cameras[0].image_count == tiny.n_frames
    assert reader.scenario_text == tiny.text
    frames = list(reader.iter_frames())
    assert len(frames) == tiny.n_frames == 30
    for i, frame in enumerate(frames):
        t_s = i / tiny.fps
        assert frame.index == i and frame.camera == "cam0" and frame.usable
        assert frame.t_s == pytest.approx(t_s, abs=1e-9)
        assert frame.log_time_ns == BASE_TIME_NS + round(i * 1e8)
        np.testing.assert_allclose(frame.K, world.K, rtol=0, atol=1e-12)
        assert frame.image_size == (160, 90)
        # Calibration republished every second; the recalibration at 2 s changes the extrinsic.
        assert frame.calibration_t_s == pytest.approx(math.floor(t_s + 1e-9))
        T_expected = apply_offset(T0, torch.from_numpy(timeline.nominal_rad_m(i))).numpy()
        np.testing.assert_allclose(frame.T_nominal, T_expected, atol=1e-12)
        offset_render = timeline.offset_rad_m(i)
        if t_s < 2.0:
            np.testing.assert_allclose(frame.T_nominal, world.T_nominal, atol=1e-12)
            expected = offset_render
        else:
            expected = relative_offset(torch.from_numpy(T_expected), apply_offset(T0, torch.from_numpy(offset_render)))
            expected = expected.numpy()
        np.testing.assert_allclose(frame.offset_true, expected, atol=1e-12)
        assert frame.truth.frame_index == i
        assert frame.episodes == timeline.episodes_at(i)
    # After the recalibration the true offset is ~0 again (only noise): the calibration caught up.
    assert abs(frames[25].offset_true[5]) < 1e-9 and abs(frames[15].offset_true[5] + 0.2) < 1e-9
    assert {e.source for e in frames[8].episodes} == {"jitter"}
    assert {e.source for e in frames[15].episodes} == {"jitter", "step"}  # the jitter window is [0.5, 1.5] s
    assert {e.source for e in frames[16].episodes} == {"step"} and frames[25].episodes == ()


def test_boxes_and_image_match_the_renderer(tiny, logs):
    world = _world(tiny)
    timeline = tiny.timeline("cam0")
    frames = {f.index: f for f in open_log(logs["protobuf"]).iter_frames()}
    for i in (0, 17):
        sample = world.render(i / tiny.fps, timeline.offset_rad_m(i))
        frame = frames[i]
        decoded = frame.decode()
        assert decoded.image.shape == (90, 160, 3)
        jpeg = encode_image(sample.image, "jpeg", 80)
        assert frame.data == jpeg
        assert np.array_equal(decoded.image, cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), 1),
                                                          cv2.COLOR_BGR2RGB))
        np.testing.assert_array_equal(decoded.boxes_3d, sample.boxes_3d)
        np.testing.assert_array_equal(decoded.boxes_2d, sample.boxes_2d)
        assert list(decoded.classes) == list(sample.classes)
        np.testing.assert_array_equal(decoded.truncation, sample.truncation)
        np.testing.assert_array_equal(decoded.occlusion, sample.occlusion)
        assert decoded.num_objects > 0
        np.testing.assert_allclose(decoded.offset_true, frame.offset_true)


def test_three_encodings_read_back_the_same(logs):
    per_encoding = {enc: list(open_log(path).iter_frames()) for enc, path in logs.items()}
    reference = per_encoding["protobuf"]
    for enc in ("json", "ros2"):
        reader = open_log(logs[enc])
        assert reader.cameras[0].encoding == enc
        frames = per_encoding[enc]
        assert len(frames) == len(reference)
        for a, b in zip(reference, frames):
            assert (a.index, a.log_time_ns, a.camera, a.format, a.image_size) == (
                b.index, b.log_time_ns, b.camera, b.format, b.image_size)
            assert a.data == b.data
            np.testing.assert_array_equal(a.K, b.K)
            np.testing.assert_allclose(a.T_nominal, b.T_nominal, atol=1e-15)
            np.testing.assert_allclose(a.offset_true, b.offset_true, atol=1e-15)
            assert a.episodes == b.episodes
            np.testing.assert_array_equal(a.truth.boxes["boxes_3d"], b.truth.boxes["boxes_3d"])
            assert list(a.truth.boxes["classes"]) == list(b.truth.boxes["classes"])
        assert np.array_equal(reference[7].decode().image, frames[7].decode().image)


def test_frame_transform_is_the_camera_pose_in_ego(tiny, logs):
    """The transform on /tf carries C = inv(T): translation = optical centre (height up), rotation camera->ego."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    world = _world(tiny)
    with open(logs["protobuf"], "rb") as f:
        _, _, _, msg = next(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=["/tf"]))
    (tf,) = msg.transforms
    assert (tf.parent_frame_id, tf.child_frame_id) == ("ego", "cam0")
    site = tiny.cameras[0].make_site()
    assert (tf.translation.x, tf.translation.y) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert tf.translation.z == pytest.approx(site.height_m, abs=1e-12)
    q = np.array([tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w])
    x, y, z, w = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    # Camera z (optical axis) in ego points forward and down by the depression angle.
    axis = R @ np.array([0.0, 0.0, 1.0])
    assert math.degrees(math.asin(-axis[2])) == pytest.approx(site.depression_deg, abs=1e-9)
    assert axis[0] > 0.9
    reader = open_log(logs["protobuf"])
    np.testing.assert_allclose(reader.cameras[0].T_nominal, world.T_nominal, atol=1e-12)
    height, depression = camera_height_and_depression(torch.from_numpy(reader.cameras[0].T_nominal))
    assert float(height) == pytest.approx(site.height_m) and math.degrees(float(depression)) == pytest.approx(
        site.depression_deg)


def test_time_window_reads_only_what_it_needs(tmp_path, monkeypatch):
    """A window far into the log finds the calibration latched at t=0 without decompressing the chunks between."""
    import mcap.reader

    scenario = parse_scenario(TINY.replace("duration_s = 3", "duration_s = 10"), source="tiny.toml")
    path = simulate(scenario, tmp_path / "long.mcap", republish_s=None).path
    decompressed = []
    original = mcap.reader.breakup_chunk

    def counting(chunk, validate_crc=False):
        decompressed.append(chunk.message_start_time)
        return original(chunk, validate_crc)

    reader = open_log(path, start_s=6.0, end_s=7.5)
    monkeypatch.setattr(mcap.reader, "breakup_chunk", counting)
    frames = list(reader.iter_frames())
    assert [round(f.t_s, 3) for f in frames] == pytest.approx([6.0 + 0.1 * k for k in range(15)])
    assert all(f.usable for f in frames)
    # Published at 0 s and at the recalibration (2 s) only: both latched long before the window.
    assert all(f.calibration_t_s == 2.0 and f.transform_t_s == 2.0 for f in frames)
    assert frames[0].index == 0  # indices count within the iteration
    assert len(decompressed) <= 5  # 1 s chunks: the window's 2-3, plus the ones holding the latched state
    assert len(set(decompressed)) < 10


def test_reduced_decoding_scales_intrinsics(logs):
    frame = next(open_log(logs["protobuf"]).iter_frames())
    full = frame.decode(1)
    for reduce in (2, 4, 8):
        small = frame.decode(reduce)
        assert small.image.shape[:2] == (math.ceil(90 / reduce), math.ceil(160 / reduce))
        np.testing.assert_allclose(small.K[:2], full.K[:2] / reduce)
        np.testing.assert_allclose(small.boxes_2d, full.boxes_2d / reduce)
    with pytest.raises(ValueError):
        frame.decode(3)


def test_deterministic_output(tiny, logs, tmp_path):
    again = simulate(tiny, tmp_path / "again.mcap", encoding="protobuf", republish_s=1.0).path
    assert again.read_bytes() == logs["protobuf"].read_bytes()


def _jpeg(value: int, size=(32, 24)) -> bytes:
    img = np.full((size[1], size[0], 3), value, np.uint8)
    return cv2.imencode(".jpg", img)[1].tobytes()


def _K(f: float) -> np.ndarray:
    return np.array([[f, 0, 16.0], [0, f, 12.0], [0, 0, 1.0]])


def _T(height: float, depression_deg: float = 10.0) -> np.ndarray:
    from reco.geometry import nominal_extrinsic

    return nominal_extrinsic(height, math.radians(depression_deg)).numpy()


@pytest.mark.parametrize("encoding", ["protobuf", "json", "ros2"])
def test_calibration_changing_mid_log_pairs_with_latest_at_or_before(tmp_path, encoding):
    path = tmp_path / f"change_{encoding}.mcap"
    s = 1_000_000_000
    with LogWriter(path, encoding=encoding, transforms="per_camera" if encoding == "json" else "combined") as w:
        w.add_camera("cam0", 32, 24, _K(30.0), _T(5.0))
        w.write_calibration(0, "cam0")
        w.write_transform(0)
        w.write_image("cam0", 0, _jpeg(10))
        w.write_image("cam0", s // 2, _jpeg(20))
        w.write_image("cam0", s, _jpeg(30))  # written before the new calibration of the same time
        w.write_calibration(s, "cam0", K=_K(40.0))
        w.write_transform(s, "cam0", T_nominal=_T(6.0))
        w.write_image("cam0", 3 * s // 2, _jpeg(40))
        w.write_calibration(2 * s, "cam0", K=_K(50.0))  # after the last image: never used
    frames = list(open_log(path).iter_frames())
    assert [f.K[0, 0] for f in frames] == [30.0, 30.0, 40.0, 40.0]
    heights = [float(camera_height_and_depression(torch.from_numpy(f.T_nominal))[0]) for f in frames]
    assert heights == pytest.approx([5.0, 5.0, 6.0, 6.0])
    assert [f.calibration_t_s for f in frames] == [0.0, 0.0, 1.0, 1.0]
    assert [f.truth for f in frames] == [None] * 4


def test_frames_before_the_first_calibration_are_flagged(tmp_path):
    path = tmp_path / "late.mcap"
    with LogWriter(path) as w:
        w.add_camera("cam0", 32, 24, _K(30.0), _T(5.0))
        w.write_image("cam0", 0, _jpeg(10))
        w.write_transform(50_000_000)
        w.write_image("cam0", 100_000_000, _jpeg(10))
        w.write_calibration(150_000_000, "cam0")
        w.write_image("cam0", 200_000_000, _jpeg(10))
    reader = open_log(path)
    assert reader.cameras[0].first_calibration_s == pytest.approx(0.15)
    frames = list(reader.iter_frames())
    assert [f.status for f in frames] == ["no_calibration", "no_calibration", "ok"]
    assert [f.usable for f in frames] == [False, False, True]
    assert reader.frames_unusable == 2 and reader.frames_yielded == 3
    with pytest.raises(LogError, match="no calibration published before it"):
        frames[0].decode()
    assert frames[2].decode().image.shape == (24, 32, 3)


def test_two_cameras_interleave_in_time_order(tmp_path):
    scenario = parse_scenario("""
duration_s = 1
fps = 10
image_size = [160, 90]
site = "intersection-b"
[[camera]]
name = "left"
[[camera]]
name = "right"
site = { name = "intersection-b", yaw_deg = -20.0 }
""")
    path = simulate(scenario, tmp_path / "two.mcap").path
    reader = open_log(path)
    assert [c.name for c in reader.cameras] == ["left", "right"]
    frames = list(reader.iter_frames())
    assert [f.camera for f in frames] == ["left", "right"] * 10
    assert [f.index for f in frames if f.camera == "right"] == list(range(10))
    assert all(a.log_time_ns <= b.log_time_ns for a, b in zip(frames, frames[1:]))
    right = [f for f in frames if f.camera == "right"]
    assert not np.allclose(right[0].T_nominal, frames[0].T_nominal)
    only = open_log(path, camera="right")
    assert [c.name for c in only.cameras] == ["right"]
    assert [f.camera for f in only.iter_frames()] == ["right"] * 10
    assert [c.name for c in open_log(path, topic="/left/image/compressed").cameras] == ["left"]
    with pytest.raises(LogError, match="no camera 'middle'"):
        open_log(path, camera="middle")
    with pytest.raises(LogError, match="no image topic"):
        open_log(path, topic="/nope")
    with pytest.raises(LogError, match="not after its start"):
        open_log(path, start_s=0.5, end_s=0.2)


def _long_log(path, n_frames: int) -> None:
    """A log of ``n_frames`` at 10 fps written directly (no rendering), with ground truth, 1 s chunks."""
    rng = np.random.default_rng(0)
    jpegs = [cv2.imencode(".jpg", rng.integers(0, 255, (36, 64, 3), dtype=np.uint8))[1].tobytes() for _ in range(8)]
    boxes = {"boxes_3d": rng.normal(size=(2, 7)), "classes": ["Car"] * 2}
    with LogWriter(path) as w:
        w.add_camera("cam0", 64, 36, _K(30.0), _T(6.0))
        for i in range(n_frames):
            t_ns = i * 100_000_000
            if i % 100 == 0:
                w.write_calibration(t_ns, "cam0")
                w.write_transform(t_ns)
            w.write_image("cam0", t_ns, jpegs[i % len(jpegs)])
            w.write_ground_truth("cam0", t_ns, np.zeros(6), boxes=boxes, frame_index=i)


@pytest.mark.slow
def test_memory_does_not_grow_with_log_length(tmp_path):
    """Reading (and decoding) a 10-minute log peaks at about the same Python memory as a 1-minute one."""
    import tracemalloc

    peaks = {}
    for minutes in (1, 10):
        path = tmp_path / f"{minutes}min.mcap"
        _long_log(path, minutes * 600)
        tracemalloc.start()
        count = 0
        for frame in open_log(path).iter_frames():
            if count % 10 == 0:
                frame.decode()
            count += 1
        peaks[minutes] = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert count == minutes * 600
    # The only thing that grows is the MCAP index (one chunk index per second of log, well under 1 KB each).
    assert peaks[10] < peaks[1] + 1.5 * 2**20, peaks
    assert peaks[10] < 8 * 2**20, peaks


def test_ground_truth_boxes_are_made_only_when_asked_for(tmp_path):
    """A sampled replay never asks for the boxes of the frames it leaves out, so reading does not build them."""
    path = tmp_path / "log.mcap"
    _long_log(path, 3)
    frames = list(open_log(path).iter_frames())
    assert all("boxes" not in f.truth.__dict__ for f in frames)  # not made while reading
    boxes = frames[1].truth.boxes
    assert boxes["boxes_3d"].shape == (2, 7) and list(boxes["classes"]) == ["Car", "Car"]
    assert "boxes" in frames[1].truth.__dict__ and "boxes" not in frames[0].truth.__dict__


def test_malformed_ground_truth_boxes_warn_and_keep_the_offset_truth(tmp_path, monkeypatch):
    import reco_monitor.logs.reader as reader_module

    path = tmp_path / "log.mcap"
    _long_log(path, 2)

    def broken(scene):
        raise ValueError("box_3d has 2 values, not 7")

    monkeypatch.setattr(reader_module, "boxes_from_scene", broken)
    log = open_log(path)
    frame = next(iter(log.iter_frames()))
    assert frame.truth.boxes is None and frame.truth.offset_true is not None
    assert any("ground-truth boxes of 'cam0' are malformed (ValueError: box_3d has 2 values, not 7); ignored" in w for w in log.warnings)

"""Raw images (``foxglove.RawImage``, ``sensor_msgs/msg/Image``) and compressed video (``foxglove.CompressedVideo``,
H.264 / H.265) as real recorders write them: decoded to the pixels they hold, in log order, with unsupported
encodings and keyframe-less streams skipped by name, never a traceback.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from reco.data.synthetic import SITES, SyntheticWorld
from reco_monitor.cli import main
from reco_monitor.logs import STATUS_OK, LogError, LogWriter, open_log
from reco_monitor.logs.raw import (
    STATUS_RAW_SIZE_MISMATCH,
    STATUS_UNSUPPORTED_ENCODING,
    RawLayout,
    decode_raw,
    encode_raw,
)
from reco_monitor.logs.video import STATUS_VIDEO_BEFORE_KEYFRAME, VideoEncoder, is_keyframe
from reco_monitor.monitor import MonitorOptions, monitor_log, summary_dict
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from scenarios import yaw_step

SIZE = (160, 96)
NS = 1_000_000_000
SHORT = """
duration_s = 2
fps = 5
seed = 3
site = "intersection-b"
image_size = [160, 96]
"""


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_replay_model(tiny_checkpoint, threads=1)


@pytest.fixture(scope="module")
def scene():
    world = SyntheticWorld(SITES["intersection-a"], image_size=SIZE, seed=1)
    return world, [world.render(0.2 * i).image for i in range(10)]


def cli(*args):
    result = CliRunner().invoke(main, list(map(str, args)))
    assert "Traceback" not in result.output, result.output
    return result


def replay_summary(model, path, **open_args):
    reader = open_log(path, **open_args)
    return summary_dict(monitor_log(reader, model, MonitorOptions(ReplayOptions(batch_size=4), maps_every=0)))


def write_log(path, world, write_frame, n, encoding="protobuf"):
    """A one-camera log: calibration and transform at 0, then ``write_frame(writer, i, t_ns)`` for i < n."""
    with LogWriter(path, encoding=encoding) as w:
        w.add_camera("cam0", SIZE[0], SIZE[1], world.K, world.T_nominal)
        w.write_calibration(0, "cam0")
        w.write_transform(0)
        for i in range(n):
            write_frame(w, i, int(0.2 * i * NS) + 1)
    return path


# ----------------------------------------------------------------------------- raw images


def test_raw_encodings_decode_to_the_image_they_hold_with_row_padding():
    rng = np.random.default_rng(0)
    rgb = cv2.GaussianBlur(rng.integers(0, 255, (24, 32, 3), np.uint8), (9, 9), 3)
    for encoding in ("rgb8", "bgr8"):
        data, layout = encode_raw(rgb, encoding, row_padding=7)
        assert layout.step == 32 * 3 + 7
        np.testing.assert_array_equal(decode_raw(data, layout), rgb)
    for encoding in ("bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8"):
        data, layout = encode_raw(rgb, encoding, row_padding=3)
        inner = (slice(3, -3), slice(3, -3))
        error = np.abs(decode_raw(data, layout)[inner].astype(int) - rgb[inner]).mean()
        assert error < 2.0, encoding  # a wrong pattern swaps red and blue: tens of levels off
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    data, layout = encode_raw(rgb, "mono8")
    np.testing.assert_array_equal(decode_raw(data, layout), np.repeat(grey[:, :, None], 3, axis=2))
    # 12-bit values in 16-bit words, big-endian, with padding: scaled so that the brightest pixel is 255
    words = (grey.astype(np.uint16) * 16).astype(">u2")
    padded = np.zeros((24, 32 * 2 + 4), np.uint8)
    padded[:, :64] = words.view(np.uint8).reshape(24, 64)
    out = decode_raw(padded.tobytes(), RawLayout(32, 24, 68, "mono16", big_endian=True))
    assert out[..., 0].max() == 255
    np.testing.assert_allclose(out[..., 0].astype(float), grey * 255.0 / grey.max(), atol=0.51)
    # UYVY (ROS "yuv422"): what OpenCV converts back from the same bytes
    yuv = np.full((24, 64), 128, np.uint8)
    yuv[:, 1::2] = grey
    np.testing.assert_array_equal(decode_raw(yuv.tobytes(), RawLayout(32, 24, 64, "yuv422"))[..., 1],
                                  cv2.cvtColor(yuv.reshape(24, 32, 2), cv2.COLOR_YUV2RGB_UYVY)[..., 1])


@pytest.mark.parametrize("encoding", ["protobuf", "json", "ros2"])
def test_a_raw_image_log_reads_back_the_pixels_written(scene, tmp_path, encoding):
    world, images = scene

    def frame(w, i, t_ns):
        data, layout = encode_raw(images[i], "bgr8", row_padding=16)
        w.write_raw_image("cam0", t_ns, data, layout.width, layout.height, layout.step, "bgr8")

    reader = open_log(write_log(tmp_path / f"raw-{encoding}.mcap", world, frame, 3, encoding))
    cam = reader.cameras[0]
    assert cam.image_format == "raw bgr8" and cam.image_size == SIZE and cam.image_topic == "/cam0/image/raw"
    frames = list(reader.iter_frames())
    assert [f.status for f in frames] == [STATUS_OK] * 3
    for f, rgb in zip(frames, images):
        sample = f.decode()
        np.testing.assert_array_equal(sample.image, rgb)
        np.testing.assert_allclose(sample.K, world.K)
    half = frames[0].decode(2)
    assert half.image.shape == (48, 80, 3) and half.K[0, 0] == pytest.approx(world.K[0, 0] / 2)


def test_an_unknown_raw_encoding_or_short_data_is_a_per_camera_skip_naming_it(model, tiny_checkpoint, scene,
                                                                                tmp_path):
    world, images = scene
    data, layout = encode_raw(images[0], "rgb8")

    def frame(w, i, t_ns):
        if i < 2:
            w.write_raw_image("cam0", t_ns, data, layout.width, layout.height, layout.step, "yuv444p")
        else:  # step * height bytes promised, one row short
            w.write_raw_image("cam0", t_ns, data[: -layout.step], layout.width, layout.height, layout.step, "rgb8")

    path = write_log(tmp_path / "odd.mcap", world, frame, 4)
    reader = open_log(path)
    assert [f.status for f in reader.iter_frames()] == [STATUS_UNSUPPORTED_ENCODING] * 2 + [STATUS_RAW_SIZE_MISMATCH] * 2
    assert any("'yuv444p' is not supported" in w for w in reader.warnings)
    with pytest.raises(LogError, match="unsupported_image_encoding"):
        next(reader.iter_frames()).decode()
    info = cli("info", path)
    assert info.exit_code == 0 and "raw image encoding 'yuv444p' is not supported" in info.output
    summary = replay_summary(model, path)
    assert summary["cameras"]["cam0"]["skipped_by_reason"] == {STATUS_RAW_SIZE_MISMATCH: 2,
                                                               STATUS_UNSUPPORTED_ENCODING: 2}
    out = tmp_path / "run"
    result = cli("replay", path, "--checkpoint", tiny_checkpoint, "--out", out, "--no-rerun", "-q", "--threads", "1")
    assert result.exit_code == 0, result.output
    assert "unsupported_image_encoding 2" in result.output


def test_a_raw_image_declaring_more_pixels_than_the_limits_is_refused_before_allocating(scene, tmp_path):
    world, _ = scene

    def frame(w, i, t_ns):
        w.write_raw_image("cam0", t_ns, b"\x00" * 64, 60000, 60000, 180000, "rgb8")

    reader = open_log(write_log(tmp_path / "huge-raw.mcap", world, frame, 2))
    assert reader.cameras[0].image_size == (60000, 60000)
    assert [f.status for f in reader.iter_frames()] == ["image_too_large"] * 2


# ----------------------------------------------------------------------------- video


@pytest.fixture(scope="module")
def h264_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("video") / "short-h264.mcap"
    simulate(parse_scenario(SHORT, "short.toml"), path, image_format="h264")
    return path


def test_an_h264_log_decodes_every_frame_close_to_the_rendered_image(h264_log, tmp_path):
    raw = tmp_path / "short-raw.mcap"
    simulate(parse_scenario(SHORT, "short.toml"), raw, image_format="raw")
    reader = open_log(h264_log)
    cam = reader.cameras[0]
    assert (cam.image_format, cam.image_size, cam.image_schema) == ("h264", SIZE, "foxglove.CompressedVideo")
    truth = list(open_log(raw).iter_frames())
    keyframes = []
    for f, t in zip(reader.iter_frames(), truth, strict=True):  # decoded as read, in log order
        assert f.status == STATUS_OK and f.t_s == t.t_s
        keyframes.append(is_keyframe(f.data, "h264"))
        error = np.abs(f.decode().image.astype(int) - t.decode().image).mean()
        assert error < 5.0, (f.index, error)  # CRF 20, chroma at half resolution: a few grey levels
        np.testing.assert_allclose(f.K, t.K)
        quarter = f.decode(4)  # asked again, smaller: scaled while converted, as JPEG's reduced decode
        assert quarter.image.shape == (24, 40, 3) and quarter.K[0, 0] == pytest.approx(cam.K[0, 0] / 4)
    assert keyframes == [True] + [False] * 4 + [True] + [False] * 4  # a keyframe every second
    assert reader.frames_yielded == 10


def test_a_video_frame_is_refused_once_the_next_keyframe_was_read_never_given_another_picture(h264_log):
    frames = list(open_log(h264_log).iter_frames())  # read to the end: only the last GOP is still held
    with pytest.raises(LogError, match="no longer decodable"):
        frames[2].decode()
    later = [f.decode().image for f in frames[5:]]
    np.testing.assert_array_equal(frames[6].decode().image, later[1])  # within the GOP: decoded again


@pytest.mark.parametrize("summary", [True, False])
def test_a_start_inside_a_gop_decodes_from_the_keyframe_before_it(h264_log, tmp_path, summary):
    whole = {round(f.t_s, 3): f.decode().image for f in open_log(h264_log).iter_frames()}
    path = h264_log
    if not summary:  # a recorder that died: the file is scanned, the video before the start still decoded
        path = tmp_path / "cut.mcap"
        data = h264_log.read_bytes()
        path.write_bytes(data[: len(data) - 300])
        assert not open_log(path).used_summary
    reader = open_log(path, start_s=0.55)  # keyframes at 0 and 1 s: frames 0.2 .. 0.4 decoded, not replayed
    times = []
    for f in reader.iter_frames():
        assert f.status == STATUS_OK and f.index == len(times)
        times.append(round(f.t_s, 1))
        np.testing.assert_array_equal(f.decode().image, whole[round(f.t_s, 3)])
    assert times == [0.6, 0.8, 1.0, 1.2, 1.4, 1.6, 1.8]


def test_an_h265_log_decodes(tmp_path):
    path = tmp_path / "short-h265.mcap"
    simulate(parse_scenario(SHORT, "short.toml"), path, image_format="h265", encoding="json")
    reader = open_log(path)
    assert reader.cameras[0].image_format == "h265" and reader.cameras[0].encoding == "json"
    images = [f.decode().image for f in reader.iter_frames()]  # decoded as read
    assert len(images) == 10 and all(im.shape == (96, 160, 3) for im in images)


def encoded(images, fmt="h264", gop=5):
    enc = VideoEncoder(fmt, SIZE[0], SIZE[1], 5.0, gop)
    return [enc.encode(im) for im in images]


@pytest.mark.parametrize("encoding", ["protobuf", "ros2"])
def test_frames_before_the_first_keyframe_are_skipped_and_the_rest_decode(model, scene, tmp_path, encoding):
    world, images = scene
    units = encoded(images)  # keyframes at 0 and 5: a recording that starts at 2 sees its first at 5
    path = write_log(tmp_path / "mid-gop.mcap", world, lambda w, i, t: w.write_video("cam0", t, units[i + 2]), 8,
                     encoding)
    assert open_log(path).cameras[0].image_size == SIZE  # from the first keyframe
    statuses = []
    for f in open_log(path).iter_frames():
        statuses.append(f.status)
        if f.usable:
            assert f.decode().image.shape == (96, 160, 3)
    assert statuses == [STATUS_VIDEO_BEFORE_KEYFRAME] * 3 + [STATUS_OK] * 5
    summary = replay_summary(model, path)
    cam = summary["cameras"]["cam0"]
    assert cam["skipped_by_reason"] == {STATUS_VIDEO_BEFORE_KEYFRAME: 3} and cam["frames_processed"] == 5


@pytest.mark.parametrize("summary", [True, False])
def test_a_video_without_any_keyframe_skips_every_frame_and_info_says_no_keyframe(model, tiny_checkpoint, scene,
                                                                                  tmp_path, summary):
    world, images = scene
    units = [u for u in encoded(images) if not is_keyframe(u, "h264")]
    path = write_log(tmp_path / "no-key.mcap", world, lambda w, i, t: w.write_video("cam0", t, units[i]), 4)
    if not summary:  # a recorder that died: no summary, the file is scanned
        data = path.read_bytes()
        path.write_bytes(data[: len(data) - 200])
    reader = open_log(path)
    assert reader.cameras[0].image_note == "no keyframe" and reader.cameras[0].image_size is None
    assert {f.status for f in reader.iter_frames()} == {STATUS_VIDEO_BEFORE_KEYFRAME}
    info = cli("info", path)
    assert info.exit_code == 0 and "h264" in info.output and "no keyframe" in info.output
    out = tmp_path / f"run-{summary}"
    result = cli("replay", path, "--checkpoint", tiny_checkpoint, "--out", out, "--no-rerun", "-q", "--threads", "1")
    assert result.exit_code == 0, result.output
    written = json.loads((out / "summary.json").read_text())
    assert set(written["cameras"]["cam0"]["skipped_by_reason"]) == {STATUS_VIDEO_BEFORE_KEYFRAME}


def test_an_unknown_video_format_is_a_per_camera_skip_naming_it(scene, tmp_path):
    world, images = scene
    units = encoded(images)
    path = write_log(tmp_path / "vp9.mcap", world, lambda w, i, t: w.write_video("cam0", t, units[i], "vp9"), 2)
    reader = open_log(path)
    assert reader.cameras[0].image_note == "video format 'vp9' is not supported"
    assert [f.status for f in reader.iter_frames()] == [STATUS_UNSUPPORTED_ENCODING] * 2
    assert cli("info", path).exit_code == 0


def test_the_simulator_refuses_an_unknown_image_format_in_one_line(tmp_path):
    result = cli("simulate", "--preset", "calm", "--duration", "1", "-o", tmp_path / "x.mcap", "--image-format", "gif")
    assert result.exit_code != 0 and "gif" in result.output


def test_the_simulator_says_so_when_this_pyav_build_cannot_encode_h265(tmp_path, monkeypatch):
    from reco_monitor.logs import video

    monkeypatch.setattr(video, "encoder_available", lambda fmt: fmt != "h265")
    result = cli("simulate", "--preset", "calm", "--duration", "1", "-o", tmp_path / "x.mcap", "--image-format", "h265")
    assert result.exit_code == 1 and "cannot encode h265 (no libx265)" in result.output
    assert not (tmp_path / "x.mcap").exists()


# ----------------------------------------------------------------------------- verdicts (slow)

YAW_STEP = yaw_step(12, 3.0)


@pytest.mark.slow
def test_raw_and_h264_logs_of_a_yaw_step_give_the_verdict_of_the_jpeg_log(tiny_checkpoint_480, tmp_path):
    model = load_replay_model(tiny_checkpoint_480, threads=1)
    scenario = parse_scenario(YAW_STEP, "yaw-step.toml")
    summaries = {}
    for fmt in ("jpeg", "raw", "h264"):
        path = tmp_path / f"yaw-{fmt}.mcap"
        simulate(scenario, path, image_format=fmt, jpeg_quality=85)
        result = monitor_log(open_log(path), model, MonitorOptions(ReplayOptions(batch_size=4, estimator="homography"),
                                                                    maps_every=0))
        summaries[fmt] = summary_dict(result)["cameras"]["cam0"]
    assert summaries["jpeg"]["verdict"] == "drift" and summaries["jpeg"]["drift_axes"] == ["yaw"]
    for fmt in ("raw", "h264"):
        cam = summaries[fmt]
        assert cam["frames_processed"] == cam["frames_total"] == 60
        assert (cam["verdict"], cam["drift_axes"]) == (summaries["jpeg"]["verdict"], summaries["jpeg"]["drift_axes"])
        assert cam["persistent_offset"]["yaw_deg"] == pytest.approx(summaries["jpeg"]["persistent_offset"]["yaw_deg"],
                                                                   abs=0.1)

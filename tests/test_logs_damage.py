"""Damaged and malformed logs: truncation and flipped bytes are salvaged with a warning; the rest are one-line errors."""

from __future__ import annotations

import io
import math
import struct

import cv2
import numpy as np
import pytest

from reco.geometry import nominal_extrinsic
from reco_monitor.logs import LogError, LogWriter, open_log
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate

SCENE = """
duration_s = 10
fps = 10
seed = 3
site = "intersection-b"
image_size = [160, 90]
[[perturbation]]
kind = "ramp"
axis = "yaw"
start_s = 1.0
end_s = 4.0
amplitude = 1.0
"""


@pytest.fixture(scope="module")
def scene():
    return parse_scenario(SCENE, source="scene.toml")


@pytest.fixture(scope="module")
def good(scene, tmp_path_factory):
    """The same scene with zstd, lz4 and uncompressed chunks (0.5 s each: twenty chunks)."""
    folder = tmp_path_factory.mktemp("good")
    return {c: simulate(scene, folder / f"good_{c}.mcap", compression=c, chunk_duration_s=0.5).path
            for c in ("zstd", "lz4", "none")}


def _frame_keys(path, **kwargs):
    return [(f.camera, f.log_time_ns, f.data) for f in open_log(path, **kwargs).iter_frames()]


def _cut(path, fraction, folder):
    data = path.read_bytes()
    out = folder / f"{path.stem}_cut{int(fraction * 100)}.mcap"
    out.write_bytes(data[: int(len(data) * fraction)])
    return out


def _image_records_complete_before(path, cut: int) -> int:
    """Images of an uncompressed log whose message record lies entirely before byte ``cut``."""
    data = path.read_bytes()
    pos, count = 8, 0
    image_channels = set()
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:  # chunk: walk its (uncompressed) records
            body = pos + 9
            (compression_len,) = struct.unpack_from("<I", data, body + 28)
            inner = body + 32 + compression_len + 8
            end = pos + 9 + length
            while inner < end:
                op, ln = struct.unpack_from("<BQ", data, inner)
                if op == 0x04:  # channel
                    (cid,) = struct.unpack_from("<H", data, inner + 9)
                    (tlen,) = struct.unpack_from("<I", data, inner + 13)  # after id and schema id
                    topic = data[inner + 17: inner + 17 + tlen].decode()
                    if topic.endswith("/image/compressed"):
                        image_channels.add(cid)
                elif op == 0x05:  # message
                    (cid,) = struct.unpack_from("<H", data, inner + 9)
                    if cid in image_channels and inner + 9 + ln <= cut:
                        count += 1
                inner += 9 + ln
        elif opcode == 0x0F:  # data end
            break
        pos += 9 + length
    return count


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("fraction", [0.1, 0.5, 0.9])
def test_truncated_log_yields_the_complete_frames_before_the_cut(good, tmp_path, compression, fraction):
    full = _frame_keys(good[compression])
    assert len(full) == 100
    cut = _cut(good[compression], fraction, tmp_path)
    reader = open_log(cut)
    assert not reader.used_summary and reader.scanned and reader.damaged
    frames = list(reader.iter_frames())
    keys = [(f.camera, f.log_time_ns, f.data) for f in frames]
    assert keys == full[: len(keys)]  # a prefix, in order, byte-identical
    assert all(f.usable for f in frames)
    # At least every chunk that ends before the cut (0.5 s = 5 frames each) ...
    assert len(keys) >= int(fraction * 100) - 5 - 2
    # ... and, without compression, exactly the images whose record is entirely before the cut.
    if compression == "none":
        assert len(keys) == _image_records_complete_before(good["none"], cut.stat().st_size)
    assert len(reader.warnings) == 1
    warning = reader.warnings[0]
    assert cut.name in warning and "truncated" in warning and "unknown" in warning
    assert reader.lost_bytes is not None and 0 < reader.lost_bytes < cut.stat().st_size
    assert f"{reader.lost_bytes:,} bytes" in warning
    assert reader.lost_frames is None
    for frame in frames[-3:]:
        assert frame.decode().image.shape == (90, 160, 3)


def test_truncated_log_with_a_time_window(good, tmp_path):
    cut = _cut(good["zstd"], 0.9, tmp_path)
    frames = list(open_log(cut, start_s=2.0, end_s=3.0).iter_frames())
    assert [round(f.t_s, 3) for f in frames] == pytest.approx([2.0 + 0.1 * k for k in range(10)])
    assert all(f.usable and f.calibration_t_s == 0.0 for f in frames)


def test_cut_inside_the_summary_loses_nothing(good, tmp_path):
    cut = _cut(good["zstd"], 0.995, tmp_path)
    reader = open_log(cut)
    assert len(list(reader.iter_frames())) == 100
    assert reader.lost_frames == 0 and reader.lost_bytes > 0
    assert "every message was read" in reader.warnings[0]


def test_cut_between_records_says_the_recording_was_not_closed(good, tmp_path):
    from mcap.reader import SeekingReader

    with open(good["zstd"], "rb") as f:
        summary = SeekingReader(f).get_summary()
    third = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[3]
    out = tmp_path / "boundary.mcap"
    out.write_bytes(good["zstd"].read_bytes()[: third.chunk_start_offset])
    reader = open_log(out)
    frames = list(reader.iter_frames())
    assert len(frames) == 15 and reader.lost_bytes == 0
    assert "not closed" in reader.warnings[0]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_flipped_byte_inside_a_chunk(good, tmp_path, compression):
    from mcap.reader import SeekingReader

    path = good[compression]
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
    chunks = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
    bad = chunks[4]
    data = bytearray(path.read_bytes())
    data[bad.chunk_start_offset + bad.chunk_length // 2] ^= 0xFF
    out = tmp_path / f"flipped_{compression}.mcap"
    out.write_bytes(bytes(data))
    reader = open_log(out)
    assert reader.used_summary
    frames = list(reader.iter_frames())
    full = _frame_keys(path)
    assert [(f.camera, f.log_time_ns, f.data) for f in frames] == full[:20]  # chunks 0-3 of 0.5 s
    assert reader.damaged and len(reader.warnings) == 1
    assert "damaged chunk" in reader.warnings[0] and out.name in reader.warnings[0]
    assert reader.lost_frames == 80
    assert reader.lost_bytes > 0


def _jpeg() -> bytes:
    return cv2.imencode(".jpg", np.zeros((24, 32, 3), np.uint8))[1].tobytes()


def _K() -> np.ndarray:
    return np.array([[30.0, 0, 16.0], [0, 30.0, 12.0], [0, 0, 1.0]])


def _T() -> np.ndarray:
    return nominal_extrinsic(5.0, math.radians(10.0)).numpy()


def _one_line_error(path, *words):
    with pytest.raises(LogError) as info:
        open_log(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message
    for word in words:
        assert word in message
    return message


def test_garbage_empty_and_tiny_files(tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(np.random.default_rng(0).bytes(4096))
    _one_line_error(garbage, "not an MCAP file")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    _one_line_error(empty, "empty file")
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(b"\x89MCA")
    _one_line_error(tiny, "too short")
    folder = tmp_path / "folder.mcap"
    folder.mkdir()
    _one_line_error(folder, "folder")
    _one_line_error(tmp_path / "missing.mcap", "cannot read")


def test_no_image_channel(tmp_path):
    path = tmp_path / "no_images.mcap"
    with LogWriter(path) as w:
        w.add_camera("cam0", 32, 24, _K(), _T())
        w.write_calibration(0, "cam0")
        w.write_transform(0)
    _one_line_error(path, "no image channel")


@pytest.mark.parametrize("encoding", ["protobuf", "ros2"])
def test_image_without_any_calibration(tmp_path, encoding):
    path = tmp_path / f"no_calibration_{encoding}.mcap"
    with LogWriter(path, encoding=encoding) as w:
        w.add_camera("cam0", 32, 24, _K(), _T())
        w.write_transform(0)
        w.write_image("cam0", 0, _jpeg())
    _one_line_error(path, "camera 'cam0'", "has no calibration")


def test_calibration_of_another_camera_only(tmp_path):
    path = tmp_path / "other_calibration.mcap"
    with LogWriter(path) as w:
        w.add_camera("cam0", 32, 24, _K(), _T())
        w.add_camera("cam9", 32, 24, _K(), _T())
        w.write_calibration(0, "cam9")
        w.write_transform(0)
        w.write_image("cam0", 0, _jpeg())
    _one_line_error(path, "frame_id 'cam0'")


def test_image_without_any_extrinsic(tmp_path):
    path = tmp_path / "no_transform.mcap"
    with LogWriter(path) as w:
        w.add_camera("cam0", 32, 24, _K(), _T())
        w.write_calibration(0, "cam0")
        w.write_image("cam0", 0, _jpeg())
    _one_line_error(path, "has no extrinsic")


def test_truncated_before_any_image(good, tmp_path):
    out = tmp_path / "header_only.mcap"
    out.write_bytes(good["zstd"].read_bytes()[:200])
    _one_line_error(out, "truncated", "no image channel")


def test_unchunked_log_without_summary_is_read_by_scanning(tmp_path):
    """Some recorders write messages outside chunks and no summary: read linearly, no warning."""
    from mcap.writer import IndexType, Writer

    from reco_monitor.logs.writer import LogWriter as _  # noqa: F401  (same schemas as below)
    from mcap_protobuf.schema import build_file_descriptor_set
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform

    buf = io.BytesIO()
    writer = Writer(buf, use_chunking=False, index_types=IndexType.NONE, repeat_channels=False,
                    repeat_schemas=False, use_statistics=False, use_summary_offsets=False)
    writer.start()
    ids = {}
    for topic, cls in (("/c/cal", CameraCalibration), ("/c/tf", FrameTransform), ("/c/img", CompressedImage)):
        sid = writer.register_schema(cls.DESCRIPTOR.full_name, "protobuf",
                                     build_file_descriptor_set(cls).SerializeToString())
        ids[topic] = writer.register_channel(topic, "protobuf", sid)
    cal = CameraCalibration(frame_id="c", width=32, height=24, K=list(_K().reshape(-1)))
    tf = FrameTransform(parent_frame_id="ego", child_frame_id="c")
    tf.translation.z = 5.0
    tf.rotation.w = 1.0
    writer.add_message(ids["/c/cal"], 0, cal.SerializeToString(), 0)
    writer.add_message(ids["/c/tf"], 0, tf.SerializeToString(), 0)
    for i in range(3):
        img = CompressedImage(frame_id="c", format="jpeg", data=_jpeg())
        writer.add_message(ids["/c/img"], i * 100_000_000, img.SerializeToString(), 0)
    writer.finish()
    path = tmp_path / "unchunked.mcap"
    path.write_bytes(buf.getvalue())
    reader = open_log(path)
    assert not reader.used_summary and not reader.warnings and not reader.damaged
    frames = list(reader.iter_frames())
    assert len(frames) == 3 and all(f.usable for f in frames)
    np.testing.assert_allclose(frames[0].T_nominal[:3, :3], np.eye(3))
    np.testing.assert_allclose(frames[0].T_nominal[:3, 3], [0, 0, -5.0])  # T = inv(C): the pose was 5 m up

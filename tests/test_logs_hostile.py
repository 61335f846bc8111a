"""Hostile logs: sizes that would make the reader allocate or loop without bound.

Images whose headers declare 60000x60000 pixels, chunks that declare gigabytes, nonsense calibrations, and
transform messages with more entries than any site has. Each becomes skipped frames with their reason, or
damage the reader accounts for, never a traceback; ``info`` and ``replay`` say so.
"""

from __future__ import annotations

import json
import struct
import zlib

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from reco.data.synthetic import SITES, SyntheticWorld
from reco_monitor.cli import main
from reco_monitor.logs import STATUS_IMAGE_TOO_LARGE, STATUS_OK, LogError, LogWriter, ReaderLimits, open_log
from reco_monitor.monitor import MonitorOptions, monitor_log, summary_dict
from reco_monitor.replay import ReplayOptions, load_replay_model

SIZE = (160, 96)
NS = 1_000_000_000
HUGE = 60000


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_replay_model(tiny_checkpoint, threads=1)


@pytest.fixture(scope="module")
def scene():
    sample = SyntheticWorld(SITES["intersection-a"], image_size=SIZE, seed=1).render(1.0)
    bgr = cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR)
    return sample, cv2.imencode(".jpg", bgr)[1].tobytes(), cv2.imencode(".png", bgr)[1].tobytes()


def huge_jpeg(jpeg: bytes, width: int = HUGE, height: int = HUGE) -> bytes:
    """The JPEG with its frame header (SOF0) claiming ``width`` x ``height`` pixels."""
    pos = jpeg.index(b"\xff\xc0")
    return jpeg[:pos + 5] + struct.pack(">HH", height, width) + jpeg[pos + 9:]


def huge_png(png: bytes, width: int = HUGE, height: int = HUGE) -> bytes:
    """The PNG with its IHDR chunk claiming ``width`` x ``height`` pixels (CRC recomputed)."""
    ihdr = b"IHDR" + struct.pack(">II", width, height) + png[24:29]
    return png[:12] + ihdr + struct.pack(">I", zlib.crc32(ihdr)) + png[33:]


def write_log(path, cameras, images, **writer_args):
    """``cameras``: name -> (K, T, (width, height) of the calibration); ``images``: (camera, bytes, format)
    at 0.2 s spacing, after the calibrations and transforms at 0."""
    with LogWriter(path, **writer_args) as w:
        for name, (K, T, size) in cameras.items():
            w.add_camera(name, size[0], size[1], K, T)
            w.write_calibration(0, name)
        w.write_transform(0)
        for i, (name, data, fmt) in enumerate(images):
            w.write_image(name, int(0.2 * i * NS) + 1, data, fmt)
    return path


def replay_summary(model, path, **open_args):
    reader = open_log(path, **open_args)
    return summary_dict(monitor_log(reader, model, MonitorOptions(ReplayOptions(batch_size=4), maps_every=0)))


def cli(*args):
    result = CliRunner().invoke(main, list(map(str, args)))
    assert "Traceback" not in result.output, result.output
    return result


def test_image_header_limits():
    limits = ReaderLimits()
    assert not limits.image_too_large((1920, 1080)) and not limits.image_too_large(None)
    assert limits.image_too_large((HUGE, HUGE)) and limits.image_too_large((16385, 10))
    assert limits.image_too_large((10000, 10000))  # 100 Mpixel: each side is allowed, not the area


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_an_image_declaring_60000x60000_pixels_is_skipped_not_decoded(model, tiny_checkpoint, scene, tmp_path, fmt):
    sample, jpeg, png = scene
    good = jpeg if fmt == "jpeg" else png
    huge = huge_jpeg(jpeg) if fmt == "jpeg" else huge_png(png)
    cams = {"cam0": (sample.K, sample.T_nominal, SIZE)}
    # The first image is the huge one: it is what info reports the camera's size from.
    path = write_log(tmp_path / f"huge-{fmt}.mcap", cams, [("cam0", huge, fmt), ("cam0", good, fmt),
                                                          ("cam0", huge, fmt), ("cam0", good, fmt)])
    reader = open_log(path)
    assert reader.cameras[0].image_size == (HUGE, HUGE)
    statuses = [f.status for f in reader.iter_frames()]
    assert statuses == [STATUS_IMAGE_TOO_LARGE, STATUS_OK, STATUS_IMAGE_TOO_LARGE, STATUS_OK]
    frame = next(reader.iter_frames())
    with pytest.raises(LogError, match="image_too_large"):
        frame.decode()
    summary = replay_summary(model, path)
    cam = summary["cameras"]["cam0"]
    assert cam["frames_total"] == 4 and cam["frames_processed"] == 2
    assert cam["skipped_by_reason"] == {STATUS_IMAGE_TOO_LARGE: 2}
    result = cli("info", path)
    assert result.exit_code == 0 and f"{HUGE}x{HUGE}" in result.output
    out = tmp_path / f"run-{fmt}"
    result = cli("replay", path, "--checkpoint", tiny_checkpoint, "--out", out, "--no-rerun", "-q",
                 "--threads", "1")
    assert result.exit_code == 0, result.output
    written = json.loads((out / "summary.json").read_text())
    assert written["cameras"]["cam0"]["skipped_by_reason"] == {STATUS_IMAGE_TOO_LARGE: 2}


def chunk_extents(path):
    """``[(offset, length)]`` of the log's chunk records, bytes, from its summary."""
    with open(path, "rb") as f:
        indexes = make_reader(f).get_summary().chunk_indexes
    return sorted((ci.chunk_start_offset, ci.chunk_length) for ci in indexes)


def declare_uncompressed(data: bytearray, chunk_offset: int, size: int) -> None:
    """Overwrite the uncompressed size a chunk record declares (opcode, length, start, end, then the size)."""
    data[chunk_offset + 25: chunk_offset + 33] = struct.pack("<Q", size)


@pytest.mark.parametrize("summary", [True, False])
def test_a_chunk_declaring_gigabytes_uncompressed_is_refused_as_damage(model, scene, tmp_path, summary):
    sample, jpeg, _ = scene
    cams = {"cam0": (sample.K, sample.T_nominal, SIZE)}
    clean = write_log(tmp_path / "clean.mcap", cams, [("cam0", jpeg, "jpeg")] * 6, chunk_duration_s=0.5)
    chunks = chunk_extents(clean)
    assert len(chunks) >= 2
    last, length = chunks[-1]
    data = bytearray(clean.read_bytes())
    declare_uncompressed(data, last, 8 * 2**30)  # the last chunk claims 8 GiB
    if not summary:  # a recorder that died after writing that chunk: no summary, the file is scanned
        data = data[: last + length]
    path = tmp_path / ("big-chunk.mcap" if summary else "big-chunk-cut.mcap")
    path.write_bytes(bytes(data))
    reader = open_log(path)
    frames = list(reader.iter_frames())
    assert reader.damaged and 0 < len(frames) < 6
    assert any("above the limit" in w for w in reader.warnings), reader.warnings
    summary_ = replay_summary(model, path)
    cam = summary_["cameras"]["cam0"]
    assert cam["frames_processed"] + cam["frames_skipped"] == cam["frames_total"] == len(frames)
    assert summary_["damage"]["damaged"]
    result = cli("info", path)
    assert result.exit_code == 0 and "above the limit" in result.output


def test_a_small_chunk_limit_refuses_every_chunk_above_it(scene, tmp_path):
    sample, jpeg, _ = scene
    path = write_log(tmp_path / "log.mcap", {"cam0": (sample.K, sample.T_nominal, SIZE)}, [("cam0", jpeg, "jpeg")] * 4)
    with pytest.raises(LogError, match="log.mcap"):  # not even the first chunk (calibration, images) is read
        open_log(path, limits=ReaderLimits(max_chunk_uncompressed_bytes=1000))


@pytest.mark.parametrize("case, reason", [
    ("nan_focal", "calibration_not_finite"),
    ("inf_centre", "calibration_not_finite"),
    ("zero_focal", "bad_intrinsics"),
    ("huge_focal", "bad_intrinsics"),
    ("centre_far_outside", "bad_intrinsics"),
    ("huge_size", "bad_intrinsics"),
])
def test_a_nonsense_calibration_skips_only_its_camera(model, scene, tmp_path, case, reason):
    sample, jpeg, _ = scene
    K, size = sample.K.copy(), SIZE
    if case == "nan_focal":
        K[0, 0] = np.nan
    elif case == "inf_centre":
        K[1, 2] = np.inf
    elif case == "zero_focal":
        K[0, 0] = 0.0
    elif case == "huge_focal":
        K[0, 0] = K[1, 1] = 5e6
    elif case == "centre_far_outside":
        K[0, 2] = 50 * SIZE[0]
    elif case == "huge_size":
        size = (10 * SIZE[0], 1_000_000)
    cams = {"good": (sample.K, sample.T_nominal, SIZE), "bad": (K, sample.T_nominal, size)}
    images = [(name, jpeg, "jpeg") for _ in range(3) for name in ("good", "bad")]
    path = write_log(tmp_path / f"{case}.mcap", cams, images)
    reader = open_log(path)
    by_camera = {}
    for frame in reader.iter_frames():
        by_camera.setdefault(frame.camera, set()).add(frame.status)
    assert by_camera == {"good": {STATUS_OK}, "bad": {reason}}
    summary = replay_summary(model, path)
    assert summary["cameras"]["good"]["frames_processed"] == 3
    assert summary["cameras"]["bad"]["skipped_by_reason"] == {reason: 3}
    assert cli("info", path).exit_code == 0


@pytest.mark.parametrize("extra, limit", [(12_000, None), (300, 100)])
def test_a_transform_message_with_too_many_entries_is_bounded(scene, tmp_path, extra, limit):
    sample, jpeg, _ = scene
    path = tmp_path / "many-tf.mcap"
    with LogWriter(path) as w:
        w.add_camera("cam0", SIZE[0], SIZE[1], sample.K, sample.T_nominal)
        for i in range(extra):  # frames without images: only their transforms are written
            w.add_camera(f"pole{i}", SIZE[0], SIZE[1], sample.K, sample.T_nominal)
        w.write_calibration(0, "cam0")
        w.write_transform(0)  # one FrameTransforms message: cam0 first, then the others
        for i in range(3):
            w.write_image("cam0", int(0.2 * i * NS) + 1, jpeg, "jpeg")
    limits = ReaderLimits() if limit is None else ReaderLimits(max_transforms_per_message=limit)
    reader = open_log(path, limits=limits)
    frames = list(reader.iter_frames())
    assert [f.status for f in frames] == [STATUS_OK] * 3
    np.testing.assert_allclose(frames[0].T_nominal, sample.T_nominal, atol=1e-9)
    assert reader.ignored_transforms == extra + 1 - limits.max_transforms_per_message
    assert any("transforms; the rest are ignored" in w for w in reader.warnings)
    if limit is None:
        result = cli("info", path)
        assert result.exit_code == 0 and "the rest are ignored" in result.output

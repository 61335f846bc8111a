"""Messy field logs: bad calibrations, odd images, clock problems, recalibrations, and byte-level damage.

The replay must account for every frame (processed + skipped = frames read, per camera, with a reason per
skipped frame), never crash with a traceback, and say what it lost.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from reco.data.synthetic import SITES, SyntheticWorld
from reco_monitor.cli import main
from reco_monitor.logs import LogError, LogWriter, open_log
from reco_monitor.monitor import MonitorOptions, monitor_log, summary_dict
from reco_monitor.replay import ReplayOptions, load_replay_model

SIZE = (160, 96)
NS = 1_000_000_000


@pytest.fixture(scope="module")
def model(tiny_checkpoint):
    return load_replay_model(tiny_checkpoint, threads=1)


@pytest.fixture(scope="module")
def scene():
    """A rendered frame (RGB), its JPEG bytes, and the site's calibration."""
    sample = SyntheticWorld(SITES["intersection-a"], image_size=SIZE, seed=1).render(1.0)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR))
    return sample, jpeg.tobytes()


def write_log(path, K, T, images, times_s=None, transforms=None):
    """A one-camera log: calibration and transform at 0, then ``images`` (bytes, format) at 0.2 s spacing;
    ``transforms`` maps a time (s) to a new extrinsic published then (a recalibration)."""
    times_s = times_s if times_s is not None else [0.2 * i for i in range(len(images))]
    with LogWriter(path) as w:
        w.add_camera("cam0", SIZE[0], SIZE[1], K, T)
        w.write_calibration(0, "cam0")
        w.write_transform(0)
        pending = dict(transforms or {})
        for t, (data, fmt) in zip(times_s, images):
            for t_change in sorted(pending):
                if t_change <= t:
                    w.write_transform(int(t_change * NS), "cam0", pending.pop(t_change))
            w.write_image("cam0", int(t * NS) + 1, data, fmt)
    return path


def run(model, path):
    reader = open_log(path)
    result = monitor_log(reader, model, MonitorOptions(ReplayOptions(batch_size=4), maps_every=0))
    return summary_dict(result)


def accounted(summary):
    for cam in summary["cameras"].values():
        assert cam["frames_processed"] + cam["frames_skipped"] == cam["frames_total"]
        assert sum(cam["skipped_by_reason"].values()) == cam["frames_skipped"]


def bad(T=None, K=None, scene_sample=None):
    K = scene_sample.K.copy() if K is None else K
    T = scene_sample.T_nominal.copy() if T is None else T
    return K, T


@pytest.mark.parametrize("case, reason", [
    ("nan", "calibration_not_finite"),
    ("inf", "calibration_not_finite"),
    ("zero_focal", "bad_intrinsics"),
    ("negative_focal", "bad_intrinsics"),
    ("non_orthonormal", "bad_extrinsic_rotation"),
    ("under_ground", "camera_below_ground"),
    ("looking_at_sky", "camera_sees_no_ground"),
])
def test_a_nonsense_calibration_skips_every_frame_with_its_reason(model, scene, tmp_path, monkeypatch, case, reason):
    sample, jpeg = scene
    K, T = sample.K.copy(), sample.T_nominal.copy()
    if case == "nan":
        K[0, 0] = np.nan
    elif case == "inf":
        T[0, 3] = np.inf
    elif case == "zero_focal":
        K[0, 0] = 0.0
    elif case == "negative_focal":
        K[1, 1] = -500.0
    elif case == "non_orthonormal":  # on the wire a rotation is a quaternion: a non-unit one is not a rotation
        import reco_monitor.logs.writer as writer

        pose = writer.camera_pose
        monkeypatch.setattr(writer, "camera_pose", lambda T_: (pose(T_)[0], pose(T_)[1] * 1.2))
    elif case == "under_ground":
        C = np.linalg.inv(T)
        C[2, 3] = -3.0
        T = np.linalg.inv(C)
    elif case == "looking_at_sky":
        flip = np.diag([1.0, -1.0, -1.0])  # optical axis turned to point upwards
        T[:3, :3] = flip @ T[:3, :3]
        T[:3, 3] = flip @ T[:3, 3]
    try:
        summary = run(model, write_log(tmp_path / f"{case}.mcap", K, T, [(jpeg, "jpeg")] * 4))
    except LogError as exc:  # the reader refuses a log whose only calibration is unusable: a one-line error
        # the reader drops an unusable calibration message with a warning; with nothing else left it refuses
        # the log: one line naming the file and what is missing
        message = str(exc)
        assert f"{case}.mcap" in message and "\n" not in message
        assert "calibration" in message or "extrinsic" in message or "transform" in message, message
        return
    cam = summary["cameras"]["cam0"]
    accounted(summary)
    assert cam["frames_processed"] == 0 and cam["skipped_by_reason"] == {reason: 4}
    # no verdict without evidence: a camera none of whose frames was processed is not healthy
    assert cam["verdict"] == "unknown" and cam["verdict_reason"] == "no frame was processed"


def test_odd_images_are_skipped_or_handled(model, scene, tmp_path):
    sample, jpeg = scene
    bgr = cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR)
    png = cv2.imencode(".png", bgr)[1].tobytes()
    gray = cv2.imencode(".jpg", cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))[1].tobytes()
    wrong_size = cv2.imencode(".jpg", cv2.resize(bgr, (SIZE[0] * 2, SIZE[1] * 2)))[1].tobytes()
    broken = jpeg[: len(jpeg) // 3]
    garbage = b"\x00" * 100
    images = [(jpeg, "jpeg"), (png, "png"), (gray, "jpeg"), (wrong_size, "jpeg"), (garbage, "jpeg"), (broken, "jpeg")]
    summary = run(model, write_log(tmp_path / "odd.mcap", sample.K, sample.T_nominal, images))
    cam = summary["cameras"]["cam0"]
    accounted(summary)
    assert cam["frames_total"] == 6
    assert cam["frames_processed"] >= 4  # jpeg, png, grayscale and a rescaled image all decode
    assert set(cam["skipped_by_reason"]) <= {"undecodable_image"}
    assert cam["skipped_by_reason"].get("undecodable_image", 0) >= 1  # the garbage bytes


def test_duplicated_and_out_of_order_timestamps_are_skipped_not_fatal(model, scene, tmp_path):
    sample, jpeg = scene
    times = [0.0, 0.2, 0.2, 0.4, 0.3, 0.6]
    summary = run(model, write_log(tmp_path / "clock.mcap", sample.K, sample.T_nominal, [(jpeg, "jpeg")] * 6, times))
    cam = summary["cameras"]["cam0"]
    accounted(summary)
    assert cam["frames_total"] == 6
    assert cam["skipped_by_reason"].get("duplicate_or_out_of_order_timestamp", 0) >= 1


def test_a_recalibration_mid_log_restarts_the_reference_and_is_reported(model, scene, tmp_path):
    sample, jpeg = scene
    moved = sample.T_nominal.copy()
    moved[:3, 3] += np.array([0.0, 0.05, 0.0])
    path = write_log(tmp_path / "recal.mcap", sample.K, sample.T_nominal, [(jpeg, "jpeg")] * 10,
                     transforms={1.0: moved})
    reader = open_log(path)
    result = monitor_log(reader, model, MonitorOptions(ReplayOptions(batch_size=4), maps_every=0))
    summary = summary_dict(result)
    accounted(summary)
    assert len(result.segments["cam0"]) == 2
    assert summary["cameras"]["cam0"]["calibration_changes_s"] == [pytest.approx(1.0, abs=1e-3)]
    assert np.allclose(summary["cameras"]["cam0"]["nominal_extrinsic"], moved)


def test_cli_errors_name_the_file(tmp_path):
    folder = tmp_path / "unreadable"
    folder.mkdir()
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for args, needle in (([str(empty), "--out", str(tmp_path / "e")], "empty.mcap"),
                         ([str(folder)], "is a folder")):
        result = CliRunner().invoke(main, ["replay", *args, "-q"])
        assert result.exit_code == 1 and needle in result.output and "Traceback" not in result.output


@pytest.mark.slow
def test_fuzzed_logs_never_crash_and_always_account_for_their_frames(model, scene, tmp_path):
    """300 mutations of a small log (truncations, flipped bytes, zeroed ranges, duplicated slices)."""
    sample, jpeg = scene
    clean = write_log(tmp_path / "clean.mcap", sample.K, sample.T_nominal, [(jpeg, "jpeg")] * 6).read_bytes()
    rng = np.random.default_rng(2026)
    outcomes = {"error": 0, "replayed": 0, "damaged": 0}
    for i in range(300):
        data = bytearray(clean)
        kind = i % 4
        if kind == 0:
            data = data[: int(rng.integers(0, len(data)))]
        elif kind == 1:
            for pos in rng.integers(0, len(data), int(rng.integers(1, 20))):
                data[pos] ^= int(rng.integers(1, 256))
        elif kind == 2:
            start = int(rng.integers(0, len(data)))
            end = min(len(data), start + int(rng.integers(1, 2000)))
            data[start:end] = bytes(end - start)
        else:
            start = int(rng.integers(0, len(data)))
            end = min(len(data), start + int(rng.integers(1, 4000)))
            data = data[:end] + data[start:end] + data[end:]
        path = tmp_path / "fuzz.mcap"
        path.write_bytes(bytes(data))
        try:
            summary = run(model, path)
        except LogError as exc:
            assert "fuzz.mcap" in str(exc) and "\n" not in str(exc)
            outcomes["error"] += 1
            continue
        accounted(summary)
        outcomes["replayed"] += 1
        outcomes["damaged"] += bool(summary["damage"]["damaged"])
    assert outcomes["replayed"] > 30 and outcomes["error"] > 30, outcomes


@pytest.mark.slow
def test_fuzzed_sizes_never_crash_or_allocate_what_they_declare(model, scene, tmp_path):
    """60 logs with one 2-, 4- or 8-byte field set to a huge size (record lengths, chunk sizes, image
    headers in uncompressed chunks): each is refused with a one-line error or replayed with its frames
    accounted for."""
    sample, jpeg = scene
    path = tmp_path / "clean.mcap"
    with LogWriter(path, compression="none") as w:  # image headers visible in the file
        w.add_camera("cam0", SIZE[0], SIZE[1], sample.K, sample.T_nominal)
        w.write_calibration(0, "cam0")
        w.write_transform(0)
        for i in range(4):
            w.write_image("cam0", int(0.2 * i * NS) + 1, jpeg, "jpeg")
    clean = path.read_bytes()
    sof = [i for i in range(len(clean) - 1) if clean[i:i + 2] == b"\xff\xc0"]
    rng = np.random.default_rng(25)
    for i in range(60):
        data = bytearray(clean)
        if i % 3 == 0 and sof:  # an image claiming up to 65535 pixels a side
            pos = sof[int(rng.integers(0, len(sof)))]
            data[pos + 5: pos + 9] = bytes(int(v) for v in rng.integers(0xC0, 0x100, 4))
        else:
            width = 8 if i % 3 == 1 else 4
            pos = int(rng.integers(8, len(data) - width))
            data[pos: pos + width] = (2**62 if width == 8 else 2**31 + 7).to_bytes(width, "little")
        fuzzed = tmp_path / "sizes.mcap"
        fuzzed.write_bytes(bytes(data))
        try:
            summary = run(model, fuzzed)
        except LogError as exc:
            assert "sizes.mcap" in str(exc) and "\n" not in str(exc)
            continue
        accounted(summary)


def test_a_channel_with_an_unknown_schema_is_ignored(model, scene, tmp_path):
    sample, jpeg = scene
    path = tmp_path / "unknown.mcap"
    with LogWriter(path) as w:
        w.add_camera("cam0", SIZE[0], SIZE[1], sample.K, sample.T_nominal)
        w.write_calibration(0, "cam0")
        w.write_transform(0)
        mcap = w.mcap_writer  # a vendor channel beside ours
        schema = mcap.register_schema(name="acme.RadarBlob", encoding="protobuf", data=b"\x00\x01garbage")
        channel = mcap.register_channel(topic="/acme/radar", message_encoding="protobuf", schema_id=schema)
        for i in range(4):
            mcap.add_message(channel_id=channel, log_time=int(0.2 * i * NS) + 5, data=b"\xff" * 16,
                             publish_time=int(0.2 * i * NS) + 5)
            w.write_image("cam0", int(0.2 * i * NS) + 1, jpeg, "jpeg")
    summary = run(model, path)
    accounted(summary)
    assert summary["cameras"]["cam0"]["frames_processed"] == 4

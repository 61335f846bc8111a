"""A log written by Foxglove's own SDK (``foxglove-sdk``, a test-only dependency) from the frames and calibration
of a simulated log replays to the same offsets, frame for frame, and the same episodes.

JPEG ``CompressedImage`` keeps the pixels identical, so any difference is the reader's: schemas, field names,
message order, the SDK's chunking and summary.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from reco_monitor.logs import open_log
from reco_monitor.logs.writer import camera_pose, ns_to_stamp
from reco_monitor.monitor import MonitorOptions, monitor_log, summary_dict
from reco_monitor.replay import ReplayOptions, load_replay_model
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import simulate
from scenarios import yaw_step

foxglove = pytest.importorskip("foxglove")


def write_with_foxglove_sdk(source, path):
    """The images, calibrations and transforms of ``source`` (a log), re-written with foxglove-sdk's MCAP writer
    at the same log times: Foxglove topics of its own choosing, no ground truth, no metadata."""
    from foxglove import channels as ch
    from foxglove import messages as m

    ctx = foxglove.Context()
    reader = open_log(source)
    cams = {c.name: c for c in reader.cameras}
    with foxglove.open_mcap(path, allow_overwrite=True, context=ctx):
        images = {n: ch.CompressedImageChannel(topic=f"/camera/{n}/jpeg", context=ctx) for n in cams}
        calibrations = {n: ch.CameraCalibrationChannel(topic=f"/camera/{n}/info", context=ctx) for n in cams}
        tf = ch.FrameTransformsChannel(topic="/transforms", context=ctx)
        published: dict[str, tuple] = {}
        for frame in reader.iter_frames():
            sec, nsec = ns_to_stamp(frame.log_time_ns)
            stamp = m.Timestamp(sec=sec, nsec=nsec)
            state = (frame.calibration_t_s, frame.transform_t_s)
            if published.get(frame.camera) != state:  # what was in force, published before the image
                published[frame.camera] = state
                K = [float(v) for v in frame.K.reshape(-1)]
                calibrations[frame.camera].log(m.CameraCalibration(
                    timestamp=stamp, frame_id=frame.camera, width=frame.image_size[0], height=frame.image_size[1],
                    distortion_model="plumb_bob", D=[0.0] * 5, K=K, R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                    P=K[:3] + [0.0] + K[3:6] + [0.0] + K[6:] + [0.0]), log_time=frame.log_time_ns)
                centre, q = camera_pose(frame.T_nominal)
                tf.log(m.FrameTransforms(transforms=[m.FrameTransform(
                    timestamp=stamp, parent_frame_id="ego", child_frame_id=frame.camera,
                    translation=m.Vector3(x=float(centre[0]), y=float(centre[1]), z=float(centre[2])),
                    rotation=m.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))]),
                    log_time=frame.log_time_ns)
            images[frame.camera].log(m.CompressedImage(timestamp=stamp, frame_id=frame.camera, data=frame.data,
                                                       format="jpeg"), log_time=frame.log_time_ns)
    return path


def test_a_foxglove_sdk_log_of_the_same_frames_gives_the_same_offsets_and_episodes(tiny_checkpoint_480, tmp_path):
    ours = tmp_path / "simulated.mcap"
    simulate(parse_scenario(yaw_step(12, 3.0), "yaw-step.toml"), ours, jpeg_quality=85)
    frames = 12 * 5
    theirs = write_with_foxglove_sdk(ours, tmp_path / "foxglove-sdk.mcap")
    reader = open_log(theirs)
    assert [(c.name, c.image_topic, c.image_count) for c in reader.cameras] == [("cam0", "/camera/cam0/jpeg", frames)]
    assert not reader.has_ground_truth and not reader.warnings
    model = load_replay_model(tiny_checkpoint_480, threads=1)
    options = MonitorOptions(ReplayOptions(batch_size=4, estimator="homography"), maps_every=0)
    results = [monitor_log(open_log(p), model, options) for p in (ours, theirs)]
    ours_est, theirs_est = (r.run.estimates_frame(r.regions) for r in results)
    columns = ["camera", "frame", "t_s", "status", "estimator_status"]
    offsets = [c for c in ours_est.columns if c.startswith(("near_", "far_"))]
    assert offsets and len(ours_est) == len(theirs_est) == frames
    pd.testing.assert_frame_equal(ours_est[columns], theirs_est[columns])
    np.testing.assert_allclose(theirs_est[offsets].to_numpy(float), ours_est[offsets].to_numpy(float), atol=1e-6)
    ours_sum, theirs_sum = (summary_dict(r)["cameras"]["cam0"] for r in results)
    assert ours_sum["verdict"] == "drift" and ours_sum["drift_axes"] == ["yaw"]  # something to compare
    for key in ("verdict", "drift_axes", "onset_s", "transient_episodes", "frames_processed"):
        assert theirs_sum[key] == ours_sum[key], key
    pd.testing.assert_frame_equal(results[1].episodes_frame().reset_index(drop=True),
                                  results[0].episodes_frame().reset_index(drop=True))


@pytest.mark.parametrize("fmt", ["raw", "h264"])
def test_raw_images_and_video_written_by_foxglove_sdk_decode_to_our_pixels(tmp_path, fmt):
    from foxglove import channels as ch
    from foxglove import messages as m

    ours = tmp_path / f"simulated-{fmt}.mcap"
    simulate(parse_scenario(yaw_step(4, 3.0, (160, 96)), "short.toml"), ours,
             image_format=fmt)
    ctx = foxglove.Context()
    theirs = tmp_path / f"foxglove-sdk-{fmt}.mcap"
    with foxglove.open_mcap(theirs, allow_overwrite=True, context=ctx):
        channel = (ch.RawImageChannel if fmt == "raw" else ch.CompressedVideoChannel)(topic="/cam", context=ctx)
        calibration = ch.CameraCalibrationChannel(topic="/cam/info", context=ctx)
        tf = ch.FrameTransformChannel(topic="/cam/pose", context=ctx)
        for i, frame in enumerate(open_log(ours).iter_frames()):
            stamp = m.Timestamp(sec=ns_to_stamp(frame.log_time_ns)[0], nsec=ns_to_stamp(frame.log_time_ns)[1])
            if i == 0:
                calibration.log(m.CameraCalibration(timestamp=stamp, frame_id="cam0", width=160, height=96,
                                                    K=[float(v) for v in frame.K.reshape(-1)]),
                                log_time=frame.log_time_ns)
                centre, q = camera_pose(frame.T_nominal)
                tf.log(m.FrameTransform(timestamp=stamp, parent_frame_id="ego", child_frame_id="cam0",
                                        translation=m.Vector3(x=float(centre[0]), y=float(centre[1]),
                                                              z=float(centre[2])),
                                        rotation=m.Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]),
                                                              w=float(q[3]))), log_time=frame.log_time_ns)
            if fmt == "raw":
                msg = m.RawImage(timestamp=stamp, frame_id="cam0", width=frame.raw.width, height=frame.raw.height,
                                 encoding=frame.raw.encoding, step=frame.raw.step, data=frame.data)
            else:
                msg = m.CompressedVideo(timestamp=stamp, frame_id="cam0", data=frame.data, format="h264")
            channel.log(msg, log_time=frame.log_time_ns)
    expected = [f.decode().image for f in open_log(ours).iter_frames()]
    got = [f.decode().image for f in open_log(theirs).iter_frames() if f.usable]
    assert len(got) == len(expected) == 20
    for a, b in zip(got, expected):
        np.testing.assert_array_equal(a, b)

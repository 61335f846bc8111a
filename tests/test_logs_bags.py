"""ROS 2 bag folders read as one log, and extrinsics composed along transform trees."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from reco_monitor.cli import main
from reco_monitor.logs import STATUS_NO_TRANSFORM_CHAIN, LogError, LogWriter, open_log
from reco_monitor.logs.bags import write_bag_metadata
from reco_monitor.logs.transforms import Chain, TransformTree
from reco_monitor.scenario import parse_scenario
from reco_monitor.simulate import BASE_TIME_NS, simulate

SHORT = """
name = "short"
duration_s = 1
fps = 10
seed = 11
site = "junction-d"
image_size = [160, 90]
"""

STEP = """
name = "step"
duration_s = 3
fps = 5
seed = 3
site = "junction-d"
image_size = [480, 272]

[[perturbation]]
kind = "step"
axis = "yaw"
start_s = 1.5
amplitude = 1.0
"""


def _shift(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def test_tree_composes_a_chain_of_any_depth_from_the_latest_values_at_or_before_the_time():
    tree = TransformTree()
    tree.add("ego", "pole", _shift(1.0), t_ns=0, static=True)
    tree.add("pole", "arm", _shift(2.0), t_ns=10)
    tree.add("pole", "arm", _shift(5.0), t_ns=20)
    tree.add("arm", "cam", _shift(3.0), t_ns=5, static=True)
    at_15 = tree.lookup("ego", "cam", 15)
    assert isinstance(at_15, Chain) and at_15.frames == ("ego", "pole", "arm", "cam")
    assert at_15.T[2, 3] == 6.0 and at_15.t_ns == 10
    assert tree.lookup("ego", "cam", 25).T[2, 3] == 9.0
    assert "arm has no parent yet" in tree.lookup("ego", "cam", 5)


def test_tree_names_the_frame_without_a_parent_and_a_cycle():
    tree = TransformTree()
    tree.add("pole_mount", "cam0", np.eye(4), 0, static=True)
    assert tree.lookup("ego", "cam0") == "no transform chain from ego to cam0 (pole_mount has no parent)"
    tree.add("cam0", "pole_mount", np.eye(4), 0, static=True)
    assert "a cycle" in tree.lookup("ego", "cam0")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bags")
    scenario = parse_scenario(SHORT, "short.toml")
    return {
        "direct": simulate(scenario, folder / "direct.mcap", encoding="ros2").path,
        "mount": simulate(scenario, folder / "mount.mcap", encoding="ros2", transform_chain="mount").path,
        "bag": simulate(scenario, folder / "bag", encoding="ros2", bag_folder=True, transform_chain="mount").path,
    }


def _frames(path, **kwargs):
    return list(open_log(path, **kwargs).iter_frames())


def test_a_camera_under_a_two_link_chain_gets_the_extrinsic_of_the_direct_transform(logs):
    direct, mount = _frames(logs["direct"]), _frames(logs["mount"])
    assert len(direct) == len(mount) == 10
    for a, b in zip(direct, mount):
        assert b.status == "ok"
        np.testing.assert_allclose(b.T_nominal, a.T_nominal, atol=1e-12)
    assert open_log(logs["mount"]).camera("cam0").transform_chain == ("ego", "cam0_mount", "cam0")
    result = CliRunner().invoke(main, ["info", str(logs["mount"])])
    assert result.exit_code == 0 and "ego -> cam0_mount -> cam0: height 4.50 m" in result.output


def test_a_bag_folder_reads_as_the_single_file_does(logs):
    single, bag = _frames(logs["mount"]), _frames(logs["bag"])
    assert [(f.index, f.t_s, f.data) for f in bag] == [(f.index, f.t_s, f.data) for f in single]
    assert all(np.array_equal(a.T_nominal, b.T_nominal) and np.array_equal(a.K, b.K) for a, b in zip(single, bag))
    result = CliRunner().invoke(main, ["info", str(logs["bag"])])
    assert result.exit_code == 0 and "ROS 2 bag: metadata.yaml, 1 of 1 files read (bag_0.mcap)" in result.output


def test_a_camera_whose_chain_breaks_is_skipped_with_a_reason_naming_the_frames(tmp_path):
    path = tmp_path / "pole.mcap"
    with LogWriter(path, encoding="ros2") as w:
        w.add_camera("cam0", 160, 90, np.array([[100.0, 0, 80], [0, 100.0, 45], [0, 0, 1]]), np.eye(4))
        w.write_calibration(BASE_TIME_NS, "cam0")
        w.write_links(BASE_TIME_NS, [("pole_mount", "cam0", np.eye(4))])
        for i in range(3):
            w.write_image("cam0", BASE_TIME_NS + i * 100_000_000, b"\xff\xd8\xff\xd9")
    reader = open_log(path)
    assert {f.status for f in reader.iter_frames()} == {STATUS_NO_TRANSFORM_CHAIN}
    assert any("cam0: no transform chain from ego to cam0 (pole_mount has no parent)" in w for w in reader.warnings)
    assert {f.status for f in open_log(path, ego_frame="pole_mount").iter_frames()} == {"ok"}
    result = CliRunner().invoke(main, ["info", str(path)])
    assert result.exit_code == 0 and "extrinsic: none: no transform chain from ego to cam0" in result.output


def _split_bag(folder, missing: bool = False):
    """A bag of two files: the calibration and /tf_static only in the first, as a recorder writes them."""
    folder.mkdir()
    K = np.array([[100.0, 0, 80], [0, 100.0, 45], [0, 0, 1]])
    entries = []
    for part, frames in enumerate((range(0, 3), range(3, 6))):
        name = f"{folder.name}_{part}.mcap"
        times = [BASE_TIME_NS + i * 100_000_000 for i in frames]
        with LogWriter(folder / name, encoding="ros2") as w:
            w.add_camera("cam0", 160, 90, K, _shift(-5.0))
            if part == 0:
                w.write_calibration(times[0], "cam0")
                w.write_transform(times[0])
            for t in times:
                w.write_image("cam0", t, b"\xff\xd8\xff\xd9")
            count = w.messages_written
        entries.append((name, times[0], times[-1], count))
    write_bag_metadata(folder, entries)
    if missing:
        (folder / entries[1][0]).unlink()
    return folder


def test_split_files_are_one_log_with_state_carried_from_file_to_file(tmp_path):
    reader = open_log(_split_bag(tmp_path / "split"))
    frames = list(reader.iter_frames())
    assert [f.index for f in frames] == list(range(6))
    assert [round(f.t_s, 3) for f in frames] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    assert all(f.status == "ok" for f in frames) and reader.camera("cam0").image_count == 6
    window = list(open_log(tmp_path / "split", start_s=0.35).iter_frames())
    assert [f.index for f in window] == [0, 1] and all(f.status == "ok" for f in window)


def test_a_missing_file_is_a_warning_and_a_bag_with_none_is_one_line(tmp_path):
    bag = _split_bag(tmp_path / "holey", missing=True)
    reader = open_log(bag)
    assert len(list(reader.iter_frames())) == 3
    assert any("lists holey_1.mcap, which is missing" in w for w in reader.warnings)
    (bag / "holey_0.mcap").unlink()
    with pytest.raises(LogError, match="none of the 2 files"):
        open_log(bag)
    for command in (["info", str(bag)], ["replay", str(bag), "--no-rerun", "-q"]):
        result = CliRunner().invoke(main, command)
        assert result.exit_code == 1 and "Traceback" not in result.output
        assert len(result.output.strip().splitlines()) == 1 and "none of the 2 files" in result.output


def test_a_folder_that_is_not_a_bag_is_one_line(tmp_path):
    result = CliRunner().invoke(main, ["info", str(tmp_path)])
    assert result.exit_code == 1 and "not a ROS 2 bag" in result.output


def _rewrite_with_rosbags(source, folder):
    """The same messages (images, calibration, tf) written by the third-party rosbags library."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types
    reader = open_log(source)
    cam = reader.cameras[0]
    frames = list(reader.iter_frames())

    def header(t_ns, frame_id):
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 10**9,
                                                                              nanosec=t_ns % 10**9), frame_id=frame_id)

    with Writer(folder, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {topic: w.add_connection(topic, msgtype, typestore=ts) for topic, msgtype in (
            ("/tf_static", "tf2_msgs/msg/TFMessage"), (f"/{cam.name}/camera_info", "sensor_msgs/msg/CameraInfo"),
            (cam.image_topic, "sensor_msgs/msg/CompressedImage"))}
        t0 = frames[0].log_time_ns
        C = np.linalg.inv(frames[0].T_nominal)  # camera pose in ego
        from reco.geometry import rotation_to_quaternion
        import torch
        q = rotation_to_quaternion(torch.from_numpy(np.ascontiguousarray(C[:3, :3]))).numpy()
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=header(t0, "ego"), child_frame_id=cam.frame_id,
            transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=C[0, 3], y=C[1, 3], z=C[2, 3]),
                rotation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])))
        w.write(conns["/tf_static"], t0, ts.serialize_cdr(T["tf2_msgs/msg/TFMessage"](transforms=[tf]),
                                                         "tf2_msgs/msg/TFMessage"))
        width, height = frames[0].image_size
        info = T["sensor_msgs/msg/CameraInfo"](
            header=header(t0, cam.frame_id), height=height, width=width, distortion_model="plumb_bob",
            d=np.zeros(5), k=frames[0].K.reshape(-1), r=np.eye(3).reshape(-1),
            p=np.hstack([frames[0].K, np.zeros((3, 1))]).reshape(-1), binning_x=0, binning_y=0,
            roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
        w.write(conns[f"/{cam.name}/camera_info"], t0, ts.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
        for f in frames:
            msg = T["sensor_msgs/msg/CompressedImage"](header=header(f.log_time_ns, cam.frame_id), format=f.format,
                                                        data=np.frombuffer(f.data, np.uint8))
            w.write(conns[cam.image_topic], f.log_time_ns, ts.serialize_cdr(msg, "sensor_msgs/msg/CompressedImage"))
    return folder


def _replay(log, out, checkpoint):
    result = CliRunner().invoke(main, ["replay", str(log), "--checkpoint", str(checkpoint), "--out", str(out),
                                       "--no-rerun", "-q", "--threads", "1", "--estimator", "homography"])
    assert result.exit_code == 0, result.output
    return pd.read_parquet(out / "estimates.parquet"), pd.read_csv(out / "episodes.csv")


@pytest.mark.slow
def test_a_bag_written_by_rosbags_gives_the_offsets_of_the_simulators_log(tmp_path, tiny_checkpoint_480):
    ours = simulate(parse_scenario(STEP, "step.toml"), tmp_path / "ours.mcap", encoding="ros2").path
    theirs = _rewrite_with_rosbags(ours, tmp_path / "theirs")
    est_ours, episodes_ours = _replay(ours, tmp_path / "out_ours", tiny_checkpoint_480)
    inner = next(theirs.glob("*.mcap"))
    for log, out in ((theirs, "out_folder"), (inner, "out_file")):
        est, episodes = _replay(log, tmp_path / out, tiny_checkpoint_480)
        assert len(est) == len(est_ours) == 15
        # the rosbags log carries no ground truth: compare what was estimated
        numeric = [c for c in est_ours.columns if est_ours[c].dtype.kind == "f" and c in est.columns]
        assert any("yaw" in c for c in numeric)
        np.testing.assert_allclose(est[numeric].to_numpy(), est_ours[numeric].to_numpy(), atol=1e-6)
        cols = [c for c in episodes_ours.columns if c in episodes.columns and c not in ("log", "source")]
        pd.testing.assert_frame_equal(episodes[cols], episodes_ours[cols])


def test_fleet_takes_a_bag_folder_as_one_log_and_a_folder_of_bags_as_several(tmp_path, logs):
    from reco_monitor.fleet import expand_inputs

    _split_bag(tmp_path / "a")
    _split_bag(tmp_path / "b")
    assert expand_inputs([tmp_path / "a"]) == [tmp_path / "a"]
    assert expand_inputs([tmp_path]) == [tmp_path / "a", tmp_path / "b"]
    assert expand_inputs([logs["bag"]]) == [logs["bag"]]

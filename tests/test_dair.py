"""DAIR-V2X-I loader on fixtures written in the data set's exact format from known ego-frame objects."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from fixtures_datasets import IMAGE_H, IMAGE_W, VIRTUALLIDAR_SHIFT_M, K, dair_lidar_box, write_dair
from reco.data.dair import DairV2XI, ego_from_lidar
from reco.data.errors import DatasetError
from reco.geometry import camera_height_and_depression, project
from reco.sample import CLASSES, Sample

# BEVHeight's classes (the default): Tricyclist, Motorcyclist and Barrowlist are Cyclists; the zero-size
# Motorcyclist of frame 2 (object 3) is dropped.
MERGED = [["Car", "Car", "Pedestrian", "Cyclist"], ["Car", "Car", "Cyclist", "Cyclist"], ["Car", "Cyclist"]]
KEPT_MERGED = [[0, 1, 2, 4], [0, 1, 2, 3], [1, 2]]  # indices of the truth objects that survive
# DAIR-V2X's own evaluation: Tricyclist, Motorcyclist and Barrowlist are left out.
OFFICIAL = [["Car", "Car", "Pedestrian"], ["Car", "Car", "Cyclist"], ["Car"]]
KEPT_OFFICIAL = [[0, 1, 2], [0, 1, 2], [1]]
SPLIT = [["Car", "Big Vehicle", "Pedestrian"], ["Car", "Big Vehicle", "Cyclist"], ["Car"]]
KEPT_SPLIT = [[0, 1, 2], [0, 1, 2], [1]]


def _angle_diff(a, b):
    return (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture
def dair(tmp_path):
    return tmp_path, write_dair(tmp_path)


def test_ego_frame_recovers_truth(dair):
    root, truth = dair
    ds = DairV2XI(root)
    assert len(ds) == 3 and ds.frame_ids == [f.frame_id for f in truth]
    samples = list(ds)
    for sample, frame, classes, kept in zip(samples, truth, MERGED, KEPT_MERGED):
        assert isinstance(sample, Sample)
        assert sample.sample_id == frame.frame_id and sample.camera == "dair" and sample.offset_true is None
        assert sample.timestamp_s == 0.0
        np.testing.assert_allclose(sample.K, K)
        np.testing.assert_allclose(sample.T_nominal, frame.T_ego_to_cam, atol=1e-9)
        height, _ = camera_height_and_depression(torch.from_numpy(sample.T_nominal))
        assert float(height) == pytest.approx(frame.height_m, abs=1e-9)
        assert list(sample.classes) == classes and set(classes) <= set(CLASSES)
        want = np.array([frame.objects[i].box for i in kept])
        np.testing.assert_allclose(sample.boxes_3d[:, :6], want[:, :6], atol=1e-9)
        np.testing.assert_allclose(_angle_diff(sample.boxes_3d[:, 6], want[:, 6]), 0.0, atol=1e-9)
        np.testing.assert_allclose(sample.boxes_2d, frame.boxes_2d()[kept], atol=1e-9)
        np.testing.assert_array_equal(sample.truncation, [1.0 if frame.objects[i].truncated_state else 0.0 for i in kept])
        np.testing.assert_array_equal(sample.occlusion, [frame.objects[i].occluded for i in kept])
        assert sample.image.shape == (IMAGE_H, IMAGE_W, 3) and sample.image.dtype == np.uint8
        b, g, r = frame.image_bgr  # the JPEG was written BGR; the sample must be RGB
        np.testing.assert_allclose(sample.image.reshape(-1, 3).mean(0), [r, g, b], atol=3)
    # 3D location is the box centre: the truck (frame 0, object 1) sits with its bottom on the ground.
    truck = samples[0].boxes_3d[1]
    assert truck[2] - truck[4] / 2 == pytest.approx(0.0, abs=1e-9)


def test_box_centres_project_inside_2d_boxes(dair):
    root, _ = dair
    for sample in DairV2XI(root):
        pixels, depth = project(torch.from_numpy(sample.boxes_3d[:, :3]), torch.from_numpy(sample.K),
                                torch.from_numpy(sample.T_nominal))
        u, v = pixels.numpy().T
        x0, y0, x1, y1 = sample.boxes_2d.T
        assert (depth.numpy() > 0).all()
        assert ((x0 <= u) & (u <= x1) & (y0 <= v) & (v <= y1)).all(), sample.sample_id


def test_lidar_frame_keeps_raw_values(dair):
    root, truth = dair
    sample = DairV2XI(root, frame="lidar")[0]
    frame = truth[0]
    np.testing.assert_allclose(sample.T_nominal, frame.T_ego_to_cam @ frame.ego_from_lidar, atol=1e-12)
    want = np.array([dair_lidar_box(frame.objects[i], frame.ego_from_lidar) for i in KEPT_MERGED[0]])
    np.testing.assert_allclose(sample.boxes_3d, want, atol=1e-12)
    # ... and the ego transform the loader derives is the fixture's.
    np.testing.assert_allclose(ego_from_lidar(sample.T_nominal), frame.ego_from_lidar, atol=1e-9)


def test_unmerged_classes_split_vehicles(dair):
    root, truth = dair
    for sample, frame, classes, kept in zip(DairV2XI(root, merge_classes=False), truth, SPLIT, KEPT_SPLIT):
        assert list(sample.classes) == classes
        np.testing.assert_allclose(sample.boxes_3d[:, :3], [frame.objects[i].box[:3] for i in kept], atol=1e-9)


def test_official_protocol_leaves_out_tricyclists_motorcyclists_and_barrowlists(dair):
    root, truth = dair
    for sample, frame, classes, kept in zip(DairV2XI(root, protocol="official"), truth, OFFICIAL, KEPT_OFFICIAL):
        assert list(sample.classes) == classes
        np.testing.assert_allclose(sample.boxes_3d[:, :3], [frame.objects[i].box[:3] for i in kept], atol=1e-9)
    with pytest.raises(ValueError, match="protocol must be one of"):
        DairV2XI(root, protocol="kitti")


def test_zero_size_rows_are_dropped(dair):
    root, truth = dair
    assert not truth[2].objects[3].box[3:6].any()  # the fixture's zero-size Motorcyclist ...
    for protocol in ("bevheight", "official"):
        sample = DairV2XI(root, protocol=protocol)[2]
        assert (sample.boxes_3d[:, 3:6] > 0).all()  # ... is in no protocol's output


def test_camera_labels_by_default_virtual_lidar_labels_on_request(tmp_path):
    for key_style in ("notes", "release"):
        root = tmp_path / key_style
        truth = write_dair(root, key_style=key_style)
        frame = truth[0]
        camera = DairV2XI(root, frame="lidar")[0]  # label/camera: where the image shows the objects
        want = np.array([dair_lidar_box(frame.objects[i], frame.ego_from_lidar) for i in KEPT_MERGED[0]])
        np.testing.assert_allclose(camera.boxes_3d, want, atol=1e-12)
        lidar = DairV2XI(root, frame="lidar", labels="virtuallidar")[0]  # timed to the point cloud
        np.testing.assert_allclose(lidar.boxes_3d[:, 0], want[:, 0] + VIRTUALLIDAR_SHIFT_M, atol=1e-12)
        np.testing.assert_allclose(lidar.boxes_3d[:, 1:], want[:, 1:], atol=1e-12)
    with pytest.raises(ValueError, match="labels must be one of"):
        DairV2XI(root, labels="lidar")


def test_split_ids_missing_from_data_info_raise_unless_skipped_as_the_official_loader_does(tmp_path):
    truth = write_dair(tmp_path)
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": [truth[0].frame_id, "999999", truth[1].frame_id], "val": []}))
    with pytest.raises(DatasetError, match=r"split\.json.*999999"):
        DairV2XI(tmp_path, split="train", split_file=split)
    ds = DairV2XI(tmp_path, split="train", split_file=split, skip_missing_ids=True)
    assert ds.frame_ids == [truth[0].frame_id, truth[1].frame_id] and ds.skipped_ids == ["999999"]
    assert DairV2XI(tmp_path).skipped_ids == []


def test_splits_and_release_key_names(tmp_path):
    truth = write_dair(tmp_path, key_style="release")
    train = DairV2XI(tmp_path, split="train", split_file=tmp_path / "split.json")
    val = DairV2XI(tmp_path, split="val", split_file=tmp_path / "split.json")
    assert train.frame_ids == [truth[0].frame_id, truth[1].frame_id] and val.frame_ids == [truth[2].frame_id]
    assert val[0].timestamp_s == pytest.approx(1626155123.2)
    np.testing.assert_allclose(val[0].boxes_3d[0, :3], truth[2].objects[1].box[:3], atol=1e-9)
    (tmp_path / "ids.txt").write_text(f"{truth[1].frame_id}\n")
    assert DairV2XI(tmp_path, split_file=tmp_path / "ids.txt").frame_ids == [truth[1].frame_id]
    with pytest.raises(ValueError, match="split_file"):
        DairV2XI(tmp_path, split="train")
    with pytest.raises(ValueError, match="frame must be"):
        DairV2XI(tmp_path, frame="world")
    (tmp_path / "split.json").write_text(json.dumps({"train": ["999999"], "val": []}))
    with pytest.raises(DatasetError, match=r"split\.json.*999999"):
        DairV2XI(tmp_path, split="train", split_file=tmp_path / "split.json")


# ----------------------------------------------------------------------------- errors


def _edit_json(path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def _raises_naming(path, match, load):
    with pytest.raises(DatasetError, match=match) as info:
        load()
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    assert info.value.path == path
    return message


def test_missing_files(dair):
    root, truth = dair
    fid = truth[0].frame_id
    for rel in (f"label/camera/{fid}.json", f"calib/camera_intrinsic/{fid}.json", f"image/{fid}.jpg"):
        (root / rel).unlink()
        _raises_naming(root / rel, "missing", lambda: DairV2XI(root)[0])
        write_dair(root)
    (root / "data_info.json").unlink()
    _raises_naming(root / "data_info.json", "missing data_info.json", lambda: DairV2XI(root))


def test_malformed_json(dair):
    root, truth = dair
    path = root / f"label/camera/{truth[0].frame_id}.json"
    path.write_text(path.read_text()[:-20])
    _raises_naming(path, "malformed JSON", lambda: DairV2XI(root)[0])
    (root / "data_info.json").write_text("[{")
    _raises_naming(root / "data_info.json", "malformed JSON", lambda: DairV2XI(root))


def test_bad_fields(dair):
    root, truth = dair
    fid = truth[0].frame_id
    label = root / f"label/camera/{fid}.json"
    intrinsic = root / f"calib/camera_intrinsic/{fid}.json"
    extrinsic = root / f"calib/virtuallidar_to_camera/{fid}.json"
    info = root / "data_info.json"
    cases = [
        (label, lambda objs: objs[1].pop("3d_location"), "object 1: missing key '3d_location'"),
        (label, lambda objs: objs[0]["3d_dimensions"].update(h="tall"), "object 0 3d_dimensions.h is not a numeric"),
        (label, lambda objs: objs[0].update(occluded_state=5), "must be 0, 1 or 2"),
        (label, lambda objs: objs.append(["Car"]), "object 5: expected a JSON object"),
        (intrinsic, lambda d: d["cam_K"].pop(), r"cam_K must have shape 3x3 \(9 numbers\), got shape \(8,\)"),
        (intrinsic, lambda d: d.pop("cam_K"), "missing key 'cam_K'"),
        (extrinsic, lambda d: d["rotation"].pop(), r"rotation must have shape 3x3 \(9 numbers\), got shape \(2, 3\)"),
        (extrinsic, lambda d: d.update(translation=[[1.0], [2.0]]), "translation must have 3 numbers"),
        (extrinsic, lambda d: d.update(rotation=np.diag([1.0, 1.0, 2.0]).tolist()), "not a rotation matrix"),
    ]
    for path, edit, match in cases:
        _edit_json(path, edit)
        _raises_naming(path, match, lambda: DairV2XI(root)[0])
        write_dair(root)  # restore
    _edit_json(info, lambda frames: frames[2].pop("calib_virtuallidar_to_camera_path"))
    _raises_naming(info, "frame 2: missing key 'calib_virtuallidar_to_camera_path'", lambda: DairV2XI(root))
    _edit_json(info, lambda frames: frames[0].pop("label_camera_path"))
    _raises_naming(info, "frame 0: missing key 'label_camera_std_path' \\(or 'label_camera_path'\\)",
                   lambda: DairV2XI(root))
    _edit_json(info, lambda frames: frames[0].pop("label_virtuallidar_path"))
    _raises_naming(info, "frame 0: missing key 'label_lidar_std_path' \\(or 'label_virtuallidar_path'\\)",
                   lambda: DairV2XI(root, labels="virtuallidar"))


def test_error_is_a_value_error_and_picklable():
    err = DatasetError("/x/y.json", "missing key\n 'a'")
    assert isinstance(err, ValueError) and str(err) == "/x/y.json: missing key 'a'"
    again = pickle.loads(pickle.dumps(err))
    assert str(again) == str(err) and again.path == err.path

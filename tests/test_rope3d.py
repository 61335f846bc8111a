"""Rope3D loader on fixtures written in the data set's exact format from known ego-frame objects."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fixtures_datasets import IMAGE_H, IMAGE_W, K, write_rope3d
from reco.data.errors import DatasetError
from reco.data.rope3d import Rope3D, ego_to_camera_from_plane, tilt_rotation
from reco.geometry import camera_height_and_depression, project
from reco.sample import CLASSES, Sample

MERGED = [["Car", "Big Vehicle", "Pedestrian", "Cyclist"], ["Car", "Big Vehicle", "Cyclist", "Cyclist"], ["Car"]]
KEPT_MERGED = [[0, 1, 2, 4], [0, 1, 2, 3], [1]]  # BEVHeight's (default): barrow and the zero-size row dropped
# Rope3D's devkit: barrow is a Pedestrian (frame 2, object 2); the zero-size motorcyclist is still dropped.
OFFICIAL = [["Car", "Big Vehicle", "Pedestrian", "Cyclist"], ["Car", "Big Vehicle", "Cyclist", "Cyclist"],
            ["Car", "Pedestrian"]]
KEPT_OFFICIAL = [[0, 1, 2, 4], [0, 1, 2, 3], [1, 2]]
SPLIT = [["Car", "Big Vehicle", "Pedestrian"], ["Car", "Big Vehicle", "Cyclist"], ["Car"]]
KEPT_SPLIT = [[0, 1, 2], [0, 1, 2], [1]]


def _angle_diff(a, b):
    return (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture
def rope(tmp_path):
    return tmp_path, write_rope3d(tmp_path)


def test_recovers_ego_frame_boxes_and_camera_height(rope):
    root, truth = rope
    ds = Rope3D(root)
    assert len(ds) == 3 and ds.frame_ids == [f.frame_id for f in truth]
    for sample, frame, classes, kept in zip(ds, truth, MERGED, KEPT_MERGED):
        assert isinstance(sample, Sample)
        assert sample.sample_id == frame.frame_id and sample.camera == "rope3d" and sample.offset_true is None
        np.testing.assert_allclose(sample.K, K)
        # Frames 1 and 2 store the plane scaled by -2.5 and 0.5: the loader normalises and orients it.
        np.testing.assert_allclose(sample.T_nominal, frame.T_ego_to_cam, atol=1e-9)
        height, _ = camera_height_and_depression(torch.from_numpy(sample.T_nominal))
        assert float(height) == pytest.approx(frame.height_m, abs=1e-9)
        assert list(sample.classes) == classes and set(classes) <= set(CLASSES)
        want = np.array([frame.objects[i].box for i in kept])
        # The label stores the bottom centre in the camera frame; the sample holds the ego-frame centre.
        np.testing.assert_allclose(sample.boxes_3d[:, :6], want[:, :6], atol=1e-9)
        np.testing.assert_allclose(_angle_diff(sample.boxes_3d[:, 6], want[:, 6]), 0.0, atol=1e-9)
        np.testing.assert_allclose(sample.boxes_2d, frame.boxes_2d()[kept], atol=1e-9)
        np.testing.assert_array_equal(sample.truncation, 0.0)  # BEVHeight writes truncation 0 for every object
        np.testing.assert_array_equal(sample.occlusion, [frame.objects[i].occluded for i in kept])
        assert sample.image.shape == (IMAGE_H, IMAGE_W, 3) and sample.image.dtype == np.uint8
        b, g, r = frame.image_bgr
        np.testing.assert_allclose(sample.image.reshape(-1, 3).mean(0), [r, g, b], atol=3)


def test_official_protocol_maps_barrow_to_pedestrian_and_keeps_truncation(rope):
    root, truth = rope
    for sample, frame, classes, kept in zip(Rope3D(root, protocol="official"), truth, OFFICIAL, KEPT_OFFICIAL):
        assert list(sample.classes) == classes
        np.testing.assert_allclose(sample.boxes_3d[:, :3], [frame.objects[i].box[:3] for i in kept], atol=1e-9)
        # The stored number clipped to [0, 1]: the truck's 0.25 stays, the tricyclist's 1.7 becomes 1.
        np.testing.assert_allclose(sample.truncation, [min(frame.objects[i].truncation, 1.0) for i in kept])
    assert Rope3D(root, protocol="official")[0].truncation.max() == 1.0
    with pytest.raises(ValueError, match="protocol must be one of"):
        Rope3D(root, protocol="kitti")


def test_zero_size_rows_are_dropped(rope):
    root, truth = rope
    label = (root / "label_2" / f"{truth[2].frame_id}.txt").read_text()
    assert any(line.startswith("motorcyclist") and line.split()[8:11] == ["0.0"] * 3 for line in label.splitlines())
    for protocol in ("bevheight", "official"):
        sample = Rope3D(root, protocol=protocol)[2]
        assert "Cyclist" not in list(sample.classes) and (sample.boxes_3d[:, 3:6] > 0).all()


def test_box_centres_project_inside_2d_boxes(rope):
    root, _ = rope
    for sample in Rope3D(root):
        pixels, depth = project(torch.from_numpy(sample.boxes_3d[:, :3]), torch.from_numpy(sample.K),
                                torch.from_numpy(sample.T_nominal))
        u, v = pixels.numpy().T
        x0, y0, x1, y1 = sample.boxes_2d.T
        assert (depth.numpy() > 0).all()
        assert ((x0 <= u) & (u <= x1) & (y0 <= v) & (v <= y1)).all(), sample.sample_id


def test_plane_to_extrinsic_conventions():
    # A level camera 4 m up: ground plane y = 4 in camera coordinates (y down), any scale or sign.
    for plane in ([0.0, 1.0, 0.0, -4.0], [0.0, -3.0, 0.0, 12.0]):
        T = ego_to_camera_from_plane(np.array(plane))
        np.testing.assert_allclose(T[:3, :3], [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-12)  # x fwd, y left, z up
        np.testing.assert_allclose(np.linalg.inv(T)[:3, 3], [0.0, 0.0, 4.0], atol=1e-12)
    np.testing.assert_allclose(tilt_rotation(np.array([0.0, -1.0, 0.0])), np.eye(3))
    normal = np.array([0.0, -math.cos(0.2), -math.sin(0.2)])
    np.testing.assert_allclose(tilt_rotation(normal) @ [0.0, -1.0, 0.0], normal, atol=1e-12)
    for bad, match in (([0, 0, 0, 1.0], "zero normal"), ([0, 1.0, 0, 0], "on the ground plane"),
                       ([0, 0, 1.0, 5.0], "perpendicular")):
        with pytest.raises(ValueError, match=match):
            ego_to_camera_from_plane(np.array(bad))


def test_unmerged_classes(rope):
    root, truth = rope
    for sample, frame, classes, kept in zip(Rope3D(root, merge_classes=False), truth, SPLIT, KEPT_SPLIT):
        assert list(sample.classes) == classes
        np.testing.assert_allclose(sample.boxes_3d[:, :3], [frame.objects[i].box[:3] for i in kept], atol=1e-9)


def test_split_file_and_image_folder_name(tmp_path):
    truth = write_rope3d(tmp_path, image_dir="image")
    ds = Rope3D(tmp_path, split_file=tmp_path / "val.txt")
    assert ds.frame_ids == [truth[1].frame_id, truth[2].frame_id]
    assert ds[1].sample_id == truth[2].frame_id
    (tmp_path / "image" / f"{truth[1].frame_id}.jpg").unlink()
    with pytest.raises(DatasetError, match="missing image; tried") as info:
        ds[0]
    message = str(info.value)
    assert f"image_2/{truth[1].frame_id}.jpg" in message and f"image/{truth[1].frame_id}.jpg" in message


def test_nonzero_p2_translation_keeps_the_ego_origin_below_the_camera(rope):
    root, truth = rope
    fid = truth[0].frame_id
    P2 = np.hstack([K, K @ np.array([[0.5], [0.0], [0.0]])])  # image camera 0.5 m right of the label camera
    (root / "calib" / f"{fid}.txt").write_text("P2: " + " ".join(map(repr, P2.ravel().tolist())) + "\n")
    sample = Rope3D(root)[0]
    centre = np.linalg.inv(sample.T_nominal)[:3, 3]
    np.testing.assert_allclose(centre[:2], 0.0, atol=1e-9)
    assert centre[2] == pytest.approx(truth[0].height_m, abs=0.1)
    uv, _ = project(torch.from_numpy(sample.boxes_3d[:, :3]), torch.from_numpy(K), torch.from_numpy(sample.T_nominal))
    uv_truth, _ = project(torch.from_numpy(truth[0].objects[0].box[None, :3]), torch.from_numpy(P2[:, :3]),
                          torch.from_numpy(_shifted(truth[0].T_ego_to_cam, [0.5, 0.0, 0.0])))
    np.testing.assert_allclose(uv[0].numpy(), uv_truth[0].numpy(), atol=1e-6)  # the same pixel as P2 @ X


def _shifted(T, shift):
    out = T.copy()
    out[:3, 3] += shift
    return out


# ----------------------------------------------------------------------------- errors


def _raises_naming(path, match, load):
    with pytest.raises(DatasetError, match=match) as info:
        load()
    message = str(info.value)
    assert str(path) in message and "\n" not in message
    return message


def _replace_line(path, number, text):
    lines = path.read_text().splitlines()
    lines[number - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_missing_files(rope):
    root, truth = rope
    fid = truth[0].frame_id
    for sub in ("calib", "denorm", "label_2"):
        path = root / sub / f"{fid}.txt"
        path.unlink()
        _raises_naming(path, "missing", lambda: Rope3D(root, split_file=_ids(root, fid))[0])
        write_rope3d(root)
    _raises_naming(root / "nope.txt", "missing split file", lambda: Rope3D(root, split_file=root / "nope.txt"))
    _raises_naming(root / "empty" / "label_2", "missing label folder", lambda: Rope3D(root / "empty"))


def _ids(root, *ids):
    path = root / "ids.txt"
    path.write_text("".join(f"{i}\n" for i in ids))
    return path


def test_malformed_text(rope):
    root, truth = rope
    fid = truth[0].frame_id
    label, calib, denorm = (root / sub / f"{fid}.txt" for sub in ("label_2", "calib", "denorm"))
    good = label.read_text().splitlines()[1].split()
    cases = [
        (label, 2, " ".join(good[:-1]), "line 2: expected 15 columns .* got 14"),
        (label, 2, " ".join(good + ["0.9"]), "line 2: expected 15 columns .* got 16"),
        (label, 3, " ".join(good[:5] + ["left"] + good[6:]), "line 3: non-numeric field 'left'"),
        (label, 4, " ".join(["trafficcone"] + good[1:4] + ["nan"] + good[5:]), "line 4: non-finite"),
        (calib, 1, "P2: " + " ".join(["1.0"] * 11), "line 1: P2 must have 12 numbers, got 11"),
        (calib, 1, "P0: " + " ".join(["1.0"] * 12), "no 'P2:' line"),
        (calib, 1, "P2: " + " ".join(["0.0"] * 12), "singular"),
        (denorm, 1, "0.1 -0.9 6.0", "line 1: expected 4 numbers"),
        (denorm, 1, "0.0 1.0 0.0 0.0", "camera lies on the ground plane"),
        (denorm, 1, "a b c d", "non-numeric field 'a'"),
    ]
    for path, number, text, match in cases:
        _replace_line(path, number, text)
        _raises_naming(path, match, lambda: Rope3D(root)[0])
        write_rope3d(root)  # restore
    denorm.write_text("\n")
    _raises_naming(denorm, "empty", lambda: Rope3D(root)[0])

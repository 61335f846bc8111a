"""`reco.data.export` and `reco export`: synthetic frames written as DAIR-V2X-I / Rope3D read back, frame for frame,
by the project's loaders.

Ego frames. The cache's ego frame is that of the site's nominal pose; a data set's calibration is the true pose
``T_true``, and the loaders derive their ego frame from it (origin below the true optical centre, +x along its
optical axis projected on the ground). The two frames are related by the planar rigid transform
``E = reco.data.dair.ego_from_lidar(T_true)`` (loader ego <- cache ego: a rotation about z by the true optical
axis' heading and a shift in the ground plane; z, the ground and the camera height are the same), so a loader
in its default ego frame reads ``T_nominal = T_true @ inv(E)`` and boxes ``transform_boxes_planar(boxes, E)``.
The tests compare in the cache's frame: ``T_nominal @ E == T_true`` and ``transform_boxes_planar(loaded,
inv(E)) == boxes``. DAIR's virtual-LiDAR frame is written as the cache's ego frame, so ``frame="lidar"`` reads
``T_true`` and the boxes as they are (no transform).

Quantisation. Numbers are written at full float64 precision (JSON / ``repr``), so K, poses and boxes read
back to rounding. DAIR stores truncation as an integer state: any truncated object (fraction > 0) reads back
as 1.0, an untruncated one as 0.0. Rope3D stores the fraction: read back exactly under ``protocol="official"``,
as 0 under BEVHeight's rules (the default). Occlusion (0, 1, 2) is exact in both. JPEG images (quality 95)
differ from the rendered pixels by the codec's error; PNG (``lossless=True``) is exact.
"""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest
from click.testing import CliRunner

from reco.cli import main
from reco.data.dair import DairV2XI, ego_from_lidar, transform_boxes_planar
from reco.data.export import (DAIR_SPLIT_FILE, FORMATS, dair_truncated_state, export_frames, frame_ids,
                              split_counts)
from reco.data.rope3d import Rope3D
from reco.data.training import render_synthetic_frames
from reco.model.config import load_config

FRAMES = 6
IMAGE_SIZE = (192, 108)  # width, height
BOX_ATOL = 1e-6  # metres / radians
POSE_ATOL = 1e-9
JPEG_MEAN_ABS_ERROR = 4.0  # grey levels: quality 95 (4:2:0 chroma) gives 2.1 to 2.7 on these tiny, edge-rich frames


def _angle_diff(a, b):
    return (np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module")
def cache():
    cfg = load_config("cpu-default")  # bundled sites; true poses drawn wide from train.perturb, as `reco export`
    frames = render_synthetic_frames(cfg.data, FRAMES, IMAGE_SIZE, seed=3, pose_spread=cfg.train.perturb)
    assert all(len(b) for b in frames.boxes_3d) and any((t > 0).any() for t in frames.truncation)
    assert any((o > 0).any() for o in frames.occlusion)
    # The true poses are off the sites' nominal ones, so the loaders' ego frames differ from the cache's.
    assert all(np.abs(ego_from_lidar(T) - np.eye(4)).max() > 1e-3 for T in frames.T_true)
    return frames


@pytest.fixture(scope="module")
def exported(cache, tmp_path_factory):
    """{(format, lossless): summary} for both formats, PNG and JPEG."""
    root = tmp_path_factory.mktemp("export")
    return {(fmt, lossless): export_frames(cache, root / f"{fmt}-{lossless}", fmt, lossless=lossless)
            for fmt in FORMATS for lossless in (True, False)}


def _assert_common_fields(sample, cache, i):
    np.testing.assert_allclose(sample.K, cache.K[i], atol=POSE_ATOL, rtol=0)
    assert list(sample.classes) == list(cache.classes[i])  # nothing dropped, nothing renamed
    np.testing.assert_allclose(sample.boxes_2d, cache.boxes_2d[i], atol=BOX_ATOL, rtol=0)
    np.testing.assert_array_equal(sample.occlusion, cache.occlusion[i])
    assert sample.image.shape == (IMAGE_SIZE[1], IMAGE_SIZE[0], 3)


def _assert_boxes(loaded, want):
    assert loaded.shape == want.shape
    np.testing.assert_allclose(loaded[:, :6], want[:, :6], atol=BOX_ATOL, rtol=0)
    np.testing.assert_allclose(_angle_diff(loaded[:, 6], want[:, 6]), 0.0, atol=BOX_ATOL)


def test_dair_round_trip(cache, exported):
    summary = exported[("dair", True)]
    assert summary["dropped_zero_size"] == 0 and summary["objects"] == sum(len(b) for b in cache.boxes_3d)
    lidar = DairV2XI(summary["loader_root"], frame="lidar")
    ego = DairV2XI(summary["loader_root"])  # the defaults: ego frame, label/camera, BEVHeight's classes
    point_cloud_labels = DairV2XI(summary["loader_root"], frame="lidar", labels="virtuallidar")
    assert lidar.frame_ids == frame_ids(FRAMES) == ego.frame_ids
    for i in range(FRAMES):
        raw, sample = lidar[i], ego[i]
        for s in (raw, sample):
            _assert_common_fields(s, cache, i)
            np.testing.assert_array_equal(s.image, cache.images[i])  # PNG: exact
            np.testing.assert_array_equal(s.truncation, (cache.truncation[i] > 0).astype(float))  # integer state
        # The virtual-LiDAR frame is the cache's ego frame: calibration and boxes exactly as in the cache.
        np.testing.assert_allclose(raw.T_nominal, cache.T_true[i], atol=POSE_ATOL, rtol=0)
        _assert_boxes(raw.boxes_3d, cache.boxes_3d[i])
        _assert_boxes(point_cloud_labels[i].boxes_3d, cache.boxes_3d[i])
        # The loader's ego frame is the true camera's (module docstring): related by E.
        E = ego_from_lidar(cache.T_true[i])
        np.testing.assert_allclose(sample.T_nominal @ E, cache.T_true[i], atol=POSE_ATOL, rtol=0)
        _assert_boxes(transform_boxes_planar(sample.boxes_3d, np.linalg.inv(E)), cache.boxes_3d[i])
        _assert_boxes(sample.boxes_3d, transform_boxes_planar(cache.boxes_3d[i], E))


def test_rope3d_round_trip(cache, exported):
    summary = exported[("rope3d", True)]
    assert summary["dropped_zero_size"] == 0
    official = Rope3D(summary["loader_root"], protocol="official")
    default = Rope3D(summary["loader_root"])
    assert official.frame_ids == frame_ids(FRAMES)
    for i in range(FRAMES):
        sample = official[i]
        _assert_common_fields(sample, cache, i)
        np.testing.assert_array_equal(sample.image, cache.images[i])
        # Rope3D holds no ego frame of its own: the loader's comes from the plane and the true optical axis.
        E = ego_from_lidar(cache.T_true[i])
        np.testing.assert_allclose(sample.T_nominal @ E, cache.T_true[i], atol=POSE_ATOL, rtol=0)
        _assert_boxes(transform_boxes_planar(sample.boxes_3d, np.linalg.inv(E)), cache.boxes_3d[i])
        np.testing.assert_allclose(sample.truncation, cache.truncation[i], atol=0, rtol=0)  # the fraction, exact
        again = default[i]
        assert list(again.classes) == list(cache.classes[i])
        np.testing.assert_array_equal(again.truncation, 0.0)  # BEVHeight's converter writes 0
        np.testing.assert_allclose(again.boxes_3d, sample.boxes_3d, atol=0, rtol=0)


@pytest.mark.parametrize("fmt", FORMATS)
def test_jpeg_images_within_codec_error(cache, exported, fmt):
    summary = exported[(fmt, False)]
    assert summary["image_format"] == "jpg"
    loader = DairV2XI(summary["loader_root"]) if fmt == "dair" else Rope3D(summary["loader_root"])
    for i in range(FRAMES):
        image = loader[i].image
        error = np.abs(image.astype(float) - cache.images[i].astype(float))
        assert error.mean() < JPEG_MEAN_ABS_ERROR, (fmt, i, error.mean())
        assert not np.array_equal(image, cache.images[i])  # it is the JPEG that was read, not a PNG


def test_split_lists(exported):
    n_train, n_val = split_counts(FRAMES, 0.2)
    assert (n_train, n_val) == (5, 1)
    ids = frame_ids(FRAMES)
    dair = exported[("dair", False)]
    split_file = dair["split_files"]["train"]
    assert split_file.endswith(DAIR_SPLIT_FILE) and dair["splits"] == {"train": 5, "val": 1}
    assert json.loads(open(split_file).read()) == {"train": ids[:5], "val": ids[5:]}
    assert DairV2XI(dair["loader_root"], split="train", split_file=split_file).frame_ids == ids[:5]
    assert DairV2XI(dair["loader_root"], split="val", split_file=split_file).frame_ids == ids[5:]
    rope = exported[("rope3d", False)]
    assert Rope3D(rope["loader_root"], split_file=rope["split_files"]["train"]).frame_ids == ids[:5]
    assert Rope3D(rope["loader_root"], split_file=rope["split_files"]["val"]).frame_ids == ids[5:]
    assert split_counts(10, 0.0) == (10, 0) and split_counts(10, 1.0) == (0, 10) and split_counts(7, 0.3) == (5, 2)
    with pytest.raises(ValueError, match="val_fraction"):
        split_counts(10, 1.5)


def test_dair_files_follow_the_release(exported):
    for lossless, ext in ((True, "png"), (False, "jpg")):
        root = exported[("dair", lossless)]["loader_root"]
        infos = json.loads(open(f"{root}/data_info.json").read())
        assert infos[0] == {
            "image_path": f"image/000000.{ext}", "pointcloud_path": "velodyne/000000.pcd",
            "calib_camera_intrinsic_path": "calib/camera_intrinsic/000000.json",
            "calib_virtuallidar_to_camera_path": "calib/virtuallidar_to_camera/000000.json",
            "label_camera_std_path": "label/camera/000000.json", "label_lidar_std_path": "label/virtuallidar/000000.json"}
        labels = json.loads(open(f"{root}/label/camera/000000.json").read())
        assert {o["type"] for o in labels} <= {"Car", "Pedestrian", "Cyclist"}
        assert {o["truncated_state"] for o in labels} <= {0, 1, 2} and {o["occluded_state"] for o in labels} <= {0, 1, 2}
        extrinsic = json.loads(open(f"{root}/calib/virtuallidar_to_camera/000000.json").read())
        assert np.shape(extrinsic["rotation"]) == (3, 3) and np.shape(extrinsic["translation"]) == (3, 1)


def test_dair_truncated_state_direction():
    width, height = 100, 50
    boxes = np.array([[0.0, 10, 20, 30], [80, 10, 100, 30], [10, 0, 20, 30], [10, 40, 20, 50], [10, 10, 20, 20],
                      [0, 0, 20, 30], [10, 10, 20, 20]])
    truncation = np.array([0.2, 0.1, 0.3, 0.05, 0.1, 0.4, 0.0])
    # left, right: horizontal; top, bottom only: vertical; no edge found: 1; corner: horizontal; not truncated: 0
    np.testing.assert_array_equal(dair_truncated_state(truncation, boxes, (width, height)), [1, 1, 2, 2, 1, 1, 0])


def _with_objects(cache, frame, **replace):
    out = copy.deepcopy(cache)
    for name, value in replace.items():
        getattr(out, name)[frame] = value
    return out


def test_zero_size_rows_are_left_out_and_counted(cache, tmp_path):
    boxes = cache.boxes_3d[0].copy()
    boxes[1, 3:6] = 0.0
    edited = _with_objects(cache, 0, boxes_3d=boxes)
    for fmt in FORMATS:
        summary = export_frames(edited, tmp_path / fmt, fmt)
        assert summary["dropped_zero_size"] == 1
        assert summary["objects"] == sum(len(b) for b in cache.boxes_3d) - 1
        loader = DairV2XI(summary["loader_root"]) if fmt == "dair" else Rope3D(summary["loader_root"])
        kept = np.delete(np.arange(len(boxes)), 1)
        assert list(loader[0].classes) == list(cache.classes[0][kept])
        np.testing.assert_allclose(loader[0].boxes_2d, cache.boxes_2d[0][kept], atol=BOX_ATOL)


def test_big_vehicle_type_names(cache, tmp_path):
    classes = cache.classes[0].copy()
    classes[0] = "Big Vehicle"
    edited = _with_objects(cache, 0, classes=classes)
    dair = export_frames(edited, tmp_path / "dair", "dair")["loader_root"]
    assert DairV2XI(dair)[0].classes[0] == "Car"  # written as Truck: BEVHeight's merged classes make it a Car
    assert DairV2XI(dair, merge_classes=False)[0].classes[0] == "Big Vehicle"
    rope = export_frames(edited, tmp_path / "rope3d", "rope3d")["loader_root"]
    assert list(Rope3D(rope)[0].classes) == list(classes)


def test_frame_without_objects(cache, tmp_path):
    empty = _with_objects(cache, 1, boxes_3d=np.zeros((0, 7)), classes=np.zeros(0, object),
                          boxes_2d=np.zeros((0, 4)), truncation=np.zeros(0), occlusion=np.zeros(0, np.int64))
    for fmt in FORMATS:
        root = export_frames(empty, tmp_path / fmt, fmt)["loader_root"]
        sample = (DairV2XI(root) if fmt == "dair" else Rope3D(root))[1]
        assert sample.num_objects == 0 and sample.image.shape == (IMAGE_SIZE[1], IMAGE_SIZE[0], 3)


def test_bad_input(cache, tmp_path):
    with pytest.raises(ValueError, match="format must be one of"):
        export_frames(cache, tmp_path, "kitti")
    with pytest.raises(ValueError, match="val_fraction"):
        export_frames(cache, tmp_path, "dair", val_fraction=-0.1)
    classes = cache.classes[0].copy()
    classes[0] = "Tram"
    with pytest.raises(ValueError, match="Tram"):
        export_frames(_with_objects(cache, 0, classes=classes), tmp_path / "x", "rope3d")


def test_cli_export_end_to_end(tmp_path):
    runner = CliRunner()
    out = tmp_path / "dair"
    args = ["export", "--format", "dair", "--frames", "3", "-o", str(out), "--image-size", "96x54",
            "--val-fraction", "0.34", "--lossless", "--seed", "5"]
    result = runner.invoke(main, args)
    assert result.exit_code == 0, result.output
    assert "wrote 3 frames (2 train, 1 val" in result.output and str(out) in result.output
    loaded = DairV2XI(out, split="val", split_file=out / DAIR_SPLIT_FILE)
    assert loaded.frame_ids == ["000002"] and loaded[0].image.shape == (54, 96, 3)
    refused = runner.invoke(main, args)
    assert refused.exit_code == 1 and "not empty" in refused.output and "--overwrite" in refused.output
    assert len(refused.output.strip().splitlines()) == 1
    again = runner.invoke(main, [*args[:4], "2", *args[5:], "--overwrite"])
    assert again.exit_code == 0, again.output
    assert DairV2XI(out).frame_ids == ["000000", "000001"]  # the earlier export's third frame is gone
    rope = runner.invoke(main, ["export", "--format", "rope3d", "--frames", "2", "-o", str(tmp_path / "rope"),
                                "--image-size", "96x54", "--sites", "intersection-a"])
    assert rope.exit_code == 0, rope.output
    assert len(Rope3D(tmp_path / "rope" / "training")) == 2


def test_cli_bad_options(tmp_path):
    runner = CliRunner()
    base = ["export", "--format", "dair", "--frames", "1", "-o", str(tmp_path / "x")]
    bad_size = runner.invoke(main, [*base, "--image-size", "96by54"])
    assert bad_size.exit_code == 2 and "WIDTHxHEIGHT" in bad_size.output
    bad_site = runner.invoke(main, [*base, "--image-size", "32x18", "--sites", "nowhere"])
    assert bad_site.exit_code == 1 and "unknown site" in bad_site.output
    assert len(bad_site.output.strip().splitlines()) == 1
    (tmp_path / "file").write_text("x")
    not_dir = runner.invoke(main, ["export", "--format", "dair", "--frames", "1", "-o", str(tmp_path / "file")])
    assert not_dir.exit_code != 0

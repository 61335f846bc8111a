"""Lens distortion end to end: the models, the simulator rendering through a lens, the reader taking D,
distortion_model and P from the calibration, decode() handing the model an undistorted image, and the
per-camera refusal of a distortion model nobody knows."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from reco.data.synthetic import SyntheticWorld
from reco.lenses import (
    Lens,
    LensError,
    UnknownDistortionModel,
    distort_image,
    distort_normalised,
    lens_from_calibration,
    undistort_image,
    undistort_normalised,
)
from reco_monitor.cli import main
from reco_monitor.logs import STATUS_UNKNOWN_DISTORTION_MODEL, LogWriter, open_log
from reco_monitor.scenario import ScenarioError, parse_scenario
from reco_monitor.simulate import BASE_TIME_NS, encode_image, simulate

PLUMB_BOB = Lens("plumb_bob", (-0.25, 0.08, 0.0, 0.0, 0.0))
FISHEYE = Lens("kannala_brandt", (-0.05, 0.01, 0.0, 0.0))
RATIONAL = Lens("rational_polynomial", (-0.2, 0.05, 0.001, -0.001, 0.0, 0.1, 0.0, 0.0))

SCENARIO = """
duration_s = 0.4
fps = 5
seed = 5
site = "intersection-b"
image_size = [480, 272]
"""


def lens_table(lens: Lens, in_calibration: bool = True) -> str:
    coefficients = ", ".join(repr(c) for c in lens.coefficients)
    return (f'[lens]\nmodel = "{lens.model}"\ncoefficients = [{coefficients}]\n'
            f'in_calibration = {str(in_calibration).lower()}\n')


def first_frame(path):
    return next(iter(open_log(path).iter_frames()))


def shift_px(a: np.ndarray, b: np.ndarray, y: int, x: int, size: int = 72) -> float:
    """How far patch (y, x) of image b is displaced from the same patch of image a, pixels."""
    ga, gb = (cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)[y:y + size, x:x + size] for img in (a, b))
    (dx, dy), _ = cv2.phaseCorrelate(ga, gb)
    return float(np.hypot(dx, dy))


CORNERS = [(12, 12), (12, 396), (188, 12), (188, 396)]


# ----------------------------------------------------------------------------- the models


@pytest.mark.parametrize("lens", [PLUMB_BOB, FISHEYE, RATIONAL], ids=lambda lens: lens.model)
def test_undistorting_a_distorted_point_gives_it_back(lens):
    grid = np.stack(np.meshgrid(np.linspace(-0.55, 0.55, 23), np.linspace(-0.3, 0.3, 13)), axis=-1)
    back = undistort_normalised(lens, distort_normalised(lens, grid))
    assert np.abs(back - grid).max() < 1e-9


def test_zero_coefficients_are_a_pinhole_except_for_a_fisheye():
    assert lens_from_calibration("plumb_bob", [0.0] * 5) is None
    assert lens_from_calibration("rational_polynomial", [0.0] * 8) is None
    assert lens_from_calibration("", []) is None
    assert lens_from_calibration("whatever", []) is None  # no coefficients: nothing to undo
    assert lens_from_calibration("equidistant", [0.0] * 4) == Lens("kannala_brandt", (0.0,) * 4)


def test_model_names_and_coefficient_counts_are_checked():
    assert lens_from_calibration("plumb_bob", [-0.2, 0.05, 0.0, 0.0]).coefficients == (-0.2, 0.05, 0.0, 0.0, 0.0)
    assert lens_from_calibration("fisheye", [0.1, 0, 0, 0]).model == "kannala_brandt"
    with pytest.raises(UnknownDistortionModel, match="fisheye62"):
        lens_from_calibration("fisheye62", [0.1] * 8)
    with pytest.raises(UnknownDistortionModel):
        lens_from_calibration("", [-0.2, 0.05, 0.0, 0.0, 0.0])  # coefficients of which model?
    with pytest.raises(LensError, match="takes 8"):
        lens_from_calibration("rational_polynomial", [-0.2, 0.05, 0.0, 0.0, 0.0])
    with pytest.raises(LensError, match="not finite"):
        lens_from_calibration("plumb_bob", [float("nan"), 0, 0, 0, 0])


@pytest.mark.parametrize("lens", [PLUMB_BOB, FISHEYE, RATIONAL], ids=lambda lens: lens.model)
def test_undistort_image_undoes_distort_image(lens):
    world = SyntheticWorld(site="intersection-b", image_size=(480, 272), seed=1)
    pinhole = world.render(0.0, np.zeros(6)).image
    K = np.asarray(world.K)
    distorted = distort_image(pinhole, K, lens)
    undistorted = undistort_image(distorted, K, lens)
    assert max(shift_px(pinhole, distorted, y, x) for y, x in CORNERS) > 4.0
    assert max(shift_px(pinhole, undistorted, y, x) for y, x in CORNERS) < 0.2


# ----------------------------------------------------------------------------- simulator -> reader -> decode


@pytest.mark.parametrize("encoding", ["protobuf", "json", "ros2"])
def test_a_simulated_lens_is_written_read_and_undone_by_decode(tmp_path, encoding):
    pinhole_path, lens_path = tmp_path / "pinhole.mcap", tmp_path / "lens.mcap"
    simulate(parse_scenario(SCENARIO, "pinhole.toml"), pinhole_path, image_format="png", encoding=encoding)
    simulate(parse_scenario(SCENARIO + lens_table(PLUMB_BOB), "lens.toml"), lens_path, image_format="png",
             encoding=encoding)
    camera = open_log(lens_path).camera("cam0")
    assert camera.lens == PLUMB_BOB
    assert camera.distortion == "plumb_bob k1 -0.25 k2 0.08 p1 0 p2 0 k3 0"
    pinhole, lensed = first_frame(pinhole_path), first_frame(lens_path)
    assert pinhole.lens is None and lensed.lens == PLUMB_BOB
    raw = cv2.cvtColor(cv2.imdecode(np.frombuffer(lensed.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    expected, got = pinhole.decode(), lensed.decode()
    np.testing.assert_array_equal(got.K, expected.K)  # K is the undistorted camera matrix
    assert max(shift_px(expected.image, raw, y, x) for y, x in CORNERS) > 4.0
    # the lens samples a render twice as fine (simulate.LENS_SUPERSAMPLING), which differs from the pinhole
    # log's render by up to 0.3 px in places (rasterisation); the lens itself moves the corners 5-19 px
    assert max(shift_px(expected.image, got.image, y, x) for y, x in CORNERS) < 0.5
    half = lensed.decode(2)  # at a reduced decode the tables are made at the decoded size
    assert half.image.shape == (136, 240, 3)
    assert max(shift_px(pinhole.decode(2).image, half.image, y // 2, x // 2, 36) for y, x in CORNERS) < 0.5


def test_a_pinhole_log_decodes_exactly_as_its_bytes(tmp_path):
    path = tmp_path / "pinhole.mcap"
    simulate(parse_scenario(SCENARIO, "pinhole.toml"), path)
    frame = first_frame(path)
    assert frame.lens is None and open_log(path).camera("cam0").distortion == "none"
    raw = cv2.cvtColor(cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(frame.decode().image, raw)


def test_a_fisheye_lens_per_camera(tmp_path):
    text = SCENARIO + f"""
[[camera]]
name = "wide"
[camera.lens]
model = "equidistant"
coefficients = {list(FISHEYE.coefficients)}
[[camera]]
name = "plain"
"""
    path = tmp_path / "two.mcap"
    simulate(parse_scenario(text, "two.toml"), path)
    reader = open_log(path)
    assert reader.camera("wide").lens == FISHEYE
    assert reader.camera("plain").lens is None
    info = CliRunner().invoke(main, ["info", str(path)])
    assert info.exit_code == 0, info.output
    assert "    lens: kannala_brandt k1 -0.05 k2 0.01 k3 0 k4 0\n" in info.output
    assert "    lens: none\n" in info.output


def test_a_lens_left_out_of_the_calibration_is_rendered_but_not_written(tmp_path):
    path = tmp_path / "ignored.mcap"
    simulate(parse_scenario(SCENARIO + lens_table(PLUMB_BOB, in_calibration=False), "ignored.toml"), path,
             image_format="png")
    frame = first_frame(path)
    assert frame.lens is None
    raw = cv2.cvtColor(cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(frame.decode().image, raw)  # seen as a pinhole: what ignoring D does


@pytest.mark.parametrize("table, problem", [
    ('[lens]\ncoefficients = [0.1]\n', "lens.model: missing"),
    ('[lens]\nmodel = "fisheye62"\ncoefficients = [0.1]\n', "unknown distortion model 'fisheye62'"),
    ('[lens]\nmodel = "plumb_bob"\ncoefficients = [0.1, 0.2]\n', "plumb_bob takes 4 or 5 coefficients"),
    ('[lens]\nmodel = "plumb_bob"\ncoefficients = [0.1, 0.2, 0, 0]\nk1 = 3\n', "lens.k1: unknown key"),
])
def test_a_bad_lens_table_is_a_one_line_scenario_error(table, problem):
    with pytest.raises(ScenarioError, match=problem):
        parse_scenario(SCENARIO + table, "bad.toml")


# ----------------------------------------------------------------------------- what real recorders write


def write_log(path, lens=None, K=None, P=None, encoding="protobuf", frames=2):
    """A log of one camera ``cam0`` rendered by the synthetic world (pinhole images at ``P`` or ``K``), with
    the calibration written as given: ``lens`` a ``Lens`` or a raw ``(model, D)`` pair, ``K``/``P`` (3, 3)."""
    world = SyntheticWorld(site="intersection-b", image_size=(480, 272), seed=2)
    K_world = np.asarray(world.K)
    with LogWriter(path, encoding=encoding) as writer:
        writer.add_camera("cam0", 480, 272, K_world if K is None else K, np.asarray(world.T_nominal), lens=lens, P=P)
        for i in range(frames):
            t_ns = BASE_TIME_NS + i * 200_000_000
            if i == 0:
                writer.write_calibration(t_ns, "cam0")
                writer.write_transform(t_ns)
            writer.write_image("cam0", t_ns, encode_image(world.render(i * 0.2, np.zeros(6)).image, "png"), "png")
    return K_world


@pytest.mark.parametrize("encoding", ["protobuf", "ros2"])
def test_a_rectified_image_uses_P_as_its_camera_matrix(tmp_path, encoding):
    path = tmp_path / "rect.mcap"
    raw_K = np.array([[520.0, 0.0, 236.0], [0.0, 518.0, 139.0], [0.0, 0.0, 1.0]])  # of the unrectified camera
    K_rect = np.asarray(SyntheticWorld(site="intersection-b", image_size=(480, 272), seed=2).K)  # the renderer's
    write_log(path, K=raw_K, P=K_rect, encoding=encoding, frames=1)
    camera = open_log(path).camera("cam0")
    assert camera.lens is None and "rectified" in camera.distortion
    frame = first_frame(path)
    sample = frame.decode()
    np.testing.assert_array_equal(sample.K, K_rect)
    raw = cv2.cvtColor(cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(sample.image, raw)


def test_info_and_replay_name_an_unknown_distortion_model_per_camera(tmp_path, tiny_checkpoint):
    path = tmp_path / "unknown.mcap"
    write_log(path, lens=("fisheye62", [0.1, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]), frames=3)
    info = CliRunner().invoke(main, ["info", str(path)])
    assert info.exit_code == 0, info.output
    assert "unknown distortion model 'fisheye62'" in info.output
    assert "skipped (unknown_distortion_model)" in info.output
    assert all(f.status == STATUS_UNKNOWN_DISTORTION_MODEL and not f.usable for f in open_log(path).iter_frames())
    out = tmp_path / "run"
    replay = CliRunner().invoke(main, ["replay", str(path), "--checkpoint", str(tiny_checkpoint), "--out", str(out),
                                       "--no-rerun", "-q", "--threads", "1"])
    assert "Traceback" not in replay.output
    assert replay.exception is None or isinstance(replay.exception, SystemExit), replay.output
    estimates = pd.read_parquet(out / "estimates.parquet")
    assert set(estimates["status"]) == {STATUS_UNKNOWN_DISTORTION_MODEL}


def test_rerun_shows_the_undistorted_image_of_a_lens_and_the_bytes_of_a_pinhole(tmp_path):
    pinhole_path, lens_path = tmp_path / "pinhole.mcap", tmp_path / "lens.mcap"
    simulate(parse_scenario(SCENARIO, "pinhole.toml"), pinhole_path, image_format="png")
    simulate(parse_scenario(SCENARIO + lens_table(PLUMB_BOB), "lens.toml"), lens_path, image_format="png")
    pinhole, lensed = first_frame(pinhole_path), first_frame(lens_path)
    assert pinhole.display_image() == (pinhole.data, "image/png")
    data, media = lensed.display_image()
    shown = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    assert media == "image/png"
    np.testing.assert_array_equal(shown, lensed.decode().image)


# ----------------------------------------------------------------------------- DAIR-V2X-I's cam_D


def test_dair_cam_d_is_undone_on_the_image_and_the_2d_boxes(tmp_path):
    import json

    from fixtures_datasets import IMAGE_H, IMAGE_W, K, write_dair
    from reco.data.dair import DairV2XI, undistort_boxes_2d
    from reco.data.errors import DatasetError

    write_dair(tmp_path)
    plain = DairV2XI(tmp_path)[0]
    intrinsic = tmp_path / "calib/camera_intrinsic" / f"{plain.sample_id}.json"
    pattern = SyntheticWorld(site="intersection-b", image_size=(IMAGE_W, IMAGE_H), seed=3).render(0.0, np.zeros(6)).image
    cv2.imwrite(str(tmp_path / "image" / f"{plain.sample_id}.jpg"),
                cv2.cvtColor(distort_image(pattern, K, PLUMB_BOB), cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
    intrinsic.write_text(json.dumps({"cam_K": K.ravel().tolist(), "cam_D": list(PLUMB_BOB.coefficients)}))
    sample = DairV2XI(tmp_path)[0]
    corners = [(8, 8), (8, 240), (100, 8), (100, 240)]
    assert max(shift_px(pattern, sample.image, y, x) for y, x in corners) < 0.3
    assert max(shift_px(pattern, DairV2XI(tmp_path, undistort=False)[0].image, y, x) for y, x in corners) > 3.0
    np.testing.assert_allclose(sample.boxes_2d, undistort_boxes_2d(plain.boxes_2d, K, PLUMB_BOB))
    assert not np.allclose(sample.boxes_2d, plain.boxes_2d, atol=0.5)
    intrinsic.write_text(json.dumps({"cam_K": K.ravel().tolist(), "cam_D": [0.1, 0.2, 0.3]}))
    with pytest.raises(DatasetError, match="cam_D"):
        DairV2XI(tmp_path)[0]


@pytest.mark.parametrize("lens, problem", [
    (("plumb_bob", [-0.2, 0.05]), "plumb_bob takes 4 or 5 coefficients"),
    (("rational_polynomial", [float("inf")] * 8), "not finite"),
])
def test_a_distortion_its_model_refuses_skips_the_camera_with_the_reason(tmp_path, lens, problem):
    path = tmp_path / "bad.mcap"
    write_log(path, lens=lens, encoding="json", frames=2)
    reader = open_log(path)
    assert problem in reader.camera("cam0").distortion
    assert any(problem in w and "bad_distortion" in w for w in reader.warnings)
    assert {f.status for f in reader.iter_frames()} == {"bad_distortion"}

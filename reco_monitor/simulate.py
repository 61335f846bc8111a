"""Scenario -> synthetic world -> MCAP log with ground truth (the ``reco-monitor simulate`` command).

For every frame of every camera the image is rendered at the *true* pose (the scenario's perturbations
and noise applied to the nominal pose) while the calibration and transform topics carry the calibration
the unit believes in, as a real roadside unit would. What is written, at each frame time ``t``:

1. at ``t = 0`` the intrinsics of each camera and the nominal extrinsics (latched); again whenever the
   scenario recalibrates a camera, and every ``republish_s`` seconds (default 10 s, as recorders that
   republish latched topics do; ``None`` disables it);
2. the image of each camera: JPEG or PNG (``foxglove.CompressedImage``), uncompressed ``rgb8``
   (``foxglove.RawImage`` / ``sensor_msgs/msg/Image``), or one H.264 / H.265 access unit
   (``foxglove.CompressedVideo``: a keyframe every :data:`VIDEO_GOP_S`, no B-frames), seen through the
   camera's lens when the scenario gives one (the pinhole render, at :data:`LENS_SUPERSAMPLING` times the
   size, warped by the distortion, :func:`reco.lenses.distort_image`; the ground truth, 2D boxes included,
   stays that of the pinhole camera K, i.e. of the undistorted image);
3. the ground truth of each camera: the true offset from the calibration in force (degrees / metres) with
   the episodes in progress, and the 3D boxes of the traffic.

With ``bag_folder=True`` the log is a ROS 2 bag folder (``metadata.yaml`` beside ``<name>_0.mcap``), as
``ros2 bag record -s mcap`` writes it. With ``transform_chain="mount"`` each camera hangs under a two-link
tree, ``ego -> <camera>_mount`` (the mount at the camera's optical centre, axes of ego) and
``<camera>_mount -> <camera>``, whose product is the camera's extrinsic (:data:`TRANSFORM_CHAINS`).

Log times start at the scenario's ``start_utc`` (frame ``i`` at ``start_utc + i / fps``: the MCAP log and
publish times and every header stamp), or at :data:`BASE_TIME_NS` when it has none; either way fixed, so the
output is byte-for-byte deterministic for a given scenario, seed and options. Each camera's images are
rendered under its appearance (``[appearance]``: sun, brightness, colour temperature, wet, dusk). The scenario TOML is stored in the metadata record ``scenario``
(key ``toml``), and every camera's episode list in the record ``episodes`` (one JSON list per camera).
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import torch

from reco.geometry import apply_offset, relative_offset
from reco.lenses import distort_image
from reco_monitor import __version__
from reco_monitor.logs.bags import write_bag_metadata
from reco_monitor.logs.raw import encode_raw
from reco_monitor.logs.writer import COMPRESSIONS, ENCODINGS, LogWriter
from reco_monitor.scenario import Scenario

__all__ = ["BASE_TIME_NS", "IMAGE_FORMATS", "LENS_SUPERSAMPLING", "TRANSFORM_CHAINS", "VIDEO_GOP_S",
           "SimulationResult", "simulate", "encode_image"]

#: What ``image_format`` may be: compressed images, uncompressed rgb8, compressed video.
IMAGE_FORMATS = ("jpeg", "png", "raw", "h264", "h265")
#: Seconds of video from one keyframe to the next (what recorders use: 1-2 s).
VIDEO_GOP_S = 1.0
#: A camera with a lens is rendered this many times finer (as a pinhole, same pose and traffic) and the lens
#: samples that render once, so its images are as sharp as a pinhole's (at 1 the distortion's resampling
#: blurs them: a height step was then measured as pitch). The ground truth comes from the pinhole render.
LENS_SUPERSAMPLING = 2

#: Log time of the first frame when the scenario has no ``start_utc``: 2026-01-01T00:00:00Z.
BASE_TIME_NS = 1_767_225_600 * 1_000_000_000
#: How each camera's extrinsic is published: "direct" (ego -> camera) or "mount" (ego -> mount -> camera).
TRANSFORM_CHAINS = ("direct", "mount")


@dataclass(frozen=True)
class SimulationResult:
    """What :func:`simulate` wrote: the file, its size in bytes, cameras and frames per camera."""

    path: Path
    scenario: Scenario
    encoding: str
    compression: str
    cameras: tuple[str, ...]
    frames_per_camera: int
    size_bytes: int
    messages: int


def encode_image(rgb: np.ndarray, image_format: str = "jpeg", jpeg_quality: int = 80) -> bytes:
    """Compress an (H, W, 3) uint8 RGB image to JPEG (quality 1-100) or PNG bytes."""
    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if image_format == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif image_format == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise ValueError(f"image_format must be 'jpeg' or 'png', got {image_format!r}")
    if not ok:
        raise RuntimeError(f"OpenCV could not encode a {rgb.shape} image as {image_format}")
    return buf.tobytes()


def _default_world_factory(camera, image_size: tuple[int, int]):
    from reco.data.synthetic import SyntheticWorld

    return SyntheticWorld(site=camera.make_site(), image_size=image_size, seed=camera.seed, camera=camera.name,
                          appearance=getattr(camera, "appearance", None))


def simulate(
    scenario: Scenario,
    out_path: str | os.PathLike,
    *,
    encoding: str = "protobuf",
    compression: str = "zstd",
    jpeg_quality: int = 80,
    image_format: str = "jpeg",
    republish_s: float | None = 10.0,
    chunk_duration_s: float = 1.0,
    progress: Callable[[int, int], None] | None = None,
    world_factory: Callable[[Any, tuple[int, int]], Any] | None = None,
    bag_folder: bool = False,
    transform_chain: str = "direct",
) -> SimulationResult:
    """Render a scenario into an MCAP log.

    Args:
        scenario: a parsed scenario (:func:`reco_monitor.scenario.load_scenario` / ``load_preset``).
        out_path: the ``.mcap`` to write; written to ``<out>.part`` first and renamed when complete.
        encoding: "protobuf" (Foxglove schemas), "json" or "ros2" (CDR).
        compression: chunk compression "zstd", "lz4" or "none".
        jpeg_quality: 1-100.  image_format: "jpeg", "png", "raw" (rgb8) or "h264" / "h265" (video; the PyAV
            build must have libx264 / libx265, else a ValueError says so).
        republish_s: republish calibration and transforms this often (seconds of log time); None: only at
            the start and at recalibrations.
        chunk_duration_s: log time per chunk (what a truncated file loses at most).
        progress: called as ``progress(frames_done, frames_total)`` after every frame time (all cameras).
        world_factory: ``(CameraScenario, (width, height)) -> world`` with ``K``, ``T_nominal`` and
            ``render(time_s, offset_true)``; default the synthetic world of ``reco.data.synthetic``.
        bag_folder: write a ROS 2 bag folder at ``out_path`` (encoding "ros2"; the folder must not exist).
        transform_chain: "direct" or "mount" (see the module docstring).

    Returns:
        a :class:`SimulationResult`.
    """
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown encoding {encoding!r}; use one of {', '.join(ENCODINGS)}")
    if compression not in COMPRESSIONS:
        raise ValueError(f"unknown compression {compression!r}; use one of {', '.join(COMPRESSIONS)}")
    if not 1 <= int(jpeg_quality) <= 100:
        raise ValueError(f"jpeg_quality must be in 1..100, got {jpeg_quality}")
    if republish_s is not None and republish_s <= 0:
        raise ValueError(f"republish_s must be positive or None, got {republish_s}")
    if transform_chain not in TRANSFORM_CHAINS:
        raise ValueError(f"unknown transform chain {transform_chain!r}; use one of {', '.join(TRANSFORM_CHAINS)}")
    if bag_folder and encoding != "ros2":
        raise ValueError(f"a ROS 2 bag folder holds ROS 2 messages: use encoding 'ros2', not {encoding!r}")
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image_format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
    if image_format in ("h264", "h265"):
        from reco_monitor.logs.video import encoder_available

        if not encoder_available(image_format):
            raise ValueError(f"this PyAV build cannot encode {image_format} (no "
                             f"{'libx264' if image_format == 'h264' else 'libx265'}); use another --image-format")
    factory = world_factory or _default_world_factory
    out = Path(out_path)
    part = out.with_name(out.name + ".part")
    if bag_folder:
        if out.exists():
            raise FileExistsError(errno.EEXIST, "exists; a bag folder is not overwritten", str(out))
        shutil.rmtree(part, ignore_errors=True)
        part.mkdir(parents=True)
        part_file = part / f"{out.name}_0.mcap"
    else:
        part_file = part
    n = scenario.n_frames
    start_ns = BASE_TIME_NS if scenario.start_ns is None else scenario.start_ns
    times_ns = [start_ns + int(round(i * 1e9 / scenario.fps)) for i in range(n)]
    cams = []
    for cam in scenario.cameras:
        world = factory(cam, scenario.image_size)
        timeline = scenario.timeline(cam)
        T0 = torch.from_numpy(np.asarray(world.T_nominal, dtype=np.float64))
        cams.append((cam, world, timeline, T0, set(timeline.nominal_changes())))
    lens_worlds = {cam.name: factory(cam, tuple(LENS_SUPERSAMPLING * n for n in scenario.image_size))
                   for cam in scenario.cameras if cam.lens is not None}
    for cam, world, *_ in cams:
        if cam.name in lens_worlds:
            expected = np.diag([LENS_SUPERSAMPLING, LENS_SUPERSAMPLING, 1.0]) @ np.asarray(world.K, dtype=np.float64)
            if not np.allclose(np.asarray(lens_worlds[cam.name].K, dtype=np.float64), expected):
                raise ValueError(f"camera {cam.name!r}: the world factory's K does not scale with the image size; "
                                 f"a lens needs a finer render of the same camera")
    republish_every = None if republish_s is None else max(1, int(round(republish_s * scenario.fps)))

    try:
        messages = _write(scenario, part_file, cams, times_ns, encoding, compression, jpeg_quality, image_format,
                          republish_every, chunk_duration_s, progress, transform_chain, lens_worlds)
        if bag_folder:
            write_bag_metadata(part, [(part_file.name, times_ns[0], times_ns[-1], messages)])
    except BaseException:
        if bag_folder:
            shutil.rmtree(part, ignore_errors=True)
        else:
            part.unlink(missing_ok=True)  # no half-written log left behind (Ctrl-C included)
        raise
    os.replace(part, out)
    size = sum(f.stat().st_size for f in out.iterdir()) if bag_folder else out.stat().st_size
    return SimulationResult(out, scenario, encoding, compression, tuple(c.name for c in scenario.cameras), n,
                            size, messages)


def _mount_links(camera: str, T: np.ndarray) -> list[tuple[str, str, np.ndarray]]:
    """``ego -> <camera>_mount -> <camera>`` for extrinsic ``T`` (4, 4): the mount at the optical centre with
    the ego frame's axes, so that ``T_mount_cam @ T_ego_mount == T``."""
    mount = f"{camera}_mount"
    centre = -T[:3, :3].T @ T[:3, 3]
    T_ego_mount = np.eye(4)
    T_ego_mount[:3, 3] = -centre
    T_mount_cam = T.copy()
    T_mount_cam[:3, 3] = T[:3, 3] + T[:3, :3] @ centre  # T @ inv(T_ego_mount)
    return [("ego", mount, T_ego_mount), (mount, camera, T_mount_cam)]


def _write(scenario: Scenario, part: Path, cams: list, times_ns: list[int], encoding: str, compression: str,
           jpeg_quality: int, image_format: str, republish_every: int | None, chunk_duration_s: float,
           progress: Callable[[int, int], None] | None, transform_chain: str = "direct",
           lens_worlds: dict | None = None) -> int:
    from reco.data.synthetic import RENDERER_VERSION

    n = len(times_ns)
    with LogWriter(part, encoding=encoding, compression=compression, chunk_duration_s=chunk_duration_s) as writer:
        writer.add_metadata("scenario", {"toml": scenario.text, "name": scenario.name, "source": scenario.source,
                                         "seed": str(scenario.seed)})
        writer.add_metadata("episodes", {cam.name: json.dumps([e.to_dict() for e in cam.episodes()])
                                         for cam in scenario.cameras})
        writer.add_metadata("reco-monitor", {
            "generator": "reco-monitor simulate", "version": __version__, "renderer": str(RENDERER_VERSION),
            "encoding": encoding,
            "image_format": image_format, "jpeg_quality": str(int(jpeg_quality)), "fps": repr(float(scenario.fps)),
            "image_size": f"{scenario.image_size[0]}x{scenario.image_size[1]}",
            "republish_every_frames": "none" if republish_every is None else str(republish_every),
        })
        encoders = {}
        for cam, world, _, T0, _ in cams:
            width, height = scenario.image_size
            writer.add_camera(cam.name, width, height, np.asarray(world.K), T0.numpy(),
                              lens=cam.lens if cam.lens_in_calibration else None)
            if image_format in ("h264", "h265"):
                from reco_monitor.logs.video import VideoEncoder

                encoders[cam.name] = VideoEncoder(image_format, width, height, scenario.fps,
                                                  max(1, int(round(VIDEO_GOP_S * scenario.fps))))
        for i in range(n):
            t_ns = times_ns[i]
            t_s = i / scenario.fps
            republish = i == 0 or (republish_every is not None and i % republish_every == 0)
            nominal_now = {}
            for cam, world, timeline, T0, changes in cams:
                if republish or i in changes:
                    nominal_now[cam.name] = apply_offset(T0, torch.from_numpy(timeline.nominal_rad_m(i))).numpy()
                    writer.write_calibration(t_ns, cam.name)
            if nominal_now and transform_chain == "mount":
                writer.write_links(t_ns, [link for name, T in nominal_now.items() for link in _mount_links(name, T)])
            elif nominal_now:  # one transforms message for every camera due
                writer.write_transform(t_ns, list(nominal_now), T_nominal=nominal_now)
            for cam, world, timeline, T0, _ in cams:
                offset_render = timeline.offset_rad_m(i)
                sample = world.render(t_s, offset_render)
                image = sample.image
                if cam.lens is not None:  # the lens's view of a finer pinhole render of the same pose
                    fine = lens_worlds[cam.name].render(t_s, offset_render).image
                    image = distort_image(fine, world.K, cam.lens, LENS_SUPERSAMPLING)
                if image_format == "raw":
                    data, layout = encode_raw(image, "rgb8")
                    writer.write_raw_image(cam.name, t_ns, data, layout.width, layout.height, layout.step, "rgb8")
                elif encoders:
                    writer.write_video(cam.name, t_ns, encoders[cam.name].encode(image), image_format)
                else:
                    writer.write_image(cam.name, t_ns, encode_image(image, image_format, jpeg_quality), image_format)
                nominal = timeline.nominal_rad_m(i)
                if np.any(nominal != 0):
                    # After a recalibration the truth is measured from the new calibration.
                    T_nom = apply_offset(T0, torch.from_numpy(nominal))
                    T_true = apply_offset(T0, torch.from_numpy(offset_render))
                    offset_true = relative_offset(T_nom, T_true).numpy()
                else:
                    offset_true = offset_render
                writer.write_ground_truth(cam.name, t_ns, offset_true, timeline.episodes_at(i), boxes=sample,
                                          frame_index=i, t_s=t_s)
            if progress is not None:
                progress(i + 1, n)
        return writer.messages_written

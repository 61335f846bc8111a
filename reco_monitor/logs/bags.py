"""ROS 2 bag folders (``ros2 bag record -s mcap``) read as one log.

A bag folder holds ``metadata.yaml`` beside one or more MCAP files (``<name>_0.mcap``, ``<name>_1.mcap``, ...
when the recorder splits). :class:`BagLog` reads the files that ``metadata.yaml`` lists as one log:

* in log-time order, file after file (sorted by their first message; split files do not overlap, and a
  warning says so when they do);
* with the calibration and transform tree carried from file to file (a recorder writes ``/tf_static`` once,
  into the first file) and frames counted across files (``LogFrame.index``, ``t_s`` from the bag's start);
* each file opened, and salvaged when damaged, exactly as a single file is
  (:class:`~reco_monitor.logs.reader.LogReader`); a listed file that is missing or unreadable is a warning
  and skipped; the bag is a :class:`~reco_monitor.logs.types.LogError` when none can be read.

``metadata.yaml`` is read with PyYAML's ``safe_load`` (data only); bags stored as sqlite3 or with file compression are refused with one line.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, Iterator

from reco_monitor.logs.reader import LogReader, _FrameState
from reco_monitor.logs.transforms import Chain, TransformTree
from reco_monitor.logs.types import (DEFAULT_LIMITS, CameraInfo, ChannelInfo, LogError, LogFrame, ReaderLimits,
                                     camera_named, short_error)

__all__ = ["METADATA_FILE", "BagLog", "BagMetadata", "is_bag_folder", "read_bag_metadata", "write_bag_metadata"]

METADATA_FILE = "metadata.yaml"
_INFO_KEY = "rosbag2_bagfile_information"


def is_bag_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder holding a ROS 2 bag's ``metadata.yaml``."""
    path = Path(path)
    return path.is_dir() and (path / METADATA_FILE).is_file()


class BagMetadata:
    """What the reader takes from ``metadata.yaml``: the storage, the files in order, and the ROS distro."""

    def __init__(self, folder: Path, storage: str, files: list[Path], compression: str, ros_distro: str):
        self.folder, self.storage, self.files, self.compression, self.ros_distro = (
            folder, storage, files, compression, ros_distro)


def _load_yaml(text: str) -> Any:
    import yaml  # PyYAML's safe loader: plain data only, no tags that build objects

    return yaml.safe_load(text)


def read_bag_metadata(folder: str | Path) -> BagMetadata:
    """Parse ``<folder>/metadata.yaml``. Raises :class:`LogError` (one line) for an unreadable or unsupported bag."""
    folder = Path(folder)
    meta_path = folder / METADATA_FILE
    try:
        data = _load_yaml(meta_path.read_text(encoding="utf-8"))
    except LogError:
        raise
    except OSError as exc:
        raise LogError(f"{meta_path}: cannot read: {exc.strerror or exc}") from None
    except Exception as exc:  # any YAML error: the file is not a bag's metadata
        raise LogError(f"{meta_path}: not valid YAML ({short_error(exc)})") from None
    info = data.get(_INFO_KEY) if isinstance(data, dict) else None
    if not isinstance(info, dict):
        raise LogError(f"{meta_path}: no {_INFO_KEY} section; not a ROS 2 bag's metadata")
    storage = str(info.get("storage_identifier", "") or "")
    if storage and storage != "mcap":
        raise LogError(f"{folder}: a ROS 2 bag stored as {storage}, not MCAP; record with -s mcap or convert it "
                       f"(ros2 bag convert)")
    compression = str(info.get("compression_mode", "") or "")
    if compression.lower() == "file":
        raise LogError(f"{folder}: a ROS 2 bag with whole-file compression "
                       f"({info.get('compression_format', '?')}); decompress it first (ros2 bag decompress)")
    names = info.get("relative_file_paths") or [f.get("path") for f in info.get("files") or [] if isinstance(f, dict)]
    files = []
    for name in names or []:
        relative = Path(str(name))
        if relative.is_absolute() or ".." in relative.parts:
            raise LogError(f"{meta_path}: file {str(name)!r} is outside the bag folder")
        files.append(folder / relative)
    if not files:
        raise LogError(f"{meta_path}: lists no files")
    return BagMetadata(folder, storage or "mcap", files, compression, str(info.get("ros_distro", "") or ""))


def write_bag_metadata(folder: str | Path, files: list[tuple[str, int, int, int]], ros_distro: str = "humble") -> Path:
    """Write ``<folder>/metadata.yaml`` for MCAP files ``(name, first_ns, last_ns, messages)`` in order.

    The fields ``ros2 bag info`` and :func:`read_bag_metadata` read (rosbag2 metadata version 9; the per-topic
    counts are left empty). Returns the path written.
    """
    start = min(f[1] for f in files)
    end = max(f[2] for f in files)
    lines = [f"{_INFO_KEY}:", "  version: 9", "  storage_identifier: mcap",
             "  duration:", f"    nanoseconds: {end - start}",
             "  starting_time:", f"    nanoseconds_since_epoch: {start}",
             f"  message_count: {sum(f[3] for f in files)}", "  topics_with_message_count: []",
             '  compression_format: ""', '  compression_mode: ""', "  relative_file_paths:"]
    lines += [f"    - {name}" for name, *_ in files]
    lines.append("  files:")
    for name, first, last, count in files:
        lines += [f"    - path: {name}", "      starting_time:", f"        nanoseconds_since_epoch: {first}",
                  "      duration:", f"        nanoseconds: {last - first}", f"      message_count: {count}"]
    lines += ["  custom_data: ~", f"  ros_distro: {ros_distro}", ""]
    path = Path(folder) / METADATA_FILE
    path.write_text("\n".join(lines), encoding="utf-8")
    return path


class BagLog:
    """A ROS 2 bag folder opened as one log; the same public surface as
    :class:`~reco_monitor.logs.reader.LogReader` (made by :func:`reco_monitor.logs.open_log`).

    Attributes beyond the reader's: ``bag`` (:class:`BagMetadata`), ``parts`` (the readers of the files read,
    in log-time order), ``missing_files`` (listed files that are absent or could not be opened).
    """

    def __init__(self, folder: Path, camera: str | None = None, topic: str | None = None,
                 start_s: float | None = None, end_s: float | None = None,
                 limits: ReaderLimits = DEFAULT_LIMITS, ego_frame: str | None = None):
        self.path = Path(folder)
        self.name = self.path.name
        self.limits = limits
        self.ego_frame = ego_frame or None
        self.bag = read_bag_metadata(self.path)
        self._own_warnings: list[str] = []
        self.missing_files: list[Path] = []
        parts: list[LogReader] = []
        for file in self.bag.files:
            if not file.is_file():
                self.missing_files.append(file)
                self._own_warnings.append(f"{self.name}: {METADATA_FILE} lists {file.name}, which is missing; skipped")
                continue
            try:
                parts.append(LogReader(file, None, None, None, None, limits, ego_frame, part_of_bag=True))
            except LogError as exc:
                self.missing_files.append(file)
                self._own_warnings.append(f"{exc}; this file of the bag is skipped")
        if not parts:
            raise LogError(f"{self.path}: none of the {len(self.bag.files)} files its {METADATA_FILE} lists can be "
                           f"read ({'; '.join(w for w in self._own_warnings)})")
        self.parts = sorted(parts, key=lambda p: p.start_ns)
        for before, after in zip(self.parts, self.parts[1:]):
            if after.start_ns < before.end_ns:
                self._own_warnings.append(f"{self.name}: files {before.name} and {after.name} overlap in time; "
                                          f"they are read one after the other")
        self.start_ns = self.parts[0].start_ns
        self.end_ns = max(p.end_ns for p in self.parts)
        for part in self.parts:
            part._bag_start_ns = self.start_ns
        self._merge_cameras()
        self._select(camera, topic)
        try:
            for part in self.parts:
                part._resolve_window(start_s, end_s)
        except LogError as exc:
            raise LogError(str(exc).replace(str(self.parts[0].path), str(self.path))) from None
        self.start_s, self.end_s = start_s, end_s
        self.frames_yielded = 0
        self.frames_unusable = 0

    # ------------------------------------------------------------------ the reader's surface

    file_size = property(lambda self: sum(p.file_size for p in self.parts))
    used_summary = property(lambda self: all(p.used_summary for p in self.parts))
    scanned = property(lambda self: any(p.scanned for p in self.parts))
    damaged = property(lambda self: any(p.damaged for p in self.parts))
    ignored_transforms = property(lambda self: sum(p.ignored_transforms for p in self.parts))
    undecodable_messages = property(lambda self: sum(p.undecodable_messages for p in self.parts))

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def lost_bytes(self) -> int | None:
        lost = [p.lost_bytes for p in self.parts if p.lost_bytes is not None]
        return sum(lost) if lost else None

    @property
    def lost_frames(self) -> int | None:
        if not self.damaged:
            return None
        lost = [p.lost_frames for p in self.parts if p.damaged]
        return None if any(n is None for n in lost) else sum(lost)

    @property
    def warnings(self) -> list[str]:
        out = list(self._own_warnings)
        for part in self.parts:
            out += [w for w in part.warnings if w not in out]
        return out

    @property
    def channels(self) -> list[ChannelInfo]:
        merged: dict[tuple[str, str], ChannelInfo] = {}
        for part in self.parts:
            for ch in part.channels:
                key = (ch.topic, ch.schema)
                old = merged.get(key)
                if old is None:
                    merged[key] = ch
                else:
                    count = None if old.message_count is None or ch.message_count is None else (
                        old.message_count + ch.message_count)
                    merged[key] = ChannelInfo(ch.topic, ch.schema, ch.schema_encoding, ch.message_encoding, count)
        return list(merged.values())

    @property
    def has_ground_truth(self) -> bool:
        return any(c.has_ground_truth for c in self.cameras)

    @property
    def metadata_names(self) -> list[str]:
        names: list[str] = []
        for part in self.parts:
            names += [n for n in part.metadata_names if n not in names]
        return names

    def metadata(self, name: str) -> dict[str, str] | None:
        return next((m for m in (p.metadata(name) for p in self.parts) if m is not None), None)

    @property
    def scenario_text(self) -> str | None:
        record = self.metadata("scenario")
        return None if record is None else record.get("toml")

    def camera(self, name: str) -> CameraInfo:
        """The camera of this name (KeyError without one)."""
        return camera_named(self.all_cameras, name)

    def iter_frames(self) -> Iterator[LogFrame]:
        """The selected cameras' frames of every file, in log-time order, with state carried across files."""
        self.frames_yielded = self.frames_unusable = 0
        state = _FrameState.empty()
        for part in self.parts:
            if part._window_end_ns is not None and part.start_ns >= part._window_end_ns:
                break
            part.cameras = [c for c in part.all_cameras if c.name in self._selected]
            yield from part._iter_frames(state)
            self.frames_yielded += part.frames_yielded
            self.frames_unusable += part.frames_unusable

    def __enter__(self) -> "BagLog":
        return self

    def __exit__(self, *exc: Any) -> None:
        return None

    def __repr__(self) -> str:
        return (f"BagLog({self.name!r}, files={len(self.parts)}, cameras={[c.name for c in self.cameras]}, "
                f"duration_s={self.duration_s:.1f}, warnings={len(self.warnings)})")

    # ------------------------------------------------------------------ opening

    def _merge_cameras(self) -> None:
        """One :class:`CameraInfo` per camera name over the files; its calibration and extrinsic from the first
        file that has them, the extrinsic's chain composed over the transforms of every file."""
        merged: dict[str, CameraInfo] = {}
        tree = TransformTree()  # the first value of each link, over the files in order
        first_tf: dict[str, tuple[str, str, Any]] = {}
        for part in self.parts:
            for child, (topic, schema_name, tf) in part._first_tf.items():
                if child not in first_tf:
                    first_tf[child] = (topic, schema_name, tf)
                    tree.add(tf.parent, child, tf.T, tf.t_ns, static=True)
            for cam in part.all_cameras:
                have = merged.get(cam.name)
                if have is None:
                    merged[cam.name] = dataclasses.replace(cam)
                    continue
                have.image_count = None if have.image_count is None or cam.image_count is None else (
                    have.image_count + cam.image_count)
                if have.K is None and cam.K is not None:
                    have.K, have.calibration_size = cam.K, cam.calibration_size
                    have.calibration_topics, have.calibration_count = cam.calibration_topics, cam.calibration_count
                    have.first_calibration_s = (part.start_ns - self.start_ns) / 1e9 + (cam.first_calibration_s or 0.0)
                if not have.transform_source and cam.transform_source:
                    have.transform_source, have.transform_topics = cam.transform_source, cam.transform_topics
                    have.transform_count = cam.transform_count
                if have.image_size is None:
                    have.image_size, have.image_format = cam.image_size, cam.image_format
                have.offset_topic = have.offset_topic or cam.offset_topic
                have.boxes_topic = have.boxes_topic or cam.boxes_topic
        for cam in merged.values():
            if cam.frame_id not in first_tf:
                continue
            chain = tree.lookup(tree.root_for(cam.frame_id, self.ego_frame), cam.frame_id)
            if isinstance(chain, Chain):
                cam.T_nominal, cam.parent_frame, cam.transform_chain = chain.T, chain.frames[0], chain.frames
                cam.first_transform_s = (chain.t_ns - self.start_ns) / 1e9
                cam.transform_problem = None
                for part in self.parts:
                    part._roots[cam.frame_id] = chain.frames[0]
            else:
                cam.T_nominal, cam.transform_chain = None, ()
                cam.parent_frame, cam.transform_problem = first_tf[cam.frame_id][2].parent, chain
        self._first_tf = first_tf
        self.all_cameras = list(merged.values())

    def _fail(self, problem: str) -> LogError:
        return LogError(f"{self.path}: {problem}")

    def _select(self, camera: str | None, topic: str | None) -> None:
        selected = self.all_cameras
        if topic is not None:
            selected = [c for c in selected if c.image_topic == topic]
            if not selected:
                raise self._fail(f"no image topic {topic!r} (image topics: "
                                 f"{', '.join(c.image_topic for c in self.all_cameras)})")
        if camera is not None:
            selected = [c for c in selected if camera in (c.name, c.frame_id)]
            if not selected:
                raise self._fail(f"no camera {camera!r} (cameras: {', '.join(c.name for c in self.all_cameras)})")
        for cam in selected:
            if cam.K is None:
                raise self._fail(f"camera {cam.name!r} ({cam.image_topic}) has no calibration in any of its files: "
                                 f"no CameraCalibration/CameraInfo with frame_id {cam.frame_id!r}")
            if cam.frame_id not in self._first_tf:
                raise self._fail(f"camera {cam.name!r} ({cam.image_topic}) has no extrinsic in any of its files: "
                                 f"no FrameTransform/TFMessage with child {cam.frame_id!r}")
            if cam.transform_problem is not None:
                self._own_warnings.append(f"{self.name}: {cam.name}: {cam.transform_problem}; its frames are "
                                          f"skipped (no_transform_chain)")
                for part in self.parts:
                    part._chain_warned.add(cam.name)  # said once, for the bag
        self.cameras = selected
        self._selected = {c.name for c in selected}

"""Transform trees: the extrinsic of a camera composed along the chain of frames from the ego frame.

Real systems publish a tree, not one transform per camera: ``ego -> pole_mount -> camera_optical``, the fixed
links on ``/tf_static``, the moving ones on ``/tf``. A :class:`TransformTree` holds, for every child frame, its
parent and transform as published (each frame has one parent at a time, as in tf2; a later message may
re-parent it), and :meth:`TransformTree.lookup` composes the chain from a target frame (the ego frame) down to
a source frame (the camera) at a given log time.

Convention (``docs``: conventions.md): a stored transform ``T`` maps parent coordinates to child coordinates,
``X_child = T @ X_parent`` (the inverse of the pose that tf / Foxglove messages carry), so the extrinsic of a
camera under ``ego -> a -> cam`` is ``T_a_cam @ T_ego_a``, ego -> camera.

Time: a dynamic link is taken at its latest value at or before the lookup time (the last
:data:`MAX_HISTORY_PER_FRAME` values of each frame are kept); a static link (``/tf_static``) holds at every
time once it is known, as tf2's static transforms do; a newer static value replaces the old one.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = [
    "COMMON_EGO_FRAMES",
    "MAX_HISTORY_PER_FRAME",
    "MAX_CHAIN_DEPTH",
    "MAX_FRAMES",
    "TransformTree",
    "Chain",
    "is_static_topic",
]

#: Names tried, in order, for the ego (ground) frame when none is given and ``ego`` is not in the tree.
COMMON_EGO_FRAMES = ("ego", "base_link", "map", "world")
#: Dynamic values kept per child frame (a 10 Hz /tf over 10 s); older ones are dropped.
MAX_HISTORY_PER_FRAME = 100
#: Child frames one tree holds (a site has tens); links to further new frames are ignored and counted.
MAX_FRAMES = 10_000
#: Longest chain followed (real trees are a few links deep); a longer walk is reported as a cycle.
MAX_CHAIN_DEPTH = 64


def is_static_topic(topic: str) -> bool:
    """Whether a transform topic carries static transforms (``/tf_static``, ``/<ns>/tf_static``)."""
    return topic.rstrip("/").endswith("tf_static")


@dataclass(frozen=True)
class Chain:
    """A composed lookup: ``T`` (4, 4) target -> source (ego -> camera), the frames from target to source,
    and ``t_ns``, the log time of the newest link used."""

    T: np.ndarray
    frames: tuple[str, ...]
    t_ns: int

    @property
    def text(self) -> str:
        """e.g. ``"ego -> pole_mount -> cam0"``."""
        return " -> ".join(self.frames)


@dataclass
class _Link:
    parent: str
    T: np.ndarray
    t_ns: int


class TransformTree:
    """Parent -> child transforms over time, looked up along chains of any depth (see the module docstring)."""

    def __init__(self, history: int = MAX_HISTORY_PER_FRAME, max_frames: int = MAX_FRAMES) -> None:
        self._static: dict[str, _Link] = {}
        self._dynamic: dict[str, deque[_Link]] = {}
        self._history = history
        self._max_frames = max_frames
        self.ignored_frames = 0  # links to new child frames beyond ``max_frames``, not kept

    def add(self, parent: str, child: str, T: np.ndarray, t_ns: int, static: bool = False) -> None:
        """Record ``T`` (4, 4, parent -> child, ``X_child = T @ X_parent``) published at ``t_ns``."""
        link = _Link(parent, np.asarray(T, dtype=np.float64), int(t_ns))
        if child not in self._static and child not in self._dynamic and \
                len(self._static) + len(self._dynamic) >= self._max_frames:
            self.ignored_frames += 1
            return
        if static:
            self._static[child] = link
            self._dynamic.pop(child, None)  # the newest publication decides, static or not
            return
        self._static.pop(child, None)
        values = self._dynamic.setdefault(child, deque(maxlen=self._history))
        while values and values[-1].t_ns > link.t_ns:  # out of order: keep the history sorted
            values.pop()
        values.append(link)

    def has(self, frame: str) -> bool:
        """Whether ``frame`` appears in the tree, as a child or as a parent."""
        if frame in self._static or frame in self._dynamic:
            return True
        return any(l.parent == frame for l in self._static.values()) or any(
            v and v[-1].parent == frame for v in self._dynamic.values())

    def has_parent(self, frame: str) -> bool:
        return frame in self._static or bool(self._dynamic.get(frame))

    def _link(self, child: str, t_ns: int | None) -> _Link | None:
        if child in self._static:
            return self._static[child]
        values = self._dynamic.get(child)
        if not values:
            return None
        if t_ns is None:
            return values[-1]
        for link in reversed(values):
            if link.t_ns <= t_ns:
                return link
        return None

    def lookup(self, target: str, source: str, t_ns: int | None = None) -> Chain | str:
        """The chain from ``target`` (the ego frame) to ``source`` (a camera) at ``t_ns`` (None: the latest).

        Returns a :class:`Chain`, or a one-line reason naming the frames when there is none: a frame without
        a parent (at that time) before ``target`` is reached, or a cycle.
        """
        T = np.eye(4)
        frames = [source]
        newest = None
        frame = source
        seen = {source}
        while frame != target:
            link = self._link(frame, t_ns)
            if link is None:
                late = self.has_parent(frame) and t_ns is not None
                why = f"{frame} has no parent yet" if late else f"{frame} has no parent"
                return f"no transform chain from {target} to {source} ({why})"
            T = T @ link.T
            newest = link.t_ns if newest is None else max(newest, link.t_ns)
            frame = link.parent
            if frame in seen or len(frames) > MAX_CHAIN_DEPTH:
                loop = " -> ".join(reversed(frames + [frame]))
                return f"no transform chain from {target} to {source} (a cycle: {loop})"
            seen.add(frame)
            frames.append(frame)
        return Chain(T, tuple(reversed(frames)), newest if newest is not None else 0)

    def ancestors(self, frame: str) -> list[str]:
        """The frames above ``frame``, nearest first, at the latest values (stops at a cycle)."""
        out: list[str] = []
        seen = {frame}
        while True:
            link = self._link(frame, None)
            if link is None or link.parent in seen:
                return out
            frame = link.parent
            seen.add(frame)
            out.append(frame)

    def root_for(self, frame: str, ego_frame: str | None) -> str:
        """The ego frame to look ``frame`` up from: ``ego_frame`` when given, else the first of
        :data:`COMMON_EGO_FRAMES` above ``frame``, else ``"ego"`` (the lookup then names the missing link)."""
        if ego_frame:
            return ego_frame
        above = self.ancestors(frame)
        for name in COMMON_EGO_FRAMES:
            if name in above:
                return name
        return COMMON_EGO_FRAMES[0]

"""The ground-truth label of a scripted motion (:class:`Episode`): a plain data type shared by the simulator's
scenarios, which make episodes, and the log reader, which reads them back from a log's ground-truth topic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

from reco.geometry import AXIS_UNITS

__all__ = ["Episode"]


@dataclass(frozen=True)
class Episode:
    """A ground-truth label: one scripted motion of one axis.

    Attributes:
        kind: "transient" (returns to nominal) or "persistent" (stays).
        axis: one of ``reco.geometry.AXES``.
        start_s: seconds from the log start when the motion begins.
        end_s: when the camera stops moving: a transient is back at nominal, a persistent one has reached
            its final value (the ramp end; a step's ``start_s``).
        source: the perturbation kind that made it: "jitter", "ramp" or "step".
        amplitude: peak (jitter) or final (ramp, step) offset, degrees for rotations, metres for translations.
        closed_s: for a persistent episode, when a recalibration absorbed it (None: never).
    """

    kind: str
    axis: str
    start_s: float
    end_s: float
    source: str
    amplitude: float
    closed_s: float | None = None

    @property
    def unit(self) -> str:
        return AXIS_UNITS[self.axis]

    def active(self, t_s: float) -> bool:
        """Whether the episode is in progress at ``t_s`` (seconds from the log start)."""
        if t_s < self.start_s:
            return False
        if self.kind == "transient":
            return t_s <= self.end_s
        return self.closed_s is None or t_s < self.closed_s

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the ground-truth topic's ``episodes`` entries)."""
        return {"kind": self.kind, "axis": self.axis, "start_s": self.start_s, "end_s": self.end_s,
                "source": self.source, "amplitude": self.amplitude, "unit": self.unit, "closed_s": self.closed_s}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Episode":
        closed = data.get("closed_s")
        return cls(kind=str(data["kind"]), axis=str(data["axis"]), start_s=float(data["start_s"]),
                   end_s=float(data["end_s"]), source=str(data.get("source", "")),
                   amplitude=float(data.get("amplitude", 0.0)), closed_s=None if closed is None else float(closed))

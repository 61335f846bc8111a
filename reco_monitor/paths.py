"""Where the bundled things live: the sample recordings (a source checkout's recordings/ folder)."""

from __future__ import annotations

from pathlib import Path

__all__ = ["recordings_dir", "bundled_recordings"]


def recordings_dir() -> Path:
    """The repository's ``recordings/`` folder (the package is installed editable from a checkout)."""
    return Path(__file__).resolve().parent.parent / "recordings"


def bundled_recordings() -> list[Path]:
    """The bundled sample logs, sorted by name (empty when the folder is not there)."""
    folder = recordings_dir()
    return sorted(folder.glob("*.mcap")) if folder.is_dir() else []

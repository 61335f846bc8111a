"""``DatasetError`` and the small readers the data-set loaders share.

Every problem with a data set on disk (a missing file, malformed JSON or text, a missing key, a field
that is not a number or has the wrong shape) surfaces as a :class:`DatasetError` whose one-line message
names the offending file and what is wrong with it, never as a bare ``KeyError`` / ``IndexError`` /
``json.JSONDecodeError``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

__all__ = ["DatasetError", "require_file", "load_json", "read_lines", "read_image_rgb", "get_key", "as_array"]


class DatasetError(ValueError):
    """A data-set file is missing or malformed.

    ``str(err)`` is ``"<path>: <problem>"`` on one line; ``err.path`` and ``err.problem`` hold the parts.
    """

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = " ".join(str(problem).split())  # always one line
        super().__init__(f"{self.path}: {self.problem}")

    def __reduce__(self):  # picklable across DataLoader workers
        return (type(self), (self.path, self.problem))


def require_file(path: Path, what: str) -> Path:
    """``path`` if it is an existing file, else ``DatasetError`` ("missing <what>")."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, f"missing {what}" + (" (a folder is in its place)" if path.is_dir() else ""))
    return path


def load_json(path: Path, what: str) -> Any:
    """Parse a JSON file; a missing file or malformed JSON raise ``DatasetError``."""
    require_file(path, what)
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise DatasetError(path, f"malformed JSON in {what}: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except (UnicodeDecodeError, OSError) as exc:
        raise DatasetError(path, f"cannot read {what}: {exc}") from None


def read_lines(path: Path, what: str) -> list[str]:
    """Lines of a text file with surrounding whitespace stripped (blank lines kept, so numbers match the file)."""
    require_file(path, what)
    try:
        return [line.strip() for line in Path(path).read_text(encoding="utf-8").splitlines()]
    except (UnicodeDecodeError, OSError) as exc:
        raise DatasetError(path, f"cannot read {what}: {exc}") from None


def read_image_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB image read with OpenCV (which reads BGR)."""
    require_file(path, "image")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DatasetError(path, "image cannot be decoded by OpenCV")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def get_key(mapping: Any, key: str, path: Path, where: str) -> Any:
    """``mapping[key]`` or ``DatasetError`` ("<where>: missing key '<key>'") if absent or not a JSON object."""
    if not isinstance(mapping, Mapping):
        raise DatasetError(path, f"{where}: expected a JSON object, got {type(mapping).__name__}")
    if key not in mapping:
        raise DatasetError(path, f"{where}: missing key '{key}'")
    return mapping[key]


def as_array(value: Any, shape: Sequence[int], path: Path, field: str) -> np.ndarray:
    """``value`` (numbers or numeric strings, nested lists allowed) as a finite float64 array of ``shape``.

    Singleton axes are dropped and a flat sequence with the right number of elements is reshaped
    (``[[x], [y], [z]]`` -> (3,), 9 numbers -> (3, 3)); anything else
    that does not match ``shape``, is not numeric or is not finite raises ``DatasetError``.
    """
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(path, f"{field} is not a numeric array: {str(value)[:80]!r}") from None
    shape = tuple(shape)
    if array.shape != shape:
        squeezed = array.reshape([n for n in array.shape if n != 1])  # (3, 1) -> (3,), (1, 9) -> (9,)
        if squeezed.shape == shape:
            array = squeezed
        elif squeezed.ndim == 1 and squeezed.size == int(np.prod(shape)):
            array = squeezed.reshape(shape)
        else:
            count = f"{int(np.prod(shape))} numbers"
            want = count if len(shape) == 1 else "shape " + "x".join(map(str, shape)) + f" ({count})"
            raise DatasetError(path, f"{field} must have {want}, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise DatasetError(path, f"{field} has non-finite values")
    return array

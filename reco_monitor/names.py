"""Names that come from logs (camera frame ids, topics, log file names) made safe to use as file names and
Rerun entity-path parts.

A log is written by a stranger: a frame id can be ``../../x``, ``/etc/x``, hold NUL bytes, be 4,000 characters
long or be a Windows device name (``CON``). Every output the tool names after such a string goes through
:func:`safe_file_name`: ordinary names (``cam0``, ``north-pole.1``) are kept as they are; any other name becomes a
readable slug plus a short hash of the original, so two different names never share a file. The original name
is kept in the outputs that list the files (``summary.json``).
"""

from __future__ import annotations

import functools
import hashlib
import re
from collections.abc import Iterable

__all__ = ["safe_file_name", "safe_file_names", "unique_file_name", "entity_path_part", "MAX_NAME_CHARS"]

#: Longest slug kept from a name (file systems allow 255 bytes; room is left for a hash and an extension).
MAX_NAME_CHARS = 64
_HASH_CHARS = 8
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
# Device names Windows reserves in every folder, with or without an extension.
_WINDOWS_RESERVED = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)), *(f"lpt{i}" for i in range(10))}


def _digest(name: str) -> str:
    return hashlib.sha256(name.encode("utf-8", "surrogatepass")).hexdigest()[:_HASH_CHARS]


@functools.lru_cache(maxsize=4096)  # pure; called for every entity path of every logged frame
def safe_file_name(name: str) -> str:
    """``name`` as one path component that stays inside its folder on every common file system.

    Kept unchanged when it is already made of ``[A-Za-z0-9._-]``, neither starts nor ends with ``.``, ``_`` or
    ``-``, is at most :data:`MAX_NAME_CHARS` long and is not a Windows reserved name; otherwise
    ``<slug>-<8 hex of sha256(name)>`` (a reserved name's slug gets a leading ``_``).
    Never empty, never ``.`` or ``..``, never contains a separator.
    """
    name = str(name)
    slug = _UNSAFE.sub("_", name).strip("._-")[:MAX_NAME_CHARS].rstrip("._-")
    reserved = slug.split(".")[0].lower() in _WINDOWS_RESERVED
    if slug and slug == name and not reserved:
        return name
    if reserved:
        slug = f"_{slug}"  # "CON.txt-<hash>" would still be the device on Windows
    return f"{slug or 'unnamed'}-{_digest(name)}"


def unique_file_name(name: str, taken: set[str]) -> str:
    """:func:`safe_file_name` of ``name``, with ``-2``, ``-3``, ... when already in ``taken`` (compared without
    case, for case-insensitive file systems); the result is added to ``taken``."""
    candidate = base = safe_file_name(name)
    n = 1
    while candidate.lower() in taken:
        n += 1
        candidate = f"{base}-{n}"
    taken.add(candidate.lower())
    return candidate


def safe_file_names(names: Iterable[str]) -> dict[str, str]:
    """Original name -> safe file name for a set of names, unique even on case-insensitive file systems."""
    out: dict[str, str] = {}
    taken: set[str] = set()
    for name in names:
        if name not in out:
            out[name] = unique_file_name(name, taken)
    return out


def entity_path_part(name: str) -> str:
    """``name`` as ONE Rerun entity-path part: a ``/`` in a frame id must not create nested entities.

    The same slug-and-hash rule as file names, so a camera's Rerun entities and its files carry the same name.
    """
    return safe_file_name(name)

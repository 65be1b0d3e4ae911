"""Counts read from file headers before a file is loaded, so an over-long or lying file is refused cheaply.

Each function reads a few bytes (or streams the file once without building objects) and raises
:class:`~lidia_core.errors.InvalidInput` for a header that cannot be true, or
:class:`~lidia_core.errors.TooLarge` for a count over its limit.
"""

from __future__ import annotations

import re
import struct
import threading
from pathlib import Path

import numpy as np

from lidia_core.errors import InvalidInput, TooLarge

_PLY_HEADER_MAX = 1 << 16


def check_count(count: int, limit: int | None, what: str, source: str) -> None:
    """TooLarge when ``count`` is over ``limit`` (None: no limit)."""
    if limit is not None and count > limit:
        raise TooLarge(f"{source}: {count} {what}, over the limit of {limit}")


#: NumPy parses a .npy header with ``ast.literal_eval``; CPython 3.11 may raise ``SystemError: AST constructor
#: recursion depth mismatch`` when several threads parse at once (seen with concurrent map loads). Every .npy
#: header this package reads, and every ``np.load`` of the store, holds this lock.
NPY_LOCK = threading.Lock()


def npy_header(path: Path) -> tuple[tuple[int, ...], np.dtype]:
    """Shape and dtype of a ``.npy`` file from its header, checked against the file's size.

    Refuses a header whose shape needs more bytes than the file holds (a 176-byte file claiming (10¹², 3)),
    object arrays, and dtypes other than real numbers (complex, strings, records).
    """
    size = path.stat().st_size
    with open(path, "rb") as fh, NPY_LOCK:
        try:
            version = np.lib.format.read_magic(fh)
            if version == (1, 0):
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(fh)
            elif version in ((2, 0), (3, 0)):
                shape, fortran, dtype = np.lib.format.read_array_header_2_0(fh)
            else:  # pragma: no cover - numpy itself refuses other versions
                raise ValueError(f"unsupported .npy version {version}")
        except (ValueError, OSError, EOFError, SyntaxError) as exc:
            raise InvalidInput(str(path), f"not a readable .npy array ({exc})") from None
        offset = fh.tell()
    if dtype.hasobject or not (np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating)):
        raise InvalidInput(str(path), f"expected real numbers, got dtype {dtype}")
    n_bytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
    if n_bytes > size - offset:
        raise InvalidInput(str(path), f"the header claims shape {shape} ({n_bytes} bytes) but the file holds "
                           f"{size - offset} bytes of data")  # fmt: skip
    return tuple(int(s) for s in shape), dtype


def ply_counts(path: Path) -> dict[str, int]:
    """The element counts of a PLY header, e.g. ``{"vertex": 1000, "face": 1996}``."""
    with open(path, "rb") as fh:
        head = fh.read(_PLY_HEADER_MAX)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InvalidInput(str(path), "not a PLY file (no 'ply' magic or 'end_header' in its first 64 KiB)")
    counts = {}
    for name, count in re.findall(rb"^element\s+(\S+)\s+(\d+)", head[:end], flags=re.M):
        counts[name.decode("ascii", "replace")] = int(count)
    return counts


def count_lines(path: Path) -> int:
    """Lines of a text file (an upper bound of its one-per-line records), streaming."""
    n = 1
    with open(path, "rb") as fh:
        while block := fh.read(1 << 22):
            n += block.count(b"\n")
    return n


def count_occurrences(path: Path, token: bytes, at_line_start: bool = False) -> int:
    """How often ``token`` occurs in a file (at the start of a line only, if asked), streaming in blocks."""
    needle = b"\n" + token if at_line_start else token
    n = 0
    carry = b"\n" if at_line_start else b""
    with open(path, "rb") as fh:
        while block := fh.read(1 << 22):
            joined = carry + block
            n += joined.count(needle)
            carry = joined[-(len(needle) - 1) :] if len(needle) > 1 else b""
    return n


def stl_faces(path: Path) -> int | None:
    """The triangle count of a binary STL (None for an ASCII one)."""
    size = path.stat().st_size
    with open(path, "rb") as fh:
        head = fh.read(84)
    if len(head) == 84:
        (n,) = struct.unpack("<I", head[80:84])
        if 84 + 50 * n == size:
            return n
    return None


def mesh_face_bound(path: Path) -> int | None:
    """A mesh file's faces from its header, or from its face records where it has none (OBJ ``f`` lines, ASCII
    STL facets), before trimesh loads it; None where the format gives nothing cheaply (GLB/glTF). Ingest counts
    the loaded triangles again."""
    suffix = path.suffix.lower()
    if suffix == ".ply":
        return ply_counts(path).get("face", 0)
    if suffix == ".stl":
        faces = stl_faces(path)
        return faces if faces is not None else count_occurrences(path, b"facet")
    if suffix == ".off":
        with open(path, "rb") as fh:
            head = fh.read(4096).split()
        numbers = [t for t in head[1:4] if t.isdigit()] if head and head[0].endswith(b"OFF") else []
        return int(numbers[1]) if len(numbers) >= 2 else count_lines(path)
    if suffix == ".obj":  # a polygon line is one face here; trimesh's triangles are counted again after loading
        return count_occurrences(path, b"f ", at_line_start=True)
    return None

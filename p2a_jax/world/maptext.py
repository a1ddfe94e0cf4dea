"""The course's map text format, parsed into numpy arrays (MapError naming file:line and what to
change): pure, no files and no JAX, so the command line can check maps before the numeric code
loads (and list them, `map_extent`, before numpy loads). `mapfile` reads map files and makes
Worlds of the arrays.

    # comment lines and blank lines are ignored; numbers are whitespace separated, metres, z up
    boundary xmin ymin zmin xmax ymax zmax            (exactly one, anywhere in the file)
    block    xmin ymin zmin xmax ymax zmax [r g b]    (any number, may overlap; colour 0-255)
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from p2a_jax.errors import MapError
from p2a_jax.world.constants import DEFAULT_COLOR, MAX_COORDINATE

if TYPE_CHECKING:
    import numpy as np


class MapData(NamedTuple):
    """A parsed map, float64.

    Attributes:
      boundary: (6,) m, [xmin, ymin, zmin, xmax, ymax, zmax].
      blocks: (B, 6) m, one row per block.
      colors: (B, 3) 0-255.
    """

    boundary: np.ndarray
    blocks: np.ndarray
    colors: np.ndarray


def _numbers(fields: list[str], source: str, lineno: int, keyword: str) -> list[float]:
    values = []
    for field in fields:
        try:
            value = float(field)
        except ValueError:
            raise MapError(
                source, lineno, f"'{field}' in '{keyword}' is not a number; write plain decimals"
            ) from None
        if not math.isfinite(value):
            raise MapError(
                source, lineno, f"'{field}' in '{keyword}' is not finite; use a finite number"
            )
        if abs(value) > MAX_COORDINATE:
            raise MapError(
                source,
                lineno,
                f"'{field}' in '{keyword}' is out of range; keep every number "
                f"within +-{MAX_COORDINATE:g} (m, or 0-255 for colours)",
            )
        values.append(value)
    return values


def _check_box(box: list[float], source: str, lineno: int, keyword: str) -> None:
    for axis, name in enumerate("xyz"):
        lo, hi = box[axis], box[axis + 3]
        if not lo < hi:
            raise MapError(
                source,
                lineno,
                f"{keyword} has {name}min {lo:g} >= {name}max {hi:g}; the minimum must be smaller",
            )


def parse_map_data(text: str, name: str = "<string>") -> MapData:
    """Parse the course's map text into its arrays.

    Args:
      text: the file's contents.
      name: what to call the source in error messages (usually the file path).

    Raises:
      MapError: naming `name:line` and what to change, for a missing or duplicate boundary,
        a wrong count of numbers, a non-numeric, NaN or infinite value, min >= max on an axis,
        a colour outside 0-255, an unknown keyword or a file with no map in it.
    """
    text = text.removeprefix("\ufeff")  # a byte-order mark some editors write
    data = _parse_clean(text)
    if data is not None:
        return data
    return _parse_checked(text, name)


#: The tokens of DEFAULT_COLOR, for `_parse_clean`.
_DEFAULT_COLOR_TOKENS = tuple(repr(c) for c in DEFAULT_COLOR)


def _parse_clean(text: str) -> MapData | None:
    """The fast path of `parse_map_data`: the same arrays for a map without any error, or None for
    anything `_parse_checked` might refuse (it then finds the first error and its line). Floats
    are read by Python's float (as there) in one pass and checked with numpy: a 100 000-block
    map parses in well under a second instead of seconds."""
    import numpy as np  # here, not at the top: `map_extent` lists maps without it

    if "\x00" in text:
        return None
    boundary, tokens, rows = None, [], 0
    has_comments = "#" in text
    for raw in text.splitlines():
        fields = (raw.split("#", 1)[0] if has_comments else raw).split()
        if not fields:
            continue
        keyword = fields[0]
        if keyword == "block" and len(fields) == 10:
            tokens += fields[1:]
        elif keyword == "block" and len(fields) == 7:
            tokens += fields[1:]
            tokens += _DEFAULT_COLOR_TOKENS
        elif keyword == "boundary" and len(fields) == 7 and boundary is None:
            boundary = fields[1:]
            continue
        else:
            return None
        rows += 1
    if boundary is None:
        return None
    try:
        values = np.array([float(t) for t in boundary + tokens], np.float64)
    except ValueError:
        return None
    if not (np.all(np.isfinite(values)) and np.all(np.abs(values) <= MAX_COORDINATE)):
        return None
    box, table = values[:6], values[6:].reshape(rows, 9)
    blocks, colors = table[:, :6], table[:, 6:]
    if not (np.all(box[:3] < box[3:]) and np.all(blocks[:, :3] < blocks[:, 3:])):
        return None
    if not np.all((colors >= 0.0) & (colors <= 255.0)):
        return None
    return MapData(box, blocks, colors)


def _parse_checked(text: str, name: str) -> MapData:
    """`parse_map_data` line by line, raising the first error (see there)."""
    import numpy as np

    boundary, blocks, colors = _parse_lines(text, name)
    return MapData(
        np.asarray(boundary, np.float64),
        np.asarray(blocks, np.float64).reshape(-1, 6),
        np.asarray(colors, np.float64).reshape(-1, 3),
    )


class MapExtent(NamedTuple):
    """A map's boundary ([xmin, ymin, zmin, xmax, ymax, zmax], m) and its number of blocks."""

    boundary: tuple[float, ...]
    blocks: int


def map_extent(text: str, name: str = "<string>") -> MapExtent:
    """The boundary and block count of the course's map text, every line checked as
    `parse_map_data` checks it (the same MapError), in plain Python: `p2a maps` lists the
    built-in maps without importing numpy."""
    boundary, blocks, _ = _parse_lines(text.removeprefix("\ufeff"), name)
    return MapExtent(tuple(boundary), len(blocks))


def _parse_lines(text: str, name: str) -> tuple[list[float], list[list[float]], list[list[float]]]:
    """The boundary (6 floats), blocks (6 each) and colours (3 each) of the map text, line by
    line, raising the first error (see `parse_map_data`)."""
    boundary: list[float] | None = None
    boundary_line = 0
    blocks: list[list[float]] = []
    colors: list[list[float]] = []
    saw_content = False
    for lineno, raw in enumerate(text.splitlines(), start=1):
        if "\x00" in raw:
            raise MapError(name, lineno, "contains NUL bytes; a map is a plain text file")
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        saw_content = True
        keyword, *fields = line.split()
        if keyword == "boundary":
            if boundary is not None:
                raise MapError(
                    name, lineno, f"second 'boundary' (first on line {boundary_line}); keep one"
                )
            if len(fields) != 6:
                raise MapError(
                    name,
                    lineno,
                    "'boundary' needs 6 numbers (xmin ymin zmin xmax ymax zmax), "
                    f"got {len(fields)}",
                )
            boundary = _numbers(fields, name, lineno, keyword)
            _check_box(boundary, name, lineno, keyword)
            boundary_line = lineno
        elif keyword == "block":
            if len(fields) not in (6, 9):
                raise MapError(
                    name,
                    lineno,
                    "'block' needs 6 numbers (xmin ymin zmin xmax ymax zmax) or 9 (with r g b), "
                    f"got {len(fields)}",
                )
            values = _numbers(fields, name, lineno, keyword)
            _check_box(values[:6], name, lineno, keyword)
            color = values[6:] or list(DEFAULT_COLOR)
            if any(not 0.0 <= c <= 255.0 for c in color):
                raise MapError(
                    name, lineno, f"block colour {color} outside 0-255; give r g b in 0-255"
                )
            blocks.append(values[:6])
            colors.append(color)
        else:
            raise MapError(
                name, lineno, f"unknown keyword '{keyword}'; expected 'boundary' or 'block'"
            )
    if not saw_content:
        raise MapError(
            name, None, "empty map; it needs a 'boundary' line and optional 'block' lines"
        )
    if boundary is None:
        raise MapError(
            name, None, "no 'boundary' line; add 'boundary xmin ymin zmin xmax ymax zmax'"
        )
    return boundary, blocks, colors


def read_map_text(path) -> str:
    """A map file's text.

    Raises:
      MapError: if the file cannot be read or is not UTF-8 text.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MapError(str(path), None, "no such file; check the path") from None
    except IsADirectoryError:
        raise MapError(str(path), None, "is a directory; give a map file") from None
    except OSError as e:
        raise MapError(str(path), None, f"cannot read ({e.strerror})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[: e.start].count(b"\n") + 1
        raise MapError(
            str(path), line, "bytes that are not UTF-8 text; a map is a text file"
        ) from None
    return text

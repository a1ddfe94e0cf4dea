"""The course's map text format as Worlds: parse it (maptext.parse_map_data: MapError naming
file:line and what to change), read a map file (the only file this layer reads), and write a
World back as map text.

    # comment lines and blank lines are ignored; numbers are whitespace separated, metres, z up
    boundary xmin ymin zmin xmax ymax zmax            (exactly one, anywhere in the file)
    block    xmin ymin zmin xmax ymax zmax [r g b]    (any number, may overlap; colour 0-255)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from p2a_jax.world.maptext import MapData, parse_map_data, read_map_text
from p2a_jax.world.model import World, make_world


def _world(data: MapData) -> World:
    return make_world(data.boundary, data.blocks, data.colors if len(data.blocks) else None)


def parse_map(text: str, name: str = "<string>") -> World:
    """Parse the course's map text into a World: maptext.parse_map_data (its arguments, and the
    MapError it raises naming `name:line` and what to change), float32 arrays."""
    return _world(parse_map_data(text, name))


def load_map(path: str | Path) -> World:
    """Read and parse a map file.

    Raises:
      MapError: if the file cannot be read, is not UTF-8 text, or does not parse.
    """
    text = read_map_text(path)
    return parse_map(text, str(path))


def _fmt(value) -> str:
    return np.format_float_positional(np.float32(value), unique=True, trim="-")


def dump_map(world: World, comment: str | None = None) -> str:
    """Write a World as map text; `parse_map(dump_map(w))` gives back `w` exactly (float32)."""
    lines = [f"# {line}" for line in (comment or "").splitlines()]
    lines.append("boundary " + " ".join(_fmt(v) for v in np.asarray(world.boundary)))
    for box, color in zip(np.asarray(world.blocks), np.asarray(world.colors), strict=True):
        lines.append(
            "block " + " ".join(_fmt(v) for v in box) + " " + " ".join(_fmt(c) for c in color)
        )
    return "\n".join(lines) + "\n"

"""The map: a boundary box and axis-aligned block obstacles, and its configuration space.

Map text format (the course's):

    # comment lines and blank lines are ignored; numbers are whitespace separated, metres, z up
    boundary xmin ymin zmin xmax ymax zmax            (exactly one, anywhere in the file)
    block    xmin ymin zmin xmax ymax zmax [r g b]    (any number, may overlap; colour 0-255)

Free space is an open set: a point on a face, edge or corner of a block, or on the boundary,
is in collision. `inflate` turns the robot cuboid into a point (the configuration space), so
every planner and checker downstream works with points and segments only.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import MapError

if TYPE_CHECKING:
    from p2a_jax.broadphase import Grid

#: Half extents of the course robot, an axis-aligned 0.3 x 0.3 x 0.5 m cuboid: (3,) m.
ROBOT_HALF_EXTENTS = (0.15, 0.15, 0.25)
#: Colour of a block written without one: (3,) 0-255.
DEFAULT_COLOR = (128.0, 128.0, 128.0)
#: m, the largest coordinate a map may hold: float32 still resolves 1 cm out there.
MAX_COORDINATE = 1e5


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class World:
    """A box world. All arrays float32, metres, world frame (z up).

    Attributes:
      boundary: (6,) [xmin, ymin, zmin, xmax, ymax, zmax] of the flyable region.
      blocks: (B, 6) one row [xmin, ymin, zmin, xmax, ymax, zmax] per obstacle; B may be 0.
      colors: (B, 3) RGB of each block, 0-255.
      grid: the broad phase the geometry kernels use for these blocks (broadphase.with_grid), or
        None: every query tests every block. It changes no answer, only the cost; it belongs to
        these blocks, so `inflate` drops it (broadphase.inflate keeps or rebuilds it).
    """

    boundary: jax.Array
    blocks: jax.Array
    colors: jax.Array
    grid: Grid | None = None

    @property
    def num_blocks(self) -> int:
        return self.blocks.shape[0]

    @property
    def lower(self) -> jax.Array:
        """(3,) m, the boundary's minimum corner."""
        return self.boundary[:3]

    @property
    def upper(self) -> jax.Array:
        """(3,) m, the boundary's maximum corner."""
        return self.boundary[3:]


def make_world(boundary, blocks=(), colors=None) -> World:
    """Build a World from array-likes, filling missing colours with DEFAULT_COLOR.

    Args:
      boundary: (6,) m.
      blocks: (B, 6) m, or empty.
      colors: (B, 3) 0-255, or None.
    """
    blocks = np.asarray(blocks, np.float32).reshape(-1, 6)
    if colors is None:
        colors = np.tile(np.asarray(DEFAULT_COLOR, np.float32), (blocks.shape[0], 1))
    return World(
        boundary=jnp.asarray(np.asarray(boundary, np.float32).reshape(6)),
        blocks=jnp.asarray(blocks),
        colors=jnp.asarray(np.asarray(colors, np.float32).reshape(-1, 3)),
    )


# ----------------------------------------------------------------------------- parsing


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
                source, lineno, f"'{field}' in '{keyword}' is out of range; keep every number "
                f"within +-{MAX_COORDINATE:g} (m, or 0-255 for colours)",
            )  # fmt: skip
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


def parse_map(text: str, name: str = "<string>") -> World:
    """Parse the course's map text into a World.

    Args:
      text: the file's contents.
      name: what to call the source in error messages (usually the file path).

    Raises:
      MapError: naming `name:line` and what to change, for a missing or duplicate boundary,
        a wrong count of numbers, a non-numeric, NaN or infinite value, min >= max on an axis,
        a colour outside 0-255, an unknown keyword or a file with no map in it.
    """
    text = text.removeprefix("\ufeff")  # a byte-order mark some editors write
    world = _parse_clean(text)
    if world is not None:
        return world
    return _parse_checked(text, name)


#: The tokens of DEFAULT_COLOR, for `_parse_clean`.
_DEFAULT_COLOR_TOKENS = tuple(repr(c) for c in DEFAULT_COLOR)


def _parse_clean(text: str) -> World | None:
    """The fast path of `parse_map`: the same World for a map without any error, or None for
    anything `_parse_checked` might refuse (it then finds the first error and its line). Floats
    are read by Python's float (as there) in one pass and checked with numpy: a 100 000-block
    map parses in well under a second instead of seconds."""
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
    return make_world(box, blocks, colors if rows else None)


def _parse_checked(text: str, name: str) -> World:
    """`parse_map` line by line, raising the first error (see there)."""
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
    return make_world(boundary, blocks, colors if colors else None)


def load_map(path: str | Path) -> World:
    """Read and parse a map file.

    Raises:
      MapError: if the file cannot be read, is not UTF-8 text, or does not parse.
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


# ----------------------------------------------------------------------------- configuration space


@jax.jit
def inflate(world: World, half_extents=ROBOT_HALF_EXTENTS, margin: float = 0.0) -> World:
    """The configuration space of an axis-aligned cuboid robot: a point there is free iff the robot
    centred on it is free in `world`.

    Every block is grown by the robot's half extents plus `margin` on each side (the Minkowski sum),
    and the boundary is shrunk by the same. Colours are kept. Works under jit and vmap.

    Args:
      world: the obstacle world.
      half_extents: (3,) m, half the robot's size per axis.
      margin: m, extra clearance added on every side.
    """
    grow = jnp.asarray(half_extents, jnp.float32) + jnp.float32(margin)
    grow6 = jnp.concatenate([-grow, grow])
    return World(
        boundary=world.boundary - grow6,
        blocks=world.blocks + grow6[None, :],
        colors=world.colors,
    )


@jax.jit
def inflate_fraction(world: World, fraction: float = 0.1) -> World:
    """The report's configuration space: every block grown by `fraction` of its own length on each
    axis at each side, clamped to the boundary; the boundary is unchanged. Works under jit and vmap.
    """
    lo, hi = world.blocks[:, :3], world.blocks[:, 3:]
    grow = fraction * (hi - lo)
    lo = jnp.maximum(lo - grow, world.boundary[None, :3])
    hi = jnp.minimum(hi + grow, world.boundary[None, 3:])
    return World(
        boundary=world.boundary,
        blocks=jnp.concatenate([lo, hi], axis=1),
        colors=world.colors,
    )


def pow2_bucket(n: int, least: int = 1) -> int:
    """Next power of two >= max(n, least): padded sizes, so callers compile few shapes."""
    return max(least, 1 << max(0, (n - 1).bit_length()))


@functools.partial(jax.jit, static_argnames="num")
def pad_blocks(world: World, num: int) -> World:
    """The same world with its block list padded to `num` blocks by unit boxes 1 km beyond the
    boundary, which no check inside the boundary ever touches: worlds of different block counts
    then share one compiled shape (and stack for vmap). Works under jit (num is static). A grid
    is kept: it lists the original blocks by index, and the far boxes meet no query whose answer
    counts (a point or segment end outside the boundary is never free).

    Raises:
      ValueError: if the world already has more than `num` blocks.
    """
    extra = num - world.num_blocks
    if extra < 0:
        raise ValueError(f"cannot pad {world.num_blocks} blocks down to {num}")
    far = world.boundary[3:] + 1e3
    box = jnp.broadcast_to(jnp.concatenate([far, far + 1.0]), (extra, 6))
    return World(
        boundary=world.boundary,
        blocks=jnp.concatenate([world.blocks, box.astype(world.blocks.dtype)]),
        colors=jnp.concatenate([world.colors, jnp.zeros((extra, 3), world.colors.dtype)]),
        grid=world.grid,
    )

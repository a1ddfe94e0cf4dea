"""The map: a boundary box and axis-aligned block obstacles, and its configuration space.

The map text format (the course's; parsed by `maptext`, made a World by `mapfile`):

    # comment lines and blank lines are ignored; numbers are whitespace separated, metres, z up
    boundary xmin ymin zmin xmax ymax zmax            (exactly one, anywhere in the file)
    block    xmin ymin zmin xmax ymax zmax [r g b]    (any number, may overlap; colour 0-255)

Free space is an open set: a point on a face, edge or corner of a block, or on the boundary,
is in collision. `inflate` turns the robot cuboid into a point (the configuration space), so
every planner and checker downstream works with points and segments only.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.runtime import host, trace_cache

# Re-exported: the map format's fixed numbers live where the command line can read them cheaply.
from p2a_jax.world.constants import DEFAULT_COLOR as DEFAULT_COLOR
from p2a_jax.world.constants import MAX_COORDINATE as MAX_COORDINATE
from p2a_jax.world.constants import ROBOT_HALF_EXTENTS as ROBOT_HALF_EXTENTS


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Grid:
    """The broad phase of one map's blocks.

    Attributes:
      origin: (3,) m, world frame: the lower corner of cell (0, 0, 0) (the boundary's).
      cell: () m, the edge of a cubic cell.
      inv_cell: () 1/m, float32 1 / cell: the one scale both the host and the queries use.
      dims: (3,) int32, cells per axis inside the boundary box.
      reach: (3,) m, how far each block of the world the grid is attached to may still be grown
        (world.inflate) with the grid staying exact.
      cells: (G, C) int32, block indices per window row, ascending, padded with -1;
        row (i * dims[1] + j) * dims[2] + k is window (i, j, k); rows past prod(dims) are padding.
    """

    origin: jax.Array
    cell: jax.Array
    inv_cell: jax.Array
    dims: jax.Array
    reach: jax.Array
    cells: jax.Array

    @property
    def width(self) -> int:
        """C, the candidates one row holds."""
        return self.cells.shape[1]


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
    return World(  # host.device_array, not jnp.asarray: that compiles a program per shape
        boundary=host.device_array(np.reshape(boundary, 6)),
        blocks=host.device_array(blocks),
        colors=host.device_array(np.reshape(colors, (-1, 3))),
    )


# ----------------------------------------------------------------------------- configuration space


@trace_cache.kept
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


def pad_blocks(world: World, num: int) -> World:
    """The same world with its block list padded to `num` blocks by unit boxes 1 km beyond the
    boundary, which no check inside the boundary ever touches: worlds of different block counts
    then share one compiled shape (and stack for vmap). Works under jit (num is static); called
    from host code it pads in numpy (runtime/host.py: no compiled program). A grid is kept: it
    lists the original blocks by index, and the far boxes meet no query whose answer counts (a
    point or segment end outside the boundary is never free).

    Raises:
      ValueError: if the world already has more than `num` blocks.
    """
    extra = num - world.num_blocks
    if extra < 0:
        raise ValueError(f"cannot pad {world.num_blocks} blocks down to {num}")
    xp = host.xp(world.boundary, world.blocks, world.colors)
    far = xp.asarray(world.boundary)[3:] + xp.float32(1e3)
    box = xp.broadcast_to(xp.concatenate([far, far + xp.float32(1.0)]), (extra, 6))
    blocks = xp.concatenate([xp.asarray(world.blocks), box.astype(world.blocks.dtype)])
    colors = xp.concatenate([xp.asarray(world.colors), xp.zeros((extra, 3), world.colors.dtype)])
    blocks, colors = host.to_device((blocks, colors))  # numpy results onto the device
    return World(boundary=world.boundary, blocks=blocks, colors=colors, grid=world.grid)


#: The least block count a neighbourhood (`near_blocks`) is padded to before it is flown: the
#: neighbourhoods of the course's maps and of a forest (up to 32 blocks) then share compiled
#: programs, and the far padding boxes change no clearance, test or gradient.
NEAR_LEAST = 32


def near_blocks(world: World, points, reach: float) -> World:
    """`world` with only the blocks within `reach` m of some point of `points` ((N, 3) m; host
    side, no broad phase, the blocks in their order): what a flight that keeps within `reach` of
    those points can meet. The closed-loop refinement and the per-flight tuning measure their
    penalties against it (a map of any size then costs what the neighbourhood of one reference
    costs); what they offer is checked against every block afterwards."""
    blocks = np.asarray(world.blocks, np.float32)
    pts = np.asarray(points, np.float32)
    near = np.zeros(len(blocks), bool)
    for i in range(0, len(blocks), 256):  # (256, N, 3) at a time
        lo, hi = blocks[i : i + 256, None, :3], blocks[i : i + 256, None, 3:]
        gap = np.maximum(np.maximum(lo - pts[None], pts[None] - hi), 0.0)
        near[i : i + 256] = np.min(np.sum(gap * gap, axis=-1), axis=1) <= reach * reach
    keep = np.flatnonzero(near)
    return World(
        boundary=world.boundary,
        blocks=host.device_array(blocks[keep]),
        colors=host.device_array(np.asarray(world.colors)[keep]),
    )

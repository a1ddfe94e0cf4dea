"""Is the goal reachable at all? A conservative connectivity test of free space, run before any
sampling, so that a hopeless problem ends in well under a second instead of a time budget.

The robot's configuration space at the margin is covered by a grid of cells (about 0.15 x 0.15 x
0.25 m, coarser on large maps). A cell is *blocked* only when one inflated block contains it
entirely; every other cell may hold free points. A path of the robot's centre from the start to
the goal passes through a chain of cells, each sharing a face, an edge or a corner with the
next, none of them blocked. So when the cells reachable from the start's cell through unblocked
cells (26-neighbours, a flood fill by repeated dilation in one compiled `lax.while_loop`, 32 cells
of a column packed in a word) do not
include the goal's cell, no path exists at this margin: the verdict is a proof, never a guess.
When they do, the test cannot tell (a chain of unblocked cells may still be closed off by blocks
that cover its cells only together), and the planner runs. Walls thinner than about two cells
once inflated never block a cell, so on coarse grids the test may not decide; it is never wrong.

    enclosure(world, start, goal, margin) -> Enclosure | None
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.runtime import trace_cache
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, World, inflate

#: m, the finest cell per axis (x, y, z): half the inflated robot's smallest wall in each axis at
#: margin 0 (a zero-thickness wall grows to 0.3 m in x and y, 0.5 m in z), so any wall blocks a
#: layer of cells.
FINEST_CELL = (0.15, 0.15, 0.25)
#: The most cells a grid may have (coarser cells beyond): a flood fill stays well under a second.
MAX_CELLS = 1 << 19


@dataclasses.dataclass(frozen=True)
class Enclosure:
    """A proof that no path exists: the end point closed off and the region it is closed in.

    Attributes:
      which: "start" or "goal", the end point in the smaller of the two closed regions.
      point: (3,) m, that end point.
      region: (6,) m, [xmin, ymin, zmin, xmax, ymax, zmax] of the cells reachable from it (an
        outer bound of the free space it can reach).
      margin: m, the margin the configuration space was taken at.
      cells: (3,) the grid's shape.
    """

    which: str
    point: np.ndarray
    region: np.ndarray
    margin: float
    cells: tuple[int, int, int]

    def message(self) -> str:
        """One line for the user: what is enclosed, where, and what to change."""
        lo, hi = self.region[:3], self.region[3:]
        box = ", ".join(f"{a} {lo[k]:.1f}-{hi[k]:.1f}" for k, a in enumerate("xyz"))
        at = "" if self.margin == 0 else f" at margin {self.margin:g} m"
        other = "goal" if self.which == "start" else "start"
        return (
            f"the {self.which} ({', '.join(f'{v:g}' for v in self.point)}) is enclosed{at}: the "
            f"free space it can reach lies within {box} m and does not reach the {other}; "
            f"open a way through the blocks around it or move the {self.which}"
        )


def grid_shape(world: World, cell=FINEST_CELL, max_cells: int = MAX_CELLS):
    """(origin (3,) m, cell size (3,) m, shape (3,)) of the grid over `world`'s boundary: cells
    of `cell` size, scaled up evenly until there are at most `max_cells`."""
    bounds = np.asarray(world.boundary, np.float64)  # sliced in numpy: no slicing programs
    lo = bounds[:3]
    size = np.maximum(bounds[3:] - lo, 1e-9)
    h = np.asarray(cell, np.float64)
    count = float(np.prod(np.ceil(size / h)))
    if count > max_cells:
        h = h * (count / max_cells) ** (1 / 3)
    shape = tuple(int(n) for n in np.maximum(np.ceil(size / h - 1e-9), 1))
    return lo, h, shape


def blocked_cells(cspace: World, origin, h, shape) -> np.ndarray:
    """(shape) bool: the cells one inflated block of `cspace` contains entirely (closed boxes, so
    no point of such a cell is free), and the cells wholly outside its boundary."""
    blocked = np.zeros(shape, bool)
    n = np.asarray(shape)
    boxes = np.asarray(cspace.blocks, np.float64).reshape(-1, 6)
    bound = np.asarray(cspace.boundary, np.float64)
    # Cell i spans [origin + i h, origin + (i + 1) h]: inside [lo, hi] when i >= (lo - origin) / h
    # and i + 1 <= (hi - origin) / h (a hair inward, so rounding never blocks a free cell).
    first = np.ceil((boxes[:, :3] - origin) / h + 1e-6).astype(int)
    last = np.floor((boxes[:, 3:] - origin) / h - 1e-6).astype(int)
    first, last = np.clip(first, 0, n), np.clip(last, 0, n)
    for (i0, j0, k0), (i1, j1, k1) in zip(first, last, strict=True):
        if i0 < i1 and j0 < j1 and k0 < k1:
            blocked[i0:i1, j0:j1, k0:k1] = True
    # Cells entirely outside the shrunk boundary hold no free point either.
    for axis in range(3):
        below = int(np.floor((bound[axis] - origin[axis]) / h[axis] - 1e-6))
        above = int(np.ceil((bound[axis + 3] - origin[axis]) / h[axis] + 1e-6))
        index = [slice(None)] * 3
        if below > 0:
            index[axis] = slice(0, min(below, n[axis]))
            blocked[tuple(index)] = True
        if above < n[axis]:
            index[axis] = slice(max(above, 0), n[axis])
            blocked[tuple(index)] = True
    return blocked


#: Cells per packed word along z.
BITS = 32


def pack(cells: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool -> (X, Y, W) uint32, cell z in bit z % 32 of word z // 32 (the flood works
    on 32 cells of a column at once)."""
    x, y, z = cells.shape
    words = -(-z // BITS)
    bits = np.zeros((x, y, words * BITS), np.uint32)
    bits[..., :z] = cells
    weights = np.left_shift(np.uint32(1), np.arange(BITS, dtype=np.uint32))
    return (bits.reshape(x, y, words, BITS) * weights).sum(axis=-1, dtype=np.uint32)


def unpack(words: np.ndarray, z: int) -> np.ndarray:
    """The inverse of `pack`: (X, Y, W) uint32 -> (X, Y, z) bool."""
    shifts = np.arange(BITS, dtype=np.uint32)
    bits = (np.asarray(words, np.uint32)[..., None] >> shifts) & np.uint32(1)
    return bits.reshape(words.shape[0], words.shape[1], -1)[..., :z].astype(bool)


def _dilate(v: jax.Array) -> jax.Array:
    """Packed cells (X, Y, W) uint32 grown to every cell sharing a face, an edge or a corner with
    one of them (a 3 x 3 x 3 box dilation, separable: z within and across words, then x, y)."""
    zero = jnp.zeros_like(v[:, :, :1])
    below = jnp.concatenate([zero, v[:, :, :-1]], axis=2)  # the word under each word
    above = jnp.concatenate([v[:, :, 1:], zero], axis=2)
    v = v | (v << 1) | (below >> (BITS - 1)) | (v >> 1) | (above << (BITS - 1))
    for axis in (0, 1):
        pad = [(0, 0)] * 3
        pad[axis] = (1, 1)
        padded, n = jnp.pad(v, pad), v.shape[axis]
        v = (
            jax.lax.slice_in_dim(padded, 0, n, axis=axis)
            | jax.lax.slice_in_dim(padded, 1, n + 1, axis=axis)
            | jax.lax.slice_in_dim(padded, 2, n + 2, axis=axis)
        )
    return v


def _has(v: jax.Array, cell: jax.Array) -> jax.Array:
    word = v[cell[0], cell[1], cell[2] // BITS]
    return ((word >> (cell[2] % BITS).astype(jnp.uint32)) & 1) == 1


@trace_cache.kept
def flood(free: jax.Array, seed: jax.Array, target: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The cells reachable from the cell `seed` through `free` cells (26-neighbours), grown until
    nothing changes or the cell `target` is reached.

    Args:
      free: (X, Y, W) uint32, the free cells packed (`pack`); seed, target: (3,) int32 cell
        indices.

    Returns:
      ((X, Y, W) uint32 reached cells, packed; () bool whether `target` is among them).
    """
    bit = jnp.left_shift(jnp.uint32(1), (seed[2] % BITS).astype(jnp.uint32))
    start = jnp.zeros_like(free).at[seed[0], seed[1], seed[2] // BITS].set(bit) & free

    def cond(state):
        reached, grew = state
        return grew & ~_has(reached, target)

    def body(state):
        reached, _ = state
        more = _dilate(reached) & free
        return more, jnp.any(more != reached)

    reached, _ = jax.lax.while_loop(cond, body, (start, jnp.bool_(True)))
    return reached, _has(reached, target)


def _cell_of(point, origin, h, shape) -> np.ndarray:
    return np.clip(np.floor((np.asarray(point) - origin) / h), 0, np.asarray(shape) - 1).astype(
        np.int32
    )


def _region(reached: np.ndarray, origin, h) -> np.ndarray:
    idx = np.argwhere(reached)
    lo = origin + idx.min(axis=0) * h
    hi = origin + (idx.max(axis=0) + 1) * h
    return np.concatenate([lo, hi])


def enclosure(
    world: World,
    start,
    goal,
    margin: float = 0.0,
    half_extents=ROBOT_HALF_EXTENTS,
    max_cells: int = MAX_CELLS,
) -> Enclosure | None:
    """A proof that no path for the robot joins `start` and `goal` at `margin` (module
    docstring), or None when the test cannot tell. Host side; start and goal free at the margin
    (the planner's own ends).

    Args:
      world: the obstacle world (not inflated).
      start, goal: (3,) m.
      margin: m, the clearance beyond the robot cuboid (as `inflate`).
      half_extents: (3,) m, the robot's half size.
      max_cells: the grid's largest cell count.
    """
    cspace = inflate(world, half_extents, margin)
    origin, h, shape = grid_shape(world, max_cells=max_cells)
    free = ~blocked_cells(cspace, origin, h, shape)
    a, b = _cell_of(start, origin, h, shape), _cell_of(goal, origin, h, shape)
    if not (free[tuple(a)] and free[tuple(b)]):
        return None  # an end point in a blocked cell is not free: check_endpoints says why
    packed = jax.device_put(pack(free))
    from_start, joined = flood(packed, a, b)
    if bool(joined):
        return None
    # Closed off: name the end point in the smaller region (the goal in a closed room, or a start
    # in one), with that region's extent.
    from_goal, _ = flood(packed, b, a)
    from_start, from_goal = (unpack(np.asarray(r), shape[2]) for r in (from_start, from_goal))
    start_side = from_start.sum() < from_goal.sum()
    which, point, reached = (
        ("start", start, from_start) if start_side else ("goal", goal, from_goal)
    )
    return Enclosure(
        which=which,
        point=np.asarray(point, np.float64),
        region=_region(reached, origin, h),
        margin=float(margin),
        cells=tuple(shape),
    )

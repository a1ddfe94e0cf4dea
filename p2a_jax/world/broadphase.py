"""A uniform-grid broad phase for the exact collision kernels of `geometry`.

A Grid is built once per map on the host (numpy) and carried in the World (`World.grid`); inside
jit and vmap, geometry.points_free, segments_free and clearance then test each query only against
the blocks listed in a few rows of the grid, with the same arithmetic on those blocks, so every
answer is bit-identical to the brute-force kernel's (`World.grid` None, the default).

Layout: cubic cells of edge `cell` tile the boundary box from its lower corner, `dims` per axis,
plus one band of cells beyond each face. Row g of `cells` (G, C) lists, ascending and padded with
-1, every block whose box (grown by `reach` and a rounding margin) meets the 2 x 2 x 2 window of
cells g .. g + (1, 1, 1). One row answers a point in cell g, and a segment whose bounding box
starts in cell g and fits the window (always when it is shorter than a cell). A longer segment is
cut into PIECES[k] equal pieces and tested against the union of its pieces' rows, a few segments at
a time in a loop that runs zero times when none is long; past the last such pass (or where the
union would hold more candidates than a fraction of the map) it is tested against every block.
G and C are padded to buckets, and origin, cell size and dims are arrays, not static: maps of
similar sizes share compiled code.

Exactness: the float32 slab test can report a contact only where the real segment passes within a
few ulps of a box (each comparison rounds its products once), and a query's cell coordinates are
off by less than 1e-3 cells; a block is registered in every window its box meets when widened by
REGISTRATION_SLACK cells and by ROUNDING times the map's scale, which covers both many times, so
the rows a query reads always hold every block the brute-force kernel could report for it.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.runtime import host
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, Grid, World
from p2a_jax.world.model import inflate as inflate_world

#: Below this many blocks `with_grid` and `inflate` attach no grid: brute force is about as fast
#: there (experiments/bench_broadphase.py measures the crossover).
MIN_BLOCKS = 128
#: Default cell edge, in units of the mean spacing (volume / blocks)^(1/3).
CELL_SCALE = 1.0
#: Pieces a segment that fits no single row is cut into, pass after pass, before brute force.
PIECES = (8, 64)
#: A pass reading more candidates per query than this fraction of the blocks is skipped (brute
#: force is then cheaper); a grid whose rows list more does not pay and is not built.
WORTHWHILE = 0.25
#: Most cells, (block, row) registrations and table entries (G x C): larger cells past these
#: (host memory and time stay bounded, about a second and a few hundred MB at the most).
MAX_CELLS = 1 << 22
MAX_REGISTRATIONS = 1 << 24
MAX_ENTRIES = 1 << 24
#: Cells of widening per axis side, on top of the metric rounding margin below: covers the
#: float32 error of a query's cell coordinate (two roundings, relative 2^-23 of at most ~4100
#: cells: 5e-4), four times over.
REGISTRATION_SLACK = 2e-3
#: Relative rounding margin, m per m of the map's scale (its largest coordinate or extent): many
#: ulps of float32, and far more than the slab test's 2^-22 of a segment's length.
ROUNDING = 2.0**-18
#: Cells of margin on a clearance query's room (its distance to the edge of the rows it read).
ROOM_MARGIN = 0.05
#: Cells: the least room `centred_rows` reports for a point inside the grid (the point is at
#: least half a cell from its window's edge, less the margin).
LEAST_ROOM = 0.5 - ROOM_MARGIN


def bucket(n: int, least: int = 1) -> int:
    """The smallest 2^k or 3 * 2^k >= max(n, least): padded sizes waste at most a third, and maps
    of similar sizes share one compiled shape."""
    n = max(int(n), least, 1)
    p = 1 << (n - 1).bit_length()
    return 3 * p // 4 if 3 * p // 4 >= n and p >= 4 else p


# ----------------------------------------------------------------------------- building (host)


def _rows(lo, hi, origin, inv, dims, slack):
    """Per block and axis, the first and last window row that must list it, (B, 3) int32 each,
    and whether it is listed at all (B,): cells it meets widened by `slack` cells, one band
    beyond the boundary, moved down one row for the window, clipped to the grid."""
    first = np.floor((lo - origin) * inv - slack)
    last = np.floor((hi - origin) * inv + slack)
    keep = np.all((last >= -1) & (first <= dims) & (first <= last), axis=1)
    first = np.clip(first - 1, 0, dims - 1).astype(np.int32)
    last = np.clip(last, 0, dims - 1).astype(np.int32)
    return first, last, keep


def _table(lo, hi, origin, cell: float, extent, slack_m: float, most: float):
    """The rows for one cell size: (cells (G, C) int32 padded, dims (3,)); "big" when the tables
    would exceed MAX_CELLS / MAX_REGISTRATIONS / MAX_ENTRIES, "wide" when a row would list more
    than `most` blocks (the grid does not pay)."""
    inv = float(np.float32(1.0 / cell))
    dims = np.maximum(1, np.ceil(extent * inv)).astype(np.int64)
    g = int(np.prod(dims))
    if g > MAX_CELLS:
        return "big"
    slack = REGISTRATION_SLACK + slack_m * inv
    first, last, keep = _rows(lo, hi, origin, inv, dims, slack)
    span = np.where(keep[:, None], last - first + 1, 0).astype(np.int32)
    per_block = np.prod(span, axis=1, dtype=np.int64)
    total = int(per_block.sum())
    if total > MAX_REGISTRATIONS:
        return "big"
    if total > most * g:
        return "wide"  # even the mean row is too wide
    # Enumerate every (block, row) registration, block-major, then sort by row (stable: each row
    # stays ascending in block index). int32 throughout: rows < MAX_CELLS.
    block = np.repeat(np.arange(lo.shape[0], dtype=np.int32), per_block)
    starts = (np.cumsum(per_block) - per_block).astype(np.int32)
    local = np.arange(total, dtype=np.int32) - np.repeat(starts, per_block)
    base = ((first[:, 0] * dims[1] + first[:, 1]) * dims[2] + first[:, 2]).astype(np.int32)
    rest, iz = np.divmod(local, span[:, 2][block])
    ix, iy = np.divmod(rest, span[:, 1][block])
    row = base[block] + (ix * int(dims[1]) + iy) * int(dims[2]) + iz
    order = np.argsort(row, kind="stable")
    row, block = row[order], block[order]
    counts = np.bincount(row, minlength=g)
    width = int(counts.max(initial=0))
    if width > most:
        return "wide"
    if bucket(g, 8) * bucket(width) > MAX_ENTRIES:
        return "big"
    table = np.full((bucket(g, 8), bucket(width)), -1, np.int32)
    table[row, np.arange(total, dtype=np.int32) - (np.cumsum(counts) - counts)[row]] = block
    return table, dims


def build_grid(
    blocks,
    boundary,
    cell: float | None = None,
    min_cell: float = 0.0,
    reach=0.0,
    worthwhile: float = WORTHWHILE,
) -> Grid | None:
    """Build the broad phase for these blocks, host side (numpy; under a second for 100 000).

    Args:
      blocks: (B, 6) m, the exact blocks the grid will serve (usually a configuration space).
      boundary: (6,) m, the flyable box the cells tile.
      cell: m, the cell edge; default CELL_SCALE times the mean spacing (volume / B)^(1/3), so a
        cell holds about one block; widened where the tables would grow past their limits.
      min_cell: m, the least cell edge: segments shorter than about this always fit one row
        (use 1.05 times the planner's edge length).
      reach: () or (3,) m: register every block grown by this much, so the grid stays exact for
        the world inflated by up to `reach` more (see `inflate`).
      worthwhile: the widest row allowed, as a fraction of the blocks (1.0 builds a grid for any
        map; the tests do, to run tiny maps through it).

    Returns:
      the Grid, or None where it does not pay (a row would list more than `worthwhile` of the
      blocks) or there are no blocks.
    """
    blocks = np.asarray(blocks, np.float32).reshape(-1, 6).astype(np.float64)
    boundary = np.asarray(boundary, np.float32).astype(np.float64).reshape(6)
    n = blocks.shape[0]
    if n == 0:
        return None
    reach = np.broadcast_to(np.asarray(reach, np.float64), (3,))
    origin = boundary[:3]
    extent = np.maximum(boundary[3:] - boundary[:3], 0.0)
    lo, hi = blocks[:, :3] - reach, blocks[:, 3:] + reach
    scale = max(float(np.max(np.abs(boundary))), float(np.max(extent)), 1.0)
    if cell is None:
        volume = float(np.prod(np.maximum(extent, 1e-3)))
        cell = CELL_SCALE * (volume / n) ** (1.0 / 3.0)
    cell = max(float(cell), float(min_cell), 1e-3, float(np.max(extent)) / 4096.0)
    while True:
        built = _table(lo, hi, origin, cell, extent, ROUNDING * scale, worthwhile * n)
        if built == "big" and cell < float(np.max(extent)):
            cell *= 2.0 ** (1.0 / 3.0)  # too fine for the tables: widen the cells
            continue
        break
    if isinstance(built, str):
        return None
    table, dims = built
    return Grid(
        origin=host.device_array(origin),
        cell=host.device_array(cell),
        inv_cell=host.device_array(1.0 / cell),
        dims=host.device_array(dims, np.int32),
        reach=host.device_array(reach),
        cells=host.device_array(table, np.int32),
    )


def with_grid(
    world: World,
    cell: float | None = None,
    min_cell: float = 0.0,
    reach=0.0,
    min_blocks: int | None = None,
) -> World:
    """`world` with a broad phase for its own blocks attached (host side; see `build_grid` for
    the arguments); unchanged below `min_blocks` (default MIN_BLOCKS) blocks or where no grid
    pays."""
    if world.num_blocks < (MIN_BLOCKS if min_blocks is None else min_blocks):
        return world
    grid = build_grid(world.blocks, world.boundary, cell, min_cell, reach)
    return world if grid is None else attach(world, grid)


def attach(world: World, grid: Grid | None) -> World:
    """`world` with `grid` as its broad phase. Works under jit. The caller vouches that the grid
    was built for these blocks or for the same blocks grown by at most its reach (`covers`)."""
    return dataclasses.replace(world, grid=grid)


def covers(grid: Grid | None, grow, min_cell: float = 0.0) -> bool:
    """Host side: whether `grid` stays exact for its world inflated by `grow` ((3,) or () m) and
    its cells are at least `min_cell`."""
    if grid is None:
        return False
    # In float32, as the grid stores them (ROUNDING covers the difference from float64).
    need = np.broadcast_to(np.asarray(grow, np.float32), (3,))
    reach = np.asarray(grid.reach, np.float32)
    return bool(np.all(need <= reach) and np.float32(grid.cell) >= np.float32(min_cell))


def inflate(
    world: World,
    half_extents=ROBOT_HALF_EXTENTS,
    margin: float = 0.0,
    min_cell: float = 0.0,
    extra_reach: float = 0.0,
    min_blocks: int | None = None,
) -> World:
    """world.inflate with a broad phase, host side: `world.grid` when it reaches that far and its
    cells are at least `min_cell`, else a new one for the grown blocks (none below `min_blocks`,
    default MIN_BLOCKS).

    Args:
      world: the obstacle world, with or without a grid.
      half_extents: (3,) m; margin: m (as in world.inflate).
      min_cell: m, the least cell edge (see `build_grid`).
      extra_reach: m, how much further the result may be grown with its grid kept (`attach`),
        e.g. the shortening's clearance.
    """
    grow = np.asarray(half_extents, np.float64) + float(margin)
    grown = inflate_world(world, half_extents, margin)
    if world.num_blocks < (MIN_BLOCKS if min_blocks is None else min_blocks):
        return grown
    if covers(world.grid, grow + extra_reach, min_cell):
        left = np.asarray(world.grid.reach, np.float64) - grow
        return attach(grown, dataclasses.replace(world.grid, reach=jnp.asarray(left, jnp.float32)))
    return attach(grown, build_grid(grown.blocks, grown.boundary, None, min_cell, extra_reach))


def match(worlds: Sequence[World]) -> list[World]:
    """The worlds with grids of one shape, so they stack for vmap (host side; pad the block lists
    with world.pad_blocks too): every table padded to the most rows and the widest row, or every
    grid dropped if one world has none. Answers are unchanged."""
    if any(w.grid is None for w in worlds):
        return [attach(w, None) for w in worlds]
    rows = max(w.grid.cells.shape[0] for w in worlds)
    width = max(w.grid.width for w in worlds)
    out = []
    for w in worlds:
        pad = ((0, rows - w.grid.cells.shape[0]), (0, width - w.grid.width))
        cells = jnp.pad(w.grid.cells, pad, constant_values=-1)
        out.append(attach(w, dataclasses.replace(w.grid, cells=cells)))
    return out


def describe(grid: Grid | None) -> str:
    """One line: cell size, dims, row width (host side, for logs and benchmarks)."""
    if grid is None:
        return "no grid"
    d = np.asarray(grid.dims)
    return (
        f"cell {float(grid.cell):.3g} m, {d[0]} x {d[1]} x {d[2]} cells, rows of {grid.width} "
        f"({grid.cells.shape[0]} x {grid.width} table)"
    )


# ----------------------------------------------------------------------------- queries (jit)


def _lift(v: jax.Array, like: jax.Array) -> jax.Array:
    """(3,) -> (1, ..., 1, 3), ranked like `like` (the tests forbid implicit rank promotion)."""
    return v.reshape((1,) * (like.ndim - 1) + v.shape)


def _coordinates(points: jax.Array, grid: Grid) -> jax.Array:
    """(..., 3) m -> (..., 3) float32 continuous cell coordinates (cell i spans [i, i + 1))."""
    return (points - _lift(grid.origin, points)) * grid.inv_cell


def _top(index: jax.Array, grid: Grid) -> jax.Array:
    """(1, ..., 1, 3) float: the last cell index per axis."""
    return _lift((grid.dims - 1).astype(index.dtype), index)


def _row(index: jax.Array, grid: Grid) -> jax.Array:
    """(..., 3) float cell indices -> (...) int32 table row, clipped into the grid."""
    dims = grid.dims
    clipped = jnp.clip(index, 0.0, _top(index, grid)).astype(jnp.int32)
    row = (clipped[..., 0] * dims[1] + clipped[..., 1]) * dims[2] + clipped[..., 2]
    return jnp.clip(row, 0, grid.cells.shape[0] - 1)  # NaN points: any row, their answer is masked


def _window(index: jax.Array, grid: Grid):
    """(..., 3) float row indices -> (low, high) (..., 3) float: the cell coordinates the row's
    list covers, [i, i + 2), widened to the band beyond the boundary at the grid's edges."""
    clipped = jnp.clip(index, 0.0, _top(index, grid))
    return jnp.where(clipped <= 0.0, -1.0, clipped), clipped + 2.0


def point_rows(points: jax.Array, grid: Grid) -> jax.Array:
    """(N, 3) m -> (N,) int32: the row listing every block that may contain each point (exact for
    points inside the boundary or its outer band; others are outside the boundary anyway)."""
    return _row(jnp.floor(_coordinates(points, grid)), grid)


def segment_rows(a: jax.Array, b: jax.Array, grid: Grid, pieces: int = 1):
    """The rows that list every block the segments a -> b may touch.

    Args:
      a, b: (N, 3) m, end points.
      grid: the broad phase.
      pieces: static; the segment is cut into this many equal pieces, one row each.

    Returns:
      rows: (N, pieces) int32, the row of each piece's lower bounding-box corner.
      fits: (N,) bool, every piece's bounding box lies in the cells its row covers, so the rows
        hold every candidate (False for NaN: such queries go on to brute force).
    """
    t = jnp.arange(pieces, dtype=a.dtype) / pieces
    ends = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
    ends = jnp.concatenate([ends, b[:, None, :]], axis=1)  # (N, pieces + 1, 3), exact at a and b
    lo = _coordinates(jnp.minimum(ends[:, :-1], ends[:, 1:]), grid)
    hi = _coordinates(jnp.maximum(ends[:, :-1], ends[:, 1:]), grid)
    index = jnp.floor(lo)
    low, high = _window(index, grid)
    fits = jnp.all((lo >= low) & (hi < high), axis=(1, 2))
    return _row(index, grid), fits


#: Row offsets, in cells, of the wider clearance pass: 27 windows tiling 6 x 6 x 6 cells.
_RING = np.asarray(list(itertools.product((-2.0, 0.0, 2.0), repeat=3)), np.float32)


def centred_rows(points: jax.Array, grid: Grid, wide: bool = False):
    """The rows around each point and how far they reach.

    Args:
      points: (N, 3) m.
      grid: the broad phase.
      wide: static; False: the one row whose window centres on the point; True: the 27 rows
        around that one.

    Returns:
      rows: (N, 1) or (N, 27) int32.
      room: (N,) m, the distance from the point to the edge of the cells those rows cover, less a
        rounding margin (<= 0 outside the grid): every block nearer than this is listed there.
    """
    x = _coordinates(points, grid)
    index = jnp.floor(x - 0.5)
    offsets = jnp.asarray(_RING if wide else np.zeros((1, 3), np.float32))
    index = index[:, None, :] + offsets[None]  # (N, K, 3)
    low, high = _window(index, grid)
    # Offsets step by the window size, so the windows tile one box; clipping only repeats rows.
    low, high = jnp.min(low, axis=1), jnp.max(high, axis=1)
    room = jnp.min(jnp.minimum(x - low, high - x), axis=1) - ROOM_MARGIN
    return _row(index, grid), room * grid.cell


__all__ = [
    "CELL_SCALE",
    "Grid",
    "MIN_BLOCKS",
    "PIECES",
    "attach",
    "bucket",
    "build_grid",
    "centred_rows",
    "covers",
    "describe",
    "inflate",
    "match",
    "point_rows",
    "segment_rows",
    "with_grid",
]

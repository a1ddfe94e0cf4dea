"""Exact, batched collision geometry of points and segments against a box World.

Every kernel treats free space as an OPEN set: a point on a face, edge or corner of a block, or on
the boundary, is in collision; a segment that merely touches a block collides. Pass an inflated
world (`world.inflate`) to check the robot cuboid instead of a point: the cuboid centred on p
touches a block exactly when p touches the block grown by the cuboid's half extents.

Layout: the kernels are batch-first (N, 3) and work per axis on (N, B) arrays, with no size-3
reductions in the inner loop, which is several times faster on a CPU than reducing over a
trailing axis of 3. Large N x B products are cut into chunks of N so memory stays bounded.
All work under jit and vmap.

Broad phase: a world carrying a grid (`broadphase.with_grid`, `World.grid`) tests each query only
against the blocks its grid row lists, with the same arithmetic on those blocks, so the answers are
bit-identical to the brute-force ones (`world.grid is None`, the default); whether a grid is used
is the pytree's structure, decided when the function is traced.

Exactness: the segment test compares crossing parameters of different axes by cross
multiplication, one rounding per product, never by division. Rounding is monotone, so whenever the
coordinate differences and products are exact in float32 (as for coordinates on a binary grid),
touching contacts (face, edge, corner) are classified exactly as in real arithmetic; otherwise
rounding can only turn a near miss within one ulp into a reported contact, never the reverse.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from p2a_jax.runtime import trace_cache
from p2a_jax.world import broadphase
from p2a_jax.world.model import Grid, World

#: Largest N x B block of tests evaluated at once; bigger batches are cut into chunks of N.
CHUNK_ELEMENTS = 1 << 22
#: Pair tests per round of the loop that redoes, a few at a time, the queries a grid pass cannot
#: answer: small, since usually only one or two queries of a batch need it.
FALLBACK_ELEMENTS = 1 << 16


def _chunked(kernel, n: int, num_blocks: int, *arrays):
    """Apply `kernel(*arrays) -> (N,)` over chunks of the leading axis so at most CHUNK_ELEMENTS
    pair tests are live at once. Sizes are static, so the decision is made at trace time."""
    chunk = max(1, CHUNK_ELEMENTS // max(num_blocks, 1))
    if n <= chunk:
        return kernel(*arrays)
    num_chunks = -(-n // chunk)
    pad = num_chunks * chunk - n
    padded = [jnp.pad(x, ((0, pad),) + ((0, 0),) * (x.ndim - 1)) for x in arrays]
    stacked = [x.reshape((num_chunks, chunk) + x.shape[1:]) for x in padded]
    out = jax.lax.map(lambda xs: kernel(*xs), stacked)
    return out.reshape((num_chunks * chunk,) + out.shape[2:])[:n]


def _columns(blocks: jax.Array):
    """(B, 6) -> six (1, B) rows: component-first block bounds, to broadcast against (N, 1)."""
    return [blocks[None, :, i] for i in range(6)]


def _gathered_columns(blocks: jax.Array, index: jax.Array):
    """(B, 6) blocks, (N, C) indices -> six (N, C) arrays: the candidates' bounds, component-first
    (a padded index -1 reads block 0; the caller masks it)."""
    # Six scalar gathers fuse into the test; one gather of (N, C, 6) boxes is ~3x slower.
    return [jnp.take(blocks[:, i], index, mode="clip") for i in range(6)]


def _redo(need: jax.Array, out: jax.Array, fn, args, chunk: int) -> jax.Array:
    """`out` with out[i] = fn(*(x[i] for x in args)) wherever need[i], `fn` applied to `chunk`
    queries at a time in a while loop of ceil(count / chunk) rounds (none when nothing is
    needed; under vmap, as many as the instance that needs the most)."""
    n = need.shape[0]
    chunk = max(1, min(chunk, n))
    slots = -(-n // chunk) * chunk
    count = jnp.sum(need, dtype=jnp.int32)
    # order[:count] lists the needed queries; the padding past n is dropped on the way back. (A
    # stable argsort compiles in half the time of a cumsum and a scatter.)
    order = jnp.argsort(~need, stable=True).astype(jnp.int32)
    order = jnp.concatenate([order, jnp.full((slots - n,), n, jnp.int32)])

    def body(state):
        j, out = state
        index = jax.lax.dynamic_slice(order, (j * chunk,), (chunk,))
        index = jnp.where(j * chunk + jnp.arange(chunk) < count, index, n)
        take = jnp.minimum(index, n - 1)
        result = fn(*[x[take] for x in args])
        return j + 1, out.at[index].set(result, mode="drop")

    return jax.lax.while_loop(lambda state: state[0] * chunk < count, body, (0, out))[1]


def _strictly_inside(points: jax.Array, boundary: jax.Array) -> jax.Array:
    """(N, 3) -> (N,): inside the open boundary box."""
    inside = jnp.ones(points.shape[0], bool)
    for k in range(3):
        p = points[:, k]
        inside &= (p > boundary[k]) & (p < boundary[k + 3])
    return inside


@trace_cache.kept
def points_free(points: jax.Array, world: World) -> jax.Array:
    """Which points lie in free space: strictly inside the boundary and outside every closed block.

    Args:
      points: (N, 3) m, world frame.
      world: the (usually inflated) world.

    Returns:
      (N,) bool, True where the point is free.
    """
    points = jnp.asarray(points, jnp.float32)
    return ~_points_hit(points, world.blocks, world.grid) & _strictly_inside(points, world.boundary)


def _contains(p, cols):
    """(N, 3) points, six bounds broadcastable to (N, C) -> (N, C) bool: closed-box containment."""
    lo_x, lo_y, lo_z, hi_x, hi_y, hi_z = cols
    x, y, z = p[:, 0:1], p[:, 1:2], p[:, 2:3]
    return (x >= lo_x) & (x <= hi_x) & (y >= lo_y) & (y <= hi_y) & (z >= lo_z) & (z <= hi_z)


def _points_hit(points: jax.Array, blocks: jax.Array, grid: Grid | None) -> jax.Array:
    """(N,) bool: the point lies in some closed block. With a grid, exact for every point inside
    the boundary (the only ones whose answer is used); no fallback is needed."""
    if grid is None:
        kernel = lambda p: jnp.any(_contains(p, _columns(blocks)), axis=1)  # noqa: E731
        return _chunked(kernel, points.shape[0], blocks.shape[0], points)

    def kernel(p, row):
        index = grid.cells[row]
        return jnp.any(_contains(p, _gathered_columns(blocks, index)) & (index >= 0), axis=1)

    rows = broadphase.point_rows(points, grid)
    return _chunked(kernel, points.shape[0], grid.width, points, rows)


def _axis_numerators(a, d, lo, hi):
    """Entry and exit parameters of a + t d in the closed slab [lo, hi], as fractions over |d|.

    a, d: (N, 1); lo, hi: (1, B). Returns (enter, leave) numerators, each (N, B), such that the
    segment is in the slab for t in [enter / |d|, leave / |d|]. For d == 0 the segment is inside for
    all t or none, which the caller's comparisons handle without a special case.
    """
    forward = d >= 0
    enter = jnp.where(forward, lo - a, a - hi)
    leave = jnp.where(forward, hi - a, a - lo)
    return enter, leave


@jax.jit
def segments_hit_blocks(a: jax.Array, b: jax.Array, blocks: jax.Array) -> jax.Array:
    """Pairwise exact segment-vs-closed-box test, unchunked.

    The slab test without division: with per-axis entry/exit numerators e_k, l_k over the
    denominator |d_k|, the segment touches the box iff every entry comes no later than every exit
    and the interval meets [0, 1]:  e_i |d_j| <= l_j |d_i| (i != j),  e_i <= |d_i|,  l_i >= 0.
    Each product is rounded once, so an exact contact stays a contact and rounding can only ever
    err towards reporting a collision (never a false "free"). Division is avoided on purpose:
    XLA rewrites x / broadcast(d) into x * (1 / d), which rounds twice.

    Args:
      a, b: (N, 3) m, segment end points.
      blocks: (B, 6) m.

    Returns:
      (N, B) bool, True where segment n touches or enters block b.
    """
    return _slab(a, b, _columns(blocks))


def _slab(a, b, cols):
    """The slab test of `segments_hit_blocks` against six bounds broadcastable to (N, C)."""
    d = b - a
    enter, leave, den = [], [], []
    for k in range(3):
        e, l = _axis_numerators(a[:, k : k + 1], d[:, k : k + 1], cols[k], cols[k + 3])
        enter.append(e)
        leave.append(l)
        den.append(jnp.abs(d[:, k : k + 1]))
    hit = (enter[0] <= den[0]) & (enter[1] <= den[1]) & (enter[2] <= den[2])
    hit &= (leave[0] >= 0) & (leave[1] >= 0) & (leave[2] >= 0)
    for i in range(3):
        for j in range(3):
            if i != j:
                hit &= enter[i] * den[j] <= leave[j] * den[i]
    return hit


@trace_cache.kept
def segments_free(a: jax.Array, b: jax.Array, world: World) -> jax.Array:
    """Which segments a[n] -> b[n] lie wholly in free space, by an exact slab test (no sampling).

    A segment is free iff both end points are strictly inside the boundary (the open boundary box
    is convex) and it touches no closed block. Zero-length segments reduce to the point test;
    segments lying in a face plane of a block count as touching it.

    Args:
      a: (N, 3) m, start points.
      b: (N, 3) m, end points.
      world: the (usually inflated) world.

    Returns:
      (N,) bool, True where the whole segment is free.
    """
    a = jnp.asarray(a, jnp.float32)
    b = jnp.asarray(b, jnp.float32)
    free = ~_segments_hit(a, b, world.blocks, world.grid)
    return free & _strictly_inside(a, world.boundary) & _strictly_inside(b, world.boundary)


def _segments_hit(a: jax.Array, b: jax.Array, blocks: jax.Array, grid: Grid | None) -> jax.Array:
    """(N,) bool: segment n touches some block, exactly. With a grid, each segment tests the one
    row of its lower corner's cell; those that do not fit it (long segments) are redone cut into
    broadphase.PIECES pieces, against their pieces' rows, and then against every block."""
    if grid is None:
        kernel = lambda a, b: jnp.any(segments_hit_blocks(a, b, blocks), axis=1)  # noqa: E731
        return _chunked(kernel, a.shape[0], blocks.shape[0], a, b)
    return _segment_passes(a, b, blocks, grid, (1, *broadphase.PIECES))


def _pays(grid: Grid, rows: int, blocks: jax.Array) -> bool:
    """Static: a pass reading `rows` rows per query is cheaper than brute force."""
    return rows * grid.width <= broadphase.WORTHWHILE * blocks.shape[0]


def _fallback_chunk(n: int, width: int) -> int:
    return max(1, min(n, FALLBACK_ELEMENTS // max(width, 1)))


def _segment_passes(a, b, blocks, grid: Grid, pieces: tuple[int, ...]) -> jax.Array:
    """The pass with pieces[0] pieces (its rows, then the later passes for what does not fit),
    or brute force when none is left or it would not pay."""
    if not pieces or (pieces[0] > 1 and not _pays(grid, pieces[0], blocks)):
        kernel = lambda a, b: jnp.any(segments_hit_blocks(a, b, blocks), axis=1)  # noqa: E731
        return _chunked(kernel, a.shape[0], blocks.shape[0], a, b)

    def kernel(a, b, rows):
        index = grid.cells[rows].reshape(rows.shape[0], -1)  # (n, pieces * C), repeats harmless
        return jnp.any(_slab(a, b, _gathered_columns(blocks, index)) & (index >= 0), axis=1)

    rows, fits = broadphase.segment_rows(a, b, grid, pieces[0])
    hit = _chunked(kernel, a.shape[0], pieces[0] * grid.width, a, b, rows)
    later = pieces[1:]
    width = later[0] * grid.width if later and _pays(grid, later[0], blocks) else blocks.shape[0]
    rest = lambda a, b: _segment_passes(a, b, blocks, grid, later)  # noqa: E731
    return _redo(~fits, hit, rest, (a, b), _fallback_chunk(a.shape[0], width))


@trace_cache.kept
def clearance(points: jax.Array, world: World) -> jax.Array:
    """Signed distance from each point to the nearest block surface or boundary face.

    Positive in free space, zero on a surface, negative inside a block or outside the boundary
    (inside, the magnitude is the depth to the nearest face of the deepest box, a lower bound when
    blocks overlap). With an inflated world this is the robot cuboid's clearance.

    Args:
      points: (N, 3) m, world frame.
      world: the world to measure against.

    Returns:
      (N,) m.
    """
    points = jnp.asarray(points, jnp.float32)
    to_blocks = _block_distance(points, world.blocks, world.grid)
    return jnp.minimum(to_blocks, _to_walls(points, world.boundary))


def _to_walls(points: jax.Array, boundary: jax.Array) -> jax.Array:
    """(N,) m, the signed distance from each point to the nearest boundary face (negative
    outside)."""
    lo, hi = boundary[:3], boundary[3:]
    return jnp.minimum(jnp.min(points - lo[None], axis=1), jnp.min(hi[None] - points, axis=1))


def capped_clearance(points: jax.Array, world: World) -> jax.Array:
    """min(clearance(points, world), room): the clearance wherever it is below `room`, the
    distance the broad phase's one row centred on each point is known to cover
    (broadphase.centred_rows: at least broadphase.LEAST_ROOM cells inside the boundary), and
    `room` elsewhere.
    One pass over one row per point with no loop, so reverse mode differentiates it at the cost
    of a few blocks per point: for a penalty that only counts clearance below a threshold, exact
    when the cells are at least threshold / LEAST_ROOM (closed_loop builds them so). Without a
    grid, clearance itself.

    Args:
      points: (N, 3) m, world frame.
      world: the world to measure against, with its broad phase.

    Returns:
      (N,) m.
    """
    points = jnp.asarray(points, jnp.float32)
    if world.grid is None:
        return clearance(points, world)
    rows, room = broadphase.centred_rows(points, world.grid)
    index = world.grid.cells[rows].reshape(rows.shape[0], -1)
    sdf = jnp.where(index >= 0, _sdf(points, _gathered_columns(world.blocks, index)), jnp.inf)
    to_blocks = jnp.min(sdf, axis=1, initial=jnp.inf)
    return jnp.minimum(jnp.minimum(to_blocks, room), _to_walls(points, world.boundary))


def _sdf(p, cols):
    """(N, 3) points, six bounds broadcastable to (N, C) -> (N, C) m signed box distances."""
    outside_sq = 0.0
    deepest = -jnp.inf
    for k in range(3):
        centre = 0.5 * (cols[k] + cols[k + 3])
        half = 0.5 * (cols[k + 3] - cols[k])
        q = jnp.abs(p[:, k : k + 1] - centre) - half
        outside_sq = outside_sq + jnp.square(jnp.maximum(q, 0.0))
        deepest = jnp.maximum(deepest, q)
    # sqrt's derivative is infinite at 0 (every point inside a block): take the root only
    # where it is positive, so the gradient there is 0 rather than 0 * inf = NaN.
    outside = outside_sq > 0.0
    dist = jnp.where(outside, jnp.sqrt(jnp.where(outside, outside_sq, 1.0)), 0.0)
    return dist + jnp.minimum(deepest, 0.0)


def _block_distance(points: jax.Array, blocks: jax.Array, grid: Grid | None) -> jax.Array:
    """(N,) m: the least signed distance to a block (inf without blocks). With a grid, the row
    whose window centres on the point: its minimum is the true one (the same value) when nearer
    than the window's edge; points farther from every block are redone with the 27 rows around,
    then against every block."""
    if grid is None:
        kernel = lambda p: jnp.min(_sdf(p, _columns(blocks)), axis=1, initial=jnp.inf)  # noqa: E731
        return _chunked(kernel, points.shape[0], blocks.shape[0], points)
    return _distance_passes(points, blocks, grid, (False, True))


def _distance_passes(points, blocks, grid: Grid, passes: tuple[bool, ...]) -> jax.Array:
    """The pass passes[0] (False: one row, True: 27), then the later ones, then brute force."""
    wide = 27
    if not passes or (passes[0] and not _pays(grid, wide, blocks)):
        kernel = lambda p: jnp.min(_sdf(p, _columns(blocks)), axis=1, initial=jnp.inf)  # noqa: E731
        return _chunked(kernel, points.shape[0], blocks.shape[0], points)

    def kernel(p, rows):
        index = grid.cells[rows].reshape(rows.shape[0], -1)
        sdf = jnp.where(index >= 0, _sdf(p, _gathered_columns(blocks, index)), jnp.inf)
        return jnp.min(sdf, axis=1, initial=jnp.inf)

    rows, room = broadphase.centred_rows(points, grid, passes[0])
    near = _chunked(kernel, points.shape[0], rows.shape[1] * grid.width, points, rows)
    later = passes[1:]
    width = wide * grid.width if later and _pays(grid, wide, blocks) else blocks.shape[0]
    rest = lambda p: _distance_passes(p, blocks, grid, later)  # noqa: E731
    return _redo(~(near < room), near, rest, (points,), _fallback_chunk(points.shape[0], width))


@trace_cache.kept(static_argnames="num_samples")
def free_volume_fraction(world: World, key: jax.Array, num_samples: int = 1 << 18) -> jax.Array:
    """Monte Carlo estimate of the fraction of the boundary box that is free, in [0, 1].

    The standard error is at most 0.5 / sqrt(num_samples) (0.001 at the default).

    Args:
      world: the (usually inflated) world; samples are drawn in its boundary box.
      key: PRNG key.
      num_samples: static sample count.
    """
    lo, hi = world.boundary[:3], world.boundary[3:]
    u = jax.random.uniform(key, (num_samples, 3), jnp.float32)
    return jnp.mean(points_free(lo[None] + u * (hi - lo)[None], world).astype(jnp.float32))


def sample_free(world: World, key: jax.Array, num: int, attempts: int = 64):
    """Draw `num` points uniformly from free space by rejection, `attempts` candidates per point.

    Returns:
      points: (num, 3) m; where no candidate was free, the first candidate is returned.
      ok: (num,) bool, True where the point is free.
    """
    lo, hi = world.boundary[:3], world.boundary[3:]
    u = jax.random.uniform(key, (num, attempts, 3), jnp.float32)
    cand = lo[None, None] + u * (hi - lo)[None, None]
    free = points_free(cand.reshape(-1, 3), world).reshape(num, attempts)
    first = jnp.argmax(free, axis=1)
    points = jnp.take_along_axis(cand, first[:, None, None], axis=1)[:, 0]
    return points, jnp.any(free, axis=1)

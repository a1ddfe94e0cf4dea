"""Exact, batched collision geometry of points and segments against a box World.

Every kernel treats free space as an OPEN set: a point on a face, edge or corner of a block, or on
the boundary, is in collision; a segment that merely touches a block collides. Pass an inflated
world (`world.inflate`) to check the robot cuboid instead of a point: the cuboid centred on p
touches a block exactly when p touches the block grown by the cuboid's half extents.

Layout: the kernels are batch-first (N, 3) and work per axis on (N, B) arrays, with no size-3
reductions in the inner loop, which is several times faster on a CPU than reducing over a
trailing axis of 3. Large N x B products are cut into chunks of N so memory stays bounded.
All work under jit and vmap.

Exactness: the segment test compares crossing parameters of different axes by cross
multiplication, one rounding per product, never by division. Rounding is monotone, so whenever the
coordinate differences and products are exact in float32 (as for coordinates on a binary grid),
touching contacts (face, edge, corner) are classified exactly as in real arithmetic; otherwise
rounding can only turn a near miss within one ulp into a reported contact, never the reverse.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from p2a_jax.world import World

#: Largest N x B block of tests evaluated at once; bigger batches are cut into chunks of N.
CHUNK_ELEMENTS = 1 << 22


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


def _strictly_inside(points: jax.Array, boundary: jax.Array) -> jax.Array:
    """(N, 3) -> (N,): inside the open boundary box."""
    inside = jnp.ones(points.shape[0], bool)
    for k in range(3):
        p = points[:, k]
        inside &= (p > boundary[k]) & (p < boundary[k + 3])
    return inside


def points_free(points: jax.Array, world: World) -> jax.Array:
    """Which points lie in free space: strictly inside the boundary and outside every closed block.

    Args:
      points: (N, 3) m, world frame.
      world: the (usually inflated) world.

    Returns:
      (N,) bool, True where the point is free.
    """
    points = jnp.asarray(points, jnp.float32)

    def kernel(p):
        lo_x, lo_y, lo_z, hi_x, hi_y, hi_z = _columns(world.blocks)
        x, y, z = p[:, 0:1], p[:, 1:2], p[:, 2:3]
        hit = (x >= lo_x) & (x <= hi_x) & (y >= lo_y) & (y <= hi_y) & (z >= lo_z) & (z <= hi_z)
        return ~jnp.any(hit, axis=1)

    free = _chunked(kernel, points.shape[0], world.num_blocks, points)
    return free & _strictly_inside(points, world.boundary)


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
    cols = _columns(blocks)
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

    def kernel(a, b):
        return ~jnp.any(segments_hit_blocks(a, b, world.blocks), axis=1)

    free = _chunked(kernel, a.shape[0], world.num_blocks, a, b)
    return free & _strictly_inside(a, world.boundary) & _strictly_inside(b, world.boundary)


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

    def kernel(p):
        blocks = world.blocks
        outside_sq = 0.0
        deepest = -jnp.inf
        for k in range(3):
            centre = 0.5 * (blocks[None, :, k] + blocks[None, :, k + 3])
            half = 0.5 * (blocks[None, :, k + 3] - blocks[None, :, k])
            q = jnp.abs(p[:, k : k + 1] - centre) - half  # (N, B)
            outside_sq = outside_sq + jnp.square(jnp.maximum(q, 0.0))
            deepest = jnp.maximum(deepest, q)
        # sqrt's derivative is infinite at 0 (every point inside a block): take the root only
        # where it is positive, so the gradient there is 0 rather than 0 * inf = NaN.
        outside = outside_sq > 0.0
        dist = jnp.where(outside, jnp.sqrt(jnp.where(outside, outside_sq, 1.0)), 0.0)
        sdf = dist + jnp.minimum(deepest, 0.0)
        return jnp.min(sdf, axis=1, initial=jnp.inf)

    to_blocks = _chunked(kernel, points.shape[0], world.num_blocks, points)
    lo, hi = world.boundary[:3], world.boundary[3:]
    to_walls = jnp.minimum(jnp.min(points - lo[None], axis=1), jnp.min(hi[None] - points, axis=1))
    return jnp.minimum(to_blocks, to_walls)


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

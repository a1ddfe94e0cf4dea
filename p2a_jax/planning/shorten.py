"""Path shortening towards the taut optimum: greedy shortcut, then a taut-path optimiser.

A planner's path (`rrt_star.extract_path`) zig-zags between tree nodes. `shortcut` jumps from each
kept point to the farthest later point in straight sight; `tighten` then pulls the path taut
against the blocks (subdivide -> relax every vertex along the blocks' faces and edges -> shortcut),
which is where the shortest path of a box world bends. Every accepted change keeps the new
segments free (exact `geometry.segments_free` checks) and never lengthens the path.

`Path` (a fixed-capacity polyline) lives here with `path_length` and `pad_tail`, so the planner
imports them from this module and this module imports nothing of the planner.

Conventions: every `world` argument is a configuration space; shorten in
`clearance_world(cspace, clearance)` so that rounding never lets the taut path touch a block.
Positions are (.., 3) m, world frame, z up.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.world import broadphase, geometry
from p2a_jax.world.model import World, inflate

#: Dimension of the configuration space.
_DIM = 3
#: Axis subsets (x, y, z kept = 1) of the descent direction `tighten` tries: all axes, a face
#: (drop one axis: slide along an axis-aligned face), an edge (keep one axis: slide along it).
_AXIS_MASKS = np.array(
    [[1, 1, 1], [0, 1, 1], [1, 0, 1], [1, 1, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32
)


@dataclasses.dataclass(frozen=True)
class ShortenConfig:
    """Static settings of path shortening (`shorten`, `tighten`, `shorten_many`).

    Attributes:
      clearance: m, extra margin kept from every (inflated) block and the boundary while shortening,
        so rounding never makes the taut path touch; the optimum moves by about this much.
      capacity: most vertices of the path `tighten` works on (after the greedy shortcut); a longer
        shortcut path is returned without tightening.
      rounds: subdivide -> relax -> shortcut rounds.
      sweeps: most relaxation sweeps per round (each moves the odd, then the even vertices).
      steps: step lengths tried per direction, 2^0 ... 2^-(steps-1) of the shorter neighbour edge.
      tol: m, a sweep that shortens the path by less than this ends the round.
      candidates: in `shorten_many`, how many of the K paths (the shortest after the greedy
        shortcut) are tightened.
    """

    clearance: float = 1e-3
    capacity: int = 32
    rounds: int = 4
    sweeps: int = 48
    steps: int = 8
    tol: float = 1e-5
    candidates: int = 2


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Path:
    """A polyline of fixed capacity M: the first `count` points are the path, the rest padding.

    Attributes:
      points: (M, 3) m, world frame, start first; padding repeats the last point.
      count: () int32 number of points in use (0 when there is no path).
    """

    points: jax.Array
    count: jax.Array


def _norm(v: jax.Array) -> jax.Array:
    """(..., 3) -> (...) Euclidean norm (no floor: nothing here is differentiated)."""
    return jnp.sqrt(jnp.sum(jnp.square(v), axis=-1))


def path_length(path: Path) -> jax.Array:
    """() m, the length of the first `count` points of `path`; inf when count == 0."""
    seg = _norm(path.points[1:] - path.points[:-1])
    used = jnp.arange(1, path.points.shape[0]) < path.count
    return jnp.where(path.count > 0, jnp.sum(jnp.where(used, seg, 0.0)), jnp.inf)


def pad_tail(points: jax.Array, count: jax.Array) -> jax.Array:
    """(M, 3): repeat the last used point over the padding (keeps padding segments zero-length)."""
    idx = jnp.minimum(jnp.arange(points.shape[0]), jnp.maximum(count - 1, 0))
    return points[idx]


#: Points `shortcut` tests for sight at once: only the used part of a path is scanned, this many
#: at a time, so a planner's path (capacity N + 1, a few dozen points used) costs what it uses.
SIGHT_CHUNK = 64


def shortcut(path: Path, world: World) -> Path:
    """Greedy shortcut: from each kept point jump to the farthest later point in straight sight.

    Every new segment is checked exactly (`segments_free`); where even the next point is not in
    sight in `world` (a path planned in a less inflated world) the original segment is kept, so the
    result never leaves the original path's free space. Never longer than the input (triangle
    inequality). From point i only the used points i + 1 .. count - 1 are tested, SIGHT_CHUNK at a
    time: the work grows with the used length, not the capacity.

    Args:
      path: capacity M.
      world: the configuration space to keep the new segments in.

    Returns:
      Path of capacity M. Works under jit and vmap.
    """
    points, count = path.points, path.count
    m = points.shape[0]
    offsets = jnp.arange(min(SIGHT_CHUNK, m))

    def farthest_in_sight(i):
        def more(state):
            first, _ = state
            return first < count

        def chunk(state):
            first, best = state
            j = first + offsets
            b = points[jnp.minimum(j, m - 1)]
            a = jnp.broadcast_to(points[i][None, :], b.shape)
            seen = geometry.segments_free(a, b, world) & (j < count)
            return first + offsets.shape[0], jnp.maximum(best, jnp.max(jnp.where(seen, j, -1)))

        _, best = jax.lax.while_loop(more, chunk, (i + 1, jnp.int32(-1)))
        return jnp.maximum(best, i + 1)

    def cond(state):
        i, _, k = state
        return (i < count - 1) & (k < m)

    def body(state):
        i, out, k = state
        j = farthest_in_sight(i)
        return j, out.at[k].set(points[j]), k + 1

    _, out, k = jax.lax.while_loop(cond, body, (jnp.int32(0), points, jnp.int32(1)))
    new_count = jnp.where(count > 0, k, 0).astype(jnp.int32)
    return Path(pad_tail(out, new_count), new_count)


def _subdivide(path: Path) -> Path:
    """Insert the midpoints of the longest segments, as many as the capacity allows."""
    points, count = path.points, path.count
    m = points.shape[0]
    seg = _norm(points[1:] - points[:-1])  # (M - 1,)
    used = jnp.arange(m - 1) < count - 1
    room = jnp.minimum(count - 1, m - count)
    order = jnp.argsort(jnp.where(used, -seg, jnp.inf))
    rank = jnp.zeros((m - 1,), jnp.int32).at[order].set(jnp.arange(m - 1, dtype=jnp.int32))
    split = used & (rank < room)
    shift = jnp.concatenate([jnp.zeros((1,), jnp.int32), jnp.cumsum(split.astype(jnp.int32))])
    new_idx = jnp.arange(m) + shift  # (M,) where point i goes
    out = jnp.zeros_like(points)
    out = out.at[jnp.where(jnp.arange(m) < count, new_idx, m)].set(points, mode="drop")
    mids = 0.5 * (points[1:] + points[:-1])
    out = out.at[jnp.where(split, new_idx[:-1] + 1, m)].set(mids, mode="drop")
    new_count = (count + jnp.sum(split)).astype(jnp.int32)
    return Path(pad_tail(out, new_count), new_count)


def _relax_sweep(points, count, world: World, parity, steps: int):
    """Move every interior vertex of one parity to the best free point among descent candidates.

    For vertex v between a and b the length |a - v| + |v - b| has descent direction
    g = unit(a - v) + unit(b - v). The candidates are v + h 2^-k (mask * g) for the axis masks of
    `_AXIS_MASKS` (sliding along faces and edges of axis-aligned boxes) and k < steps, with h the
    shorter neighbour edge; v + 2^-k (a - v) and v + 2^-k (b - v) (sliding along an incident
    edge); and the projection of v onto the chord ab (dropping the bend). The
    best candidate whose two segments are free replaces v when it is strictly shorter.
    """
    # Only this parity's vertices are evaluated (static slice): the other half stays fixed.
    i = jnp.arange(1 + (1 - parity), points.shape[0] - 1, 2)
    m = i.shape[0]
    if m == 0:  # a path capacity too small to hold a vertex of this parity
        return points
    active = i < count - 1
    a = points[i - 1]
    b = points[i + 1]
    v = points[i]
    la, lb = _norm(a - v), _norm(b - v)
    g = (a - v) / jnp.maximum(la, 1e-12)[:, None] + (b - v) / jnp.maximum(lb, 1e-12)[:, None]
    h = jnp.minimum(la, lb)
    masks = jnp.asarray(_AXIS_MASKS)  # (7, 3)
    scale = 2.0 ** -jnp.arange(steps, dtype=jnp.float32)  # (S,)
    moves = (
        masks[None, :, None, :]
        * g[:, None, None, :]
        * (h[:, None, None, None] * scale[None, None, :, None])
    )  # (M, 7, S, 3)
    cand = (v[:, None, None, :] + moves).reshape(m, -1, _DIM)
    # Sliding along an incident edge keeps that edge free (a sub-segment) and pivots the other one
    # about whatever it wraps: the move that pulls a bend into a corner.
    toward = jnp.stack([a - v, b - v], axis=1)  # (M, 2, 3)
    slide = v[:, None, None, :] + toward[:, :, None, :] * scale[None, None, :, None]
    cand = jnp.concatenate([cand, slide.reshape(m, -1, _DIM)], axis=1)
    ab = b - a
    t = jnp.clip(
        jnp.sum((v - a) * ab, axis=1) / jnp.maximum(jnp.sum(ab * ab, axis=1), 1e-12), 0.0, 1.0
    )
    chord = a + t[:, None] * ab
    cand = jnp.concatenate([cand, chord[:, None, :]], axis=1)  # (M, C, 3)
    c = cand.shape[1]
    a_rep = jnp.broadcast_to(a[:, None, :], cand.shape).reshape(-1, _DIM)
    b_rep = jnp.broadcast_to(b[:, None, :], cand.shape).reshape(-1, _DIM)
    flat = cand.reshape(-1, _DIM)
    ok = geometry.segments_free(a_rep, flat, world) & geometry.segments_free(flat, b_rep, world)
    ok = ok.reshape(m, c)
    length = _norm(a[:, None, :] - cand) + _norm(cand - b[:, None, :])  # (M, C)
    length = jnp.where(ok, length, jnp.inf)
    pick = jnp.argmin(length, axis=1)
    best_len = jnp.take_along_axis(length, pick[:, None], axis=1)[:, 0]
    move = active & (best_len < la + lb)
    best = jnp.take_along_axis(cand, pick[:, None, None], axis=1)[:, 0]
    return points.at[i].set(jnp.where(move[:, None], best, v))


def tighten(path: Path, world: World, config: ShortenConfig = ShortenConfig()) -> Path:
    """Pull a path taut against the blocks: rounds of subdivide -> relax -> greedy shortcut.

    The taut optimum of a box world bends only on block edges (and faces' boundaries); relaxing
    each vertex along the blocks' faces and edges (`_relax_sweep`, red-black order) slides the bends
    to where they belong, subdivision gives the path spare vertices to form new bends, and the
    shortcut removes the ones left straight. Every accepted move keeps both adjacent segments free
    in `world` and shortens the path, so the result is free and never longer than the input.

    Args:
      path: capacity M (use a small M: the cost is M x candidates x blocks per sweep).
      world: the configuration space to stay in (inflate by `config.clearance` beforehand).

    Returns:
      Path of capacity M. Works under jit and vmap.
    """

    def relax(p: Path) -> Path:
        def cond(state):
            _, sweep, gain = state
            return (sweep < config.sweeps) & (gain > config.tol)

        def body(state):
            pts, sweep, _ = state
            before = path_length(Path(pts, p.count))
            pts = _relax_sweep(pts, p.count, world, 1, config.steps)
            pts = _relax_sweep(pts, p.count, world, 0, config.steps)
            return pts, sweep + 1, before - path_length(Path(pts, p.count))

        pts, _, _ = jax.lax.while_loop(cond, body, (p.points, jnp.int32(0), jnp.float32(jnp.inf)))
        return Path(pad_tail(pts, p.count), p.count)

    def round_(_, p: Path) -> Path:
        return shortcut(relax(_subdivide(p)), world)

    return jax.lax.fori_loop(0, config.rounds, round_, path)


def _tighten_fitting(cut: Path, world: World, config: ShortenConfig) -> Path:
    """`tighten` a shortcut path of capacity M >= config.capacity when it fits config.capacity."""
    cap = config.capacity
    small = Path(cut.points[:cap], jnp.minimum(cut.count, cap))
    taut = tighten(small, world, config)
    fits = cut.count <= cap
    points = cut.points.at[:cap].set(jnp.where(fits, taut.points, cut.points[:cap]))
    count = jnp.where(fits, taut.count, cut.count)
    return Path(pad_tail(points, count), count)


def shorten(path: Path, world: World, config: ShortenConfig = ShortenConfig()) -> Path:
    """Greedy shortcut, then `tighten` when the shortcut path fits `config.capacity` vertices.

    Args:
      path: capacity M >= config.capacity (a planner's path, M = N + 1).
      world: the configuration space to keep the new segments in (already inflated by
        `config.clearance`; see `clearance_world`).

    Returns:
      Path of capacity M, never longer than `path`. Works under jit and vmap.
    """
    return _tighten_fitting(shortcut(path, world), world, config)


def clearance_world(cspace: World, clearance: float) -> World:
    """The configuration space grown by `clearance` m (blocks grown, boundary shrunk)."""
    return inflate(cspace, half_extents=(0.0, 0.0, 0.0), margin=clearance)


def shorten_many(paths: Path, cspace: World, config: ShortenConfig = ShortenConfig()) -> Path:
    """Shorten K paths: every one shortcut, the `config.candidates` shortest then tightened.

    Tightening costs far more than shortcutting, and the shortcut length already ranks the
    homotopy classes well, so only the few shortest shortcut paths are tightened.

    Args:
      paths: Path with a leading (K,) axis, capacity M >= config.capacity.
      cspace: the configuration space the paths were planned in; the new segments stay in
        `clearance_world(cspace, config.clearance)`. A broad phase on it (cspace.grid) must
        reach config.clearance further (broadphase.inflate's extra_reach, as planning.solve
        builds it), since it serves the clearance world too.

    Returns:
      Path with a leading (K,) axis, capacity M, each never longer than its input. Works under jit.
    """
    # The broad phase of `cspace` stays exact for it when built with the clearance as reach
    # (planning.solve does so); clearance_world alone would drop it.
    tight = broadphase.attach(clearance_world(cspace, config.clearance), cspace.grid)
    cut = jax.vmap(shortcut, in_axes=(0, None))(paths, tight)
    num = min(config.candidates, paths.count.shape[0])
    _, top = jax.lax.top_k(-jax.vmap(path_length)(cut), num)
    taut = jax.vmap(_tighten_fitting, in_axes=(0, None, None))(
        jax.tree_util.tree_map(lambda x: x[top], cut), tight, config
    )
    return jax.tree_util.tree_map(lambda x, y: x.at[top].set(y), cut, taut)

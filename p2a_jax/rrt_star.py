"""Batched RRT* in R^3 with informed sampling, and path shortening to the taut optimum.

The planner is the report's (course_stack.md): RRT* with L2 edge cost, edges at most `eta` (1.5 m),
near radius min(gamma (log n / n)^(1/3), eta), choose-parent and rewire, and exact segment checks
(`geometry.segments_free`, no sampling along edges). Everything runs in one compiled loop over a
fixed-capacity tree (masks, no ragged arrays), so `plan_many` runs many planners at once with vmap.

Conventions: every `world` argument is a configuration space (`world.inflate(...)`): the planner
treats the robot as a point there. Positions are (.., 3) m, world frame, z up. Costs are path
lengths in m; `inf` means "no path".

Pipeline (host side, `solve`; its pure core is `make_solver`): validate start/goal -> plan_many
(K seeds) -> greedy shortcut of every planner's path -> the taut-path optimiser `tighten` on the
shortest few -> keep the shortest.

Tree invariants (checked by the tests against a Python walk of the parent chain): node 0 is the
start, `parent[i] < 0` only for the root and unused slots, every edge parent -> child is free and at
most `eta` long, and after every rewire `cost[i]` equals the length of i's parent chain: costs are
re-summed from the parent pointers (sweeps of cost[i] = cost[parent[i]] + edge[i] over the planners
whose rewired nodes have children; a rewired leaf's new cost is already exact), so a cost change
reaches every descendant in the same iteration.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax import budget, geometry
from p2a_jax.errors import InfeasibleProblem, PlanningFailed
from p2a_jax.world import ROBOT_HALF_EXTENTS, World, inflate

#: Dimension of the configuration space.
_DIM = 3
#: Volume of the unit ball in R^3.
_ZETA_3 = 4.0 / 3.0 * math.pi
#: Iterations whose random draws are made together (one threefry call for the whole batch).
_RNG_CHUNK = 32
#: A rewire must shorten a node's cost by more than this (m), so float noise never churns the tree.
_REWIRE_TOL = 1e-5
#: Axis subsets (x, y, z kept = 1) of the descent direction `tighten` tries: all axes, a face
#: (drop one axis: slide along an axis-aligned face), an edge (keep one axis: slide along it).
_AXIS_MASKS = np.array(
    [[1, 1, 1], [0, 1, 1], [1, 0, 1], [1, 1, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32
)


# ----------------------------------------------------------------------------- configuration


@dataclasses.dataclass(frozen=True)
class RRTStarConfig:
    """Static settings of one RRT* planner (hashable: changing one recompiles).

    Attributes:
      iterations: sampling iterations per planner.
      capacity: tree slots (nodes incl. the start); None means iterations + 1 (never full).
      eta: m, the longest edge (steering distance), and the cap on the near radius.
      gamma: m, near-radius constant; None means `rewire_factor` times the Karaman-Frazzoli bound
        (2 (1 + 1/d) mu(X_free) / zeta_d)^(1/d), with mu(X_free) estimated by Monte Carlo on the
        configuration space (`volume_samples` points).
      rewire_factor: > 1, margin over the bound (OMPL's default 1.1).
      goal_bias: probability of sampling the goal itself.
      max_neighbours: K, the most near nodes considered for choose-parent and rewire (the K nearest
        within the radius).
      informed: once a solution exists, sample the prolate hyperspheroid of points that could
        improve it (Gammell et al. 2014) whenever it is smaller than the boundary box.
      sample_attempts: candidates drawn per iteration to find a free sample (rejection); an
        iteration whose candidates are all in collision adds nothing.
      checkpoints: iteration counts (1-based) at which the best cost is recorded.
      stop_when_solved: end the loop as soon as any planner of the batch has a solution (to time
        the first solution).
      volume_samples: Monte Carlo samples for mu(X_free) when gamma is None.
      growth_stages: the tree arrays grow in up to this many doubling stages (none under 128
        slots), so early iterations scan only the slots in reach; each stage compiles its own copy
        of the loop body. 1 allocates every slot from the start. The result is the same.
    """

    iterations: int = 2000
    capacity: int | None = None
    eta: float = 1.5
    gamma: float | None = None
    rewire_factor: float = 1.1
    goal_bias: float = 0.05
    max_neighbours: int = 16
    informed: bool = True
    sample_attempts: int = 8
    checkpoints: tuple[int, ...] = ()
    stop_when_solved: bool = False
    volume_samples: int = 1 << 14
    growth_stages: int = 4

    @property
    def num_slots(self) -> int:
        return self.iterations + 1 if self.capacity is None else self.capacity


@dataclasses.dataclass(frozen=True)
class ShortenConfig:
    """Static settings of path shortening (`shorten`, `tighten`).

    Attributes:
      clearance: m, extra margin kept from every (inflated) block and the boundary while shortening,
        so rounding never makes the taut path touch; the optimum moves by about this much.
      capacity: most vertices of the path `tighten` works on (after the greedy shortcut); a longer
        shortcut path is returned without tightening.
      rounds: subdivide -> relax -> shortcut rounds.
      sweeps: most relaxation sweeps per round (each moves the odd, then the even vertices).
      steps: step lengths tried per direction, 2^0 ... 2^-(steps-1) of the shorter neighbour edge.
      tol: m, a sweep that shortens the path by less than this ends the round.
      candidates: in `make_solver`, how many of the K planners' paths (the shortest after the
        greedy shortcut) are tightened.
    """

    clearance: float = 1e-3
    capacity: int = 32
    rounds: int = 4
    sweeps: int = 48
    steps: int = 8
    tol: float = 1e-5
    candidates: int = 2


# ----------------------------------------------------------------------------- pytrees


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tree:
    """A fixed-capacity RRT* tree (N slots); slot 0 is the start.

    Attributes:
      positions: (N, 3) m, world frame; unused slots hold the start.
      parent: (N,) int32 index of each node's parent; -1 for the root and unused slots.
      cost: (N,) m, length of the parent chain from the start; inf in unused slots.
      valid: (N,) bool, which slots hold nodes.
      goal_edge: (N,) m, length of the node's free edge to the goal (<= eta), inf where none.
    """

    positions: jax.Array
    parent: jax.Array
    cost: jax.Array
    valid: jax.Array
    goal_edge: jax.Array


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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlanResult:
    """What one planner returns (add a leading planner axis under `plan_many`).

    Attributes:
      tree: the final tree (N slots).
      path: start -> goal through the tree, capacity N + 1 (empty when unsolved).
      cost: () m, its length; inf when unsolved.
      solved: () bool.
      first_solution_iteration: () int32, iterations run when the first solution appeared; -1 never.
      checkpoint_costs: (C,) m, best cost after each of `config.checkpoints` iterations (inf before
        the first solution).
      num_nodes: () int32 nodes in the tree.
      iterations: () int32 iterations run (fewer than configured only with stop_when_solved).
      gamma: () m, the near-radius constant used (the same for every planner on a world).
    """

    tree: Tree
    path: Path
    cost: jax.Array
    solved: jax.Array
    first_solution_iteration: jax.Array
    checkpoint_costs: jax.Array
    num_nodes: jax.Array
    iterations: jax.Array
    gamma: jax.Array


class ManyResult(NamedTuple):
    """Results of K planners run together.

    Attributes:
      results: PlanResult with a leading (K,) axis on every field.
      best: () int32 index of the planner with the lowest cost (0 when none solved).
      best_cost: () m, its cost (inf when none solved).
    """

    results: PlanResult
    best: jax.Array
    best_cost: jax.Array


class Solved(NamedTuple):
    """K planners followed by shortening (the output of `make_solver`'s function).

    Attributes:
      many: the planners' raw results.
      paths: Path with a leading (K,) axis, capacity N + 1: every planner's shortened path.
      costs: (K,) m, the shortened lengths (inf where unsolved).
      best: () int32 index of the shortest shortened path.
    """

    many: ManyResult
    paths: Path
    costs: jax.Array
    best: jax.Array


# ----------------------------------------------------------------------------- small helpers


def _norm(v: jax.Array) -> jax.Array:
    """(..., 3) -> (...) Euclidean norm."""
    return jnp.sqrt(jnp.sum(jnp.square(v), axis=-1))


def path_length(path: Path) -> jax.Array:
    """() m, the length of the first `count` points of `path`; inf when count == 0."""
    seg = _norm(path.points[1:] - path.points[:-1])
    used = jnp.arange(1, path.points.shape[0]) < path.count
    return jnp.where(path.count > 0, jnp.sum(jnp.where(used, seg, 0.0)), jnp.inf)


def _pad_tail(points: jax.Array, count: jax.Array) -> jax.Array:
    """(M, 3): repeat the last used point over the padding (keeps padding segments zero-length)."""
    idx = jnp.minimum(jnp.arange(points.shape[0]), jnp.maximum(count - 1, 0))
    return points[idx]


def near_radius(n, gamma, eta):
    """The RRT* near radius min(gamma (log n / n)^(1/3), eta), m, for a tree of n nodes."""
    n = jnp.maximum(jnp.asarray(n, jnp.float32), 1.0)
    return jnp.minimum(gamma * (jnp.log(n) / n) ** (1.0 / _DIM), eta)


def kf_gamma(world: World, key: jax.Array, num_samples: int = 1 << 14, factor: float = 1.1):
    """() m, `factor` times the Karaman-Frazzoli near-radius bound
    (2 (1 + 1/d) mu(X_free) / zeta_d)^(1/d) for d = 3, mu estimated by Monte Carlo.

    Args:
      world: the configuration space.
      key: PRNG key for the volume estimate.
    """
    fraction = geometry.free_volume_fraction(world, key, num_samples)
    size = jnp.maximum(world.boundary[3:] - world.boundary[:3], 0.0)
    mu = fraction * jnp.prod(size)
    return factor * (2.0 * (1.0 + 1.0 / _DIM) * mu / _ZETA_3) ** (1.0 / _DIM)


def _ball(key, num: int) -> jax.Array:
    """(num, 3) points uniform in the unit ball."""
    k1, k2 = jax.random.split(key)
    g = jax.random.normal(k1, (num, _DIM), jnp.float32)
    r = jax.random.uniform(k2, (num, 1), jnp.float32) ** (1.0 / _DIM)
    return g / jnp.maximum(_norm(g), 1e-12)[:, None] * r


def _informed_frame(start, goal):
    """(centre (3,), rot (3, 3), c_min ()) of the hyperspheroids with foci start and goal: rot
    takes e1 to the unit vector from start to goal. A Householder reflection does it; the ball is
    symmetric, so a reflection serves as well as the rotation of Gammell et al. and needs no SVD."""
    c_min = _norm(goal - start)
    a1 = (goal - start) / jnp.maximum(c_min, 1e-12)
    w = jnp.array([1.0, 0.0, 0.0], jnp.float32) - a1
    ww = jnp.sum(w * w)
    eye = jnp.eye(_DIM, dtype=jnp.float32)
    rot = jnp.where(ww > 1e-12, eye - 2.0 * jnp.outer(w, w) / jnp.maximum(ww, 1e-12), eye)
    return 0.5 * (start + goal), rot, c_min


def informed_samples(key, start, goal, c_best, num: int) -> jax.Array:
    """(num, 3) points uniform in the prolate hyperspheroid |x - start| + |x - goal| <= c_best.

    Args:
      start, goal: (3,) m, the foci.
      c_best: () m, the transverse diameter (the current best cost), >= |goal - start|.
    """
    centre, rot, c_min = _informed_frame(start, goal)
    r2 = 0.5 * jnp.sqrt(jnp.maximum(c_best * c_best - c_min * c_min, 0.0))
    radii = jnp.stack([0.5 * c_best, r2, r2])
    return centre[None, :] + (_ball(key, num) * radii[None, :]) @ rot.T


# ----------------------------------------------------------------------------- the planner


class _State(NamedTuple):
    """One planner's loop state (a leading (K,) axis in the batched loop)."""

    pos: jax.Array  # (3, N) m, component-first: distance scans never reduce over a size-3 axis
    parent: jax.Array  # (N,) int32
    cost: jax.Array  # (N,) m
    edge: jax.Array  # (N,) m, length of the edge to the parent
    goal_edge: jax.Array  # (N,) m
    children: jax.Array  # (N,) int32 number of children (a rewired leaf needs no propagation)
    num_nodes: jax.Array  # () int32
    best_cost: jax.Array  # () m
    first: jax.Array  # () int32
    checkpoint_costs: jax.Array  # (C,) m
    key: jax.Array


class _Proposal(NamedTuple):
    """One planner's new sample before it joins the tree (n: the current stage's slots)."""

    x_new: jax.Array  # (3,) m, the steered sample
    sampled: jax.Array  # () bool, a free sample was drawn
    nearest: jax.Array  # () int32
    gap: jax.Array  # () m, |x_rand - x_nearest|
    d2_new: jax.Array  # (n,) m^2, squared distances of the slots to x_new
    in_ball: jax.Array  # (n,) bool, valid slots within the near radius of x_new


def _nearest(d2: jax.Array, index_bits: int) -> jax.Array:
    """Index of the smallest of (N,) non-negative squared distances (inf allowed).

    XLA's argmin is a variadic reduction and slow on CPU; this packs the index into the low
    `index_bits` mantissa bits of the (monotone) float bit pattern and takes one integer min. The
    result is a nearest node up to a relative 2^-(24 - index_bits) in squared distance, which is
    all RRT* needs. `index_bits` is fixed by the final capacity, so a tree that grows in stages
    picks the same nodes as one allocated at full size.
    """
    low = (1 << index_bits) - 1
    key = jax.lax.bitcast_convert_type(d2, jnp.int32) & jnp.int32(~low)
    return jnp.min(key | jnp.arange(d2.shape[0], dtype=jnp.int32)) & jnp.int32(low)


def _relax_costs(cost: jax.Array, edge: jax.Array, parent: jax.Array) -> jax.Array:
    """(B, N) costs after sweeping cost[i] = cost[parent[i]] + edge[i] until nothing changes.

    Nodes outside the rewired subtrees already hold exactly that value (it is how their cost was
    computed), so only the subtrees change and the loop ends after the tallest one's height + 1
    sweeps (about 16 for 16 planners on map3, measured). Each sweep is one gather, where pointer
    doubling needs two per round: measured 15.6 -> 10.9 us per iteration for one planner on map3,
    the same for 64.

    Args:
      cost: (B, N) m, exact except in the subtrees of rewired nodes; inf in unused slots.
      edge: (B, N) m; parent: (B, N) int32, -1 for the root and unused slots.
    """
    has_parent = parent >= 0
    up = jnp.maximum(parent, 0)

    def sweep(state):
        c, _ = state
        new = jnp.where(has_parent, jnp.take_along_axis(c, up, axis=-1) + edge, c)
        return new, jnp.any(new != c)

    return jax.lax.while_loop(lambda st: st[1], sweep, sweep((cost, None)))[0]


def _propagate_costs(cost, edge, parent, goal_edge, best, need, width: int):
    """Re-sum every parent chain in the planners where `need` is set.

    Only 13-21 % of planner iterations rewire a node that has children (measured on the course
    maps), so the planners that need it are gathered `width` at a time and only those run the
    sweeps: the work follows the planners that changed, not the batch size.

    Args:
      cost, edge, goal_edge: (K, N) m; parent: (K, N) int32; best: (K,) m, the best cost + goal
        edge; need: (K,) bool.

    Returns:
      (cost (K, N), best (K,)) with the re-summed planners' costs and best costs replaced.
    """
    k = cost.shape[0]

    def cond(state):
        return jnp.any(state[2])

    def body(state):
        cost, best, need = state
        rows = jnp.nonzero(need, size=width, fill_value=k)[0]  # k: padding, dropped below
        take = jnp.minimum(rows, k - 1)
        sub = _relax_costs(cost[take], edge[take], parent[take])
        sub_best = jnp.min(sub + goal_edge[take], axis=-1)
        return (
            cost.at[rows].set(sub, mode="drop"),
            best.at[rows].set(sub_best, mode="drop"),
            need.at[rows].set(False, mode="drop"),
        )

    cost, best, _ = jax.lax.while_loop(cond, body, (cost, best, need))
    return cost, best


def _stage_capacities(n_slots: int, stages: int) -> tuple[int, ...]:
    """Slot counts of the growth stages: doubling up to `n_slots`, none below 128."""
    caps = [n_slots]
    while len(caps) < stages and caps[0] // 2 >= 128:
        caps.insert(0, -(-caps[0] // 2))
    return tuple(caps)


def make_planner(config: RRTStarConfig, mesh=None):
    """Build the RRT* planner for `config`.

    Args:
      config: the static settings.
      mesh: optional one-axis mesh (`devices.make_mesh`): the K planners are split over its
        devices (padded to a multiple of their number), each device running its share's loop on
        its own core. Planner k's result is the same either way, except that `stop_when_solved`
        then stops each device's loop at its own first solution.

    Returns:
      plan_many(world, start, goal, keys) -> ManyResult, pure: K planners (one per key, keys (K,))
      advanced together in one compiled loop. world: the configuration space; start, goal: (3,) m,
      assumed free (`check_endpoints` says why not). Works under jit, and under vmap without a
      mesh.

    The loop runs over the batch rather than vmapping a loop per planner, so the iteration count is
    shared and the batch-level decisions below are taken once per iteration:
      - the tree arrays grow in stages (`config.growth_stages`, doubling): iteration i only scans
        the slots a tree of i + 2 nodes can use;
      - cost propagation runs only for the planners whose rewired nodes have children.
    The result does not depend on the stages (tests compare them).
    """
    n_slots = config.num_slots
    k_near = min(config.max_neighbours, n_slots)
    attempts = config.sample_attempts
    eta = float(config.eta)
    checkpoints = jnp.asarray(config.checkpoints or (config.iterations,), jnp.int32)
    index_bits = max(1, (n_slots - 1).bit_length())

    def sample(u, world, frame, goal, c_best):
        """A free sample (3,) and whether one was found, from one uniform draw u
        (attempts * 3 + 1,): `attempts` candidates in the boundary box, or (informed) in the
        hyperspheroid by rejection from the cube around the unit ball, mapped by `frame`; with
        probability goal_bias the goal."""
        to_goal = u[-1] < config.goal_bias
        u = u[:-1].reshape(attempts, _DIM)
        lo, hi = world.boundary[:3], world.boundary[3:]
        cand = lo[None, :] + u * (hi - lo)[None, :]
        ok = jnp.ones((attempts,), bool)
        if config.informed:
            centre, rot, c_min = frame
            c = jnp.where(jnp.isfinite(c_best), c_best, c_min)
            r2 = 0.5 * jnp.sqrt(jnp.maximum(c * c - c_min * c_min, 0.0))
            # (4/3) pi r1 r2^2 with r1 = c / 2
            ell_volume = _ZETA_3 * 0.5 * c * r2 * r2
            use_ell = jnp.isfinite(c_best) & (ell_volume < jnp.prod(hi - lo))
            q = 2.0 * u - 1.0
            radii = jnp.stack([0.5 * c, r2, r2])
            ell = centre[None, :] + (q * radii[None, :]) @ rot.T
            cand = jnp.where(use_ell, ell, cand)
            ok = ~use_ell | (jnp.sum(q * q, axis=1) <= 1.0)
        free = geometry.points_free(cand, world) & ok
        x = cand[jnp.argmax(free)]
        return jnp.where(to_goal, goal, x), jnp.any(free) | to_goal

    def draws(key, i0):
        """(RNG_CHUNK, attempts * 3 + 1) uniforms of iterations i0, i0 + 1, ...: iteration i
        always draws from fold_in(key, i), however the loop is cut into chunks and stages."""
        its = i0 + jnp.arange(_RNG_CHUNK)
        return jax.vmap(
            lambda i: jax.random.uniform(jax.random.fold_in(key, i), (attempts * _DIM + 1,))
        )(its)

    def propose(world, frame, goal, gamma, u, s: _State) -> _Proposal:
        """Sample, find the nearest node, steer, and mark the near ball."""
        valid = jnp.arange(s.parent.shape[0]) < s.num_nodes
        x_rand, sampled = sample(u, world, frame, goal, s.best_cost)
        d2 = sum(jnp.square(s.pos[k] - x_rand[k]) for k in range(_DIM))
        nearest = _nearest(jnp.where(valid, d2, jnp.inf), index_bits)
        x_near = s.pos[:, nearest]
        gap = jnp.sqrt(d2[nearest])
        x_new = x_near + (x_rand - x_near) * jnp.minimum(1.0, eta / jnp.maximum(gap, 1e-12))
        radius = near_radius(s.num_nodes + 1, gamma, eta)
        d2_new = sum(jnp.square(s.pos[k] - x_new[k]) for k in range(_DIM))
        in_ball = valid & (d2_new <= radius * radius)
        return _Proposal(x_new, sampled, nearest, gap, d2_new, in_ball)

    def near_in_ball(p: _Proposal):
        """The K nearest in-ball slots (K,) and which of them are real."""
        score, idx = jax.lax.top_k(jnp.where(p.in_ball, -p.d2_new, -jnp.inf), k_near)
        return idx, score > -jnp.inf

    def extend(world, goal, s: _State, p: _Proposal, near, near_ok):
        """Choose a parent, add the node, rewire. Returns the state (costs of the rewired
        nodes' descendants not yet updated) and whether a rewired node has descendants.

        Every read of the old slot arrays comes before the writes and each array is written by
        one scatter: XLA then updates the loop state in place instead of copying it."""
        n = s.parent.shape[0]
        x_new = p.x_new
        cand = jnp.concatenate([near, p.nearest[None]])
        cand_ok = jnp.concatenate([near_ok, jnp.ones((1,), bool)])
        cand_cost = s.cost[cand]
        near_parent = s.parent[near]
        near_children = s.children[near]
        near_goal_edge = s.goal_edge[near]
        # One exact check for every candidate edge and the goal edge.
        ends_a = jnp.concatenate([s.pos[:, cand].T, goal[None, :]])
        ends_b = jnp.broadcast_to(x_new[None, :], ends_a.shape)
        free = geometry.segments_free(ends_a, ends_b, world)
        cand_len = jnp.sqrt(p.d2_new[cand])
        cand_free = free[:-1] & cand_ok & (cand_len <= eta)

        # Choose parent.
        via = jnp.where(cand_free, cand_cost + cand_len, jnp.inf)
        pick = jnp.argmin(via)
        parent_new = cand[pick]
        cost_new = via[pick]
        idx = s.num_nodes
        add = p.sampled & jnp.isfinite(cost_new) & (idx < n_slots) & (p.gap > 1e-6)

        d_goal = _norm(goal - x_new)
        goal_new = jnp.where(free[-1] & (d_goal <= eta), d_goal, jnp.inf)

        # Rewire: near nodes that are cheaper through the new node.
        near_len = cand_len[:-1]
        new_near_cost = cost_new + near_len
        rewire = add & cand_free[:-1] & (new_near_cost < cand_cost[:-1] - _REWIRE_TOL)

        # The new node (slot `at`) and the rewired near nodes, written together; out-of-range
        # indices (n) are dropped.
        at = jnp.where(add, idx, n)
        slots = jnp.concatenate([at[None], jnp.where(rewire, near, n)])
        pos = s.pos.at[:, at].set(x_new, mode="drop")
        goal_edge = s.goal_edge.at[at].set(goal_new, mode="drop")
        parent = s.parent.at[slots].set(
            jnp.concatenate([parent_new[None], jnp.broadcast_to(idx, near.shape)]).astype(
                jnp.int32
            ),
            mode="drop",
        )
        edge = s.edge.at[slots].set(jnp.concatenate([cand_len[pick][None], near_len]), mode="drop")
        cost = s.cost.at[slots].set(jnp.concatenate([cost_new[None], new_near_cost]), mode="drop")
        # Child counts: +1 for the new node's parent, -1 for each rewired node's old parent, and
        # the rewired nodes for the new node.
        counted = jnp.concatenate([
            jnp.where(add, parent_new, n)[None], jnp.where(rewire, near_parent, n), at[None]
        ])
        counts = jnp.concatenate([
            jnp.ones((1,), jnp.int32), -jnp.ones(near.shape, jnp.int32),
            jnp.sum(rewire).astype(jnp.int32)[None],
        ])
        children = s.children.at[counted].add(counts, mode="drop")
        # A rewired leaf has its exact cost already; only subtrees need the propagation.
        propagate = jnp.any(rewire & (near_children > 0))
        # Costs only fall, so the best total can only move to a node whose cost changed here;
        # descendants of rewired nodes are covered by the propagation.
        best_cost = jnp.minimum(
            jnp.minimum(s.best_cost, jnp.where(add, cost_new + goal_new, jnp.inf)),
            jnp.min(jnp.where(rewire, new_near_cost + near_goal_edge, jnp.inf)),
        )
        state = s._replace(
            pos=pos, parent=parent, cost=cost, edge=edge, goal_edge=goal_edge,
            children=children, num_nodes=s.num_nodes + add.astype(jnp.int32),
            best_cost=best_cost,
        )
        return state, propagate

    def record(i, s: _State) -> _State:
        first = jnp.where((s.first < 0) & jnp.isfinite(s.best_cost), i + 1, s.first)
        checkpoint_costs = jnp.where(checkpoints == i + 1, s.best_cost, s.checkpoint_costs)
        return s._replace(first=first, checkpoint_costs=checkpoint_costs)

    def init(world, start, goal, key, n: int):
        d_goal = _norm(goal - start)
        root_goal = geometry.segments_free(start[None, :], goal[None, :], world)[0]
        goal_edge0 = jnp.where(root_goal & (d_goal <= eta), d_goal, jnp.inf)
        inf = jnp.float32(jnp.inf)
        state = _State(
            pos=jnp.broadcast_to(start[:, None], (_DIM, n)),
            parent=jnp.full((n,), -1, jnp.int32),
            cost=jnp.full((n,), inf).at[0].set(0.0),
            edge=jnp.zeros((n,), jnp.float32),
            goal_edge=jnp.full((n,), inf).at[0].set(goal_edge0),
            children=jnp.zeros((n,), jnp.int32),
            num_nodes=jnp.int32(1),
            best_cost=goal_edge0,
            first=jnp.where(jnp.isfinite(goal_edge0), 0, -1).astype(jnp.int32),
            checkpoint_costs=jnp.full(checkpoints.shape, inf),
            key=key,
        )
        return state

    def grow_slots(s: _State, start, n: int) -> _State:
        """The batched state with its (K, .., N) slot arrays padded to n slots (empty slots)."""
        extra = n - s.parent.shape[-1]
        if extra == 0:
            return s

        def pad(x, value):
            return jnp.concatenate([x, jnp.full(x.shape[:-1] + (extra,), value, x.dtype)], -1)

        pos_pad = jnp.broadcast_to(start[None, :, None], s.pos.shape[:2] + (extra,))
        return s._replace(
            pos=jnp.concatenate([s.pos, pos_pad], -1), parent=pad(s.parent, -1),
            cost=pad(s.cost, jnp.inf), edge=pad(s.edge, 0.0), goal_edge=pad(s.goal_edge, jnp.inf),
            children=pad(s.children, 0),
        )

    def finish(s: _State, gamma, goal, iterations) -> PlanResult:
        tree = Tree(s.pos.T, s.parent, s.cost, jnp.arange(n_slots) < s.num_nodes, s.goal_edge)
        return PlanResult(
            tree=tree,
            path=extract_path(tree, goal),
            cost=s.best_cost,
            solved=jnp.isfinite(s.best_cost),
            first_solution_iteration=s.first,
            checkpoint_costs=s.checkpoint_costs,
            num_nodes=s.num_nodes,
            iterations=iterations,
            gamma=gamma,
        )

    def plan_local(world: World, start, goal, keys) -> PlanResult:
        start = jnp.asarray(start, jnp.float32)
        goal = jnp.asarray(goal, jnp.float32)
        capacities = _stage_capacities(n_slots, config.growth_stages)
        state = jax.vmap(init, in_axes=(None, None, None, 0, None))(
            world, start, goal, keys, capacities[0]
        )
        if config.gamma is None:
            # A property of the world, not of a planner: one estimate with a fixed key serves all
            # planners (and plan == plan_many[k] exactly).
            gamma = kf_gamma(world, jax.random.key(0), config.volume_samples, config.rewire_factor)
        else:
            gamma = jnp.float32(config.gamma)
        frame = _informed_frame(start, goal)
        num_planners = keys.shape[0]
        propagate_width = max(1, -(-num_planners // 4))

        def step(i, s, u):
            p = jax.vmap(propose, in_axes=(None, None, None, None, 0, 0))(
                world, frame, goal, gamma, u, s
            )
            near_idx, near_ok = jax.vmap(near_in_ball)(p)
            s, propagate = jax.vmap(extend, in_axes=(None, None, 0, 0, 0, 0))(
                world, goal, s, p, near_idx, near_ok
            )
            cost, best = _propagate_costs(
                s.cost, s.edge, s.parent, s.goal_edge, s.best_cost, propagate, propagate_width
            )
            s = s._replace(cost=cost, best_cost=best)
            return jax.vmap(record, in_axes=(None, 0))(i, s)

        def running(i, s, stop):
            more = i < stop
            if config.stop_when_solved:
                more &= ~jnp.any(jnp.isfinite(s.best_cost))
            return more

        def run_stage(i, s, stop):
            """Iterations i .. stop - 1; the random draws come RNG_CHUNK iterations at a time (one
            batched threefry call instead of one small one per iteration)."""

            def chunk(carry):
                i0, s = carry
                u = jax.vmap(draws, in_axes=(0, None))(s.key, i0)  # (K, RNG_CHUNK, .)
                end = jnp.minimum(i0 + _RNG_CHUNK, stop)
                return jax.lax.while_loop(
                    lambda c: running(c[0], c[1], end),
                    lambda c: (c[0] + 1, step(c[0], c[1], u[:, c[0] - i0])),
                    (i0, s),
                )

            return jax.lax.while_loop(lambda c: running(c[0], c[1], stop), chunk, (i, s))

        i = jnp.int32(0)
        for n in capacities:
            # Iteration i adds node i + 1 at most, so a stage of n slots serves i < n - 1.
            stop = config.iterations if n == n_slots else min(n - 1, config.iterations)
            i, state = run_stage(i, grow_slots(state, start, n), stop)
        return jax.vmap(finish, in_axes=(0, None, None, None))(state, gamma, goal, i)

    def plan_many(world: World, start, goal, keys) -> ManyResult:
        if mesh is None or mesh.devices.size == 1:
            results = plan_local(world, start, goal, keys)
        else:
            num, devices = keys.shape[0], mesh.devices.size
            padded = jnp.concatenate([keys, keys[: (-num) % devices]])
            spec = jax.sharding.PartitionSpec(mesh.axis_names[0])
            replicated = jax.sharding.PartitionSpec()
            # Each device's loop carries only its own planners: no collectives inside.
            results = jax.shard_map(
                plan_local, mesh=mesh, in_specs=(replicated, replicated, replicated, spec),
                out_specs=spec, check_vma=False,
            )(world, start, goal, padded)
            results = jax.tree_util.tree_map(lambda x: x[:num], results)
        best = jnp.argmin(results.cost).astype(jnp.int32)
        return ManyResult(results, best, results.cost[best])

    return plan_many


def extract_path(tree: Tree, goal) -> Path:
    """The start -> goal path through the node with the lowest cost + goal edge.

    Args:
      tree: N slots.
      goal: (3,) m.

    Returns:
      Path of capacity N + 1 (count 0 when no node reaches the goal). Works under jit and vmap.
    """
    n = tree.positions.shape[0]
    goal = jnp.asarray(goal, jnp.float32)
    total = jnp.where(tree.valid, tree.cost + tree.goal_edge, jnp.inf)
    best = jnp.argmin(total)
    solved = jnp.isfinite(total[best])

    def cond(state):
        node, depth, _ = state
        return (node >= 0) & (depth < n)

    def body(state):
        node, depth, chain = state
        return tree.parent[node], depth + 1, chain.at[depth].set(node)

    _, depth, chain = jax.lax.while_loop(
        cond, body, (best.astype(jnp.int32), jnp.int32(0), jnp.zeros((n,), jnp.int32))
    )
    # chain[0] is the best node, chain[depth - 1] the root; reverse and append the goal.
    j = jnp.arange(n + 1)
    nodes = chain[jnp.clip(depth - 1 - j, 0, n - 1)]
    with_goal = tree.goal_edge[best] > 0
    count = jnp.where(solved, depth + with_goal.astype(jnp.int32), 0)
    points = jnp.where((j < depth)[:, None], tree.positions[nodes], goal[None, :])
    return Path(_pad_tail(points, count), count.astype(jnp.int32))


def plan(world: World, start, goal, key, config: RRTStarConfig = RRTStarConfig()) -> PlanResult:
    """One RRT* planner (`plan_many` with a single key). Works under jit and vmap (the config is
    static).

    Args:
      world: the configuration space (`world.inflate(...)`).
      start, goal: (3,) m, world frame; assumed free (see `check_endpoints`).
      key: PRNG key.
    """
    many = make_planner(config)(world, start, goal, jnp.asarray(key)[None])
    return jax.tree_util.tree_map(lambda x: x[0], many.results)


def plan_many(world: World, start, goal, keys, config: RRTStarConfig = RRTStarConfig()):
    """K independent planners, one per key, advanced together in one compiled loop.

    Planner k's result equals `plan(world, start, goal, keys[k], config)`.

    Args:
      world: the configuration space.
      start, goal: (3,) m.
      keys: (K,) PRNG keys.

    Returns:
      ManyResult: every planner's PlanResult (leading axis K) and the index and cost of the best.
    """
    return make_planner(config)(world, start, goal, keys)


# ----------------------------------------------------------------------------- shortening


def shortcut(path: Path, world: World) -> Path:
    """Greedy shortcut: from each kept point jump to the farthest later point in straight sight.

    Every new segment is checked exactly (`segments_free`); where even the next point is not in
    sight in `world` (a path planned in a less inflated world) the original segment is kept, so the
    result never leaves the original path's free space. Never longer than the input (triangle
    inequality).

    Args:
      path: capacity M.
      world: the configuration space to keep the new segments in.

    Returns:
      Path of capacity M. Works under jit and vmap.
    """
    points, count = path.points, path.count
    m = points.shape[0]
    j_all = jnp.arange(m)

    def cond(state):
        i, _, k = state
        return (i < count - 1) & (k < m)

    def body(state):
        i, out, k = state
        a = jnp.broadcast_to(points[i][None, :], points.shape)
        seen = geometry.segments_free(a, points, world) & (j_all > i) & (j_all < count)
        j = jnp.maximum(jnp.max(jnp.where(seen, j_all, -1)), i + 1)
        return j, out.at[k].set(points[j]), k + 1

    out0 = points.at[0].set(points[0])
    _, out, k = jax.lax.while_loop(cond, body, (jnp.int32(0), out0, jnp.int32(1)))
    new_count = jnp.where(count > 0, k, 0).astype(jnp.int32)
    return Path(_pad_tail(out, new_count), new_count)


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
    return Path(_pad_tail(out, new_count), new_count)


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
    moves = masks[None, :, None, :] * g[:, None, None, :] * (
        h[:, None, None, None] * scale[None, None, :, None]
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
        return Path(_pad_tail(pts, p.count), p.count)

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
    return Path(_pad_tail(points, count), count)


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


def make_solver(
    config: RRTStarConfig = RRTStarConfig(), shorten_config=ShortenConfig(), mesh=None
):
    """Build the whole planning step: K planners, every path shortened, the shortest kept.

    `mesh` splits the planners over devices (`make_planner`).

    Returns:
      solve(cspace, start, goal, keys) -> Solved, pure; cspace: the configuration space, keys: (K,).
      Every path is shortcut, the `shorten_config.candidates` shortest are tightened, all in
      `clearance_world(cspace, shorten_config.clearance)`. Works under jit.
    """
    planner = make_planner(config, mesh)

    def solve(cspace: World, start, goal, keys) -> Solved:
        many = planner(cspace, start, goal, keys)
        tight = clearance_world(cspace, shorten_config.clearance)
        cut = jax.vmap(shortcut, in_axes=(0, None))(many.results.path, tight)
        # Tighten only the few shortest shortcut paths: tightening costs far more than
        # shortcutting, and the shortcut length already ranks the homotopy classes well.
        num = min(shorten_config.candidates, keys.shape[0])
        _, top = jax.lax.top_k(-jax.vmap(path_length)(cut), num)
        taut = jax.vmap(_tighten_fitting, in_axes=(0, None, None))(
            jax.tree_util.tree_map(lambda x: x[top], cut), tight, shorten_config
        )
        paths = jax.tree_util.tree_map(lambda x, y: x.at[top].set(y), cut, taut)
        costs = jax.vmap(path_length)(paths)
        return Solved(many, paths, costs, jnp.argmin(costs).astype(jnp.int32))

    return solve


# ----------------------------------------------------------------------------- host side


def _planner_mesh(planners: int):
    """All devices when there are several and more than one planner, else None (one device)."""
    from p2a_jax.devices import make_mesh

    return make_mesh() if planners > 1 and len(jax.devices()) > 1 else None


def _fmt_point(p) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


#: One solver function per configuration, so repeated `solve` calls (several problems, margin
#: retries) reuse its compiled executable instead of tracing a fresh closure each time.
_shared_solver = functools.lru_cache(maxsize=16)(make_solver)


#: m, a start and goal closer than this are one point (nothing to plan or fly).
SAME_POINT = 1e-3


def check_endpoints(
    world: World, start, goal, half_extents=ROBOT_HALF_EXTENTS, margin: float = 0.0
) -> None:
    """Refuse a start or goal where the robot cuboid is not in free space. Host side (raises).

    Args:
      world: the obstacle world (not inflated).
      start, goal: (3,) m, world frame.
      half_extents: (3,) m, the robot's half size; margin: m, extra clearance (as in `inflate`).

    Raises:
      InfeasibleProblem: naming which point, why (too close to which boundary face, or the robot
        overlapping which block) and how far to move it; or when start and goal are one point
        (closer than SAME_POINT), or the boundary leaves the robot no room at this margin.
    """
    cspace = inflate(world, half_extents, margin)
    lo, hi = np.asarray(cspace.boundary[:3]), np.asarray(cspace.boundary[3:])
    raw_lo, raw_hi = np.asarray(world.boundary[:3]), np.asarray(world.boundary[3:])
    need = np.asarray(half_extents, np.float64) + margin
    blocks = np.asarray(cspace.blocks, np.float64)
    for k, axis in enumerate("xyz"):
        if not lo[k] < hi[k]:
            raise InfeasibleProblem(
                f"the map has no room for the robot in {axis}: its boundary spans "
                f"{raw_hi[k] - raw_lo[k]:g} m, the robot needs more than {2 * need[k]:g} m "
                f"(its size plus twice the margin {margin:g} m); use a smaller margin or map"
            )
    ends = [np.asarray(p, np.float64).reshape(-1) for p in (start, goal)]
    for name, p in zip(("start", "goal"), ends, strict=True):
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InfeasibleProblem(f"{name} {p.tolist()} must be 3 finite numbers x y z in m")
    if np.linalg.norm(ends[1] - ends[0]) < SAME_POINT:
        raise InfeasibleProblem(
            f"start and goal are the same point {_fmt_point(ends[0])}; there is nothing to plan: "
            "give a goal elsewhere"
        )
    for name, p in zip(("start", "goal"), ends, strict=True):
        free = bool(geometry.points_free(jnp.asarray(p, jnp.float32)[None, :], cspace)[0])
        if free:
            continue
        where = f"{name} {_fmt_point(p)}"
        for k, axis in enumerate("xyz"):
            for side, gap in (("min", p[k] - raw_lo[k]), ("max", raw_hi[k] - p[k])):
                if gap <= need[k]:
                    detail = (
                        f"is outside the boundary in {axis}" if gap < 0
                        else f"is {gap:.3g} m from the boundary's {axis}{side} face"
                    )
                    raise InfeasibleProblem(
                        f"{where} {detail}; the robot needs more than {need[k]:g} m in {axis}: "
                        f"keep {axis} in ({lo[k]:g}, {hi[k]:g})"
                    )
        inside = np.all((p[None, :] >= blocks[:, :3]) & (p[None, :] <= blocks[:, 3:]), axis=1)
        for b in np.flatnonzero(inside):
            raw = np.asarray(world.blocks[b])
            # The shortest move out of the grown block, along one axis.
            exits = np.concatenate([p - blocks[b, :3], blocks[b, 3:] - p])
            j = int(np.argmin(exits))
            sign = "-" if j < 3 else "+"
            raise InfeasibleProblem(
                f"{where} puts the robot ({2 * need[0]:g} x {2 * need[1]:g} x {2 * need[2]:g} m) "
                f"into block {b} [{', '.join(f'{v:g}' for v in raw)}]; move it more than "
                f"{exits[j]:.3g} m in {sign}{'xyz'[j % 3]}"
            )
        raise InfeasibleProblem(f"{where} is not in free space for the robot; move it")


@dataclasses.dataclass(frozen=True)
class Solution:
    """What `solve` returns: host-side numpy arrays and timings.

    Attributes:
      path: (P, 3) m, the shortened path, start first, goal last.
      cost: m, its length.
      raw_path: (R, 3) m, the best planner's RRT* path before shortening.
      raw_cost: m, its length.
      planner: index of the planner whose path was kept.
      planning_time_s: s, all planners plus shortening, excluding compilation.
      compile_time_s: s, one-time compilation (near 0 with a warm persistent cache).
      solved_planners: how many of the K planners found a path.
      first_solution_iteration: iterations the kept planner needed for its first solution.
      tree: the kept planner's Tree (numpy arrays).
      output: the raw device output (Solved), for further analysis.
    """

    path: np.ndarray
    cost: float
    raw_path: np.ndarray
    raw_cost: float
    planner: int
    planning_time_s: float
    compile_time_s: float
    solved_planners: int
    first_solution_iteration: int
    tree: Tree
    output: Solved


def _used(path_points, count) -> np.ndarray:
    return np.asarray(path_points)[: int(count)].astype(np.float64)


def solve(
    world: World,
    start,
    goal,
    key,
    planners: int = 8,
    config: RRTStarConfig = RRTStarConfig(),
    shorten_config: ShortenConfig = ShortenConfig(),
    half_extents=ROBOT_HALF_EXTENTS,
    margin: float = 0.0,
) -> Solution:
    """Plan for the robot cuboid: validate, run `planners` RRT* planners, shorten, keep the best.

    Host side, not jit-able: it validates the input and raises, and times compilation apart from
    planning (`make_solver` is the pure, jit-able core).

    Args:
      world: the obstacle world (inflated here by half_extents + margin).
      start, goal: (3,) m, world frame.
      key: PRNG key; planner k uses split(key, planners)[k].

    Raises:
      InfeasibleProblem: start or goal not in free space.
      PlanningFailed: no planner found a path.
    """
    from p2a_jax.timing import compile_timed, run_timed

    budget.check_planning(planners, config.num_slots - 1)
    check_endpoints(world, start, goal, half_extents, margin)
    cspace = inflate(world, half_extents, margin)
    start = jnp.asarray(start, jnp.float32)
    goal = jnp.asarray(goal, jnp.float32)
    keys = jax.random.split(key, planners)
    solver = _shared_solver(config, shorten_config, _planner_mesh(planners))
    compiled, compile_s = compile_timed(solver, cspace, start, goal, keys)
    out, run_s = run_timed(compiled, cspace, start, goal, keys)
    results = out.many.results
    solved = np.asarray(results.solved)
    if not solved.any():
        raise PlanningFailed(
            f"no path from {_fmt_point(start)} to {_fmt_point(goal)} within {planners} planners x "
            f"{config.iterations} iterations; give more iterations or planners, or a smaller "
            "margin (or check that the goal is not enclosed)"
        )
    best = int(out.best)
    pick = jax.tree_util.tree_map(lambda x: np.asarray(x[best]), results)
    return Solution(
        path=_used(out.paths.points[best], out.paths.count[best]),
        cost=float(out.costs[best]),
        raw_path=_used(pick.path.points, pick.path.count),
        raw_cost=float(pick.cost),
        planner=best,
        planning_time_s=run_s,
        compile_time_s=compile_s,
        solved_planners=int(solved.sum()),
        first_solution_iteration=int(pick.first_solution_iteration),
        tree=pick.tree,
        output=out,
    )

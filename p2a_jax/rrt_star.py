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
recomputed from the parent pointers by pointer doubling (log2(depth) rounds) whenever a rewired node
has children (a rewired leaf's new cost is already exact), so a cost change reaches every
descendant in the same iteration.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax import geometry
from p2a_jax.errors import InfeasibleProblem, PlanningFailed
from p2a_jax.world import ROBOT_HALF_EXTENTS, World, inflate

#: Dimension of the configuration space.
_DIM = 3
#: Volume of the unit ball in R^3.
_ZETA_3 = 4.0 / 3.0 * math.pi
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


def _nearest(d2: jax.Array) -> jax.Array:
    """Index of the smallest of (N,) non-negative squared distances (inf allowed).

    XLA's argmin is a variadic reduction and slow on CPU; this packs the index into the low
    mantissa bits of the (monotone) float bit pattern and takes one integer min. The result is a
    nearest node up to a relative 2^-(24 - log2 N) in squared distance, which is all RRT* needs.
    """
    n = d2.shape[0]
    bits = max(1, (n - 1).bit_length())
    low = (1 << bits) - 1
    key = jax.lax.bitcast_convert_type(d2, jnp.int32) & jnp.int32(~low)
    return jnp.min(key | jnp.arange(n, dtype=jnp.int32)) & jnp.int32(low)


def _chain_costs(edge: jax.Array, parent: jax.Array) -> jax.Array:
    """(..., N) length of every node's parent chain, by pointer doubling (ceil(log2 depth) rounds).

    Args:
      edge: (..., N) m, length of the edge to the parent (0 for the root and unused slots).
      parent: (..., N) int32, -1 for the root and unused slots.
    """
    batch = edge.shape[:-1]
    n = edge.shape[-1]
    flat_e = edge.reshape(-1, n)
    flat_p = parent.reshape(-1, n)
    # Gather from the flattened batch with global indices: one plain 1-D gather per round.
    offset = (jnp.arange(flat_e.shape[0], dtype=jnp.int32) * n)[:, None]

    def cond(state):
        _, ptr = state
        return jnp.any(ptr >= 0)

    def body(state):
        acc, ptr = state
        up = ptr >= 0
        idx = (jnp.maximum(ptr, 0) + offset).reshape(-1)
        acc_up = jnp.take(acc.reshape(-1), idx, mode="clip").reshape(acc.shape)
        ptr_up = jnp.take(ptr.reshape(-1), idx, mode="clip").reshape(ptr.shape)
        return jnp.where(up, acc + acc_up, acc), jnp.where(up, ptr_up, -1)

    acc, _ = jax.lax.while_loop(cond, body, (flat_e, flat_p))
    return acc.reshape(batch + (n,))


def make_planner(config: RRTStarConfig):
    """Build the RRT* planner for `config`.

    Returns:
      plan_many(world, start, goal, keys) -> ManyResult, pure: K planners (one per key, keys (K,))
      advanced together in one compiled loop. world: the configuration space; start, goal: (3,) m,
      assumed free (`check_endpoints` says why not). Works under jit and vmap.

    The loop runs over the batch rather than vmapping a loop per planner, so the iteration count is
    shared (no per-planner predication of the whole state) and the cost propagation after rewiring
    runs once for the batch.
    """
    n_slots = config.num_slots
    k_near = min(config.max_neighbours, n_slots)
    attempts = config.sample_attempts
    eta = float(config.eta)
    checkpoints = jnp.asarray(config.checkpoints or (config.iterations,), jnp.int32)

    def sample(key, world, frame, goal, c_best):
        """A free sample (3,) and whether one was found, from one uniform draw: `attempts`
        candidates in the boundary box, or (informed) in the hyperspheroid by rejection from the
        cube around the unit ball, mapped by `frame`; with probability goal_bias the goal."""
        u = jax.random.uniform(key, (attempts * _DIM + 1,))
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

    def grow(world, frame, goal, gamma, i, s: _State):
        """Sample, steer, choose a parent, add, rewire. Returns the state (costs of the rewired
        nodes' descendants not yet updated) and whether a rewired node has descendants."""
        slots = jnp.arange(n_slots)
        valid = slots < s.num_nodes
        x_rand, sampled = sample(jax.random.fold_in(s.key, i), world, frame, goal, s.best_cost)

        # Nearest node and steering.
        d2 = sum(jnp.square(s.pos[k] - x_rand[k]) for k in range(_DIM))
        nearest = _nearest(jnp.where(valid, d2, jnp.inf))
        x_near = s.pos[:, nearest]
        gap = jnp.sqrt(d2[nearest])
        x_new = x_near + (x_rand - x_near) * jnp.minimum(1.0, eta / jnp.maximum(gap, 1e-12))

        # The K nearest nodes within the radius, plus the nearest node, as parent candidates.
        radius = near_radius(s.num_nodes + 1, gamma, eta)
        d2_new = sum(jnp.square(s.pos[k] - x_new[k]) for k in range(_DIM))
        in_ball = valid & (d2_new <= radius * radius)
        score, near = jax.lax.top_k(jnp.where(in_ball, -d2_new, -jnp.inf), k_near)
        near_ok = score > -jnp.inf
        cand = jnp.concatenate([near, nearest[None]])
        cand_ok = jnp.concatenate([near_ok, jnp.ones((1,), bool)])
        # One exact check for every candidate edge and the goal edge.
        ends_a = jnp.concatenate([s.pos[:, cand].T, goal[None, :]])
        ends_b = jnp.broadcast_to(x_new[None, :], ends_a.shape)
        free = geometry.segments_free(ends_a, ends_b, world)
        cand_len = jnp.sqrt(d2_new[cand])
        cand_free = free[:-1] & cand_ok & (cand_len <= eta)

        # Choose parent.
        via = jnp.where(cand_free, s.cost[cand] + cand_len, jnp.inf)
        pick = jnp.argmin(via)
        parent_new = cand[pick]
        cost_new = via[pick]
        idx = s.num_nodes
        add = sampled & jnp.isfinite(cost_new) & (idx < n_slots) & (gap > 1e-6)

        d_goal = _norm(goal - x_new)
        goal_new = jnp.where(free[-1] & (d_goal <= eta), d_goal, jnp.inf)

        at = jnp.where(add, idx, n_slots)  # out of range: dropped
        pos = s.pos.at[:, at].set(x_new, mode="drop")
        parent = s.parent.at[at].set(parent_new.astype(jnp.int32), mode="drop")
        edge = s.edge.at[at].set(cand_len[pick], mode="drop")
        cost = s.cost.at[at].set(cost_new, mode="drop")
        goal_edge = s.goal_edge.at[at].set(goal_new, mode="drop")
        children = s.children.at[jnp.where(add, parent_new, n_slots)].add(1, mode="drop")

        # Rewire: near nodes that are cheaper through the new node.
        near_len = cand_len[:-1]
        new_near_cost = cost_new + near_len
        rewire = add & cand_free[:-1] & (new_near_cost < s.cost[near] - _REWIRE_TOL)
        target = jnp.where(rewire, near, n_slots)
        old_parent = jnp.where(rewire, s.parent[near], n_slots)
        children = children.at[old_parent].add(-1, mode="drop")
        children = children.at[at].add(jnp.sum(rewire).astype(jnp.int32), mode="drop")
        parent = parent.at[target].set(idx.astype(jnp.int32), mode="drop")
        edge = edge.at[target].set(near_len, mode="drop")
        cost = cost.at[target].set(new_near_cost, mode="drop")
        # A rewired leaf has its exact cost already; only subtrees need the propagation.
        propagate = jnp.any(rewire & (s.children[near] > 0))
        state = s._replace(
            pos=pos, parent=parent, cost=cost, edge=edge, goal_edge=goal_edge,
            children=children, num_nodes=s.num_nodes + add.astype(jnp.int32),
        )
        return state, propagate

    def record(i, s: _State) -> _State:
        best_cost = jnp.min(s.cost + s.goal_edge)
        first = jnp.where((s.first < 0) & jnp.isfinite(best_cost), i + 1, s.first)
        checkpoint_costs = jnp.where(checkpoints == i + 1, best_cost, s.checkpoint_costs)
        return s._replace(best_cost=best_cost, first=first, checkpoint_costs=checkpoint_costs)

    def init(world, start, goal, key):
        d_goal = _norm(goal - start)
        root_goal = geometry.segments_free(start[None, :], goal[None, :], world)[0]
        goal_edge0 = jnp.where(root_goal & (d_goal <= eta), d_goal, jnp.inf)
        inf = jnp.float32(jnp.inf)
        state = _State(
            pos=jnp.broadcast_to(start[:, None], (_DIM, n_slots)),
            parent=jnp.full((n_slots,), -1, jnp.int32),
            cost=jnp.full((n_slots,), inf).at[0].set(0.0),
            edge=jnp.zeros((n_slots,), jnp.float32),
            goal_edge=jnp.full((n_slots,), inf).at[0].set(goal_edge0),
            children=jnp.zeros((n_slots,), jnp.int32),
            num_nodes=jnp.int32(1),
            best_cost=goal_edge0,
            first=jnp.where(jnp.isfinite(goal_edge0), 0, -1).astype(jnp.int32),
            checkpoint_costs=jnp.full(checkpoints.shape, inf),
            key=key,
        )
        return state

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

    def plan_many(world: World, start, goal, keys) -> ManyResult:
        start = jnp.asarray(start, jnp.float32)
        goal = jnp.asarray(goal, jnp.float32)
        state = jax.vmap(init, in_axes=(None, None, None, 0))(world, start, goal, keys)
        if config.gamma is None:
            # A property of the world, not of a planner: one estimate with a fixed key serves all
            # planners (and plan == plan_many[k] exactly).
            gamma = kf_gamma(world, jax.random.key(0), config.volume_samples, config.rewire_factor)
        else:
            gamma = jnp.float32(config.gamma)
        frame = _informed_frame(start, goal)
        batch_grow = jax.vmap(grow, in_axes=(None, None, None, None, None, 0))

        def cond(carry):
            i, s = carry
            more = i < config.iterations
            if config.stop_when_solved:
                more &= ~jnp.any(jnp.isfinite(s.best_cost))
            return more

        def body(carry):
            i, s = carry
            s, propagate = batch_grow(world, frame, goal, gamma, i, s)
            cost = jax.lax.cond(
                jnp.any(propagate),
                lambda: jnp.where(s.cost < jnp.inf, _chain_costs(s.edge, s.parent), jnp.inf),
                lambda: s.cost,
            )
            return i + 1, jax.vmap(record, in_axes=(None, 0))(i, s._replace(cost=cost))

        iterations, state = jax.lax.while_loop(cond, body, (jnp.int32(0), state))
        results = jax.vmap(finish, in_axes=(0, None, None, None))(state, gamma, goal, iterations)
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


def make_solver(config: RRTStarConfig = RRTStarConfig(), shorten_config=ShortenConfig()):
    """Build the whole planning step: K planners, every path shortened, the shortest kept.

    Returns:
      solve(cspace, start, goal, keys) -> Solved, pure; cspace: the configuration space, keys: (K,).
      Every path is shortcut, the `shorten_config.candidates` shortest are tightened, all in
      `clearance_world(cspace, shorten_config.clearance)`. Works under jit.
    """
    planner = make_planner(config)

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


def _fmt_point(p) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


#: One solver function per configuration, so repeated `solve` calls (several problems, margin
#: retries) reuse its compiled executable instead of tracing a fresh closure each time.
_shared_solver = functools.lru_cache(maxsize=16)(make_solver)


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
        overlapping which block) and how far to move it.
    """
    cspace = inflate(world, half_extents, margin)
    lo, hi = np.asarray(cspace.boundary[:3]), np.asarray(cspace.boundary[3:])
    raw_lo, raw_hi = np.asarray(world.boundary[:3]), np.asarray(world.boundary[3:])
    need = np.asarray(half_extents, np.float64) + margin
    blocks = np.asarray(cspace.blocks, np.float64)
    for name, p in (("start", start), ("goal", goal)):
        p = np.asarray(p, np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InfeasibleProblem(f"{name} {p.tolist()} must be 3 finite numbers x y z in m")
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

    check_endpoints(world, start, goal, half_extents, margin)
    cspace = inflate(world, half_extents, margin)
    start = jnp.asarray(start, jnp.float32)
    goal = jnp.asarray(goal, jnp.float32)
    keys = jax.random.split(key, planners)
    solver = _shared_solver(config, shorten_config)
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

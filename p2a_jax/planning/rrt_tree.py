"""The RRT* tree: the pytrees a planner returns (`Tree`, `PlanResult`, `ManyResult`, `Solved`),
the loop's state of a tree (`LoopState`: fixed capacity, masks, no ragged arrays), its start and
growth, and reading the result and path out of it (`finish`, `extract_path`).

Tree invariants (checked by the tests against a Python walk of the parent chain): node 0 is the
start, `parent[i] < 0` only for the root and unused slots, every edge parent -> child is free (and
at most `eta` long when the planner does not `connect`), and `cost[i]` equals the length of i's
parent chain after every iteration.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from p2a_jax.planning.rrt_geometry import DIM, norm
from p2a_jax.planning.rrt_setup import PlannerStatic, Problem
from p2a_jax.planning.shorten import Path, pad_tail
from p2a_jax.world import geometry


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Tree:
    """A fixed-capacity RRT* tree (N slots); slot 0 is the start.

    Attributes:
      positions: (N, 3) m, world frame; unused slots hold the start.
      parent: (N,) int32 index of each node's parent; -1 for the root and unused slots.
      cost: (N,) m, length of the parent chain from the start; inf in unused slots.
      valid: (N,) bool, which slots hold nodes.
      goal_edge: (N,) m, length of the node's free edge to the goal (<= eta; the root's at
        any length with `connect`), inf where none.
    """

    positions: jax.Array
    parent: jax.Array
    cost: jax.Array
    valid: jax.Array
    goal_edge: jax.Array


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
      iterations: () int32 iterations run (fewer than configured with stop_when_solved, or when
        every planner of the batch holds the straight line).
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


class LoopState(NamedTuple):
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


def init_state(st: PlannerStatic, n: int, prob: Problem, key) -> LoopState:
    """A tree of n slots holding only the start (solved at once if the goal is in reach)."""
    start, goal = prob.start, prob.goal
    d_goal = norm(goal - start)
    root_goal = geometry.segments_free(start[None, :], goal[None, :], prob.world)[0]
    goal_edge0 = jnp.where(root_goal & (st.connect | (d_goal <= st.eta)), d_goal, jnp.inf)
    inf = jnp.float32(jnp.inf)
    return LoopState(
        pos=jnp.broadcast_to(start[:, None], (DIM, n)),
        parent=jnp.full((n,), -1, jnp.int32),
        cost=jnp.full((n,), inf).at[0].set(0.0),
        edge=jnp.zeros((n,), jnp.float32),
        goal_edge=jnp.full((n,), inf).at[0].set(goal_edge0),
        children=jnp.zeros((n,), jnp.int32),
        num_nodes=jnp.int32(1),
        best_cost=goal_edge0,
        first=jnp.where(jnp.isfinite(goal_edge0), 0, -1).astype(jnp.int32),
        checkpoint_costs=jnp.full((len(st.checkpoints),), inf),
        key=key,
    )


def grow_slots(s: LoopState, start, n: int) -> LoopState:
    """The batched state with its (K, .., N) slot arrays padded to n slots (empty slots)."""
    extra = n - s.parent.shape[-1]
    if extra == 0:
        return s

    def pad(x, value):
        return jnp.concatenate([x, jnp.full(x.shape[:-1] + (extra,), value, x.dtype)], -1)

    pos_pad = jnp.broadcast_to(start[None, :, None], s.pos.shape[:2] + (extra,))
    return s._replace(
        pos=jnp.concatenate([s.pos, pos_pad], -1),
        parent=pad(s.parent, -1),
        cost=pad(s.cost, jnp.inf),
        edge=pad(s.edge, 0.0),
        goal_edge=pad(s.goal_edge, jnp.inf),
        children=pad(s.children, 0),
    )


def at_straight_line(cost, prob: Problem):
    """Whether costs (m, any shape) are the straight line's length (to float rounding of a chain
    of collinear edges): no path can be shorter, so such a planner is done."""
    return cost <= prob.frame[2] * (1.0 + 1e-6)


def finish(st: PlannerStatic, prob: Problem, s: LoopState, iterations) -> PlanResult:
    """One planner's PlanResult from its final state after `iterations` () iterations; a
    planner at the straight line (the batch may have stopped there) holds it at every later
    checkpoint."""
    tree = Tree(s.pos.T, s.parent, s.cost, jnp.arange(st.n_slots) < s.num_nodes, s.goal_edge)
    later = jnp.asarray(st.checkpoints, jnp.int32) > iterations
    checkpoint_costs = jnp.where(
        later & at_straight_line(s.best_cost, prob), s.best_cost, s.checkpoint_costs
    )
    return PlanResult(
        tree=tree,
        path=extract_path(tree, prob.goal),
        cost=s.best_cost,
        solved=jnp.isfinite(s.best_cost),
        first_solution_iteration=s.first,
        checkpoint_costs=checkpoint_costs,
        num_nodes=s.num_nodes,
        iterations=iterations,
        gamma=prob.gamma,
    )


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
    return Path(pad_tail(points, count), count.astype(jnp.int32))

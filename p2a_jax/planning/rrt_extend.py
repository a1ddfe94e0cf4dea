"""One iteration of one RRT* planner, stage by stage (the batch loop in rrt_star vmaps them over
the planners): `draws` (the iteration's uniforms) -> `propose` (sample, nearest node, steer, near
ball) -> `near_in_ball` (the K nearest in the ball) -> `extend` (choose parent, add the node,
rewire) -> `record` (first solution, checkpoint costs). Edges are checked exactly
(`geometry.segments_free`, no sampling along them), L2 cost. Steering takes a step of at most
`eta` towards the sample, or with `connect` goes the whole way when that segment is free (so a tree
crosses open space in one edge instead of gap / eta), and choose-parent and rewiring then reach
`rewire_reach` x eta.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from p2a_jax.numerics import sum_sq3
from p2a_jax.planning.rrt_geometry import DIM, ZETA_3, near_radius, norm
from p2a_jax.planning.rrt_setup import RNG_CHUNK, PlannerStatic, Problem
from p2a_jax.planning.rrt_tree import LoopState
from p2a_jax.world import geometry

#: A rewire must shorten a node's cost by more than this (m), so float noise never churns the tree.
_REWIRE_TOL = 1e-5


class Proposal(NamedTuple):
    """One planner's new sample before it joins the tree (n: the current stage's slots)."""

    x_new: jax.Array  # (3,) m, the steered sample
    sampled: jax.Array  # () bool, a free sample was drawn
    nearest: jax.Array  # () int32
    gap: jax.Array  # () m, |x_rand - x_nearest|
    direct: jax.Array  # () bool, x_new is the sample itself, more than eta away, its edge free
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


def draws(st: PlannerStatic, key, i0) -> jax.Array:
    """(RNG_CHUNK, attempts * 3 + 1) uniforms of iterations i0, i0 + 1, ...: iteration i always
    draws from fold_in(key, i), however the loop is cut into chunks and stages."""
    its = i0 + jnp.arange(RNG_CHUNK)
    return jax.vmap(
        lambda i: jax.random.uniform(jax.random.fold_in(key, i), (st.attempts * DIM + 1,))
    )(its)


def _sample(st: PlannerStatic, prob: Problem, u, c_best):
    """A free sample (3,) m and whether one was found, from one uniform draw u (attempts * 3 + 1,):
    `attempts` candidates in the boundary box, or (informed, once c_best is finite) in the
    hyperspheroid by rejection from the cube around the unit ball; with probability goal_bias the
    goal."""
    to_goal = u[-1] < st.goal_bias
    u = u[:-1].reshape(st.attempts, DIM)
    lo, hi = prob.world.boundary[:3], prob.world.boundary[3:]
    cand = lo[None, :] + u * (hi - lo)[None, :]
    ok = jnp.ones((st.attempts,), bool)
    if st.informed:
        centre, rot, c_min = prob.frame
        c = jnp.where(jnp.isfinite(c_best), c_best, c_min)
        r2 = 0.5 * jnp.sqrt(jnp.maximum(c * c - c_min * c_min, 0.0))
        # (4/3) pi r1 r2^2 with r1 = c / 2
        ell_volume = ZETA_3 * 0.5 * c * r2 * r2
        use_ell = jnp.isfinite(c_best) & (ell_volume < jnp.prod(hi - lo))
        q = 2.0 * u - 1.0
        radii = jnp.stack([0.5 * c, r2, r2])
        ell = centre[None, :] + (q * radii[None, :]) @ rot.T
        cand = jnp.where(use_ell, ell, cand)
        ok = ~use_ell | (jnp.sum(q * q, axis=1) <= 1.0)
    free = geometry.points_free(cand, prob.world) & ok
    x = cand[jnp.argmax(free)]
    return jnp.where(to_goal, prob.goal, x), jnp.any(free) | to_goal


def propose(st: PlannerStatic, prob: Problem, u, s: LoopState) -> Proposal:
    """Sample, find the nearest node, steer, and mark the near ball (u: one iteration's draw)."""
    valid = jnp.arange(s.parent.shape[0]) < s.num_nodes
    x_rand, sampled = _sample(st, prob, u, s.best_cost)
    d2 = sum_sq3(s.pos - x_rand[:, None])
    nearest = _nearest(jnp.where(valid, d2, jnp.inf), st.index_bits)
    x_near = s.pos[:, nearest]
    gap = jnp.sqrt(d2[nearest])
    x_new = x_near + (x_rand - x_near) * jnp.minimum(1.0, st.eta / jnp.maximum(gap, 1e-12))
    direct = jnp.bool_(False)
    if st.connect:
        # One exact check of the whole segment, however long (the broad phase cuts a long one
        # into pieces); a blocked one falls back to the eta step.
        direct = (gap > st.eta) & geometry.segments_free(x_near[None], x_rand[None], prob.world)[0]
        x_new = jnp.where(direct, x_rand, x_new)
    radius = near_radius(s.num_nodes + 1, prob.gamma, st.reach)
    d2_new = sum_sq3(s.pos - x_new[:, None])
    # A sample reached directly lies beyond every ball: its K nearest nodes stand in for it.
    in_ball = valid & ((d2_new <= radius * radius) | direct)
    return Proposal(x_new, sampled, nearest, gap, direct, d2_new, in_ball)


def near_in_ball(st: PlannerStatic, p: Proposal):
    """The K nearest in-ball slots (K,) and which of them are real."""
    score, idx = jax.lax.top_k(jnp.where(p.in_ball, -p.d2_new, -jnp.inf), st.k_near)
    return idx, score > -jnp.inf


def extend(st: PlannerStatic, prob: Problem, s: LoopState, p: Proposal, near, near_ok):
    """Choose a parent, add the node, rewire. Returns the state (costs of the rewired nodes'
    descendants not yet updated) and whether a rewired node has descendants.

    Every read of the old slot arrays comes before the writes and each array is written by one
    scatter: XLA then updates the loop state in place instead of copying it."""
    n = s.parent.shape[0]
    x_new, goal = p.x_new, prob.goal
    cand = jnp.concatenate([near, p.nearest[None]])
    cand_ok = jnp.concatenate([near_ok, jnp.ones((1,), bool)])
    cand_cost = s.cost[cand]
    near_parent = s.parent[near]
    near_children = s.children[near]
    near_goal_edge = s.goal_edge[near]
    # One exact check for every candidate edge and the goal edge. An edge that is never used (a
    # padding candidate of a ball with fewer than K nodes, one longer than the reach, a goal edge
    # longer than eta), or one known free already (the nearest's when the sample was reached
    # directly: `propose` checked it, and it is also among the K nearest), is replaced by
    # x_new -> x_new, so a segment runs past one broad-phase row only when it is a real,
    # unchecked candidate. A sample reached directly takes its K nearest at any length.
    cand_len = jnp.sqrt(p.d2_new[cand])
    usable = cand_ok & ((cand_len <= st.reach) | p.direct)
    known_free = p.direct & (cand == p.nearest)
    d_goal = norm(goal - x_new)
    goal_end = jnp.where(d_goal <= st.eta, goal, x_new)
    cand_end = jnp.where((usable & ~known_free)[:, None], s.pos[:, cand].T, x_new[None, :])
    ends_a = jnp.concatenate([cand_end, goal_end[None, :]])
    ends_b = jnp.broadcast_to(x_new[None, :], ends_a.shape)
    free = geometry.segments_free(ends_a, ends_b, prob.world)
    cand_free = (free[:-1] & usable) | known_free

    # Choose parent.
    via = jnp.where(cand_free, cand_cost + cand_len, jnp.inf)
    pick = jnp.argmin(via)
    parent_new = cand[pick]
    cost_new = via[pick]
    idx = s.num_nodes
    add = p.sampled & jnp.isfinite(cost_new) & (idx < st.n_slots) & (p.gap > 1e-6)

    goal_new = jnp.where(free[-1] & (d_goal <= st.eta), d_goal, jnp.inf)

    # Rewire: near nodes that are cheaper through the new node.
    near_len = cand_len[:-1]
    new_near_cost = cost_new + near_len
    rewire = add & cand_free[:-1] & (new_near_cost < cand_cost[:-1] - _REWIRE_TOL)

    # The new node (slot `at`) and the rewired near nodes, written together; out-of-range indices
    # (n) are dropped.
    at = jnp.where(add, idx, n)
    slots = jnp.concatenate([at[None], jnp.where(rewire, near, n)])
    pos = s.pos.at[:, at].set(x_new, mode="drop")
    goal_edge = s.goal_edge.at[at].set(goal_new, mode="drop")
    parent = s.parent.at[slots].set(
        jnp.concatenate([parent_new[None], jnp.broadcast_to(idx, near.shape)]).astype(jnp.int32),
        mode="drop",
    )
    edge = s.edge.at[slots].set(jnp.concatenate([cand_len[pick][None], near_len]), mode="drop")
    cost = s.cost.at[slots].set(jnp.concatenate([cost_new[None], new_near_cost]), mode="drop")
    # Child counts: +1 for the new node's parent, -1 for each rewired node's old parent, and the
    # rewired nodes for the new node.
    counted = jnp.concatenate(
        [jnp.where(add, parent_new, n)[None], jnp.where(rewire, near_parent, n), at[None]]
    )
    counts = jnp.concatenate(
        [
            jnp.ones((1,), jnp.int32),
            -jnp.ones(near.shape, jnp.int32),
            jnp.sum(rewire).astype(jnp.int32)[None],
        ]
    )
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
        pos=pos,
        parent=parent,
        cost=cost,
        edge=edge,
        goal_edge=goal_edge,
        children=children,
        num_nodes=s.num_nodes + add.astype(jnp.int32),
        best_cost=best_cost,
    )
    return state, propagate


def record(st: PlannerStatic, i, s: LoopState) -> LoopState:
    """Note the first solution and the checkpoint costs after iteration i (0-based)."""
    checkpoints = jnp.asarray(st.checkpoints, jnp.int32)
    first = jnp.where((s.first < 0) & jnp.isfinite(s.best_cost), i + 1, s.first)
    checkpoint_costs = jnp.where(checkpoints == i + 1, s.best_cost, s.checkpoint_costs)
    return s._replace(first=first, checkpoint_costs=checkpoint_costs)

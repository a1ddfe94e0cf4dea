"""The collision certificate of a fitted trajectory: every chord between S samples of a segment
is tested exactly in the world grown by the robot cuboid, the margin and delta, a bound on how far
the curve strays from its chords (h^2 / 8 times a Bernstein bound on |q''|, h = 1 / (S - 1)); a
free chord thus certifies the curve between its samples, not only the samples. Host side
(`certify`), with the broad phase that keeps the checks cheap on large maps.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.runtime import trace_cache
from p2a_jax.trajectory.piecewise import Trajectory, derivative_matrix, sample_segments
from p2a_jax.world import broadphase, geometry
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, World, inflate, pad_blocks, pow2_bucket


@jax.jit
def _second_derivative_bound(traj: Trajectory) -> jax.Array:
    """(M, 3) m: bound on |q_i''(s)| over s in [0, 1] per segment and axis, from the Bernstein
    coefficients of q'' (a polynomial lies in the hull of its Bernstein coefficients)."""
    k = traj.coeffs.shape[-1]
    deg = k - 3
    d2 = jnp.asarray(derivative_matrix(k, 2)[: deg + 1], traj.coeffs.dtype)  # (deg + 1, K)
    to_bern = np.zeros((deg + 1, deg + 1))
    for j in range(deg + 1):
        for i in range(j + 1):
            to_bern[j, i] = math.comb(j, i) / math.comb(deg, i)
    bern = traj.coeffs @ (jnp.asarray(to_bern, traj.coeffs.dtype) @ d2).T  # (M, 3, deg + 1)
    return jnp.where(traj.mask[:, None], jnp.max(jnp.abs(bern), axis=-1), 0.0)


def _chords_free(traj: Trajectory, world: World, grid, grow, samples: int):
    """(M,) bool: every chord between consecutive samples of segment i is free in `world` grown by
    `grow` (robot cuboid, margin and the curve-to-chord bound); padded segments count as free.
    `grid`: a broad phase that stays exact at that growth (`grid_reaching`), or None."""
    pts = sample_segments(traj, samples, 0)  # (M, S, 3)
    a = pts[:, :-1].reshape(-1, 3)
    b = pts[:, 1:].reshape(-1, 3)
    cspace = broadphase.attach(inflate(world, margin=grow), grid)
    free = geometry.segments_free(a, b, cspace).reshape(pts.shape[0], samples - 1)
    return jnp.all(free, axis=1) | ~traj.mask


def grid_reaching(world: World, margin) -> broadphase.Grid | None:
    """Host side: `world.grid` when it stays exact for the robot cuboid plus `margin` m, else None
    (brute force: the same answers)."""
    need = np.asarray(ROBOT_HALF_EXTENTS, np.float64) + float(margin)
    return world.grid if broadphase.covers(world.grid, need) else None


def with_refine_grid(world: World, margin: float, tolerance: float) -> World:
    """`world` with a broad phase that serves every check of one `refine` call (the robot cuboid
    plus margin plus a curve-to-chord bound up to twice the tolerance), built once here unless
    the world already carries one that reaches as far; none on small maps."""
    reach = np.asarray(ROBOT_HALF_EXTENTS, np.float64) + margin + 2.0 * tolerance
    if broadphase.covers(world.grid, reach):
        return world
    return broadphase.with_grid(broadphase.attach(world, None), reach=reach)


_chords_free_jit = trace_cache.persistent_jit(
    _chords_free, "chords_free", static_argnames=("samples",)
)


@trace_cache.kept
def _max_second_derivative(traj: Trajectory) -> jax.Array:
    """() m: the largest of `_second_derivative_bound` (its samples are chosen from it)."""
    return jnp.max(_second_derivative_bound(traj))


def certify(traj: Trajectory, world: World, margin: float, tolerance: float = 0.005) -> np.ndarray:
    """(M,) bool, host side: segment i of `traj` keeps the robot cuboid free at `margin` m, proven
    by the chord test of `refine` (every chord between S samples is free in the world grown by
    margin + delta, delta = h^2 / 8 times a Bernstein bound on |q''| <= tolerance); padded
    segments count as free. Durations change the shape of a fitted spline, so a re-timed curve
    needs this check again; a uniform `scale_time` does not. A `world.grid` (broadphase) that
    reaches the robot cuboid plus margin + delta speeds the check up on large maps."""
    bound = float(_max_second_derivative(traj))
    # Samples so that delta = bound h^2 / 8 <= tolerance, h = 1 / (S - 1).
    need = math.ceil(math.sqrt(bound / (8.0 * tolerance))) + 1
    samples = min(pow2_bucket(need, 16), 4096)
    delta = bound / (8.0 * (samples - 1) ** 2)
    world = pad_blocks(world, pow2_bucket(world.num_blocks, 8))
    grow = np.float32(np.float32(margin) + delta)
    grid = grid_reaching(world, grow)
    bare = broadphase.attach(world, None)  # the grid travels apart: one traced structure
    return np.asarray(_chords_free_jit(traj, bare, grid, grow, samples=samples))

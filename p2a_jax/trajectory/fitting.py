"""Fitting a spline through waypoints with given segment durations: the report's cubic and
minimum snap, each a square linear system in the per-segment normalised coefficients
(piecewise.py):

  cubic     the report's system: cubic pieces, positions at both ends of every segment, velocity
            and acceleration continuous at interior waypoints, zero velocity at both ends (4m x 4m).
  min_snap  septic pieces, positions at both ends, derivatives 1..6 continuous at interior
            waypoints, zero velocity, acceleration and jerk at both ends (8m x 8m). This is the
            minimiser of the integral of |snap|^2 through the waypoints with those end conditions
            (integrating the energy by parts, the optimum's pieces have zero 8th derivative and
            continuous 4th..6th derivatives), so no QP solver is needed.

Solvers (static `solver` argument). "banded" (default): for the cubic, the classical clamped-spline
recurrence on the knot velocities (tridiagonal, diagonally dominant, scalar Thomas sweep); for
min-snap, the 8m x 8m system with its rows grouped by segment, which makes it block tridiagonal
(8 x 8 blocks), eliminated block by block with partial pivoting inside each block. Both are O(m).
"dense": the assembled square matrix (`cubic_system`, `min_snap_system`) by one LU. They give the
same spline to float32 accuracy (tests prove it). A condensed knot-derivative formulation of
min-snap (3 x 3 SPD blocks) is cheaper but was measured 10-100x less accurate in float32: its
entries span T^-1 to T^-7 and it stays ill-conditioned after scaling.

Each fit is written for one path and works under jit and vmap; a padded path is fitted with a
`mask` (piecewise.pad_path).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.runtime import trace_cache
from p2a_jax.trajectory.piecewise import (
    Trajectory,
    default_float,
    falling_factorial,
    make_trajectory,
    segment_mask,
)


def _blocks(waypoints, durations, mask, r: int):
    """The spline's linear system, one block row of 2r equations per segment.

    Unknowns: the 2r normalised coefficients c_i of each segment. Block row i holds
      q_i(0) = w_i and q_i(1) = w_{i+1};
      derivatives 1..r-1 at the segment's start: continuity with segment i-1 (interior knot) or
        zero (first segment);
      derivatives r..2r-2 at the segment's end: continuity with segment i+1 (interior knot), or,
        on the last segment, derivatives 1..r-1 zero there.
    Over all segments these are exactly the rows of the report's system (positions at both ends of
    every segment, continuity of derivatives 1..2r-2 at interior knots, derivatives 1..r-1 zero at
    both ends), grouped by segment, which makes the matrix block tridiagonal. A continuity row
    for derivative d, q_{i-1}^(d)(1) / T_{i-1}^d = q_i^(d)(0) / T_i^d, is multiplied by tau^d,
    tau = min(T_{i-1}, T_i): same solution, O(1) entries. Padded segments get identity rows
    holding the last real waypoint.

    Returns:
      lower, diag, upper: (m, 2r, 2r), the blocks on segment i-1, i, i+1; rhs: (m, 2r, 3).
    """
    waypoints = default_float(waypoints)
    dtype = waypoints.dtype
    m = waypoints.shape[0] - 1
    n = 2 * r
    mask = segment_mask(mask, m)
    durations = jnp.where(mask, default_float(durations), 1.0)
    at1 = jnp.asarray(
        [[falling_factorial(j, d) for j in range(n)] for d in range(n)], dtype
    )  # q^(d)(1)
    at0 = jnp.asarray(np.diag([falling_factorial(d, d) for d in range(n)]), dtype)  # q^(d)(0)

    before = jnp.concatenate([durations[:1], durations[:-1]])
    after = jnp.concatenate([durations[1:], durations[-1:]])
    has_before = jnp.concatenate([jnp.zeros(1, bool), mask[:-1]]) & mask
    has_after = jnp.concatenate([mask[1:], jnp.zeros(1, bool)]) & mask
    tau_before = jnp.minimum(before, durations)
    tau_after = jnp.minimum(durations, after)
    zero = jnp.zeros((m, n), dtype)

    diag = [jnp.broadcast_to(at0[0], (m, n)), jnp.broadcast_to(at1[0], (m, n))]
    lower, upper = [zero, zero], [zero, zero]
    for d in range(1, r):  # start of segment i
        here = -at0[d][None] * ((tau_before / durations) ** d)[:, None]
        there = at1[d][None] * ((tau_before / before) ** d)[:, None]
        diag.append(jnp.where(has_before[:, None], here, at0[d][None]))
        lower.append(jnp.where(has_before[:, None], there, 0.0))
        upper.append(zero)
    for d in range(r, n - 1):  # end of segment i
        here = at1[d][None] * ((tau_after / durations) ** d)[:, None]
        there = -at0[d][None] * ((tau_after / after) ** d)[:, None]
        diag.append(jnp.where(has_after[:, None], here, at1[d - r + 1][None]))
        upper.append(jnp.where(has_after[:, None], there, 0.0))
        lower.append(zero)
    diag, lower, upper = (jnp.stack(x, axis=1) for x in (diag, lower, upper))
    rhs = jnp.zeros((m, n, 3), dtype).at[:, 0].set(waypoints[:-1]).at[:, 1].set(waypoints[1:])

    last = waypoints[jnp.sum(mask)]
    real = mask[:, None, None]
    diag = jnp.where(real, diag, jnp.eye(n, dtype=dtype)[None])
    lower = jnp.where(real, lower, 0.0)
    upper = jnp.where(real, upper, 0.0)
    rhs = jnp.where(real, rhs, jnp.zeros((1, n, 3), dtype).at[0, 0].set(last))
    return lower, diag, upper, rhs, durations, mask


def _small_solve(a, b):
    """Solve a x = b for a small square a (n, n), b (n, c) by Gauss-Jordan elimination with partial
    pivoting, row swaps done as selects: under vmap this is elementwise work on the batch instead
    of one tiny LAPACK call per matrix. A fori_loop over the pivots keeps the program small."""
    n = a.shape[-1]
    rows = jnp.arange(n)

    def eliminate(p, aug):
        col = jnp.where(rows >= p, jnp.abs(jax.lax.dynamic_index_in_dim(aug, p, 1, False)), -1.0)
        pick = (rows == jnp.argmax(col))[:, None]
        here = (rows == p)[:, None]
        row_pick = jnp.sum(jnp.where(pick, aug, 0.0), axis=0, keepdims=True)
        row_here = jax.lax.dynamic_slice_in_dim(aug, p, 1, 0)
        aug = jnp.where(here, row_pick, jnp.where(pick, row_here, aug))
        pivot = row_pick / jax.lax.dynamic_index_in_dim(row_pick[0], p, 0, False)
        factor = jax.lax.dynamic_slice_in_dim(aug, p, 1, 1)  # (n, 1)
        return jnp.where(here, pivot, aug - factor * pivot)

    aug = jax.lax.fori_loop(0, n, eliminate, jnp.concatenate([a, b], axis=-1))
    return aug[:, n:]


def _block_tridiagonal_solve(lower, diag, upper, rhs):
    """Block Thomas elimination with partial pivoting inside each diagonal block (a pivoted LU of
    the small Schur complement): O(m) work for m blocks.

    Args:
      lower, diag, upper: (m, n, n); lower[0] and upper[-1] must be zero.
      rhs: (m, n, c).

    Returns:
      (m, n, c).
    """
    n = diag.shape[-1]

    def forward(carry, blocks):
        x_prev, y_prev = carry
        low, d, up, f = blocks
        sol = _small_solve(d - low @ x_prev, jnp.concatenate([up, f - low @ y_prev], axis=-1))
        x, y = sol[:, :n], sol[:, n:]
        return (x, y), (x, y)

    init = (jnp.zeros((n, n), diag.dtype), jnp.zeros(rhs.shape[1:], rhs.dtype))
    _, (xs, ys) = jax.lax.scan(forward, init, (lower, diag, upper, rhs))

    def backward(next_sol, blocks):
        x, y = blocks
        sol = y - x @ next_sol
        return sol, sol

    _, sols = jax.lax.scan(backward, jnp.zeros(rhs.shape[1:], rhs.dtype), (xs, ys), reverse=True)
    return sols


def _dense_system(waypoints, durations, r: int):
    """The blocks of `_blocks` assembled into one square (2rm, 2rm) matrix and (2rm, 3) rhs."""
    lower, diag, upper, rhs, _, _ = _blocks(waypoints, durations, None, r)
    m, n = diag.shape[:2]
    i = jnp.arange(m)
    a = jnp.zeros((m, m, n, n), diag.dtype).at[i, i].set(diag)
    a = a.at[i[1:], i[:-1]].set(lower[1:]).at[i[:-1], i[1:]].set(upper[:-1])
    return jnp.transpose(a, (0, 2, 1, 3)).reshape(m * n, m * n), rhs.reshape(m * n, 3)


def cubic_system(waypoints, durations):
    """The report's 4m x 4m linear system of the cubic spline, in normalised local time: positions
    at both ends of every segment, velocity and acceleration continuity at interior waypoints,
    zero velocity at both ends (rows grouped by segment, see `_blocks`).

    Args:
      waypoints: (m + 1, 3) m.
      durations: (m,) s, all positive.

    Returns:
      a: (4m, 4m); b: (4m, 3), one right-hand side per axis; the solution x (4m, 3) holds the
      coefficients of segment i in x[4i : 4i + 4] (ascending powers of s).
    """
    return _dense_system(waypoints, durations, 2)


def min_snap_system(waypoints, durations):
    """The 8m x 8m linear system of the minimum-snap septic spline (positions at both ends of every
    segment, continuity of derivatives 1..6 at interior waypoints, zero velocity, acceleration and
    jerk at both ends), in normalised local time; layout as `cubic_system`, 8 coefficients a
    segment."""
    return _dense_system(waypoints, durations, 4)


def _fit_banded(waypoints, durations, mask, r: int) -> Trajectory:
    lower, diag, upper, rhs, durations, mask = _blocks(waypoints, durations, mask, r)
    coeffs = _block_tridiagonal_solve(lower, diag, upper, rhs)  # (m, 2r, 3)
    return make_trajectory(jnp.swapaxes(coeffs, 1, 2), durations, mask)


def _fit_cubic_tridiagonal(waypoints, durations, mask) -> Trajectory:
    """The report's cubic by the classical clamped-spline recurrence on the knot velocities v_i:
    T_i v_{i-1} + 2 (T_{i-1} + T_i) v_i + T_{i-1} v_{i+1}
        = 3 (T_i / T_{i-1} (p_i - p_{i-1}) + T_{i-1} / T_i (p_{i+1} - p_i))
    at interior knots (acceleration continuity of the Hermite cubics, which interpolate and are C1
    by construction), v = 0 at the ends. Strictly diagonally dominant, so scalar Thomas
    elimination without pivoting is stable; O(m) with a handful of flops a knot."""
    waypoints = default_float(waypoints)
    m = waypoints.shape[0] - 1
    mask = segment_mask(mask, m)
    dur = jnp.where(mask, default_float(durations), 1.0)
    step = waypoints[1:] - waypoints[:-1]  # (m, 3)
    real = jnp.concatenate([jnp.zeros(1, bool), mask, jnp.zeros(1, bool)])
    free = real[:-1] & real[1:]  # (m + 1,) knots between two real segments
    t_prev = jnp.concatenate([dur[:1], dur])  # T_{i-1} at knot i
    t_next = jnp.concatenate([dur, dur[-1:]])  # T_i at knot i
    s_prev = jnp.concatenate([step[:1], step])
    s_next = jnp.concatenate([step, step[-1:]])
    sub = jnp.where(free, t_next, 0.0)  # coefficient of v_{i-1}
    sup = jnp.where(free, t_prev, 0.0)  # coefficient of v_{i+1}
    main = jnp.where(free, 2.0 * (t_prev + t_next), 1.0)
    rhs = 3.0 * ((t_next / t_prev)[:, None] * s_prev + (t_prev / t_next)[:, None] * s_next)
    rhs = jnp.where(free[:, None], rhs, 0.0)

    def forward(carry, row):
        c_prev, d_prev = carry
        a, b, c, d = row
        denom = b - a * c_prev
        c_new, d_new = c / denom, (d - a * d_prev) / denom
        return (c_new, d_new), (c_new, d_new)

    init = (jnp.zeros((), dur.dtype), jnp.zeros(3, dur.dtype))
    _, (cs, ds) = jax.lax.scan(forward, init, (sub, main, sup, rhs))

    def backward(v_next, row):
        c, d = row
        v = d - c * v_next
        return v, v

    _, vel = jax.lax.scan(backward, jnp.zeros(3, dur.dtype), (cs, ds), reverse=True)  # (m + 1, 3)
    v0, v1 = dur[:, None] * vel[:-1], dur[:, None] * vel[1:]  # normalised end slopes
    coeffs = jnp.stack(
        [waypoints[:-1], v0, 3.0 * step - 2.0 * v0 - v1, v0 + v1 - 2.0 * step], axis=-1
    )  # (m, 3, 4)
    last = waypoints[jnp.sum(mask)]
    hold = jnp.zeros_like(coeffs).at[:, :, 0].set(jnp.broadcast_to(last, (m, 3)))
    return make_trajectory(jnp.where(mask[:, None, None], coeffs, hold), dur, mask)


def _fit_dense(waypoints, durations, r: int) -> Trajectory:
    a, b = _dense_system(waypoints, durations, r)
    m = waypoints.shape[0] - 1
    x = jnp.linalg.solve(a, b)  # (2rm, 3)
    coeffs = jnp.transpose(x.reshape(m, 2 * r, 3), (0, 2, 1))
    return make_trajectory(coeffs, default_float(durations), jnp.ones(m, bool))


def _fit(waypoints, durations, mask, r: int, solver: str) -> Trajectory:
    if solver == "banded" and r == 2:
        return _fit_cubic_tridiagonal(waypoints, durations, mask)
    if solver == "banded":
        return _fit_banded(waypoints, durations, mask, r)
    if solver == "dense":
        if mask is not None:
            raise ValueError("solver='dense' fits unpadded paths only; use solver='banded'")
        return _fit_dense(waypoints, durations, r)
    raise ValueError(f"unknown solver {solver!r}; use 'banded' or 'dense'")


def cubic(waypoints, durations, mask=None, solver: str = "banded") -> Trajectory:
    """The report's piecewise cubic: one cubic per segment through the waypoints, velocity and
    acceleration continuous at interior waypoints, zero velocity at both ends.

    Args:
      waypoints: (m + 1, 3) m, world frame.
      durations: (m,) s, positive on real segments.
      mask: (m,) bool or None, real segments (a prefix) of a padded path (see `pad_path`).
      solver: static; "banded" (the equivalent O(m) tridiagonal recurrence on the knot
        velocities, see `_fit_cubic_tridiagonal`) or "dense" (the report's 4m x 4m system,
        `cubic_system`, by one dense LU). Both give the same spline.

    Returns:
      Trajectory with K = 4. Works under jit and vmap.
    """
    return _fit(waypoints, durations, mask, 2, solver)


def min_snap(waypoints, durations, mask=None, solver: str = "banded") -> Trajectory:
    """Minimum-snap trajectory: septic pieces through the waypoints minimising the integral of
    |snap|^2, with zero velocity, acceleration and jerk at both ends; the optimum has continuous
    derivatives up to the 6th at interior waypoints.

    Args:
      waypoints: (m + 1, 3) m, world frame.
      durations: (m,) s, positive on real segments.
      mask: (m,) bool or None, real segments (a prefix) of a padded path.
      solver: static; "banded" (O(m) block-tridiagonal elimination) or "dense" (the same 8m x 8m
        system, `min_snap_system`, by one dense LU).

    Returns:
      Trajectory with K = 8. Works under jit and vmap.
    """
    return _fit(waypoints, durations, mask, 4, solver)


#: Fitting functions by name (`RefineConfig.method`).
FITTERS = {"cubic": cubic, "min_snap": min_snap}
#: The fitters jitted once, for host-side callers fitting one path at a time.
FIT_JIT = {name: trace_cache.persistent_jit(f, f"fit_{name}") for name, f in FITTERS.items()}

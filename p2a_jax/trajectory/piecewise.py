"""The piecewise-polynomial `Trajectory` and what every fitted one supports: padding, evaluation,
per-segment sampling and exact time scaling.

A `Trajectory` is piecewise polynomial in NORMALISED local time: segment i covers
t in [t_i, t_i + T_i] and is q_i(s) = sum_k c_ik s^k with s = (t - t_i) / T_i in [0, 1], so the
k-th time derivative is q_i^(k)(s) / T_i^k. Coefficients stay O(size of the segment) whatever the
durations, which keeps float32 accurate for 50 segments of 10 s each (a global-time power basis
would need t^7 ~ 1e18 there).

Batches: `evaluate` and the fits (fitting.py) are written for one path; vmap over paths with
equal segment counts. Paths of different lengths are padded to one static segment count with
`pad_path` (repeat the last waypoint) and fitted with a `mask`: padded segments get zero duration
and hold the last point, and the spline on the valid prefix is exactly the unpadded one.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.runtime import host, trace_cache


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trajectory:
    """A piecewise polynomial trajectory in normalised local time (see the module docstring).

    Attributes:
      coeffs: (M, 3, K) m, ascending power coefficients of q_i(s), s in [0, 1], per axis
        (world frame); K = 4 for cubic, 8 for min-snap pieces.
      durations: (M,) s, T_i; zero on padded segments.
      starts: (M,) s, t_i = T_0 + ... + T_{i-1}; padded segments start at the end time.
      mask: (M,) bool, True for real segments (a prefix); padded ones hold the last point.
    """

    coeffs: jax.Array
    durations: jax.Array
    starts: jax.Array
    mask: jax.Array

    @property
    def num_segments(self) -> int:
        """Static segment capacity M (padded segments included)."""
        return self.coeffs.shape[0]

    @property
    def degree(self) -> int:
        return self.coeffs.shape[-1] - 1

    @property
    def duration(self) -> jax.Array:
        """() s, total time of the real segments."""
        return _real_total(self.durations, self.mask)

    @property
    def knot_times(self) -> jax.Array:
        """(M + 1,) s, the time at each waypoint (padded knots at the end time)."""
        return jnp.concatenate([self.starts, self.duration[None]])


@trace_cache.kept
def _real_total(durations, mask) -> jax.Array:
    """() s, the sum of the real segments' durations (one program when called on the host)."""
    return jnp.sum(jnp.where(mask, durations, 0.0))


def default_float(x) -> jax.Array:
    """Array in the default float dtype (float32, or float64 under enable_x64)."""
    return jnp.asarray(x, dtype=jnp.result_type(float))


def segment_mask(mask, m: int) -> jax.Array:
    """(m,) bool, the real segments: `mask`, or all m when it is None."""
    return jnp.ones(m, bool) if mask is None else jnp.asarray(mask, bool)


def make_trajectory(coeffs, durations, mask) -> Trajectory:
    """The Trajectory of fitted coefficients (M, 3, K), durations (M,) s and mask (M,): padded
    segments get zero duration, start times are the durations' running sum."""
    durations = jnp.where(mask, durations, 0.0)
    starts = jnp.cumsum(durations) - durations
    return Trajectory(coeffs=coeffs, durations=durations, starts=starts, mask=mask)


def pad_path(waypoints, num_segments: int):
    """Pad a waypoint path to a static segment count by repeating its last point.

    Host-level (the output size depends on the input's length).

    Args:
      waypoints: (n + 1, 3) m, world frame, n <= num_segments.
      num_segments: M, the static capacity.

    Returns:
      waypoints: (M + 1, 3) m; mask: (M,) bool, True for the n real segments.
    """
    waypoints = np.asarray(waypoints)
    n = waypoints.shape[0] - 1
    if n < 1 or n > num_segments:
        raise InputError(f"path of {n} segments does not fit {num_segments}; raise num_segments")
    tail = np.repeat(waypoints[-1:], num_segments - n, axis=0)
    return np.concatenate([waypoints, tail]), np.arange(num_segments) < n


@functools.partial(jax.jit, static_argnames="num_segments")
def pad_trajectory(traj: Trajectory, num_segments: int) -> Trajectory:
    """Pad a trajectory with segments that hold its last point, so trajectories of different
    lengths stack for vmap (num_segments static)."""
    extra = num_segments - traj.num_segments
    if extra < 0:
        raise InputError(f"trajectory has {traj.num_segments} segments > {num_segments}")
    end = evaluate(traj, traj.duration[None])[0][0]
    hold = jnp.zeros((extra, 3, traj.coeffs.shape[-1]), traj.coeffs.dtype).at[:, :, 0].set(end)
    return make_trajectory(
        jnp.concatenate([traj.coeffs, hold]),
        jnp.concatenate([traj.durations, jnp.zeros(extra, traj.durations.dtype)]),
        jnp.concatenate([traj.mask, jnp.zeros(extra, bool)]),
    )


def trim(traj: Trajectory, num_segments: int) -> Trajectory:
    """The first `num_segments` segments of `traj`: a padded trajectory back to its real
    segments, the inverse of pad_trajectory. On the host the leaves are sliced in numpy
    (runtime/host.py: no compiled program)."""
    xp = host.xp(traj)
    return host.to_device(jax.tree.map(lambda x: xp.asarray(x)[:num_segments], traj))


def falling_factorial(j: int, k: int) -> float:
    """j (j-1) ... (j-k+1): the factor of s^(j-k) in d^k/ds^k s^j."""
    return float(math.prod(range(j - k + 1, j + 1))) if j >= k else 0.0


def derivative_matrix(num: int, k: int) -> np.ndarray:
    """(num, num) D with (D c)_j = coefficient of s^j in the k-th derivative of sum c_j s^j."""
    d = np.zeros((num, num))
    for j in range(num - k):
        d[j, j + k] = falling_factorial(j + k, k)
    return d


def _horner(coeffs, s):
    """coeffs (..., K), s (...,) -> (...,) sum_k coeffs[..., k] s^k."""
    out = coeffs[..., -1]
    for j in range(coeffs.shape[-1] - 2, -1, -1):
        out = out * s + coeffs[..., j]
    return out


def _horner_derivatives(coeffs, s, orders: int):
    """Value and s-derivatives 1..orders-1 of sum_k coeffs[..., k] s^k in one Horner sweep
    (synthetic division). coeffs (..., K), s (...,) -> list of `orders` arrays (...,)."""
    acc = [coeffs[..., -1]] + [jnp.zeros_like(coeffs[..., -1])] * (orders - 1)
    for j in range(coeffs.shape[-1] - 2, -1, -1):
        for k in range(orders - 1, 0, -1):
            acc[k] = acc[k] * s + acc[k - 1]
        acc[0] = acc[0] * s + coeffs[..., j]
    return [a * math.factorial(k) for k, a in enumerate(acc)]


def _locate(traj: Trajectory, t):
    """t (T,) s -> segment index (T,), normalised time s (T,) and the segment's duration (T,);
    t is clipped to [0, duration]."""
    t = jnp.clip(default_float(t), 0.0, traj.duration)
    starts = jnp.where(traj.mask, traj.starts, jnp.inf)
    # Comparing against every start is cheapest for the short paths this project flies.
    method = "compare_all" if traj.num_segments <= 64 else "scan"
    idx = jnp.searchsorted(starts, t, side="right", method=method) - 1
    idx = jnp.clip(idx, 0, jnp.maximum(jnp.sum(traj.mask) - 1, 0))
    dur = traj.durations[idx]
    s = jnp.clip((t - traj.starts[idx]) / jnp.where(dur > 0, dur, 1.0), 0.0, 1.0)
    return idx, s, dur


@functools.partial(jax.jit, static_argnames="orders")
def evaluate_derivatives(traj: Trajectory, t, orders: int = 4):
    """Position and time derivatives 1..orders-1 at times t.

    Args:
      traj: the trajectory.
      t: (T,) s, clipped to [0, traj.duration].
      orders: static number of outputs (4: position, velocity, acceleration, jerk).

    Returns:
      tuple of `orders` arrays (T, 3), in m, m/s, m/s^2, ... (world frame).
    """
    idx, s, dur = _locate(traj, t)
    values = _horner_derivatives(traj.coeffs[idx], s[:, None], orders)  # each (T, 3)
    inv_t = jnp.where(dur > 0, 1.0 / jnp.where(dur > 0, dur, 1.0), 0.0)[:, None]
    return tuple(v * inv_t**k for k, v in enumerate(values))


@trace_cache.kept
def evaluate(traj: Trajectory, t):
    """Sample the trajectory.

    Args:
      traj: the trajectory (vmap over a batch of equal-capacity trajectories).
      t: (T,) s; clipped to [0, traj.duration], so the ends hold.

    Returns:
      pos (T, 3) m, vel (T, 3) m/s, acc (T, 3) m/s^2, jerk (T, 3) m/s^3, world frame.
    """
    return evaluate_derivatives(traj, t, 4)


@functools.partial(jax.jit, static_argnames=("num", "order"))
def sample_segments(traj: Trajectory, num: int, order: int = 0):
    """The `order`-th time derivative at `num` evenly spaced normalised times s = j / (num - 1) of
    every segment (both ends included).

    Returns:
      (M, num, 3), units m / s^order.
    """
    s = jnp.linspace(0.0, 1.0, num, dtype=traj.coeffs.dtype)
    dk = jnp.asarray(derivative_matrix(traj.coeffs.shape[-1], order), traj.coeffs.dtype)
    c = traj.coeffs @ dk.T  # (M, 3, K)
    vals = _horner(c[:, None, :, :], s[None, :, None])  # (M, num, 3)
    safe = jnp.where(traj.durations > 0, traj.durations, 1.0)
    return vals / (safe**order)[:, None, None]


# ----------------------------------------------------------------------------- time scaling


@trace_cache.kept
def scale_time(traj: Trajectory, factor) -> Trajectory:
    """Fly the same curve `factor` times slower: durations and start times times `factor`.

    Because coefficients live in normalised time this is exact: the path in space is unchanged,
    velocities scale by 1/factor, accelerations by 1/factor^2, jerk by 1/factor^3. (A uniform
    stretch is also what keeps the cubic and min-snap splines optimal: both are invariant under
    scaling all durations.)
    """
    return dataclasses.replace(traj, durations=traj.durations * factor, starts=traj.starts * factor)


def peak_speed_acceleration(traj: Trajectory, samples_per_segment: int = 64):
    """Largest |velocity| and |acceleration| over `samples_per_segment` evenly spaced normalised
    times per real segment. Returns two () arrays, m/s and m/s^2."""
    real = traj.mask[:, None]
    speed = jnp.linalg.norm(sample_segments(traj, samples_per_segment, 1), axis=-1)
    acc = jnp.linalg.norm(sample_segments(traj, samples_per_segment, 2), axis=-1)
    return jnp.max(jnp.where(real, speed, 0.0)), jnp.max(jnp.where(real, acc, 0.0))


def limits_factor(traj: Trajectory, v_max, a_max, samples_per_segment: int = 64) -> jax.Array:
    """The smallest stretch >= 1 for `scale_time` after which the sampled speed is <= v_max and the
    sampled acceleration <= a_max (speed scales as 1/f, acceleration as 1/f^2). Returns () >= 1."""
    speed, acc = peak_speed_acceleration(traj, samples_per_segment)
    return jnp.maximum(1.0, jnp.maximum(speed / v_max, jnp.sqrt(acc / a_max)))

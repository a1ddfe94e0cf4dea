"""Closed-form segment durations of a waypoint path: the report's rule (time proportional to
length at a nominal speed) and a limit-aware rest-to-rest trapezoidal speed profile along the
polyline. durations.py optimises the durations instead.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from p2a_jax.runtime import trace_cache
from p2a_jax.trajectory.piecewise import default_float, segment_mask

#: Shortest segment duration the allocators return (for repeated waypoints): s.
MIN_DURATION = 1e-3


@jax.jit
def segment_lengths(waypoints) -> jax.Array:
    """(n + 1, 3) m -> (n,) m, the straight-line length of each path segment."""
    waypoints = default_float(waypoints)
    return jnp.linalg.norm(waypoints[1:] - waypoints[:-1], axis=-1)


@jax.jit
def allocate_times_proportional(
    waypoints, speed, mask=None, min_duration: float = MIN_DURATION
) -> jax.Array:
    """The report's rule: each segment's time proportional to its length, at a nominal speed
    (so the total time is the total distance over `speed`).

    Args:
      waypoints: (n + 1, 3) m.
      speed: () m/s, nominal speed along the path.
      mask: (n,) bool or None, real segments (padded ones get zero time).
      min_duration: s, floor for zero-length segments.

    Returns:
      (n,) s.
    """
    lengths = segment_lengths(waypoints)
    durations = jnp.maximum(lengths / speed, min_duration)
    return jnp.where(segment_mask(mask, lengths.shape[0]), durations, 0.0)


def _trapezoid_time(s, total, v_max, a_max):
    """Time at which a rest-to-rest trapezoidal (or triangular) speed profile along arc length
    [0, total] with peak speed <= v_max and |acceleration| <= a_max reaches arc length s."""
    v_peak = jnp.minimum(v_max, jnp.sqrt(a_max * total))
    ramp = v_peak * v_peak / (2.0 * a_max)  # arc length of each ramp
    t_ramp = v_peak / a_max
    t_total = 2.0 * t_ramp + (total - 2.0 * ramp) / v_peak
    rest = total - s
    accelerating = jnp.sqrt(2.0 * jnp.maximum(s, 0.0) / a_max)
    cruising = t_ramp + (s - ramp) / v_peak
    braking = t_total - jnp.sqrt(2.0 * jnp.maximum(rest, 0.0) / a_max)
    return jnp.where(s <= ramp, accelerating, jnp.where(rest <= ramp, braking, cruising))


@trace_cache.kept
def allocate_times_trapezoidal(
    waypoints, v_max, a_max, mask=None, min_duration: float = MIN_DURATION
) -> jax.Array:
    """Limit-aware times: the path is flown along its polyline with one rest-to-rest trapezoidal
    speed profile (accelerate at a_max, cruise at v_max, brake at a_max; triangular when the path
    is too short to reach v_max), and each segment gets the time the profile spends on it.

    This respects v_max and a_max along the polyline's arc length; the spline cuts corners and
    turns, so the limits on the fitted trajectory are enforced afterwards by `limits_factor` /
    `scale_time` (as `refine` does).

    Args:
      waypoints: (n + 1, 3) m.
      v_max: () m/s, speed limit.
      a_max: () m/s^2, acceleration limit.
      mask: (n,) bool or None, real segments (padded ones get zero time).
      min_duration: s, floor for zero-length segments.

    Returns:
      (n,) s.
    """
    lengths = segment_lengths(waypoints)
    mask = segment_mask(mask, lengths.shape[0])
    lengths = jnp.where(mask, lengths, 0.0)
    arc = jnp.concatenate([jnp.zeros(1, lengths.dtype), jnp.cumsum(lengths)])
    total = jnp.maximum(arc[-1], jnp.finfo(lengths.dtype).tiny)
    times = _trapezoid_time(arc, total, v_max, a_max)
    durations = jnp.maximum(times[1:] - times[:-1], min_duration)
    return jnp.where(mask, durations, 0.0)

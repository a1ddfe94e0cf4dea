"""What a flight tracks: a reference trajectory sampled at the control period.

Reference               (T, 3) position, velocity and acceleration samples and (T,) yaw
make_reference          a float32 Reference from arrays (missing derivatives zero)
reference_from_spline   a smoothed trajectory sampled at given times, held at rest at its end
reference_from_course   a course CSV reference resampled at the control period (host side)
lead_feedforward        the acceleration feed-forward taken some time ahead
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.runtime import trace_cache
from p2a_jax.trajectory import spline


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Reference:
    """A reference trajectory sampled at the control period.

    Attributes:
      pos: (T, 3) m, world frame.
      vel: (T, 3) m/s, world frame.
      acc: (T, 3) m/s^2, world frame.
      yaw: (T,) rad.
    """

    pos: jax.Array
    vel: jax.Array
    acc: jax.Array
    yaw: jax.Array

    @property
    def num_samples(self) -> int:
        return self.pos.shape[-2]


@jax.jit
def make_reference(pos, vel=None, acc=None, yaw=None) -> Reference:
    """A float32 Reference from (T, 3) arrays; missing vel / acc / yaw are zero."""
    pos = jnp.asarray(pos, jnp.float32)
    zeros = jnp.zeros_like(pos)
    return Reference(
        pos=pos,
        vel=zeros if vel is None else jnp.asarray(vel, jnp.float32),
        acc=zeros if acc is None else jnp.asarray(acc, jnp.float32),
        yaw=jnp.zeros(pos.shape[:-1], jnp.float32)
        if yaw is None
        else jnp.asarray(yaw, jnp.float32),
    )


@jax.jit
def reference_from_spline(traj: spline.Trajectory, times) -> Reference:
    """`traj` sampled at `times` (T,) s: position, velocity and acceleration, the end held at
    rest once the trajectory has ended. Pure (vmap it over stacked trajectories)."""
    pos, vel, acc, _ = spline.evaluate(traj, times)
    moving = (jnp.asarray(times) <= traj.duration)[:, None]
    return make_reference(pos, jnp.where(moving, vel, 0.0), jnp.where(moving, acc, 0.0))


def lead_feedforward(reference: Reference, lead: float, dt: float) -> Reference:
    """The reference with its acceleration feed-forward taken `lead` s ahead (round(lead / dt)
    samples; the last sample held), position, velocity and yaw unchanged.

    The cascade turns an acceleration command into thrust direction through the attitude loop, a
    first-order lag of time constant control.InnerLoopParams.att_tau (0.3 s): a command that
    changes at a steady rate is realised that much late, and the position loop sees the turn as
    error only afterwards. Commanding each acceleration `att_tau` early lets the vehicle's own
    acceleration meet the reference's (on map3's fastest candidates the nominal flight's largest
    error drops from 0.50 to 0.14 m; docs/flight.md). What is tracked, and what every error is
    measured against, stays the reference's own position and velocity.

    Args:
      reference: samples on the second-to-last axis ((..., T, 3) leaves), `dt` s apart.
      lead: s, >= 0 (0: the course's feed-forward, the reference unchanged); or one lead per
        index of the leading axes (a batch of references, each with its own).
      dt: s, the sample spacing.
    """
    leads = np.asarray(lead, np.float64)
    if not np.all(np.isfinite(leads) & (leads >= 0)):
        raise InputError(f"feed-forward lead {lead!r} s: give a finite lead >= 0 s")
    k = np.rint(leads / dt).astype(np.int32)
    if not k.any():
        return reference
    samples = reference.acc.shape[-2]
    index = np.minimum(np.arange(samples) + k[..., None], samples - 1)
    index = np.broadcast_to(index, reference.acc.shape[:-1])  # (..., T)
    return dataclasses.replace(reference, acc=_take_samples(reference.acc, index))


@trace_cache.kept
def _take_samples(x, index):
    """(..., T, 3) x at (..., T) sample indices along its second-to-last axis."""
    return jnp.take_along_axis(x, index[..., None], axis=-2)


def reference_from_course(course, dt: float = 0.01) -> Reference:
    """Resample a course CSV reference (io.CourseReference, 0.05 s spacing) at the control period.

    Position: cubic Hermite through the samples' positions and velocities (C1, exact for the
    course's piecewise cubics); velocity and acceleration: linear. Yaw is zero. Host side (numpy):
    it runs once per file, not under jit.

    Args:
      course: io.CourseReference with pos, vel, acc (N, 3) at spacing course.dt.
      dt: s, output spacing.

    Returns:
      Reference with T = round(duration / dt) + 1 samples from t = 0.
    """
    pos, vel, acc = (np.asarray(a, np.float64) for a in (course.pos, course.vel, course.acc))
    h = float(course.dt)
    n = pos.shape[0]
    num = int(round(course.duration / dt)) + 1
    t = np.minimum(np.arange(num) * dt, course.duration)
    i = np.clip(np.floor(t / h).astype(int), 0, n - 2)
    s = ((t - i * h) / h)[:, None]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    p = h00 * pos[i] + h10 * h * vel[i] + h01 * pos[i + 1] + h11 * h * vel[i + 1]
    v = (1 - s) * vel[i] + s * vel[i + 1]
    a = (1 - s) * acc[i] + s * acc[i + 1]
    return make_reference(p, v, a)

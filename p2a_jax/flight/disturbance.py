"""The disturbance model every randomised flight flies under: a start offset, the true mass and
the rotors' thrust scale off their nominal values, and a gusting wind (a mean force plus an
Ornstein-Uhlenbeck process per axis).

`FlightConfig` holds the model's ranges (and the control period and divergence rule of such a
flight); `sample_conditions` draws one flight's `Conditions` from a key, `draw_conditions` a batch
of them, `nominal_conditions` is the undisturbed flight. The tuner trains and validates under
these conditions, and the mission's robust re-flights (robust.py) draw theirs the same way.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.flight import quadrotor as quad
from p2a_jax.numerics import safe_sqrt, sum_sq3
from p2a_jax.runtime import trace_cache


@dataclasses.dataclass(frozen=True)
class FlightConfig:
    """One randomised flight: its control period, divergence rule and the ranges its conditions
    are drawn from (`sample_conditions`).

    Attributes:
      dt: s, control period.
      runaway_distance: m, farther than this from the reference counts as diverged (the flight
        freezes; rollout's divergence rule).
      offset: m, radius of the initial position offset (uniform in the ball).
      mass_range: relative half-range of the true mass (0.1: +-10%).
      thrust_range: relative half-range of the rotors' thrust scale.
      wind_mean: N, half-range of the wind's mean force per axis.
      wind_sigma: N, the gusts' standard deviation per axis.
      wind_tau: s, the gusts' correlation time.
      feedforward_lead: s, every flight's acceleration feed-forward is taken this far ahead on
        its reference (rollout.lead_feedforward): the attitude loop's time constant, so the gains
        are tuned for the feed-forward `p2a fly`'s lead candidates fly; 0: the course's.
    """

    dt: float = 0.01
    runaway_distance: float = 20.0
    offset: float = 0.2
    mass_range: float = 0.1
    thrust_range: float = 0.1
    wind_mean: float = 0.02
    wind_sigma: float = 0.02
    wind_tau: float = 1.0
    feedforward_lead: float = 0.3

    def __post_init__(self):
        if not (self.dt > 0 and self.runaway_distance > 0 and self.wind_tau > 0):
            raise InputError("flight: dt, runaway_distance and wind_tau must be positive")
        ranges = (
            self.offset,
            self.mass_range,
            self.thrust_range,
            self.wind_mean,
            self.wind_sigma,
            self.feedforward_lead,
        )
        if not all(r >= 0 for r in ranges) or not (self.mass_range < 1 and self.thrust_range < 1):
            raise InputError(
                "flight: offset, wind, ranges and feedforward_lead must be >= 0, mass and thrust "
                "ranges below 1"
            )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Conditions:
    """Randomised conditions of one flight.

    Attributes:
      offset: (3,) m, world frame, initial position minus reference sample 0.
      mass: () kg, true mass (the controller keeps its nominal model).
      thrust_scale: () multiplier on every rotor's thrust.
      wind: (H, 3) N, world frame, one force per control step.
    """

    offset: jax.Array
    mass: jax.Array
    thrust_scale: jax.Array
    wind: jax.Array


def gust_wind(key, steps: int, dt: float, mean, sigma, tau: float = 1.0) -> jax.Array:
    """A gusting wind force: a first-order Gauss-Markov (Ornstein-Uhlenbeck) process per axis,
    started from its stationary distribution and discretised exactly.

    Args:
      key: PRNG key.
      steps: static number of samples.
      dt: s, sample spacing.
      mean: (3,) N, world frame, the mean force.
      sigma: (3,) N, stationary standard deviation per axis.
      tau: s, correlation time of the gusts.

    Returns:
      (steps, 3) N, one world-frame force per control step.
    """
    mean = jnp.broadcast_to(jnp.asarray(mean, jnp.float32), (3,))
    sigma = jnp.broadcast_to(jnp.asarray(sigma, jnp.float32), (3,))
    a = jnp.float32(np.exp(-dt / tau))
    noise = jax.random.normal(key, (steps, 3), jnp.float32)

    def body(w, n):
        w = mean + a * (w - mean) + sigma * jnp.sqrt(1.0 - a * a) * n
        return w, w

    start = mean + sigma * noise[0]
    _, rest = jax.lax.scan(body, start, noise[1:])
    return jnp.concatenate([start[None], rest], axis=0)


def sample_conditions(key, config: FlightConfig, steps: int) -> Conditions:
    """Draw one flight's conditions (write-for-one; vmap over keys). steps: static H."""
    k_dir, k_rad, k_mass, k_thrust, k_mean, k_gust = jax.random.split(key, 6)
    direction = jax.random.normal(k_dir, (3,))
    direction = direction / safe_sqrt(sum_sq3(direction), 1e-12)
    radius = config.offset * jax.random.uniform(k_rad) ** (1.0 / 3.0)  # uniform in the ball
    mass = quad.TELLO_MASS * (
        1.0 + config.mass_range * jax.random.uniform(k_mass, minval=-1.0, maxval=1.0)
    )
    thrust = 1.0 + config.thrust_range * jax.random.uniform(k_thrust, minval=-1.0, maxval=1.0)
    mean = config.wind_mean * jax.random.uniform(k_mean, (3,), minval=-1.0, maxval=1.0)
    wind = gust_wind(k_gust, steps, config.dt, mean, config.wind_sigma, config.wind_tau)
    return Conditions(offset=radius * direction, mass=mass, thrust_scale=thrust, wind=wind)


def nominal_conditions(steps: int) -> Conditions:
    """No offset, nominal mass and thrust, no wind."""
    return Conditions(
        offset=jnp.zeros(3, jnp.float32),
        mass=jnp.float32(quad.TELLO_MASS),
        thrust_scale=jnp.float32(1.0),
        wind=jnp.zeros((steps, 3), jnp.float32),
    )


# One compiled program per (config, shape, steps), kept on disk (trace_cache): drawn eagerly,
# every operation of the vmapped draw would be a program of its own.
@trace_cache.kept(static_argnames=("config", "shape", "steps"))
def draw_conditions(key, config: FlightConfig, shape: tuple[int, ...], steps: int) -> Conditions:
    """Conditions with leading axes `shape` (a tuple, e.g. (N, C)), one independent draw per
    entry (config, shape and steps static)."""
    keys = jax.random.split(key, math.prod(shape))
    conds = jax.vmap(lambda k: sample_conditions(k, config, steps))(keys)
    return jax.tree_util.tree_map(lambda x: x.reshape(shape + x.shape[1:]), conds)

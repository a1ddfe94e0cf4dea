"""The disturbance model every randomised flight flies under: a start offset, the true mass and
the rotors' thrust scale off their nominal values, and a gusting wind (a mean force plus an
Ornstein-Uhlenbeck process per axis).

`FlightConfig` (flight/config.py) holds the model's ranges (and the control period and divergence
rule of such a flight); `sample_conditions` draws one flight's `Conditions` from a key,
`draw_conditions` a batch of them, `nominal_conditions` is the undisturbed flight. The tuner
trains and validates under these conditions, and the mission's robust re-flights (robust.py) draw
theirs the same way.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight.config import FlightConfig
from p2a_jax.numerics import safe_sqrt, sum_sq3
from p2a_jax.runtime import trace_cache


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

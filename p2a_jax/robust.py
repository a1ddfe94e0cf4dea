"""Robust acceptance: a flight is kept only if it stays safe when re-flown under randomised
conditions (a start offset, mass and thrust errors, gusts), not only on the nominal vehicle.

`draw_trials` draws the conditions (seeded, the tuner's disturbance model with the start offset
on a sphere of the given radius); `make_trials_evaluator` flies a batch of candidates under all of
them in one vmapped call; `safe_fraction` says how many reached the goal collision-free without
diverging.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax import quadrotor as quad
from p2a_jax import rollout as ro
from p2a_jax.errors import InputError


@dataclasses.dataclass(frozen=True)
class RobustConfig:
    """The randomised conditions of the re-flights.

    Attributes:
      trials: flights per check (0: no check).
      offset: m, every trial starts this far from the start, in a random direction.
      mass_range, thrust_range: relative half-ranges of the true mass and the rotors' thrust.
      wind_mean: N, half-range of the wind's mean force per axis.
      wind_sigma: N, the gusts' standard deviation per axis; wind_tau: s, their correlation time.
      goal_tolerance: m, a disturbed flight reaches the goal within this distance (a steady
        0.02 N wind holds gains without integral action, like the report's, about 0.1 m off).
    """

    trials: int = 16
    offset: float = 0.1
    mass_range: float = 0.1
    thrust_range: float = 0.1
    wind_mean: float = 0.02
    wind_sigma: float = 0.02
    wind_tau: float = 1.0
    goal_tolerance: float = 0.25

    def __post_init__(self):
        ranges = (self.offset, self.mass_range, self.thrust_range, self.wind_mean,
                  self.wind_sigma)  # fmt: skip
        if self.trials < 0 or not all(r >= 0 for r in ranges) or not self.wind_tau > 0:
            raise InputError("robust: trials and ranges must be >= 0 and wind_tau positive")
        if not self.goal_tolerance > 0:
            raise InputError("robust: goal_tolerance must be positive")
        if not (self.mass_range < 1 and self.thrust_range < 1):
            raise InputError("robust: mass and thrust ranges must be below 1")


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Trials:
    """N flights' conditions (leading axis N).

    Attributes:
      offset: (N, 3) m, start offset.
      params: quadrotor.QuadParams with (N,) mass and thrust_scale.
      wind: (N, T, 3) N, wind force per step.
    """

    offset: jax.Array
    params: quad.QuadParams
    wind: jax.Array


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def draw_trials(key, config: RobustConfig, steps: int, dt: float) -> Trials:
    """config.trials independent conditions for flights of `steps` control steps of `dt` s."""
    n = config.trials
    k_dir, k_mass, k_thrust, k_mean, k_gust = jax.random.split(key, 5)
    direction = jax.random.normal(k_dir, (n, 3))
    offset = config.offset * direction / jnp.linalg.norm(direction, axis=1, keepdims=True)

    def spread(k, half):
        return 1.0 + half * jax.random.uniform(k, (n,), minval=-1.0, maxval=1.0)

    mass = quad.TELLO_MASS * spread(k_mass, config.mass_range)
    thrust = spread(k_thrust, config.thrust_range)
    params = jax.vmap(lambda m, t: quad.QuadParams.tello(mass=m, thrust_scale=t))(mass, thrust)
    mean = config.wind_mean * jax.random.uniform(k_mean, (n, 3), minval=-1.0, maxval=1.0)
    wind = jax.vmap(
        lambda k, m: ro.gust_wind(k, steps, dt, m, config.wind_sigma, config.wind_tau)
    )(jax.random.split(k_gust, n), mean)
    return Trials(offset=offset, params=params, wind=wind)


@functools.lru_cache(maxsize=16)
def make_trials_evaluator(config: ro.RolloutConfig):
    """A jitted `fly(gains, reference, start, trials, world) -> FlightMetrics` for a batch of C
    candidates (gains and references with a leading (C,) axis) under the same N trials: metrics
    (C, N), each reference flown from start + each trial's offset under its vehicle and wind.
    Cached per configuration (one compile for every batch of one size and flight length)."""
    evaluate = ro.make_evaluate(config)

    def one(gains, reference, start, offset, params, wind, world):
        return evaluate(gains, reference, quad.rest_state(start + offset), params, world, wind)

    per_trial = jax.vmap(one, in_axes=(None, None, None, 0, 0, 0, None))
    per_candidate = jax.vmap(per_trial, in_axes=(0, 0, None, None, None, None, None))

    def fly(gains, reference, start, trials: Trials, world):
        return per_candidate(gains, reference, start, trials.offset, trials.params, trials.wind,
                             world)  # fmt: skip

    return jax.jit(fly, compiler_options=ro.compiler_options())


def safe_fraction(metrics: ro.FlightMetrics) -> np.ndarray:
    """(...,) the fraction of flights over the last axis (the trials) that reached the goal
    without a collision or a divergence (host side)."""
    ok = (np.asarray(metrics.reached_goal) & ~np.asarray(metrics.collided)
          & ~np.asarray(metrics.diverged))  # fmt: skip
    return ok.mean(axis=-1)

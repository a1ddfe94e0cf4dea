"""Robust acceptance: a flight is kept only if it stays safe when re-flown under randomised
conditions (a start offset, mass and thrust errors, gusts), not only on the nominal vehicle.

`draw_trials` draws the conditions (seeded: the disturbance model, disturbance.FlightConfig,
with the start offset on a sphere of the given radius); `make_trials_evaluator` flies a batch of
candidates under all of them in one vmapped call; `safe_fraction` says how many reached the goal
collision-free without diverging, and `judged_fraction` applies the acceptance rule: each
re-flight is judged over its candidate's flight and a hold at the goal, except at a goal that
cannot be held in the gusts at all (`hover_references`: hovering there alone, from rest, touches
a block under some of the conditions), where it is judged until it has settled at the goal. No
timing can change what the gusts do to a hover at the goal; judging it there would make the
choice a lottery over which candidate's draws happen to stay clear.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight import rollout as ro
from p2a_jax.flight.config import RobustConfig
from p2a_jax.flight.disturbance import draw_conditions
from p2a_jax.runtime import host, trace_cache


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


@trace_cache.kept(static_argnames=("config", "steps", "dt"))
def draw_trials(key, config: RobustConfig, steps: int, dt: float) -> Trials:
    """config.trials independent conditions for flights of `steps` control steps of `dt` s,
    drawn as the tuner draws its training flights (disturbance.draw_conditions), the start
    offsets then put on the sphere of radius config.disturbance.offset (config, steps and dt
    static: one compiled program)."""
    disturbance = dataclasses.replace(config.disturbance, dt=dt)
    conds = draw_conditions(key, disturbance, (config.trials,), steps)
    direction = conds.offset / jnp.linalg.norm(conds.offset, axis=1, keepdims=True)
    params = jax.vmap(lambda m, t: quad.QuadParams.tello(mass=m, thrust_scale=t))(
        conds.mass, conds.thrust_scale
    )
    return Trials(offset=disturbance.offset * direction, params=params, wind=conds.wind)


@functools.lru_cache(maxsize=16)
def make_trials_evaluator(config: ro.RolloutConfig):
    """`fly(gains, reference, start, trials, world) -> FlightMetrics`, pure, for a batch of C
    candidates (gains and references with a leading (C,) axis) under the same N trials: metrics
    (C, N), each reference flown from start + each trial's offset under its vehicle and wind.
    Jit it with `rollout.compiler_options()` (mission.py compiles it once per configuration and
    shapes with timing.compile_cached)."""
    evaluate = ro.make_evaluate(config)

    def one(gains, reference, start, offset, params, wind, world):
        return evaluate(gains, reference, quad.rest_state(start + offset), params, world, wind)

    per_trial = jax.vmap(one, in_axes=(None, None, None, 0, 0, 0, None))
    per_candidate = jax.vmap(per_trial, in_axes=(0, 0, None, None, None, None, None))

    def fly(gains, reference, start, trials: Trials, world):
        return per_candidate(
            gains, reference, start, trials.offset, trials.params, trials.wind, world
        )

    return fly


@trace_cache.kept
def hover_references(refs: ro.Reference) -> ro.Reference:
    """References (any leading axes, samples on the second to last) that hold each one's last
    sample for their whole length: a hover at the goal, at rest."""
    last = lambda x: jnp.broadcast_to(x[..., -1:, :], x.shape)  # noqa: E731
    return ro.Reference(
        pos=last(refs.pos),
        vel=jnp.zeros_like(refs.vel),
        acc=jnp.zeros_like(refs.acc),
        yaw=jnp.broadcast_to(refs.yaw[..., -1:], refs.yaw.shape),
    )


def without_offsets(trials: Trials) -> Trials:
    """The same conditions, every flight starting on its point (a hover's trials); on the host
    the zeros come from numpy (runtime/host.py: no compiled program)."""
    offset = trials.offset
    if host.is_traced(offset):
        return dataclasses.replace(trials, offset=jnp.zeros_like(offset))
    return dataclasses.replace(
        trials, offset=host.device_array(np.zeros(offset.shape), offset.dtype)
    )


def safe_fraction(metrics: ro.FlightMetrics, until=None, settled=None) -> np.ndarray:
    """(...,) the fraction of flights over the last axis (the trials) that reached the goal
    without a collision or a divergence (host side).

    until: s, collisions after it are not counted: (...,) one time per leading index (a
      candidate) or the metrics' own shape (one per flight). None: the whole flight.
    settled: (...,) bool per leading index, True where a flight reaches the goal only when it
      has settled there (FlightMetrics.settle_time finite) rather than come within the goal
      tolerance once. None: nowhere."""
    collided = np.asarray(metrics.collided)
    if until is not None:
        until = np.asarray(until, np.float64)
        if until.ndim < collided.ndim:
            until = until[..., None]
        collided = collided & (np.asarray(metrics.collision_time) <= until)
    reached = np.asarray(metrics.reached_goal)
    if settled is not None:
        settle = np.isfinite(np.asarray(metrics.settle_time))
        reached = np.where(np.asarray(settled, bool)[..., None], settle, reached)
    ok = reached & ~collided & ~np.asarray(metrics.diverged)
    return ok.mean(axis=-1)


def judged_fraction(metrics: ro.FlightMetrics, durations, hold_s: float, holdable) -> np.ndarray:
    """(C,) each candidate's share of safe re-flights under the acceptance rule (host side).

    Args:
      metrics: FlightMetrics (C, N): C candidates under N trials.
      durations: (C,) s, each candidate's trajectory duration.
      hold_s: s (RobustConfig.hold_s).
      holdable: (C,) bool, whether the goal can be held in the gusts with each candidate's gains
        (every hover of `hover_references` stays clear for hold_s).

    A re-flight is safe when it reaches the goal without diverging and without a collision
    until: its candidate's duration + hold_s where the goal is holdable; elsewhere its own
    settle time (it must settle: arrive, slow down and stay clear until then)."""
    holdable = np.asarray(holdable, bool)
    until = np.where(
        holdable[:, None],
        np.asarray(durations, np.float64)[:, None] + hold_s,
        np.asarray(metrics.settle_time, np.float64),
    )
    return safe_fraction(metrics, until, settled=~holdable)

"""Tuning flights and their scores, layered on rollout's one flight step and loop.

`make_flight` flies one scenario under one set of randomised conditions with `rollout.run`:
the same step, divergence rule and swept collision test as every other flight of the package,
with tuning's reduction (`ObjectiveConfig`'s weighted tracking error, saturation and clearance
penalties) as the accumulator, the scenario's sample weights as the per-step extras, and
truncated backpropagation as rollout's gradient window. The batch objective, the evaluator and
the gain parametrisation build on it.

Gains are parameterised as gains = exp(theta): always positive, scale free (Adam then changes every
gain by about the same factor per step), and able to approach zero. A gain that starts at exactly 0
(the report's ki and kd) starts at OptimiserConfig.zero_gain instead, as log(0) is -inf.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.flight import control, rollout
from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight.config import FlightConfig
from p2a_jax.flight.disturbance import Conditions, draw_conditions
from p2a_jax.numerics import safe_sqrt, sum_sq3
from p2a_jax.runtime import trace_cache
from p2a_jax.tuning.config import ObjectiveConfig
from p2a_jax.tuning.references import Scenario, ScenarioSet

# ----------------------------------------------------------------------------- pytrees


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlightStats:
    """What one flight scored; every field a () array.

    Attributes:
      loss: J of ObjectiveConfig (before the log).
      pos_rmse: m, weighted position tracking RMSE.
      vel_rmse: m/s, weighted velocity tracking RMSE.
      max_pos_error: m, largest position error at a weighted sample.
      min_clearance: m, least robot-cuboid clearance over the flight.
      saturation: mean per step of the squared command excess beyond [0, 1].
      saturated_fraction: fraction of steps with a motor command clipped.
      diverged: bool, the flight froze (rollout's divergence rule).
      collided: bool, the robot swept through a block or the boundary (rollout's crash rule).
      crashed: bool, diverged or collided.
    """

    loss: jax.Array
    pos_rmse: jax.Array
    vel_rmse: jax.Array
    max_pos_error: jax.Array
    min_clearance: jax.Array
    saturation: jax.Array
    saturated_fraction: jax.Array
    diverged: jax.Array
    collided: jax.Array
    crashed: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _LossSums:
    """Tuning's running sums over a flight (weights m_k from the scenario's mask)."""

    pos: jax.Array  # sum m_k |x_k - r_k|^2
    vel: jax.Array  # sum m_k |v_k - r'_k|^2
    weight: jax.Array  # sum m_k
    max_sq: jax.Array  # max over weighted samples of |x_k - r_k|^2
    clear: jax.Array  # min_k c_k
    clear_pen: jax.Array  # sum m_k relu(c_min - c_k)^2
    sat: jax.Array  # sum_k of the squared command excess
    clipped: jax.Array  # steps with a clipped motor command
    collided: jax.Array  # any step collided


# ----------------------------------------------------------------------------- parameters


@trace_cache.kept
def params_from_gains(gains, zero_gain: float = 0.05) -> jax.Array:
    """Unconstrained theta = log(gains, with an exact 0 replaced by zero_gain) in Gains.stack
    layout: (6, 3) for Gains, (R, 6, 3) for a GainSchedule's rows."""
    g = gains.stack()
    return jnp.log(jnp.where(g > 0, g, zero_gain))


@trace_cache.kept
def gains_from_params(theta: jax.Array, like=None):
    """exp(theta) as gains, every gain strictly positive: Gains for theta (6, 3), or, given a
    GainSchedule `like`, that schedule with these (R, 6, 3) rows (its knots and variable kept)."""
    rows = control.Gains.unstack(jnp.exp(theta))
    if isinstance(like, control.GainSchedule):
        return dataclasses.replace(like, rows=rows)
    return rows


# ----------------------------------------------------------------------------- conditions


# ----------------------------------------------------------------------------- the flight


def _loss_accumulator(objective: ObjectiveConfig) -> rollout.Accumulator:
    def init():
        zero = jnp.zeros((), jnp.float32)
        inf = jnp.full((), jnp.inf, jnp.float32)
        return _LossSums(zero, zero, zero, zero, inf, zero, zero, zero, jnp.zeros((), bool))

    def update(acc: _LossSums, rec: rollout.StepRecord, m):
        e_pos = sum_sq3(rec.state.pos - rec.ref_pos)
        raw = control.mix(rec.info.throttle, rec.info.torque)  # the commands before clipping
        excess = jnp.sum(jnp.square(jax.nn.relu(raw - 1.0)) + jnp.square(jax.nn.relu(-raw)))
        return _LossSums(
            pos=acc.pos + m * e_pos,
            vel=acc.vel + m * sum_sq3(rec.state.vel - rec.ref_vel),
            weight=acc.weight + m,
            max_sq=jnp.maximum(acc.max_sq, jnp.where(m > 0, e_pos, 0.0)),
            clear=jnp.minimum(acc.clear, rec.clearance),
            clear_pen=acc.clear_pen
            + m * jnp.square(jax.nn.relu(objective.clear_margin - rec.clearance)),
            sat=acc.sat + excess,
            clipped=acc.clipped + rec.info.motor_clipped.astype(jnp.float32),
            collided=acc.collided | rec.collided,
        )

    return rollout.Accumulator(init, update)


#: m: tuning flights record clearance up to this (RolloutConfig.clearance_cap; at least twice
#: the objective's clear_margin): the objective counts clearance below clear_margin only, and
#: among many blocks the exact distance to a far one is most of a flight's cost.
CLEARANCE_CAP = 1.0


def flight_rollout_config(
    config: FlightConfig,
    steps: int,
    window: int = 0,
    clearance_cap: float | None = CLEARANCE_CAP,
    piece: int = 0,
):
    """The RolloutConfig of a tuning flight of `steps` steps (window: truncated-backpropagation
    window, 0 for none; clearance_cap: RolloutConfig's, None for the exact clearance; piece:
    RolloutConfig's, the steps a flight of fewer steps is flown in where there is no window)."""
    window = 0 if window >= steps else window
    if window and steps % window:
        raise InputError(f"tuning: window {window} must divide the flight's {steps} steps")
    # A window is the piece; without one, a piece that divides the flight, else none.
    if window or not 0 < piece < steps or steps % piece:
        piece = 0
    return rollout.RolloutConfig(
        steps=steps,
        dt=config.dt,
        runaway_distance=config.runaway_distance,
        remat=True,
        window=window,
        clearance_cap=clearance_cap,
        piece=piece,
    )


def flown_steps(mask: jax.Array, window: int) -> jax.Array:
    """() int32: the steps a batch is flown with ObjectiveConfig.skip_padding, through the last
    `window`-step window holding a weighted sample of any flight (at least one window).

    mask: (..., H) sample weights, any leading axes (the batch's flights)."""
    live = jnp.any(mask.reshape((-1, mask.shape[-1])) > 0, axis=0)
    last = jnp.max(jnp.where(live, jnp.arange(1, live.shape[0] + 1), 0))
    return jnp.maximum(window * ((last + window - 1) // window), window).astype(jnp.int32)


def _flown(scenarios: Scenario, objective: ObjectiveConfig):
    """flown_steps of a batch of scenarios (leading axes), or None without skip_padding."""
    return flown_steps(scenarios.mask, objective.window) if objective.skip_padding else None


def make_flight(
    config: FlightConfig, objective: ObjectiveConfig, steps: int, window: int | None = None
):
    """Build `flight(gains, scenario, conditions, inner=None) -> FlightStats` for one flight of
    `steps` control steps (the scenario needs >= steps samples, the conditions' wind >= steps rows).

    window: truncated-backpropagation window (None: objective.window; 0: none); must divide steps.
    `flown` (the flight's last argument, () int32 or None): fly only the first `flown` steps
    (a multiple of objective.window; rollout.run's `flown`), with the saturation per flown step.
    Pure, for one flight: vmap over gains, scenarios and conditions outside.
    """
    window = objective.window if window is None else window
    piece = objective.window if objective.skip_padding else 0
    rconfig = flight_rollout_config(
        config, steps, window, max(CLEARANCE_CAP, 2.0 * objective.clear_margin), piece
    )
    accumulator = _loss_accumulator(objective)

    def flight(gains, scenario: Scenario, cond: Conditions, inner=None, flown=None) -> FlightStats:
        ref = rollout.lead_feedforward(scenario.reference, config.feedforward_lead, config.dt)
        params = quad.QuadParams.tello(mass=cond.mass, thrust_scale=cond.thrust_scale)
        start = quad.rest_state(ref.pos[0] + scenario.start_offset + cond.offset)
        final, acc = rollout.run(
            rconfig,
            gains,
            ref,
            start,
            params,
            scenario.world,
            cond.wind[:steps],
            inner,
            accumulator,
            scenario.mask[:steps],
            flown=flown,
        )
        w = jnp.maximum(acc.weight, 1e-9)
        count = steps if flown is None else flown.astype(jnp.float32)
        sat = acc.sat / count
        loss = (
            (acc.pos + objective.vel_weight * acc.vel) / w
            + objective.sat_weight * sat
            + objective.clear_weight * acc.clear_pen / w
        )
        return FlightStats(
            loss=loss,
            pos_rmse=safe_sqrt(acc.pos / w),
            vel_rmse=safe_sqrt(acc.vel / w),
            max_pos_error=safe_sqrt(acc.max_sq),
            min_clearance=acc.clear,
            saturation=sat,
            saturated_fraction=acc.clipped / count,
            diverged=final.diverged,
            collided=acc.collided,
            crashed=final.diverged | acc.collided,
        )

    return flight


def objective_value(losses: jax.Array, objective: ObjectiveConfig, baseline=None) -> jax.Array:
    """() the batch objective from per-flight losses J (any shape): mean log J or mean J, plus,
    given the baseline gains' losses J_b on the same flights, the constraint term

        baseline_weight * max (or mean) relu(log J - log J_b + log(1 + baseline_margin))

    that is zero exactly when every flight is at least (1 + baseline_margin) times better than
    with the baseline gains (a hinge on the per-flight log ratio: scale free, like log J). The
    max (objective.constraint) prices the batch's worst flight, the hard requirement; the mean
    lets many good flights pay for a bad one."""
    value = jnp.mean(jnp.log(losses + 1e-8)) if objective.loss == "log" else jnp.mean(losses)
    if baseline is None or not objective.baseline_weight:
        return value
    reduce = jnp.max if objective.constraint == "max" else jnp.mean
    return value + objective.baseline_weight * reduce(
        constraint_excess(losses, baseline, objective)
    )


def constraint_excess(losses, baseline, objective: ObjectiveConfig) -> jax.Array:
    """relu(log J - log J_b + log(1 + baseline_margin)) per flight: how far each flight misses
    being (1 + baseline_margin) times better than the baseline's, in log units (0 when it is)."""
    ratio = jnp.log(losses + 1e-8) - jnp.log(baseline + 1e-8)
    return jax.nn.relu(ratio + jnp.log1p(objective.baseline_margin))


def make_gains_loss(
    config: FlightConfig,
    objective: ObjectiveConfig,
    steps: int | None = None,
    window: int | None = None,
    baseline=None,
):
    """Build `loss(gains, scenarios, conditions, inner=None) -> (objective, FlightStats)`.

    gains: control.Gains or GainSchedule; scenarios: Scenario with leading (B,); conditions:
    leading (B,). steps: flight length (default objective.horizon). Pure. With
    objective.gain_margin, flights 1, 3, 5, ... of the batch fly the gains times
    (1 + gain_margin). With `baseline` gains (e.g. the report's) and objective.baseline_weight,
    the baseline flies the same batch (no gradient) and the objective adds the constraint term of
    `objective_value`.
    """
    steps = objective.horizon if steps is None else steps
    flight = make_flight(config, objective, steps, window)
    use_baseline = baseline is not None and objective.baseline_weight > 0

    def loss(gains, scenarios, conditions, inner=None):
        flown = _flown(scenarios, objective)
        reference = None
        if use_baseline:
            fly_b = jax.vmap(flight, in_axes=(None, 0, 0, None, None))
            flights = fly_b(baseline, scenarios, conditions, inner, flown)
            reference = jax.lax.stop_gradient(flights.loss)
        if objective.gain_margin:
            batch = jax.tree_util.tree_leaves(conditions)[0].shape[0]
            scale = jnp.where(jnp.arange(batch) % 2 == 1, 1.0 + objective.gain_margin, 1.0)
            gains = jax.vmap(lambda s: control.scale_gains(gains, s))(scale)
            fly = jax.vmap(flight, in_axes=(0, 0, 0, None, None))
        else:
            fly = jax.vmap(flight, in_axes=(None, 0, 0, None, None))
        stats = fly(gains, scenarios, conditions, inner, flown)
        return objective_value(stats.loss, objective, reference), stats

    return loss


def make_batch_loss(
    config: FlightConfig,
    objective: ObjectiveConfig,
    steps: int | None = None,
    window: int | None = None,
    like=None,
    baseline=None,
):
    """`make_gains_loss` of theta log-gains (gains_from_params(theta, like): (6, 3) for Gains,
    (R, 6, 3) for the rows of a GainSchedule `like`): what the optimisers differentiate."""
    gains_loss = make_gains_loss(config, objective, steps, window, baseline)

    def loss(theta, scenarios, conditions, inner=None):
        return gains_loss(gains_from_params(theta, like), scenarios, conditions, inner)

    return loss


def flat_flights(scenarios: Scenario, conditions: Conditions) -> tuple[Scenario, Conditions]:
    """Scenarios (N,) under conditions (N, C) as N x C flights in one batch axis, scenario-major
    (flight n * C + c is scenario n under its condition c): the batch a deterministic objective
    (L-BFGS's, a random search's) flies, so both put the gain margin on the same flights."""
    per = jax.tree_util.tree_leaves(conditions)[0].shape[1]
    flat_conds = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[2:]), conditions)
    flat_scen = jax.tree_util.tree_map(lambda x: jnp.repeat(x, per, axis=0), scenarios)
    return flat_scen, flat_conds


def make_evaluator(config: FlightConfig, objective: ObjectiveConfig, steps: int):
    """Build `evaluate(gains, scenarios, conditions, inner=None) -> FlightStats (N, C)`: every
    scenario (N,) under each of its conditions (N, C), forward only (no truncation; with
    objective.skip_padding through the last window holding a weighted sample). Pure."""
    flight = make_flight(config, objective, steps, 0)
    per_cond = jax.vmap(flight, in_axes=(None, None, 0, None, None))
    batched = jax.vmap(per_cond, in_axes=(None, 0, 0, None, None))

    def evaluate(gains, scenarios, conditions, inner=None) -> FlightStats:
        return batched(gains, scenarios, conditions, inner, _flown(scenarios, objective))

    return evaluate


@functools.lru_cache(maxsize=8)
def _jitted_evaluator(config: FlightConfig, objective: ObjectiveConfig, steps: int):
    fn = make_evaluator(config, objective, steps)
    # Built from these settings alone: trace_cache keeps its traced program across processes.
    static = trace_cache.fingerprint(config, objective, steps)
    return trace_cache.jit(fn, "evaluate", static, rollout.compiler_options())


def evaluate_gains(
    gains: control.Gains,
    scenarios: ScenarioSet,
    conditions: Conditions,
    config: FlightConfig = FlightConfig(),
    objective: ObjectiveConfig = ObjectiveConfig(),
    inner=None,
) -> FlightStats:
    """Fly every scenario (N,) under its conditions (N, C) over its whole length; host-level
    convenience (compiles once per shape). Returns FlightStats of numpy arrays (N, C)."""
    stats = _jitted_evaluator(config, objective, scenarios.num_samples)(
        gains, scenarios.scenarios, conditions, inner
    )
    return jax.tree_util.tree_map(np.asarray, stats)


def gains_from_stack(stack, like=None):
    """Gains from a (6, 3) stack, or a GainSchedule like `like` from its (R, 6, 3) rows."""
    rows = control.Gains.unstack(stack)
    return rows if like is None else dataclasses.replace(like, rows=rows)


def _per_reference(config: FlightConfig, objective: ObjectiveConfig, steps: int):
    evaluate = make_evaluator(config, objective, steps)

    def per_reference(stacks, scenarios, conditions, like):
        def rmse(s):
            return evaluate(gains_from_stack(s, like), scenarios, conditions).pos_rmse

        return jax.vmap(rmse)(stacks).mean(axis=-1)

    return jax.jit(per_reference, compiler_options=rollout.compiler_options())


_jitted_per_reference = functools.lru_cache(maxsize=8)(_per_reference)


def per_reference_rmse(
    stacks,
    scenarios: ScenarioSet,
    conditions: Conditions,
    config: FlightConfig = FlightConfig(),
    objective: ObjectiveConfig = ObjectiveConfig(),
    like=None,
) -> np.ndarray:
    """(K, N) m: the position RMSE of each of K gain sets on each scenario (N,), averaged over its
    conditions (N, C); one compiled call per shape. stacks: (K, 6, 3) Gains.stack layout, or
    (K, R, 6, 3) rows of GainSchedules with the knots and variable of `like`."""
    fn = _jitted_per_reference(config, objective, scenarios.num_samples)
    return np.asarray(fn(jnp.asarray(stacks), scenarios.scenarios, conditions, like))


def validation_conditions(key, config: FlightConfig, count: int, validation: ScenarioSet):
    """The fixed (N, count) conditions a validation set is flown under."""
    return draw_conditions(key, config, (len(validation), count), validation.num_samples)

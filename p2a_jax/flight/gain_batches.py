"""Many gain sets on one reference in one compiled call.

stack_gains(list)            B gain sets -> one pytree with a leading (B,) axis
fly_batch(gains, reference)  `make_evaluate` vmapped over the gains and jitted once per
                             configuration and shape -> FlightMetrics (B,)
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight.gains import Gains, GainSchedule
from p2a_jax.flight.log import FlightMetrics, make_evaluate
from p2a_jax.flight.reference import Reference
from p2a_jax.flight.rollout_config import RolloutConfig, compiler_options, open_world
from p2a_jax.runtime import host
from p2a_jax.world.model import World


def stack_gains(gain_sets: Sequence) -> Gains | GainSchedule:
    """B gain sets -> one pytree with a leading (B,) axis: `jax.tree.map(lambda *x: jnp.stack(x),
    *gain_sets)`, so Gains give (B, 3) leaves. With a GainSchedule among them, every plain Gains
    becomes a schedule of identical rows on that schedule's knots (it flies as itself); the
    schedules must share their row count and variable. Host side.

    Raises:
      InputError: for no gain sets, or schedules that cannot share one batch.
    """
    sets = list(gain_sets)
    if not sets:
        raise InputError("stack_gains: no gain sets; give at least one Gains")
    like = next((g for g in sets if isinstance(g, GainSchedule)), None)
    if like is not None:
        sets = [
            g
            if isinstance(g, GainSchedule)
            else GainSchedule.of([g] * like.num_rows, np.asarray(like.knots), like.variable)
            for g in sets
        ]
        kinds = {(g.num_rows, g.variable) for g in sets}
        if len(kinds) > 1:
            raise InputError(
                f"stack_gains: schedules of different (rows, variable) {sorted(kinds)} cannot fly "
                "in one batch; fly each kind in its own call"
            )
    return _stacked(sets)


def _stacked(sets):
    """A list of equal pytrees stacked leaf by leaf on a new leading axis: in numpy on the host
    (an exact copy without a compiled program: runtime/host.py), with jax.numpy under a trace
    (a gradient with respect to the gains)."""
    if host.is_traced(sets):
        return jax.tree.map(lambda *xs: jnp.stack(xs), *sets)
    return host.to_device(jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *sets))


def _check_batch(gains) -> None:
    """Refuse anything but a batch of gain sets (Gains with (B, 3) leaves, a GainSchedule with
    (B, R) knots)."""
    if isinstance(gains, GainSchedule):
        lead = jnp.shape(gains.knots)  # (R,) for one schedule
    elif isinstance(gains, Gains):
        lead = jnp.shape(gains.pos_kp)  # (3,) for one gain set
    else:
        raise InputError(
            f"fly_batch: gains must be Gains or a GainSchedule (or a list of them), got "
            f"{type(gains).__name__}"
        )
    if len(lead) != 2:
        raise InputError(
            "fly_batch: these gains are one gain set, not a batch; give a list of gain sets, "
            "or stack them with rollout.stack_gains"
        )


@functools.lru_cache(maxsize=16)
def _batch_evaluator(config: RolloutConfig):
    """make_evaluate vmapped over the gains' leading axis and jitted: one function per
    configuration, so its compiled executables (one per shape) are reused across calls."""
    batched = jax.vmap(make_evaluate(config), in_axes=(0, None, None, None, None, None, None))
    return jax.jit(batched, compiler_options=compiler_options())


def fly_batch(
    gains,
    reference: Reference,
    config: RolloutConfig | None = None,
    params: quad.QuadParams | None = None,
    init_state: quad.QuadState | None = None,
    world: World | None = None,
    wind=None,
    inner=None,
) -> FlightMetrics:
    """Fly B gain sets on one reference in one compiled call: `make_evaluate(config)` vmapped over
    the gains and jitted, compiled once per configuration and shape (later calls with other gain
    values reuse it). Every other argument is shared by the B flights; to batch over references,
    starts or vehicles too, vmap `make_evaluate` yourself.

    Host side (it validates the batch and caches the compiled function), yet differentiable with
    respect to the gains: `jax.jacfwd(lambda g: fly_batch([g], ref).pos_rmse[0])(gains)` is the
    gradient of one gain set's RMSE (forward mode: cheaper than reverse through a long flight).

    Args:
      gains: a batch of B gain sets: Gains with (B, 3) leaves (`stack_gains(list_of_gains)`,
        i.e. `jax.tree.map(lambda *x: jnp.stack(x), *list_of_gains)`, or `sweep.gain_grid`), a
        GainSchedule with a leading (B,) axis, or a list of Gains / GainSchedules (stacked here).
      reference: Reference, T samples at config.dt.
      config: RolloutConfig; default `RolloutConfig(steps=T, check_collisions=world is not None)`.
      params: quadrotor.QuadParams of the true vehicle; default the Tello's.
      init_state: quadrotor.QuadState at t = 0; default at rest on reference sample 0.
      world: the NON-inflated World to check collisions in; default `open_world(reference.pos)`
        (no blocks; with the default config nothing is checked and min_clearance is +inf).
      wind: (3,) N or (steps, 3) N, world frame; default none.
      inner: control.InnerLoopParams; default InnerLoopParams.default().

    Returns:
      FlightMetrics with (B,) leaves: flight b flew gain set b (e.g. `.pos_rmse`, m).

    Raises:
      InputError: for gains that are not a batch of gain sets.
    """
    if isinstance(gains, (list, tuple)):
        gains = stack_gains(gains)
    _check_batch(gains)
    if config is None:
        config = RolloutConfig(steps=reference.num_samples, check_collisions=world is not None)
    params = quad.QuadParams.tello() if params is None else params
    init_state = quad.rest_state(reference.pos[0]) if init_state is None else init_state
    world = open_world(reference.pos) if world is None else world
    wind = jnp.zeros(3, init_state.pos.dtype) if wind is None else wind
    return _batch_evaluator(config)(gains, reference, init_state, params, world, wind, inner)

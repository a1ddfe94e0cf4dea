"""The one flight step (cascade + vehicle + collision + divergence) and the one loop over it.

    step:  control.step -> quadrotor.rk4_step -> divergence freeze -> swept collision test
    loop:  lax.scan of the step over the reference, optionally in truncated-gradient windows,
           feeding each step's `StepRecord` to an `Accumulator` (or stacking them all)

Every function is pure over arrays (gains, reference, initial state, vehicle parameters, world,
wind, inner-loop parameters): the caller chooses jit, vmap (over any of them; worlds of one block
count vmap too) and grad. Everything static is `RolloutConfig`.

Timing convention: step k (k = 0 .. steps-1) starts at t_k = k dt from state x_k, applies the
command u_k computed from x_k and reference sample k, and ends at x_{k+1}. Record k holds t_k,
x_k, u_k and reference sample k, so record 0 is the initial state.

Crash rule: the robot cuboid (world.ROBOT_HALF_EXTENTS) against the NON-inflated world and its
boundary, open set, i.e. the centre point against `world.inflate(world)`, over every step-to-step
segment x_k -> x_{k+1} with the exact segment test (a collision between samples counts), from the
first step. (The course starts checking once the vehicle has reached the start point; every flight
here starts at its start point or within a disturbance offset of it, so checking from the first
step is the same for the first and the stricter for the second.) A world carrying a broad phase
that reaches the robot cuboid (`broadphase.with_grid(world, reach=ROBOT_HALF_EXTENTS)`) is checked
through it, with the same answers; one that does not reach is checked against every block.

Divergence rule: a state that is non-finite, or runs away (farther than `runaway_distance` from
the reference, faster than `max_speed`, spinning faster than `max_rate`) sets `diverged`; from then
on the vehicle is frozen at its last sane state (the controller keeps running on it and, clamped,
stays finite), so no NaN reaches a metric, loss or gradient.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from p2a_jax.flight import control
from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight.inner_loop import ControllerState, InnerLoopParams, StepInfo
from p2a_jax.flight.reference import Reference
from p2a_jax.flight.rollout_config import RolloutConfig
from p2a_jax.numerics import sum_sq3
from p2a_jax.runtime import host
from p2a_jax.world import broadphase
from p2a_jax.world.geometry import capped_clearance, clearance, segments_free
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, World, inflate

# ----------------------------------------------------------------------------- records


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlightState:
    """What the loop carries from step to step.

    Attributes:
      vehicle: quadrotor.QuadState x_k.
      controller: control.ControllerState, the PIDs' memory.
      diverged: () bool, the flight has diverged (the vehicle is frozen).
    """

    vehicle: quad.QuadState
    controller: ControllerState
    diverged: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepRecord:
    """What step k produced (see the module's timing convention).

    Attributes:
      state: quadrotor.QuadState x_k at t_k.
      u: (4,) normalised motor commands applied during step k.
      ref_pos: (3,) m, reference sample k.
      ref_vel: (3,) m/s.
      collided: () bool, the robot swept through a block or the boundary from x_k to x_{k+1}.
      clearance: () m, the robot cuboid's signed clearance at x_k (+inf when unchecked).
      diverged: () bool, the flight had diverged by the end of step k.
      info: control.StepInfo: what the cascade clamped, its throttle and torques.
    """

    state: quad.QuadState
    u: jax.Array
    ref_pos: jax.Array
    ref_vel: jax.Array
    collided: jax.Array
    clearance: jax.Array
    diverged: jax.Array
    info: StepInfo


class Accumulator(NamedTuple):
    """A reduction over a flight's steps, applied inside the scan (nothing stored per step).

    Attributes:
      init: () -> the initial accumulator pytree.
      update: (acc, record: StepRecord, extra) -> acc; `extra` is step k's slice of `run`'s
        `extras` (None when there are none).
    """

    init: Callable[[], Any]
    update: Callable[[Any, StepRecord, Any], Any]


# ----------------------------------------------------------------------------- the step


def _sane(state: quad.QuadState, ref_pos: jax.Array, config: RolloutConfig) -> jax.Array:
    """() bool: finite and not running away (the divergence rule)."""
    finite = jnp.all(jnp.isfinite(state.pos))
    for leaf in (state.vel, state.quat, state.omega, state.motor):
        finite = finite & jnp.all(jnp.isfinite(leaf))
    return (
        finite
        & (sum_sq3(state.pos - ref_pos) < config.runaway_distance**2)
        & (sum_sq3(state.vel) < config.max_speed**2)
        & (sum_sq3(state.omega) < config.max_rate**2)
    )


class _Sample(NamedTuple):
    """Step k's inputs: reference sample k and the wind over the step."""

    pos: jax.Array
    vel: jax.Array
    acc: jax.Array
    yaw: jax.Array
    wind: jax.Array


def _collision_check(world: World, cap: float | None = None):
    """check(a, b) -> (collided, clearance at a): the step's segment a -> b ((3,) m each) of the
    robot cuboid against the NON-inflated `world`. Through `world.grid` when it reaches the
    cuboid (decided in the compiled code: the reach is an array), else against every block; the
    answers are the same. With a `cap` (RolloutConfig.clearance_cap) the clearance is
    min(clearance, cap), and through a grid min(clearance, cap, broadphase.LEAST_ROOM cells): one
    row read (geometry.capped_clearance), no search for a far block."""
    cspace = inflate(world)  # world.inflate: no grid

    def against(w: World):
        def measure(a):
            if cap is None:
                return clearance(a, w)
            if w.grid is None:
                return jnp.minimum(clearance(a, w), cap)
            least = broadphase.LEAST_ROOM * w.grid.cell
            return jnp.minimum(capped_clearance(a, w), jnp.minimum(cap, least))

        def check(a, b):
            hit = ~segments_free(a[None], b[None], w)[0]
            return hit, measure(a[None])[0].astype(a.dtype)

        return check

    brute = against(cspace)
    if world.grid is None:
        return brute
    gridded = against(broadphase.attach(cspace, world.grid))
    reaches = jnp.all(world.grid.reach >= jnp.asarray(ROBOT_HALF_EXTENTS, jnp.float32))
    return lambda a, b: jax.lax.cond(reaches, gridded, brute, a, b)


def _make_step(config: RolloutConfig, gains, params, inner, world: World):
    """The flight step of one vehicle: (FlightState, _Sample) -> (FlightState, StepRecord)."""
    dt = config.dt
    check = _collision_check(world, config.clearance_cap) if config.check_collisions else None

    def step(carry: FlightState, x: _Sample):
        state = carry.vehicle
        u, ctrl, info = control.step(
            gains, inner, carry.controller, state, x.pos, x.vel, x.acc, x.yaw, dt
        )
        new_state = quad.rk4_step(state, u, params, x.wind, dt)
        diverged = carry.diverged | ~_sane(new_state, x.pos, config)
        # Freeze a diverged flight at its last sane state. The controller's memory needs no
        # freeze: from a finite state every PID term stays finite (clamped outputs and integrals),
        # and a select per memory leaf (and per tangent in forward mode) would cost a kernel each.
        new_state = jax.tree_util.tree_map(lambda a, b: jnp.where(diverged, a, b), state, new_state)
        if check is not None:
            collided, clear = check(state.pos, new_state.pos)
        else:
            collided = jnp.zeros((), bool)
            clear = jnp.full((), jnp.inf, state.pos.dtype)
        record = StepRecord(
            state=state,
            u=u,
            ref_pos=x.pos,
            ref_vel=x.vel,
            collided=collided,
            clearance=clear,
            diverged=diverged,
            info=info,
        )
        return FlightState(new_state, ctrl, diverged), record

    return step


# ----------------------------------------------------------------------------- the loop


def _tied(carry, inputs):
    """`carry` with a zero that depends on every floating leaf of `inputs` added to each of its
    floating leaves: the same values, but every leaf now carries whatever tangent and batch axis
    the inputs do.

    Under grad and vmap, scan finds by a fixpoint which leaves of its carry have a tangent (and
    which a batch axis): it traces the step again whenever a leaf that started without one (the
    PIDs' zero memory, a rest state, an accumulator's zero) gains one after a step, which in a
    closed loop every leaf does. Each pass retraces the whole flight step, and a piece loop
    (`flown`) nests one fixpoint inside another. Starting every leaf at the fixpoint's answer
    traces the step once per transformation: the refinement's step traces in about a quarter
    less time. Outside a trace nothing is done (no transformation to serve)."""
    if not host.is_traced(inputs):
        return carry
    sources = [
        jnp.ravel(x)[0]
        for x in jax.tree_util.tree_leaves(inputs)
        if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating) and x.size
    ]
    if not sources:
        return carry
    total = sum(sources[1:], sources[0])
    zero = jnp.where(jnp.isfinite(total), total * 0.0, 0.0)  # exactly 0 even for a nan or inf

    def tie(leaf):
        if not jnp.issubdtype(leaf.dtype, jnp.floating):
            return leaf
        return leaf + zero.astype(leaf.dtype)

    return jax.tree_util.tree_map(tie, carry)


def run(
    config: RolloutConfig,
    gains,
    reference: Reference,
    init_state: quad.QuadState,
    params: quad.QuadParams,
    world: World,
    wind,
    inner=None,
    accumulator: Accumulator | None = None,
    extras=None,
    flown=None,
):
    """Fly one vehicle: the only loop over the flight step.

    Args:
      config: RolloutConfig (steps, dt, the rules, remat and the gradient window).
      gains: control.Gains.
      reference: Reference with at least config.steps samples at config.dt.
      init_state: quadrotor.QuadState at t = 0.
      params: quadrotor.QuadParams (the true vehicle; the controller keeps its nominal model).
      world: the NON-inflated World (blocks and boundary), used when config.check_collisions;
        with a broad phase that reaches the robot cuboid (see the module doc) on large maps.
      wind: (3,) N constant or (steps, 3) N per step, world frame.
      inner: control.InnerLoopParams, default InnerLoopParams.default() (course() for the course's).
      accumulator: the reduction to apply inside the scan; None stacks every StepRecord.
      extras: pytree of (steps, ...) arrays handed to the accumulator step by step (e.g. times,
        sample weights), or None.
      flown: () int array or None: fly only the pieces (config.window, else config.piece
        steps each) that start before step `flown`; the later ones leave the carry as it is
        (no accumulator update) and record zeros. A multiple of the piece flies exactly that
        many steps (any other value: up to the next multiple); with neither a window nor a
        piece the whole flight is one piece. Unbatched
        (the same for every flight of a vmap), it skips the pieces' work; batched, every piece
        is flown and the skipped ones' results dropped.

    Returns:
      (final FlightState, the accumulator's value) or, without an accumulator, (final
      FlightState, StepRecord with a leading (steps,) axis).
    """
    n = config.steps
    if reference.pos.shape[0] < n:
        raise ValueError(
            f"the reference has {reference.pos.shape[0]} samples; config.steps = {n} needs at "
            "least that many"
        )
    inner = InnerLoopParams.default() if inner is None else inner
    dtype = init_state.pos.dtype
    wind = jnp.asarray(wind, dtype)
    if wind.ndim == 1:
        wind = jnp.broadcast_to(wind, (n, 3))
    elif wind.shape != (n, 3):
        raise ValueError(f"wind must be (3,) or ({n}, 3), got {wind.shape}")
    xs = _Sample(reference.pos[:n], reference.vel[:n], reference.acc[:n], reference.yaw[:n], wind)
    step = _make_step(config, gains, params, inner, world)
    carry = FlightState(
        vehicle=init_state,
        controller=jax.tree_util.tree_map(lambda x: x.astype(dtype), ControllerState.zeros()),
        diverged=jnp.zeros((), bool),
    )

    if accumulator is None:

        def body(c, x):
            return step(c, x[0])

        c0 = carry
    else:

        def body(c, x):
            flight, acc = c
            flight, record = step(flight, x[0])
            return (flight, accumulator.update(acc, record, x[1])), None

        c0 = (carry, accumulator.init())
    if config.remat:
        body = jax.checkpoint(body)
    c0 = _tied(c0, (gains, init_state, params, inner, xs, extras))
    inputs = (xs, extras)
    size = config.window or (config.piece if flown is not None else 0) or n
    if size == n:
        out, ys = jax.lax.scan(body, c0, inputs)
    else:
        shaped = jax.tree_util.tree_map(
            lambda a: a.reshape((n // size, size) + a.shape[1:]), inputs
        )

        def run_piece(c, x):
            if config.window:
                # Truncation: no gradient flows into an earlier window through the closed loop.
                flight = c if accumulator is None else c[0]
                flight = dataclasses.replace(
                    flight,
                    vehicle=jax.lax.stop_gradient(flight.vehicle),
                    controller=jax.lax.stop_gradient(flight.controller),
                )
                c = flight if accumulator is None else (flight, c[1])
            return jax.lax.scan(body, c, x)

        if flown is None:
            out, ys = jax.lax.scan(run_piece, c0, shaped)
        else:

            def hold(c, x):
                records = jax.eval_shape(run_piece, c, x)[1]
                return c, jax.tree_util.tree_map(lambda r: jnp.zeros(r.shape, r.dtype), records)

            def maybe_piece(c, x):
                index, x = x
                return jax.lax.cond(index * size < flown, run_piece, hold, c, x)

            out, ys = jax.lax.scan(maybe_piece, c0, (jnp.arange(n // size), shaped))
        if ys is not None:
            ys = jax.tree_util.tree_map(lambda a: a.reshape((n,) + a.shape[2:]), ys)
    return out if accumulator is not None else (out, ys)

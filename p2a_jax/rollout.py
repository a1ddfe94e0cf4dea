"""Closed-loop flights: the cascade (control.step) and the vehicle (quadrotor.rk4_step) in one
lax.scan at the control rate, with per-step collision checks and flight metrics.

Two factories share one scan body:

  * `make_rollout(config) -> simulate(...) -> FlightLog`: every step recorded (plots, CSV, tests);
    `metrics(log, reference, config)` reduces a log to `FlightMetrics`.
  * `make_evaluate(config) -> evaluate(...) -> FlightMetrics`: the same flight with the metrics
    accumulated inside the scan and nothing stored per step, for large batches, sweeps and
    gradient-based tuning.

Both return pure functions of arrays only (gains, reference, initial state, vehicle parameters,
world, wind, inner-loop parameters): the caller chooses jit, vmap (over any of them; worlds of the
same block count vmap too) and grad. Everything static (step count, dt, tolerances, whether
collisions are checked) is `RolloutConfig`.

Timing convention: step k (k = 0 .. steps-1) starts at t_k = k dt from state x_k, applies the
command u_k computed from x_k and reference sample k, and ends at x_{k+1}. Log row k holds t_k,
x_k, u_k and reference sample k, so row 0 is the initial state.

Collisions: the robot cuboid (world.ROBOT_HALF_EXTENTS) against the NON-inflated world and its
boundary, open set, i.e. the centre point against `world.inflate(world)`. Checking starts at the
first step whose state lies within `start_tolerance` of reference sample 0 (the course: "once the
vehicle has reached the start point") and then covers every step-to-step segment x_k -> x_{k+1}
with the exact segment test, so a collision between samples is caught too.

Divergence: a state that is non-finite, or runs away (farther than `runaway_distance` from the
reference, faster than `max_speed`, spinning faster than `max_rate`) sets `diverged`; from then on
the vehicle is frozen at its last sane state (the controller keeps running on it, finite), so no
NaN propagates into the metrics or their gradients.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax import control
from p2a_jax import quadrotor as quad
from p2a_jax.geometry import clearance, segments_free
from p2a_jax.world import World, inflate, make_world

# ----------------------------------------------------------------------------- reference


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


def open_world(points, margin: float = 100.0) -> World:
    """A World with no blocks and a boundary `margin` m beyond the bounding box of `points` (N, 3):
    for flights without obstacles (the boundary is then never reached by a sane flight)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    return make_world(np.concatenate([lo, hi]))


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


# ----------------------------------------------------------------------------- configuration


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static settings of a flight (hashable; a change recompiles).

    Attributes:
      steps: number of control steps (the reference needs at least this many samples).
      dt: s, control and integration period.
      check_collisions: check the robot cuboid against the world every step.
      goal_tolerance: m, the goal (the reference's last sample) counts as reached within this.
      start_tolerance: m, collision checking starts once within this of reference sample 0.
      runaway_distance: m, farther than this from the reference counts as diverged.
      max_speed: m/s, faster counts as diverged.
      max_rate: rad/s, body rates above this count as diverged.
      remat: recompute each step in the backward pass instead of storing its intermediates
        (jax.checkpoint on the scan body): memory O(steps x carry) instead of O(steps x step
        intermediates) for gradients of large batches; slower gradients on a CPU (measured).
      unroll: scan unroll factor (a speed knob; results are identical). Measured on one core
        with `compiler_options()`, one 2000-step flight: forward pass 2.7 / 2.3-2.6 / 2.2 ms with
        1 / 2 / 3, its forward-mode gradient 10.4 / 9.8 / 10.9 ms; unroll >= 4 compiles for
        minutes under jax.grad.
      packed_vjp: give each step a custom VJP (jax.custom_vjp around jax.vjp of the step) that
        stores the step's residuals in one flat array per dtype instead of the ~170 separate
        stacked arrays lax.scan's own autodiff keeps; the same gradient (to float rounding).
        Measured 1.3x faster jax.grad on a CPU while the divergence freeze still selected the
        controller's memory; since that went, slower (one flight on one core 39 vs 37 ms, a
        batch of 32 230 vs 185 ms, with `compiler_options()`). Reverse mode only: jax.jvp /
        jacfwd through the flight then raise (leave it off for forward mode). Exclusive with
        remat.
    """

    steps: int
    dt: float = 0.01
    check_collisions: bool = True
    goal_tolerance: float = 0.1
    start_tolerance: float = 0.1
    runaway_distance: float = 50.0
    max_speed: float = 100.0
    max_rate: float = 200.0
    remat: bool = False
    unroll: int = 1
    packed_vjp: bool = False


#: XLA options for compiling flights on a CPU (see `compiler_options`).
CPU_COMPILER_OPTIONS = {
    # The classic elemental fusion emitter: the per-step kernels of forward-mode tangents run
    # faster than with the newer fusion emitters.
    "xla_cpu_use_fusion_emitters": False,
    # AVX-512-wide vectors where the CPU has them (the 18 tangents of a forward-mode gradient).
    "xla_cpu_prefer_vector_width": 512,
    # Region-analysis copy insertion: fewer copies of the loop carry per step.
    "xla_cpu_copy_insertion_use_region_analysis": True,
}


def compiler_options() -> dict:
    """XLA compiler options for jit-compiling flights on the default backend: pass them as
    `jax.jit(fn, compiler_options=compiler_options())`. Speed only; results agree to float32
    rounding.

    On a CPU, `CPU_COMPILER_OPTIONS`. Measured on this project's 2-core Xeon (bench_rollout.py
    --pin-one-core against --xla-defaults, one 2000-step flight): forward pass 3.0-3.1 -> 2.7-2.8
    ms, its forward-mode gradient over the 18 gains 14.7-14.9 -> 10.2-10.4 ms, reverse mode
    41-42 -> 37-38 ms. Per compilation rather than in XLA_FLAGS because there the first two make the
    planner's loop compile 4x slower (1.7 -> 7.8 s). Elsewhere (GPU), none.
    """
    return dict(CPU_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else {}


# ----------------------------------------------------------------------------- results


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlightLog:
    """Every step of one flight (T = config.steps rows; row k is the state at t_k, see module doc).

    Attributes:
      times: (T,) s.
      pos: (T, 3) m, world frame.
      vel: (T, 3) m/s, world frame.
      quat: (T, 4) unit quaternion (w, x, y, z), body to world.
      omega: (T, 3) rad/s, body rates.
      u: (T, 4) normalised motor commands applied during step k.
      ref_pos: (T, 3) m, reference sample k.
      ref_vel: (T, 3) m/s.
      checking: (T,) bool, collision checking active at step k.
      collided: (T,) bool, the robot swept through an obstacle or the boundary from x_k to x_{k+1}.
      clearance: (T,) m, the robot cuboid's clearance at x_k (+inf when collisions are not checked).
      diverged: (T,) bool, the flight had diverged by the end of step k.
      info: control.StepInfo with (T,) saturation flags, (T,) throttle, (T, 3) torques.
      final: quadrotor.QuadState after the last step.
    """

    times: jax.Array
    pos: jax.Array
    vel: jax.Array
    quat: jax.Array
    omega: jax.Array
    u: jax.Array
    ref_pos: jax.Array
    ref_vel: jax.Array
    checking: jax.Array
    collided: jax.Array
    clearance: jax.Array
    diverged: jax.Array
    info: control.StepInfo
    final: quad.QuadState


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlightMetrics:
    """Summary of one flight; every field a () array.

    Attributes:
      pos_rmse: m, sqrt(mean_k |x_k - r_k|^2), position tracking RMSE.
      vel_rmse: m/s, the same for velocity.
      max_pos_error: m, max_k |x_k - r_k|.
      final_pos_error: m, |x_T - r_{T-1}| after the last step.
      min_clearance: m, least robot-cuboid clearance while checking (+inf when unchecked).
      collided: bool, any checked step collided.
      collision_time: s, the first colliding step's t_k (+inf if none).
      reached_goal: bool, some x_k came within goal_tolerance of the reference's last sample.
      goal_time: s, the first such t_k (+inf if never).
      saturated_fraction: fraction of steps whose motor commands were clipped to [0, 1].
      diverged: bool, the flight diverged (see module doc); the other metrics then describe the
        frozen vehicle.
    """

    pos_rmse: jax.Array
    vel_rmse: jax.Array
    max_pos_error: jax.Array
    final_pos_error: jax.Array
    min_clearance: jax.Array
    collided: jax.Array
    collision_time: jax.Array
    reached_goal: jax.Array
    goal_time: jax.Array
    saturated_fraction: jax.Array
    diverged: jax.Array


# ----------------------------------------------------------------------------- the scan body


def _sq(v: jax.Array) -> jax.Array:
    return v[0] * v[0] + v[1] * v[1] + v[2] * v[2]


def _safe_sqrt(x: jax.Array) -> jax.Array:
    """sqrt with a finite gradient at 0 (errors are exactly zero at the start of a flight)."""
    return jnp.sqrt(jnp.maximum(x, 1e-18))


def _sane(state: quad.QuadState, ref_pos: jax.Array, config: RolloutConfig) -> jax.Array:
    """() bool: finite and not running away."""
    finite = functools.reduce(
        jnp.logical_and, [jnp.all(jnp.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(state)]
    )
    return (
        finite
        & (_sq(state.pos - ref_pos) < config.runaway_distance**2)
        & (_sq(state.vel) < config.max_speed**2)
        & (_sq(state.omega) < config.max_rate**2)
    )


def _packed_vjp(step):
    """`step(consts, carry, xs) -> (carry, record)` with a custom VJP whose residuals are one flat
    array per dtype (see RolloutConfig.packed_vjp). Under lax.scan each residual leaf becomes its
    own stacked (T, ...) buffer and, on XLA's CPU backend, its own kernel per step; packing them
    keeps one buffer per dtype. The structure of the residuals is recorded while the forward rule
    is traced (always before the backward rule) and is static."""
    layout = {}

    @jax.custom_vjp
    def packed(consts, carry, xs):
        return step(consts, carry, xs)

    def fwd(consts, carry, xs):
        out, vjp_fn = jax.vjp(step, consts, carry, xs)
        leaves, treedef = jax.tree_util.tree_flatten(vjp_fn)
        layout["treedef"] = treedef
        layout["leaves"] = [(jnp.shape(x), jnp.result_type(x)) for x in leaves]
        groups = {}
        for x in leaves:
            groups.setdefault(str(jnp.result_type(x)), []).append(jnp.ravel(x))
        return out, {k: jnp.concatenate(v) for k, v in groups.items()}

    def bwd(res, ct):
        offsets, leaves = dict.fromkeys(res, 0), []
        for shape, dtype in layout["leaves"]:
            key, size = str(dtype), math.prod(shape)
            leaves.append(res[key][offsets[key] : offsets[key] + size].reshape(shape))
            offsets[key] += size
        return jax.tree_util.tree_unflatten(layout["treedef"], leaves)(ct)

    packed.defvjp(fwd, bwd)
    return packed


def _make_body(config: RolloutConfig, gains, params, inner, cspace: World, start: jax.Array):
    """The per-step transition of one vehicle: (carry, xs_k) -> (carry, step record)."""
    if config.remat and config.packed_vjp:
        raise ValueError("RolloutConfig: remat and packed_vjp are exclusive; choose one")
    step = _make_step(config)
    consts = (gains, params, inner, cspace, start)
    if config.packed_vjp:
        packed = _packed_vjp(step)
        return lambda carry, xs: packed(consts, carry, xs)

    def body(carry, xs):
        return step(consts, carry, xs)

    return jax.checkpoint(body) if config.remat else body


def _make_step(config: RolloutConfig):
    """The transition with its loop-invariant inputs explicit (custom_vjp needs them as
    arguments): (consts, carry, xs_k) -> (carry, step record)."""
    dt = config.dt

    def body(consts, carry, xs):
        gains, params, inner, cspace, start = consts
        state, ctrl, started, diverged = carry
        ref_pos, ref_vel, ref_acc, ref_yaw, wind = xs
        u, new_ctrl, info = control.step(
            gains, inner, ctrl, state, ref_pos, ref_vel, ref_acc, ref_yaw, dt
        )
        new_state = quad.rk4_step(state, u, params, wind, dt)
        now_diverged = diverged | ~_sane(new_state, ref_pos, config)
        # Freeze a diverged flight at its last sane state. The controller's memory needs no
        # freeze: from a finite state every PID term stays finite (clamped outputs and integrals),
        # and one select per memory leaf (and per tangent in forward mode) cost 25% of the
        # forward-mode gradient's time (measured: 20.1 -> 14.9 ms per flight on one core).
        keep = lambda a, b: jnp.where(now_diverged, a, b)  # noqa: E731
        new_state = jax.tree_util.tree_map(keep, state, new_state)
        checking = started | (_sq(state.pos - start) <= config.start_tolerance**2)
        if config.check_collisions:
            free = segments_free(state.pos[None], new_state.pos[None], cspace)[0]
            collided = checking & ~free
            clear = clearance(state.pos[None], cspace)[0].astype(state.pos.dtype)
            clear = jnp.where(checking, clear, jnp.inf)
        else:
            collided = jnp.zeros((), bool)
            clear = jnp.full((), jnp.inf, state.pos.dtype)
        record = dict(
            state=state,
            u=u,
            ref_pos=ref_pos,
            ref_vel=ref_vel,
            checking=checking,
            collided=collided,
            clearance=clear,
            diverged=now_diverged,
            info=info,
        )
        return (new_state, new_ctrl, checking, now_diverged), record

    return body


def _prepare(config, gains, reference, init_state, params, world, wind, inner):
    if reference.pos.shape[0] < config.steps:
        raise ValueError(
            f"the reference has {reference.pos.shape[0]} samples; config.steps = {config.steps} "
            "needs at least that many"
        )
    inner = control.InnerLoopParams.course() if inner is None else inner
    wind = jnp.asarray(wind, init_state.pos.dtype)
    if wind.ndim == 1:
        wind = jnp.broadcast_to(wind, (config.steps, 3))
    elif wind.shape != (config.steps, 3):
        raise ValueError(f"wind must be (3,) or ({config.steps}, 3), got {wind.shape}")
    n = config.steps
    xs = (reference.pos[:n], reference.vel[:n], reference.acc[:n], reference.yaw[:n], wind)
    cspace = inflate(world)
    body = _make_body(config, gains, params, inner, cspace, reference.pos[0])
    carry = (init_state, control.ControllerState.zeros(), jnp.zeros((), bool), jnp.zeros((), bool))
    carry = jax.tree_util.tree_map(
        lambda x: x.astype(init_state.pos.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
        carry,
    )
    return body, carry, xs


def make_rollout(config: RolloutConfig):
    """Build `simulate(gains, reference, init_state, params, world, wind, inner=None) -> FlightLog`.

    simulate's arguments (all arrays; vmap over any of them):
      gains: control.Gains.
      reference: Reference with at least config.steps samples at config.dt.
      init_state: quadrotor.QuadState at t = 0.
      params: quadrotor.QuadParams (the true vehicle; the controller keeps its nominal model).
      world: the NON-inflated World (blocks and boundary), used when config.check_collisions.
      wind: (3,) N constant or (steps, 3) N per step, world frame.
      inner: control.InnerLoopParams, default the course's.
    """

    def simulate(gains, reference, init_state, params, world, wind, inner=None) -> FlightLog:
        body, carry, xs = _prepare(
            config, gains, reference, init_state, params, world, wind, inner
        )
        (final, _, _, _), rec = jax.lax.scan(body, carry, xs, unroll=config.unroll)
        s = rec["state"]
        times = config.dt * jnp.arange(config.steps, dtype=s.pos.dtype)
        return FlightLog(
            times=times, pos=s.pos, vel=s.vel, quat=s.quat, omega=s.omega, u=rec["u"],
            ref_pos=rec["ref_pos"], ref_vel=rec["ref_vel"], checking=rec["checking"],
            collided=rec["collided"], clearance=rec["clearance"], diverged=rec["diverged"],
            info=rec["info"], final=final,
        )  # fmt: skip

    return simulate


def _first_time(flags: jax.Array, times: jax.Array) -> jax.Array:
    """() the first t_k where flags (T,) holds, +inf if never."""
    return jnp.min(jnp.where(flags, times, jnp.inf))


def metrics(log: FlightLog, reference: Reference, config: RolloutConfig) -> FlightMetrics:
    """Reduce a FlightLog to FlightMetrics (the goal is reference.pos[-1]). Works under jit/vmap."""
    dtype = log.pos.dtype
    pos_sq = jnp.sum(jnp.square(log.pos - log.ref_pos), axis=-1)
    vel_sq = jnp.sum(jnp.square(log.vel - log.ref_vel), axis=-1)
    goal = reference.pos[-1].astype(dtype)
    in_goal = jnp.sum(jnp.square(log.pos - goal[None]), axis=-1) <= config.goal_tolerance**2
    return FlightMetrics(
        pos_rmse=_safe_sqrt(jnp.mean(pos_sq)),
        vel_rmse=_safe_sqrt(jnp.mean(vel_sq)),
        max_pos_error=_safe_sqrt(jnp.max(pos_sq)),
        final_pos_error=_safe_sqrt(_sq(log.final.pos - log.ref_pos[-1])),
        min_clearance=jnp.min(log.clearance),
        collided=jnp.any(log.collided),
        collision_time=_first_time(log.collided, log.times),
        reached_goal=jnp.any(in_goal),
        goal_time=_first_time(in_goal, log.times),
        saturated_fraction=jnp.mean(log.info.motor_clipped.astype(dtype)),
        diverged=log.diverged[-1],
    )


def make_evaluate(config: RolloutConfig):
    """Build `evaluate(gains, reference, init_state, params, world, wind, inner=None)
    -> FlightMetrics`: the flight of `make_rollout` with the metrics accumulated inside the scan
    (no per-step arrays are kept), equal to `metrics(simulate(...), reference, config)`.
    Same arguments as simulate; differentiate a loss of its metrics with jax.grad."""

    def evaluate(gains, reference, init_state, params, world, wind, inner=None) -> FlightMetrics:
        body, carry, xs = _prepare(
            config, gains, reference, init_state, params, world, wind, inner
        )
        dtype = init_state.pos.dtype
        goal = reference.pos[-1].astype(dtype)
        times = config.dt * jnp.arange(config.steps, dtype=dtype)
        inf = jnp.full((), jnp.inf, dtype)
        zero = jnp.zeros((), dtype)
        acc0 = dict(
            pos_sq=zero, vel_sq=zero, max_sq=zero, min_clear=inf, collision_time=inf,
            goal_time=inf, saturated=zero,
        )  # fmt: skip

        def outer(c, xs_t):
            inner_carry, acc = c
            xs_k, t = xs_t
            inner_carry, rec = body(inner_carry, xs_k)
            s = rec["state"]
            pos_sq = _sq(s.pos - rec["ref_pos"])
            in_goal = _sq(s.pos - goal) <= config.goal_tolerance**2
            acc = dict(
                pos_sq=acc["pos_sq"] + pos_sq,
                vel_sq=acc["vel_sq"] + _sq(s.vel - rec["ref_vel"]),
                max_sq=jnp.maximum(acc["max_sq"], pos_sq),
                min_clear=jnp.minimum(acc["min_clear"], rec["clearance"]),
                collision_time=jnp.minimum(
                    acc["collision_time"], jnp.where(rec["collided"], t, jnp.inf)
                ),
                goal_time=jnp.minimum(acc["goal_time"], jnp.where(in_goal, t, jnp.inf)),
                saturated=acc["saturated"] + rec["info"].motor_clipped.astype(dtype),
            )
            return (inner_carry, acc), None

        ((final, _, _, diverged), acc), _ = jax.lax.scan(
            outer, (carry, acc0), (xs, times), unroll=config.unroll
        )
        n = config.steps
        return FlightMetrics(
            pos_rmse=_safe_sqrt(acc["pos_sq"] / n),
            vel_rmse=_safe_sqrt(acc["vel_sq"] / n),
            max_pos_error=_safe_sqrt(acc["max_sq"]),
            final_pos_error=_safe_sqrt(_sq(final.pos - xs[0][-1])),
            min_clearance=acc["min_clear"],
            collided=jnp.isfinite(acc["collision_time"]),
            collision_time=acc["collision_time"],
            reached_goal=jnp.isfinite(acc["goal_time"]),
            goal_time=acc["goal_time"],
            saturated_fraction=acc["saturated"] / n,
            diverged=diverged,
        )

    return evaluate

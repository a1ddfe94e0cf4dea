"""Gradient-based tuning of the 18 PID gains with optax, and the random-search baseline.

The loss of one flight (a reference flown under randomised conditions) is

    J = sum_k m_k (|x_k - r_k|^2 + w_v |v_k - r'_k|^2) / sum_k m_k      tracking, m^2
      + w_sat mean_k sum_i (relu(u_i - 1)^2 + relu(-u_i)^2)               saturation (pre-clip u)
      + w_clear sum_k m_k relu(c_min - c_k)^2 / sum_k m_k                 lost clearance, m^2

with m_k the reference's sample weights (1 while the reference moves and for a settling second
after it, 0 on the padding that brings every reference to one length), u the mixer's commands
before clipping and c_k the robot cuboid's signed clearance (geometry.clearance in the inflated
world). The batch objective is the mean over flights of log(J) (TuneConfig.loss = "log"; scale
free, so a reference that is already tracked well counts as much as a hard one) or of J ("mean").

Conditions drawn per flight (`sample_conditions`): an initial position offset (uniform in a ball),
mass and thrust scale (uniform +-10%), and a gusting wind (`rollout.gust_wind`, random mean).

Gains are parameterised as gains = exp(theta): always positive, scale free (Adam then changes every
gain by about the same factor per step), and able to approach zero. A gain that starts at exactly 0
(the report's ki and kd) starts at TuneConfig.zero_gain (0.05) instead, as log(0) is -inf; that
is small enough not to change a flight much and large enough for Adam's multiplicative steps to
reach a useful integral gain within a short run.

The flight is simulated here rather than with rollout.make_evaluate because tuning needs three
things that function does not offer: truncated backpropagation (the carried vehicle and controller
state pass through jax.lax.stop_gradient every `window` steps, so the gradient of a long flight
does not explode through the closed loop), smooth penalties (saturation and clearance), and sample
weights. The physics is the same: control.step then quadrotor.rk4_step at dt, the log convention of
rollout.py (row k holds x_k and reference sample k) and its divergence freeze (a state that is not
finite or runs away freezes the flight, so no NaN reaches a loss or gradient). The tests check the
RMSE against rollout.make_evaluate.

`tune` and `random_search` are host-level loops (their step counts and early stopping are Python
control flow); every function they are built from is pure and works under jit and vmap.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from p2a_jax import budget, control, geometry, spline
from p2a_jax import quadrotor as quad
from p2a_jax.errors import InputError
from p2a_jax.rollout import (
    Reference,
    compiler_options,
    gust_wind,
    make_reference,
    reference_from_course,
)
from p2a_jax.world import World, inflate, make_world, pad_blocks

#: The report's tuning ladder, in order of difficulty.
LADDER = ("hover", "line", "climb", "accel", "helix")
#: Every built-in reference family `build_references` knows (`spline`: min-snap splines through
#: random waypoints in open space; `map`: collision-free splines through random free paths in the
#: project maps).
FAMILIES = LADDER + ("spline", "map")
#: The course's helix (next to a source checkout); `helix` falls back to an analytic one.
COURSE_HELIX = Path(__file__).resolve().parent.parent.parent / "shared" / "reference" / "MP.csv"
#: Seconds after a reference ends that still count in its tracking error (settling at the goal).
SETTLE_S = 1.0


# ----------------------------------------------------------------------------- configuration


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Static settings of tuning (hashable; a change recompiles).

    Attributes:
      steps: optimiser steps (at most; early stopping may end sooner).
      learning_rate: Adam's initial step (in log-gain units), cosine-decayed to 10% of it.
      batch: flights per step (references cycled, conditions drawn afresh each step).
      horizon: control steps per training flight (references are cut or padded to it).
      window: truncated-backpropagation window in control steps (0: backpropagate the whole
        flight); must divide horizon.
      clip_norm: global-norm clip of the gradient.
      val_every: validate every this many steps (and before the first).
      patience: stop after this many validations without improvement (0: never stop early).
      val_conditions: randomised conditions per validation reference (fixed for the run).
      loss: "log" (mean over flights of log J) or "mean" (mean of J).
      vel_weight: w_v, s^2.
      sat_weight: w_sat, m^2.
      clear_weight: w_clear.
      clear_margin: m, c_min, clearance below which the penalty starts.
      offset: m, radius of the initial position offset.
      mass_range: relative half-range of the mass (0.1: +-10%).
      thrust_range: relative half-range of the thrust scale.
      wind_mean: N, half-range of the wind's mean force per axis.
      wind_sigma: N, the gusts' standard deviation per axis.
      wind_tau: s, the gusts' correlation time.
      zero_gain: the value a gain that is exactly 0 starts from.
      dt: s, control period.
      runaway_distance: m, farther than this from the reference freezes the flight (diverged).
      optimizer: "adam" (stochastic: `batch` flights a step under fresh conditions) or "lbfgs"
        (L-BFGS with a zoom line search on a deterministic objective: every training scenario
        under fixed conditions each evaluation, `tune`'s `conditions` or one draw of
        max(1, batch // N) per scenario; every line-search evaluation's flights are counted).
        learning_rate, clip_norm and rollback apply to Adam only.
      rollback: when a validation RMSE exceeds `rollback` times the best so far, return to the
        best-validated gains and optimiser state and halve the step (0: off). The objective
        keeps improving as the gains approach the stability boundary and then falls off a cliff;
        rolling back lets the descent creep along the edge instead of stopping at the first fall.
      gain_margin: fly every other training flight with all 18 gains (1 + gain_margin) times
        higher (0: off), so the objective prices gains whose stability edge lies close above
        them, like a classical gain margin. Measured over tune_pid's ten seeds (README): 0.5
        (the default) meets ">= 3.5x, none worse" on 6 of 10 seeds against 5 for 0, mean 3.17x
        against 2.78x, 2 test references worse in all against 5.
    """

    steps: int = 100
    learning_rate: float = 0.015
    batch: int = 16
    horizon: int = 600
    window: int = 200
    clip_norm: float = 1.0
    val_every: int = 5
    patience: int = 6
    val_conditions: int = 8
    loss: str = "log"
    vel_weight: float = 0.05
    sat_weight: float = 0.1
    clear_weight: float = 100.0
    clear_margin: float = 0.05
    offset: float = 0.2
    mass_range: float = 0.1
    thrust_range: float = 0.1
    wind_mean: float = 0.02
    wind_sigma: float = 0.02
    wind_tau: float = 1.0
    zero_gain: float = 0.05
    dt: float = 0.01
    runaway_distance: float = 20.0
    rollback: float = 0.0
    optimizer: str = "adam"
    gain_margin: float = 0.5

    def __post_init__(self):
        positive = ("steps", "batch", "horizon", "val_every", "val_conditions")
        for name in positive:
            if getattr(self, name) < 1:
                raise InputError(f"tuning: {name} = {getattr(self, name)}; it must be >= 1")
        if self.window < 0 or (self.window and self.horizon % self.window):
            raise InputError(
                f"tuning: window {self.window} must be 0 or divide horizon {self.horizon}"
            )
        if self.loss not in ("log", "mean"):
            raise InputError(f"tuning: loss {self.loss!r}; use 'log' or 'mean'")
        if not (self.learning_rate > 0 and self.clip_norm > 0 and self.dt > 0):
            raise InputError("tuning: learning_rate, clip_norm and dt must be positive")
        if not 0 < self.zero_gain < 1:
            raise InputError(f"tuning: zero_gain {self.zero_gain}; use a small positive value")
        if self.optimizer not in ("adam", "lbfgs"):
            raise InputError(f"tuning: optimizer {self.optimizer!r}; use 'adam' or 'lbfgs'")
        if self.optimizer == "lbfgs" and self.rollback:
            raise InputError("tuning: rollback is for Adam; L-BFGS has its own line search")
        if self.rollback and self.rollback <= 1.0:
            raise InputError(f"tuning: rollback {self.rollback}; use 0 (off) or a factor > 1")
        if not 0.0 <= self.gain_margin <= 10.0:
            raise InputError(f"tuning: gain_margin {self.gain_margin}; use 0 (off) to 10")


# ----------------------------------------------------------------------------- pytrees


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """A reference to fly, with its sample weights and the world it is flown in.

    Attributes:
      reference: rollout.Reference, (T, 3) pos m / vel m/s / acc m/s^2, (T,) yaw rad, world frame.
      mask: (T,) weight of each sample in the tracking error (0 on padding).
      cspace: the configuration space (world.inflate of the obstacle world, blocks padded to a
        common count so scenarios stack).
    """

    reference: Reference
    mask: jax.Array
    cspace: World


@dataclasses.dataclass(frozen=True)
class ScenarioSet:
    """Named scenarios stacked for vmap (host-side container, not a pytree).

    Attributes:
      scenarios: Scenario with a leading (N,) axis on every leaf.
      names: (N,) a name per scenario.
    """

    scenarios: Scenario
    names: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.names)

    @property
    def num_samples(self) -> int:
        return int(self.scenarios.mask.shape[-1])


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


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FlightStats:
    """What one flight scored; every field a () array.

    Attributes:
      loss: J of the module docstring (before the log).
      pos_rmse: m, weighted position tracking RMSE.
      vel_rmse: m/s, weighted velocity tracking RMSE.
      max_pos_error: m, largest position error at a weighted sample.
      min_clearance: m, least robot-cuboid clearance over the flight.
      saturation: mean per step of the squared command excess beyond [0, 1].
      saturated_fraction: fraction of steps with a motor command clipped.
      diverged: bool, the flight froze (non-finite or runaway state).
      crashed: bool, diverged or the robot touched a block or the boundary.
    """

    loss: jax.Array
    pos_rmse: jax.Array
    vel_rmse: jax.Array
    max_pos_error: jax.Array
    min_clearance: jax.Array
    saturation: jax.Array
    saturated_fraction: jax.Array
    diverged: jax.Array
    crashed: jax.Array


# ----------------------------------------------------------------------------- parameters


def params_from_gains(gains: control.Gains, zero_gain: float = 0.05) -> jax.Array:
    """(6, 3) unconstrained theta = log(max(gains, zero_gain) where 0) in GAIN_NAMES order."""
    g = gains.stack()
    return jnp.log(jnp.where(g > 0, g, zero_gain))


def gains_from_params(theta: jax.Array) -> control.Gains:
    """Gains = exp(theta) for theta (6, 3): every gain strictly positive."""
    return control.Gains.unstack(jnp.exp(theta))


# ----------------------------------------------------------------------------- conditions


def sample_conditions(key, config: TuneConfig, steps: int) -> Conditions:
    """Draw one flight's conditions (write-for-one; vmap over keys). steps: static H."""
    k_dir, k_rad, k_mass, k_thrust, k_mean, k_gust = jax.random.split(key, 6)
    direction = jax.random.normal(k_dir, (3,))
    direction = direction / jnp.sqrt(jnp.maximum(jnp.sum(direction * direction), 1e-12))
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


def draw_conditions(key, config: TuneConfig, shape: tuple[int, ...], steps: int) -> Conditions:
    """Conditions with leading axes `shape` (e.g. (N, C)), one independent draw per entry."""
    keys = jax.random.split(key, math.prod(shape))
    conds = jax.vmap(lambda k: sample_conditions(k, config, steps))(keys)
    return jax.tree_util.tree_map(lambda x: x.reshape(shape + x.shape[1:]), conds)


# ----------------------------------------------------------------------------- the flight


def _sq(v):
    return v[0] * v[0] + v[1] * v[1] + v[2] * v[2]


def _sqrt(x):
    return jnp.sqrt(jnp.maximum(x, 1e-18))


def make_flight(config: TuneConfig, steps: int, window: int | None = None):
    """Build `flight(gains, scenario, conditions, inner=None) -> FlightStats` for one flight of
    `steps` control steps (the scenario needs >= steps samples, the conditions' wind >= steps rows).

    window: truncated-backpropagation window (None: config.window; 0: none); must divide steps.
    The function is pure, for one flight: vmap over gains, scenarios and conditions outside.
    """
    window = config.window if window is None else window
    window = window or steps
    if steps % window:
        raise InputError(f"tuning: window {window} must divide the flight's {steps} steps")
    dt = config.dt

    def flight(gains, scenario: Scenario, cond: Conditions, inner=None) -> FlightStats:
        inner = control.InnerLoopParams.course() if inner is None else inner
        ref = scenario.reference
        params = quad.QuadParams.tello(mass=cond.mass, thrust_scale=cond.thrust_scale)
        state = quad.rest_state(ref.pos[0] + cond.offset)
        xs = (ref.pos, ref.vel, ref.acc, ref.yaw, cond.wind, scenario.mask)
        xs = tuple(x[:steps].reshape((steps // window, window) + x.shape[1:]) for x in xs)

        def step(carry, x):
            state, ctrl, diverged, acc = carry
            rp, rv, ra, ry, wind, m = x
            u, new_ctrl, info = control.step(gains, inner, ctrl, state, rp, rv, ra, ry, dt)
            new_state = quad.rk4_step(state, u, params, wind, dt)
            leaves = jax.tree.leaves(new_state)
            finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(v)) for v in leaves]))
            sane = finite & (_sq(new_state.pos - rp) < config.runaway_distance**2)
            now_diverged = diverged | ~sane
            keep = lambda a, b: jnp.where(now_diverged, a, b)  # noqa: E731
            new_state = jax.tree.map(keep, state, new_state)  # (memory: see rollout._make_step)
            e_pos = _sq(state.pos - rp)
            raw = control.mix(info.throttle, info.torque)
            excess = jnp.sum(jnp.square(jax.nn.relu(raw - 1.0)) + jnp.square(jax.nn.relu(-raw)))
            clear = geometry.clearance(state.pos[None], scenario.cspace)[0]
            acc = dict(
                pos=acc["pos"] + m * e_pos,
                vel=acc["vel"] + m * _sq(state.vel - rv),
                weight=acc["weight"] + m,
                max=jnp.maximum(acc["max"], jnp.where(m > 0, e_pos, 0.0)),
                clear=jnp.minimum(acc["clear"], clear),
                clear_pen=acc["clear_pen"]
                + m * jnp.square(jax.nn.relu(config.clear_margin - clear)),
                sat=acc["sat"] + excess,
                clipped=acc["clipped"] + info.motor_clipped.astype(jnp.float32),
            )
            return (new_state, new_ctrl, now_diverged, acc), None

        step = jax.checkpoint(step)

        def run_window(carry, xw):
            state, ctrl, diverged, acc = carry
            # Truncation: no gradient flows into an earlier window through the closed loop.
            state, ctrl = jax.lax.stop_gradient((state, ctrl))
            carry, _ = jax.lax.scan(step, (state, ctrl, diverged, acc), xw)
            return carry, None

        zero = jnp.zeros((), jnp.float32)
        acc0 = dict(
            pos=zero, vel=zero, weight=zero, max=zero, clear=jnp.full((), jnp.inf), clear_pen=zero,
            sat=zero, clipped=zero,
        )  # fmt: skip
        carry = (state, control.ControllerState.zeros(), jnp.zeros((), bool), acc0)
        (_, _, diverged, acc), _ = jax.lax.scan(run_window, carry, xs)
        w = jnp.maximum(acc["weight"], 1e-9)
        sat = acc["sat"] / steps
        loss = (
            (acc["pos"] + config.vel_weight * acc["vel"]) / w
            + config.sat_weight * sat
            + config.clear_weight * acc["clear_pen"] / w
        )
        return FlightStats(
            loss=loss,
            pos_rmse=_sqrt(acc["pos"] / w),
            vel_rmse=_sqrt(acc["vel"] / w),
            max_pos_error=_sqrt(acc["max"]),
            min_clearance=acc["clear"],
            saturation=sat,
            saturated_fraction=acc["clipped"] / steps,
            diverged=diverged,
            crashed=diverged | (acc["clear"] <= 0.0),
        )

    return flight


def objective(losses: jax.Array, config: TuneConfig) -> jax.Array:
    """() the batch objective from per-flight losses J (any shape): mean log J or mean J."""
    if config.loss == "log":
        return jnp.mean(jnp.log(losses + 1e-8))
    return jnp.mean(losses)


def make_gains_loss(config: TuneConfig, steps: int | None = None, window: int | None = None):
    """Build `loss(gains, scenarios, conditions, inner=None) -> (objective, FlightStats)`.

    gains: control.Gains; scenarios: Scenario with leading (B,); conditions: leading (B,).
    steps: flight length (default config.horizon). Pure. With config.gain_margin, flights
    1, 3, 5, ... of the batch fly the gains times (1 + gain_margin).
    """
    steps = config.horizon if steps is None else steps
    flight = make_flight(config, steps, window)

    def loss(gains, scenarios, conditions, inner=None):
        if config.gain_margin:
            batch = jax.tree.leaves(conditions)[0].shape[0]
            scale = jnp.where(jnp.arange(batch) % 2 == 1, 1.0 + config.gain_margin, 1.0)
            gains = jax.tree.map(lambda g: scale[:, None] * g[None], gains)
            fly = jax.vmap(flight, in_axes=(0, 0, 0, None))
        else:
            fly = jax.vmap(flight, in_axes=(None, 0, 0, None))
        stats = fly(gains, scenarios, conditions, inner)
        return objective(stats.loss, config), stats

    return loss


def make_batch_loss(config: TuneConfig, steps: int | None = None, window: int | None = None):
    """`make_gains_loss` of theta (6, 3) log-gains (gains_from_params): what the optimisers
    differentiate with jax.grad."""
    gains_loss = make_gains_loss(config, steps, window)

    def loss(theta, scenarios, conditions, inner=None):
        return gains_loss(gains_from_params(theta), scenarios, conditions, inner)

    return loss


def flat_flights(scenarios: Scenario, conditions: Conditions) -> tuple[Scenario, Conditions]:
    """Scenarios (N,) under conditions (N, C) as N x C flights in one batch axis, scenario-major
    (flight n * C + c is scenario n under its condition c): the batch a deterministic objective
    (L-BFGS's, a random search's) flies, so both put the gain margin on the same flights."""
    per = jax.tree.leaves(conditions)[0].shape[1]
    flat_conds = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), conditions)
    flat_scen = jax.tree.map(lambda x: jnp.repeat(x, per, axis=0), scenarios)
    return flat_scen, flat_conds


def make_evaluator(config: TuneConfig, steps: int):
    """Build `evaluate(gains, scenarios, conditions, inner=None) -> FlightStats (N, C)`: every
    scenario (N,) under each of its conditions (N, C), forward only (no truncation). Pure."""
    flight = make_flight(config, steps, 0)
    per_cond = jax.vmap(flight, in_axes=(None, None, 0, None))
    batched = jax.vmap(per_cond, in_axes=(None, 0, 0, None))

    def evaluate(gains, scenarios, conditions, inner=None) -> FlightStats:
        return batched(gains, scenarios, conditions, inner)

    return evaluate


# ----------------------------------------------------------------------------- references


def make_scenario(reference: Reference, world: World | None = None, duration=None):
    """One unpadded scenario (host side).

    Args:
      reference: samples at the control period (0.01 s).
      world: the obstacle world (not inflated); None: open space around the reference.
      duration: s, how long the reference moves: the reference is extended (holding its last
        position) to duration + SETTLE_S, and samples up to then weigh 1, later ones 0; None: the
        whole reference weighs 1.
    """
    if world is None:
        pts = np.asarray(reference.pos)
        lo, hi = pts.min(0) - 100.0, pts.max(0) + 100.0
        world = make_world(np.concatenate([lo, hi]))
    if duration is not None:
        need = int(round((duration + SETTLE_S) / 0.01)) + 1
        if reference.num_samples < need:
            reference = _fit_reference(reference, need)
    n = reference.num_samples
    t = np.arange(n) * 0.01
    mask = np.ones(n, np.float32) if duration is None else (t <= duration + SETTLE_S + 1e-9)
    return Scenario(reference, jnp.asarray(mask, jnp.float32), inflate(world))


def _fit_length(x: jax.Array, steps: int, hold: bool) -> jax.Array:
    """Cut or pad the leading axis to `steps`, padding by holding the last row (or with zeros)."""
    if x.shape[0] >= steps:
        return x[:steps]
    tail = x[-1:] if hold else jnp.zeros_like(x[-1:])
    return jnp.concatenate([x, jnp.repeat(tail, steps - x.shape[0], axis=0)])


def _fit_reference(r: Reference, steps: int) -> Reference:
    """Cut or pad to `steps` samples: padding holds the last position and yaw, at rest."""
    return Reference(
        pos=_fit_length(r.pos, steps, True),
        vel=_fit_length(r.vel, steps, False),
        acc=_fit_length(r.acc, steps, False),
        yaw=_fit_length(r.yaw, steps, True),
    )


def stack_scenarios(named: list[tuple[str, Scenario]], steps: int) -> ScenarioSet:
    """Cut or pad scenarios to `steps` samples (padding holds the last position with zero velocity,
    acceleration and weight) and their block lists to a common count, and stack them."""
    if not named:
        raise InputError("tuning: no references given")
    num_blocks = max(s.cspace.num_blocks for _, s in named)
    out = [
        Scenario(
            _fit_reference(s.reference, steps),
            _fit_length(s.mask, steps, False),
            pad_blocks(s.cspace, num_blocks),
        )
        for _, s in named
    ]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *out)
    return ScenarioSet(stacked, tuple(name for name, _ in named))


def subset(scenarios: ScenarioSet, index) -> ScenarioSet:
    """The scenarios at `index` (a list of positions)."""
    index = list(index)
    picked = jax.tree.map(lambda x: x[np.asarray(index)], scenarios.scenarios)
    return ScenarioSet(picked, tuple(scenarios.names[i] for i in index))


def _times(duration: float, dt: float = 0.01) -> np.ndarray:
    return np.arange(int(round(duration / dt)) + 1) * dt


#: Segment capacity and sample-count floor of the compiled spline sampler (few shapes compile).
_SPLINE_SEGMENTS = 8
_SPLINE_SAMPLES = 1024


@jax.jit
def _sample_min_snap(waypoints, durations, mask, times):
    traj = spline.min_snap(waypoints, durations, mask)
    return spline.evaluate(traj, times)[:3]


@jax.jit
def _min_snap_limits_factor(waypoints, durations, mask, v_max, a_max):
    return spline.limits_factor(spline.min_snap(waypoints, durations, mask), v_max, a_max)


def _min_snap_reference(waypoints, durations, dt=0.01, limits=None):
    """Sample the min-snap spline through waypoints (n + 1, 3) with durations (n,) s at dt;
    with limits = (v_max, a_max), first stretched in time (spline.limits_factor) until its peak
    speed and acceleration respect them."""
    waypoints = np.asarray(waypoints, np.float32)
    n = waypoints.shape[0] - 1
    cap = max(_SPLINE_SEGMENTS, 1 << (n - 1).bit_length())
    padded, mask = spline.pad_path(waypoints, cap)
    dur = np.zeros(cap, np.float32)
    dur[:n] = durations
    if limits is not None:
        dur *= float(_min_snap_limits_factor(padded, dur, mask, *map(np.float32, limits)))
    total = float(np.sum(dur))
    t = _times(total, dt)
    size = max(_SPLINE_SAMPLES, 1 << (len(t) - 1).bit_length())
    tt = np.full(size, total, np.float32)
    tt[: len(t)] = t
    pos, vel, acc = _sample_min_snap(padded, dur, mask, tt)
    k = len(t)
    return make_reference(pos[:k], vel[:k], acc[:k]), total


def hover(pos=(0.0, 0.0, 1.0), duration: float = 4.0):
    """Hold `pos` (3,) m: with an initial offset, a step response. Returns (Reference, duration)."""
    n = len(_times(duration))
    return make_reference(np.broadcast_to(np.asarray(pos, np.float32), (n, 3))), duration


def line(start, end, duration: float):
    """Rest-to-rest straight line start -> end ((3,) m) in `duration` s (one min-snap segment: a
    septic smoothstep). With start and end at one height, the ladder's constant-height line; with
    different heights, its climbing line. Returns (Reference, duration)."""
    return _min_snap_reference(np.stack([start, end]), [duration])


def constant_acceleration(acc, duration: float, start=(0.0, 0.0, 1.0)):
    """From rest at `start`: constant acceleration `acc` (3,) m/s^2 for duration / 2 s, then
    constant deceleration -acc for duration / 2 s, ending at rest (so holding the end point after
    it is a reference the vehicle can follow). Returns (Reference, duration)."""
    t = _times(duration)[:, None]
    a = np.asarray(acc, np.float64)[None]
    half = duration / 2.0
    up = t <= half
    late = t - half
    pos_up = 0.5 * a * t * t
    pos_mid = 0.5 * a * half * half
    pos = np.asarray(start)[None] + np.where(
        up, pos_up, pos_mid + a * half * late - 0.5 * a * late**2
    )
    vel = np.where(up, a * t, a * half - a * late)
    return make_reference(pos, vel, np.where(up, a, -a) * np.ones_like(t)), duration


def helix(radius=2.0, turns=2.0, height=2.5, duration=20.0, direction=1.0, start=(0.0, 0.0, 0.0)):
    """An analytic helix shaped like the course's MP.csv: from rest at `start`, around a vertical
    axis `radius` m to the -x side of it, `turns` turns (direction +1: counter-clockwise seen from
    above) while climbing `height` m, with a minimum-jerk progress s(tau) = 10 tau^3 - 15 tau^4 +
    6 tau^5 so it starts and ends at rest. Returns (Reference, duration)."""
    t = _times(duration)
    tau = t / duration
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / duration**2
    total = 2 * np.pi * turns * direction
    phi, dphi, ddphi = total * s, total * ds, total * dds
    c = np.asarray(start, np.float64) + np.array([-radius, 0.0, 0.0])
    pos = np.stack([c[0] + radius * np.cos(phi), c[1] + radius * np.sin(phi), c[2] + height * s], 1)
    vel = np.stack([-radius * np.sin(phi) * dphi, radius * np.cos(phi) * dphi, height * ds], 1)
    acc = np.stack(
        [
            -radius * (np.cos(phi) * dphi**2 + np.sin(phi) * ddphi),
            radius * (-np.sin(phi) * dphi**2 + np.cos(phi) * ddphi),
            height * dds,
        ],
        1,
    )
    return make_reference(pos, vel, acc), duration


def course_reference(path):
    """A course-format CSV (9 rows, 0.05 s spacing) resampled at 0.01 s. Returns (Reference, s)."""
    from p2a_jax.io import read_course_csv

    course = read_course_csv(path)
    return reference_from_course(course), course.duration


def random_spline(key, num_waypoints=5, box=((-3, -3, 0.5), (3, 3, 3)), v_max=2.0, a_max=2.0):
    """A min-snap spline through `num_waypoints` uniform random points in `box` (open space), times
    from a trapezoidal profile at v_max, a_max, then stretched until the spline's own peak speed
    and acceleration respect v_max and a_max (the min-snap curve overshoots the trapezoid's
    profile: by up to 3.3x in acceleration on the splines this module used to draw). Returns
    (Reference, duration)."""
    lo, hi = np.asarray(box[0], np.float32), np.asarray(box[1], np.float32)
    u = np.asarray(jax.random.uniform(key, (num_waypoints, 3)))
    pts = lo + u * (hi - lo)
    durations = spline.allocate_times_trapezoidal(jnp.asarray(pts), v_max, a_max)
    return _min_snap_reference(pts, np.asarray(durations), limits=(v_max, a_max))


def random_map_path(key, world: World, num_waypoints=4, v_max=1.2, a_max=1.0, margin=0.3):
    """A collision-free trajectory through random free waypoints of a map: each waypoint is the
    first of 64 uniform free samples whose straight segment from the previous one is free for the
    robot at `margin`, then spline.refine (min-snap, limit-respecting) through the polyline.
    Host-level. Returns (Reference, duration)."""
    cspace = inflate(world, margin=margin)
    keys = jax.random.split(key, num_waypoints)
    pts, _ = geometry.sample_free(cspace, keys[0], 1)
    path = [np.asarray(pts[0])]
    for k in keys[1:]:
        cand, ok = geometry.sample_free(cspace, k, 64)
        prev = jnp.broadcast_to(jnp.asarray(path[-1]), cand.shape)
        free = np.asarray(geometry.segments_free(prev, cand, cspace))
        good = np.flatnonzero(free & np.asarray(ok))
        if good.size:
            path.append(np.asarray(cand[good[0]]))
    if len(path) < 2:
        raise InputError("tuning: found no free path in the map; use another seed or map")
    refined = spline.refine(
        np.stack(path), world, spline.RefineConfig(v_max=v_max, a_max=a_max, margin=margin / 2)
    )
    total = float(refined.trajectory.duration)
    pos, vel, acc, _ = spline.evaluate(refined.trajectory, jnp.asarray(_times(total), jnp.float32))
    return make_reference(pos, vel, acc), total


def _map_worlds() -> list[tuple[str, World]]:
    from p2a_jax.maps import PROJECT_MAPS
    from p2a_jax.world import load_map

    return [(n, load_map(PROJECT_MAPS / f"{n}.txt")) for n in ("window", "slalom", "forest")]


def build_references(names, split: str = "train", seed: int = 0) -> list[tuple[str, Scenario]]:
    """Built-in references by family name (FAMILIES) or course CSV path, host side.

    The "train" and "validation" splits of a family are different references: other speeds,
    directions, sizes, waypoints (seeded by `seed`) and maps, so validation is held out.

    Args:
      names: family names and/or paths of course-format CSV files (flown in open space).
      split: "train", "validation" or "test" (a third held-out draw for final reports).
      seed: seeds the random splines and map paths.
    """
    if split not in ("train", "validation", "test"):
        raise InputError(f"tuning: split {split!r}; use train, validation or test")
    v = {"train": 0, "validation": 1, "test": 2}[split]
    key = jax.random.fold_in(jax.random.key(seed), v)
    out = []
    for name in names:
        if name not in FAMILIES:
            path = Path(name)
            if not path.suffix.lower() == ".csv":
                raise InputError(
                    f"tuning: unknown reference {name!r}; use {', '.join(FAMILIES)} or a course "
                    "CSV file"
                )
            ref, dur = course_reference(path)
            out.append((path.stem, make_scenario(ref, None, dur)))
            continue
        if name == "hover":
            items = [("hover", hover([(0, 0, 1), (1, -2, 2), (-1, 2, 1.5)][v], 4.0))]
        elif name == "line":
            end = [(4, 0, 1), (0, 4.5, 1.5), (-3, -3, 1)][v]
            start = (0.0, 0.0, end[2])
            items = [("line", line(start, end, [6.0, 6.5, 6.0][v]))]
        elif name == "climb":
            end = [(3, 0, 3), (0, -3, 2.5), (2, 2, 3.5)][v]
            items = [("climb", line((0, 0, 1), end, [6.0, 5.5, 6.0][v]))]
        elif name == "accel":
            a = [(0.4, 0.0, 0.1), (0.0, -0.45, 0.15), (-0.35, 0.35, -0.1)][v]
            items = [("accel", constant_acceleration(a, 6.0, (0, 0, 2)))]
        elif name == "helix":
            if v == 0 and COURSE_HELIX.is_file():
                items = [("helix", course_reference(COURSE_HELIX))]
            else:
                shape = [(2.0, 2.0, 2.5, 20.0, 1.0), (1.5, 1.5, 2.0, 16.0, -1.0),
                         (2.5, 1.5, 3.0, 18.0, 1.0)][v]  # fmt: skip
                items = [("helix", helix(*shape, start=(0, 0, 0.5)))]
        elif name == "spline":
            # (v_max m/s, a_max m/s^2): a gentle spline and fast ones at the acceleration limit
            # of the mission's fast candidates (mission.MissionConfig: 4 m/s, up to 4 m/s^2).
            speeds = [[(1.0, 1.0), (4.0, 3.5), (4.0, 3.5)], [(1.5, 1.5), (4.0, 3.5)],
                      [(1.2, 1.2), (4.0, 3.5)]][v]  # fmt: skip
            ks = jax.random.split(jax.random.fold_in(key, 1), len(speeds))
            items = [
                (f"spline{i}", random_spline(k, 5, v_max=vm, a_max=am))
                for i, (k, (vm, am)) in enumerate(zip(ks, speeds, strict=True))
            ]
        else:  # map
            worlds = _map_worlds()
            wname, world = worlds[v % len(worlds)]
            ref, dur = random_map_path(jax.random.fold_in(key, 2), world)
            out.append((f"map-{wname}", make_scenario(ref, world, dur)))
            continue
        out += [(n, make_scenario(ref, None, dur)) for n, (ref, dur) in items]
    return out


# ----------------------------------------------------------------------------- tuning


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What `tune` returns (host-side numbers).

    Attributes:
      gains: the best-validation gains (the initial ones if nothing beat them).
      final_gains: the gains after the last step run.
      init_gains: the gains tuning started from.
      best_step: optimiser step of `gains` (0: the initial gains).
      best_val_rmse: m, mean validation position RMSE of `gains`.
      loss: (S,) training objective per step run.
      grad_norm: (S,) gradient global norm per step (before clipping).
      val_steps: (V,) steps at which validation ran (0 = before the first).
      val_rmse: (V,) m, mean validation position RMSE there.
      val_rollouts: (V,) training flights used by then.
      val_gains: (V, 6, 3) the gains validated there (Gains.stack layout).
      val_draws: the fixed (N, C) condition draws validation flew under (a later stage that
        selects on the same flights, e.g. refine.refine, reuses them).
      rollouts_used: training flights simulated (Adam: steps run x batch; L-BFGS: every
        evaluation's flights).
      rollbacks: how many times `rollback` returned to the best gains.
      val_rollouts_used: validation flights simulated.
      steps_run: optimiser steps run.
      stopped_early: patience ran out.
      compile_s: s, compile time of the step and the validation.
      run_s: s, wall time of the loop after compilation.
    """

    gains: control.Gains
    final_gains: control.Gains
    init_gains: control.Gains
    best_step: int
    best_val_rmse: float
    loss: np.ndarray
    grad_norm: np.ndarray
    val_steps: np.ndarray
    val_rmse: np.ndarray
    val_rollouts: np.ndarray
    val_gains: np.ndarray
    val_draws: Conditions
    rollouts_used: int
    rollbacks: int
    val_rollouts_used: int
    steps_run: int
    stopped_early: bool
    compile_s: float
    run_s: float


def make_optimizer(config: TuneConfig) -> optax.GradientTransformation:
    """clip_by_global_norm, then Adam with a cosine-decayed step; a non-finite update is skipped.
    With config.rollback a final scale (`step_size` in the state, 1 at first) lets `tune` halve
    the step."""
    if config.optimizer == "lbfgs":
        return optax.lbfgs()
    schedule = optax.cosine_decay_schedule(config.learning_rate, config.steps, alpha=0.1)
    parts = [optax.clip_by_global_norm(config.clip_norm), optax.adam(schedule)]
    if config.rollback:
        parts.append(optax.inject_hyperparams(optax.scale)(step_size=1.0))
    return optax.apply_if_finite(optax.chain(*parts), max_consecutive_errors=10)


def make_train_step(config: TuneConfig, num_scenarios: int):
    """Build `train_step(theta, opt_state, scenarios, key, inner=None) -> (theta, opt_state,
    objective, grad_norm)`: one optimiser step on `config.batch` flights (the N scenarios cycled
    from a random offset, fresh conditions). Pure."""
    loss_fn = make_batch_loss(config)
    opt = make_optimizer(config)

    def train_step(theta, opt_state, scenarios, key, inner=None):
        k_idx, k_cond = jax.random.split(key)
        start = jax.random.randint(k_idx, (), 0, num_scenarios)
        idx = (start + jnp.arange(config.batch)) % num_scenarios
        batch = jax.tree.map(lambda x: x[idx], scenarios)
        conds = draw_conditions(k_cond, config, (config.batch,), config.horizon)
        (value, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(theta, batch, conds, inner)
        updates, opt_state = opt.update(grads, opt_state, theta)
        return optax.apply_updates(theta, updates), opt_state, value, optax.tree.norm(grads)

    return train_step


def make_lbfgs_step(config: TuneConfig):
    """Build `lbfgs_step(theta, opt_state, scenarios, conditions, inner=None) -> (theta,
    opt_state, objective, grad_norm, evaluations)`: one L-BFGS step on the deterministic objective
    of `scenarios` (B,) flown under `conditions` (B,), its zoom line search included;
    `evaluations` counts the objective-and-gradient evaluations it made (the first step's extra
    evaluation at the start point aside). Pure."""
    loss_fn = make_batch_loss(config)
    opt = make_optimizer(config)

    def lbfgs_step(theta, opt_state, scenarios, conditions, inner=None):
        def value_fn(th):
            return loss_fn(th, scenarios, conditions, inner)[0]

        value, grads = optax.value_and_grad_from_state(value_fn)(theta, state=opt_state)
        updates, opt_state = opt.update(
            grads, opt_state, theta, value=value, grad=grads, value_fn=value_fn
        )
        evaluations = optax.tree_utils.tree_get(opt_state, "num_linesearch_steps")
        return (optax.apply_updates(theta, updates), opt_state, value, optax.tree.norm(grads),
                evaluations)  # fmt: skip

    return lbfgs_step


def validation_conditions(key, config: TuneConfig, validation: ScenarioSet) -> Conditions:
    """The fixed (N, C) conditions validation flies under (C = config.val_conditions)."""
    shape = (len(validation), config.val_conditions)
    return draw_conditions(key, config, shape, validation.num_samples)


def tune_validation_draws(key, config: TuneConfig, validation: ScenarioSet) -> Conditions:
    """The (N, C) validation draws `tune(..., key, config, validation)` flies
    (TuneResult.val_draws), for scoring other gains on exactly those flights without tuning."""
    return validation_conditions(jax.random.split(key)[0], config, validation)


def tune(
    train: ScenarioSet,
    init_gains: control.Gains,
    key,
    config: TuneConfig = TuneConfig(),
    validation: ScenarioSet | None = None,
    inner=None,
    progress: bool = False,
    conditions: Conditions | None = None,
) -> TuneResult:
    """Tune the 18 gains by Adam (or L-BFGS, config.optimizer) on the batch objective, keeping the
    best-validation gains.

    Host-level loop (Python early stopping), not jit/vmap-able; each step is one compiled call.
    Validation flies every validation scenario under config.val_conditions fixed conditions, over
    its whole length, every config.val_every steps and before the first; `patience` validations
    without a lower mean position RMSE end the run.

    Args:
      train: training scenarios (cut/padded to config.horizon here).
      init_gains: where to start (e.g. control.Gains.report()).
      key: PRNG key (conditions per step, validation conditions).
      config: TuneConfig.
      validation: held-out scenarios (default: the training ones, over their whole length).
      inner: control.InnerLoopParams (default the course's).
      progress: show a tqdm progress bar on stderr.
      conditions: L-BFGS only: (N, C) fixed conditions for the N training scenarios (e.g. a
        random search's, RandomSearchResult.conditions, to minimise exactly its objective).
    """
    validation = train if validation is None else validation
    budget.check_gradient(config.batch, config.horizon)
    budget.check_flight(
        validation.num_samples, len(validation) * config.val_conditions,
        what="validating the gains",
    )  # fmt: skip
    if conditions is not None and config.optimizer != "lbfgs":
        raise InputError("tuning: fixed conditions are for optimizer='lbfgs'")
    if train.num_samples != config.horizon:
        train = _recut(train, config.horizon)
    k_train = jax.random.split(key)[1]
    val_conds = tune_validation_draws(key, config, validation)
    evaluate = make_evaluator(config, validation.num_samples)

    def val_rmse_fn(theta, scenarios, conds):
        stats = evaluate(gains_from_params(theta), scenarios, conds, inner)
        return jnp.mean(stats.pos_rmse)

    theta = params_from_gains(init_gains, config.zero_gain)
    opt = make_optimizer(config)
    opt_state = opt.init(theta)
    lbfgs = config.optimizer == "lbfgs"
    t0 = time.perf_counter()
    if lbfgs:
        n = len(train)
        if conditions is None:
            shape = (n, max(1, config.batch // n))
            conditions = draw_conditions(k_train, config, shape, config.horizon)
        if jax.tree.leaves(conditions)[0].shape[0] != n:
            raise InputError(f"tuning: conditions must have a leading axis of {n} scenarios")
        flat_scen, flat_conds = flat_flights(train.scenarios, conditions)
        flights_per_eval = jax.tree.leaves(flat_conds)[0].shape[0]
        lbfgs_c = (
            jax.jit(make_lbfgs_step(config), compiler_options=compiler_options())
            .lower(theta, opt_state, flat_scen, flat_conds, inner)
            .compile()
        )

        def step_c(theta, opt_state, _scenarios, _key, inner):
            theta, opt_state, value, norm, evals = lbfgs_c(
                theta, opt_state, flat_scen, flat_conds, inner
            )
            return theta, opt_state, value, norm, int(evals) * flights_per_eval
    else:
        adam_c = (
            jax.jit(make_train_step(config, len(train)), compiler_options=compiler_options())
            .lower(theta, opt_state, train.scenarios, k_train, inner)
            .compile()
        )

        def step_c(theta, opt_state, scenarios, key, inner):
            return (*adam_c(theta, opt_state, scenarios, key, inner), config.batch)

    val_c = (
        jax.jit(val_rmse_fn, compiler_options=compiler_options())
        .lower(theta, validation.scenarios, val_conds)
        .compile()
    )
    compile_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    best_theta, best_val = theta, float(val_c(theta, validation.scenarios, val_conds))
    best_state, step_size, rollbacks = opt_state, 1.0, 0
    # L-BFGS evaluates the start point once before its first step.
    flights = flights_per_eval if lbfgs else 0
    val_flights = [0]
    best_step, bad, stopped = 0, 0, False
    losses, norms, val_steps, val_rmse = [], [], [0], [best_val]
    val_gains = [np.asarray(gains_from_params(theta).stack())]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=config.steps, desc="tune", unit="step", leave=False)
    keys = jax.random.split(k_train, config.steps)
    for i in range(config.steps):
        theta, opt_state, value, norm, used = step_c(
            theta, opt_state, train.scenarios, keys[i], inner
        )
        flights += used
        losses.append(float(value))
        norms.append(float(norm))
        step = i + 1
        if step % config.val_every == 0 or step == config.steps:
            rmse = float(val_c(theta, validation.scenarios, val_conds))
            val_steps.append(step)
            val_flights.append(flights)
            val_rmse.append(rmse)
            val_gains.append(np.asarray(gains_from_params(theta).stack()))
            if rmse < best_val:
                best_theta, best_val, best_step, bad = theta, rmse, step, 0
                best_state = opt_state
            else:
                bad += 1
                if config.rollback and rmse > config.rollback * best_val:
                    step_size, rollbacks = 0.5 * step_size, rollbacks + 1
                    theta = best_theta
                    opt_state = optax.tree_utils.tree_set(
                        best_state, step_size=jnp.asarray(step_size, jnp.float32)
                    )
            if config.patience and bad >= config.patience:
                stopped = True
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{losses[-1]:.3f}", val=f"{val_rmse[-1]:.4f}")
        if stopped:
            break
    if bar is not None:
        bar.close()
    run_s = time.perf_counter() - t0
    steps_run = len(losses)
    return TuneResult(
        gains=gains_from_params(best_theta),
        final_gains=gains_from_params(theta),
        init_gains=init_gains,
        best_step=best_step,
        best_val_rmse=best_val,
        loss=np.asarray(losses),
        grad_norm=np.asarray(norms),
        val_steps=np.asarray(val_steps),
        val_rmse=np.asarray(val_rmse),
        val_rollouts=np.asarray(val_flights),
        val_gains=np.stack(val_gains),
        val_draws=val_conds,
        rollouts_used=flights,
        rollbacks=rollbacks,
        val_rollouts_used=len(val_steps) * len(validation) * config.val_conditions,
        steps_run=steps_run,
        stopped_early=stopped,
        compile_s=compile_s,
        run_s=run_s,
    )


def _recut(scenarios: ScenarioSet, steps: int) -> ScenarioSet:
    s = scenarios.scenarios
    cut = lambda x, hold: jax.vmap(lambda y: _fit_length(y, steps, hold))(x)  # noqa: E731
    ref = Reference(
        pos=cut(s.reference.pos, True), vel=cut(s.reference.vel, False),
        acc=cut(s.reference.acc, False), yaw=cut(s.reference.yaw, True),
    )  # fmt: skip
    return ScenarioSet(Scenario(ref, cut(s.mask, False), s.cspace), scenarios.names)


@functools.lru_cache(maxsize=8)
def _jitted_evaluator(config: TuneConfig, steps: int):
    return jax.jit(make_evaluator(config, steps), compiler_options=compiler_options())


def evaluate_gains(
    gains: control.Gains,
    scenarios: ScenarioSet,
    conditions: Conditions,
    config: TuneConfig = TuneConfig(),
    inner=None,
) -> FlightStats:
    """Fly every scenario (N,) under its conditions (N, C) over its whole length; host-level
    convenience (compiles per shape). Returns FlightStats of numpy arrays (N, C)."""
    stats = _jitted_evaluator(config, scenarios.num_samples)(
        gains, scenarios.scenarios, conditions, inner
    )
    return jax.tree.map(np.asarray, stats)


@functools.lru_cache(maxsize=8)
def _jitted_per_reference(config: TuneConfig, steps: int):
    evaluate = make_evaluator(config, steps)

    def per_reference(stacks, scenarios, conditions):
        rmse = lambda s: evaluate(control.Gains.unstack(s), scenarios, conditions).pos_rmse  # noqa: E731
        return jax.vmap(rmse)(stacks).mean(axis=-1)

    return jax.jit(per_reference, compiler_options=compiler_options())


def per_reference_rmse(
    stacks, scenarios: ScenarioSet, conditions: Conditions, config: TuneConfig = TuneConfig()
) -> np.ndarray:
    """(K, N) m: the position RMSE of each of K gain sets (stacks (K, 6, 3), Gains.stack layout)
    on each scenario (N,), averaged over its conditions (N, C); one compiled call per shape."""
    fn = _jitted_per_reference(config, scenarios.num_samples)
    return np.asarray(fn(jnp.asarray(stacks), scenarios.scenarios, conditions))


# ----------------------------------------------------------------------------- random search


@dataclasses.dataclass(frozen=True)
class RandomSearchConfig:
    """Static settings of `random_search`.

    Attributes:
      budget: flights to spend (candidates x flights per candidate).
      conditions: conditions per training scenario each candidate is flown under (the same draws
        for every candidate: common random numbers, so candidates are compared on equal terms).
      spread: a positive initial gain g is sampled log-uniformly in [g / spread, g * spread].
      zero_range: (lo, hi), the log-uniform range of a gain that starts at 0.
      chunk: candidates flown per compiled call (bounds memory).
      include_init: candidate 0 is the initial gains (so the result is never worse on the
        objective).
    """

    budget: int = 4096
    conditions: int = 1
    spread: float = 4.0
    zero_range: tuple[float, float] = (1e-3, 1.0)
    chunk: int = 256
    include_init: bool = True

    def __post_init__(self):
        if self.budget < 1 or self.conditions < 1 or self.chunk < 1:
            raise InputError("random search: budget, conditions and chunk must be >= 1")
        lo, hi = self.zero_range
        if not (self.spread >= 1 and 0 < lo <= hi):
            raise InputError("random search: spread must be >= 1 and 0 < zero_range[0] <= [1]")


@dataclasses.dataclass(frozen=True)
class RandomSearchResult:
    """What `random_search` returns (host-side numbers).

    Attributes:
      gains: the candidate with the lowest objective.
      best_objective: its objective.
      candidates: (K, 6, 3) every candidate's gains, in evaluation order.
      objectives: (K,) each candidate's objective.
      best_so_far: (K,) the lowest objective among candidates 0..k.
      rollouts: (K,) flights used after candidate k.
      rollouts_used: K x flights per candidate (<= budget).
      conditions: the (N, C) condition draws every candidate was flown under (score other gains
        on the same objective with `score_candidates`).
      compile_s, run_s: s.
    """

    gains: control.Gains
    best_objective: float
    candidates: np.ndarray
    objectives: np.ndarray
    best_so_far: np.ndarray
    rollouts: np.ndarray
    rollouts_used: int
    conditions: Conditions
    compile_s: float
    run_s: float


def sample_candidates(key, init_gains: control.Gains, num: int, config: RandomSearchConfig):
    """(num, 6, 3) gains drawn log-uniformly around `init_gains` (see RandomSearchConfig); row 0
    is `init_gains` when config.include_init. Pure (num static)."""
    g = init_gains.stack()
    lo = jnp.where(g > 0, g / config.spread, config.zero_range[0])
    hi = jnp.where(g > 0, g * config.spread, config.zero_range[1])
    u = jax.random.uniform(key, (num,) + g.shape)
    cand = jnp.exp(jnp.log(lo)[None] + u * (jnp.log(hi) - jnp.log(lo))[None])
    if config.include_init:
        cand = cand.at[0].set(g)
    return cand


def _make_scorer(train: ScenarioSet, conditions: Conditions, config: TuneConfig, inner=None):
    """(M, 6, 3) gain stacks -> (M,) objective over every training scenario (N,) under the
    given (N, C) conditions, horizon config.horizon: the batch objective of `flat_flights` (the
    gain margin included), which L-BFGS on these conditions minimises. Pure (vmapped over
    candidates)."""
    loss = make_gains_loss(config, config.horizon, window=0)
    flat_scen, flat_conds = flat_flights(train.scenarios, conditions)

    def score(stack):
        def one(g):
            return loss(control.Gains.unstack(g), flat_scen, flat_conds, inner)[0]

        return jax.vmap(one)(stack)

    return score


def score_candidates(
    candidates, train: ScenarioSet, conditions: Conditions, config: TuneConfig, inner=None
) -> np.ndarray:
    """(M,) the random-search objective of (M, 6, 3) gain stacks: every training scenario flown
    under `conditions` (e.g. RandomSearchResult.conditions), so gains found any other way can be
    compared with the search's on its own terms. Host-level (one compiled call)."""
    if train.num_samples != config.horizon:
        train = _recut(train, config.horizon)
    scorer = _make_scorer(train, conditions, config, inner)
    values = jax.jit(scorer, compiler_options=compiler_options())(jnp.asarray(candidates))
    return np.where(np.isfinite(values), np.asarray(values), np.inf)


def random_search(
    train: ScenarioSet,
    init_gains: control.Gains,
    key,
    tune_config: TuneConfig = TuneConfig(),
    config: RandomSearchConfig = RandomSearchConfig(),
    inner=None,
    progress: bool = False,
) -> RandomSearchResult:
    """Random search over the 18 gains at a fixed flight budget: K = budget // (N x conditions)
    candidates, each flown over every training scenario (N) under the same `conditions` draws per
    scenario, scored by the tuning objective (tune_config.loss over the N x C flights, horizon
    tune_config.horizon), `config.chunk` candidates per vmapped call. Host-level loop.
    """
    if train.num_samples != tune_config.horizon:
        train = _recut(train, tune_config.horizon)
    per = len(train) * config.conditions
    num = config.budget // per
    if num < 1:
        raise InputError(
            f"random search: budget {config.budget} is below one candidate's {per} flights"
        )
    k_cand, k_cond = jax.random.split(key)
    cand = sample_candidates(k_cand, init_gains, num, config)
    shape = (len(train), config.conditions)
    conds = draw_conditions(k_cond, tune_config, shape, tune_config.horizon)
    score = _make_scorer(train, conds, tune_config, inner)

    chunk = min(config.chunk, num)
    padded = -(-num // chunk) * chunk
    cand_p = jnp.concatenate([cand, jnp.broadcast_to(cand[:1], (padded - num,) + cand.shape[1:])])
    t0 = time.perf_counter()
    score_c = jax.jit(score, compiler_options=compiler_options()).lower(cand_p[:chunk]).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    chunks = range(0, padded, chunk)
    if progress:
        from tqdm import tqdm

        chunks = tqdm(chunks, desc="random search", unit="chunk", leave=False)
    values = np.concatenate([np.asarray(score_c(cand_p[i : i + chunk])) for i in chunks])[:num]
    run_s = time.perf_counter() - t0
    values = np.where(np.isfinite(values), values, np.inf)
    best = int(np.argmin(values))
    return RandomSearchResult(
        gains=control.Gains.unstack(cand[best]),
        best_objective=float(values[best]),
        candidates=np.asarray(cand),
        objectives=values,
        best_so_far=np.minimum.accumulate(values),
        rollouts=per * np.arange(1, num + 1),
        rollouts_used=num * per,
        conditions=conds,
        compile_s=compile_s,
        run_s=run_s,
    )

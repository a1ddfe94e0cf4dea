"""A candidate's segment durations refined through the closed loop: the flights decide, not the
reference's envelope.

trajectory.durations times a spline against limits a reference should respect (speed,
acceleration, jerk); what the mission accepts is the flight, re-flown under randomised
conditions. Those limits are a proxy: uniform per curve, they slow every corner to what the
hardest one needs. Here the durations are optimised against the flights themselves. With
d_i = exp(theta_i) per segment,

    L(theta) = sum_i d_i / T_0  +  w_k P(theta)
    P(theta) = 100 / H ( mean_c sum_k [ relu(|x_ck - r_k| - e_tol)^2
                                        + w_clear relu(min(c_min, s_k + margin) - c_ck)^2 ]
                         + w_clear sum_k relu(-s_k)^2 )

over C flights of H control steps (rollout.run with the candidate's gains and feed-forward lead:
one nominal vehicle and C - 1 under randomised mass, thrust, gusts and start offset, drawn as the
acceptance's trials are but from a key of their own). r_k is the spline at t_k = k dt (holding its
end), x_ck the flown position, c_ck the robot cuboid's clearance, s_k the reference's own clearance
in the configuration space at the mission's margin (the curve moves with its durations and must
stay certifiable; where the reference itself has less room than c_min, near a start or goal, the
flight is asked for no more than it keeps). The gradient runs through the spline fit
(spline.cubic / min_snap) and the closed loop, reverse mode; the weight w_k grows geometrically
over the Adam steps (penalty continuation), and every theta_i stays within [theta0_i -
log(max_speedup), theta0_i + log(max_slowdown)].

The flights carry no collision test: their positions are measured after the loop, in one
batched call, against the blocks within `reach` of the start's reference (a map of any size
costs what that neighbourhood costs; spline.certify checks every block).

With RefineConfig.gains a second search per threshold optimises the log-gains g of the flights
(every row of a schedule) jointly with theta: the same L, now L(theta, g), its gradient with
respect to both from the same reverse pass, g kept within a factor `gain_range` of its start. A
gain set made for this spline and this timing can let a sooner timing keep its tracking and
clearance; the durations-only search beside it (the same vmapped call) keeps what the kept gains
alone allow on offer, so the joint search can only add faster candidates.

A ladder of thresholds c_min (one optimisation each, one vmapped call) gives durations from bold to
cautious. `refine` offers, per threshold, the fastest iterate whose training flights did no worse
than the start's and back-offs between it and the start, where spline.certify proves them
free; the mission re-flies those under its acceptance trials and keeps the fastest that passes
them all.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from p2a_jax.errors import InputError
from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight import robust
from p2a_jax.flight import rollout as ro
from p2a_jax.flight.config import FlightConfig
from p2a_jax.mission.config import RefineConfig
from p2a_jax.runtime import host, trace_cache
from p2a_jax.trajectory import spline
from p2a_jax.tuning.flight import gains_from_params, params_from_gains
from p2a_jax.world import broadphase, geometry
from p2a_jax.world.model import (
    NEAR_LEAST,
    World,
    inflate,
    near_blocks,
    pad_blocks,
    pow2_bucket,
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Flights:
    """The closed-loop flights a timing is judged by (a pytree of arrays).

    Attributes:
      gains: control.Gains or GainSchedule flown.
      start: (3,) m, where every flight starts (plus its trial's offset).
      trials: robust.Trials, C conditions of >= RefineSettings.steps steps.
      robot_space: the robot's configuration space (configuration_space(world, 0, room) with
        room the largest clearance threshold), where the flights' clearance is measured.
      cspace: the configuration space the reference must stay in (configuration_space(world,
        margin)).
      margin: () m, cspace's margin.
      steps: () int32, H: the control steps each flight is flown (the start's duration and the
        hold, a multiple of PIECE, at most RefineSettings.steps).
    """

    gains: Any
    start: jax.Array
    trials: robust.Trials
    robot_space: World
    cspace: World
    margin: jax.Array
    steps: jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Retiming:
    """A spline to re-time and the flights that judge it (a pytree of arrays).

    Attributes:
      waypoints: (M + 1, 3) m, padded (spline.pad_path); the curve passes them at its knots.
      mask: (M,) bool, real segments.
      durations: (M,) s, the start (a certified timing, zero on padded segments): it sets T_0
        and the box on theta.
      flights: Flights (their gains: where the durations-only searches keep them).
      joint_start: the log-gains the joint searches start from and stay within gain_range of
        (tuning.flight.params_from_gains layout: (6, 3), or a schedule's (R, 6, 3)).
    """

    waypoints: jax.Array
    mask: jax.Array
    durations: jax.Array
    flights: Flights
    joint_start: jax.Array


@dataclasses.dataclass(frozen=True)
class RefineSettings:
    """The refinement's static settings (hashable: a change recompiles).

    Attributes:
      method: the spline fitter, "cubic" or "min_snap" (spline.FITTERS).
      steps: the flights' capacity, control steps the compiled step can fly (Flights.steps of
        them are flown, so one compiled step serves every H up to it: `capacity`).
      dt: s, control period.
      lead: s, the acceleration feed-forward's lead the flights are flown with.
      config: RefineConfig.
    """

    method: str
    steps: int
    dt: float
    lead: float
    config: RefineConfig

    def compiled(self) -> RefineSettings:
        """These settings with the config's host-side fields (HOST_FIELDS) and its numbers
        (NUMERIC_FIELDS, the step's arguments) at their defaults: what the compiled step depends
        on, so that refinements differing only in those (more Adam steps, another patience,
        penalty schedule, learning rate, bound or tolerance) share one program."""
        return dataclasses.replace(
            self, config=_defaults(self.config, HOST_FIELDS + NUMERIC_FIELDS)
        )


#: RefineConfig fields the compiled step never reads: refine_durations' loop (steps, patience,
#: the weights' schedule: the weight is an argument), the searches and trials (their count and
#: thresholds are the arguments' shapes and values), and what `refine` and `picks` decide on the
#: host.
HOST_FIELDS = (
    "enabled",
    "steps",
    "conditions",
    "clearances",
    "weight_start",
    "weight_end",
    "hold_s",
    "backoffs",
    "reach",
    "feasible_penalty",
    "patience",
    "gains",
)

#: RefineConfig fields the compiled step reads as numbers: `numbers(config)` hands them to it as
#: arguments, so they are not constants of its program.
NUMERIC_FIELDS = (
    "learning_rate",
    "gain_learning_rate",
    "tracking_tolerance",
    "clearance_weight",
    "max_speedup",
    "max_slowdown",
    "gain_range",
)


def _defaults(config: RefineConfig, names) -> RefineConfig:
    """`config` with the fields `names` at RefineConfig's defaults."""
    return dataclasses.replace(config, **{name: getattr(RefineConfig, name) for name in names})


def numbers(config: RefineConfig) -> dict[str, jax.Array]:
    """{field: () float32} for each of NUMERIC_FIELDS: the values refine_step and penalty read."""
    return {name: host.device_array(np.float32(getattr(config, name))) for name in NUMERIC_FIELDS}


def reference_of(traj: spline.Trajectory, steps: int, dt: float, lead: float) -> ro.Reference:
    """(steps,) samples of `traj` at t_k = k dt as the mission flies it: its end held at rest,
    the acceleration feed-forward `lead` s ahead (lead static)."""
    times = jnp.float32(dt) * jnp.arange(steps, dtype=jnp.float32)
    # rollout.lead_feedforward's shift, sampled at t_k + lead itself (traced through the fit).
    ahead = ro.reference_from_spline(traj, times + jnp.float32(dt * round(lead / dt)))
    return dataclasses.replace(ro.reference_from_spline(traj, times), acc=ahead.acc)


_reference_jit = trace_cache.persistent_jit(
    reference_of, "reference_of", static_argnames=("steps", "dt", "lead")
)


def penalty(
    traj, flights: Flights, clearance, settings: RefineSettings, values: dict | None = None
) -> jax.Array:
    """() P of the module docstring: `traj` flown flights.steps steps by flights.gains from
    flights.start + each trial's offset under its vehicle and wind, the robot's clearance
    measured in flights.robot_space, the reference's samples kept free in flights.cspace;
    clearance: () m, c_min; values: `numbers` (default: those of settings.config), whose
    tracking tolerance and clearance weight it reads.

    The flights carry no collision test: their positions are stacked and measured after the
    loop, in one batched call, so no step of the long serial chain pays for it (and no broad
    phase is differentiated). The steps past flights.steps, up to the capacity
    settings.steps, are not flown (rollout.run's `flown`) and count for nothing."""
    steps, config = settings.steps, settings.config
    values = numbers(config) if values is None else values
    robot_space, trials = flights.robot_space, flights.trials
    ref = reference_of(traj, steps, settings.dt, settings.lead)
    live = jnp.arange(steps) < flights.steps  # (H,) the steps flown
    # (H,) m beyond the margin
    own = _flown_pieces(geometry.clearance, ref.pos, flights.cspace, flights.steps)
    inside = jnp.where(live, jax.nn.relu(-own), 0.0)
    # Where the reference itself has less room (near a start or goal), the flight is asked for
    # no more than the reference keeps.
    threshold = jnp.minimum(clearance, jax.lax.stop_gradient(own) + flights.margin)
    remat = config.mode == "reverse" and steps > config.remat_steps
    rc = ro.RolloutConfig(
        steps=steps, dt=settings.dt, check_collisions=False, remat=remat, piece=PIECE
    )

    def one(offset, params, wind):
        _, records = ro.run(
            rc,
            flights.gains,
            ref,
            quad.rest_state(flights.start + offset),
            params,
            robot_space,
            wind[:steps],
            flown=flights.steps,
        )
        return records.state.pos  # (H, 3) m, x_k

    pos = jax.vmap(one)(trials.offset, trials.params, trials.wind)  # (C, H, 3)
    # The steps not flown hold zeros: finite terms, masked below.
    error = jnp.sqrt(jnp.sum(jnp.square(pos - ref.pos[None]), axis=-1) + 1e-12)
    # Only clearance below the threshold counts, and that is what a one-row pass measures.
    robot = _flown_pieces(geometry.capped_clearance, pos, robot_space, flights.steps)
    lost = jax.nn.relu(threshold[None] - robot)
    weight = values["clearance_weight"]
    flown = jnp.square(jax.nn.relu(error - values["tracking_tolerance"]))
    flown = jnp.where(live[None], flown + weight * lost * lost, 0.0)
    flown = jnp.mean(jnp.sum(flown, axis=1))
    total = flown + weight * jnp.sum(inside * inside)
    return 100.0 * total / flights.steps.astype(jnp.float32)


def _flown_pieces(measure, points, world: World, flown) -> jax.Array:
    """measure(points (N, 3), world) -> (N,) over `points` (..., H, 3) piece by piece (PIECE
    steps each along H), the pieces from step `flown` on not measured (zeros): (..., H)."""
    lead, steps = points.shape[:-2], points.shape[-2]
    count = steps // PIECE
    pieces = jnp.moveaxis(points.reshape(lead + (count, PIECE, 3)), -3, 0)

    def one(args):
        index, piece = args

        def measured(x):
            return measure(x.reshape(-1, 3), world).reshape(x.shape[:-1])

        def skipped(x):
            return jnp.zeros(x.shape[:-1], x.dtype)

        return jax.lax.cond(index * PIECE < flown, measured, skipped, piece)

    out = jax.lax.map(one, (jnp.arange(count), pieces))  # (count, ..., PIECE)
    return jnp.moveaxis(out, 0, -2).reshape(lead + (steps,))


def _log_durations(durations, mask):
    """theta0 (M,): the start's log durations (0 on padded segments)."""
    return jnp.where(mask, jnp.log(jnp.where(mask, durations, 1.0)), 0.0)


#: Adam's direction on {"durations": theta, "gains": g}; refine_step scales each by its own
#: learning rate (an argument, `numbers`), which is optax.adam(rate, b1=0.7, b2=0.9) per group.
_ADAM = optax.scale_by_adam(b1=0.7, b2=0.9)


def searches(config: RefineConfig) -> tuple[tuple[float, bool], ...]:
    """The (clearance threshold m, joint) pair of every search `refine_durations` runs: one
    durations-only search per threshold, then, with config.gains, one joint search per
    threshold."""
    modes = (False, True) if config.gains else (False,)
    return tuple((c, joint) for joint in modes for c in config.clearances)


def start_params(problem: Retiming, joint: bool) -> dict:
    """A search's start: {"durations": theta0 (M,) log s, "gains": the flights' log-gains, or
    for a joint search problem.joint_start}."""
    theta0 = _log_durations(problem.durations, problem.mask)
    gains = problem.joint_start if joint else params_from_gains(problem.flights.gains)
    return {"durations": theta0, "gains": jnp.asarray(gains, jnp.float32)}


def refine_step(
    params,
    opt_state,
    weight,
    clearance,
    joint,
    gains_start,
    values,
    problem: Retiming,
    settings: RefineSettings,
):
    """One Adam step on L of the module docstring, for one search (a clearance threshold, with
    or without the gains).

    Pure and jit-able (settings static); `_step_batch` vmaps it over the searches, and
    refine_durations calls that up to settings.config.steps times.

    Args:
      params: {"durations": (M,) log s, "gains": log-gains}, the current iterate (start_params);
        opt_state: its Adam state.
      weight: () the penalty weight w_k of this step.
      clearance: () m, c_min.
      joint: () bool, whether the gains move too (else they stay `gains_start`).
      gains_start: the search's starting log-gains (start_params), the centre of their box.
      values: `numbers(config)`: the learning rates, the box's bounds, the tolerance and the
        clearance weight (arguments, so one program serves any of them).
      problem: Retiming, the spline and the flights that judge it (their gains the start's).
      settings: RefineSettings.

    Returns:
      (params, opt_state) after the step, and the durations (M,) s (zero on padded segments),
      the log-gains and P () at the iterate before it.
    """
    fit, config = spline.FITTERS[settings.method], settings.config
    mask, durations, flights = problem.mask, problem.durations, problem.flights
    theta0 = _log_durations(durations, mask)
    lo = theta0 - jnp.log(values["max_speedup"])
    hi = theta0 + jnp.log(values["max_slowdown"])
    g0 = gains_start
    span = jnp.log(values["gain_range"])
    total0 = jnp.sum(jnp.where(mask, durations, 0.0))

    def objective(params):
        d = jnp.where(mask, jnp.exp(params["durations"]), 0.0)
        gains = gains_from_params(params["gains"], flights.gains)
        flown = dataclasses.replace(flights, gains=gains)
        p = penalty(fit(problem.waypoints, d, mask), flown, clearance, settings, values)
        return jnp.sum(d) / total0 + weight * p, (d, p)

    differentiate = jax.jacfwd if config.mode == "forward" else jax.grad
    grad, (d, p) = differentiate(objective, has_aux=True)(params)
    grad = jax.tree_util.tree_map(jnp.nan_to_num, grad)
    grad["durations"] = jnp.where(mask, grad["durations"], 0.0)
    direction, opt_state = _ADAM.update(grad, opt_state, params)
    rates = {"durations": values["learning_rate"], "gains": values["gain_learning_rate"]}
    updates = {name: -rates[name] * direction[name] for name in direction}
    stepped = optax.apply_updates(params, updates)
    new = {
        "durations": jnp.clip(stepped["durations"], lo, hi),
        "gains": jnp.where(joint, jnp.clip(stepped["gains"], g0 - span, g0 + span), g0),
    }
    return new, opt_state, d, params["gains"], p


@trace_cache.kept(static_argnames="joints")
def _starts(problem: Retiming, joints: tuple[bool, ...]):
    """Every search's start (start_params, one per `joints` flag: `searches` order) and its Adam
    state, in one compiled program."""
    starts = [start_params(problem, j) for j in joints]
    params = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *starts)
    return params, jax.vmap(_ADAM.init)(params)


@functools.lru_cache(maxsize=8)
def _step_batch(settings: RefineSettings):
    """refine_step jitted and vmapped over searches (params, their state, c_min, joint and the
    starting gains), for `settings` (kept by trace_cache).

    A vmap of per-search gradients, not the gradient of the searches' summed objectives over a
    vmapped one: JAX traces that in about half the time, to the same results, but with the
    flights' compiler options its exported program crashed XLA's CPU runtime for a single
    search (a segmentation fault; the classic fusion emitter and region-analysis copy insertion
    together, jax 0.10.2)."""
    run = functools.partial(refine_step, settings=settings)
    return trace_cache.jit(
        jax.vmap(run, in_axes=(0, 0, None, 0, 0, 0, None, None)),
        "refine_step",
        static=settings,
        compiler_options=ro.compiler_options(),
    )


def refine_durations(problem: Retiming, settings: RefineSettings):
    """Durations (and, in the joint searches, gains) of the spline through problem.waypoints
    minimising L of the module docstring: one optimisation per search of `searches(config)` (K of
    them; each threshold at most the reference's own robot clearance at each step).

    Host side: up to config.steps calls of one compiled step (refine_step vmapped over the
    searches), so one Adam step is what compiles (and what a new process traces); the calls end
    early once, after a first faster feasible iterate, config.patience steps in a row gave no
    search a faster one.

    Returns:
      (K, S, M) s, the durations before each of the S Adam steps run (S <= config.steps; zero on
      padded segments); (K, S, ...) the log-gains there (Gains.stack layout); and (K, S) P at
      each (numpy).
    """
    config = settings.config
    pairs = searches(config)
    clearances = host.device_array([c for c, _ in pairs])
    joint = host.device_array([j for _, j in pairs], bool)
    step = _step_batch(settings.compiled())
    values = numbers(config)
    params, state = _starts(problem, tuple(j for _, j in pairs))
    gains_start = params["gains"]
    ratio = config.weight_end / config.weight_start
    total0 = float(np.sum(np.where(np.asarray(problem.mask), np.asarray(problem.durations), 0)))
    best, since, start_p = np.full(len(pairs), np.inf), 0, None
    history, gains, penalties = [], [], []
    for k in range(config.steps):
        weight = np.float32(config.weight_start * ratio ** (k / max(config.steps - 1, 1)))
        params, state, d, g, p = step(
            params, state, weight, clearances, joint, gains_start, values, problem
        )
        history.append(d)
        gains.append(g)
        penalties.append(p)
        if config.patience:
            totals, pen = np.sum(np.asarray(d), axis=-1), np.asarray(p)
            start_p = pen if start_p is None else start_p
            faster = feasible(totals, pen, start_p, total0, config) & (totals < best)
            best = np.where(faster, totals, best)
            # The clock runs once something is on offer: a search that first slows down to
            # meet its penalty may come back faster than the start late (map1: step 26 of 30).
            since = 0 if faster.any() else since + bool(np.isfinite(best).any())
            if since >= config.patience:
                break
    stack = lambda xs: np.stack(jax.device_get(xs), axis=1)  # noqa: E731
    return stack(history), stack(gains), stack(penalties)


def configuration_space(world: World, margin: float, room: float = 0.0, least: int = 8) -> World:
    """The robot's configuration space at `margin` (its blocks padded to a power of two, at
    least `least`): at margin 0 where the flights' clearance is measured, at the mission's
    margin where the reference's samples must stay. With `room` > 0 (m), a broad phase whose
    one-row pass covers at least that much (geometry.capped_clearance; cells of room /
    broadphase.LEAST_ROOM or more) where one pays, else none."""
    padded = pad_blocks(world, pow2_bucket(world.num_blocks, least))
    space = inflate(broadphase.attach(padded, None), margin=margin)
    if room <= 0.0:
        return space
    grid = broadphase.build_grid(
        np.asarray(space.blocks)[: world.num_blocks],
        space.boundary,
        min_cell=room / broadphase.LEAST_ROOM,
    )
    return broadphase.attach(space, grid)


@trace_cache.kept(static_argnames=("count", "disturbance", "steps", "dt"))
def training_trials(key, count: int, disturbance, steps: int, dt: float) -> robust.Trials:
    """`count` conditions for the objective: the nominal vehicle (no offset, no wind) and
    count - 1 drawn as robust.draw_trials draws the acceptance's (from another key)."""
    drawn = robust.draw_trials(
        key, robust.RobustConfig(trials=count, disturbance=disturbance), steps, dt
    )
    nominal = quad.QuadParams.tello()
    params = jax.tree_util.tree_map(lambda x, n: x.at[0].set(n), drawn.params, nominal)
    return robust.Trials(
        offset=drawn.offset.at[0].set(0.0), params=params, wind=drawn.wind.at[0].set(0.0)
    )


#: Control steps per piece of the refinement's flights: H is a multiple of it, and a compiled
#: step flies any number of pieces up to its capacity.
PIECE = 128


def step_count(duration: float, dt: float, hold_s: float) -> int:
    """H: the start's duration and the hold, rounded up to a multiple of PIECE steps."""
    return PIECE * math.ceil((duration + hold_s) / dt / PIECE)


def capacity(steps: int) -> int:
    """The compiled step's capacity for flights of `steps` (a multiple of PIECE): a power of two
    pieces, so flights of 9 to 16 pieces (11.5 to 20.5 s at 0.01 s), say, share one program."""
    return PIECE * pow2_bucket(math.ceil(steps / PIECE))


@dataclasses.dataclass(frozen=True)
class Refined:
    """One refined timing (host side).

    Attributes:
      trajectory: the re-timed spline through the same waypoints (trimmed to its segments),
        certified free at the mission's margin.
      clearance: m, the c_min it was refined for.
      penalty: P at that iterate.
      gains: the gains of that iterate (RefineProblem.gains itself from a durations-only
        search).
      joint: whether it comes from a joint search (its gains refined).
    """

    trajectory: spline.Trajectory
    clearance: float
    penalty: float
    gains: Any
    joint: bool = False


@dataclasses.dataclass(frozen=True)
class RefineProblem:
    """One flight whose timing is refined (host side).

    Attributes:
      trajectory: the candidate's spline.Trajectory (its real segments).
      waypoints: (n + 1, 3) m, its path.
      gains: the gain set it is flown with (control.Gains or GainSchedule).
      start: (3,) m.
      world: the obstacle World (any size: the penalty measures the blocks within
        RefineConfig.reach of the start's reference, spline.certify every block).
      margin: m, the clearance the refined curves are certified at.
      key: PRNG key of the objective's randomised conditions.
      method: the spline fitter, "cubic" or "min_snap" (spline.FITTERS).
      dt: s, control period.
      lead: s, the acceleration feed-forward's lead it is flown with.
      disturbance: disturbance.FlightConfig, the acceptance's disturbance model.

    The joint searches start from `gains` too (Retiming.joint_start).
    """

    trajectory: spline.Trajectory
    waypoints: Any
    gains: Any
    start: Any
    world: World
    margin: float
    key: jax.Array
    method: str
    dt: float
    lead: float
    disturbance: FlightConfig


def refine(problem: RefineProblem, config: RefineConfig = RefineConfig()) -> list[Refined]:
    """The refined durations of one candidate (host side), fastest first: per clearance threshold
    the iterates `picks` offers (the fastest feasible on the training flights and its back-offs,
    all faster than problem.trajectory) whose curves spline.certify proves free for the robot at
    problem.margin (the waypoints stay, the curve between them moves with the durations).

    Raises:
      InputError: an unknown method.
    """
    traj, method, dt, world = problem.trajectory, problem.method, problem.dt, problem.world
    if method not in spline.FITTERS:
        raise InputError(f"method {method!r}; use one of {sorted(spline.FITTERS)}")
    n = int(np.sum(np.asarray(traj.mask)))
    cap = pow2_bucket(n, 8)  # padded sizes: few shapes compile
    wp, mask = spline.pad_path(np.asarray(problem.waypoints, np.float32), cap)
    durations = np.zeros(cap, np.float32)
    durations[:n] = np.asarray(traj.durations)[:n]
    total0 = float(durations.sum())
    steps = step_count(total0, dt, config.hold_s)
    steps_cap = capacity(steps)
    # Drawn for the capacity: a longer draw begins with the same conditions (the gusts' noise
    # and their recursion run step by step).
    trials = training_trials(problem.key, config.conditions, problem.disturbance, steps_cap, dt)
    start_ref = _reference_jit(traj, steps, float(dt), float(problem.lead))
    near = near_blocks(world, start_ref.pos, config.reach)
    flights = Flights(
        gains=problem.gains,
        start=host.device_array(problem.start),
        trials=trials,
        robot_space=configuration_space(near, 0.0, room=max(config.clearances), least=NEAR_LEAST),
        cspace=configuration_space(near, problem.margin, least=NEAR_LEAST),
        margin=host.device_array(problem.margin),
        steps=host.device_array(steps, np.int32),
    )
    history, log_gains, pen = refine_durations(
        Retiming(
            host.device_array(wp),
            host.device_array(mask, bool),
            host.device_array(durations),
            flights,
            params_from_gains(problem.gains),
        ),
        RefineSettings(
            method=method, steps=steps_cap, dt=float(dt), lead=float(problem.lead), config=config
        ),
    )
    kept, seen = [], set()
    for ds, gs, ps, (c, joint) in zip(history, log_gains, pen, searches(config), strict=True):
        for i in picks(ds.sum(axis=1), ps, total0, config):
            d = ds[i]
            tag = d.tobytes() + gs[i].tobytes()
            if tag in seen:  # thresholds that never bound give the same iterates
                continue
            seen.add(tag)
            curve = jax.device_get(
                spline.FIT_JIT[method](
                    host.device_array(wp), host.device_array(d), host.device_array(mask, bool)
                )
            )
            if spline.certify(curve, world, problem.margin)[:n].all():
                kept.append(
                    Refined(
                        trajectory=spline.trim(curve, n),
                        clearance=float(c),
                        penalty=float(ps[i]),
                        gains=_iterate_gains(gs[i], problem.gains) if joint else problem.gains,
                        joint=joint,
                    )
                )
    return sorted(kept, key=lambda r: float(r.trajectory.duration))


def _iterate_gains(log_gains, start):
    """An iterate's gains, shaped like `start`."""
    return gains_from_params(host.device_array(log_gains), start)


def feasible(totals, penalties, start_penalty, total0: float, config: RefineConfig) -> np.ndarray:
    """Which iterates `picks` may offer (host side, elementwise): P at most
    config.feasible_penalty or the start's P (`start_penalty`), and a total duration (s) below
    the start's `total0`."""
    limit = np.maximum(config.feasible_penalty, start_penalty)
    return (np.asarray(penalties) <= limit) & (np.asarray(totals) < total0 * (1 - 1e-3))


def picks(totals, penalties, total0: float, config: RefineConfig) -> list[int]:
    """Which iterates of one optimisation to offer (host side): among those feasible on the
    training flights (P at most config.feasible_penalty or the start's P) and faster than the
    start, the fastest and, per back-off fraction f, the one whose total is nearest to
    fastest + f (start - fastest): if the fastest fails the acceptance, a bolder-than-start but
    more cautious one may pass it.

    Args:
      totals: (S,) s, each iterate's total duration; penalties: (S,) its P; total0: s, the
        start's total.

    Returns:
      Iterate indices, fastest first, without repeats.
    """
    totals, penalties = np.asarray(totals), np.asarray(penalties)
    candidates = np.flatnonzero(feasible(totals, penalties, penalties[0], total0, config))
    if not candidates.size:
        return []
    fastest = float(totals[candidates].min())
    chosen = []
    for f in (0.0, *config.backoffs):
        target = fastest + f * (total0 - fastest)
        i = int(candidates[np.argmin(np.abs(totals[candidates] - target))])
        if i not in chosen:
            chosen.append(i)
    return sorted(chosen, key=lambda i: totals[i])

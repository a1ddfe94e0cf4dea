"""A candidate's segment durations refined through the closed loop: the flights decide, not the
reference's envelope.

time_allocation times a spline against limits a reference should respect (speed, acceleration,
jerk); what the mission accepts is the flight, re-flown under randomised conditions. Those limits
are a proxy: uniform per curve, they slow every corner to what the hardest one needs. Here the
durations are optimised against the flights themselves. With d_i = exp(theta_i) per segment,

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

A ladder of thresholds c_min (one optimisation each, one vmapped call) gives timings from bold to
cautious. `refine` keeps, per threshold, the fastest iterate whose training flights did no worse
than the start's, where it is faster than the start and spline.certify proves it free; the
mission re-flies those under its acceptance trials and keeps the fastest that passes them all.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from p2a_jax import broadphase, geometry, robust, spline
from p2a_jax import quadrotor as quad
from p2a_jax import rollout as ro
from p2a_jax.errors import InputError
from p2a_jax.numerics import sum_sq3
from p2a_jax.world import World, inflate, pad_blocks, pow2_bucket


@dataclasses.dataclass(frozen=True)
class FlownTimingConfig:
    """Settings of the closed-loop refinement (static: a change recompiles).

    Attributes:
      enabled: refine the mission's kept flight (`p2a fly --no-flown-timing` turns it off: it
        costs about 30 s a flight on a 2-core CPU, docs/timing.md).
      steps: Adam steps.
      learning_rate: Adam's step in log-duration units.
      conditions: C, flights per objective evaluation (the first nominal).
      tracking_tolerance: m, e_tol, position error beyond which the penalty starts.
      clearances: m, the ladder of c_min, robot-cuboid clearance below which the penalty starts:
        one refined timing each.
      clearance_weight: w_clear, the clearance term's weight against the tracking term.
      weight_start, weight_end: the penalty weight w_k at the first and last step (geometric).
      max_speedup: a segment may become at most this many times shorter.
      max_slowdown: or at most this many times longer.
      hold_s: s, flown past the start's duration, at the goal (its hover counts too).
      feasible_penalty: an iterate counts as feasible on the training flights when its P is at
        most this or the start's; each threshold's fastest feasible iterate is returned.
      mode: "forward" (forward-mode: one flight carries a tangent per segment) or "reverse"
        (reverse mode through the rematerialised flight).
    """

    enabled: bool = True
    steps: int = 30
    learning_rate: float = 0.04
    conditions: int = 6
    tracking_tolerance: float = 0.25
    clearances: tuple[float, ...] = (0.05, 0.1, 0.15, 0.2)
    clearance_weight: float = 30.0
    weight_start: float = 3.0
    weight_end: float = 300.0
    max_speedup: float = 1.25
    max_slowdown: float = 1.6
    hold_s: float = 1.0
    mode: str = "reverse"
    feasible_penalty: float = 1e-4

    def __post_init__(self):
        if self.steps < 1 or self.conditions < 1 or not self.clearances:
            raise InputError("flown timing: steps, conditions and clearances must be >= 1")
        if not (self.learning_rate > 0 and 0 < self.weight_start <= self.weight_end):
            raise InputError("flown timing: learning_rate and the penalty weights must be positive")
        if not (self.max_speedup >= 1 and self.max_slowdown >= 1):
            raise InputError("flown timing: max_speedup and max_slowdown must be >= 1")
        if self.mode not in ("forward", "reverse"):
            raise InputError(f"flown timing: mode {self.mode!r}; use 'forward' or 'reverse'")
        if not (self.tracking_tolerance >= 0 and self.clearance_weight >= 0 and self.hold_s >= 0):
            raise InputError("flown timing: tolerance, clearance_weight and hold_s must be >= 0")


def _penalty_accumulator(tolerance, clearance_weight: float) -> ro.Accumulator:
    """Sum over steps of the tracking and clearance excesses; step k's clearance threshold comes
    in as its `extra`."""

    def init():
        return jnp.zeros((), jnp.float32)

    def update(acc, rec: ro.StepRecord, threshold):
        error = jnp.sqrt(sum_sq3(rec.state.pos - rec.ref_pos) + 1e-12)
        lost = jax.nn.relu(threshold - rec.clearance)
        return acc + jnp.square(jax.nn.relu(error - tolerance)) + clearance_weight * lost * lost

    return ro.Accumulator(init, update)


def reference_of(traj: spline.Trajectory, steps: int, dt: float, lead: float) -> ro.Reference:
    """(steps,) samples of `traj` at t_k = k dt as the mission flies it: its end held at rest,
    the acceleration feed-forward `lead` s ahead (lead static)."""
    times = jnp.float32(dt) * jnp.arange(steps, dtype=jnp.float32)
    # rollout.lead_feedforward's shift, sampled at t_k + lead itself (traced through the fit).
    ahead = ro.reference_from_spline(traj, times + jnp.float32(dt * round(lead / dt)))
    return dataclasses.replace(ro.reference_from_spline(traj, times), acc=ahead.acc)


def penalty(traj, gains, start, trials: robust.Trials, world: World, cspace: World, clearance,
            margin, *, steps: int, dt: float, lead: float, config: FlownTimingConfig) -> jax.Array:
    """() P of the module docstring: `traj` flown `steps` steps by `gains` from `start` + each
    trial's offset under its vehicle and wind (trials: C conditions of >= steps steps) in `world`,
    its samples kept free in `cspace` (the configuration space at `margin` m)."""
    ref = reference_of(traj, steps, dt, lead)
    own = geometry.clearance(ref.pos, cspace)  # (H,) m beyond the margin
    inside = jax.nn.relu(-own)
    # Where the reference itself has less room (near a start or goal), the flight is asked for
    # no more than the reference keeps.
    threshold = jnp.minimum(clearance, jax.lax.stop_gradient(own) + margin)
    rc = ro.RolloutConfig(steps=steps, dt=dt, remat=config.mode == "reverse")
    accumulator = _penalty_accumulator(config.tracking_tolerance, config.clearance_weight)

    def one(offset, params, wind):
        _, total = ro.run(rc, gains, ref, quad.rest_state(start + offset), params, world,
                          wind[:steps], None, accumulator, threshold)  # fmt: skip
        return total

    flown = jnp.mean(jax.vmap(one)(trials.offset, trials.params, trials.wind))
    return 100.0 * (flown + config.clearance_weight * jnp.sum(inside * inside)) / steps


def refine_durations(waypoints, mask, durations, gains, start, trials: robust.Trials,
                     world: World, cspace: World, margin, clearance, *, method: str, steps: int,
                     dt: float, lead: float, config: FlownTimingConfig):  # fmt: skip
    """Durations of the spline through `waypoints` minimising L of the module docstring.

    Pure and jit-able (the keyword arguments static); vmap it over clearance thresholds.

    Args:
      waypoints: (M + 1, 3) m, padded (spline.pad_path); mask: (M,) bool, real segments.
      durations: (M,) s, the start (a certified timing).
      gains: control.Gains or GainSchedule flown; start: (3,) m.
      trials: robust.Trials, C conditions of >= `steps` steps.
      world: the flights' World (mission.flight_world); cspace: the configuration space the
        reference must stay in (flown_timing.configuration_space) and its margin, m.
      clearance: () m, c_min (at most the reference's own robot clearance at each step).
      method: "cubic" or "min_snap"; steps: H control steps of dt s; lead: s, the feed-forward's.

    Returns:
      (config.steps, M) s, the durations before each Adam step's update (zero on padded
      segments), and (config.steps,) P at each.
    """
    fit = spline.FITTERS[method]
    theta0 = jnp.where(mask, jnp.log(jnp.where(mask, durations, 1.0)), 0.0)
    lo, hi = theta0 - math.log(config.max_speedup), theta0 + math.log(config.max_slowdown)
    total0 = jnp.sum(jnp.where(mask, durations, 0.0))

    def objective(theta, weight):
        d = jnp.where(mask, jnp.exp(theta), 0.0)
        p = penalty(fit(waypoints, d, mask), gains, start, trials, world, cspace, clearance, margin,
                    steps=steps, dt=dt, lead=lead, config=config)  # fmt: skip
        return jnp.sum(d) / total0 + weight * p, (d, p)

    opt = optax.adam(config.learning_rate, b1=0.7, b2=0.9)
    ratio = config.weight_end / config.weight_start

    def step(carry, k):
        theta, state = carry
        weight = config.weight_start * ratio ** (k / max(config.steps - 1, 1))
        differentiate = jax.jacfwd if config.mode == "forward" else jax.grad
        grad, aux = differentiate(objective, has_aux=True)(theta, weight)
        grad = jnp.where(mask, jnp.nan_to_num(grad), 0.0)
        updates, state = opt.update(grad, state, theta)
        theta = jnp.clip(optax.apply_updates(theta, updates), lo, hi)
        return (theta, state), aux

    _, history = jax.lax.scan(
        step, (theta0, opt.init(theta0)), jnp.arange(config.steps, dtype=jnp.float32)
    )
    return history


@functools.lru_cache(maxsize=8)
def _refine_batch(method: str, steps: int, dt: float, lead: float, config: FlownTimingConfig):
    run = functools.partial(refine_durations, method=method, steps=steps, dt=dt, lead=lead,
                            config=config)  # fmt: skip
    return jax.jit(jax.vmap(run, in_axes=(None,) * 9 + (0,)))


def configuration_space(world: World, margin: float) -> World:
    """The robot's configuration space at `margin` (its blocks padded to a power of two, no broad
    phase): where the reference's samples must stay."""
    padded = pad_blocks(world, pow2_bucket(world.num_blocks, 8))
    return broadphase.attach(inflate(broadphase.attach(padded, None), margin=margin), None)


def training_trials(key, count: int, disturbance, steps: int, dt: float) -> robust.Trials:
    """`count` conditions for the objective: the nominal vehicle (no offset, no wind) and
    count - 1 drawn as robust.draw_trials draws the acceptance's (from another key)."""
    drawn = robust.draw_trials(key, robust.RobustConfig(trials=count, disturbance=disturbance),
                               steps, dt)  # fmt: skip
    nominal = quad.QuadParams.tello()
    params = jax.tree_util.tree_map(lambda x, n: x.at[0].set(n), drawn.params, nominal)
    return robust.Trials(offset=drawn.offset.at[0].set(0.0), params=params,
                         wind=drawn.wind.at[0].set(0.0))  # fmt: skip


def step_count(duration: float, dt: float, hold_s: float) -> int:
    """H: the start's duration and the hold, rounded up to a multiple of 128 steps (few shapes
    compile)."""
    return 128 * math.ceil((duration + hold_s) / dt / 128)


@dataclasses.dataclass(frozen=True)
class Refined:
    """One refined timing (host side).

    Attributes:
      trajectory: the re-timed spline through the same waypoints (trimmed to its segments),
        certified free at the mission's margin.
      clearance: m, the c_min it was refined for.
      penalty: P at that iterate.
    """

    trajectory: spline.Trajectory
    clearance: float
    penalty: float


def refine(traj: spline.Trajectory, waypoints, gains, start, flown_world: World, world: World,
           margin: float, key, *, method: str, dt: float, lead: float, disturbance,
           config: FlownTimingConfig = FlownTimingConfig()) -> list[Refined]:  # fmt: skip
    """The refined timings of one candidate (host side), fastest first: per clearance threshold
    the fastest iterate feasible on the training flights (P at most config.feasible_penalty or
    the start's P), where it
    is faster than `traj` and spline.certify proves its curve free for the robot at `margin` (the
    waypoints stay, the curve between them moves with the durations).

    Args:
      traj: the candidate's Trajectory (its real segments); waypoints: (n + 1, 3) m, its path.
      gains: the gain set it is flown with; start: (3,) m.
      flown_world: the World the flights are checked in (without a broad phase in reverse
        mode); world: the obstacle World (certify).
      key: PRNG key of the objective's randomised conditions.
      disturbance: tuning.FlightConfig, the acceptance's disturbance model.

    Raises:
      InputError: an unknown method, or a flown_world with a broad phase in reverse mode.
    """
    if method not in spline.FITTERS:
        raise InputError(f"method {method!r}; use one of {sorted(spline.FITTERS)}")
    if flown_world.grid is not None and config.mode == "reverse":
        raise InputError(
            "flown timing: reverse mode cannot differentiate a flight through a broad phase (its "
            "query loop); pass the world without its grid, or mode='forward'"
        )
    n = int(np.sum(np.asarray(traj.mask)))
    cap = pow2_bucket(n, 8)  # padded sizes: few shapes compile
    wp, mask = spline.pad_path(np.asarray(waypoints, np.float32), cap)
    durations = np.zeros(cap, np.float32)
    durations[:n] = np.asarray(traj.durations)[:n]
    total0 = float(durations.sum())
    steps = step_count(total0, dt, config.hold_s)
    trials = training_trials(key, config.conditions, disturbance, steps, dt)
    run = _refine_batch(method, steps, float(dt), float(lead), config)
    history, pen = run(jnp.asarray(wp), jnp.asarray(mask), jnp.asarray(durations), gains,
                       jnp.asarray(start, jnp.float32), trials, flown_world,
                       configuration_space(world, margin), jnp.float32(margin),
                       jnp.asarray(config.clearances, jnp.float32))  # fmt: skip
    history, pen = np.asarray(history), np.asarray(pen)
    kept = []
    for ds, ps, c in zip(history, pen, config.clearances, strict=True):
        # The fastest iterate whose training flights kept within the thresholds, or did no
        # worse than the start's (a flight accepted already).
        feasible = np.flatnonzero(ps <= max(config.feasible_penalty, ps[0]))
        if not feasible.size:
            continue
        best = feasible[np.argmin(ds[feasible].sum(axis=1))]
        d = ds[best]
        if not float(d.sum()) < total0 * (1.0 - 1e-3):
            continue
        curve = jax.device_get(spline.FIT_JIT[method](jnp.asarray(wp), jnp.asarray(d),
                                                      jnp.asarray(mask)))  # fmt: skip
        if not spline.certify(curve, world, margin)[:n].all():
            continue
        kept.append(Refined(trajectory=spline.trim(curve, n), clearance=float(c),
                            penalty=float(ps[best])))  # fmt: skip
    return sorted(kept, key=lambda r: float(np.sum(r.trajectory.durations)))

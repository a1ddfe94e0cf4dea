"""Minimum-time allocation of a spline's segment durations within the vehicle's envelope.

The report times its spline by segment length and stretches it uniformly until the worst corner
is feasible, so every straight is flown at the corner's speed. Here the durations themselves are
optimised: d_i = exp(theta_i) per segment, minimising

    sum_i d_i  +  w  sum_i d_i mean_s [ relu(|v| / v_max - 1)^2 + sum_axes relu(|a_x| / a_max - 1)^2
                                       + relu(|j| / j_max - 1)^2 ]

(v, a, j sampled at S normalised times of segment i) through the differentiable spline fit
(fitting.cubic / fitting.min_snap) with optax's Adam, the penalty weight w growing geometrically
over the steps (penalty continuation: the optimum of the penalised problem approaches the
constrained one). The result is then stretched uniformly onto the envelope's boundary on a denser
sampling (`envelope_factor`; exact, the curve does not move), so the limits hold on the samples
whatever the optimiser reached. `optimise_durations` is pure and batched: vmap it over paths and
initialisations.

Durations change a fitted spline's shape (uniform stretches do not), so a re-timed curve must be
certified collision-free again: `allocate` (host side) refines each path with spline.refine (the
certified shape at the report's timing), optimises from several starts, and keeps the fastest
timing that certificate.certify proves free, blending back toward the certified timing when none
does.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax

from p2a_jax.errors import InputError, PlanningFailed
from p2a_jax.runtime import host, trace_cache
from p2a_jax.trajectory import allocation, certificate, fitting, piecewise, spline
from p2a_jax.world.model import World, pow2_bucket


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Envelope:
    """The limits a flown trajectory must respect (on its samples).

    Attributes:
      v_max: m/s, speed (a pytree: the fields may be arrays, e.g. a batch of speed limits).
      a_max: m/s^2, acceleration per world axis: the velocity loop clamps its correction at
        5 m/s^2 per axis, and a reference asking for all of it leaves none for the tracking.
      j_max: m/s^3, jerk magnitude: the attitude loop (time constant 0.3 s, rates clamped at
        1.5 rad/s) turns the thrust at a bounded rate, and faster changes of the acceleration
        are not followed.
    """

    v_max: float = 3.0
    a_max: float = 4.0
    j_max: float = 6.0

    def __post_init__(self):
        values = (self.v_max, self.a_max, self.j_max)
        if not all(isinstance(v, (int, float)) for v in values):
            return  # arrays inside jit / vmap: checked where they were made
        if not all(v > 0 for v in values):
            raise InputError(
                f"envelope: v_max {self.v_max}, a_max {self.a_max} and j_max {self.j_max} must "
                "be positive"
            )


@dataclasses.dataclass(frozen=True)
class TimingConfig:
    """Settings of the optimisation (static: a change recompiles).

    Attributes:
      steps: Adam steps.
      learning_rate: Adam's step in log-duration units.
      samples: samples per segment in the penalty.
      check_samples: samples per segment of the final stretch onto the envelope.
      weight_start, weight_end: the penalty weight w at the first and last step (geometric).
      min_duration: s, the shortest segment allowed.
    """

    steps: int = 200
    learning_rate: float = 0.05
    samples: int = 16
    check_samples: int = 64
    weight_start: float = 1.0
    weight_end: float = 1e4
    min_duration: float = 0.02

    def __post_init__(self):
        if self.steps < 1 or self.samples < 2 or self.check_samples < 2:
            raise InputError("timing: steps must be >= 1 and samples >= 2")
        if not (self.learning_rate > 0 and 0 < self.weight_start <= self.weight_end):
            raise InputError("timing: learning_rate and the penalty weights must be positive")


def _fit(method: str):
    return fitting.FITTERS[method]


def peaks(traj: piecewise.Trajectory, samples: int):
    """() sampled peaks over the real segments: speed m/s, per-axis acceleration m/s^2, jerk
    m/s^3 (`samples` evenly spaced normalised times per segment, both ends included)."""
    real = traj.mask[:, None]
    speed = jnp.linalg.norm(piecewise.sample_segments(traj, samples, 1), axis=-1)
    acc = jnp.max(jnp.abs(piecewise.sample_segments(traj, samples, 2)), axis=-1)
    jerk = jnp.linalg.norm(piecewise.sample_segments(traj, samples, 3), axis=-1)
    return tuple(jnp.max(jnp.where(real, x, 0.0)) for x in (speed, acc, jerk))


def envelope_factor(traj: piecewise.Trajectory, envelope: Envelope, samples: int = 64) -> jax.Array:
    """() the uniform time stretch (piecewise.scale_time; < 1 speeds up) after which the sampled
    peaks meet the envelope with one limit active: speed scales as 1/f, acceleration as 1/f^2,
    jerk as 1/f^3."""
    v, a, j = peaks(traj, samples)
    return jnp.maximum(
        jnp.maximum(v / envelope.v_max, jnp.sqrt(a / envelope.a_max)),
        jnp.cbrt(j / envelope.j_max),
    )


def violation(traj: piecewise.Trajectory, envelope: Envelope, samples: int) -> jax.Array:
    """() the envelope penalty: per segment, its duration times the mean over `samples` of the
    squared relative excesses of speed, each axis' acceleration and jerk (0 inside the envelope).
    """
    relu2 = lambda x: jnp.square(jax.nn.relu(x))  # noqa: E731
    vel = piecewise.sample_segments(traj, samples, 1)
    acc = piecewise.sample_segments(traj, samples, 2)
    jerk = piecewise.sample_segments(traj, samples, 3)
    speed = jnp.sqrt(jnp.sum(vel * vel, axis=-1) + 1e-12)
    jmag = jnp.sqrt(jnp.sum(jerk * jerk, axis=-1) + 1e-12)
    excess = (
        relu2(speed / envelope.v_max - 1.0)
        + jnp.sum(relu2(jnp.abs(acc) / envelope.a_max - 1.0), axis=-1)
        + relu2(jmag / envelope.j_max - 1.0)
    )  # (M, S)
    per_segment = jnp.where(traj.mask, traj.durations * jnp.mean(excess, axis=-1), 0.0)
    return jnp.sum(per_segment)


def optimise_durations(
    waypoints, mask, durations, method: str, envelope: Envelope, config: TimingConfig
) -> jax.Array:
    """Minimum-time durations of the spline through `waypoints`, within `envelope`.

    Pure and jit-able (method and config static); vmap it over paths, starts and envelopes.

    Args:
      waypoints: (M + 1, 3) m, padded (piecewise.pad_path).
      mask: (M,) bool, real segments.
      durations: (M,) s, the start (e.g. the report's proportional allocation); only its
        relative sizes matter (it is rescaled to the envelope first).
      method: "cubic" or "min_snap".
      envelope: the limits.
      config: TimingConfig.

    Returns:
      (M,) s, zero on padded segments: the optimised durations stretched onto the envelope (the
      sampled peaks meet it, one limit active).
    """
    fit = _fit(method)
    lo = jnp.log(jnp.float32(config.min_duration))
    safe = jnp.where(mask, jnp.maximum(durations, config.min_duration), 1.0)
    start = fit(waypoints, jnp.where(mask, safe, 0.0), mask)
    # Start on the envelope, and measure time in units of that start: a scale-free step size.
    scale = envelope_factor(start, envelope, config.samples)
    theta0 = jnp.where(mask, jnp.log(safe * scale), lo)
    total0 = jnp.sum(jnp.where(mask, safe * scale, 0.0))

    def objective(theta, weight):
        d = jnp.where(mask, jnp.exp(jnp.maximum(theta, lo)), 0.0)
        traj = fit(waypoints, d, mask)
        return (jnp.sum(d) + weight * violation(traj, envelope, config.samples)) / total0

    opt = optax.adam(config.learning_rate)
    ratio = config.weight_end / config.weight_start

    def step(carry, k):
        theta, state = carry
        weight = config.weight_start * ratio ** (k / max(config.steps - 1, 1))
        grad = jax.grad(objective)(theta, weight)
        grad = jnp.where(mask, jnp.nan_to_num(grad), 0.0)
        updates, state = opt.update(grad, state, theta)
        return (optax.apply_updates(theta, updates), state), None

    (theta, _), _ = jax.lax.scan(
        step, (theta0, opt.init(theta0)), jnp.arange(config.steps, dtype=jnp.float32)
    )
    d = jnp.where(mask, jnp.exp(jnp.maximum(theta, lo)), 0.0)
    factor = envelope_factor(fit(waypoints, d, mask), envelope, config.check_samples)
    return d * factor


@dataclasses.dataclass(frozen=True)
class Timed:
    """One path's timing (host side).

    Attributes:
      trajectory: the collision-free Trajectory within the envelope (segments = waypoints - 1).
      waypoints: (n + 1, 3) m, the certified path (spline.refine may have inserted points).
      duration_s: s, its total time.
      report_duration_s: s, the report's timing of the same curve (proportional times, stretched
        uniformly onto the same envelope).
      blend: 1.0 for the optimised timing as found, lower where it was blended toward the
        report's to pass the collision certificate, 0.0 for the report's timing itself.
    """

    trajectory: piecewise.Trajectory
    waypoints: np.ndarray
    duration_s: float
    report_duration_s: float
    blend: float


#: The optimiser is hundreds of Adam steps in one program, so its running, not its compiling, is
#: its cost: it is compiled at XLA's full optimisation whatever XLA_FLAGS make the process's
#: default (the test suite lowers it; a min-snap mission's optimisation ran 27 s at level 0
#: against 4.4 s at level 3, for 6.5 s against 2.4 s of compiling).
OPTIMISER_COMPILER_OPTIONS = {"xla_backend_optimization_level": 3}

_optimise_batch = trace_cache.persistent_jit(
    jax.vmap(optimise_durations, in_axes=(0, 0, 0, None, 0, None)),
    "optimise_durations",
    static_argnums=(3, 5),
    compiler_options=OPTIMISER_COMPILER_OPTIONS,
)


def _onto(wp, mask, report, optimised, lam, envelope, method: str, samples: int):
    """Durations blended in log space (lam of the optimised, 1 - lam of the report's), stretched
    onto the envelope (envelope_factor); zero on padded segments."""
    d = jnp.exp(
        lam * jnp.log(jnp.maximum(optimised, 1e-9)) + (1 - lam) * jnp.log(jnp.maximum(report, 1e-9))
    )
    d = jnp.where(mask, d, 0.0)
    return d * envelope_factor(_fit(method)(wp, d, mask), envelope, samples)


_onto_jit = trace_cache.persistent_jit(_onto, "onto", static_argnames=("method", "samples"))


def _stack_envelopes(envelopes) -> Envelope:
    return Envelope(
        *(
            host.device_array([getattr(e, f) for e in envelopes])
            for f in ("v_max", "a_max", "j_max")
        )
    )


def allocate(
    paths,
    world: World,
    margin: float,
    envelopes=(Envelope(),),
    method: str = "cubic",
    config: TimingConfig = TimingConfig(),
    blends=(1.0, 0.75, 0.5, 0.25),
    progress=None,
) -> list[list[Timed]]:
    """The fastest certified timing of each path within each envelope (host side).

    Each path is refined once (spline.refine at `margin` with the report's proportional timing:
    the certified shape, the same at every speed); the optimisation starts from that timing and
    from the trapezoidal one, every path x envelope x start in one vmapped call; the faster
    start's result is kept if certificate.certify proves it free at `margin`, else its log-durations
    are blended toward the report's (`blends`, then the report's timing itself, certified).

    Args:
      paths: [(n_k + 1, 3)] m, waypoint paths free for the robot at `margin`.
      world: the obstacle world (not inflated).
      margin: m, clearance beyond the robot cuboid.
      envelopes: the limits to time each path for (e.g. several speed limits).
      method, config: "cubic" or "min_snap", TimingConfig.
      blends: the blend weights tried, highest first.
      progress: None, or called as progress(done, total) after each path's refinement and each
        certification (total = paths x (1 + envelopes)), e.g. to draw a progress bar.

    Returns:
      timed[k][e]: path k's timing within envelopes[e]; timed[k] is empty for a path that
      spline.refine could not certify (the others are still timed).

    Raises:
      InputError: a bad method or path.
      PlanningFailed: when spline.refine fails on every path (its first error).
    """
    if method not in fitting.FITTERS:
        raise InputError(f"method {method!r}; use one of {sorted(fitting.FITTERS)}")
    envelopes = list(envelopes)
    total, done = len(paths) * (1 + len(envelopes)), 0

    def tick(steps: int = 1) -> None:
        nonlocal done
        for _ in range(steps):
            done += 1
            if progress is not None:
                progress(done - 1, total)

    refined = _refine_paths(paths, world, margin, envelopes, method, tick)
    jobs = _optimisation_jobs([r for r in refined if r is not None], envelopes)
    optimised = _optimise_jobs(jobs, method, config)
    return _certify_durations(
        refined, jobs, optimised, world, margin, envelopes, method, config, blends, tick
    )


def _refine_paths(paths, world: World, margin: float, envelopes, method: str, tick) -> list:
    """Each path refined once: spline.refine at `margin` with the report's proportional timing at
    the slowest envelope (the certified shape, the same at every speed).

    Returns:
      [Refined or None], None for a path that spline.refine could not certify; `tick` is called
      once per path, and once per envelope more for a failed one (nothing to certify there).

    Raises:
      PlanningFailed: the first path's error when every path failed.
    """
    slowest = min(envelopes, key=lambda e: e.v_max)
    refine_config = spline.RefineConfig(
        method=method,
        allocation="proportional",
        v_max=slowest.v_max,
        a_max=slowest.a_max,
        margin=margin,
    )
    refined, failures = [], []
    for p in paths:
        try:
            refined.append(spline.refine(p, world, refine_config))
        except PlanningFailed as e:  # this path only: the others may still be timed
            refined.append(None)
            failures.append(e)
            tick(len(envelopes))  # nothing to certify for this path
        tick()
    if all(r is None for r in refined):
        raise failures[0]
    return refined


def _optimisation_jobs(kept, envelopes) -> list:
    """The optimiser's starts: per refined path and envelope, (waypoints (M + 1, 3) m, mask (M,),
    durations (M,) s, envelope) from the report's timing and from the trapezoidal one, every
    path padded to one power-of-two segment count M (few shapes compile)."""
    longest = max(len(r.waypoints) - 1 for r in kept)
    cap = pow2_bucket(longest, 8)  # padded sizes: few shapes compile
    jobs = []  # (waypoints, mask, start, envelope): per path, per envelope, two starts
    for r in kept:
        wp, mask = piecewise.pad_path(r.waypoints, cap)
        report = np.zeros(cap, np.float32)
        report[: len(r.waypoints) - 1] = np.asarray(r.trajectory.durations)
        for e in envelopes:
            trapezoid = np.asarray(
                allocation.allocate_times_trapezoidal(
                    host.device_array(wp), e.v_max, e.a_max, host.device_array(mask, bool)
                )
            )
            jobs += [(wp, mask, report, e), (wp, mask, trapezoid, e)]
    return jobs


def _optimise_jobs(jobs, method: str, config: TimingConfig) -> np.ndarray:
    """(J, M) s, the optimised durations of every job (`_optimisation_jobs`) in one vmapped call."""
    return np.asarray(
        _optimise_batch(
            host.device_array(np.stack([j[0] for j in jobs])),
            host.device_array(np.stack([j[1] for j in jobs]), bool),
            host.device_array(np.stack([j[2] for j in jobs])),
            method,
            _stack_envelopes([j[3] for j in jobs]),
            config,
        )
    )


def _certify_durations(
    refined, jobs, optimised, world, margin, envelopes, method, config, blends, tick
) -> list[list[Timed]]:
    """timed[k][e] (`allocate`'s result) from the optimised durations (J, M) s of the jobs; `tick`
    is called after each certification."""
    timed, per_path, k = [], 2 * len(envelopes), 0
    for r in refined:
        if r is None:
            timed.append([])
            continue
        wp, mask, report, _ = jobs[k * per_path]
        mine = optimised[k * per_path : (k + 1) * per_path]
        row = []
        for e in envelopes:
            # A timing found for a slower speed limit (same acceleration and jerk limits) is
            # feasible here too: the optimiser's local minima differ, the best of them is kept.
            pool = [
                mine[2 * j + s]
                for j, f in enumerate(envelopes)
                if f.v_max <= e.v_max and (f.a_max, f.j_max) == (e.a_max, e.j_max)
                for s in (0, 1)
            ]
            row.append(
                _certified(r, wp, mask, report, pool, world, margin, e, method, config, blends)
            )
            tick()
        timed.append(row)
        k += 1
    return timed


def _certified(
    refined, wp, mask, report, optimised, world, margin, envelope, method, config, blends
) -> Timed:
    """The fastest of the optimised durations, each stretched onto `envelope` (or their blends
    toward the report's), that certificate.certify proves free; the report's timing when none is."""
    wp, mask = host.device_array(wp), host.device_array(mask, bool)
    n = len(refined.waypoints) - 1
    onto = functools.partial(
        _onto_jit, wp, mask, envelope=envelope, method=method, samples=config.check_samples
    )
    report = host.device_array(report)
    report = onto(report, report, 0.0)
    report_total = float(np.sum(np.asarray(report)))
    candidates = sorted(
        {
            float(np.sum(d)): d
            for d in (np.asarray(onto(report, host.device_array(d), 1.0)) for d in optimised)
        }.items()
    )  # fastest first; equal durations once
    chosen = None
    for lam in blends:
        for total, d in candidates:
            if lam < 1.0:
                d = np.asarray(onto(report, host.device_array(d), lam))
                total = float(np.sum(d))
            if total >= report_total:
                continue  # no faster than the report's timing
            traj = fitting.FIT_JIT[method](wp, host.device_array(d), mask)
            if certificate.certify(traj, world, margin)[:n].all():
                chosen = (traj, lam)
                break
        if chosen is not None:
            break
    if chosen is None:
        chosen = (fitting.FIT_JIT[method](wp, report, mask), 0.0)
    trimmed, lam = piecewise.trim(jax.device_get(chosen[0]), n), chosen[1]
    return Timed(
        trajectory=trimmed,
        waypoints=np.asarray(refined.waypoints),
        duration_s=float(trimmed.duration),
        report_duration_s=report_total,
        blend=lam,
    )

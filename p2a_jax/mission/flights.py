"""Flying candidates: every candidate with every gain set of a FlightSetup at once (one vmapped,
jit-compiled call, nominal vehicle), each judged safe when it reaches the goal collision-free
with the safety clearance and a bounded tracking error.

The references are sampled on the host's time grid at the control period and held at their end
points; flights of similar length and maps of similar size share compiled programs (`step_bucket`,
`flight_world`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight import rollout as ro
from p2a_jax.flight.control import Gains
from p2a_jax.mission.results import Candidate, SpeedTrial
from p2a_jax.mission.stages import CandidatePool, FlightSetup, Flown, Planned, Problem
from p2a_jax.runtime import host, resources, trace_cache
from p2a_jax.runtime.walltime import compile_cached, run_timed
from p2a_jax.trajectory import spline
from p2a_jax.world import broadphase, geometry
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, World, inflate, pad_blocks, pow2_bucket


def flight_setup(problem: Problem, planned: Planned) -> FlightSetup:
    """The flights' shared inputs: fly's gains ("given") and, optimal timing with
    MissionConfig.report_gains, the report's ("report") when they differ; the flight world."""
    config, gains = problem.config, problem.gains
    gain_sets = [("given", gains)]
    report = Gains.report()
    if config.timing == "optimal" and config.report_gains and not _same_gains(gains, report):
        gain_sets.append(("report", report))
    return FlightSetup(
        world=problem.world,
        flown_in=flight_world(problem.world),
        start=problem.start,
        seed=problem.seed,
        gain_sets=tuple(gain_sets),
        stacked=ro.stack_gains([g for _, g in gain_sets]),
        margin=planned.margin,
        plan_margin=planned.plan_margin,
        kind=problem.kind,
        config=config,
    )


def fly_candidates(setup: FlightSetup, cands, progress: Callable[[str], None]) -> Flown:
    """Every candidate of `cands` with every gain set of `setup`, nominal vehicle, one vmapped
    call. Returns Flown: a pool of `cands` and a SpeedTrial per flight (gain-set-major,
    candidate-major within each gain set: (G * C,)), the references (C,) and steps."""
    config, cands = setup.config, tuple(cands)
    refs, steps = references(cands, config.dt, config.settle_time)
    n, g = len(cands), len(setup.gain_sets)
    resources.check_flight(steps, n * g, what=f"flying {n} candidates x {g} gain sets")
    gains, tiled = _every_pairing(setup.stacked, refs, n, g)
    rollout_config = ro.RolloutConfig(
        steps=steps,
        dt=config.dt,
        goal_tolerance=config.goal_tolerance,
        clearance_cap=config.clearance_cap,
    )
    init = quad.rest_state(setup.start)
    args = (
        gains,
        tiled,
        init,
        quad.QuadParams.tello(),
        setup.flown_in,
        host.device_array(np.zeros(3)),
    )
    leads = len({c.lead for c in cands})
    progress(
        f"candidates flying {n // leads} candidates x {leads} feed-forward(s) x {g} gain "
        "set(s) at once ..."
    )
    evaluate = _candidates_evaluator(rollout_config)
    compiled, compile_s = compile_cached(
        evaluate,
        *args,
        compiler_options=ro.compiler_options(),
        label="flight",
        static=("candidates", rollout_config),
    )
    batch, run_s = run_timed(compiled, *args)
    trials = _trials(setup, cands, jax.device_get(batch))
    safe = [t for t in trials if t.safe]
    line = f"           {len(safe)}/{len(trials)} safe"
    if safe:
        f = min(safe, key=lambda t: t.goal_time_s)
        line += (
            f"; fastest {f.goal_time_s:.2f} s (path {f.path}, {f.v_max:g} m/s, "
            f"{f.a_max:g} m/s^2, {f.gains} gains)"
        )
    progress(f"{line} ({run_s:.2f} s + compile {compile_s:.1f} s)")
    return Flown(
        pool=CandidatePool(candidates=cands, trials=tuple(trials)),
        refs=refs,
        steps=steps,
        wall_times={"candidates_compile": compile_s, "candidates": run_s},
    )


def _trials(setup: FlightSetup, cands, batch) -> list[SpeedTrial]:
    """A SpeedTrial per flight of `batch` (rollout.FlightMetrics with a leading (G * C,) axis,
    numpy)."""
    config, n = setup.config, len(cands)
    trials = []
    for i in range(len(setup.gain_sets) * n):
        c = cands[i % n]
        safe = bool(
            batch.reached_goal[i]
            and not batch.collided[i]
            and not batch.diverged[i]
            and batch.min_clearance[i] > setup.safety
            and batch.max_pos_error[i] <= config.max_tracking_error
        )
        trials.append(
            SpeedTrial(
                v_max=c.v_max,
                duration_s=float(c.trajectory.duration),
                reached_goal=bool(batch.reached_goal[i]),
                collided=bool(batch.collided[i]),
                diverged=bool(batch.diverged[i]),
                min_clearance_m=float(batch.min_clearance[i]),
                tracking_rmse_m=float(batch.pos_rmse[i]),
                max_tracking_error_m=float(batch.max_pos_error[i]),
                goal_time_s=float(batch.goal_time[i]),
                safe=safe,
                candidate=i % n,
                gains=setup.gain_sets[i // n][0],
                path=c.path,
                a_max=c.a_max,
                lead=c.lead,
            )
        )
    return trials


def first_twins(order, trials, cands) -> dict[int, int]:
    """{trial index: the first trial in `order` flying the same gains on the same trajectory, to
    1e-4 m and s (speed limits the optimisation never reached give durations equal but for the
    last bits)}."""
    first, twin = {}, {}
    for i in order:
        t = cands[trials[i].candidate].trajectory
        key = (
            trials[i].gains,
            trials[i].lead,
            (np.round(np.asarray(t.coeffs), 4) + 0.0).tobytes(),
            (np.round(np.asarray(t.durations), 4) + 0.0).tobytes(),
        )  # -0.0 as 0.0
        twin[i] = first.setdefault(key, i)
    return twin


def start_offset(setup: FlightSetup, offset: float) -> float:
    """m, a randomised flight's start offset of at most `offset` that never puts the robot into a
    block or through the boundary: near one, it shrinks to 90% of the start's clearance (the
    re-flights' and the per-flight tuning's offsets alike)."""
    start = host.device_array([setup.start])
    room = 0.9 * float(np.asarray(geometry.clearance(start, inflate(setup.flown_in)))[0])
    return min(offset, max(room, 0.0))


def flight_world(world: World, least: int = 8) -> World:
    """The world the flights are checked in (host side): its blocks padded to a power of two (at
    least `least`), so maps of similar size share compiled flights (their steps are rounded up
    too: `step_bucket`), and, from broadphase.MIN_BLOCKS real blocks, a broad phase reaching the
    robot cuboid, so each step tests a few blocks instead of every one (rollout.run; the same
    answers)."""
    padded = pad_blocks(world, pow2_bucket(world.num_blocks, least))
    if world.num_blocks < broadphase.MIN_BLOCKS:
        return broadphase.attach(padded, None)
    return broadphase.with_grid(padded, reach=ROBOT_HALF_EXTENTS)


def step_bucket(steps: int) -> int:
    """The flight length `steps` rounded up to a multiple of the largest power of two at most
    1/8 of it (less than 1/8 more steps): flights of similar length share a compiled rollout."""
    steps = max(int(steps), 1)
    quantum = 1 << max(0, steps.bit_length() - 4)
    return -(-steps // quantum) * quantum


def references(cands: tuple[Candidate, ...] | list[Candidate], dt: float, settle: float):
    """The candidates' trajectories sampled at the control period on one time grid (a leading
    axis), each holding its end point (velocity and acceleration zero) once it has ended, at least
    `settle` s past the longest (the steps rounded up by `step_bucket`), each one's acceleration
    feed-forward its `lead` s ahead (rollout.lead_feedforward). Returns (Reference with a leading
    (N,) axis, steps)."""
    trajectories = [c.trajectory for c in cands]
    cap = max(int(t.mask.shape[0]) for t in trajectories)
    cap = pow2_bucket(cap, 8)  # padded sizes: few shapes compile
    stacked = jax.tree_util.tree_map(
        lambda *xs: np.stack(xs), *[hold_padded(t, cap) for t in trajectories]
    )
    longest = max(float(t.duration) for t in trajectories)
    steps = step_bucket(int(math.ceil((longest + settle) / dt)))
    refs = _sample_references(stacked, np.float32(dt) * np.arange(steps, dtype=np.float32))
    return ro.lead_feedforward(refs, [c.lead for c in cands], dt), steps


def hold_padded(traj: spline.Trajectory, cap: int) -> spline.Trajectory:
    """spline.pad_trajectory on the host (numpy): `cap` segments, the extra ones holding the end
    point (no device work per candidate)."""
    coeffs, durations = np.asarray(traj.coeffs), np.asarray(traj.durations)
    mask = np.asarray(traj.mask)
    extra = cap - coeffs.shape[0]
    last = int(np.flatnonzero(mask)[-1])
    hold = np.zeros((extra,) + coeffs.shape[1:], coeffs.dtype)
    hold[:, :, 0] = coeffs[last].sum(axis=-1)  # the normalised polynomial at s = 1
    durations = np.concatenate([durations, np.zeros(extra, durations.dtype)])
    starts = np.concatenate([[0.0], np.cumsum(durations)[:-1]]).astype(durations.dtype)
    return spline.Trajectory(
        coeffs=np.concatenate([coeffs, hold]),
        durations=durations,
        starts=starts,
        mask=np.concatenate([mask, np.zeros(extra, bool)]),
    )


def _references_at(stacked: spline.Trajectory, times) -> ro.Reference:
    return jax.vmap(lambda tr: ro.reference_from_spline(tr, times))(stacked)


_sample_references = trace_cache.persistent_jit(_references_at, "sample_references")


@functools.lru_cache(maxsize=16)
def _candidates_evaluator(config: ro.RolloutConfig):
    """evaluate vmapped over gain sets and references (one flight each); cached per
    configuration so later flights of the same length reuse the compiled executable."""
    return jax.vmap(ro.make_evaluate(config), in_axes=(0, 0, None, None, None, None))


@trace_cache.kept(static_argnames=("n", "g"))
def _every_pairing(stacked, refs, n: int, g: int):
    """Gain-set-major pairs of `g` stacked gain sets and `n` references: each gain set repeated
    n times, the references tiled g times (leading axes (g * n,))."""
    gains = jax.tree_util.tree_map(lambda x: jnp.repeat(x, n, axis=0), stacked)
    tiled = jax.tree_util.tree_map(lambda x: jnp.tile(x, (g,) + (1,) * (x.ndim - 1)), refs)
    return gains, tiled


def _same_gains(a, b) -> bool:
    return type(a) is type(b) and a.to_dict() == b.to_dict()

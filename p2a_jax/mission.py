"""The main job: plan, smooth, choose the fastest safe speed, fly and verify.

    load -> inflate (robot cuboid + margin) -> K RRT* planners + shortening -> spline + refine
         -> time-scale to candidate speeds, fly them all at once (vmap) -> keep the fastest flight
            that reaches the goal collision-free with the safety clearance -> fly it (full log)
         -> verify the flown robot cuboid with the exact segment test

`fly` is host-level (it validates, raises, times compilation apart from running and retries with a
smaller margin when a narrow passage needs it); every stage inside is a jit-compiled pure function
from the modules it calls. Nothing here prints or writes files: progress goes to a callback.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax import budget, geometry, planning, rrt_star, spline
from p2a_jax import quadrotor as quad
from p2a_jax import rollout as ro
from p2a_jax.control import Gains
from p2a_jax.errors import InputError, PlanningFailed
from p2a_jax.timing import compile_timed, run_timed
from p2a_jax.world import ROBOT_HALF_EXTENTS, World, inflate, load_map

TRAJECTORIES = {"cubic": "cubic", "min-snap": "min_snap", "min_snap": "min_snap"}


@dataclasses.dataclass(frozen=True)
class MissionConfig:
    """Settings of `fly` (static).

    Attributes:
      planners: K RRT* planners run at once; the shortest shortened path is kept.
      iterations: RRT* iterations per planner.
      margin: m, clearance planned and kept beyond the robot cuboid (room for tracking error);
        lowered automatically (halved, then 0) when a narrow passage or an end point needs it.
      path_clearance: m, further clearance the planned path keeps beyond `margin`: the room the
        smooth spline may bulge into at the corners of the taut path (the planner's margin is
        margin + path_clearance, the spline's is margin; both shrink together near an end point).
      trajectory: "cubic" (the report's) or "min-snap".
      speeds: m/s, candidate speed limits, flown together; the fastest safe one is kept.
      a_max: m/s^2, acceleration limit; candidate v gets min(a_max, 1.5 v / s) so faster
        candidates may also brake and turn harder (the velocity loop clamps at 5 m/s^2).
      safety_clearance: m, least robot-cuboid clearance a flight must keep to be chosen.
      max_tracking_error: m, largest position error a flight may have to be chosen (clearance is
        what keeps a flight safe; this keeps it close to the plan it was verified on).
      settle_time: s, hover at the goal after the trajectory ends.
      dt: s, control period.
      goal_tolerance: m, the goal counts as reached within this distance.
    """

    planners: int = 8
    iterations: int = 2000
    margin: float = 0.15
    path_clearance: float = 0.03
    trajectory: str = "cubic"
    speeds: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0)
    a_max: float = 4.0
    safety_clearance: float = 0.03
    max_tracking_error: float = 0.5
    settle_time: float = 3.0
    dt: float = 0.01
    goal_tolerance: float = 0.1


@dataclasses.dataclass(frozen=True)
class SpeedTrial:
    """One candidate speed, flown in the batch. Times in s, distances in m."""

    v_max: float
    duration_s: float
    reached_goal: bool
    collided: bool
    diverged: bool
    min_clearance_m: float
    tracking_rmse_m: float
    max_tracking_error_m: float
    goal_time_s: float
    safe: bool


@dataclasses.dataclass(frozen=True)
class MissionResult:
    """Everything `fly` produced (host-side numpy; times in s, distances in m, world frame).

    Attributes:
      map: the map file (or "<world>").
      start, goal: (3,) m.
      seed: planner seed.
      world: the map; cspace: its configuration space at `margin`.
      margin: m, the margin actually used.
      plan: planning.Solution (tree, raw and shortened paths, timings).
      waypoints: (W, 3) m, the refined waypoint path the trajectory passes through.
      trajectory: the flown spline (spline.Trajectory).
      trajectory_kind: "cubic" or "min_snap".
      trials: the candidate speeds flown.
      chosen: index into trials of the flight kept.
      log: rollout.FlightLog of the kept flight (numpy).
      metrics: rollout.FlightMetrics of the kept flight (numpy).
      verified_collision_free: the host re-check of the flown cuboid (exact segment test).
      gains: the controller gains flown.
      timings: stage -> seconds (compile and run apart).
    """

    map: str
    start: np.ndarray
    goal: np.ndarray
    seed: int
    world: World
    cspace: World
    margin: float
    plan: planning.Solution
    waypoints: np.ndarray
    trajectory: spline.Trajectory
    trajectory_kind: str
    trials: list[SpeedTrial]
    chosen: int
    log: ro.FlightLog
    metrics: ro.FlightMetrics
    verified_collision_free: bool
    gains: Gains
    timings: dict[str, float]

    @property
    def collision_free(self) -> bool:
        return bool(self.verified_collision_free and not self.metrics.collided)

    @property
    def reached_goal(self) -> bool:
        return bool(self.metrics.reached_goal and not self.metrics.diverged)

    @property
    def success(self) -> bool:
        return self.collision_free and self.reached_goal

    def summary(self) -> dict:
        """The summary.json contract of DESIGN.md, plus details."""
        m = self.metrics
        trial = self.trials[self.chosen]
        return {
            "map": self.map,
            "start": self.start.tolist(),
            "goal": self.goal.tolist(),
            "seed": self.seed,
            "success": self.success,
            "collision_free": self.collision_free,
            "reached_goal": self.reached_goal,
            "path_length_m": float(self.plan.cost),
            "raw_path_length_m": float(self.plan.raw_cost),
            "planning_time_s": float(self.plan.planning_time_s),
            "trajectory_duration_s": float(self.trajectory.duration),
            "flight_time_s": float(m.goal_time) if self.reached_goal else None,
            "tracking_rmse_m": float(m.pos_rmse),
            "max_tracking_error_m": float(m.max_pos_error),
            "velocity_rmse_mps": float(m.vel_rmse),
            "min_clearance_m": float(m.min_clearance),
            "saturated_fraction": float(m.saturated_fraction),
            "diverged": bool(m.diverged),
            "speed_limit_mps": trial.v_max,
            "margin_m": self.margin,
            "trajectory": self.trajectory_kind,
            "waypoints": len(self.waypoints),
            "gains": self.gains.to_dict(),
            "speed_trials": [dataclasses.asdict(t) for t in self.trials],
            "timings_s": self.timings,
        }


def _quiet(_: str) -> None:
    pass


def _end_point_room(world: World, start, goal) -> float:
    """m: 90% of the robot's clearance at the start or goal, whichever is less (a margin larger
    than that would put an end point out of the planner's free space)."""
    ends = jnp.asarray(np.stack([start, goal]), jnp.float32)
    return 0.9 * float(jnp.min(geometry.clearance(ends, inflate(world))))


def candidate_factors(traj: spline.Trajectory, v_limits, a_max: float) -> list[float]:
    """Time-stretch factors that bring `traj` to each speed limit v (with acceleration limit
    min(a_max, 1.5 v)), as in spline.limits_factor but allowed below 1 (faster than `traj`)."""
    speed, acc = (float(x) for x in jax.device_get(spline.peak_speed_acceleration(traj)))
    return [max(speed / v, math.sqrt(acc / min(a_max, 1.5 * v)), 1e-3) for v in v_limits]


@functools.lru_cache(maxsize=16)
def _speed_evaluator(config: ro.RolloutConfig):
    """evaluate vmapped over references (one per candidate speed); cached per configuration so
    later flights of the same length reuse the compiled executable."""
    return jax.vmap(ro.make_evaluate(config), in_axes=(None, 0, None, None, None, None))


@functools.lru_cache(maxsize=16)
def _simulator(config: ro.RolloutConfig):
    return ro.make_rollout(config)


def speed_references(traj: spline.Trajectory, factors, dt: float, settle: float):
    """The same curve time-stretched by each factor, sampled at the control period.

    Args:
      traj: the refined trajectory (any speed).
      factors: (S,) time-stretch factors (spline.scale_time).
      dt: s; settle: s of hover at the goal after the slowest candidate ends.

    Returns:
      (scaled, references, steps): S trajectories (a leading axis), a Reference with a leading
      (S,) axis and T = steps samples, velocity and acceleration zero once a candidate has ended.
    """
    scaled = jax.tree_util.tree_map(
        lambda *xs: jnp.stack(xs), *[spline.scale_time(traj, f) for f in factors]
    )
    longest = float(jnp.max(scaled.durations.sum(axis=-1)))
    steps = int(math.ceil((longest + settle) / dt))
    times = dt * jnp.arange(steps, dtype=jnp.float32)

    def sample(tr):
        pos, vel, acc_, _ = spline.evaluate(tr, times)
        moving = (times <= tr.duration)[:, None]
        return ro.make_reference(pos, jnp.where(moving, vel, 0.0), jnp.where(moving, acc_, 0.0))

    return scaled, jax.vmap(sample)(scaled), steps


def fly(
    map_or_world: str | Path | World,
    start,
    goal,
    seed: int = 0,
    gains: Gains | None = None,
    config: MissionConfig = MissionConfig(),
    progress: Callable[[str], None] = _quiet,
) -> MissionResult:
    """Plan, smooth, choose the fastest safe speed, fly and verify one problem.

    Args:
      map_or_world: a map file or a World (not inflated).
      start, goal: (3,) m, world frame.
      seed: planner seed (same inputs and seed: same result).
      gains: controller gains (default: the shipped preset, Gains.tuned()).
      config: MissionConfig.
      progress: called with one line per stage.

    Raises:
      MapError, InfeasibleProblem, PlanningFailed, InputError.
    """
    if config.trajectory not in TRAJECTORIES:
        raise InputError(f"trajectory {config.trajectory!r}; use 'cubic' or 'min-snap'")
    if not config.speeds or min(config.speeds) <= 0:
        raise InputError("speeds must be positive")
    kind = TRAJECTORIES[config.trajectory]
    if isinstance(map_or_world, World):
        world, map_name = map_or_world, "<world>"
    else:
        world, map_name = load_map(map_or_world), str(map_or_world)
    start = np.asarray(start, np.float64).reshape(-1)
    goal = np.asarray(goal, np.float64).reshape(-1)
    planning.check_endpoints(world, start, goal)
    gains = Gains.tuned() if gains is None else gains
    timings: dict[str, float] = {}

    # --- plan (with the widest margin that works). The planner keeps margin + path_clearance
    # from the blocks; the spline then only has to keep `margin`, so it may bulge into the rest.
    room = _end_point_room(world, start, goal)
    rrt_config = rrt_star.RRTStarConfig(iterations=config.iterations)
    tries = [config.margin, config.margin / 2, 0.0] if config.margin > 0 else [0.0]
    plan = None
    for i, wanted in enumerate(tries):
        plan_margin = min(wanted + config.path_clearance, room)
        margin = plan_margin * wanted / (wanted + config.path_clearance)
        progress(
            f"plan       {config.planners} RRT* planners x {config.iterations} iterations, "
            f"margin {plan_margin:.3g} m ..."
        )
        try:
            plan = planning.solve(
                world, start, goal, jax.random.key(seed), config.planners, rrt_config,
                margin=plan_margin,
            )  # fmt: skip
            break
        except PlanningFailed:
            if i == len(tries) - 1:
                raise
            progress(f"           no path at margin {plan_margin:.3g} m; trying a smaller margin")
    timings["plan_compile"] = plan.compile_time_s
    timings["plan"] = plan.planning_time_s
    progress(
        f"           {plan.cost:.2f} m (RRT* {plan.raw_cost:.2f} m), {plan.solved_planners}/"
        f"{config.planners} solved, {plan.planning_time_s:.2f} s "
        f"(+ compile {plan.compile_time_s:.1f} s)"
    )

    # --- smooth
    t0 = time.perf_counter()
    refined = spline.refine(
        plan.path, world,
        spline.RefineConfig(
            method=kind, allocation="proportional" if kind == "cubic" else "trapezoidal",
            v_max=1.0, a_max=config.a_max, margin=margin,
        ),
    )  # fmt: skip
    timings["refine"] = time.perf_counter() - t0
    progress(
        f"smooth     {kind} spline through {len(refined.waypoints)} waypoints, collision-free at "
        f"margin {margin:.3g} m ({timings['refine']:.2f} s)"
    )

    # --- choose the fastest safe speed: every candidate flown at once
    # Candidates the acceleration limit makes equal are flown once, at the lowest speed limit.
    speeds, factors = [], []
    for v, f in zip(
        sorted(config.speeds),
        candidate_factors(refined.trajectory, sorted(config.speeds), config.a_max),
        strict=True,
    ):
        if not factors or f < factors[-1] * (1 - 1e-6):
            speeds.append(v)
            factors.append(f)
    longest = float(refined.trajectory.duration) * max(factors) + config.settle_time
    budget.check_flight(
        math.ceil(longest / config.dt), len(factors), what=f"flying {len(factors)} candidate speeds"
    )
    scaled, refs, steps = speed_references(
        refined.trajectory, factors, config.dt, config.settle_time
    )
    rollout_config = ro.RolloutConfig(
        steps=steps, dt=config.dt, goal_tolerance=config.goal_tolerance
    )
    init = quad.rest_state(jnp.asarray(start, jnp.float32))
    params = quad.QuadParams.tello()
    wind = jnp.zeros(3, jnp.float32)
    evaluate = _speed_evaluator(rollout_config)
    args = (gains, refs, init, params, world, wind)
    progress(f"speeds     flying {len(speeds)} candidate speeds {speeds} m/s at once ...")
    compiled, compile_s = compile_timed(evaluate, *args, compiler_options=ro.compiler_options())
    batch, run_s = run_timed(compiled, *args)
    timings["speeds_compile"], timings["speeds"] = compile_s, run_s
    batch = jax.device_get(batch)
    safety = min(config.safety_clearance, 0.5 * plan_margin)
    trials = []
    for i, v in enumerate(speeds):
        safe = bool(
            batch.reached_goal[i] and not batch.collided[i] and not batch.diverged[i]
            and batch.min_clearance[i] > safety
            and batch.max_pos_error[i] <= config.max_tracking_error
        )  # fmt: skip
        trials.append(
            SpeedTrial(
                v_max=float(v), duration_s=float(scaled.durations[i].sum()),
                reached_goal=bool(batch.reached_goal[i]), collided=bool(batch.collided[i]),
                diverged=bool(batch.diverged[i]), min_clearance_m=float(batch.min_clearance[i]),
                tracking_rmse_m=float(batch.pos_rmse[i]),
                max_tracking_error_m=float(batch.max_pos_error[i]),
                goal_time_s=float(batch.goal_time[i]), safe=safe,
            )
        )  # fmt: skip
    safe_ones = [i for i, t in enumerate(trials) if t.safe]
    if not safe_ones:
        raise PlanningFailed(
            f"no candidate speed {speeds} m/s flew to the goal with {safety:g} m clearance and "
            f"at most {config.max_tracking_error:g} m tracking error; try slower speeds, a larger "
            "--margin or other gains"
        )
    chosen = max(safe_ones, key=lambda i: trials[i].v_max)
    progress(
        f"           fastest safe: {trials[chosen].v_max:g} m/s, min clearance "
        f"{trials[chosen].min_clearance_m:.3f} m ({run_s:.2f} s + compile {compile_s:.1f} s)"
    )

    # --- fly the chosen one with the full log (only as long as it needs), then verify it
    # independently of the in-scan check
    one, refs, steps = speed_references(
        refined.trajectory, [factors[chosen]], config.dt, config.settle_time
    )
    traj = jax.tree_util.tree_map(lambda x: x[0], one)
    ref = jax.tree_util.tree_map(lambda x: x[0], refs)
    rollout_config = dataclasses.replace(rollout_config, steps=steps)
    simulate = _simulator(rollout_config)
    fargs = (gains, ref, init, params, world, wind)
    compiled, compile_s = compile_timed(simulate, *fargs, compiler_options=ro.compiler_options())
    log, run_s = run_timed(compiled, *fargs)
    timings["flight_compile"], timings["flight"] = compile_s, run_s
    log = jax.device_get(log)
    metrics = jax.device_get(ro.metrics(log, ref, rollout_config))
    verified = verify_flight(world, log)
    progress(
        f"fly        {float(metrics.goal_time):.2f} s to the goal, "
        f"RMSE {float(metrics.pos_rmse):.3f} m,"
        f" {'collision-free' if verified and not metrics.collided else 'COLLISION'}"
    )
    return MissionResult(
        map=map_name, start=start, goal=goal, seed=seed, world=world,
        cspace=inflate(world, margin=margin), margin=margin, plan=plan,
        waypoints=np.asarray(refined.waypoints), trajectory=jax.device_get(traj),
        trajectory_kind=kind, trials=trials, chosen=chosen, log=log, metrics=metrics,
        verified_collision_free=verified, gains=gains, timings=timings,
    )  # fmt: skip


def verify_flight(world: World, log: ro.FlightLog) -> bool:
    """Re-check a flown log on the host: every step-to-step segment of the robot cuboid's centre,
    the last step to the final state included, against the world inflated by the robot (exact
    slab test)."""
    pos = np.concatenate([np.asarray(log.pos, np.float32), np.asarray(log.final.pos)[None]])
    cspace = inflate(world, ROBOT_HALF_EXTENTS)
    return bool(np.all(np.asarray(geometry.segments_free(pos[:-1], pos[1:], cspace))))

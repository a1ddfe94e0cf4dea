"""The candidates stage: the planned path's trajectories to fly, timed by the timing strategy.

"optimal": the shortest distinct paths (widened within their corridor when the margin had to be
lowered: corridor.py), each refined (certified collision-free) and timed for several speed and
acceleration limits by optimisation (trajectory.durations). "report": the shortest path at the
report's proportional timing, stretched uniformly to each speed. Every candidate is then flown
at every feed-forward lead.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import numpy as np

from p2a_jax import planning
from p2a_jax.mission.results import Candidate
from p2a_jax.mission.stages import CandidatePool, Planned, Problem, Timed
from p2a_jax.planning import corridor
from p2a_jax.planning.endpoints import path_length
from p2a_jax.runtime.walltime import Stopwatch
from p2a_jax.trajectory import durations, spline
from p2a_jax.world.model import inflate


def time_candidates(
    problem: Problem,
    planned: Planned,
    progress: Callable[[str], None],
    on_step: Callable[[str, int, int], None],
) -> Timed:
    """The candidates of problem.config.timing, each at every lead of problem.leads (lead-major).
    A path planned at less than the first margin (a narrow passage) is widened within its
    corridor towards it where the corridor has the room (optimal timing, MissionConfig.widen).
    on_step(stage, done, total): the optimal timing's certifications."""
    config = problem.config
    t0 = time.perf_counter()
    if config.timing == "optimal":
        narrow = config.widen and planned.planner_margin < planned.first_margin
        cands = optimal_candidates(
            problem, planned, progress, on_step, planned.first_margin if narrow else None
        )
    else:
        cands = report_candidates(problem, planned, progress)
    seconds = time.perf_counter() - t0
    cands = [dataclasses.replace(c, lead=lead) for lead in problem.leads for c in cands]
    return Timed(pool=CandidatePool(candidates=tuple(cands)), wall_times={"timing": seconds})


def candidate_factors(traj: spline.Trajectory, v_limits, a_max: float) -> list[float]:
    """Time-stretch factors that bring `traj` to each speed limit v (with acceleration limit
    min(a_max, 1.5 v)), as in spline.limits_factor but allowed below 1 (faster than `traj`)."""
    speed, acc = (float(x) for x in jax.device_get(spline.peak_speed_acceleration(traj)))
    return [max(speed / v, math.sqrt(acc / min(a_max, 1.5 * v)), 1e-3) for v in v_limits]


def distinct_paths(plan: planning.Solution, count: int) -> list[np.ndarray]:
    """The `count` shortest shortened paths that differ (two planners often find the same one)."""
    kept: list[np.ndarray] = []
    for path in plan.paths:
        if len(kept) == count:
            break
        if not any(p.shape == path.shape and np.allclose(p, path, atol=1e-3) for p in kept):
            kept.append(path)
    return kept or [plan.path]


def optimal_candidates(
    problem: Problem, planned: Planned, progress, on_step, narrow: float | None = None
) -> list[Candidate]:
    """The optimal timing's candidates: the shortest distinct paths (planned at
    planned.planner_margin), widened towards `narrow` m when not None (a lowered margin), each
    timed for every envelope and certified at planned.margin."""
    config, world = problem.config, problem.world
    watch = Stopwatch()
    paths = distinct_paths(planned.plan, config.candidate_paths)
    if narrow is not None:
        clearance = planned.planner_margin
        moved = corridor.widen(paths, inflate(world), clearance, narrow)
        done = [w.clearance for w in moved if w.widened]
        progress(
            f"widen      {len(done)}/{len(moved)} path(s) moved within their corridor"
            + (f", clearance {clearance:.3g} -> {min(done):.3g}-{max(done):.3g} m" if done else "")
        )
        paths = [w.path for w in moved]
    envelopes = [
        durations.Envelope(
            v_max=v, a_max=a, j_max=min(config.jerk_limit, config.jerk_per_acceleration * a)
        )
        for a in sorted(config.timing_accelerations)
        for v in sorted(config.timing_speeds)
    ]
    progress(
        f"timing     optimal timing of {len(paths)} path(s) x {len(config.timing_speeds)} speed "
        f"x {len(config.timing_accelerations)} acceleration limits ..."
    )
    timed = durations.allocate(
        paths,
        world,
        planned.margin,
        envelopes,
        problem.kind,
        progress=lambda done, total: on_step("timing", done, total),
    )
    cands = []
    for k, row in enumerate(timed):
        if not row:
            progress(f"           path {k} left out: its spline could not be certified free")
            continue
        for e, t in zip(envelopes, row, strict=True):
            cands.append(
                Candidate(
                    trajectory=t.trajectory,
                    waypoints=t.waypoints,
                    path=k,
                    path_length_m=path_length(paths[k]),
                    v_max=float(e.v_max),
                    a_max=float(e.a_max),
                    blend=t.blend,
                )
            )
    best = min(cands, key=lambda c: float(c.trajectory.duration))
    progress(
        f"           {len(cands)} candidates, the fastest {float(best.trajectory.duration):.2f} s "
        f"(path {best.path}, {best.v_max:g} m/s, {best.a_max:g} m/s^2; {watch})"
    )
    return cands


def report_candidates(problem: Problem, planned: Planned, progress) -> list[Candidate]:
    """The report timing's candidates: the shortest path's spline (proportional timing for the
    cubic, trapezoidal for min-snap) stretched uniformly to each speed limit; limits the
    acceleration limit makes equal flown once, at the lowest."""
    config, kind, margin, plan = problem.config, problem.kind, planned.margin, planned.plan
    refined = spline.refine(
        plan.path,
        problem.world,
        spline.RefineConfig(
            method=kind,
            allocation="proportional" if kind == "cubic" else "trapezoidal",
            v_max=1.0,
            a_max=config.a_max,
            margin=margin,
        ),
    )
    progress(
        f"smooth     {kind} spline through {len(refined.waypoints)} waypoints, collision-free at "
        f"margin {margin:.3g} m"
    )
    cands, last = [], None
    speeds = sorted(config.speeds)
    for v, f in zip(
        speeds, candidate_factors(refined.trajectory, speeds, config.a_max), strict=True
    ):
        if last is None or f < last * (1 - 1e-6):
            cands.append(
                Candidate(
                    trajectory=spline.scale_time(refined.trajectory, f),
                    waypoints=refined.waypoints,
                    path=0,
                    path_length_m=float(plan.cost),
                    v_max=float(v),
                    a_max=min(config.a_max, 1.5 * float(v)),
                    blend=0.0,
                )
            )
            last = f
    return cands

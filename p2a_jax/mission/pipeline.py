"""The main job: plan, time the candidates, choose the fastest safe and robust flight, improve it,
fly and verify it, as a list of stages (each a function from a frozen dataclass to the next:
stages.py).

    problem, plan      load -> inflate (robot cuboid + margin) -> K RRT* planners + shortening
                       (planner.py)
    candidates         the shortest distinct paths (widened within their corridor when the margin
                       had to be lowered), each refined (certified collision-free) and timed for
                       several speed limits by optimisation (timing "optimal"), or the shortest
                       path at the report's proportional timing stretched to each speed
                       ("report") (candidates.py)
    fly candidates     every candidate with every gain set at once (vmap) -> the fastest that
                       reach the goal collision-free with the safety clearance and a bounded
                       tracking error (flights.py)
    robust choice      re-flown under randomised conditions (robust.py; at a goal that cannot be
                       held in the gusts, each re-flight judged until it settles there); keep the
                       first safe in all (choice.py)
    stretch            the fastest that failed a re-flight flown slower up to the kept one's time
                       (improve.py)
    tune | refine      at the same time (stages.concurrently): gains tuned on the kept one's own
                       spline (retune.py, tuning.per_flight), and its durations refined through
                       the closed loop, alone with its gains and jointly with them
                       (closed_loop.py), kept when it passes the same re-flights (improve.py)
    fly tuned          the kept one flown with the tuned gains, kept when it passes the same
                       re-flights no later (retune.py)
    final flight       fly it (full log) -> verify the flown robot cuboid with the exact segment
                       test (verify.py)

`fly` is host-level (it validates, raises, times compilation apart from running and retries with a
smaller margin when a narrow passage needs it); every stage inside is a jit-compiled pure function
from the modules it calls. Nothing here prints or writes files: progress goes to a callback.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from p2a_jax.flight.control import Gains
from p2a_jax.mission import candidates, choice, flights, improve, planner, retune, verify
from p2a_jax.mission.config import MissionConfig
from p2a_jax.mission.results import MissionResult
from p2a_jax.mission.stages import concurrently, no_steps, quiet
from p2a_jax.world.model import World, inflate

__all__ = ["MissionConfig", "MissionResult", "fly"]


def fly(
    map_or_world: str | Path | World,
    start,
    goal,
    seed: int = 0,
    gains: Gains | None = None,
    config: MissionConfig = MissionConfig(),
    progress: Callable[[str], None] = quiet,
    on_step: Callable[[str, int, int], None] = no_steps,
    on_planned: Callable[[World, object, float], None] | None = None,
) -> MissionResult:
    """Plan, time the candidates, choose the fastest safe and robust flight, improve it, fly and
    verify one problem.

    Args:
      map_or_world: a map file or a World (not inflated).
      start, goal: (3,) m, world frame.
      seed: planner seed (same inputs and seed: same result).
      gains: controller gains (default: the shipped preset, Gains.tuned()).
      config: MissionConfig.
      progress: called with one line per stage.
      on_step: called as on_step(stage, done, total) within the stages that loop on the host
        (the timing's certifications), e.g. for a progress bar.
      on_planned: called once as on_planned(world, plan, margin) when planning is done (the
        map, its planning.Solution and the margin it was planned at), e.g. to draw the tree
        while the rest runs.

    Raises:
      MapError, InfeasibleProblem, PlanningFailed, InputError.
    """
    problem = planner.problem(map_or_world, start, goal, seed, gains, config)
    planned = planner.plan(problem, progress)
    if on_planned is not None:
        on_planned(problem.world, planned.plan, planned.margin)
    timed = candidates.time_candidates(problem, planned, progress, on_step)
    setup = flights.flight_setup(problem, planned)
    flown = flights.fly_candidates(setup, timed.pool.candidates, progress)
    chosen = choice.choose(setup, flown, progress)
    stretched = improve.stretch(setup, chosen, progress)
    twinned = improve.with_twins(stretched)
    (tuned, refined), both_s = concurrently(
        [
            lambda say: retune.tune(setup, twinned, say),
            lambda say: improve.refine(setup, twinned, say),
        ],
        progress,
    )
    kept = retune.fly_tuned(setup, retune.with_tuned(refined, tuned), progress)
    final = verify.final_flight(setup, kept, progress)
    stages = (planned, timed, flown, chosen, stretched, twinned, tuned, refined, kept, final)
    wall_times = {k: s for stage in stages for k, s in stage.wall_times.items()}
    if tuned.wall_times and refined.wall_times:  # both ran, at once: their wall time together
        wall_times["tune_and_refine"] = both_s
    return MissionResult(
        map=problem.map_name,
        start=problem.start,
        goal=problem.goal,
        seed=seed,
        world=problem.world,
        cspace=inflate(problem.world, margin=planned.margin),
        margin=planned.margin,
        plan=planned.plan,
        waypoints=np.asarray(kept.candidate.waypoints),
        trajectory=jax.device_get(kept.candidate.trajectory),
        trajectory_kind=problem.kind,
        trials=list(kept.pool.trials),
        chosen=kept.chosen,
        log=final.log,
        metrics=final.metrics,
        verified_collision_free=final.verified,
        gains=kept.gains(setup),
        wall_times=wall_times,
        config=config,
        candidates=list(kept.pool.candidates),
        robust_fractions=dict(kept.pool.fractions),
        goal_hold_fractions=dict(kept.hold),
    )

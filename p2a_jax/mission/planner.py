"""The planning stage: the problem read and checked (`problem`), then a path planned with the
widest margin that works (`plan`): K RRT* planners and shortening, at the first margin, its half,
then 0, between approach points when an end point has less room than the planner's margin.

The planner keeps margin + path_clearance from the blocks; the spline then only has to keep
`margin`, so it may bulge into the rest. Every planner's path is tightened (not only the two
shortest after the shortcut, `p2a plan`'s default): which homotopy class is shortest shows only
once taut, and the flight's time follows the path's length (docs/results.md, "Planner").
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from p2a_jax import planning
from p2a_jax.errors import InfeasibleProblem, PlanningFailed
from p2a_jax.flight.control import Gains
from p2a_jax.mission.config import MissionConfig, checked
from p2a_jax.mission.stages import Planned, Problem
from p2a_jax.planning import endpoints, rrt_star
from p2a_jax.planning.enclosure import enclosure
from p2a_jax.planning.shorten import ShortenConfig
from p2a_jax.runtime import keys
from p2a_jax.world.mapfile import load_map
from p2a_jax.world.model import World


def problem(
    map_or_world: str | Path | World, start, goal, seed: int, gains, config: MissionConfig
) -> Problem:
    """The mission's inputs checked: the config (config.checked), the map read, the end points
    inside its free space (planning.check_endpoints), the gains defaulted to Gains.tuned().

    Raises:
      MapError, InfeasibleProblem, InputError.
    """
    kind, leads = checked(config)
    if isinstance(map_or_world, World):
        world, map_name = map_or_world, "<world>"
    else:
        world, map_name = load_map(map_or_world), str(map_or_world)
    start = np.asarray(start, np.float64).reshape(-1)
    goal = np.asarray(goal, np.float64).reshape(-1)
    planning.check_endpoints(world, start, goal)
    return Problem(
        world=world,
        map_name=map_name,
        start=start,
        goal=goal,
        seed=seed,
        gains=Gains.tuned() if gains is None else gains,
        config=config,
        kind=kind,
        leads=leads,
    )


def plan(problem: Problem, progress: Callable[[str], None]) -> Planned:
    """A path from problem.start to problem.goal with the widest margin that works (the first
    margin, its half, then 0; further rounds of iterations only at the last).

    Raises:
      InfeasibleProblem: the start or goal is enclosed even at margin 0 (enclosure.enclosure).
      PlanningFailed: no path at the smallest margin within the time budget.
    """
    config, world, start, goal = problem.config, problem.world, problem.start, problem.goal
    closed = enclosure(world, start, goal, 0.0)
    if closed is not None:  # closed off even at margin 0: no margin of the ladder can help
        raise InfeasibleProblem(closed.message())
    room = end_point_room(world, start, goal)
    tries = [config.margin, config.margin / 2, 0.0] if config.margin > 0 else [0.0]
    for i, wanted in enumerate(tries):
        # plan_margin: the clearance the whole path keeps (the end points' room at most); the
        # planner keeps `full` between approach points when an end point has less room.
        full = wanted + config.path_clearance
        plan_margin = min(full, room)
        margin = plan_margin * wanted / full if full > 0 else 0.0
        ends = plan_ends(
            world, start, goal, full, room, config.approaches and config.timing == "optimal"
        )
        planner_margin = plan_margin if ends is None else full
        try:
            # Further rounds only at the last margin: a wider one may just be too narrow.
            solution = _solve(problem, ends, planner_margin, i == len(tries) - 1, progress)
            break
        except PlanningFailed:
            if i == len(tries) - 1:
                raise
            progress(f"           no path at margin {plan_margin:.3g} m; trying a smaller margin")
    more = (
        ""
        if solution.iterations == config.iterations
        else (f", {solution.iterations} iterations in {solution.rounds} round(s)")
    )
    progress(
        f"           {solution.cost:.2f} m (RRT* {solution.raw_cost:.2f} m), "
        f"{solution.solved_planners}/{config.planners} solved{more}, "
        f"{solution.planning_time_s:.2f} s (+ compile {solution.compile_time_s:.1f} s)"
    )
    return Planned(
        plan=solution,
        margin=margin,
        plan_margin=plan_margin,
        planner_margin=planner_margin,
        first_margin=tries[0] + config.path_clearance,
        wall_times={"plan_compile": solution.compile_time_s, "plan": solution.planning_time_s},
    )


def _solve(problem: Problem, ends, planner_margin: float, last: bool, progress):
    """planning.solve between the end points (`ends`: approach points, or None: the start and
    goal) at `planner_margin`, the time budget's further rounds only when `last`; the start
    and goal added at the ends of a plan between approach points."""
    config, start, goal = problem.config, problem.start, problem.goal
    moved = (
        ""
        if ends is None
        else (
            f" between approach points {np.linalg.norm(ends[0] - start):.2f} m and "
            f"{np.linalg.norm(goal - ends[1]):.2f} m out from the start and goal"
        )
    )
    progress(
        f"plan       {config.planners} RRT* planners x {config.iterations} iterations, "
        f"margin {planner_margin:.3g} m{moved} ..."
    )
    solution = planning.solve(
        problem.world,
        *((start, goal) if ends is None else ends),
        keys.seeded(problem.seed),
        config.planners,
        rrt_star.RRTStarConfig(iterations=config.iterations),
        ShortenConfig(candidates=config.planners),
        margin=planner_margin,
        plan_budget=planning.PlanBudget(time_budget_s=config.time_budget_s if last else None),
    )
    return solution if ends is None else endpoints.with_ends(solution, start, goal)


def end_point_room(world: World, start, goal) -> float:
    """m: 90% of the robot's clearance at the start or goal, whichever is less (a margin larger
    than that would put an end point out of the planner's free space)."""
    return min(endpoints.end_room(world, start), endpoints.end_room(world, goal))


def plan_ends(world: World, start, goal, full: float, room: float, enabled: bool):
    """(planner start, planner goal) with `full` margin: an end point with less room than `full`
    replaced by its approach point (endpoints.approach_ends, the segment keeping `room`); None
    when both end points have the room, approaches are off, or one has no approach point (the
    whole path then keeps `room`)."""
    if not enabled or room >= full:
        return None
    try:
        return endpoints.approach_ends(world, start, goal, full, room=room)
    except InfeasibleProblem:
        return None

"""`p2a plan`: batched RRT* + shortening on a map, the tree and path drawn."""

from __future__ import annotations

import numpy as np

from p2a_jax.cli.common import (
    StepProgress,
    figure,
    run_folder,
    run_record,
    say,
    start_and_goal,
)
from p2a_jax.cli.parser import STEERING, resolve_map
from p2a_jax.output import io, plotting
from p2a_jax.planning.rrt_star import RRTStarConfig
from p2a_jax.planning.solver import PlanBudget, solve
from p2a_jax.runtime import keys
from p2a_jax.world.mapfile import load_map
from p2a_jax.world.model import inflate


def run(args) -> int:
    map_path = resolve_map(args.map)
    world = load_map(map_path)
    start, goal = start_and_goal(args, map_path)
    config = RRTStarConfig(iterations=args.iterations, connect=STEERING[args.steering])
    with StepProgress("plan", "step") as bar:
        bar.line(
            f"planning {args.map}: {args.planners} RRT* planners x {args.iterations} iterations "
            f"(seed {args.seed}, margin {args.margin:g} m) ..."
        )
        sol = solve(
            world,
            start,
            goal,
            keys.seeded(args.seed),
            args.planners,
            config,
            margin=args.margin,
            plan_budget=PlanBudget(time_budget_s=args.time_budget or None),
        )
    say(f"compiled in {sol.compile_time_s:.2f} s (once; cached for later runs)")
    say(
        f"planned in {sol.planning_time_s:.3f} s: {sol.solved_planners}/{args.planners} planners "
        f"x {sol.iterations} iterations solved (round {sol.rounds}); RRT* {sol.raw_cost:.3f} m "
        f"({len(sol.raw_path)} points) -> shortened {sol.cost:.3f} m ({len(sol.path)} points)"
    )
    summary = {
        "map": str(args.map),
        "start": list(start),
        "goal": list(goal),
        "seed": args.seed,
        "planners": args.planners,
        "iterations": args.iterations,
        "iterations_used": sol.iterations,
        "steering": args.steering,
        "rounds": sol.rounds,
        "wall_time_s": sol.wall_time_s,
        "margin": args.margin,
        "path": np.round(sol.path, 6),
        "cost": sol.cost,
        "raw_cost": sol.raw_cost,
        "raw_path": np.round(sol.raw_path, 6),
        "planning_time_s": sol.planning_time_s,
        "compile_time_s": sol.compile_time_s,
        "planner": sol.planner,
        "solved_planners": sol.solved_planners,
        "first_solution_iteration": sol.first_solution_iteration,
        "tree_nodes": int(np.sum(sol.tree.valid)),
        **run_record(args),
    }
    with run_folder(args) as out:
        io.write_json(out / "path.json", summary)
        plotting.plot_tree(
            world,
            inflate(world, margin=args.margin),
            sol.tree.positions,
            sol.tree.parent,
            sol.tree.valid,
            sol.path,
            figure(args, out, "tree"),
            raw_path=sol.raw_path,
            title=f"{map_path.name}: {sol.cost:.2f} m (RRT* {sol.raw_cost:.2f} m)",
            dpi=args.dpi,
        )
    say(f"wrote {args.out}/path.json and tree.{args.format}")
    return 0

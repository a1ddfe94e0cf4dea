"""`p2a plan`'s arguments (the job: cli/plan.py)."""

from __future__ import annotations

from p2a_jax.cli.parser import (
    COMMANDS,
    add_figure_options,
    add_margin_option,
    add_output_options,
    add_problem_options,
    add_steering_option,
    add_time_budget_option,
    int_at_least,
    job,
)
from p2a_jax.mission.config import MissionConfig


def add(sub) -> None:
    p = sub.add_parser("plan", help=COMMANDS["plan"])
    p.add_argument("map", help="map file or built-in map name (course boundary/block format)")
    add_problem_options(p)
    p.add_argument(
        "--planners", type=int_at_least(1), default=8, help="RRT* planners run at once (best kept)"
    )
    p.add_argument(
        "--iterations",
        type=int_at_least(1),
        default=MissionConfig.iterations,
        help="iterations per planner (more on large maps with many blocks)",
    )
    add_steering_option(p)
    add_margin_option(p)
    add_figure_options(p)
    add_time_budget_option(p)
    add_output_options(p, "runs/plan")
    p.set_defaults(func=job("p2a_jax.cli.plan"), writes="folder", inputs=("map",))

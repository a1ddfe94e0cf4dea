"""`p2a fly`'s arguments (the job: cli/fly.py)."""

from __future__ import annotations

from argparse import SUPPRESS

from p2a_jax.cli.parser import (
    COMMANDS,
    add_figure_options,
    add_output_options,
    add_problem_options,
    add_time_budget_option,
    float_in,
    int_at_least,
    job,
    non_negative,
)
from p2a_jax.mission.config import TIMINGS, MissionConfig


def add(sub) -> None:
    p = sub.add_parser("fly", help=COMMANDS["fly"])
    p.add_argument(
        "map", nargs="?", help="map file or built-in map name (default: the project's forest)"
    )
    add_problem_options(p)
    p.add_argument(
        "--gains", default="tuned", help="tuned (the shipped preset), report, or a gains JSON file"
    )
    p.add_argument(
        "--trajectory",
        choices=("cubic", "min-snap"),
        default="cubic",
        help="spline through the waypoints: the report's cubic or minimum snap",
    )
    p.add_argument(
        "--timing",
        choices=TIMINGS,
        default="optimal",
        help="optimal: segment times optimised within the vehicle's envelope, several "
        "paths and the report's gains as candidates too; report: the report's proportional "
        "times on the shortest path, stretched uniformly to each speed",
    )
    p.add_argument(
        "--lead",
        type=float_in(0.0, 5.0),
        nargs="+",
        default=list(MissionConfig.feedforward_leads),
        metavar="S",
        help="acceleration feed-forward leads every candidate is flown with, s (the attitude "
        "loop realises a command about 0.3 s late); 0: the course's feed-forward",
    )
    p.add_argument(
        "--no-refine",
        dest="refine",
        action="store_false",
        help="optimal timing: keep the kept flight's segment times as timed, without refining "
        "them through the closed loop (about 5 s sooner on the default forest, 2-core CPU)",
    )
    p.add_argument("--no-flown-timing", dest="refine", action="store_false", help=SUPPRESS)
    p.add_argument(
        "--no-tune",
        dest="tune",
        action="store_false",
        help="fly the kept flight with the gains it was chosen with, without tuning them on its "
        "own spline (tuning.tune_on_reference)",
    )
    p.add_argument(
        "--no-refine-gains",
        dest="refine_gains",
        action="store_false",
        help="refine only the kept flight's segment times through the closed loop, not its gains "
        "with them",
    )
    p.add_argument("--planners", type=int_at_least(1), default=8, help="RRT* planners run at once")
    p.add_argument(
        "--iterations",
        type=int_at_least(1),
        default=MissionConfig.iterations,
        help="RRT* iterations per planner (more on large maps with many blocks)",
    )
    p.add_argument(
        "--margin",
        type=non_negative,
        default=MissionConfig.margin,
        help="clearance kept beyond the robot cuboid, m (the planned path keeps "
        f"{MissionConfig.path_clearance:g} m more, room for the spline at corners)",
    )
    p.add_argument(
        "--video", action="store_true", help="also write flight.mp4 (a GIF without ffmpeg)"
    )
    p.add_argument(
        "--blender",
        action="store_true",
        help="also write scene_blender.py, a Blender scene of the map and the flight (run it with "
        "Blender or bpy; --render FILE renders a still: make render)",
    )
    p.add_argument(
        "--blender-tree",
        action="store_true",
        help="with --blender: draw the explored RRT* tree too (thin lines)",
    )
    add_figure_options(p)
    add_time_budget_option(p)
    add_output_options(p, "runs/fly")
    p.set_defaults(func=job("p2a_jax.cli.fly"), writes="folder", inputs=("map", "gains"))

"""`p2a track`'s arguments (the job: cli/track.py)."""

from __future__ import annotations

import argparse

from p2a_jax.cli.parser import (
    COMMANDS,
    COURSE_HELIX,
    add_dt_option,
    add_figure_options,
    add_output_options,
    finite_float,
    float_in,
    job,
    seed_type,
)
from p2a_jax.flight.config import ESTIMATE_TAU, FlightConfig


def add(sub) -> None:
    p = sub.add_parser("track", help=COMMANDS["track"])
    p.add_argument(
        "ref",
        help=f"reference CSV (course 9-row format, 0.05 s spacing), or {COURSE_HELIX} "
        "(the course's MP.csv)",
    )
    p.add_argument(
        "--gains",
        default=None,
        help="fly these gains as they are: tuned (the shipped preset), report, or a gains JSON "
        "file (default: gains tuned on this reference, kept only if they beat the preset and the "
        "report's gains on held-out conditions)",
    )
    p.add_argument(
        "--tune",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="tune the gains on this reference (default: when no --gains is given)",
    )
    add_dt_option(p)
    p.add_argument(
        "--start-offset",
        type=finite_float,
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("DX", "DY", "DZ"),
        help="start this far from the reference's first point, m",
    )
    p.add_argument(
        "--mass-scale",
        type=float_in(0.5, 2.0),
        default=1.0,
        help="the vehicle's true mass over the controller's model (tuning uses 0.9-1.1)",
    )
    p.add_argument(
        "--gust",
        type=float_in(-1.0, 1.0),
        nargs=3,
        default=(0.0, 0.0, 0.0),
        metavar=("FX", "FY", "FZ"),
        help="mean wind force, N, world frame, with tuning's gusts on top (0.02 N, 1 s); "
        "0 0 0: none",
    )
    p.add_argument(
        "--lead",
        type=float_in(0.0, 5.0),
        default=FlightConfig.feedforward_lead,
        metavar="S",
        help="acceleration feed-forward taken this far ahead on the reference, s (default "
        f"{FlightConfig.feedforward_lead:g}, as tuning and p2a fly's lead candidates fly; 0: the "
        "course's, the report's controller)",
    )
    p.add_argument(
        "--estimate-tau",
        type=float_in(0.0, 100.0),
        default=ESTIMATE_TAU,
        metavar="S",
        help="time constant of the inner loop's hover-thrust and wind estimates, s (default "
        f"{ESTIMATE_TAU:g}, as p2a fly and tuning fly; 0: off, the course's inner loop)",
    )
    p.add_argument("--seed", type=seed_type, default=0, help="seed of the gusts")
    add_figure_options(p)
    add_output_options(p, "runs/track")
    p.set_defaults(func=job("p2a_jax.cli.track"), writes="folder", inputs=("ref", "gains"))

"""`p2a tune`'s arguments (the job: cli/tune.py)."""

from __future__ import annotations

from pathlib import Path

from p2a_jax.cli.parser import (
    COMMANDS,
    add_figure_options,
    add_output_options,
    float_in,
    int_at_least,
    job,
    non_negative,
    positive,
    seed_type,
)
from p2a_jax.errors import InputError, missing_file
from p2a_jax.flight.config import SCHEDULE_VARIABLES, FlightConfig
from p2a_jax.tuning import config as tuning_config

#: The --references value for the whole flight envelope (tuning_config.envelope's splits).
ENVELOPE = "envelope"


def add(sub) -> None:
    """The `p2a tune` subcommand on `sub` (argparse subparsers), its options in groups."""
    p = sub.add_parser("tune", help=COMMANDS["tune"])
    _add_reference_options(p)
    _add_optimiser_options(p)
    _add_objective_options(p)
    _add_refine_options(p)
    _add_start_options(p)
    add_figure_options(p)
    add_output_options(p, "runs/tune")
    p.add_argument(
        "--no-progress",
        action="store_true",
        help="no progress bar (the stage lines stay; --quiet drops both)",
    )
    p.set_defaults(
        func=job("p2a_jax.cli.tune"),
        writes="folder",
        inputs=("init", "references", "validation"),
        checks=(check_references, schedule_of),
    )


def schedule_of(args) -> tuning_config.ScheduleConfig:
    """--schedule and --no-soft-cap as a ScheduleConfig (no JAX: the command line checks them
    before the numeric code loads).

    Raises:
      InputError: knots that are not numbers, an unknown variable, knots out of order.
    """
    variable, *texts = args.schedule
    if variable == "none":
        return tuning_config.ScheduleConfig(variable=None, knots=(), soft_cap=not args.no_soft_cap)
    try:
        knots = tuple(float(t) for t in texts)
    except ValueError:
        raise InputError(f"--schedule knots {' '.join(texts)} must be numbers") from None
    return tuning_config.ScheduleConfig(
        variable=variable, knots=knots, soft_cap=not args.no_soft_cap
    )


def check_references(args) -> None:
    """--references and --validation as the job reads them, checked without JAX (the command line
    calls it before the numeric code loads, the job again): `envelope` stands alone and takes no
    --validation; every other name is a built-in family (tuning_config.FAMILIES) or a course CSV
    file that exists.

    Raises:
      InputError: the first name or combination the job would refuse, in its words.
    """
    if ENVELOPE in args.references:
        if len(args.references) > 1:
            raise InputError(f"--references {ENVELOPE} stands alone (it is a whole reference set)")
        if args.validation is not None:
            raise InputError("--validation goes with named --references, not the envelope")
        return
    for name in [*args.references, *(args.validation or [])]:
        if name in tuning_config.FAMILIES:
            continue
        if Path(name).suffix.lower() != ".csv":
            raise tuning_config.unknown_reference(name)
        if not Path(name).exists():
            raise missing_file(name)


def _add_reference_options(p) -> None:
    """What is tuned on which flights: --references, --schedule, --no-soft-cap, --validation."""
    p.add_argument(
        "--references",
        nargs="+",
        default=[ENVELOPE],
        metavar="REF",
        help=f"training references: {ENVELOPE} (the default: the flight envelope's training and "
        f"validation splits), or built-in families ({' '.join(tuning_config.FAMILIES)}) and course "
        "CSV files",
    )
    p.add_argument(
        "--schedule",
        nargs="+",
        metavar="VAR",
        default=[
            tuning_config.ScheduleConfig.variable,
            *map(str, tuning_config.ScheduleConfig.knots),
        ],
        help="the gain schedule tuned: a variable "
        f"({', '.join(SCHEDULE_VARIABLES)}) and its knots, or none for plain gains "
        f"(default {tuning_config.ScheduleConfig.variable} "
        f"{' '.join(map(str, tuning_config.ScheduleConfig.knots))})",
    )
    p.add_argument(
        "--no-soft-cap",
        action="store_true",
        help="let the schedule's last row (flown far from the reference) grow stiffer than the "
        "--init gains (by default it is held at or below them)",
    )
    p.add_argument(
        "--validation",
        nargs="+",
        metavar="REF",
        help="held-out references (default: the held-out variants of --references)",
    )


def _add_optimiser_options(p) -> None:
    """The optimiser and its flights: --steps, --batch, --horizon (control steps), --window,
    --lr."""
    p.add_argument("--steps", type=int_at_least(1), default=100, help="optimiser steps")
    p.add_argument("--batch", type=int_at_least(1), default=16, help="flights per step")
    p.add_argument(
        "--horizon",
        type=int_at_least(1),
        default=tuning_config.ObjectiveConfig.horizon,
        help="control steps per flight",
    )
    p.add_argument(
        "--window",
        type=int_at_least(0),
        default=tuning_config.ObjectiveConfig.window,
        help="truncated-BPTT window",
    )
    p.add_argument("--lr", type=positive, default=0.015, help="Adam learning rate")


def _add_objective_options(p) -> None:
    """The training objective's gain margin and baseline constraint: --gain-margin,
    --baseline-weight, --constraint."""
    p.add_argument(
        "--gain-margin",
        type=float_in(0.0, 10.0),
        default=tuning_config.ObjectiveConfig.gain_margin,
        help="fly every other training flight with the gains (1 + this) times higher "
        f"(default {tuning_config.ObjectiveConfig.gain_margin:g}; 0: off)",
    )
    p.add_argument(
        "--baseline-weight",
        type=non_negative,
        default=tuning_config.ObjectiveConfig.baseline_weight,
        help="weight of the constraint that every training flight beat the --init gains "
        f"(default {tuning_config.ObjectiveConfig.baseline_weight:g}; 0: off)",
    )
    p.add_argument(
        "--constraint",
        choices=("max", "mean"),
        default=tuning_config.ObjectiveConfig.constraint,
        help="the constraint prices each minibatch's worst flight (max) or its mean excess",
    )


def _add_refine_options(p) -> None:
    """The structured refinement on validation: --recovery-radius (m), --refine-margin,
    --no-refine."""
    p.add_argument(
        "--recovery-radius",
        type=non_negative,
        default=tuning_config.RefineConfig.recovery_radius,
        help="the refinement keeps only gains that recover hover from this offset, m "
        f"(default {tuning_config.RefineConfig.recovery_radius:g}; 0: not checked)",
    )
    p.add_argument(
        "--refine-margin",
        type=non_negative,
        default=0.2,
        help="refinement's gain margin: each candidate also flies (1 + this) x its gains "
        "(default 0.2; 0: off)",
    )
    p.add_argument(
        "--no-refine",
        action="store_true",
        help="keep the gradient's gains (skip the structured refinement on validation)",
    )


def _add_start_options(p) -> None:
    """The tuning flights' lead (s), the start gains and the seed: --lead, --init, --seed."""
    p.add_argument(
        "--lead",
        type=float_in(0.0, 5.0),
        default=FlightConfig.feedforward_lead,
        metavar="S",
        help="acceleration feed-forward lead of every tuning flight, s (default "
        f"{FlightConfig.feedforward_lead:g}, as p2a fly's lead candidates; 0: the "
        "course's feed-forward)",
    )
    p.add_argument("--init", default="report", help="'report' or a gains JSON file to start from")
    p.add_argument(
        "--seed", type=seed_type, default=0, help="seed of the minibatches and conditions"
    )

"""`p2a tune`: the tuning pipeline (tuning.tune) from the command line, with a progress bar."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from p2a_jax import tuning
from p2a_jax.cli.common import (
    add_figure_options,
    add_output_options,
    figure,
    float_in,
    int_at_least,
    non_negative,
    positive,
    progress_bar,
    run_folder,
    run_record,
    say,
    seed_type,
    versions,
)
from p2a_jax.cli.parser import COMMANDS
from p2a_jax.errors import InputError
from p2a_jax.flight import control
from p2a_jax.flight import rollout as ro
from p2a_jax.output import io, plotting
from p2a_jax.tuning import envelope


def reference_items(names):
    """--references / --validation values as build_references items: family names as they are,
    course CSV files read into (name, Reference, duration) triples."""
    items = []
    for name in names:
        if name not in tuning.FAMILIES and Path(name).suffix.lower() == ".csv":
            course = io.read_course_csv(name)
            items.append((Path(name).stem, ro.reference_from_course(course), course.duration))
        else:
            items.append(name)
    return items


def course_helix():
    """(Reference, duration s) of the course's MP.csv, the training split's helix."""
    course = io.course_helix()
    return ro.reference_from_course(course), course.duration


#: The --references value for the whole flight envelope (tuning.envelope's splits).
ENVELOPE = "envelope"


def _knots(texts) -> list[float]:
    try:
        return [float(t) for t in texts]
    except ValueError:
        raise InputError(f"--schedule knots {' '.join(texts)} must be numbers") from None


def gain_lines(gains) -> list[str]:
    """The gains as printable lines: one "name  x y z" line per gain, under a "row r at knot k"
    heading per row for a schedule."""
    if isinstance(gains, control.GainSchedule):
        rows = list(np.asarray(gains.stack()))
        heads = [
            f"  row {r} at {gains.variable} = {k:g}" for r, k in enumerate(np.asarray(gains.knots))
        ]
    else:
        rows, heads = [np.asarray(gains.stack())], [None]
    lines = []
    for head, row in zip(heads, rows, strict=True):
        if head is not None:
            lines.append(head)
        for name, values in zip(control.GAIN_NAMES, row, strict=True):
            lines.append(f"  {name:7s} " + " ".join(f"{v:7.3f}" for v in values))
    return lines


def run(args) -> int:
    start = time.perf_counter()
    variable, *knots = args.schedule
    config = tuning.TuneConfig(
        flight=tuning.FlightConfig(feedforward_lead=args.lead),
        objective=tuning.ObjectiveConfig(
            horizon=args.horizon,
            window=args.window,
            gain_margin=args.gain_margin,
            baseline_weight=args.baseline_weight,
            constraint=args.constraint,
        ),
        optimiser=tuning.OptimiserConfig(steps=args.steps, batch=args.batch, learning_rate=args.lr),
        refine=tuning.RefineConfig(
            enabled=not args.no_refine,
            margin=args.refine_margin,
            recovery_radius=args.recovery_radius,
        ),
        schedule=tuning.ScheduleConfig(
            variable=None if variable == "none" else variable,
            knots=tuple(_knots(knots)) if variable != "none" else (),
            soft_cap=not args.no_soft_cap,
        ),
    )
    init = io.resolve_gains(args.init)
    if args.references == [ENVELOPE]:
        if args.validation is not None:
            raise InputError("--validation goes with named --references, not the envelope")
        train, held = envelope.envelope_sets(args.seed, args.horizon, ("train", "validation"))
    elif ENVELOPE in args.references:
        raise InputError(f"--references {ENVELOPE} stands alone (it is a whole reference set)")
    else:
        validation = None if args.validation is None else reference_items(args.validation)
        train, held = tuning.reference_sets(
            reference_items(args.references), validation, args.seed, course_helix()
        )
    say(
        f"tune       {len(train)} training references ({', '.join(train.names)}), {len(held)} "
        f"held-out ({', '.join(held.names)}); references built in "
        f"{time.perf_counter() - start:.1f} s ({jax.default_backend()})"
    )
    bar = None if args.no_progress else progress_bar(args.steps, "tune", "step")

    def on_step(step, objective, val_score):
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{objective:.3f}", val=f"{val_score:.4f}")

    try:
        result = tuning.tune(train, held, init, args.seed, config, progress=say, on_step=on_step)
    finally:
        if bar is not None:
            bar.close()
    summary = {
        "init": args.init,
        **result.summary(),
        "total_s": time.perf_counter() - start,
        "options": run_record(args)["config"],
        "versions": versions(),
    }
    grad, select = result.gradient, config.optimiser.select
    with run_folder(args) as out:
        io.save_gains(out / "gains.json", result.gains)
        io.write_json(out / "tuning.json", summary)
        refined = result.refined
        plotting.plot_tuning(
            figure(args, out, "tuning"),
            grad.loss,
            grad.val_steps,
            grad.val_score,
            dpi=args.dpi,
            best_step=grad.best_step,
            batch=config.optimiser.batch,
            refined_score=None if refined is None else refined.selection_score(select),
            title=f"p2a tune: {', '.join(train.names)}",
            select=select,
        )
    say(
        f"{'reference':14s} {'set':10s} {'before [m]':>10s} {'gradient':>10s} {'after [m]':>10s} "
        f"{'ratio':>6s}"
    )
    for label in ("train", "validation"):
        for name, row in result.rmse[label].items():
            b, g, a = row["rmse_before_m"], row["rmse_gradient_m"], row["rmse_after_m"]
            say(f"{name:14s} {label:10s} {b:10.4f} {g:10.4f} {a:10.4f} {b / max(a, 1e-12):6.2f}")
    for line in gain_lines(result.gains):
        say(line)
    say(
        f"done       best step {grad.best_step}; wrote {args.out}/ (gains.json, tuning.json, "
        f"tuning.{args.format}) in {time.perf_counter() - start:.1f} s"
    )
    return 0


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
    p.set_defaults(func=run, writes="folder", inputs=("init", "references", "validation"))


def _add_reference_options(p) -> None:
    """What is tuned on which flights: --references, --schedule, --no-soft-cap, --validation."""
    p.add_argument(
        "--references",
        nargs="+",
        default=[ENVELOPE],
        metavar="REF",
        help=f"training references: {ENVELOPE} (the default: the flight envelope's training and "
        f"validation splits), or built-in families ({' '.join(tuning.FAMILIES)}) and course "
        "CSV files",
    )
    p.add_argument(
        "--schedule",
        nargs="+",
        metavar="VAR",
        default=[tuning.ScheduleConfig.variable, *map(str, tuning.ScheduleConfig.knots)],
        help="the gain schedule tuned: a variable "
        f"({', '.join(control.SCHEDULE_VARIABLES)}) and its knots, or none for plain gains "
        f"(default {tuning.ScheduleConfig.variable} "
        f"{' '.join(map(str, tuning.ScheduleConfig.knots))})",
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
        default=tuning.ObjectiveConfig.horizon,
        help=f"control steps per flight ({tuning.ObjectiveConfig.horizon})",
    )
    p.add_argument(
        "--window",
        type=int_at_least(0),
        default=tuning.ObjectiveConfig.window,
        help=f"truncated-BPTT window ({tuning.ObjectiveConfig.window})",
    )
    p.add_argument("--lr", type=positive, default=0.015, help="Adam learning rate")


def _add_objective_options(p) -> None:
    """The training objective's gain margin and baseline constraint: --gain-margin,
    --baseline-weight, --constraint."""
    p.add_argument(
        "--gain-margin",
        type=float_in(0.0, 10.0),
        default=tuning.ObjectiveConfig.gain_margin,
        help="fly every other training flight with the gains (1 + this) times higher "
        f"(default {tuning.ObjectiveConfig.gain_margin:g}; 0: off)",
    )
    p.add_argument(
        "--baseline-weight",
        type=non_negative,
        default=tuning.ObjectiveConfig.baseline_weight,
        help="weight of the constraint that every training flight beat the --init gains "
        f"(default {tuning.ObjectiveConfig.baseline_weight:g}; 0: off)",
    )
    p.add_argument(
        "--constraint",
        choices=("max", "mean"),
        default=tuning.ObjectiveConfig.constraint,
        help="the constraint prices each minibatch's worst flight (max) or its mean excess",
    )


def _add_refine_options(p) -> None:
    """The structured refinement on validation: --recovery-radius (m), --refine-margin,
    --no-refine."""
    p.add_argument(
        "--recovery-radius",
        type=non_negative,
        default=tuning.RefineConfig.recovery_radius,
        help="the refinement keeps only gains that recover hover from this offset, m "
        f"(default {tuning.RefineConfig.recovery_radius:g}; 0: not checked)",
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
        default=tuning.FlightConfig.feedforward_lead,
        metavar="S",
        help="acceleration feed-forward lead of every tuning flight, s (default "
        f"{tuning.FlightConfig.feedforward_lead:g}, as p2a fly's lead candidates; 0: the "
        "course's feed-forward)",
    )
    p.add_argument("--init", default="report", help="'report' or a gains JSON file to start from")
    p.add_argument(
        "--seed", type=seed_type, default=0, help="seed of the minibatches and conditions"
    )

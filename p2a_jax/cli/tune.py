"""`p2a tune`: the tuning pipeline (tuning.tune) from the command line, with a progress bar."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np

from p2a_jax import tuning
from p2a_jax.cli.commands.tune import ENVELOPE, check_references, schedule_of
from p2a_jax.cli.common import (
    figure,
    progress_bar,
    run_folder,
    run_record,
    say,
    versions,
)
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
        schedule=schedule_of(args),
    )
    init = io.resolve_gains(args.init)
    check_references(args)
    if args.references == [ENVELOPE]:
        train, held = envelope.envelope_sets(args.seed, args.horizon, ("train", "validation"))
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

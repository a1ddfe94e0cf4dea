"""`p2a tune`: the tuning pipeline (tuning.tune) from the command line, with a progress bar."""

from __future__ import annotations

import time
from pathlib import Path

import jax
import numpy as np
from tqdm import tqdm

from p2a_jax import control, io, plotting, tuning
from p2a_jax import rollout as ro
from p2a_jax.cli.common import (
    add_output_options,
    float_in,
    int_at_least,
    non_negative,
    positive,
    run_folder,
    say,
    seed_type,
)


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


def run(args) -> int:
    start = time.perf_counter()
    config = tuning.TuneConfig(
        objective=tuning.ObjectiveConfig(
            horizon=args.horizon, window=args.window, gain_margin=args.gain_margin
        ),
        optimiser=tuning.OptimiserConfig(steps=args.steps, batch=args.batch, learning_rate=args.lr),
        refine=tuning.RefineConfig(enabled=not args.no_refine, margin=args.refine_margin),
    )
    init = io.resolve_gains(args.init)
    validation = None if args.validation is None else reference_items(args.validation)
    train, held = tuning.reference_sets(
        reference_items(args.references), validation, args.seed, course_helix()
    )
    say(
        f"tune       {len(train)} training references ({', '.join(train.names)}), {len(held)} "
        f"held-out ({', '.join(held.names)}); references built in "
        f"{time.perf_counter() - start:.1f} s ({jax.default_backend()})"
    )
    bar = None if args.no_progress else tqdm(total=args.steps, desc="tune", unit="step",
                                             leave=False)  # fmt: skip

    def on_step(step, objective, val_rmse):
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{objective:.3f}", val=f"{val_rmse:.4f}")

    try:
        result = tuning.tune(train, held, init, args.seed, config, progress=say, on_step=on_step)
    finally:
        if bar is not None:
            bar.close()
    summary = {"init": args.init, **result.summary(), "total_s": time.perf_counter() - start}
    grad = result.gradient
    with run_folder(args) as out:
        io.save_gains(out / "gains.json", result.gains)
        io.write_json(out / "tuning.json", summary)
        refined = result.refined
        plotting.plot_tuning(
            out / "tuning.png", grad.loss, grad.val_steps, grad.val_rmse,
            best_step=grad.best_step, batch=config.optimiser.batch,
            refined_rmse=None if refined is None or refined.index < 0
            else float(refined.val_rmse[refined.index].mean()),
            title=f"p2a tune: {', '.join(train.names)}",
        )  # fmt: skip
    say(
        f"{'reference':14s} {'set':10s} {'before [m]':>10s} {'gradient':>10s} {'after [m]':>10s} "
        f"{'ratio':>6s}"
    )
    for label in ("train", "validation"):
        for name, row in result.rmse[label].items():
            b, g, a = row["rmse_before_m"], row["rmse_gradient_m"], row["rmse_after_m"]
            say(f"{name:14s} {label:10s} {b:10.4f} {g:10.4f} {a:10.4f} {b / max(a, 1e-12):6.2f}")
    for name, row in zip(control.GAIN_NAMES, np.asarray(result.gains.stack()), strict=True):
        say(f"  {name:7s} " + " ".join(f"{v:7.3f}" for v in row))
    say(
        f"done       best step {grad.best_step}; wrote {args.out}/ (gains.json, tuning.json, "
        f"tuning.png) in {time.perf_counter() - start:.1f} s"
    )
    return 0


def add(sub) -> None:
    p = sub.add_parser(
        "tune", help="tune the 18 PID gains by gradient descent through the simulator (optax)"
    )
    p.add_argument(
        "--references", nargs="+", default=list(tuning.DEFAULT_REFERENCES), metavar="REF",
        help=f"training references: built-in families ({' '.join(tuning.FAMILIES)}) or course "
        f"CSV files (default: {' '.join(tuning.DEFAULT_REFERENCES)})",
    )  # fmt: skip
    p.add_argument(
        "--validation", nargs="+", metavar="REF",
        help="held-out references (default: the held-out variants of --references)",
    )  # fmt: skip
    p.add_argument(
        "--steps", type=int_at_least(1), default=100, help="optimiser steps (default 100)"
    )
    p.add_argument("--batch", type=int_at_least(1), default=16, help="flights per step (16)")
    p.add_argument(
        "--horizon", type=int_at_least(1), default=600, help="control steps per flight (600)"
    )
    p.add_argument(
        "--window", type=int_at_least(0), default=200, help="truncated-BPTT window (200)"
    )
    p.add_argument("--lr", type=positive, default=0.015, help="Adam learning rate (0.015)")
    p.add_argument(
        "--gain-margin", type=float_in(0.0, 10.0), default=0.5,
        help="fly every other training flight with the gains (1 + this) times higher "
        "(default 0.5; 0: off)",
    )  # fmt: skip
    p.add_argument(
        "--refine-margin", type=non_negative, default=0.2,
        help="refinement's gain margin: each candidate also flies (1 + this) x its gains "
        "(default 0.2; 0: off)",
    )  # fmt: skip
    p.add_argument(
        "--no-refine", action="store_true",
        help="keep the gradient's gains (skip the structured refinement on validation)",
    )  # fmt: skip
    p.add_argument("--init", default="report", help="'report' or a gains JSON file to start from")
    p.add_argument("--seed", type=seed_type, default=0)
    add_output_options(p, "runs/tune")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run, writes="folder", inputs=("init", "references", "validation"))

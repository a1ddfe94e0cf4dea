"""The `p2a` command: a thin layer over the modules. Errors users cause print one line, exit 2."""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
from pathlib import Path

from p2a_jax.errors import P2AError
from p2a_jax.world import MAX_COORDINATE

EXIT_USAGE = 2

#: Functions `add(subparsers)` that register further subcommands (plan, track, tune, fly); each
#: section below appends its own.
_SUBCOMMANDS: list = []


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage mistake on one line (and exit status 2)."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt, so every open run folder is
    cleaned up on the way out."""


def _raise_terminated(signum, frame):
    raise Terminated


def enable_compilation_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache under the user's cache directory, so a second run
    of the same command does not compile again. P2A_CACHE_DIR overrides the folder.

    A location that cannot be used (not a folder, read-only, no home) turns the cache off with a
    one-line warning on stderr; the command still runs. Returns the folder, or None when off.
    """
    import jax

    folder = None
    try:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
        folder = Path(os.environ.get("P2A_CACHE_DIR") or Path(base) / "p2a_jax" / "jax")
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".p2a-probe-{os.getpid()}"
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        probe.unlink()
    except (OSError, RuntimeError) as e:
        reason = getattr(e, "strerror", None) or str(e)
        print(
            f"p2a: warning: compilation cache off ({folder or 'no home folder'}: {reason}); "
            "set P2A_CACHE_DIR to a writable folder to keep compiled code between runs",
            file=sys.stderr,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def _point(text_values) -> tuple[float, float, float]:
    return tuple(float(v) for v in text_values)


# ----------------------------------------------------------------------------- option types
# argparse calls these on the text of an option; a ValueError / ArgumentTypeError becomes the
# parser's one-line usage error (exit 2), before any work.

#: The largest seed: jax.random.key takes a 32-bit unsigned integer.
MAX_SEED = 2**32 - 1
#: s, the longest control period: the PIDs' derivative low-pass (tau 0.04 s, forward Euler) is
#: unstable beyond it.
MAX_DT = 0.04
#: The most trunks `make-forest` places.
MAX_TREES = 100_000


def seed_type(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer seed") from None
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"seed {text} must be in 0 ... {MAX_SEED}")
    return value


def int_at_least(low: int, high: int | None = None):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low or (high is not None and value > high):
            span = f">= {low}" if high is None else f"in {low} ... {high}"
            raise argparse.ArgumentTypeError(f"{text} must be {span}")
        return value

    parse.__name__ = "integer"
    return parse


def float_in(low: float | None = None, high: float | None = None, open_low: bool = False):
    """A finite float with low <= x (low < x when open_low) and x <= high."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text} must be a finite number")
        if low is not None and (value <= low if open_low else value < low):
            raise argparse.ArgumentTypeError(f"{text} must be {'>' if open_low else '>='} {low:g}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"{text} must be <= {high:g}")
        return value

    parse.__name__ = "number"
    return parse


finite_float = float_in()
non_negative = float_in(0.0)
positive = float_in(0.0, open_low=True)


def add_output_options(p, default: str, what: str = "folder") -> None:
    """--out and --overwrite, with the rules every output follows."""
    p.add_argument(
        "--out", default=default,
        help=f"output {what} (default {default}); an existing {what} p2a did not write is refused "
        "unless --overwrite",
    )  # fmt: skip
    p.add_argument(
        "--overwrite", action="store_true",
        help=f"replace an existing {what} at --out even if p2a did not write it",
    )  # fmt: skip


# ----------------------------------------------------------------------------- check-map


def _cmd_check_map(args) -> int:
    import jax
    import numpy as np

    from p2a_jax.geometry import free_volume_fraction
    from p2a_jax.world import inflate, load_map

    world = load_map(args.map)
    cspace = inflate(world, margin=args.margin)
    lo, hi = np.asarray(world.lower), np.asarray(world.upper)
    size = hi - lo
    raw_free = float(free_volume_fraction(world, jax.random.key(0)))
    free = float(free_volume_fraction(cspace, jax.random.key(0)))
    print(f"map        {args.map}")
    spans = "  ".join(f"{a} [{lo[k]:g}, {hi[k]:g}]" for k, a in enumerate("xyz"))
    print(f"boundary   {spans} m")
    print(f"size       {size[0]:g} x {size[1]:g} x {size[2]:g} m = {np.prod(size):g} m^3")
    print(f"blocks     {world.num_blocks}")
    print(f"free       {100 * raw_free:.1f}% of the boundary box (point robot)")
    room = np.asarray(cspace.upper) - np.asarray(cspace.lower)
    if np.any(room <= 0):
        axis = "xyz"[int(np.argmin(room))]
        print(f"c-space    no room for the 0.3 x 0.3 x 0.5 m robot in {axis} at margin "
              f"{args.margin:g} m")  # fmt: skip
    else:
        print(
            f"c-space    {100 * free:.1f}% free for the 0.3 x 0.3 x 0.5 m robot"
            f" (margin {args.margin:g} m, Monte Carlo +-0.1%)"
        )
    return 0


# ----------------------------------------------------------------------------- make-forest


def _cmd_make_forest(args) -> int:
    from p2a_jax import io
    from p2a_jax.maps import make_forest
    from p2a_jax.world import dump_map

    if args.out is not None:
        io.check_output_file(args.out, args.overwrite)
    world = make_forest(seed=args.seed, size=tuple(args.size), num_trees=args.trees)
    text = dump_map(world, comment=f"forest made by `p2a make-forest --seed {args.seed}`")
    if args.out is None:
        sys.stdout.write(text)
    else:
        io.write_text_atomic(args.out, text, args.overwrite)
        print(f"wrote {args.out}: {world.num_blocks} blocks")
    return 0


# ----------------------------------------------------------------------------- plan


def _cmd_plan(args) -> int:
    import jax
    import numpy as np

    from p2a_jax import io, plotting
    from p2a_jax.rrt_star import RRTStarConfig, solve
    from p2a_jax.world import inflate, load_map

    world = load_map(args.map)
    start, goal = _point(args.start), _point(args.goal)
    config = RRTStarConfig(iterations=args.iterations)
    print(
        f"planning {args.map}: {args.planners} RRT* planners x {args.iterations} iterations "
        f"(seed {args.seed}, margin {args.margin:g} m) ...",
        flush=True,
    )
    sol = solve(
        world, start, goal, jax.random.key(args.seed), args.planners, config, margin=args.margin
    )
    print(f"compiled in {sol.compile_time_s:.2f} s (once; cached for later runs)")
    print(
        f"planned in {sol.planning_time_s:.3f} s: {sol.solved_planners}/{args.planners} planners "
        f"solved; RRT* {sol.raw_cost:.3f} m ({len(sol.raw_path)} points) -> shortened "
        f"{sol.cost:.3f} m ({len(sol.path)} points)"
    )
    summary = {
        "map": str(args.map),
        "start": list(start),
        "goal": list(goal),
        "seed": args.seed,
        "planners": args.planners,
        "iterations": args.iterations,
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
    }
    with _run_folder(args) as tmp:
        io.write_json(tmp / "path.json", summary)
        plotting.plot_tree(
            world, inflate(world, margin=args.margin), sol.tree.positions, sol.tree.parent,
            sol.tree.valid, sol.path, tmp / "tree.png", raw_path=sol.raw_path,
            title=f"{Path(args.map).name}: {sol.cost:.2f} m (RRT* {sol.raw_cost:.2f} m)",
        )
    print(f"wrote {args.out}/path.json and tree.png")
    return 0


def _add_plan(sub) -> None:
    p = sub.add_parser("plan", help="plan a collision-free path with batched RRT* + shortening")
    p.add_argument("map", help="map file (course boundary/block format)")
    p.add_argument("--start", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"))
    p.add_argument("--goal", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"))
    p.add_argument("--seed", type=seed_type, default=0)
    p.add_argument(
        "--planners", type=int_at_least(1), default=8, help="RRT* planners run at once (best kept)"
    )
    p.add_argument(
        "--iterations", type=int_at_least(1), default=2000, help="iterations per planner"
    )
    p.add_argument("--margin", type=non_negative, default=0.0, help="extra inflation margin, m")
    add_output_options(p, "runs/plan")
    p.set_defaults(func=_cmd_plan, writes="folder", inputs=("map",))


_SUBCOMMANDS.append(_add_plan)


# ----------------------------------------------------------------------------- track

#: Column names of flight.csv (`p2a track`, and `p2a fly` may reuse them).
FLIGHT_CSV_HEADER = (
    "t", "x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz",
    "x_ref", "y_ref", "z_ref", "vx_ref", "vy_ref", "vz_ref",
)  # fmt: skip


def _cmd_track(args) -> int:
    import jax
    import numpy as np

    from p2a_jax import budget, control, io, plotting
    from p2a_jax import quadrotor as quad
    from p2a_jax import rollout as ro
    from p2a_jax.timing import compile_timed, run_timed

    course = io.read_course_csv(args.ref)
    budget.check_flight(
        int(round(course.duration / args.dt)) + 1, logged=True,
        what=f"--dt {args.dt:g} on the {course.duration:g} s reference",
    )  # fmt: skip
    gains = control.resolve_gains(args.gains)
    reference = ro.reference_from_course(course, dt=args.dt)
    config = ro.RolloutConfig(steps=reference.num_samples, dt=args.dt)
    init = quad.rest_state(reference.pos[0])
    params = quad.QuadParams.tello()
    world = ro.open_world(reference.pos)
    wind = np.zeros(3, np.float32)
    print(
        f"track      {args.ref}: {course.duration:g} s, {config.steps} steps at {args.dt:g} s, "
        f"gains {args.gains}"
    )
    simulate = ro.make_rollout(config)
    flight_args = (gains, reference, init, params, world, wind)
    compiled, compile_s = compile_timed(
        simulate, *flight_args, compiler_options=ro.compiler_options()
    )
    log, run_s = run_timed(compiled, *flight_args)
    m = jax.device_get(ro.metrics(log, reference, config))
    device = jax.devices()[0].platform
    print(f"compile    {compile_s:.2f} s    flight {1e3 * run_s:.1f} ms ({device})")
    summary = {
        "reference": str(args.ref),
        "steps": config.steps,
        "dt": config.dt,
        "duration_s": float(course.duration),
        "tracking_rmse_m": float(m.pos_rmse),
        "max_tracking_error_m": float(m.max_pos_error),
        "velocity_rmse_mps": float(m.vel_rmse),
        "final_error_m": float(m.final_pos_error),
        "reached_goal": bool(m.reached_goal),
        "goal_time_s": float(m.goal_time),
        "saturated_fraction": float(m.saturated_fraction),
        "diverged": bool(m.diverged),
        "gains": gains.to_dict(),
        "gains_source": args.gains,
        "compile_s": compile_s,
        "run_s": run_s,
    }
    log = jax.device_get(log)
    table = np.concatenate(
        [log.times[:, None], log.pos, log.vel, log.quat, log.ref_pos, log.ref_vel], axis=1
    )
    with _run_folder(args) as out:
        io.write_json(out / "summary.json", summary)
        io.write_table(out / "flight.csv", FLIGHT_CSV_HEADER, table)
        plotting.plot_tracking(
            log.times, log.pos, log.vel, log.ref_pos, log.ref_vel, out / "tracking.png",
            title=f"track {Path(args.ref).name}",
        )  # fmt: skip
        plotting.plot_flight_3d(log.ref_pos, log.pos, out / "flight_3d.png")
    print(
        f"tracking   RMSE {m.pos_rmse:.3f} m, max {m.max_pos_error:.3f} m, "
        f"velocity RMSE {m.vel_rmse:.3f} m/s, saturated {100 * m.saturated_fraction:.1f}% of steps"
    )
    goal = f"at {m.goal_time:.2f} s" if m.reached_goal else "not reached"
    print(f"goal       {goal}; wrote {args.out}/ (summary.json, flight.csv, 2 PNGs)")
    if m.diverged:
        print("warning    the flight diverged (vehicle frozen at its last sane state); check gains")
    return 0


def _add_track(sub) -> None:
    p = sub.add_parser(
        "track", help="fly a course-format reference CSV from rest with the cascaded PID"
    )
    p.add_argument("ref", help="reference CSV (course 9-row format, 0.05 s spacing), e.g. MP.csv")
    p.add_argument(
        "--gains", default="report", help="report (default), tuned, or a gains JSON file"
    )
    p.add_argument(
        "--dt", type=float_in(0.0, MAX_DT, open_low=True), default=0.01,
        help=f"control period, s (default 0.01; at most {MAX_DT:g}, the PIDs' derivative filter)",
    )  # fmt: skip
    add_output_options(p, "runs/track")
    p.set_defaults(func=_cmd_track, writes="folder", inputs=("ref", "gains"))


_SUBCOMMANDS.append(_add_track)


# ----------------------------------------------------------------------------- tune

#: `p2a tune`'s default references (training split; validation uses the held-out split).
TUNE_REFERENCES = ("hover", "line", "climb", "accel", "helix", "spline")


def _cmd_tune(args) -> int:
    import time

    import jax
    import numpy as np

    from p2a_jax import control, io, plotting, recovery, refine, tuning

    start = time.perf_counter()
    config = tuning.TuneConfig(
        steps=args.steps, batch=args.batch, horizon=args.horizon, learning_rate=args.lr,
        window=args.window, gain_margin=args.gain_margin,
    )  # fmt: skip
    init = control.resolve_gains(args.init)
    val_names = args.validation or args.references
    train = tuning.build_references(args.references, "train", args.seed)
    held = tuning.build_references(val_names, "validation", args.seed)
    # One length for both sets, so the before/after evaluation compiles once.
    length = max(s.reference.num_samples for _, s in train + held)
    train_full = tuning.stack_scenarios(train, length)
    validation = tuning.stack_scenarios(held, length)
    print(
        f"tune       {len(train)} training references ({', '.join(train_full.names)}), "
        f"{len(held)} held-out ({', '.join(validation.names)}); references built in "
        f"{time.perf_counter() - start:.1f} s"
    )
    print(
        f"           {config.steps} steps x {config.batch} flights of {config.horizon} steps "
        f"(window {config.window or config.horizon}), Adam lr {config.learning_rate:g}, "
        f"seed {args.seed}"
    )
    key = jax.random.key(args.seed)
    result = tuning.tune(
        train_full, init, key, config, validation, progress=not args.no_progress
    )
    print(
        f"compile    {result.compile_s:.1f} s    run {result.run_s:.1f} s "
        f"({result.steps_run} steps, {result.rollouts_used} training flights, "
        f"{jax.devices()[0].platform})"
    )
    gains, refined = result.gains, None
    if not args.no_refine:
        t0 = time.perf_counter()
        # The same validation flights early stopping used; no reference may get worse than init.
        refined = refine.refine(
            result.gains, init, validation, result.val_draws, config, margin=args.refine_margin
        )
        gains = refined.gains
        factors = None if refined.index < 0 else refine.grid_factors()[refined.index]
        pick = (
            "kept the gradient's gains (no candidate beat them with no reference worse)"
            if factors is None
            else "x/y pos kp x{:g}, z kp x{:g}, x/y pos kd x{:g}".format(*factors)
        )
        print(
            f"refine     {len(refined.grid)} candidates on validation (also at "
            f"x{1 + args.refine_margin:g} gains): {pick}; {refined.flights} flights, "
            f"{time.perf_counter() - t0:.1f} s"
        )

    # Before / after on both sets, each under fixed conditions of its own (per reference mean).
    report = {}
    for label, scen in (("train", train_full), ("validation", validation)):
        conds = tuning.validation_conditions(jax.random.fold_in(key, 7), config, scen)
        before = tuning.evaluate_gains(init, scen, conds, config)
        grad = tuning.evaluate_gains(result.gains, scen, conds, config)
        # The refinement may keep Adam's gains (or be off): then there is nothing new to fly.
        after = grad if gains is result.gains else tuning.evaluate_gains(gains, scen, conds, config)
        report[label] = {
            name: {
                "rmse_before_m": float(before.pos_rmse[i].mean()),
                "rmse_gradient_m": float(grad.pos_rmse[i].mean()),
                "rmse_after_m": float(after.pos_rmse[i].mean()),
                "crashed_before": int(before.crashed[i].sum()),
                "crashed_after": int(after.crashed[i].sum()),
            }
            for i, name in enumerate(scen.names)
        }
        report[label]["mean"] = {
            "rmse_before_m": float(before.pos_rmse.mean()),
            "rmse_gradient_m": float(grad.pos_rmse.mean()),
            "rmse_after_m": float(after.pos_rmse.mean()),
        }
    # Tracking RMSE under small disturbances cannot see a shrunken region of attraction.
    settle = {
        label: recovery.recovery(g, recovery.DEFAULT_RADII)
        for label, g in (("before", init), ("after", gains))
    }
    refine_info = None
    if refined is not None:
        refine_info = {
            "margin": args.refine_margin,
            "candidates": len(refined.grid),
            "index": refined.index,
            "factors_kp_xy_z_kd_xy": factors,
            "rollouts_used": refined.flights,
            "validation_rmse_baseline_m": refined.baseline_rmse,
            "validation_rmse_m": None if refined.index < 0 else refined.val_rmse[refined.index],
            "gradient_gains": result.gains.to_dict(),
        }
    summary = {
        "references": list(args.references),
        "validation_references": list(val_names),
        "seed": args.seed,
        "init": args.init,
        "config": config,
        "best_step": result.best_step,
        "steps_run": result.steps_run,
        "stopped_early": result.stopped_early,
        "rollouts_used": result.rollouts_used,
        "validation_rollouts_used": result.val_rollouts_used,
        "loss_history": result.loss,
        "grad_norm_history": result.grad_norm,
        "validation_steps": result.val_steps,
        "validation_rmse_m": result.val_rmse,
        "refine": refine_info,
        "rmse": report,
        "recovery": {
            "radii_m": list(recovery.DEFAULT_RADII),
            **{f"least_radius_{k}_m": r.min_radius for k, r in settle.items()},
            **{f"radius_{k}_m": r.radius for k, r in settle.items()},
        },
        "gains": gains.to_dict(),
        "init_gains": init.to_dict(),
        "compile_s": result.compile_s,
        "run_s": result.run_s,
        "total_s": time.perf_counter() - start,
    }
    with _run_folder(args) as out:
        control.save_gains(out / "gains.json", gains)
        io.write_json(out / "tuning.json", summary)
        plotting.plot_tuning(
            out / "tuning.png", result.loss, result.val_steps, result.val_rmse,
            best_step=result.best_step, batch=config.batch,
            refined_rmse=None if refined is None or refined.index < 0
            else float(refined.val_rmse[refined.index].mean()),
            title=f"p2a tune: {', '.join(train_full.names)}",
        )  # fmt: skip
    print(
        f"{'reference':14s} {'set':10s} {'before [m]':>10s} {'gradient':>10s} {'after [m]':>10s} "
        f"{'ratio':>6s}"
    )
    for label in ("train", "validation"):
        for name, row in report[label].items():
            b, g, a = row["rmse_before_m"], row["rmse_gradient_m"], row["rmse_after_m"]
            print(f"{name:14s} {label:10s} {b:10.4f} {g:10.4f} {a:10.4f} {b / max(a, 1e-12):6.2f}")
    print(
        f"recovery   hover settles from rest at offsets up to {settle['after'].min_radius:.2f} m "
        f"in every direction ({settle['before'].min_radius:.2f} m before tuning)"
    )
    for name, row in zip(control.GAIN_NAMES, np.asarray(gains.stack()), strict=True):
        print(f"  {name:7s} " + " ".join(f"{v:7.3f}" for v in row))
    print(
        f"done       best step {result.best_step}; wrote {args.out}/ (gains.json, tuning.json, "
        f"tuning.png) in {time.perf_counter() - start:.1f} s"
    )
    return 0


def _add_tune(sub) -> None:
    p = sub.add_parser(
        "tune", help="tune the 18 PID gains by gradient descent through the simulator (optax)"
    )
    p.add_argument(
        "--references", nargs="+", default=list(TUNE_REFERENCES), metavar="REF",
        help="training references: built-in families (hover line climb accel helix spline map) "
        "or course CSV files (default: all but map)",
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
    p.set_defaults(func=_cmd_tune, writes="folder", inputs=("init", "references", "validation"))


_SUBCOMMANDS.append(_add_tune)


# ----------------------------------------------------------------------------- fly


def _problem_for(map_path: Path):
    """The first problem in problems.txt beside the map that flies it, or None."""
    from p2a_jax.maps import read_problems

    problems = map_path.parent / "problems.txt"
    if not problems.is_file():
        return None
    for problem in read_problems(problems):
        if problem.map_path.resolve() == map_path.resolve():
            return problem
    return None


def _cmd_fly(args) -> int:
    import jax
    import numpy as np

    from p2a_jax import blender, control, io, mission, plotting, spline
    from p2a_jax.errors import InputError
    from p2a_jax.maps import DEFAULT_MAP
    from p2a_jax.world import load_map

    map_path = Path(args.map) if args.map else DEFAULT_MAP
    load_map(map_path)  # a map that cannot be read says so before problems.txt is looked at
    if (args.start is None) != (args.goal is None):
        raise InputError("give both --start and --goal, or neither (to fly the map's problem)")
    if args.start is None:
        problem = _problem_for(map_path)
        if problem is None:
            raise InputError(
                f"{map_path}: no problem for this map in problems.txt beside it; "
                "give --start X Y Z --goal X Y Z"
            )
        start, goal = problem.start, problem.goal
    else:
        start, goal = _point(args.start), _point(args.goal)
    gains = control.resolve_gains(args.gains)
    config = mission.MissionConfig(
        planners=args.planners, iterations=args.iterations, margin=args.margin,
        trajectory=args.trajectory,
    )  # fmt: skip
    say = lambda line: print(line, flush=True)  # noqa: E731
    say(
        f"fly        {map_path}: {_fmt(start)} -> {_fmt(goal)}, gains {args.gains}, "
        f"seed {args.seed}"
    )
    result = mission.fly(map_path, start, goal, args.seed, gains, config, progress=say)
    summary = result.summary()
    log = result.log
    traj = result.trajectory
    course_t = np.arange(0.0, float(traj.duration) + 1e-9, io.COURSE_CSV_DT)
    ref = jax.device_get(spline.evaluate(traj, course_t))
    table = np.concatenate(
        [log.times[:, None], log.pos, log.vel, log.quat, log.ref_pos, log.ref_vel], axis=1
    )
    plan = result.plan
    with _run_folder(args) as out:
        io.write_json(out / "summary.json", summary)
        io.write_json(
            out / "path.json",
            {
                "path": np.round(plan.path, 6), "cost": plan.cost, "raw_path":
                np.round(plan.raw_path, 6), "raw_cost": plan.raw_cost,
                "waypoints": np.round(result.waypoints, 6),
                "planning_time_s": plan.planning_time_s, "compile_time_s": plan.compile_time_s,
                "planner": plan.planner, "solved_planners": plan.solved_planners,
                "margin_m": result.margin,
            },
        )  # fmt: skip
        io.write_course_csv(out / "trajectory.csv", ref[0], ref[1], ref[2])
        io.write_table(out / "flight.csv", FLIGHT_CSV_HEADER, table)
        say("figures    tree.png, flight_3d.png, tracking.png ...")
        name = map_path.name
        plotting.plot_tree(
            result.world, result.cspace, plan.tree.positions, plan.tree.parent, plan.tree.valid,
            plan.path, out / "tree.png", raw_path=plan.raw_path,
            title=f"{name}: RRT* tree and path ({plan.cost:.2f} m)",
        )  # fmt: skip
        plotting.plot_flight_3d(
            log.ref_pos, log.pos, out / "flight_3d.png", world=result.world,
            title=f"{name}: smoothed ({result.trajectory_kind}) vs flown",
        )  # fmt: skip
        plotting.plot_tracking(
            log.times, log.pos, log.vel, log.ref_pos, log.ref_vel, out / "tracking.png",
            title=name,
        )  # fmt: skip
        if args.video:
            say("video      rendering (oblique + top view) ...")
            written = plotting.animate_flight(
                result.world, log.ref_pos, log.pos, log.times, out / "flight.mp4",
                inflated=result.cspace, title=name,
            )  # fmt: skip
            say(f"           {written.name}")
        if args.blender:
            stride = max(1, round(1 / (25 * (float(log.times[1] - log.times[0])))))
            (out / "scene_blender.py").write_text(
                blender.scene_script(
                    result.world, result.cspace, plan.path, _tree_edges(plan.tree),
                    log.pos[::stride], log.quat[::stride], fps=25,
                )
            )  # fmt: skip
    verdict = "SUCCESS" if result.success else "FAILED"
    flight = f"{summary['flight_time_s']:.2f} s" if result.reached_goal else "goal not reached"
    say(
        f"{verdict:10s} {flight}, path {summary['path_length_m']:.2f} m, RMSE "
        f"{summary['tracking_rmse_m']:.3f} m, min clearance {summary['min_clearance_m']:.3f} m, "
        f"{'collision-free' if result.collision_free else 'COLLIDED'}; wrote {args.out}/"
    )
    return 0 if result.success else 1


def _fmt(p) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


def _tree_edges(tree):
    import numpy as np

    parent = np.asarray(tree.parent)
    child = np.flatnonzero(np.asarray(tree.valid) & (parent >= 0))
    pos = np.asarray(tree.positions)
    return np.stack([pos[parent[child]], pos[child]], axis=1)


def _add_fly(sub) -> None:
    p = sub.add_parser(
        "fly", help="plan, smooth, fly and verify (the main job); no arguments: the default map"
    )
    p.add_argument("map", nargs="?", help="map file (default: the project's forest)")
    p.add_argument("--start", type=float, nargs=3, metavar=("X", "Y", "Z"))
    p.add_argument("--goal", type=float, nargs=3, metavar=("X", "Y", "Z"))
    p.add_argument("--seed", type=seed_type, default=0)
    p.add_argument("--gains", default="tuned", help="tuned (default), report, or a gains JSON file")
    p.add_argument("--trajectory", choices=("cubic", "min-snap"), default="cubic")
    p.add_argument(
        "--planners", type=int_at_least(1), default=8, help="RRT* planners run at once"
    )
    p.add_argument(
        "--iterations", type=int_at_least(1), default=2000, help="RRT* iterations per planner"
    )
    p.add_argument(
        "--margin", type=non_negative, default=0.15, help="planning margin beyond the robot, m"
    )
    p.add_argument(
        "--video", action="store_true", help="also write flight.mp4 (a GIF without ffmpeg)"
    )
    p.add_argument("--blender", action="store_true", help="also write scene_blender.py")
    add_output_options(p, "runs/fly")
    p.set_defaults(func=_cmd_fly, writes="folder", inputs=("map", "gains"))


_SUBCOMMANDS.append(_add_fly)


# ----------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="p2a", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("check-map", help="summarise a map file or report its first error")
    p.add_argument("map", help="map file (course boundary/block format)")
    p.add_argument("--margin", type=non_negative, default=0.0, help="extra inflation margin, m")
    p.set_defaults(func=_cmd_check_map)

    p = sub.add_parser("make-forest", help="write a deterministic random forest map")
    p.add_argument("--seed", type=seed_type, default=0)
    p.add_argument(
        "--size", type=float_in(0.0, MAX_COORDINATE, open_low=True), nargs=3,
        default=(30.0, 20.0, 8.0), metavar=("X", "Y", "Z"),
        help="boundary box from the origin, m (default 30 20 8)",
    )  # fmt: skip
    p.add_argument(
        "--trees", type=int_at_least(1, MAX_TREES), default=60, help="trunks (default 60)"
    )
    p.add_argument("--out", help="output map file (default: standard output)")
    p.add_argument(
        "--overwrite", action="store_true", help="replace an existing file at --out"
    )
    p.set_defaults(func=_cmd_make_forest)

    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def _input_paths(args) -> list[str]:
    """The files this command reads (its `inputs` options), so no --out may hold them."""
    paths = []
    for name in getattr(args, "inputs", ()):
        value = getattr(args, name, None)
        paths += value if isinstance(value, list) else [value]
    return [p for p in paths if isinstance(p, str)]


def _run_folder(args):
    """The command's --out, written atomically under the output rules (io.output_dir)."""
    from p2a_jax import io

    return io.output_dir(args.out, args.overwrite, f"p2a {args.command}", _input_paths(args))


def guarded(name: str, fn) -> int:
    """Call `fn()` under the rules every command and experiment follows: an error the user caused
    (P2AError) prints one line on stderr and gives exit status 2; Ctrl-C gives 130 and SIGTERM 143,
    each after the open run folders were cleaned up (the exception unwinds through them). An int
    returned by `fn` is the exit status; anything else counts as 0."""
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        code = fn()
        return code if isinstance(code, int) and not isinstance(code, bool) else 0
    except P2AError as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"{name}: terminated", file=sys.stderr)
        return 143
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    # Before JAX starts: one XLA device per core, so batched planners run on every core.
    from p2a_jax import io
    from p2a_jax.devices import use_all_cores

    use_all_cores()

    def run():
        enable_compilation_cache()
        if getattr(args, "writes", None) == "folder":
            # Refuse an output folder before any planning or flying, not after it.
            io.check_output_dir(args.out, args.overwrite, _input_paths(args))
        return args.func(args)

    return guarded(f"p2a {args.command}", run)


if __name__ == "__main__":
    sys.exit(main())

"""`p2a sweep seeds` and `p2a sweep gains`: the experiments' sweeps behind one command, on one
process, several local processes or several machines (p2a_jax.parallel), with the same results.

    p2a sweep seeds MAP --seeds N            one RRT* planner per seed
    p2a sweep gains REF --grid NAME=LO:HI:N  one flight per point of a gain grid

`--processes P` launches P processes of the same command on this machine (each with its share of
the cores as XLA devices) and waits for them; `--coordinator HOST:PORT --num-processes N
--process-id I` is one process of a run across machines (start the same command on each). Process
0 alone writes --out: results.csv (one row per seed or grid point) and summary.json.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time

import jax
import numpy as np

from p2a_jax.cli.commands.sweep import PARSERS
from p2a_jax.cli.common import (
    resolve_reference,
    run_folder,
    run_record,
    say,
    start_and_goal,
)
from p2a_jax.cli.parser import MAX_SEED, STEERING, resolve_map
from p2a_jax.errors import InputError
from p2a_jax.flight import rollout as ro
from p2a_jax.output import io
from p2a_jax.parallel import distributed, launcher
from p2a_jax.planning.endpoints import check_endpoints, planner_ends
from p2a_jax.planning.rrt_star import RRTStarConfig
from p2a_jax.runtime import resources
from p2a_jax.world.mapfile import load_map
from p2a_jax.world.model import inflate

#: Parsed options that say where the process runs, not what it computes.
_LAUNCH = ("processes", "coordinator", "num_processes", "process_id", "join_timeout")
SEEDS_HEADER = ("seed", "solved", "cost_m", "first_solution", "nodes")
FLIGHT_HEADER = (
    "tracking_rmse_m",
    "max_tracking_error_m",
    "final_error_m",
    "reached_goal",
    "goal_time_s",
    "diverged",
)


# ----------------------------------------------------------------------------- processes


def _cluster(args) -> distributed.Cluster:
    """The launch options as a Cluster (validated); --processes P > 1 is the launcher's, not a
    cluster of its own (the processes it starts each get --coordinator ...)."""
    machine = [args.coordinator, args.num_processes, args.process_id]
    if args.processes is not None and any(v is not None for v in machine):
        raise InputError(
            "--processes launches its own local processes; give either --processes P or "
            "--coordinator HOST:PORT --num-processes N --process-id I, not both"
        )
    if any(v is not None for v in machine) and any(v is None for v in machine):
        raise InputError(
            "a run across processes needs all three of --coordinator HOST:PORT, "
            "--num-processes N and --process-id I"
        )
    if args.coordinator is None:
        return distributed.Cluster()
    return distributed.Cluster(
        args.coordinator, args.num_processes, args.process_id, args.join_timeout
    )


def _child_argv(args) -> list[str]:
    """The command line that repeats this sweep (launch options left out)."""
    parser = PARSERS[args.sweep]
    argv = ["sweep", args.sweep]
    for action in parser._actions:  # argparse has no public list of a parser's options
        dest = action.dest
        if dest in _LAUNCH or dest in ("help", "quiet"):
            continue
        value = getattr(args, dest, None)
        if not action.option_strings:
            argv.append(str(value))
        elif isinstance(value, bool):
            argv += [action.option_strings[-1]] if value else []
        elif value is not None:
            values = value if isinstance(value, (list, tuple)) else [value]
            text = [v.spec if isinstance(v, distributed.GridAxis) else str(v) for v in values]
            argv += [action.option_strings[-1], *text]
    return argv + (["--quiet"] if getattr(args, "quiet", False) else [])


def _digest(config: dict, *arrays) -> bytes:
    """sha256 of a sweep's settings and inputs, to check that every process runs the same."""
    h = hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode())
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
    return h.digest()


def _settings(args) -> dict:
    """The options that change the result (launch and output options left out)."""
    config = run_record(args)["config"]
    return {k: v for k, v in config.items() if k not in _LAUNCH}


def _sweep(args, prepare, execute) -> int:
    """The run shared by both sweeps: validate (`prepare`), then launch local processes, or join
    the cluster (a no-op alone), prepare there, check that every process got the same work, and
    `execute` it (process 0 writes)."""
    cluster = _cluster(args)
    if (args.processes or 1) > 1:
        prepare(args)  # every user error once, here, before any process starts
        return launcher.launch(_child_argv(args), args.processes, args.join_timeout, say)
    if cluster.is_multi:
        launcher.wait_for_coordinator(cluster)
    with distributed.join(cluster):
        job = prepare(args)  # after joining: JAX's backends start here
        with _quiet_stdout(cluster.is_multi):  # gloo's "[Gloo] Rank 0 is connected ..." lines
            distributed.check_same(job["digest"])  # the first collective
        return execute(args, job)


@contextlib.contextmanager
def _quiet_stdout(on: bool):
    """Send what C++ code prints on file descriptor 1 to /dev/null for the block."""
    if not on:
        yield
        return
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _f32(value) -> str:
    """The shortest text that reads back as the same float32 (what the sweeps compute in)."""
    return str(np.float32(value))


def _lead() -> bool:
    return jax.process_index() == 0


# ----------------------------------------------------------------------------- seeds


def _prepare_seeds(args) -> dict:
    map_path = resolve_map(args.map)
    world = load_map(map_path)
    start, goal = start_and_goal(args, map_path)
    if args.seed + args.seeds - 1 > MAX_SEED:
        raise InputError(
            f"--seed {args.seed} with --seeds {args.seeds} passes the largest seed {MAX_SEED}; "
            "start lower"
        )
    resources.check_planning(min(args.chunk, args.seeds), args.iterations)
    check_endpoints(world, start, goal)
    # The end-point rule of p2a plan and p2a fly: planners run between approach points where an
    # end point has less room than the margin, and the approaches count in every path's length.
    ends = planner_ends(world, start, goal, args.margin)
    a, b = (np.asarray(start), np.asarray(goal)) if ends is None else ends
    approach_m = float(np.linalg.norm(a - np.asarray(start)) + np.linalg.norm(np.asarray(goal) - b))
    cspace = inflate(world, margin=args.margin)
    seeds = args.seed + np.arange(args.seeds, dtype=np.uint64)
    digest = _digest(_settings(args), cspace.boundary, cspace.blocks, start, goal)
    return dict(
        world=world,
        cspace=cspace,
        start=start,
        goal=goal,
        ends=(a, b),
        approach_m=approach_m,
        seeds=seeds,
        digest=digest,
    )


def _run_seeds(args, job) -> int:
    config = RRTStarConfig(iterations=args.iterations, connect=STEERING[args.steering])
    if _lead():
        say(
            f"sweep      {args.map}: {args.seeds} RRT* planners (seeds {args.seed} ... "
            f"{args.seed + args.seeds - 1}) x {args.iterations} iterations on "
            f"{jax.process_count()} process(es), {jax.device_count()} device(s) ..."
        )
    t0 = time.perf_counter()
    plan = distributed.seed_planner(job["cspace"], *job["ends"], config, args.chunk)
    runs = distributed.process_map(plan, job["seeds"].astype(np.uint32))
    wall = time.perf_counter() - t0
    if not _lead():
        return 0
    ok = np.asarray(runs.solved, bool)
    cost = np.asarray(runs.cost, np.float64) + job["approach_m"]
    rows = [
        {
            "seed": int(s),
            "solved": int(v),
            "cost_m": _f32(c) if v else None,
            "first_solution": int(f),
            "nodes": int(n),
        }
        for s, v, c, f, n in zip(runs.seed, ok, cost, runs.first_solution, runs.nodes, strict=True)
    ]
    solved_cost = cost[ok]
    summary = {
        "sweep": "seeds",
        "map": str(args.map),
        "start": list(job["start"]),
        "goal": list(job["goal"]),
        "margin": args.margin,
        "seeds": args.seeds,
        "first_seed": args.seed,
        "iterations": args.iterations,
        "steering": args.steering,
        "solved": int(ok.sum()),
        "success_rate": float(ok.mean()),
        "cost_min_m": float(solved_cost.min()) if ok.any() else None,
        "cost_quartiles_m": np.quantile(solved_cost, [0.25, 0.5, 0.75]) if ok.any() else None,
        "first_solution_median": float(np.median(runs.first_solution[ok])) if ok.any() else None,
        **_throughput(wall, planners=args.seeds, planner_iterations=args.seeds * args.iterations),
        **run_record(args),
    }
    with run_folder(args) as out:
        io.write_records(out / "results.csv", SEEDS_HEADER, rows)
        io.write_json(out / "summary.json", summary)
    median = f"{np.median(solved_cost):.3f} m" if ok.any() else "-"
    say(
        f"solved     {ok.sum()}/{args.seeds} seeds, median cost {median}; {wall:.2f} s incl. "
        f"compilation ({args.seeds * args.iterations / wall:.0f} planner-iterations/s)"
    )
    say(f"wrote      {args.out}/ (results.csv, summary.json)")
    return 0


def _throughput(wall: float, **work) -> dict:
    """Where it ran, how long it took, and each kind of work per second."""
    return {
        "processes": jax.process_count(),
        "devices": jax.device_count(),
        "devices_per_process": len(jax.local_devices()),
        "backend": jax.default_backend(),
        "wall_s": wall,
        **work,
        **{f"{k}_per_s": v / wall for k, v in work.items()},
    }


# ----------------------------------------------------------------------------- gains


def _prepare_gains(args) -> dict:
    course = io.read_course_csv(resolve_reference(args.ref))
    reference = ro.reference_from_course(course, dt=args.dt)
    if args.duration is not None:
        if args.duration > course.duration:
            raise InputError(
                f"--duration {args.duration:g} s is longer than the reference "
                f"({course.duration:g} s); give at most that"
            )
        steps = int(round(args.duration / args.dt)) + 1
        reference = jax.tree.map(lambda x: x[:steps], reference)
    steps = reference.num_samples
    if steps < 2:
        raise InputError(f"the flight is under one --dt {args.dt:g} s; give a longer --duration")
    base = io.resolve_gains(args.gains)
    gains, coords = distributed.gain_points(base, args.grid)
    resources.check_flight(
        steps, min(args.chunk, len(coords)), what=f"--dt {args.dt:g} over {steps} samples"
    )
    digest = _digest(_settings(args), reference.pos, reference.vel, reference.acc, base.stack())
    return dict(reference=reference, gains=gains, coords=coords, base=base, digest=digest)


def _run_gains(args, job) -> int:
    reference, coords = job["reference"], job["coords"]
    config = ro.RolloutConfig(steps=reference.num_samples, dt=args.dt)
    points = len(coords)
    if _lead():
        axes = " x ".join(a.name for a in args.grid)
        say(
            f"sweep      {args.ref}: {points} gain settings ({axes}) from {args.gains}, "
            f"{config.steps} steps at {args.dt:g} s, on "
            f"{jax.process_count()} process(es), {jax.device_count()} device(s) ..."
        )
    t0 = time.perf_counter()
    fly = distributed.gain_flyer(reference, config, args.chunk)
    m = distributed.process_map(fly, job["gains"])
    wall = time.perf_counter() - t0
    if not _lead():
        return 0
    names = [a.name for a in args.grid]
    metrics = (
        m.pos_rmse,
        m.max_pos_error,
        m.final_pos_error,
        m.reached_goal,
        m.goal_time,
        m.diverged,
    )
    rows = []
    for g in range(points):
        row = {"point": g, **{n: _f32(coords[g, a]) for a, n in enumerate(names)}}
        for key, col in zip(FLIGHT_HEADER, metrics, strict=True):
            v = np.asarray(col[g])
            row[key] = int(v) if v.dtype == bool else (_f32(v) if np.isfinite(v) else None)
        rows.append(row)
    ok = ~np.asarray(m.diverged, bool)
    rmse = np.where(ok, np.asarray(m.pos_rmse, np.float64), np.inf)
    best = int(np.argmin(rmse))
    summary = {
        "sweep": "gains",
        "reference": str(args.ref),
        "steps": config.steps,
        "dt": args.dt,
        "grid": {a.name: a.values for a in args.grid},
        "base_gains": job["base"].to_dict(),
        "gains_source": args.gains,
        "diverged": int((~ok).sum()),
        "reached_goal": int(np.sum(m.reached_goal)),
        "best_point": best if np.isfinite(rmse[best]) else None,
        "best_gains": {n: float(coords[best, a]) for a, n in enumerate(names)},
        "best_tracking_rmse_m": float(rmse[best]) if np.isfinite(rmse[best]) else None,
        **_throughput(wall, flights=points, flight_steps=points * config.steps),
        **run_record(args),
    }
    with run_folder(args) as out:
        io.write_records(out / "results.csv", ["point", *names, *FLIGHT_HEADER], rows)
        io.write_json(out / "summary.json", summary)
    say(
        f"flown      {points} settings in {wall:.2f} s incl. compilation ({points / wall:.1f} "
        f"flights/s); {int((~ok).sum())} diverged; best RMSE {rmse[best]:.4f} m at "
        + ", ".join(f"{n} {coords[best, a]:g}" for a, n in enumerate(names))
    )
    say(f"wrote      {args.out}/ (results.csv, summary.json)")
    return 0


# ----------------------------------------------------------------------------- parsers


def run_seeds(args) -> int:
    return _sweep(args, _prepare_seeds, _run_seeds)


def run_gains(args) -> int:
    return _sweep(args, _prepare_gains, _run_gains)

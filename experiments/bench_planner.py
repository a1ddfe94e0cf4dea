"""Batched JAX RRT* side by side with OMPL on the course problems.

Both planners work in the same configuration space (the robot cuboid inflation) with an exact
segment validator (OMPL: a float64 slab test in a Python MotionValidator) and a range of 1.5 m;
the JAX planners steer as `p2a plan` does (`--steering connect`: a sample in sight joins whole),
or with `--steering report` as the report and OMPL (every edge at most 1.5 m).

Per problem, medians over seeds:
  first_ms     time to the first solution (JAX: one planner, loop stopped at the first solution;
               "batch": K planners stopped when any has one)
  cost@t       best raw RRT* cost after t = 0.5, 1, 2 s (JAX: best of K batched planners at the
               checkpoint iteration reached at t, from the mean time per batched iteration of a
               16000-iteration run; also curve_s, that run's time)
  plan         the `p2a plan` pipeline with its defaults (K planners + shortening): cost and time
  v/s          tree vertices per second: one planner; in aggregate over `--batch` planners split
               over one XLA device per core (vps_batch); and the same batch on one device
               (vps_batch_1dev, the baseline of the same run)

Batched runs (first_batch, cost@t, plan, vps_batch) split their planners over the cores.

Compile time is reported apart. The worlds are padded to one block count (degenerate blocks far
outside) so one compilation serves every problem; JAX therefore checks more blocks than there are.

  .venv/bin/python experiments/bench_planner.py [--seeds 5] [--no-ompl] [--steering report]
      [--out results/bench_planner]
"""

from __future__ import annotations

from p2a_jax.cli import add_output_options, guarded, run_record
from p2a_jax.cli.parser import STEERING, add_steering_option
from p2a_jax.output import io
from p2a_jax.runtime.devices import use_all_cores

use_all_cores()  # before JAX starts: one XLA CPU device per core

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.output.io import read_problems
from p2a_jax.planning import rrt_star as R
from p2a_jax.runtime.devices import make_mesh
from p2a_jax.runtime.walltime import compile_timed, run_timed
from p2a_jax.world import builtin
from p2a_jax.world.mapfile import load_map
from p2a_jax.world.model import inflate, make_world

TAUT = {"map1": 21.73, "map2": 36.05, "map3": 25.42, "map4": 21.75}
BUDGETS = (0.5, 1.0, 2.0)
REPO = Path(__file__).resolve().parent.parent


def pad_blocks(world, num):
    extra = num - world.num_blocks
    far = np.asarray(world.boundary[3:]) + 100.0
    pad = np.tile(np.concatenate([far, far + 1.0]), (extra, 1))
    return make_world(world.boundary, np.concatenate([np.asarray(world.blocks), pad]))


# ----------------------------------------------------------------------------- OMPL


def ompl_run(cspace, start, goal, planner_name, seed, budget):
    """One OMPL run: (first solution s, [cost at each of BUDGETS], tree vertices)."""
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_NONE)
    ou.RNG.setSeed(seed + 1)
    lo = np.asarray(cspace.boundary[:3], np.float64)
    hi = np.asarray(cspace.boundary[3:], np.float64)
    blocks = np.asarray(cspace.blocks, np.float64)
    blo, bhi = blocks[:, :3], blocks[:, 3:]

    def point_free(p):
        return bool(np.all(p > lo) and np.all(p < hi)) and not np.any(
            np.all((p >= blo) & (p <= bhi), axis=1)
        )

    def segment_free(a, b):
        if not (point_free(a) and point_free(b)):
            return False
        d = b - a
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (blo - a) / d
            t2 = (bhi - a) / d
        par = d == 0
        inside = (a >= blo) & (a <= bhi)
        enter = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        leave = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        t0 = np.maximum(enter.max(axis=1), 0.0)
        t_1 = np.minimum(leave.min(axis=1), 1.0)
        return not np.any(t0 <= t_1)

    def vec(s):
        return np.array([s[0], s[1], s[2]])

    class ExactMotion(ob.MotionValidator):
        def checkMotion(self, s1, s2, *args):
            return segment_free(vec(s1), vec(s2))

    space = ob.RealVectorStateSpace(3)
    bounds = ob.RealVectorBounds(3)
    for i in range(3):
        bounds.setLow(i, float(lo[i]))
        bounds.setHigh(i, float(hi[i]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(lambda s: point_free(vec(s)))
    motion = ExactMotion(si)
    si.setMotionValidator(motion)
    si.setup()
    pdef = ob.ProblemDefinition(si)
    s, g = space.allocState(), space.allocState()
    for i in range(3):
        s[i], g[i] = float(start[i]), float(goal[i])
    pdef.setStartAndGoalStates(s, g)
    pdef.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    planner = getattr(og, planner_name)(si)
    planner.setRange(1.5)
    planner.setProblemDefinition(pdef)
    planner.setup()
    # The bindings take no Python solution callback, so solve in slices (RRT* keeps its tree
    # between calls): 2 ms slices until the first solution, then up to each budget.
    t0 = time.perf_counter()
    first = np.nan
    while time.perf_counter() - t0 < budget and not pdef.hasExactSolution():
        planner.solve(0.002)
    if pdef.hasExactSolution():
        first = time.perf_counter() - t0
    costs = []
    for b in BUDGETS:
        left = b - (time.perf_counter() - t0)
        if left > 0:
            planner.solve(left)
        costs.append(pdef.getSolutionPath().length() if pdef.hasExactSolution() else np.inf)
    data = ob.PlannerData(si)
    planner.getPlannerData(data)
    return first, costs, data.numVertices()


# ----------------------------------------------------------------------------- JAX


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--problems",
        default=str(builtin.problems_path()),
        help="a problems.txt (default: the built-in maps' problems)",
    )
    parser.add_argument(
        "--only", nargs="+", default=sorted(TAUT), help="problem names (default: the course's)"
    )
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--planners", type=int, default=8, help="K of the `p2a plan` pipeline")
    parser.add_argument(
        "--iterations", type=int, default=R.RRTStarConfig.iterations, help="per planner, p2a plan"
    )
    add_steering_option(parser)  # report: every edge at most 1.5 m, as OMPL's range
    parser.add_argument("--batch", type=int, default=64, help="planners for the aggregate rate")
    parser.add_argument("--ompl", nargs="*", default=["RRTstar", "InformedRRTstar"])
    parser.add_argument("--no-ompl", action="store_true")
    add_output_options(parser, "results/bench_planner")
    args = parser.parse_args(argv)
    io.check_output_dir(args.out, args.overwrite)

    problems = [p for p in read_problems(args.problems) if p.name in args.only]
    worlds = {p.name: load_map(p.map_path) for p in problems}
    nb = max(w.num_blocks for w in worlds.values())
    seeds = range(args.seeds)
    mesh = make_mesh()
    print(
        f"device {jax.devices()[0].device_kind}, {len(jax.devices())} JAX device(s); "
        f"{args.seeds} seeds; worlds padded to {nb} blocks",
        flush=True,
    )

    connect = STEERING[args.steering]
    first_cfg = R.RRTStarConfig(iterations=4000, stop_when_solved=True, connect=connect)
    # Long enough that 2 s of batched planning ends inside the run on this CPU.
    curve_iters = 16000
    curve_cfg = R.RRTStarConfig(
        iterations=curve_iters,
        checkpoints=tuple(range(200, curve_iters + 1, 200)),
        connect=connect,
    )
    plan_cfg = R.RRTStarConfig(iterations=args.iterations, connect=connect)
    rate_cfg = R.RRTStarConfig(iterations=1000, connect=connect)
    rows, compile_s = [], {}
    for p in problems:
        cspace = inflate(pad_blocks(worlds[p.name], nb))
        start, goal = jnp.asarray(p.start, jnp.float32), jnp.asarray(p.goal, jnp.float32)
        key = jax.random.key
        row = {"problem": p.name}

        def compiled(name, fn, *xs):
            c, t = compile_timed(fn, *xs)
            compile_s.setdefault(name, t)
            return c

        # First solution, one planner and the default batch.
        for label, k in (("first_ms", 1), ("first_batch_ms", args.planners)):
            f = compiled(
                label,
                R.make_planner(first_cfg, mesh if k > 1 else None),
                cspace,
                start,
                goal,
                jax.random.split(key(0), k),
            )
            times = []
            for s in seeds:
                out, t = run_timed(f, cspace, start, goal, jax.random.split(key(100 + s), k))
                times.append(t if bool(jnp.any(out.results.solved)) else np.nan)
            row[label] = 1e3 * float(np.nanmedian(times))

        # Raw cost against time: K planners with checkpoints every 100 iterations.
        f = compiled(
            "curve",
            R.make_planner(curve_cfg, mesh),
            cspace,
            start,
            goal,
            jax.random.split(key(0), args.planners),
        )
        at = {b: [] for b in BUDGETS}
        for s in seeds:
            keys = jax.random.split(key(200 + s), args.planners)
            out, t = run_timed(f, cspace, start, goal, keys)
            # Iterations get dearer as the tree grows, so the mean time per iteration
            # reaches a checkpoint no later than assumed: conservative for every budget.
            per_iter = t / curve_iters
            best = np.min(np.asarray(out.results.checkpoint_costs), axis=0)  # (C,)
            for b in BUDGETS:
                i = min(int(b / per_iter) // 200, len(best)) - 1
                at[b].append(best[i] if i >= 0 else np.inf)
        for b in BUDGETS:
            row[f"cost@{b:g}s"] = float(np.median(at[b]))

        # The `p2a plan` pipeline with its defaults.
        solver = R.make_solver(plan_cfg, mesh=mesh)
        f = compiled("plan", solver, cspace, start, goal, jax.random.split(key(0), args.planners))
        costs, times = [], []
        for s in seeds:
            out, t = run_timed(f, cspace, start, goal, jax.random.split(key(s), args.planners))
            costs.append(float(out.costs[int(out.best)]))
            times.append(t)
        row["plan_cost"] = float(np.median(costs))
        row["plan_cost_max"] = float(np.max(costs))
        row["plan_s"] = float(np.median(times))
        row["taut"] = TAUT.get(p.name, np.nan)

        # Vertex rates.
        for label, k, m in (
            ("vps_1", 1, None),
            ("vps_batch", args.batch, mesh),
            ("vps_batch_1dev", args.batch, None),
        ):
            f = compiled(
                label, R.make_planner(rate_cfg, m), cspace, start, goal, jax.random.split(key(0), k)
            )
            out, t = run_timed(f, cspace, start, goal, jax.random.split(key(300), k))
            out, t = run_timed(f, cspace, start, goal, jax.random.split(key(301), k))
            row[label] = float(np.sum(np.asarray(out.results.num_nodes) - 1) / t)

        if not args.no_ompl:
            for name in args.ompl:
                res = [ompl_run(cspace, p.start, p.goal, name, s, max(BUDGETS)) for s in seeds]
                row[f"ompl_{name}_first_ms"] = 1e3 * float(np.nanmedian([r[0] for r in res]))
                for j, b in enumerate(BUDGETS):
                    row[f"ompl_{name}_cost@{b:g}s"] = float(np.median([r[1][j] for r in res]))
                row[f"ompl_{name}_vps"] = float(np.median([r[2] / max(BUDGETS) for r in res]))
        rows.append(row)
        print(json.dumps(row), flush=True)

    print("\ncompile s:", {k: round(v, 2) for k, v in compile_s.items()})
    head = [
        "problem",
        "first_ms",
        "first_batch_ms",
        "cost@0.5s",
        "cost@1s",
        "cost@2s",
        "plan_cost",
        "plan_s",
        "taut",
        "vps_1",
        "vps_batch",
        "vps_batch_1dev",
    ]
    if not args.no_ompl:
        for name in args.ompl:
            head += [
                f"ompl_{name}_first_ms",
                f"ompl_{name}_cost@0.5s",
                f"ompl_{name}_cost@1s",
                f"ompl_{name}_cost@2s",
                f"ompl_{name}_vps",
            ]
    print("\n| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for row in rows:
        cells = [row["problem"]] + [
            f"{row[h]:.0f}" if "vps" in h else f"{row[h]:.3g}" if "_ms" in h else f"{row[h]:.2f}"
            for h in head[1:]
        ]
        print("| " + " | ".join(cells) + " |")
    if not args.no_ompl:
        for row in rows:
            ompl = min(row[f"ompl_{n}_cost@2s"] for n in args.ompl)
            print(
                f"{row['problem']}: p2a plan / best OMPL cost at 2 s = "
                f"{row['plan_cost'] / ompl:.3f}; aggregate v/s ratio JAX batch / OMPL = "
                f"{row['vps_batch'] / max(row[f'ompl_{n}_vps'] for n in args.ompl):.1f}"
            )
    _write(args, {"rows": rows, "compile_s": compile_s})
    return rows


def _write(args, results) -> None:
    with io.output_dir(args.out, args.overwrite, "experiments/bench_planner.py") as out:
        io.write_json(out / "bench.json", {**results, **run_record(args)})
    print(f"wrote {args.out}/bench.json")


if __name__ == "__main__":
    raise SystemExit(guarded("experiments/bench_planner.py", main))

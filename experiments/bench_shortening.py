"""The shortener's stopping tolerance (ShortenConfig.tol) against planning time and path length.

For each map, margin and seed, `planning.solve` with the defaults (as `p2a plan` runs it) once per
tolerance; the first tolerance is the baseline of the same run. Per map and margin it prints the
median planning time (compilation excluded) and the shortened path's length relative to the
baseline's, on average and at worst over the seeds.

  .venv/bin/python experiments/bench_shortening.py [--maps map1 map3 slalom] [--tols 1e-5 1e-4]
      [--seeds 8] [--margins 0 0.15] [--out results/bench_shortening]
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

from p2a_jax.cli import add_output_options, guarded, run_record
from p2a_jax.cli.common import enable_compilation_cache, problem_for
from p2a_jax.cli.parser import resolve_map
from p2a_jax.output import io
from p2a_jax.planning import solver
from p2a_jax.planning.shorten import ShortenConfig
from p2a_jax.world.mapfile import load_map


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--maps", nargs="+", default=["map1", "map3", "slalom"])
    parser.add_argument("--tols", nargs="+", type=float, default=[1e-5, 1e-4, 3e-4])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--margins", nargs="+", type=float, default=[0.0, 0.15])
    add_output_options(parser, "results/bench_shortening")
    args = parser.parse_args(argv)
    io.check_output_dir(args.out, args.overwrite)
    enable_compilation_cache()
    rows = []
    for name in args.maps:
        path = resolve_map(name)
        world, problem = load_map(path), problem_for(path)
        for margin in args.margins:
            costs = {tol: [] for tol in args.tols}
            times = {tol: [] for tol in args.tols}
            for tol in args.tols:  # a first solve per tolerance compiles its shortener
                solver.solve(
                    world, problem.start, problem.goal, jax.random.key(0),
                    shorten_config=ShortenConfig(tol=tol), margin=margin,
                )  # fmt: skip
            for seed in range(args.seeds):
                for tol in args.tols:
                    solution = solver.solve(
                        world, problem.start, problem.goal, jax.random.key(seed),
                        shorten_config=ShortenConfig(tol=tol), margin=margin,
                    )  # fmt: skip
                    costs[tol].append(solution.cost)
                    times[tol].append(solution.planning_time_s)
            base = np.asarray(costs[args.tols[0]])
            cells = []
            for tol in args.tols:
                rel = 100.0 * (np.asarray(costs[tol]) / base - 1.0)
                rows.append(
                    {
                        "map": name,
                        "margin": margin,
                        "tol": tol,
                        "median_planning_s": float(np.median(times[tol])),
                        "costs_m": costs[tol],
                        "mean_length_change_pct": float(rel.mean()),
                        "worst_length_change_pct": float(rel.max()),
                    }
                )
                cells.append(
                    f"tol {tol:g}: {1000 * np.median(times[tol]):5.1f} ms, "
                    f"length {rel.mean():+.3f}% (worst {rel.max():+.3f}%)"
                )
            print(f"{name:8s} margin {margin:g}: " + " | ".join(cells), flush=True)
    with io.output_dir(args.out, args.overwrite, "experiments/bench_shortening.py") as out:
        io.write_json(out / "bench.json", {"rows": rows, **run_record(args)})
    print(f"wrote {args.out}/bench.json")
    return rows


if __name__ == "__main__":
    raise SystemExit(guarded("experiments/bench_shortening.py", main))

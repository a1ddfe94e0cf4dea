"""Fly every problem of the built-in maps (the project's and the course's) with default settings.

    python experiments/fly_all.py [--out results/fly_all] [--gains tuned|report|FILE] [--seed 0]

Writes OUT/table.csv and OUT/summary.json (one row per problem: success, collision-free, path
length, flight time, tracking RMSE, largest error, least clearance, chosen speed, wall time) and
prints the table. The persistent compilation cache is on, as in the CLI.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from p2a_jax import builtin, io, mission
from p2a_jax.cli import add_output_options, enable_compilation_cache, guarded
from p2a_jax.io import read_problems, resolve_gains

COLUMNS = (
    "problem", "success", "collision_free", "path_length_m", "flight_time_s", "tracking_rmse_m",
    "max_tracking_error_m", "min_clearance_m", "speed_limit_mps", "wall_s",
)  # fmt: skip


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_output_options(parser, "results/fly_all")
    parser.add_argument("--gains", default="tuned")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", nargs="*", help="problem names to fly (default: all)")
    parser.add_argument(
        "--problems", nargs="*", help="problems.txt files (default: the built-in maps' problems)"
    )
    parser.add_argument("--planners", type=int, default=mission.MissionConfig.planners)
    parser.add_argument("--iterations", type=int, default=mission.MissionConfig.iterations)
    args = parser.parse_args(argv)
    io.check_output_dir(args.out, args.overwrite)
    enable_compilation_cache()
    gains = resolve_gains(args.gains)

    files = args.problems or [builtin.problems_path()]
    problems = [p for f in files for p in read_problems(f)]
    config = mission.MissionConfig(planners=args.planners, iterations=args.iterations)
    if args.only:
        problems = [p for p in problems if p.name in args.only]
    rows = []
    for p in problems:
        t0 = time.perf_counter()
        result = mission.fly(p.map_path, p.start, p.goal, args.seed, gains, config)
        s = result.summary()
        row = {"problem": p.name, **{k: s[k] for k in COLUMNS[1:-1]}}
        row["wall_s"] = time.perf_counter() - t0
        rows.append(row)
        print(
            f"{p.name:8s} success {s['success']!s:5s} path {s['path_length_m']:6.2f} m  flight "
            f"{s['flight_time_s'] or float('nan'):6.2f} s  RMSE {s['tracking_rmse_m']:.3f} m  "
            f"max {s['max_tracking_error_m']:.3f} m  clearance {s['min_clearance_m']:.3f} m  "
            f"v {s['speed_limit_mps']:g} m/s  ({row['wall_s']:.0f} s)",
            flush=True,
        )
    out = Path(args.out)
    with io.output_dir(out, args.overwrite, "experiments/fly_all.py") as tmp:
        io.write_json(tmp / "summary.json", {"gains": args.gains, "seed": args.seed, "rows": rows})
        with open(tmp / "table.csv", "w") as f:
            f.write(",".join(COLUMNS) + "\n")
            for r in rows:
                f.write(",".join(str(r[c]) for c in COLUMNS) + "\n")
    print(f"wrote {out}/table.csv")
    return rows


if __name__ == "__main__":
    raise SystemExit(guarded("experiments/fly_all.py", main))

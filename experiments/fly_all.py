"""Fly every problem of the built-in maps (the project's and the course's) with default settings,
once per timing (optimal and the report's), side by side in one run.

    python experiments/fly_all.py [--out results/fly_all] [--gains tuned|report|FILE] [--seed 0]
        [--timings optimal report] [--leads S ...] [--no-refine] [--no-tune] [--no-refine-gains]

Writes OUT/table.csv and OUT/summary.json (one row per problem and timing: success,
collision-free, path length, flight time, its ratio to the point-mass reference time, the
speed-up over the report's timing, tracking RMSE, largest error, least clearance, the robust
re-flights' safe fraction, the share of hovers at the goal that stay clear in the gusts (below
1: the re-flights were judged until they settled there), the chosen speed limit, path, gains and
feed-forward lead, the time stretch of a fast candidate slowed until it passed the re-flights,
wall time) and prints the table. The persistent compilation cache is on, as in the CLI (wall_s
includes whatever compiling the cache does not cover).
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from p2a_jax import mission
from p2a_jax.cli import add_output_options, enable_compilation_cache, guarded, run_record
from p2a_jax.output import io
from p2a_jax.output.io import read_problems, resolve_gains
from p2a_jax.world import builtin

COLUMNS = (
    "problem",
    "timing",
    "success",
    "collision_free",
    "path_length_m",
    "reference_time_s",
    "flight_time_s",
    "time_ratio",
    "speedup_over_report",
    "tracking_rmse_m",
    "max_tracking_error_m",
    "min_clearance_m",
    "robust_safe_fraction",
    "goal_hold_safe_fraction",
    "speed_limit_mps",
    "candidate_path",
    "gains_flown",
    "gain_tuning_s",
    "feedforward_lead_s",
    "duration_stretch",
    "refined_clearance_m",
    "wall_s",
)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_output_options(parser, "results/fly_all")
    parser.add_argument("--gains", default="tuned")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", nargs="*", help="problem names to fly (default: all)")
    parser.add_argument(
        "--problems", nargs="*", help="problems.txt files (default: the built-in maps' problems)"
    )
    parser.add_argument(
        "--timings", nargs="+", choices=mission.TIMINGS, default=list(mission.TIMINGS)
    )
    parser.add_argument(
        "--leads",
        type=float,
        nargs="+",
        default=list(mission.MissionConfig.feedforward_leads),
        help="acceleration feed-forward leads, s (0: the course's)",
    )
    parser.add_argument(
        "--no-refine",
        dest="refine",
        action="store_false",
        help="do not refine the kept flights' timing through the closed loop",
    )
    parser.add_argument(
        "--no-flown-timing", dest="refine", action="store_false", help=argparse.SUPPRESS
    )
    parser.add_argument(
        "--no-tune",
        dest="tune",
        action="store_false",
        help="do not tune the kept flights' gains on their own splines",
    )
    parser.add_argument(
        "--no-refine-gains",
        dest="refine_gains",
        action="store_false",
        help="refine the kept flights' timing only, not their gains with it",
    )
    parser.add_argument("--planners", type=int, default=mission.MissionConfig.planners)
    parser.add_argument("--iterations", type=int, default=mission.MissionConfig.iterations)
    args = parser.parse_args(argv)
    io.check_output_dir(args.out, args.overwrite)
    enable_compilation_cache()
    gains = resolve_gains(args.gains)

    files = args.problems or [builtin.problems_path()]
    problems = [p for f in files for p in read_problems(f)]
    if args.only:
        problems = [p for p in problems if p.name in args.only]
    rows = []
    for p in problems:
        times = {}
        for timing in args.timings:
            config = mission.MissionConfig(
                planners=args.planners,
                iterations=args.iterations,
                timing=timing,
                feedforward_leads=tuple(args.leads),
                refine=mission.RefineConfig(enabled=args.refine, gains=args.refine_gains),
                tune_gains=args.tune,
            )
            t0 = time.perf_counter()
            result = mission.fly(p.map_path, p.start, p.goal, args.seed, gains, config)
            s = result.summary()
            row = {"problem": p.name, **{k: s.get(k) for k in COLUMNS[1:]}}
            flight = s["flight_time_s"]
            row["time_ratio"] = None if flight is None else flight / s["reference_time_s"]
            times[timing] = flight
            row["wall_s"] = time.perf_counter() - t0
            rows.append(row)
        base = times.get("report")
        for row in rows[-len(args.timings) :]:
            ok = base and row["flight_time_s"]
            row["speedup_over_report"] = base / row["flight_time_s"] if ok else None
            print(
                f"{p.name:8s} {row['timing']:8s} success {row['success']!s:5s} path "
                f"{row['path_length_m']:6.2f} m  flight {row['flight_time_s'] or float('nan'):6.2f}"
                f" s = {row['time_ratio'] or float('nan'):4.2f}x ref  speed-up "
                f"{row['speedup_over_report'] or float('nan'):4.2f}  max err "
                f"{row['max_tracking_error_m']:.3f} m  clearance {row['min_clearance_m']:.3f} m  "
                f"robust {row['robust_safe_fraction']:.2f}  goal hold "
                f"{row['goal_hold_safe_fraction'] or float('nan'):.2f}  "
                f"v {row['speed_limit_mps']:g} m/s "
                f"path {row['candidate_path']} {row['gains_flown']} lead "
                f"{row['feedforward_lead_s']:g} s stretch {row['duration_stretch']:.3f} "
                f"refined {row['refined_clearance_m']} "
                f"({row['wall_s']:.0f} s)",
                flush=True,
            )
    for timing in args.timings:
        ratios = [r["time_ratio"] for r in rows if r["timing"] == timing and r["time_ratio"]]
        if ratios:
            print(
                f"{timing}: median {statistics.median(ratios):.2f}x the reference time, "
                f"max {max(ratios):.2f}x, over {len(ratios)} problems"
            )
    out = Path(args.out)
    with io.output_dir(out, args.overwrite, "experiments/fly_all.py") as tmp:
        io.write_json(
            tmp / "summary.json",
            {
                "gains": args.gains,
                "seed": args.seed,
                "rows": rows,
                **run_record(
                    args,
                    mission=mission.MissionConfig(
                        planners=args.planners,
                        iterations=args.iterations,
                        feedforward_leads=tuple(args.leads),
                        refine=mission.RefineConfig(enabled=args.refine),
                    ),
                ),
            },
        )
        io.write_records(tmp / "table.csv", COLUMNS, rows)
    print(f"wrote {out}/table.csv")
    return 0


if __name__ == "__main__":
    raise SystemExit(guarded("experiments/fly_all.py", main))

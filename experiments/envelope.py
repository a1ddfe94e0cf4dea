"""Gains over the whole flight envelope: the report's gains, the shipped preset, `p2a tune`
(gradient + refinement) and the random search at equal flights, on each seed's held-out test
split of the envelope (tuning.envelope: 24 references from hover recoveries to 3 m/s corners).

    .venv/bin/python experiments/envelope.py [--seeds 0 1 2 3 4] [--out results/envelope]
    .venv/bin/python experiments/envelope.py --no-tune     # the report's gains and the preset only
    .venv/bin/python experiments/envelope.py --no-tune --lead 0      # the course's feed-forward

Per seed: the envelope's train / validation / test splits are drawn from the seed; `p2a tune`'s
pipeline (tuning.tune with TuneConfig()'s defaults) tunes on train and selects on validation; the
random search gets the gradient's training flights. Every gain set is flown on the test split
under --conditions randomised conditions per reference. Reported per method: the median over test
references of (report's RMSE / the method's RMSE), on the whole split, its gentle half (peak
speed <= 1.5 m/s, the hovers included) and its fast half; references worse than the report's;
diverged and crashed flights, and of those the ones whose twin flight (same reference, same
conditions) the report's gains survive; and the hover-recovery radius (14 directions). The
Pareto front of accuracy against recovery radius comes from seed 0's refinement candidates (their
integral gains scaled), the shipped preset marked.

Every method flies with the acceleration feed-forward --lead s ahead (rollout.lead_feedforward;
default tuning's, 0.3 s, as `p2a fly`'s lead candidates) and p2a's inner loop (the course's plus
the hover-thrust estimate, control.InnerLoopParams.default()), tuning included; the baseline is
the report's controller as the report flew it (its gains, the course's feed-forward and inner
loop), and the row "report, same lead" the report's gains with the same lead and inner loop (the
gains alone compared).
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np

from p2a_jax import tuning
from p2a_jax.cli import add_output_options, guarded, run_record
from p2a_jax.errors import InputError
from p2a_jax.flight import control, recovery
from p2a_jax.output import io, plotting
from p2a_jax.tuning import envelope
from p2a_jax.tuning.pipeline import schedule_start

METHODS = (
    "report",
    "report, same lead",
    "shipped preset",
    "gradient",
    "gradient + refinement",
    "random search",
)
#: The report's controller's inner loop (p2a's adds the hover-thrust estimate).
COURSE = control.InnerLoopParams.course()
PARETO_TITLE = "the shipped preset with its integral gains scaled (seed 0's test split)"


def _score(gains, test, conds, base_rmse, config, base_stats=None, inner=None) -> dict:
    """The targets' figures of one gain set on one test split (base_stats: the report's gains'
    FlightStats on the same flights, to count the flights lost only by this gain set; inner: the
    inner loop, default p2a's)."""
    stats = tuning.evaluate_gains(gains, test, conds, config.flight, config.objective, inner)
    rmse = stats.pos_rmse.mean(axis=1)
    ratio = base_rmse / rmse
    speeds = np.asarray(test.speeds)
    gentle = speeds <= envelope.GENTLE_SPEED
    rec = recovery.recovery(gains, recovery.DEFAULT_RADII)
    return {
        "median_ratio": float(np.median(ratio)),
        "gentle_median_ratio": float(np.median(ratio[gentle])),
        "fast_median_ratio": float(np.median(ratio[~gentle])),
        "least_ratio": float(ratio.min()),
        "references_worse": int(np.sum(rmse > base_rmse)),
        "diverged_flights": int(stats.diverged.sum()),
        "crashed_flights": int(stats.crashed.sum()),
        **(
            {}
            if base_stats is None
            else {
                "diverged_beyond_report": int(np.sum(stats.diverged & ~base_stats.diverged)),
                "crashed_beyond_report": int(np.sum(stats.crashed & ~base_stats.crashed)),
            }
        ),
        "recovery_m": rec.min_radius,
        "ratio": ratio.tolist(),
        "rmse_m": rmse.tolist(),
    }


def _print_rows(rows: dict) -> None:
    for name, r in rows.items():
        print(
            f"  {name:22s} median {r['median_ratio']:.2f}x (gentle {r['gentle_median_ratio']:.2f}"
            f", fast {r['fast_median_ratio']:.2f}), least {r['least_ratio']:.2f}, worse "
            f"{r['references_worse']}, diverged {r['diverged_flights']} "
            f"({r['diverged_beyond_report']} beyond the report's), crashed "
            f"{r['crashed_flights']} ({r['crashed_beyond_report']}), recovery "
            f"{r['recovery_m']:.2f} m",
            flush=True,
        )


def _feedforwards(config: tuning.TuneConfig, lead: float):
    """(config flying the course's feed-forward: the baseline, config flying `lead`)."""

    def with_lead(s):
        return dataclasses.replace(
            config, flight=dataclasses.replace(config.flight, feedforward_lead=s)
        )

    return with_lead(0.0), with_lead(lead)


def run_seed(seed: int, args, config: tuning.TuneConfig) -> dict:
    t0 = time.perf_counter()
    splits = ("test",) if args.no_tune else envelope.SPLITS
    *trainval, test = envelope.envelope_sets(seed, splits=splits)
    train, val = trainval if trainval else (None, None)
    print(f"seed {seed}: envelope built in {time.perf_counter() - t0:.0f} s", flush=True)
    conds = envelope.held_out_conditions(seed, config.flight, test, args.conditions)
    report = control.Gains.report()
    course, led = _feedforwards(config, args.lead)
    base = tuning.evaluate_gains(report, test, conds, course.flight, config.objective, COURSE)
    base_rmse = base.pos_rmse.mean(axis=1)

    def score_all(gains: dict) -> dict:
        """Every method with the lead; the report's gains as the report flew them, and with the
        lead too when there is one."""
        rows = {"report": _score(report, test, conds, base_rmse, course, base, COURSE)}
        if args.lead > 0:
            rows["report, same lead"] = _score(report, test, conds, base_rmse, led, base)
        rows.update({n: _score(g, test, conds, base_rmse, led, base) for n, g in gains.items()})
        return rows

    if args.no_tune:
        rows = score_all({"shipped preset": control.Gains.tuned(), **args.gains})
        _print_rows(rows)
        return {
            "seed": seed,
            "test_names": list(test.names),
            "test_speeds": list(test.speeds),
            "rows": rows,
        }
    init = schedule_start(config.schedule, report)
    t0 = time.perf_counter()
    tuned = tuning.tune(train, val, report, seed, config)
    tune_s = time.perf_counter() - t0
    flights = tuned.gradient.rollouts_used
    search = tuning.random_search(
        train,
        init,
        jax.random.fold_in(jax.random.key(seed), 7),
        config.flight,
        config.objective,
        tuning.RandomSearchConfig(budget=flights, conditions=1),
    )
    rows = score_all(
        {
            "shipped preset": control.Gains.tuned(),
            "gradient": tuned.gradient.gains,
            "gradient + refinement": tuned.gains,
            "random search": search.gains,
        }
    )
    rows["gradient"]["flights"] = flights
    rows["gradient + refinement"]["flights"] = flights + tuned.refined.flights
    rows["random search"]["flights"] = search.rollouts_used
    _print_rows(rows)
    return {
        "seed": seed,
        "test_names": list(test.names),
        "test_speeds": list(test.speeds),
        "rows": rows,
        "tune_s": tune_s,
        "tuned_gains": tuned.gains.to_dict(),
        "refine_factors": tuned.refined.factors,
    }


def pareto(seed_result: dict, args, config: tuning.TuneConfig) -> list[dict]:
    """(median ratio, recovery radius) of the shipped preset's integral gains scaled, with the
    report's and the shipped point, on seed 0's test split: the accuracy / recovery trade-off."""
    seed = seed_result["seed"]
    _, _, test = envelope.envelope_sets(seed)
    conds = envelope.held_out_conditions(seed, config.flight, test, args.conditions)
    course, led = _feedforwards(config, args.lead)
    base = tuning.evaluate_gains(
        control.Gains.report(), test, conds, course.flight, config.objective, COURSE
    ).pos_rmse.mean(axis=1)
    shipped = control.Gains.tuned()
    points = []
    for ki in (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0):
        refine = tuning.RefineConfig(
            horizontal_kp=(1.0,), z_scale=(1.0,), horizontal_kd=(1.0,), integral=(ki,)
        )
        stack = tuning.refine_grid(shipped, refine)[0]
        like = shipped if isinstance(shipped, control.GainSchedule) else None
        g = tuning.gains_from_stack(stack, like)
        r = _score(g, test, conds, base, led)
        points.append(
            {
                "label": f"ki x{ki:g}",
                "ki_factor": ki,
                "median_ratio": r["median_ratio"],
                "recovery_m": r["recovery_m"],
                "shipped": ki == 1.0,
            }
        )
    r = _score(control.Gains.report(), test, conds, base, course, inner=COURSE)
    points.append(
        {
            "label": "report",
            "ki_factor": None,
            "median_ratio": 1.0,
            "recovery_m": r["recovery_m"],
            "shipped": False,
        }
    )
    return points


def _gains_files(items: list[str], no_tune: bool) -> dict:
    """{label: gains} from --gains LABEL=FILE items (InputError naming what to fix)."""
    if items and not no_tune:
        raise InputError("--gains goes with --no-tune")
    out = {}
    for item in items:
        label, sep, path = item.partition("=")
        if not (sep and label and path):
            raise InputError(f"--gains {item!r}: write LABEL=FILE")
        out[label] = io.resolve_gains(path)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--conditions", type=int, default=8, help="test conditions per reference")
    ap.add_argument("--steps", type=int, default=tuning.OptimiserConfig.steps)
    ap.add_argument(
        "--no-tune",
        action="store_true",
        help="score only the report's gains, the shipped preset and --gains (no "
        "tuning, no random search, no Pareto front): re-checks gains in minutes",
    )
    ap.add_argument(
        "--lead",
        type=float,
        default=tuning.FlightConfig.feedforward_lead,
        metavar="S",
        help="acceleration feed-forward lead of every method's flights, "
        "s (default: tuning's; the baseline keeps the course's; 0: the course's)",
    )
    ap.add_argument(
        "--gains",
        nargs="+",
        default=[],
        metavar="LABEL=FILE",
        help="with --no-tune: gains files to score too (e.g. a p2a tune gains.json)",
    )
    add_output_options(ap, "results/envelope")
    args = ap.parse_args(argv)
    args.gains = _gains_files(args.gains, args.no_tune)
    io.check_output_dir(args.out, args.overwrite)
    config = tuning.TuneConfig(
        flight=tuning.FlightConfig(feedforward_lead=args.lead),
        optimiser=tuning.OptimiserConfig(steps=args.steps),
    )
    t0 = time.perf_counter()
    seeds = [run_seed(seed, args, config) for seed in args.seeds]
    table = []
    for name in (*(n for n in METHODS if n in seeds[0]["rows"]), *args.gains):
        rows = [s["rows"][name] for s in seeds]
        table.append(
            {
                "method": name,
                **{
                    k: [r[k] for r in rows]
                    for k in (
                        "median_ratio",
                        "gentle_median_ratio",
                        "fast_median_ratio",
                        "references_worse",
                        "diverged_flights",
                        "diverged_beyond_report",
                        "crashed_flights",
                        "crashed_beyond_report",
                        "recovery_m",
                    )
                },
                "flights": [r.get("flights", 0) for r in rows],
            }
        )
    print(
        f"\n{'method':22s} {'median x':>18s} {'gentle x':>18s} {'fast x':>18s} {'worse':>6s} "
        f"{'div (beyond)':>13s} {'crash (beyond)':>15s} {'rec m':>10s}"
    )
    for t in table:
        fmt = lambda v: f"{min(v):.2f}-{max(v):.2f}"  # noqa: E731
        print(
            f"{t['method']:22s} {fmt(t['median_ratio']):>18s} "
            f"{fmt(t['gentle_median_ratio']):>18s} {fmt(t['fast_median_ratio']):>18s} "
            f"{sum(t['references_worse']):6d} "
            f"{sum(t['diverged_flights']):6d} ({sum(t['diverged_beyond_report']):3d}) "
            f"{sum(t['crashed_flights']):8d} ({sum(t['crashed_beyond_report']):3d}) "
            f"{fmt(t['recovery_m']):>10s}"
        )
    front = None if args.no_tune else pareto(seeds[0], args, config)
    summary = {"seeds": seeds, "table": table, "pareto": front, "wall_s": time.perf_counter() - t0}
    with io.output_dir(args.out, args.overwrite, "experiments/envelope.py") as out:
        io.write_json(out / "summary.json", {**summary, **run_record(args, tuning=config)})
        if front is not None:
            plotting.plot_pareto(out / "pareto.png", front, PARETO_TITLE)
    print(f"wrote {args.out}/ in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(guarded("experiments/envelope.py", main))

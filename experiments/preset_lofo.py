"""Does the preset transfer? Leave-one-family-out over the flight envelope's families.

    .venv/bin/python experiments/preset_lofo.py [--train-seed 0] [--test-seeds 0 1 2]
        [--out results/preset_lofo]

For each family F of the envelope (tuning.envelope: spline, cubic, map, forest, figure8, helix,
hover), `p2a tune`'s pipeline (tuning.tune, TuneConfig()'s defaults: the two-row tilt schedule,
Adam, the refinement) trains a preset on the train and validation splits of every family but F,
and that preset flies F's test references (the test splits of --test-seeds, never trained on by
any preset). A preset trained on all seven families (the shipped preset's recipe) and the shipped
preset fly every family too. Two families no preset trains on are flown by all of them: the
report's ladder (tuning.references: line, climb, accel, helix test references) and the foreign
references of experiments/tune_per_flight.py (the course helix, figure-8s, a fast helix, Fourier
and Catmull-Rom paths: shapes the package does not generate).

Every gain set flies in the same controller (the 0.3 s lead, p2a's inner loop) under the seed's
held-out randomised conditions (envelope.held_out_conditions); the baseline is the report's gains
in that controller. Per family: the median over its test references of (report RMSE / preset
RMSE), the least ratio, references worse. The targets: no family's median below 0.95, the median
over families >= 1.2.

Writes OUT/summary.json (every family's ratios, the presets' gains) and OUT/lofo.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import numpy as np
from tune_per_flight import references as foreign_references

from p2a_jax import tuning
from p2a_jax.cli import add_output_options, guarded, run_record
from p2a_jax.flight import control
from p2a_jax.flight.disturbance import draw_conditions
from p2a_jax.output import io
from p2a_jax.tuning import envelope, references

FAMILIES = tuple(envelope.FAMILY_COUNTS)
#: Families no preset trains on.
UNSEEN = ("ladder", "foreign")
LADDER_TEST = ("line", "climb", "accel", "helix")


def family_of(name: str) -> str:
    """The envelope family of a reference name ("map-window@1.5" -> "map", "hover-1m" ->
    "hover")."""
    return name.split("@")[0].split("-")[0]


def envelope_split(split: str, seed: int, keep) -> tuning.ScenarioSet:
    """One envelope split of the families in `keep`, padded to the envelope's horizon."""
    items = [i for i in envelope.build_envelope(split, seed) if family_of(i[0]) in keep]
    stacked = references.stack_scenarios([(n, s) for n, _, s in items], envelope.ENVELOPE_HORIZON)
    return stacked.with_speeds([speed for _, speed, _ in items])


def test_sets(seeds, config: tuning.TuneConfig, conditions: int) -> dict:
    """family -> [(ScenarioSet, Conditions)]: every family's test references with their held-out
    conditions (one set per seed, and one per foreign reference: each its own length)."""
    sets = {f: [] for f in (*FAMILIES, *UNSEEN)}
    for seed in seeds:
        for family in FAMILIES:
            test = envelope_split("test", seed, (family,))
            sets[family].append(
                (test, envelope.held_out_conditions(seed, config.flight, test, conditions))
            )
        ladder = references.build_references(LADDER_TEST, "test", seed)
        length = max(s.reference.num_samples for _, s in ladder)
        test = references.stack_scenarios(ladder, length)
        sets["ladder"].append(
            (test, envelope.held_out_conditions(seed, config.flight, test, conditions))
        )
        for k, (name, ref) in enumerate(foreign_references(seed)):
            if seed != seeds[0] and not (name.startswith("fourier") or "catmull" in name):
                continue  # the analytic ones are the same in every seed
            test = references.stack_scenarios(
                [(name, references.make_scenario(ref))], ref.num_samples
            )
            key = jax.random.fold_in(jax.random.key(seed), 500 + k)
            sets["foreign"].append(
                (test, draw_conditions(key, config.flight, (1, conditions), test.num_samples))
            )
    return sets


def rmse_per_reference(gains, sets, config: tuning.TuneConfig) -> tuple[list, list, int]:
    """(names, RMSE m per reference, crashed flights) of `gains` over [(set, conditions)]."""
    names, rmse, crashed = [], [], 0
    for scenarios, conds in sets:
        objective = dataclasses.replace(config.objective, horizon=scenarios.num_samples, window=0)
        stats = tuning.evaluate_gains(gains, scenarios, conds, config.flight, objective)
        names += list(scenarios.names)
        rmse += np.asarray(stats.pos_rmse).mean(axis=1).tolist()
        crashed += int(np.sum(stats.crashed))
    return names, rmse, crashed


def judge(gains, family_sets, base, config) -> dict:
    """Per family: median, least ratio over the report's gains, references worse, crashes."""
    out = {}
    for family, sets in family_sets.items():
        names, rmse, crashed = rmse_per_reference(gains, sets, config)
        ratio = np.asarray(base[family]) / np.asarray(rmse)
        out[family] = {
            "median_ratio": float(np.median(ratio)),
            "least_ratio": float(ratio.min()),
            "worse": int(np.sum(ratio < 1.0)),
            "references": len(names),
            "crashed_flights": crashed,
            "names": names,
            "ratio": ratio.tolist(),
        }
    return out


def train(families, seed: int, config: tuning.TuneConfig):
    """A preset trained by tuning.tune on the train / validation splits of `families`."""
    train_set = envelope_split("train", seed, families)
    val_set = envelope_split("validation", seed, families)
    return tuning.tune(train_set, val_set, control.Gains.report(), seed, config).gains


def _print(label: str, row: dict) -> None:
    cells = "  ".join(
        f"{f} {r['median_ratio']:.2f}x ({r['worse']}/{r['references']} worse)"
        for f, r in row.items()
    )
    print(f"  {label:18s} {cells}", flush=True)


def plot(path, table: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    families = list(table["leave-one-out"])
    x = np.arange(len(families))
    fig, ax = plt.subplots(figsize=(9, 3.6))
    width = 0.27
    for i, (label, row) in enumerate(table.items()):
        ax.bar(x + (i - 1) * width, [row[f]["median_ratio"] for f in families], width, label=label)
    ax.axhline(1.0, color="k", lw=0.8)
    ax.axhline(0.95, color="r", lw=0.8, ls="--")
    ax.set_xticks(x, families)
    ax.set_ylabel("median RMSE ratio, report's gains / preset")
    ax.set_title("each family flown by a preset trained without it (leave-one-out)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-seed", type=int, default=0)
    ap.add_argument("--test-seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--conditions", type=int, default=8, help="test conditions per reference")
    ap.add_argument("--steps", type=int, default=tuning.OptimiserConfig.steps, help="Adam steps")
    ap.add_argument(
        "--families", nargs="+", default=list(FAMILIES), choices=FAMILIES, help="families left out"
    )
    add_output_options(ap, "results/preset_lofo")
    args = ap.parse_args(argv)
    io.check_output_dir(args.out, args.overwrite)
    config = tuning.TuneConfig(optimiser=tuning.OptimiserConfig(steps=args.steps))
    t0 = time.perf_counter()
    sets = test_sets(args.test_seeds, config, args.conditions)
    report = control.Gains.report()
    base = {f: rmse_per_reference(report, s, config)[1] for f, s in sets.items()}
    presets, tune_s = {}, {}
    for family in (*args.families, "all"):
        t1 = time.perf_counter()
        keep = FAMILIES if family == "all" else tuple(f for f in FAMILIES if f != family)
        presets[family] = train(keep, args.train_seed, config)
        tune_s[family] = time.perf_counter() - t1
        print(f"preset without {family}: trained in {tune_s[family]:.0f} s", flush=True)
    rows = {
        "shipped preset": judge(control.Gains.tuned(), sets, base, config),
        "all families": judge(presets["all"], sets, base, config),
    }
    # Each family by the preset that never saw it; the unseen families by the all-family one.
    held = {}
    for family in args.families:
        held[family] = judge(presets[family], {family: sets[family]}, base, config)[family]
    for family in UNSEEN:
        held[family] = rows["all families"][family]
    table = {"leave-one-out": held, **rows}
    for label, row in table.items():
        _print(label, row)
    medians = [r["median_ratio"] for r in held.values()]
    verdict = {
        "least_family_median": float(min(medians)),
        "median_over_families": float(np.median(medians)),
        "families_below_0.95": [f for f, r in held.items() if r["median_ratio"] < 0.95],
    }
    print(
        f"leave-one-out: least family median {verdict['least_family_median']:.2f}x, median "
        f"over families {verdict['median_over_families']:.2f}x, below 0.95: "
        f"{verdict['families_below_0.95'] or 'none'}"
    )
    summary = {
        "table": table,
        "verdict": verdict,
        "tune_s": tune_s,
        "presets": {f: g.to_dict() for f, g in presets.items()},
        "wall_s": time.perf_counter() - t0,
    }
    with io.output_dir(args.out, args.overwrite, "experiments/preset_lofo.py") as out:
        io.write_json(out / "summary.json", {**summary, **run_record(args, tuning=config)})
        plot(out / "lofo.png", table)
    print(f"wrote {args.out}/ in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(guarded("experiments/preset_lofo.py", main))

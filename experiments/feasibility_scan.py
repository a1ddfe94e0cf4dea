"""Is ">= 3.5x lower RMSE, no reference worse" reachable at all on a seed's test split?

A diagnostic on test data, not a tuner: it flies random gain sets (drawn like the random search's,
log-uniform around the report's gains) on tune_pid.py's test split of each seed, under the same
test conditions, and reports the best improvement over the report's gains overall and among the
sets that leave every test reference no worse. If such sets exist, a tuner that misses the
targets on that split fails by generalisation, not because the 18 gains cannot do it.

    .venv/bin/python experiments/feasibility_scan.py [--seeds 1 4 9] [--candidates 1024]
        [--conditions 8] [--out results/feasibility_scan]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tune_pid import scoring_conditions, seed_splits

from p2a_jax import control, tuning
from p2a_jax.rollout import compiler_options


def scan_seed(seed: int, args) -> dict:
    """Per-reference mean test RMSE of the report's gains and of every candidate on one seed."""
    t0 = time.perf_counter()
    _, _, test = seed_splits(seed)  # tune_pid's splits and test conditions: the flights it scores
    config = tuning.TuneConfig()
    conds = scoring_conditions(seed, test, 8, config)
    conds = jax.tree.map(lambda x: x[:, : args.conditions], conds)
    evaluate = tuning.make_evaluator(config, test.num_samples)
    per_ref = jax.jit(
        jax.vmap(lambda g, sc, c: evaluate(g, sc, c).pos_rmse.mean(1), in_axes=(0, None, None)),
        compiler_options=compiler_options(),
    )
    report = control.Gains.report()
    rs_config = tuning.RandomSearchConfig(budget=args.candidates, conditions=1, include_init=False)
    cands = np.asarray(
        tuning.sample_candidates(jax.random.key(args.key), report, args.candidates, rs_config)
    )
    stacks = np.concatenate([np.asarray(report.stack())[None], cands])  # row 0: the report's
    rmse = np.concatenate([
        np.asarray(per_ref(control.Gains.unstack(jnp.asarray(stacks[i:i + args.chunk])),
                           test.scenarios, conds))
        for i in range(0, len(stacks), args.chunk)
    ])  # fmt: skip
    base, rmse, stacks = rmse[0], rmse[1:], stacks[1:]
    ratio = base.mean() / rmse.mean(axis=1)
    none_worse = np.all(rmse <= base[None], axis=1)
    best = int(np.argmax(np.where(none_worse, ratio, -np.inf))) if none_worse.any() else None
    best_gains = None if best is None else control.Gains.unstack(stacks[best]).to_dict()
    return dict(
        seed=seed,
        test_names=list(test.names),
        report_rmse_m=base.tolist(),
        candidates=len(ratio),
        conditions=args.conditions,
        best_ratio=float(ratio.max()),
        none_worse_count=int(none_worse.sum()),
        best_none_worse_ratio=None if best is None else float(ratio[best]),
        best_none_worse_rmse_m=None if best is None else rmse[best].tolist(),
        best_none_worse_gains=best_gains,
        count_ratio_ge_3_5_none_worse=int(np.sum(none_worse & (ratio >= 3.5))),
        seconds=time.perf_counter() - t0,
    )


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 4, 9])
    ap.add_argument("--candidates", type=int, default=1024)
    ap.add_argument("--conditions", type=int, default=8, help="of tune_pid's 8 test conditions")
    ap.add_argument("--chunk", type=int, default=64, help="gain sets per compiled call")
    ap.add_argument("--key", type=int, default=5, help="seeds the candidates")
    ap.add_argument("--out", default="results/feasibility_scan")
    args = ap.parse_args(argv)
    if not 1 <= args.conditions <= 8:
        ap.error("--conditions must be 1..8")
    if args.candidates < 1 or args.chunk < 1:
        ap.error("--candidates and --chunk must be >= 1")
    rows = [scan_seed(seed, args) for seed in args.seeds]
    print(f"{'seed':>4s} {'best x report':>13s} {'none worse':>10s} {'best none worse':>15s} "
          f"{'>=3.5x, none worse':>18s} {'s':>5s}")  # fmt: skip
    for r in rows:
        bnw = r["best_none_worse_ratio"]
        print(f"{r['seed']:4d} {r['best_ratio']:13.2f} {r['none_worse_count']:10d} "
              f"{'-' if bnw is None else f'{bnw:.2f}':>15s} "
              f"{r['count_ratio_ge_3_5_none_worse']:18d} {r['seconds']:5.0f}")  # fmt: skip
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(f"wrote {out}/summary.json")
    return rows


if __name__ == "__main__":
    main()

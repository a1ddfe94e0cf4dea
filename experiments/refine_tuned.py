"""Refine each seed's Adam gains of a tune_pid.py run on its validation split (refine.py), then
score on its test split like tune_pid: does the structured refinement meet the targets on more
seeds?

    .venv/bin/python experiments/refine_tuned.py [--tune-pid results/tune_pid_seeds10]
        [--margin 0.2] [--out results/refine_tuned]

Reads DIR/seed*/gains_gradient.json; rebuilds the seed's splits, its validation conditions (as
tuning.tune draws them) and its test conditions (tune_pid.scoring_conditions).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax
import numpy as np
from tune_pid import TARGET_RATIO, scoring_conditions, seed_splits

from p2a_jax import control, io, refine, tuning
from p2a_jax.errors import P2AError


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tune-pid", default="results/tune_pid_seeds10")
    ap.add_argument("--margin", type=float, default=0.2, help="refine.refine's gain margin")
    ap.add_argument("--out", default="results/refine_tuned")
    args = ap.parse_args(argv)
    folders = sorted(Path(args.tune_pid).glob("seed*/gains_gradient.json"))
    if not folders:
        print(f"error: {args.tune_pid}: no seed*/gains_gradient.json; give the --out folder of "
              "tune_pid.py", file=sys.stderr)  # fmt: skip
        return 2
    config = tuning.TuneConfig()
    report = control.Gains.report()
    rows = []
    print(f"{'seed':>4s} {'Adam':>6s} {'refined':>7s} {'worse':>5s} "
          f"{'pick (kp_xy, z, kd_xy)':>24s} {'flights':>7s} {'s':>4s}")  # fmt: skip
    for path in folders:
        t0 = time.perf_counter()
        seed = int(path.parent.name.removeprefix("seed"))
        try:
            adam = control.load_gains(path)
        except P2AError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        _, val, test = seed_splits(seed)
        k_val, _ = jax.random.split(jax.random.key(seed))  # as tuning.tune splits its key
        val_conds = tuning.validation_conditions(k_val, config, val)
        r = refine.refine(adam, report, val, val_conds, config, margin=args.margin)
        test_conds = scoring_conditions(seed, test, 8, config)
        rmse = {
            name: tuning.evaluate_gains(g, test, test_conds, config)
            for name, g in (("report", report), ("adam", adam), ("refined", r.gains))
        }
        per_ref = {k: v.pos_rmse.mean(1) for k, v in rmse.items()}
        ratio = {k: float(per_ref["report"].mean() / v.mean()) for k, v in per_ref.items()}
        worse = int(np.sum(per_ref["refined"] > per_ref["report"]))
        adam_worse = int(np.sum(per_ref["adam"] > per_ref["report"]))
        pick = "input" if r.index < 0 else str(refine.grid_factors()[r.index])
        rows.append(dict(
            seed=seed, adam_vs_report=ratio["adam"], refined_vs_report=ratio["refined"],
            references_worse=worse, crashes=int(rmse["refined"].crashed.sum()), pick=pick,
            refine_flights=r.flights, gains=r.gains.to_dict(),
            met=bool(ratio["refined"] >= TARGET_RATIO and worse == 0),
            adam_met=bool(ratio["adam"] >= TARGET_RATIO and adam_worse == 0),
        ))  # fmt: skip
        print(f"{seed:4d} {ratio['adam']:6.2f} {ratio['refined']:7.2f} {worse:5d} {pick:>24s} "
              f"{r.flights:7d} {time.perf_counter() - t0:4.0f}")  # fmt: skip
    met = [r["seed"] for r in rows if r["met"]]
    adam_met = [r["seed"] for r in rows if r["adam_met"]]
    print(f"refined: both targets on {len(met)} of {len(rows)} seeds {met}; mean "
          f"{np.mean([r['refined_vs_report'] for r in rows]):.2f}x (Adam "
          f"{np.mean([r['adam_vs_report'] for r in rows]):.2f}x, both targets on "
          f"{len(adam_met)})")  # fmt: skip
    with io.output_dir(args.out) as out:
        io.write_json(out / "summary.json", dict(tune_pid=args.tune_pid, margin=args.margin,
                                                 rows=rows, seeds_meeting_targets=met))  # fmt: skip
    print(f"wrote {args.out}/")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

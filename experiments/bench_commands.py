"""Wall time of the commands a user runs, each against a baseline measured in the same run.

    .venv/bin/python experiments/bench_commands.py [--repeats 3] [--skip-fly]
        [--against CHECKOUT] [--out results/bench_commands]

Each command runs as a fresh process (as a user runs it), `--repeats` times after one warm-up
run that fills the compilation and trace caches (the first, cold, time is reported too); the
median is kept. The baselines: `python -c pass` (the interpreter's start) and `python -c "import
jax"` (what any command that computes pays first). For `p2a plan` and `p2a fly` the stages'
seconds come from their own records (path.json, summary.json's wall_times_s), so the time
outside the stages (imports, compile-cache loads, figures, writing) is their difference from the
wall time.

--against CHECKOUT (another checkout of p2a-jax, e.g. `git worktree add ../base COMMIT`) times
this checkout's `p2a fly` and that one's alternately, each run as `python -m p2a_jax.cli` with its
checkout first on the path, and prints their ratio: the comparison with an earlier version in
the same run, on a machine whose speed drifts.

Writes OUT/summary.json and prints one line per command.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from p2a_jax.cli import add_output_options, guarded, run_record
from p2a_jax.errors import InputError
from p2a_jax.output import io

P2A = str(Path(sys.executable).parent / "p2a")


def timed(argv: list[str], cwd: Path, env=None, status: int = 0) -> float:
    """s, the wall time of one run of `argv` (it must exit with `status`, 0: succeed; env: the
    environment, default this one's)."""
    t0 = time.perf_counter()
    done = subprocess.run(argv, cwd=cwd, capture_output=True, text=True, env=env)
    seconds = time.perf_counter() - t0
    if done.returncode != status:
        raise SystemExit(f"{' '.join(argv)} failed: {done.stderr.strip()[-500:]}")
    return seconds


def measure(
    name: str, argv: list[str], repeats: int, cwd: Path, record=None, status: int = 0
) -> dict:
    """{name, cold_s, warm_s (median), runs, and `record()`'s stages of the median run (read
    after each run: the time outside the stages is one run's, not two runs' difference)}; every
    run must exit with `status`."""
    cold = timed(argv, cwd, status=status)
    runs, records = [], []
    for _ in range(repeats):
        runs.append(timed(argv, cwd, status=status))
        records.append(None if record is None else record())
    median = sorted(range(repeats), key=runs.__getitem__)[(repeats - 1) // 2]
    row = {"command": name, "cold_s": cold, "warm_s": runs[median], "runs": runs}
    if record is not None:
        row["stages_s"] = records[median]
        # refine_optimise is a part of refine (the refinement's optimisation alone); tune and
        # refine run at the same time, tune_and_refine is the pair's wall time.
        stages = row["stages_s"]
        together = "tune_and_refine" in stages
        parts = {
            k: v
            for k, v in stages.items()
            if k != "refine_optimise" and not (together and k in ("tune", "refine"))
        }
        row["outside_stages_s"] = row["warm_s"] - sum(parts.values())
    print(
        f"{name:28s} warm {row['warm_s']:7.2f} s (first run {cold:.2f} s)"
        + ("" if record is None else f", outside the stages {row['outside_stages_s']:.2f} s"),
        flush=True,
    )
    return row


def against(checkout: Path, repeats: int, cwd: Path) -> dict:
    """This checkout's `p2a fly -q` and `checkout`'s, alternately `repeats` times after one run
    each to fill the caches: {command, warm_s (this one's median), baseline_s (the other's),
    ratio, runs, baseline_runs}."""
    here = Path(__file__).resolve().parent.parent

    def run(root: Path) -> float:
        argv = [sys.executable, "-m", "p2a_jax.cli", "fly", "--out", str(cwd / "ab"), "-q"]
        env = {**os.environ, "PYTHONPATH": str(root)}
        return timed([*argv, "--overwrite"], cwd, env)

    run(here), run(checkout)
    mine, theirs = [], []
    for _ in range(repeats):
        mine.append(run(here))
        theirs.append(run(checkout))
    row = {
        "command": f"p2a fly against {checkout}",
        "warm_s": statistics.median(mine),
        "baseline_s": statistics.median(theirs),
        "runs": mine,
        "baseline_runs": theirs,
    }
    row["ratio"] = row["warm_s"] / row["baseline_s"]
    print(
        f"{'p2a fly, this / --against':28s} warm {row['warm_s']:7.2f} s against "
        f"{row['baseline_s']:.2f} s: {row['ratio']:.3f}x",
        flush=True,
    )
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-fly", action="store_true", help="leave out p2a fly (the slow one)")
    ap.add_argument(
        "--against",
        type=Path,
        help="another checkout of p2a-jax: its p2a fly timed alternately with this one's",
    )
    add_output_options(ap, "results/bench_commands")
    args = ap.parse_args(argv)
    io.check_output_dir(args.out, args.overwrite)
    if (
        args.against is not None
        and not (args.against / "p2a_jax" / "cli" / "__main__.py").is_file()
    ):
        raise InputError(f"--against {args.against}: not a checkout of p2a-jax (no p2a_jax/cli)")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        cwd = Path(tmp)
        python = sys.executable
        rows.append(measure("python -c pass", [python, "-c", "pass"], args.repeats, cwd))
        rows.append(measure("python -c 'import jax'", [python, "-c", "import jax"], 3, cwd))
        for extra in (["--version"], ["--help"], ["fly", "--help"]):
            rows.append(measure(f"p2a {' '.join(extra)}", [P2A, *extra], args.repeats, cwd))
        # a usage mistake (no map): its one-line error, exit status 2
        usage = [P2A, "plan", "--planners", "4"]
        rows.append(measure("p2a plan (usage error)", usage, args.repeats, cwd, status=2))
        rows.append(measure("p2a maps", [P2A, "maps"], args.repeats, cwd))
        rows.append(measure("p2a check-map forest", [P2A, "check-map", "forest"], 3, cwd))
        plan = cwd / "plan"

        def plan_stages():
            data = json.loads((plan / "path.json").read_text())
            return {"plan_compile": data["compile_time_s"], "plan": data["planning_time_s"]}

        argv = [P2A, "plan", "forest", "--out", str(plan), "-q"]
        rows.append(measure("p2a plan forest", argv, args.repeats, cwd, plan_stages))
        if not args.skip_fly:
            fly = cwd / "fly"

            def fly_stages():
                return json.loads((fly / "summary.json").read_text())["wall_times_s"]

            argv = [P2A, "fly", "--out", str(fly), "-q"]
            rows.append(measure("p2a fly", argv, args.repeats, cwd, fly_stages))
            argv = [*argv, "--no-tune", "--no-refine-gains"]
            rows.append(measure("p2a fly --no-tune ...", argv, args.repeats, cwd, fly_stages))
            if args.against is not None:
                rows.append(against(args.against.resolve(), args.repeats, cwd))
    base = {r["command"]: r["warm_s"] for r in rows}
    for r in rows:
        r["over_import_jax"] = r["warm_s"] / base["python -c 'import jax'"]
    with io.output_dir(args.out, args.overwrite, "experiments/bench_commands.py") as out:
        io.write_json(out / "summary.json", {"rows": rows, **run_record(args)})
    return 0


if __name__ == "__main__":
    raise SystemExit(guarded("experiments/bench_commands.py", main))

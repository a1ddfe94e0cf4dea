"""`p2a track`: fly a course-format reference CSV from rest with the cascaded PID."""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from p2a_jax import budget, io, plotting
from p2a_jax import quadrotor as quad
from p2a_jax import rollout as ro
from p2a_jax.cli.common import (
    COURSE_HELIX,
    FLIGHT_CSV_HEADER,
    MAX_DT,
    add_output_options,
    float_in,
    resolve_reference,
    run_folder,
    say,
)
from p2a_jax.timing import compile_timed, run_timed


def run(args) -> int:
    course = io.read_course_csv(resolve_reference(args.ref))
    budget.check_flight(
        int(round(course.duration / args.dt)) + 1, logged=True,
        what=f"--dt {args.dt:g} on the {course.duration:g} s reference",
    )  # fmt: skip
    gains = io.resolve_gains(args.gains)
    reference = ro.reference_from_course(course, dt=args.dt)
    config = ro.RolloutConfig(steps=reference.num_samples, dt=args.dt)
    init = quad.rest_state(reference.pos[0])
    params = quad.QuadParams.tello()
    world = ro.open_world(reference.pos)
    wind = np.zeros(3, np.float32)
    say(
        f"track      {args.ref}: {course.duration:g} s, {config.steps} steps at {args.dt:g} s, "
        f"gains {args.gains}"
    )
    flight_args = (gains, reference, init, params, world, wind)
    compiled, compile_s = compile_timed(
        ro.make_rollout(config), *flight_args, compiler_options=ro.compiler_options()
    )
    log, run_s = run_timed(compiled, *flight_args)
    m = jax.device_get(ro.metrics(log, reference, config))
    say(f"compile    {compile_s:.2f} s    flight {1e3 * run_s:.1f} ms ({jax.default_backend()})")
    summary = {
        "reference": str(args.ref),
        "steps": config.steps,
        "dt": config.dt,
        "duration_s": float(course.duration),
        "tracking_rmse_m": float(m.pos_rmse),
        "max_tracking_error_m": float(m.max_pos_error),
        "velocity_rmse_mps": float(m.vel_rmse),
        "final_error_m": float(m.final_pos_error),
        "reached_goal": bool(m.reached_goal),
        "goal_time_s": float(m.goal_time),
        "saturated_fraction": float(m.saturated_fraction),
        "diverged": bool(m.diverged),
        "collided": bool(m.collided),
        "gains": gains.to_dict(),
        "gains_source": args.gains,
        "compile_s": compile_s,
        "run_s": run_s,
    }
    log = jax.device_get(log)
    table = np.concatenate(
        [log.times[:, None], log.pos, log.vel, log.quat, log.ref_pos, log.ref_vel], axis=1
    )
    with run_folder(args) as out:
        io.write_json(out / "summary.json", summary)
        io.write_table(out / "flight.csv", FLIGHT_CSV_HEADER, table)
        plotting.plot_tracking(
            log.times, log.pos, log.vel, log.ref_pos, log.ref_vel, out / "tracking.png",
            title=f"track {Path(args.ref).name}",
        )  # fmt: skip
        plotting.plot_flight_3d(log.ref_pos, log.pos, out / "flight_3d.png")
    say(
        f"tracking   RMSE {m.pos_rmse:.3f} m, max {m.max_pos_error:.3f} m, "
        f"velocity RMSE {m.vel_rmse:.3f} m/s, saturated {100 * m.saturated_fraction:.1f}% of steps"
    )
    goal = f"at {m.goal_time:.2f} s" if m.reached_goal else "not reached"
    say(f"goal       {goal}; wrote {args.out}/ (summary.json, flight.csv, 2 PNGs)")
    if m.diverged:
        say("warning    the flight diverged (vehicle frozen at its last sane state); check gains")
    return 0


def add(sub) -> None:
    p = sub.add_parser(
        "track", help="fly a course-format reference CSV from rest with the cascaded PID"
    )
    p.add_argument(
        "ref", help=f"reference CSV (course 9-row format, 0.05 s spacing), or {COURSE_HELIX} "
        "(the course's MP.csv)",
    )  # fmt: skip
    p.add_argument(
        "--gains", default="report", help="report (default), tuned, or a gains JSON file"
    )
    p.add_argument(
        "--dt", type=float_in(0.0, MAX_DT, open_low=True), default=0.01,
        help=f"control period, s (default 0.01; at most {MAX_DT:g}, the PIDs' derivative filter)",
    )  # fmt: skip
    add_output_options(p, "runs/track")
    p.set_defaults(func=run, writes="folder", inputs=("ref", "gains"))

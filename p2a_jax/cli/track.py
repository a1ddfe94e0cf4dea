"""`p2a track`: fly a course-format reference CSV from rest with the cascaded PID."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import numpy as np

from p2a_jax.cli.common import (
    FLIGHT_CSV_HEADER,
    figure,
    fmt_point,
    resolve_reference,
    run_folder,
    run_record,
    say,
)
from p2a_jax.flight import control, disturbance
from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight import rollout as ro
from p2a_jax.flight.disturbance import FlightConfig
from p2a_jax.output import io, plotting
from p2a_jax.runtime import keys, resources
from p2a_jax.runtime.walltime import compile_timed, run_timed
from p2a_jax.tuning import per_flight

#: The randomised conditions' ranges a tuning flight is drawn from, at least FlightConfig's.
TUNING_FLIGHT = FlightConfig()


def tuning_flight(args) -> FlightConfig:
    """The conditions the gains are tuned under: FlightConfig's ranges, widened to cover the start
    offset, mass and mean gust this flight asks for, with its feed-forward lead."""
    offset = float(np.linalg.norm(args.start_offset))
    return dataclasses.replace(
        TUNING_FLIGHT,
        offset=max(TUNING_FLIGHT.offset, offset),
        mass_range=min(0.5, max(TUNING_FLIGHT.mass_range, abs(args.mass_scale - 1.0))),
        wind_mean=max(TUNING_FLIGHT.wind_mean, float(np.max(np.abs(args.gust)))),
        feedforward_lead=args.lead,
    )


def choose_gains(args, course, sampled, inner) -> tuple[object, str, dict]:
    """(gains, where they came from, the summary's tuning record): the given gains as they are,
    or, by default, gains tuned on this reference (tuning.per_flight) and kept only if they hold
    up on held-out conditions."""
    tune = args.gains is None if args.tune is None else args.tune
    if not tune:
        name = args.gains or "tuned"
        source = "preset" if name == "tuned" else ("report" if name == "report" else "given")
        return io.resolve_gains(name), source, {}
    say(f"tune       the gains on {args.ref} (starts: the preset and the report's gains)")
    flight = tuning_flight(args)
    # Tuning flies at its own control period; the flight's samples serve when they match it.
    same = abs(args.dt - flight.dt) < 1e-12
    reference = sampled if same else ro.reference_from_course(course, dt=flight.dt)
    result = per_flight.tune_on_reference(
        reference, keys.seeded(args.seed), flight=flight, inner=inner, progress=say
    )
    record = {
        "gain_tuning_s": result.tuning_s,
        "held_out_rmse_m": result.held_out_rmse(),
        "held_out_crashes": result.held_out_crashes(),
        "gains_kept": result.chosen,
    }
    return result.gains, result.source, record


def run(args) -> int:
    course = io.read_course_csv(resolve_reference(args.ref))
    resources.check_flight(
        int(round(course.duration / args.dt)) + 1,
        logged=True,
        what=f"--dt {args.dt:g} on the {course.duration:g} s reference",
    )
    inner = control.InnerLoopParams.course().estimating(args.estimate_tau)
    sampled = ro.reference_from_course(course, dt=args.dt)
    gains, source, tuning = choose_gains(args, course, sampled, inner)
    reference = ro.lead_feedforward(sampled, args.lead, args.dt)
    config = ro.RolloutConfig(steps=reference.num_samples, dt=args.dt)
    offset = np.asarray(args.start_offset, np.float32)
    init = quad.rest_state(np.asarray(reference.pos)[0] + offset)
    params = quad.QuadParams.tello(mass=args.mass_scale * quad.TELLO_MASS)
    world = ro.open_world(np.concatenate([np.asarray(reference.pos), np.asarray(init.pos)[None]]))
    gusts = FlightConfig()
    wind = disturbance.gust_wind(
        keys.seeded(args.seed),
        config.steps,
        args.dt,
        np.asarray(args.gust, np.float32),
        gusts.wind_sigma if any(args.gust) else 0.0,
        gusts.wind_tau,
    )
    say(
        f"track      {args.ref}: {course.duration:g} s, {config.steps} steps at {args.dt:g} s, "
        f"gains {source}"
    )
    if any(offset) or args.mass_scale != 1.0 or any(args.gust):
        say(
            f"           start offset {fmt_point(offset)} m, mass x{args.mass_scale:g}, gusts "
            f"around {fmt_point(args.gust)} N"
        )
    flight_args = (gains, reference, init, params, world, wind, inner)
    compiled, compile_s = compile_timed(
        ro.make_rollout(config),
        *flight_args,
        compiler_options=ro.compiler_options(),
        cache_as=("track_flight", config),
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
        "start_offset_m": offset.tolist(),
        "mass_scale": args.mass_scale,
        "gust_mean_n": list(args.gust),
        "feedforward_lead_s": args.lead,
        "estimate_tau_s": args.estimate_tau,
        "seed": args.seed,
        "gains": gains.to_dict(),
        "gains_source": source,
        "gains_given": args.gains,
        **tuning,
        "compile_s": compile_s,
        "run_s": run_s,
        **run_record(args),
    }
    log = jax.device_get(log)
    table = np.concatenate(
        [log.times[:, None], log.pos, log.vel, log.quat, log.ref_pos, log.ref_vel], axis=1
    )
    with run_folder(args) as out:
        io.write_json(out / "summary.json", summary)
        io.write_table(out / "flight.csv", FLIGHT_CSV_HEADER, table)
        plotting.plot_tracking(
            log.times,
            log.pos,
            log.vel,
            log.ref_pos,
            log.ref_vel,
            figure(args, out, "tracking"),
            dpi=args.dpi,
            title=f"track {Path(args.ref).name}",
        )
        plotting.plot_flight_3d(
            log.ref_pos, log.pos, figure(args, out, "flight_3d"), times=log.times, dpi=args.dpi
        )
    say(
        f"tracking   RMSE {m.pos_rmse:.3f} m, max {m.max_pos_error:.3f} m, "
        f"velocity RMSE {m.vel_rmse:.3f} m/s, saturated {100 * m.saturated_fraction:.1f}% of steps"
    )
    goal = f"at {m.goal_time:.2f} s" if m.reached_goal else "not reached"
    say(f"goal       {goal}; wrote {args.out}/ (summary.json, flight.csv, 2 figures)")
    if m.diverged:
        say("warning    the flight diverged (vehicle frozen at its last sane state); check gains")
    return 0

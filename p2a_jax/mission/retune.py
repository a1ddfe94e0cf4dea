"""The kept flight's gains tuned on its own spline (tuning.per_flight), before its timing is
refined: the spline is known before the flight, so the gains can be made for it.

    tune   the kept candidate's reference (its trajectory at the control period, the settle
           hover after it) tuned by tuning.tune_on_reference from the kept gains, in the map, under
           the re-flights' disturbance model and the candidate's feed-forward lead; the tuned
           gains replace the kept ones when they hold up on the tuning's held-out conditions and
           the kept candidate flown with them passes the same randomised re-flights and reaches
           the goal no later (better tracking that costs flight time is not kept: the flight
           time is what the mission minimises)

The stage takes the Choice so far and returns a new one (the input's pool is never edited), its
seconds in wall_times["tune"].
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp

from p2a_jax.mission.flights import references
from p2a_jax.mission.improve import adopted, fly_and_accept
from p2a_jax.mission.stages import Choice, FlightSetup
from p2a_jax.tuning.per_flight import tune_on_reference
from p2a_jax.world import geometry
from p2a_jax.world.model import inflate


def tune(setup: FlightSetup, choice: Choice, progress: Callable[[str], None]) -> Choice:
    """The kept flight flown with gains tuned on its own spline, when they pass (module
    docstring); otherwise the same choice. Runs with MissionConfig.tune_gains and a kept flight
    that passed every re-flight."""
    config = setup.config
    if not (config.tune_gains and choice.robust):
        return dataclasses.replace(choice, wall_times={})
    t0 = time.perf_counter()
    trial, candidate = choice.trial, choice.candidate
    # The reference without the lead: the tuning's flights apply it (FlightConfig).
    refs, _ = references([dataclasses.replace(candidate, lead=0.0)], config.dt, config.settle_time)
    reference = jax.tree_util.tree_map(lambda x: x[0], refs)
    # As the re-flights do, a start offset never puts the robot into a block (near one, the
    # offsets shrink to 90% of the start's room).
    start = jnp.asarray(setup.start, jnp.float32)[None]
    room = 0.9 * float(geometry.clearance(start, inflate(setup.flown_in))[0])
    disturbance = config.robust.disturbance
    flight = dataclasses.replace(
        disturbance,
        dt=config.dt,
        feedforward_lead=candidate.lead,
        offset=min(disturbance.offset, max(room, 0.0)),
    )
    progress(
        f"tune       the {trial.gains} gains on the kept {trial.goal_time_s:.2f} s spline, "
        f"{config.tuning.steps} steps x {config.tuning.batch} flights ..."
    )
    result = tune_on_reference(
        reference,
        jax.random.fold_in(jax.random.key(setup.seed), 29),
        world=setup.world,
        flight=flight,
        config=config.tuning,
        starts={trial.gains: choice.gains(setup)},
    )
    rmse = result.held_out_rmse()
    if result.source != "tuned":
        seconds = time.perf_counter() - t0
        progress(
            f"           kept the {trial.gains} gains: the tuned ones did no better on the "
            f"held-out conditions ({_rmse_line(rmse)}; {seconds:.1f} s)"
        )
        return dataclasses.replace(choice, wall_times={"tune": seconds})
    label = f"{trial.gains}, tuned"
    one = setup.with_gains([(label, result.gains)])
    accepted = fly_and_accept(one, [candidate], trial.goal_time_s + 1e-6, choice.hold)
    seconds = time.perf_counter() - t0
    if accepted.best is None:
        progress(
            f"           tuned gains ({_rmse_line(rmse)}) did not pass every re-flight; kept the "
            f"{trial.gains} gains ({seconds:.1f} s)"
        )
        return dataclasses.replace(choice, wall_times={"tune": seconds})
    flown = accepted.pool.trials[accepted.best]
    progress(
        f"           kept the tuned gains: held-out {_rmse_line(rmse)}, {flown.goal_time_s:.2f} s "
        f"to the goal, RMSE {flown.tracking_rmse_m:.3f} m (was {trial.tracking_rmse_m:.3f} m; "
        f"{seconds:.1f} s)"
    )
    return adopted(choice, accepted, {"tune": seconds})


def _rmse_line(rmse: dict) -> str:
    return ", ".join(f"{name} {value:.3f} m" for name, value in rmse.items() if value is not None)

"""The kept flight's gains tuned on its own spline (tuning.per_flight): the spline is known
before the flight, so the gains can be made for it.

    tune        the kept candidate's reference (its trajectory at the control period, the settle
                hover after it) tuned by tuning.tune_on_reference from the kept gains, among
                the blocks within reach of it, under the re-flights' disturbance model and the
                candidate's feed-forward lead; gains that fly the held-out conditions closer
                (PerFlightConfig's acceptance) are kept on the Choice (Choice.tuned); the
                mission runs it beside the refinement (both start from the same Choice) and
                hands them on with `with_tuned`
    fly tuned   after the refinement, the kept candidate flown with those gains: they replace
                the kept ones when it passes the same randomised re-flights and reaches the goal
                no later (better tracking that costs flight time is not kept: the flight time
                is what the mission minimises)

Each stage takes the Choice so far and returns a new one (the input's pool is never edited), its
seconds in wall_times ("tune", "tune_flights").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import numpy as np

from p2a_jax.mission.flights import flight_world, references, start_offset
from p2a_jax.mission.improve import adopted, fly_and_accept
from p2a_jax.mission.stages import Choice, FlightSetup
from p2a_jax.runtime import keys
from p2a_jax.runtime.walltime import Stopwatch
from p2a_jax.tuning.per_flight import tune_on_reference
from p2a_jax.world.model import NEAR_LEAST, near_blocks


def tune(setup: FlightSetup, choice: Choice, progress: Callable[[str], None]) -> Choice:
    """The choice with gains tuned on the kept spline in Choice.tuned when the tuning accepted
    them (module docstring); otherwise the same choice. Runs with MissionConfig.tune_gains and a
    kept flight that passed every re-flight."""
    config = setup.config
    if not (config.tune_gains and choice.robust):
        return dataclasses.replace(choice, wall_times={})
    watch = Stopwatch()
    trial, candidate = choice.trial, choice.candidate
    # The reference without the lead: the tuning's flights apply it (FlightConfig).
    refs, _ = references([dataclasses.replace(candidate, lead=0.0)], config.dt, config.settle_time)
    reference = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], refs)
    progress(
        f"tune       the {trial.gains} gains on the kept {trial.goal_time_s:.2f} s spline, "
        f"{config.tuning.steps} steps x {config.tuning.batch} flights ..."
    )
    result = tune_on_reference(
        reference,
        keys.seeded(setup.seed, 29),
        world=_near(setup.world, reference.pos, config.refine.reach),
        flight=_tuning_flight(setup, candidate.lead),
        config=config.tuning,
        starts={trial.gains: choice.gains(setup)},
    )
    seconds = watch.seconds
    rmse = ", ".join(f"{k} {v:.3f} m" for k, v in result.held_out_rmse().items() if v is not None)
    if result.source != "tuned":
        progress(f"           none better on the held-out conditions ({rmse}; {watch})")
        return dataclasses.replace(choice, wall_times={"tune": seconds})
    label = f"{trial.gains}, tuned"
    progress(f"           tuned gains kept, to fly after the refinement ({rmse}; {watch})")
    return dataclasses.replace(
        choice,
        gain_sets={**choice.gain_sets, label: result.gains},
        tuned=label,
        wall_times={"tune": seconds},
    )


def with_tuned(choice: Choice, tuned: Choice) -> Choice:
    """`choice` (the refinement's) carrying the gains the tune stage made (`tuned`, run from the
    same Choice beside it): Choice.tuned and its gain set, for fly_tuned."""
    if tuned.tuned is None:
        return choice
    sets = {**choice.gain_sets, tuned.tuned: tuned.gain_sets[tuned.tuned]}
    return dataclasses.replace(choice, tuned=tuned.tuned, gain_sets=sets)


def fly_tuned(setup: FlightSetup, choice: Choice, progress: Callable[[str], None]) -> Choice:
    """The kept candidate flown with the tuned gains (Choice.tuned), kept when it passes every
    re-flight and reaches the goal no later; otherwise the same choice. Runs when the tune
    stage made gains and the kept flight does not already fly gains refined from them."""
    if choice.tuned is None or choice.trial.gains.startswith(choice.tuned):
        return dataclasses.replace(choice, wall_times={})
    watch = Stopwatch()
    trial, label = choice.trial, choice.tuned
    one = setup.with_gains([(label, choice.gain_sets[label])])
    accepted = fly_and_accept(one, [choice.candidate], trial.goal_time_s + 1e-6, choice.hold)
    seconds = watch.seconds
    if accepted.best is None:
        progress(
            f"           the tuned gains on the kept {trial.goal_time_s:.2f} s flight: not sooner "
            f"or not safe in every re-flight; kept the {trial.gains} gains ({watch})"
        )
        return dataclasses.replace(choice, wall_times={"tune_flights": seconds})
    flown = accepted.pool.trials[accepted.best]
    progress(
        f"           kept the tuned gains: {flown.goal_time_s:.2f} s to the goal, RMSE "
        f"{flown.tracking_rmse_m:.3f} m (was {trial.tracking_rmse_m:.3f} m; {watch})"
    )
    return adopted(choice, accepted, {"tune_flights": seconds})


def _near(world, points, reach: float):
    """The blocks within `reach` m of the reference's `points` (model.near_blocks; the
    refinement's reach), padded to a power of two of at least model.NEAR_LEAST (few shapes
    compile: small maps share the forest's programs), with a broad phase from
    broadphase.MIN_BLOCKS of them (as flights.flight_world): the tuning's flights meet only
    those, so a map of thousands of blocks tunes at the cost of its neighbourhood. The tuned
    gains are then re-flown in the whole map (`fly_tuned`)."""
    return flight_world(near_blocks(world, points, reach), NEAR_LEAST)


def _tuning_flight(setup: FlightSetup, lead: float):
    """The tuning's FlightConfig: the re-flights' disturbance model at the mission's control
    period and the candidate's lead, its start offsets shrunk near a block as the re-flights'
    are (to 90% of the start's room)."""
    config = setup.config
    disturbance = config.robust.disturbance
    return dataclasses.replace(
        disturbance,
        dt=config.dt,
        feedforward_lead=lead,
        offset=start_offset(setup, disturbance.offset),
    )

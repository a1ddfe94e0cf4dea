"""The robust choice: the fastest safe flight that stays safe when re-flown under randomised
conditions (robust.py), fastest first, a batch of re-flights at a time.

At a goal that cannot be held in the gusts (hovering there alone, from rest, touches a block
under some of the conditions), each re-flight is judged until it settles there
(robust.judged_fraction).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping

import jax
import numpy as np

from p2a_jax.errors import PlanningFailed
from p2a_jax.flight import robust
from p2a_jax.flight import rollout as ro
from p2a_jax.mission.flights import first_twins, start_offset
from p2a_jax.mission.stages import Choice, FlightSetup, Flown, WallTimes
from p2a_jax.runtime import host, keys, trace_cache
from p2a_jax.runtime.walltime import Stopwatch, compile_cached


@dataclasses.dataclass(frozen=True)
class RobustPick:
    """What `robust_choice` found.

    Attributes:
      index: the trial kept (indexing the Flown's trials).
      fractions: {trial index: safe fraction} of every trial re-flown.
      hold: {gain label: the share of hovers at the goal that stayed clear}.
      wall_times: robust (empty with the check off).
    """

    index: int
    fractions: Mapping[int, float]
    hold: Mapping[str, float]
    wall_times: WallTimes


def choose(setup: FlightSetup, flown: Flown, progress: Callable[[str], None]) -> Choice:
    """The robust choice over the first batch of flights: the safe trials, fastest first, each
    distinct flight re-flown once (a speed limit the timing never reached gives the same
    trajectory as a lower one: every robust batch then holds as many different candidates).

    Raises:
      PlanningFailed: no candidate was safe on the nominal vehicle.
    """
    trials, config = flown.pool.trials, setup.config
    order = sorted((i for i, t in enumerate(trials) if t.safe), key=lambda i: trials[i].goal_time_s)
    if not order:
        raise PlanningFailed(
            f"no candidate flew to the goal with {setup.safety:g} m clearance and at most "
            f"{config.max_tracking_error:g} m tracking error; try slower speeds, a larger "
            "--margin or other gains"
        )
    twins = first_twins(order, trials, flown.pool.candidates)
    pick = robust_choice(setup, flown, [i for i in order if twins[i] == i], progress)
    return Choice(
        pool=dataclasses.replace(flown.pool, fractions=dict(pick.fractions)),
        chosen=pick.index,
        hold=pick.hold,
        twins=twins,
        wall_times=pick.wall_times,
    )


def robust_choice(
    setup: FlightSetup,
    flown: Flown,
    order: list[int],
    progress: Callable[[str], None],
    hold: Mapping[str, float] | None = None,
) -> RobustPick:
    """The first trial in `order` (fastest first) whose re-flights under config.robust's
    randomised conditions are all safe (robust.judged_fraction), checked config.robust_candidates
    at a time (one vmapped call each); when none is, the one with the largest safe fraction
    (fastest among equals). With the check off: order[0], nothing re-flown. `hold`: the goal-hold
    shares an earlier call at the same goal measured (the rest are measured here, one hover
    per gain set not in it)."""
    config, trials = setup.config, flown.pool.trials
    rc = config.robust
    if rc.trials == 0:
        return RobustPick(order[0], {}, {}, {})
    rollout_config = ro.RolloutConfig(
        steps=flown.steps,
        dt=config.dt,
        goal_tolerance=rc.goal_tolerance,
        clearance_cap=config.clearance_cap,
    )
    fly = robust.make_trials_evaluator(rollout_config)  # cached per configuration
    world = setup.flown_in
    start = host.device_array(setup.start)
    offset = start_offset(setup, rc.disturbance.offset)
    rc = dataclasses.replace(rc, disturbance=dataclasses.replace(rc.disturbance, offset=offset))
    draws = robust.draw_trials(keys.seeded(setup.seed, 17), rc, flown.steps, config.dt)
    n, chunk = len(flown.refs.pos), config.robust_candidates
    watch = Stopwatch()

    def flown_under(g, c, starts_at, conditions, reference=lambda r: r):
        gains, ref = _take((setup.stacked, flown.refs), (np.asarray(g), np.asarray(c)))
        ref = reference(ref)
        args = (gains, ref, starts_at, conditions, world)
        compiled, _ = compile_cached(
            fly,
            *args,
            compiler_options=ro.compiler_options(),
            label="flight",
            static=("trials", rollout_config),
        )
        return jax.device_get(compiled(*args))

    # Can the goal be held in the gusts at all? Each gain set hovers there from rest under the
    # same conditions (one batch of the same shape: the same compiled flight).
    goal, calm_start = (
        host.device_array(np.asarray(flown.refs.pos)[0, -1]),
        robust.without_offsets(draws),
    )
    labels, hold = setup.labels, dict(hold or {})
    missing = [i for i, label in enumerate(labels) if label not in hold]
    measured = {}
    for lo in range(0, len(missing), chunk):
        g = [missing[(lo + k) % len(missing)] for k in range(chunk)]
        hover = flown_under(g, [0] * chunk, goal, calm_start, robust.hover_references)
        held = robust.safe_fraction(hover, np.full(chunk, rc.hold_s))
        measured.update({labels[i]: float(f) for i, f in zip(g, held, strict=True)})
    hold.update(measured)
    for label, f in measured.items():
        if f < 1.0:
            progress(
                f"robust     the goal cannot be held in the gusts with the {label} gains: hovering "
                f"there touches a block in {round((1 - f) * rc.trials)}/{rc.trials} trials; their "
                "re-flights are judged until they settle at the goal"
            )

    fractions = {}
    for lo in range(0, len(order), chunk):
        batch = order[lo : lo + chunk]
        batch = batch + [batch[-1]] * (chunk - len(batch))  # one shape: one compile
        metrics = flown_under(
            [i // n for i in batch], [trials[i].candidate for i in batch], start, draws
        )
        safe = robust.judged_fraction(
            metrics,
            [trials[i].duration_s for i in batch],
            rc.hold_s,
            [hold[trials[i].gains] == 1.0 for i in batch],
        )
        fractions.update({i: float(f) for i, f in zip(batch, safe, strict=True)})
        if any(fractions[i] == 1.0 for i in batch):
            break
    seconds = watch.seconds
    best = max(fractions, key=lambda i: (fractions[i], -trials[i].goal_time_s))
    progress(
        f"robust     {len(fractions)} candidate(s) re-flown x {rc.trials} randomised conditions; "
        f"kept {trials[best].goal_time_s:.2f} s, {fractions[best]:.0%} safe"
        + ("" if fractions[best] == 1.0 else " (NOT robust: no candidate passed every trial)")
        + f" ({watch})"
    )
    return RobustPick(best, fractions, hold, {"robust": seconds})


@trace_cache.kept
def _take(trees, indices):
    """Each pytree of `trees` at its own leading-axis `indices`, in one program."""
    pairs = zip(trees, indices, strict=True)
    return tuple(jax.tree_util.tree_map(lambda x, i=i: x[i], t) for t, i in pairs)

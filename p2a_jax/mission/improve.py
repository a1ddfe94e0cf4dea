"""Improving the kept flight (optimal timing, when it passed every randomised re-flight):

    stretch  the fastest that failed a re-flight, flown slower in steps up to the kept one's time
             (the same certified curve); the first of those safe in all, if any, is kept instead
    twins    the re-flights' safe fractions given to the twins of the flights re-flown
    refine   the kept one's durations and gains refined jointly through the closed loop
             (closed_loop.refine), kept when a refined timing passes the same re-flights

Each stage takes the Choice so far and returns a new one (a new pool when it adds flights; the
input's pool is never edited), its own seconds in wall_times.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping

from p2a_jax.mission import closed_loop
from p2a_jax.mission.choice import robust_choice
from p2a_jax.mission.flights import fly_candidates
from p2a_jax.mission.stages import CandidatePool, Choice, FlightSetup, quiet
from p2a_jax.runtime import keys
from p2a_jax.runtime.walltime import Stopwatch
from p2a_jax.trajectory import spline


@dataclasses.dataclass(frozen=True)
class Accepted:
    """What `fly_and_accept` found.

    Attributes:
      pool: the new candidates, their trials and the safe fractions of those re-flown.
      best: index into pool.trials of the fastest passing every re-flight, or None.
      sooner: how many were safe and sooner than the flight to beat.
      hold: the goal-hold shares, those of gain sets new to the re-flights added.
      gain_sets: {label: gains} of every gain set flown.
    """

    pool: CandidatePool
    best: int | None
    sooner: int
    hold: Mapping[str, float] = dataclasses.field(default_factory=dict)
    gain_sets: Mapping[str, object] = dataclasses.field(default_factory=dict)


def fly_and_accept(
    setup: FlightSetup,
    new,
    before_s: float,
    hold: Mapping[str, float],
    flies: Callable = lambda k, trial: True,
) -> Accepted:
    """Candidates `new` flown with every gain set of `setup` as the candidates are flown
    (flights.fly_candidates), then those safe that reach the goal sooner than `before_s` s (and
    that `flies(index, trial)` keeps) re-flown under the acceptance trials, fastest first
    (choice.robust_choice, the goal-hold shares `hold` reused)."""
    flown = fly_candidates(setup, new, quiet)
    trials = flown.pool.trials
    order = sorted(
        (k for k, t in enumerate(trials) if t.safe and t.goal_time_s < before_s and flies(k, t)),
        key=lambda k: trials[k].goal_time_s,
    )
    flown_gains = dict(setup.gain_sets)
    if not order:
        return Accepted(flown.pool, None, 0, dict(hold), flown_gains)
    pick = robust_choice(setup, flown, order, quiet, hold)
    best = pick.index if pick.fractions[pick.index] == 1.0 else None
    pool = dataclasses.replace(flown.pool, fractions=pick.fractions)
    return Accepted(pool, best, len(order), {**hold, **pick.hold}, flown_gains)


def stretch(setup: FlightSetup, choice: Choice, progress: Callable[[str], None]) -> Choice:
    """The fastest safe candidates that failed the randomised re-flights (faster than the kept
    one), robust_candidates // stretches of them, each flown config.stretches times slower in
    even geometric steps up to the kept flight's goal time (spline.scale_time: the same certified
    curve, every acceleration lower), with its own gains: nominal flights first, then the same
    re-flights as the robust choice (its goal-hold shares reused). The fastest that passes them
    all and reaches the goal sooner than the kept one is kept instead (a new pool with the
    stretched flights added); otherwise the same choice. Runs with optimal timing, stretches on
    and a kept flight that passed every re-flight."""
    config, pool = setup.config, choice.pool
    if not (config.timing == "optimal" and config.stretches and choice.robust):
        return dataclasses.replace(choice, wall_times={})
    kept, m, trials = choice.trial, config.stretches, pool.trials
    failed = sorted(
        (
            i
            for i, f in pool.fractions.items()
            if f < 1.0 and trials[i].goal_time_s < kept.goal_time_s
        ),
        key=lambda i: trials[i].goal_time_s,
    )[: max(config.robust_candidates // m, 1)]
    if not failed:
        return dataclasses.replace(choice, wall_times={})
    watch = Stopwatch()
    new, labels = [], []
    for i in failed:
        c, ratio = pool.candidates[trials[i].candidate], kept.goal_time_s / trials[i].goal_time_s
        for j in range(1, m + 1):
            f = ratio ** (j / (m + 1))
            new.append(
                dataclasses.replace(
                    c, trajectory=spline.scale_time(c.trajectory, f), stretch=c.stretch * f
                )
            )
            labels.append(trials[i].gains)
    n = len(new)
    accepted = fly_and_accept(
        setup,
        new,
        kept.goal_time_s,
        choice.hold,
        lambda k, t: t.gains == labels[k % n],  # each stretch with its source's gains
    )
    seconds = watch.seconds
    best = accepted.best
    if best is None:
        progress(
            f"stretch    {len(failed)} faster candidate(s) failing a re-flight, each {m} times "
            f"slower up to {kept.goal_time_s:.2f} s: none passing every trial ({watch})"
        )
        return dataclasses.replace(choice, wall_times={"stretch": seconds})
    progress(
        f"stretch    kept {accepted.pool.trials[best].goal_time_s:.2f} s (from "
        f"{kept.goal_time_s:.2f} s): the {trials[failed[best % n // m]].goal_time_s:.2f} s "
        f"candidate's curve flown {new[best % n].stretch:.3f}x slower, "
        f"{accepted.pool.fractions[best]:.0%} safe ({watch})"
    )
    return adopted(choice, accepted, {"stretch": seconds})


def with_twins(choice: Choice) -> Choice:
    """The choice with each twin of a re-flown trial given its safe fraction (flights.first_twins:
    the same gains on the same trajectory)."""
    fractions = choice.pool.fractions
    extra = {i: fractions[t] for i, t in choice.twins.items() if t != i and t in fractions}
    return dataclasses.replace(choice, pool=choice.pool.with_fractions(extra), wall_times={})


def refine(setup: FlightSetup, choice: Choice, progress: Callable[[str], None]) -> Choice:
    """The kept flight's timing refined through the closed loop (closed_loop.refine, from its own
    key: every threshold's searches in one call, iterates that repeat across them offered once),
    then flown one clearance threshold at a time, boldest first: each threshold's certified
    curves are flown as the candidates were, each with its own gains (the kept flight's for a
    durations-only search, its refined ones for a joint search: closed_loop.searches, which
    starts from the kept ones; the tune stage runs beside this one), and
    re-flown under the same trials (choice.robust_choice, the robust choice's goal-hold shares
    reused); the fastest that passes them all and reaches the goal sooner is kept (a new pool
    with its flights added). The next threshold is tried only when none passes. Runs with
    optimal timing, MissionConfig.refine enabled and a kept flight that passed every
    re-flight."""
    config = setup.config
    if not (config.timing == "optimal" and config.refine.enabled and choice.robust):
        return dataclasses.replace(choice, wall_times={})
    watch = Stopwatch()
    trial, rc, base = choice.trial, config.refine, choice.candidate
    gains = choice.gains(setup)
    ladder = ", ".join(f"{c:g}" for c in rc.clearances)
    what = "timing and gains" if rc.gains else "timing"
    progress(
        f"refine     the kept {trial.goal_time_s:.2f} s {what} refined through the closed loop: "
        f"clearance {ladder} m x {rc.conditions} flights x {rc.steps} steps ..."
    )
    problem = closed_loop.RefineProblem(
        trajectory=base.trajectory,
        waypoints=base.waypoints,
        gains=gains,
        start=setup.start,
        world=setup.world,
        margin=setup.margin,
        key=keys.seeded(setup.seed, 23),
        method=setup.kind,
        dt=config.dt,
        lead=base.lead,
        disturbance=config.robust.disturbance,
    )
    # Every threshold's searches run in one vmapped call (one serial chain of Adam steps for the
    # whole ladder); their picks are flown one threshold at a time, boldest first.
    t1 = time.perf_counter()
    every = closed_loop.refine(problem, rc)
    optimise_s = time.perf_counter() - t1
    offered, faster = 0, 0
    for clearance in rc.clearances:
        refined = [r for r in every if r.clearance == clearance]
        if not refined:  # none faster and certified, or all repeats of a bolder threshold's
            continue
        offered += len(refined)
        accepted = _fly_refined(setup, choice, refined, offered)
        faster += accepted.sooner
        if accepted.best is None:
            continue
        seconds = {"refine_optimise": optimise_s, "refine": watch.seconds}
        progress(
            f"           kept {accepted.pool.trials[accepted.best].goal_time_s:.2f} s (from "
            f"{trial.goal_time_s:.2f} s), refined for {clearance:g} m clearance, "
            f"{accepted.pool.fractions[accepted.best]:.0%} safe ({watch})"
        )
        return adopted(choice, accepted, seconds)
    seconds = {"refine_optimise": optimise_s, "refine": watch.seconds}
    if not offered:
        progress(f"           no refined timing was faster and certified free ({watch})")
    else:
        progress(
            f"           {offered} refined timing(s), {faster} faster and safe, none passing "
            f"every trial; kept {trial.goal_time_s:.2f} s ({watch})"
        )
    return dataclasses.replace(choice, wall_times=seconds)


def _fly_refined(setup: FlightSetup, choice: Choice, refined, count: int) -> Accepted:
    """The refined timings, each flown with its own gains: the kept ones for a durations-only
    search's, its refined gains for a joint search's (labelled "<start label>, refined <i>", the
    start the tuned gains when there are some, i counting every iterate tried so far); accepted
    as fly_and_accept does."""
    trial, base = choice.trial, choice.candidate
    new = [
        dataclasses.replace(base, trajectory=r.trajectory, refined_clearance=r.clearance)
        for r in refined
    ]
    first, origin = count - len(refined) + 1, choice.tuned or trial.gains
    labels = [
        f"{origin}, refined {first + i}" if r.joint else trial.gains for i, r in enumerate(refined)
    ]
    sets = {trial.gains: choice.gains(setup)}
    sets.update({label: r.gains for label, r in zip(labels, refined, strict=True) if r.joint})
    each = setup.with_gains(sets.items())
    n = len(new)
    return fly_and_accept(
        each, new, trial.goal_time_s, choice.hold, lambda k, t: t.gains == labels[k % n]
    )


def adopted(choice: Choice, accepted: Accepted, wall_times) -> Choice:
    """`choice` keeping accepted's best flight: a new pool with accepted's flights appended, the
    gain sets they flew and their goal-hold shares known."""
    pool, chosen = choice.pool.adopt(accepted.pool, accepted.best)
    return dataclasses.replace(
        choice,
        pool=pool,
        chosen=chosen,
        wall_times=wall_times,
        hold={**choice.hold, **accepted.hold},
        gain_sets={**choice.gain_sets, **accepted.gain_sets},
    )

"""Gains tuned on the reference that is about to be flown.

A reference is known before its flight, so its gains can be tuned on it: Adam on the log-gains
(every row of the preset's schedule) through the closed-loop rollout of this reference, under a
batch of randomised conditions (start offset, mass and thrust, gusts: flight.disturbance), with
the tuning objective (tracking error, saturation, lost clearance, a gain margin, and a hinge that
asks every flight to beat the report's gains; ObjectiveConfig). The search starts from the
preset and from the report's gains (`optimise`, one run per start, the best validated iterate
kept), then every candidate, the two starts included, is flown under held-out conditions drawn
from another key. The tuned gains are accepted only if they crash on no more held-out flights
and their mean held-out RMSE and their tail RMSE (the mean over the worst quarter of the
held-out flights) are no higher than the preset's and the report's (a gain set that tracks
better on average but loses badly in a few conditions is not robust; the tail mean sees that
without hanging the decision on the single worst draw); otherwise the better of those two is
kept.

    tune_on_reference(reference, key, world=None) -> PerFlightResult
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.flight import control
from p2a_jax.flight.config import FlightConfig
from p2a_jax.flight.disturbance import draw_conditions
from p2a_jax.flight.gains import GainSchedule
from p2a_jax.flight.reference import Reference
from p2a_jax.runtime import keys
from p2a_jax.tuning.config import ObjectiveConfig, OptimiserConfig, PerFlightConfig
from p2a_jax.tuning.flight import evaluate_gains
from p2a_jax.tuning.optimiser import optimise
from p2a_jax.tuning.references import ScenarioSet, make_scenario, stack_scenarios
from p2a_jax.world.model import World, pow2_bucket


@dataclasses.dataclass(frozen=True)
class GainCandidate:
    """One gain set judged on the held-out conditions.

    Attributes:
      name: a start's name ("preset", "report"), or "tuned from " and the start's name.
      gains: Gains or GainSchedule.
      held_out_rmse: m, mean position RMSE over the held-out flights (a crashed flight counts
        with the error it froze at).
      tail_rmse: m, the mean RMSE of the worst quarter of the held-out flights (CVaR at 25%).
      crashes: how many held-out flights diverged or collided.
      steps_run: Adam steps the search ran (0 for the starts themselves).
    """

    name: str
    gains: object
    held_out_rmse: float
    tail_rmse: float
    crashes: int
    steps_run: int = 0

    def beats(self, other: GainCandidate, improvement: float = 0.0) -> bool:
        """As few crashes, a tail RMSE as low, and a mean RMSE below (1 - improvement) times
        `other`'s (strictly: a search that found nothing better returns its start, which ties)."""
        return (
            self.crashes <= other.crashes
            and self.held_out_rmse < (1.0 - improvement) * other.held_out_rmse
            and self.tail_rmse <= other.tail_rmse
        )


@dataclasses.dataclass(frozen=True)
class PerFlightResult:
    """What `tune_on_reference` returns (host-side numbers).

    Attributes:
      gains: the gains to fly.
      source: "tuned", or the name of the start kept as it is ("preset", "report").
      chosen: the name of the kept candidate.
      candidates: every candidate judged, starts first.
      tuning_s: s, wall time of the whole call (compiles included).
    """

    gains: object
    source: str
    chosen: str
    candidates: tuple[GainCandidate, ...]
    tuning_s: float

    def held_out_rmse(self) -> dict[str, float]:
        """Candidate name -> mean held-out RMSE, m (None where it is not finite)."""
        return {
            c.name: (c.held_out_rmse if math.isfinite(c.held_out_rmse) else None)
            for c in self.candidates
        }

    def held_out_crashes(self) -> dict[str, int]:
        """Candidate name -> held-out flights that diverged or collided."""
        return {c.name: c.crashes for c in self.candidates}


def default_starts() -> dict[str, object]:
    """The search's starts: the shipped preset and the report's hand-set gains."""
    return {"preset": control.Gains.tuned(), "report": control.Gains.report()}


def shaped_like(gains, like):
    """`gains` as a schedule shaped like the schedule `like` (so every start shares one compiled
    search): a schedule as it is, plain gains in every row (which flies as those gains)."""
    if isinstance(gains, GainSchedule) or not isinstance(like, GainSchedule):
        return gains
    rows = jax.tree_util.tree_map(
        lambda r, g: np.broadcast_to(np.asarray(g, np.float32), np.shape(r)),
        like.rows,
        gains,
    )
    return dataclasses.replace(like, rows=rows)


def _scenario_set(reference: Reference, world: World | None, window: int) -> ScenarioSet:
    """The reference as a one-scenario set, padded (holding its end, weight 0) to a power of two
    windows: flown through the window holding its last sample (ObjectiveConfig.skip_padding),
    so references of 5 to 8 windows, say, share one compiled search."""
    windows = pow2_bucket(math.ceil(reference.num_samples / window))
    return stack_scenarios([("reference", make_scenario(reference, world))], window * windows)


def _judge(name, gains, scenarios, conditions, flight, objective, inner, steps_run=0):
    stats = evaluate_gains(gains, scenarios, conditions, flight, objective, inner)
    rmse = np.asarray(stats.pos_rmse, np.float64).ravel()
    rmse = np.where(np.isfinite(rmse), rmse, np.inf)
    crashes = int(np.sum(stats.crashed) + np.sum(~np.isfinite(rmse)))
    return GainCandidate(name, gains, float(rmse.mean()), tail_mean(rmse), crashes, steps_run)


def tail_mean(values: np.ndarray, share: float = 0.25) -> float:
    """The mean of the largest `share` of `values` (at least one)."""
    count = max(1, math.ceil(share * values.size))
    return float(np.sort(values)[-count:].mean())


def accept(
    starts: list[GainCandidate], tuned: list[GainCandidate], improvement: float = 0.0
) -> GainCandidate:
    """The kept candidate: the best tuned one (fewest crashes, then the lowest mean RMSE) if it
    beats every start (`GainCandidate.beats`: no more crashes, no worse a tail, a mean lower by
    more than the share `improvement`); otherwise the best start by the same order. A tie keeps
    the start: those gains are not new ones."""
    order = lambda c: (c.crashes, c.held_out_rmse)  # noqa: E731
    best_start = min(starts, key=order)
    if tuned:
        best = min(tuned, key=order)
        if all(best.beats(c, improvement) for c in starts):
            return best
    return best_start


def tune_on_reference(
    reference: Reference,
    key,
    world: World | None = None,
    flight: FlightConfig = FlightConfig(),
    config: PerFlightConfig = PerFlightConfig(),
    inner=None,
    starts: dict[str, object] | None = None,
    progress: Callable[[str], None] = lambda _: None,
) -> PerFlightResult:
    """Tune the gains on `reference` itself and keep them only if they hold up on held-out
    conditions (the module docstring has the method).

    Args:
      reference: the reference to fly, sampled at flight.dt (Reference of (T, 3) pos m, vel
        m/s, acc m/s^2 and (T,) yaw rad; the feed-forward lead is applied by the flights).
      key: PRNG key of the search and, folded, of the held-out conditions.
      world: the obstacle world (not inflated) for the clearance penalty and the crash rule;
        None: open space around the reference.
      flight: the randomised conditions (ranges), control period and lead.
      config: the search and the acceptance test.
      inner: control.InnerLoopParams the flights fly with (default InnerLoopParams.default()).
      starts: name -> Gains or GainSchedule, where the search starts and what the tuned gains
        must beat (default_starts(): the preset and the report's gains).
      progress: called with one line per start and one for the choice.

    Returns:
      PerFlightResult; `gains` a GainSchedule shaped like the preset, or the preset / the
      report's gains as they are.
    """
    t0 = time.perf_counter()
    scenarios = _scenario_set(reference, world, config.window)
    steps = scenarios.num_samples
    objective = ObjectiveConfig(horizon=steps, window=min(config.window, steps), skip_padding=True)
    optimiser = OptimiserConfig(
        steps=config.steps,
        learning_rate=config.learning_rate,
        batch=config.batch,
        val_every=config.val_every,
        patience=config.patience,
        val_conditions=config.val_conditions,
        rollback=2.0,
    )
    search_key, held_key = keys.parts(key)
    held_out = draw_conditions(held_key, flight, (1, config.held_out), steps)
    starts = default_starts() if starts is None else starts
    if not starts:
        raise InputError("per-flight tuning: no start given")
    like = next((g for g in starts.values() if isinstance(g, GainSchedule)), None)

    def judge(name, gains, steps_run=0):
        return _judge(name, gains, scenarios, held_out, flight, objective, inner, steps_run)

    # Shaped alike, every candidate is judged by one compiled evaluation.
    judged_starts = [judge(name, shaped_like(gains, like)) for name, gains in starts.items()]
    tuned = []
    for index, (name, gains) in enumerate(starts.items()):
        result = optimise(
            scenarios,
            shaped_like(gains, like),
            keys.fold_in(search_key, index),
            flight,
            objective,
            optimiser,
            inner=inner,
        )
        tuned.append(judge(f"tuned from {name}", result.gains, result.steps_run))
        progress(
            f"tune       from the {name}: {result.steps_run} steps, held-out RMSE "
            f"{tuned[-1].held_out_rmse:.3f} m"
        )
    kept = accept(judged_starts, tuned, config.min_improvement)
    source = kept.name if kept.name in starts else "tuned"
    starts_line = ", ".join(f"{c.name} {c.held_out_rmse:.3f} m" for c in judged_starts)
    progress(f"gains      {kept.name} kept ({starts_line} on the held-out conditions)")
    candidates = tuple(judged_starts + tuned)
    gains = starts[kept.name] if kept.name in starts else kept.gains
    return PerFlightResult(gains, source, kept.name, candidates, time.perf_counter() - t0)

"""What the mission's stages pass on (host side, frozen): each stage is a function from these to
the next, returns what it changes anew (a CandidatePool is never edited) and the wall-clock
seconds it took in its own `wall_times` ({stage: s}, compile apart from run), from which `fly`
builds the mission's record.

    Problem --plan--> Planned --candidates--> Timed
    FlightSetup + Timed's pool --fly candidates--> Flown --robust choice--> Choice
    Choice --stretch--> Choice --twins--> Choice --(tune | refine)--> Choice
        --fly tuned--> Choice --final flight--> FinalFlight

tune and refine both start from the twins' Choice and run at the same time (`concurrently`): each
is a serial chain of small compiled steps that keeps one core busy, so on a machine with two or
more cores the pair takes about as long as the longer one.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from p2a_jax import planning
from p2a_jax.flight import rollout as ro
from p2a_jax.flight.control import Gains, GainSchedule
from p2a_jax.mission.config import MissionConfig
from p2a_jax.mission.results import Candidate, SpeedTrial
from p2a_jax.world.model import World

#: {stage: wall-clock seconds}
WallTimes = Mapping[str, float]


def quiet(_: str) -> None:
    """A progress callback that says nothing."""


def no_steps(stage: str, done: int, total: int) -> None:
    """An on_step callback that says nothing."""


def concurrently(stages, progress: Callable[[str], None]) -> tuple[list, float]:
    """Run `stages` (each a function of a progress callback) in threads of their own (XLA runs
    a compiled call without holding the GIL), each one's progress lines held back and passed on
    in `stages`' order as soon as that stage and every one before it have ended, so they read as
    if run one after the other.

    Returns:
      (results in `stages`' order, wall-clock seconds of the whole). The first exception raised
      by a stage (in `stages`' order) is raised again once all have ended.
    """
    t0 = time.perf_counter()
    lines = [[] for _ in stages]
    with concurrent.futures.ThreadPoolExecutor(max_workers=len(stages)) as pool:
        futures = [
            pool.submit(stage, held.append) for stage, held in zip(stages, lines, strict=True)
        ]
        for future, held in zip(futures, lines, strict=True):
            concurrent.futures.wait([future])
            for line in held:
                progress(line)
        results = [future.result() for future in futures]
    return results, time.perf_counter() - t0


@dataclasses.dataclass(frozen=True)
class Problem:
    """One mission's validated inputs.

    Attributes:
      world: the map (not inflated); map_name: its file, or "<world>".
      start, goal: (3,) m, float64.
      seed: planner seed (the re-flights' and the refinement's keys fold it in).
      gains: fly's gains (Gains or GainSchedule).
      config: MissionConfig.
      kind: the spline method, "cubic" or "min_snap".
      leads: s, the distinct feed-forward leads every candidate is flown with.
    """

    world: World
    map_name: str
    start: np.ndarray
    goal: np.ndarray
    seed: int
    gains: Gains | GainSchedule
    config: MissionConfig
    kind: str
    leads: tuple[float, ...]


@dataclasses.dataclass(frozen=True)
class Planned:
    """The planning stage's result.

    Attributes:
      plan: planning.Solution between the real start and goal.
      margin: m, the spline's margin (what the candidates are certified at).
      plan_margin: m, the clearance the whole path keeps (the end points' room at most).
      planner_margin: m, the margin the planner kept (between approach points when they were
        used).
      first_margin: m, the planner margin of the first try (MissionConfig.margin +
        path_clearance): a path planned at less passed a narrow passage.
      wall_times: plan_compile, plan.
    """

    plan: planning.Solution
    margin: float
    plan_margin: float
    planner_margin: float
    first_margin: float
    wall_times: WallTimes


@dataclasses.dataclass(frozen=True)
class CandidatePool:
    """The candidates and what is known of them so far; never edited: `adopt` returns a new one.

    Attributes:
      candidates: the timed trajectories (Candidate).
      trials: each candidate flown with each gain set (SpeedTrial, indexing `candidates`).
      fractions: {trial index: the share of its randomised re-flights that were safe}.
    """

    candidates: tuple[Candidate, ...]
    trials: tuple[SpeedTrial, ...] = ()
    fractions: Mapping[int, float] = dataclasses.field(default_factory=dict)

    def adopt(self, other: CandidatePool, best: int) -> tuple[CandidatePool, int]:
        """This pool with `other`'s candidates, trials (their candidate indexes moved past
        ours) and fractions (their trial indexes moved past ours) appended, and the index
        other's trial `best` has in it."""
        offset_c, offset_t = len(self.candidates), len(self.trials)
        moved = (dataclasses.replace(t, candidate=t.candidate + offset_c) for t in other.trials)
        pool = CandidatePool(
            candidates=self.candidates + other.candidates,
            trials=self.trials + tuple(moved),
            fractions={**self.fractions, **{i + offset_t: f for i, f in other.fractions.items()}},
        )
        return pool, best + offset_t

    def with_fractions(self, extra: Mapping[int, float]) -> CandidatePool:
        """This pool with the fractions `extra` added."""
        return dataclasses.replace(self, fractions={**self.fractions, **extra})


@dataclasses.dataclass(frozen=True)
class Timed:
    """The candidates stage's result: a pool of candidates (no trials yet), every candidate at
    every feed-forward lead; wall_times: timing."""

    pool: CandidatePool
    wall_times: WallTimes


@dataclasses.dataclass(frozen=True)
class FlightSetup:
    """What every flight of one mission shares.

    Attributes:
      world: the map (the obstacles the refinement measures and certifies against).
      flown_in: the World the flights are checked in (flights.flight_world of `world`).
      start: (3,) m.
      seed: the mission's seed.
      gain_sets: (label, gains) flown, "given" (fly's) first, then "report" where flown.
      stacked: rollout.stack_gains of those gains (a leading axis per set).
      margin: m, the spline's margin; plan_margin: m, the path's clearance.
      kind: the spline method, "cubic" or "min_snap".
      config: MissionConfig.
    """

    world: World
    flown_in: World
    start: np.ndarray
    seed: int
    gain_sets: tuple[tuple[str, Any], ...]
    stacked: Any
    margin: float
    plan_margin: float
    kind: str
    config: MissionConfig

    @property
    def labels(self) -> list[str]:
        return [label for label, _ in self.gain_sets]

    def gains(self, label: str):
        """The gains flown under `label`."""
        return dict(self.gain_sets)[label]

    @property
    def safety(self) -> float:
        """m, the least clearance a safe flight keeps (MissionConfig.safety_clearance, at most
        half the path's clearance)."""
        return min(self.config.safety_clearance, 0.5 * self.plan_margin)

    def with_gains(self, gain_sets) -> FlightSetup:
        """This setup flying only `gain_sets` ((label, gains) pairs)."""
        sets = tuple(gain_sets)
        return dataclasses.replace(
            self, gain_sets=sets, stacked=ro.stack_gains([g for _, g in sets])
        )


@dataclasses.dataclass(frozen=True)
class Flown:
    """Candidates flown with every gain set of a FlightSetup, nominal vehicle.

    Attributes:
      pool: the candidates with their trials (gain-set-major, candidate-major within each gain
        set: (G * C,)), no fractions.
      refs: rollout.Reference, the candidates' references (leading axis C).
      steps: control steps each flight was flown.
      wall_times: candidates_compile, candidates.
    """

    pool: CandidatePool
    refs: ro.Reference
    steps: int
    wall_times: WallTimes


@dataclasses.dataclass(frozen=True)
class Choice:
    """The flight kept so far.

    Attributes:
      pool: every candidate, trial and re-flight's safe fraction so far.
      chosen: index into pool.trials of the flight kept.
      hold: {gain label: the share of the randomised conditions under which a hover at the goal
        stayed clear} (empty when the robust check is off).
      twins: {trial index: the first trial flying the same gains on the same trajectory} over
        the safe trials of the first batch (flights.first_twins).
      wall_times: the seconds of the stage that returned it (robust, stretch, tune,
        refine_optimise and refine; empty for a stage that did not run).
      gain_sets: {label: gains} of the gain sets later stages made (tuned on the kept spline,
        refined with its timing), beside the FlightSetup's.
      tuned: the label in gain_sets of the gains the tune stage made for the kept spline (the
        joint refinement's start; flown on the kept candidate after it), or None.
    """

    pool: CandidatePool
    chosen: int
    hold: Mapping[str, float]
    twins: Mapping[int, int]
    wall_times: WallTimes
    gain_sets: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    tuned: str | None = None

    def gains(self, setup: FlightSetup, label: str | None = None):
        """The gains flown under `label` (default the kept flight's): a stage's, else setup's."""
        label = self.trial.gains if label is None else label
        return self.gain_sets[label] if label in self.gain_sets else setup.gains(label)

    @property
    def trial(self) -> SpeedTrial:
        return self.pool.trials[self.chosen]

    @property
    def candidate(self) -> Candidate:
        return self.pool.candidates[self.trial.candidate]

    @property
    def robust(self) -> bool:
        """Whether the kept flight passed every randomised re-flight."""
        return self.pool.fractions.get(self.chosen) == 1


@dataclasses.dataclass(frozen=True)
class FinalFlight:
    """The kept flight flown with the full log, and its verification.

    Attributes:
      log: rollout.FlightLog (numpy); metrics: rollout.FlightMetrics (numpy).
      verified: the host re-check of the flown cuboid (verify.verify_flight).
      wall_times: flight_compile, flight.
    """

    log: ro.FlightLog
    metrics: ro.FlightMetrics
    verified: bool
    wall_times: WallTimes

"""The mission's settings: what `fly` plans, times, flies and keeps (MissionConfig), the
closed-loop refinement's (RefineConfig), and the trajectory kinds and timing strategies it
knows. No JAX: the command line reads these defaults before JAX loads."""

from __future__ import annotations

import dataclasses

from p2a_jax.errors import InputError
from p2a_jax.flight.config import RobustConfig
from p2a_jax.tuning.config import PerFlightConfig
from p2a_jax.world.constants import PLANNING_MARGIN

#: --trajectory's names -> spline.FITTERS' methods.
TRAJECTORIES = {"cubic": "cubic", "min-snap": "min_snap", "min_snap": "min_snap"}
#: The timing strategies: optimised per-segment durations, or the report's proportional timing.
TIMINGS = ("optimal", "report")


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Settings of the closed-loop refinement (static: a change recompiles).

    Attributes:
      enabled: refine the mission's kept flight (`p2a fly --no-refine` turns it off: it
        is the longest stage of a warm `p2a fly` on the default forest: docs/results.md).
      steps: Adam steps.
      learning_rate: Adam's step in log-duration units.
      conditions: C, flights per objective evaluation (the first nominal).
      tracking_tolerance: m, e_tol, position error beyond which the penalty starts.
      clearances: m, the ladder of c_min, robot-cuboid clearance below which the penalty starts:
        one optimisation each (`closed_loop.refine` runs them in one vmapped call; the mission
        climbs the ladder one threshold at a time, boldest first, and stops at the first whose
        durations pass its acceptance).
      clearance_weight: w_clear, the clearance term's weight against the tracking term.
      weight_start, weight_end: the penalty weight w_k at the first and last step (geometric).
      max_speedup: a segment may become at most this many times shorter.
      max_slowdown: or at most this many times longer.
      hold_s: s, flown past the start's duration, at the goal (its hover counts too).
      backoffs: besides each threshold's fastest feasible iterate, offer those a fraction f of
        the way back to the start's total (`closed_loop.picks`).
      reach: m, the penalty measures the blocks within this of the start's reference only.
      feasible_penalty: an iterate counts as feasible on the training flights when its P is at
        most this or the start's (`closed_loop.picks`).
      patience: once some search has found a faster feasible iterate (what `closed_loop.picks`
        could offer), stop when none has found a faster one for this many Adam steps (0: run every
        step). The penalty weight only grows, so a search whose iterates have been slower or
        infeasible that long seldom comes back below its best; before anything is on offer every
        step runs.
      gains: besides each threshold's durations-only search, run one that refines the flights'
        gains jointly with the durations (its iterates offered with their own gains).
      gain_learning_rate: Adam's step in log-gain units.
      gain_range: every gain stays within this factor of its start (either way).
      mode: "forward" (forward-mode: one flight carries a tangent per segment) or "reverse"
        (reverse mode through the flight).
      remat_steps: reverse mode keeps every step's intermediates for flights of up to this many
        steps (faster; memory grows with steps x conditions x thresholds), and recomputes them in
        the backward pass for longer ones.
    """

    enabled: bool = True
    steps: int = 30
    learning_rate: float = 0.04
    conditions: int = 6
    tracking_tolerance: float = 0.25
    clearances: tuple[float, ...] = (0.05, 0.2)
    clearance_weight: float = 30.0
    weight_start: float = 3.0
    weight_end: float = 300.0
    max_speedup: float = 1.25
    max_slowdown: float = 1.6
    hold_s: float = 1.0
    backoffs: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8)
    reach: float = 2.0
    mode: str = "reverse"
    remat_steps: int = 8192
    feasible_penalty: float = 1e-4
    patience: int = 6
    gains: bool = True
    gain_learning_rate: float = 0.02
    gain_range: float = 1.5

    def __post_init__(self):
        if self.steps < 1 or self.conditions < 1 or not self.clearances:
            raise InputError("refine: steps, conditions and clearances must be >= 1")
        if self.patience < 0:
            raise InputError("refine: patience must be >= 0")
        if not (self.learning_rate > 0 and 0 < self.weight_start <= self.weight_end):
            raise InputError("refine: learning_rate and the penalty weights must be positive")
        if not (self.max_speedup >= 1 and self.max_slowdown >= 1):
            raise InputError("refine: max_speedup and max_slowdown must be >= 1")
        if self.mode not in ("forward", "reverse"):
            raise InputError(f"refine: mode {self.mode!r}; use 'forward' or 'reverse'")
        if not (self.tracking_tolerance >= 0 and self.clearance_weight >= 0 and self.hold_s >= 0):
            raise InputError("refine: tolerance, clearance_weight and hold_s must be >= 0")
        if not all(0 < f < 1 for f in self.backoffs):
            raise InputError("refine: every back-off fraction must be in (0, 1)")
        if not (self.gain_learning_rate > 0 and self.gain_range >= 1):
            raise InputError("refine: gain_learning_rate must be positive, gain_range >= 1")
        if not self.reach > max(self.clearances):
            raise InputError("refine: reach must exceed every clearance threshold")


@dataclasses.dataclass(frozen=True)
class MissionConfig:
    """Settings of `fly` (static).

    Attributes:
      planners: K RRT* planners run at once; the shortest shortened path is kept.
      iterations: RRT* iterations per planner (more on maps whose free volume asks for more:
        planning.PlanBudget).
      time_budget_s: s, planning time after which no further round starts when the planners
        found no path at the smallest margin (each round doubles the iterations); None: one.
      margin: m, clearance planned and kept beyond the robot cuboid (room for tracking error);
        lowered automatically (halved, then 0) when a narrow passage or an end point needs it.
      path_clearance: m, further clearance the planned path keeps beyond `margin`: the room the
        smooth spline may bulge into at the corners of the taut path (the planner's margin is
        margin + path_clearance, the spline's is margin; both shrink to an end point's room when
        it has less, or, with `approaches`, only along the short straight approach to it).
      approaches: when a start or goal has less room than the planner's margin, plan between
        approach points that have it (approach.approach_point: the nearest, reached by a straight
        segment keeping the end point's room) instead of shrinking the margin of the whole path.
        Optimal timing only: the report's proportional timing stretches the whole curve for the
        sharp corner an approach point makes (map2: 136 s against 99 s without).
      widen: optimal timing: when the path had to be planned at less than the first margin (a
        narrow passage), move the candidate paths within their corridor towards that margin
        (corridor.widen), so the flight passes the narrow part in its middle, not at its edge.
      trajectory: "cubic" (the report's) or "min-snap".
      timing: "optimal" (per-segment durations optimised within the envelope, several paths and
        gain sets; trajectory.durations) or "report" (the report's proportional timing, one path,
        stretched uniformly to each of `speeds`).
      speeds: m/s, the report timing's candidate speed limits, flown together.
      timing_speeds: m/s, the optimal timing's speed limits.
      timing_accelerations: m/s^2, the optimal timing's per-axis acceleration limits: one
        candidate per path, speed and acceleration limit (gentle corners let the straights be
        flown fast: the tracking error grows with the acceleration and jerk asked for, not with
        the speed).
      candidate_paths: optimal timing: how many of the shortest distinct shortened paths are
        candidates (a wider, longer path can be faster than the taut shortest one).
      report_gains: optimal timing: fly the report's gains as candidates too.
      a_max: m/s^2, the report timing's acceleration limit (of the norm); candidate v gets
        min(a_max, 1.5 v / s) so faster candidates may also brake and turn harder (the velocity
        loop clamps at 5 m/s^2).
      jerk_per_acceleration: 1/s, an optimal-timing candidate's jerk limit per m/s^2 of its
        acceleration limit (durations.Envelope.j_max), capped at jerk_limit: 2 lets a
        turn reverse its acceleration in about a second.
      jerk_limit: m/s^3, the largest jerk asked for: the thrust direction then turns at about
        jerk / g = 0.8 rad/s, half the body-rate clamp (the rest is the feedback's), its lag
        taken up by the feed-forward lead.
      feedforward_leads: s, the acceleration feed-forwards every candidate is flown with (a
        candidate axis, like the gain sets): each lead takes the reference's acceleration that far
        ahead (rollout.lead_feedforward; the attitude loop, time constant 0.3 s, realises a
        commanded acceleration about that much late), 0 is the course's feed-forward. The lead
        flies the fast curves closer (map3's fastest: 0.14 m against 0.50 m); at a goal 5 cm from
        a wall (map2) the course's feed-forward passes the randomised re-flights sooner.
      robust: the randomised re-flights a kept flight must pass (RobustConfig; trials 0 turns
        the check off).
      refine: optimal timing: the kept flight's durations and gains are then refined jointly
        through the closed loop (RefineConfig: from its gains and with its lead, under
        randomised conditions of its own), and the fastest refined flight that passes the same
        checks replaces it.
      tune_gains: tune the kept flight's gains on its own spline
        (tuning.tune_on_reference, from the kept gains, in the map) before its timing is
        refined; the tuned gains replace the kept ones when they pass the same checks.
      tuning: the per-flight tuning's search and acceptance (tuning.PerFlightConfig; the tuned
        gains must fly the held-out conditions 2% closer than the kept ones).
      robust_candidates: safe candidates re-flown at once (fastest first, batch after batch
        until one passes every trial).
      stretches: optimal timing: when faster safe candidates failed the randomised re-flights,
        the fastest robust_candidates // stretches of them are each flown `stretches` times
        slower, in even steps up to the kept flight's time (the same certified curve, gentler:
        spline.scale_time), and the fastest that passes every trial replaces the kept flight
        (one more batch of re-flights; 0: off). The acceleration limits are a coarse ladder, so
        the kept flight can be much slower than a fast one that failed one trial in sixteen.
      safety_clearance: m, least robot-cuboid clearance a flight must keep to be chosen.
      clearance_cap: m, the candidates' and re-flights' clearance is recorded up to this
        (RolloutConfig.clearance_cap; on a map with a broad phase up to broadphase.LEAST_ROOM of
        its cells): only
        whether it stays above safety_clearance decides, and on a large open map the exact
        distance to a far block is most of a flight's cost. The final flight's is exact.
      max_tracking_error: m, largest position error a flight may have to be chosen (clearance is
        what keeps a flight safe; this keeps it close to the plan it was verified on).
      settle_time: s, hover at the goal after the trajectory ends.
      dt: s, control period.
      goal_tolerance: m, the goal counts as reached within this distance.
    """

    planners: int = 8
    iterations: int = 500
    time_budget_s: float | None = 60.0
    margin: float = PLANNING_MARGIN
    path_clearance: float = 0.03
    approaches: bool = True
    widen: bool = True
    trajectory: str = "cubic"
    timing: str = "optimal"
    speeds: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 2.5, 3.0, 4.0)
    timing_speeds: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0, 4.0, 5.0)
    timing_accelerations: tuple[float, ...] = (1.5, 2.0, 3.0, 4.0)
    candidate_paths: int = 4
    report_gains: bool = True
    a_max: float = 4.0
    jerk_per_acceleration: float = 2.0
    jerk_limit: float = 8.0
    feedforward_leads: tuple[float, ...] = (0.3, 0.0)
    robust: RobustConfig = RobustConfig()
    refine: RefineConfig = RefineConfig()
    tune_gains: bool = True
    tuning: PerFlightConfig = PerFlightConfig(min_improvement=0.02)
    robust_candidates: int = 8
    stretches: int = 4
    safety_clearance: float = 0.03
    clearance_cap: float = 1.0
    max_tracking_error: float = 0.5
    settle_time: float = 3.0
    dt: float = 0.01
    goal_tolerance: float = 0.1


def checked(config: MissionConfig) -> tuple[str, tuple[float, ...]]:
    """(the spline method, the distinct feed-forward leads in s) of a valid `config`.

    Raises:
      InputError: an unknown trajectory or timing, a speed limit not positive, leads outside
        0-5 s, or too few candidate paths, robust candidates or stretches.
    """
    if config.trajectory not in TRAJECTORIES:
        raise InputError(f"trajectory {config.trajectory!r}; use 'cubic' or 'min-snap'")
    if config.timing not in TIMINGS:
        raise InputError(f"timing {config.timing!r}; use 'optimal' or 'report'")
    speeds = config.timing_speeds if config.timing == "optimal" else config.speeds
    if not speeds or min(speeds) <= 0:
        raise InputError("speeds must be positive")
    leads = tuple(dict.fromkeys(float(x) for x in config.feedforward_leads))
    if not leads or not all(0 <= x <= 5 for x in leads):
        raise InputError(
            f"feed-forward leads {config.feedforward_leads!r} s: give one or more leads, 0 to 5 s"
        )
    if not config.clearance_cap > config.safety_clearance:
        raise InputError("clearance_cap must exceed safety_clearance")
    if config.candidate_paths < 1 or config.robust_candidates < 1 or config.stretches < 0:
        raise InputError("candidate_paths and robust_candidates must be >= 1, stretches >= 0")
    return TRAJECTORIES[config.trajectory], leads

"""What `fly` returns: the timed candidates (Candidate), each candidate flown with each gain set
(SpeedTrial), and the mission's result with its summary.json (MissionResult)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from p2a_jax import planning
from p2a_jax.flight import rollout as ro
from p2a_jax.flight.control import Gains, GainSchedule
from p2a_jax.mission.config import MissionConfig
from p2a_jax.trajectory import spline
from p2a_jax.world.model import World


@dataclasses.dataclass(frozen=True)
class Candidate:
    """One timed trajectory to fly (host side).

    Attributes:
      trajectory: spline.Trajectory, certified collision-free at the mission's margin.
      waypoints: (W, 3) m, the refined path it passes through.
      path: index of its path among the candidate paths (0: the shortest).
      path_length_m: m, that path's length.
      v_max: m/s, the speed limit it was timed for.
      a_max: m/s^2, the acceleration limit it was timed for.
      blend: optimal timing: 1 as optimised, lower where it was blended toward the report's
        timing to pass the collision certificate, 0 for the report's timing.
      lead: s, the acceleration feed-forward's lead it is flown with (MissionConfig
        .feedforward_leads).
      refined_clearance: m, for a timing refined through the closed loop (closed_loop.refine),
        the clearance threshold it was refined for; None otherwise.
      stretch: how many times slower than as timed it is flown (spline.scale_time: the same
        certified curve); above 1 for a fast candidate slowed until it passed the randomised
        re-flights (MissionConfig.stretches).
    """

    trajectory: spline.Trajectory
    waypoints: np.ndarray
    path: int
    path_length_m: float
    v_max: float
    a_max: float
    blend: float
    lead: float = 0.0
    refined_clearance: float | None = None
    stretch: float = 1.0


@dataclasses.dataclass(frozen=True)
class SpeedTrial:
    """One candidate flown with one gain set in the batch. Times in s, distances in m; candidate
    indexes MissionResult.candidates, gains is the gain set's label: "given" (fly's gains),
    "report", or one a later stage made ("given, tuned": tuned on the kept spline; "given, tuned,
    refined 3": refined jointly with a timing); lead (s) is the candidate's acceleration
    feed-forward lead."""

    v_max: float
    duration_s: float
    reached_goal: bool
    collided: bool
    diverged: bool
    min_clearance_m: float
    tracking_rmse_m: float
    max_tracking_error_m: float
    goal_time_s: float
    safe: bool
    candidate: int = 0
    gains: str = "given"
    path: int = 0
    a_max: float = 0.0
    lead: float = 0.0


@dataclasses.dataclass(frozen=True)
class MissionResult:
    """Everything `fly` produced (host-side numpy; times in s, distances in m, world frame).

    Attributes:
      map: the map file (or "<world>").
      start, goal: (3,) m.
      seed: planner seed.
      world: the map; cspace: its configuration space at `margin`.
      margin: m, the margin actually used.
      plan: planning.Solution (tree, raw and shortened paths, wall times).
      waypoints: (W, 3) m, the refined waypoint path the trajectory passes through.
      trajectory: the flown spline (spline.Trajectory).
      trajectory_kind: "cubic" or "min_snap".
      trials: every candidate x gain set flown (SpeedTrial).
      chosen: index into trials of the flight kept.
      log: rollout.FlightLog of the kept flight (numpy).
      metrics: rollout.FlightMetrics of the kept flight (numpy).
      verified_collision_free: the host re-check of the flown cuboid (exact segment test).
      gains: the controller gains flown (fly's, or the report's when they flew faster).
      wall_times: stage -> wall-clock seconds (compile and run apart), every stage that ran.
      config: the MissionConfig.
      candidates: the timed trajectories (Candidate).
      robust_fractions: {trial index: the share of its randomised re-flights that were safe},
        for every trial re-flown (empty when the check is off).
      goal_hold_fractions: {gain label: the share of the randomised conditions under which a
        hover at the goal, from rest, stayed clear for robust.hold_s} (empty when the check is
        off); below 1, the goal cannot be held in the gusts with those gains, and their re-flights
        were judged until they settled there (robust.judged_fraction).
    """

    map: str
    start: np.ndarray
    goal: np.ndarray
    seed: int
    world: World
    cspace: World
    margin: float
    plan: planning.Solution
    waypoints: np.ndarray
    trajectory: spline.Trajectory
    trajectory_kind: str
    trials: list[SpeedTrial]
    chosen: int
    log: ro.FlightLog
    metrics: ro.FlightMetrics
    verified_collision_free: bool
    gains: Gains | GainSchedule
    wall_times: dict[str, float]
    config: MissionConfig
    candidates: list[Candidate]
    robust_fractions: dict[int, float]
    goal_hold_fractions: dict[str, float] = dataclasses.field(default_factory=dict)

    @property
    def robust_safe_fraction(self) -> float | None:
        """The kept flight's share of safe randomised re-flights (None when not checked)."""
        return self.robust_fractions.get(self.chosen)

    @property
    def collision_free(self) -> bool:
        return bool(self.verified_collision_free and not self.metrics.collided)

    @property
    def reached_goal(self) -> bool:
        return bool(self.metrics.reached_goal and not self.metrics.diverged)

    @property
    def success(self) -> bool:
        return self.collision_free and self.reached_goal

    def summary(self) -> dict:
        """What `p2a fly` writes as summary.json (its keys: docs/outputs.md)."""
        m = self.metrics
        trial = self.trials[self.chosen]
        return {
            "map": self.map,
            "start": self.start.tolist(),
            "goal": self.goal.tolist(),
            "seed": self.seed,
            "success": self.success,
            "collision_free": self.collision_free,
            "reached_goal": self.reached_goal,
            "path_length_m": self.candidates[trial.candidate].path_length_m,
            "shortest_path_length_m": float(self.plan.cost),
            "reference_time_s": point_mass_time(float(self.plan.cost)),
            "timing": self.config.timing,
            "feedforward_lead_s": trial.lead,
            "refined_clearance_m": self.candidates[trial.candidate].refined_clearance,
            "duration_stretch": self.candidates[trial.candidate].stretch,
            "robust_trials": self.config.robust.trials,
            "robust_safe_fraction": self.robust_safe_fraction,
            "goal_hold_safe_fraction": self.goal_hold_fractions.get(trial.gains),
            "candidate_path": trial.path,
            "gains_flown": trial.gains,
            "gain_tuning_s": self.wall_times.get("tune"),
            "raw_path_length_m": float(self.plan.raw_cost),
            "planning_time_s": float(self.plan.planning_time_s),
            "trajectory_duration_s": float(self.trajectory.duration),
            "flight_time_s": float(m.goal_time) if self.reached_goal else None,
            "tracking_rmse_m": float(m.pos_rmse),
            "max_tracking_error_m": float(m.max_pos_error),
            "velocity_rmse_mps": float(m.vel_rmse),
            "min_clearance_m": float(m.min_clearance),
            "saturated_fraction": float(m.saturated_fraction),
            "diverged": bool(m.diverged),
            "speed_limit_mps": trial.v_max,
            "acceleration_limit_mps2": trial.a_max,
            "margin_m": self.margin,
            "trajectory": self.trajectory_kind,
            "waypoints": len(self.waypoints),
            "gains": self.gains.to_dict(),
            "speed_trials": [dataclasses.asdict(t) for t in self.trials],
            "wall_times_s": self.wall_times,
            "config": self.config,
        }


def point_mass_time(length: float, a_max: float = 5.0, v_max: float = 10.0) -> float:
    """s, the least time a point mass needs over `length` m from rest to rest with |a| <= a_max
    and |v| <= v_max (accelerate, cruise if there is room, brake): the yardstick of a flight."""
    if length <= v_max * v_max / a_max:
        return 2.0 * math.sqrt(length / a_max)
    return length / v_max + v_max / a_max

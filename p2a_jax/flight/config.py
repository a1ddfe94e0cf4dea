"""The flight stage's settings and names that need no JAX, so the command line can read its
defaults before JAX loads: the disturbance model's ranges (FlightConfig), the robust re-flights
(RobustConfig), the tunable gains' names, the gain presets' names, the scheduling variables and
the estimates' time constant. Their modules (disturbance, robust, gains, inner_loop) use them
from here."""

from __future__ import annotations

import dataclasses

from p2a_jax.errors import InputError

#: Names of the tunable gains, in their (6, 3) stacking order.
GAIN_NAMES = ("pos_kp", "pos_ki", "pos_kd", "vel_kp", "vel_ki", "vel_kd")
#: What a GainSchedule may be indexed by (see GainSchedule.variable).
SCHEDULE_VARIABLES = ("error", "tracking", "speed", "tilt")
#: The gain presets a command line may name instead of a gains file (output.io.GAIN_PRESETS).
GAIN_PRESET_NAMES = ("report", "tuned")
#: s, the time constant of both estimates in `InnerLoopParams.default()`: long against a step's
#: noise, short against a manoeuvre's 1-2 s.
ESTIMATE_TAU = 0.5


@dataclasses.dataclass(frozen=True)
class FlightConfig:
    """One randomised flight: its control period, divergence rule and the ranges its conditions
    are drawn from (`disturbance.sample_conditions`).

    Attributes:
      dt: s, control period.
      runaway_distance: m, farther than this from the reference counts as diverged (the flight
        freezes; rollout's divergence rule).
      offset: m, radius of the initial position offset (uniform in the ball).
      mass_range: relative half-range of the true mass (0.1: +-10%).
      thrust_range: relative half-range of the rotors' thrust scale.
      wind_mean: N, half-range of the wind's mean force per axis.
      wind_sigma: N, the gusts' standard deviation per axis.
      wind_tau: s, the gusts' correlation time.
      feedforward_lead: s, every flight's acceleration feed-forward is taken this far ahead on
        its reference (rollout.lead_feedforward): the attitude loop's time constant, so the gains
        are tuned for the feed-forward `p2a fly`'s lead candidates fly; 0: the course's.
    """

    dt: float = 0.01
    runaway_distance: float = 20.0
    offset: float = 0.2
    mass_range: float = 0.1
    thrust_range: float = 0.1
    wind_mean: float = 0.02
    wind_sigma: float = 0.02
    wind_tau: float = 1.0
    feedforward_lead: float = 0.3

    def __post_init__(self):
        if not (self.dt > 0 and self.runaway_distance > 0 and self.wind_tau > 0):
            raise InputError("flight: dt, runaway_distance and wind_tau must be positive")
        ranges = (
            self.offset,
            self.mass_range,
            self.thrust_range,
            self.wind_mean,
            self.wind_sigma,
            self.feedforward_lead,
        )
        if not all(r >= 0 for r in ranges) or not (self.mass_range < 1 and self.thrust_range < 1):
            raise InputError(
                "flight: offset, wind, ranges and feedforward_lead must be >= 0, mass and thrust "
                "ranges below 1"
            )


@dataclasses.dataclass(frozen=True)
class RobustConfig:
    """The randomised re-flights.

    Attributes:
      trials: flights per check (0: no check).
      disturbance: the disturbance model (FlightConfig: mass and thrust errors, wind and gusts);
        its `offset` is the start offset's length here, every trial starting that far from the
        start in a random direction; its dt is replaced by the flight's.
      goal_tolerance: m, a disturbed flight reaches the goal within this distance (a steady
        0.02 N wind holds gains without integral action, like the report's, about 0.1 m off).
      hold_s: s, how long after its trajectory ends a re-flight must stay clear, hovering at the
        goal in the gusts (collisions later are not counted), where the goal can be held at all
        (see `robust.judged_fraction`).
    """

    trials: int = 16
    disturbance: FlightConfig = FlightConfig(offset=0.1)
    goal_tolerance: float = 0.25
    hold_s: float = 2.0

    def __post_init__(self):
        if self.trials < 0 or not self.goal_tolerance > 0 or not self.hold_s >= 0:
            raise InputError("robust: trials and hold_s must be >= 0 and goal_tolerance positive")

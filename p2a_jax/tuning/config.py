"""Settings of tuning, one small frozen dataclass per concern (hashable: a change recompiles).

* FlightConfig (flight/config.py): what one tuning flight is (control period, divergence limit)
  and the randomised conditions it flies under (start offset, mass and thrust, gusts).
* ObjectiveConfig: how flights are scored (horizon, gradient window, loss weights, gain margin).
* OptimiserConfig: the search (method, steps, step size, batch, validation and early stopping).
* RefineConfig: the structured refinement after the gradient (gain_refine.py).
* ScheduleConfig: the gain schedule tuned (control.GainSchedule), or plain gains.
* PerFlightConfig: the per-flight tuning of `p2a fly` (per_flight.tune_on_reference).
* TuneConfig: all of them together, what `tuning.tune` (the `p2a tune` pipeline) takes.

No JAX: the command line reads these defaults before JAX loads.

The defaults tune a two-row schedule over the flight envelope (tuning.envelope) against the
report's gains; the figures behind each default are in docs/tuning.md.
"""

from __future__ import annotations

import dataclasses

from p2a_jax.errors import InputError
from p2a_jax.flight.config import SCHEDULE_VARIABLES, FlightConfig

#: The report's tuning ladder, in order of difficulty.
LADDER = ("hover", "line", "climb", "accel", "helix")
#: Every built-in reference family (references.build_references).
FAMILIES = LADDER + ("spline", "map")


def unknown_reference(name: str) -> InputError:
    """The error for a reference name that is neither a family (FAMILIES) nor a course CSV file."""
    return InputError(
        f"tuning: unknown reference {name!r}; use {', '.join(FAMILIES)} or a course CSV file"
    )


@dataclasses.dataclass(frozen=True)
class ObjectiveConfig:
    """How a batch of flights is scored (`flight.make_gains_loss`).

    The loss of one flight is

        J = sum_k m_k (|x_k - r_k|^2 + w_v |v_k - r'_k|^2) / sum_k m_k      tracking, m^2
          + w_sat mean_k sum_i (relu(u_i - 1)^2 + relu(-u_i)^2)               saturation
          + w_clear sum_k m_k relu(c_min - c_k)^2 / sum_k m_k                 lost clearance

    with m_k the reference's sample weights, u the mixer's commands before clipping and c_k the
    robot cuboid's signed clearance; the batch objective is the mean of log J ("log": scale free,
    so a well-tracked reference counts as much as a hard one) or of J ("mean").

    Attributes:
      horizon: control steps per training flight (references are cut or padded to it).
      window: truncated-backpropagation window in control steps (0: the whole flight); must
        divide horizon.
      loss: "log" or "mean".
      vel_weight: w_v, s^2.
      sat_weight: w_sat, m^2.
      clear_weight: w_clear.
      clear_margin: m, c_min, clearance below which the penalty starts.
      gain_margin: every other training flight flies all 18 gains (1 + gain_margin) times higher
        (0: off), so the objective prices gains whose stability edge lies close above them, like
        a classical gain margin.
      baseline_weight: weight of the constraint that every training flight be at least
        (1 + baseline_margin) times better than with the baseline gains (the report's) on the
        same flight (flight.objective_value; 0: off).
      baseline_margin: how much better than the baseline each flight is asked to be.
      constraint: "max" (the constraint prices the batch's worst flight) or "mean" (its mean
        excess over the batch).
      skip_padding: fly a batch only through the last window holding a weighted sample of any
        of its flights (flight.flown_steps); the later windows, padding of weight 0, are not
        flown, and the saturation terms are per flown step. One compiled program then serves
        references of any length up to `horizon`. Needs a window.
    """

    horizon: int = 900
    window: int = 300
    loss: str = "log"
    vel_weight: float = 0.05
    sat_weight: float = 0.1
    clear_weight: float = 100.0
    clear_margin: float = 0.05
    gain_margin: float = 0.25
    baseline_weight: float = 0.3
    baseline_margin: float = 0.25
    constraint: str = "max"
    skip_padding: bool = False

    def __post_init__(self):
        if not (self.baseline_weight >= 0 and self.baseline_margin >= 0):
            raise InputError("tuning: baseline_weight and baseline_margin must be >= 0")
        if self.constraint not in ("max", "mean"):
            raise InputError(f"tuning: constraint {self.constraint!r}; use 'max' or 'mean'")
        if self.horizon < 1:
            raise InputError(f"tuning: horizon = {self.horizon}; it must be >= 1")
        if self.window < 0 or (self.window and self.horizon % self.window):
            raise InputError(
                f"tuning: window {self.window} must be 0 or divide horizon {self.horizon}"
            )
        if self.skip_padding and not self.window:
            raise InputError("tuning: skip_padding needs a window (the pieces it skips)")
        if self.loss not in ("log", "mean"):
            raise InputError(f"tuning: loss {self.loss!r}; use 'log' or 'mean'")
        if not 0.0 <= self.gain_margin <= 10.0:
            raise InputError(f"tuning: gain_margin {self.gain_margin}; use 0 (off) to 10")


@dataclasses.dataclass(frozen=True)
class OptimiserConfig:
    """The gradient search (`optimise.optimise`) and its validation.

    Attributes:
      method: "adam" (stochastic: `batch` flights a step under fresh conditions) or "lbfgs"
        (L-BFGS with a zoom line search on a deterministic objective: the training scenarios under
        fixed conditions; every line-search evaluation's flights are counted).
      steps: optimiser steps (at most; early stopping may end sooner).
      learning_rate: Adam's initial step in log-gain units, cosine-decayed to 10% of it.
      batch: flights per Adam step (references cycled, conditions drawn afresh each step); for
        L-BFGS, max(1, batch // N) fixed conditions per training scenario.
      clip_norm: Adam: global-norm clip of the gradient.
      rollback: Adam: when a validation RMSE exceeds `rollback` times the best so far (for
        "ratio", when the mean log ratio exceeds the best by log(rollback)), return to the
        best-validated gains and optimiser state and halve the step (0: off).
      zero_gain: the value a gain that is exactly 0 starts from (gains are exp(theta)).
      val_every: validate every this many steps (and before the first).
      patience: stop after this many validations without improvement (0: never stop early).
      val_conditions: randomised conditions per validation reference (fixed for the run).
      select: what validation keeps: "rmse" (the lowest mean position RMSE) or "ratio" (the
        lowest mean log of each reference's RMSE over the baseline gains', plus one for every
        reference worse than the baseline's or with a diverged flight: the envelope's targets).
    """

    method: str = "adam"
    steps: int = 100
    learning_rate: float = 0.015
    batch: int = 16
    clip_norm: float = 1.0
    rollback: float = 0.0
    zero_gain: float = 0.05
    val_every: int = 5
    patience: int = 6
    val_conditions: int = 4
    select: str = "ratio"

    def __post_init__(self):
        if self.select not in ("rmse", "ratio"):
            raise InputError(f"tuning: select {self.select!r}; use 'rmse' or 'ratio'")
        for name in ("steps", "batch", "val_every", "val_conditions"):
            if getattr(self, name) < 1:
                raise InputError(f"tuning: {name} = {getattr(self, name)}; it must be >= 1")
        if self.method not in ("adam", "lbfgs"):
            raise InputError(f"tuning: method {self.method!r}; use 'adam' or 'lbfgs'")
        if not (self.learning_rate > 0 and self.clip_norm > 0):
            raise InputError("tuning: learning_rate and clip_norm must be positive")
        if not 0 < self.zero_gain < 1:
            raise InputError(f"tuning: zero_gain {self.zero_gain}; use a small positive value")
        if self.rollback and (self.method == "lbfgs" or self.rollback <= 1.0):
            raise InputError(
                f"tuning: rollback {self.rollback}; use 0 (off) or, with Adam, a factor > 1"
            )
        if self.patience < 0:
            raise InputError(f"tuning: patience {self.patience}; use >= 0")


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """The structured refinement after the gradient (`gain_refine.refine`).

    Attributes:
      enabled: run it (`p2a tune --no-refine` turns it off).
      margin: each candidate is also flown with all gains (1 + margin) times higher (0: off).
      horizontal_kp: factors on the x / y position kp.
      z_scale: factors on the z position and velocity kp.
      horizontal_kd: factors on the x / y position kd.
      integral: factors on both loops' integral gains (ki).
      recovery_radius: m, a candidate qualifies only if hover recovers from offsets up to this in
        every direction (recovery.recovery; 0: not checked).
    """

    enabled: bool = True
    margin: float = 0.2
    horizontal_kp: tuple[float, ...] = (0.7, 0.85, 1.0)
    z_scale: tuple[float, ...] = (1.0, 1.25)
    horizontal_kd: tuple[float, ...] = (1.0, 1.5)
    integral: tuple[float, ...] = (1.0, 0.5, 0.25, 0.0)
    recovery_radius: float = 2.0

    def __post_init__(self):
        if not self.margin >= 0:
            raise InputError(f"refine: margin {self.margin}; use >= 0")
        if not self.recovery_radius >= 0:
            raise InputError(f"refine: recovery_radius {self.recovery_radius}; use >= 0")
        factors = self.horizontal_kp + self.z_scale + self.horizontal_kd
        if not all(f >= 0 for f in self.integral) or not self.integral:
            raise InputError("refine: the integral factors must be >= 0")
        if not factors or not all(f > 0 for f in factors):
            raise InputError("refine: every grid factor must be positive")


@dataclasses.dataclass(frozen=True)
class ScheduleConfig:
    """The gain schedule `tuning.tune` searches (control.GainSchedule), every row starting at the
    initial gains.

    Attributes:
      variable: the scheduling variable (SCHEDULE_VARIABLES), or None for plain gains.
      knots: its values where each row applies (the first row at the first knot).
      soft_cap: hold the last row (the gains flown far from the reference) at or below the
        baseline's (the report's) wherever the baseline's gain is positive, a box constraint on
        the log gains applied after every optimiser step: stiffer gains there are what loses the
        vehicle on fast corners and acceleration steps, where the report's stay bounded.
    """

    variable: str | None = "tilt"
    knots: tuple[float, ...] = (0.0, 0.6)
    soft_cap: bool = True

    def __post_init__(self):
        if self.variable is None:
            return
        if self.variable not in SCHEDULE_VARIABLES:
            raise InputError(
                f"tuning: schedule variable {self.variable!r}; use one of "
                f"{', '.join(SCHEDULE_VARIABLES)} or none"
            )
        k = self.knots
        if len(k) < 2 or any(k[i + 1] <= k[i] for i in range(len(k) - 1)):
            raise InputError(f"tuning: schedule knots {k} must be 2 or more, ascending")


@dataclasses.dataclass(frozen=True)
class PerFlightConfig:
    """The per-flight search and its acceptance test.

    Attributes:
      steps: Adam steps per start (at most; validation's patience may end a start sooner).
      learning_rate: Adam's initial step, log-gain units.
      batch: training flights per step, each under fresh random conditions.
      window: truncated-backpropagation window, control steps (the flight is padded to a
        multiple of it).
      val_every, patience, val_conditions: the search's validation (OptimiserConfig).
      held_out: conditions of the acceptance test, drawn from a key the search never sees.
      min_improvement: the share by which the tuned gains' mean held-out RMSE must be lower than
        every start's to be accepted (0: any lower; a caller for whom a change of gains has a
        cost, the mission, asks for more).
    """

    steps: int = 40
    learning_rate: float = 0.03
    batch: int = 8
    window: int = 200
    val_every: int = 5
    patience: int = 3
    val_conditions: int = 16
    held_out: int = 32
    min_improvement: float = 0.0

    def __post_init__(self):
        for name in ("steps", "batch", "window", "val_every", "val_conditions", "held_out"):
            if getattr(self, name) < 1:
                raise InputError(f"per-flight tuning: {name} must be >= 1")
        if not 0 <= self.min_improvement < 1:
            raise InputError("per-flight tuning: min_improvement must be in [0, 1)")


@dataclasses.dataclass(frozen=True)
class TuneConfig:
    """Everything `tuning.tune` (the `p2a tune` pipeline) needs besides its references."""

    flight: FlightConfig = FlightConfig()
    objective: ObjectiveConfig = ObjectiveConfig()
    optimiser: OptimiserConfig = OptimiserConfig()
    refine: RefineConfig = RefineConfig()
    schedule: ScheduleConfig = ScheduleConfig()

"""Structured refinement of tuned gains, selected on held-out validation references.

Gradient tuning raises the gains together, but what bounds them differs by axis and by term: the
x / y loops tilt the vehicle, so the attitude loop's rate and torque clamps cap them (recovery.py),
while the z loop does not tilt and can go higher; and the integral gains, which reject a steady
disturbance, also wind up during a large excursion and then settle slowly, which the tracking
error barely sees but the region of attraction does. `refine` flies a small grid around a gain
set that moves exactly these directions (the horizontal position kp down, the z loop's kp up, the
horizontal position kd up, the integral gains down) on the validation references, and keeps the
candidate with the best score among those that leave every validation reference no worse than a
baseline (the report's gains) and, when asked, recover hover from a given offset in every
direction. The score is the mean log RMSE of the candidate plus that of the candidate with all
gains (1 + margin) times higher: a gain margin, as in ObjectiveConfig.gain_margin, so the pick does
not sit on a stability edge that the validation flights happen to miss.

For a GainSchedule the proportional and derivative factors apply to row 0 (the gains flown close
to the reference, which set the accuracy), the integral factor to every row.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.flight import control, recovery
from p2a_jax.flight.config import FlightConfig
from p2a_jax.flight.disturbance import Conditions
from p2a_jax.tuning.config import ObjectiveConfig, RefineConfig
from p2a_jax.tuning.flight import gains_from_stack, per_reference_rmse
from p2a_jax.tuning.references import ScenarioSet

_ROW = control.GAIN_NAMES.index


def grid_factors(config: RefineConfig = RefineConfig()) -> list[tuple[float, ...]]:
    """[(kp_xy, z, kd_xy, ki), ...]: candidate i's factors, itertools.product order."""
    return list(
        itertools.product(
            config.horizontal_kp, config.z_scale, config.horizontal_kd, config.integral
        )
    )


def refine_grid(gains, config: RefineConfig = RefineConfig()) -> np.ndarray:
    """Gain stacks, one per `grid_factors` entry (kp_xy, z, kd_xy, ki): the x / y position kp
    times kp_xy, the z position and velocity kp times z, the x / y position kd times kd_xy, both
    loops' ki times ki; the other gains unchanged. (K, 6, 3) for Gains, (K, R, 6, 3) for a
    GainSchedule (see the module doc for which rows move)."""
    base = np.asarray(gains.stack(), np.float32)
    rows = base if base.ndim == 3 else base[None]
    out = []
    for kp, z, kd, ki in grid_factors(config):
        g = rows.copy()
        g[0, _ROW("pos_kp"), :2] *= kp
        g[0, [_ROW("pos_kp"), _ROW("vel_kp")], 2] *= z
        g[0, _ROW("pos_kd"), :2] *= kd
        g[:, [_ROW("pos_ki"), _ROW("vel_ki")]] *= ki
        out.append(g if base.ndim == 3 else g[0])
    return np.stack(out)


@dataclasses.dataclass(frozen=True)
class RefineResult:
    """What `refine` returns (host-side numpy).

    Attributes:
      gains: the chosen gains (the input gains when no candidate qualified).
      index: the chosen candidate's row in `grid`, or -1 for the input gains.
      factors: the chosen candidate's (kp_xy, z, kd_xy, ki), or None for the input gains (or a
        grid given explicitly).
      grid: (K, 6, 3) or (K, R, 6, 3) the candidates.
      val_rmse: (K, N) m, each candidate's per-reference validation RMSE (mean over conditions).
      val_rmse_margin: (K, N) m, the same with every gain (1 + margin) times higher.
      baseline_rmse: (N,) m, the baseline gains' per-reference validation RMSE.
      score: (K,) mean log val_rmse + mean log val_rmse_margin (inf where not qualified).
      recovery_m: (K,) m, the least hover-recovery radius checked for each candidate (nan where
        not checked: only the best-scoring candidates are flown until one recovers).
      flights: validation and recovery flights flown.
    """

    gains: object
    index: int
    factors: tuple[float, ...] | None
    grid: np.ndarray
    val_rmse: np.ndarray
    val_rmse_margin: np.ndarray
    baseline_rmse: np.ndarray
    score: np.ndarray
    recovery_m: np.ndarray
    flights: int

    def selection_score(self, select: str = "rmse") -> float | None:
        """The pick's validation score in OptimiseResult.val_score's terms (OptimiserConfig.select:
        mean RMSE, m, or the mean log ratio to the baseline's: a qualified pick has no violation),
        or None when no candidate was picked."""
        if self.index < 0:
            return None
        rmse = self.val_rmse[self.index]
        if select == "ratio":
            return float(np.mean(np.log(rmse / self.baseline_rmse)))
        return float(rmse.mean())


def _recovery_radii(radius: float) -> tuple[float, ...]:
    """The offsets flown to check recovery from `radius` m: every half metre up to it."""
    steps = max(1, int(np.ceil(radius / 0.5)))
    return tuple(float(r) for r in np.linspace(radius / steps, radius, steps))


def refine(
    gains,
    baseline: control.Gains,
    validation: ScenarioSet,
    conditions: Conditions,
    flight: FlightConfig = FlightConfig(),
    objective: ObjectiveConfig = ObjectiveConfig(),
    config: RefineConfig = RefineConfig(),
    grid: np.ndarray | None = None,
) -> RefineResult:
    """Pick the best qualified candidate of `grid` (default `refine_grid(gains, config)`) on
    validation.

    Args:
      gains: the tuned gains (Gains or GainSchedule) to refine around.
      baseline: a candidate qualifies when no validation reference flies worse than with these
        (e.g. control.Gains.report()).
      validation: N held-out scenarios.
      conditions: (N, C) their fixed conditions (e.g. OptimiseResult.val_draws).
      flight, objective: the flight model's settings.
      config: RefineConfig (its margin, grid factors and recovery requirement).
      grid: candidate stacks instead of the factor grid ((K, 6, 3), or (K, R, 6, 3) rows).

    Host-level; one compiled call flies the baseline and the 2K candidate gain sets, then, with
    config.recovery_radius, the qualified candidates' hover recoveries best score first until one
    passes.
    """
    like = gains if isinstance(gains, control.GainSchedule) else None
    factors = None if grid is not None else grid_factors(config)
    grid = refine_grid(gains, config) if grid is None else np.asarray(grid, np.float32)
    shape = tuple(np.shape(gains.stack()))
    if grid.ndim != len(shape) + 1 or grid.shape[1:] != shape or not len(grid):
        raise InputError(
            f"refine: grid must be (K, {', '.join(map(str, shape))}) gain stacks, got {grid.shape}"
        )
    rmse = per_reference_rmse(
        np.concatenate([grid, (1.0 + config.margin) * grid]),
        validation,
        conditions,
        flight,
        objective,
        like,
    )
    base = per_reference_rmse(
        np.asarray(baseline.stack())[None], validation, conditions, flight, objective
    )[0]
    k = len(grid)
    nominal, raised = rmse[:k], rmse[k:]
    qualified = np.all(nominal <= base[None], axis=1)
    score = np.where(qualified, np.log(nominal).mean(1) + np.log(raised).mean(1), np.inf)
    per_set = int(np.prod(jax.tree_util.tree_leaves(conditions)[0].shape[:2]))
    flights = (1 + 2 * k) * per_set
    recovered = np.full(k, np.nan)
    index = -1
    for i in np.argsort(score):
        if not np.isfinite(score[i]):
            break
        if config.recovery_radius <= 0:
            index = int(i)
            break
        radii = _recovery_radii(config.recovery_radius)
        check = recovery.recovery(gains_from_stack(grid[i], like), radii)
        flights += check.recovered.size
        recovered[i] = check.min_radius
        if check.min_radius >= config.recovery_radius - 1e-6:
            index = int(i)
            break
    chosen = gains if index < 0 else gains_from_stack(grid[index], like)
    return RefineResult(
        gains=chosen,
        index=index,
        factors=None if index < 0 or factors is None else tuple(factors[index]),
        grid=grid,
        val_rmse=nominal,
        val_rmse_margin=raised,
        baseline_rmse=base,
        score=score,
        recovery_m=recovered,
        flights=flights,
    )

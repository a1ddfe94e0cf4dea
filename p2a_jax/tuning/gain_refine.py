"""Structured refinement of tuned gains, selected on held-out validation references.

Gradient tuning raises the 18 gains together, but what bounds them differs by axis: the x / y
loops tilt the vehicle, so the attitude loop's rate and torque clamps cap them (recovery.py),
while the z loop does not tilt and can go higher. `refine` flies a small grid around a gain set
that moves exactly these directions (the horizontal position kp down, the z loop's kp up, the
horizontal position kd up) on the validation references, and keeps the candidate with the best
score among those that leave every validation reference no worse than a baseline (the report's
gains). The score is the mean log RMSE of the candidate plus that of the candidate with all gains
(1 + margin) times higher: a gain margin, as in ObjectiveConfig.gain_margin, so the pick does
not sit on a stability edge that the validation flights happen to miss.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax import control
from p2a_jax.errors import InputError
from p2a_jax.tuning.config import FlightConfig, ObjectiveConfig, RefineConfig
from p2a_jax.tuning.flight import Conditions, per_reference_rmse
from p2a_jax.tuning.references import ScenarioSet

_ROW = control.GAIN_NAMES.index


def grid_factors(config: RefineConfig = RefineConfig()) -> list[tuple[float, float, float]]:
    """[(kp_xy, z, kd_xy), ...]: candidate i's factors, itertools.product order."""
    return list(itertools.product(config.horizontal_kp, config.z_scale, config.horizontal_kd))


def refine_grid(gains: control.Gains, config: RefineConfig = RefineConfig()) -> np.ndarray:
    """(K, 6, 3) gain stacks (Gains.stack layout), one per `grid_factors` entry (kp_xy, z, kd_xy):
    the x / y position kp times kp_xy, the z position and velocity kp times z, the x / y position
    kd times kd_xy; the other gains unchanged."""
    base = np.asarray(gains.stack(), np.float32)
    out = []
    for kp, z, kd in grid_factors(config):
        g = base.copy()
        g[_ROW("pos_kp"), :2] *= kp
        g[[_ROW("pos_kp"), _ROW("vel_kp")], 2] *= z
        g[_ROW("pos_kd"), :2] *= kd
        out.append(g)
    return np.stack(out)


@dataclasses.dataclass(frozen=True)
class RefineResult:
    """What `refine` returns (host-side numpy).

    Attributes:
      gains: the chosen gains (the input gains when no candidate qualified).
      index: the chosen candidate's row in `grid`, or -1 for the input gains.
      factors: the chosen candidate's (kp_xy, z, kd_xy), or None for the input gains (or a grid
        given explicitly).
      grid: (K, 6, 3) the candidates.
      val_rmse: (K, N) m, each candidate's per-reference validation RMSE (mean over conditions).
      val_rmse_margin: (K, N) m, the same with every gain (1 + margin) times higher.
      baseline_rmse: (N,) m, the baseline gains' per-reference validation RMSE.
      score: (K,) mean log val_rmse + mean log val_rmse_margin (inf where not qualified).
      flights: validation flights flown.
    """

    gains: control.Gains
    index: int
    factors: tuple[float, float, float] | None
    grid: np.ndarray
    val_rmse: np.ndarray
    val_rmse_margin: np.ndarray
    baseline_rmse: np.ndarray
    score: np.ndarray
    flights: int


def refine(
    gains: control.Gains,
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
      gains: the tuned gains to refine around.
      baseline: a candidate qualifies when no validation reference flies worse than with these
        (e.g. control.Gains.report()).
      validation: N held-out scenarios.
      conditions: (N, C) their fixed conditions (e.g. OptimiseResult.val_draws).
      flight, objective: the flight model's settings.
      config: RefineConfig (its margin and grid factors).
      grid: (K, 6, 3) candidate stacks instead of the factor grid.

    Host-level; one compiled call flies the baseline and the 2K candidate gain sets.
    """
    factors = None if grid is not None else grid_factors(config)
    grid = refine_grid(gains, config) if grid is None else np.asarray(grid, np.float32)
    if grid.ndim != 3 or grid.shape[1:] != (len(control.GAIN_NAMES), 3) or not len(grid):
        raise InputError(f"refine: grid must be (K, 6, 3) gain stacks, got {grid.shape}")
    high = (1.0 + config.margin) * grid
    stacks = np.concatenate([np.asarray(baseline.stack())[None], grid, high])
    rmse = per_reference_rmse(stacks, validation, conditions, flight, objective)
    k = len(grid)
    base, nominal, raised = rmse[0], rmse[1 : k + 1], rmse[k + 1 :]
    qualified = np.all(nominal <= base[None], axis=1)
    score = np.where(qualified, np.log(nominal).mean(1) + np.log(raised).mean(1), np.inf)
    index = int(np.argmin(score)) if qualified.any() else -1
    chosen = gains if index < 0 else control.Gains.unstack(jnp.asarray(grid[index]))
    flights = len(stacks) * int(np.prod(jax.tree_util.tree_leaves(conditions)[0].shape[:2]))
    return RefineResult(
        gains=chosen, index=index,
        factors=None if index < 0 or factors is None else tuple(factors[index]),
        grid=grid, val_rmse=nominal, val_rmse_margin=raised, baseline_rmse=base, score=score,
        flights=flights,
    )  # fmt: skip

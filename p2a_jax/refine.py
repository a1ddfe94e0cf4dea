"""Structured refinement of tuned gains, selected on held-out validation references.

Gradient tuning raises the 18 gains together, but what bounds them differs by axis: the x / y
loops tilt the vehicle, so the attitude loop's rate and torque clamps cap them (recovery.py),
while the z loop does not tilt and can go higher. `refine` flies a small grid around a gain set
that moves exactly these directions (the horizontal position kp down, the z loop's kp up, the
horizontal position kd up) on the validation references, and keeps the candidate with the best
score among those that leave every validation reference no worse than a baseline (the report's
gains). The score is the mean log RMSE of the candidate plus that of the candidate with all gains
(1 + margin) times higher: a gain margin, as in tuning.TuneConfig.gain_margin, so the pick does
not sit on a stability edge that the validation flights happen to miss.
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax import control, tuning
from p2a_jax.errors import InputError

_ROW = control.GAIN_NAMES.index


HORIZONTAL_KP = (0.7, 0.85, 1.0)
Z_SCALE = (1.0, 1.25, 1.5)
HORIZONTAL_KD = (1.0, 1.5, 2.0)


def grid_factors(horizontal_kp=HORIZONTAL_KP, z_scale=Z_SCALE, horizontal_kd=HORIZONTAL_KD):
    """[(kp_xy, z, kd_xy), ...]: candidate i's factors, itertools.product order."""
    return list(itertools.product(horizontal_kp, z_scale, horizontal_kd))


def refine_grid(
    gains: control.Gains,
    horizontal_kp=HORIZONTAL_KP,
    z_scale=Z_SCALE,
    horizontal_kd=HORIZONTAL_KD,
) -> np.ndarray:
    """(K, 6, 3) gain stacks (Gains.stack layout), one per `grid_factors` entry (kp_xy, z, kd_xy):
    the x / y position kp times kp_xy, the z position and velocity kp times z, the x / y position
    kd times kd_xy; the other gains unchanged."""
    base = np.asarray(gains.stack(), np.float32)
    out = []
    for kp, z, kd in grid_factors(horizontal_kp, z_scale, horizontal_kd):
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
      grid: (K, 6, 3) the candidates.
      val_rmse: (K, N) m, each candidate's per-reference validation RMSE (mean over conditions).
      val_rmse_margin: (K, N) m, the same with every gain (1 + margin) times higher.
      baseline_rmse: (N,) m, the baseline gains' per-reference validation RMSE.
      score: (K,) mean log val_rmse + mean log val_rmse_margin (inf where not qualified).
      flights: validation flights flown.
    """

    gains: control.Gains
    index: int
    grid: np.ndarray
    val_rmse: np.ndarray
    val_rmse_margin: np.ndarray
    baseline_rmse: np.ndarray
    score: np.ndarray
    flights: int


def refine(
    gains: control.Gains,
    baseline: control.Gains,
    validation: tuning.ScenarioSet,
    conditions: tuning.Conditions,
    config: tuning.TuneConfig | None = None,
    margin: float = 0.2,
    grid: np.ndarray | None = None,
) -> RefineResult:
    """Pick the best qualified candidate of `grid` (default `refine_grid(gains)`) on validation.

    Args:
      gains: the tuned gains to refine around.
      baseline: a candidate qualifies when no validation reference flies worse than with these
        (e.g. control.Gains.report()).
      validation: N held-out scenarios.
      conditions: (N, C) their fixed conditions (e.g. tuning.validation_conditions).
      config: TuneConfig (the flight model's settings; default TuneConfig()).
      margin: fly each candidate also with all gains (1 + margin) times higher (0: off).
      grid: (K, 6, 3) candidate stacks.

    Host-level; one compiled call flies the baseline and the 2K candidate gain sets.
    """
    config = tuning.TuneConfig() if config is None else config
    if margin < 0:
        raise InputError(f"refine: margin {margin}; use >= 0")
    grid = refine_grid(gains) if grid is None else np.asarray(grid, np.float32)
    if grid.ndim != 3 or grid.shape[1:] != (len(control.GAIN_NAMES), 3) or not len(grid):
        raise InputError(f"refine: grid must be (K, 6, 3) gain stacks, got {grid.shape}")
    stacks = np.concatenate([np.asarray(baseline.stack())[None], grid, (1.0 + margin) * grid])
    rmse = tuning.per_reference_rmse(stacks, validation, conditions, config)
    k = len(grid)
    base, nominal, high = rmse[0], rmse[1 : k + 1], rmse[k + 1 :]
    qualified = np.all(nominal <= base[None], axis=1)
    score = np.where(qualified, np.log(nominal).mean(1) + np.log(high).mean(1), np.inf)
    index = int(np.argmin(score)) if qualified.any() else -1
    chosen = gains if index < 0 else control.Gains.unstack(jnp.asarray(grid[index]))
    flights = len(stacks) * int(np.prod(jax.tree.leaves(conditions)[0].shape[:2]))
    return RefineResult(
        gains=chosen, index=index, grid=grid, val_rmse=nominal, val_rmse_margin=high,
        baseline_rmse=base, score=score, flights=flights,
    )  # fmt: skip

"""The whole `p2a tune` job as one library function: gradient search, structured refinement on
validation, a before / after evaluation on both sets and the hover-recovery check.

    optimise (Adam, early stopping on validation) -> gain_refine (on the same validation flights)
      -> before / gradient / after RMSE per reference on both sets, under fixed conditions
      -> hover recovery radius before and after (tracking RMSE cannot see a shrunken region of
         attraction)

`tune` is host-level, like mission.fly: every stage is a compiled pure function of the modules it
calls; progress goes to callbacks, nothing is printed or written (the CLI writes gains.json,
tuning.json from `TuneResult.summary()` and the plot).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from p2a_jax.flight import control, recovery
from p2a_jax.runtime import keys
from p2a_jax.tuning.config import ScheduleConfig, TuneConfig
from p2a_jax.tuning.flight import evaluate_gains, validation_conditions
from p2a_jax.tuning.gain_refine import RefineResult, refine
from p2a_jax.tuning.optimiser import OptimiseResult, optimise
from p2a_jax.tuning.references import ScenarioSet


def _quiet(_: str) -> None:
    pass


@dataclasses.dataclass(frozen=True)
class TuneResult:
    """What `tune` produced (host-side numbers; RMSE in m, times in s).

    Attributes:
      gains: the tuned gains (the refinement's pick, or the gradient's when it kept them or was
        off).
      init_gains: the baseline (plain gains) the search started from and compared with.
      gradient: the optimiser's result (its gains, curves, validation draws).
      refined: the refinement's result, or None when it was off.
      seed: the PRNG seed.
      config: the settings.
      train_names, validation_names: the references of both sets.
      rmse: {"train" | "validation": {reference | "mean": {"rmse_before_m", "rmse_gradient_m",
        "rmse_after_m"[, "crashed_before", "crashed_after"]}}}, each the mean over that set's fixed
        evaluation conditions.
      recovery: {"before" | "after": recovery.RecoveryResult} of init_gains and gains.
      wall_times: stage -> wall-clock s.
    """

    gains: control.Gains
    init_gains: control.Gains
    gradient: OptimiseResult
    refined: RefineResult | None
    seed: int
    config: TuneConfig
    train_names: tuple[str, ...]
    validation_names: tuple[str, ...]
    rmse: dict
    recovery: dict
    wall_times: dict

    def summary(self) -> dict:
        """tuning.json: the settings, the search's curves, the refinement's pick, the before /
        after table, the recovery radii and the gains."""
        g, r = self.gradient, self.refined
        refine_info = None
        if r is not None:
            refine_info = {
                "margin": self.config.refine.margin,
                "candidates": len(r.grid),
                "index": r.index,
                "factors_kp_xy_z_kd_xy_ki": r.factors,
                "recovery_radius_m": self.config.refine.recovery_radius,
                "rollouts_used": r.flights,
                "validation_rmse_baseline_m": r.baseline_rmse,
                "validation_rmse_m": None if r.index < 0 else r.val_rmse[r.index],
                "gradient_gains": g.gains.to_dict(),
            }
        return {
            "references": list(self.train_names),
            "validation_references": list(self.validation_names),
            "seed": self.seed,
            "config": self.config,
            "best_step": g.best_step,
            "steps_run": g.steps_run,
            "stopped_early": g.stopped_early,
            "rollouts_used": g.rollouts_used,
            "validation_rollouts_used": g.val_rollouts_used,
            "loss_history": g.loss,
            "grad_norm_history": g.grad_norm,
            "validation_steps": g.val_steps,
            "validation_select": self.config.optimiser.select,
            "validation_score": g.val_score,
            "refine": refine_info,
            "rmse": self.rmse,
            "recovery": {
                "radii_m": list(recovery.DEFAULT_RADII),
                **{f"least_radius_{k}_m": v.min_radius for k, v in self.recovery.items()},
                **{f"radius_{k}_m": v.radius for k, v in self.recovery.items()},
            },
            "gains": self.gains.to_dict(),
            "init_gains": self.init_gains.to_dict(),
            "compile_s": g.compile_s,
            "run_s": g.run_s,
            "wall_times_s": self.wall_times,
        }


def _compare(init, gradient, after, sets, key, config: TuneConfig) -> dict:
    """Before / gradient / after RMSE per reference on each set, under fixed conditions of its
    own (per reference, the mean over them)."""
    report = {}
    for label, scen in sets:
        conds = validation_conditions(
            keys.fold_in(key, 7), config.flight, config.optimiser.val_conditions, scen
        )
        args = (scen, conds, config.flight, config.objective)
        before = evaluate_gains(init, *args)
        grad = evaluate_gains(gradient, *args)
        # The refinement may keep the gradient's gains (or be off): nothing new to fly then.
        final = grad if after is gradient else evaluate_gains(after, *args)
        report[label] = {
            name: {
                "rmse_before_m": float(before.pos_rmse[i].mean()),
                "rmse_gradient_m": float(grad.pos_rmse[i].mean()),
                "rmse_after_m": float(final.pos_rmse[i].mean()),
                "crashed_before": int(before.crashed[i].sum()),
                "crashed_after": int(final.crashed[i].sum()),
            }
            for i, name in enumerate(scen.names)
        }
        report[label]["mean"] = {
            "rmse_before_m": float(before.pos_rmse.mean()),
            "rmse_gradient_m": float(grad.pos_rmse.mean()),
            "rmse_after_m": float(final.pos_rmse.mean()),
        }
    return report


def tune(
    train: ScenarioSet,
    validation: ScenarioSet,
    init_gains: control.Gains | None = None,
    seed: int = 0,
    config: TuneConfig = TuneConfig(),
    inner=None,
    progress: Callable[[str], None] = _quiet,
    on_step: Callable[[int, float, float], None] | None = None,
) -> TuneResult:
    """Tune the 18 gains as `p2a tune` does.

    Args:
      train: training scenarios (e.g. `references.reference_sets(...)[0]`).
      validation: held-out scenarios for early stopping and the refinement's pick.
      init_gains: the start (every row of config.schedule's table) and the baseline that no
        reference may be worse than (default the report's gains); a GainSchedule starts the search
        as it is, against the report's gains.
      seed: PRNG seed (training flights, validation and evaluation conditions).
      config: TuneConfig.
      inner: control.InnerLoopParams (default InnerLoopParams.default()).
      progress: called with one line per stage.
      on_step: called after every optimiser step with (step, objective, validation RMSE).

    Raises:
      InputError: for settings or references that cannot be flown.
    """
    start, baseline = _start_and_baseline(init_gains, config)
    key = keys.seeded(seed)
    wall_times = {}
    grad = _gradient_stage(
        train, validation, start, baseline, key, seed, config, inner, progress, on_step
    )
    wall_times["optimise_compile"], wall_times["optimise"] = grad.compile_s, grad.run_s
    gains, refined = grad.gains, None
    if config.refine.enabled:
        refined, wall_times["refine"] = _refine_stage(grad, baseline, validation, config, progress)
        gains = refined.gains
    t0 = time.perf_counter()
    rmse = _compare(
        baseline, grad.gains, gains, (("train", train), ("validation", validation)), key, config
    )
    wall_times["evaluate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    settle = _recovery_before_after(baseline, gains)
    wall_times["recovery"] = time.perf_counter() - t0
    progress(
        f"recovery   hover settles from rest at offsets up to {settle['after'].min_radius:.2f} m "
        f"in every direction ({settle['before'].min_radius:.2f} m before tuning)"
    )
    return TuneResult(
        gains=gains,
        init_gains=baseline,
        gradient=grad,
        refined=refined,
        seed=seed,
        config=config,
        train_names=train.names,
        validation_names=validation.names,
        rmse=rmse,
        recovery=settle,
        wall_times=wall_times,
    )


def schedule_start(schedule: ScheduleConfig, gains):
    """The schedule `schedule` starts from: every row `gains` (plain gains when its variable is
    None)."""
    if schedule.variable is None:
        return gains
    return control.GainSchedule.of([gains] * len(schedule.knots), schedule.knots, schedule.variable)


def log_upper_bound(schedule: ScheduleConfig, start, baseline: control.Gains) -> np.ndarray | None:
    """The box constraint on theta = log(gains) (start's stack shape), or None: +inf except,
    with schedule.soft_cap on a schedule, the last row at log(baseline) where the baseline is
    > 0."""
    if not (schedule.soft_cap and isinstance(start, control.GainSchedule)):
        return None
    upper = np.full(np.shape(start.stack()), np.inf, np.float32)
    base = np.asarray(baseline.stack(), np.float32)
    upper[-1] = np.where(base > 0, np.log(np.where(base > 0, base, 1.0)), np.inf)
    return upper


def _start_and_baseline(
    init_gains, config: TuneConfig
) -> tuple[control.Gains | control.GainSchedule, control.Gains]:
    """(start, baseline) of `tune`'s init_gains: plain Gains (default the report's) start every
    row of config.schedule's table and are the baseline; a GainSchedule starts as it is, against
    the report's gains."""
    init = control.Gains.report() if init_gains is None else init_gains
    if isinstance(init, control.Gains):
        return schedule_start(config.schedule, init), init
    return init, control.Gains.report()


def _gradient_stage(
    train, validation, start, baseline, key, seed: int, config: TuneConfig, inner, progress, on_step
) -> OptimiseResult:
    """`optimise` of the training flights from `start` (Gains or a GainSchedule), early stopping
    on `validation`, theta held under config.schedule's log-gain bound against `baseline`; one
    progress line of the settings before and one of the outcome after."""
    opt = config.optimiser
    progress(
        f"tune       {opt.steps} steps x {opt.batch} flights of {config.objective.horizon} steps "
        f"(window {config.objective.window or config.objective.horizon}), {opt.method} lr "
        f"{opt.learning_rate:g}, seed {seed}"
    )
    grad = optimise(
        train,
        start,
        key,
        config.flight,
        config.objective,
        opt,
        validation,
        inner,
        on_step=on_step,
        baseline=baseline,
        upper=log_upper_bound(config.schedule, start, baseline),
    )
    progress(
        f"           {grad.steps_run} steps, {grad.rollouts_used} training flights, best step "
        f"{grad.best_step} (compile {grad.compile_s:.1f} s, run {grad.run_s:.1f} s)"
    )
    return grad


def _refine_stage(
    grad: OptimiseResult, baseline, validation, config: TuneConfig, progress
) -> tuple[RefineResult, float]:
    """(refinement, s it took): gain_refine.refine of the gradient's gains against `baseline` on
    the validation flights the gradient search selected on, with a progress line of its pick."""
    t0 = time.perf_counter()
    refined = refine(
        grad.gains,
        baseline,
        validation,
        grad.val_draws,
        config.flight,
        config.objective,
        config.refine,
    )
    seconds = time.perf_counter() - t0
    pick = (
        "kept the gradient's gains (no candidate beat them with no reference worse)"
        if refined.factors is None
        else "x/y pos kp x{:g}, z kp x{:g}, x/y pos kd x{:g}, ki x{:g}".format(*refined.factors)
    )
    progress(
        f"refine     {len(refined.grid)} candidates on validation (also at "
        f"x{1 + config.refine.margin:g} gains): {pick}; {refined.flights} flights, "
        f"{seconds:.1f} s"
    )
    return refined, seconds


def _recovery_before_after(baseline, gains) -> dict:
    """{"before": baseline's, "after": gains'} recovery.RecoveryResult over
    recovery.DEFAULT_RADII (m)."""
    return {
        label: recovery.recovery(g, recovery.DEFAULT_RADII)
        for label, g in (("before", baseline), ("after", gains))
    }

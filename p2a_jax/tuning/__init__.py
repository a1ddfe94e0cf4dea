"""Gradient-based tuning of the 18 PID gains with optax, the random-search baseline and the
structured refinement, all flying through rollout's one flight step.

    config      ObjectiveConfig, OptimiserConfig, RefineConfig, ScheduleConfig, PerFlightConfig,
                TuneConfig and the reference families' names (no JAX)
    references  the reference library (train / validation / test splits) and scenarios
    flight      tuning flights and their scores, conditions, the batch objective, evaluation
    optimiser   Adam and L-BFGS as (init, step) pairs, and the driver with early stopping
    search      the random search at a fixed flight budget
    gain_refine the structured refinement picked on validation
    envelope    the flight envelope: references from hovers to 3 m/s corners, three splits
    pipeline    `tune`: the whole `p2a tune` job
    per_flight  `tune_on_reference`: gains tuned on the reference about to be flown
"""

from p2a_jax.runtime import lazy

#: Every name the package exports -> the module that defines it (imported on first use).
_EXPORTS = {
    "FlightConfig": "p2a_jax.flight.config",
    "Conditions": "p2a_jax.flight.disturbance",
    "draw_conditions": "p2a_jax.flight.disturbance",
    "nominal_conditions": "p2a_jax.flight.disturbance",
    "sample_conditions": "p2a_jax.flight.disturbance",
    "FAMILIES": "p2a_jax.tuning.config",
    "LADDER": "p2a_jax.tuning.config",
    "ObjectiveConfig": "p2a_jax.tuning.config",
    "OptimiserConfig": "p2a_jax.tuning.config",
    "PerFlightConfig": "p2a_jax.tuning.config",
    "RefineConfig": "p2a_jax.tuning.config",
    "ScheduleConfig": "p2a_jax.tuning.config",
    "TuneConfig": "p2a_jax.tuning.config",
    "build_envelope": "p2a_jax.tuning.envelope",
    "envelope_sets": "p2a_jax.tuning.envelope",
    "FlightStats": "p2a_jax.tuning.flight",
    "constraint_excess": "p2a_jax.tuning.flight",
    "evaluate_gains": "p2a_jax.tuning.flight",
    "flat_flights": "p2a_jax.tuning.flight",
    "gains_from_params": "p2a_jax.tuning.flight",
    "gains_from_stack": "p2a_jax.tuning.flight",
    "make_batch_loss": "p2a_jax.tuning.flight",
    "make_evaluator": "p2a_jax.tuning.flight",
    "make_flight": "p2a_jax.tuning.flight",
    "make_gains_loss": "p2a_jax.tuning.flight",
    "objective_value": "p2a_jax.tuning.flight",
    "params_from_gains": "p2a_jax.tuning.flight",
    "per_reference_rmse": "p2a_jax.tuning.flight",
    "validation_conditions": "p2a_jax.tuning.flight",
    "RefineResult": "p2a_jax.tuning.gain_refine",
    "grid_factors": "p2a_jax.tuning.gain_refine",
    "refine": "p2a_jax.tuning.gain_refine",
    "refine_grid": "p2a_jax.tuning.gain_refine",
    "Method": "p2a_jax.tuning.optimiser",
    "OptimiseResult": "p2a_jax.tuning.optimiser",
    "StepInfo": "p2a_jax.tuning.optimiser",
    "adam": "p2a_jax.tuning.optimiser",
    "lbfgs": "p2a_jax.tuning.optimiser",
    "optimise": "p2a_jax.tuning.optimiser",
    "validation_draws": "p2a_jax.tuning.optimiser",
    "GainCandidate": "p2a_jax.tuning.per_flight",
    "PerFlightResult": "p2a_jax.tuning.per_flight",
    "tune_on_reference": "p2a_jax.tuning.per_flight",
    "TuneResult": "p2a_jax.tuning.pipeline",
    "tune": "p2a_jax.tuning.pipeline",
    "DEFAULT_REFERENCES": "p2a_jax.tuning.references",
    "Scenario": "p2a_jax.tuning.references",
    "ScenarioSet": "p2a_jax.tuning.references",
    "build_references": "p2a_jax.tuning.references",
    "constant_acceleration": "p2a_jax.tuning.references",
    "cut_to": "p2a_jax.tuning.references",
    "helix": "p2a_jax.tuning.references",
    "hover": "p2a_jax.tuning.references",
    "line": "p2a_jax.tuning.references",
    "make_scenario": "p2a_jax.tuning.references",
    "random_map_path": "p2a_jax.tuning.references",
    "random_spline": "p2a_jax.tuning.references",
    "reference_sets": "p2a_jax.tuning.references",
    "stack_scenarios": "p2a_jax.tuning.references",
    "RandomSearchConfig": "p2a_jax.tuning.search",
    "RandomSearchResult": "p2a_jax.tuning.search",
    "random_search": "p2a_jax.tuning.search",
    "sample_candidates": "p2a_jax.tuning.search",
    "score_candidates": "p2a_jax.tuning.search",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy.exports(__name__, _EXPORTS)

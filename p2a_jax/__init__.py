"""p2a-jax: plan (batched RRT*), smooth (cubic / minimum-snap splines) and fly (the course's
cascaded PID on a simulated Tello) through a known forest of boxes, vectorised in JAX.

The public API, by stage (every pure core is a factory whose function the caller jits, vmaps or
differentiates):

    maps        load_map, parse_map, inflate, World, make_forest
    planning    solve (Solution: best path, every planner's costs and raw_costs), make_solver,
                make_planner, RRTStarConfig
    smoothing   cubic, min_snap, refine_trajectory, evaluate, Trajectory
    flight      Gains, fly_batch (B gain sets in one call), stack_gains, make_rollout,
                make_evaluate, RolloutConfig, Reference, make_reference, read_reference (a course
                CSV file -> Reference), FlightLog, FlightMetrics
    the jobs    fly (plan -> smooth -> fly -> verify), tune (the gains, with optax)
    sweeps      sharded_map, sweep_gains
"""

from __future__ import annotations

import importlib

#: The public API: name -> (module, attribute). Loaded on first use (PEP 562), so that
#: `import p2a_jax` (and the command line's --help, --version and `maps`) does not import JAX.
_API = {
    "Gains": ("p2a_jax.flight.control", "Gains"),
    "InnerLoopParams": ("p2a_jax.flight.control", "InnerLoopParams"),
    "FlightLog": ("p2a_jax.flight.rollout", "FlightLog"),
    "FlightMetrics": ("p2a_jax.flight.rollout", "FlightMetrics"),
    "Reference": ("p2a_jax.flight.rollout", "Reference"),
    "RolloutConfig": ("p2a_jax.flight.rollout", "RolloutConfig"),
    "fly_batch": ("p2a_jax.flight.rollout", "fly_batch"),
    "make_evaluate": ("p2a_jax.flight.rollout", "make_evaluate"),
    "make_reference": ("p2a_jax.flight.rollout", "make_reference"),
    "make_rollout": ("p2a_jax.flight.rollout", "make_rollout"),
    "stack_gains": ("p2a_jax.flight.rollout", "stack_gains"),
    "MissionConfig": ("p2a_jax.mission.pipeline", "MissionConfig"),
    "MissionResult": ("p2a_jax.mission.pipeline", "MissionResult"),
    "fly": ("p2a_jax.mission.pipeline", "fly"),
    "read_reference": ("p2a_jax.output.io", "read_reference"),
    "sharded_map": ("p2a_jax.parallel.sweep", "sharded_map"),
    "sweep_gains": ("p2a_jax.parallel.sweep", "sweep_gains"),
    "RRTStarConfig": ("p2a_jax.planning.rrt_star", "RRTStarConfig"),
    "make_planner": ("p2a_jax.planning.rrt_star", "make_planner"),
    "make_solver": ("p2a_jax.planning.rrt_star", "make_solver"),
    "solve": ("p2a_jax.planning.solver", "solve"),
    "Trajectory": ("p2a_jax.trajectory.spline", "Trajectory"),
    "cubic": ("p2a_jax.trajectory.spline", "cubic"),
    "evaluate": ("p2a_jax.trajectory.spline", "evaluate"),
    "min_snap": ("p2a_jax.trajectory.spline", "min_snap"),
    "refine_trajectory": ("p2a_jax.trajectory.spline", "refine"),
    "TuneConfig": ("p2a_jax.tuning", "TuneConfig"),
    "TuneResult": ("p2a_jax.tuning", "TuneResult"),
    "tune": ("p2a_jax.tuning", "tune"),
    "tune_on_reference": ("p2a_jax.tuning", "tune_on_reference"),
    "make_forest": ("p2a_jax.world.forest", "make_forest"),
    "load_map": ("p2a_jax.world.mapfile", "load_map"),
    "parse_map": ("p2a_jax.world.mapfile", "parse_map"),
    "World": ("p2a_jax.world.model", "World"),
    "inflate": ("p2a_jax.world.model", "inflate"),
}

__all__ = sorted([*_API, "__version__"])


def _version() -> str:
    """The installed distribution's version (package metadata: read on first use, since that
    takes longer than starting the command line)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("p2a-jax")
    except PackageNotFoundError:  # imported from a source tree that was never installed
        return "0.0.0+unknown"


def __getattr__(name: str):
    """The public API's names and __version__, looked up when first asked for (then kept in the
    module)."""
    if name == "__version__":
        globals()[name] = value = _version()
        return value
    if name not in _API:
        raise AttributeError(f"module 'p2a_jax' has no attribute {name!r}")
    module, attribute = _API[name]
    value = getattr(importlib.import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_API, "__version__"})

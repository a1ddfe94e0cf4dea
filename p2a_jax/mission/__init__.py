"""The main job: plan, time the candidates, choose the fastest safe and robust flight, improve it
through the closed loop, fly it and verify it, as a pipeline of stages.

    pipeline     fly: the stages in order
    config       MissionConfig, the trajectory kinds and timing strategies
    results      Candidate, SpeedTrial, MissionResult (and its summary.json)
    stages       the frozen dataclasses the stages pass on (Problem, Planned, CandidatePool,
                 FlightSetup, Flown, Choice, FinalFlight)
    planner      the problem read and a path planned with the widest margin that works
    candidates   the timed trajectories of the timing strategy
    flights      every candidate flown with every gain set at once
    choice       the robust choice under randomised re-flights
    improve      the stretch of faster failed flights and the closed-loop refinement
    closed_loop  the closed-loop refinement of the kept flight's segment durations
    verify       the final flight and its host re-check
"""

from p2a_jax.runtime import lazy

#: Every name the package exports -> the module that defines it (imported on first use).
_EXPORTS = {
    "candidate_factors": "p2a_jax.mission.candidates",
    "MissionConfig": "p2a_jax.mission.config",
    "RefineConfig": "p2a_jax.mission.config",
    "TIMINGS": "p2a_jax.mission.config",
    "TRAJECTORIES": "p2a_jax.mission.config",
    "flight_world": "p2a_jax.mission.flights",
    "step_bucket": "p2a_jax.mission.flights",
    "fly": "p2a_jax.mission.pipeline",
    "Candidate": "p2a_jax.mission.results",
    "MissionResult": "p2a_jax.mission.results",
    "SpeedTrial": "p2a_jax.mission.results",
    "point_mass_time": "p2a_jax.mission.results",
    "verify_flight": "p2a_jax.mission.verify",
}

__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy.exports(__name__, _EXPORTS)

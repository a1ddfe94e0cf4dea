"""The final flight and its verification: the kept flight flown once more with the full log (only
as long as it needs), then its flown robot cuboid re-checked on the host with the exact segment
test, independently of the in-scan check."""

from __future__ import annotations

import functools
from collections.abc import Callable

import jax
import numpy as np

from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight import rollout as ro
from p2a_jax.mission.flights import references
from p2a_jax.mission.stages import Choice, FinalFlight, FlightSetup
from p2a_jax.runtime import host, trace_cache
from p2a_jax.runtime.walltime import compile_cached, run_timed
from p2a_jax.world import broadphase, geometry
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, World


def final_flight(
    setup: FlightSetup, choice: Choice, progress: Callable[[str], None]
) -> FinalFlight:
    """The kept flight (choice.chosen) flown with its gains and the full log, its metrics, and
    `verify_flight` of it against the map."""
    config = setup.config
    one, steps = references([choice.candidate], config.dt, config.settle_time)
    ref = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], one)
    rollout_config = ro.RolloutConfig(
        steps=steps, dt=config.dt, goal_tolerance=config.goal_tolerance
    )
    simulate = _simulator(rollout_config)
    init = quad.rest_state(setup.start)
    fargs = (
        choice.gains(setup),
        ref,
        init,
        quad.QuadParams.tello(),
        setup.flown_in,
        host.device_array(np.zeros(3)),
    )
    compiled, compile_s = compile_cached(
        simulate,
        *fargs,
        compiler_options=ro.compiler_options(),
        label="flight",
        static=("simulate", rollout_config),
    )
    log, run_s = run_timed(compiled, *fargs)
    log = jax.device_get(log)
    metrics = jax.device_get(_metrics(log, ref, rollout_config))
    verified = verify_flight(setup.world, log)
    progress(
        f"fly        {float(metrics.goal_time):.2f} s to the goal, "
        f"RMSE {float(metrics.pos_rmse):.3f} m,"
        f" {'collision-free' if verified and not metrics.collided else 'COLLISION'}"
    )
    return FinalFlight(
        log=log,
        metrics=metrics,
        verified=verified,
        wall_times={"flight_compile": compile_s, "flight": run_s},
    )


def verify_flight(world: World, log: ro.FlightLog) -> bool:
    """Re-check a flown log on the host: every step-to-step segment of the robot cuboid's centre,
    the last step to the final state included, against the world inflated by the robot (exact
    slab test; through the broad phase on large maps: `world.grid` when it reaches the robot
    cuboid, else one built here, which changes no answer)."""
    pos = np.concatenate([np.asarray(log.pos, np.float32), np.asarray(log.final.pos)[None]])
    cspace = broadphase.inflate(world, ROBOT_HALF_EXTENTS)
    return bool(np.all(np.asarray(geometry.segments_free(pos[:-1], pos[1:], cspace))))


_metrics = trace_cache.persistent_jit(ro.metrics, "metrics", static_argnames=("config",))


@functools.lru_cache(maxsize=16)
def _simulator(config: ro.RolloutConfig):
    return ro.make_rollout(config)

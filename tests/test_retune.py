"""retune.py, the mission's per-flight tuning stages: whatever gains are kept are what the final
flight flies (the same flight flown again with them gives the same log); an acceptance nothing
can pass leaves the kept gains and flies no tuned flight; the stages' wall times are recorded."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p2a_jax import mission
from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight import rollout as ro
from p2a_jax.flight.control import Gains
from p2a_jax.mission.flights import references
from p2a_jax.tuning import PerFlightConfig
from p2a_jax.world.mapfile import parse_map
from tests.test_mission import GOAL, SMALL_MAP, START

# A search small enough for a test: its compiled programs are what the suite pays for.
TINY = PerFlightConfig(steps=6, batch=2, window=200, val_every=2, val_conditions=2, held_out=4)


def _fly(tuning: PerFlightConfig):
    config = mission.MissionConfig(
        planners=2,
        iterations=400,
        refine=mission.RefineConfig(enabled=False),
        tune_gains=True,
        tuning=tuning,
        report_gains=False,
    )
    lines = []
    result = mission.fly(parse_map(SMALL_MAP), START, GOAL, 1, config=config, progress=lines.append)
    return result, lines


@pytest.fixture(scope="module")
def tuned():
    return _fly(TINY)


def test_the_stage_runs_and_is_timed(tuned):
    result, lines = tuned
    assert result.success
    assert any(line.startswith("tune ") for line in lines)
    assert result.wall_times["tune"] > 0.0
    assert result.summary()["gain_tuning_s"] == result.wall_times["tune"]


def test_the_final_flight_flies_the_kept_gains(tuned):
    """Whatever was kept (tuned or not), the log is the kept candidate flown with result.gains:
    fly it again here and compare."""
    result, _ = tuned
    trial = result.trials[result.chosen]
    config = result.config
    candidate = result.candidates[trial.candidate]
    refs, steps = references([candidate], config.dt, config.settle_time)
    ref = jax.tree_util.tree_map(lambda x: x[0], refs)
    rc = ro.RolloutConfig(steps=steps, dt=config.dt, goal_tolerance=config.goal_tolerance)
    log = ro.make_rollout(rc)(
        result.gains,
        ref,
        quad.rest_state(jnp.asarray(result.start, jnp.float32)),
        quad.QuadParams.tello(),
        mission.flight_world(result.world),
        jnp.zeros(3, jnp.float32),
    )
    np.testing.assert_allclose(np.asarray(log.pos), result.log.pos, atol=1e-5)
    if ", tuned" in trial.gains:
        assert not np.allclose(result.gains.stack(), Gains.tuned().stack())


def test_an_acceptance_nothing_passes_keeps_the_gains(tuned):
    strict = dataclasses.replace(TINY, min_improvement=0.99)
    result, lines = _fly(strict)
    assert result.trials[result.chosen].gains == "given"
    np.testing.assert_array_equal(result.gains.stack(), Gains.tuned().stack())
    assert any("none better on the held-out conditions" in line for line in lines)
    assert "tune_flights" not in result.wall_times

"""tuning/flight.py: the flight against rollout.make_evaluate, gradients against central
differences, the gain margin against flights flown alone, and the gain parametrisation."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tuning_setup import FLIGHT, OBJECTIVE, STEPS, offset_conditions

from p2a_jax import tuning
from p2a_jax.errors import InputError
from p2a_jax.flight import control
from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight import rollout as ro
from p2a_jax.tuning.flight import CLEARANCE_CAP, flown_steps


@pytest.mark.parametrize("lead", [0.0, 0.2])
def test_flight_matches_rollout_evaluate(scenarios, lead):
    """One flight step for both: with every weight 1 the RMSEs and flags equal make_evaluate's,
    on the reference with its acceleration feed-forward led as FlightConfig.feedforward_lead
    says."""
    scen = jax.tree.map(lambda x: x[1], scenarios.scenarios)
    cond = offset_conditions(STEPS)
    gains = control.Gains.report()
    flight = dataclasses.replace(FLIGHT, feedforward_lead=lead)
    mine = jax.jit(tuning.make_flight(flight, OBJECTIVE, STEPS, 0))(gains, scen, cond)
    rc = ro.RolloutConfig(steps=STEPS, runaway_distance=FLIGHT.runaway_distance)
    params = quad.QuadParams.tello(mass=0.088, thrust_scale=0.95)
    init = quad.rest_state(scen.reference.pos[0] + cond.offset)
    theirs = jax.jit(ro.make_evaluate(rc))(
        gains,
        ro.lead_feedforward(scen.reference, lead, FLIGHT.dt),
        init,
        params,
        scen.world,
        cond.wind,
    )
    np.testing.assert_allclose(mine.pos_rmse, theirs.pos_rmse, rtol=1e-5)
    np.testing.assert_allclose(mine.vel_rmse, theirs.vel_rmse, rtol=1e-5)
    np.testing.assert_allclose(mine.max_pos_error, theirs.max_pos_error, rtol=1e-5)
    # Tuning flights record clearance up to tuning.flight.CLEARANCE_CAP.
    want = min(float(theirs.min_clearance), CLEARANCE_CAP)
    np.testing.assert_allclose(mine.min_clearance, want, rtol=1e-6)
    assert bool(mine.diverged) == bool(theirs.diverged) is False
    assert bool(mine.collided) == bool(theirs.collided) is False


def test_gradient_matches_central_differences(scenarios):
    """d objective / d theta (whole flight, no truncation) against central differences."""
    loss = tuning.make_batch_loss(FLIGHT, OBJECTIVE, steps=STEPS, window=0)
    # A small offset keeps every clamp (velocity, acceleration, rate, torque, motors) unsaturated,
    # where the flight is smooth in the gains and central differences are accurate.
    conds = jax.tree.map(lambda x: jnp.stack([x, x]), offset_conditions(STEPS, (0.03, -0.02, 0.01)))
    theta = tuning.params_from_gains(control.Gains.report(), 0.1)
    f = jax.jit(lambda t: loss(t, scenarios.scenarios, conds)[0])
    grad = np.asarray(jax.jit(jax.grad(f))(theta))
    h = 3e-3  # the inner loop's estimates curve the objective: 1e-2 is outside the linear range
    for idx in [(0, 0), (0, 2), (2, 1), (3, 0), (3, 2), (4, 2)]:
        e = np.zeros((6, 3), np.float32)
        e[idx] = h
        fd = (float(f(theta + e)) - float(f(theta - e))) / (2 * h)
        tol = 1e-3 * float(np.abs(grad).max())
        assert fd == pytest.approx(float(grad[idx]), rel=3e-2, abs=tol), idx
    assert np.abs(grad).max() > 0


def test_gain_margin_flies_every_other_flight_with_higher_gains(scenarios):
    """gain_margin m: the batch objective is the mean of flight 0 at the gains and flight 1 at
    (1 + m) times the gains, each flown alone by make_flight; m = 0 is the plain loss; bad m is
    refused."""
    conds = jax.tree.map(lambda x: jnp.stack([x, x]), offset_conditions(STEPS, (0.05, -0.02, 0.01)))
    theta = tuning.params_from_gains(control.Gains.report(), 0.1)
    margin = dataclasses.replace(OBJECTIVE, gain_margin=0.5)
    value, stats = jax.jit(tuning.make_batch_loss(FLIGHT, margin, steps=STEPS, window=0))(
        theta, scenarios.scenarios, conds
    )
    flight = jax.jit(tuning.make_flight(FLIGHT, OBJECTIVE, STEPS, 0))
    pick = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    gains = tuning.gains_from_params(theta)
    higher = jax.tree.map(lambda g: 1.5 * g, gains)
    j0 = flight(gains, pick(scenarios.scenarios, 0), pick(conds, 0)).loss
    j1 = flight(higher, pick(scenarios.scenarios, 1), pick(conds, 1)).loss
    np.testing.assert_allclose(stats.loss, [j0, j1], rtol=1e-5)
    np.testing.assert_allclose(value, 0.5 * (j0 + j1), rtol=1e-5)  # objective.loss == "mean"
    plain = tuning.make_batch_loss(FLIGHT, OBJECTIVE, steps=STEPS, window=0)(
        theta, scenarios.scenarios, conds
    )
    j1_plain = flight(gains, pick(scenarios.scenarios, 1), pick(conds, 1)).loss
    np.testing.assert_allclose(plain[1].loss, [j0, j1_plain], rtol=1e-5)
    assert abs(float(j1) - float(j1_plain)) > 1e-6 * abs(float(j1_plain))
    with pytest.raises(InputError, match="gain_margin"):
        tuning.ObjectiveConfig(gain_margin=-0.1)


def test_flown_steps_end_with_the_window_of_the_last_weighted_sample():
    """flight.flown_steps: hand-worked masks, the batch's latest weighted sample counting."""
    mask = np.zeros((2, 200), np.float32)
    mask[0, :35] = 1.0
    mask[1, 10:41] = 0.5  # its last weighted sample is step 40, the first of window 2
    assert int(flown_steps(jnp.asarray(mask[:1]), 40)) == 40
    assert int(flown_steps(jnp.asarray(mask), 40)) == 80
    assert int(flown_steps(jnp.zeros((3, 200)), 40)) == 40  # at least one window
    assert int(flown_steps(jnp.ones(200), 40)) == 200


def test_skip_padding_scores_a_padded_batch_as_at_its_own_length(scenarios):
    """ObjectiveConfig.skip_padding: the batch padded with weightless samples to twice its
    windows flies only through its last weighted window, so the objective, each flight's stats
    (the saturation per flown step) and the gradient are those at its own length; the evaluator
    too. Without it the padding is flown and counted."""
    padded = tuning.cut_to(scenarios, 2 * STEPS)
    wide = dataclasses.replace(OBJECTIVE, horizon=2 * STEPS)
    skip = dataclasses.replace(wide, skip_padding=True)
    cond = offset_conditions(2 * STEPS, (0.3, -0.2, 0.1))  # large: the motors clip at first
    long_conds = jax.tree.map(lambda x: jnp.stack([x, x]), cond)
    short_conds = dataclasses.replace(long_conds, wind=long_conds.wind[:, :STEPS])
    theta = tuning.params_from_gains(control.Gains.report(), 0.1)

    def score(objective, scen, conds):
        loss = tuning.make_batch_loss(FLIGHT, objective)
        return jax.jit(jax.value_and_grad(loss, has_aux=True))(theta, scen.scenarios, conds)

    (value, stats), grad = score(OBJECTIVE, scenarios, short_conds)
    (value_s, stats_s), grad_s = score(skip, padded, long_conds)
    # Only the flown padding's statistics are read: no gradient needed.
    _, stats_w = jax.jit(tuning.make_batch_loss(FLIGHT, wide))(theta, padded.scenarios, long_conds)
    assert float(np.max(stats.saturated_fraction)) > 0.0
    np.testing.assert_allclose(value_s, value, rtol=1e-6)
    np.testing.assert_allclose(grad_s, grad, rtol=1e-4, atol=1e-6 * float(jnp.abs(grad).max()))
    for field in ("loss", "pos_rmse", "saturation", "saturated_fraction", "min_clearance"):
        np.testing.assert_allclose(getattr(stats_s, field), getattr(stats, field), rtol=1e-5)
    # Flown, the padding counts: a per-padded-step fraction with the padding's own clipping.
    assert not np.allclose(stats_w.saturated_fraction, stats.saturated_fraction, rtol=1e-3)
    evaluated = tuning.evaluate_gains(
        control.Gains.report(), padded, jax.tree.map(lambda x: x[:, None], long_conds), FLIGHT, skip
    )
    alone = tuning.evaluate_gains(
        control.Gains.report(),
        scenarios,
        jax.tree.map(lambda x: x[:, None], short_conds),
        FLIGHT,
        dataclasses.replace(OBJECTIVE, window=40),
    )
    np.testing.assert_allclose(evaluated.pos_rmse, alone.pos_rmse, rtol=1e-5)
    np.testing.assert_allclose(evaluated.saturated_fraction, alone.saturated_fraction, rtol=1e-5)
    with pytest.raises(InputError, match="skip_padding"):
        tuning.ObjectiveConfig(horizon=80, window=0, skip_padding=True)


def test_gains_stay_positive_and_round_trip():
    theta = jnp.asarray(np.linspace(-30.0, 10.0, 18).reshape(6, 3), jnp.float32)
    gains = tuning.gains_from_params(theta).stack()
    assert bool(jnp.all(gains > 0)) and bool(jnp.all(jnp.isfinite(gains)))
    report = control.Gains.report()
    back = tuning.gains_from_params(tuning.params_from_gains(report, 0.05)).stack()
    expect = np.where(np.asarray(report.stack()) > 0, report.stack(), 0.05)
    np.testing.assert_allclose(back, expect, rtol=1e-6)


def test_config_refuses_bad_settings():
    with pytest.raises(InputError, match="window"):
        tuning.ObjectiveConfig(horizon=100, window=30)
    with pytest.raises(InputError, match="steps"):
        tuning.OptimiserConfig(steps=0)
    with pytest.raises(InputError, match="method"):
        tuning.OptimiserConfig(method="sgd")
    with pytest.raises(InputError, match="ranges"):
        tuning.FlightConfig(mass_range=1.5)
    with pytest.raises(InputError, match="feedforward_lead"):
        tuning.FlightConfig(feedforward_lead=-0.1)
    with pytest.raises(InputError, match="margin"):
        tuning.RefineConfig(margin=-1.0)


def test_the_constraint_term_is_zero_exactly_when_every_flight_beats_the_baseline():
    """objective_value's constraint: zero iff every J <= J_b / (1 + margin); positive, and equal
    to the weighted mean (or, by default, the largest) log excess, otherwise."""
    objective = tuning.ObjectiveConfig(baseline_weight=2.0, baseline_margin=0.25, constraint="mean")
    base = jnp.asarray([1.0, 0.5, 0.2, 0.1])
    plain = tuning.objective_value(0.5 * base, objective)  # without a baseline
    assert float(tuning.objective_value(0.8 * base, objective, base)) == pytest.approx(
        float(tuning.objective_value(0.8 * base, objective)), abs=1e-6
    )  # 0.8 = 1 / 1.25: exactly on the boundary
    np.testing.assert_allclose(tuning.objective_value(0.5 * base, objective, base), plain)
    worse = (0.5 * base).at[2].set(0.3)  # one flight worse than its baseline, the rest better
    value = tuning.objective_value(worse, objective, base)
    excess = np.log(0.3 / 0.2) + np.log(1.25)
    np.testing.assert_allclose(
        value - tuning.objective_value(worse, objective), 2.0 * excess / 4, rtol=1e-5
    )
    # "max" prices the worst flight alone: the same flight, its whole excess; two bad flights,
    # the larger excess (where "mean" would add both).
    worst = dataclasses.replace(objective, constraint="max")
    assert tuning.ObjectiveConfig().constraint == "max"
    np.testing.assert_allclose(
        tuning.objective_value(worse, worst, base) - tuning.objective_value(worse, worst),
        2.0 * excess,
        rtol=1e-5,
    )
    two = worse.at[3].set(0.11)
    second = np.log(0.11 / 0.1) + np.log(1.25)
    np.testing.assert_allclose(
        tuning.objective_value(two, worst, base) - tuning.objective_value(two, worst),
        2.0 * max(excess, second),
        rtol=1e-5,
    )
    np.testing.assert_allclose(tuning.objective_value(0.5 * base, worst, base), plain)
    with pytest.raises(InputError, match="constraint"):
        tuning.ObjectiveConfig(constraint="sum")
    margin0 = tuning.ObjectiveConfig(baseline_weight=1.0, baseline_margin=0.0)
    equal = tuning.constraint_excess(base, base, margin0)
    np.testing.assert_allclose(equal, 0.0, atol=1e-6)  # as good as the baseline: no penalty


def test_the_loss_flies_the_baseline_on_the_same_flights(scenarios):
    """With a baseline, the constraint compares each flight with the baseline gains flown on the
    same scenario and conditions (computed independently here)."""
    objective = dataclasses.replace(OBJECTIVE, baseline_weight=1.0, baseline_margin=0.0)
    conds = jax.tree.map(lambda x: jnp.stack([x, x]), offset_conditions(STEPS))
    report = control.Gains.report()
    stiff = jax.tree.map(lambda g: 1.6 * g, report)
    loss = jax.jit(tuning.make_gains_loss(FLIGHT, objective, STEPS, 0, baseline=report))
    value, stats = loss(stiff, scenarios.scenarios, conds)
    flight = jax.jit(tuning.make_flight(FLIGHT, OBJECTIVE, STEPS, 0))
    pick = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    j_b = jnp.stack(
        [flight(report, pick(scenarios.scenarios, i), pick(conds, i)).loss for i in range(2)]
    )
    expect = tuning.objective_value(stats.loss, objective, j_b)
    np.testing.assert_allclose(value, expect, rtol=1e-5)

"""tuning.py: the flight against rollout.make_evaluate, gradients against central differences,
positivity, loss decrease, early stopping, random search against a brute-force loop, and `p2a tune`.

Sizes are tiny (flights of 60-100 steps, two scenarios) so the whole file compiles a few shapes.
"""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p2a_jax import control, refine, tuning
from p2a_jax import quadrotor as quad
from p2a_jax import rollout as ro
from p2a_jax.cli import main
from p2a_jax.errors import InputError

STEPS = 80


@pytest.fixture(scope="module")
def config():
    return tuning.TuneConfig(
        steps=6, batch=2, horizon=STEPS, window=40, val_every=2, patience=0, val_conditions=1,
        learning_rate=0.1, loss="mean", gain_margin=0.0,
    )  # fmt: skip


def _open(reference, duration):
    return tuning.make_scenario(reference, None, duration)


@pytest.fixture(scope="module")
def scenarios():
    named = [
        ("hover", _open(*tuning.hover((0.0, 0.0, 1.0), 0.8))),
        ("line", _open(*tuning.line((0, 0, 1), (0.3, 0.15, 1.1), 0.8))),
    ]
    return tuning.stack_scenarios(named, STEPS)


def _offset_conditions(steps, offset=(0.15, -0.1, 0.05)):
    cond = tuning.nominal_conditions(steps)
    return tuning.Conditions(
        offset=jnp.asarray(offset, jnp.float32), mass=jnp.float32(0.088),
        thrust_scale=jnp.float32(0.95), wind=cond.wind + jnp.asarray([[0.01, 0.0, -0.005]]),
    )  # fmt: skip


def test_flight_matches_rollout_evaluate(config, scenarios):
    """Same physics as rollout.py: with every weight 1 the RMSEs equal make_evaluate's."""
    scen = jax.tree.map(lambda x: x[1], scenarios.scenarios)
    cond = _offset_conditions(STEPS)
    gains = control.Gains.report()
    mine = jax.jit(tuning.make_flight(config, STEPS, 0))(gains, scen, cond)
    rc = ro.RolloutConfig(steps=STEPS, check_collisions=False)
    params = quad.QuadParams.tello(mass=0.088, thrust_scale=0.95)
    init = quad.rest_state(scen.reference.pos[0] + cond.offset)
    world = ro.open_world(scen.reference.pos)
    theirs = jax.jit(ro.make_evaluate(rc))(gains, scen.reference, init, params, world, cond.wind)
    np.testing.assert_allclose(mine.pos_rmse, theirs.pos_rmse, rtol=1e-5)
    np.testing.assert_allclose(mine.vel_rmse, theirs.vel_rmse, rtol=1e-5)
    np.testing.assert_allclose(mine.max_pos_error, theirs.max_pos_error, rtol=1e-5)
    assert not bool(mine.diverged) and not bool(mine.crashed)


def test_random_spline_respects_its_limits():
    """Stretched until the sampled spline's peaks meet v_max and a_max (the unstretched min-snap
    curve overshoots the trapezoid's acceleration by 1.5-3x), and no further."""
    for seed in range(3):
        ref, duration = tuning.random_spline(jax.random.key(seed), 5, v_max=1.5, a_max=2.0)
        speed = np.linalg.norm(np.asarray(ref.vel), axis=1).max()
        acc = np.linalg.norm(np.asarray(ref.acc), axis=1).max()
        assert speed <= 1.5 * 1.01 and acc <= 2.0 * 1.02
        assert max(speed / 1.5, np.sqrt(acc / 2.0)) > 0.97
        assert ref.num_samples == int(round(duration / 0.01)) + 1


def test_gradient_matches_central_differences(config, scenarios):
    """d objective / d theta (whole flight, no truncation) against central differences."""
    loss = tuning.make_batch_loss(config, steps=STEPS, window=0)
    # A small offset keeps every clamp (velocity, acceleration, rate, torque, motors) unsaturated,
    # where the flight is smooth in the gains and central differences are accurate.
    conds = jax.tree.map(
        lambda x: jnp.stack([x, x]), _offset_conditions(STEPS, (0.03, -0.02, 0.01))
    )
    theta = tuning.params_from_gains(control.Gains.report(), 0.1)
    f = jax.jit(lambda t: loss(t, scenarios.scenarios, conds)[0])
    grad = np.asarray(jax.jit(jax.grad(f))(theta))
    h = 1e-2
    for idx in [(0, 0), (0, 2), (2, 1), (3, 0), (3, 2), (4, 2)]:
        e = np.zeros((6, 3), np.float32)
        e[idx] = h
        fd = (float(f(theta + e)) - float(f(theta - e))) / (2 * h)
        tol = 1e-3 * float(np.abs(grad).max())
        assert fd == pytest.approx(float(grad[idx]), rel=3e-2, abs=tol), idx
    assert np.abs(grad).max() > 0


def test_gain_margin_flies_every_other_flight_with_higher_gains(config, scenarios):
    """gain_margin m: the batch objective is the mean of flight 0 at the gains and flight 1 at
    (1 + m) times the gains, each flown alone by make_flight; m = 0 is the plain loss; bad m is
    refused."""
    conds = jax.tree.map(
        lambda x: jnp.stack([x, x]), _offset_conditions(STEPS, (0.05, -0.02, 0.01))
    )
    theta = tuning.params_from_gains(control.Gains.report(), 0.1)
    margin = dataclasses.replace(config, gain_margin=0.5)
    value, stats = jax.jit(tuning.make_batch_loss(margin, steps=STEPS, window=0))(
        theta, scenarios.scenarios, conds
    )
    flight = jax.jit(tuning.make_flight(config, STEPS, 0))
    pick = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    gains = tuning.gains_from_params(theta)
    higher = jax.tree.map(lambda g: 1.5 * g, gains)
    j0 = flight(gains, pick(scenarios.scenarios, 0), pick(conds, 0)).loss
    j1 = flight(higher, pick(scenarios.scenarios, 1), pick(conds, 1)).loss
    np.testing.assert_allclose(stats.loss, [j0, j1], rtol=1e-5)
    np.testing.assert_allclose(value, 0.5 * (j0 + j1), rtol=1e-5)  # config.loss == "mean"
    plain = tuning.make_batch_loss(config, steps=STEPS, window=0)(theta, scenarios.scenarios, conds)
    j1_plain = flight(gains, pick(scenarios.scenarios, 1), pick(conds, 1)).loss
    np.testing.assert_allclose(plain[1].loss, [j0, j1_plain], rtol=1e-5)
    assert abs(float(j1) - float(j1_plain)) > 1e-6 * abs(float(j1_plain))
    with pytest.raises(InputError, match="gain_margin"):
        tuning.TuneConfig(gain_margin=-0.1)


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
        tuning.TuneConfig(horizon=100, window=30)
    with pytest.raises(InputError, match="steps"):
        tuning.TuneConfig(steps=0)
    with pytest.raises(InputError, match="unknown reference"):
        tuning.build_references(["no-such-reference"])


@pytest.fixture(scope="module")
def tuned(config, scenarios):
    return tuning.tune(scenarios, control.Gains.report(), jax.random.key(0), config, scenarios)


def test_tuning_lowers_the_validation_rmse(tuned):
    assert tuned.steps_run == 6 and tuned.rollouts_used == 12
    assert tuned.val_rmse[0] > 0
    # Short flights are dominated by the initial transient, which the inner loops bound, so the
    # gain is small here; it must still be a real decrease of both objectives.
    assert tuned.best_val_rmse < 0.995 * tuned.val_rmse[0]
    assert tuned.loss[-1] < tuned.loss[0]
    assert np.all(np.isfinite(tuned.loss))


def test_early_stopping_keeps_the_best_validation_gains(config, scenarios, tuned):
    """The returned gains are the ones validated best, re-measured independently."""
    i = int(np.argmin(tuned.val_rmse))
    assert tuned.best_step == tuned.val_steps[i]
    assert tuned.best_val_rmse == pytest.approx(float(tuned.val_rmse[i]))
    k_val, _ = jax.random.split(jax.random.key(0))
    conds = tuning.validation_conditions(k_val, config, scenarios)
    # The result hands later stages (refine) exactly these validation draws.
    for got, want in zip(jax.tree.leaves(tuned.val_draws), jax.tree.leaves(conds), strict=True):
        np.testing.assert_array_equal(got, want)
    stats = tuning.evaluate_gains(tuned.gains, scenarios, conds, config)
    assert float(stats.pos_rmse.mean()) == pytest.approx(tuned.best_val_rmse, rel=1e-5)
    # With patience 1 and a learning rate that overshoots, the run stops one validation after
    # its best and still returns the best gains, not the last.
    wild = tuning.TuneConfig(**{**config.__dict__, "patience": 1, "learning_rate": 1.5})
    res = tuning.tune(scenarios, control.Gains.report(), jax.random.key(0), wild, scenarios)
    j = int(np.argmin(res.val_rmse))
    assert res.best_step == res.val_steps[j]
    if res.stopped_early:
        assert res.steps_run == res.val_steps[-1] and len(res.val_steps) == j + 2
    stats = tuning.evaluate_gains(res.gains, scenarios, conds, wild)
    assert float(stats.pos_rmse.mean()) == pytest.approx(res.best_val_rmse, rel=1e-5)


def test_rollback_returns_to_the_best_gains_with_a_smaller_step(config, scenarios, tuned):
    # A step that overshoots: validations regress, and each regression beyond 1.02 x the best
    # so far must have triggered one rollback (the rule re-derived from the recorded history).
    cfg = dataclasses.replace(config, learning_rate=1.5, rollback=1.02, patience=0)
    res = tuning.tune(scenarios, control.Gains.report(), jax.random.key(0), cfg, scenarios)
    best, expected = res.val_rmse[0], 0
    for r in res.val_rmse[1:]:
        if r < best:
            best = r
        elif r > 1.02 * best:
            expected += 1
    assert res.rollbacks == expected >= 1
    # A rollback returns to the best gains: the next validated gains are one (halved) step from
    # them, so closer to them than the regressed gains were.
    i = 1 + int(np.flatnonzero([r > 1.02 * np.min(res.val_rmse[: j + 1])
                                for j, r in enumerate(res.val_rmse[1:])])[0])
    best_i = int(np.argmin(res.val_rmse[:i]))
    far = np.abs(np.log(res.val_gains[i] / res.val_gains[best_i])).max()
    if i + 1 < len(res.val_gains):
        near = np.abs(np.log(res.val_gains[i + 1] / res.val_gains[best_i])).max()
        assert near < far
    assert tuned.rollbacks == 0
    with pytest.raises(InputError, match="rollback"):
        tuning.TuneConfig(rollback=0.5)


@pytest.mark.parametrize("gain_margin", [0.0, 0.5])
def test_lbfgs_descends_the_search_objective_and_counts_every_evaluation(
    config, scenarios, gain_margin
):
    # L-BFGS on exactly a random search's objective (its scenarios under its condition draws),
    # the gain margin's higher-gain flights included: the same flights in both.
    config = dataclasses.replace(config, gain_margin=gain_margin)
    rs = tuning.random_search(scenarios, control.Gains.report(), jax.random.key(3), config,
                              tuning.RandomSearchConfig(budget=4, conditions=1))
    cfg = dataclasses.replace(config, optimizer="lbfgs", steps=3, val_every=1)
    res = tuning.tune(scenarios, control.Gains.report(), jax.random.key(0), cfg, scenarios,
                      conditions=rs.conditions)
    per_eval = 2  # 2 scenarios x 1 condition
    # One evaluation at the start, then at least one line-search evaluation per step.
    assert res.rollouts_used % per_eval == 0 and res.rollouts_used >= per_eval * (1 + 3)
    assert np.all(np.diff(res.val_rollouts) >= per_eval) and res.val_rollouts[-1] == (
        res.rollouts_used)
    # The line search only accepts decreases (Wolfe): the recorded objective falls monotonically,
    # and it is the search's own objective, re-scored independently.
    scored = tuning.score_candidates(res.val_gains, scenarios, rs.conditions, cfg)
    np.testing.assert_allclose(scored[:-1], res.loss, rtol=1e-4)
    assert np.all(np.diff(scored) <= 1e-6) and scored[-1] < scored[0]
    with pytest.raises(InputError, match="lbfgs"):
        tuning.tune(scenarios, control.Gains.report(), jax.random.key(0), config, scenarios,
                    conditions=rs.conditions)
    with pytest.raises(InputError, match="rollback"):
        tuning.TuneConfig(optimizer="lbfgs", rollback=1.1)


def test_random_search_is_the_best_of_its_candidates(config, scenarios):
    rs = tuning.RandomSearchConfig(budget=13, conditions=1, chunk=4)
    res = tuning.random_search(scenarios, control.Gains.report(), jax.random.key(3), config, rs)
    assert res.rollouts_used == 12 and res.rollouts_used <= rs.budget  # 6 candidates x 2 flights
    assert res.candidates.shape == (6, 6, 3)
    # Brute force: regenerate the candidates and conditions, fly each one in a Python loop.
    k_cand, k_cond = jax.random.split(jax.random.key(3))
    cand = np.asarray(tuning.sample_candidates(k_cand, control.Gains.report(), 6, rs))
    np.testing.assert_allclose(cand, res.candidates)
    np.testing.assert_allclose(cand[0], control.Gains.report().stack())
    conds = tuning.draw_conditions(k_cond, config, (2, 1), STEPS)
    flight = jax.jit(tuning.make_flight(config, STEPS, 0))
    brute = []
    for g in cand:
        losses = [
            float(flight(control.Gains.unstack(jnp.asarray(g)),
                         jax.tree.map(lambda x, r=r: x[r], scenarios.scenarios),
                         jax.tree.map(lambda x, r=r: x[r, 0], conds)).loss)
            for r in range(2)
        ]  # fmt: skip
        brute.append(np.mean(losses))
    np.testing.assert_allclose(res.objectives, brute, rtol=1e-4)
    assert int(np.argmin(brute)) == int(np.argmin(res.objectives))
    np.testing.assert_allclose(res.gains.stack(), cand[int(np.argmin(brute))])
    np.testing.assert_allclose(res.best_so_far, np.minimum.accumulate(brute), rtol=1e-4)
    lo = np.where(cand[0] > 0, cand[0] / rs.spread, rs.zero_range[0])
    hi = np.where(cand[0] > 0, cand[0] * rs.spread, rs.zero_range[1])
    assert np.all((cand[1:] >= lo * (1 - 1e-6)) & (cand[1:] <= hi * (1 + 1e-6)))


def _run(capsys, *argv):
    try:
        code = main(list(argv))
    except SystemExit as e:
        code = e.code
    return (code, *capsys.readouterr())


def test_cli_tune_writes_gains_history_and_plot(capsys, tmp_path):
    out = tmp_path / "tune"
    code, stdout, _ = _run(
        capsys, "tune", "--references", "hover", "accel", "--validation", "line", "--steps", "2",
        "--batch", "2", "--horizon", "60", "--window", "30", "--no-progress", "--out", str(out),
    )  # fmt: skip
    assert code == 0, stdout
    assert sorted(p.name for p in out.iterdir()) == [
        ".p2a-run.json", "gains.json", "tuning.json", "tuning.png"
    ]
    gains = control.load_gains(out / "gains.json")
    assert bool(jnp.all(gains.stack() > 0))
    summary = json.loads((out / "tuning.json").read_text())
    assert len(summary["loss_history"]) == 2 and summary["rollouts_used"] == 4
    assert set(summary["rmse"]["validation"]) == {"line", "mean"}
    assert summary["rmse"]["train"]["hover"]["rmse_before_m"] > 0
    # The report's gains settle from 3 m (test_recovery); two tiny steps barely move them.
    assert summary["recovery"]["least_radius_before_m"] == pytest.approx(3.0)
    assert len(summary["recovery"]["radius_after_m"]) == 14
    # Refinement ran on the validation flights, and gains.json holds its pick.
    refined = summary["refine"]
    assert refined["candidates"] == 27 and refined["rollouts_used"] == 55 * 8
    grad = control.Gains.from_dict(refined["gradient_gains"])
    pick = refined["index"]
    expected = grad.stack() if pick < 0 else refine.refine_grid(grad)[pick]
    np.testing.assert_allclose(gains.stack(), expected, rtol=1e-6)
    assert "compile" in stdout and "refine" in stdout


def test_cli_tune_no_refine_keeps_the_gradient_gains(capsys, tmp_path):
    out = tmp_path / "tune"
    code, stdout, _ = _run(
        capsys, "tune", "--references", "hover", "--validation", "line", "--steps", "1",
        "--batch", "2", "--horizon", "60", "--window", "30", "--no-progress", "--no-refine",
        "--out", str(out),
    )  # fmt: skip
    assert code == 0, stdout
    summary = json.loads((out / "tuning.json").read_text())
    assert summary["refine"] is None
    row = summary["rmse"]["validation"]["line"]
    assert row["rmse_after_m"] == row["rmse_gradient_m"]


@pytest.mark.parametrize(
    "argv, expect",
    [
        (["--references", "nowhere"], "unknown reference 'nowhere'"),
        (["--steps", "0"], "--steps: 0 must be >= 1"),
        (["--horizon", "100", "--window", "30"], "window 30 must be 0 or divide horizon 100"),
        (["--init", "missing.json"], "missing.json: no such file"),
        (["--refine-margin", "-1"], "--refine-margin: -1 must be >= 0"),
    ],
)
def test_cli_tune_refuses_bad_input(capsys, tmp_path, argv, expect):
    out = tmp_path / "tune"
    code, stdout, err = _run(capsys, "tune", *argv, "--out", str(out))
    assert code == 2 and len(err.strip().splitlines()) == 1 and expect in err
    assert "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []

"""Closed-loop flights: resampling, batching, gradients, collisions, divergence, wind, MP.csv."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from p2a_jax.errors import InputError
from p2a_jax.flight import control, disturbance, gain_batches
from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight import rollout as ro
from p2a_jax.output import io
from p2a_jax.world import broadphase
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, make_world

DT = 0.01
STEPS = 120
CONFIG = ro.RolloutConfig(steps=STEPS)
PARAMS = quad.QuadParams.tello()
NO_WIND = jnp.zeros(3)
BIG = make_world([-100.0, -100.0, -100.0, 100.0, 100.0, 100.0])


def _line_reference(steps=STEPS, length=0.5, start=(0.0, 0.0, 1.0)):
    """A smooth rest-to-rest move of `length` m along +x (cosine profile) at the control rate."""
    t = DT * np.arange(steps)
    T = DT * (steps - 1)
    s = 0.5 * (1 - np.cos(np.pi * t / T))
    ds = 0.5 * np.pi / T * np.sin(np.pi * t / T)
    dds = 0.5 * (np.pi / T) ** 2 * np.cos(np.pi * t / T)
    zero = np.zeros_like(t)
    pos = np.stack([start[0] + length * s, start[1] + zero, start[2] + zero], axis=1)
    vel = np.stack([length * ds, zero, zero], axis=1)
    acc = np.stack([length * dds, zero, zero], axis=1)
    return ro.make_reference(pos, vel, acc)


def _hover_reference(point, steps=STEPS):
    return ro.make_reference(np.tile(np.asarray(point, np.float32), (steps, 1)))


@pytest.fixture(scope="module")
def simulate():
    return jax.jit(ro.make_rollout(CONFIG))


@pytest.fixture(scope="module")
def evaluate():
    return jax.jit(ro.make_evaluate(CONFIG))


def _gains(**overrides):
    g = control.Gains.report()
    return control.Gains(
        **{**g.__dict__, **{k: jnp.asarray(v, jnp.float32) for k, v in overrides.items()}}
    )


# ----------------------------------------------------------------------------- reference


def test_lead_feedforward_shifts_the_acceleration_and_nothing_else():
    rng = np.random.default_rng(3)
    ref = ro.Reference(
        *(jnp.asarray(rng.normal(size=(2, 50, 3)), jnp.float32) for _ in range(3)),
        yaw=jnp.asarray(rng.normal(size=(2, 50)), jnp.float32),
    )
    led = ro.lead_feedforward(ref, 0.07, 0.01)  # 7 samples ahead
    np.testing.assert_array_equal(led.acc[:, :43], ref.acc[:, 7:])
    np.testing.assert_array_equal(led.acc[:, 43:], np.repeat(ref.acc[:, -1:], 7, axis=1))
    for name in ("pos", "vel", "yaw"):
        assert getattr(led, name) is getattr(ref, name)
    assert ro.lead_feedforward(ref, 0.0, 0.01) is ref
    each = ro.lead_feedforward(ref, [0.07, 0.0], 0.01)  # one lead per reference
    np.testing.assert_array_equal(each.acc[0], led.acc[0])
    np.testing.assert_array_equal(each.acc[1], ref.acc[1])
    whole = ro.lead_feedforward(ref, 1.0, 0.01)  # past the end: the last sample throughout
    np.testing.assert_array_equal(whole.acc, np.repeat(ref.acc[:, -1:], 50, axis=1))
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(InputError, match="lead"):
            ro.lead_feedforward(ref, bad, 0.01)


def test_leading_the_feedforward_by_the_attitude_lag_cuts_the_lag_error():
    """A steady sinusoid in x (2 rad/s, 2.5 m/s^2): the attitude loop's lag (time constant 0.3 s)
    is most of the tracking error; the feed-forward taken att_tau ahead removes most of it, and
    att_tau does better than half or one and a half times it."""
    steps, w, a = 400, 2.0, 2.5
    t = DT * np.arange(steps)
    amp, z = a / w**2, np.zeros_like(t)
    pos = np.stack([amp * np.sin(w * t), z, z + 1.0], axis=1)
    vel = np.stack([amp * w * np.cos(w * t), z, z], axis=1)
    ref = ro.make_reference(pos, vel, np.stack([-a * np.sin(w * t), z, z], axis=1))
    start = dataclasses.replace(quad.rest_state(pos[0]), vel=jnp.asarray(vel[0], jnp.float32))
    simulate = jax.jit(ro.make_rollout(ro.RolloutConfig(steps=steps)))
    tau = float(control.InnerLoopParams.course().att_tau)

    def steady_rmse(lead):  # the second half: past the start's transient
        log = simulate(_gains(), ro.lead_feedforward(ref, lead, DT), start, PARAMS, BIG, NO_WIND)
        err = np.linalg.norm(np.asarray(log.pos) - pos, axis=1)[steps // 2 :]
        return float(np.sqrt(np.mean(err**2)))

    course, led = steady_rmse(0.0), steady_rmse(tau)
    assert led < 0.4 * course
    assert led < steady_rmse(0.5 * tau) and led < steady_rmse(1.5 * tau)


def test_reference_from_course_is_exact_for_cubics():
    h = 0.05
    t = h * np.arange(21)
    c = np.asarray([[0.3, -1.0, 0.2, 1.0], [-0.1, 0.4, 0.0, -2.0], [0.05, 0.0, 1.0, 0.5]])
    pos = np.stack([np.polyval(ci, t) for ci in c], axis=1)
    vel = np.stack([np.polyval(np.polyder(ci), t) for ci in c], axis=1)
    acc = np.stack([np.polyval(np.polyder(ci, 2), t) for ci in c], axis=1)
    ref = ro.reference_from_course(io.CourseReference(dt=h, pos=pos, vel=vel, acc=acc), dt=0.01)
    fine = 0.01 * np.arange(101)
    assert ref.num_samples == 101
    for k in range(3):
        np.testing.assert_allclose(ref.pos[:, k], np.polyval(c[k], fine), atol=1e-5)
        np.testing.assert_allclose(ref.acc[:, k], np.polyval(np.polyder(c[k], 2), fine), atol=1e-5)
    np.testing.assert_array_equal(ref.yaw, 0.0)


# ----------------------------------------------------------------------------- batching


def test_vmapped_rollout_equals_a_loop_of_single_rollouts(simulate):
    ref = _line_reference()
    scales = jnp.asarray([0.8, 1.0, 1.3])
    gains = jax.vmap(lambda s: jax.tree_util.tree_map(lambda g: g * s, control.Gains.report()))(
        scales
    )
    offsets = jnp.asarray([[0.0, 0.0, 0.0], [0.05, -0.02, 0.0], [-0.03, 0.04, 0.02]])
    starts = jax.vmap(lambda o: quad.rest_state(ref.pos[0] + o))(offsets)
    batched = jax.jit(jax.vmap(ro.make_rollout(CONFIG), in_axes=(0, None, 0, None, None, None)))(
        gains, ref, starts, PARAMS, BIG, NO_WIND
    )
    for i in range(3):
        pick = lambda x, i=i: x[i]  # noqa: E731
        one = simulate(
            jax.tree_util.tree_map(pick, gains),
            ref,
            jax.tree_util.tree_map(pick, starts),
            PARAMS,
            BIG,
            NO_WIND,
        )
        np.testing.assert_allclose(batched.pos[i], one.pos, atol=1e-5)
        np.testing.assert_allclose(batched.u[i], one.u, atol=1e-5)
    # Different gains really give different flights.
    assert float(jnp.max(jnp.abs(batched.pos[0] - batched.pos[2]))) > 1e-3


def test_evaluate_equals_metrics_of_the_log(simulate, evaluate):
    ref = _line_reference()
    start = quad.rest_state(ref.pos[0] + jnp.asarray([0.05, 0.0, -0.03]))
    m_log = ro.metrics(simulate(_gains(), ref, start, PARAMS, BIG, NO_WIND), ref, CONFIG)
    m_online = evaluate(_gains(), ref, start, PARAMS, BIG, NO_WIND)
    for name in (
        "pos_rmse",
        "vel_rmse",
        "max_pos_error",
        "final_pos_error",
        "min_clearance",
        "goal_time",
        "saturated_fraction",
    ):
        np.testing.assert_allclose(getattr(m_online, name), getattr(m_log, name), rtol=1e-5)
    assert bool(m_online.reached_goal) == bool(m_log.reached_goal)
    # Hand check of the RMSE definition from the log.
    log = simulate(_gains(), ref, start, PARAMS, BIG, NO_WIND)
    err = np.linalg.norm(np.asarray(log.pos) - np.asarray(ref.pos), axis=1)
    np.testing.assert_allclose(m_log.pos_rmse, np.sqrt(np.mean(err**2)), rtol=1e-5)
    np.testing.assert_allclose(m_log.max_pos_error, err.max(), rtol=1e-5)
    np.testing.assert_allclose(err[0], 0.0583095, rtol=1e-5)  # the start offset


def _field_values(m) -> dict:
    return {f.name: np.asarray(getattr(m, f.name)) for f in dataclasses.fields(m)}


def test_fly_batch_equals_flying_each_gain_set_alone(evaluate):
    """fly_batch on 3 gain sets (a list, or stacked by name) equals make_evaluate flown once per
    set, field by field; a second call with other values reuses the compiled function."""
    ref = _line_reference()
    start = quad.rest_state(ref.pos[0] + jnp.asarray([0.05, -0.02, 0.03]))
    sets = [
        _gains(),
        _gains(pos_kp=[2.0, 2.0, 2.5], vel_kd=[0.05] * 3),
        _gains(pos_ki=[0.3] * 3, vel_kp=[3.0, 3.0, 4.0]),
    ]
    batch = ro.fly_batch(sets, ref, CONFIG, PARAMS, start, BIG, NO_WIND)
    assert batch.pos_rmse.shape == (3,)
    for b, g in enumerate(sets):
        one = _field_values(evaluate(g, ref, start, PARAMS, BIG, NO_WIND))
        for name, value in _field_values(batch).items():
            np.testing.assert_allclose(value[b], one[name], rtol=1e-5, atol=1e-6, err_msg=name)
    assert float(np.ptp(np.asarray(batch.pos_rmse))) > 1e-3  # the sets really fly differently
    # Stacked by hand, the same batch: and no new compile for new values of the same shape.
    fn = gain_batches._batch_evaluator(CONFIG)
    compiled = fn._cache_size()
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *sets)
    again = ro.fly_batch(stacked, ref, CONFIG, PARAMS, start, BIG, NO_WIND)
    np.testing.assert_array_equal(again.pos_rmse, batch.pos_rmse)
    scaled = jax.tree.map(lambda x: 1.1 * x, stacked)
    ro.fly_batch(scaled, ref, CONFIG, PARAMS, start, BIG, NO_WIND)
    assert fn._cache_size() == compiled
    with pytest.raises(InputError, match="one gain set, not a batch"):
        ro.fly_batch(_gains(), ref, CONFIG)
    with pytest.raises(InputError, match="no gain sets"):
        ro.fly_batch([], ref, CONFIG)


def test_fly_batch_defaults_and_mixed_gain_kinds(evaluate):
    """Defaults: the whole reference, from rest on its first sample, in open space, no wind. A
    list mixing Gains and a GainSchedule flies each as itself."""
    ref = _line_reference()
    tuned = control.Gains.tuned()
    m = ro.fly_batch([_gains(), tuned], ref)
    open_config = ro.RolloutConfig(steps=STEPS, check_collisions=False)
    alone = jax.jit(ro.make_evaluate(open_config))
    start, world = quad.rest_state(ref.pos[0]), ro.open_world(ref.pos)
    for b, g in enumerate((_gains(), tuned)):
        one = alone(g, ref, start, PARAMS, world, NO_WIND)
        np.testing.assert_allclose(m.pos_rmse[b], one.pos_rmse, rtol=1e-5)
    assert np.all(np.isinf(np.asarray(m.min_clearance)))  # open space: nothing checked


def test_fly_batch_is_differentiable_in_the_gains():
    """Forward mode through fly_batch gives the gradient of make_evaluate's flight (checked
    against central differences in test_gradient_matches_central_differences_in_float64)."""
    steps = 60
    ref = _line_reference(steps=steps, length=0.3)
    config = ro.RolloutConfig(steps=steps, check_collisions=False)
    gains = _gains(pos_ki=[0.1, 0.2, 0.1], vel_kd=[0.05] * 3)
    via_batch = jax.jacfwd(lambda g: ro.fly_batch([g], ref, config).pos_rmse[0])(gains)
    evaluate = ro.make_evaluate(config)
    start, world = quad.rest_state(ref.pos[0]), ro.open_world(ref.pos)
    alone = jax.jit(jax.jacfwd(lambda g: evaluate(g, ref, start, PARAMS, world, NO_WIND).pos_rmse))
    expected = alone(gains)
    np.testing.assert_allclose(
        ravel_pytree(via_batch)[0], ravel_pytree(expected)[0], rtol=1e-4, atol=1e-7
    )
    assert float(jnp.abs(via_batch.pos_kp).max()) > 1e-4


# ----------------------------------------------------------------------------- gradients


def test_gradient_matches_central_differences_in_float64():
    steps = 60
    with jax.enable_x64(True):
        f64 = lambda tree: jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), tree)  # noqa: E731
        ref = f64(_line_reference(steps=steps, length=0.3))
        start = f64(quad.rest_state(np.asarray(ref.pos[0]) + [0.04, -0.03, 0.02]))
        params = f64(PARAMS)
        config = ro.RolloutConfig(steps=steps, check_collisions=False)  # not in this loss
        evaluate = ro.make_evaluate(config)

        def loss(gains):
            m = evaluate(gains, ref, start, params, BIG, jnp.zeros(3))
            return m.pos_rmse + 0.5 * m.vel_rmse

        gains = f64(
            _gains(
                pos_ki=[0.1, 0.2, 0.1], pos_kd=[0.1, 0.1, 0.05], vel_ki=[0.1] * 3, vel_kd=[0.05] * 3
            )
        )
        grad = jax.jit(jax.grad(loss))(gains)
        flat, unravel = ravel_pytree(gains)
        h = 1e-6
        basis = jnp.eye(flat.size)
        fd = jax.jit(
            jax.vmap(
                lambda e: (loss(unravel(flat + h * e)) - loss(unravel(flat - h * e))) / (2 * h)
            )
        )(basis)
        g_flat = ravel_pytree(grad)[0]
        assert g_flat.dtype == jnp.float64
        assert np.all(np.isfinite(g_flat))
        np.testing.assert_allclose(g_flat, fd, rtol=1e-5, atol=1e-8)
        assert float(jnp.max(jnp.abs(g_flat))) > 1e-3  # the loss does depend on the gains


def test_window_truncates_the_gradient_and_keeps_the_flight():
    """RolloutConfig.window passes the carried state through stop_gradient every `window` steps:
    the flight is the same; a loss on the first window has the untruncated gradient (nothing
    earlier to cut), a loss on the second window loses the path through the first; remat changes
    nothing."""
    steps, window = 60, 20
    ref = _line_reference(steps=steps, length=0.3)
    start = quad.rest_state(np.asarray(ref.pos[0]) + [0.04, -0.03, 0.02])
    k = np.arange(steps)
    first, second = (np.asarray((k >= a) & (k < b), np.float32) for a, b in ((0, 20), (20, 40)))
    errors = ro.Accumulator(
        init=lambda: jnp.zeros((), jnp.float32),
        update=lambda acc, rec, w: acc + w * jnp.sum(jnp.square(rec.state.pos - rec.ref_pos)),
    )

    def compiled(config):
        """(weights (2, steps)) -> the loss and its gradient for both weightings, one compile."""

        def f(gains, w):
            return ro.run(config, gains, ref, start, PARAMS, BIG, NO_WIND, None, errors, w)[1]

        grad = jax.value_and_grad(f)
        return jax.jit(jax.vmap(grad, in_axes=(None, 0)))

    gains = _gains(pos_ki=[0.1, 0.2, 0.1])
    weights = jnp.stack([first, second])
    full = compiled(ro.RolloutConfig(steps=steps))(gains, weights)
    cut = compiled(ro.RolloutConfig(steps=steps, window=window))(gains, weights)
    remat = compiled(ro.RolloutConfig(steps=steps, window=window, remat=True))(gains, weights)
    np.testing.assert_allclose(cut[0], full[0], rtol=1e-6)  # the same flight
    flat = lambda g, i: ravel_pytree(jax.tree_util.tree_map(lambda x: x[i], g))[0]  # noqa: E731
    np.testing.assert_allclose(flat(cut[1], 0), flat(full[1], 0), rtol=1e-4)
    g_full, g_cut = flat(full[1], 1), flat(cut[1], 1)
    assert float(jnp.max(jnp.abs(g_full - g_cut))) > 1e-3 * float(jnp.max(jnp.abs(g_full)))
    scale = float(jnp.max(jnp.abs(g_cut)))
    np.testing.assert_allclose(flat(remat[1], 1), g_cut, rtol=1e-5, atol=1e-5 * scale)
    with pytest.raises(ValueError, match="divisor"):
        ro.RolloutConfig(steps=steps, window=7)


def test_a_flight_of_fewer_steps_flies_them_in_a_longer_program():
    """`flown` steps (whole pieces) in a program of more: the final state, the stacked records
    of the flown steps, an accumulated loss and its gradient are those of a program of exactly
    that many steps; the later records are zeros. With a window the truncation stays, and with
    `flown` batched the same answers come from flying every piece."""
    short, capacity, piece = 60, 100, 20
    ref = _line_reference(steps=capacity, length=0.3)
    start = quad.rest_state(np.asarray(ref.pos[0]) + [0.04, -0.03, 0.02])
    errors = ro.Accumulator(
        init=lambda: jnp.zeros((), jnp.float32),
        update=lambda acc, rec, w: acc + w * jnp.sum(jnp.square(rec.state.pos - rec.ref_pos)),
    )
    weights = jnp.asarray(np.linspace(0.5, 1.5, capacity), jnp.float32)
    gains = _gains(pos_ki=[0.1, 0.2, 0.1])

    def loss(config, flown=None):
        def f(g):
            args = (config, g, ref, start, PARAMS, BIG, NO_WIND, None, errors)
            return ro.run(*args, weights[: config.steps], flown=flown)[1]

        return jax.jit(jax.value_and_grad(f))(gains)

    def records(config, flown=None):
        f = lambda g: ro.run(config, g, ref, start, PARAMS, BIG, NO_WIND, flown=flown)  # noqa: E731
        return jax.jit(f)(gains)

    flat = lambda g: ravel_pytree(g)[0]  # noqa: E731
    for window in (0, piece):
        exact = ro.RolloutConfig(steps=short, window=window)
        longer = ro.RolloutConfig(steps=capacity, window=window, piece=piece)
        value, grad = loss(exact)
        value_c, grad_c = loss(longer, jnp.int32(short))
        np.testing.assert_allclose(value_c, value, rtol=1e-6)
        np.testing.assert_allclose(flat(grad_c), flat(grad), rtol=1e-5, atol=1e-7)
    final, recs = records(ro.RolloutConfig(steps=short))
    final_c, recs_c = records(ro.RolloutConfig(steps=capacity, piece=piece), jnp.int32(short))
    np.testing.assert_allclose(final_c.vehicle.pos, final.vehicle.pos, rtol=1e-6)
    np.testing.assert_allclose(recs_c.state.pos[:short], recs.state.pos, rtol=1e-6)
    assert not np.any(np.asarray(recs_c.state.pos[short:]))
    # Batched, the skipping becomes a select: the same answers.
    batched = jax.jit(
        jax.vmap(
            lambda n: (
                ro.run(
                    ro.RolloutConfig(steps=capacity, piece=piece),
                    gains,
                    ref,
                    start,
                    PARAMS,
                    BIG,
                    NO_WIND,
                    flown=n,
                )[1].state.pos
            )
        )
    )(jnp.asarray([short, capacity], jnp.int32))
    np.testing.assert_allclose(batched[0], recs_c.state.pos, rtol=1e-6)
    np.testing.assert_allclose(batched[1, :short], recs.state.pos, rtol=1e-6)
    assert np.all(np.any(np.asarray(batched[1, short:]) != 0, axis=-1))
    with pytest.raises(ValueError, match="piece"):
        ro.RolloutConfig(steps=capacity, piece=30)


def test_compiler_options_change_speed_not_results():
    """rollout.compiler_options() (what the project compiles flights with) against XLA's
    defaults: the same flight metrics and forward-mode gradient to float32 rounding, with a wall
    and a start offset so the collision and PID paths are exercised."""
    steps = 80
    ref = _line_reference(steps=steps, length=0.3)
    start = quad.rest_state(np.asarray(ref.pos[0]) + [0.04, -0.03, 0.02])
    wall = make_world(BIG.boundary, [[0.6, -1.0, 0.0, 1.0, 1.0, 2.0]])
    evaluate = ro.make_evaluate(ro.RolloutConfig(steps=steps))

    def loss(v):
        m = evaluate(control.Gains.unstack(v.reshape(6, 3)), ref, start, PARAMS, wall, NO_WIND)
        return jnp.stack([m.pos_rmse, m.vel_rmse, m.min_clearance, m.saturated_fraction])

    v = _gains(pos_ki=[0.1, 0.2, 0.1], vel_kd=[0.05] * 3).stack().reshape(-1)
    options = ro.compiler_options()
    assert options == (ro.CPU_COMPILER_OPTIONS if jax.default_backend() == "cpu" else {})
    results = [
        (jax.jit(loss, compiler_options=o)(v), jax.jit(jax.jacfwd(loss), compiler_options=o)(v))
        for o in (None, options)
    ]
    (m0, j0), (m1, j1) = results
    np.testing.assert_allclose(m1, m0, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(j1, j0, rtol=1e-4, atol=1e-6)
    assert float(jnp.max(jnp.abs(j0[0]))) > 1e-3


# ----------------------------------------------------------------------------- collisions


def test_robot_cuboid_collision_and_clearance_against_blocks(evaluate):
    point = np.asarray([0.0, 0.0, 1.0], np.float32)
    ref = _hover_reference(point)
    start = quad.rest_state(point)
    # A block whose -x face is 1 cm inside the robot's +x face (0.15 m), or 1 cm beyond it.
    overlap = make_world(BIG.boundary, [[0.14, -1.0, 0.0, 1.0, 1.0, 2.0]])
    apart = make_world(BIG.boundary, [[0.16, -1.0, 0.0, 1.0, 1.0, 2.0]])
    # The boundary counts: the robot's top (z + 0.25) exactly on the ceiling touches it.
    ceiling = make_world([-10.0, -10.0, 0.0, 10.0, 10.0, 1.25], [[5.0, 5.0, 0.0, 6.0, 6.0, 1.0]])
    # Maps with the same block count vmap like any other argument.
    worlds = jax.tree_util.tree_map(lambda *w: jnp.stack(w), overlap, apart, ceiling)
    m = jax.jit(jax.vmap(ro.make_evaluate(CONFIG), in_axes=(None, None, None, None, 0, None)))(
        _gains(), ref, start, PARAMS, worlds, NO_WIND
    )
    np.testing.assert_array_equal(m.collided, [True, False, True])
    np.testing.assert_allclose(m.collision_time[0], 0.0)
    np.testing.assert_allclose(m.min_clearance[:2], [-0.01, 0.01], atol=1e-4)
    assert float(m.min_clearance[2]) <= 1e-6


def test_a_broad_phase_that_reaches_the_cuboid_gives_the_brute_force_flight(simulate):
    """A forest of 150 poles: the same flights checked through a grid that reaches the robot
    cuboid, through one that does not (reach 0: every block is scanned instead), and against
    every block record the same collisions and the same clearances (to float32 rounding: three
    programs, which XLA may round a unit in the last place apart)."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(0.5, 11.5, (150, 2))
    poles = np.column_stack([xy, np.zeros(150), xy + 0.2, np.full(150, 4.0)])
    brute = make_world([0.0, 0.0, 0.0, 12.0, 12.0, 4.0], poles)
    # Cells of 0.25 m: a pole grown by the cuboid reaches cells a reach-0 grid does not list it in.
    reaching = broadphase.with_grid(brute, 0.25, reach=ROBOT_HALF_EXTENTS, min_blocks=0)
    short = broadphase.with_grid(brute, 0.25, reach=0.0, min_blocks=0)
    assert reaching.grid is not None and short.grid is not None
    collided = []
    for x0, y0 in rng.uniform(1.0, 9.0, (6, 2)):
        ref = _line_reference(length=2.0, start=(x0, y0, 1.0))
        start = quad.rest_state(ref.pos[0])
        logs = [
            simulate(_gains(), ref, start, PARAMS, w, NO_WIND) for w in (brute, reaching, short)
        ]
        for log in logs[1:]:
            np.testing.assert_array_equal(log.collided, logs[0].collided)
            np.testing.assert_allclose(log.clearance, logs[0].clearance, rtol=1e-6, atol=1e-7)
        collided.append(bool(np.any(logs[0].collided)))
    assert any(collided) and not all(collided)


def test_a_clearance_cap_records_min_clearance_and_cap_and_changes_nothing_else(simulate):
    """The 150 poles again, each flight flown exactly and with RolloutConfig.clearance_cap,
    against every block and through a grid: every step's clearance is min(exact, cap) (through
    the grid the cap is at most 0.45 cells), collisions and the flight itself are the same (the
    flight to float32 rounding: another program)."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(0.5, 11.5, (150, 2))
    poles = np.column_stack([xy, np.zeros(150), xy + 0.2, np.full(150, 4.0)])
    brute = make_world([0.0, 0.0, 0.0, 12.0, 12.0, 4.0], poles)
    gridded = broadphase.with_grid(brute, 0.5, reach=ROBOT_HALF_EXTENTS, min_blocks=0)
    cap = 0.3
    capped = jax.jit(ro.make_rollout(dataclasses.replace(CONFIG, clearance_cap=cap)))
    seen = []
    for x0, y0 in rng.uniform(1.0, 9.0, (4, 2)):
        ref = _line_reference(length=2.0, start=(x0, y0, 1.0))
        start = quad.rest_state(ref.pos[0])
        exact = simulate(_gains(), ref, start, PARAMS, brute, NO_WIND)
        for world, limit in ((brute, cap), (gridded, min(cap, broadphase.LEAST_ROOM * 0.5))):
            log = capped(_gains(), ref, start, PARAMS, world, NO_WIND)
            np.testing.assert_array_equal(log.collided, exact.collided)
            np.testing.assert_allclose(log.pos, exact.pos, rtol=1e-6, atol=1e-7)
            np.testing.assert_allclose(
                log.clearance, np.minimum(exact.clearance, np.float32(limit)), atol=1e-6
            )
        seen.append(np.asarray(exact.clearance))
    seen = np.concatenate(seen)
    assert (seen < 0.2).any() and (seen > cap).any()  # both sides of the cap were flown
    with pytest.raises(ValueError, match="clearance_cap"):
        ro.RolloutConfig(steps=10, clearance_cap=0.0)


def test_segment_check_catches_a_wall_between_samples(simulate):
    """At 40 m/s the robot moves 0.4 m per step, more than the inflated thickness of a 1 mm wall
    (0.301 m): every sampled position is free, yet the flight passes through the wall."""
    t = DT * np.arange(STEPS)
    pos = np.stack([-10.0 + 40.0 * t, 0 * t, 0 * t + 1.0], axis=1)
    vel = np.tile([40.0, 0.0, 0.0], (STEPS, 1))
    ref = ro.make_reference(pos, vel)
    start = quad.QuadState(
        **{**quad.rest_state(pos[0]).__dict__, "vel": jnp.asarray([40.0, 0.0, 0.0])}
    )
    wall_x = -10.0 + 0.4 * 5 + 0.2  # midway between samples 5 and 6
    wall = make_world(BIG.boundary, [[wall_x - 0.0005, -5.0, -5.0, wall_x + 0.0005, 5.0, 5.0]])
    log = simulate(_gains(), ref, start, PARAMS, wall, NO_WIND)
    np.testing.assert_allclose(np.diff(np.asarray(log.pos[:8, 0])), 0.4, atol=1e-3)
    assert float(jnp.min(log.clearance)) > 0.04  # no sample is in collision
    assert np.flatnonzero(np.asarray(log.collided)).tolist() == [5]
    m = ro.metrics(log, ref, CONFIG)
    assert bool(m.collided)
    np.testing.assert_allclose(m.collision_time, 0.05, atol=1e-6)


def test_collisions_count_from_the_first_step(simulate):
    """The crash rule checks every step from the first: a robot that starts overlapping a block
    (a start offset into it) has collided at t = 0, even though it leaves the block at once."""
    point = np.asarray([0.0, 0.0, 1.0], np.float32)
    ref = _hover_reference(point)
    start = quad.rest_state(point + np.asarray([0.3, 0.0, 0.0], np.float32))
    block = make_world(BIG.boundary, [[0.35, -0.1, 0.9, 0.6, 0.1, 1.1]])
    log = simulate(_gains(pos_kp=[3.0, 3.0, 3.0]), ref, start, PARAMS, block, NO_WIND)
    collided = np.asarray(log.collided)
    assert collided[0] and not collided[-1]
    assert float(log.clearance[0]) < 0 < float(log.clearance[-1])
    m = ro.metrics(log, ref, CONFIG)
    assert bool(m.collided) and float(m.collision_time) == 0.0


# ----------------------------------------------------------------------------- divergence, wind


def test_divergence_is_flagged_and_nothing_becomes_nan(simulate):
    ref = _hover_reference([0.0, 0.0, 1.0])
    start = quad.rest_state(ref.pos[0])
    for bad in (1e3, np.nan):  # a runaway kick at step 50, then a non-finite force
        wind = np.zeros((STEPS, 3), np.float32)
        wind[50, 0] = bad
        log = simulate(_gains(), ref, start, PARAMS, BIG, jnp.asarray(wind))
        diverged = np.asarray(log.diverged)
        assert not diverged[:50].any() and diverged[50:].all()
        assert np.all(np.isfinite(np.asarray(log.pos))) and np.all(np.isfinite(np.asarray(log.u)))
        frozen = np.broadcast_to(log.pos[50], log.pos[51:].shape)
        np.testing.assert_array_equal(log.pos[51:], frozen)
        m = ro.metrics(log, ref, CONFIG)
        assert bool(m.diverged)
        assert all(np.isfinite(float(getattr(m, f))) for f in ("pos_rmse", "vel_rmse"))


def test_constant_wind_gives_the_closed_form_steady_offset():
    """With P-only position and velocity loops and the course's inner loop, a steady force F
    along x is balanced at x - x_ref = F / (m kp kv) = 0.02 / (0.08 * 1 * 2) = 0.125 m; p2a's
    inner loop (the default) learns the force and holds the reference."""
    steps = 800
    config = ro.RolloutConfig(steps=steps)
    ref = _hover_reference([0.0, 0.0, 1.0], steps)
    evaluate = jax.jit(ro.make_evaluate(config))
    args = (_gains(), ref, quad.rest_state(ref.pos[0]), PARAMS, BIG, jnp.asarray([0.02, 0.0, 0.0]))
    m = evaluate(*args, control.InnerLoopParams.course())
    np.testing.assert_allclose(m.final_pos_error, 0.125, atol=1e-3)
    assert float(evaluate(*args).final_pos_error) < 1e-3


def test_gust_wind_has_the_requested_statistics():
    mean, sigma, tau = np.asarray([0.01, -0.02, 0.0]), np.asarray([0.005, 0.01, 0.002]), 0.2
    keys = jax.random.split(jax.random.key(0), 4000)
    w = np.asarray(
        jax.jit(jax.vmap(lambda k: disturbance.gust_wind(k, 30, DT, mean, sigma, tau)))(keys)
    )
    last = w[:, -1]
    n = len(keys)
    assert np.all(np.abs(last.mean(axis=0) - mean) < 4 * sigma / math.sqrt(n))
    np.testing.assert_allclose(last.std(axis=0), sigma, rtol=0.06)
    corr = [np.corrcoef(w[:, -2, k], w[:, -1, k])[0, 1] for k in range(3)]
    np.testing.assert_allclose(corr, math.exp(-DT / tau), atol=0.01)


# ----------------------------------------------------------------------------- the course helix


def test_settle_time_is_the_first_rest_at_the_goal(simulate, evaluate):
    move = _line_reference(STEPS // 2, length=0.1)
    rest = _hover_reference(move.pos[-1], STEPS - STEPS // 2)
    ref = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), move, rest)
    start = quad.rest_state(ref.pos[0] + jnp.asarray([0.02, 0.0, -0.01]))
    log = simulate(_gains(), ref, start, PARAMS, BIG, NO_WIND)
    m = evaluate(_gains(), ref, start, PARAMS, BIG, NO_WIND)
    # Brute force over the log: the reference at rest on its goal, the vehicle near and slow.
    goal = np.asarray(ref.pos[-1], np.float64)
    still = (np.linalg.norm(np.asarray(ref.pos) - goal, axis=1) <= 1e-3) & (
        np.linalg.norm(np.asarray(ref.vel), axis=1) <= 1e-3
    )
    near = np.linalg.norm(np.asarray(log.pos) - goal, axis=1) <= CONFIG.goal_tolerance
    slow = np.linalg.norm(np.asarray(log.vel), axis=1) <= CONFIG.settle_speed
    settled = still & near & slow
    assert settled.any()
    np.testing.assert_allclose(
        float(m.settle_time), float(log.times[np.argmax(settled)]), rtol=1e-6
    )
    assert float(ro.metrics(log, ref, CONFIG).settle_time) == float(m.settle_time)


def test_report_gains_track_the_course_helix(course_helix_csv):
    course = io.read_course_csv(course_helix_csv)
    ref = ro.reference_from_course(course)
    config = ro.RolloutConfig(steps=ref.num_samples)
    m = jax.jit(ro.make_evaluate(config))(
        control.Gains.report(),
        ref,
        quad.rest_state(ref.pos[0]),
        PARAMS,
        ro.open_world(ref.pos),
        NO_WIND,
    )
    # A helix 4 m across at up to ~2 m/s: the report's P-only gains lag by decimetres, not metres.
    assert not bool(m.diverged) and not bool(m.collided)
    assert 0.02 < float(m.pos_rmse) < 0.3
    assert float(m.max_pos_error) < 0.5
    assert bool(m.reached_goal) and float(m.goal_time) <= course.duration

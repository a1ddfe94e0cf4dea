"""The cascade: hand-worked PID steps, every loop's sign, mixer/dynamics agreement, gains files."""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p2a_jax.flight import control
from p2a_jax.flight import quadrotor as quad

INNER = control.InnerLoopParams.course()
PARAMS = quad.QuadParams.tello()
ZERO3 = jnp.zeros(3)


_rk4 = jax.jit(quad.rk4_step)


@jax.jit
def _step(gains, ctrl, state, ref_pos, ref_vel, ref_acc, ref_yaw):
    return control.step(gains, INNER, ctrl, state, ref_pos, ref_vel, ref_acc, ref_yaw)


def _level(pos=(0.0, 0.0, 1.0), vel=(0.0, 0.0, 0.0), quat=(1.0, 0.0, 0.0, 0.0), omega=(0, 0, 0)):
    return quad.QuadState(
        pos=jnp.asarray(pos, jnp.float32),
        vel=jnp.asarray(vel, jnp.float32),
        quat=jnp.asarray(quat, jnp.float32),
        omega=jnp.asarray(omega, jnp.float32),
        motor=jnp.full(4, 0.5),
    )


def _body_accel(u, state):
    """(linear acc (3,) world, angular acc (3,) body) the commands produce."""
    d = quad.derivative(state, u, PARAMS, ZERO3)
    return np.asarray(d.vel), np.asarray(d.omega)


def test_report_gains_are_the_seed_reports():
    g = control.Gains.report()
    np.testing.assert_array_equal(g.pos_kp, [1.0, 1.0, 1.5])
    np.testing.assert_array_equal(g.pos_kd, np.float32([0.1, 0.1, 0.0]))
    np.testing.assert_array_equal(g.vel_kp, [2.0, 2.0, 2.0])
    for name in ("pos_ki", "vel_ki", "vel_kd"):
        np.testing.assert_array_equal(getattr(g, name), 0.0)
    np.testing.assert_array_equal(control.Gains.unstack(g.stack()).pos_kd, g.pos_kd)


def test_unstack_keeps_leading_batch_axes():
    """A (K, 6, 3) batch of stacks unstacks to K gain settings, row by row (not to the first six
    rows of the batch) and stacks back, and a wrong shape is refused."""
    stacks = np.arange(2 * 4 * 6 * 3, dtype=np.float32).reshape(2, 4, 6, 3)
    batch = control.Gains.unstack(stacks)
    assert batch.vel_kp.shape == (2, 4, 3)
    for i, name in enumerate(control.GAIN_NAMES):
        np.testing.assert_array_equal(getattr(batch, name), stacks[..., i, :])
    np.testing.assert_array_equal(batch.stack(), stacks)
    with pytest.raises(ValueError, match=r"\(\.\.\., 6, 3\)"):
        control.Gains.unstack(np.zeros((3, 6)))


def test_gains_and_schedules_built_on_the_host_equal_their_traced_forms(lowerings):
    """report, stack, unstack, single and of on the host (numpy, no program lowered) give the
    bits jax.numpy gives inside jit."""
    rows = np.arange(18, dtype=np.float32).reshape(6, 3) / 7.0
    traced = jax.jit(lambda r: control.Gains.unstack(r).stack())(rows)
    traced_single = jax.jit(lambda r: control.GainSchedule.single(control.Gains.unstack(r)))(rows)
    jax.clear_caches()  # nothing served from this process's caches: what runs here lowers
    lowerings.clear()
    gains = control.Gains.unstack(rows)
    stacked, single = gains.stack(), control.GainSchedule.single(gains)
    table = control.GainSchedule.of([gains, control.Gains.report()], [0.0, 0.5])
    assert lowerings == []
    np.testing.assert_array_equal(np.asarray(stacked), np.asarray(traced))
    for x, y in zip(jax.tree.leaves(single), jax.tree.leaves(traced_single), strict=True):
        assert isinstance(x, jax.Array) and (x.shape, x.dtype) == (y.shape, y.dtype)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(np.asarray(table.row(0).stack()), rows)
    assert table.knots.dtype == jnp.float32 and table.rows.pos_kp.shape == (2, 3)


def test_pid_matches_a_hand_worked_sequence():
    """kp 2, ki 1, kd 0.5, limit 1, dt 0.1, alpha 0.25, errors 0.2, 0.4, 0.8."""
    mem = control.PIDState.zeros()
    outs = []
    for e in (0.2, 0.4, 0.8):
        out, mem, sat = control._pid(jnp.full(3, e), mem, 2.0, 1.0, 0.5, 1.0, 0.25, 0.1)
        outs.append((float(out[0]), bool(sat), float(mem.integral[0])))
    # step 1: d = 0.25 * 2 = 0.5; I = 0.02; out = 0.4 + 0.25 + 0.02 = 0.67
    # step 2: d = 0.25 * 2 + 0.75 * 0.5 = 0.875; I = 0.06; out = 0.8 + 0.4375 + 0.06 = 1.2975 -> 1
    # step 3: d = 0.25 * 4 + 0.75 * 0.875 = 1.65625; I = 0.14; out = 1.6 + 0.828 + 0.14 -> 1
    np.testing.assert_allclose([o[0] for o in outs], [0.67, 1.0, 1.0], rtol=1e-6)
    assert [o[1] for o in outs] == [False, True, True]
    np.testing.assert_allclose([o[2] for o in outs], [0.02, 0.06, 0.14], rtol=1e-6)
    # Anti-windup: the stored integral never leaves the output limits.
    mem = control.PIDState.zeros()
    for _ in range(40):
        _, mem, _ = control._pid(jnp.full(3, 1.0), mem, 0.0, 1.0, 0.0, 1.0, 0.25, 0.1)
    np.testing.assert_allclose(mem.integral, 1.0)


def test_hover_at_the_reference_commands_half_throttle():
    state = _level()
    u, ctrl, info = _step(
        control.Gains.report(), control.ControllerState.zeros(), state, state.pos, ZERO3, ZERO3, 0.0
    )
    np.testing.assert_allclose(u, 0.5, atol=1e-7)
    flags = ("vel_clamped", "acc_clamped", "rate_clamped", "torque_clamped", "motor_clipped")
    assert not any(bool(getattr(info, f)) for f in flags)


def test_tilt_quaternion_closed_form():
    theta = 0.4
    n = jnp.asarray([math.sin(theta), 0.0, math.cos(theta)])
    np.testing.assert_allclose(
        control.tilt_quaternion(n), [math.cos(theta / 2), 0.0, math.sin(theta / 2), 0.0], atol=1e-6
    )
    q = control.tilt_quaternion(jnp.asarray([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]))
    np.testing.assert_allclose(
        quad.quat_body_z(q),
        np.asarray([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81]),
        atol=1e-6,
    )


def test_mixer_torques_produce_matching_angular_accelerations():
    for axis in range(3):
        torque = jnp.zeros(3).at[axis].set(0.1)
        u = control.mix(jnp.asarray(0.5), torque)
        thrust, tau = quad.rotor_wrench(u, PARAMS)
        np.testing.assert_allclose(thrust, 4 * 0.5 * 0.08 * 9.81 / 2, rtol=1e-6)
        assert tau[axis] > 0
        np.testing.assert_allclose(np.delete(np.asarray(tau), axis), 0.0, atol=1e-9)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_position_error_accelerates_towards_the_reference(axis):
    """A +axis position error ends in +axis acceleration, through every loop of the cascade."""
    gains = control.Gains.report()
    state = _level()
    ref = state.pos.at[axis].add(0.3)
    ctrl = control.ControllerState.zeros()
    for _ in range(40):  # 0.4 s closed loop: tilt (or thrust) builds up
        u, ctrl, _ = _step(gains, ctrl, state, ref, ZERO3, ZERO3, 0.0)
        state = _rk4(state, u, PARAMS, ZERO3, 0.01)
    vel = np.asarray(state.vel)
    assert vel[axis] > 0.05
    # No cross-coupling between the horizontal axes; a tilt costs a little height transiently.
    assert abs(vel[1 - axis if axis < 2 else 0]) < 1e-3 * vel[axis] + 1e-6
    assert abs(vel[2 if axis < 2 else 1]) < 0.2 * vel[axis]


def test_velocity_loop_sign():
    gains = control.Gains.report()
    state = _level()
    u, _, info = _step(
        gains,
        control.ControllerState.zeros(),
        state,
        state.pos,
        jnp.asarray([0.0, 0.0, 0.5]),
        ZERO3,
        0.0,
    )
    assert float(info.throttle) > 0.5
    acc, _ = _body_accel(u, state)
    assert acc[2] > 0
    # Forward (+x) velocity wanted: the nose pitches down (+pitch rate about body y).
    u, _, info = _step(
        gains,
        control.ControllerState.zeros(),
        state,
        state.pos,
        jnp.asarray([0.5, 0.0, 0.0]),
        ZERO3,
        0.0,
    )
    assert float(info.torque[1]) > 0
    _, alpha = _body_accel(u, state)
    assert alpha[1] > 0 and abs(alpha[0]) < 1e-4


def test_attitude_and_rate_loops_oppose_errors():
    gains = control.Gains.report()
    theta = 0.2  # rolled about +x, at rest at the reference: roll back (negative torque)
    rolled = _level(quat=(math.cos(theta / 2), math.sin(theta / 2), 0.0, 0.0))
    u, _, info = _step(
        gains, control.ControllerState.zeros(), rolled, rolled.pos, ZERO3, ZERO3, 0.0
    )
    assert float(info.torque[0]) < 0 and _body_accel(u, rolled)[1][0] < 0
    spinning = _level(omega=(0.0, 0.0, 1.0))  # yaw rate, no yaw error: damped
    u, _, info = _step(
        gains, control.ControllerState.zeros(), spinning, spinning.pos, ZERO3, ZERO3, 0.0
    )
    assert float(info.torque[2]) < 0 and _body_accel(u, spinning)[1][2] < 0
    level = _level()  # a +yaw set-point: +yaw torque
    u, _, info = _step(gains, control.ControllerState.zeros(), level, level.pos, ZERO3, ZERO3, 0.3)
    assert float(info.torque[2]) > 0 and _body_accel(u, level)[1][2] > 0


def test_gradient_is_finite_at_zero_error():
    state = _level()

    def f(gains):
        u, _, _ = control.step(
            gains, INNER, control.ControllerState.zeros(), state, state.pos, ZERO3, ZERO3, 0.0
        )
        return jnp.sum(u)

    grads = jax.jit(jax.grad(f))(control.Gains.report())
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(grads))


# ----------------------------------------------------------------------------- gain schedules


def _scaled(g: control.Gains, factor: float) -> control.Gains:
    return jax.tree_util.tree_map(lambda x: factor * x, g)


def test_the_one_row_schedule_is_the_plain_gains():
    """A one-row table flies exactly as its gains (every step, bit for bit)."""
    from p2a_jax.flight import rollout as ro

    gains = _scaled(control.Gains.tuned().row(0), 1.1)
    steps = 80
    t = 0.01 * np.arange(steps)
    ref = ro.make_reference(np.stack([0.3 * t, 0 * t, 1 + 0 * t], 1))
    start = quad.rest_state(np.float32([0.1, -0.05, 1.0]))
    simulate = jax.jit(ro.make_rollout(ro.RolloutConfig(steps=steps)))
    args = (ref, start, quad.QuadParams.tello(), ro.open_world(ref.pos), jnp.zeros(3))
    plain = simulate(gains, *args)
    for variable in control.SCHEDULE_VARIABLES:
        table = simulate(control.GainSchedule.single(gains, variable), *args)
        np.testing.assert_array_equal(table.pos, plain.pos)
        np.testing.assert_array_equal(table.u, plain.u)


def test_schedule_weights_blend_neighbouring_rows_smoothly():
    rows = [_scaled(control.Gains.report(), f) for f in (1.0, 2.0, 4.0)]
    table = control.GainSchedule.of(rows, [0.0, 1.0, 3.0], "error")
    for value, expect in [
        (-1.0, [1, 0, 0]),
        (0.0, [1, 0, 0]),
        (0.5, [0.5, 0.5, 0]),
        (1.0, [0, 1, 0]),
        (2.0, [0, 0.5, 0.5]),
        (5.0, [0, 0, 1]),
    ]:
        np.testing.assert_allclose(table.weights(jnp.float32(value)), expect, atol=1e-6)
    # Smoothstep between knots: the blend is C1 in the variable (zero slope at the knots).
    w = jax.vmap(table.weights)(jnp.linspace(0.0, 3.0, 301))
    assert np.all(np.abs(w.sum(axis=1) - 1) < 1e-6) and np.all(w >= 0)
    slope = jax.vmap(jax.jacfwd(table.weights))(jnp.float32([0.0, 1.0, 3.0]))
    np.testing.assert_allclose(slope, 0.0, atol=1e-6)
    np.testing.assert_allclose(table.at(jnp.float32(0.5)).pos_kp, [1.5, 1.5, 2.25], rtol=1e-6)
    # The "tracking" variable counts velocity error too; "speed" reads the reference.
    state = quad.rest_state(np.float32([0.0, 0.0, 1.0]))
    ref_pos, ref_vel = jnp.float32([0.3, 0.0, 1.0]), jnp.float32([0.0, 0.8, 0.0])
    zero = jnp.zeros(3, jnp.float32)
    tracking = control.schedule_value("tracking", state, ref_pos, ref_vel, zero)
    np.testing.assert_allclose(tracking, np.hypot(0.3, control.TRACKING_TAU * 0.8), rtol=1e-6)
    np.testing.assert_allclose(control.schedule_value("error", state, ref_pos, ref_vel, zero), 0.3)
    np.testing.assert_allclose(control.schedule_value("speed", state, ref_pos, ref_vel, zero), 0.8)


def test_the_tilt_variable_adds_the_turn_the_reference_asks_for():
    """Hand-worked: a level vehicle asked for a = (4, 0, 0) m/s^2 must turn its thrust from e_z to
    (4, 0, g) / |(4, 0, g)|, a gap |n - e_z|^2 = 2 - 2 g / sqrt(16 + g^2), counted TILT_LENGTH m
    per unit; a matched reference (level, no acceleration) leaves the tracking error alone."""
    state = quad.rest_state(np.float32([0.0, 0.0, 1.0]))
    ref_pos, ref_vel = jnp.float32([0.3, 0.0, 1.0]), jnp.float32([0.0, 0.8, 0.0])
    g = quad.GRAVITY
    tracking = float(control.schedule_value("tracking", state, ref_pos, ref_vel, jnp.zeros(3)))
    level = control.schedule_value("tilt", state, ref_pos, ref_vel, jnp.zeros(3))
    np.testing.assert_allclose(level, tracking, rtol=1e-6)
    turn = control.schedule_value("tilt", state, ref_pos, ref_vel, jnp.float32([4.0, 0.0, 0.0]))
    gap_sq = 2.0 - 2.0 * g / np.hypot(4.0, g)
    expect = np.sqrt(tracking**2 + control.TILT_LENGTH**2 * gap_sq)
    np.testing.assert_allclose(turn, expect, rtol=1e-5)
    # A vehicle already tilted onto that thrust direction has no gap left.
    n = np.float32([4.0, 0.0, g]) / np.hypot(4.0, g)
    tilted = dataclasses.replace(state, quat=control.tilt_quaternion(jnp.asarray(n)))
    matched = control.schedule_value("tilt", tilted, ref_pos, ref_vel, jnp.float32([4, 0, 0]))
    np.testing.assert_allclose(matched, tracking, rtol=1e-5)


def test_schedules_scale_their_rows_and_refuse_bad_tables():
    rows = [control.Gains.report(), control.Gains.tuned().row(0)]
    table = control.GainSchedule.of(rows, [0.0, 0.6], "tracking")
    scaled = control.scale_gains(table, 1.5)
    np.testing.assert_allclose(scaled.stack(), 1.5 * np.asarray(table.stack()), rtol=1e-6)
    np.testing.assert_array_equal(scaled.knots, table.knots)
    from p2a_jax.errors import InputError

    for knots, variable, words in [
        ([0.0], "error", "2 rows but 1 knots"),
        ([0.5, 0.5], "error", "ascending"),
        ([0.0, 1.0], "yaw", "variable"),
    ]:
        with pytest.raises(InputError, match=words):
            control.GainSchedule.of(rows, knots, variable)


# ----------------------------------------------------------------------------- hover thrust


@functools.partial(jax.jit, static_argnums=(3,))
def _hover(inner, mass, thrust_scale, steps, wind=ZERO3):
    """Hold (0, 0, 1) from rest there with the report's gains (no integrators) for `steps` steps
    of 0.01 s in a constant wind force (N): (final position error, m; the estimate the
    controller ends with)."""
    params = quad.QuadParams.tello(mass=mass, thrust_scale=thrust_scale)
    gains, target = control.Gains.report(), jnp.array([0.0, 0.0, 1.0])

    def body(carry, _):
        state, ctrl = carry
        u, ctrl, _ = control.step(gains, inner, ctrl, state, target, ZERO3, ZERO3, 0.0)
        return (_rk4(state, u, params, wind, 0.01), ctrl), None

    (state, ctrl), _ = jax.lax.scan(
        body, (_level(), control.ControllerState.zeros()), None, length=steps
    )
    return state.pos - target, ctrl.estimate


@pytest.mark.parametrize("mass, thrust_scale", [(0.088, 0.9), (0.072, 1.1)])
def test_the_hover_thrust_estimate_removes_the_model_errors_sag(mass, thrust_scale):
    """A vehicle whose thrust-to-weight ratio is k times the model's: the course's loop sits where
    the proportional terms make up the deficit, e = g (1/k - 1) / (kp_z kv_z) below (closed form,
    the report's gains have no integrators); with the estimate the ratio is learnt and the sag
    goes."""
    k = thrust_scale * quad.TELLO_MASS / mass
    error, est = _hover(control.InnerLoopParams.course(), mass, thrust_scale, 1500)
    assert float(est.ratio) == 1.0
    expected = -quad.GRAVITY * (1.0 / k - 1.0) / (1.5 * 2.0)
    assert float(error[2]) == pytest.approx(expected, rel=0.01)
    error, est = _hover(control.InnerLoopParams.default(), mass, thrust_scale, 1500)
    assert float(est.ratio) == pytest.approx(k, rel=0.002)
    assert abs(float(error[2])) < 0.01 * abs(expected)


def test_the_force_estimate_removes_a_steady_winds_offset():
    """A constant horizontal wind force F: the course's loop (no integrators in the report's
    gains) holds F / m / (kp kv) downwind (closed form); the estimate learns F / m across the
    thrust axis and the offset goes."""
    wind = jnp.array([0.02, -0.01, 0.0])
    error, est = _hover(control.InnerLoopParams.course(), quad.TELLO_MASS, 1.0, 1500, wind)
    expected = np.asarray(wind[:2]) / quad.TELLO_MASS / (1.0 * 2.0)
    np.testing.assert_allclose(np.asarray(error[:2]), expected, rtol=0.01)
    np.testing.assert_array_equal(np.asarray(est.force), 0.0)
    error, est = _hover(control.InnerLoopParams.default(), quad.TELLO_MASS, 1.0, 1500, wind)
    np.testing.assert_allclose(
        np.asarray(est.force[:2]), np.asarray(wind[:2]) / quad.TELLO_MASS, rtol=0.01
    )
    assert np.max(np.abs(np.asarray(error))) < 0.01 * np.max(np.abs(expected))


def test_the_estimate_stays_nominal_on_the_nominal_vehicle():
    error, est = _hover(control.InnerLoopParams.default(), quad.TELLO_MASS, 1.0, 300)
    assert float(est.ratio) == pytest.approx(1.0, abs=1e-4)
    assert np.max(np.abs(np.asarray(est.force))) < 1e-3
    assert np.max(np.abs(np.asarray(error))) < 1e-4


def test_the_gradient_through_the_estimate_is_finite():
    inner = control.InnerLoopParams.default()
    moving = _level(vel=(0.5, 0.0, -0.3))

    def f(gains):
        ctrl = control.ControllerState.zeros()
        for _ in range(3):  # the estimate starts updating on the second step
            u, ctrl, _ = control.step(
                gains, inner, ctrl, moving, moving.pos + 0.2, ZERO3, ZERO3, 0.0
            )
        return jnp.sum(u) + ctrl.estimate.ratio + jnp.sum(ctrl.estimate.force)

    grads = jax.jit(jax.grad(f))(control.Gains.tuned())
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree_util.tree_leaves(grads))

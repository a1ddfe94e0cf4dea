"""Quadrotor dynamics against closed forms: hover, free fall, pure torques, motor lag, RK4 order."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p2a_jax.flight import quadrotor as quad

DT = 0.01
MASS, G = 0.08, 9.81
IXX, IZZ = 0.0097, 0.017
K = MASS * G / 2.0  # thrust of one rotor at command 1, N
D = 0.06 / math.sqrt(2.0)  # arm offset along x and y, m


def _roll(state, u, params, steps, wind=(0.0, 0.0, 0.0)):
    """Integrate `steps` RK4 steps with constant u; returns the stacked states (steps + 1)."""

    def body(s, _):
        s = quad.rk4_step(s, u, params, jnp.asarray(wind, s.pos.dtype), DT)
        return s, s

    _, states = jax.lax.scan(body, state, None, length=steps)
    return jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a[None], b]), state, states)


_roll_jit = jax.jit(_roll, static_argnums=3)


@pytest.fixture(scope="module")
def params():
    return quad.QuadParams.tello()


def test_tello_defaults_are_the_course_figures(params):
    np.testing.assert_allclose(params.mass, MASS)
    np.testing.assert_allclose(params.inertia, [IXX, IXX, IZZ])
    np.testing.assert_allclose(np.linalg.norm(params.arms, axis=1), 0.06, rtol=1e-6)
    np.testing.assert_allclose(params.hover_command(), 0.5, rtol=1e-6)
    np.testing.assert_allclose(quad.QuadParams.tello(mass=0.1).hover_command(), 0.625, rtol=1e-6)


def test_hover_at_half_throttle_holds(params):
    start = quad.rest_state([1.0, -2.0, 3.0])
    s = _roll_jit(start, jnp.full(4, 0.5), params, 300)
    np.testing.assert_allclose(s.pos[-1], [1.0, -2.0, 3.0], atol=1e-5)
    np.testing.assert_allclose(s.vel[-1], 0.0, atol=1e-5)
    np.testing.assert_allclose(s.quat[-1], [1.0, 0.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(s.omega[-1], 0.0, atol=1e-6)


def test_zero_thrust_falls_as_half_g_t_squared(params):
    s = _roll_jit(quad.rest_state([0.0, 0.0, 10.0]), jnp.zeros(4), params, 300)
    t = DT * np.arange(301)
    np.testing.assert_allclose(s.pos[:, 2], 10.0 - 0.5 * G * t**2, atol=2e-4)
    np.testing.assert_allclose(s.vel[:, 2], -G * t, atol=1e-4)
    np.testing.assert_allclose(s.pos[:, :2], 0.0, atol=1e-7)


def test_pure_yaw_torque_gives_tau_over_izz(params):
    a = 0.05
    u = jnp.asarray([0.5 + a, 0.5 + a, 0.5 - a, 0.5 - a])  # rotors 1, 2 spin the body to +yaw
    tau_z = 0.08 * K * 4 * a
    d = quad.derivative(quad.rest_state(jnp.zeros(3)), u, params, jnp.zeros(3))
    np.testing.assert_allclose(d.omega, [0.0, 0.0, tau_z / IZZ], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(d.vel, 0.0, atol=1e-5)  # total thrust still balances gravity
    # Integrated: no gyroscopic coupling about a principal axis, so yaw = 0.5 alpha t^2.
    s = _roll_jit(quad.rest_state(jnp.zeros(3)), u, params, 300)
    t = DT * np.arange(301)
    yaw = np.asarray(jax.vmap(quad.quat_to_yaw)(s.quat))
    np.testing.assert_allclose(np.unwrap(yaw), 0.5 * tau_z / IZZ * t**2, rtol=1e-4, atol=1e-5)


def test_roll_torque_from_the_arms(params):
    a = 0.02
    # Left rotors (2 back-left, 3 front-left, y = +d) up, right rotors down: roll about +x.
    u = jnp.asarray([0.5 - a, 0.5 + a, 0.5 + a, 0.5 - a])
    d = quad.derivative(quad.rest_state(jnp.zeros(3)), u, params, jnp.zeros(3))
    np.testing.assert_allclose(d.omega, [4 * D * K * a / IXX, 0.0, 0.0], rtol=1e-5, atol=1e-5)
    # Back rotors (2, 4; x = -d) up: the nose pitches down, which is +pitch about body y.
    u = jnp.asarray([0.5 - a, 0.5 + a, 0.5 - a, 0.5 + a])
    d = quad.derivative(quad.rest_state(jnp.zeros(3)), u, params, jnp.zeros(3))
    np.testing.assert_allclose(d.omega, [0.0, 4 * D * K * a / IXX, 0.0], rtol=1e-5, atol=1e-5)


def test_tilted_thrust_accelerates_along_the_body_z_axis(params):
    theta = 0.3  # roll about +x: body z leans to -y
    q = jnp.asarray([math.cos(theta / 2), math.sin(theta / 2), 0.0, 0.0])
    s = quad.QuadState(
        pos=jnp.zeros(3), vel=jnp.zeros(3), quat=q, omega=jnp.zeros(3), motor=jnp.full(4, 0.5)
    )
    d = quad.derivative(s, jnp.full(4, 0.5), params, jnp.asarray([0.0, 0.0, 0.04]))
    # thrust/m = g, wind 0.04 N / 0.08 kg = 0.5 m/s^2 up.
    expected = [0.0, -G * math.sin(theta), G * math.cos(theta) - G + 0.5]
    np.testing.assert_allclose(d.vel, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        quad.quat_rotate(q, jnp.asarray([0.0, 0.0, 1.0])), quad.quat_body_z(q), atol=1e-7
    )


def test_quaternion_stays_unit_while_tumbling(params):
    rng = np.random.default_rng(0)
    start = quad.QuadState(
        pos=jnp.zeros(3),
        vel=jnp.zeros(3),
        quat=jnp.asarray([1.0, 0.0, 0.0, 0.0]),
        omega=jnp.asarray(rng.normal(size=3) * 5.0, jnp.float32),
        motor=jnp.full(4, 0.5),
    )
    u = jnp.asarray(rng.uniform(0.3, 0.7, size=4), jnp.float32)
    s = _roll_jit(start, u, params, 300)
    np.testing.assert_allclose(np.linalg.norm(s.quat, axis=1), 1.0, atol=1e-6)


def test_quaternion_helpers_match_rotation_matrices():
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        w, x, y, z = q
        rot = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        v = rng.normal(size=3)
        qj = jnp.asarray(q, jnp.float32)
        np.testing.assert_allclose(
            quad.quat_rotate(qj, jnp.asarray(v, jnp.float32)), rot @ v, atol=1e-5
        )
        # (q p) rotates like R_q R_p.
        p = rng.normal(size=4)
        p /= np.linalg.norm(p)
        qp = quad.quat_mul(qj, jnp.asarray(p, jnp.float32))
        lhs = quad.quat_rotate(qp, jnp.asarray(v, jnp.float32))
        rhs = quad.quat_rotate(qj, quad.quat_rotate(jnp.asarray(p, jnp.float32), v))
        np.testing.assert_allclose(lhs, rhs, atol=1e-5)
    np.testing.assert_allclose(quad.quat_to_yaw(quad.quat_from_yaw(0.7)), 0.7, atol=1e-6)


def test_quaternion_rate_is_half_q_times_pure_omega():
    # Against the general Hamilton product with the pure quaternion (0, omega), in float64 numpy:
    # q (x) (0, w) = (-r . w, q_w w + r x w) for q = (q_w, r).
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        w = rng.normal(size=3)
        expect = 0.5 * np.concatenate([[-q[1:] @ w], q[0] * w + np.cross(q[1:], w)])
        got = np.asarray(quad.quat_rate(jnp.asarray(q, jnp.float32), jnp.asarray(w, jnp.float32)))
        np.testing.assert_allclose(got, expect, rtol=1e-5, atol=1e-6)


def test_motor_lag_is_first_order():
    tau = 0.05
    params = quad.QuadParams.tello(motor_tau=tau)
    s = _roll_jit(quad.rest_state(jnp.zeros(3)), jnp.full(4, 0.7), params, 50)
    t = DT * np.arange(51)
    np.testing.assert_allclose(s.motor[:, 0], 0.7 - 0.2 * np.exp(-t / tau), atol=1e-5)
    # The thrust follows the lagged motor: dv/dt = g (m(t) / 0.5 - 1), integrated in closed form.
    vz = G * ((0.7 * t - 0.2 * tau * (1 - np.exp(-t / tau))) / 0.5 - t)
    np.testing.assert_allclose(s.vel[:, 2], vz, atol=2e-4)


def test_rk4_converges_with_order_four():
    """Global error of a smooth tumbling, accelerating flight: halving dt divides it by ~16."""
    with jax.enable_x64(True):
        params = jax.tree_util.tree_map(lambda x: x.astype(jnp.float64), quad.QuadParams.tello())
        start = quad.QuadState(
            pos=jnp.zeros(3, jnp.float64),
            vel=jnp.asarray([0.3, -0.2, 0.1]),
            quat=jnp.asarray([1.0, 0.0, 0.0, 0.0]),
            omega=jnp.asarray([2.0, -1.5, 3.0]),
            motor=jnp.full(4, 0.5, jnp.float64),
        )
        u = jnp.asarray([0.55, 0.48, 0.52, 0.46])
        wind = jnp.zeros(3)
        horizon = 0.64

        def final(dt):
            n = int(round(horizon / dt))
            step = lambda s, _: (quad.rk4_step(s, u, params, wind, dt), None)  # noqa: E731
            s, _ = jax.lax.scan(step, start, None, length=n)
            return np.concatenate([np.asarray(s.pos), np.asarray(s.vel), np.asarray(s.quat)])

        ref = final(0.00125)
        errors = [np.max(np.abs(final(dt) - ref)) for dt in (0.04, 0.02, 0.01)]
    orders = np.log2(np.asarray(errors[:-1]) / np.asarray(errors[1:]))
    assert np.all(orders > 3.6) and np.all(orders < 4.4), (errors, orders)


def test_derivative_is_vmappable_over_params():
    masses = jnp.asarray([0.08, 0.1, 0.06])
    params = jax.vmap(lambda m: quad.QuadParams.tello(mass=m))(masses)
    d = jax.jit(jax.vmap(quad.derivative, in_axes=(None, None, 0, None)))(
        quad.rest_state(jnp.zeros(3)), jnp.full(4, 0.5), params, jnp.zeros(3)
    )
    np.testing.assert_allclose(d.vel[:, 2], G * (0.08 / masses - 1.0), rtol=1e-5, atol=1e-5)


def _same_leaves(a, b) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        assert isinstance(x, jax.Array) and (x.shape, x.dtype) == (y.shape, y.dtype)
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_the_host_builds_the_tello_and_a_rest_state_as_a_trace_does(lowerings):
    """Built on the host (numpy, no program lowered) or inside jit: the same bits."""
    traced_params = jax.jit(lambda m: quad.QuadParams.tello(mass=m, motor_tau=0.02))(0.09)
    traced_state = jax.jit(quad.rest_state)(jnp.asarray([1.0, -2.5, 0.3]), 0.4)
    jax.clear_caches()  # nothing served from this process's caches: what runs here lowers
    lowerings.clear()
    params = quad.QuadParams.tello(mass=0.09, motor_tau=0.02)
    state = quad.rest_state([1.0, -2.5, 0.3], 0.4)
    assert lowerings == []
    _same_leaves(params, traced_params)
    _same_leaves(state, traced_state)

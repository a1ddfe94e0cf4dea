"""Rigid-body dynamics of the course quadrotor (DJI Tello) and an RK4 step.

Frames and conventions (stated once, used everywhere in the package):
  * World frame: x, y horizontal, z up; gravity is -g e_z.
  * Body frame: x forward, y left, z up (along the collective thrust).
  * Quaternions are scalar-first (w, x, y, z), unit, and rotate body vectors into the world frame:
    v_world = q (x) v_body (x) q*. Angular velocity `omega` is in the body frame, and
    dq/dt = 0.5 q (x) (0, omega).

Rotors (X configuration, 0.06 m half-diagonal, arm = (+-1, +-1, 0) 0.06/sqrt(2) in the body frame),
in the order the controller's mixer uses:

    rotor 1 front-right (+d, -d)   yaw torque +0.08 T
    rotor 2 back-left   (-d, +d)   yaw torque +0.08 T
    rotor 3 front-left  (+d, +d)   yaw torque -0.08 T
    rotor 4 back-right  (-d, -d)   yaw torque -0.08 T

Each rotor's thrust is T_i = thrust_scale * max_rotor_thrust * m_i along body +z, with m_i in
[0, 1] the normalised motor command; max_rotor_thrust = 0.08 kg * 9.81 m/s^2 * 2 / 4, so the
nominal vehicle hovers at m_i = 0.5. Changing `mass` (a robustness study) keeps the motors: the
hover command becomes mass / 0.08 * 0.5 / thrust_scale.

Motor lag (off by default): with motor_tau > 0 the actual commands follow the requested ones as a
first-order lag dm/dt = (u - m) / motor_tau, integrated with the rigid body by RK4 (stable for
dt / motor_tau below about 2.7; use motor_tau >= 0.004 s at dt = 0.01 s). With motor_tau == 0 the
motors respond instantly (the course's model) and `QuadState.motor` just records the last command.

Wind is an external force in the world frame (N), held constant over a step; a gusting wind is a
sequence of such forces, one per step (see `disturbance.gust_wind`).

The functions take one vehicle (write-for-one, vmap outside) and work under jit, vmap and grad.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.numerics import at_least, clamp
from p2a_jax.runtime import host

#: Course Tello constants.
TELLO_MASS = 0.08
TELLO_INERTIA = (0.0097, 0.0097, 0.017)
GRAVITY = 9.81
ARM_HALF_DIAGONAL = 0.06
YAW_DRAG_COEFF = 0.08
#: Thrust of one rotor at full command (u = 1), N: m g * 2 / 4.
MAX_ROTOR_THRUST = TELLO_MASS * GRAVITY * 2.0 / 4.0
#: Rotor sign patterns in the mixer's order (front-right, back-left, front-left, back-right).
ROTOR_X_SIGNS = (1.0, -1.0, 1.0, -1.0)
ROTOR_Y_SIGNS = (-1.0, 1.0, 1.0, -1.0)
ROTOR_YAW_SIGNS = (1.0, 1.0, -1.0, -1.0)


def _f32(x) -> jax.Array:
    return jnp.asarray(x, jnp.float32)


def _f32_host(x) -> np.ndarray:
    return np.asarray(x, np.float32)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class QuadParams:
    """Physical parameters of the vehicle. Every field is an array, so any of them can be swept,
    vmapped or differentiated (robustness studies change mass, inertia, thrust_scale, motor_tau).

    Attributes:
      mass: () kg.
      inertia: (3,) kg m^2, diagonal of the body-frame inertia tensor.
      gravity: () m/s^2.
      arms: (4, 3) m, rotor positions in the body frame, in the mixer's rotor order.
      yaw_signs: (4,) +-1, sign of each rotor's reaction torque about body +z.
      yaw_coeff: () m, reaction torque per newton of thrust (0.08).
      max_rotor_thrust: () N, thrust of one rotor at command 1.
      thrust_scale: () multiplier on every rotor's thrust (1 = nominal).
      motor_tau: () s, first-order motor time constant; 0 = instant motors.
    """

    mass: jax.Array
    inertia: jax.Array
    gravity: jax.Array
    arms: jax.Array
    yaw_signs: jax.Array
    yaw_coeff: jax.Array
    max_rotor_thrust: jax.Array
    thrust_scale: jax.Array
    motor_tau: jax.Array

    @classmethod
    def tello(
        cls,
        mass: float = TELLO_MASS,
        inertia=TELLO_INERTIA,
        thrust_scale: float = 1.0,
        motor_tau: float = 0.0,
    ) -> QuadParams:
        """The course's Tello (mass 0.08 kg, inertia diag(0.0097, 0.0097, 0.017) kg m^2, 0.06 m
        half-diagonal X, yaw drag 0.08, hover at half command), with optional overrides."""
        d = ARM_HALF_DIAGONAL / math.sqrt(2.0)
        # On the host in numpy (runtime/host.py: eager jax.numpy compiles a program per call).
        traced = host.is_traced(mass, inertia, thrust_scale, motor_tau)
        xp, f32 = (jnp, _f32) if traced else (np, _f32_host)
        arms = xp.stack(
            [f32(ROTOR_X_SIGNS) * d, f32(ROTOR_Y_SIGNS) * d, xp.zeros(4, np.float32)], axis=1
        )
        params = cls(
            mass=f32(mass),
            inertia=xp.broadcast_to(f32(inertia), (3,)),
            gravity=f32(GRAVITY),
            arms=arms,
            yaw_signs=f32(ROTOR_YAW_SIGNS),
            yaw_coeff=f32(YAW_DRAG_COEFF),
            max_rotor_thrust=f32(MAX_ROTOR_THRUST),
            thrust_scale=f32(thrust_scale),
            motor_tau=f32(motor_tau),
        )
        return host.to_device(params)  # numpy leaves onto the device; traced ones as they are

    def hover_command(self) -> jax.Array:
        """() the motor command (same on all rotors) whose thrust balances gravity."""
        return self.mass * self.gravity / (4.0 * self.thrust_scale * self.max_rotor_thrust)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class QuadState:
    """The vehicle's state.

    Attributes:
      pos: (3,) m, world frame.
      vel: (3,) m/s, world frame.
      quat: (4,) unit quaternion (w, x, y, z), body to world.
      omega: (3,) rad/s, body rates (roll, pitch, yaw rate about body x, y, z).
      motor: (4,) actual normalised motor commands (the lag's state; the last command when
        motor_tau == 0).
    """

    pos: jax.Array
    vel: jax.Array
    quat: jax.Array
    omega: jax.Array
    motor: jax.Array


def rest_state(pos, motor=0.5) -> QuadState:
    """At rest and level at `pos` ((3,) m, world frame), motors at `motor` (default hover)."""
    traced = host.is_traced(pos, motor)
    xp, f32 = (jnp, _f32) if traced else (np, _f32_host)
    pos = f32(pos)
    state = QuadState(
        pos=pos,
        vel=xp.zeros_like(pos),
        quat=f32([1.0, 0.0, 0.0, 0.0]),
        omega=xp.zeros_like(pos),
        motor=xp.broadcast_to(f32(motor), (4,)),
    )
    return host.to_device(state)


# ----------------------------------------------------------------------------- quaternions
# Written component by component on small arrays (no (4, 4) matrices).


def quat_mul(p: jax.Array, q: jax.Array) -> jax.Array:
    """Hamilton product p (x) q of (4,) scalar-first quaternions."""
    pw, px, py, pz = p[0], p[1], p[2], p[3]
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ]
    )


def quat_rate(q: jax.Array, omega: jax.Array) -> jax.Array:
    """(4,) dq/dt = 0.5 q (x) (0, omega) for body rates omega (3,) rad/s, written out (the pure
    quaternion's zero real part dropped)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    p, r, s = omega[0], omega[1], omega[2]
    return 0.5 * jnp.stack(
        [
            -x * p - y * r - z * s,
            w * p + y * s - z * r,
            w * r - x * s + z * p,
            w * s + x * r - y * p,
        ]
    )


def quat_conj(q: jax.Array) -> jax.Array:
    """(4,) conjugate (the inverse of a unit quaternion)."""
    return q * jnp.asarray([1.0, -1.0, -1.0, -1.0], q.dtype)


def _cross(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def quat_rotate(q: jax.Array, v: jax.Array) -> jax.Array:
    """(3,) q (x) v (x) q*: a body-frame vector `v` (3,) expressed in the world frame."""
    r = q[1:]
    t = 2.0 * _cross(r, v)
    return v + q[0] * t + _cross(r, t)


def quat_body_z(q: jax.Array) -> jax.Array:
    """(3,) the body z axis in the world frame (third column of the rotation matrix)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.stack([2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)])


def quat_from_yaw(yaw: jax.Array) -> jax.Array:
    """(4,) rotation by `yaw` () rad about world +z."""
    half = 0.5 * jnp.asarray(yaw)
    zero = 0.0 * half
    return jnp.stack([jnp.cos(half), zero, zero, jnp.sin(half)])


def quat_to_yaw(q: jax.Array) -> jax.Array:
    """() rad, the yaw (z-y-x Euler) of a (4,) quaternion, in (-pi, pi]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return jnp.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_normalize(q: jax.Array) -> jax.Array:
    """(4,) q / |q|, safe at |q| = 0 (returns a finite value with finite gradients)."""
    return q * jax.lax.rsqrt(at_least(jnp.sum(q * q), 1e-12))


# ----------------------------------------------------------------------------- dynamics


def rotor_wrench(motor: jax.Array, params: QuadParams):
    """Collective thrust and body torque of the rotors.

    Args:
      motor: (4,) normalised commands, clipped to [0, 1] here (a motor cannot do more).
      params: the vehicle.

    Returns:
      thrust: () N along body +z.
      torque: (3,) N m, body frame.
    """
    f = params.thrust_scale * params.max_rotor_thrust * clamp(motor, 0.0, 1.0)  # (4,) N
    arms = params.arms
    # tau = sum r_i x (0, 0, f_i) = sum (y_i f_i, -x_i f_i, 0), plus the rotors' reaction torque.
    torque = jnp.stack(
        [
            jnp.sum(arms[:, 1] * f),
            -jnp.sum(arms[:, 0] * f),
            params.yaw_coeff * jnp.sum(params.yaw_signs * f),
        ]
    )
    return jnp.sum(f), torque


def _lagged(params: QuadParams):
    """(lag on?, a safe divisor): the double-where keeps gradients finite at motor_tau == 0."""
    lag = params.motor_tau > 0.0
    return lag, jnp.where(lag, params.motor_tau, 1.0)


def derivative(state: QuadState, u: jax.Array, params: QuadParams, wind_force: jax.Array):
    """Time derivative of the state (Newton-Euler with the unit-quaternion kinematics).

    Args:
      state: the current state.
      u: (4,) requested normalised motor commands (the mixer's output).
      params: the vehicle.
      wind_force: (3,) N, external force in the world frame.

    Returns:
      A QuadState of derivatives: (vel, acc, dq/dt, domega/dt, dmotor/dt), SI units.
    """
    lag, tau = _lagged(params)
    motor = jnp.where(lag, state.motor, u)
    thrust, torque = rotor_wrench(motor, params)
    q = state.quat
    gravity = params.gravity * jnp.asarray([0.0, 0.0, 1.0], q.dtype)
    # Multiplications by reciprocals of the (undifferentiated) parameters, not divisions: XLA's
    # CPU backend keeps each division of the tangents (jax.jvp / jacfwd) as its own kernel.
    acc = (thrust * quat_body_z(q) + wind_force) * (1.0 / params.mass) - gravity
    w = state.omega
    domega = (torque - _cross(w, params.inertia * w)) * (1.0 / params.inertia)
    dq = quat_rate(q, w)
    dmotor = jnp.where(lag, (u - state.motor) * (1.0 / tau), 0.0 * u)
    return QuadState(pos=state.vel, vel=acc, quat=dq, omega=domega, motor=dmotor)


def _axpy(a, x: QuadState, y: QuadState) -> QuadState:
    """y + a x, leaf by leaf."""
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(
    state: QuadState, u: jax.Array, params: QuadParams, wind_force: jax.Array, dt
) -> QuadState:
    """Advance one step of `dt` s with the classical 4th-order Runge-Kutta method, the commands
    `u` (4,) and the wind force (3,) N held constant over the step; the quaternion is renormalised
    afterwards. With instant motors, `motor` of the result is `u`."""
    k1 = derivative(state, u, params, wind_force)
    k2 = derivative(_axpy(0.5 * dt, k1, state), u, params, wind_force)
    k3 = derivative(_axpy(0.5 * dt, k2, state), u, params, wind_force)
    k4 = derivative(_axpy(dt, k3, state), u, params, wind_force)
    incr = jax.tree_util.tree_map(
        lambda a, b, c, d: (a + 2.0 * (b + c) + d) * (1.0 / 6.0), k1, k2, k3, k4
    )
    new = _axpy(dt, incr, state)
    lag, _ = _lagged(params)
    return dataclasses.replace(
        new, quat=quat_normalize(new.quat), motor=jnp.where(lag, new.motor, u)
    )

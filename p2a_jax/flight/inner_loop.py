"""The cascade's fixed part and its memory: the inner-loop parameters, the PIDs' and the
disturbance estimates' state carried from step to step, and what one step reports.

    InnerLoopParams      limits, attitude and body-rate loop gains, the controller's model and the
                         estimates' time constants (`course()` the course's, `default()` p2a's)
    PIDState             one 3-axis PID's memory
    DisturbanceEstimate  the hover-thrust ratio and external-force estimates' memory
    ControllerState      the cascade's whole memory
    StepInfo             what one step clamped, and its pre-mixer commands
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight.config import ESTIMATE_TAU
from p2a_jax.runtime import host


def _vec3(x) -> jax.Array:
    # Constants: put on the device from numpy (no conversion program compiled on the host).
    return host.device_array(np.broadcast_to(np.asarray(x, np.float32), (3,)))


#: m/s^2, bound on each axis of the measured external force (a collision is not wind).
FORCE_LIMIT = 5.0
#: Bounds of the hover-thrust ratio (measured and estimated): the estimate never strays beyond
#: what a vehicle could plausibly be, so a collision or a free fall cannot wreck it.
THRUST_RATIO_RANGE = (0.5, 2.0)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class InnerLoopParams:
    """The fixed part of the cascade (the course's values by default). Arrays, so they can be
    differentiated or swept too.

    Attributes:
      vel_limit: () m/s, clamp of the position PID output (velocity correction).
      acc_limit: () m/s^2, clamp of the velocity PID output (acceleration correction).
      att_tau: () s, closed-loop time constant of the attitude P loop.
      att_scale: (3,) scale of the rate set-point per body axis (yaw de-prioritised).
      rate_limit: () rad/s, clamp of the body-rate set-point.
      rate_kp, rate_ki, rate_kd: (3,) body-rate PID gains (rad/s -> normalised torque).
      torque_limit: () clamp of the rate PID output (normalised torque command).
      filter_tau: () s, time constant of every PID's derivative low-pass.
      gravity: () m/s^2, the controller's model of g.
      hover_throttle: () the command the controller assumes hovers (0.5).
      thrust_tau: () s, time constant of the hover-thrust estimate (`DisturbanceEstimate`); 0
        turns it off (the course's: the throttle always assumes the nominal vehicle).
      force_tau: () s, time constant of the external-force estimate; 0 turns it off (the
        course's).
    """

    vel_limit: jax.Array
    acc_limit: jax.Array
    att_tau: jax.Array
    att_scale: jax.Array
    rate_limit: jax.Array
    rate_kp: jax.Array
    rate_ki: jax.Array
    rate_kd: jax.Array
    torque_limit: jax.Array
    filter_tau: jax.Array
    gravity: jax.Array
    hover_throttle: jax.Array
    thrust_tau: jax.Array
    force_tau: jax.Array

    @classmethod
    def course(cls) -> InnerLoopParams:
        """The course's inner loop exactly (both estimates off)."""
        f = host.device_array
        return cls(
            vel_limit=f(10.0),
            acc_limit=f(5.0),
            att_tau=f(0.3),
            att_scale=_vec3([1.0, 1.0, 0.4]),
            rate_limit=f(1.5),
            rate_kp=_vec3(6.0),
            rate_ki=_vec3(0.0),
            rate_kd=_vec3(6.0 / 15.0),
            torque_limit=f(0.3),
            filter_tau=f(0.04),
            gravity=f(quad.GRAVITY),
            hover_throttle=f(0.5),
            thrust_tau=f(0.0),
            force_tau=f(0.0),
        )

    @classmethod
    def default(cls) -> InnerLoopParams:
        """p2a's inner loop, what every flight flies unless told otherwise: the course's with both
        estimates on (ESTIMATE_TAU)."""
        return cls.course().estimating(ESTIMATE_TAU)

    def estimating(self, tau) -> InnerLoopParams:
        """These parameters with both estimates' time constants set to `tau` s (0: both off)."""
        tau = jnp.float32(tau) if host.is_traced(tau) else host.device_array(tau)
        return dataclasses.replace(self, thrust_tau=tau, force_tau=tau)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PIDState:
    """Memory of a 3-axis PID.

    Attributes:
      prev_err: (3,) the previous error (loop units).
      deriv: (3,) the low-pass filtered error derivative (loop units / s).
      integral: (3,) the clamped error integral (loop units s).
    """

    prev_err: jax.Array
    deriv: jax.Array
    integral: jax.Array

    @classmethod
    def zeros(cls) -> PIDState:
        z = jnp.zeros(3, jnp.float32)
        return cls(prev_err=z, deriv=z, integral=z)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class DisturbanceEstimate:
    """The estimates' memory: how much more specific thrust the vehicle makes than the
    controller's nominal model (mass and rotor thrust are both off by up to +-10% in the
    randomised conditions), and the external force the wind applies.

    Attributes:
      ratio: () realised / modelled specific thrust (1 = the nominal vehicle).
      force: (3,) m/s^2, world frame, the external force per unit mass across the thrust axis
        (wind), low-passed.
      prev_vel: (3,) m/s, the velocity measured at the previous step.
      prev_bz: (3,) its body z axis.
      prev_thrust: () m/s^2, the modelled specific thrust the previous step's clipped motor
        commands asked for (their mean / hover_throttle g).
      valid: () float, 1 once prev_vel and prev_thrust hold a step's values.
    """

    ratio: jax.Array
    force: jax.Array
    prev_vel: jax.Array
    prev_bz: jax.Array
    prev_thrust: jax.Array
    valid: jax.Array

    @classmethod
    def nominal(cls) -> DisturbanceEstimate:
        z = jnp.zeros((), jnp.float32)
        z3 = jnp.zeros(3, jnp.float32)
        return cls(
            ratio=jnp.ones((), jnp.float32),
            force=z3,
            prev_vel=z3,
            prev_bz=jnp.array([0.0, 0.0, 1.0], jnp.float32),
            prev_thrust=z,
            valid=z,
        )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ControllerState:
    """Memory of the cascade: position and velocity PIDs (world axes), body-rate PID (body axes)
    and the disturbance estimates."""

    pos: PIDState
    vel: PIDState
    rate: PIDState
    estimate: DisturbanceEstimate

    @classmethod
    def zeros(cls) -> ControllerState:
        """The course's start: every error, derivative and integral zero, the nominal vehicle, no
        wind."""
        return cls(
            pos=PIDState.zeros(),
            vel=PIDState.zeros(),
            rate=PIDState.zeros(),
            estimate=DisturbanceEstimate.nominal(),
        )


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class StepInfo:
    """What one step clamped (each a () bool: any axis / any rotor), and the pre-mixer commands.

    Attributes:
      vel_clamped: the position PID hit +-vel_limit.
      acc_clamped: the velocity PID hit +-acc_limit.
      rate_clamped: the attitude loop's rate set-point hit +-rate_limit.
      torque_clamped: the rate PID hit +-torque_limit.
      motor_clipped: a mixer output fell outside [0, 1] (the command actually saturated).
      throttle: () collective command before mixing.
      torque: (3,) normalised torque commands (tau_x, tau_y, tau_z).
    """

    vel_clamped: jax.Array
    acc_clamped: jax.Array
    rate_clamped: jax.Array
    torque_clamped: jax.Array
    motor_clipped: jax.Array
    throttle: jax.Array
    torque: jax.Array

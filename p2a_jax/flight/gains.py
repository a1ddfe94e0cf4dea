"""The cascade's 18 tunable gains and their schedules.

    Gains          the position and velocity loops' kp / ki / kd per world axis, (3,) each
    GainSchedule   R rows of Gains blended by a scheduling variable inside the jitted step
    gains_at       the Gains one step flies (a schedule evaluated at its variable)

Host-side helpers build, validate and serialise both (`from_dict` / `to_dict`), and
`scale_gains` scales every gain of either. Every array function works under jit, vmap and grad.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.flight import presets
from p2a_jax.flight import quadrotor as quad
from p2a_jax.flight.config import GAIN_NAMES, SCHEDULE_VARIABLES
from p2a_jax.numerics import clamp, safe_norm, safe_sqrt, sum_sq3
from p2a_jax.runtime import host


def _vec3(x) -> jax.Array:
    if host.is_traced(x):
        return jnp.broadcast_to(jnp.asarray(x, jnp.float32), (3,))
    # On the host in numpy (runtime/host.py: eager jax.numpy compiles a program per call).
    return host.device_array(np.broadcast_to(np.asarray(x, np.float32), (3,)).copy())


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Gains:
    """The 18 tunable gains. Each field is (3,) for the world x, y, z axes.

    Attributes:
      pos_kp: (3,) 1/s, position error (m) -> velocity set-point (m/s).
      pos_ki: (3,) 1/s^2.
      pos_kd: (3,) dimensionless.
      vel_kp: (3,) 1/s, velocity error (m/s) -> acceleration set-point (m/s^2).
      vel_ki: (3,) 1/s^2.
      vel_kd: (3,) dimensionless.
    """

    pos_kp: jax.Array
    pos_ki: jax.Array
    pos_kd: jax.Array
    vel_kp: jax.Array
    vel_ki: jax.Array
    vel_kd: jax.Array

    @classmethod
    def report(cls) -> Gains:
        """The seed report's hand-tuned (kp, ki, kd): x, y (1, 0, 0.1), z (1.5, 0, 0);
        vx, vy, vz (2, 0, 0)."""
        return cls(
            pos_kp=_vec3([1.0, 1.0, 1.5]),
            pos_ki=_vec3(0.0),
            pos_kd=_vec3([0.1, 0.1, 0.0]),
            vel_kp=_vec3(2.0),
            vel_ki=_vec3(0.0),
            vel_kd=_vec3(0.0),
        )

    @classmethod
    def tuned(cls) -> GainSchedule:
        """The shipped preset (`p2a fly`'s default), presets.TUNED: the two-row GainSchedule that
        `p2a tune` finds with its default settings (stiff gains close to the reference, soft ones
        far from it)."""
        data = presets.TUNED
        rows = [cls(**{n: _vec3(row[n]) for n in GAIN_NAMES}) for row in data["rows"]]
        return GainSchedule.of(rows, data["knots"], data["variable"])

    def stack(self) -> jax.Array:
        """(..., 6, 3): rows in GAIN_NAMES order (for optimisers and tables); a batch of gain
        settings with (..., 3) leaves gives a batch of stacks."""
        rows = [getattr(self, n) for n in GAIN_NAMES]
        if host.is_traced(rows):
            return jnp.stack(rows, axis=-2)
        return host.to_device(np.stack([np.asarray(r) for r in rows], axis=-2))

    @classmethod
    def unstack(cls, array) -> Gains:
        """Inverse of `stack`: (..., 6, 3) -> Gains with (..., 3) leaves, so a (K, 6, 3) batch
        of stacks gives a batch of K gain settings (works under jit, vmap and grad)."""
        traced = host.is_traced(array)
        array = jnp.asarray(array) if traced else np.asarray(array)
        if array.shape[-2:] != (len(GAIN_NAMES), 3):
            raise ValueError(f"Gains.unstack: expected (..., 6, 3), got {array.shape}")
        rows = [array[..., i, :] for i in range(len(GAIN_NAMES))]
        return cls(*(rows if traced else host.to_device([r.copy() for r in rows])))

    def to_dict(self) -> dict[str, list[float]]:
        """{name: [x, y, z]} of plain floats (host side; not under jit)."""
        return {n: [float(v) for v in np.asarray(getattr(self, n))] for n in GAIN_NAMES}

    @classmethod
    def from_dict(cls, data, source: str = "gains") -> Gains:
        """Validate and build Gains from {name: [x, y, z]} (host side).

        Raises:
          InputError: naming `source` and the key, for a non-dict, a missing or unknown key, a
            value that is not a list of 3 numbers, or a negative or non-finite gain.
        """
        if not isinstance(data, dict):
            raise InputError(
                f"{source}: expected an object with keys {', '.join(GAIN_NAMES)}, got "
                f"{type(data).__name__}"
            )
        missing = [n for n in GAIN_NAMES if n not in data]
        if missing:
            raise InputError(
                f"{source}: missing gain(s) {', '.join(missing)}; give each as [x, y, z]"
            )
        unknown = sorted(set(data) - set(GAIN_NAMES))
        if unknown:
            raise InputError(
                f"{source}: unknown key(s) {', '.join(map(str, unknown))}; "
                f"the gains are {', '.join(GAIN_NAMES)}"
            )
        values = {}
        for n in GAIN_NAMES:
            v = data[n]
            if not isinstance(v, list) or len(v) != 3:
                raise InputError(
                    f"{source}: '{n}' must be a list of 3 numbers [x, y, z], got {v!r}"
                )
            for axis, item in zip("xyz", v, strict=True):
                if isinstance(item, bool) or not isinstance(item, (int, float)):
                    raise InputError(f"{source}: '{n}' {axis} is {item!r}, not a number")
                if not math.isfinite(item):
                    raise InputError(f"{source}: '{n}' {axis} is {item}; gains must be finite")
                if item < 0:
                    raise InputError(
                        f"{source}: '{n}' {axis} is {item:g}; gains must be >= 0 (the loops' signs "
                        "are built in)"
                    )
            values[n] = _vec3([float(x) for x in v])
        return cls(**values)


#: s, the weight of the velocity error in the "tracking" variable (a metre of position error
#: counts as much as 1 / TRACKING_TAU m/s of velocity error).
TRACKING_TAU = 0.5
#: m, how much a unit gap between the reference's thrust direction and the body z axis counts in
#: the "tilt" variable (a 22 degree gap, the turn a 4 m/s^2 acceleration step asks for, counts as
#: 0.57 m of tracking error).
TILT_LENGTH = 1.5


@functools.partial(
    jax.tree_util.register_dataclass, data_fields=["rows", "knots"], meta_fields=["variable"]
)
@dataclasses.dataclass(frozen=True)
class GainSchedule:
    """R sets of the 18 gains blended by a scheduling variable, inside the jitted step: soft gains
    far from the reference (where stiff ones saturate the attitude loop), stiff ones close to it.

    Row r applies where the variable equals knots[r]; between two knots the gains blend with a
    smoothstep of the variable (C1 in it, so the closed loop has no kinks), and beyond the first
    or last knot the end row holds. One row is plain gains (`at` returns them exactly).

    Attributes:
      rows: Gains with (R, 3) leaves, row r's gains.
      knots: (R,) ascending values of the variable where each row applies.
      variable: "error" (|r - x|, m, the position error's magnitude), "tracking"
        (sqrt(|r - x|^2 + (TRACKING_TAU |r' - v|)^2), m: position and velocity error together),
        "tilt" (sqrt(tracking^2 + (TILT_LENGTH |n_ref - b_z|)^2), m: tracking plus the gap
        between the thrust direction the reference's acceleration asks for, n_ref = unit(r'' +
        g e_z), and the body z axis b_z; it rises the moment the reference turns faster than the
        attitude loop follows, before the error has grown) or "speed" (|r'|, m/s, the
        reference's speed). Static.
    """

    rows: Gains
    knots: jax.Array
    variable: str = "error"

    @property
    def num_rows(self) -> int:
        return int(self.knots.shape[-1])

    @classmethod
    def single(cls, gains: Gains, variable: str = "error") -> GainSchedule:
        """The one-row table of `gains` (flies exactly as `gains`)."""
        if host.is_traced(gains):
            rows = jax.tree_util.tree_map(lambda g: jnp.asarray(g)[None], gains)
            return cls(rows=rows, knots=jnp.zeros(1, jnp.float32), variable=variable)
        rows = jax.tree_util.tree_map(lambda g: np.asarray(g)[None], gains)
        return cls(
            rows=host.to_device(rows),
            knots=host.device_array(np.zeros(1)),
            variable=variable,
        )

    @classmethod
    def of(cls, gains_rows, knots, variable: str = "error") -> GainSchedule:
        """A table from a sequence of Gains and their knots (host side).

        Raises:
          InputError: for a knot count that does not match, knots that are not strictly
            ascending and finite, or an unknown variable.
        """
        knots = [float(k) for k in knots]
        if len(knots) != len(gains_rows) or not knots:
            raise InputError(f"schedule: {len(gains_rows)} rows but {len(knots)} knots")
        if not all(math.isfinite(k) for k in knots) or any(
            b <= a for a, b in zip(knots, knots[1:], strict=False)
        ):
            raise InputError(f"schedule: knots {knots} must be finite and strictly ascending")
        if variable not in SCHEDULE_VARIABLES:
            raise InputError(
                f"schedule: variable {variable!r}; use one of {', '.join(SCHEDULE_VARIABLES)}"
            )
        if host.is_traced(gains_rows):
            rows = jax.tree_util.tree_map(lambda *g: jnp.stack(g), *gains_rows)
        else:
            rows = host.to_device(jax.tree_util.tree_map(lambda *g: np.stack(g), *gains_rows))
        return cls(rows=rows, knots=host.device_array(knots), variable=variable)

    def weights(self, value) -> jax.Array:
        """(R,) blend weights of the rows at `value` () of the variable (they sum to 1)."""
        k = self.knots
        if k.shape[-1] == 1:
            return jnp.ones_like(k)
        # t_r: progress through the interval [k_r, k_{r+1}], smoothstepped; row weights are the
        # differences of the cumulative progress.
        t = clamp((value - k[:-1]) / (k[1:] - k[:-1]), 0.0, 1.0)
        s = t * t * (3.0 - 2.0 * t)
        ones = jnp.ones_like(k[:1])
        upto = jnp.concatenate([ones, s])  # reached row r (row 0 always)
        beyond = jnp.concatenate([s, jnp.zeros_like(ones)])  # went past row r
        return upto - beyond

    def at(self, value) -> Gains:
        """The blended Gains at `value` () of the variable."""
        if self.knots.shape[-1] == 1:
            return jax.tree_util.tree_map(lambda g: g[0], self.rows)
        w = self.weights(value)
        return jax.tree_util.tree_map(lambda g: jnp.tensordot(w, g, axes=1), self.rows)

    def row(self, r: int) -> Gains:
        """Row r's Gains (what the schedule flies at knots[r])."""
        return jax.tree_util.tree_map(lambda g: g[r], self.rows)

    def stack(self) -> jax.Array:
        """(R, 6, 3): the rows in Gains.stack layout."""
        return self.rows.stack()

    def to_dict(self) -> dict:
        """{"variable", "knots", "rows": [{name: [x, y, z]}, ...]} of plain floats (host side)."""
        rows = np.asarray(self.rows.stack(), np.float64)
        return {
            "variable": self.variable,
            "knots": [float(k) for k in np.asarray(self.knots)],
            "rows": [Gains.unstack(np.asarray(r, np.float32)).to_dict() for r in rows],
        }

    @classmethod
    def from_dict(cls, data, source: str = "gains") -> GainSchedule:
        """Validate and build a schedule from `to_dict`'s layout (host side).

        Raises:
          InputError: naming `source` and what is wrong.
        """
        if not isinstance(data, dict) or not isinstance(data.get("rows"), list):
            raise InputError(f"{source}: a schedule needs 'rows': [gains, ...] and 'knots'")
        knots = data.get("knots")
        if not isinstance(knots, list) or not all(
            isinstance(k, (int, float)) and not isinstance(k, bool) for k in knots
        ):
            raise InputError(f"{source}: 'knots' must be a list of numbers")
        unknown = sorted(set(data) - {"rows", "knots", "variable"})
        if unknown:
            raise InputError(f"{source}: unknown key(s) {', '.join(unknown)} in the schedule")
        rows = [Gains.from_dict(r, source=f"{source} row {i}") for i, r in enumerate(data["rows"])]
        try:
            return cls.of(rows, knots, data.get("variable", "error"))
        except InputError as e:
            raise InputError(f"{source}: {e}") from None


def schedule_value(
    variable: str, state: quad.QuadState, ref_pos, ref_vel, ref_acc, gravity=quad.GRAVITY
) -> jax.Array:
    """() the value of a GainSchedule's variable at this step (see GainSchedule.variable)."""
    if variable == "error":
        return safe_norm(ref_pos - state.pos)
    if variable == "speed":
        return safe_norm(ref_vel)
    tracking_sq = sum_sq3(ref_pos - state.pos) + sum_sq3(TRACKING_TAU * (ref_vel - state.vel))
    if variable == "tilt":
        f = jnp.stack([ref_acc[0], ref_acc[1], ref_acc[2] + gravity])
        gap = f * (1.0 / safe_norm(f)) - quad.quat_body_z(state.quat)
        tracking_sq = tracking_sq + sum_sq3(TILT_LENGTH * gap)
    return safe_sqrt(tracking_sq, 1e-12)


def gains_at(
    gains, state: quad.QuadState, ref_pos, ref_vel, ref_acc, gravity=quad.GRAVITY
) -> Gains:
    """The Gains to fly this step: `gains` itself, or a GainSchedule evaluated at its variable."""
    if isinstance(gains, Gains):
        return gains
    return gains.at(schedule_value(gains.variable, state, ref_pos, ref_vel, ref_acc, gravity))


def scale_gains(gains, factor):
    """Every gain times `factor` (() or a leading batch axis of factors on a batch of gains); a
    schedule's rows scale, its knots stay."""
    if isinstance(gains, GainSchedule):
        return dataclasses.replace(gains, rows=scale_gains(gains.rows, factor))
    factor = jnp.asarray(factor)
    return jax.tree_util.tree_map(
        lambda g: factor.reshape(factor.shape + (1,) * (g.ndim - factor.ndim)) * g, gains
    )


def gains_from_dict(data, source: str = "gains"):
    """Gains or a GainSchedule from their dict layouts (a dict with 'rows' is a schedule)."""
    if isinstance(data, dict) and "rows" in data:
        return GainSchedule.from_dict(data, source)
    return Gains.from_dict(data, source)

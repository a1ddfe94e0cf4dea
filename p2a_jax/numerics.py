"""Small numeric helpers shared by the kernels: clamps with select derivatives and safe roots.

jnp.clip / maximum / minimum split the derivative at exact ties, and their JVP rules build that
with divisions; inside a flight's scan, under jax.jacfwd, each such division becomes a kernel of
its own per control step on XLA's CPU backend. The helpers here give the same values with a plain
select as the derivative (only the derivative at an exact tie differs), and keep square roots
finite, with finite gradients, at zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def clamp(x, lo, hi) -> jax.Array:
    """jnp.clip(x, lo, hi) with a select derivative (1 inside, 0 outside)."""
    return jnp.where(x < lo, lo, jnp.where(x > hi, hi, x))


def at_least(x, lo) -> jax.Array:
    """jnp.maximum(x, lo) with a select derivative, for a floor that guards a division or root."""
    return jnp.where(x > lo, x, lo)


def sum_sq3(v: jax.Array) -> jax.Array:
    """() v_x^2 + v_y^2 + v_z^2 of a (3,) vector, unrolled (one fused kernel, no reduction)."""
    return v[0] * v[0] + v[1] * v[1] + v[2] * v[2]


def safe_sqrt(x: jax.Array, floor: float = 1e-18) -> jax.Array:
    """sqrt(max(x, floor)): finite, with a finite gradient, where x is exactly 0 (a tracking error
    at the first step, a zero vector)."""
    return jnp.sqrt(at_least(x, floor))


def safe_norm(v: jax.Array, floor: float = 1e-12) -> jax.Array:
    """() |v| of a (3,) vector with the squared norm floored at `floor` (finite gradient at 0)."""
    return safe_sqrt(sum_sq3(v), floor)

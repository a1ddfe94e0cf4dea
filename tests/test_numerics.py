"""numerics.py: the select-derivative clamps and the safe roots against jnp and closed forms."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax import numerics


def test_clamp_equals_clip_with_a_select_derivative():
    x = jnp.asarray([-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0], jnp.float32)
    np.testing.assert_array_equal(numerics.clamp(x, -1.0, 1.0), jnp.clip(x, -1.0, 1.0))
    np.testing.assert_array_equal(numerics.at_least(x, 0.0), jnp.maximum(x, 0.0))
    slope = jax.vmap(jax.grad(lambda v: numerics.clamp(v, -1.0, 1.0)))(x)
    np.testing.assert_array_equal(slope, [0, 1, 1, 1, 1, 1, 0])  # ties count as inside
    floor = jax.vmap(jax.grad(lambda v: numerics.at_least(v, 0.0)))(x)
    np.testing.assert_array_equal(floor, [0, 0, 0, 0, 1, 1, 1])


def test_safe_norm_is_the_norm_and_stays_finite_at_zero():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 3)).astype(np.float32)
    np.testing.assert_allclose(
        jax.vmap(numerics.safe_norm)(jnp.asarray(v)), np.linalg.norm(v, axis=1), rtol=1e-6
    )
    np.testing.assert_array_equal(
        jax.vmap(numerics.sum_sq3)(jnp.asarray(v)),
        v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1] + v[:, 2] * v[:, 2],
    )
    zero = jnp.zeros(3, jnp.float32)
    np.testing.assert_allclose(float(numerics.safe_norm(zero)), 1e-6, rtol=1e-6)  # sqrt(floor)
    assert np.all(np.isfinite(jax.grad(numerics.safe_norm)(zero)))
    assert np.isfinite(float(jax.grad(numerics.safe_sqrt)(jnp.float32(0.0))))
    # Away from the floor, the gradient of |v| is v / |v|.
    g = jax.grad(numerics.safe_norm)(jnp.asarray(v[0]))
    np.testing.assert_allclose(g, v[0] / np.linalg.norm(v[0]), rtol=1e-5)

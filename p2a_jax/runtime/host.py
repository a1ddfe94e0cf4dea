"""Array work on the host that compiles nothing.

Copying, stacking, slicing or converting a small array eagerly with jax.numpy compiles (or looks
up in the compilation cache) one program per shape and argument: 5-400 ms each in a fresh
process, far more than the work. Done in numpy and put on the device with jax.device_put (no
program), it costs microseconds. Functions that also run inside traces pick their array module
with `xp`: the arithmetic is IEEE float32 either way, so both give the same bits.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def is_traced(*trees) -> bool:
    """Whether some leaf of `trees` is a tracer (the caller is inside jit, vmap or grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def xp(*trees):
    """jax.numpy when some leaf of `trees` is traced, else numpy."""
    return jnp if is_traced(*trees) else np


def to_device(tree):
    """Every numpy leaf of `tree` (arrays and scalars) as a jax.Array on the default device;
    other leaves (jax arrays, tracers) as they are."""
    return jax.tree.map(
        lambda x: jax.device_put(x) if isinstance(x, (np.ndarray, np.generic)) else x, tree
    )


def device_array(x, dtype=np.float32) -> jax.Array:
    """`x` (host values: numpy, Python, or a jax.Array read back) as a jax.Array of `dtype` on the
    default device: jnp.asarray(x, dtype) without a compiled conversion."""
    return jax.device_put(np.asarray(x, dtype))

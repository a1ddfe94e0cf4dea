"""Array edits on the host that compile nothing.

Copying, padding and slicing a small array eagerly with jax.numpy compiles (or looks up in the
compilation cache) one program per shape and argument: 0.02-0.4 s each in a fresh process, far
more than the copy. Done in numpy and put back on the device, they cost microseconds.
"""

from __future__ import annotations

import jax
import numpy as np


def is_traced(*trees) -> bool:
    """Whether some leaf of `trees` is a tracer (the caller is inside jit, vmap or grad)."""
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def put_like(value, like):
    """`value` (numpy) as a jax.Array on the default device where `like` is a jax.Array, as it
    is where `like` is numpy (jax.device_put compiles nothing)."""
    return jax.device_put(value) if isinstance(like, jax.Array) else np.asarray(value)

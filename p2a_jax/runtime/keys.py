"""PRNG keys derived on the host, each derivation one kept program.

A random-key operation on a concrete key outside any trace (jax.random.key, fold_in, split, or
indexing a split's result) runs eagerly: every new process lowers and compiles its threefry hash
again, tens of milliseconds each and some ten of them in a `p2a fly`. Here each derivation is one
traced program kept on disk (trace_cache.persistent_jit), with the same keys as the eager calls:

    seeded(seed, *data)  jax.random.key(seed), then fold_in with each of `data` in turn
    fold_in(key, data)   jax.random.fold_in(key, data)
    split(key, num)      jax.random.split(key, num): a (num,) key array
    parts(key, num)      the same keys as a tuple of `num` single keys (no indexing program)
"""

from __future__ import annotations

import jax
import numpy as np

from p2a_jax.runtime import trace_cache


def _seeded(seed, data):
    key = jax.random.key(seed)
    for i in range(data.shape[0]):
        key = jax.random.fold_in(key, data[i])
    return key


_seeded_jit = trace_cache.persistent_jit(_seeded, "seeded_key")


def seeded(seed: int, *data: int) -> jax.Array:
    """jax.random.key(seed) folded with each of `data` in turn (jax.random.fold_in); one kept
    program per len(data).

    Args:
      seed: an integer seed, as jax.random.key takes it (a Python int is wrapped to 32 bits).
      data: integers, each 0 ... 2^32 - 1.
    """
    # jax.random.key turns a Python int into int64, then into the default int32 (wrapping).
    wrapped = np.asarray(np.int64(seed)).astype(np.int32)
    return _seeded_jit(wrapped, np.asarray(data, np.uint32).reshape(-1))


def _fold_in(key, data):
    return jax.random.fold_in(key, data)


_fold_in_jit = trace_cache.persistent_jit(_fold_in, "fold_in")


def fold_in(key: jax.Array, data: int) -> jax.Array:
    """jax.random.fold_in(key, data) for a concrete key; data: 0 ... 2^32 - 1."""
    return _fold_in_jit(key, np.uint32(data))


def _split(key, num: int = 2):
    return jax.random.split(key, num)


#: jax.random.split(key, num), one kept program per num.
split = trace_cache.persistent_jit(_split, "split", static_argnames=("num",))


def _parts(key, num: int = 2):
    return tuple(jax.random.split(key, num))


_parts_jit = trace_cache.persistent_jit(_parts, "split_parts", static_argnames=("num",))


def parts(key: jax.Array, num: int = 2) -> tuple[jax.Array, ...]:
    """jax.random.split(key, num) as `num` single keys, in one kept program (unpacking or indexing
    a split's array would run one eager program per key)."""
    return _parts_jit(key, num=num)

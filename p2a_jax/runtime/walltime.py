"""Compile time apart from run time: the numbers every CLI command and benchmark reports."""

from __future__ import annotations

import collections
import time

import jax
import numpy as np

from p2a_jax.runtime import trace_cache


def compile_timed(fn, *args, compiler_options=None, cache_as=None, **kwargs):
    """Lower and compile `jax.jit(fn, compiler_options=compiler_options)` for these arguments
    (`compiler_options`: XLA options, e.g. rollout.compiler_options() for flights).

    `cache_as`: (name, static) to keep the traced program on disk while trace_cache is enabled
    (static: everything `fn` was built from; positional array arguments only), so a new process
    does not trace it again; None traces it every time.

    Returns:
      (compiled, seconds): the compiled executable (call it with the same args) and the compile time
      (near zero when the persistent compilation cache already holds it).
    """
    start = time.perf_counter()
    if cache_as is not None and not kwargs:
        name, static = cache_as
        compiled = trace_cache.compile_for(fn, args, name, static, compiler_options)
    else:
        compiled = jax.jit(fn, compiler_options=compiler_options).lower(*args, **kwargs).compile()
    return compiled, time.perf_counter() - start


#: Executables compile_cached keeps in memory (each holds its code, so the cache is bounded).
CACHE_SIZE = 32
_compiled: collections.OrderedDict = collections.OrderedDict()
_compiles: collections.Counter = collections.Counter()


def _signature(args, kwargs):
    """What a jitted function is specialised on: the tree structure and every leaf's shape, dtype,
    weak type and sharding (never a value)."""
    leaves, tree = jax.tree_util.tree_flatten((args, kwargs))
    specs = []
    for x in leaves:
        if isinstance(x, (bool, int, float, complex)):
            specs.append((type(x),))  # a Python scalar traces weakly typed, whatever its value
        else:
            # A numpy array is placed on the default device, as an array without sharding.
            sharding = getattr(x, "sharding", None)
            dtype = x.dtype if hasattr(x, "dtype") else np.result_type(x)
            specs.append((np.shape(x), dtype, getattr(x, "weak_type", False), sharding))
    return tree, tuple(specs)


def compile_cached(fn, *args, compiler_options=None, label: str = "other", static=None):
    """compile_timed, but an executable already compiled in this process for the same `fn` (the
    same object: cache the factories' functions, e.g. with functools.lru_cache) and the same
    argument shapes is reused, with 0 s compile time. Callers that pad their inputs to shape
    buckets (world.pad_blocks) thereby compile once per bucket. `label` names the program in
    `compile_count` (e.g. "planner"). `static`, when given, is everything `fn` was built from
    (e.g. its factory's configuration): the traced program is then kept on disk under `label`
    (compile_timed's cache_as).

    Returns:
      (compiled, seconds), as compile_timed.
    """
    options = tuple(sorted((compiler_options or {}).items()))
    key = (fn, options, _signature(args, {}))
    if key in _compiled:
        _compiled.move_to_end(key)
        return _compiled[key], 0.0
    cache_as = None if static is None else (label, static)
    compiled, seconds = compile_timed(
        fn, *args, compiler_options=compiler_options, cache_as=cache_as
    )
    _compiles[label] += 1
    _compiled[key] = compiled
    if len(_compiled) > CACHE_SIZE:
        _compiled.popitem(last=False)
    return compiled, seconds


def compile_count(label: str | None = None) -> int:
    """How many executables compile_cached has compiled in this process (cache hits excluded):
    all of them, or those compiled under `label`."""
    return sum(_compiles.values()) if label is None else _compiles[label]


class Stopwatch:
    """A stage's wall time since the watch was made, and the part of it this thread spent getting
    programs ready (trace_cache.preparation_seconds: tracing, lowering, compiling, loading),
    which a later run with warm caches does not pay again. Printed as "2.0 s" or, when that part
    is known and at least 0.05 s, "2.0 s + compile 10.0 s" (the rest first)."""

    def __init__(self):
        self._start = time.perf_counter()
        self._prepared = trace_cache.preparation_seconds()

    @property
    def seconds(self) -> float:
        """s since the watch was made."""
        return time.perf_counter() - self._start

    @property
    def compile_seconds(self) -> float | None:
        """s of `seconds` spent getting programs ready; None when trace_cache is off."""
        now = trace_cache.preparation_seconds()
        return None if now is None or self._prepared is None else now - self._prepared

    def __str__(self) -> str:
        total, compiling = self.seconds, self.compile_seconds
        if compiling is None or compiling < 0.05:
            return f"{total:.1f} s"
        return f"{total - compiling:.1f} s + compile {compiling:.1f} s"


def run_timed(compiled, *args, **kwargs):
    """Call `compiled` and wait for its result. Returns (result, seconds)."""
    start = time.perf_counter()
    out = jax.block_until_ready(compiled(*args, **kwargs))
    return out, time.perf_counter() - start


def best_of(fn, repeats: int) -> float:
    """Steady-state seconds of `fn()` (waited for): the best of `repeats` calls, the figure least
    disturbed by other work on a shared machine."""
    best = float("inf")
    for _ in range(max(1, repeats)):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - start)
    return best

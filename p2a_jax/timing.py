"""Compile time apart from run time: the numbers every CLI command and benchmark reports."""

from __future__ import annotations

import time

import jax


def compile_timed(fn, *args, compiler_options=None, **kwargs):
    """Lower and compile `jax.jit(fn, compiler_options=compiler_options)` for these arguments
    (`compiler_options`: XLA options, e.g. rollout.compiler_options() for flights).

    Returns:
      (compiled, seconds): the compiled executable (call it with the same args) and the compile time
      (near zero when the persistent compilation cache already holds it).
    """
    start = time.perf_counter()
    compiled = jax.jit(fn, compiler_options=compiler_options).lower(*args, **kwargs).compile()
    return compiled, time.perf_counter() - start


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

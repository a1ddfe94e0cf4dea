"""trace_cache.py: a program exported once and loaded again gives the same results without
tracing the function again; its key separates signatures and static settings; off, it is
jax.jit."""

from __future__ import annotations

import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p2a_jax.runtime import trace_cache, walltime


@pytest.fixture
def folder(tmp_path):
    trace_cache.enable(tmp_path / "traced")
    yield tmp_path / "traced"
    trace_cache.enable(None)


def _programs(folder):
    """The traced programs kept (their executables lie beside them: test_executables.py)."""
    return sorted(folder.glob("*.jaxexport"))


def _counted():
    traced = []

    def fn(tree, x):
        traced.append(x.shape)  # runs only while tracing
        return {"sum": tree["a"] * x + tree["b"], "norm": jnp.sqrt(jnp.sum(x * x))}

    return fn, traced


def test_a_second_process_loads_the_program_instead_of_tracing(folder):
    tree = {"a": jnp.float32(2.0), "b": jnp.arange(3, dtype=jnp.float32)}
    x = jnp.asarray([1.0, -2.0, 0.5], jnp.float32)
    fn, traced = _counted()
    first = trace_cache.jit(fn, "demo")(tree, x)
    assert len(traced) == 1 and len(_programs(folder)) == 1
    # A new jit object stands for a new process: the program comes from the file.
    again = trace_cache.jit(fn, "demo")(tree, x)
    assert len(traced) == 1
    want = jax.jit(fn)(tree, x)
    for got in (first, again):
        assert set(got) == {"sum", "norm"}
        np.testing.assert_array_equal(got["sum"], want["sum"])
        np.testing.assert_array_equal(got["norm"], want["norm"])


def test_other_shapes_and_static_settings_get_their_own_program(folder):
    tree = {"a": jnp.float32(1.0), "b": jnp.float32(0.0)}
    fn, traced = _counted()
    trace_cache.jit(fn, "demo")(tree, jnp.ones(3))
    trace_cache.jit(fn, "demo")(tree, jnp.ones(4))
    trace_cache.jit(fn, "demo", static=("other",))(tree, jnp.ones(4))
    assert len(traced) == 3 and len(_programs(folder)) == 3


def test_an_unreadable_file_is_traced_again(folder):
    tree = {"a": jnp.float32(1.0), "b": jnp.float32(0.0)}
    fn, traced = _counted()
    trace_cache.jit(fn, "demo")(tree, jnp.ones(3))
    (path,) = _programs(folder)
    path.write_bytes(b"not a program")
    out = trace_cache.jit(fn, "demo")(tree, jnp.ones(3))
    assert len(traced) == 2 and float(out["norm"]) == pytest.approx(3**0.5)


def test_off_it_is_plain_jit_and_writes_nothing(tmp_path):
    assert trace_cache.enable(None) is None
    fn, _ = _counted()
    tree = {"a": jnp.float32(1.0), "b": jnp.float32(0.0)}
    out = trace_cache.jit(fn, "demo")(tree, jnp.ones(3))
    assert float(out["norm"]) == pytest.approx(3**0.5) and not list(tmp_path.iterdir())
    blocked = tmp_path / "file"
    blocked.write_text("")
    assert trace_cache.enable(blocked / "traced") is None  # cannot be made: off


def test_compile_cached_keeps_a_program_with_its_static_settings(folder):
    from p2a_jax.runtime import walltime

    fn, traced = _counted()
    tree = {"a": jnp.float32(3.0), "b": jnp.ones(2, jnp.float32)}
    x = jnp.asarray([0.5, 2.0], jnp.float32)
    compiled, _ = walltime.compile_cached(fn, tree, x, label="demo_cached", static=("v", 1))
    assert [p.name.split("-")[0] for p in _programs(folder)] == ["demo_cached"]
    got, want = compiled(tree, x), jax.jit(fn)(tree, x)
    np.testing.assert_array_equal(got["sum"], want["sum"])
    np.testing.assert_array_equal(got["norm"], want["norm"])
    # Without static settings nothing is kept (the function's closure might differ unseen).
    tree3 = {"a": jnp.float32(3.0), "b": jnp.ones(3, jnp.float32)}
    walltime.compile_cached(fn, tree3, jnp.ones(3, jnp.float32), label="demo_plain")
    assert len(_programs(folder)) == 1


def test_the_digest_covers_every_subpackage(tmp_path):
    assert (trace_cache.PACKAGE_ROOT / "world" / "model.py").is_file()
    (tmp_path / "stage").mkdir()
    module = tmp_path / "stage" / "kernel.py"
    module.write_text("X = 1\n")
    before = trace_cache.source_digest(tmp_path)
    module.write_text("X = 2\n")
    trace_cache.source_digest.cache_clear()
    assert trace_cache.source_digest(tmp_path) != before


def test_persistent_jit_keeps_each_static_value_apart_and_defers_inside_a_trace(folder):
    traced = []

    def scaled(x, factor, power=2):
        traced.append((factor, power))  # runs only while tracing
        return factor * x**power

    fast = trace_cache.persistent_jit(scaled, "scaled", static_argnames=("power",))
    x = jnp.arange(3, dtype=jnp.float32)
    np.testing.assert_allclose(fast(x, 2.0), 2.0 * x**2)
    np.testing.assert_allclose(fast(x, 2.0, power=3), 2.0 * x**3)
    np.testing.assert_allclose(fast(x, 2.0, 3), 2.0 * x**3)  # static given by position
    assert len(_programs(folder)) == 2  # one program per static value
    # A new wrapper stands for a new process: both programs come from their files.
    again = trace_cache.persistent_jit(scaled, "scaled", static_argnames=("power",))
    count = len(traced)
    np.testing.assert_allclose(again(x, 5.0, power=3), 5.0 * x**3)
    assert len(traced) == count
    # Inside another trace it is jax.jit's: grad and vmap see through it, and a static argument
    # may come by position or by name there too.
    grad = jax.grad(lambda f: jnp.sum(fast(x, f, power=2)))(1.0)
    assert float(grad) == pytest.approx(float(jnp.sum(x**2)))
    np.testing.assert_allclose(jax.jit(lambda y: fast(y, 2.0, 3))(x), 2.0 * x**3)


def test_fingerprint_sees_the_values_a_closure_holds():
    a = {"gains": jnp.ones(3), "name": "report"}
    same = {"gains": np.ones(3, np.float32), "name": "report"}
    assert trace_cache.fingerprint(a, 1) == trace_cache.fingerprint(same, 1)
    assert trace_cache.fingerprint(a, 1) != trace_cache.fingerprint(a, 2)
    other = {"gains": jnp.asarray([1.0, 1.0, 1.5]), "name": "report"}
    assert trace_cache.fingerprint(a) != trace_cache.fingerprint(other)
    assert trace_cache.fingerprint(jax.random.key(0)) != trace_cache.fingerprint(jax.random.key(1))


def test_a_stopwatch_splits_off_the_seconds_spent_getting_programs_ready(folder):
    fn, _ = _counted()
    tree = {"a": jnp.float32(2.0), "b": jnp.float32(1.0)}
    x = jnp.arange(7, dtype=jnp.float32)
    watch = walltime.Stopwatch()
    trace_cache.jit(fn, "stopwatch")(tree, x)  # traced, exported and compiled here
    compiling = watch.compile_seconds
    assert 0.0 < compiling <= watch.seconds
    assert str(watch).endswith(" s") and (compiling < 0.05 or "+ compile" in str(watch))
    # Once ready, running it adds nothing; another thread's compiles are not this thread's.
    again = walltime.Stopwatch()
    trace_cache.jit(fn, "stopwatch")(tree, x)
    other = threading.Thread(target=lambda: trace_cache.jit(fn, "stopwatch")(tree, x + 1))
    before = trace_cache.preparation_seconds()
    other.start()
    other.join()
    assert trace_cache.preparation_seconds() == before
    assert again.compile_seconds < compiling


def test_with_the_cache_off_a_stopwatch_claims_no_compile_time(tmp_path):
    trace_cache.enable(None)
    watch = walltime.Stopwatch()
    fn, _ = _counted()
    trace_cache.jit(fn, "off")({"a": jnp.float32(1.0), "b": jnp.float32(0.0)}, jnp.ones(5))
    assert trace_cache.preparation_seconds() is None and watch.compile_seconds is None
    assert str(watch) == f"{float(str(watch).split()[0]):.1f} s"

"""executables.py: a program compiled once is loaded in a later process without lowering or
compiling it; what a command's last run used is prefetched in first-use order; an executable
that JAX's persistent cache served, or a file that cannot be read, is never trusted."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p2a_jax.runtime import executables, trace_cache


@pytest.fixture
def folder(tmp_path):
    trace_cache.enable(tmp_path / "traced")
    yield tmp_path / "traced"
    trace_cache.enable(None)


def _salted(fn, salt=None):
    """`fn` with a constant output of its own (`salt`, else a random one): a module no earlier test
    (or test session) has compiled, so JAX's persistent cache (which the suite keeps between runs)
    never serves it."""
    salt = np.float32(np.random.default_rng().random() if salt is None else salt)

    def salted(tree, x):
        return {**fn(tree, x), "salt": jnp.float32(salt)}

    return salted


def _plain(tree, x):
    return {"y": tree["a"] * jnp.cumsum(x) + tree["b"], "n": jnp.sqrt(jnp.sum(x * x))}


@pytest.fixture
def _fn():
    return _salted(_plain)


def _args(n=5):
    tree = {"a": jnp.float32(1.5), "b": jnp.arange(n, dtype=jnp.float32)}
    return tree, jnp.linspace(-1.0, 2.0, n, dtype=jnp.float32)


def _check(got):
    want = jax.jit(_plain)(*_args(len(got["y"])))
    np.testing.assert_array_equal(got["y"], want["y"])
    np.testing.assert_array_equal(got["n"], want["n"])


def _new_process():
    """What a new process starts from: no prefetch queued, nothing used yet."""
    executables.stop()


def test_a_later_process_loads_the_executable_without_lowering_it(folder, lowerings, _fn):
    _check(trace_cache.jit(_fn, "demo")(*_args()))
    assert len(list(folder.glob("demo-*.xla"))) == 1 and lowerings
    _new_process()
    lowerings.clear()
    got = trace_cache.jit(_fn, "demo")(*_args())
    assert lowerings == []
    _check(got)


def test_a_kept_executable_carries_no_source_locations(folder, _fn):
    # XLA keeps every operation's location (its name stack, file and line) as metadata in the
    # executable's HLO module; a kept one is compiled without them (trace_cache.
    # compile_without_locations), the same program.
    _check(trace_cache.jit(_fn, "demo")(*_args()))
    (path,) = folder.glob("demo-*.xla")
    key = path.name.removesuffix(f"-{executables.machine()}.xla")
    text = executables._read(folder, key).as_text()
    assert "fusion" in text or "add" in text
    assert "op_name" not in text and "source_file" not in text
    assert "metadata" in jax.jit(_fn).lower(*_args()).compile().as_text()  # what it leaves out


def test_without_the_pass_a_kept_executable_keeps_its_locations_and_runs(folder, _fn, monkeypatch):
    monkeypatch.setattr(trace_cache, "passmanager", None)  # a jax without jax.extend.mlir
    _check(trace_cache.jit(_fn, "demo")(*_args()))
    (path,) = folder.glob("demo-*.xla")
    key = path.name.removesuffix(f"-{executables.machine()}.xla")
    assert "op_name" in executables._read(folder, key).as_text()


def test_an_unreadable_executable_is_compiled_again(folder, lowerings, _fn):
    trace_cache.jit(_fn, "demo")(*_args())
    (path,) = folder.glob("*.xla")
    path.write_bytes(b"not an executable")
    _new_process()
    lowerings.clear()
    got = trace_cache.jit(_fn, "demo")(*_args())
    # Compiled again (or served by JAX's cache, which the suite may have filled with it): the
    # bad file is gone, or holds the executable compiled now.
    assert lowerings and (not path.exists() or path.read_bytes() != b"not an executable")
    _check(got)


def _served_first(compiled, times=1):
    """A compile_ for compile_and_keep: JAX's persistent cache serves its first `times` calls
    (the hit event of a served compile), and every call's options are recorded."""
    calls = []

    def compile_(options):
        calls.append(options)
        if len(calls) <= times:
            jax.monitoring.record_event("/jax/compilation_cache/cache_hits")
        return compiled

    return compile_, calls


def test_a_served_executable_is_compiled_once_more_under_a_key_of_its_own_and_kept(tmp_path, _fn):
    compiled = jax.jit(_fn).lower(*_args()).compile()  # compiled here: its module is new
    compile_, calls = _served_first(compiled)
    assert executables.compile_and_keep(tmp_path, "demo-a", compile_) is compiled
    assert len(calls) == 2 and calls[0] != calls[1]
    assert calls[0] == executables.compile_options("demo-a")
    assert [p.name.split("-")[1] for p in tmp_path.iterdir()] == ["a"]


def test_an_executable_the_persistent_cache_served_is_never_kept(tmp_path, _fn):
    compiled = jax.jit(_fn).lower(*_args()).compile()
    compile_, calls = _served_first(compiled, times=2)  # even under the fresh key
    assert executables.compile_and_keep(tmp_path, "demo-a", compile_) is compiled
    assert len(calls) == 2 and not list(tmp_path.iterdir())
    # A folder that cannot be written: served once is served, with no compile to keep it.
    compile_, calls = _served_first(compiled)
    assert executables.compile_and_keep(tmp_path / "absent", "demo-b", compile_) is compiled
    assert len(calls) == 1


def test_the_compile_options_give_each_executable_a_cache_key_of_its_own():
    mine = {"xla_cpu_prefer_vector_width": 512}
    a = executables.compile_options("p-1", mine)
    assert a["xla_cpu_prefer_vector_width"] == 512 and mine == {"xla_cpu_prefer_vector_width": 512}
    assert a != executables.compile_options("p-2", mine)
    both = executables.compile_options("p-1", {"xla_disable_hlo_passes": "some-pass"})
    assert both["xla_disable_hlo_passes"].split(",")[0] == "some-pass"


def test_a_program_an_earlier_version_left_in_jaxs_cache_is_compiled_and_kept(
    folder, monkeypatch, _fn
):
    # An earlier version: its compile (without the option of executables.compile_options) left
    # the program in JAX's persistent cache and kept no executable.
    min_time = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    try:
        with monkeypatch.context() as m:
            m.setattr(
                executables, "compile_and_keep", lambda folder, key, compile_, _: compile_({})
            )
            trace_cache.jit(_fn, "demo")(*_args())
        assert not list(folder.glob("*.xla"))
        _new_process()
        got = trace_cache.jit(_fn, "demo")(*_args())
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", min_time)
    assert len(list(folder.glob("demo-*.xla"))) == 1  # compiled here (not served), and kept
    _check(got)


def _plain_moved(tree, x):  # _plain on other source lines: its module differs in locations only
    return {"y": tree["a"] * jnp.cumsum(x) + tree["b"], "n": jnp.sqrt(jnp.sum(x * x))}


def test_an_edit_that_only_moves_code_loads_its_executable(folder, monkeypatch):
    salt = np.random.default_rng().random()
    trace_cache.jit(_salted(_plain, salt), "demo")(*_args())
    compiles = []

    def listen(event, duration, **_):
        if event == "/jax/core/compile/backend_compile_duration":
            compiles.append(duration)

    # An edited package (every program is traced again) that moved the code.
    monkeypatch.setattr(trace_cache, "source_digest", lambda: "an edited package")
    _new_process()
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        got = trace_cache.jit(_salted(_plain_moved, salt), "demo")(*_args())
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert len(list(folder.glob("demo-*.jaxexport"))) == 2
    assert len(list(folder.glob("demo-*.xla"))) == 1 and compiles == []
    _check(got)


def _first(tree, unused):
    return {"y": tree["a"] * jnp.cumsum(tree["b"])}


def test_programs_alike_but_for_an_unused_arguments_shape_keep_executables_of_their_own(folder):
    # The exported module leaves an unused argument out; its executable still takes it.
    tree = _args()[0]
    small, large = jnp.zeros(3, jnp.float32), jnp.zeros(7, jnp.float32)
    want = jax.jit(_first)(tree, small)["y"]
    np.testing.assert_array_equal(trace_cache.jit(_first, "demo")(tree, small)["y"], want)
    _new_process()
    np.testing.assert_array_equal(trace_cache.jit(_first, "demo")(tree, large)["y"], want)
    assert len(list(folder.glob("demo-*.xla"))) == 2


_TWO_DEVICES = """
import sys
import jax, jax.numpy as jnp, numpy as np
from p2a_jax.runtime import executables, trace_cache
folder = trace_cache.enable(sys.argv[1])
first, second = jax.devices()
salt = np.float32(np.random.default_rng().random())
fn = lambda a, x: {"y": a * jnp.cumsum(x) + salt}
x = jnp.linspace(-1.0, 2.0, 5, dtype=jnp.float32)
want = np.asarray(jax.jit(fn)(jnp.float32(1.5), x)["y"])
on = [jax.device_put((jnp.float32(1.5), x), d) for d in (first, second)]
for args in (on[0], on[1], on[0]):  # the second device's program beside the first's
    got = trace_cache.jit(fn, "demo")(*args)["y"]
    np.testing.assert_array_equal(np.asarray(got), want)
assert len(list(folder.glob("demo-*.xla"))) == 2
executables.stop()  # as a new process: loaded from the files
got = trace_cache.jit(fn, "demo")(*on[1])["y"]
assert set(got.devices()) == {second}
np.testing.assert_array_equal(np.asarray(got), want)
"""


def test_arguments_on_another_device_get_an_executable_of_their_own(tmp_path):
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    done = subprocess.run(
        [sys.executable, "-c", _TWO_DEVICES, str(tmp_path / "traced")],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]


def test_the_key_follows_the_module_and_the_options():
    a = executables.key("p", "module one")
    assert a == executables.key("p", "module one")
    assert a != executables.key("p", "module two")
    assert a != executables.key("p", "module one", {"xla_cpu_prefer_vector_width": 512})
    assert a != executables.key("q", "module one")


def _scaled(x):
    return 2.0 * jnp.sin(x)


# The same computation as _scaled, defined on other source lines (under the same name, as
# trace_cache exports every program: its module is named after it).
def _scaled_elsewhere(x):
    return 2.0 * jnp.sin(x)


_scaled_elsewhere.__name__ = _scaled.__name__


def _shifted(x):
    return 2.0 * jnp.sin(x) + 1.0


def test_the_module_digest_ignores_where_the_code_stands():
    x = jnp.ones(4, jnp.float32)
    here, there = (jax.export.export(jax.jit(f))(x) for f in (_scaled, _scaled_elsewhere))
    assert here.mlir_module() != there.mlir_module()  # their source lines differ
    assert executables.module_digest(here) == executables.module_digest(there)
    a = executables.module_digest(here)
    assert a != executables.module_digest(jax.export.export(jax.jit(_shifted))(x))


def _recent(folder) -> list[str]:
    """The names of the programs in `demo`'s recent list, in its order."""
    return [k.split("-")[0] for k in (folder / "recent-demo.txt").read_text().split()]


def test_a_command_prefetches_what_its_last_run_used_in_first_use_order(folder, lowerings, _fn):
    executables.prefetch(folder, "demo")
    trace_cache.jit(_fn, "second")(*_args(4))
    trace_cache.jit(_fn, "first")(*_args(6))
    executables.remember()
    assert _recent(folder) == ["second", "first"]
    _new_process()
    assert executables.prefetch(folder, "demo") == 2
    assert executables.prefetch(folder, "other") == 0  # each command has its own list
    lowerings.clear()
    executables.prefetch(folder, "demo")  # the run of `demo` goes on: its use is remembered
    first = trace_cache.jit(_fn, "first")(*_args(6))
    second = trace_cache.jit(_fn, "second")(*_args(4))
    assert lowerings == []
    _check(first), _check(second)
    # The list is this run's, in this run's order.
    _new_process()
    executables.prefetch(folder, "demo")
    trace_cache.jit(_fn, "third")(*_args(3))
    trace_cache.jit(_fn, "first")(*_args(6))
    executables.remember()
    assert _recent(folder) == ["third", "first"]


def test_a_variant_prefetches_its_own_last_run_else_the_commands(folder, _fn):
    def run(variant, *names):  # one process of `demo` with these options, remembered
        _new_process()
        executables.prefetch(folder, "demo", variant)
        for n, name in enumerate(names, start=3):
            trace_cache.jit(_fn, name)(*_args(n))
        executables.remember()

    def queued(variant) -> list[str]:  # what a new process of it would load
        _new_process()
        executables.prefetch(folder, "demo", variant)
        names = sorted(k.split("-")[0] for k in executables._pending)
        executables.stop()
        return names

    run("plain", "shared", "plain_only")
    run("other", "shared", "other_only")
    # Each variant finds its own list; one never run finds the command's last (other's).
    assert queued("plain") == ["plain_only", "shared"]
    assert queued("other") == ["other_only", "shared"]
    assert queued("new") == queued(None) == ["other_only", "shared"]
    assert _recent(folder) == ["shared", "other_only"]


def test_the_recent_list_is_bounded(folder, monkeypatch, _fn):
    monkeypatch.setattr(executables, "RECENT", 2)
    executables.prefetch(folder, "demo")
    for n in (2, 3, 4):
        trace_cache.jit(_fn, "demo")(*_args(n))
    executables.remember()
    assert len((folder / "recent-demo.txt").read_text().split()) == 2


def test_stop_drops_what_was_queued(folder, _fn):
    executables.prefetch(folder, "demo")
    trace_cache.jit(_fn, "demo")(*_args())
    executables.remember()
    _new_process()
    executables.prefetch(folder, "demo")
    executables.stop()
    assert executables._pending == {} and executables._pool is None


def _other(tree, x):
    return {"y": jnp.cumsum(x * x) - tree["b"], "n": jnp.max(jnp.abs(x)) * tree["a"]}


def test_several_loaded_executables_run_beside_the_ones_compiled_here(folder, _fn):
    args, other = _args(), _salted(_other)
    want = {name: jax.jit(f)(*args) for name, f in (("one", _fn), ("two", other))}
    trace_cache.jit(_fn, "one")(*args), trace_cache.jit(other, "two")(*args)
    assert len(list(folder.glob("*.xla"))) == 2
    _new_process()
    # Loaded side by side, with the same kernels' names, and with the compiled ones still alive.
    got = {"one": trace_cache.jit(_fn, "one")(*args), "two": trace_cache.jit(other, "two")(*args)}
    for name in want:
        for k in want[name]:
            np.testing.assert_array_equal(got[name][k], want[name][k])


def test_a_serialisation_without_native_code_is_not_kept(tmp_path, monkeypatch, _fn):
    compiled = jax.jit(_fn).lower(*_args()).compile()
    monkeypatch.setattr(executables, "_ELF", b"no such bytes in any executable")
    compile_, calls = _served_first(compiled, times=0)
    assert executables.compile_and_keep(tmp_path, "demo-a", compile_) is compiled
    assert not list(tmp_path.glob("*.xla"))
    # Remembered: a later run compiles it as jax.jit does, even where JAX's cache serves it.
    _new_process()
    compile_, calls = _served_first(compiled)
    assert executables.compile_and_keep(tmp_path, "demo-a", compile_) is compiled
    assert len(calls) == 1 and not list(tmp_path.glob("*.xla"))

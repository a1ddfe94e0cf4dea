"""Traced programs kept on disk, so a new process runs a function it has run before without
tracing it again.

jax.jit traces a function in every new process (Python runs it on abstract values, then lowers
it to StableHLO); the persistent compilation cache (cli.enable_compilation_cache) keeps only what
comes after, the compile. For a differentiated closed-loop flight the tracing alone takes
seconds. `jit` exports the traced program once (jax.export), keeps its serialisation in a folder
(keyed by a name, the argument tree and shapes, the compiler options, the jax version and the
package's own source, so an edited package never runs a stale program), and a later process
deserialises it and goes straight to the compile. `compile_for` keeps the compiled executable
as well (runtime/executables.py), so a later process skips the lowering and the compile too, and
can have it loaded before it is needed (`executables.prefetch`).

Off until `enable(folder)` (the CLI turns it on beside the compilation cache): until then `jit`
is jax.jit and `compile_for` jax.jit(...).lower(...).compile(). Like the compilation cache, a
cache: the core modules that use it stay free of file I/O of their own.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import pickle
import threading
import time
from pathlib import Path

import jax
import jaxlib
import numpy as np
from jax import export

try:
    from jax.extend.mlir import passmanager
except ImportError:  # a jax without it: executables keep their debug locations
    passmanager = None

from p2a_jax.runtime import cache_size, executables

_folder: Path | None = None
#: The package whose source a traced program depends on.
PACKAGE_ROOT = Path(__file__).resolve().parent.parent


def enable(folder: str | Path | None) -> Path | None:
    """Keep traced programs in `folder` (created if missing); None, or a folder that cannot be
    made, turns the cache off. Returns the folder in use, or None. Whatever a previous folder's
    prefetch had queued is dropped."""
    global _folder
    _folder = None
    executables.stop()
    if folder is not None:
        try:
            Path(folder).mkdir(parents=True, exist_ok=True)
            _folder = Path(folder)
        except OSError:
            pass
    return _folder


@functools.lru_cache(maxsize=4)
def source_digest(root: Path = PACKAGE_ROOT) -> str:
    """sha256 of the Python source under `root` (every subpackage; the whole package by default)
    and the jax and jaxlib versions: what a traced program depends on besides its arguments'
    shapes."""
    digest = hashlib.sha256(f"{jax.__version__} {jaxlib.__version__}".encode())
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def fingerprint(*objs) -> str:
    """A digest of the values in `objs` (pytrees: every array leaf's dtype, shape and bytes, every
    other leaf's repr, and the tree structure): the `static` of a function whose closure holds
    arrays (baseline gains, a box constraint), which its argument signature cannot see."""
    leaves, tree = jax.tree_util.tree_flatten(objs)
    digest = hashlib.sha256(str(tree).encode())
    for x in leaves:
        if isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        if isinstance(x, (jax.Array, np.ndarray, np.generic)):
            a = np.asarray(x)
            digest.update(f"{a.dtype}{a.shape}".encode())
            digest.update(a.tobytes())
        else:
            digest.update(repr(x).encode())
    return digest.hexdigest()[:20]


def _signature(leaves) -> tuple:
    """What a program is specialised on: the devices, and each leaf's shape, dtype, weak type
    and sharding (never a value)."""
    return (
        jax.device_count(),
        *((str(jax.typeof(x)), str(getattr(x, "sharding", None))) for x in leaves),
    )


def jit(fn, name: str, static=None, compiler_options: dict | None = None):
    """`jax.jit(fn, compiler_options=compiler_options)` for calls with positional array-pytree
    arguments, traced once per argument signature across processes while `enable` has a folder.

    Args:
      fn: a pure function of positional pytrees of arrays (Python scalars are traced, as
        jax.jit traces them), returning a pytree of arrays.
      name: names its files.
      static: what else `fn` was built from (its repr enters the key: a functools.partial's
        static arguments, a config dataclass), so functions of equal signature stay apart.
      compiler_options: XLA options (rollout.compiler_options()).

    Returns:
      A callable with fn's signature and results (the same program: the same results).
    """
    plain = jax.jit(fn, compiler_options=compiler_options)
    compiled: dict = {}  # per argument signature

    def call(*args):
        if _folder is None:
            return plain(*args)
        leaves, tree = jax.tree_util.tree_flatten(args)
        key = (tree, _signature(leaves))
        if key not in compiled:
            compiled[key] = compile_for(fn, args, name, static, compiler_options)
        return compiled[key](*args)

    return call


def persistent_jit(
    fn, name: str, *, static_argnums=(), static_argnames=(), compiler_options: dict | None = None
):
    """`jax.jit(fn, static_argnums=..., static_argnames=...)` for a module-level pure function
    (nothing but its arguments and the package's source decides its program), traced once per
    static values and argument signature across processes while `enable` has a folder.

    A call from inside another trace (an argument is a tracer) is jax.jit's, so the function can
    be used under jit, vmap and grad as before.
    """
    signature = inspect.signature(fn)
    params = list(signature.parameters)
    static_names = {params[i] for i in static_argnums} | set(static_argnames)
    # Both forms, so that a call from inside a trace may give a static argument either way.
    plain = jax.jit(
        fn,
        static_argnums=tuple(i for i, n in enumerate(params) if n in static_names),
        static_argnames=tuple(sorted(static_names)),
        compiler_options=compiler_options,
    )
    programs: dict = {}

    @functools.wraps(fn)
    def call(*args, **kwargs):
        leaves = jax.tree_util.tree_leaves((args, kwargs))
        if _folder is None or any(isinstance(x, jax.core.Tracer) for x in leaves):
            return plain(*args, **kwargs)
        # Keyed by parameter names, so a static argument given by position or by name finds
        # the same program (its inputs: the other arguments in parameter order).
        bound = signature.bind(*args, **kwargs).arguments
        statics = tuple((n, v) for n, v in bound.items() if n in static_names)
        dynamic = tuple(n for n in bound if n not in static_names)
        key = (statics, dynamic)
        if key not in programs:
            count, named = len(args), tuple(kwargs)  # this call's form, for tracing it

            def positional(*xs):
                values = {**dict(zip(dynamic, xs, strict=True)), **dict(statics)}
                return fn(
                    *(values[params[i]] for i in range(count)), **{k: values[k] for k in named}
                )

            programs[key] = jit(positional, name, static=key, compiler_options=compiler_options)
        return programs[key](*(bound[n] for n in dynamic))

    return call


def kept(fn=None, *, static_argnames=(), compiler_options: dict | None = None):
    """Decorator form of `persistent_jit`, for a module-level function called from host code:
    `@kept` or `@kept(static_argnames=...)`. Its programs are named after the function's module
    and name (unique in the package, as the keys need)."""

    names = (static_argnames,) if isinstance(static_argnames, str) else tuple(static_argnames)

    def wrap(f):
        name = f"{f.__module__.removeprefix('p2a_jax.')}.{f.__qualname__}"
        return persistent_jit(f, name, static_argnames=names, compiler_options=compiler_options)

    return wrap if fn is None else wrap(fn)


#: Per thread: the seconds compile_for spent getting programs ready.
_prepared = threading.local()


def preparation_seconds() -> float | None:
    """s this thread has spent in `compile_for` since it started: getting programs ready
    (tracing, exporting, lowering and compiling them, or loading their executables); None while
    the cache is off (programs then compile inside jax.jit, where this module does not see it)."""
    return None if _folder is None else getattr(_prepared, "seconds", 0.0)


def compile_for(fn, args: tuple, name: str, static=None, compiler_options: dict | None = None):
    """`jax.jit(fn, compiler_options=...).lower(*args).compile()`, its tracing kept as `jit`
    keeps it while `enable` has a folder (else exactly that), and its executable kept beside it
    (runtime/executables.py: loaded, or prefetched, without lowering or compiling it again).
    Returns a callable taking the same pytrees as `args`; its seconds count in
    `preparation_seconds`."""
    began = time.perf_counter()
    try:
        return _compile_for(fn, args, name, static, compiler_options)
    finally:
        _prepared.seconds = getattr(_prepared, "seconds", 0.0) + time.perf_counter() - began


def _compile_for(fn, args: tuple, name: str, static, compiler_options: dict | None):
    leaves, tree = jax.tree_util.tree_flatten(args)
    # A process of a multi-process cluster compiles as jax.jit does: its devices are not the ones
    # a lone process keeps programs for.
    if _folder is None or jax.process_count() > 1:
        return jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
    kept = _load_or_export(fn, _key(name, static, tree, leaves, compiler_options), tree, leaves)
    if kept is None:
        return jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
    exported, out_tree, module = kept
    # Where the arguments live (their shardings, in the signature): an executable is bound to
    # its devices.
    key = executables.key(name, module, compiler_options, repr(_signature(leaves)))
    run = executables.load(_folder, key)
    if run is None:
        run = executables.compile_and_keep(
            _folder,
            key,
            lambda options: compile_without_locations(exported.call, leaves, options),
            compiler_options,
        )

    def call(*xs):
        return jax.tree_util.tree_unflatten(out_tree, run(*jax.tree_util.tree_leaves(xs)))

    return call


def compile_without_locations(fn, leaves, compiler_options: dict):
    """jax.jit(fn, compiler_options=...).lower(*leaves).compile() with the lowered module's debug
    locations (source files and lines, every operation's name stack) stripped first (MLIR's
    strip-debuginfo pass): the same program. XLA carries each operation's location as metadata
    into the executable, where it is most of the HLO module a kept executable stores (the
    tuning's step: 8.0 MB of HLO text with them, 3.0 MB without), and rebuilding that module is
    much of the executable's load (runtime/executables.py). A jax or MLIR without the pass
    compiles the module as it is."""
    lowered = jax.jit(fn, compiler_options=compiler_options).lower(*leaves)
    if passmanager is not None:
        module = lowered.compiler_ir("stablehlo")  # the module `compile` compiles
        try:
            with module.context:
                strip = passmanager.PassManager.parse("builtin.module(strip-debuginfo)")
                strip.run(module.operation)
        except Exception:  # noqa: BLE001 - a pass this MLIR lacks: the program keeps them
            pass
    return lowered.compile()


def _key(name, static, tree, leaves, compiler_options) -> str:
    """The file stem of a traced program: its name and a digest of what it was built from (the
    static settings, the argument tree and signature, the compiler options, source_digest)."""
    options = tuple(sorted((compiler_options or {}).items()))
    text = repr((name, repr(static), str(tree), _signature(leaves), options, source_digest()))
    return f"{name}-{hashlib.sha256(text.encode()).hexdigest()[:20]}"


def _load_or_export(fn, key, tree, leaves):
    """(jax.export.Exported of fn flattened, the output tree, executables.module_digest of it),
    from the folder or traced now (and then written there); None for a program over several
    devices (it would need their shardings at the call: jax.jit serves it, and the file only
    remembers that)."""
    path = _folder / f"{key}.jaxexport"
    try:
        with open(path, "rb") as f:
            out_tree, data, module = pickle.load(f)
        cache_size.touch(path)  # used: the folder's pruning keeps it
        return None if data is None else (export.deserialize(bytearray(data)), out_tree, module)
    except (OSError, EOFError, ValueError, TypeError, AttributeError, pickle.UnpicklingError):
        pass  # absent, unreadable or of an older layout: trace it (again)
    box = {}

    def flat(*xs):
        out = fn(*jax.tree_util.tree_unflatten(tree, xs))
        outs, box["tree"] = jax.tree_util.tree_flatten(out)
        return outs

    exported = export.export(jax.jit(flat))(*leaves)
    if exported.nr_devices != 1:
        executables.write_atomically(path, pickle.dumps((None, None, None)))
        return None
    module = executables.module_digest(exported)
    data = bytes(exported.serialize())
    executables.write_atomically(path, pickle.dumps((box["tree"], data, module)))
    cache_size.grew()
    return exported, box["tree"], module

"""Compiled programs kept on disk, so a new process runs a function it has run before without
tracing, lowering or compiling it again.

jax.jit traces a function in every new process (Python runs it on abstract values), lowers it to
StableHLO and then compiles it; the persistent compilation cache (cli.enable_compilation_cache)
saves only the compile, and its key is a hash of the lowered program, so each new process still
pays the tracing and the lowering. For a differentiated closed-loop flight those take seconds.
`jit` keeps the compiled executable itself (jax.experimental.serialize_executable) in a folder,
keyed by a name, the argument tree, shapes and shardings, the compiler options, the jax version,
the package's own source (an edited package never runs a stale program) and the machine (the
backend and its version, the devices, the CPU's instruction-set flags); a later process loads it
and calls it. Programs over several devices (the sharded planner) are kept the same way.

Off until `enable(folder)` (the CLI turns it on beside the compilation cache): until then `jit`
is jax.jit and `compile_for` jax.jit(...).lower(...).compile(). Like the compilation cache, a
cache: the core modules that use it stay free of file I/O of their own.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import platform
from pathlib import Path

import jax
import jaxlib
from jax.experimental import serialize_executable

_folder: Path | None = None


def enable(folder: str | Path | None) -> Path | None:
    """Keep compiled programs in `folder` (created if missing); None, or a folder that cannot be
    made, turns the cache off. Returns the folder in use, or None."""
    global _folder
    _folder = None
    if folder is not None:
        try:
            Path(folder).mkdir(parents=True, exist_ok=True)
            _folder = Path(folder)
        except OSError:
            pass
    return _folder


@functools.lru_cache(maxsize=1)
def source_digest() -> str:
    """sha256 of this package's Python source and the jax and jaxlib versions: what a compiled
    program depends on besides its arguments' shapes and the machine."""
    digest = hashlib.sha256(f"{jax.__version__} {jaxlib.__version__}".encode())
    root = Path(__file__).parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _signature(leaves) -> tuple:
    """What a program is specialised on: the devices, and each leaf's shape, dtype, weak type
    and sharding (never a value)."""
    return (jax.device_count(), *((str(jax.typeof(x)), str(getattr(x, "sharding", None)))
                                  for x in leaves))  # fmt: skip


def jit(fn, name: str, static=None, compiler_options: dict | None = None):
    """`jax.jit(fn, compiler_options=compiler_options)` for calls with positional array-pytree
    arguments, compiled once per argument signature across processes while `enable` has a folder.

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


def compile_for(fn, args: tuple, name: str, static=None, compiler_options: dict | None = None):
    """`jax.jit(fn, compiler_options=...).lower(*args).compile()`, the executable kept as `jit`
    keeps it while `enable` has a folder (else exactly that). Returns a callable taking the
    same pytrees as `args`."""
    leaves, tree = jax.tree_util.tree_flatten(args)
    path = None if _folder is None else _path(name, static, tree, leaves, compiler_options)
    if path is None:
        return jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
    kept = _load(path)
    if kept is not None:
        return _Checked(kept, lambda: _compile_and_keep(fn, args, path, compiler_options), path)
    return _compile_and_keep(fn, args, path, compiler_options)


def _compile_and_keep(fn, args, path: Path, compiler_options):
    """Compile `fn` for `args` afresh and keep the executable at `path` (single-device only).

    Compiled here, not fetched from the persistent compilation cache, and on a CPU into one
    object file: an executable the cache has loaded, or one whose kernels are split over
    several object files, serialises without all of its kernels."""
    if jax.default_backend() == "cpu":
        compiler_options = {**(compiler_options or {}), "xla_cpu_parallel_codegen_split_count": 1}
    cached = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        compiled = jax.jit(fn, compiler_options=compiler_options).lower(*args).compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", cached)
    devices = _devices(compiled)
    if len(devices) == 1:
        try:
            payload, in_tree, out_tree = serialize_executable.serialize(compiled)
        except (RuntimeError, TypeError, ValueError):
            return compiled  # a backend that cannot serialise its executables keeps none
        _write_atomically(path, pickle.dumps((payload, in_tree, out_tree, devices)))
    return compiled


class _Checked:
    """A loaded executable whose first call is waited for: should it fail (a kernel missing from
    the file), the file is removed and the program compiled afresh, so a bad file costs one
    compile, never a wrong or failed run."""

    def __init__(self, loaded, recompile, path: Path):
        self._run, self._recompile, self._path = loaded, recompile, path
        self._checked = False

    def __call__(self, *args):
        if self._checked:
            return self._run(*args)
        try:
            out = jax.block_until_ready(self._run(*args))
        except jax.errors.JaxRuntimeError:
            self._path.unlink(missing_ok=True)
            self._run = self._recompile()
            out = self._run(*args)
        self._checked = True
        return out


def _devices(compiled) -> list[int]:
    """The ids of the devices `compiled` runs on. Only single-device executables are kept: a CPU
    executable over several devices does not run once loaded again (its kernels are not found)."""
    shardings = jax.tree_util.tree_leaves((compiled.input_shardings, compiled.output_shardings))
    return sorted({d.id for s in shardings for d in s.device_set})


@functools.lru_cache(maxsize=1)
def _machine() -> str:
    """What a compiled executable depends on beyond the program: the backend, its version, the
    devices and (on Linux) the CPU's instruction-set flags the compiler targeted."""
    devices = jax.devices()
    flags = ""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        pass
    return repr((jax.default_backend(), devices[0].client.platform_version,
                 [d.device_kind for d in devices], platform.machine(), flags))  # fmt: skip


def _path(name, static, tree, leaves, compiler_options) -> Path:
    options = tuple(sorted((compiler_options or {}).items()))
    text = repr((name, repr(static), str(tree), _signature(leaves), options, source_digest(),
                 _machine()))  # fmt: skip
    return _folder / f"{name}-{hashlib.sha256(text.encode()).hexdigest()[:20]}.xla"


def _load(path: Path):
    """The executable kept at `path`, or None when there is none it can load (absent,
    unreadable, or from another jaxlib): then it is compiled again."""
    try:
        with open(path, "rb") as f:
            payload, in_tree, out_tree, devices = pickle.load(f)
        by_id = {d.id: d for d in jax.devices()}
        return serialize_executable.deserialize_and_load(
            payload, in_tree, out_tree, execution_devices=[by_id[i] for i in devices]
        )
    except (OSError, EOFError, ValueError, TypeError, AttributeError, KeyError, RuntimeError,
            pickle.UnpicklingError):  # fmt: skip
        return None


def _write_atomically(path: Path, data: bytes) -> None:
    """A reader never sees half a file: written beside, then renamed; a folder that cannot be
    written keeps nothing (the program still runs)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)

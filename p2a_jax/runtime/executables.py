"""Compiled executables kept on disk, and loaded ahead of their first use.

A program that trace_cache keeps (its tracing exported once) still costs every new process its
lowering, a persistent-cache key computed over its whole module, and the load of its executable.
This module keeps the executable itself, under a digest of the program's module (`key`), so a
later process goes from the module straight to the load. The load is most of what is left: it
rebuilds the program's HLO module and buffer assignment (0.1-0.2 s per MB of serialised
executable, most of it the optimised HLO module; the tuning's and the refinement's steps are 4-5
MB, compiled without debug locations: trace_cache.compile_without_locations), and it releases
the GIL for most of that. So the `p2a` program
loads a command's executables on a background thread (`prefetch`), in the order the previous run
of the same command first used them, while the command's first stages run, and a later stage
finds its program ready.

What the last run of a command used is remembered, in first-use order, in a small text file
beside the executables: a hint only. A listed program that this run never needs (the last run
had other options) costs a load on the other core and nothing else; a program that is not
listed, or not loaded yet, is loaded where it is first needed. A run also remembers its use
under its variant (the command's options that shape its programs, e.g. `p2a fly --no-tune` on
one map and problem), and a later run of the same variant loads that list instead of the
command's last: alternating two variants loads what each needs.

A kept executable is native code for this machine: its file name adds the CPU's features and
XLA_FLAGS to the module's key (which covers the jax and jaxlib versions and the compiler options).
Only an executable this process compiled is kept: one that JAX's persistent compilation cache
served cannot be serialised again whole (jaxlib 0.10 drops its kernels), so it is left to that
cache, which serves it as before; a serialisation without native code is never written either.
So a kept program compiles with one more option (`compile_options`): an HLO pass to leave out
that no compiler has, named after the executable's file (a no-op for the code), which gives the
compile a persistent-cache key of its own. Without it, any entry for the same module in JAX's
cache (a version of the package that did not keep executables, or kept them under other names)
would serve the program in every run, and it would never be kept.
"""

from __future__ import annotations

import concurrent.futures
import functools
import hashlib
import os
import pickle
import platform
import re
import threading
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jaxlib
from jax.experimental import serialize_executable

from p2a_jax.runtime import cache_size

#: What a kept executable holds, in its key: 2 since their modules carry no debug locations
#: (trace_cache.compile_without_locations): no executable kept with them is loaded in their place.
LAYOUT = 2
#: Executables a command's prefetch loads at most (its recent list's length).
RECENT = 128
#: An ELF object's first bytes: a CPU executable serialised whole carries its kernels as ELF
#: objects (Linux); one re-serialised after a load from JAX's cache carries none.
_ELF = b"\x7fELF"
#: A module's printed debug locations: their definitions (`#loc12 = loc(...)`, a line each) and
#: the references to them or inline ones (` loc(#loc12)`, ` loc("xs[0]")`).
_LOCATION_DEF = re.compile(r"^#loc\d*\s*=.*\n?", re.MULTILINE)
_LOCATION_REF = re.compile(r'\s*loc\((?:#loc\d*|"[^"]*")\)')

_lock = threading.Lock()
_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pending: dict[str, concurrent.futures.Future] = {}
_used: list[str] = []  # this process's keys, in first-use order
_command: tuple[Path, str, str | None] | None = None  # (folder, command, variant) remembered


@functools.lru_cache(maxsize=1)
def machine() -> str:
    """A digest of what native code depends on besides the program: the CPU's model and feature
    flags (Linux's /proc/cpuinfo, else the platform) and XLA_FLAGS."""
    digest = hashlib.sha256(os.environ.get("XLA_FLAGS", "").encode())
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags"))]
        digest.update("\n".join(sorted(set(lines))).encode())
    except OSError:
        digest.update(f"{platform.machine()} {platform.processor()}".encode())
    return digest.hexdigest()[:16]


def module_digest(exported) -> str:
    """sha256 of a jax.export.Exported's module without its debug locations (source files and
    lines, argument names), and of its signature: what its compiled executable depends on. JAX's
    persistent cache keys a module without locations too, so an edit that only moves code keeps
    both keys as they were. The signature counts because the module leaves out the arguments the
    program does not use, while the executable still takes (and checks) them."""
    text = _LOCATION_REF.sub("", _LOCATION_DEF.sub("", exported.mlir_module()))
    signature = repr((exported.in_avals, exported.out_avals, exported.module_kept_var_idx))
    return hashlib.sha256(f"{signature}\n{text}".encode()).hexdigest()


def key(name: str, module: str, compiler_options: dict | None = None, placement: str = "") -> str:
    """The key of a program's executable: its name and the digest of its module
    (`module_digest`), the compiler options, the device count, the jax and jaxlib versions, and
    `placement`, where its arguments live (an executable runs on the device it was compiled for:
    one for arguments on the second device is another executable)."""
    options = tuple(sorted((compiler_options or {}).items()))
    digest = hashlib.sha256(module.encode())
    versions = (options, jax.device_count(), jax.__version__, jaxlib.__version__, placement, LAYOUT)
    digest.update(repr(versions).encode())
    return f"{name}-{digest.hexdigest()[:20]}"


def _path(folder: Path, key: str) -> Path:
    return folder / f"{key}-{machine()}.xla"


def compile_options(key: str, compiler_options: dict | None = None) -> dict:
    """The options `key`'s program compiles with: `compiler_options` and an HLO pass to disable
    that no compiler has, named after its executable's file: a persistent-cache key of its own
    (module docstring), and the same code."""
    options = dict(compiler_options or {})
    own = f"p2a-kept-{key}-{machine()}"
    passes = options.get("xla_disable_hlo_passes")
    options["xla_disable_hlo_passes"] = f"{passes},{own}" if passes else own
    return options


def _read(folder: Path, key: str):
    """The jax.stages.Compiled in `key`'s file, or None when it is absent or unreadable (an
    unreadable one is removed: the program compiles again, or JAX's cache serves it)."""
    path = _path(folder, key)
    try:
        with open(path, "rb") as f:
            in_tree, out_tree, device_ids, packed = pickle.load(f)
        by_id = {d.id: d for d in jax.devices()}
        compiled = serialize_executable.deserialize_and_load(
            zlib.decompress(packed),
            in_tree,
            out_tree,
            execution_devices=[by_id[i] for i in device_ids],
        )
    except FileNotFoundError:
        return None
    except Exception:  # noqa: BLE001 - truncated or foreign: compile again
        path.unlink(missing_ok=True)
        return None
    cache_size.touch(path)  # used: the folder's pruning keeps it
    return compiled


def load(folder: Path, key: str):
    """The executable (jax.stages.Compiled) kept under `key`: waited for if the prefetch is
    loading it, else read here; None when there is none (then `compile_and_keep` it). Either way,
    the key counts as used by this run (`remember`)."""
    with _lock:
        future = _pending.pop(key, None)
        if key not in _used:
            _used.append(key)
    if future is not None and not future.cancel():  # started (or done): its result
        return future.result()
    return _read(folder, key)


def compile_and_keep(
    folder: Path, key: str, compile_: Callable[[dict], Any], compiler_options: dict | None = None
):
    """compile_(options) (a jax.stages.Compiled) with `compile_options(key, compiler_options)`,
    its executable written under `key`. Should JAX's persistent cache serve it all the same (an
    entry from a run whose file was since removed), it is compiled once more under a key no cache
    holds, to be kept, when the folder can be written. A folder that cannot be written, or an
    executable that cannot be serialised, keeps nothing; one that cannot be kept (no native code
    in its serialisation, as a program of copies alone has, or host callbacks) is remembered as
    such, and later runs compile it as jax.jit does, served by JAX's cache."""
    options = compile_options(key, compiler_options)
    unkeepable = _path(folder, key).with_suffix(".none")
    if unkeepable.exists():
        return _compile(compile_, options)[0]
    compiled, served = _compile(compile_, options)
    if served:
        if not os.access(folder, os.W_OK):
            return compiled
        fresh = f"{key}-{os.getpid()}-{threading.get_ident()}-{time.time_ns()}"
        compiled, served = _compile(compile_, compile_options(fresh, compiler_options))
        if served:
            return compiled
    try:
        payload, in_tree, out_tree = serialize_executable.serialize(compiled)
        # Without native code a copy could fail at its first run (the module docstring's case).
        keepable = _ELF in payload
        # The devices it was compiled for (loaded as it is, it would expect every device).
        device_ids = [d.id for d in compiled.runtime_executable().local_devices()]
        data = pickle.dumps((in_tree, out_tree, device_ids, zlib.compress(payload, 1)))
    except Exception:  # noqa: BLE001 - e.g. host callbacks: the program still runs
        keepable = False
    write_atomically(_path(folder, key) if keepable else unkeepable, data if keepable else b"")
    cache_size.grew()
    return compiled


def _compile(compile_: Callable[[dict], Any], options: dict):
    """(compile_(options), whether JAX's persistent cache served it)."""
    _served.count = 0
    compiled = compile_(options)
    return compiled, _served.count > 0


#: Per thread: persistent-cache hits since compile_and_keep's compile began.
_served = threading.local()


def _count_hits(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits" and hasattr(_served, "count"):
        _served.count += 1


jax.monitoring.register_event_listener(_count_hits)


def recent_lists(folder: Path, command: str, variant: str | None = None) -> list[Path]:
    """The recent lists a run of `command` (and `variant`: a digest of the options that shape
    its programs, or None) reads and writes, the variant's first: `recent-COMMAND@VARIANT.txt`
    (deletable, as the folder's least recently used files are: cache_size.prune) and
    `recent-COMMAND.txt` (kept)."""
    lists = [folder / f"recent-{command}.txt"]
    return lists if variant is None else [folder / f"recent-{command}@{variant}.txt", *lists]


def prefetch(folder: Path, command: str, variant: str | None = None) -> int:
    """Start loading, on one background thread, the executables the last run of `variant` used
    (in their first-use order), or without a list of its own the last run of `command`'s;
    `remember` then writes this run's use under both. Returns how many are queued."""
    global _pool, _command
    keys = []
    for recent in recent_lists(folder, command, variant):
        try:
            keys = [k for k in recent.read_text().split() if _path(folder, k).is_file()]
            break
        except OSError:
            continue
    with _lock:
        _command = (folder, command, variant)
        if _pool is None:
            _pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="p2a-prefetch")
        for key in keys:
            if key not in _pending and key not in _used:
                _pending[key] = _pool.submit(_read, folder, key)
    return len(keys)


def stop() -> None:
    """Cancel what the prefetch has not started, wait for the load in progress, and forget this
    run's use. A process that prefetched and does not end with os._exit calls it before exiting
    (the prefetch thread would otherwise load its whole queue first)."""
    global _command, _pool
    with _lock:
        pool, _pool = _pool, None
        for future in _pending.values():
            future.cancel()
        _pending.clear()
        _used.clear()
        _command = None
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


def remember() -> None:
    """Write this run's use as the prefetching command's recent lists (its variant's and its
    own: `recent_lists`): its keys in first-use order, RECENT at most (nothing when `prefetch`
    was not called). The `p2a` program calls it once, when the command is done."""
    with _lock:
        if _command is None:
            return
        folder, command, variant = _command
        keys = list(_used[:RECENT])
    for recent in recent_lists(folder, command, variant):
        write_atomically(recent, "\n".join(keys).encode())


def write_atomically(path: Path, data: bytes) -> None:
    """A reader never sees half a file: written beside, then renamed (the temporary name is this
    process's and thread's); a folder that cannot be written keeps nothing."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)

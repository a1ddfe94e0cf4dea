"""The run of a command that needs the numeric code (what `p2a` loads once the arguments are
parsed, cli/start.py): the compilation cache and the executables' prefetch, the output folder's
check before any work, the rules for user errors, and the cache folder's pruning after."""

from __future__ import annotations

import gc
import hashlib
import importlib

import matplotlib

matplotlib.use("Agg")  # files only, never a window: before any command module imports pyplot

from p2a_jax.cli import common
from p2a_jax.cli.common import enable_compilation_cache, input_paths
from p2a_jax.cli.guard import guarded
from p2a_jax.output.io import check_output_dir
from p2a_jax.runtime import cache_size, executables
from p2a_jax.runtime.devices import use_all_cores


def run(args, prefetch: bool = False) -> int:
    """Run the command of `args` (parsed by cli/commands' build_parser): cli.main's path for every
    command that needs the numeric code. prefetch: load the executables the command's last run
    used in the background, and remember this run's (the `p2a` program, which ends with
    os._exit); never for the sweeps, which may join a cluster."""
    common.QUIET = getattr(args, "quiet", False)
    # A sweep may join a JAX cluster, which must start JAX's backends itself: loading an
    # executable in the background would start them first.
    prefetch = prefetch and not getattr(args, "joins_cluster", False)
    # Before JAX starts its backends: one XLA device per core, so batched planners use every core.
    use_all_cores()

    folder = None

    def job():
        nonlocal folder
        if prefetch:
            folder = enable_compilation_cache(args.command, _variant(args))
        else:
            folder = enable_compilation_cache()
        if getattr(args, "writes", None) == "folder":
            # Refuse an output folder before any planning or flying, not after it.
            check_output_dir(args.out, args.overwrite, input_paths(args))
        if prefetch:
            _settle_heap(args)
        return args.func(args)

    code = guarded(f"p2a {args.command}", job)
    if prefetch and code == 0:  # a failed run's use is partial: the last good list stays
        executables.remember()  # what this run used, for the next run of the command to load
    if prefetch and folder is not None:
        cache_size.prune_if_grown(folder)  # the least recently used files, over the budget
    return code


#: Options that change only where and how a command writes its results, not what it computes.
_OUTPUT_ONLY = frozenset({"out", "overwrite", "quiet", "format", "dpi"})


def _variant(args) -> str:
    """A digest of the command's options that may shape its compiled programs (all but
    _OUTPUT_ONLY): the variant whose recent list the prefetch loads (runtime/executables.py), so
    `p2a fly` and `p2a fly --no-tune` each load what they used last."""
    options = sorted(
        (k, repr(v)) for k, v in vars(args).items() if k not in _OUTPUT_ONLY and not callable(v)
    )
    return hashlib.sha256(repr(options).encode()).hexdigest()[:16]


def _settle_heap(args) -> None:
    """Import the command's module, then move every object made so far (the imports: JAX's,
    the package's, matplotlib's) out of the cyclic garbage collector's reach (gc.freeze), so its
    full collections during the command scan only what the command itself allocates (over a warm
    `p2a fly`, 0.13-0.23 s of them instead of 0.47-0.64 s). Only for the `p2a` program, which
    never frees its imports and ends with os._exit; a test calling cli.main repeatedly would
    otherwise pin its own garbage."""
    module = getattr(args.func, "module", None)
    if module is not None:
        importlib.import_module(module)
    gc.freeze()

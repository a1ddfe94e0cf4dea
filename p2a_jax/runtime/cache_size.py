"""The cache folder kept within a size budget.

The `p2a` program's cache folder (cli/common.py: JAX's persistent compilation cache, and inside
it `traced/`, the kept traces and executables of trace_cache and executables) gains files for
every new program shape and every new version of the package, and nothing else removes them. At
the end of a run, `prune` deletes the least recently used files once the folder has outgrown
its budget, until it is back under a fraction of it.

Only a run that added files prunes (`prune_if_grown`): the folder grows in no other. The budget
is BUDGET, or P2A_CACHE_BUDGET_GB gigabytes where that is set (`budget`).
"Recently used" is a file's modification time: JAX's entries carry the time they were written,
and the kept traces and executables are touched again whenever a run loads them
(`touch`). A deleted file costs the next run that needs it a compile, nothing more.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax

from p2a_jax.errors import InputError

#: bytes: a folder above this is pruned (a warm forest run's cache of one version is about
#: 0.3-0.5 GB).
BUDGET = 2 * 1024**3
#: The environment variable that sets the budget instead, in GB (2^30 bytes).
BUDGET_VARIABLE = "P2A_CACHE_BUDGET_GB"
#: Pruning stops once the folder is at most this fraction of the budget.
KEEP = 0.5
#: What is never deleted: the commands' recent lists (executables.py), small and rewritten every
#: run; a variant's list (an "@" in its name) is pruned as any other file.
_KEPT_SUFFIXES = (".txt",)


_grown = False  # whether this process added files to the cache


def grew() -> None:
    """Note that this process wrote a file into the cache (a kept trace or executable)."""
    global _grown
    _grown = True


def _note_miss(event: str, **_) -> None:
    # A miss in JAX's persistent cache compiles the program and writes its entry.
    if event == "/jax/compilation_cache/cache_misses":
        grew()


jax.monitoring.register_event_listener(_note_miss)


def budget() -> int:
    """bytes: P2A_CACHE_BUDGET_GB gigabytes where it is set (and not empty), else BUDGET.

    Raises:
      InputError: a value that is not a positive, finite number.
    """
    text = os.environ.get(BUDGET_VARIABLE, "").strip()
    if not text:
        return BUDGET
    try:
        gigabytes = float(text)
    except ValueError:
        gigabytes = float("nan")
    if not 0 < gigabytes < float("inf"):
        raise InputError(f"{BUDGET_VARIABLE}={text!r} must be a positive number of gigabytes")
    return int(gigabytes * 1024**3)


def prune_if_grown(folder: Path) -> int:
    """`prune(folder, budget())` when this process added files to the cache (a warm run adds
    none, and walking a folder of some ten thousand files takes about 0.1 s); else 0. A budget
    variable that cannot be read counts as unset (the CLI warned of it when it started)."""
    if not _grown:
        return 0
    try:
        limit = budget()
    except InputError:
        limit = BUDGET
    return prune(folder, limit)


def touch(path: Path) -> None:
    """Mark `path` as used now (its modification time), so that `prune` keeps it; a file that
    cannot be touched is left as it is."""
    try:
        os.utime(path)
    except OSError:
        pass


def prune(folder: Path, budget: int = BUDGET, keep: float = KEEP) -> int:
    """When the files in `folder` and its subfolders take more than `budget` bytes, delete the
    least recently modified ones until they take at most `keep * budget`. The commands' recent
    lists (.txt; a variant's, `recent-COMMAND@VARIANT.txt`, may go) and hidden files (another
    process's files being written) are never deleted. Never raises: a file that vanished or
    cannot be removed is skipped.

    Returns:
      how many files were deleted.
    """
    files = []
    for root, _, names in os.walk(folder):
        for name in names:
            if name.startswith(".") or (name.endswith(_KEPT_SUFFIXES) and "@" not in name):
                continue
            path = os.path.join(root, name)
            try:
                st = os.stat(path)
            except OSError:
                continue
            files.append((st.st_mtime, st.st_size, path))
    total = sum(size for _, size, _ in files)
    if total <= budget:
        return 0
    deleted = 0
    for _, size, path in sorted(files):
        if total <= keep * budget:
            break
        try:
            os.remove(path)
        except OSError:
            continue
        total -= size
        deleted += 1
    return deleted

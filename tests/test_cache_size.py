"""runtime/cache_size.py: the cache folder pruned least recently used first, within a budget."""

from __future__ import annotations

import os

import pytest

from p2a_jax.errors import InputError
from p2a_jax.runtime import cache_size


def _file(folder, name: str, size: int, age_s: float):
    path = folder / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x" * size)
    when = 1.7e9 - age_s
    os.utime(path, (when, when))
    return path


def test_a_folder_within_its_budget_keeps_every_file(tmp_path):
    files = [_file(tmp_path, f"entry-{k}-cache", 100, age_s=k * 1e6) for k in range(5)]
    assert cache_size.prune(tmp_path, budget=500) == 0
    assert all(f.exists() for f in files)


def test_the_least_recently_used_files_go_first_until_under_the_kept_fraction(tmp_path):
    # Ten files of 100 bytes, one a day older each, half of them in traced/: over a 600-byte
    # budget, pruning to 0.5 x 600 = 300 bytes keeps the three newest.
    files = [
        _file(tmp_path, ("traced/" if k % 2 else "") + f"f{k}", 100, age_s=k * 86400.0)
        for k in range(10)
    ]
    recent = _file(tmp_path, "traced/recent-fly.txt", 1000, age_s=1e8)
    hidden = _file(tmp_path, "traced/.entry.123.tmp", 1000, age_s=1e8)
    assert cache_size.prune(tmp_path, budget=600, keep=0.5) == 7
    assert [f.exists() for f in files] == [True] * 3 + [False] * 7
    assert recent.exists() and hidden.exists()  # never counted, never deleted


def test_a_variants_recent_list_ages_out_and_the_commands_stays(tmp_path):
    command = _file(tmp_path, "traced/recent-fly.txt", 100, age_s=1e8)
    variant = _file(tmp_path, "traced/recent-fly@0123456789abcdef.txt", 100, age_s=1e8)
    new = _file(tmp_path, "traced/f0", 100, age_s=0.0)
    assert cache_size.prune(tmp_path, budget=150, keep=1.0) == 1
    assert command.exists() and new.exists() and not variant.exists()


def test_a_touched_file_counts_as_just_used(tmp_path):
    old = _file(tmp_path, "old", 100, age_s=1e7)
    newer = _file(tmp_path, "newer", 100, age_s=1e6)
    cache_size.touch(old)
    assert cache_size.prune(tmp_path, budget=150, keep=0.7) == 1  # 200 bytes down to 105
    assert old.exists() and not newer.exists()


def test_only_a_run_that_added_files_prunes(tmp_path, monkeypatch):
    _file(tmp_path, "big", 3000, age_s=1e6)
    monkeypatch.setattr(cache_size, "BUDGET", 1000)
    monkeypatch.setattr(cache_size, "_grown", False)
    assert cache_size.prune_if_grown(tmp_path) == 0 and (tmp_path / "big").exists()
    import jax

    jax.monitoring.record_event("/jax/compilation_cache/cache_misses")  # a compile wrote one
    assert cache_size.prune_if_grown(tmp_path) == 1


def test_the_budget_variable_sets_the_budget_and_a_bad_one_is_refused(tmp_path, monkeypatch):
    monkeypatch.delenv(cache_size.BUDGET_VARIABLE, raising=False)
    assert cache_size.budget() == cache_size.BUDGET
    monkeypatch.setenv(cache_size.BUDGET_VARIABLE, "0.5")
    assert cache_size.budget() == 512 * 1024**2
    for bad in ("lots", "0", "-1", "inf", "nan"):
        monkeypatch.setenv(cache_size.BUDGET_VARIABLE, bad)
        with pytest.raises(InputError, match=cache_size.BUDGET_VARIABLE):
            cache_size.budget()
    # A run that added files prunes to the variable's budget (1 KB here), a bad one to BUDGET.
    _file(tmp_path, "big", 3000, age_s=1e6)
    monkeypatch.setattr(cache_size, "_grown", True)
    monkeypatch.setenv(cache_size.BUDGET_VARIABLE, "lots")
    assert cache_size.prune_if_grown(tmp_path) == 0
    monkeypatch.setenv(cache_size.BUDGET_VARIABLE, str(1000 / 1024**3))
    assert cache_size.prune_if_grown(tmp_path) == 1 and not (tmp_path / "big").exists()


def test_a_missing_folder_or_file_is_no_error(tmp_path):
    assert cache_size.prune(tmp_path / "absent", budget=0) == 0
    cache_size.touch(tmp_path / "absent")  # nothing to mark: no error


@pytest.mark.parametrize("suffix", ["xla", "jaxexport"])
def test_loading_a_kept_program_marks_its_files_used(tmp_path, suffix):
    import jax.numpy as jnp
    import numpy as np

    from p2a_jax.runtime import executables, trace_cache

    folder = trace_cache.enable(tmp_path / "traced")
    try:
        salt = np.float32(np.random.default_rng().random())  # a module no cache holds yet
        args = (jnp.arange(4.0),)
        trace_cache.jit(lambda x: x * 2.0 + salt, "touched")(*args)
        (path,) = folder.glob(f"touched-*.{suffix}")
        os.utime(path, (1e9, 1e9))
        executables.stop()  # a new process: nothing loaded or used yet
        trace_cache.jit(lambda x: x * 2.0 + salt, "touched")(*args)
        assert path.stat().st_mtime > 1e9 + 1
    finally:
        executables.stop()
        trace_cache.enable(None)

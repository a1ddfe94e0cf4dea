"""Every notebook runs top to bottom at small sizes (P2A_NOTEBOOK_SMALL=1) on an in-memory copy,
and the stored file keeps the outputs of a full-size run for readers (refresh them with the
command in the notebook's first cell)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import jax
import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
#: bytes; stored outputs are for reading, not an archive of every figure at full resolution.
MAX_STORED_BYTES = 2_000_000


def _errors(nb) -> list:
    return [
        o
        for c in nb.cells
        if c.cell_type == "code"
        for o in c.get("outputs", [])
        if o.output_type == "error"
    ]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tmp_path, monkeypatch):
    monkeypatch.setenv("P2A_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # The kernel is a process of its own: hand it the session's persistent compilation cache, so
    # a re-run compiles nothing it compiled before.
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(jax.config.jax_compilation_cache_dir))
    monkeypatch.setenv(
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS",
        str(jax.config.jax_persistent_cache_min_compile_time_secs),
    )
    stored = hashlib.sha256(path.read_bytes()).hexdigest()
    nb = nbformat.read(path, as_version=4)
    NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    ).execute()
    assert not _errors(nb)
    # Executing it changed only the copy in memory: the stored outputs are left alone.
    assert hashlib.sha256(path.read_bytes()).hexdigest() == stored


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_stored_notebook_has_full_size_outputs(path):
    nb = nbformat.read(path, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code
    missing = [i for i, c in enumerate(code) if not c.get("outputs") or c.execution_count is None]
    assert not missing, f"code cells {missing} have no stored outputs: re-run and save the notebook"
    assert not _errors(nb)
    counts = [c.execution_count for c in code]
    assert counts == sorted(counts), "outputs from one run, top to bottom"
    text = "".join(o.get("text", "") for c in code for o in c.outputs if o.output_type == "stream")
    if "sizes:" in text:  # the notebook says which sizes it ran at
        assert "sizes: full" in text, "the stored outputs are from a small-size run"
    images = sum("image/png" in o.get("data", {}) for c in code for o in c.outputs)
    assert images >= 3
    assert path.stat().st_size < MAX_STORED_BYTES


def test_there_is_a_notebook():
    assert any(p.name == "explore.ipynb" for p in NOTEBOOKS)

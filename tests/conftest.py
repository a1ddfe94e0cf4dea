"""A strict test session (rank promotion raises, warnings are errors via pyproject) with JAX's
persistent compilation cache, and the course's reference data when it sits beside the checkout."""

from __future__ import annotations

import os
from pathlib import Path

import jax
import pytest

jax.config.update("jax_numpy_rank_promotion", "raise")
_cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "p2a_jax" / "jax-tests"
_cache.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_cache))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)

REPO = Path(__file__).resolve().parent.parent
PROJECT_MAPS = REPO / "maps"
SHARED = REPO.parent / "shared"
SHARED_MAPS = SHARED / "maps"
SHARED_REFERENCE = SHARED / "reference"


@pytest.fixture(scope="session")
def shared_maps() -> Path:
    """../shared/maps, or skip the test when the course data is not beside the checkout."""
    if not (SHARED_MAPS / "problems.txt").is_file():
        pytest.skip("../shared/maps is not present")
    return SHARED_MAPS


@pytest.fixture(scope="session")
def shared_reference() -> Path:
    """../shared/reference (MP.csv, course_stack.md), or skip when absent."""
    if not (SHARED_REFERENCE / "MP.csv").is_file():
        pytest.skip("../shared/reference is not present")
    return SHARED_REFERENCE


@pytest.fixture(scope="session")
def project_maps() -> Path:
    return PROJECT_MAPS

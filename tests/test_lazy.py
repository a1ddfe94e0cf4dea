"""runtime/lazy.py: the packages that export their names lazily give the same objects as their
defining modules (no exported name is hidden by a submodule of the same name), import none of
their heavy modules until a name is asked for, and refuse a name they do not export."""

from __future__ import annotations

import importlib
import pkgutil
import subprocess
import sys

import pytest

LAZY_PACKAGES = ("p2a_jax.cli", "p2a_jax.mission", "p2a_jax.tuning")


@pytest.mark.parametrize("name", LAZY_PACKAGES)
def test_every_export_is_its_modules_object_after_every_submodule_loaded(name):
    package = importlib.import_module(name)
    for info in pkgutil.iter_modules(package.__path__):
        importlib.import_module(f"{name}.{info.name}")  # sets the package's submodule attributes
    for export, module in package._EXPORTS.items():
        assert getattr(package, export) is getattr(importlib.import_module(module), export), export
    assert set(package._EXPORTS) <= set(dir(package))


@pytest.mark.parametrize("name", LAZY_PACKAGES)
def test_a_name_not_exported_is_an_attribute_error(name):
    with pytest.raises(AttributeError, match="no_such_name"):
        _ = importlib.import_module(name).no_such_name


@pytest.mark.parametrize(
    "module", ["p2a_jax.mission.config", "p2a_jax.tuning.config", "p2a_jax.flight.config"]
)
def test_the_settings_modules_import_no_jax(module):
    """The command line reads its defaults from these before JAX loads (a fresh interpreter)."""
    code = f"import sys, {module}; print('JAX', 'jax' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "JAX False" in done.stdout, done.stdout + done.stderr

"""A package's re-exported names, imported on first use (PEP 562): importing the package, or a
light module inside it (its settings, which the command line reads before JAX loads), then loads
none of its heavy modules.

    __getattr__, __dir__ = lazy.exports(__name__, {"fly": "p2a_jax.mission.pipeline", ...})
"""

from __future__ import annotations

import importlib
import sys


def exports(package: str, table: dict[str, str]):
    """The `__getattr__` and `__dir__` of `package`'s __init__, where `table` maps each name the
    package exports to the module that defines it (imported the first time the name is asked
    for, then kept in the package)."""

    def __getattr__(name: str):
        if name not in table:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(table[name]), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__() -> list[str]:
        return sorted({*vars(sys.modules[package]), *table})

    return __getattr__, __dir__

"""The `p2a` command: a thin layer over the library. Errors users cause print one line, exit 2.

p2a fly [MAP]        plan, smooth, fly and verify (the main job)
p2a plan MAP         batched RRT* + shortening
p2a track REF        fly a course-format reference CSV
p2a tune             tune the 18 PID gains (Adam + refinement)
p2a sweep seeds MAP  RRT* over many seeds; p2a sweep gains REF: a grid of gains (any processes)
p2a check-map FILE   summarise a map or report its first error
p2a make-forest      write a random forest map
p2a maps             list the built-in maps

`main` (cli/start.py) answers --help, --version and `maps` without importing JAX; the rest of
this API is loaded when first used.
"""

from __future__ import annotations

import importlib

from p2a_jax.cli.start import main as main

_LAZY = {
    "build_parser": "p2a_jax.cli.app",
    "add_output_options": "p2a_jax.cli.common",
    "enable_compilation_cache": "p2a_jax.cli.common",
    "guarded": "p2a_jax.cli.common",
    "run_record": "p2a_jax.cli.common",
}

__all__ = sorted([*_LAZY, "main"])


def __getattr__(name: str):
    """The command line's helpers, imported when first asked for."""
    if name not in _LAZY:
        raise AttributeError(f"module 'p2a_jax.cli' has no attribute {name!r}")
    value = getattr(importlib.import_module(_LAZY[name]), name)
    globals()[name] = value
    return value

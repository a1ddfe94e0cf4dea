"""The `p2a` command: a thin layer over the library. Errors users cause print one line, exit 2.

p2a fly [MAP]        plan, smooth, fly and verify (the main job)
p2a plan MAP         batched RRT* + shortening
p2a track REF        fly a course-format reference CSV
p2a tune             tune the 18 PID gains (Adam + refinement)
p2a sweep seeds MAP  RRT* over many seeds; p2a sweep gains REF: a grid of gains (any processes)
p2a check-map FILE   summarise a map or report its first error
p2a make-forest      write a random forest map
p2a maps             list the built-in maps

`main` (cli/start.py) parses every command line, and answers --help, --version, usage errors,
`maps` and `check-map`, without importing JAX; the rest of this API is loaded when first used.
"""

from __future__ import annotations

from p2a_jax.cli.start import main as main
from p2a_jax.runtime import lazy

#: The command line's helpers -> the modules that define them (imported on first use).
_EXPORTS = {
    "build_parser": "p2a_jax.cli.commands",
    "add_output_options": "p2a_jax.cli.parser",
    "enable_compilation_cache": "p2a_jax.cli.common",
    "guarded": "p2a_jax.cli.guard",
    "run_record": "p2a_jax.cli.common",
}

__all__ = sorted([*_EXPORTS, "main"])
__getattr__, __dir__ = lazy.exports(__name__, _EXPORTS)

"""The command line's argument parser and its one-line help per command: no numeric imports, so
`p2a --help`, `p2a --version` and `p2a maps` answer before JAX loads (cli/start.py)."""

from __future__ import annotations

import argparse

#: The exit status of a usage mistake or an error the user caused.
EXIT_USAGE = 2

#: Every command and its one-line help, in the order `p2a --help` lists them (each command's
#: module registers its parser with this help).
COMMANDS = {
    "fly": "plan, smooth, fly and verify (the main job); no arguments: the default map",
    "plan": "plan a collision-free path with batched RRT* + shortening",
    "track": "fly a course-format reference CSV from rest with the cascaded PID",
    "tune": "tune the 18 PID gains by gradient descent through the simulator (optax)",
    "sweep": "sweep planner seeds or a gain grid, on one or many processes / machines",
    "check-map": "summarise a map file or report its first error",
    "make-forest": "write a deterministic random forest map",
    "maps": "list the built-in maps and their problems",
}


class HelpFormatter(argparse.HelpFormatter):
    """Help that shows every option's default (unless the text already says it, or there is
    none: None, False, a suppressed one)."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if "(default" in text or any(default is v for v in (None, False, argparse.SUPPRESS)):
            return text
        if isinstance(default, (list, tuple)):
            default = " ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in default)
        elif isinstance(default, float):
            default = f"{default:g}"
        return f"{text} (default {str(default).replace('%', '%%')})"


class Parser(argparse.ArgumentParser):
    """argparse that reports a usage mistake on one line (and exit status 2) and shows the
    defaults in its help."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

"""The command line's argument parser and its one-line help per command: no numeric imports, so
`p2a --help`, `p2a --version` and `p2a maps` answer before JAX loads (cli/start.py)."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from p2a_jax.world import builtin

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


def float_in(low: float | None = None, high: float | None = None, open_low: bool = False):
    """A finite float with low <= x (low < x when open_low) and x <= high."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text} must be a finite number")
        if low is not None and (value <= low if open_low else value < low):
            raise argparse.ArgumentTypeError(f"{text} must be {'>' if open_low else '>='} {low:g}")
        if high is not None and value > high:
            raise argparse.ArgumentTypeError(f"{text} must be <= {high:g}")
        return value

    parse.__name__ = "number"
    return parse


finite_float = float_in()
non_negative = float_in(0.0)
positive = float_in(0.0, open_low=True)


def resolve_map(text: str | None) -> Path:
    """A map named on the command line: a file, or the name of a built-in map (`p2a maps`);
    None is the default map."""
    if text is None:
        return builtin.map_path(builtin.DEFAULT_MAP)
    path = Path(text)
    if not path.exists() and builtin.map_path(text) is not None:
        return builtin.map_path(text)
    return path


def add_quiet_option(p) -> None:
    p.add_argument(
        "-q",
        "--quiet",
        action="store_true",
        help="print nothing but errors and warnings (results are still written)",
    )

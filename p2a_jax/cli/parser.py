"""What every command's parser shares: the one-line help per command, the usage errors on one
line, option types that refuse bad numbers before any work, and the options several commands
take. No numeric imports (the defaults come from the settings modules, which need no JAX), so
every command's --help and usage errors answer before JAX loads (cli/start.py)."""

from __future__ import annotations

import argparse
import importlib
import math
from pathlib import Path

from p2a_jax.errors import InputError, missing_file
from p2a_jax.flight.config import GAIN_PRESET_NAMES
from p2a_jax.mission.config import MissionConfig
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
    none: None, False, a suppressed one, or a flag: `--no-tune` has no value of its own to
    show, its destination's True would read as the flag's default)."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if "(default" in text or any(default is v for v in (None, False, argparse.SUPPRESS)):
            return text
        if action.nargs == 0:  # store_true / store_false / store_const: a flag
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


def job(module: str, name: str = "run"):
    """A command's `func`: `module`'s `name`, imported when the command runs (the command's
    module loads the numeric code; its parser, here and in cli/commands, does not)."""

    def run(args) -> int:
        return getattr(importlib.import_module(module), name)(args)

    run.__qualname__ = f"{module}.{name}"
    run.module = module  # what it imports (cli/app.py imports it ahead, to settle the heap)
    return run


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


#: The largest seed: jax.random.key takes a 32-bit unsigned integer.
MAX_SEED = 2**32 - 1
#: s, the longest control period: the PIDs' derivative low-pass (tau 0.04 s, forward Euler) is
#: unstable beyond it.
MAX_DT = 0.04


#: The name `p2a track` takes for the course's reference trajectory (MP.csv).
COURSE_HELIX = "course-helix"


def seed_type(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer seed") from None
    if not 0 <= value <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"seed {text} must be in 0 ... {MAX_SEED}")
    return value


def int_at_least(low: int, high: int | None = None):
    """An integer >= low (and <= high)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low or (high is not None and value > high):
            span = f">= {low}" if high is None else f"in {low} ... {high}"
            raise argparse.ArgumentTypeError(f"{text} must be {span}")
        return value

    parse.__name__ = "integer"
    return parse


def add_output_options(p, default: str, what: str = "folder") -> None:
    """--out and --overwrite, with the rules every output follows."""
    p.add_argument(
        "--out",
        default=default,
        help=f"output {what}; an existing {what} p2a did not write is refused unless --overwrite",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help=f"replace an existing {what} at --out even if p2a did not write it",
    )


#: Figure file formats (matplotlib writes each from the file's suffix).
FIGURE_FORMATS = ("png", "pdf", "svg")


def add_figure_options(p) -> None:
    """--format and --dpi of the figures a command writes."""
    p.add_argument("--format", choices=FIGURE_FORMATS, default="png", help="figure file format")
    p.add_argument(
        "--dpi",
        type=int_at_least(30, 1200),
        default=150,
        help="figure resolution, dots per inch (png; pdf and svg are vector graphics)",
    )


def add_time_budget_option(p) -> None:
    p.add_argument(
        "--time-budget",
        type=non_negative,
        default=MissionConfig.time_budget_s,
        metavar="S",
        help="seconds of planning after which no further round starts when no planner found a "
        "path (each round doubles the iterations; 0: one round)",
    )


#: `--steering`: RRTStarConfig.connect for each choice.
STEERING = {"connect": True, "report": False}


def add_steering_option(p) -> None:
    """--steering of the planning commands: RRTStarConfig.connect, or the report's eta steps."""
    p.add_argument(
        "--steering",
        choices=tuple(STEERING),
        default="connect",
        help="connect: a sample in sight of its nearest node joins the tree whole and rewiring "
        "reaches 6 m; report: the report's RRT*, every edge at most 1.5 m",
    )


def add_problem_options(p) -> None:
    """--start, --goal and --seed of the planning commands."""
    for name, what in (("--start", "start"), ("--goal", "goal")):
        p.add_argument(
            name,
            type=float,
            nargs=3,
            metavar=("X", "Y", "Z"),
            help=f"{what} position, m, world frame (default: the map's problem in problems.txt "
            "beside it)",
        )
    p.add_argument("--seed", type=seed_type, default=0, help="planner seed, 0 ... 2^32-1")


def add_margin_option(p) -> None:
    """--margin of the commands that plan or check a map (p2a fly's own says more)."""
    p.add_argument(
        "--margin",
        type=non_negative,
        default=MissionConfig.margin,
        help="clearance beyond the robot cuboid, m (p2a fly's default too)",
    )


def add_dt_option(p) -> None:
    """--dt of the commands that fly a reference."""
    p.add_argument(
        "--dt",
        type=float_in(0.0, MAX_DT, open_low=True),
        default=0.01,
        help=f"control period, s (at most {MAX_DT:g}, the PIDs' derivative filter)",
    )


def check_problem_options(args) -> None:
    """--start and --goal come together, or neither (the map's problem is flown).

    Raises:
      InputError: for one of the two without the other.
    """
    if (args.start is None) != (args.goal is None):
        raise InputError("give both --start and --goal, or neither (to fly the map's problem)")


#: An input option's values that name something built in, not a file (`check_inputs`); the
#: other inputs (tune's --references, family names or CSV files) are checked by their command.
BUILT_IN_NAMES = {"gains": GAIN_PRESET_NAMES, "init": GAIN_PRESET_NAMES, "ref": (COURSE_HELIX,)}


def check_inputs(args) -> None:
    """What can be checked of a command's inputs without the numeric code, so that a mistake is
    answered before JAX loads: its map is read and parsed as every command reads it
    (world.maptext: MapError with the file and line), a gains or reference file named exists,
    --start and --goal come together, and the command's own `checks` (set_defaults: functions of
    the parsed arguments that need no JAX) pass.

    Raises:
      MapError, InputError: the one-line error the command itself would give.
    """
    inputs = getattr(args, "inputs", ())
    if "map" in inputs:
        # Here, not at the top: the reader brings numpy, which --help and --version never need.
        from p2a_jax.world.maptext import parse_map_data, read_map_text

        path = resolve_map(args.map)
        parse_map_data(read_map_text(path), str(path))
    for name in inputs:
        value = getattr(args, name, None)
        if name in BUILT_IN_NAMES and value is not None and value not in BUILT_IN_NAMES[name]:
            if not Path(value).exists():
                raise missing_file(value)
    if hasattr(args, "start") and hasattr(args, "goal"):
        check_problem_options(args)
    for check in getattr(args, "checks", ()):
        check(args)

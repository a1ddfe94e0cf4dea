"""The full command line: every command's parser and the run of one (what `p2a` loads once a
command needs the numeric code; cli/start.py answers the rest first)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")  # files only, never a window: before any command module imports pyplot

from p2a_jax import __version__
from p2a_jax.cli import common, fly, light, maps, plan, sweep, track, tune
from p2a_jax.cli.common import (
    Parser,
    add_quiet_option,
    enable_compilation_cache,
    guarded,
    input_paths,
)
from p2a_jax.output.io import check_output_dir
from p2a_jax.runtime import cache_size, executables
from p2a_jax.runtime.devices import use_all_cores


def build_parser() -> Parser:
    """Every command's parser under one `p2a` parser (the help of each: parser.COMMANDS)."""
    parser = Parser(prog="p2a", description=light.DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"p2a {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in (fly, plan, track, tune, sweep, maps):
        command.add(sub)
    for name, command_parser in sub.choices.items():
        # maps is a listing only; check-map's parser (cli/light.py's) has its own --quiet.
        if name not in ("maps", "check-map"):
            add_quiet_option(command_parser)
    return parser


def run(argv=None, prefetch: bool = False) -> int:
    """Parse `argv` with the full parser and run its command (cli.main's path for every command
    but the ones cli/start.py answers). prefetch: load the executables the command's last run
    used in the background, and remember this run's (the `p2a` program, which ends with
    os._exit); never for the sweeps, which may join a cluster."""
    args = build_parser().parse_args(argv)
    common.QUIET = getattr(args, "quiet", False)
    # A sweep may join a JAX cluster, which must start JAX's backends itself: loading an
    # executable in the background would start them first.
    prefetch = prefetch and not getattr(args, "joins_cluster", False)
    # Before JAX starts its backends: one XLA device per core, so batched planners use every core.
    use_all_cores()

    folder = None

    def job():
        nonlocal folder
        folder = enable_compilation_cache(args.command if prefetch else None)
        if getattr(args, "writes", None) == "folder":
            # Refuse an output folder before any planning or flying, not after it.
            check_output_dir(args.out, args.overwrite, input_paths(args))
        return args.func(args)

    code = guarded(f"p2a {args.command}", job)
    if prefetch and code == 0:  # a failed run's use is partial: the last good list stays
        executables.remember()  # what this run used, for the next run of the command to load
    if prefetch and folder is not None:
        cache_size.prune_if_grown(folder)  # the least recently used files, over the budget
    return code

"""The `p2a` entry point: the arguments are parsed before any numeric code loads (cli/commands), so
--help, --version, every command's --help and every usage error answer in about 0.1 s, and so do
a missing or malformed map (parser.check_inputs), `p2a maps` and `p2a check-map` (cli/light.py);
every other command hands its parsed arguments to cli/app.py, which imports what that command
needs, once.

Run as the `p2a` program, `p2a fly` starts its figure helper (cli/drawing.py) before anything
else, and a command that imported JAX ends with os._exit once its files are written and its
output flushed: tearing down JAX's runtime and the interpreter's objects takes over half a second
and does nothing a finished command needs.
"""

from __future__ import annotations

import os
import sys

from p2a_jax.cli.commands import build_parser
from p2a_jax.cli.guard import guarded
from p2a_jax.cli.parser import check_inputs


def main(argv=None) -> int:
    """The `p2a` entry point: the light commands here, every other command through cli/app.py.
    Called with `argv` (tests, scripts) it returns the exit status; as the program (argv None)
    a command of cli/app.py exits the process itself."""
    program, argv = argv is None, sys.argv[1:] if argv is None else [str(a) for a in argv]
    # --help, --version, a missing command and a usage mistake exit here, before JAX loads.
    args = build_parser().parse_args(argv)
    if getattr(args, "light", False):
        return guarded(f"p2a {args.command}", lambda: args.func(args))
    # A missing or malformed map, or half a problem, is answered before JAX loads too.
    code = guarded(f"p2a {args.command}", lambda: check_inputs(args))
    if code:
        return code
    helper = program and args.command == "fly"
    if helper:
        # The figure helper's imports run on the other core while this process imports JAX.
        from p2a_jax.cli import drawing

        drawing.start()
    from p2a_jax.cli import app  # the numeric code, only for the commands that need it

    try:
        code = app.run(args, prefetch=program)
    finally:
        if helper:
            drawing.stop()  # what is left of the helper: nothing waits for it any more
    if program:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):  # a closed pipe or stream: nothing left to say
                pass
        os._exit(code)
    return code

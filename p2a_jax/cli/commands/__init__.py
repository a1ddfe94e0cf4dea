"""Every command's arguments, without the numeric code: `build_parser` is the whole `p2a` parser,
so --help, --version, each command's --help and every usage error are answered before JAX loads
(cli/start.py). A command's job (cli/<command>.py) is imported only when it runs (parser.job).

    fly, plan, track, tune, sweep   each command's options (and sweep's option types)
    maps                            check-map, maps and make-forest
"""

from __future__ import annotations

import argparse

from p2a_jax.cli.commands import fly, maps, plan, sweep, track, tune
from p2a_jax.cli.parser import Parser, add_quiet_option

#: The `p2a` parser's description.
DESCRIPTION = (
    "The `p2a` command: a thin layer over the library. Errors users cause print one line, exit 2."
)


class _Version(argparse.Action):
    """--version: prints `p2a <version>` and exits, looking the version up (package metadata,
    about 50 ms) only when asked for, not for every command's parser."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS):
        super().__init__(
            option_strings, dest, nargs=0, default=default, help="show the version and exit"
        )

    def __call__(self, parser, namespace, values, option_string=None):
        import p2a_jax

        print(f"p2a {p2a_jax.__version__}")
        parser.exit()


def build_parser() -> Parser:
    """Every command's parser under one `p2a` parser (the help of each: parser.COMMANDS)."""
    parser = Parser(prog="p2a", description=DESCRIPTION)
    parser.add_argument("--version", action=_Version)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for command in (fly, plan, track, tune, sweep, maps):
        command.add(sub)
    for name, command_parser in sub.choices.items():
        # maps is a listing only; check-map's parser has its own --quiet.
        if name not in ("maps", "check-map"):
            add_quiet_option(command_parser)
    return parser

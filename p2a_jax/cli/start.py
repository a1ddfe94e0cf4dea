"""The `p2a` entry point: --help, --version, `p2a maps` and `p2a check-map` are answered without
importing JAX or the package's numeric core (cli/light.py, about 0.1 s); every other command
hands its arguments to cli/app.py, which imports what that command needs, once.
"""

from __future__ import annotations

import sys

from p2a_jax.cli import light
from p2a_jax.cli.guard import guarded


def main(argv=None) -> int:
    """The `p2a` entry point: the light answers here, every other command through cli/app.py."""
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    if light.answers(argv):
        # --help, --version, a missing command and a usage mistake exit in parse_args.
        args = light.top_parser().parse_args(argv)
        return guarded(f"p2a {args.command}", lambda: args.func(args))
    from p2a_jax.cli import app  # the numeric code, only for the commands that need it

    return app.run(argv)

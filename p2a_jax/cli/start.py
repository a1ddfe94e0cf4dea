"""The `p2a` entry point: --help, --version and `p2a maps` are answered without importing JAX or
the package's numeric core (cli/light.py, about 0.1 s); every other command hands its arguments
to cli/app.py, which imports what that command needs, once.
"""

from __future__ import annotations

import sys

from p2a_jax.cli import light
from p2a_jax.cli.guard import guarded


def main(argv=None) -> int:
    """The `p2a` entry point: the light answers here, every other command through cli/app.py."""
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    if light.answers(argv):
        args = light.top_parser().parse_args(
            argv
        )  # --help, --version and a missing command exit here
        return guarded("p2a maps", lambda: light.list_maps(args))
    from p2a_jax.cli import app  # the numeric code, only for the commands that need it

    return app.run(argv)

"""The answers `p2a` gives before any numeric code loads (cli/start.py): the top-level parser
(--help, --version) and `p2a maps`, importing neither JAX nor the package's numeric core."""

from __future__ import annotations

from p2a_jax import __version__
from p2a_jax.cli.parser import COMMANDS, Parser
from p2a_jax.world import builtin
from p2a_jax.world.maptext import parse_map_data
from p2a_jax.world.problems import parse_problems

#: The `p2a` parser's description.
DESCRIPTION = (
    "The `p2a` command: a thin layer over the library. Errors users cause print one line, exit 2."
)
#: What the light parser answers on its own.
TOP_FLAGS = ("-h", "--help", "--version")


def top_parser() -> Parser:
    """The `p2a` parser with every command named but none's options: what --help and --version
    need (the same top-level help as cli/app.py's full parser)."""
    parser = Parser(prog="p2a", description=DESCRIPTION)
    parser.add_argument("--version", action="version", version=f"p2a {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for name, text in COMMANDS.items():
        sub.add_parser(name, help=text)
    return parser


def answers(argv: list[str]) -> bool:
    """Whether the light path answers `argv` on its own (no command, a top-level flag, or
    `p2a maps` without options)."""
    return not argv or argv[0] in TOP_FLAGS or argv == ["maps"]


def list_maps(args=None) -> int:
    """`p2a maps`: every built-in map's size, block count and problem (the package's own files,
    read as text and parsed without JAX)."""
    source = builtin.problems_path()
    problems = {
        p.map_path.stem: p for p in parse_problems(source.read_text(), source, source.parent)
    }
    for name in builtin.map_names():
        path = builtin.map_path(name)
        data = parse_map_data(path.read_text(), str(path))
        size = data.boundary[3:] - data.boundary[:3]
        p = problems.get(name)
        problem = "" if p is None else f"  problem {tuple(p.start)} -> {tuple(p.goal)}"
        print(
            f"{name:8s} {size[0]:g} x {size[1]:g} x {size[2]:g} m, {len(data.blocks):3d} "
            f"blocks{problem}"
        )
    print(f"(files in {builtin.maps_folder()}; use a name wherever a map file is asked for)")
    return 0

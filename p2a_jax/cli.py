"""The `p2a` command: a thin layer over the modules. Errors users cause print one line, exit 2."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from p2a_jax.errors import P2AError

EXIT_USAGE = 2

#: Functions `add(subparsers)` that register further subcommands (plan, track, tune, fly); each
#: section below appends its own.
_SUBCOMMANDS: list = []


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage mistake on one line (and exit status 2)."""

    def error(self, message):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def enable_compilation_cache() -> Path:
    """Turn on JAX's persistent compilation cache under the user's cache directory, so a second run
    of the same command does not compile again. P2A_CACHE_DIR overrides the folder."""
    import jax

    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    folder = Path(os.environ.get("P2A_CACHE_DIR") or Path(base) / "p2a_jax" / "jax")
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return folder


def _point(text_values) -> tuple[float, float, float]:
    return tuple(float(v) for v in text_values)


# ----------------------------------------------------------------------------- check-map


def _cmd_check_map(args) -> int:
    import jax
    import numpy as np

    from p2a_jax.geometry import free_volume_fraction
    from p2a_jax.world import inflate, load_map

    world = load_map(args.map)
    cspace = inflate(world, margin=args.margin)
    lo, hi = np.asarray(world.lower), np.asarray(world.upper)
    size = hi - lo
    raw_free = float(free_volume_fraction(world, jax.random.key(0)))
    free = float(free_volume_fraction(cspace, jax.random.key(0)))
    print(f"map        {args.map}")
    print(f"boundary   x [{lo[0]:g}, {hi[0]:g}]  y [{lo[1]:g}, {hi[1]:g}]  z [{lo[2]:g}, {hi[2]:g}] m")
    print(f"size       {size[0]:g} x {size[1]:g} x {size[2]:g} m = {np.prod(size):g} m^3")
    print(f"blocks     {world.num_blocks}")
    print(f"free       {100 * raw_free:.1f}% of the boundary box (point robot)")
    print(
        f"c-space    {100 * free:.1f}% free for the 0.3 x 0.3 x 0.5 m robot"
        f" (margin {args.margin:g} m, Monte Carlo +-0.1%)"
    )
    return 0


# ----------------------------------------------------------------------------- make-forest


def _cmd_make_forest(args) -> int:
    from p2a_jax.maps import make_forest
    from p2a_jax.world import dump_map

    world = make_forest(seed=args.seed, size=tuple(args.size), num_trees=args.trees)
    text = dump_map(world, comment=f"forest made by `p2a make-forest --seed {args.seed}`")
    if args.out is None:
        sys.stdout.write(text)
    else:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}: {world.num_blocks} blocks")
    return 0


# ----------------------------------------------------------------------------- parser


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="p2a", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("check-map", help="summarise a map file or report its first error")
    p.add_argument("map", help="map file (course boundary/block format)")
    p.add_argument("--margin", type=float, default=0.0, help="extra inflation margin, m")
    p.set_defaults(func=_cmd_check_map)

    p = sub.add_parser("make-forest", help="write a deterministic random forest map")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=float, nargs=3, default=(30.0, 20.0, 8.0), metavar=("X", "Y", "Z"))
    p.add_argument("--trees", type=int, default=36)
    p.add_argument("--out", help="output file (default: standard output)")
    p.set_defaults(func=_cmd_make_forest)

    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    enable_compilation_cache()
    try:
        return args.func(args) or 0
    except P2AError as e:
        print(f"p2a {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"p2a {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

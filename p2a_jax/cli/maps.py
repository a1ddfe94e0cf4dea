"""`p2a make-forest`: a forest map file out (`p2a maps` and `p2a check-map` are cli/light.py's)."""

from __future__ import annotations

import sys

from p2a_jax.cli import light
from p2a_jax.cli.common import (
    float_in,
    int_at_least,
    say,
    seed_type,
)
from p2a_jax.cli.parser import COMMANDS
from p2a_jax.output import io
from p2a_jax.world.forest import make_forest
from p2a_jax.world.mapfile import dump_map
from p2a_jax.world.model import MAX_COORDINATE

#: The most trunks `make-forest` places.
MAX_TREES = 100_000


def forest(args) -> int:
    if args.out is not None:
        io.check_output_file(args.out, args.overwrite)
    world = make_forest(seed=args.seed, size=tuple(args.size), num_trees=args.trees)
    text = dump_map(world, comment=f"forest made by `p2a make-forest --seed {args.seed}`")
    if args.out is None:
        sys.stdout.write(text)
    else:
        io.write_text_atomic(args.out, text, args.overwrite)
        say(f"wrote {args.out}: {world.num_blocks} blocks")
    return 0


def add(sub) -> None:
    light.add_check_map(sub)

    p = sub.add_parser("make-forest", help=COMMANDS["make-forest"])
    p.add_argument("--seed", type=seed_type, default=0, help="forest seed, 0 ... 2^32-1")
    p.add_argument(
        "--size",
        type=float_in(0.0, MAX_COORDINATE, open_low=True),
        nargs=3,
        default=(30.0, 20.0, 8.0),
        metavar=("X", "Y", "Z"),
        help="boundary box from the origin, m",
    )
    p.add_argument("--trees", type=int_at_least(1, MAX_TREES), default=60, help="trunks")
    p.add_argument("--out", help="output map file (default: standard output)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing file at --out")
    p.set_defaults(func=forest)

    p = sub.add_parser("maps", help=COMMANDS["maps"])
    p.set_defaults(func=light.list_maps)

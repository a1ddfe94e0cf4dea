"""`p2a make-forest`: a forest map file out (`p2a maps` and `p2a check-map` are cli/light.py's)."""

from __future__ import annotations

import sys

from p2a_jax.cli.common import (
    say,
)
from p2a_jax.output import io
from p2a_jax.world.forest import make_forest
from p2a_jax.world.mapfile import dump_map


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

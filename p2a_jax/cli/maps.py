"""`p2a check-map` and `p2a make-forest`: map files in and out (`p2a maps` is cli/light.py's)."""

from __future__ import annotations

import sys

import jax
import numpy as np

from p2a_jax.cli import light
from p2a_jax.cli.common import (
    float_in,
    int_at_least,
    non_negative,
    resolve_map,
    say,
    seed_type,
)
from p2a_jax.cli.parser import COMMANDS
from p2a_jax.mission.pipeline import MissionConfig
from p2a_jax.output import io
from p2a_jax.world import broadphase
from p2a_jax.world.forest import make_forest
from p2a_jax.world.geometry import free_volume_fraction
from p2a_jax.world.mapfile import dump_map, load_map
from p2a_jax.world.model import MAX_COORDINATE, ROBOT_HALF_EXTENTS

#: The most trunks `make-forest` places.
MAX_TREES = 100_000


def check_map(args) -> int:
    world = load_map(resolve_map(args.map))
    # One broad phase serves both estimates: registered for the blocks grown by the robot and the
    # margin, it stays exact for the raw blocks and for the configuration space (none on maps too
    # small for it to pay). Both share one compiled estimate.
    grow = np.asarray(ROBOT_HALF_EXTENTS) + args.margin
    world = broadphase.with_grid(world, reach=grow)
    cspace = broadphase.inflate(world, margin=args.margin)
    lo, hi = np.asarray(world.lower), np.asarray(world.upper)
    size = hi - lo
    raw_free = float(free_volume_fraction(world, jax.random.key(0)))
    free = float(free_volume_fraction(cspace, jax.random.key(0)))
    say(f"map        {args.map}")
    spans = "  ".join(f"{a} [{lo[k]:g}, {hi[k]:g}]" for k, a in enumerate("xyz"))
    say(f"boundary   {spans} m")
    say(f"size       {size[0]:g} x {size[1]:g} x {size[2]:g} m = {np.prod(size):g} m^3")
    say(f"blocks     {world.num_blocks}")
    say(f"free       {100 * raw_free:.1f}% of the boundary box (point robot)")
    room = np.asarray(cspace.upper) - np.asarray(cspace.lower)
    if np.any(room <= 0):
        axis = "xyz"[int(np.argmin(room))]
        say(
            f"c-space    no room for the 0.3 x 0.3 x 0.5 m robot in {axis} at margin "
            f"{args.margin:g} m"
        )
    else:
        say(
            f"c-space    {100 * free:.1f}% free for the 0.3 x 0.3 x 0.5 m robot"
            f" (margin {args.margin:g} m, Monte Carlo +-0.1%)"
        )
    return 0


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
    p = sub.add_parser("check-map", help=COMMANDS["check-map"])
    p.add_argument("map", help="map file or built-in map name (course boundary/block format)")
    p.add_argument(
        "--margin",
        type=non_negative,
        default=MissionConfig.margin,
        help="clearance beyond the robot cuboid, m (p2a fly's default too)",
    )
    p.set_defaults(func=check_map)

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

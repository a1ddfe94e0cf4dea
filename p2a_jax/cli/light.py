"""The commands `p2a` runs without any numeric code (cli/start.py): `p2a maps` and `p2a check-map`,
importing neither JAX nor the package's numeric core (maps parse with world.maptext, free volumes
come from world.volume); `p2a maps` imports no numpy either."""

from __future__ import annotations

from p2a_jax.cli.parser import resolve_map
from p2a_jax.world import builtin
from p2a_jax.world.constants import ROBOT_HALF_EXTENTS
from p2a_jax.world.maptext import map_extent, parse_map_data, read_map_text
from p2a_jax.world.problems import parse_problems


def check_map(args) -> int:
    """`p2a check-map`: the map's boundary, size, block count and free volume (point robot and
    the robot cuboid's configuration space at --margin), or its first error (MapError)."""
    import numpy as np

    from p2a_jax.world.volume import free_fraction

    path = resolve_map(args.map)
    data = parse_map_data(read_map_text(path), str(path))
    lo, hi = data.boundary[:3], data.boundary[3:]
    size = hi - lo
    grow = np.asarray(ROBOT_HALF_EXTENTS) + args.margin
    raw_free = free_fraction(data.boundary, data.blocks)
    spans = "  ".join(f"{a} [{lo[k]:g}, {hi[k]:g}]" for k, a in enumerate("xyz"))
    lines = [
        f"map        {args.map}",
        f"boundary   {spans} m",
        f"size       {size[0]:g} x {size[1]:g} x {size[2]:g} m = {np.prod(size):g} m^3",
        f"blocks     {len(data.blocks)}",
        f"free       {100 * raw_free:.1f}% of the boundary box (point robot)",
    ]
    room = size - 2 * grow
    if np.any(room <= 0):
        axis = "xyz"[int(np.argmin(room))]
        lines.append(
            f"c-space    no room for the 0.3 x 0.3 x 0.5 m robot in {axis} at margin "
            f"{args.margin:g} m"
        )
    else:
        free = free_fraction(data.boundary, data.blocks, grow)
        lines.append(
            f"c-space    {100 * free:.1f}% free for the 0.3 x 0.3 x 0.5 m robot"
            f" (margin {args.margin:g} m, Monte Carlo +-0.1%)"
        )
    if not args.quiet:
        print("\n".join(lines), flush=True)
    return 0


def list_maps(args=None) -> int:
    """`p2a maps`: every built-in map's size, block count and problem (the package's own files,
    read as text and parsed without JAX)."""
    source = builtin.problems_path()
    problems = {
        p.map_path.stem: p for p in parse_problems(source.read_text(), source, source.parent)
    }
    for name in builtin.map_names():
        path = builtin.map_path(name)
        extent = map_extent(path.read_text(), str(path))
        size = [hi - lo for lo, hi in zip(extent.boundary[:3], extent.boundary[3:], strict=True)]
        p = problems.get(name)
        problem = "" if p is None else f"  problem {tuple(p.start)} -> {tuple(p.goal)}"
        print(
            f"{name:8s} {size[0]:g} x {size[1]:g} x {size[2]:g} m, {extent.blocks:3d} "
            f"blocks{problem}"
        )
    print(f"(files in {builtin.maps_folder()}; use a name wherever a map file is asked for)")
    return 0

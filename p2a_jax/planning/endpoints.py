"""Validating a planning problem before any planning (host side): the start and goal must leave
the robot cuboid in free space, inside the boundary and apart from each other. A refusal names
the point, the reason (which boundary face, which block) and the fix, in one line.

The end-point rule every command shares: a start or goal that is free for the robot but closer to
a block (or the boundary) than the planning margin is left by a short straight approach that keeps
90% of its own room (`approach_ends`, approach.approach_point), and the path keeps the margin from
there on; the plan between the approach points gets the end points back at its ends
(`with_ends`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from p2a_jax.errors import InfeasibleProblem
from p2a_jax.planning import approach
from p2a_jax.world import geometry
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, World, inflate

#: m, a start and goal closer than this are one point (nothing to plan or fly).
SAME_POINT = 1e-3
#: The share of an end point's clearance its approach segment keeps.
END_ROOM = 0.9


def format_point(p) -> str:
    """'(x, y, z)' of a point, each coordinate in %g."""
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


def check_endpoints(
    world: World, start, goal, half_extents=ROBOT_HALF_EXTENTS, margin: float = 0.0
) -> None:
    """Refuse a start or goal where the robot cuboid is not in free space. Host side (raises).

    Args:
      world: the obstacle world (not inflated).
      start, goal: (3,) m, world frame.
      half_extents: (3,) m, the robot's half size; margin: m, extra clearance (as in `inflate`).

    Raises:
      InfeasibleProblem: naming which point, why (too close to which boundary face, or the robot
        overlapping which block) and how far to move it; or when start and goal are one point
        (closer than SAME_POINT), or the boundary leaves the robot no room at this margin.
    """
    cspace = inflate(world, half_extents, margin)
    # Host copies first: slicing a device array compiles a program per slice.
    box, raw = np.asarray(cspace.boundary), np.asarray(world.boundary)
    lo, hi, raw_lo, raw_hi = box[:3], box[3:], raw[:3], raw[3:]
    need = np.asarray(half_extents, np.float64) + margin
    blocks = np.asarray(cspace.blocks, np.float64)
    for k, axis in enumerate("xyz"):
        if not lo[k] < hi[k]:
            raise InfeasibleProblem(
                f"the map has no room for the robot in {axis}: its boundary spans "
                f"{raw_hi[k] - raw_lo[k]:g} m, the robot needs more than {2 * need[k]:g} m "
                f"(its size plus twice the margin {margin:g} m); use a smaller margin or map"
            )
    ends = [np.asarray(p, np.float64).reshape(-1) for p in (start, goal)]
    for name, p in zip(("start", "goal"), ends, strict=True):
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InfeasibleProblem(f"{name} {p.tolist()} must be 3 finite numbers x y z in m")
    if np.linalg.norm(ends[1] - ends[0]) < SAME_POINT:
        raise InfeasibleProblem(
            f"start and goal are the same point {format_point(ends[0])}; there is nothing to plan: "
            "give a goal elsewhere"
        )
    for name, p in zip(("start", "goal"), ends, strict=True):
        free = bool(np.asarray(geometry.points_free(p.astype(np.float32)[None, :], cspace))[0])
        if free:
            continue
        where = f"{name} {format_point(p)}"
        for k, axis in enumerate("xyz"):
            for side, gap in (("min", p[k] - raw_lo[k]), ("max", raw_hi[k] - p[k])):
                if gap <= need[k]:
                    detail = (
                        f"is outside the boundary in {axis}"
                        if gap < 0
                        else f"is {gap:.3g} m from the boundary's {axis}{side} face"
                    )
                    raise InfeasibleProblem(
                        f"{where} {detail}; the robot needs more than {need[k]:g} m in {axis}: "
                        f"keep {axis} in ({lo[k]:g}, {hi[k]:g})"
                    )
        inside = np.all((p[None, :] >= blocks[:, :3]) & (p[None, :] <= blocks[:, 3:]), axis=1)
        for b in np.flatnonzero(inside):
            raw = np.asarray(world.blocks[b])
            # The shortest move out of the grown block, along one axis.
            exits = np.concatenate([p - blocks[b, :3], blocks[b, 3:] - p])
            j = int(np.argmin(exits))
            sign = "-" if j < 3 else "+"
            raise InfeasibleProblem(
                f"{where} puts the robot ({2 * need[0]:g} x {2 * need[1]:g} x {2 * need[2]:g} m) "
                f"into block {b} [{', '.join(f'{v:g}' for v in raw)}]; move it more than "
                f"{exits[j]:.3g} m in {sign}{'xyz'[j % 3]}"
            )
        raise InfeasibleProblem(f"{where} is not in free space for the robot; move it")


def end_room(world: World, point, half_extents=ROBOT_HALF_EXTENTS) -> float:
    """m: END_ROOM of the robot cuboid's clearance at `point` (the most margin a path from it can
    keep at its first step)."""
    p = np.asarray(point, np.float32).reshape(1, 3)
    return END_ROOM * float(np.asarray(geometry.clearance(p, inflate(world, half_extents)))[0])


def approach_ends(
    world: World, start, goal, margin: float, half_extents=ROBOT_HALF_EXTENTS, room=None
):
    """Where a planner at `margin` starts and ends: each end point with less room than `margin`
    (end_room) replaced by its approach point (approach.approach_point: the nearest point with the
    margin a straight segment reaches keeping `room`, default the end point's own room). Call it
    after `check_endpoints(world, start, goal, half_extents)` (the robot fits at both).

    Returns:
      (planner start, planner goal) as (3,) float64 arrays, or None when both have the room.

    Raises:
      InfeasibleProblem: an end point with less room than the margin and no approach point (the
        reason check_endpoints gives at this margin, or that no approach was found).
    """
    ends = [np.asarray(p, np.float64).reshape(3) for p in (start, goal)]
    rooms = [end_room(world, p, half_extents) for p in ends]
    if min(rooms) >= margin:
        return None
    out = []
    for name, p, own in zip(("start", "goal"), ends, rooms, strict=True):
        if own >= margin:
            out.append(p)
            continue
        keep = own if room is None else room
        a = approach.approach_point(world, p, margin, keep, half_extents=half_extents)
        if a is None:
            check_endpoints(world, start, goal, half_extents, margin)
            raise InfeasibleProblem(
                f"{name} {format_point(p)} has {own / END_ROOM:.3g} m of room, less than the "
                f"margin {margin:g} m, and no straight approach within 1 m reaches a point with "
                "it; move it into the open or use a smaller --margin"
            )
        out.append(np.asarray(a, np.float64))
    return tuple(out)


def planner_ends(world: World, start, goal, margin: float, half_extents=ROBOT_HALF_EXTENTS):
    """The end-point rule of every planning command: (planner start, planner goal) when the
    start or goal is not in the planner's free space at `margin` (approach_ends), None when both
    are (planned from as they are). Call it after check_endpoints(world, start, goal,
    half_extents).

    Raises:
      InfeasibleProblem: as approach_ends.
    """
    at_margin = inflate(world, half_extents, margin)
    free = geometry.points_free(np.stack([start, goal]).astype(np.float32), at_margin)
    if bool(np.all(np.asarray(free))):
        return None
    return approach_ends(world, start, goal, margin, half_extents)


def path_length(path) -> float:
    """m, the length of a (N, 3) polyline."""
    return float(np.linalg.norm(np.diff(np.asarray(path, np.float64), axis=0), axis=1).sum())


def with_ends(plan, start, goal):
    """A planning.Solution between approach points with the start and goal added at its ends
    (every path and length), so whatever follows goes from the real start to the real goal."""
    start, goal = np.asarray(start, np.float64), np.asarray(goal, np.float64)

    def ends(path):
        path = np.asarray(path, np.float64)
        head = [] if np.allclose(path[0], start) else [start]
        tail = [] if np.allclose(path[-1], goal) else [goal]
        return np.concatenate([np.reshape(head, (-1, 3)), path, np.reshape(tail, (-1, 3))])

    extra = path_length(ends(plan.path)) - path_length(plan.path)
    return dataclasses.replace(
        plan,
        path=ends(plan.path),
        raw_path=ends(plan.raw_path),
        paths=[ends(p) for p in plan.paths],
        cost=plan.cost + extra,
        raw_cost=plan.raw_cost + extra,
        costs=plan.costs + extra,
        raw_costs=plan.raw_costs + extra,
    )

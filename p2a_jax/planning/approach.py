"""End-point approaches: a short straight escape from a start or goal that sits closer to a block
(or the boundary) than the planning margin, so the rest of the path keeps the full margin.

The planner's configuration space at margin m leaves out every point within m of a block, so an
end point with less room than m would otherwise force the whole path down to that room (on the
course's map2 the goal is 5 cm from the boundary, and every corner of the path then hugs the
blocks). `approach_point` finds the nearest point that has the full margin and that a straight
segment from the end point reaches, at a glancing angle to the wall, while keeping the end
point's own room; planning.solve (and mission.fly) plan between the approach points and add the
two short segments at the ends (endpoints.approach_ends, endpoints.with_ends).

Host-level functions (one batched exact test of a few thousand candidates each); the tests are
the planner's own (geometry.points_free / segments_free on the inflated world).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from p2a_jax.world import geometry
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, World, inflate

#: Rays searched from the end point (a Fibonacci lattice on the sphere).
DIRECTIONS = 256
#: Distances tried along each ray, evenly spaced up to max_distance.
STEPS = 40


def sphere_directions(count: int = DIRECTIONS) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    r = np.sqrt(1.0 - z * z)
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def approach_point(
    world: World,
    point,
    margin: float,
    room: float,
    max_distance: float = 1.0,
    directions: int = DIRECTIONS,
    steps: int = STEPS,
    max_cos: float = 0.5,
    half_extents=ROBOT_HALF_EXTENTS,
) -> np.ndarray | None:
    """The nearest point with `margin` of clearance that a straight segment from `point` keeping
    `room` of clearance reaches at a glancing angle, or None when there is none within
    `max_distance`.

    Candidates are `steps` distances (max_distance / steps apart) on each of `directions` rays.
    A vehicle arriving at a goal this close to a wall overshoots along its arrival direction, so
    rays at least acos(max_cos) (60 degrees) from the nearest wall's normal are preferred: the
    nearest qualifying candidate among them (the most glancing at that distance), or, when none
    qualifies, the most glancing candidate that does. Clearances are the robot cuboid's beyond its
    half extents, as the planner inflates the map.

    Args:
      world: the obstacle world (not inflated).
      point: (3,) m, the start or goal.
      margin: m, the clearance the approach point must have (the planner's margin).
      room: m, the clearance the segment from `point` must keep (at most the point's own).
      max_distance: m, the farthest approach considered.
      directions, steps: the candidate rays and distances per ray.
      max_cos: the largest |cos| between a preferred ray and the wall's normal.
      half_extents: (3,) m, the robot's half size.

    Returns:
      (3,) m, or None.
    """
    point = np.asarray(point, np.float64)
    # Candidate k: distance dist[k] along ray[k] (every ray at every distance, nearest first).
    dist = np.repeat(max_distance * np.arange(1, steps + 1) / steps, directions)
    ray = np.tile(sphere_directions(directions), (steps, 1))
    cands = point[None] + dist[:, None] * ray
    at_margin = inflate(world, half_extents, margin)
    ends = jnp.asarray(cands, jnp.float32)
    starts = jnp.broadcast_to(jnp.asarray(point, jnp.float32), ends.shape)
    ok = np.asarray(geometry.points_free(ends, at_margin)) & np.asarray(
        geometry.segments_free(starts, ends, inflate(world, half_extents, room))
    )
    if not ok.any():
        return None
    cos = np.abs(ray @ _wall_normal(inflate(world, half_extents), point))
    glancing = ok & (cos <= max_cos)
    if glancing.any():
        pick = glancing & np.isclose(dist, dist[glancing].min())
    else:
        pick = ok & np.isclose(cos, cos[ok].min())
    idx = np.flatnonzero(pick)
    return cands[idx[np.argmin(cos[idx])]]


def _wall_normal(cspace: World, point, h: float = 1e-3) -> np.ndarray:
    """(3,) the unit gradient of the clearance in `cspace` (the robot's configuration space) at
    `point` (away from the nearest wall), by central differences."""
    offsets = np.concatenate([np.eye(3), -np.eye(3)]) * h
    c = np.asarray(geometry.clearance(jnp.asarray(point + offsets, jnp.float32), cspace))
    g = (c[:3] - c[3:]) / (2 * h)
    n = np.linalg.norm(g)
    return g / n if n > 0 else np.array([0.0, 0.0, 1.0])

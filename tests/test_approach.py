"""approach.py: approach points against hand-worked walls (independent box arithmetic), refusal
when boxed in, and mission's use of them (approach points planned between, end points added)."""

from __future__ import annotations

import numpy as np
import pytest

from p2a_jax.mission import planner
from p2a_jax.planning import approach, endpoints
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, make_world

HALF = np.asarray(ROBOT_HALF_EXTENTS)
# An empty 10 m room; the point sits 0.05 m (robot clearance) from the x = 10 wall.
ROOM = make_world([0, 0, 0, 10, 10, 10])
NEAR_WALL = np.array([10 - HALF[0] - 0.05, 5.0, 5.0])


def clearance_in_room(p) -> float:
    """The robot's clearance in ROOM by hand: the distance to the nearest face, less the half
    extents (the room is convex and empty)."""
    p = np.asarray(p)
    return float(np.min(np.concatenate([p - HALF, 10 - HALF - p])))


def test_sphere_directions_are_unit_and_spread():
    d = approach.sphere_directions(256)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, rtol=1e-12)
    assert np.linalg.norm(d.mean(axis=0)) < 0.02
    # Every direction of the sphere has a ray within 15 degrees.
    probe = approach.sphere_directions(2000)
    assert np.min(np.max(probe @ d.T, axis=1)) > np.cos(np.radians(15))


def test_the_approach_gains_the_margin_at_a_glancing_angle_and_no_farther_than_needed():
    margin, room = 0.3, 0.045
    a = approach.approach_point(ROOM, NEAR_WALL, margin, room)
    step = 1.0 / approach.STEPS
    assert a is not None and clearance_in_room(a) >= margin
    # The segment from the point keeps its room (convex room: its two ends suffice).
    assert min(clearance_in_room(NEAR_WALL), clearance_in_room(a)) >= room
    d = a - NEAR_WALL
    cos = abs(d[0]) / np.linalg.norm(d)  # the wall's normal is x
    assert cos <= 0.5 + 1e-9
    # At >= 60 degrees from the normal the x gain of 0.25 m needs >= 0.5 m of segment; the
    # lattice has rays near 60 degrees, so the nearest qualifying distance is within a few steps.
    assert 0.5 - 1e-9 <= np.linalg.norm(d) <= 0.5 + 4 * step


def test_a_point_with_no_room_anywhere_near_gets_no_approach():
    small = make_world([0, 0, 0, 1.0, 1.0, 1.0])  # nowhere 0.3 m clear of a 0.3 x 0.3 x 0.5 robot
    assert approach.approach_point(small, [0.5, 0.5, 0.5], 0.3, 0.01) is None


def test_mission_plans_between_approach_points_and_adds_the_end_points():
    start, goal = np.array([2.0, 5.0, 5.0]), NEAR_WALL
    full, room = 0.18, 0.9 * 0.05
    ends = planner.plan_ends(ROOM, start, goal, full, room, True)
    assert ends is not None
    np.testing.assert_array_equal(ends[0], start)  # the start has the room: kept
    assert clearance_in_room(ends[1]) >= full and not np.allclose(ends[1], goal)
    assert planner.plan_ends(ROOM, start, goal, full, room, False) is None
    assert planner.plan_ends(ROOM, start, goal, room, room, True) is None
    # A plan between the approach points gets the real end points at its ends, lengths added.
    inner = np.stack([ends[0], (ends[0] + ends[1]) / 2, ends[1]])
    plan = _solution(inner)
    whole = endpoints.with_ends(plan, start, goal)
    np.testing.assert_allclose(whole.path[[0, -1]], [start, goal])
    assert len(whole.path) == 4 and len(whole.paths[0]) == 4
    extra = np.linalg.norm(goal - ends[1])
    assert whole.cost == pytest.approx(plan.cost + extra)
    np.testing.assert_allclose(whole.costs, plan.costs + extra)


def _solution(path):
    from p2a_jax import planning

    length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    return planning.Solution(
        path=path,
        cost=length,
        raw_path=path,
        raw_cost=length,
        planner=0,
        planning_time_s=0.0,
        compile_time_s=0.0,
        solved_planners=1,
        first_solution_iteration=1,
        tree=None,
        output=None,
        costs=np.array([length, np.inf]),
        raw_costs=np.array([length, np.inf]),
        paths=[path],
        iterations=1,
        rounds=1,
        wall_time_s=0.0,
    )

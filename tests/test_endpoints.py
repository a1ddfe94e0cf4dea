"""endpoints.py: the end-point rule every planning command shares. A start the robot fits at but
0.05 m closer to the wall than the margin is left by a short straight approach (the rest of the
path keeps the margin, checked by hand-worked box arithmetic), in planning.solve, `p2a plan`,
`p2a fly` and `p2a sweep seeds` alike; a start the robot does not fit at stays refused in one
line, exit 2, nothing written."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from p2a_jax import planning
from p2a_jax.errors import InfeasibleProblem
from p2a_jax.planning import endpoints
from p2a_jax.planning.rrt_star import RRTStarConfig
from p2a_jax.world.mapfile import parse_map
from p2a_jax.world.model import ROBOT_HALF_EXTENTS
from tests.test_cli_safety import refused, run

HALF = np.asarray(ROBOT_HALF_EXTENTS)
MARGIN = 0.15
# An empty 6 x 4 x 3 m room with one pillar in the middle.
ROOM_TEXT = "boundary 0 0 0 6 4 3\nblock 2.8 1.5 0 3.2 2.5 3 0 0 255\n"
ROOM = parse_map(ROOM_TEXT)
# The robot's clearance from the x = 0 wall is HALF[0] + MARGIN - 0.05 - HALF[0] = 0.10 m.
NEAR = np.array([HALF[0] + MARGIN - 0.05, 2.0, 1.5])
GOAL = np.array([5.0, 2.0, 1.5])


def clearance_by_hand(p) -> float:
    """The robot cuboid's clearance in ROOM: the least distance to a wall or to the pillar's box,
    less the half extents (the Chebyshev gap of axis-aligned boxes)."""
    p = np.asarray(p, np.float64)
    walls = np.min(np.concatenate([p - HALF, np.array([6, 4, 3]) - HALF - p]))
    lo, hi = np.array([2.8, 1.5, 0]) - HALF, np.array([3.2, 2.5, 3]) + HALF
    gap = np.maximum(np.maximum(lo - p, p - hi), 0.0)
    pillar = np.linalg.norm(gap) if np.any(gap > 0) else -np.min(np.minimum(p - lo, hi - p))
    return float(min(walls, pillar))


def test_an_end_point_free_at_the_margin_is_planned_from_as_it_is():
    assert endpoints.planner_ends(ROOM, np.array([1.0, 2.0, 1.5]), GOAL, MARGIN) is None


def test_an_end_point_closer_than_the_margin_gets_an_approach_with_the_margin():
    ends = endpoints.planner_ends(ROOM, NEAR, GOAL, MARGIN)
    assert ends is not None
    np.testing.assert_array_equal(ends[1], GOAL)  # the goal has the room: kept
    assert clearance_by_hand(ends[0]) > MARGIN
    assert np.linalg.norm(ends[0] - NEAR) <= 1.0 + 1e-9


def test_solve_flies_from_the_real_start_and_keeps_the_margin_after_the_approach():
    sol = planning.solve(
        ROOM, NEAR, GOAL, jax.random.key(0), 2, RRTStarConfig(iterations=300), margin=MARGIN
    )
    np.testing.assert_allclose(sol.path[[0, -1]], [NEAR, GOAL], atol=1e-6)
    # Every path point after the start keeps the margin (the path's corners are its extremes
    # against convex boxes, so the points are what the hand check needs).
    assert all(clearance_by_hand(p) > MARGIN - 1e-4 for p in sol.path[1:])
    assert sol.cost == pytest.approx(np.sum(np.linalg.norm(np.diff(sol.path, axis=0), axis=1)))


def test_a_start_the_robot_does_not_fit_at_stays_refused():
    inside = np.array([HALF[0] - 0.05, 2.0, 1.5])
    with pytest.raises(InfeasibleProblem, match="xmin face"):
        planning.solve(ROOM, inside, GOAL, jax.random.key(0), 2, margin=MARGIN)


@pytest.fixture(scope="module")
def room_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("maps") / "room.txt"
    path.write_text(ROOM_TEXT)
    return path


def _ends(start):
    return ["--start", *map(str, start), "--goal", *map(str, GOAL)]


def test_plan_fly_and_sweep_accept_the_start_and_start_there(capsys, room_file, tmp_path):
    small = ["--planners", "2", "--iterations", "300"]
    code, out, err = run(capsys, "plan", room_file, *_ends(NEAR), *small, "--out", tmp_path / "p")
    assert code == 0, err
    path = json.loads((tmp_path / "p" / "path.json").read_text())["path"]
    np.testing.assert_allclose(path[0], NEAR, atol=1e-6)
    fly = [*small, "--gains", "report", "--no-refine", "--no-tune"]
    code, out, err = run(capsys, "fly", room_file, *_ends(NEAR), *fly, "--out", tmp_path / "f")
    assert code == 0, err
    summary = json.loads((tmp_path / "f" / "summary.json").read_text())
    assert summary["success"] and np.allclose(summary["start"], NEAR)
    sweep = ["sweep", "seeds", room_file, *_ends(NEAR), "--seeds", "2", "--iterations", "300"]
    code, out, err = run(capsys, *sweep, "--out", tmp_path / "s")
    assert code == 0, err
    result = json.loads((tmp_path / "s" / "summary.json").read_text())
    # The approach counts in the length: no path from NEAR is shorter than the straight line.
    assert result["solved"] == 2 and result["cost_min_m"] >= np.linalg.norm(GOAL - NEAR) - 1e-3


@pytest.mark.parametrize("command", [["plan"], ["fly"], ["sweep", "seeds"]])
def test_each_command_refuses_a_start_the_robot_does_not_fit_at(
    capsys, room_file, tmp_path, command
):
    inside = [HALF[0] - 0.05, 2.0, 1.5]
    code, out, err = run(capsys, *command, room_file, *_ends(inside), "--out", tmp_path / "r")
    refused(code, out, err, "xmin face")
    assert not (tmp_path / "r").exists()

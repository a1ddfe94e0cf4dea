"""enclosure.py: the flood fill against a brute-force breadth-first search, the bit packing
round trip, the verdict on a closed room (refused, the region named) and on one with a gap wider
than the robot (not refused), soundness against the exact segment test (a problem with a free
straight line is never called enclosed), and every command ending on an enclosed goal in one
line, exit 2, nothing written."""

from __future__ import annotations

import collections
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from p2a_jax import planning
from p2a_jax.errors import InfeasibleProblem
from p2a_jax.planning import enclosure as enc
from p2a_jax.world import geometry
from p2a_jax.world.mapfile import parse_map
from p2a_jax.world.model import inflate, make_world
from tests.test_cli_safety import refused, run

# An 8 x 6 x 3 m room; the goal's corner (x > 6, y > 4) walled off floor to ceiling.
CLOSED = "boundary 0 0 0 8 6 3\nblock 5.8 4 0 6 6 3 200 0 0\nblock 5.8 3.8 0 8 4 3 200 0 0\n"
# The same with a 1 m gap in the second wall (the robot is 0.3 m wide).
GAP = (
    "boundary 0 0 0 8 6 3\nblock 5.8 4 0 6 6 3 200 0 0\nblock 5.8 3.8 0 6.5 4 3 200 0 0\n"
    "block 7.5 3.8 0 8 4 3 200 0 0\n"
)
START, GOAL = np.array([1.0, 1.0, 1.5]), np.array([7.0, 5.0, 1.5])


def bfs(free: np.ndarray, seed) -> np.ndarray:
    """Brute force: the cells reachable from `seed` through `free` cells, 26-neighbours."""
    seen = np.zeros_like(free)
    if not free[seed]:
        return seen
    seen[seed] = True
    queue = collections.deque([seed])
    steps = [d for d in itertools.product((-1, 0, 1), repeat=3) if d != (0, 0, 0)]
    while queue:
        c = queue.popleft()
        for d in steps:
            n = tuple(int(a + b) for a, b in zip(c, d, strict=True))
            if all(0 <= n[k] < free.shape[k] for k in range(3)) and free[n] and not seen[n]:
                seen[n] = True
                queue.append(n)
    return seen


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 70), st.floats(0.3, 0.8))
def test_the_flood_reaches_exactly_what_a_breadth_first_search_reaches(seed, z, density):
    rng = np.random.default_rng(seed)
    free = rng.random((6, 5, z)) < density
    start = (0, 0, 0)
    free[start] = True
    reached, joined = enc.flood(
        jnp.asarray(enc.pack(free)), jnp.asarray(start, jnp.int32), jnp.asarray((5, 4, z - 1))
    )
    want = bfs(free, start)
    assert bool(joined) == bool(want[5, 4, z - 1])
    if not joined:  # grown to the end: every reachable cell, nothing else
        np.testing.assert_array_equal(enc.unpack(np.asarray(reached), z), want)


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 100))
def test_packing_round_trips(seed, z):
    cells = np.random.default_rng(seed).random((3, 4, z)) < 0.5
    np.testing.assert_array_equal(enc.unpack(enc.pack(cells), z), cells)


def test_a_closed_room_is_refused_and_its_region_named():
    closed = enc.enclosure(parse_map(CLOSED), START, GOAL)
    assert closed is not None and closed.which == "goal"
    lo, hi = closed.region[:3], closed.region[3:]
    assert np.all(lo <= GOAL) and np.all(GOAL <= hi)
    # Within the walls: beyond the x = 6 and y = 4 faces (by a cell at most), inside the room.
    assert lo[0] >= 6.0 - 0.2 and lo[1] >= 4.0 - 0.2 and np.all(hi <= [8, 6, 3])
    assert "goal (7, 5, 1.5) is enclosed" in closed.message()


def test_a_room_with_a_gap_wider_than_the_robot_is_not_refused():
    assert enc.enclosure(parse_map(GAP), START, GOAL) is None
    assert enc.enclosure(parse_map(GAP), START, GOAL, margin=0.15) is None


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_a_free_straight_line_is_never_called_enclosed(seed):
    """Soundness against the exact segment test: random boxes, random ends; wherever the straight
    segment is free for the robot (a path exists), the verdict must be None."""
    rng = np.random.default_rng(seed)
    lo = rng.uniform([0, 0, 0], [7, 5, 2.5], size=(12, 3))
    blocks = np.concatenate([lo, lo + rng.uniform(0.05, 1.5, size=(12, 3))], axis=1)
    world = make_world([0, 0, 0, 8, 6, 3], blocks)
    a, b = rng.uniform([0.3, 0.3, 0.4], [7.7, 5.7, 2.6], size=(2, 3))
    segment = geometry.segments_free(
        jnp.asarray(a[None], jnp.float32), jnp.asarray(b[None], jnp.float32), inflate(world)
    )
    if bool(segment[0]):
        assert enc.enclosure(world, a, b) is None


def test_solve_refuses_an_enclosed_goal_before_sampling():
    with pytest.raises(InfeasibleProblem, match="enclosed"):
        planning.solve(parse_map(CLOSED), START, GOAL, jax.random.key(0), 2, margin=0.15)


@pytest.mark.parametrize("command", ["plan", "fly"])
def test_commands_end_on_an_enclosed_goal_in_one_line(capsys, tmp_path, command):
    room = tmp_path / "closed.txt"
    room.write_text(CLOSED)
    ends = ["--start", *map(str, START), "--goal", *map(str, GOAL)]
    code, out, err = run(capsys, command, room, *ends, "--out", tmp_path / "r")
    refused(code, out, err, "goal (7, 5, 1.5) is enclosed", "x 6.0-")
    assert not (tmp_path / "r").exists()

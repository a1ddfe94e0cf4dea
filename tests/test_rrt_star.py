"""RRT* against independent references: a float64 Liang-Barsky segment test, Python walks of the
parent chain, closed forms, and the course problems (planning + shortening, `make_solver`).
Shortening on its own is tested in test_shorten.py."""

from __future__ import annotations

import dataclasses
import math
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from segment_reference import ref_segment_free

from p2a_jax.planning import rrt_star as R
from p2a_jax.planning.rrt_costs import propagate_costs
from p2a_jax.planning.rrt_setup import stage_capacities
from p2a_jax.planning.shorten import ShortenConfig
from p2a_jax.world.mapfile import load_map
from p2a_jax.world.model import inflate, make_world

# Taut optima of the course problems (robot cuboid inflation, margin 0), from the issue.
TAUT = {"map1": 21.73, "map2": 36.05, "map3": 25.42, "map4": 21.75}

CONFIG = R.RRTStarConfig(iterations=400, checkpoints=(100, 200, 400))
K = 6


# ----------------------------------------------------------------------------- references


def chain_length(positions, parent, i) -> float:
    """Length of node i's parent chain, walked in Python in float64."""
    pos = np.asarray(positions, np.float64)
    total, seen = 0.0, 0
    while parent[i] >= 0:
        total += float(np.linalg.norm(pos[i] - pos[parent[i]]))
        i = parent[i]
        seen += 1
        assert seen <= len(parent), "cycle in the parent pointers"
    return total


def used(path) -> np.ndarray:
    return np.asarray(path.points)[: int(path.count)].astype(np.float64)


# ----------------------------------------------------------------------------- fixtures

# Two offset walls across the room: the path must weave through a slot in each.
WORLD = make_world(
    [0, 0, 0, 12, 6, 4],
    [
        [3.0, 0.0, 0.0, 3.5, 4.0, 4.0],
        [7.0, 2.0, 0.0, 7.5, 6.0, 4.0],
        [5.0, 2.5, 0.0, 5.4, 3.5, 1.6],
    ],
)
CSPACE = inflate(WORLD)
START = jnp.array([1.0, 1.0, 2.0], jnp.float32)
GOAL = jnp.array([11.0, 5.0, 2.0], jnp.float32)


@pytest.fixture(scope="module")
def planner():
    return jax.jit(R.make_planner(CONFIG))


@pytest.fixture(scope="module")
def many(planner):
    keys = jax.random.split(jax.random.key(7), K)
    return jax.device_get(planner(CSPACE, START, GOAL, keys))


def check_tree(res, k, cspace, longest=np.inf):
    """Planner k's tree is a tree over its first num_nodes slots, every node free, every edge free
    by the float64 reference and at most `longest` m; returns the edge lengths."""
    pos, parent, valid = res.tree.positions[k], res.tree.parent[k], res.tree.valid[k]
    n = int(res.num_nodes[k])
    assert valid[:n].all() and not valid[n:].any()
    assert parent[0] == -1 and np.all(parent[1:n] >= 0) and np.all(parent[n:] == -1)
    lengths = []
    for i in range(1, n):
        j = parent[i]
        lengths.append(float(np.linalg.norm(pos[i] - pos[j])))
        assert lengths[-1] <= longest * (1 + 1e-6)
        assert ref_segment_free(pos[j], pos[i], cspace), f"planner {k} edge {j}->{i}"
    # SampleFree and steering keep every node in free space.
    assert all(ref_segment_free(p, p, cspace) for p in pos[:n])
    return np.array(lengths)


def test_tree_edges_free(many):
    longest = [check_tree(many.results, k, CSPACE).max() for k in range(K)]
    # `connect` joins free samples whole: open space is crossed in edges longer than the step.
    assert max(longest) > 2 * CONFIG.eta


@settings(max_examples=6, deadline=None)
@given(st.lists(st.tuples(*[st.floats(0.0, 1.0)] * 6), min_size=3, max_size=3))
def test_connected_trees_stay_free_on_random_rooms(planner, unit_boxes):
    """Random rooms of three boxes (the shapes of WORLD, one compilation): every node and every
    edge, however long, free by the float64 reference, every cost its parent chain's length."""
    size = np.array([12.0, 6.0, 4.0])
    blocks = []
    for u in unit_boxes:
        lo = np.array(u[:3]) * size * 0.7
        blocks.append(np.concatenate([lo, lo + 0.5 + np.array(u[3:]) * size * 0.5]))
    world = make_world([0, 0, 0, *size], np.asarray(blocks))
    cspace = inflate(world)
    # An end point inside a box is not a problem the planner is given; a free straight line is
    # solved before any sample (test_connect_crosses_an_open_room_in_one_edge).
    assume(ref_segment_free(START, START, cspace) and ref_segment_free(GOAL, GOAL, cspace))
    assume(not ref_segment_free(START, GOAL, cspace))
    res = jax.device_get(planner(cspace, START, GOAL, jax.random.split(jax.random.key(5), K)))
    res = res.results
    assert np.all(res.num_nodes > 1)
    for k in range(K):
        check_tree(res, k, cspace)
        pos, parent, cost = res.tree.positions[k], res.tree.parent[k], res.tree.cost[k]
        n = int(res.num_nodes[k])
        ref = np.array([chain_length(pos, parent, i) for i in range(n)])
        np.testing.assert_allclose(cost[:n], ref, rtol=2e-6, atol=2e-5)


# The report's planner (connect=False) on the same room and on an open one of the same shapes (one
# compilation): every edge at most eta, so even a free straight line takes ceil(d / eta) edges.
REPORT = R.RRTStarConfig(iterations=120, connect=False, growth_stages=1)
OPEN = make_world([0, 0, 0, 12, 6, 4], [[11.5, 0.0, 0.0, 12.0, 0.5, 0.5]] * 3)


@pytest.fixture(scope="module")
def report_planner():
    return jax.jit(R.make_planner(REPORT))


def test_report_planner_edges_at_most_eta(report_planner):
    keys = jax.random.split(jax.random.key(1), 2)
    res = jax.device_get(report_planner(CSPACE, START, GOAL, keys)).results
    for k in range(2):
        assert check_tree(res, k, CSPACE, longest=REPORT.eta).size > 0
        pos, parent, cost = res.tree.positions[k], res.tree.parent[k], res.tree.cost[k]
        n = int(res.num_nodes[k])
        ref = np.array([chain_length(pos, parent, i) for i in range(n)])
        np.testing.assert_allclose(cost[:n], ref, rtol=2e-6, atol=2e-5)


def test_connect_crosses_an_open_room_in_one_edge(planner, report_planner):
    """Start and goal see each other: with `connect` the root's goal edge solves before the first
    sample (iteration 0) at the straight line's length, and the batch stops there (nothing is
    shorter; every checkpoint holds it); the report's planner needs a chain of eta steps."""
    cspace = inflate(OPEN)
    keys = jax.random.split(jax.random.key(2), K)
    d = float(np.linalg.norm(GOAL - START))
    res = jax.device_get(planner(cspace, START, GOAL, keys)).results
    assert res.solved.all() and np.all(res.first_solution_iteration == 0)
    np.testing.assert_allclose(res.cost, d, rtol=1e-6)
    np.testing.assert_array_equal(res.iterations, 0)
    np.testing.assert_array_equal(res.num_nodes, 1)
    np.testing.assert_array_equal(res.path.count, 2)
    np.testing.assert_allclose(res.checkpoint_costs, d, rtol=1e-6)
    report = jax.device_get(report_planner(cspace, START, GOAL, keys[:2])).results
    assert report.solved.any()
    for k in range(2):
        if report.solved[k]:
            assert int(report.path.count[k]) - 1 >= math.ceil(d / REPORT.eta)
            assert float(report.cost[k]) >= d * (1 - 1e-6)


def test_costs_equal_parent_chain_lengths(many):
    res = many.results
    for k in range(K):
        pos, parent, cost = res.tree.positions[k], res.tree.parent[k], res.tree.cost[k]
        n = int(res.num_nodes[k])
        ref = np.array([chain_length(pos, parent, i) for i in range(n)])
        np.testing.assert_allclose(cost[:n], ref, rtol=2e-6, atol=2e-5)
        assert np.all(np.isinf(cost[n:]))


def test_path_endpoints_cost_and_goal_edge(many):
    res = many.results
    assert res.solved.all()
    for k in range(K):
        path = used(jax.tree_util.tree_map(lambda x, k=k: x[k], res.path))
        np.testing.assert_array_equal(path[0], START)
        np.testing.assert_array_equal(path[-1], GOAL)
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        assert all(ref_segment_free(p, q, CSPACE) for p, q in zip(path[:-1], path[1:], strict=True))
        assert float(res.cost[k]) == pytest.approx(seg.sum(), rel=2e-6)
        # The best of the tree's goal connections, found by brute force.
        tree = res.tree
        total = np.where(tree.valid[k], tree.cost[k] + tree.goal_edge[k], np.inf)
        assert float(res.cost[k]) == pytest.approx(total.min(), rel=1e-7)
        assert 0 < res.first_solution_iteration[k] <= CONFIG.iterations
    assert int(many.best) == int(np.argmin(res.cost))


def test_same_seed_same_result(planner, many):
    keys = jax.random.split(jax.random.key(7), K)
    again = jax.device_get(planner(CSPACE, START, GOAL, keys))
    for x, y in zip(jax.tree_util.tree_leaves(many), jax.tree_util.tree_leaves(again), strict=True):
        np.testing.assert_array_equal(x, y)


def test_plan_many_equals_per_key_plan(many):
    keys = jax.random.split(jax.random.key(7), K)
    single = jax.jit(lambda key: R.plan(CSPACE, START, GOAL, key, CONFIG))
    for k in (0, K - 1):
        one = jax.device_get(single(keys[k]))
        batched = jax.tree_util.tree_map(lambda x, k=k: x[k], many.results)
        # The same tree, node for node; costs agree to float rounding (the batch recomputes chain
        # costs whenever any planner needs it, which can move a sum by an ulp).
        for name in ("positions", "parent", "valid", "goal_edge"):
            np.testing.assert_array_equal(getattr(one.tree, name), getattr(batched.tree, name))
        for name in ("num_nodes", "first_solution_iteration", "iterations", "gamma"):
            np.testing.assert_array_equal(getattr(one, name), getattr(batched, name))
        np.testing.assert_array_equal(one.path.count, batched.path.count)
        np.testing.assert_array_equal(one.path.points, batched.path.points)
        finite = np.isfinite(one.tree.cost)
        np.testing.assert_array_equal(finite, np.isfinite(batched.tree.cost))
        np.testing.assert_allclose(one.tree.cost[finite], batched.tree.cost[finite], rtol=1e-6)
        np.testing.assert_allclose(one.checkpoint_costs, batched.checkpoint_costs, rtol=1e-6)


def test_median_cost_does_not_increase_with_iterations(many):
    cp = np.asarray(many.results.checkpoint_costs)  # (K, 3) at 100, 200, 400 iterations
    med = np.median(cp, axis=0)
    assert np.all(np.diff(med) <= 0), med
    # ...and the extra iterations do buy something: rewiring and informed sampling improve it.
    assert med[-1] < med[0]
    np.testing.assert_array_equal(cp[:, -1], many.results.cost)
    # The tree is a straight-line lower bound away from the optimum, never below it.
    assert np.all(many.results.cost >= float(np.linalg.norm(GOAL - START)))


def _random_tree(rng, n, used):
    """parent (n,) int32 and edge (n,) float32 of a random tree over the first `used` slots whose
    parents may have larger indices (as after rewiring); the other slots unused (-1, 0)."""
    parent = np.full(n, -1, np.int32)
    for i in range(1, used):
        parent[i] = rng.integers(0, i)
    perm = np.concatenate([[0], rng.permutation(np.arange(1, used)), np.arange(used, n)])
    inv = np.argsort(perm)
    parent = np.where(parent[perm] >= 0, inv[np.maximum(parent[perm], 0)], -1).astype(np.int32)
    edge = np.where(parent >= 0, rng.uniform(0.1, 1.5, n), 0.0).astype(np.float32)
    return parent, edge


def _walk(parent, edge, i) -> float:
    total = 0.0
    while parent[i] >= 0:
        total += float(edge[i])
        i = parent[i]
    return total


def test_cost_propagation_matches_walk_after_rewiring():
    # Four planners' trees; in planners 0, 2 and 3 a few nodes are "rewired" (new parent, new
    # exact cost) leaving their descendants stale, planner 1 untouched. A width of 2 makes the
    # propagation take two batches.
    rng = np.random.default_rng(0)
    k, n, used_slots = 4, 200, 150
    parents, edges, costs, truths = [], [], [], []
    for j in range(k):
        parent, edge = _random_tree(rng, n, used_slots)
        exact = np.array([_walk(parent, edge, i) if i < used_slots else np.inf for i in range(n)])
        stale = exact.copy()
        if j != 1:
            for node in rng.choice(np.arange(1, used_slots), 5, replace=False):
                # Re-hang `node` under the root: only its own cost is updated here.
                parent[node], edge[node] = 0, np.float32(rng.uniform(0.1, 1.5))
                stale[node] = edge[node]
            exact = np.array(
                [_walk(parent, edge, i) if i < used_slots else np.inf for i in range(n)]
            )
        parents.append(parent)
        edges.append(edge)
        costs.append(stale.astype(np.float32))
        truths.append(exact)
    goal_edge = np.where(rng.uniform(size=(k, n)) < 0.1, 1.0, np.inf).astype(np.float32)
    need = jnp.array([True, False, True, True])
    best0 = jnp.min(jnp.asarray(costs) + goal_edge, axis=1)
    cost, best = jax.jit(propagate_costs, static_argnums=6)(
        jnp.asarray(costs),
        jnp.asarray(edges),
        jnp.asarray(parents),
        jnp.asarray(goal_edge),
        best0,
        need,
        2,
    )
    truths = np.asarray(truths)
    np.testing.assert_allclose(np.asarray(cost), truths, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(best), np.min(truths + goal_edge, axis=1), rtol=1e-5)


def test_growth_stages_do_not_change_the_result(many):
    # The default config grows the tree in stages (201 then 401 slots); one full-size stage must
    # build the same trees: the same nodes, edges and solutions, the same positions and costs to
    # float32 rounding (two programs, which XLA may round a unit in the last place apart).
    flat = R.make_planner(dataclasses.replace(CONFIG, growth_stages=1))
    keys = jax.random.split(jax.random.key(7), K)
    ref = jax.device_get(jax.jit(flat)(CSPACE, START, GOAL, keys))
    assert stage_capacities(CONFIG.num_slots, CONFIG.growth_stages) == (201, 401)
    got, want = many.results.tree, ref.results.tree
    for name in ("parent", "valid", "goal_edge"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    for name in ("positions", "cost"):
        np.testing.assert_allclose(
            getattr(got, name), getattr(want, name), rtol=1e-6, atol=1e-6, err_msg=name
        )
    np.testing.assert_array_equal(
        many.results.first_solution_iteration, ref.results.first_solution_iteration
    )


SHARDED_SCRIPT = """
import dataclasses, jax, jax.numpy as jnp, numpy as np
from p2a_jax.planning import rrt_star as R
from p2a_jax.runtime.devices import make_mesh
from p2a_jax.world.model import inflate, make_world
assert len(jax.devices()) == 2
world = inflate(make_world([0, 0, 0, 8, 4, 3], [[3.0, 0.0, 0.0, 3.5, 3.0, 3.0]]))
cfg = R.RRTStarConfig(iterations=150)
keys = jax.random.split(jax.random.key(3), 3)  # not a multiple of 2: padded
args = (world, jnp.array([1.0, 1.0, 1.5]), jnp.array([7.0, 1.0, 1.5]), keys)
a = jax.device_get(jax.jit(R.make_planner(cfg))(*args))
b = jax.device_get(jax.jit(R.make_planner(cfg, make_mesh()))(*args))
for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
    np.testing.assert_array_equal(x, y)
assert a.results.cost.shape == (3,) and bool(np.all(a.results.solved))
print("OK")
"""


def test_planners_sharded_over_two_devices_equal_one_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run(
        [sys.executable, "-c", SHARDED_SCRIPT], env=env, capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 0 and out.stdout.strip().endswith("OK"), out.stderr[-2000:]


def test_near_radius_and_gamma_closed_form():
    # An empty 2 x 3 x 4 box: mu = 24 m^3, gamma = 1.1 (2 (4/3) 24 / (4/3 pi))^(1/3).
    box = make_world([0, 0, 0, 2, 3, 4])
    gamma = float(R.kf_gamma(box, jax.random.key(0), 1 << 12, 1.1))
    assert gamma == pytest.approx(1.1 * (2 * (4 / 3) * 24 / (4 / 3 * math.pi)) ** (1 / 3), rel=1e-6)
    assert float(R.near_radius(100, 5.0, 1.5)) == pytest.approx(
        min(5.0 * (math.log(100) / 100) ** (1 / 3), 1.5), rel=1e-6
    )
    assert float(R.near_radius(100, 50.0, 1.5)) == pytest.approx(1.5)


def test_informed_samples_lie_in_the_spheroid_and_fill_it():
    start, goal = jnp.array([1.0, 2.0, 0.5]), jnp.array([4.0, -1.0, 2.0])
    c_min = float(jnp.linalg.norm(goal - start))
    c_best = 1.3 * c_min
    x = np.asarray(R.informed_samples(jax.random.key(3), start, goal, c_best, 20000), np.float64)
    s = np.linalg.norm(x - np.asarray(start), axis=1) + np.linalg.norm(x - np.asarray(goal), axis=1)
    assert np.all(s <= c_best * (1 + 1e-5))
    # Uniform in volume: the fraction inside the half-size spheroid (same centre and axes) is 1/8.
    centre = 0.5 * (np.asarray(start) + np.asarray(goal))
    axis = (np.asarray(goal) - np.asarray(start)) / c_min
    along = (x - centre) @ axis
    across = np.linalg.norm((x - centre) - along[:, None] * axis[None, :], axis=1)
    r1, r2 = c_best / 2, math.sqrt(c_best**2 - c_min**2) / 2
    inner = (along / (r1 / 2)) ** 2 + (across / (r2 / 2)) ** 2 <= 1
    assert inner.mean() == pytest.approx(1 / 8, abs=0.01)


# ----------------------------------------------------------------------------- problems and errors


# One solver configuration for the course problems and the enclosed goal, every world padded to
# the same block count: a single compilation (the second use hits the persistent cache).
PROBLEM_CONFIG = R.RRTStarConfig(iterations=1000)
PROBLEM_PLANNERS = 4
PROBLEM_BLOCKS = 8


def _pad_blocks(world, num):
    """The same world with degenerate extra blocks far outside the boundary, so worlds with
    different block counts share one compiled planner."""
    extra = num - world.num_blocks
    far = np.asarray(world.boundary[3:]) + 100.0
    pad = np.tile(np.concatenate([far, far + 1.0]), (extra, 1))
    return make_world(world.boundary, np.concatenate([np.asarray(world.blocks), pad]))


def test_course_problems_solved_near_the_taut_optimum(course_problems):
    problems = course_problems
    assert {p.name for p in problems} == set(TAUT)
    solver = jax.jit(R.make_solver(PROBLEM_CONFIG, ShortenConfig()))
    worlds = {p.name: load_map(p.map_path) for p in problems}
    assert max(w.num_blocks for w in worlds.values()) <= PROBLEM_BLOCKS
    for p in problems:
        cspace = inflate(_pad_blocks(worlds[p.name], PROBLEM_BLOCKS))
        start, goal = jnp.asarray(p.start, jnp.float32), jnp.asarray(p.goal, jnp.float32)
        out = solver(cspace, start, goal, jax.random.split(jax.random.key(0), PROBLEM_PLANNERS))
        best = int(out.best)
        path = used(jax.tree_util.tree_map(lambda x, best=best: x[best], out.paths))
        assert bool(out.many.results.solved[best]), p.name
        np.testing.assert_array_equal(path[0], start)
        np.testing.assert_array_equal(path[-1], goal)
        reference = inflate(worlds[p.name])
        segments = zip(path[:-1], path[1:], strict=True)
        assert all(ref_segment_free(a, b, reference) for a, b in segments), p.name
        length = float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum())
        assert TAUT[p.name] * 0.999 <= length <= TAUT[p.name] * 1.02, (p.name, length)

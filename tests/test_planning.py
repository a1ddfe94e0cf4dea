"""planning.py: the host side of planning. Infeasible starts and goals are refused naming why and
how far to move them; an enclosed goal ends in PlanningFailed; `solve` keeps the shortest of its
planners' shortened paths."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p2a_jax.errors import InfeasibleProblem, PlanningFailed
from p2a_jax.planning import rrt_star as R
from p2a_jax.planning import solver as planning
from p2a_jax.world.model import inflate, make_world

# A 12 x 6 x 4 m room with two walls.
WORLD = make_world(
    [0, 0, 0, 12, 6, 4],
    [
        [3.0, 0.0, 0.0, 3.5, 4.0, 4.0],
        [7.0, 2.0, 0.0, 7.5, 6.0, 4.0],
        [5.0, 2.5, 0.0, 5.4, 3.5, 1.6],
    ],
)
START = jnp.array([1.0, 1.0, 2.0], jnp.float32)
GOAL = jnp.array([11.0, 5.0, 2.0], jnp.float32)
SMALL = R.RRTStarConfig(iterations=600)


def test_enclosed_goal_is_refused_before_sampling():
    # The goal sits in a sealed box of walls inside the room: the enclosure test proves it.
    walls = [
        [7, 1, 0, 11, 5, 0.2], [7, 1, 3.8, 11, 5, 4], [7, 1, 0, 7.2, 5, 4],
        [10.8, 1, 0, 11, 5, 4], [7, 1, 0, 11, 1.2, 4], [7, 4.8, 0, 11, 5, 4],
    ]  # fmt: skip
    world = make_world([0, 0, 0, 12, 6, 4], walls)
    with pytest.raises(InfeasibleProblem, match=r"goal \(9, 3, 2\) is enclosed"):
        planning.solve(world, [1, 3, 2], [9, 3, 2], jax.random.key(0), 2, SMALL)


@pytest.mark.parametrize(
    "spent, last, budget, more",
    [
        (40.0, 3.0, 60.0, 4000),  # 40 + 4 x 3 = 52 s: within the budget, twice the iterations
        (50.0, 3.0, 60.0, None),  # 50 + 12 = 62 s would end past it
        (1.0, 0.1, None, None),  # no time budget: one round
    ],
)
def test_a_further_round_starts_only_when_it_is_expected_to_end_within_the_budget(
    spent, last, budget, more
):
    plan_budget = planning.PlanBudget(time_budget_s=budget)
    config = R.RRTStarConfig(iterations=2000)
    assert planning._next_round_iterations(config, plan_budget, spent, last) == more


@pytest.mark.parametrize(
    "start, match",
    [
        ((0.1, 3.0, 2.0), r"start \(0.1, 3, 2\) is 0.1 m from the boundary's xmin face.*0.15 m"),
        ((1.0, 3.0, 3.9), r"start .* is 0.1 m from the boundary's zmax face.*0.25 m in z"),
        ((13.0, 3.0, 2.0), r"start .* is outside the boundary in x"),
        ((3.0, 2.0, 2.0), r"start .* into block 0 .*move it more than 0.15 m in -x"),
        ((3.6, 2.0, 2.0), r"start .* into block 0 .*move it more than 0.05 m in \+x"),
    ],
)
def test_infeasible_start_names_why(start, match):
    with pytest.raises(InfeasibleProblem, match=match):
        planning.check_endpoints(WORLD, start, GOAL)


def test_infeasible_goal_and_feasible_pair():
    with pytest.raises(InfeasibleProblem, match=r"^goal .* into block 1"):
        planning.check_endpoints(WORLD, START, (7.2, 4.0, 2.0))
    planning.check_endpoints(WORLD, START, GOAL)  # both free: no exception


@pytest.fixture(scope="module")
def solution():
    """Three planners on the room, solved once for the tests below (one compile)."""
    return planning.solve(WORLD, START, GOAL, jax.random.key(1), 3, SMALL)


def test_solve_keeps_the_shortest_shortened_path(solution):
    sol = solution
    costs = np.asarray(sol.output.costs)
    assert sol.planner == int(np.argmin(costs)) and sol.cost == pytest.approx(costs.min())
    np.testing.assert_allclose(sol.path[0], START)
    np.testing.assert_allclose(sol.path[-1], GOAL)
    length = float(np.linalg.norm(np.diff(sol.path, axis=0), axis=1).sum())
    assert length == pytest.approx(sol.cost, rel=1e-5)
    assert sol.raw_cost >= sol.cost - 1e-4 and sol.solved_planners >= 1


def _length(points, count) -> float:
    """m, the polyline through the first `count` points (the oracle for a path's cost)."""
    p = np.asarray(points, np.float64)[: int(count)]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def test_solution_reports_every_planners_raw_and_shortened_cost(solution):
    sol = solution
    results = sol.output.many.results
    solved = np.asarray(results.solved)
    assert sol.raw_costs.shape == sol.costs.shape == (3,)
    assert sol.raw_costs.dtype == sol.costs.dtype == np.float64
    np.testing.assert_array_equal(np.isfinite(sol.raw_costs), solved)
    np.testing.assert_array_equal(np.isfinite(sol.costs), solved)
    for k in np.flatnonzero(solved):
        raw = _length(results.path.points[k], results.path.count[k])
        short = _length(sol.output.paths.points[k], sol.output.paths.count[k])
        assert sol.raw_costs[k] == pytest.approx(raw, rel=1e-5)
        assert sol.costs[k] == pytest.approx(short, rel=1e-5)
        # Shortening never lengthens a path.
        assert sol.costs[k] <= sol.raw_costs[k] + 1e-4
    assert sol.raw_cost == pytest.approx(sol.raw_costs[sol.planner])
    # `paths` lists the solved planners' shortened paths, shortest first.
    assert len(sol.paths) == int(solved.sum())
    lengths = [_length(p, len(p)) for p in sol.paths]
    np.testing.assert_allclose(lengths, np.sort(sol.costs[solved]), rtol=1e-5)


# ----------------------------------------------------------------------------- PlanBudget


def test_iterations_scale_with_the_free_volume():
    """Edges of at most eta (connect=False): one iteration per eta^3 of free space, rounded up to a
    bucket; a small map keeps the configured count; scale_to_map=False keeps it anywhere."""
    config = R.RRTStarConfig(iterations=500, eta=1.5, connect=False)
    big = make_world([0, 0, 0, 60, 60, 8], [])
    cspace = inflate(big)  # 59.7 x 59.7 x 7.5 m, all free
    wanted = 59.7 * 59.7 * 7.5 / 1.5**3
    n = planning.scaled_iterations(config, cspace, planning.PlanBudget())
    assert wanted <= n <= 1.34 * wanted * 1.01  # the bucket wastes at most a third
    assert n == planning.broadphase.bucket(n)
    twice = planning.scaled_iterations(config, cspace, planning.PlanBudget(nodes_per_cell=2.0))
    assert twice >= 2 * wanted * 0.99
    assert planning.scaled_iterations(config, inflate(WORLD), planning.PlanBudget()) == 500
    off = planning.PlanBudget(scale_to_map=False)
    assert planning.scaled_iterations(config, cspace, off) == 500
    capped = planning.PlanBudget(max_iterations=4096)
    assert planning.scaled_iterations(config, cspace, capped) == 4096


def test_connecting_planners_scale_with_the_blocks_up_to_the_volume():
    """With connect: nodes_per_block x the real block count, capped by the volume's count."""
    config = R.RRTStarConfig(iterations=500, eta=1.5)
    cspace = inflate(make_world([0, 0, 0, 60, 60, 8], []))
    volume = 59.7 * 59.7 * 7.5 / 1.5**3
    budget = planning.PlanBudget(nodes_per_block=8.0)
    assert planning.scaled_iterations(config, cspace, budget, blocks=0) == 500
    assert planning.scaled_iterations(config, cspace, budget, blocks=50) == 500  # 400 wanted
    n = planning.scaled_iterations(config, cspace, budget, blocks=300)  # 2400 wanted
    assert n == planning.broadphase.bucket(2400) and 2400 <= n < volume
    assert (
        volume <= planning.scaled_iterations(config, cspace, budget, blocks=10_000) <= 1.34 * volume
    )


def test_rounds_double_the_iterations_until_solved():
    """Too few iterations fail in one round without a time budget; with one, later rounds with
    doubled iterations and fresh keys find the path, and the Solution says how."""
    tiny = R.RRTStarConfig(iterations=8)
    one = planning.PlanBudget(scale_to_map=False)
    with pytest.raises(PlanningFailed, match="8 iterations"):
        planning.solve(WORLD, START, GOAL, jax.random.key(0), 2, tiny, plan_budget=one)
    budget = planning.PlanBudget(scale_to_map=False, time_budget_s=600.0)
    sol = planning.solve(WORLD, START, GOAL, jax.random.key(0), 2, tiny, plan_budget=budget)
    assert sol.rounds > 1 and sol.iterations == 8 * 2 ** (sol.rounds - 1)
    assert np.isfinite(sol.cost) and sol.wall_time_s >= sol.planning_time_s


def test_maps_of_similar_block_counts_share_one_compiled_planner():
    """20 and 30 blocks pad to one bucket: the second solve compiles nothing."""
    from p2a_jax.runtime import walltime

    rng = np.random.default_rng(0)

    def forest(n):
        xy = rng.uniform(2.0, 10.0, (n, 2))
        return make_world(
            [0, 0, 0, 12, 6, 4],
            np.column_stack(
                [
                    xy[:, 0],
                    xy[:, 1] % 5,
                    np.zeros(n),
                    xy[:, 0] + 0.1,
                    xy[:, 1] % 5 + 0.1,
                    np.full(n, 0.5),
                ]
            ),
        )

    a, b = forest(20), forest(30)
    planning.solve(a, START, GOAL, jax.random.key(0), 2, SMALL)
    before = walltime.compile_count()
    sol = planning.solve(b, START, GOAL, jax.random.key(0), 2, SMALL)
    assert walltime.compile_count() == before and sol.compile_time_s == 0.0


def test_planners_are_split_over_devices_only_from_shard_planners_on(monkeypatch):
    """Fewer planners than SHARD_PLANNERS stay on one device (their program is kept on disk);
    from SHARD_PLANNERS on, with several devices, they are split over a mesh."""
    mesh = object()
    monkeypatch.setattr(planning, "make_mesh", lambda: mesh)
    monkeypatch.setattr(planning.jax, "devices", lambda: ["cpu:0", "cpu:1"])
    assert planning._planner_mesh(planning.SHARD_PLANNERS - 1) is None
    assert planning._planner_mesh(planning.SHARD_PLANNERS) is mesh
    monkeypatch.setattr(planning.jax, "devices", lambda: ["cpu:0"])
    assert planning._planner_mesh(64) is None

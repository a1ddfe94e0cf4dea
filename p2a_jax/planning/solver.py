"""Planning for the robot cuboid, host side: validate the problem, run K RRT* planners and the
shortening (rrt_star.make_planner and make_shortener, the pure core, compiled as two programs so
their compilations never hold memory at once), keep the shortest path.

`solve` checks the start and goal (`endpoints.check_endpoints`: the reason and the fix in one
line), gives the planners as many iterations as the map's free volume asks for and, when a time
budget is given, further rounds until one finds a path (`PlanBudget`), checks the request's size
against the machine (resources.check_planning), splits the planners over every device when there
are several, pads the block list to a shape bucket (maps of similar size share one compiled
planner), times compilation apart from planning, and raises PlanningFailed when no round found a
path.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import NamedTuple

import jax
import numpy as np

from p2a_jax.errors import InfeasibleProblem, PlanningFailed
from p2a_jax.planning.enclosure import enclosure
from p2a_jax.planning.endpoints import (
    SAME_POINT,
    check_endpoints,
    format_point,
    planner_ends,
    with_ends,
)
from p2a_jax.planning.rrt_star import RRTStarConfig, make_planner, make_shortener
from p2a_jax.planning.rrt_tree import Solved, Tree
from p2a_jax.planning.shorten import ShortenConfig
from p2a_jax.runtime import host, keys, resources
from p2a_jax.runtime.devices import make_mesh
from p2a_jax.runtime.walltime import compile_cached, run_timed
from p2a_jax.world import broadphase, geometry
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, World, pad_blocks, pow2_bucket

__all__ = [
    "SAME_POINT",
    "SHARD_PLANNERS",
    "PlanBudget",
    "Solution",
    "check_endpoints",
    "scaled_iterations",
    "solve",
]

#: Planners from which `solve` splits them over the devices (when there are several). Fewer plan
#: about as fast on one device (the default 8 x 2000 iterations on the forest: 0.59 s against
#: 0.5-0.75 s over 2 CPU devices), and a one-device planner's traced program is kept on disk
#: (trace_cache keeps single-device programs only), which saves the sharded one's tracing
#: (about 2 s) in every process.
SHARD_PLANNERS = 16


def _planner_mesh(planners: int):
    """All devices when there are several and at least SHARD_PLANNERS planners, else None (one
    device)."""
    return make_mesh() if planners >= SHARD_PLANNERS and len(jax.devices()) > 1 else None


#: One planner and one shortener function per configuration, so repeated `solve` calls (several
#: problems, margin retries) reuse their compiled executables instead of tracing fresh closures.
_shared_planner = functools.lru_cache(maxsize=16)(make_planner)
_shared_shortener = functools.lru_cache(maxsize=16)(make_shortener)


@dataclasses.dataclass(frozen=True)
class PlanBudget:
    """How much planning a problem gets beyond the RRTStarConfig it comes with.

    A tree whose edges are at most eta long needs about one node per eta^3 of free space to reach
    across it, so a fixed iteration count that suits a 20 x 5 x 6 m course map cannot cross a
    60 x 60 x 8 m room. A planner that `connect`s crosses open space in single edges: its nodes go
    to getting around the obstacles, a few per block. With `scale_to_map` the iterations grow to
    `nodes_per_cell` x the free volume / eta^3, with `connect` at most `nodes_per_block` x the
    blocks (rounded up to a shape bucket, so similar maps share one compiled planner); small maps
    keep the configured count. When the first round finds no path and time is left, further
    rounds run with twice the iterations and fresh planners.

    Attributes:
      scale_to_map: raise the iterations to what the map asks for.
      nodes_per_cell: iterations per eta^3 of free configuration space.
      nodes_per_block: with `connect`, iterations per block, the cap on the volume's count (24:
        the 2000-pillar room and the forest's 79 blocks keep their volume's 6144 and 1024, a map
        of a few walls the configured count).
      time_budget_s: s, planning wall time (compilation not counted) that no further round may
        be expected to run past (a round of twice the iterations is taken to run ROUND_GROWTH
        times as long as the one before); None: one round.
      max_iterations: the most iterations per planner any round gets.
    """

    scale_to_map: bool = True
    nodes_per_cell: float = 1.0
    nodes_per_block: float = 24.0
    time_budget_s: float | None = None
    max_iterations: int = 1 << 15


#: Monte Carlo samples of the free-volume estimate behind the scaled iterations (+-0.4%).
_VOLUME_SAMPLES = 1 << 14


def scaled_iterations(
    config: RRTStarConfig, cspace: World, plan_budget: PlanBudget, blocks: int | None = None
) -> int:
    """The iterations per planner for this configuration space (see PlanBudget); `blocks`: the
    map's real block count (cspace's may be padded), None: cspace's. Host side."""
    if not plan_budget.scale_to_map:
        return config.iterations
    fraction = geometry.free_volume_fraction(cspace, keys.seeded(0), num_samples=_VOLUME_SAMPLES)
    free = float(fraction)
    bounds = np.asarray(cspace.boundary)  # one read, no slicing program
    size = np.maximum(bounds[3:] - bounds[:3], 0.0)
    wanted = plan_budget.nodes_per_cell * free * float(np.prod(size)) / config.eta**3
    if config.connect:
        blocks = cspace.num_blocks if blocks is None else blocks
        wanted = min(wanted, plan_budget.nodes_per_block * blocks)
    if wanted <= config.iterations:
        return config.iterations
    return min(
        broadphase.bucket(math.ceil(wanted)), max(plan_budget.max_iterations, config.iterations)
    )


def _with_iterations(config: RRTStarConfig, iterations: int) -> RRTStarConfig:
    grow = iterations / config.iterations
    capacity = None if config.capacity is None else math.ceil(config.capacity * grow)
    return dataclasses.replace(config, iterations=iterations, capacity=capacity)


@dataclasses.dataclass(frozen=True)
class Solution:
    """What `solve` returns: host-side numpy arrays and wall times.

    Attributes:
      path: (P, 3) m, the shortened path, start first, goal last.
      cost: m, its length.
      raw_path: (R, 3) m, the best planner's RRT* path before shortening.
      raw_cost: m, its length.
      planner: index of the planner whose path was kept.
      planning_time_s: s, all planners plus shortening, excluding compilation.
      compile_time_s: s, one-time compilation (near 0 with a warm persistent cache).
      solved_planners: how many of the K planners found a path.
      first_solution_iteration: iterations the kept planner needed for its first solution.
      tree: the kept planner's Tree (numpy arrays).
      output: the raw device output (Solved), for further analysis.
      costs: (K,) m, every planner's shortened path length (inf where unsolved); costs[k] is
        planner k's, the planner that split(key, K)[k] drove.
      raw_costs: (K,) m, every planner's RRT* path length before shortening (inf where
        unsolved), indexed as `costs`; raw_costs >= costs where solved.
      paths: [(P_k, 3)] m, every solved planner's shortened path, shortest first.
      iterations: iterations per planner of the round that found the path (PlanBudget).
      rounds: rounds run (1 unless the first found no path and a time budget allowed more).
      wall_time_s: s, all of `solve`: inflation, the broad phase, every round, compilation.
    """

    path: np.ndarray
    cost: float
    raw_path: np.ndarray
    raw_cost: float
    planner: int
    planning_time_s: float
    compile_time_s: float
    solved_planners: int
    first_solution_iteration: int
    tree: Tree
    output: Solved
    costs: np.ndarray
    raw_costs: np.ndarray
    paths: list[np.ndarray]
    iterations: int
    rounds: int
    wall_time_s: float


def _used(path_points, count) -> np.ndarray:
    return np.asarray(path_points)[: int(count)].astype(np.float64)


def _configuration_space(
    world: World, half_extents, margin: float, config: RRTStarConfig, clearance: float
) -> World:
    """The configuration space the planners and the shortening share: `world` with its blocks
    padded to a power of two (at least 8), inflated by half_extents + margin, with a broad phase
    on large maps."""
    # A broad phase on large maps (none below broadphase.MIN_BLOCKS blocks: course maps compile
    # and run as before): cells >= 1.05 x the planner's reach keep every choose-parent and rewire
    # edge in one grid row (a longer `connect` edge is cut into pieces), and its reach covers the
    # shortening's clearance world.
    # Blocks padded to a power of two (at least 8): one compiled planner per bucket, e.g. two for
    # any number of forests of 20-40 blocks. Whether a grid pays is the real count's question.
    padded = pad_blocks(world, pow2_bucket(world.num_blocks, 8))
    few = world.num_blocks < broadphase.MIN_BLOCKS
    return broadphase.inflate(
        padded,
        half_extents,
        margin,
        min_cell=1.05 * config.reach,
        extra_reach=clearance,
        min_blocks=padded.num_blocks + 1 if few else broadphase.MIN_BLOCKS,
    )


def _round_keys(key, round_: int, planners: int) -> jax.Array:
    """(planners,) keys of round `round_` (1-based): split(key) in the first round, split(fold_in(
    key, round_ - 1)) in later ones."""
    round_key = key if round_ == 1 else keys.fold_in(key, round_ - 1)
    return keys.split(round_key, planners)


def _run_planners(cspace: World, start, goal, planner_keys, config: RRTStarConfig):
    """One round's planners, compiled (or fetched from the cache) and run.

    Returns:
      (ManyResult, compile_s, run_s).
    """
    mesh = _planner_mesh(planner_keys.shape[0])
    planner = _shared_planner(config, mesh)
    # A program over several devices is not kept on disk (trace_cache keeps single-device
    # programs): the sharded planner is traced in each process.
    compiled, compile_s = compile_cached(
        planner,
        cspace,
        start,
        goal,
        planner_keys,
        label="planner",
        static=config if mesh is None else None,
    )
    many, run_s = run_timed(compiled, cspace, start, goal, planner_keys)
    return many, compile_s, run_s


def _run_shortener(cspace: World, many, shorten_config: ShortenConfig):
    """Every planner's path shortened, compiled (or fetched from the cache) and run.

    Returns:
      (Solved, compile_s, run_s).
    """
    shortener = _shared_shortener(shorten_config)
    compiled, compile_s = compile_cached(
        shortener, cspace, many, label="shortener", static=shorten_config
    )
    out, run_s = run_timed(compiled, cspace, many)
    return out, compile_s, run_s


#: How much longer than the round before a round of twice the iterations is taken to run: each
#: iteration's near-neighbour search grows with the tree, so the work grows about as its square.
ROUND_GROWTH = 4.0


def _next_round_iterations(
    config: RRTStarConfig, plan_budget: PlanBudget, spent: float, last_round: float
):
    """The iterations per planner of a further round after one that found no path, or None when
    the budget allows none: no time budget, no more iterations allowed, or a round of twice the
    iterations (expected to run ROUND_GROWTH x `last_round` s) would end past the budget, `spent`
    s of it gone (compilation not counted: the budget is the planning's)."""
    more = min(2 * config.iterations, plan_budget.max_iterations)
    budget = plan_budget.time_budget_s
    if budget is None or more <= config.iterations:
        return None
    if spent + ROUND_GROWTH * last_round > budget:
        return None
    return more


def _no_path(
    start, goal, planners: int, config: RRTStarConfig, plan_budget, rounds: int, elapsed: float
) -> PlanningFailed:
    """The error when no round found a path: what was tried and what to change."""
    spent = (
        ""
        if plan_budget.time_budget_s is None
        else (f" ({rounds} round(s), {elapsed:.1f} s of a {plan_budget.time_budget_s:g} s budget)")
    )
    return PlanningFailed(
        f"no path from {format_point(start)} to {format_point(goal)} within {planners} "
        f"planners x {config.iterations} iterations{spent}; give more iterations, "
        "planners or time (--time-budget), or a smaller margin (or check that the goal "
        "is not enclosed)"
    )


class _Found(NamedTuple):
    """The round that found a path: its shortened output, which planners solved ((K,) bool),
    its iterations per planner, the rounds run, and the seconds spent compiling and running."""

    out: Solved
    solved: np.ndarray
    iterations: int
    rounds: int
    compile_s: float
    run_s: float


def _plan_rounds(
    cspace: World,
    start,
    goal,
    key,
    planners: int,
    config: RRTStarConfig,
    shorten_config: ShortenConfig,
    plan_budget: PlanBudget,
    began: float,
) -> _Found:
    """Rounds of planners (fresh keys, twice the iterations each time) until one finds a path,
    whose paths are then shortened; raises PlanningFailed when the budget ends first."""
    compile_s = run_s = 0.0
    for round_ in range(1, 64):
        resources.check_planning(planners, config.num_slots - 1)
        planner_keys = _round_keys(key, round_, planners)
        many, c, r = _run_planners(cspace, start, goal, planner_keys, config)
        compile_s, run_s = compile_s + c, run_s + r
        solved = np.asarray(many.results.solved)
        if solved.any():
            out, c, r = _run_shortener(cspace, many, shorten_config)
            return _Found(out, solved, config.iterations, round_, compile_s + c, run_s + r)
        elapsed = time.perf_counter() - began
        more = _next_round_iterations(config, plan_budget, elapsed - compile_s, r)
        if more is None:
            raise _no_path(start, goal, planners, config, plan_budget, round_, elapsed)
        config = _with_iterations(config, more)
    raise _no_path(start, goal, planners, config, plan_budget, round_, elapsed)


def _solution(found: _Found, began: float) -> Solution:
    """The Solution of the round that found a path (host-side numpy arrays)."""
    out, solved = found.out, found.solved
    results = out.many.results
    best = int(out.best)
    costs = np.asarray(out.costs, np.float64)
    order = [int(k) for k in np.argsort(costs, kind="stable") if np.isfinite(costs[k])]
    pick = jax.tree_util.tree_map(lambda x: np.asarray(x)[best], results)
    # Read once, sliced in numpy: no slicing programs.
    points, counts = np.asarray(out.paths.points), np.asarray(out.paths.count)
    return Solution(
        path=_used(points[best], counts[best]),
        cost=float(costs[best]),
        raw_path=_used(pick.path.points, pick.path.count),
        raw_cost=float(pick.cost),
        planner=best,
        planning_time_s=found.run_s,
        compile_time_s=found.compile_s,
        solved_planners=int(solved.sum()),
        first_solution_iteration=int(pick.first_solution_iteration),
        tree=pick.tree,
        output=out,
        costs=costs,
        # The planner's cost is already inf when unsolved; the mask says so without relying on it.
        raw_costs=np.where(solved, np.asarray(results.cost, np.float64), np.inf),
        paths=[_used(points[k], counts[k]) for k in order],
        iterations=found.iterations,
        rounds=found.rounds,
        wall_time_s=time.perf_counter() - began,
    )


def _refuse_enclosed(world: World, start, goal, margin: float, half_extents) -> None:
    """Raise when enclosure.enclosure proves no path joins start and goal at `margin`:
    InfeasibleProblem when even margin 0 is closed off, else PlanningFailed (a smaller margin
    may open it)."""
    closed = enclosure(world, start, goal, margin, half_extents)
    if closed is None:
        return
    if margin > 0:
        at_zero = enclosure(world, start, goal, 0.0, half_extents)
        if at_zero is None:
            raise PlanningFailed(closed.message() + " (a smaller --margin may open it)")
        closed = at_zero
    raise InfeasibleProblem(closed.message())


def solve(
    world: World,
    start,
    goal,
    key,
    planners: int = 8,
    config: RRTStarConfig = RRTStarConfig(),
    shorten_config: ShortenConfig = ShortenConfig(),
    half_extents=ROBOT_HALF_EXTENTS,
    margin: float = 0.0,
    plan_budget: PlanBudget = PlanBudget(),
) -> Solution:
    """Plan for the robot cuboid: validate, run `planners` RRT* planners, shorten, keep the best.

    A start or goal that the robot fits at but that is closer to a block than `margin` is left by
    a short straight approach (endpoints.planner_ends: 90% of its own room kept), the planners
    run between the approach points at `margin`, and the returned paths start and end at the real
    start and goal (endpoints.with_ends).

    Host side, not jit-able: it validates the input and raises, and times compilation apart from
    planning (`rrt_star.make_solver` is the pure, jit-able core).

    Args:
      world: the obstacle world (inflated here by half_extents + margin).
      start, goal: (3,) m, world frame.
      key: PRNG key; in the first round planner k uses split(key, planners)[k], in round r > 1
        split(fold_in(key, r - 1), planners)[k].
      config: the planners' settings; `plan_budget` may raise their iterations.
      plan_budget: iterations scaled to the map and further rounds (PlanBudget).

    Before any sampling, enclosure.enclosure tests whether free space joins the two at all (a
    proof when it says no, in milliseconds on the course maps).

    Raises:
      InfeasibleProblem: start or goal not in free space for the robot, or closer to a block
        than the margin with no approach point.
      PlanningFailed: the start or goal is enclosed at this margin (its message names it and
        the region), or no round found a path within the budget.
    """
    check_endpoints(world, start, goal, half_extents)
    began = time.perf_counter()
    # A start or goal already free at the margin (e.g. the mission's own approach points) is
    # planned from as it is.
    ends = planner_ends(world, start, goal, margin, half_extents)
    a, b = (start, goal) if ends is None else ends
    _refuse_enclosed(world, a, b, margin, half_extents)
    cspace = _configuration_space(world, half_extents, margin, config, shorten_config.clearance)
    iterations = scaled_iterations(config, cspace, plan_budget, world.num_blocks)
    config = _with_iterations(config, iterations)
    found = _plan_rounds(
        cspace,
        host.device_array(a),
        host.device_array(b),
        key,
        planners,
        config,
        shorten_config,
        plan_budget,
        began,
    )
    solution = _solution(found, began)
    return solution if ends is None else with_ends(solution, start, goal)

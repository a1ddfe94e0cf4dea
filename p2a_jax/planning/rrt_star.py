"""Batched RRT* in R^3 with informed sampling; `make_solver` adds path shortening (`shorten`).

The planner is the report's (course_stack.md) with one change of steering: RRT* with L2 edge cost,
steps of `eta` (1.5 m), near radius min(gamma (log n / n)^(1/3), cap), choose-parent and rewire,
and exact segment checks (`geometry.segments_free`, no sampling along edges). By default
(`connect`) a sample whose segment from its nearest node is free is joined whole, however long,
and the near radius is capped at `rewire_reach` x eta; `connect=False` is the report's planner
(every edge at most eta, cap eta). Everything runs in one compiled loop over a
fixed-capacity tree (masks, no ragged arrays), so `plan_many` runs many planners at once.

Conventions: every `world` argument is a configuration space (`world.inflate(...)`): the planner
treats the robot as a point there. Positions are (.., 3) m, world frame, z up. Costs are path
lengths in m; `inf` means "no path".

Pipeline (its pure core `make_solver` = `make_planner` then `make_shortener`; `planning.solve` is
the host side that validates, times and raises): plan_many (K seeds) -> greedy shortcut of every
planner's path -> the taut-path optimiser on the shortest few (`shorten.shorten_many`) -> keep the
shortest.

This module holds the configuration, the batch loop and the factories; the algorithm's parts
live beside it, each a pure function of the static settings and the traced arrays it needs:

    rrt_geometry  near radius, gamma, the informed hyperspheroid
    rrt_setup     PlannerStatic (derived from RRTStarConfig once) and the shared Problem
    rrt_tree      the pytrees (Tree, PlanResult, ManyResult, Solved), the loop state, extraction
    rrt_extend    one planner's iteration: draws, propose, near_in_ball, extend, record
    rrt_costs     cost propagation after rewires

One iteration of the batch is the straight line `_step`: `propose` (sample, nearest, steer, near
ball) -> `near_in_ball` -> `extend` (choose parent, add, rewire) -> `propagate` (re-sum the
rewired subtrees' costs) -> `record`; `_run_stage` loops it over one growth stage and `_plan_local`
over the stages.

After every rewire `cost[i]` equals the length of i's parent chain: costs are re-summed from the
parent pointers (sweeps of cost[i] = cost[parent[i]] + edge[i] over the planners whose rewired
nodes have children; a rewired leaf's new cost is already exact), so a cost change reaches every
descendant in the same iteration.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from p2a_jax.planning.rrt_costs import propagate
from p2a_jax.planning.rrt_extend import draws, extend, near_in_ball, propose, record
from p2a_jax.planning.rrt_geometry import informed_samples, kf_gamma, near_radius
from p2a_jax.planning.rrt_setup import (
    RNG_CHUNK,
    PlannerStatic,
    Problem,
    make_problem,
    stage_capacities,
)
from p2a_jax.planning.rrt_tree import (
    LoopState,
    ManyResult,
    PlanResult,
    Solved,
    Tree,
    at_straight_line,
    extract_path,
    finish,
    grow_slots,
    init_state,
)
from p2a_jax.planning.shorten import ShortenConfig, path_length, shorten_many
from p2a_jax.world.model import World

__all__ = [
    "ManyResult",
    "PlanResult",
    "RRTStarConfig",
    "Solved",
    "Tree",
    "extract_path",
    "informed_samples",
    "kf_gamma",
    "make_planner",
    "make_shortener",
    "make_solver",
    "near_radius",
    "plan",
    "plan_many",
]


# ----------------------------------------------------------------------------- configuration


@dataclasses.dataclass(frozen=True)
class RRTStarConfig:
    """Static settings of one RRT* planner (hashable: changing one recompiles).

    Attributes:
      iterations: sampling iterations per planner.
      capacity: tree slots (nodes incl. the start); None means iterations + 1 (never full).
      eta: m, the steering step; with `connect` False also the longest edge and the cap on the
        near radius (the report's RRT*).
      connect: steer the whole way to the sample (and join the start to the goal) when that
        segment is free, however long, a step of eta towards it otherwise; a sample so reached
        takes its K nearest nodes as the near set, and the near radius is capped at
        `rewire_reach` x eta. On a large open map a tree then crosses the space in a few edges
        instead of one per eta, and rewiring straightens it over several metres.
      rewire_reach: with `connect`, the cap on the near radius (and on every choose-parent and
        rewire edge of a sample not reached directly), in units of eta.
      gamma: m, near-radius constant; None means `rewire_factor` times the Karaman-Frazzoli bound
        (2 (1 + 1/d) mu(X_free) / zeta_d)^(1/d), with mu(X_free) estimated by Monte Carlo on the
        configuration space (`volume_samples` points).
      rewire_factor: > 1, margin over the bound (OMPL's default 1.1).
      goal_bias: probability of sampling the goal itself.
      max_neighbours: K, the most near nodes considered for choose-parent and rewire (the K nearest
        within the radius).
      informed: once a solution exists, sample the prolate hyperspheroid of points that could
        improve it (Gammell et al. 2014) whenever it is smaller than the boundary box.
      sample_attempts: candidates drawn per iteration to find a free sample (rejection); an
        iteration whose candidates are all in collision adds nothing.
      checkpoints: iteration counts (1-based) at which the best cost is recorded.
      stop_when_solved: end the loop as soon as any planner of the batch has a solution (to time
        the first solution).
      volume_samples: Monte Carlo samples for mu(X_free) when gamma is None.
      growth_stages: the tree arrays grow in up to this many doubling stages (none under 128
        slots), so early iterations scan only the slots in reach; each stage compiles its own copy
        of the loop body. 1 allocates every slot from the start. The result is the same.
    """

    iterations: int = 500
    capacity: int | None = None
    eta: float = 1.5
    connect: bool = True
    rewire_reach: float = 4.0
    gamma: float | None = None
    rewire_factor: float = 1.1
    goal_bias: float = 0.05
    max_neighbours: int = 16
    informed: bool = True
    sample_attempts: int = 8
    checkpoints: tuple[int, ...] = ()
    stop_when_solved: bool = False
    volume_samples: int = 1 << 14
    growth_stages: int = 4

    @property
    def reach(self) -> float:
        """m, the near radius's cap: the longest choose-parent or rewire edge of a sample not
        reached directly."""
        return float(self.eta) * (self.rewire_reach if self.connect else 1.0)

    @property
    def num_slots(self) -> int:
        return self.iterations + 1 if self.capacity is None else self.capacity


def _static(config: RRTStarConfig) -> PlannerStatic:
    """The static settings every stage of `config`'s planner is specialised on."""
    n_slots = config.num_slots
    return PlannerStatic(
        n_slots=n_slots,
        capacities=stage_capacities(n_slots, config.growth_stages),
        k_near=min(config.max_neighbours, n_slots),
        index_bits=max(1, (n_slots - 1).bit_length()),
        attempts=config.sample_attempts,
        goal_bias=config.goal_bias,
        informed=config.informed,
        eta=float(config.eta),
        connect=config.connect,
        reach=config.reach,
        checkpoints=tuple(config.checkpoints or (config.iterations,)),
        iterations=config.iterations,
        stop_when_solved=config.stop_when_solved,
        gamma=config.gamma,
        volume_samples=config.volume_samples,
        rewire_factor=config.rewire_factor,
    )


# ----------------------------------------------------------------------------- the batch loop
# The state carries a leading (K,) planner axis from here on.


def _step(st: PlannerStatic, prob: Problem, width: int, i, s: LoopState, u) -> LoopState:
    """Iteration i of every planner; u: (K, attempts * 3 + 1) their draws."""
    p = jax.vmap(functools.partial(propose, st), in_axes=(None, 0, 0))(prob, u, s)
    near, near_ok = jax.vmap(functools.partial(near_in_ball, st))(p)
    s, need = jax.vmap(functools.partial(extend, st), in_axes=(None, 0, 0, 0, 0))(
        prob, s, p, near, near_ok
    )
    s = propagate(s, need, width)
    return jax.vmap(functools.partial(record, st), in_axes=(None, 0))(i, s)


def _running(st: PlannerStatic, prob: Problem, i, s: LoopState, stop) -> jax.Array:
    """Whether the batch goes on: iterations left, no planner solved (`stop_when_solved`), and
    not every planner holding the straight line (nothing can be shorter)."""
    more = (i < stop) & ~jnp.all(at_straight_line(s.best_cost, prob))
    if st.stop_when_solved:
        more &= ~jnp.any(jnp.isfinite(s.best_cost))
    return more


def _run_stage(st: PlannerStatic, prob: Problem, width: int, i, s: LoopState, stop: int):
    """Iterations i .. stop - 1; the random draws come RNG_CHUNK iterations at a time (one batched
    threefry call instead of one small one per iteration). Returns (iterations run, state)."""

    def chunk(carry):
        i0, s = carry
        u = jax.vmap(functools.partial(draws, st), in_axes=(0, None))(s.key, i0)  # (K, CHUNK, .)
        end = jnp.minimum(i0 + RNG_CHUNK, stop)
        return jax.lax.while_loop(
            lambda c: _running(st, prob, c[0], c[1], end),
            lambda c: (c[0] + 1, _step(st, prob, width, c[0], c[1], u[:, c[0] - i0])),
            (i0, s),
        )

    return jax.lax.while_loop(lambda c: _running(st, prob, c[0], c[1], stop), chunk, (i, s))


def _plan_local(st: PlannerStatic, world: World, start, goal, keys) -> PlanResult:
    """K planners (keys (K,)) on this device: the stages' loops in turn, then the results."""
    prob = make_problem(st, world, start, goal)
    # Cost propagation gathers the planners that need it a quarter of the batch at a time.
    width = max(1, -(-keys.shape[0] // 4))
    state = jax.vmap(functools.partial(init_state, st, st.capacities[0]), in_axes=(None, 0))(
        prob, keys
    )
    i = jnp.int32(0)
    for n in st.capacities:
        # Iteration i adds node i + 1 at most, so a stage of n slots serves i < n - 1.
        stop = st.iterations if n == st.n_slots else min(n - 1, st.iterations)
        i, state = _run_stage(st, prob, width, i, grow_slots(state, prob.start, n), stop)
    return jax.vmap(functools.partial(finish, st), in_axes=(None, 0, None))(prob, state, i)


def _plan_sharded(plan_local, mesh, world: World, start, goal, keys) -> PlanResult:
    """`plan_local` with the K planners split over the mesh's devices (padded to a multiple of
    their number); each device's loop carries only its own planners: no collectives inside."""
    num, devices = keys.shape[0], mesh.devices.size
    padded = jnp.concatenate([keys, keys[: (-num) % devices]])
    spec = jax.sharding.PartitionSpec(mesh.axis_names[0])
    replicated = jax.sharding.PartitionSpec()
    results = jax.shard_map(
        plan_local,
        mesh=mesh,
        in_specs=(replicated, replicated, replicated, spec),
        out_specs=spec,
        check_vma=False,
    )(world, start, goal, padded)
    return jax.tree_util.tree_map(lambda x: x[:num], results)


def _plan_many(plan_batch, world: World, start, goal, keys) -> ManyResult:
    results = plan_batch(world, start, goal, keys)
    best = jnp.argmin(results.cost).astype(jnp.int32)
    return ManyResult(results, best, results.cost[best])


def make_planner(config: RRTStarConfig, mesh=None):
    """Build the RRT* planner for `config`.

    Args:
      config: the static settings.
      mesh: optional one-axis mesh (`devices.make_mesh`): the K planners are split over its
        devices (padded to a multiple of their number), each device running its share's loop on
        its own core. Planner k's result is the same either way, except that `stop_when_solved`
        then stops each device's loop at its own first solution.

    Returns:
      plan_many(world, start, goal, keys) -> ManyResult, pure: K planners (one per key, keys (K,))
      advanced together in one compiled loop. world: the configuration space; start, goal: (3,) m,
      assumed free (`check_endpoints` says why not). Works under jit, and under vmap without a
      mesh.

    The loop runs over the batch rather than vmapping a loop per planner, so the iteration count is
    shared and the batch-level decisions are taken once per iteration:
      - the tree arrays grow in stages (`config.growth_stages`, doubling): iteration i only scans
        the slots a tree of i + 2 nodes can use;
      - cost propagation runs only for the planners whose rewired nodes have children.
    The result does not depend on the stages (tests compare them).
    """
    plan_batch = functools.partial(_plan_local, _static(config))
    if mesh is not None and mesh.devices.size > 1:
        plan_batch = functools.partial(_plan_sharded, plan_batch, mesh)
    return functools.partial(_plan_many, plan_batch)


def plan(world: World, start, goal, key, config: RRTStarConfig = RRTStarConfig()) -> PlanResult:
    """One RRT* planner (`plan_many` with a single key). Works under jit and vmap (the config is
    static).

    Args:
      world: the configuration space (`world.inflate(...)`).
      start, goal: (3,) m, world frame; assumed free (see `check_endpoints`).
      key: PRNG key.
    """
    many = make_planner(config)(world, start, goal, jnp.asarray(key)[None])
    return jax.tree_util.tree_map(lambda x: x[0], many.results)


def plan_many(world: World, start, goal, keys, config: RRTStarConfig = RRTStarConfig()):
    """K independent planners, one per key, advanced together in one compiled loop.

    Planner k's result equals `plan(world, start, goal, keys[k], config)`.

    Args:
      world: the configuration space.
      start, goal: (3,) m.
      keys: (K,) PRNG keys.

    Returns:
      ManyResult: every planner's PlanResult (leading axis K) and the index and cost of the best.
    """
    return make_planner(config)(world, start, goal, keys)


# ----------------------------------------------------------------------------- solving


def _shorten_batch(shorten_config: ShortenConfig, cspace: World, many: ManyResult) -> Solved:
    """`make_shortener`'s function: `shorten_many` on every planner's path, then the shortest."""
    paths = shorten_many(many.results.path, cspace, shorten_config)
    costs = jax.vmap(path_length)(paths)
    return Solved(many, paths, costs, jnp.argmin(costs).astype(jnp.int32))


def make_shortener(shorten_config: ShortenConfig = ShortenConfig()):
    """Build the shortening step of `make_solver` on its own.

    Returns:
      shorten(cspace, many) -> Solved, pure; many: a planner's ManyResult on this configuration
      space. Every path is shortcut, the `shorten_config.candidates` shortest are tightened, all
      in `shorten.clearance_world(cspace, shorten_config.clearance)` (`shorten.shorten_many`).
      Works under jit. Compiled apart from the planner (as `planning.solve` does), the two
      programs' compilations never hold their memory at the same time, and a round in which no
      planner found a path needs no shortening.
    """
    return functools.partial(_shorten_batch, shorten_config)


def _solve_batch(planner, shortener, cspace: World, start, goal, keys) -> Solved:
    return shortener(cspace, planner(cspace, start, goal, keys))


def make_solver(
    config: RRTStarConfig = RRTStarConfig(),
    shorten_config: ShortenConfig = ShortenConfig(),
    mesh=None,
):
    """Build the whole planning step: K planners, every path shortened, the shortest kept.

    `mesh` splits the planners over devices (`make_planner`).

    Returns:
      solve(cspace, start, goal, keys) -> Solved, pure; cspace: the configuration space, keys: (K,):
      `make_planner(config, mesh)` followed by `make_shortener(shorten_config)`. Works under jit.
    """
    return functools.partial(
        _solve_batch, make_planner(config, mesh), make_shortener(shorten_config)
    )

"""Sweeps across processes and machines, on JAX's own distributed runtime.

A sweep is a list of N independent work items (planner seeds, gain grid points). The same sweep
runs unchanged on one process, on several local processes or on several machines:

    join(cluster)            jax.distributed.initialize (CPU collectives: gloo); one process: no-op
    block(n, count, index)   process i takes the contiguous items [i m, (i + 1) m), m = ceil(N / P)
    process_map(fn, items)   fn on this process's block (padded to m items, so every collective
                             sees equal shapes), all blocks gathered to every process, padding
                             dropped: the N results in item order

Inside a process `fn` is the single-process machinery (`sweep.sharded_map` over this process's
local devices, `local_mesh`). Item k's result depends only on item k (the planner key of seed s
is jax.random.key(s), a grid point's flight only on its gains), never on how the list was split,
so a multi-process run equals a single-process one, to float32 rounding (the batches XLA
vectorises differ in size).

The two sweeps of `p2a sweep`, per process: `seed_planner` (one RRT* planner per seed) and
`gain_flyer` (one flight per gain setting; `gain_points` builds the grid), each a factory whose
function can be called again without compiling again. Host side throughout: these functions loop
over chunks and call collectives, so they are not jit-able.
"""

from __future__ import annotations

import contextlib
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils

from p2a_jax.errors import InputError
from p2a_jax.flight import control, rollout
from p2a_jax.flight import quadrotor as quad
from p2a_jax.parallel import sweep
from p2a_jax.parallel.grid import GridAxis
from p2a_jax.planning import rrt_star
from p2a_jax.runtime.devices import make_mesh
from p2a_jax.world.model import World

# ----------------------------------------------------------------------------- the cluster


@dataclasses.dataclass(frozen=True)
class Cluster:
    """Where this process stands in a multi-process run.

    Attributes:
      coordinator: "host:port" of process 0's coordination service; None for a single process.
      num_processes: P, processes in the run (all machines together).
      process_id: this process's index, 0 ... P - 1; process 0 alone writes the results.
      timeout_s: s, how long to wait for every process to join.
    """

    coordinator: str | None = None
    num_processes: int = 1
    process_id: int = 0
    timeout_s: int = 300

    def __post_init__(self):
        if self.num_processes < 1:
            raise InputError(f"--num-processes {self.num_processes} must be >= 1")
        if not 0 <= self.process_id < self.num_processes:
            raise InputError(
                f"--process-id {self.process_id} must be in 0 ... {self.num_processes - 1} "
                f"(--num-processes {self.num_processes})"
            )
        if self.coordinator is None and self.num_processes > 1:
            raise InputError(
                f"{self.num_processes} processes need --coordinator HOST:PORT (process 0's address)"
            )

    @property
    def is_multi(self) -> bool:
        return self.coordinator is not None


@contextlib.contextmanager
def join(cluster: Cluster):
    """Join the run for the block's duration: jax.distributed.initialize, then shutdown.

    Must come before anything starts JAX's backends (in a fresh process). A single-process
    cluster (no coordinator) changes nothing. On CPU the collectives go through gloo.
    """
    if not cluster.is_multi:
        yield
        return
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=cluster.coordinator,
        num_processes=cluster.num_processes,
        process_id=cluster.process_id,
        initialization_timeout=cluster.timeout_s,
    )
    try:
        yield
    finally:
        jax.distributed.shutdown()


def local_mesh():
    """The one-axis mesh over this process's own devices (jax.local_devices()): each process
    shards its block over these; jax.devices() would span every process's."""
    return make_mesh(jax.local_devices())


# ----------------------------------------------------------------------------- split and gather


def block(n: int, count: int, index: int) -> tuple[int, int]:
    """The items [start, stop) process `index` of `count` takes out of `n`: contiguous blocks of
    m = ceil(n / count), the last ones shorter or empty. Block i starts at i m, so the blocks,
    each padded to m, concatenated in process order hold item k at position k."""
    m = -(-n // count)
    return min(index * m, n), min((index + 1) * m, n)


def process_map(fn, items):
    """Map `fn` over the leading axis of `items`, the work split over every process of the run.

    Each process calls `fn` on its `block` of the items, padded to ceil(N / P) by repeating the
    last item (so every process compiles and gathers the same shapes; an empty block is all
    padding); the blocks' results are gathered to every process (process_allgather) and the
    padding dropped. With one process this is fn(items). Every process must call it with the
    same items.

    Args:
      fn: block of items -> pytree of arrays with the block's leading axis (host side: e.g. a
        `sweep.sharded_map` over `local_mesh()`). Outputs must be 32-bit or narrower: the gather
        runs through JAX, which keeps 32 bits unless x64 is on.
      items: pytree of arrays with a common leading axis N >= 1.

    Returns:
      fn's outputs for all N items, in item order, as numpy arrays (on every process).
    """
    leaves = jax.tree.leaves(items)
    if not leaves:
        raise InputError("distributed sweep: no items")
    n = int(np.shape(leaves[0])[0])
    if n < 1 or any(np.shape(x)[0] != n for x in leaves):
        raise InputError("distributed sweep: items need one common, non-empty leading axis")
    count, index = jax.process_count(), jax.process_index()
    if count == 1:
        return jax.tree.map(np.asarray, fn(items))
    start, stop = block(n, count, index)
    m = -(-n // count)
    take = np.minimum(start + np.arange(m), n - 1)  # past the block: the last item again
    out = fn(jax.tree.map(lambda x: np.asarray(x)[take], items))
    leaves, tree = jax.tree.flatten(jax.tree.map(np.asarray, out))
    # Empty leaves (e.g. no checkpoints) need no collective: their gathered value is known.
    full = [np.zeros((count * m,) + x.shape[1:], x.dtype) for x in leaves]
    sent = [i for i, x in enumerate(leaves) if x.size]
    got = multihost_utils.process_allgather([leaves[i] for i in sent], tiled=True)
    for i, y in zip(sent, got, strict=True):
        full[i] = np.asarray(y)  # (P m, ...) in process order
    return jax.tree.unflatten(tree, [y[:n] for y in full])


def check_same(digest: bytes, what: str = "sweep") -> None:
    """Refuse a run whose processes were not given the same work: every process passes a digest
    (e.g. sha256) of its settings and inputs, and all must be equal. One process: nothing to do.

    Raises:
      InputError: naming the processes that differ from process 0 (raised on every process).
    """
    if jax.process_count() == 1:
        return
    words = np.frombuffer(digest.ljust(-(-len(digest) // 4) * 4, b"\0"), np.uint32)
    every = np.asarray(multihost_utils.process_allgather(words))  # (P, W)
    differ = [i for i in range(len(every)) if not np.array_equal(every[i], every[0])]
    if differ:
        raise InputError(
            f"process(es) {', '.join(map(str, differ))} run a different {what} than process 0 "
            "(other settings or input files); give every process the same command and files"
        )


# ----------------------------------------------------------------------------- seeds


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class SeedRuns:
    """One RRT* planner per seed (host side, numpy arrays with a leading (S,) seed axis).

    Attributes:
      seed: (S,) uint32, the planner's key is jax.random.key(seed).
      solved: (S,) bool.
      cost: (S,) m, float32, the best path's length (inf when unsolved).
      first_solution: (S,) int32 iterations run when the first solution appeared; -1 never.
      nodes: (S,) int32 nodes in the final tree.
      checkpoint_costs: (S, C) m, the best cost after each of the config's checkpoints.
    """

    seed: np.ndarray
    solved: np.ndarray
    cost: np.ndarray
    first_solution: np.ndarray
    nodes: np.ndarray
    checkpoint_costs: np.ndarray


def seed_planner(
    cspace: World, start, goal, config: rrt_star.RRTStarConfig, chunk: int = 256, mesh=None
):
    """Build `plan(seeds) -> SeedRuns`: one RRT* planner per seed on this process, `chunk`
    planners per compiled call, each call's planners split over the mesh's devices. Planner s is
    `rrt_star.plan(cspace, start, goal, jax.random.key(seeds[s]), config)` whatever the chunk and
    mesh. Later calls with the same chunk shapes reuse the compiled call.

    Args:
      cspace: the configuration space (`world.inflate`).
      start, goal: (3,) m, world frame, free in cspace (`planning.check_endpoints`).
      config: the planner's static settings.
      chunk: planners per compiled call (memory: `budget.planning_bytes(chunk, iterations)`).
      mesh: one-axis device mesh; default `local_mesh()`.

    Returns:
      plan(seeds): seeds (S,) integers in 0 ... 2^32 - 1 -> SeedRuns (host side).
    """
    mesh = local_mesh() if mesh is None else mesh
    planner = rrt_star.make_planner(config, mesh=mesh)
    start, goal = jnp.asarray(start, jnp.float32), jnp.asarray(goal, jnp.float32)

    def batch(chunk_seeds):  # (B,) uint32 -> (B,) results; one object, so jit traces it once
        keys = jax.vmap(jax.random.key)(chunk_seeds)
        res = planner(cspace, start, goal, keys).results
        return (
            res.solved,
            res.cost,
            res.first_solution_iteration,
            res.num_nodes,
            res.checkpoint_costs,
        )

    def plan(seeds) -> SeedRuns:
        seeds = np.asarray(seeds, np.uint32).reshape(-1)
        out = sweep.sharded_map(batch, seeds, chunk=chunk, mesh=mesh, vectorized=True)
        return SeedRuns(seeds, *out)

    return plan


def plan_seeds(
    cspace: World, start, goal, seeds, config: rrt_star.RRTStarConfig, chunk: int = 256, mesh=None
) -> SeedRuns:
    """`seed_planner(cspace, start, goal, config, chunk, mesh)(seeds)`: once."""
    return seed_planner(cspace, start, goal, config, chunk, mesh)(seeds)


# ----------------------------------------------------------------------------- gains


def gain_points(base, grid: list[GridAxis]):
    """The cartesian product of the grid's axes, every other gain kept at `base`.

    Args:
      base: control.Gains, or a control.GainSchedule (a grid value then replaces that gain in
        every row, so the swept gain is the same at every knot).
      grid: the axes, no (field, component) set twice.

    Returns:
      gains: `base`'s type with a leading (G,) axis, G = prod V_i, the first axis varying slowest.
      coords: (G, A) float32, the values per point, in grid order.

    Raises:
      InputError: for no axes, a gain component on two axes, or a negative / non-finite value.
    """
    if not grid:
        raise InputError("a gain sweep needs at least one --grid NAME=LO:HI:N")
    seen = {}  # (field, component) -> the axis that sets it
    for i, ax in enumerate(grid):
        if ax.field not in control.GAIN_NAMES:
            raise InputError(
                f"--grid {ax.spec}: unknown gain {ax.field!r}; use one of "
                f"{', '.join(control.GAIN_NAMES)}"
            )
        values = np.asarray(ax.values, np.float64)
        if values.size == 0 or not np.all(np.isfinite(values)) or np.any(values < 0):
            raise InputError(f"--grid {ax.spec}: gains must be finite and >= 0")
        for a in ax.axes:
            first = seen.setdefault((ax.field, a), i)
            if first != i:
                raise InputError(
                    f"--grid {ax.spec}: {ax.field}.{'xyz'[a]} is already swept by --grid "
                    f"{grid[first].spec}"
                )
    mesh = np.meshgrid(*[np.asarray(ax.values, np.float32) for ax in grid], indexing="ij")
    coords = np.stack([m.reshape(-1) for m in mesh], axis=1)  # (G, A)
    schedule = isinstance(base, control.GainSchedule)
    stack = np.asarray(base.stack(), np.float32)  # (6, 3), or (R, 6, 3) for a schedule
    points = np.repeat(stack[None], len(coords), axis=0)
    for a, ax in enumerate(grid):
        row = control.GAIN_NAMES.index(ax.field)
        for c in ax.axes:
            points[..., row, c] = coords[:, a].reshape((-1,) + (1,) * (points.ndim - 3))
    rows = control.Gains.unstack(jnp.asarray(points))
    if not schedule:
        return rows, coords
    knots = jnp.broadcast_to(base.knots, (len(coords),) + base.knots.shape)
    return control.GainSchedule(rows=rows, knots=knots, variable=base.variable), coords


def gain_flyer(
    reference: rollout.Reference, config: rollout.RolloutConfig, chunk: int = 512, mesh=None
):
    """Build `fly(gains) -> FlightMetrics`: each gain setting flown once on this process, as
    `p2a track` does: from rest on the reference's first sample, the Tello, no wind, collisions
    checked in an open world around it. Later calls with the same chunk shapes reuse the compiled
    call.

    Args:
      reference: Reference with config.steps samples at config.dt.
      config: the flight's static settings.
      chunk: flights per compiled call.
      mesh: one-axis device mesh; default `local_mesh()`.

    Returns:
      fly(gains): control.Gains or GainSchedule with a leading (G,) axis (`gain_points`) ->
      FlightMetrics with (G,) leaves (numpy), flight g flew gains g.
    """
    mesh = local_mesh() if mesh is None else mesh
    init = quad.rest_state(reference.pos[0])
    params = quad.QuadParams.tello()
    world = rollout.open_world(np.asarray(reference.pos))
    wind = jnp.zeros(3, jnp.float32)
    evaluate = rollout.make_evaluate(config)
    # vmapped here, once, so that every call maps the same function (jit traces it once)
    batch = jax.vmap(lambda g: evaluate(g, reference, init, params, world, wind))
    options = rollout.compiler_options()

    def fly(gains) -> rollout.FlightMetrics:
        return sweep.sharded_map(
            batch, gains, chunk=chunk, mesh=mesh, vectorized=True, compiler_options=options
        )

    return fly

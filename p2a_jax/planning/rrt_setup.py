"""What `rrt_star.make_planner` sets up once for a batch of planners: the static settings derived
from an RRTStarConfig (`PlannerStatic`, with the growth stages' slot counts) and the traced inputs
every planner shares (`Problem`: the configuration space, start, goal, informed frame, gamma).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from p2a_jax.planning.rrt_geometry import informed_frame, kf_gamma
from p2a_jax.world.model import World

#: Iterations whose random draws are made together (one threefry call for the whole batch).
RNG_CHUNK = 32


def stage_capacities(n_slots: int, stages: int) -> tuple[int, ...]:
    """Slot counts of the growth stages: doubling up to `n_slots`, none below 128."""
    caps = [n_slots]
    while len(caps) < stages and caps[0] // 2 >= 128:
        caps.insert(0, -(-caps[0] // 2))
    return tuple(caps)


@dataclasses.dataclass(frozen=True)
class PlannerStatic:
    """What `make_planner` derives from an RRTStarConfig once: plain Python values (not a pytree),
    so every stage that takes one is specialised when traced (shapes, loop bounds, branches)."""

    n_slots: int  # N, tree slots of the last growth stage
    capacities: tuple[int, ...]  # slot counts of the growth stages, the last one N
    k_near: int  # near nodes considered for choose-parent and rewire, <= N
    index_bits: int  # low mantissa bits that carry a slot index (`rrt_extend._nearest`, fixed by N)
    attempts: int  # candidates drawn per sample
    goal_bias: float
    informed: bool
    eta: float  # m
    connect: bool  # steer the whole way to the sample when that segment is free
    reach: float  # m, cap on the near radius and on choose-parent / rewire edges
    checkpoints: tuple[int, ...]  # 1-based iterations whose best cost is recorded
    iterations: int
    stop_when_solved: bool
    gamma: float | None  # m; None: estimated from the world (`kf_gamma`)
    volume_samples: int
    rewire_factor: float


class Problem(NamedTuple):
    """The traced inputs every planner of a batch shares."""

    world: World  # the configuration space
    start: jax.Array  # (3,) m
    goal: jax.Array  # (3,) m
    frame: tuple  # `informed_frame(start, goal)`: centre (3,) m, rot (3, 3), c_min () m
    gamma: jax.Array  # () m, the near-radius constant


def make_problem(st: PlannerStatic, world: World, start, goal) -> Problem:
    start = jnp.asarray(start, jnp.float32)
    goal = jnp.asarray(goal, jnp.float32)
    if st.gamma is None:
        # A property of the world, not of a planner: one estimate with a fixed key serves all
        # planners (and plan == plan_many[k] exactly).
        gamma = kf_gamma(world, jax.random.key(0), st.volume_samples, st.rewire_factor)
    else:
        gamma = jnp.float32(st.gamma)
    return Problem(world, start, goal, informed_frame(start, goal), gamma)

"""A flight's static settings and the defaults around them.

RolloutConfig      steps, period, the collision / goal / divergence rules, remat and the
                   gradient window (hashable: a change recompiles)
compiler_options   XLA options for jit-compiling flights on the default backend
step_times         the steps' start times
open_world         an obstacle-free World around a flight's points
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.world.model import World, make_world


@dataclasses.dataclass(frozen=True)
class RolloutConfig:
    """Static settings of a flight (hashable; a change recompiles).

    Attributes:
      steps: number of control steps (the reference needs at least this many samples).
      dt: s, control and integration period.
      check_collisions: run the swept collision test every step (off: `collided` is False and
        `clearance` +inf, for flights in open space).
      goal_tolerance: m, the goal (the reference's last sample) counts as reached within this.
      settle_speed: m/s, a vehicle within goal_tolerance of the goal, slower than this once the
        reference has come to rest there, has settled (FlightMetrics.settle_time).
      runaway_distance: m, farther than this from the reference counts as diverged.
      max_speed: m/s, faster counts as diverged.
      max_rate: rad/s, body rates above this count as diverged.
      remat: recompute each step in the backward pass instead of storing its intermediates
        (jax.checkpoint on the step): memory O(steps x carry) for gradients of long flights.
      window: truncated backpropagation: the carried vehicle and controller state pass through
        jax.lax.stop_gradient every `window` steps, so the gradient of a long closed-loop flight
        does not explode (0: one window, the whole flight); must divide `steps`. The forward
        flight is the same either way.
      clearance_cap: m, or None. Each step's clearance is recorded as min(clearance, cap), and
        on a world with a broad phase as min(clearance, cap, broadphase.LEAST_ROOM grid cells):
        exact below that, one grid row read per step instead of a search for the nearest block
        when it is far (on a large open map most of a flight's cost). For flights judged by a
        clearance threshold below the cap; None: the exact clearance.
      piece: steps per piece of a flight flown for fewer steps than `steps` (loop.run's
        `flown`: whole pieces, the later ones not flown), where there is no `window` (a window
        is the piece otherwise); must divide `steps`. One compiled flight of `steps` steps then
        serves every shorter one.
    """

    steps: int
    dt: float = 0.01
    check_collisions: bool = True
    goal_tolerance: float = 0.1
    settle_speed: float = 0.1
    runaway_distance: float = 20.0
    max_speed: float = 100.0
    max_rate: float = 200.0
    remat: bool = False
    window: int = 0
    clearance_cap: float | None = None
    piece: int = 0

    def __post_init__(self):
        if self.clearance_cap is not None and not self.clearance_cap > 0:
            raise ValueError(f"RolloutConfig: clearance_cap {self.clearance_cap} must be > 0")
        if self.steps < 1 or self.window < 0 or (self.window and self.steps % self.window):
            raise ValueError(
                f"RolloutConfig: steps {self.steps} must be >= 1 and window {self.window} 0 or a "
                "divisor of steps"
            )
        if self.piece < 0 or (self.piece and self.steps % self.piece):
            raise ValueError(
                f"RolloutConfig: piece {self.piece} must be 0 or a divisor of steps {self.steps}"
            )


#: XLA options for compiling flights on a CPU (see `compiler_options`).
CPU_COMPILER_OPTIONS = {
    # The classic elemental fusion emitter: the per-step kernels of forward-mode tangents run
    # faster than with the newer fusion emitters.
    "xla_cpu_use_fusion_emitters": False,
    # AVX-512-wide vectors where the CPU has them (the 18 tangents of a forward-mode gradient).
    "xla_cpu_prefer_vector_width": 512,
    # Region-analysis copy insertion: fewer copies of the loop carry per step.
    "xla_cpu_copy_insertion_use_region_analysis": True,
}


def compiler_options() -> dict:
    """XLA compiler options for jit-compiling flights on the default backend: pass them as
    `jax.jit(fn, compiler_options=compiler_options())`. Speed only; results agree to float32
    rounding (tested).

    On a CPU, `CPU_COMPILER_OPTIONS`: a flight is a serial chain of small kernels, and these make
    them faster (experiments/bench_rollout.py --xla-defaults is the baseline). They are passed per
    compilation, not in XLA_FLAGS, because there the first two slow the planner's compile several
    times over. Elsewhere (GPU), none.
    """
    return dict(CPU_COMPILER_OPTIONS) if jax.default_backend() == "cpu" else {}


def step_times(config: RolloutConfig, dtype) -> jax.Array:
    """(steps,) s, the start time t_k = k dt of each step."""
    return config.dt * jnp.arange(config.steps, dtype=dtype)


def open_world(points, margin: float = 100.0) -> World:
    """A World with no blocks and a boundary `margin` m beyond the bounding box of `points` (N, 3):
    for flights without obstacles (the boundary is then never reached by a sane flight)."""
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    lo, hi = pts.min(axis=0) - margin, pts.max(axis=0) + margin
    return make_world(np.concatenate([lo, hi]))

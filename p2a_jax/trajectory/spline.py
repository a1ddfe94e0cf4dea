"""Smooth trajectories through waypoints, the trajectory stage's front door: `refine` fits a
spline through a planned path, certifies it collision-free (inserting midpoints where it is not)
and stretches it in time within the speed and acceleration limits. The parts live beside it:

    piecewise    Trajectory (piecewise polynomial in normalised local time), padding,
                 evaluation, sampling, time scaling and the limits' stretch factor
    allocation   the report's proportional and the trapezoidal segment durations
    fitting      the report's cubic and minimum snap (banded and dense solvers), FITTERS
    certificate  certify: the chord test that proves a fitted curve free

and every name they export is importable from here too.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

from p2a_jax.errors import InputError, PlanningFailed
from p2a_jax.runtime import trace_cache
from p2a_jax.trajectory.allocation import (
    MIN_DURATION,
    allocate_times_proportional,
    allocate_times_trapezoidal,
    segment_lengths,
)
from p2a_jax.trajectory.certificate import certify, grid_reaching, with_refine_grid
from p2a_jax.trajectory.fitting import (
    FIT_JIT,
    FITTERS,
    cubic,
    cubic_system,
    min_snap,
    min_snap_system,
)
from p2a_jax.trajectory.piecewise import (
    Trajectory,
    evaluate,
    evaluate_derivatives,
    limits_factor,
    pad_path,
    pad_trajectory,
    peak_speed_acceleration,
    sample_segments,
    scale_time,
    trim,
)
from p2a_jax.world import broadphase, geometry
from p2a_jax.world.model import World, inflate, pad_blocks, pow2_bucket

__all__ = [
    "FITTERS",
    "FIT_JIT",
    "MIN_DURATION",
    "RefineConfig",
    "Refined",
    "Trajectory",
    "allocate_times_proportional",
    "allocate_times_trapezoidal",
    "certify",
    "cubic",
    "cubic_system",
    "evaluate",
    "evaluate_derivatives",
    "limits_factor",
    "min_snap",
    "min_snap_system",
    "pad_path",
    "pad_trajectory",
    "peak_speed_acceleration",
    "refine",
    "sample_segments",
    "scale_time",
    "segment_lengths",
    "trim",
]


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Settings of `refine`.

    Attributes:
      method: "min_snap" or "cubic" (the report's).
      allocation: "trapezoidal" (limit-aware) or "proportional" (the report's, at speed v_max).
      v_max: m/s, speed limit of the result (on `limit_samples` samples per segment).
      a_max: m/s^2, acceleration limit of the result.
      margin: m, clearance kept beyond the robot cuboid (world.inflate's margin).
      tolerance: m, target bound on how far the curve strays from the chords that are tested.
      max_rounds: rounds of midpoint insertion before giving up.
      max_waypoints: waypoint count beyond which refinement gives up.
      limit_samples: samples per segment for the speed and acceleration limits.
    """

    method: str = "min_snap"
    allocation: str = "trapezoidal"
    v_max: float = 2.0
    a_max: float = 2.0
    margin: float = 0.0
    tolerance: float = 0.005
    max_rounds: int = 12
    max_waypoints: int = 512
    limit_samples: int = 64


class Refined(NamedTuple):
    """What `refine` returns. trajectory: the collision-free, limit-respecting Trajectory (exactly
    as many segments as waypoints - 1, no padding); waypoints: (n + 1, 3) m, the final path."""

    trajectory: Trajectory
    waypoints: np.ndarray


def _fit_for_refine(waypoints, mask, v_max, a_max, method: str, allocation: str):
    if allocation == "trapezoidal":
        durations = allocate_times_trapezoidal(waypoints, v_max, a_max, mask)
    else:
        durations = allocate_times_proportional(waypoints, v_max, mask)
    return FITTERS[method](waypoints, durations, mask)


_fit_for_refine_jit = trace_cache.persistent_jit(
    _fit_for_refine, "fit_for_refine", static_argnames=("method", "allocation")
)


_limits_factor_jit = trace_cache.persistent_jit(
    limits_factor, "limits_factor", static_argnames=("samples_per_segment",)
)


def _clean_path(waypoints) -> np.ndarray:
    path = np.asarray(waypoints, np.float64)
    if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 2:
        raise InputError(f"waypoints of shape {path.shape}; give an (n, 3) path with n >= 2")
    if not np.all(np.isfinite(path)):
        raise InputError("waypoints hold NaN or infinite values")
    keep = np.concatenate([[True], np.any(path[1:] != path[:-1], axis=1)])
    path = path[keep]  # repeated waypoints would make zero-length segments
    if path.shape[0] < 2:
        raise InputError("all waypoints are the same point; give a start and a distinct goal")
    return path.astype(np.float32)


def _refuse_colliding_path(path, world: World, margin, stated_margin: float) -> None:
    """Raise PlanningFailed naming the first straight segment of `path` (n + 1, 3) m that is not
    free for the robot cuboid at `margin` m (`stated_margin`: the configured value, for the
    message)."""
    cspace = broadphase.attach(inflate(world, margin=margin), grid_reaching(world, margin))
    # Padded to a power of two with zero-length segments at the goal: one compiled test serves
    # paths of similar length.
    m = path.shape[0] - 1
    ends = np.concatenate([path, np.repeat(path[-1:], pow2_bucket(m, 8) - m, axis=0)])
    line_free = np.asarray(geometry.segments_free(ends[:-1], ends[1:], cspace))[:m]
    if not line_free.all():
        i = int(np.argmin(line_free))
        raise PlanningFailed(
            f"waypoint segment {i} ({path[i].round(3).tolist()} -> {path[i + 1].round(3).tolist()})"
            f" is not free for the robot at margin {stated_margin:g} m; plan the path with at least"
            " that margin"
        )


def _insert_midpoints(path, ok) -> np.ndarray:
    """`path` (n + 1, 3) m with the midpoint of its two waypoints inserted into every segment
    whose `ok` (n,) is False."""
    n = path.shape[0] - 1
    mids = 0.5 * (path[:-1] + path[1:])
    pieces = [path[:1]]
    for i in range(n):
        if not ok[i]:
            pieces.append(mids[i : i + 1])
        pieces.append(path[i + 1 : i + 2])
    return np.concatenate(pieces)


def refine(waypoints, world: World, config: RefineConfig = RefineConfig()) -> Refined:
    """Fit a smooth trajectory through a waypoint path that keeps the robot cuboid free, then
    stretch it in time so it respects the speed and acceleration limits.

    Each round fits the spline (config.method, with config.allocation times), samples every segment
    at S evenly spaced normalised times and tests each chord between consecutive samples with the
    exact segment test (`geometry.segments_free`, which also tests the samples themselves) in the
    world inflated by the robot's half extents + config.margin + delta, where delta bounds how far
    the curve strays from its chords (h^2 / 8 times a Bernstein bound on |q''|, h = 1 / (S - 1); S
    is chosen so delta <= config.tolerance). A free chord thus certifies the curve between its
    samples, not only the samples (up to float32 rounding). Every segment with a colliding chord
    gets the midpoint of its two waypoints inserted, and the path is fitted again. Finally the
    durations are stretched uniformly (exact, the curve does not move) until the sampled speed and
    acceleration are within config.v_max and config.a_max.

    Host-level loop, not jit/vmap-able: the number of waypoints changes from round to round. Inside,
    paths and block lists are padded to powers of two so only a few shapes compile. On large maps
    a broad phase (broadphase, built once per call unless `world.grid` reaches far enough) makes
    the checks cost little more than on small ones; it changes no answer.

    Args:
      waypoints: (n, 3) m, world frame, a path whose straight segments are free for the robot
        cuboid at config.margin (repeated points are dropped).
      world: the obstacle world (not inflated).
      config: RefineConfig.

    Returns:
      Refined(trajectory, waypoints).

    Raises:
      InputError: a malformed path or configuration.
      PlanningFailed: the path itself collides, or the trajectory still collides after
        config.max_rounds rounds or config.max_waypoints waypoints.
    """
    if config.method not in FITTERS:
        raise InputError(f"method {config.method!r}; use one of {sorted(FITTERS)}")
    if config.allocation not in ("trapezoidal", "proportional"):
        raise InputError(f"allocation {config.allocation!r}; use 'trapezoidal' or 'proportional'")
    if not (config.v_max > 0 and config.a_max > 0 and config.tolerance > 0):
        raise InputError("v_max, a_max and tolerance must be positive")
    path = _clean_path(waypoints)
    world = pad_blocks(world, pow2_bucket(world.num_blocks, 8))
    margin = np.float32(config.margin)
    world = with_refine_grid(world, float(margin), config.tolerance)

    _refuse_colliding_path(path, world, margin, config.margin)

    for _ in range(config.max_rounds + 1):
        n = path.shape[0] - 1
        cap = pow2_bucket(n, 8)
        padded, mask = pad_path(path, cap)
        traj = _fit_for_refine_jit(
            padded,
            mask,
            np.float32(config.v_max),
            np.float32(config.a_max),
            method=config.method,
            allocation=config.allocation,
        )
        ok = certify(traj, world, float(margin), config.tolerance)[:n]
        if ok.all():
            break
        if path.shape[0] + np.count_nonzero(~ok) > config.max_waypoints:
            raise PlanningFailed(
                f"trajectory still collides with {path.shape[0]} waypoints (max_waypoints "
                f"{config.max_waypoints}); plan the path with more clearance or raise max_waypoints"
            )
        path = _insert_midpoints(path, ok)
    else:
        raise PlanningFailed(
            f"trajectory still collides after {config.max_rounds} refinement rounds; plan the path"
            " with more clearance (a larger margin) or raise max_rounds"
        )

    factor = _limits_factor_jit(
        traj,
        np.float32(config.v_max),
        np.float32(config.a_max),
        samples_per_segment=config.limit_samples,
    )
    traj = scale_time(traj, factor)
    return Refined(trajectory=trim(traj, path.shape[0] - 1), waypoints=path)

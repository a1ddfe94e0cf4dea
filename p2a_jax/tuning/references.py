"""The reference library tuning trains, validates and tests on, and the scenarios it flies.

A Scenario is one reference with its sample weights and its world; a ScenarioSet stacks several
(padded to one length and one block count) for vmap. `build_references` draws the built-in
families by name, each in three disjoint splits (train, validation, test: other speeds,
directions, sizes, waypoints and maps); `reference_sets` builds a training and a validation set
of one length, as `p2a tune` flies them.

Families: the report's ladder (hover, line, climb, accel, helix: the training helix is the
course's MP.csv, passed in as `course_helix`), min-snap splines through random waypoints in open
space (`spline`), and collision-free splines through random free paths in the built-in maps
(`map`). Host-level generators (numpy and small jitted kernels); the scenarios they return are
pytrees of arrays.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.flight.rollout import Reference, make_reference
from p2a_jax.runtime import host, trace_cache
from p2a_jax.trajectory import spline
from p2a_jax.tuning.config import FAMILIES, unknown_reference
from p2a_jax.world import builtin, geometry
from p2a_jax.world.mapfile import load_map
from p2a_jax.world.model import World, inflate, make_world, pad_blocks

#: `p2a tune`'s default training references (validation: their held-out variants).
DEFAULT_REFERENCES = ("hover", "line", "climb", "accel", "helix", "spline")
#: The built-in maps the `map` family draws paths in (train, validation, test by turn).
MAP_FAMILY_MAPS = ("window", "slalom", "forest")
#: Seconds after a reference ends that still count in its tracking error (settling at the goal).
SETTLE_S = 1.0
#: s, the control period every built-in reference is sampled at.
DT = 0.01
#: s, the end stretch of a scenario's weighted samples that `make_scenario`'s tail_weight scores.
TAIL_S = 2.0


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """A reference to fly, with its sample weights and the world it is flown in.

    Attributes:
      reference: rollout.Reference, (T, 3) pos m / vel m/s / acc m/s^2, (T,) yaw rad, world frame.
      mask: (T,) weight of each sample in the tracking error (0 on padding).
      world: the obstacle world (NOT inflated; rollout inflates it by the robot), blocks padded
        to a common count so scenarios stack.
      start_offset: (3,) m, where the flight starts relative to reference sample 0 (a hover
        reference with an offset is a recovery; the flight's random offset comes on top).
    """

    reference: Reference
    mask: jax.Array
    world: World
    start_offset: jax.Array


@dataclasses.dataclass(frozen=True)
class ScenarioSet:
    """Named scenarios stacked for vmap (host-side container, not a pytree).

    Attributes:
      scenarios: Scenario with a leading (N,) axis on every leaf.
      names: (N,) a name per scenario.
      speeds: (N,) m/s, each reference's peak speed when known (the envelope's bands), or None.
    """

    scenarios: Scenario
    names: tuple[str, ...]
    speeds: tuple[float, ...] | None = None

    def __len__(self) -> int:
        return len(self.names)

    def with_speeds(self, speeds) -> ScenarioSet:
        return dataclasses.replace(self, speeds=tuple(float(s) for s in speeds))

    @property
    def num_samples(self) -> int:
        return int(self.scenarios.mask.shape[-1])


def make_scenario(
    reference: Reference,
    world: World | None = None,
    duration=None,
    start_offset=None,
    tail_weight: float = 1.0,
):
    """One unpadded scenario (host side).

    Args:
      reference: samples at the control period (0.01 s).
      world: the obstacle world (not inflated); None: open space around the reference.
      duration: s, how long the reference moves: the reference is extended (holding its last
        position) to duration + SETTLE_S, and samples up to then weigh 1, later ones 0; None: the
        whole reference weighs 1.
      start_offset: (3,) m, the flight's start relative to reference sample 0 (default 0).
      tail_weight: the weight of the last TAIL_S of the weighted samples (1: as the rest): how
        much settling on the end point counts against the motion before it.
    """
    if world is None:
        pts = np.asarray(reference.pos)
        lo, hi = pts.min(0) - 100.0, pts.max(0) + 100.0
        world = make_world(np.concatenate([lo, hi]))
    if duration is not None:
        need = int(round((duration + SETTLE_S) / DT)) + 1
        if reference.num_samples < need:
            reference = _fit_reference(reference, need)
    n = reference.num_samples
    t = np.arange(n) * DT
    end = t[-1] if duration is None else duration + SETTLE_S
    mask = (t <= end + 1e-9) * np.where(t > end - TAIL_S + 1e-9, tail_weight, 1.0)
    offset = np.zeros(3) if start_offset is None else start_offset
    return Scenario(reference, host.device_array(mask), world, host.device_array(offset))


def _fit_length(x: jax.Array, steps: int, hold: bool) -> jax.Array:
    """Cut or pad the leading axis to `steps`, padding by holding the last row (or with zeros)."""
    if x.shape[0] >= steps:
        return x[:steps]
    tail = x[-1:] if hold else jnp.zeros_like(x[-1:])
    return jnp.concatenate([x, jnp.repeat(tail, steps - x.shape[0], axis=0)])


def _fit_reference(r: Reference, steps: int) -> Reference:
    """Cut or pad to `steps` samples: padding holds the last position and yaw, at rest."""
    return Reference(
        pos=_fit_length(r.pos, steps, True),
        vel=_fit_length(r.vel, steps, False),
        acc=_fit_length(r.acc, steps, False),
        yaw=_fit_length(r.yaw, steps, True),
    )


def stack_scenarios(named: list[tuple[str, Scenario]], steps: int) -> ScenarioSet:
    """Cut or pad scenarios to `steps` samples (padding holds the last position with zero velocity,
    acceleration and weight) and their block lists to a common count, and stack them."""
    if not named:
        raise InputError("tuning: no references given")
    num_blocks = max(s.world.num_blocks for _, s in named)
    stacked = _stacked([s for _, s in named], steps, num_blocks)
    return ScenarioSet(stacked, tuple(name for name, _ in named))


@trace_cache.kept(static_argnames=("steps", "num_blocks"))
def _stacked(scenarios: list[Scenario], steps: int, num_blocks: int) -> Scenario:
    """stack_scenarios' arrays, in one compiled program."""
    out = [
        Scenario(
            _fit_reference(s.reference, steps),
            _fit_length(s.mask, steps, False),
            pad_blocks(s.world, num_blocks),
            s.start_offset,
        )
        for s in scenarios
    ]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *out)


def cut_to(scenarios: ScenarioSet, steps: int) -> ScenarioSet:
    """The same scenarios cut or padded to `steps` samples (as stack_scenarios pads)."""
    if scenarios.num_samples == steps:
        return scenarios
    s = scenarios.scenarios

    def fit(x, hold):
        return jax.vmap(lambda y: _fit_length(y, steps, hold))(x)

    ref = Reference(
        pos=fit(s.reference.pos, True),
        vel=fit(s.reference.vel, False),
        acc=fit(s.reference.acc, False),
        yaw=fit(s.reference.yaw, True),
    )
    return dataclasses.replace(
        scenarios, scenarios=Scenario(ref, fit(s.mask, False), s.world, s.start_offset)
    )


def _times(duration: float, dt: float = DT) -> np.ndarray:
    return np.arange(int(round(duration / dt)) + 1) * dt


#: Segment capacity and sample-count floor of the compiled spline sampler (few shapes compile).
_SPLINE_SEGMENTS = 8
_SPLINE_SAMPLES = 1024


@jax.jit
def _evaluate(traj, times):
    return spline.evaluate(traj, times)[:3]


def sample_trajectory(traj: spline.Trajectory) -> tuple[Reference, float]:
    """A trajectory sampled at DT from 0 to its end as a Reference (one compiled sampler per
    segment count and power-of-two sample count, not an op-by-op evaluation). Returns
    (Reference, duration s)."""
    total = float(traj.duration)
    t = _times(total)
    size = max(_SPLINE_SAMPLES, 1 << (len(t) - 1).bit_length())
    tt = np.full(size, total, np.float32)
    tt[: len(t)] = t
    pos, vel, acc = _evaluate(traj, jnp.asarray(tt))
    k = len(t)
    return make_reference(pos[:k], vel[:k], acc[:k]), total


@jax.jit
def _sample_min_snap(waypoints, durations, mask, times):
    traj = spline.min_snap(waypoints, durations, mask)
    return spline.evaluate(traj, times)[:3]


@jax.jit
def _min_snap_limits_factor(waypoints, durations, mask, v_max, a_max):
    return spline.limits_factor(spline.min_snap(waypoints, durations, mask), v_max, a_max)


def _min_snap_reference(waypoints, durations, dt=DT, limits=None):
    """Sample the min-snap spline through waypoints (n + 1, 3) with durations (n,) s at dt;
    with limits = (v_max, a_max), first stretched in time (spline.limits_factor) until its peak
    speed and acceleration respect them."""
    waypoints = np.asarray(waypoints, np.float32)
    n = waypoints.shape[0] - 1
    cap = max(_SPLINE_SEGMENTS, 1 << (n - 1).bit_length())
    padded, mask = spline.pad_path(waypoints, cap)
    dur = np.zeros(cap, np.float32)
    dur[:n] = durations
    if limits is not None:
        dur *= float(_min_snap_limits_factor(padded, dur, mask, *map(np.float32, limits)))
    total = float(np.sum(dur))
    t = _times(total, dt)
    size = max(_SPLINE_SAMPLES, 1 << (len(t) - 1).bit_length())
    tt = np.full(size, total, np.float32)
    tt[: len(t)] = t
    pos, vel, acc = _sample_min_snap(padded, dur, mask, tt)
    k = len(t)
    return make_reference(pos[:k], vel[:k], acc[:k]), total


def hover(pos=(0.0, 0.0, 1.0), duration: float = 4.0):
    """Hold `pos` (3,) m: with an initial offset, a step response. Returns (Reference, duration)."""
    n = len(_times(duration))
    return make_reference(np.broadcast_to(np.asarray(pos, np.float32), (n, 3))), duration


def line(start, end, duration: float):
    """Rest-to-rest straight line start -> end ((3,) m) in `duration` s (one min-snap segment: a
    septic smoothstep). With start and end at one height, the ladder's constant-height line; with
    different heights, its climbing line. Returns (Reference, duration)."""
    return _min_snap_reference(np.stack([start, end]), [duration])


def constant_acceleration(acc, duration: float, start=(0.0, 0.0, 1.0)):
    """From rest at `start`: constant acceleration `acc` (3,) m/s^2 for duration / 2 s, then
    constant deceleration -acc for duration / 2 s, ending at rest (so holding the end point after
    it is a reference the vehicle can follow). Returns (Reference, duration)."""
    t = _times(duration)[:, None]
    a = np.asarray(acc, np.float64)[None]
    half = duration / 2.0
    up = t <= half
    late = t - half
    pos_up = 0.5 * a * t * t
    pos_mid = 0.5 * a * half * half
    pos = np.asarray(start)[None] + np.where(
        up, pos_up, pos_mid + a * half * late - 0.5 * a * late**2
    )
    vel = np.where(up, a * t, a * half - a * late)
    return make_reference(pos, vel, np.where(up, a, -a) * np.ones_like(t)), duration


def helix(radius=2.0, turns=2.0, height=2.5, duration=20.0, direction=1.0, start=(0.0, 0.0, 0.0)):
    """An analytic helix shaped like the course's MP.csv: from rest at `start`, around a vertical
    axis `radius` m to the -x side of it, `turns` turns (direction +1: counter-clockwise seen from
    above) while climbing `height` m, with a minimum-jerk progress s(tau) = 10 tau^3 - 15 tau^4 +
    6 tau^5 so it starts and ends at rest. Returns (Reference, duration)."""
    t = _times(duration)
    tau = t / duration
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / duration**2
    total = 2 * np.pi * turns * direction
    phi, dphi, ddphi = total * s, total * ds, total * dds
    c = np.asarray(start, np.float64) + np.array([-radius, 0.0, 0.0])
    pos = np.stack([c[0] + radius * np.cos(phi), c[1] + radius * np.sin(phi), c[2] + height * s], 1)
    vel = np.stack([-radius * np.sin(phi) * dphi, radius * np.cos(phi) * dphi, height * ds], 1)
    acc = np.stack(
        [
            -radius * (np.cos(phi) * dphi**2 + np.sin(phi) * ddphi),
            radius * (-np.sin(phi) * dphi**2 + np.cos(phi) * ddphi),
            height * dds,
        ],
        1,
    )
    return make_reference(pos, vel, acc), duration


def random_spline(key, num_waypoints=5, box=((-3, -3, 0.5), (3, 3, 3)), v_max=2.0, a_max=2.0):
    """A min-snap spline through `num_waypoints` uniform random points in `box` (open space), times
    from a trapezoidal profile at v_max, a_max, then stretched until the spline's own peak speed
    and acceleration respect v_max and a_max (the min-snap curve overshoots the trapezoid's
    profile, by several times in acceleration). Returns (Reference, duration)."""
    lo, hi = np.asarray(box[0], np.float32), np.asarray(box[1], np.float32)
    u = np.asarray(jax.random.uniform(key, (num_waypoints, 3)))
    pts = lo + u * (hi - lo)
    durations = spline.allocate_times_trapezoidal(jnp.asarray(pts), v_max, a_max)
    return _min_snap_reference(pts, np.asarray(durations), limits=(v_max, a_max))


def random_map_path(key, world: World, num_waypoints=4, v_max=1.2, a_max=1.0, margin=0.3):
    """A collision-free trajectory through random free waypoints of a map: each waypoint is the
    first of 64 uniform free samples whose straight segment from the previous one is free for the
    robot at `margin`, then spline.refine (min-snap, limit-respecting) through the polyline.
    Host-level. Returns (Reference, duration)."""
    cspace = inflate(world, margin=margin)
    keys = jax.random.split(key, num_waypoints)
    pts, _ = geometry.sample_free(cspace, keys[0], 1)
    path = [np.asarray(pts[0])]
    for k in keys[1:]:
        cand, ok = geometry.sample_free(cspace, k, 64)
        prev = jnp.broadcast_to(jnp.asarray(path[-1]), cand.shape)
        free = np.asarray(geometry.segments_free(prev, cand, cspace))
        good = np.flatnonzero(free & np.asarray(ok))
        if good.size:
            path.append(np.asarray(cand[good[0]]))
    if len(path) < 2:
        raise InputError("tuning: found no free path in the map; use another seed or map")
    refined = spline.refine(
        np.stack(path), world, spline.RefineConfig(v_max=v_max, a_max=a_max, margin=margin / 2)
    )
    return sample_trajectory(refined.trajectory)


def _map_world(split_index: int) -> tuple[str, World]:
    name = MAP_FAMILY_MAPS[split_index % len(MAP_FAMILY_MAPS)]
    return name, load_map(builtin.map_path(name))


def _family(name: str, v: int, key, course_helix) -> list[tuple[str, tuple[Reference, float]]]:
    """The references of one ladder or spline family for split index v: [(name, (ref, s))]."""
    if name == "hover":
        return [("hover", hover([(0, 0, 1), (1, -2, 2), (-1, 2, 1.5)][v], 4.0))]
    if name == "line":
        end = [(4, 0, 1), (0, 4.5, 1.5), (-3, -3, 1)][v]
        return [("line", line((0.0, 0.0, end[2]), end, [6.0, 6.5, 6.0][v]))]
    if name == "climb":
        end = [(3, 0, 3), (0, -3, 2.5), (2, 2, 3.5)][v]
        return [("climb", line((0, 0, 1), end, [6.0, 5.5, 6.0][v]))]
    if name == "accel":
        a = [(0.4, 0.0, 0.1), (0.0, -0.45, 0.15), (-0.35, 0.35, -0.1)][v]
        return [("accel", constant_acceleration(a, 6.0, (0, 0, 2)))]
    if name == "helix":
        if v == 0:
            if course_helix is None:
                raise InputError(
                    "tuning: the training 'helix' is the course's MP.csv; pass "
                    "course_helix=(reference, duration), e.g. from io.course_helix()"
                )
            return [("helix", course_helix)]
        shape = [(1.5, 1.5, 2.0, 16.0, -1.0), (2.5, 1.5, 3.0, 18.0, 1.0)][v - 1]
        return [("helix", helix(*shape, start=(0, 0, 0.5)))]
    # spline: (v_max m/s, a_max m/s^2), a gentle spline and fast ones at the acceleration limit
    # of the mission's fast candidates.
    speeds = [[(1.0, 1.0), (4.0, 3.5), (4.0, 3.5)], [(1.5, 1.5), (4.0, 3.5)],
              [(1.2, 1.2), (4.0, 3.5)]][v]  # fmt: skip
    ks = jax.random.split(jax.random.fold_in(key, 1), len(speeds))
    return [
        (f"spline{i}", random_spline(k, 5, v_max=vm, a_max=am))
        for i, (k, (vm, am)) in enumerate(zip(ks, speeds, strict=True))
    ]


def build_references(
    items, split: str = "train", seed: int = 0, course_helix=None
) -> list[tuple[str, Scenario]]:
    """Built-in references by family name, and user references, as named scenarios (host side).

    The "train", "validation" and "test" splits of a family are different references: other
    speeds, directions, sizes, waypoints (seeded by `seed`) and maps, so the later two are held
    out.

    Args:
      items: family names (FAMILIES) and/or user references as (name, Reference, duration s)
        triples, flown in open space (the same in every split).
      split: "train", "validation" or "test".
      seed: seeds the random splines and map paths.
      course_helix: (Reference, duration s) of the course's MP.csv, the training split's helix
        (e.g. `rollout.reference_from_course(io.course_helix())`); needed only for that one.

    Raises:
      InputError: for an unknown family or split, or a training helix without course_helix.
    """
    if split not in ("train", "validation", "test"):
        raise InputError(f"tuning: split {split!r}; use train, validation or test")
    v = {"train": 0, "validation": 1, "test": 2}[split]
    key = jax.random.fold_in(jax.random.key(seed), v)
    out = []
    for item in items:
        if not isinstance(item, str):
            name, ref, duration = item
            out.append((name, make_scenario(ref, None, duration)))
        elif item == "map":
            wname, world = _map_world(v)
            ref, dur = random_map_path(jax.random.fold_in(key, 2), world)
            out.append((f"map-{wname}", make_scenario(ref, world, dur)))
        elif item in FAMILIES:
            out += [
                (n, make_scenario(ref, None, dur))
                for n, (ref, dur) in _family(item, v, key, course_helix)
            ]
        else:
            raise unknown_reference(item)
    return out


def reference_sets(
    train_items, validation_items=None, seed: int = 0, course_helix=None
) -> tuple[ScenarioSet, ScenarioSet]:
    """The training set (`build_references(train_items, "train")`) and the validation set (the
    "validation" split of `validation_items`, default the same items), stacked to one length so
    that every evaluation of either compiles once."""
    train = build_references(train_items, "train", seed, course_helix)
    held = build_references(
        train_items if validation_items is None else validation_items,
        "validation",
        seed,
        course_helix,
    )
    length = max(s.reference.num_samples for _, s in train + held)
    return stack_scenarios(train, length), stack_scenarios(held, length)

"""The flight envelope: references across what `p2a fly` and users fly, in three disjoint splits.

Every split draws its own references (other waypoints, maps, forests, sizes, directions and
offsets, seeded), each at a peak speed from ENVELOPE_SPEEDS with a peak acceleration up to the
velocity loop's 5 m/s^2 clamp (`peak_acceleration`), so training, validation and test cover the
same envelope without sharing a reference:

  spline   minimum-snap splines through random waypoints in open space
  cubic    the report's cubic spline (proportional time) through random waypoints
  map      collision-free splines through random free waypoints of the built-in maps
  forest   the same in a random forest (forest.make_forest)
  figure8  a lemniscate of Gerono, one or two loops
  helix    a climbing helix
  hover    hold a point from a start offset of 0.5 to 2 m (a recovery: Scenario.start_offset)

Each reference is stretched in time until its sampled peak speed and acceleration respect the
limits (and no further), and kept short (at most MAX_MOTION_S of motion, with fewer waypoints or
a smaller curve when needed, then a settling second), so a tuning flight of ENVELOPE_HORIZON steps
sees all of it. Host-level generators; the scenarios they
return are pytrees of arrays.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from p2a_jax.errors import InputError
from p2a_jax.flight.config import FlightConfig
from p2a_jax.flight.disturbance import Conditions, draw_conditions
from p2a_jax.flight.rollout import Reference, make_reference
from p2a_jax.trajectory import spline
from p2a_jax.tuning.references import (
    DT,
    SETTLE_S,
    ScenarioSet,
    _min_snap_reference,
    _times,
    hover,
    make_scenario,
    sample_trajectory,
    stack_scenarios,
)
from p2a_jax.world import builtin, geometry
from p2a_jax.world.forest import make_forest
from p2a_jax.world.mapfile import load_map
from p2a_jax.world.model import World, inflate

#: m/s, the peak speeds the envelope spans.
ENVELOPE_SPEEDS = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0)
#: m/s^2, the velocity loop's acceleration clamp: no reference asks for more.
ACC_CLAMP = 5.0
#: m/s^3, the jerk the smooth families are held to: the attitude loop (tau 0.3 s, rates clamped
#: at 1.5 rad/s) turns the thrust at a bounded rate, and helices and figure-8s past it are lost
#: by every gain set (the report's included). The cubic keeps the report's allocation.
JERK_LIMIT = 6.0
#: rad/s, the fastest the horizontal acceleration of a circling curve may turn (its speed over
#: its radius): well below the attitude loop's bandwidth (1 / tau = 3.3 rad/s), beyond which the
#: thrust direction lags the curve and every gain set spirals out.
MAX_TURN_RATE = 1.0
#: m/s, the boundary of the gentle band (targets are reported per band).
GENTLE_SPEED = 1.5
#: References per family in each split (24 a split).
FAMILY_COUNTS = {
    "spline": 4,
    "cubic": 3,
    "map": 4,
    "forest": 3,
    "figure8": 3,
    "helix": 3,
    "hover": 4,
}
#: m, the hover references' start offsets (one each, in a random direction).
HOVER_OFFSETS = (0.5, 1.0, 1.5, 2.0)
#: s, how long a hover reference holds (with the settle second, the whole tuning flight).
HOVER_S = 8.0
#: The weight of every reference's last two weighted seconds (tuning.references.TAIL_S): settling
#: on the end point (the region of attraction's test) counts as much as the motion.
TAIL_WEIGHT = 4.0
#: The built-in maps the `map` family draws from, by split (train, validation, test).
SPLIT_MAPS = (
    ("window", "forest", "map2"),
    ("slalom", "map1", "map4"),
    ("map3", "window", "forest"),
)
#: Control steps a tuning flight over the envelope lasts (every reference fits in it).
ENVELOPE_HORIZON = 900
#: s, the longest stretch of motion a reference may have (leaves room for the settle second).
MAX_MOTION_S = ENVELOPE_HORIZON * DT - SETTLE_S - 0.5
SPLITS = ("train", "validation", "test")


def peak_acceleration(speed: float) -> float:
    """m/s^2, the peak acceleration a reference of peak `speed` m/s is allowed: rising with the
    speed (corners flown at speed need it) up to ACC_CLAMP at 3 m/s."""
    return float(min(ACC_CLAMP, max(0.6, 1.7 * speed)))


def _peaks(vel, acc) -> tuple[float, float]:
    return float(np.linalg.norm(vel, axis=1).max()), float(np.linalg.norm(acc, axis=1).max())


def _jerk(acc) -> float:
    """m/s^3, the largest jerk of (T, 3) accelerations sampled at DT."""
    return float(np.linalg.norm(np.diff(np.asarray(acc), axis=0), axis=1).max()) / DT


def _stretch(curve, duration: float, v_max: float, a_max: float):
    """Re-sample an analytic curve(duration) -> (pos, vel, acc) at the duration where its peaks
    meet the limits: speed scales with 1 / T, acceleration with 1 / T^2, jerk with 1 / T^3."""
    pos, vel, acc = curve(duration)
    speed, accel = _peaks(vel, acc)
    factor = max(speed / v_max, math.sqrt(accel / a_max), (_jerk(acc) / JERK_LIMIT) ** (1 / 3))
    duration *= factor
    pos, vel, acc = curve(duration)
    return make_reference(pos, vel, acc), duration


def _progress(duration: float):
    """Minimum-jerk progress s(t) in [0, 1] and its first two derivatives at the sample times."""
    t = _times(duration)
    tau = t / duration
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / duration**2
    return s, ds, dds


def figure8(size: float, loops: int, height: float, centre, angle: float):
    """curve(duration) of a lemniscate of Gerono (x = a sin phi, y = a sin phi cos phi), `loops`
    loops from rest to rest, rotated by `angle` about z, climbing `height` m."""
    c, sn = math.cos(angle), math.sin(angle)

    def curve(duration):
        s, ds, dds = _progress(duration)
        phi, dphi, ddphi = 2 * np.pi * loops * s, 2 * np.pi * loops * ds, 2 * np.pi * loops * dds
        x = size * np.sin(phi)
        y = size * np.sin(phi) * np.cos(phi)
        dx = size * np.cos(phi) * dphi
        dy = size * np.cos(2 * phi) * dphi
        ddx = size * (-np.sin(phi) * dphi**2 + np.cos(phi) * ddphi)
        ddy = size * (-2 * np.sin(2 * phi) * dphi**2 + np.cos(2 * phi) * ddphi)
        z, dz, ddz = height * s, height * ds, height * dds
        rot = lambda a, b, h: np.stack([c * a - sn * b, sn * a + c * b, h], 1)  # noqa: E731
        return (np.asarray(centre)[None] + rot(x, y, z), rot(dx, dy, dz), rot(ddx, ddy, ddz))

    return curve


def helix_curve(radius: float, turns: float, height: float, centre, direction: float):
    """curve(duration) of a helix about a vertical axis through `centre`, from rest to rest."""

    def curve(duration):
        s, ds, dds = _progress(duration)
        total = 2 * np.pi * turns * direction
        phi, dphi, ddphi = total * s, total * ds, total * dds
        pos = np.stack([radius * np.cos(phi), radius * np.sin(phi), height * s], 1)
        vel = np.stack([-radius * np.sin(phi) * dphi, radius * np.cos(phi) * dphi, height * ds], 1)
        acc = np.stack(
            [
                -radius * (np.cos(phi) * dphi**2 + np.sin(phi) * ddphi),
                radius * (-np.sin(phi) * dphi**2 + np.cos(phi) * ddphi),
                height * dds,
            ],
            1,
        )
        return np.asarray(centre)[None] + pos - np.array([radius, 0.0, 0.0]), vel, acc

    return curve


def _min_snap(waypoints, v_max: float, a_max: float):
    """The min-snap spline through `waypoints` with equal segment times, stretched until its peak
    speed, acceleration and jerk respect v_max, a_max and JERK_LIMIT."""
    n = len(waypoints) - 1
    ref, dur = _min_snap_reference(waypoints, np.ones(n), limits=(v_max, a_max))
    factor = (_jerk(ref.acc) / JERK_LIMIT) ** (1 / 3)
    if factor > 1:
        ref, dur = _min_snap_reference(waypoints, np.full(n, factor * dur / n))
    return ref, dur


@jax.jit
def _sample_cubic(waypoints, durations, mask, times):
    return spline.evaluate(spline.cubic(waypoints, durations, mask), times)[:3]


@jax.jit
def _cubic_limits_factor(waypoints, durations, mask, v_max, a_max):
    return spline.limits_factor(spline.cubic(waypoints, durations, mask), v_max, a_max)


def _cubic_reference(waypoints, v_max: float, a_max: float):
    """The report's cubic through `waypoints` (n + 1, 3), time proportional to segment length at
    v_max, stretched until its peak speed and acceleration respect the limits."""
    waypoints = np.asarray(waypoints, np.float32)
    n = waypoints.shape[0] - 1
    cap = max(8, 1 << (n - 1).bit_length())
    padded, mask = spline.pad_path(waypoints, cap)
    dur = np.zeros(cap, np.float32)
    dur[:n] = np.asarray(spline.allocate_times_proportional(jnp.asarray(waypoints), v_max))
    dur *= float(_cubic_limits_factor(padded, dur, mask, np.float32(v_max), np.float32(a_max)))
    total = float(dur.sum())
    t = _times(total)
    size = max(1024, 1 << (len(t) - 1).bit_length())
    tt = np.full(size, total, np.float32)
    tt[: len(t)] = t
    pos, vel, acc = _sample_cubic(padded, dur, mask, tt)
    k = len(t)
    return make_reference(pos[:k], vel[:k], acc[:k]), total


def _hop(speed: float) -> float:
    """m, the typical distance between consecutive waypoints at a peak speed (a short reference
    at every speed: about 2 s of flight per hop, at least a metre)."""
    return max(1.0, 1.6 * speed)


def _open_waypoints(rng: np.random.Generator, speed: float, count: int) -> np.ndarray:
    """`count` waypoints from (0, 0, 1.5): random hops of about _hop(speed) m, heights 0.8-3 m."""
    pts = [np.array([0.0, 0.0, 1.5])]
    for _ in range(count - 1):
        d = rng.normal(size=3) * np.array([1.0, 1.0, 0.35])
        d *= _hop(speed) * rng.uniform(0.7, 1.3) / np.linalg.norm(d)
        p = pts[-1] + d
        p[2] = np.clip(p[2], 0.8, 3.0)
        pts.append(p)
    return np.stack(pts)


def _map_waypoints(key, world: World, speed: float, count: int, margin: float) -> np.ndarray:
    """Free waypoints of `world` at `margin`, each within about _hop(speed) m of the previous one
    with a free straight segment between them (the first of 64 candidates that qualify). A start
    in a pocket with no free hop is drawn again (up to 16 times, from keys folded from `key`)."""
    cspace = inflate(world, margin=margin)
    hop = _hop(speed)
    for attempt in range(16):
        keys = jax.random.split(key if attempt == 0 else jax.random.fold_in(key, attempt), count)
        pts, ok = geometry.sample_free(cspace, keys[0], 1)
        if not bool(ok[0]):
            continue
        path = [np.asarray(pts[0])]
        for k in keys[1:]:
            k_dir, k_len = jax.random.split(k)
            d = np.asarray(jax.random.normal(k_dir, (64, 3))) * np.array([1.0, 1.0, 0.35])
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            d *= hop * np.asarray(jax.random.uniform(k_len, (64, 1), minval=0.6, maxval=1.3))
            cand = jnp.asarray(path[-1][None] + d, jnp.float32)
            prev = jnp.broadcast_to(jnp.asarray(path[-1], jnp.float32), cand.shape)
            free = np.asarray(geometry.points_free(cand, cspace)) & np.asarray(
                geometry.segments_free(prev, cand, cspace)
            )
            good = np.flatnonzero(free)
            if good.size:
                path.append(np.asarray(cand[good[0]]))
        if len(path) >= 2:
            return np.stack(path)
    raise InputError(
        f"tuning: found no free start with a free {hop:.1f} m hop in the map for an envelope "
        f"reference in 16 draws (is the map nearly full at a {margin:g} m margin?)"
    )


def _refined_reference(waypoints, world: World, method: str, v_max: float, a_max: float):
    """A collision-free spline through `waypoints` (spline.refine at the limits), slowed in time
    (which keeps its certified shape) until its jerk is within JERK_LIMIT."""
    cfg = spline.RefineConfig(method=method, v_max=v_max, a_max=a_max, margin=0.1)
    traj = spline.refine(waypoints, world, cfg).trajectory
    ref, _ = sample_trajectory(traj)
    factor = (_jerk(ref.acc) / JERK_LIMIT) ** (1 / 3)
    if factor > 1:
        traj = spline.scale_time(traj, factor)
    return sample_trajectory(traj)


def _fits(ref: Reference, duration: float) -> bool:
    return duration <= MAX_MOTION_S


def _analytic(make_curve, laps: float, speed: float, a_max: float):
    """An analytic curve of `laps` laps (make_curve(laps)), stretched to the limits, with fewer
    laps (x 0.7 at a time, at least a quarter) until its motion fits MAX_MOTION_S."""
    for _ in range(8):
        ref, dur = _stretch(make_curve(laps), 10.0, speed, a_max)
        if _fits(ref, dur) or laps <= 0.25:
            return ref, dur
        laps = max(0.25, 0.7 * laps)
    return ref, dur


def _turn_radius(speed: float, a_max: float) -> float:
    """m, the radius a curve circling at `speed` needs: its centripetal acceleration within a_max
    and its turn rate within MAX_TURN_RATE."""
    return max(speed * speed / a_max, speed / MAX_TURN_RATE, 0.5)


def _reference(family: str, i: int, split: int, key, rng, speed: float):
    """(name, Reference, duration, world) of one envelope reference at peak `speed`."""
    a_max = peak_acceleration(speed)
    if family in ("spline", "cubic"):
        for count in (4, 3, 2):  # fewer hops until it fits
            pts = _open_waypoints(rng, speed, count)
            if family == "spline":
                ref, dur = _min_snap(pts, speed, a_max)
            else:
                ref, dur = _cubic_reference(pts, speed, a_max)
            if _fits(ref, dur):
                break
        return family, ref, dur, None
    if family in ("map", "forest"):
        if family == "map":
            wname = SPLIT_MAPS[split][i % len(SPLIT_MAPS[split])]
            world = load_map(builtin.map_path(wname))
        else:
            wname = "forest"
            world = make_forest(
                seed=int(rng.integers(1 << 30)), size=(16.0, 10.0, 5.0), num_trees=18
            )
        method = "cubic" if i % 2 else "min_snap"
        for count in (4, 3, 2):
            pts = _map_waypoints(jax.random.fold_in(key, count), world, speed, count, 0.35)
            ref, dur = _refined_reference(pts, world, method, speed, a_max)
            if _fits(ref, dur):
                break
        return f"{family}-{wname}", ref, dur, world
    # The lobes of a figure-8 of size a turn with radius ~ a / 2 ... a: size it like a circle.
    radius = _turn_radius(speed, a_max)
    if family == "figure8":
        height, angle = rng.uniform(-0.5, 0.5), rng.uniform(0, np.pi)

        def make(laps):
            return figure8(2.0 * radius, laps, height, (0, 0, 1.5), angle)

        ref, dur = _analytic(make, float(1 + i % 2), speed, a_max)
        return family, ref, dur, None
    height, direction = rng.uniform(0.5, 2.0), float(rng.choice([-1, 1]))

    def make(laps):
        return helix_curve(radius, laps, height, (0, 0, 1.0), direction)

    ref, dur = _analytic(make, rng.uniform(1.0, 2.0), speed, a_max)
    return "helix", ref, dur, None


def build_envelope(split: str = "train", seed: int = 0, tail_weight: float | None = None):
    """One split of the envelope: [(name, peak speed m/s, Scenario)], FAMILY_COUNTS of each family,
    the peak speeds cycling through ENVELOPE_SPEEDS (from a different one in each split). The
    speed given is the reference's sampled peak (an analytic curve held back by its acceleration
    limit peaks below its nominal speed); a hover's is 0.

    Args:
      split: "train", "validation" or "test" (disjoint draws).
      seed: seeds every random choice.
      tail_weight: the weight of each reference's last two seconds (default TAIL_WEIGHT for
        training and validation, 1 for test: test RMSE is the plain RMSE).

    Raises:
      InputError: for an unknown split.
    """
    if tail_weight is None:
        tail_weight = 1.0 if split == "test" else TAIL_WEIGHT
    if split not in SPLITS:
        raise InputError(f"tuning: split {split!r}; use {', '.join(SPLITS)}")
    v = SPLITS.index(split)
    key = jax.random.fold_in(jax.random.key(seed), 1000 + v)
    rng = np.random.default_rng([seed, v, 1000])
    out, moving = [], 0
    for family, count in FAMILY_COUNTS.items():
        for i in range(count):
            if family == "hover":
                offset = HOVER_OFFSETS[i % len(HOVER_OFFSETS)]
                d = rng.normal(size=3)
                ref, dur = hover((0.0, 0.0, 2.5), HOVER_S)
                scen = make_scenario(ref, None, dur, offset * d / np.linalg.norm(d), tail_weight)
                out.append((f"hover-{offset:g}m", 0.0, scen))
                continue
            speed = ENVELOPE_SPEEDS[(2 * v + moving) % len(ENVELOPE_SPEEDS)]
            moving += 1
            k = jax.random.fold_in(key, len(out))
            name, ref, dur, world = _reference(family, i, v, k, rng, speed)
            peak = float(np.linalg.norm(np.asarray(ref.vel), axis=1).max())
            scen = make_scenario(ref, world, dur, tail_weight=tail_weight)
            out.append((f"{name}@{speed:g}", peak, scen))
    return out


def envelope_sets(
    seed: int = 0, steps: int = ENVELOPE_HORIZON, splits=SPLITS
) -> tuple[ScenarioSet, ...]:
    """The envelope's ScenarioSets, one per split in `splits` (default train, validation, test),
    each padded to `steps` samples, with each scenario's peak speed in ScenarioSet.speeds."""
    sets = []
    for split in splits:
        items = build_envelope(split, seed)
        stacked = stack_scenarios([(name, scen) for name, _, scen in items], steps)
        sets.append(stacked.with_speeds([speed for _, speed, _ in items]))
    return tuple(sets)


def held_out_conditions(
    seed: int, flight: FlightConfig, test: ScenarioSet, count: int
) -> Conditions:
    """The randomised conditions every benchmark flies the seed's test split under: (N, count) of
    them for its N references, drawn from the seed's own key (the same in every experiment)."""
    key = jax.random.fold_in(jax.random.key(seed), 99)
    return draw_conditions(key, flight, (len(test), count), test.num_samples)

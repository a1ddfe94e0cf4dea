"""spline.py against independent references: a hand-solved cubic, scipy's clamped CubicSpline, a
float64 KKT solve of the minimum-snap QP, brute-force collision checks of refined trajectories."""

from __future__ import annotations

import heapq
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from p2a_jax.errors import InputError, PlanningFailed
from p2a_jax.output.io import read_problems
from p2a_jax.trajectory import spline
from p2a_jax.world import geometry
from p2a_jax.world.mapfile import load_map
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, inflate

M = 6  # segments of the shared test path


def _fit(method, waypoints, durations, mask=None, solver="banded"):
    return spline.FITTERS[method](waypoints, durations, mask, solver=solver)


# Jitted once and shared: eager calls would compile every primitive separately.
fit = jax.jit(_fit, static_argnames=("method", "solver"))
evaluate = jax.jit(spline.evaluate)


# ----------------------------------------------------------------------------- helpers (numpy)


def poly_derivative_at(coeffs, s, order):
    """coeffs (..., K) ascending in s -> the order-th s-derivative at s, float64."""
    c = np.asarray(coeffs, np.float64)
    for _ in range(order):
        c = c[..., 1:] * np.arange(1, c.shape[-1])
    powers = s ** np.arange(c.shape[-1])
    return c @ powers


def physical_derivative(traj, seg, s, order):
    """(3,) physical order-th derivative of segment `seg` at normalised time s."""
    c = np.asarray(traj.coeffs, np.float64)[seg]
    return poly_derivative_at(c, s, order) / float(traj.durations[seg]) ** order


def numpy_eval(traj, t, order=0):
    """Independent float64 evaluation of a Trajectory at times t (T,) -> (T, 3)."""
    coeffs = np.asarray(traj.coeffs, np.float64)
    dur = np.asarray(traj.durations, np.float64)
    n = int(np.sum(np.asarray(traj.mask)))
    starts = np.concatenate([[0.0], np.cumsum(dur[:n])[:-1]])
    t = np.clip(np.asarray(t, np.float64), 0.0, dur[:n].sum())
    idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, n - 1)
    s = np.clip((t - starts[idx]) / dur[idx], 0.0, 1.0)
    c = coeffs[idx]
    for _ in range(order):
        c = c[..., 1:] * np.arange(1, c.shape[-1])
    values = np.einsum("tak,tk->ta", c, s[:, None] ** np.arange(c.shape[-1]))
    return values / dur[idx, None] ** order


def snap_integral(coeffs, durations):
    """Sum over segments and axes of int_0^T |x''''|^2 dt for normalised coefficients (m, 3, 8)."""
    total = 0.0
    for c, t in zip(np.asarray(coeffs, np.float64), np.asarray(durations, np.float64), strict=True):
        for axis in range(3):
            p = np.polynomial.Polynomial(c[axis]).deriv(4)
            total += (p * p).integ()(1.0) / t**7
    return total


def septic_qp_kkt(waypoints, durations):
    """Minimum-snap by a generic equality-constrained QP in PHYSICAL local time, float64: septic
    pieces, interpolation, C1..C3 continuity (the least an H^4 function has), zero v, a, j at both
    ends; KKT system solved densely. Returns (m, 8, 3) coefficients of t^j, t in [0, T_i]."""
    m, n = len(durations), 8
    j = np.arange(n)

    def row(t, d):
        fall = np.array([math.perm(k, d) if k >= d else 0 for k in j], np.float64)
        return fall * np.where(j >= d, float(t) ** np.maximum(j - d, 0), 0.0)

    hess = np.zeros((n * m, n * m))
    for i, t in enumerate(durations):
        f4 = np.array([math.perm(k, 4) if k >= 4 else 0 for k in j], np.float64)
        e = np.maximum(j - 4, 0)
        block = np.zeros((n, n))
        for a in range(4, n):
            for b in range(4, n):
                block[a, b] = f4[a] * f4[b] * t ** (e[a] + e[b] + 1) / (e[a] + e[b] + 1)
        hess[n * i : n * i + n, n * i : n * i + n] = 2 * block
    cons, rhs = [], []
    for i in range(m):
        r0 = np.zeros(n * m)
        r0[n * i : n * i + n] = row(0, 0)
        r1 = np.zeros(n * m)
        r1[n * i : n * i + n] = row(durations[i], 0)
        cons += [r0, r1]
        rhs += [waypoints[i], waypoints[i + 1]]
    for i in range(1, m):
        for d in range(1, 4):
            r = np.zeros(n * m)
            r[n * (i - 1) : n * i] = row(durations[i - 1], d)
            r[n * i : n * i + n] = -row(0, d)
            cons.append(r)
            rhs.append(np.zeros(3))
    for d in range(1, 4):
        r = np.zeros(n * m)
        r[:n] = row(0, d)
        cons.append(r)
        r = np.zeros(n * m)
        r[n * (m - 1) :] = row(durations[-1], d)
        cons.append(r)
        rhs += [np.zeros(3), np.zeros(3)]
    a, b = np.asarray(cons), np.asarray(rhs)
    k = a.shape[0]
    kkt = np.block([[hess, a.T], [a, np.zeros((k, k))]])
    sol = np.linalg.solve(kkt, np.concatenate([np.zeros((n * m, 3)), b]))
    return sol[: n * m].reshape(m, n, 3), a


def physical_eval(coeffs, durations, t, order=0):
    """Evaluate (m, K, 3) physical-time coefficients at t (T,)."""
    starts = np.concatenate([[0.0], np.cumsum(durations)[:-1]])
    idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(durations) - 1)
    tau = t - starts[idx]
    c = coeffs[idx]
    for _ in range(order):
        c = c[:, 1:] * np.arange(1, c.shape[1])[None, :, None]
    return np.einsum("tka,tk->ta", c, tau[:, None] ** np.arange(c.shape[1]))


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def path():
    rng = np.random.default_rng(7)
    waypoints = np.cumsum(rng.normal(0.0, 2.0, (M + 1, 3)), axis=0).astype(np.float32)
    durations = rng.uniform(0.4, 3.0, M).astype(np.float32)
    return waypoints, durations


@pytest.fixture(scope="module")
def fits(path):
    """Every (method, solver) fit of the shared path, float32, jitted once."""
    wp, dur = path
    out = {}
    for name in spline.FITTERS:
        for solver in ("banded", "dense"):
            out[name, solver] = fit(name, wp, dur, solver=solver)
    return out


ALL = [(n, s) for n in ("cubic", "min_snap") for s in ("banded", "dense")]


# ----------------------------------------------------------------------------- fitting


@pytest.mark.parametrize("key", ALL)
def test_interpolates_waypoints(fits, path, key):
    traj, (wp, _) = fits[key], path
    c = np.asarray(traj.coeffs, np.float64)
    np.testing.assert_allclose(poly_derivative_at(c, 0.0, 0), wp[:-1], atol=2e-5)
    # At s = 1 the end point is the sum of the K coefficients: float32 rounding of a K-term sum is
    # bounded by K eps sum_j |c_j| (the septic's coefficients reach a few hundred metres).
    bound = c.shape[-1] * np.finfo(np.float32).eps * np.abs(c).sum(axis=-1)
    end_error = np.abs(poly_derivative_at(c, 1.0, 0) - wp[1:])
    assert np.all(end_error <= np.maximum(2e-5, bound)), end_error.max()


@pytest.mark.parametrize("key", ALL)
def test_continuity_at_knots(fits, key):
    """C1, C2 for the cubic and C1..C6 for min-snap, from the coefficients; the next derivative
    (3rd, 7th) does jump, so the check can tell the orders apart."""
    traj = fits[key]
    top = 2 if key[0] == "cubic" else 6
    for i in range(1, M):
        for order in range(1, top + 2):
            left = physical_derivative(traj, i - 1, 1.0, order)
            right = physical_derivative(traj, i, 0.0, order)
            scale = max(1.0, np.abs(left).max(), np.abs(right).max())
            if order <= top:
                np.testing.assert_allclose(left, right, atol=3e-4 * scale, err_msg=f"C{order}")
            else:
                assert np.abs(left - right).max() > 1e-2 * scale


@pytest.mark.parametrize("key", ALL)
def test_end_conditions(fits, key):
    traj = fits[key]
    orders = (1,) if key[0] == "cubic" else (1, 2, 3)
    for order in orders:
        start = physical_derivative(traj, 0, 0.0, order)
        end = physical_derivative(traj, M - 1, 1.0, order)
        np.testing.assert_allclose(start, 0.0, atol=1e-4)
        np.testing.assert_allclose(end, 0.0, atol=1e-4)


def test_two_segment_cubic_by_hand():
    """Two cubics, durations T1, T2, zero end velocities: C2 at the middle knot gives
    v = 3/2 ((p1 - p0) / T1^2 + (p2 - p1) / T2^2) / (1 / T1 + 1 / T2), and each piece is the
    Hermite cubic a + v0 t + (3 D / T^2 - (2 v0 + v1) / T) t^2
    + (-2 D / T^3 + (v0 + v1) / T^2) t^3 with D = b - a."""
    t1, t2 = 1.0, 2.0
    p = np.array([[0.0, 1.0, -2.0], [1.0, 0.5, 0.0], [3.0, -1.0, 4.0]])
    v = 1.5 * ((p[1] - p[0]) / t1**2 + (p[2] - p[1]) / t2**2) / (1 / t1 + 1 / t2)
    assert np.allclose(v[0], 1.5)  # the first axis, worked out: 1.5 * (1 + 0.5) / 1.5

    def piece(a, b, v0, v1, t, tau):
        d = b - a
        return (
            a
            + v0 * tau
            + (3 * d / t**2 - (2 * v0 + v1) / t) * tau**2
            + (-2 * d / t**3 + (v0 + v1) / t**2) * tau**3
        )

    times = np.linspace(0.0, t1 + t2, 31)
    expect = np.stack(
        [
            piece(p[0], p[1], 0.0, v, t1, tau)
            if tau <= t1
            else piece(p[1], p[2], v, 0.0, t2, tau - t1)
            for tau in times
        ]
    )
    for solver in ("banded", "dense"):
        traj = fit("cubic", p, np.array([t1, t2]), solver=solver)
        np.testing.assert_allclose(numpy_eval(traj, times), expect, atol=1e-5)
    # axis 0, first piece (v0 = 0, v1 = 1.5, D = 1, T = 1): 1.5 t^2 - 0.5 t^3
    np.testing.assert_allclose(np.asarray(traj.coeffs)[0, 0], [0.0, 0.0, 1.5, -0.5], atol=1e-6)


@pytest.mark.parametrize("solver", ["banded", "dense"])
def test_cubic_matches_scipy_clamped(fits, path, solver):
    wp, dur = path
    traj = fits["cubic", solver]
    knots = np.concatenate([[0.0], np.cumsum(dur.astype(np.float64))])
    ref = CubicSpline(knots, wp.astype(np.float64), bc_type="clamped")
    t = np.linspace(0.0, knots[-1], 500)
    for order, out in enumerate(evaluate(traj, jnp.asarray(t, jnp.float32))):
        want = ref(t, order)
        np.testing.assert_allclose(out, want, atol=2e-5 * max(1.0, np.abs(want).max()))


def test_long_path_float32_accuracy():
    """50 segments of 5-10 s (about 375 s): cubic against scipy, min-snap against the float64 KKT
    optimum, both evaluated in float32 by `evaluate` at float32 times."""
    rng = np.random.default_rng(3)
    wp = np.cumsum(rng.normal(0.0, 3.0, (51, 3)), axis=0)
    dur = rng.uniform(5.0, 10.0, 50)
    knots = np.concatenate([[0.0], np.cumsum(dur)])
    t = np.sort(rng.uniform(0.0, knots[-1], 400)).astype(np.float32).astype(np.float64)
    ref = CubicSpline(knots, wp, bc_type="clamped")
    traj = fit("cubic", wp.astype(np.float32), dur.astype(np.float32))
    pos, vel, acc, _ = evaluate(traj, jnp.asarray(t, jnp.float32))
    np.testing.assert_allclose(pos, ref(t), atol=2e-4)  # metres, over a ~100 m path
    np.testing.assert_allclose(vel, ref(t, 1), atol=2e-5)
    np.testing.assert_allclose(acc, ref(t, 2), atol=5e-6)
    coeffs, _ = septic_qp_kkt(wp, dur)
    snap = fit("min_snap", wp.astype(np.float32), dur.astype(np.float32))
    pos, vel, _, _ = evaluate(snap, jnp.asarray(t, jnp.float32))
    np.testing.assert_allclose(pos, physical_eval(coeffs, dur, t), atol=2e-4)
    np.testing.assert_allclose(vel, physical_eval(coeffs, dur, t, 1), atol=3e-5)


@pytest.mark.parametrize("solver", ["banded", "dense"])
def test_min_snap_equals_float64_qp(fits, path, solver):
    """The C6 septic is the minimiser of the snap QP with only C3 continuity imposed."""
    wp, dur = path
    coeffs, _ = septic_qp_kkt(wp.astype(np.float64), dur.astype(np.float64))
    traj = fits["min_snap", solver]
    t = np.linspace(0.0, float(dur.astype(np.float64).sum()), 400)
    for order, out in enumerate(evaluate(traj, jnp.asarray(t, jnp.float32))):
        want = physical_eval(coeffs, dur.astype(np.float64), t, order)
        np.testing.assert_allclose(out, want, atol=5e-5 * max(1.0, np.abs(want).max()))


def test_min_snap_beats_perturbed_feasible_septics(fits, path):
    """Perturbations in the null space of the QP's constraints keep every constraint and never
    lower the snap integral; the second-order increase is the quadratic form itself."""
    wp, dur = path
    dur64 = dur.astype(np.float64)
    traj = fits["min_snap", "banded"]
    best = snap_integral(traj.coeffs, dur64)
    _, cons = septic_qp_kkt(wp.astype(np.float64), dur64)
    _, sv, vt = np.linalg.svd(cons)
    null = vt[np.sum(sv > 1e-9 * sv[0]) :]  # (dim, 8m) in physical coefficients
    assert null.shape[0] == 8 * M - cons.shape[0] > 0
    rng = np.random.default_rng(0)
    powers = dur64[:, None] ** np.arange(8)[None, :]  # physical t^j -> normalised s^j
    for eps in (1e-3, 1e-2, 1e-1, 1.0):
        for _ in range(5):
            delta = (rng.normal(size=(null.shape[0], 3)).T @ null).T.reshape(M, 8, 3)
            delta *= eps / np.abs(delta).max()
            pert = np.asarray(traj.coeffs, np.float64) + np.transpose(
                delta * powers[:, :, None], (0, 2, 1)
            )
            assert snap_integral(pert, dur64) >= best * (1 - 1e-6)


def test_banded_equals_dense_in_float64(path):
    wp, dur = path
    with jax.enable_x64(True):
        for method in ("cubic", "min_snap"):
            a = fit(method, wp.astype(np.float64), dur.astype(np.float64))
            b = fit(method, wp.astype(np.float64), dur.astype(np.float64), solver="dense")
            assert a.coeffs.dtype == jnp.float64
            np.testing.assert_allclose(a.coeffs, b.coeffs, rtol=0, atol=1e-10)


def test_cubic_system_is_the_reports(path):
    """scipy's clamped spline, rewritten in normalised coefficients, solves the 4m x 4m system, and
    the system has the report's row count: 2m positions, 2(m-1) continuity, 2 end velocities."""
    wp, dur = path
    wp64, dur64 = wp.astype(np.float64), dur.astype(np.float64)
    with jax.enable_x64(True):
        a, b = jax.jit(spline.cubic_system)(wp64, dur64)
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == (4 * M, 4 * M) and b.shape == (4 * M, 3)
    assert np.linalg.matrix_rank(a) == 4 * M
    ref = CubicSpline(np.concatenate([[0.0], np.cumsum(dur64)]), wp64, bc_type="clamped")
    x = np.transpose(ref.c[::-1], (1, 0, 2)) * (dur64[:, None] ** np.arange(4))[:, :, None]
    np.testing.assert_allclose(a @ x.reshape(4 * M, 3), b, atol=1e-9)
    assert np.count_nonzero(np.any(b != 0, axis=1)) == 2 * M  # only position rows carry data


def test_padding_with_mask_equals_unpadded(path):
    wp, dur = path
    padded, mask = spline.pad_path(wp, 10)
    dur_pad = np.concatenate([dur, np.zeros(10 - M, np.float32)])
    pad_trajectory = jax.jit(spline.pad_trajectory, static_argnums=1)
    for method in ("cubic", "min_snap"):
        full = fit(method, wp, dur)
        pad = fit(method, padded, dur_pad, mask)
        np.testing.assert_allclose(pad.coeffs[:M], full.coeffs, atol=2e-5)
        np.testing.assert_allclose(pad.coeffs[M:, :, 0], np.broadcast_to(wp[-1], (10 - M, 3)))
        np.testing.assert_array_equal(pad.coeffs[M:, :, 1:], 0.0)
        assert float(pad.duration) == pytest.approx(float(dur.sum()), rel=1e-6)
        t = jnp.linspace(-1.0, float(dur.sum()) + 5.0, 64)
        for x, y in zip(evaluate(pad, t), evaluate(full, t), strict=True):
            np.testing.assert_allclose(x, y, atol=5e-5)
        np.testing.assert_allclose(evaluate(pad, t)[0][-1], wp[-1], atol=2e-5)
        again = pad_trajectory(full, 10)
        np.testing.assert_allclose(evaluate(again, t)[0], evaluate(full, t)[0], atol=1e-5)


def test_trim_undoes_padding_on_the_host_and_traced(path, lowerings):
    """trim is the inverse of pad_trajectory: the same leaves from the host path (numpy, no
    program lowered) and from a trace."""
    wp, dur = path
    full = fit("cubic", wp, dur)
    padded = jax.jit(spline.pad_trajectory, static_argnums=1)(full, 10)
    traced = jax.jit(spline.trim, static_argnums=1)(padded, M)
    jax.clear_caches()  # nothing served from this process's caches: what runs here lowers
    lowerings.clear()
    host = spline.trim(padded, M)
    assert lowerings == []
    for a, b, c in zip(*map(jax.tree.leaves, (host, traced, full)), strict=True):
        assert isinstance(a, jax.Array) and a.dtype == c.dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))


def test_vmap_over_paths_equals_loop():
    rng = np.random.default_rng(1)
    wp = np.cumsum(rng.normal(size=(4, M + 1, 3)), axis=1).astype(np.float32)
    dur = rng.uniform(0.5, 2.0, (4, M)).astype(np.float32)
    t = jnp.linspace(0.0, 3.0, 16)

    def fit_eval(w, d):
        return spline.evaluate(spline.min_snap(w, d), t)[0]

    batched = jax.jit(jax.vmap(fit_eval))(wp, dur)
    single = jax.jit(fit_eval)
    for i in range(4):
        np.testing.assert_allclose(batched[i], single(wp[i], dur[i]), atol=1e-5)


def test_second_call_does_not_retrace(path):
    wp, dur = path
    traces = []

    def fit(w, d):
        traces.append(1)
        return spline.min_snap(w, d).coeffs

    f = jax.jit(fit)
    f(wp, dur)
    f(wp + 1.0, dur * 2.0)
    assert len(traces) == 1


def test_evaluate_clips_and_matches_numpy(fits):
    traj = fits["min_snap", "banded"]
    total = float(traj.duration)
    t = np.array([-2.0, 0.0, 0.3 * total, total, total + 4.0])
    out = evaluate(traj, jnp.asarray(t, jnp.float32))
    for order in range(4):
        np.testing.assert_allclose(out[order], numpy_eval(traj, t, order), atol=1e-4)
    np.testing.assert_allclose(out[0][0], out[0][1])
    np.testing.assert_allclose(out[0][-1], out[0][-2])


# ----------------------------------------------------------------------------- timing


def test_proportional_allocation_is_the_reports_rule(path):
    wp, _ = path
    lengths = np.linalg.norm(np.diff(wp.astype(np.float64), axis=0), axis=1)
    dur = spline.allocate_times_proportional(wp, 2.0)
    np.testing.assert_allclose(dur, lengths / 2.0, rtol=1e-6)
    np.testing.assert_allclose(float(jnp.sum(dur)), lengths.sum() / 2.0, rtol=1e-6)
    mask = np.array([True] * 4 + [False] * (M - 4))
    np.testing.assert_array_equal(spline.allocate_times_proportional(wp, 2.0, mask)[4:], 0.0)


@pytest.mark.parametrize("v_max, a_max", [(2.0, 1.0), (10.0, 0.5)])
def test_trapezoidal_allocation_against_simulated_profile(path, v_max, a_max):
    """Integrate v' = a_max, capped at v_max, braking just in time, with a fine time step, and read
    off when the arc length passes each waypoint."""
    wp, _ = path
    lengths = np.linalg.norm(np.diff(wp.astype(np.float64), axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(lengths)])
    dt = 1e-4
    s, v, t, crossings = 0.0, 0.0, 0.0, [0.0]
    while len(crossings) <= M:
        brake = v * v / (2 * a_max) >= arc[-1] - s
        v = max(v - a_max * dt, 1e-3) if brake else min(v + a_max * dt, v_max)
        s += v * dt
        t += dt
        while len(crossings) <= M and s >= arc[len(crossings)]:
            crossings.append(t)
    dur = np.asarray(spline.allocate_times_trapezoidal(wp, v_max, a_max), np.float64)
    np.testing.assert_allclose(dur, np.diff(crossings), atol=5e-3 * max(1.0, dur.max()))
    total = arc[-1]
    closed = (
        (total / v_max + v_max / a_max) if total >= v_max**2 / a_max else 2 * np.sqrt(total / a_max)
    )
    assert float(dur.sum()) == pytest.approx(closed, rel=1e-5)


def test_scale_time_is_exact_and_limits_hold(fits):
    traj = fits["min_snap", "banded"]
    slow = spline.scale_time(traj, 2.0)
    t = jnp.linspace(0.0, float(traj.duration), 50)
    fast_out, slow_out = evaluate(traj, t), evaluate(slow, 2.0 * t)
    for k in range(4):
        np.testing.assert_allclose(slow_out[k], fast_out[k] / 2.0**k, atol=2e-5)
    v_max, a_max = 0.5, 0.3
    f = jax.jit(spline.limits_factor)(traj, v_max, a_max)
    scaled = spline.scale_time(traj, f)
    dense = np.linspace(0.0, float(scaled.duration), 20001)
    speed = np.linalg.norm(numpy_eval(scaled, dense, 1), axis=1)
    acc = np.linalg.norm(numpy_eval(scaled, dense, 2), axis=1)
    assert speed.max() <= v_max * 1.005 and acc.max() <= a_max * 1.005
    assert speed.max() >= v_max * 0.99 or acc.max() >= a_max * 0.99  # the binding limit is tight


# ----------------------------------------------------------------------------- refinement


def robot_collides(points, world):
    """Brute-force float64 test: the 0.3 x 0.3 x 0.5 m cuboid at each point touches a block (closed)
    or reaches the boundary. points (N, 3) -> (N,) bool."""
    half = np.asarray(ROBOT_HALF_EXTENTS)
    blocks = np.asarray(world.blocks, np.float64)
    bnd = np.asarray(world.boundary, np.float64)
    p = points[:, None, :]
    hit = np.all((p + half >= blocks[None, :, :3]) & (p - half <= blocks[None, :, 3:]), axis=2)
    outside = np.any((points - half <= bnd[:3]) | (points + half >= bnd[3:]), axis=1)
    return hit.any(axis=1) | outside


_points_free = jax.jit(geometry.points_free)
_segments_free = jax.jit(geometry.segments_free)


def grid_path(world, start, goal, res, margin):
    """A deterministic waypoint path: A* on a 6-connected grid of points free for the robot at
    `margin`, with exact edge checks, then greedy line-of-sight shortcutting."""
    cspace = inflate(world, margin=margin)
    lo, hi = np.asarray(world.boundary[:3]), np.asarray(world.boundary[3:])
    dims = np.floor((hi - lo) / res).astype(int) - 1
    idx = np.stack(np.meshgrid(*[np.arange(1, n + 1) for n in dims], indexing="ij"), -1)
    pts = (lo + idx.reshape(-1, 3) * res).astype(np.float32)
    strides = np.array([dims[1] * dims[2], dims[2], 1])
    # edge_ok[axis][f]: the edge from flat index f to f + strides[axis] is free
    edge_ok = []
    for axis in range(3):
        inside = (idx[..., axis] < dims[axis]).reshape(-1)
        nxt = np.where(inside, np.arange(len(pts)) + strides[axis], 0)
        ok = np.asarray(_segments_free(pts, pts[nxt], cspace)) & inside
        edge_ok.append(ok)

    def attach(point):
        d = np.linalg.norm(pts - point, axis=1)
        near = np.argsort(d)[:64]
        ok = np.asarray(
            _segments_free(np.broadcast_to(point, (64, 3)), pts[near], inflate(world, margin=0.0))
        )
        return int(near[np.argmax(ok)])

    s, g = attach(np.asarray(start, np.float32)), attach(np.asarray(goal, np.float32))
    dist, prev, heap = {s: 0.0}, {}, [(0.0, s)]
    goal_pt = pts[g].astype(np.float64)
    while heap:
        _, u = heapq.heappop(heap)
        if u == g:
            break
        for axis in range(3):
            back = u - strides[axis]
            for v, ok in (
                (u + strides[axis], edge_ok[axis][u]),
                (back, back >= 0 and edge_ok[axis][back]),
            ):
                if ok and dist[u] + res < dist.get(v, np.inf):
                    dist[v], prev[v] = dist[u] + res, u
                    h = math.dist(pts[v], goal_pt)
                    heapq.heappush(heap, (dist[v] + h, v))
    chain = [g]
    while chain[-1] != s:
        chain.append(prev[chain[-1]])
    raw = np.concatenate([[start], pts[chain[::-1]], [goal]]).astype(np.float32)
    out, i = [raw[0]], 0
    while i < len(raw) - 1:  # jump to the farthest point in sight (one shape: no recompiles)
        ok = np.array(_segments_free(np.broadcast_to(raw[i], raw.shape), raw, cspace))
        ok[: i + 2] = [False] * (i + 1) + [True]
        i = int(np.flatnonzero(ok).max())
        out.append(raw[i])
    return np.asarray(out)


def _problems(course_problems, project_maps):
    return course_problems + read_problems(project_maps / "problems.txt")


# Grid resolution and planning margin per problem: the window is 0.8 m wide, map2's goal sits
# 0.05 m inside its c-space boundary, so those plan finer / closer.
PLAN = {"window": (0.25, 0.1), "map2": (0.5, 0.03)}


@pytest.fixture(scope="module")
def refined(course_problems, project_maps):
    out = {}
    for prob in _problems(course_problems, project_maps):
        world = load_map(prob.map_path)
        res, margin = PLAN.get(prob.name, (0.5, 0.1))
        waypoints = grid_path(world, prob.start, prob.goal, res, margin)
        config = spline.RefineConfig(method="cubic" if prob.name == "map3" else "min_snap")
        out[prob.name] = (world, waypoints, config, spline.refine(waypoints, world, config))
    return out


def test_refine_leaves_no_collision_and_respects_limits(refined):
    inserted = 0
    for name, (world, waypoints, config, (traj, final)) in refined.items():
        t = np.arange(0.0, float(traj.duration), 0.005)
        pos = numpy_eval(traj, t)
        assert not robot_collides(pos, world).any(), name
        np.testing.assert_allclose(pos[0], waypoints[0], atol=1e-4)
        np.testing.assert_allclose(pos[-1], waypoints[-1], atol=1e-4)
        speed = np.linalg.norm(numpy_eval(traj, t, 1), axis=1)
        acc = np.linalg.norm(numpy_eval(traj, t, 2), axis=1)
        assert speed.max() <= config.v_max * 1.01, name
        assert acc.max() <= config.a_max * 1.01, name
        # every original waypoint is kept, in order; inserted ones are midpoints
        kept = [
            np.flatnonzero(np.all(np.isclose(final, w, atol=1e-6), axis=1))[0] for w in waypoints
        ]
        assert kept == sorted(kept)
        inserted += len(final) - len(waypoints)
        assert traj.num_segments == len(final) - 1
    assert inserted > 0  # at least one problem needed refinement


def test_unrefined_fit_would_collide_somewhere(refined):
    """The refinement is not vacuous: on some problem the spline through the planner's waypoints
    (same times, before refinement) hits a block."""
    hits = []
    for world, waypoints, config, _ in refined.values():
        padded, mask = spline.pad_path(waypoints, 16)  # one shape for every problem
        dur = spline.allocate_times_trapezoidal(padded, config.v_max, config.a_max, mask)
        traj = fit(config.method, padded, dur, mask)
        pos = numpy_eval(traj, np.arange(0.0, float(traj.duration), 0.005))
        hits.append(robot_collides(pos, world).any())
    assert any(hits)


def test_refine_refuses_a_colliding_path(project_maps):
    world = load_map(project_maps / "window.txt")
    through_wall = np.array([[1.5, 2.0, 1.0], [10.5, 2.0, 1.0]])
    with pytest.raises(PlanningFailed, match="not free"):
        spline.refine(through_wall, world)
    with pytest.raises(InputError):
        spline.refine(np.zeros((3, 2)), world)
    with pytest.raises(InputError):
        spline.refine(np.ones((3, 3)), world)

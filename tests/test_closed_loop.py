"""closed_loop.py: the reference it flies (against spline.evaluate and rollout.lead_feedforward),
the penalty's terms (zero exactly when every flight keeps within the thresholds; blocks beyond
reach change nothing), the optimiser
against its closed form when nothing binds, `refine`'s guarantees (faster and certified, or
nothing) and the mission stage (never slower; a replacement passed every trial)."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p2a_jax import mission
from p2a_jax.errors import InputError
from p2a_jax.flight import rollout as ro
from p2a_jax.flight.control import Gains
from p2a_jax.mission import closed_loop as ft
from p2a_jax.trajectory import spline
from p2a_jax.tuning import FlightConfig
from p2a_jax.tuning.flight import params_from_gains
from p2a_jax.tuning.per_flight import shaped_like
from p2a_jax.world.mapfile import parse_map
from p2a_jax.world.model import NEAR_LEAST, World

DT = 0.01
WAYPOINTS = np.array([[1.0, 1.0, 1.0], [2.0, 1.5, 1.2], [3.0, 1.0, 1.4], [4.0, 1.5, 1.2]],
                     np.float32)  # fmt: skip
OPEN = parse_map("boundary -50 -50 -50 50 50 50\n")
# The same path between two pillars: certification and the clearance terms have work to do.
PILLARS = parse_map(
    "boundary 0 0 0 5 3 3\nblock 2.4 2.0 0 2.6 3 3 0 0 0\nblock 2.4 0 0 2.6 0.5 3 0 0 0\n"
)
SMALL = ft.RefineConfig(
    enabled=True, steps=12, learning_rate=0.05, conditions=2, clearances=(0.05, 0.1)
)


def _padded(durations):
    wp, mask = spline.pad_path(WAYPOINTS, 8)
    d = np.zeros(8, np.float32)
    d[: len(durations)] = durations
    return jnp.asarray(wp), jnp.asarray(mask), jnp.asarray(d)


def _trials(steps, count=2):
    return ft.training_trials(jax.random.key(3), count, FlightConfig(offset=0.1), steps, DT)


def _refine(traj, world: World, config=SMALL):
    problem = ft.RefineProblem(
        trajectory=traj,
        waypoints=WAYPOINTS,
        gains=Gains.tuned(),
        start=WAYPOINTS[0],
        world=world,
        margin=0.1,
        key=jax.random.key(5),
        method="cubic",
        dt=DT,
        lead=0.3,
        disturbance=FlightConfig(offset=0.1),
    )
    return ft.refine(problem, config)


def _flights(steps, world: World, margin=0.1):
    """The flights of `_trials(steps)` from the first waypoint with the preset gains."""
    return ft.Flights(
        gains=Gains.tuned(),
        start=jnp.asarray(WAYPOINTS[0]),
        trials=_trials(steps),
        robot_space=ft.configuration_space(world, 0.0),
        cspace=ft.configuration_space(world, margin),
        margin=jnp.float32(margin),
        steps=jnp.int32(steps),
    )


def _retiming(wp, mask, d, flights):
    """The re-timing of (wp, mask, d) judged by `flights`, its joint searches starting from their
    gains."""
    return ft.Retiming(wp, mask, d, flights, params_from_gains(flights.gains))


def _settings(steps, config):
    return ft.RefineSettings(method="cubic", steps=steps, dt=DT, lead=0.3, config=config)


def test_reference_matches_the_missions_sampling_and_lead():
    wp, mask, d = _padded([1.2, 1.0, 1.3])
    traj = spline.cubic(wp, d, mask)
    steps, lead = 512, 0.3
    got = ft.reference_of(traj, steps, DT, lead)
    times = DT * np.arange(steps, dtype=np.float32)
    pos, vel, acc, _ = spline.evaluate(traj, times)
    moving = (times <= float(traj.duration))[:, None]
    plain = ro.make_reference(pos, jnp.where(moving, vel, 0.0), jnp.where(moving, acc, 0.0))
    want = ro.lead_feedforward(plain, lead, DT)
    np.testing.assert_allclose(got.pos, want.pos, atol=1e-6)
    np.testing.assert_allclose(got.vel, want.vel, atol=1e-6)
    np.testing.assert_allclose(got.acc, want.acc, atol=2e-4)


def test_penalty_is_zero_exactly_when_every_flight_keeps_within_the_thresholds():
    wp, mask, d = _padded([2.0, 2.0, 2.0])  # slow: a few cm of tracking error
    traj = spline.cubic(wp, d, mask)
    steps = ft.step_count(6.0, DT, 1.0)
    flights = _flights(steps, OPEN)

    def p(tolerance, clearance):
        config = ft.RefineConfig(tracking_tolerance=tolerance)
        return float(ft.penalty(traj, flights, clearance, _settings(steps, config)))

    assert p(1.0, 0.1) == 0.0  # 1 m tolerance, 50 m of room: nothing to pay
    assert p(0.0, 0.1) > 0.0  # any tracking error counts
    # A block across the path: the reference leaves the configuration space, which costs even
    # where the flights are not asked for any clearance.
    wall = parse_map("boundary 0 0 0 5 3 3\nblock 1.9 0 0 2.1 3 3 0 0 0\n")
    loose = ft.RefineConfig(tracking_tolerance=10.0)
    assert float(ft.penalty(traj, _flights(steps, wall), -10.0, _settings(steps, loose))) > 0.0


def test_a_step_of_larger_capacity_flies_the_same_penalty_and_gradient():
    """Flights of H steps in a compiled step of twice the capacity (capacity(H)): the trials
    drawn for the capacity begin with those drawn for H, and P and its gradient in the
    durations are those of a step of exactly H (to float32 rounding: two programs, whose
    rounding may move a step across one of the penalty's kinks, a relu, and a gradient entry by
    a few parts in 1e4)."""
    wp, mask, d = _padded([1.7, 1.6, 1.7])
    steps = ft.step_count(5.0, DT, 1.0)
    room = ft.capacity(steps)
    assert (steps, room) == (640, 1024)
    short, long = _trials(steps), _trials(room)
    np.testing.assert_array_equal(long.wind[:, :steps], short.wind)
    exact = _flights(steps, PILLARS)
    wide = dataclasses.replace(exact, trials=long)
    config = ft.RefineConfig(tracking_tolerance=0.0)

    def value_and_grad(flights, settings):
        def p(durations):
            return ft.penalty(spline.cubic(wp, durations, mask), flights, 0.1, settings)

        return jax.jit(jax.value_and_grad(p))(d)

    p_exact, g_exact = value_and_grad(exact, _settings(steps, config))
    p_wide, g_wide = value_and_grad(wide, _settings(room, config))
    assert float(p_exact) > 0.0
    np.testing.assert_allclose(p_wide, p_exact, rtol=1e-5)
    np.testing.assert_allclose(
        g_wide, g_exact, rtol=1e-3, atol=1e-6 * float(jnp.abs(g_exact).max())
    )


def test_a_neighbourhood_padded_to_the_shared_size_changes_no_penalty():
    """configuration_space(..., least=model.NEAR_LEAST): the two pillars padded to 32 blocks
    (the size the refinement's neighbourhoods share) give the penalty of their own 8."""
    wp, mask, d = _padded([1.7, 1.6, 1.7])
    steps = ft.step_count(5.0, DT, 1.0)
    traj = spline.cubic(wp, d, mask)
    settings = _settings(steps, ft.RefineConfig(tracking_tolerance=0.0))
    own = _flights(steps, PILLARS)
    shared = dataclasses.replace(
        own,
        robot_space=ft.configuration_space(PILLARS, 0.0, least=NEAR_LEAST),
        cspace=ft.configuration_space(PILLARS, 0.1, least=NEAR_LEAST),
    )
    assert own.cspace.num_blocks == 8 and shared.cspace.num_blocks == NEAR_LEAST == 32
    value = jax.jit(ft.penalty, static_argnums=3)
    np.testing.assert_allclose(
        value(traj, shared, 0.1, settings), value(traj, own, 0.1, settings), rtol=1e-6
    )


def _open_crawl(**settings):
    """Three 2 s segments in open space, where nothing binds: the Retiming, the RefineSettings
    of a durations-only RefineConfig(**settings) and that config."""
    wp, mask, d = _padded(np.array([2.0, 2.0, 2.0], np.float32))
    steps = ft.step_count(6.0, DT, 1.0)
    config = ft.RefineConfig(tracking_tolerance=10.0, clearances=(0.0,), gains=False, **settings)
    return _retiming(wp, mask, d, _flights(steps, OPEN)), _settings(steps, config), config


def test_with_nothing_binding_every_segment_reaches_the_speed_up_bound():
    """Zero penalty everywhere: only sum d is minimised, so each real segment ends on its bound
    d0 / max_speedup (the closed form), padded segments stay 0."""
    d0 = np.array([2.0, 2.0, 2.0], np.float32)
    problem, settings, config = _open_crawl(steps=12, learning_rate=0.3, patience=0)
    assert config.max_speedup == 1.25
    history, gains, pen = ft.refine_durations(problem, settings)
    assert history.shape == (1, 12, 8) and pen.shape == (1, 12)
    # Nothing binds: the gains have no gradient and stay where they started.
    assert gains.shape == (1, 12) + np.shape(Gains.tuned().stack())
    np.testing.assert_allclose(np.exp(gains[0, -1]), Gains.tuned().stack(), rtol=1e-6)
    history = history[0]
    assert np.all(np.asarray(pen) == 0.0)
    np.testing.assert_allclose(history[0, :3], d0, rtol=1e-6)  # the first iterate is the start
    np.testing.assert_allclose(history[-1, :3], d0 / 1.25, rtol=1e-5)
    assert np.all(history[:, 3:] == 0.0)
    assert np.all(np.diff(history[:, :3].sum(axis=1)) <= 1e-6)  # never slower on the way


def test_the_compiled_step_reads_none_of_the_host_fields():
    """RefineSettings.compiled() resets closed_loop.HOST_FIELDS and NUMERIC_FIELDS: settings
    that differ only in those share one compiled step, a field the step's program is built from
    is kept, the step traced with the original settings is the step traced with the compiled
    ones (it reads none of them), and the numbers it takes as arguments change its step."""
    problem, settings, config = _open_crawl(steps=12, learning_rate=0.3, patience=0)
    host = dataclasses.replace(
        config,
        steps=3,
        conditions=4,
        clearances=(0.1, 0.2),
        weight_start=1.0,
        weight_end=2.0,
        hold_s=0.5,
        backoffs=(0.5,),
        reach=3.0,
        feasible_penalty=0.1,
        patience=5,
        gains=True,
        learning_rate=0.1,
        gain_learning_rate=0.5,
        tracking_tolerance=0.2,
        clearance_weight=3.0,
        max_speedup=1.1,
        max_slowdown=2.0,
        gain_range=1.2,
    )
    names = {f.name for f in dataclasses.fields(config)}
    assert names >= set(ft.HOST_FIELDS) | set(ft.NUMERIC_FIELDS)
    assert {name for name in names if getattr(host, name) != getattr(config, name)} == set(
        ft.HOST_FIELDS + ft.NUMERIC_FIELDS
    ) - {"enabled"}
    other = dataclasses.replace(settings, config=host)
    assert other.compiled() == settings.compiled()
    assert ft._step_batch(other.compiled()) is ft._step_batch(settings.compiled())
    recomputing = dataclasses.replace(config, remat_steps=0)
    assert dataclasses.replace(settings, config=recomputing).compiled() != settings.compiled()
    params, state = ft._starts(problem, tuple(j for _, j in ft.searches(config)))

    def args(c):
        z = jnp.zeros(1)
        return (params, state, jnp.float32(3.0), z, z.astype(bool), params["gains"], ft.numbers(c))

    def traced(s):
        step = functools.partial(ft.refine_step, problem=problem, settings=s)
        axes = (0, 0, None, 0, 0, 0, None)
        return str(jax.make_jaxpr(jax.vmap(step, in_axes=axes))(*args(config)))

    assert traced(other) == traced(other.compiled())
    step = ft._step_batch(settings.compiled())
    ours, theirs = (step(*args(c), problem)[0]["durations"] for c in (config, host))
    assert not np.allclose(ours, theirs)  # another learning rate and box: another step


def test_the_search_stops_once_no_faster_feasible_iterate_came_for_patience_steps():
    """Nothing binds and Adam's large steps reach the speed-up bound within a few steps; from
    there every iterate repeats the bound's total, so none is faster: the run ends `patience`
    steps after the last faster one, long before config.steps, holding the same iterates as the
    full run up to there."""
    problem, settings, config = _open_crawl(steps=20, learning_rate=0.3, patience=3)
    history, _, _ = ft.refine_durations(problem, settings)
    full, _, _ = ft.refine_durations(
        problem, dataclasses.replace(settings, config=dataclasses.replace(config, patience=0))
    )
    assert full.shape[1] == 20 and history.shape[1] < 20
    totals = full[0].sum(axis=1)
    faster = np.flatnonzero(np.diff(np.minimum.accumulate(totals)) < -1e-3 * totals[0]) + 1
    assert history.shape[1] == faster[-1] + 1 + config.patience
    np.testing.assert_allclose(history[0], full[0, : history.shape[1]], rtol=1e-6)
    np.testing.assert_allclose(history[0, -1, :3], 2.0 / 1.25, rtol=1e-5)


def test_before_anything_faster_is_on_offer_every_step_runs():
    """No speed-up allowed (max_speedup 1): no iterate is ever faster than the start, so the
    patience never starts counting and all config.steps run."""
    problem, settings, _ = _open_crawl(steps=8, max_speedup=1.0, patience=2)
    history, _, _ = ft.refine_durations(problem, settings)
    assert history.shape[1] == 8


def test_refine_returns_only_faster_certified_timings():
    wp, mask = spline.pad_path(WAYPOINTS, 3)
    slow = spline.cubic(jnp.asarray(wp), jnp.full(3, 2.0, jnp.float32), jnp.asarray(mask))
    assert spline.certify(jax.device_get(slow), PILLARS, 0.1).all()
    out = _refine(jax.device_get(slow), PILLARS)
    assert out, "a 6 s crawl between two pillars has a faster feasible timing"
    totals = [float(np.sum(r.trajectory.durations)) for r in out]
    assert totals == sorted(totals) and max(totals) < 6.0
    for r in out:
        assert r.trajectory.durations.shape == (3,)
        assert spline.certify(r.trajectory, PILLARS, 0.1).all()
        assert r.clearance in SMALL.clearances
        # The same waypoints: the curve passes every one at its knot.
        pos, *_ = spline.evaluate(r.trajectory, np.asarray(r.trajectory.knot_times))
        np.testing.assert_allclose(pos, WAYPOINTS, atol=1e-4)


@pytest.mark.parametrize(
    "bad",
    [
        dict(steps=0),
        dict(clearances=()),
        dict(max_speedup=0.5),
        dict(mode="sideways"),
        dict(learning_rate=0.0),
        dict(reach=0.1),
        dict(gain_range=0.5),
        dict(gain_learning_rate=0.0),
    ],
)
def test_bad_settings_are_refused(bad):
    with pytest.raises(InputError):
        ft.RefineConfig(**bad)


#: Each stage's progress tag -> the wall-time keys it records, in the order the stages run.
WALL_TIME_STAGES = {
    "plan ": ("plan_compile", "plan"),
    "timing ": ("timing",),
    "candidates ": ("candidates_compile", "candidates"),
    "robust ": ("robust",),
    "stretch ": ("stretch",),
    "refine ": ("refine_optimise", "refine"),
    "fly ": ("flight_compile", "flight"),
}


def test_mission_stage_is_never_slower_and_a_replacement_passed_every_trial(tmp_path):
    from tests.test_mission import GOAL, SMALL_MAP, START

    room = tmp_path / "room.txt"
    room.write_text(SMALL_MAP)
    base = mission.MissionConfig(
        planners=2, iterations=400, refine=ft.RefineConfig(enabled=False), tune_gains=False
    )
    said = {"off": [], "on": []}
    off = mission.fly(room, START, GOAL, seed=1, config=base, progress=said["off"].append)
    on = mission.fly(
        room,
        START,
        GOAL,
        seed=1,
        config=mission.MissionConfig(planners=2, iterations=400, refine=SMALL, tune_gains=False),
        progress=said["on"].append,
    )
    assert off.success and on.success
    # The wall-time record holds every stage that ran (each says so in its progress line), in
    # the order they ran, and no other.
    for result, lines in ((off, said["off"]), (on, said["on"])):
        ran = {tag: any(line.startswith(tag) for line in lines) for tag in WALL_TIME_STAGES}
        want = [key for tag, keys in WALL_TIME_STAGES.items() if ran[tag] for key in keys]
        assert list(result.wall_times) == want, (list(result.wall_times), lines)
        assert all(s >= 0.0 for s in result.wall_times.values())
        assert result.summary()["wall_times_s"] == result.wall_times
    assert "refine" in on.wall_times and "refine" not in off.wall_times
    assert on.summary()["flight_time_s"] <= off.summary()["flight_time_s"] + 1e-6
    kept = on.candidates[on.trials[on.chosen].candidate]
    if kept.refined_clearance is not None:  # replaced: sooner, and robust in every trial
        assert on.robust_safe_fraction == 1.0
        assert on.trials[on.chosen].goal_time_s < off.trials[off.chosen].goal_time_s
        assert on.summary()["refined_clearance_m"] == kept.refined_clearance
        assert spline.certify(kept.trajectory, on.world, on.margin).all()


def test_blocks_beyond_reach_change_nothing_and_large_maps_refine():
    """200 cubes far off the path (a map the mission flies through a broad phase) give the same
    refined timings as the two pillars alone."""
    wp, mask = spline.pad_path(WAYPOINTS, 3)
    slow = jax.device_get(
        spline.cubic(jnp.asarray(wp), jnp.full(3, 2.0, jnp.float32), jnp.asarray(mask))
    )
    cubes = "".join(
        f"block {x} {y} 0 {x + 0.1} {y + 0.1} 0.1 0 0 0\n"
        for x in range(20, 40)
        for y in range(20, 30)
    )
    text = "boundary 0 0 0 40 30 3\nblock 2.4 2.0 0 2.6 3 3 0 0 0\nblock 2.4 0 0 2.6 0.5 3 0 0 0\n"
    many, few = parse_map(text + cubes), parse_map(text)
    assert mission.flight_world(many).grid is not None
    got, want = _refine(slow, many), _refine(slow, few)
    assert got and len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_array_equal(g.trajectory.durations, w.trajectory.durations)
        assert g.clearance == w.clearance and g.penalty == w.penalty


def test_picks_offers_the_fastest_feasible_iterate_and_its_back_offs():
    config = ft.RefineConfig(backoffs=(1 / 3, 2 / 3), feasible_penalty=1e-4)
    totals = np.array([10.0, 9.5, 9.0, 8.5, 8.0, 7.0, 6.5])
    pen = np.array([0.5, 0.4, 0.3, 0.2, 0.1, 0.6, 0.0])  # 7.0 s does worse than the start
    # Feasible and faster: 9.5, 9.0, 8.5, 8.0, 6.5; the back-offs aim at 7.67 and 8.83 s.
    assert ft.picks(totals, pen, 10.0, config) == [6, 4, 2]
    assert ft.picks(totals, np.full(7, 1.0) + np.arange(7), 10.0, config) == []  # none feasible
    assert ft.picks(np.full(3, 10.0), np.zeros(3), 10.0, config) == []  # none faster
    assert ft.picks(totals, pen, 10.0, ft.RefineConfig(backoffs=())) == [6]


def test_keeping_or_recomputing_the_flights_intermediates_gives_the_same_step():
    """Reverse mode stores each step's intermediates (flights up to remat_steps) or recomputes
    them (remat_steps=0): the same gradient, so the same Adam step."""
    wp, mask, d = _padded(np.array([0.6, 0.6, 0.6], np.float32))
    steps = ft.step_count(1.8, DT, 1.0)
    problem = _retiming(wp, mask, d, _flights(steps, PILLARS))
    outs = []
    for remat_steps in (8192, 0):
        # The joint search test's settings (one program for both at 8192).
        config = ft.RefineConfig(
            steps=2, tracking_tolerance=0.0, remat_steps=remat_steps, gain_learning_rate=0.2
        )
        # One joint search: _step_batch's leading axis of searches holds one.
        params = jax.tree_util.tree_map(lambda x: x[None], ft.start_params(problem, joint=True))
        state = jax.vmap(ft._ADAM.init)(params)
        step = ft._step_batch(_settings(steps, config).compiled())
        outs.append(
            step(
                params,
                state,
                jnp.float32(30.0),
                jnp.full(1, 0.05, jnp.float32),
                jnp.ones(1, bool),
                params["gains"],
                ft.numbers(config),
                problem,
            )
        )
    (kept, _, _, _, p_kept), (recomputed, _, _, _, p_recomputed) = outs
    assert float(p_kept[0]) > 0.0  # the tracking term binds: the gradient has work to do
    for name in ("durations", "gains"):
        np.testing.assert_allclose(kept[name], recomputed[name], rtol=1e-6, atol=1e-7)
    # float32 rounding: the two programs' flights round alike to a few units in the last place.
    np.testing.assert_allclose(p_kept, p_recomputed, rtol=1e-5)


def test_the_joint_search_moves_the_gains_within_their_range_beside_a_durations_only_one():
    """A timing too fast for the gains: the tracking term binds. With RefineConfig.gains each
    threshold has two searches in one call: durations only (the gains the start's at every
    iterate, the same durations as a call without the joint search) and joint (the gains move,
    each within gain_range of its start, the box of the search)."""
    wp, mask, d = _padded(np.array([0.6, 0.6, 0.6], np.float32))
    steps = ft.step_count(1.8, DT, 1.0)
    config = ft.RefineConfig(
        steps=6,
        tracking_tolerance=0.0,
        clearances=(0.05,),
        gains=True,
        gain_learning_rate=0.2,
        patience=0,
    )
    assert ft.searches(config) == ((0.05, False), (0.05, True))
    problem = _retiming(wp, mask, d, _flights(steps, PILLARS))
    durations, log_gains, pen = ft.refine_durations(problem, _settings(steps, config))
    alone, _, _ = ft.refine_durations(
        problem, _settings(steps, dataclasses.replace(config, gains=False))
    )
    start = np.log(Gains.tuned().stack())
    moved = np.abs(log_gains - start)
    assert float(pen[1, 0]) > 0.0
    np.testing.assert_allclose(moved[0], 0.0, atol=1e-6)
    # Two programs' float32 rounding, grown over Adam's normalised steps: a few parts in 10^4.
    np.testing.assert_allclose(durations[0], alone[0], rtol=1e-3)
    assert moved[1, -1].max() > 0.1  # Adam's steps of 0.2 moved them
    assert moved[1].max() <= np.log(config.gain_range) + 1e-5
    # The joint search starts from (and stays within gain_range of) Retiming.joint_start: here
    # the report's gains in the preset's schedule shape; the durations-only one keeps the preset.
    report = np.asarray(params_from_gains(shaped_like(Gains.report(), Gains.tuned())))
    other = dataclasses.replace(problem, joint_start=report)
    _, from_report, _ = ft.refine_durations(other, _settings(steps, config))
    np.testing.assert_allclose(from_report[0], log_gains[0], atol=1e-6)
    np.testing.assert_allclose(from_report[1, 0], report, atol=1e-6)
    assert np.abs(from_report[1] - report).max() <= np.log(config.gain_range) + 1e-5

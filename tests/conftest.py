"""A strict test session (rank promotion raises, warnings are errors via pyproject) with JAX's
persistent compilation cache, and the package's own data (the course's maps and helix) as
fixtures: nothing here reaches outside the repository."""

from __future__ import annotations

import os
from pathlib import Path

# The suite compiles with LLVM at -O0 and XLA's classic CPU emitters (XLA_FLAGS, before JAX
# starts; the processes the tests start inherit it): most of a cold run is compiling, and the
# tests' programs run for little time. Together the two flags halve a flight's compile (a
# 100-step flight's value and gradient: 2.1 s against 4.3 s at -O0 alone) and cut the planner's
# (6.9 s against 9.1 s on the forest). The compiled programs compute the same functions; their
# float32 rounding may differ from the commands' (-O3, the planner with the newer emitters) in
# the last places. `XLA_FLAGS=--xla_backend_optimization_level=3 make test` (any XLA_FLAGS that
# names a level) tests with XLA's defaults instead.
_OPT_LEVEL = "--xla_backend_optimization_level"
_SUITE_FLAGS = f"{_OPT_LEVEL}=0 --xla_cpu_use_fusion_emitters=false"
if _OPT_LEVEL not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_SUITE_FLAGS}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402

from p2a_jax.output import io  # noqa: E402
from p2a_jax.runtime import trace_cache  # noqa: E402
from p2a_jax.world import builtin  # noqa: E402

jax.config.update("jax_numpy_rank_promotion", "raise")
_cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "p2a_jax" / "jax-tests"
_cache.mkdir(parents=True, exist_ok=True)
jax.config.update("jax_compilation_cache_dir", str(_cache))
# Every executable is kept, the small ones too (as the commands keep theirs): a re-run would
# otherwise compile again the suite's many small programs (2321 of the 2933 it compiles take
# under 0.1 s, counted by a jax.monitoring listener over one cold run).
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

#: The end-to-end runs (missions, commands that fly, notebooks, processes) and the tests that
#: compile for longest (about 2 s or more each on the 2-core CPU), by file or by test: `make test`
#: runs them, `make test-fast` (pytest -m "not slow", the edit-test loop) leaves them out.
SLOW = (
    "test_mission.py",
    "test_retune.py",
    "test_notebooks.py",
    "test_distributed.py",
    "test_flight_rules.py",
    "test_robust.py::test_a_fast_candidate_failing_one_re_flight_is_stretched_until_it_passes",
    "test_robust.py::test_a_goal_that_cannot_be_held_is_judged_until_the_flight_settles",
    "test_closed_loop.py::test_mission_stage_is_never_slower_and_a_replacement_passed_every_trial",
    "test_closed_loop.py::test_the_joint_search_moves_the_gains_within_their_range_beside",
    "test_closed_loop.py::test_keeping_or_recomputing_the_flights_intermediates_gives_the_same",
    "test_closed_loop.py::test_refine_returns_only_faster_certified_timings",
    "test_closed_loop.py::test_with_nothing_binding_every_segment_reaches_the_speed_up_bound",
    "test_closed_loop.py::test_the_compiled_step_reads_none_of_the_host_fields",
    "test_closed_loop.py::test_penalty_is_zero_exactly_when_every_flight_keeps_within",
    "test_endpoints.py::test_plan_fly_and_sweep_accept_the_start_and_start_there",
    "test_cli.py::test_track_disturbance_options_change_the_flight_as_stated",
    "test_cli.py::test_plan_steering_report_keeps_edges_short_and_connect_joins_long_ones",
    "test_cli_safety.py::test_a_run_folder_is_replaced_with_the_umask_and_a_marker",
    "test_cli_safety.py::test_sigterm_while_writing_figures_keeps_the_old_result",
    "test_rollout.py::test_window_truncates_the_gradient_and_keeps_the_flight",
    "test_rollout.py::test_fly_batch_is_differentiable_in_the_gains",
    "test_rollout.py::test_compiler_options_change_speed_not_results",
    "test_rollout.py::test_gradient_matches_central_differences_in_float64",
    "test_sweep.py::test_sharded_equals_unsharded_on_four_devices",
    "test_rrt_star.py::test_planners_sharded_over_two_devices_equal_one_device",
    "test_planning.py::test_rounds_double_the_iterations_until_solved",
    "test_broadphase.py::test_grid_matches_the_exact_references",
    "test_broadphase.py::test_benchmark_runs_at_small_size",
    "test_blender.py",
    "tuning/test_tuning_pipeline.py",
    "tuning/test_gain_oracle.py",
    "tuning/test_per_flight.py::test_tuning_lowers_a_poor_starts_error_on_fresh_conditions",
    "tuning/test_tuning_optimiser.py",
    "tuning/test_gain_refine.py",
    "tuning/test_tuning_flight.py::test_gradient_matches_central_differences",
    "tuning/test_tuning_flight.py::test_gain_margin_flies_every_other_flight_with_higher_gains",
    "tuning/test_per_flight.py::test_plain_gains_shaped_like_a_schedule_fly_as_themselves",
    "tuning/test_tuning_search.py::test_random_search_is_the_best_of_its_candidates",
    "tuning/test_envelope.py::test_splits_are_disjoint_seeded_and_hovers_start_at_their_offsets",
    "test_spline.py::test_refine_leaves_no_collision_and_respects_limits",
    "test_closed_loop.py::test_blocks_beyond_reach_change_nothing_and_large_maps_refine",
    "test_durations.py::test_the_pure_optimiser_is_scale_free_and_meets_the_envelope",
    "test_rrt_star.py::test_course_problems_solved_near_the_taut_optimum",
    "test_sweep.py::test_table_rows_are_the_flights_they_name",
    "test_cli.py::test_quiet_prints_nothing_and_figures_take_format_and_dpi",
    "test_cli_safety.py::test_overwrite_replaces_a_foreign_folder",
    "test_cli_safety.py::test_an_existing_file_is_refused_and_replaced_only_with_overwrite",
    "test_maps.py::test_project_problems_are_solvable",
    "test_devices.py",
    "test_rollout.py::test_vmapped_rollout_equals_a_loop_of_single_rollouts",
    "test_rrt_star.py::test_plan_many_equals_per_key_plan",
    "tuning/test_tuning_flight.py::test_the_loss_flies_the_baseline_on_the_same_flights",
    "test_broadphase.py::test_hundred_thousand_blocks",
    "test_rollout.py::test_a_flight_of_fewer_steps_flies_them_in_a_longer_program",
    "tuning/test_tuning_flight.py::test_skip_padding_scores_a_padded_batch_as_at_its_own_length",
    "test_closed_loop.py::test_a_step_of_larger_capacity_flies_the_same_penalty_and_gradient",
    "test_closed_loop.py::test_the_search_stops_once_no_faster_feasible_iterate_came_for",
    "test_closed_loop.py::test_before_anything_faster_is_on_offer_every_step_runs",
)


def pytest_collection_modifyitems(items):
    for item in items:
        test = item.nodeid.removeprefix("tests/")
        if any(
            test == s or test.startswith((s + "::", s + "[")) or test.startswith(s) for s in SLOW
        ):
            item.add_marker(pytest.mark.slow)


REPO = Path(__file__).resolve().parent.parent
PROJECT_MAPS = REPO / "maps"
#: The course's sample problems (facts of the course), as the package ships them.
COURSE_PROBLEMS = ("map1", "map2", "map3", "map4")


#: The session's compilation cache settings (above), which a command run in this process changes.
_CACHE_SETTINGS = {
    name: getattr(jax.config, name)
    for name in (
        "jax_compilation_cache_dir",
        "jax_persistent_cache_min_compile_time_secs",
        "jax_persistent_cache_min_entry_size_bytes",
    )
}


@pytest.fixture(autouse=True)
def _session_caches():
    """Every test starts with the session's caches: a command run in this process (cli.main)
    turns on the trace cache and points JAX at the command's own compilation cache, for the
    rest of the process, and later tests would then compile through kept executables."""
    yield
    trace_cache.enable(None)
    for name, value in _CACHE_SETTINGS.items():
        if getattr(jax.config, name) != value:
            jax.config.update(name, value)


@pytest.fixture(scope="session")
def builtin_maps() -> Path:
    """The package's maps folder: the project's and the course's maps and their problems.txt."""
    return builtin.maps_folder()


@pytest.fixture(scope="session")
def course_problems() -> list:
    """The course's four sample problems (problems.Problem), from the package data."""
    problems = io.read_problems(builtin.problems_path())
    return [p for p in problems if p.name in COURSE_PROBLEMS]


@pytest.fixture(scope="session")
def course_helix_csv() -> Path:
    """The course's MP.csv, as the package ships it."""
    return builtin.course_helix_path()


@pytest.fixture(scope="session")
def project_maps() -> Path:
    return PROJECT_MAPS


@pytest.fixture
def lowerings():
    """How many modules JAX lowers (a listener on its lowering events)."""
    seen = []

    def listen(event, duration, **_):
        if event == "/jax/core/compile/jaxpr_to_mlir_module_duration":
            seen.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listen)
    yield seen
    jax.monitoring.unregister_event_duration_listener(listen)

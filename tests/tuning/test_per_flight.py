"""Per-flight tuning: the search lowers a poor start's error on conditions it never saw, and the
acceptance rule keeps a start unless the tuned gains are no worse on every count."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from p2a_jax import tuning
from p2a_jax.flight import control
from p2a_jax.flight.gains import scale_gains
from p2a_jax.tuning import per_flight

# A 1.5 s hover from a start 0.3 m away (a step response, where the gains set how fast the
# error closes; mass, thrust and wind kept nominal), flown in windows of 40 steps.
FLIGHT = tuning.FlightConfig(
    feedforward_lead=0.0, offset=0.3, mass_range=0.0, thrust_range=0.0, wind_mean=0.0,
    wind_sigma=0.0,
)  # fmt: skip
SMALL = per_flight.PerFlightConfig(
    steps=8, learning_rate=0.2, batch=2, window=40, val_every=2, patience=0, val_conditions=2,
    held_out=3,
)  # fmt: skip


def hover_reference():
    reference, _ = tuning.hover((0.0, 0.0, 1.0), 1.5)
    return reference


def test_tuning_lowers_a_poor_starts_error_on_fresh_conditions():
    reference = hover_reference()
    poor = scale_gains(control.Gains.report(), 0.3)  # sluggish: the error closes slowly
    result = per_flight.tune_on_reference(
        reference, jax.random.key(0), flight=FLIGHT, config=SMALL, starts={"poor": poor}
    )
    assert result.source == "tuned" and result.chosen == "tuned from poor"
    # Judged again on conditions neither the search nor the acceptance test drew.
    scenarios = per_flight._scenario_set(reference, None, SMALL.window)
    objective = tuning.ObjectiveConfig(horizon=scenarios.num_samples, window=SMALL.window)
    fresh = tuning.draw_conditions(jax.random.key(123), FLIGHT, (1, 6), scenarios.num_samples)

    def rmse(gains):
        stats = tuning.evaluate_gains(gains, scenarios, fresh, FLIGHT, objective)
        return float(np.mean(stats.pos_rmse))

    assert rmse(result.gains) < 0.9 * rmse(poor)
    held = result.held_out_rmse()
    assert set(held) == {"poor", "tuned from poor"} and held["tuned from poor"] < held["poor"]
    assert result.tuning_s > 0


def _candidate(name, mean, tail, crashes=0):
    return per_flight.GainCandidate(name, None, mean, tail, crashes)


@pytest.mark.parametrize(
    "tuned, kept",
    [
        ([("tuned from preset", 0.045, 0.055)], "tuned from preset"),  # better on both counts
        ([("tuned from preset", 0.040, 0.090)], "preset"),  # better mean, a worse tail
        ([("tuned from preset", 0.060, 0.060)], "preset"),  # worse on average than the preset
        ([("tuned from preset", 0.050, 0.060)], "preset"),  # a tie: the search's own start
        ([("tuned from report", 0.010, 0.010, 1)], "preset"),  # crashed once
        (
            [("tuned from preset", 0.049, 0.059), ("tuned from report", 0.046, 0.058)],
            "tuned from report",
        ),
        ([], "preset"),
    ],
)
def test_the_acceptance_rule_keeps_the_better_start_unless_tuned_gains_win_on_every_count(
    tuned, kept
):
    starts = [_candidate("preset", 0.05, 0.06), _candidate("report", 0.10, 0.12)]
    assert per_flight.accept(starts, [_candidate(*c) for c in tuned]).name == kept


def test_where_every_start_crashes_the_fewest_crashes_win_then_the_lower_error():
    starts = [_candidate("preset", 8.5, 9.0, 6), _candidate("report", 4.0, 6.0, 3)]
    assert per_flight.accept(starts, [_candidate("tuned from report", 3.0, 5.0, 4)]).name == (
        "report"
    )
    assert per_flight.accept(starts, [_candidate("tuned from report", 3.0, 5.0, 3)]).name == (
        "tuned from report"
    )


@pytest.mark.parametrize("mean, kept", [(0.04901, "preset"), (0.0489, "tuned from preset")])
def test_a_required_improvement_is_a_share_of_every_starts_mean(mean, kept):
    """min_improvement 2%: 0.04901 m (1.98% below the preset's 0.05 m) is refused, 0.0489 m
    (2.2% below) kept; without the requirement both are kept."""
    starts = [_candidate("preset", 0.05, 0.06), _candidate("report", 0.10, 0.12)]
    tuned = [_candidate("tuned from preset", mean, 0.059)]
    assert per_flight.accept(starts, tuned, improvement=0.02).name == kept
    assert per_flight.accept(starts, tuned).name == "tuned from preset"


def test_plain_gains_shaped_like_a_schedule_fly_as_themselves():
    reference = hover_reference()
    scenarios = per_flight._scenario_set(reference, None, SMALL.window)
    objective = tuning.ObjectiveConfig(horizon=scenarios.num_samples, window=SMALL.window)
    conds = tuning.draw_conditions(jax.random.key(4), FLIGHT, (1, 2), scenarios.num_samples)
    report = control.Gains.report()
    shaped = per_flight.shaped_like(report, control.Gains.tuned())
    assert isinstance(shaped, control.GainSchedule) and shaped.num_rows == 2
    plain = tuning.evaluate_gains(report, scenarios, conds, FLIGHT, objective).pos_rmse
    table = tuning.evaluate_gains(shaped, scenarios, conds, FLIGHT, objective).pos_rmse
    np.testing.assert_allclose(table, plain, rtol=1e-5)


def test_the_tail_is_the_mean_of_the_worst_quarter():
    values = np.array([0.1, 0.5, 0.2, 0.9, 0.3, 0.4, 0.8, 0.6])
    assert per_flight.tail_mean(values) == pytest.approx((0.9 + 0.8) / 2)
    assert per_flight.tail_mean(np.array([0.3, 0.1, 0.2])) == pytest.approx(0.3)

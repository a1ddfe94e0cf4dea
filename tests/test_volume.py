"""world/volume.py: the numpy free-volume estimate against hand-worked volumes and against the
JAX estimator (geometry.free_volume_fraction) on random maps, within the Monte Carlo error."""

from __future__ import annotations

import jax
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from p2a_jax.world import geometry
from p2a_jax.world.model import inflate, make_world
from p2a_jax.world.volume import free_fraction

SAMPLES = 1 << 16


def sigma(p: float, n: int = SAMPLES) -> float:
    """The standard error of a fraction p estimated from n points."""
    return max(np.sqrt(p * (1 - p) / n), 0.5 / n)


def test_an_empty_box_is_all_free_and_a_full_one_none():
    box = [0, 0, 0, 2, 3, 4]
    assert free_fraction(box, np.zeros((0, 6)), samples=SAMPLES) == 1.0
    assert free_fraction(box, np.asarray([[-1, -1, -1, 3, 4, 5]]), samples=SAMPLES) == 0.0


def test_one_block_leaves_what_hand_arithmetic_leaves():
    # Half the box in x, a third in y, all of z: 1/6 taken.
    box, block = [0, 0, 0, 2, 3, 1], [[0, 0, 0, 1, 1, 1]]
    got = free_fraction(box, block, samples=SAMPLES)
    assert abs(got - 5 / 6) < 4 * sigma(5 / 6)
    # Grown by 0.25 m with the boundary shrunk as much: the block [-.25, 1.25] x [-.25, 1.25]
    # in a box [.25, 1.75] x [.25, 2.75] x [.25, .75] takes 1 x 1 of its 1.5 x 2.5 floor.
    grown = free_fraction(box, block, 0.25, samples=SAMPLES)
    assert abs(grown - (1 - 1 / 3.75)) < 4 * sigma(1 - 1 / 3.75)


def test_no_room_left_is_zero():
    assert free_fraction([0, 0, 0, 1, 1, 0.4], np.zeros((0, 6)), (0.15, 0.15, 0.25)) == 0.0


def test_the_same_seed_gives_the_same_estimate():
    blocks = [[1, 1, 0, 2, 2, 3]]
    a = free_fraction([0, 0, 0, 4, 4, 3], blocks, seed=3, samples=SAMPLES)
    assert a == free_fraction([0, 0, 0, 4, 4, 3], blocks, seed=3, samples=SAMPLES)


@st.composite
def box_maps(draw):
    count = draw(st.integers(0, 12))
    lo = np.asarray(draw(st.lists(st.floats(-1, 9), min_size=3 * count, max_size=3 * count)))
    size = np.asarray(draw(st.lists(st.floats(0.1, 4), min_size=3 * count, max_size=3 * count)))
    lo, size = lo.reshape(-1, 3), size.reshape(-1, 3)
    return np.concatenate([lo, lo + size], axis=1), draw(st.floats(0.0, 0.4))


@settings(max_examples=15, deadline=None)
@given(box_maps())
def test_it_agrees_with_the_jax_estimate(data):
    blocks, margin = data
    boundary = np.asarray([0, 0, 0, 10, 8, 5], np.float64)
    world = make_world(boundary, blocks)
    grow = np.asarray((0.15, 0.15, 0.25)) + margin
    for g, w in ((0.0, world), (grow, inflate(world, margin=margin))):
        want = float(geometry.free_volume_fraction(w, jax.random.key(1), SAMPLES))
        got = free_fraction(boundary, blocks, g, samples=SAMPLES)
        # Two independent estimates of the same fraction: their difference has sqrt(2) sigma.
        assert got == pytest.approx(want, abs=5 * np.sqrt(2) * sigma(want) + 1e-6)

"""certificate.py: `certify_many` gives every curve of a batch the answer `certify` gives it alone
(curves of different bounds, so of different sample counts, with and without a broad phase)."""

from __future__ import annotations

import jax
import numpy as np

from p2a_jax.trajectory import certificate, fitting
from p2a_jax.world import broadphase
from p2a_jax.world.model import ROBOT_HALF_EXTENTS, make_world, pow2_bucket

SIZE = 12.0


def _curves(rng, count: int, segments: int = 6):
    """`count` cubic splines through random waypoints, each spread over its own span (a wide one
    bends more in its normalised time: a larger bound, more samples), stacked on a leading axis."""
    span = rng.uniform(0.5, 5.0, (count, 1, 1))
    wp = (SIZE / 2 + span * rng.uniform(-1.0, 1.0, (count, segments + 1, 3))).astype(np.float32)
    durations = rng.uniform(0.5, 1.5, (count, segments)).astype(np.float32)
    mask = np.ones((count, segments), bool)
    mask[0, -2:] = False  # a padded curve too
    durations[0, -2:] = 0.0
    return jax.device_get(jax.vmap(fitting.cubic)(wp, durations, mask))


def test_a_batch_is_certified_as_each_curve_alone():
    rng = np.random.default_rng(3)
    blocks = []
    for _ in range(40):
        lo = rng.uniform(0.0, SIZE - 1.0, 3)
        blocks.append(np.concatenate([lo, lo + rng.uniform(0.2, 1.0, 3)]))
    world = make_world([0, 0, 0, SIZE, SIZE, SIZE], np.asarray(blocks))
    gridded = broadphase.with_grid(world, reach=np.asarray(ROBOT_HALF_EXTENTS) + 0.3)
    trajs = _curves(rng, 7)
    for w in (world, gridded):
        got = certificate.certify_many(trajs, w, 0.1)
        alone = [
            certificate.certify(jax.tree_util.tree_map(lambda x, i=i: x[i], trajs), w, 0.1)
            for i in range(7)
        ]
        np.testing.assert_array_equal(got, np.stack(alone))
    bounds = np.asarray(jax.vmap(certificate._max_second_derivative)(trajs))
    need = np.ceil(np.sqrt(bounds / (8 * 0.005))) + 1  # certify's sample count, before its bucket
    assert len({pow2_bucket(int(n), 16) for n in need}) > 1  # several sample counts in one batch
    assert 0 < got.sum() < got.size  # some segments proven free, some not


def test_a_batch_in_open_space_is_free():
    trajs = _curves(np.random.default_rng(4), 3)
    world = make_world([-100, -100, -100, 100, 100, 100], np.zeros((0, 6)))
    assert certificate.certify_many(trajs, world, 0.0).all()

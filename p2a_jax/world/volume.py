"""How much of a map is free, estimated with numpy alone (no JAX), so `p2a check-map` answers
before the numeric code loads.

    free_fraction(boundary, blocks, grow=0, samples=2**18, seed=0) -> float in [0, 1]

Monte Carlo: `samples` uniform points in the boundary box (shrunk by `grow`: the configuration
space's), each free unless strictly inside some block (grown by `grow`). Points are sorted by x
once, so each block tests only the points of its own x slab: O(samples log samples + the slabs'
points), a few ms for the course maps and ~0.1 s for thousands of thin pillars. The standard
error is at most 0.5 / sqrt(samples) (0.001 at the default).
"""

from __future__ import annotations

import numpy as np


def free_fraction(boundary, blocks, grow=0.0, samples: int = 1 << 18, seed: int = 0) -> float:
    """The share of the boundary box that is free, in [0, 1].

    Args:
      boundary: (6,) m, [xmin, ymin, zmin, xmax, ymax, zmax].
      blocks: (B, 6) m, one box per row, same layout.
      grow: m, () or (3,): every block grows by it and the boundary shrinks by it on each side
        (the robot cuboid's half extents plus a margin give the configuration space).
      samples: Monte Carlo points.
      seed: their numpy seed (same inputs and seed: same estimate).

    Returns:
      0.0 when the shrunk boundary has no room left; otherwise the estimate.
    """
    boundary = np.asarray(boundary, np.float64)
    blocks = np.asarray(blocks, np.float64).reshape(-1, 6)
    grow = np.broadcast_to(np.asarray(grow, np.float64), (3,))
    lo, hi = boundary[:3] + grow, boundary[3:] - grow
    if np.any(hi <= lo):
        return 0.0
    points = lo + np.random.default_rng(seed).random((samples, 3)) * (hi - lo)
    points = points[np.argsort(points[:, 0], kind="stable")]
    xs = points[:, 0]
    inside = np.zeros(samples, bool)
    b_lo, b_hi = blocks[:, :3] - grow, blocks[:, 3:] + grow
    first = np.searchsorted(xs, b_lo[:, 0], side="right")
    last = np.searchsorted(xs, b_hi[:, 0], side="left")
    for i in np.flatnonzero(last > first):
        slab = points[first[i] : last[i]]
        inside[first[i] : last[i]] |= np.all(
            (slab[:, 1:] > b_lo[i, 1:]) & (slab[:, 1:] < b_hi[i, 1:]), axis=1
        )
    return float(1.0 - inside.mean())

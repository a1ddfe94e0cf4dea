"""A float64 Liang-Barsky segment test against a configuration space, the independent reference
test_rrt_star.py and test_shorten.py check planned and shortened paths with."""

from __future__ import annotations

import numpy as np


def ref_segment_free(a, b, cspace) -> bool:
    """Float64 Liang-Barsky: the segment a-b misses every closed block and both ends are strictly
    inside the boundary (free space is open)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    lo = np.asarray(cspace.boundary[:3], np.float64)
    hi = np.asarray(cspace.boundary[3:], np.float64)
    for p in (a, b):
        if not (np.all(p > lo) and np.all(p < hi)):
            return False
    d = b - a
    for box in np.asarray(cspace.blocks, np.float64):
        t0, t1, hit = 0.0, 1.0, True
        for k in range(3):
            if d[k] == 0.0:
                if a[k] < box[k] or a[k] > box[k + 3]:
                    hit = False
                    break
                continue
            ta, tb = (box[k] - a[k]) / d[k], (box[k + 3] - a[k]) / d[k]
            t0, t1 = max(t0, min(ta, tb)), min(t1, max(ta, tb))
            if t0 > t1:
                hit = False
                break
        if hit:
            return False
    return True

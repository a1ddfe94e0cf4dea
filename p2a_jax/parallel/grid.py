"""One axis of a gain grid (`p2a sweep gains --grid`), numpy only: the command line parses it
before JAX loads; distributed.gain_points turns the axes into gain sets."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class GridAxis:
    """One axis of a gain grid: the values one gain takes on some of its x, y, z components.

    Attributes:
      spec: the text it was given as (e.g. "pos_kp.xy=0.5:4:8"), also its column name's source.
      field: a control.GAIN_NAMES entry.
      axes: which components it sets, indices into (x, y, z), ascending.
      values: (V,) the values, >= 0 (units of the gain: see control.Gains).
    """

    spec: str
    field: str
    axes: tuple[int, ...]
    values: np.ndarray

    @property
    def name(self) -> str:
        """The column name: field, with the components unless all three ("pos_kp.xy")."""
        suffix = "" if self.axes == (0, 1, 2) else "." + "".join("xyz"[a] for a in self.axes)
        return self.field + suffix

"""Box geometry for drawing the map: a box's faces and edges in 3D, its projection on two world
axes, and the inflated blocks cut at the boundary. Plain numpy; draws nothing.

`Boxes` is what a figure reads of a World (its boundary, blocks and colours) in numpy alone: a
World pickles with JAX behind it, so the CLI's figure helper process (cli/drawing.py) is handed
`Boxes.of(world)` and never imports JAX.

A box is (6,) or (B, 6) [x0, y0, z0, x1, y1, z1] in m.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only: drawing needs numpy, not JAX
    from p2a_jax.world.model import World


@dataclasses.dataclass(frozen=True)
class Boxes:
    """A World's boundary (6,) m, blocks (B, 6) m and colours (B, 3) 0-255 as numpy arrays: every
    plotting function that takes a World takes this too."""

    boundary: np.ndarray
    blocks: np.ndarray
    colors: np.ndarray

    @property
    def num_blocks(self) -> int:
        return self.blocks.shape[0]

    @classmethod
    def of(cls, world) -> Boxes:
        """The boxes of `world` (a World, on the device or the host), read back to numpy."""
        return cls(*(np.asarray(x) for x in (world.boundary, world.blocks, world.colors)))


def _box_faces(box) -> list:
    """The six (4, 3) faces of one box: bottom, top, then the four sides."""
    x0, y0, z0, x1, y1, z1 = box
    c = np.array(
        [
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y1, z0],
            [x0, y1, z0],
            [x0, y0, z1],
            [x1, y0, z1],
            [x1, y1, z1],
            [x0, y1, z1],
        ]
    )
    idx = [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 3, 7, 4]]
    return [c[i] for i in idx]


def _box_edges(box) -> list:
    """The twelve edges of one box, each [(3,), (3,)] its two ends."""
    faces = _box_faces(box)
    edges = []
    for f in faces[:2]:
        edges += [[f[i], f[(i + 1) % 4]] for i in range(4)]
    edges += [[faces[0][i], faces[1][i]] for i in range(4)]
    return edges


def _rectangles(boxes: np.ndarray, i: int, j: int) -> np.ndarray:
    """(B, 6) boxes -> (B, 4, 2) the corners of their projections on world axes i, j."""
    lo_i, lo_j, hi_i, hi_j = boxes[:, i], boxes[:, j], boxes[:, i + 3], boxes[:, j + 3]
    return np.stack(
        [np.column_stack(c) for c in ((lo_i, lo_j), (hi_i, lo_j), (hi_i, hi_j), (lo_i, hi_j))],
        axis=1,
    )


def _inside(inflated: World, boundary: np.ndarray) -> np.ndarray:
    """(B, 6) the inflated blocks cut at the boundary: outside it nothing flies anyway, and an
    outline crossing the boundary's would blur both."""
    boxes = np.asarray(inflated.blocks, np.float64).reshape(-1, 6)
    lo, hi = boundary[:3], boundary[3:]
    return np.concatenate([np.clip(boxes[:, :3], lo, hi), np.clip(boxes[:, 3:], lo, hi)], axis=1)

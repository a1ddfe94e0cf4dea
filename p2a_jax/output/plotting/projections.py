"""The map projected on a plane in a 2D axes (`draw_world_2d`): the top view (xy) and the side
views (xz, yz) drawn beside a 3D view, blocks as filled rectangles in the style's colours, the
inflated blocks as dashed outlines and the boundary as a black rectangle, at equal aspect.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from matplotlib.collections import PolyCollection
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator

from p2a_jax.output.plotting.boxes import _inside, _rectangles
from p2a_jax.output.plotting.style import INFLATED_COLOR, block_colors

if TYPE_CHECKING:  # annotations only: drawing needs numpy, not JAX
    from p2a_jax.world.model import World

#: The world axes (horizontal, vertical) each 2D projection shows: "xy" the top view, "xz" and
#: "yz" the side views (seen from -y and from +x).
PLANES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


def view_planes(lo, hi) -> tuple[str, str]:
    """The projections drawn beside a 3D view of the box lo..hi ((3,) m each): the top view and
    the side view along the longer horizontal axis ("xz" for map3, "yz" for map1, whose walls
    across y would fill an xz view)."""
    ext = np.asarray(hi, np.float64) - np.asarray(lo, np.float64)
    return ("xy", "xz" if ext[0] >= ext[1] else "yz")


def draw_world_2d(
    ax,
    world: World,
    inflated: World | None = None,
    plane: str = "xy",
    alpha: float = 0.45,
    *,
    style: str = "map",
) -> None:
    """Draw the map projected on a plane: blocks as filled rectangles, inflated blocks as dashed
    outlines, the boundary as a black rectangle; equal aspect, limits at the boundary.

    Args:
      ax: a 2D axes.
      plane: "xy" (top view), "xz" or "yz" (side views).
      alpha: opacity of the block fill (overlapping blocks show darker).
      style: "map" or "neutral", as in `draw_world`.
    """
    i, j = PLANES[plane]
    # One collection per kind of box, not one patch per block: maps of 10^4-10^5 blocks draw in
    # seconds instead of minutes.
    blocks = np.asarray(world.blocks, np.float64)
    if len(blocks):
        colors = np.asarray(block_colors(world, style), np.float64).reshape(-1, 3)
        ax.add_collection(
            PolyCollection(
                _rectangles(blocks, i, j),
                facecolors=np.column_stack([colors, np.full(len(colors), alpha)]),
                edgecolors=(0, 0, 0, 0.3),
                linewidths=0.4,
                zorder=1,
            )
        )
    b = np.asarray(world.boundary, np.float64)
    if inflated is not None:
        grown = np.asarray(_inside(inflated, b), np.float64).reshape(-1, 6)
        if len(grown):
            ax.add_collection(
                PolyCollection(
                    _rectangles(grown, i, j),
                    facecolors="none",
                    edgecolors=INFLATED_COLOR,
                    linestyles="--",
                    linewidths=0.7,
                    zorder=1.5,
                )
            )
    ax.add_patch(
        Rectangle(
            (b[i], b[j]),
            b[i + 3] - b[i],
            b[j + 3] - b[j],
            fill=False,
            edgecolor="k",
            lw=1.0,
            zorder=2,
        )
    )
    _set_box_2d(ax, b[:3], b[3:], plane)


def _set_box_2d(ax, lo, hi, plane: str) -> None:
    """Limits at lo..hi ((3,) m each, 2 % wider so the boundary line shows), equal aspect, labels
    in m, the view's title and a few ticks per axis (more on the longest)."""
    i, j = PLANES[plane]
    pad = 0.02 * float(np.max(np.asarray(hi) - np.asarray(lo)))  # the boundary line stays in view
    ax.set_xlim(lo[i] - pad, hi[i] + pad)
    ax.set_ylim(lo[j] - pad, hi[j] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel(f"{'xyz'[i]} [m]")
    ax.set_ylabel(f"{'xyz'[j]} [m]")
    ax.set_title(f"{'top' if plane == 'xy' else 'side'} view ({plane})", fontsize=10)
    ax.tick_params(labelsize=8)
    for axis, extent in ((ax.xaxis, hi[i] - lo[i]), (ax.yaxis, hi[j] - lo[j])):
        nbins = 6 if extent == max(hi - lo) else 4
        axis.set_major_locator(MaxNLocator(nbins=nbins, steps=[1, 2, 2.5, 5, 10]))

"""The map in a 3D axes: translucent blocks in the style's colours, the inflated blocks' dashed
wireframe and the black boundary (`draw_world`), with equal axis scaling, a few ticks per axis
and labels in m seen from VIEW_3D; and the zoom that makes a 3D view fill its cell (`_fit_3d`).

A figure made here with a 3D view is laid out once, its 3D view then zoomed to fill its cell, and
that layout kept (the layout engine is switched off: it would pull the view back);
`fig.set_layout_engine("constrained")` lays it out again.
"""

from __future__ import annotations

import itertools
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter, MaxNLocator
from matplotlib.transforms import Bbox
from mpl_toolkits.mplot3d import proj3d
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

from p2a_jax.output.plotting.boxes import _box_edges, _box_faces, _inside
from p2a_jax.output.plotting.figure import _root
from p2a_jax.output.plotting.style import INFLATED_COLOR, block_colors

if TYPE_CHECKING:  # annotations only: drawing needs numpy, not JAX
    from p2a_jax.world.model import World

#: The 3D views' camera: elevation and azimuth in degrees (matplotlib's default view).
VIEW_3D = (30.0, -60.0)


def _corner_formatter(end: float, extent: float) -> FuncFormatter:
    """Tick labels as plain numbers, blank within 12 % of the axis' extent of `end`: seen from
    VIEW_3D, x's upper end meets y's lower end and y's upper end meets z's lower end, where the
    two axes' labels would print over each other."""
    return FuncFormatter(lambda v, _: "" if abs(v - end) < 0.12 * extent else f"{v:g}")


def _box_aspect(extents) -> tuple:
    extents = np.maximum(np.asarray(extents, np.float64), 1e-9)
    return tuple(np.maximum(extents, 0.15 * extents.max()))


def _fit_3d(ax, fill: float = 0.94) -> None:
    """Zoom and shift a 3D view (once, after `_set_box_3d`, in a figure made here) until it and
    its tick and axis labels fill `fill` of its cell's width or height, centred in the cell.

    Matplotlib draws a 3D box inside a square in the middle of the cell, so a long map (20 x 5 m)
    would use a sliver of a wide cell, and its labels hang below and to the right of it. Lays the
    figure out once (a draw without rendering) to measure the view, then keeps that layout (the
    layout engine would move the view back); unclips what is drawn in the view, which may now
    reach past the square (still inside the cell)."""
    fig = _root(ax)
    fig.draw_without_rendering()
    to_figure = fig.transFigure.inverted()
    renderer = fig.canvas.get_renderer()
    # the axes' own extent is the square, not what is drawn: take the box's corners on screen and
    # the axes' ticks and labels
    limits = (ax.get_xlim(), ax.get_ylim(), ax.get_zlim())
    xs, ys, zs = np.array(list(itertools.product(*limits))).T
    px, py, _ = proj3d.proj_transform(xs, ys, zs, ax.get_proj())
    corners = Bbox.null()
    corners.update_from_data_xy(ax.transData.transform(np.column_stack([px, py])))
    labels = [a.get_tightbbox(renderer) for a in (ax.xaxis, ax.yaxis, ax.zaxis)]
    drawn = Bbox.union([corners, *labels]).transformed(to_figure)
    cell, square = ax.get_position(original=True), ax.get_position()
    zoom = float(np.clip(fill * min(cell.width / drawn.width, cell.height / drawn.height), 0.5, 3))
    # the view grows about the square's centre: move it so the grown view sits mid-cell
    centre = lambda b: np.array([(b.x0 + b.x1) / 2, (b.y0 + b.y1) / 2])  # noqa: E731
    shift = centre(cell) - (centre(square) + zoom * (centre(drawn) - centre(square)))
    fig.set_layout_engine("none")
    ax.set_position(cell.translated(*shift))
    ax.set_box_aspect(_box_aspect([hi - lo for lo, hi in limits]), zoom=zoom)
    for artist in ax.get_children():
        if isinstance(artist, (Line2D, LineCollection, Poly3DCollection)):
            artist.set_clip_on(False)


def _set_box_3d(ax, lo, hi) -> None:
    """Limits, equal scaling, a few ticks per axis (fewer on the short ones), labels in m."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    extents = np.maximum(hi - lo, 1e-9)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    # Equal scaling, but a very flat or thin map keeps some depth on screen.
    ax.set_box_aspect(_box_aspect(extents))
    ax.view_init(*VIEW_3D)
    corners = (hi[0], np.nan, lo[2])  # the end of each axis whose label is blanked
    for axis, extent, end in zip((ax.xaxis, ax.yaxis, ax.zaxis), extents, corners, strict=True):
        # a 5 m axis beside a 20 m one gets 3 ticks, not 5 crowded ones
        nbins = int(np.clip(round(5 * extent / extents.max()), 3, 5))
        axis.set_major_locator(MaxNLocator(nbins=nbins, steps=[1, 2, 2.5, 5, 10]))
        axis.set_major_formatter(_corner_formatter(end, extent))
    ax.set_xlabel("x [m]", labelpad=10)
    ax.set_ylabel("y [m]", labelpad=8)
    ax.set_zlabel("z [m]", labelpad=4)
    ax.tick_params(labelsize=8, pad=1)


def draw_world(
    ax, world: World, inflated: World | None = None, alpha: float = 0.35, *, style: str = "map"
) -> None:
    """Draw the blocks (translucent solids), optional inflated blocks (grey dashed wireframe) and
    the boundary (black wireframe) on a 3D axes, with equal axis scaling and labels in m.

    Args:
      ax: a 3D axes.
      alpha: opacity of the block faces.
      style: "map" (each block in its colour from the map) or "neutral" (all one grey).
    """
    ax.computed_zorder = False  # draw in the zorder given: blocks under the lines drawn later
    faces, facecolors = [], []
    for box, color in zip(np.asarray(world.blocks), block_colors(world, style), strict=True):
        faces += _box_faces(box)
        facecolors += [(*color, alpha)] * 6
    if faces:
        ax.add_collection3d(
            Poly3DCollection(
                faces, facecolors=facecolors, edgecolors=(0, 0, 0, 0.25), linewidths=0.3, zorder=1
            )
        )
    boundary = np.asarray(world.boundary, np.float64)
    if inflated is not None:
        edges = [e for box in _inside(inflated, boundary) for e in _box_edges(box)]
        if edges:
            ax.add_collection3d(
                Line3DCollection(
                    edges, colors=INFLATED_COLOR, linewidths=0.5, linestyles="--", zorder=1.5
                )
            )
    ax.add_collection3d(Line3DCollection(_box_edges(boundary), colors="k", linewidths=0.8))
    _set_box_3d(ax, boundary[:3], boundary[3:])


def new_3d_figure(figsize=(8, 6)):
    """A new figure (constrained layout) with one 3D axes: (fig, ax)."""
    fig = plt.figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot(projection="3d")


def _pad_for_3d_labels(fig) -> None:
    # Constrained layout leaves 3D axis labels out of its margins: pad between the panels.
    fig.get_layout_engine().set(w_pad=0.08, h_pad=0.06, wspace=0.06, hspace=0.04)

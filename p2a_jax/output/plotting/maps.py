"""The map figures: the map alone in 3D (`plot_map`), and the map with an RRT* tree, the raw and
final paths, start and goal in a 3D view beside its top and side projections (`plot_tree`).

Both take `style="map"` (blocks in their colours from the map file, which the legend says) or
`style="neutral"` (every block one grey, for print).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D
from mpl_toolkits.mplot3d.art3d import Line3DCollection

from p2a_jax.output.plotting.figure import DPI, _check_path, _finish, _given_figure, _single_axes
from p2a_jax.output.plotting.projections import PLANES, draw_world_2d, view_planes
from p2a_jax.output.plotting.scene3d import _fit_3d, draw_world
from p2a_jax.output.plotting.style import (
    PATH_COLOR,
    RAW_PATH_COLOR,
    TREE_COLOR,
    _check_style,
    world_legend,
)
from p2a_jax.output.plotting.views import _curve, _endpoints, _legend, _views_figure

if TYPE_CHECKING:  # annotations only: drawing needs numpy, not JAX
    from p2a_jax.world.model import World


def _polyline_length(points: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1))) if len(points) else 0.0


def plot_map(
    world: World,
    path: str | Path | None = None,
    inflated: World | None = None,
    title: str = "",
    *,
    ax=None,
    style: str = "map",
    dpi: int = DPI,
):
    """The map alone in 3D: blocks, inflated blocks, boundary, and a legend saying which is which.

    Args:
      path: file to write (.png, .pdf or .svg), or None to write nothing.
      inflated: the configuration space drawn as a dashed wireframe, or None.
      ax: a 3D axes to draw into (the figure is then neither laid out nor closed), or None.
      style: "map" (blocks in their map colours) or "neutral" (all one grey).
      dpi: of a PNG.

    Returns:
      (fig, ax).
    """
    _check_path(path)
    _check_style(style)
    fig, ax, owned = _single_axes(ax, (8, 6), projection="3d")
    draw_world(ax, world, inflated, style=style)
    handles, labels = world_legend(world, inflated, style)
    _legend(fig, [ax], owned, handles, labels, ncols=3)
    ax.set_title(title)
    if owned:
        _fit_3d(ax)
    return _finish(fig, ax, path, dpi, owned)


def _draw_tree(views, planes, positions, parent, valid) -> None:
    """The tree's edges, parent to child, on a 3D view and its projections (`planes`).

    Args:
      positions: (N, 3) m; parent: (N,) int, -1 for the root and unused slots; valid: (N,) bool.
    """
    ax3, *flat = views[:3]
    positions = np.asarray(positions, np.float64).reshape(-1, 3)
    parent = np.asarray(parent)
    child = np.flatnonzero(np.asarray(valid) & (parent >= 0))
    edges = np.stack([positions[parent[child]], positions[child]], axis=1)  # (E, 2, 3)
    tree = dict(colors=TREE_COLOR, alpha=0.55, zorder=2)
    if len(edges):
        ax3.add_collection3d(Line3DCollection(edges, linewidths=0.6, **tree))
        for ax, plane in zip(flat, planes, strict=True):
            ax.add_collection(LineCollection(edges[:, :, PLANES[plane]], linewidths=0.5, **tree))


def plot_tree(
    world: World,
    inflated: World | None,
    positions,
    parent,
    valid,
    path,
    out_path: str | Path | None = None,
    title: str = "",
    raw_path=None,
    *,
    axes=None,
    style: str = "map",
    dpi: int = DPI,
):
    """The map with an RRT* tree (thin magenta edges), an optional raw path (dashed near-black) and
    the path (red), start and goal: a 3D view beside its top (xy) and side (xz, or yz for a map
    longer in y: `view_planes`) projections, one legend for all of it (below the panels).

    Args:
      world: the map; inflated: its configuration space (dashed outlines) or None.
      positions: (N, 3) m, tree nodes; parent: (N,) int, -1 for the root and unused slots;
      valid: (N,) bool, which slots hold nodes.
      path: (P, 3) m, the path drawn in red (P may be 0: no path); raw_path: (R, 3) m or None.
      out_path: file to write (.png, .pdf or .svg), or None to write nothing.
      title: the figure's title (with `axes`, the 3D view's).
      axes: (3D axes, 2D axes, 2D axes) for the 3D view, top view and side view, or None for a
        new figure; the caller's figure is neither laid out nor closed.
      style: "map" or "neutral" (see draw_world).
      dpi: of a PNG.

    Returns:
      (fig, (ax3d, ax_top, ax_side)).
    """
    _check_path(out_path)
    _check_style(style)
    boundary = np.asarray(world.boundary, np.float64)
    planes = view_planes(boundary[:3], boundary[3:])
    if axes is None:
        fig, axes, owned = (*_views_figure(boundary[:3], boundary[3:], planes, False), True)
    else:
        fig, axes, owned = _given_figure(axes, (True, False, False))
    ax3, *flat = axes
    draw_world(ax3, world, inflated, alpha=0.25, style=style)
    for ax, plane in zip(flat, planes, strict=True):
        draw_world_2d(ax, world, inflated, plane, alpha=0.35, style=style)

    _draw_tree(axes, planes, positions, parent, valid)
    handles, labels = world_legend(world, inflated, style)
    handles.append(Line2D([], [], color=TREE_COLOR, lw=1.2))
    labels.append(f"RRT* tree ({int(np.sum(np.asarray(valid)))} nodes)")

    lines = []
    if raw_path is not None and len(raw_path):
        raw = np.asarray(raw_path, np.float64)
        style_raw = dict(color=RAW_PATH_COLOR, ls="--", lw=1.3, zorder=3)
        lines.append((raw, style_raw, f"RRT* path ({_polyline_length(raw):.2f} m)"))
    path = np.asarray(path, np.float64).reshape(-1, 3)
    if len(path):
        style_path = dict(color=PATH_COLOR, ls="-", lw=2.2, zorder=4)
        lines.append((path, style_path, f"path ({_polyline_length(path):.2f} m)"))
    for points, kw, label in lines:
        handles.append(_curve(axes, planes, points, kw))
        labels.append(label)
    if len(path):
        handles += _endpoints(axes, planes, path[0], path[-1])
        labels += ["start", "goal"]
    ax3.set_title(title if not owned else "")
    if owned and title:
        fig.suptitle(title)
    _legend(fig, axes, owned, handles, labels, ncols=4)
    if owned:
        _fit_3d(axes[0])
    return _finish(fig, axes, out_path, dpi, owned)

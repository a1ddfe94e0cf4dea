"""Every matplotlib figure of the project; nothing else in the package draws.

Each `plot_*` function takes plain arrays / pytrees, draws into the axes it is given (`ax=`, or
`axes=` for a figure of several panels) or into a new figure, writes the figure when given a
path (the suffix picks the format, one of FORMATS) and returns `(fig, axes)`, so a caller can
restyle it or place it in a figure of its own. A figure made here and written is closed (the CLI
draws many) but still returned; a figure the caller passed axes of is never closed, nor is its
layout or figure title touched. `save` is the one place that writes a figure.

A figure made here with a 3D view (plot_map, plot_tree, plot_flight_3d) is laid out once, its 3D
view then zoomed to fill its cell, and that layout kept (the layout engine is switched off: it
would pull the view back); `fig.set_layout_engine("constrained")` lays it out again.

The 3D figures take `style="map"` (blocks in their colours from the map file, which the legend
says) or `style="neutral"` (every block one grey, for print).

No module here picks matplotlib's backend: the CLI selects Agg before it imports pyplot.

    figure       saving (FORMATS, DPI, save), and the axes a figure draws into, made or given
    style        colours and line styles, the blocks' colours per style, the map's legend
    boxes        Boxes (a World's boxes in numpy), box faces, edges and projections, inflated
                 blocks cut at the boundary
    scene3d      the map in a 3D axes (draw_world) and the zoom that fills a 3D view's cell
    projections  the map on the xy / xz / yz planes in a 2D axes (draw_world_2d)
    views        the figure of a 3D view beside its two projections, lines drawn on all of them
    maps         plot_map, plot_tree (the RRT* tree and paths over the map)
    flight       plot_tracking (the course's desired vs actual), plot_flight_3d
    log_scale    log axes with plain-number labels
    tuning       plot_tuning, plot_gain_heatmap
    studies      plot_cost_vs_iterations, plot_recovery, plot_pareto
    video        animate_flight
"""

from p2a_jax.output.plotting.boxes import Boxes
from p2a_jax.output.plotting.figure import DPI, FORMATS, save
from p2a_jax.output.plotting.flight import ERROR_LABEL, plot_flight_3d, plot_tracking
from p2a_jax.output.plotting.maps import plot_map, plot_tree
from p2a_jax.output.plotting.projections import PLANES, draw_world_2d, view_planes
from p2a_jax.output.plotting.scene3d import VIEW_3D, draw_world, new_3d_figure
from p2a_jax.output.plotting.studies import plot_cost_vs_iterations, plot_pareto, plot_recovery
from p2a_jax.output.plotting.style import (
    ERROR_COLOR,
    FLOWN_STYLE,
    GOAL_COLOR,
    HANDLER_MAP,
    INFLATED_COLOR,
    NEUTRAL_BLOCK_COLOR,
    PATH_COLOR,
    RAW_PATH_COLOR,
    REF_STYLE,
    START_COLOR,
    STYLES,
    TREE_COLOR,
    block_colors,
    world_legend,
)
from p2a_jax.output.plotting.tuning import CRASHED_COLOR, plot_gain_heatmap, plot_tuning
from p2a_jax.output.plotting.video import animate_flight

__all__ = [
    "CRASHED_COLOR",
    "Boxes",
    "DPI",
    "ERROR_COLOR",
    "ERROR_LABEL",
    "FLOWN_STYLE",
    "FORMATS",
    "GOAL_COLOR",
    "HANDLER_MAP",
    "INFLATED_COLOR",
    "NEUTRAL_BLOCK_COLOR",
    "PATH_COLOR",
    "PLANES",
    "RAW_PATH_COLOR",
    "REF_STYLE",
    "START_COLOR",
    "STYLES",
    "TREE_COLOR",
    "VIEW_3D",
    "animate_flight",
    "block_colors",
    "draw_world",
    "draw_world_2d",
    "new_3d_figure",
    "plot_cost_vs_iterations",
    "plot_flight_3d",
    "plot_gain_heatmap",
    "plot_map",
    "plot_pareto",
    "plot_recovery",
    "plot_tracking",
    "plot_tree",
    "plot_tuning",
    "save",
    "view_planes",
    "world_legend",
]

"""Flight figures: a flown trajectory against its reference, each with the tracking-error panel
|p - p_ref| (m) and its RMSE and largest value.

    plot_tracking   the course's desired vs actual figure: position and velocity per world axis
    plot_flight_3d  reference and flown in a 3D view over the map, its top and side projections

plot_flight_3d takes `style="map"` or `style="neutral"` for the map drawn underneath.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from p2a_jax.output.plotting.figure import DPI, _check_path, _finish, _given_figure
from p2a_jax.output.plotting.projections import _set_box_2d, draw_world_2d, view_planes
from p2a_jax.output.plotting.scene3d import _fit_3d, _set_box_3d, draw_world
from p2a_jax.output.plotting.style import (
    ERROR_COLOR,
    FLOWN_STYLE,
    REF_STYLE,
    _check_style,
    world_legend,
)
from p2a_jax.output.plotting.views import _curve, _endpoints, _legend, _views_figure

if TYPE_CHECKING:  # annotations only: drawing needs numpy, not JAX
    from p2a_jax.world.model import World

ERROR_LABEL = r"$\|\mathbf{p} - \mathbf{p}_\mathrm{ref}\|$"


def _error_panel(ax, x, err, x_label: str) -> None:
    """|p - p_ref| against time (or sample), with its RMSE (dotted) and largest value (marked)."""
    ax.plot(x, err, color=ERROR_COLOR, lw=1.2, label=ERROR_LABEL)
    if err.size:
        rmse = float(np.sqrt(np.mean(err**2)))
        k = int(np.argmax(err))
        ax.axhline(rmse, color="0.4", ls=":", lw=1.0, label=f"RMSE {rmse:.3f} m")
        ax.plot(x[k], err[k], "v", color=ERROR_COLOR, ms=6, ls="", label=f"max {err[k]:.3f} m")
        # headroom above the curve for the legend
        ax.set_ylim(0, 1.45 * float(err[k]) if err[k] > 0 else 1.0)
    ax.set_xlabel(x_label)
    ax.set_ylabel(f"{ERROR_LABEL} [m]")
    ax.set_title("tracking error", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, ncols=3)


def plot_tracking(
    times,
    pos,
    vel,
    ref_pos,
    ref_vel,
    path: str | Path | None = None,
    title: str = "",
    *,
    axes=None,
    dpi: int = DPI,
):
    """The course's desired vs actual figure: position (top row) and velocity (middle row) per
    world axis, and the position error norm |p - p_ref| against time (bottom, full width) with
    its RMSE and largest value.

    Args:
      times: (T,) s.
      pos, vel: (T, 3) m, m/s, flown, world frame.
      ref_pos, ref_vel: (T, 3) m, m/s, desired.
      path: file to write (.png, .pdf or .svg), or None to write nothing.
      title: prefixes the figure's title (not drawn when `axes` is given).
      axes: seven 2D axes: x, y, z position, x, y, z velocity, the error panel; or None for a new
        figure (the caller's figure is neither laid out nor closed).
      dpi: of a PNG.

    Returns:
      (fig, (7 axes in the order of `axes`)).
    """
    _check_path(path)
    if axes is None:
        fig = plt.figure(figsize=(12, 8), layout="constrained")
        gs = fig.add_gridspec(3, 3, height_ratios=[1, 1, 0.9])
        first = fig.add_subplot(gs[0, 0])
        axes = [first] + [
            fig.add_subplot(gs[r, k], sharex=first)
            for r, k in ((0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, slice(None)))
        ]
        axes, owned = tuple(axes), True
    else:
        fig, axes, owned = _given_figure(axes, (False,) * 7)
    times = np.asarray(times, np.float64)
    pos, ref_pos = np.asarray(pos, np.float64), np.asarray(ref_pos, np.float64)
    rows = [(pos, ref_pos, "m", ""), (np.asarray(vel), np.asarray(ref_vel), "m/s", "v")]
    for r, (actual, desired, unit, prefix) in enumerate(rows):
        for k, name in enumerate("xyz"):
            ax = axes[3 * r + k]
            ax.plot(times, desired[:, k], label="desired", **REF_STYLE)
            ax.plot(times, actual[:, k], label="actual", **FLOWN_STYLE)
            ax.set_title(f"{name} {'position' if r == 0 else 'velocity'}", fontsize=10)
            ax.set_ylabel(f"{prefix}{name} [{unit}]")
            ax.yaxis.set_major_locator(MaxNLocator(nbins=5, steps=[1, 2, 2.5, 5, 10]))
            ax.grid(alpha=0.3)
            if r == 1:  # the rows share t: one label under the velocity row
                ax.set_xlabel("t [s]")
    axes[0].legend(loc="best", fontsize=8)
    err = np.linalg.norm(pos - ref_pos, axis=1)
    _error_panel(axes[6], times, err, "t [s]")
    if owned:
        rmse = float(np.sqrt(np.mean(err**2))) if err.size else float("nan")
        summary = f"desired vs actual (position RMSE {rmse:.3f} m, max {err.max(initial=0):.3f} m)"
        fig.suptitle(f"{title}: {summary}" if title else summary)
    return _finish(fig, axes, path, dpi, owned)


def _flight_box(world: World | None, ref_pos: np.ndarray, pos: np.ndarray):
    """(lo, hi), (3,) m each, the box the views show: the map's boundary, or without a map a box
    around the (T, 3) reference and flown positions, at least 1 m on each side."""
    if world is not None:
        b = np.asarray(world.boundary, np.float64)
        return b[:3], b[3:]
    both = np.concatenate([ref_pos, pos]) if len(pos) else np.zeros((1, 3))
    centre = (both.min(axis=0) + both.max(axis=0)) / 2
    half = np.maximum((both.max(axis=0) - both.min(axis=0)) / 2 * 1.08, 0.5)
    return centre - half, centre + half


def plot_flight_3d(
    ref_pos,
    pos,
    path: str | Path | None = None,
    world: World | None = None,
    title: str = "",
    *,
    times=None,
    inflated: World | None = None,
    axes=None,
    style: str = "map",
    dpi: int = DPI,
):
    """The reference (dashed near-black, wider) and the flown trajectory (solid orange, on top):
    a 3D view over the map if given, its top (xy) and side (xz or yz: `view_planes`) projections,
    and the tracking error |p - p_ref| (m) against time with its RMSE and largest value.

    Args:
      ref_pos: (T, 3) m, world frame, the smoothed / desired trajectory at each log row.
      pos: (T, 3) m, the flown positions at the same rows.
      path: file to write (.png, .pdf or .svg), or None to write nothing.
      world: optional map drawn underneath (blocks and boundary); without one the axes fit the data.
      title: the figure's title (with `axes`, the 3D view's).
      times: (T,) s of the rows, or None to plot the error against the row index ("sample").
      inflated: the configuration space drawn as dashed outlines (with `world` only), or None.
      axes: (3D axes, 2D axes, 2D axes, 2D axes) for the 3D view, top view, side view and error
        panel, or None for a new figure; the caller's figure is neither laid out nor closed.
      style: "map" or "neutral" (see draw_world).
      dpi: of a PNG.

    Returns:
      (fig, (ax3d, ax_top, ax_side, ax_err)).

    Raises:
      ValueError: pos, ref_pos (and times) do not have the same number of rows.
    """
    _check_path(path)
    _check_style(style)
    ref_pos = np.asarray(ref_pos, np.float64).reshape(-1, 3)
    pos = np.asarray(pos, np.float64).reshape(-1, 3)
    if len(pos) != len(ref_pos) or (times is not None and len(times) != len(pos)):
        got = f"pos {len(pos)}, ref_pos {len(ref_pos)}"
        got += "" if times is None else f", times {len(times)}"
        raise ValueError(f"plot_flight_3d needs one row per log sample in each; got {got}")
    lo, hi = _flight_box(world, ref_pos, pos)
    planes = view_planes(lo, hi)
    if axes is None:
        fig, axes, owned = (*_views_figure(lo, hi, planes, True), True)
    else:
        fig, axes, owned = _given_figure(axes, (True, False, False, False))
    ax3, *flat = axes[:3]
    if world is not None:
        draw_world(ax3, world, inflated, alpha=0.2, style=style)
        for ax, plane in zip(flat, planes, strict=True):
            draw_world_2d(ax, world, inflated, plane, alpha=0.3, style=style)
        handles, labels = world_legend(world, inflated, style)
    else:
        ax3.computed_zorder = False
        _set_box_3d(ax3, lo, hi)
        for ax, plane in zip(flat, planes, strict=True):
            _set_box_2d(ax, lo, hi, plane)
            ax.grid(alpha=0.3)
        handles, labels = [], []
    for points, kw, label in ((ref_pos, REF_STYLE, "reference"), (pos, FLOWN_STYLE, "flown")):
        handles.append(_curve(axes, planes, points, kw))
        labels.append(label)
    if len(pos):
        handles += _endpoints(axes, planes, pos[0], ref_pos[-1])
        labels += ["start", "goal"]
    err = np.linalg.norm(pos - ref_pos, axis=1)
    x = np.arange(len(err)) if times is None else np.asarray(times, np.float64)
    _error_panel(axes[3], x, err, "sample" if times is None else "t [s]")
    ax3.set_title(title if not owned else "")
    if owned:
        fig.suptitle(title or "reference vs flown trajectory")
    _legend(fig, axes, owned, handles, labels, ncols=4)
    if owned:
        _fit_3d(axes[0])
    return _finish(fig, axes, path, dpi, owned)

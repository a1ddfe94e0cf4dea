"""Every matplotlib figure of the project. Functions take plain arrays / pytrees and a path to
save to; nothing else in the package draws."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection  # noqa: E402

from p2a_jax.world import World  # noqa: E402


def _box_faces(box) -> list:
    x0, y0, z0, x1, y1, z1 = box
    c = np.array(
        [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]
    )
    idx = [[0, 1, 2, 3], [4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [1, 2, 6, 5], [0, 3, 7, 4]]
    return [c[i] for i in idx]


def _box_edges(box) -> list:
    faces = _box_faces(box)
    edges = []
    for f in faces[:2]:
        edges += [[f[i], f[(i + 1) % 4]] for i in range(4)]
    edges += [[faces[0][i], faces[1][i]] for i in range(4)]
    return edges


def draw_world(ax, world: World, inflated: World | None = None, alpha: float = 0.35) -> None:
    """Draw the blocks (solid, in their colours), optional inflated blocks (grey wireframe) and the
    boundary (thin black wireframe) on a 3D axis, with equal axis scaling."""
    blocks = np.asarray(world.blocks)
    colors = np.asarray(world.colors) / 255.0
    faces, facecolors = [], []
    for box, color in zip(blocks, colors, strict=True):
        faces += _box_faces(box)
        facecolors += [(*color, alpha)] * 6
    if faces:
        ax.add_collection3d(
            Poly3DCollection(
                faces, facecolors=facecolors, edgecolors=(0, 0, 0, 0.2), linewidths=0.3
            )
        )
    if inflated is not None:
        edges = [e for box in np.asarray(inflated.blocks) for e in _box_edges(box)]
        if edges:
            grey = (0.4, 0.4, 0.4, 0.5)
            ax.add_collection3d(Line3DCollection(edges, colors=grey, linewidths=0.4))
    boundary = np.asarray(world.boundary)
    ax.add_collection3d(Line3DCollection(_box_edges(boundary), colors="k", linewidths=0.6))
    lo, hi = boundary[:3], boundary[3:]
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(hi - lo))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")


def new_3d_figure(figsize=(9, 7)):
    fig = plt.figure(figsize=figsize)
    ax = fig.add_subplot(projection="3d")
    return fig, ax


def save(fig, path: str | Path, dpi: int = 110) -> None:
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    plt.close(fig)


def plot_map(
    world: World, path: str | Path, inflated: World | None = None, title: str = ""
) -> None:
    """The map alone (blocks, inflated blocks, boundary) as a PNG."""
    fig, ax = new_3d_figure()
    draw_world(ax, world, inflated)
    ax.set_title(title)
    save(fig, path)


def plot_tree(
    world: World,
    inflated: World | None,
    positions,
    parent,
    valid,
    path,
    out_path: str | Path,
    title: str = "",
    raw_path=None,
) -> None:
    """The map with an RRT* tree (thin blue edges), an optional raw path (dashed orange) and the
    path (red), as a PNG.

    Args:
      positions: (N, 3) m, tree nodes; parent: (N,) int, -1 for the root and unused slots;
      valid: (N,) bool, which slots hold nodes.
      path: (P, 3) m, the path drawn in red; raw_path: (R, 3) m or None.
    """
    positions = np.asarray(positions, np.float64)
    parent = np.asarray(parent)
    child = np.flatnonzero(np.asarray(valid) & (parent >= 0))
    fig, ax = new_3d_figure()
    draw_world(ax, world, inflated, alpha=0.25)
    if child.size:
        edges = np.stack([positions[parent[child]], positions[child]], axis=1)
        ax.add_collection3d(Line3DCollection(edges, colors=(0.2, 0.35, 0.8, 0.35), linewidths=0.3))
    if raw_path is not None and len(raw_path):
        raw = np.asarray(raw_path)
        ax.plot(raw[:, 0], raw[:, 1], raw[:, 2], "--", color="tab:orange", lw=1.0, label="RRT*")
    path = np.asarray(path)
    if len(path):
        ax.plot(path[:, 0], path[:, 1], path[:, 2], "-", color="red", lw=2.0, label="path")
        ax.scatter(*path[0], color="green", s=30, label="start")
        ax.scatter(*path[-1], color="black", s=30, marker="*", label="goal")
        ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title)
    save(fig, out_path)


# ----------------------------------------------------------------------------- flight tracking


def plot_tracking(times, pos, vel, ref_pos, ref_vel, path: str | Path, title: str = "") -> None:
    """The course's 2 x 3 figure: desired vs actual position (top row) and velocity (bottom row)
    per world axis, with the largest position error noted.

    Args:
      times: (T,) s.
      pos, vel: (T, 3) m, m/s, flown, world frame.
      ref_pos, ref_vel: (T, 3) m, m/s, desired.
      path: PNG to write.
    """
    times = np.asarray(times)
    rows = [
        (np.asarray(pos), np.asarray(ref_pos), "m"),
        (np.asarray(vel), np.asarray(ref_vel), "m/s"),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(14, 7), sharex=True)
    for r, (actual, desired, unit) in enumerate(rows):
        quantity = "position" if r == 0 else "velocity"
        for k, name in enumerate("xyz"):
            ax = axes[r, k]
            ax.plot(times, desired[:, k], "--", color="tab:red", lw=1.2, label="desired")
            ax.plot(times, actual[:, k], color="tab:blue", lw=1.0, label="actual")
            ax.set_title(f"{name} {quantity}")
            ax.set_ylabel(f"{'' if r == 0 else 'v'}{name} [{unit}]")
            ax.grid(alpha=0.3)
            if r == 1:
                ax.set_xlabel("t [s]")
    axes[0, 0].legend(loc="best", fontsize=8)
    err = np.linalg.norm(np.asarray(pos) - np.asarray(ref_pos), axis=1)
    rmse = float(np.sqrt(np.mean(err**2))) if err.size else float("nan")
    suptitle = f"desired vs actual (position RMSE {rmse:.3f} m, max {err.max(initial=0):.3f} m)"
    fig.suptitle(f"{title}: {suptitle}" if title else suptitle)
    fig.tight_layout()
    save(fig, path)


def plot_flight_3d(
    ref_pos, pos, path: str | Path, world: World | None = None, title: str = ""
) -> None:
    """The reference (dashed red) and the flown trajectory (blue) in 3D, over the map if given.

    Args:
      ref_pos: (T, 3) m, world frame, the smoothed / desired trajectory.
      pos: (T', 3) m, the flown positions.
      path: PNG to write.
      world: optional map drawn underneath (blocks and boundary); without one the axes fit the data.
    """
    ref_pos, pos = np.asarray(ref_pos), np.asarray(pos)
    fig, ax = new_3d_figure()
    if world is not None:
        draw_world(ax, world)
    ax.plot(*ref_pos.T, "--", color="tab:red", lw=1.5, label="reference")
    ax.plot(*pos.T, color="tab:blue", lw=1.2, label="flown")
    ax.scatter(*pos[0], color="green", s=30, label="start")
    ax.scatter(*ref_pos[-1], color="black", marker="x", s=40, label="goal")
    if world is None:
        both = np.concatenate([ref_pos, pos])
        lo, hi = both.min(axis=0), both.max(axis=0)
        centre, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 0.5)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(centre[2] - half, centre[2] + half)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title or "reference vs flown trajectory")
    save(fig, path)


# ----------------------------------------------------------------------------- tuning and sweeps


def plot_tuning(
    path: str | Path,
    loss,
    val_steps,
    val_score,
    best_step: int | None = None,
    search_rollouts=None,
    search_rmse=None,
    batch: int | None = None,
    title: str = "",
    refined_score: float | None = None,
    select: str = "rmse",
) -> None:
    """Tuning curves: the training objective per step (left) and the validation score (right),
    against optimiser steps or, given `batch`, flights used; optionally a random search's
    best-so-far RMSE against its flights used on the right panel.

    Args:
      loss: (S,) training objective per step.
      val_steps: (V,) steps at which validation ran; val_score: (V,) the validation score.
      best_step: the step whose gains were kept (marked).
      search_rollouts, search_rmse: (K,) flights used and RMSE (m) of a random search, or None.
      batch: flights per step (x axis in flights when given).
      refined_score: the validation score after refinement (gain_refine.py; a dashed line), or
        None.
      select: what the score is (OptimiserConfig.select): "rmse" (m, a log axis) or "ratio" (the
        mean log of RMSE over the report's plus one per violation, a linear axis).
    """
    loss = np.asarray(loss)
    scale = 1 if batch is None else batch
    unit = "optimiser step" if batch is None else "flights (rollouts) used"
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4))
    ax0.plot(scale * np.arange(1, len(loss) + 1), loss, lw=1)
    ax0.set_xlabel(unit)
    ax0.set_ylabel("training objective")
    ax0.set_title("training")
    ax1.plot(scale * np.asarray(val_steps), val_score, "o-", ms=3, label="gradient (validation)")
    if best_step is not None:
        i = int(np.flatnonzero(np.asarray(val_steps) == best_step)[0])
        ax1.plot(scale * best_step, np.asarray(val_score)[i], "r*", ms=12, label="kept")
    if refined_score is not None:
        ax1.axhline(refined_score, color="g", ls="--", lw=1, label="after refinement")
    if search_rollouts is not None:
        ax1.step(search_rollouts, search_rmse, where="post", label="random search (best so far)")
        ax1.set_xscale("log")
    if select == "rmse":
        ax1.set_yscale("log")
        ax1.set_ylabel("position RMSE [m]")
    else:
        ax1.set_ylabel("mean log(RMSE / report's) + violations")
    ax1.set_xlabel(unit)
    ax1.set_title("held-out validation")
    ax1.legend()
    ax1.grid(True, which="both", alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()  # the log axis' minor tick labels otherwise run into the left panel
    save(fig, path)


def plot_gain_heatmap(
    path: str | Path, x_values, y_values, rmse, crash_rate=None, x_label="", y_label="", title=""
) -> None:
    """A heatmap of mean RMSE (log colour scale) over two gain axes; cells whose crash rate is
    above zero are hatched, those that always crashed are grey.

    Args:
      x_values: (X,), y_values: (Y,) the gains on each axis.
      rmse: (X, Y) m.
      crash_rate: (X, Y) in [0, 1] or None.
    """
    from matplotlib.colors import LogNorm

    rmse = np.asarray(rmse, np.float64)
    fig, ax = plt.subplots(figsize=(7, 5.5))
    shown = np.where(np.isfinite(rmse) & (rmse > 0), rmse, np.nan)
    if crash_rate is not None:
        shown = np.where(np.asarray(crash_rate) >= 1.0, np.nan, shown)
    mesh = ax.pcolormesh(
        x_values, y_values, shown.T, norm=LogNorm(), shading="nearest", cmap="viridis"
    )
    ax.set_facecolor("0.7")
    fig.colorbar(mesh, ax=ax, label="mean position RMSE [m]")
    if crash_rate is not None:
        crash = np.asarray(crash_rate, np.float64)
        ax.contourf(
            x_values, y_values, crash.T, levels=[1e-9, 1.0 + 1e-9], colors="none", hatches=["//"]
        )
    best = np.unravel_index(np.nanargmin(shown), shown.shape)
    ax.plot(x_values[best[0]], y_values[best[1]], "r*", ms=12, label="best")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.set_title(title)
    ax.legend(loc="upper left")
    save(fig, path)


def plot_cost_vs_iterations(
    path: str | Path, iterations, q25, q50, q75, success, costs=None, title: str = ""
) -> None:
    """OMPL-benchmark style: median and quartiles of the best cost against iterations (left, with
    the fraction solved), and the final cost distribution of the solved runs (right).

    Args:
      iterations: (C,) checkpoints; q25, q50, q75: (C,) m (inf where not yet defined);
      success: (C,) fraction of runs solved by each checkpoint;
      costs: (K,) final costs (inf where unsolved) or None.
    """
    it = np.asarray(iterations)
    fig, axes = plt.subplots(1, 2 if costs is not None else 1, figsize=(11, 4), squeeze=False)
    ax = axes[0, 0]
    finite = lambda q: np.where(np.isfinite(q), q, np.nan)  # noqa: E731
    ax.fill_between(it, finite(q25), finite(q75), alpha=0.3, label="quartiles")
    ax.plot(it, finite(q50), "o-", ms=3, label="median")
    ax.set_xlabel("iterations")
    ax.set_ylabel("best path cost [m]")
    ax.legend(loc="upper right")
    twin = ax.twinx()
    twin.plot(it, 100 * np.asarray(success), "k--", lw=1)
    twin.set_ylabel("solved [%] (dashed)")
    twin.set_ylim(0, 105)
    if costs is not None:
        c = np.asarray(costs)
        axes[0, 1].hist(c[np.isfinite(c)], bins=40)
        axes[0, 1].set_xlabel("final cost [m]")
        axes[0, 1].set_ylabel("runs")
        axes[0, 1].set_title(f"{np.isfinite(c).mean():.1%} of {len(c)} runs solved")
    fig.suptitle(title)
    save(fig, path)


def plot_recovery(path: str | Path, radii, fractions: dict, tradeoff=None, title: str = "") -> None:
    """Hover recovery: the fraction of offset directions recovered against the initial offset, one
    line per gain set (left); optionally the accuracy / robustness trade-off, improvement over the
    report's gains against the least recovery radius, one point per gain set (right).

    Args:
      radii: (R,) m.
      fractions: {label: (R,) fraction of directions recovered at each radius}.
      tradeoff: None or {label: ((K,) least recovery radius m, (K,) x lower test RMSE)}.
    """
    fig, axes = plt.subplots(1, 2 if tradeoff else 1, figsize=(11 if tradeoff else 6, 4),
                             squeeze=False)  # fmt: skip
    ax = axes[0, 0]
    for label, frac in fractions.items():
        ax.plot(radii, 100 * np.asarray(frac), "o-", ms=3, label=label)
    ax.set_xscale("log")
    ax.set_xlabel("initial offset from hover [m]")
    ax.set_ylabel("directions recovered [%]")
    ax.set_ylim(-5, 105)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    ax.set_title("recovery from rest at an offset")
    if tradeoff:
        ax = axes[0, 1]
        for label, (radius, ratio) in tradeoff.items():
            ax.plot(radius, ratio, "o", ms=5, alpha=0.7, label=label)
        ax.axhline(1.0, color="0.5", lw=1)
        ax.set_xscale("log")
        ax.set_xlabel("least recovery radius over directions [m]")
        ax.set_ylabel("x lower test RMSE than the report's gains")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
        ax.set_title("accuracy vs region of attraction")
    fig.suptitle(title)
    save(fig, path)


def plot_pareto(path: str | Path, points: list[dict], title: str = "") -> None:
    """Accuracy against region of attraction: one point per gain set (x: least hover-recovery
    radius over directions, m; y: median test RMSE improvement over the report's gains), the
    non-dominated ones joined (the Pareto front, dominated ones grey), the shipped point marked.

    Args:
      points: [{"label", "recovery_m", "median_ratio", "shipped": bool}, ...].
    """
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    rec = np.asarray([p["recovery_m"] for p in points], np.float64)
    acc = np.asarray([p["median_ratio"] for p in points], np.float64)
    front = [i for i in range(len(points))
             if not np.any((rec >= rec[i]) & (acc >= acc[i]) & ((rec > rec[i]) | (acc > acc[i])))]
    front.sort(key=lambda i: rec[i])
    ax.plot(rec[front], acc[front], "-", color="0.6", lw=1, label="Pareto front", zorder=1)
    stacked: dict[tuple, int] = {}  # labels of crowded points go one under the other
    for i in np.argsort(-acc):
        p, on_front = points[i], i in front
        if p["shipped"]:
            style = dict(marker="*", s=160, color="tab:red", zorder=3)
        else:
            style = dict(marker="o", s=30, zorder=2,
                         color="tab:blue" if on_front else "0.65")  # fmt: skip
        ax.scatter(p["recovery_m"], p["median_ratio"], **style)
        near = (round(float(rec[i]), 2), round(float(acc[i]), 1))  # points that crowd a label
        row = stacked.get(near, 0)
        stacked[near] = row + 1
        ax.annotate(p["label"], (p["recovery_m"], p["median_ratio"]), fontsize=7,
                    color="black" if on_front else "0.45", xytext=(-4, 5 - 10 * row),
                    textcoords="offset points", ha="right")  # fmt: skip
    ax.margins(x=0.2)
    ax.set_xlabel("least hover-recovery radius over 14 directions [m]")
    ax.set_ylabel("median x lower test RMSE than the report's")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left")
    ax.set_title(title or "accuracy vs region of attraction (shipped: star)")
    save(fig, path)


# ----------------------------------------------------------------------------- flight video


def animate_flight(
    world: World, ref_pos, pos, times, out_path: str | Path, fps: int = 20, max_frames: int = 600,
    inflated: World | None = None, title: str = "",
) -> Path:
    """A video of the flight: an oblique 3D view and a top view side by side, the flown trace
    growing behind the robot (a box of the robot's footprint), the reference dashed red.

    Writes MP4 with ffmpeg (the imageio-ffmpeg wheel's binary, or one on PATH); without ffmpeg
    writes a GIF next to `out_path` instead. Returns the path written.

    Args:
      ref_pos: (T, 3) m, the reference at each log row; pos: (T, 3) m, flown; times: (T,) s.
      fps: frames per second of the video (frames are log rows resampled to this rate, at most
        `max_frames` of them, so long flights play faster than real time).
    """
    import shutil

    from matplotlib import animation

    times, pos, ref_pos = (np.asarray(a, np.float64) for a in (times, pos, ref_pos))
    duration = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    frames = int(np.clip(round(duration * fps) + 1, 2, max_frames))
    rows = np.searchsorted(times, np.linspace(times[0], times[-1], frames)).clip(0, len(times) - 1)

    fig = plt.figure(figsize=(12, 5.5))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    draw_world(ax3, world, inflated, alpha=0.2)
    ax3.view_init(elev=28, azim=-60)
    ax3.plot(*ref_pos.T, "--", color="tab:red", lw=1.0)
    boundary = np.asarray(world.boundary)
    for box, color in zip(np.asarray(world.blocks), np.asarray(world.colors) / 255, strict=True):
        ax2.add_patch(
            plt.Rectangle(box[:2], box[3] - box[0], box[4] - box[1], color=(*color, 0.6), lw=0)
        )
    ax2.plot(ref_pos[:, 0], ref_pos[:, 1], "--", color="tab:red", lw=1.0, label="reference")
    ax2.set_xlim(boundary[0], boundary[3])
    ax2.set_ylim(boundary[1], boundary[4])
    ax2.set_aspect("equal")
    ax2.set_xlabel("x [m]")
    ax2.set_ylabel("y [m]")
    ax2.set_title("top view")
    (trace3,) = ax3.plot([], [], [], color="tab:blue", lw=1.5)
    (dot3,) = ax3.plot([], [], [], "o", color="k", ms=4)
    (trace2,) = ax2.plot([], [], color="tab:blue", lw=1.5, label="flown")
    robot = plt.Rectangle((0, 0), 0.3, 0.3, color="k")
    ax2.add_patch(robot)
    ax2.legend(loc="upper right", fontsize=8)
    label = fig.suptitle("")

    def draw(i):
        k = rows[i]
        trace3.set_data_3d(pos[: k + 1, 0], pos[: k + 1, 1], pos[: k + 1, 2])
        dot3.set_data_3d(pos[k : k + 1, 0], pos[k : k + 1, 1], pos[k : k + 1, 2])
        trace2.set_data(pos[: k + 1, 0], pos[: k + 1, 1])
        robot.set_xy((pos[k, 0] - 0.15, pos[k, 1] - 0.15))
        label.set_text(f"{title}  t = {times[k]:5.2f} s".strip())
        return trace3, dot3, trace2, robot, label

    anim = animation.FuncAnimation(fig, draw, frames=frames, blit=False)
    out_path = Path(out_path)
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        try:
            import imageio_ffmpeg

            ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError):
            ffmpeg = None
    if ffmpeg is not None:
        plt.rcParams["animation.ffmpeg_path"] = ffmpeg
        anim.save(out_path.with_suffix(".mp4"), writer=animation.FFMpegWriter(fps=fps), dpi=80)
        written = out_path.with_suffix(".mp4")
    else:
        anim.save(out_path.with_suffix(".gif"), writer=animation.PillowWriter(fps=fps), dpi=60)
        written = out_path.with_suffix(".gif")
    plt.close(fig)
    return written

"""The flight video (`animate_flight`): an oblique 3D view and a top view side by side, the flown
trace growing behind the robot, the reference dashed, written as MP4 (or GIF without ffmpeg).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np
from matplotlib import animation

from p2a_jax.output.plotting.projections import draw_world_2d
from p2a_jax.output.plotting.scene3d import _fit_3d, _pad_for_3d_labels, draw_world
from p2a_jax.output.plotting.style import FLOWN_STYLE, REF_STYLE, _check_style

if TYPE_CHECKING:  # annotations only: drawing needs numpy, not JAX
    from p2a_jax.world.model import World


def animate_flight(
    world: World,
    ref_pos,
    pos,
    times,
    out_path: str | Path,
    fps: int = 20,
    max_frames: int = 600,
    inflated: World | None = None,
    title: str = "",
    *,
    style: str = "map",
    progress=None,
) -> Path:
    """A video of the flight: an oblique 3D view and a top view side by side, the flown trace
    growing behind the robot (a box of the robot's footprint), the reference dashed.

    Writes MP4 with ffmpeg (the imageio-ffmpeg wheel's binary, or one on PATH); without ffmpeg
    writes a GIF next to `out_path` instead. Returns the path written.

    Args:
      ref_pos: (T, 3) m, the reference at each log row; pos: (T, 3) m, flown; times: (T,) s.
      fps: frames per second of the video (frames are log rows resampled to this rate, at most
        `max_frames` of them, so long flights play faster than real time).
      style: "map" or "neutral" (see draw_world).
      progress: None, or a callable progress(frame, total) called once per frame rendered
        (frame counts from 0; e.g. a tqdm bar's update).
    """
    _check_style(style)
    times, pos, ref_pos = (np.asarray(a, np.float64) for a in (times, pos, ref_pos))
    duration = float(times[-1] - times[0]) if len(times) > 1 else 0.0
    frames = int(np.clip(round(duration * fps) + 1, 2, max_frames))
    rows = np.searchsorted(times, np.linspace(times[0], times[-1], frames)).clip(0, len(times) - 1)

    fig = plt.figure(figsize=(12, 5.5), layout="constrained")
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    ax2 = fig.add_subplot(1, 2, 2)
    draw_world(ax3, world, inflated, alpha=0.2, style=style)
    draw_world_2d(ax2, world, inflated, "xy", alpha=0.45, style=style)
    ax3.view_init(elev=28, azim=-60)
    ax3.plot(*ref_pos.T, **REF_STYLE)
    ax2.plot(ref_pos[:, 0], ref_pos[:, 1], label="reference", **REF_STYLE)
    (trace3,) = ax3.plot([], [], [], **{**FLOWN_STYLE, "lw": 1.5})
    (dot3,) = ax3.plot([], [], [], "o", color="k", ms=4, zorder=5)
    (trace2,) = ax2.plot([], [], label="flown", **{**FLOWN_STYLE, "lw": 1.5})
    robot = plt.Rectangle((0, 0), 0.3, 0.3, color="k", zorder=5)
    ax2.add_patch(robot)
    fig.legend(
        *ax2.get_legend_handles_labels(),
        loc="outside lower center",
        ncols=2,
        fontsize=9,
        frameon=False,
    )
    label = fig.suptitle(" ")  # a placeholder, so the layout keeps room for the time
    _pad_for_3d_labels(fig)
    _fit_3d(ax3)

    def draw(i):
        k = rows[i]
        trace3.set_data_3d(pos[: k + 1, 0], pos[: k + 1, 1], pos[: k + 1, 2])
        dot3.set_data_3d(pos[k : k + 1, 0], pos[k : k + 1, 1], pos[k : k + 1, 2])
        trace2.set_data(pos[: k + 1, 0], pos[: k + 1, 1])
        robot.set_xy((pos[k, 0] - 0.15, pos[k, 1] - 0.15))
        label.set_text(f"{title}  t = {times[k]:5.2f} s".strip())
        return trace3, dot3, trace2, robot, label

    anim = animation.FuncAnimation(fig, draw, frames=frames, blit=False)
    written = _write_video(anim, Path(out_path), fps, progress)
    plt.close(fig)
    return written


def _ffmpeg() -> str | None:
    """The ffmpeg binary: one on PATH, else the imageio-ffmpeg wheel's, else None."""
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        try:
            import imageio_ffmpeg  # optional: without it (and no ffmpeg on PATH) a GIF is written

            ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError):
            ffmpeg = None
    return ffmpeg


def _write_video(anim, out_path: Path, fps: int, progress) -> Path:
    """Render `anim` to `out_path` as MP4 (with ffmpeg) or GIF; the path written.

    Args:
      progress: None, or progress(frame, total) called once per frame rendered.
    """
    ffmpeg = _ffmpeg()
    callback = None if progress is None else (lambda frame, total: progress(frame, total))
    if ffmpeg is not None:
        written = out_path.with_suffix(".mp4")
        with plt.rc_context({"animation.ffmpeg_path": ffmpeg}):
            anim.save(
                written, writer=animation.FFMpegWriter(fps=fps), dpi=80, progress_callback=callback
            )
    else:
        written = out_path.with_suffix(".gif")
        anim.save(
            written, writer=animation.PillowWriter(fps=fps), dpi=60, progress_callback=callback
        )
    return written

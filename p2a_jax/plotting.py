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
            Poly3DCollection(faces, facecolors=facecolors, edgecolors=(0, 0, 0, 0.2), linewidths=0.3)
        )
    if inflated is not None:
        edges = [e for box in np.asarray(inflated.blocks) for e in _box_edges(box)]
        if edges:
            ax.add_collection3d(Line3DCollection(edges, colors=(0.4, 0.4, 0.4, 0.5), linewidths=0.4))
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


def plot_map(world: World, path: str | Path, inflated: World | None = None, title: str = "") -> None:
    """The map alone (blocks, inflated blocks, boundary) as a PNG."""
    fig, ax = new_3d_figure()
    draw_world(ax, world, inflated)
    ax.set_title(title)
    save(fig, path)

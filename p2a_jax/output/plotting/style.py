"""The look shared by every figure: the colours and line styles of the tree, paths, start, goal,
inflated blocks, reference and flown trajectories, the blocks' colours in either `style`, and the
legend entries that say what a drawing of the map shows.

`style="map"` gives each block its colour from the map file; `style="neutral"` gives every block
one grey, for print.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from matplotlib.legend_handler import HandlerTuple
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

if TYPE_CHECKING:  # annotations only: drawing needs numpy, not JAX
    from p2a_jax.world.model import World


#: The values of the 3D figures' `style` keyword.
STYLES = ("map", "neutral")

# Map colours are arbitrary RGB from the map file: the built-in maps use reds, blues, greens and
# browns. The tree is a dark magenta, the one hue none of them uses, dark enough to read over any
# translucent block and apart from the red path and the near-black raw path and boundary.
TREE_COLOR = "#a1169e"
PATH_COLOR = "#d62728"
RAW_PATH_COLOR = "0.15"
START_COLOR = "#2ca02c"
GOAL_COLOR = "#ffbf00"
#: The inflated blocks' dashed outline: a mid grey, lighter than the black boundary.
INFLATED_COLOR = "0.45"
#: `style="neutral"`: every block this grey (RGB 0-1; drawn translucent, it shows light), so the
#: coloured lines drawn over it stand out.
NEUTRAL_BLOCK_COLOR = (0.45, 0.45, 0.45)
# Reference vs flown: different colour, line style and width, the flown one on top, so the two
# stay apart even where they coincide (the wider dashed reference shows at both sides).
REF_STYLE = dict(color="0.1", ls="--", lw=1.8, zorder=3)
FLOWN_STYLE = dict(color="#e66101", ls="-", lw=1.2, zorder=4)
ERROR_COLOR = "#5e3c99"

#: Draws a tuple of swatches (world_legend's block entry) side by side in one legend entry.
HANDLER_MAP = {tuple: HandlerTuple(ndivide=None, pad=0.0)}


def _check_style(style: str) -> None:
    if style not in STYLES:
        raise ValueError(f"style must be one of {', '.join(STYLES)}, got {style!r}")


def block_colors(world: World, style: str = "map") -> np.ndarray:
    """(B, 3) RGB in [0, 1] of each block: the map's colours, or one grey for "neutral"."""
    _check_style(style)
    if style == "neutral":
        return np.tile(np.asarray(NEUTRAL_BLOCK_COLOR), (world.num_blocks, 1))
    return np.asarray(world.colors, np.float64).reshape(-1, 3) / 255.0


def world_legend(world: World, inflated: World | None = None, style: str = "map"):
    """Legend handles and labels saying what `draw_world` / `draw_world_2d` drew: the blocks (one
    swatch per distinct colour, at most six), the inflated blocks and the boundary.

    Returns:
      (handles, labels), lists for `legend(handles, labels, handler_map=HANDLER_MAP)`.
    """
    handles, labels = [], []
    if world.num_blocks:
        colours = block_colors(world, style)
        _, first = np.unique(np.round(colours, 3), axis=0, return_index=True)
        swatches = tuple(
            Patch(facecolor=(*colours[i], 0.6), edgecolor="0.3", lw=0.5) for i in sorted(first)[:6]
        )
        handles.append(swatches)
        labels.append("block (colour from the map)" if style == "map" else "block")
    if inflated is not None and inflated.num_blocks:
        handles.append(Line2D([], [], color=INFLATED_COLOR, ls="--", lw=0.9))
        labels.append("block inflated by robot half-size + margin")
    handles.append(Line2D([], [], color="k", lw=1.0))
    labels.append("boundary")
    return handles, labels

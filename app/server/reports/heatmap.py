"""The confusion heat map: a matplotlib image for the PDF, cell shades for the HTML.

Both shade a cell by its count against the largest count, in the same colour map, and
outline the diagonal (the correct answers), as the console's heat map does.
"""

import io
from collections.abc import Sequence

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap, to_hex
from matplotlib.figure import Figure  # no pyplot: no global figure state across requests
from matplotlib.patches import Rectangle
from matplotlib.ticker import MaxNLocator

# Matplotlib's "Blues" without its darkest part, where the counts would be hard to read.
SHADES = ListedColormap(colormaps["Blues"](np.linspace(0.0, 0.85, 256)), name="report")
DARK_TEXT = "#1b2330"
LIGHT_TEXT = "#ffffff"
LIGHT_ABOVE = 0.55  # cells darker than this take white text


def _heat(count: int, largest: int) -> float:
    return count / largest if largest else 0.0


def shade(count: int, largest: int) -> tuple[str, str]:
    """A cell's background and text colours (hex) for ``count`` of at most ``largest``."""
    heat = _heat(count, largest)
    background = to_hex(SHADES(heat))
    return background, LIGHT_TEXT if heat > LIGHT_ABOVE else DARK_TEXT


def heatmap_png(names: Sequence[str], matrix: Sequence[Sequence[int]], dpi: int = 150) -> bytes:
    """The confusion matrix (rows: true world, columns: the answer) as a PNG image."""
    n = len(names)
    largest = max((max(row) for row in matrix), default=0)
    # Small type for many worlds; the figure grows a little with them.
    font = max(5.0, min(10.0, 80.0 / max(n, 1)))
    side = min(7.0, 3.4 + 0.32 * n)
    figure = Figure(figsize=(side + 1.4, side), dpi=dpi, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    image = axes.imshow(
        np.asarray(matrix, dtype=float).reshape(n, n),
        cmap=SHADES,
        vmin=0.0,
        vmax=max(largest, 1),
        aspect="equal",
    )
    for i, row in enumerate(matrix):
        for j, count in enumerate(row):
            if count:
                colour = LIGHT_TEXT if _heat(count, largest) > LIGHT_ABOVE else DARK_TEXT
                axes.text(j, i, str(count), ha="center", va="center", color=colour, fontsize=font)
        # The correct answers, outlined.
        axes.add_patch(
            Rectangle(
                (i - 0.46, i - 0.46), 0.92, 0.92, fill=False, edgecolor=DARK_TEXT, lw=1.2, zorder=3
            )
        )
    axes.set_xticks(range(n), names, rotation=35, ha="right", rotation_mode="anchor")
    axes.set_yticks(range(n), names)
    axes.tick_params(labelsize=font, length=0)
    axes.set_xlabel("Answer given", fontsize=font + 1)
    axes.set_ylabel("World presented", fontsize=font + 1)
    axes.set_xticks([x - 0.5 for x in range(1, n)], minor=True)
    axes.set_yticks([y - 0.5 for y in range(1, n)], minor=True)
    axes.grid(which="minor", color="#ffffff", linewidth=1.0)
    axes.tick_params(which="minor", length=0)
    for spine in axes.spines.values():
        spine.set_visible(False)
    bar = figure.colorbar(image, ax=axes, shrink=0.6)
    bar.ax.yaxis.set_major_locator(MaxNLocator(integer=True, nbins=5))
    bar.ax.tick_params(labelsize=font)
    bar.set_label("Trials", fontsize=font + 1)
    bar.outline.set_visible(False)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=dpi, facecolor="white")
    return buffer.getvalue()

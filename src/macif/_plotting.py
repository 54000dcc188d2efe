"""The one matplotlib set-up of macif's figure modules (:mod:`macif.figures`,
:mod:`macif.report`, :mod:`macif.evaluate`).

matplotlib loads only when a figure is drawn. Figures written to files are plain
:class:`matplotlib.figure.Figure` objects rendered by Agg, without pyplot (no GUI backend, about
a second less import); the evaluation plots, which a user may want to show, go through pyplot
with the Agg backend unless another one was chosen already. Nothing here calls ``plt.show``.
"""

from __future__ import annotations

import importlib
from typing import Any

#: The matplotlib modules the file figures use (:func:`import_matplotlib`).
_FIGURE_MODULES = (
    "matplotlib.figure",
    "matplotlib.patches",
    "matplotlib.collections",
    "matplotlib.lines",
    "matplotlib.ticker",
    "matplotlib.backends.backend_agg",
)


def new_figure(width_in: float, height_in: float, **options: Any) -> Any:
    """A matplotlib Figure of ``width_in`` x ``height_in`` inches, without pyplot."""
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in), **options)


def circle_patch(center: tuple[float, float], radius: float, **style: Any) -> Any:
    """A :class:`matplotlib.patches.Circle` to add to an Axes."""
    from matplotlib.patches import Circle

    return Circle(center, radius, **style)


def patch_collection(patches: list[Any]) -> Any:
    """``patches`` as one :class:`matplotlib.collections.PatchCollection`, each in its own style."""
    from matplotlib.collections import PatchCollection

    return PatchCollection(patches, match_original=True)


def legend_handle(**style: Any) -> Any:
    """An empty :class:`matplotlib.lines.Line2D` of ``style`` for a legend's entry."""
    from matplotlib.lines import Line2D

    return Line2D([], [], **style)


def nice_ticks(vmin: float, vmax: float, nbins: int) -> Any:
    """Round tick values around ``vmin``-``vmax``, at most ``nbins`` intervals (an Axes' default
    choice: :class:`matplotlib.ticker.MaxNLocator`); some may fall outside the range."""
    from matplotlib.ticker import MaxNLocator

    return MaxNLocator(nbins=nbins, steps=[1, 2, 2.5, 5, 10]).tick_values(vmin, vmax)


def pyplot() -> Any:
    """``matplotlib.pyplot``, on the Agg backend unless a backend was already selected."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def import_matplotlib() -> None:
    """Import the parts of matplotlib the figures use (a worker does it while it waits)."""
    for name in _FIGURE_MODULES:
        importlib.import_module(name)

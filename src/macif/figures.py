"""Figures of a stem fit: section points with the circles before and after correction, and the
diameter profile over height (like the MACiF paper's Figures 7-8).

matplotlib is imported only when a figure is drawn (:mod:`macif._plotting`: a plain Figure
rendered by Agg, without pyplot); nothing here calls ``plt.show``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ._atomic import atomic_path
from ._plotting import new_figure
from .cloud import PointCloud
from .stem import StemResult, input_points

#: Section heights drawn in the circle panels, metres (the nearest sections with points).
PANEL_HEIGHTS_M = (0.5, 1.3, 3.0, 6.0, 9.0, 12.0)


def _circle(ax: Any, x: float, y: float, r: float, **style: Any) -> None:
    if np.isfinite([x, y, r]).all() and r > 0:
        t = np.linspace(0, 2 * np.pi, 181)
        ax.plot(x + r * np.cos(t), y + r * np.sin(t), **style)


def plot_stem(
    cloud_or_xyz: PointCloud | npt.ArrayLike, result: StemResult, *, path: str | Path | None = None
) -> Any:
    """Draw the stem figure; write it to ``path`` (atomically) when given.

    Parameters
    ----------
    cloud_or_xyz : PointCloud or array-like of shape (n_points, 3)
        What was given to :func:`macif.fit_stem`, metres.
    result : StemResult
    path : str or Path, optional
        Output image; the format follows the suffix.

    Returns
    -------
    matplotlib.figure.Figure
    """
    local, offset = input_points(cloud_or_xyz)
    pts = local + offset  # the frame of the result's x_m, y_m
    z_pts = result.axis.forward(local)[:, 2]
    sec = result.sections
    half = float(result.params.get("thickness_m", 0.07)) / 2
    fig = new_figure(13, 6.5, layout="constrained")
    grid = fig.add_gridspec(2, 4)
    z = np.asarray(sec["z_m"], dtype=float)
    has_points = np.asarray(sec["n_points"]) > 0
    panels = []
    for h in PANEL_HEIGHTS_M:
        if has_points.any():
            k = int(np.flatnonzero(has_points)[np.argmin(np.abs(z[has_points] - h))])
            if k not in panels:
                panels.append(k)
    for i, k in enumerate(panels[:6]):
        ax = fig.add_subplot(grid[i // 3, i % 3])
        sel = (z_pts >= z[k] - half) & (z_pts < z[k] + half)
        ax.scatter(pts[sel, 0], pts[sel, 1], s=2, c="0.4", linewidths=0)
        _circle(ax, sec["initial_x_m"][k], sec["initial_y_m"][k], sec["initial_radius_m"][k],
                color="tab:red", ls="--", lw=1, label="initial")
        _circle(ax, sec["x_m"][k], sec["y_m"][k], sec["radius_m"][k], color="tab:blue", lw=1.5,
                label=str(sec["status"][k]))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"z = {z[k]:.2f} m", fontsize=9)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=7, loc="upper right")
    prof = fig.add_subplot(grid[:, 3])
    prof.plot(2 * np.asarray(sec["initial_radius_m"], dtype=float), z, ".", ms=2, color="tab:red",
              label="initial fit")
    prof.plot(np.asarray(sec["diameter_m"], dtype=float), z, "-", color="tab:blue", label=result.method)
    d = np.asarray(sec["diameter_m"], dtype=float)
    finite = np.isfinite(d)
    if finite.any():
        prof.set_xlim(0, 1.5 * float(np.nanmax(d)))
    prof.set_xlabel("diameter (m)")
    prof.set_ylabel("height (m)")
    prof.set_title(f"DBH {100 * result.dbh_m:.1f} cm ({result.dbh_status})", fontsize=9)
    prof.legend(fontsize=7)
    if path is not None:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=110)
    return fig


__all__ = ["PANEL_HEIGHTS_M", "plot_stem"]

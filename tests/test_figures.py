"""The plot run's figures: drawn in pieces as in one call; the profile sheet's panels."""

from __future__ import annotations

import math

import numpy as np
import pytest

from macif.errors import InvalidInputError
from macif.figures import FIGURE_KINDS, plot_profiles, write_figures
from macif.pipeline import PlotConfig, process_plot
from macif.table import Table


@pytest.fixture(scope="module")
def result(small_plot):
    return process_plot(small_plot, config=PlotConfig(method="lsq"))


def _args(result, folder):
    offset = (float(result.cloud.offset[0]), float(result.cloud.offset[1]))
    return (result.trees, result.sections, folder, offset, result.plot, result.height_curve,
            result.config.dbh_class_width_m, result.config.breast_height_m)  # fmt: skip


def test_figures_drawn_in_two_pieces_are_the_files_of_one_call(result, tmp_path):
    whole = write_figures(*_args(result, tmp_path / "whole"))
    assert list(whole) == ["fig_plot_map", "fig_dbh_histogram", "fig_height_curve", "fig_profiles_1"]
    sheets = write_figures(*_args(result, tmp_path / "pieces"), kinds=("profiles",))
    rest = write_figures(*_args(result, tmp_path / "pieces"), kinds=FIGURE_KINDS[:3])
    assert list(sheets) == ["fig_profiles_1"] and list(rest) == list(whole)[:3]
    for kind, path in {**rest, **sheets}.items():
        assert path.read_bytes() == whole[kind].read_bytes(), kind
    with pytest.raises(InvalidInputError, match="figure kind must be one of"):
        write_figures(*_args(result, tmp_path / "bad"), kinds=("map",))


def _sections(tree_id, diameters_m, initial_m, status):
    n = len(diameters_m)
    return Table({"tree_id": [tree_id] * n, "z_m": 0.5 + 0.5 * np.arange(n), "diameter_m": diameters_m,
                  "initial_radius_m": np.asarray(initial_m) / 2, "status": np.array(status, dtype=object)})  # fmt: skip


def test_the_profile_sheet_draws_each_tree_in_its_panel_with_ticks_and_labels():
    sections = Table.concat([
        _sections(1, [0.30, 0.29, math.nan, 0.27], [0.30, 0.9, 0.28, 0.26], ["reference", "accepted", "empty", "corrected"]),
        _sections(2, [0.20, 0.19, 0.18], [0.21, 0.19, 0.18], ["accepted", "carried", "failed"]),
    ])  # fmt: skip
    trees = Table({"tree_id": [1, 2], "height_m": [12.0, 8.0], "dbh_m": [0.295, 0.195]})
    fig = plot_profiles(sections, [1, 2], trees=trees)
    (ax,) = fig.axes  # one Axes for the sheet, in figure fractions
    texts = [t.get_text() for t in ax.texts]
    assert {"tree 1", "tree 2", "diameter (cm)", "height (m)"} <= set(texts)
    # ticks within the panels: tree 1 0-39 cm and 0-12.4 m, tree 2 0-26 cm and 0-8.2 m
    ticks = ["0", "0", "10", "20", "5"]
    assert sorted(texts[:5]) == ticks and sorted(texts[8:13]) == ticks
    assert "40" not in texts and "30" not in texts and "15" not in texts
    frame, initial, final = ax.lines[:3]
    assert np.isnan(initial.get_xdata()[1])  # the 90 cm initial fit is off tree 1's panel: cut
    x, y = final.get_xdata(), final.get_ydata()
    box = frame.get_xydata()[:5]  # tree 1's frame, closed, around its points
    assert (box[0] == box[4]).all() and box[0, 0] < np.nanmin(x[:4]) and np.nanmax(x[:4]) < box[1, 0]
    assert np.isnan(x[2]) and np.isnan(x[4])  # the empty section, then the gap between trees
    assert x[:2].max() < x[5:8].min()  # tree 2's panel is right of tree 1's
    np.testing.assert_allclose(np.diff(y[5:8]), np.diff(y[5:8])[0])  # sections 0.5 m apart
    coloured = {ln.get_color(): len(ln.get_xdata()) for ln in ax.lines[3:-1]}
    assert coloured == {"darkgreen": 1, "tab:green": 2, "tab:blue": 1, "tab:orange": 1, "tab:red": 1}
    assert np.isfinite(ax.lines[-1].get_xdata()).sum() == 2  # a DBH diamond per tree
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert legend[-2:] == ["initial fit", "DBH at 1.3 m"]
    partial = plot_profiles(sections, [1, 2], trees=Table({"tree_id": [2.0], "dbh_m": [0.195]}))
    diamonds = partial.axes[0].lines[-1].get_xdata()  # tree 1 not in the table: no DBH, no height
    assert np.isnan(diamonds[0]) and np.isfinite(diamonds[2])

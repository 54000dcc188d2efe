"""report.html: one self-contained page whose figures, stand, doubtful trees, tree table and
links are checked by parsing it (html.parser), not only that it rendered."""

from __future__ import annotations

import base64
import csv
import dataclasses
import math
import re
from html.parser import HTMLParser

import numpy as np
import pytest

from macif.figures import plot_height_curve, plot_map
from macif.inventory import PlotArea
from macif.outputs import write_outputs
from macif.pipeline import PlotConfig, process_plot
from macif.report import doubtful_trees
from macif.table import Table

PNG = b"\x89PNG\r\n\x1a\n"


class _Page(HTMLParser):
    """The parts of the page the tests look at: title, images, links, tables, lists, text."""

    def __init__(self) -> None:
        super().__init__()
        self.title = ""
        self.images: list[str] = []
        self.links: list[str] = []
        self.tables: dict[str, list[list[str]]] = {}
        self.lists: dict[str, list[str]] = {}
        self.text: list[str] = []
        self._stack: list[str] = []
        self._table: list[list[str]] | None = None
        self._list: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self._stack.append(tag)
        if tag == "img":
            self.images.append(a["src"])
        elif tag == "a":
            self.links.append(a["href"])
        elif tag == "table" and a.get("class"):
            self._table = self.tables.setdefault(a["class"].split()[-1], [])
        elif tag == "tr" and self._table is not None:
            self._table.append([])
        elif tag in ("td", "th") and self._table is not None:
            self._table[-1].append("")
        elif tag == "ul" and a.get("class"):
            self._list = self.lists.setdefault(a["class"], [])
        elif tag == "li" and self._list is not None:
            self._list.append("")

    def handle_endtag(self, tag):
        if self._stack and self._stack[-1] == tag:
            self._stack.pop()
        if tag == "table":
            self._table = None
        elif tag == "ul":
            self._list = None

    def handle_data(self, data):
        where = self._stack[-1] if self._stack else ""
        if where == "style":
            return
        self.text.append(data)
        if where == "title":
            self.title += data
        if self._table is not None and self._table and self._table[-1] and where in ("td", "th"):
            self._table[-1][-1] += data
        if self._list is not None and self._list:
            self._list[-1] += data


def _parse(path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


@pytest.fixture(scope="module")
def run(small_plot, tmp_path_factory):
    """The small plot's outputs, its first tree's DBH failed and its second's interval wide."""
    result = process_plot(small_plot, config=PlotConfig(method="lsq"))
    trees = result.trees
    n = len(trees)
    assert n >= 3
    dbh = np.asarray(trees["dbh_m"], dtype=float).copy()
    status = np.asarray(trees["dbh_status"]).astype(object).copy()
    message = np.asarray(trees["message"]).astype(object).copy()
    low = np.asarray(trees["dbh_ci_low_m"], dtype=float).copy()
    high = np.asarray(trees["dbh_ci_high_m"], dtype=float).copy()
    dbh[0], status[0], message[0] = math.nan, "failed", "too few points at breast height (12)"
    low[0] = high[0] = math.nan
    low[1], high[1] = dbh[1] - 0.025, dbh[1] + 0.025
    trees = trees.with_columns(dbh_m=dbh, dbh_status=status, message=message,
                               dbh_ci_low_m=low, dbh_ci_high_m=high)  # fmt: skip
    result = dataclasses.replace(result, trees=trees)
    out = tmp_path_factory.mktemp("report")
    written = write_outputs(result, out)
    return result, written, out, _parse(written["report"])


def test_the_title_names_the_input(run):
    result, _, _, page = run
    assert result.cloud.name == "small"
    assert "small" in page.title


def test_every_figure_is_embedded_as_a_png_and_the_page_needs_no_other_file(run):
    _, written, _, page = run
    figures = [k for k in written if k.startswith("fig_")]
    assert len(page.images) == len(figures) == 4  # map, histogram, heights, one profile sheet
    for src in page.images:
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1], validate=True)[:8] == PNG
    embedded = {base64.b64decode(src.split(",", 1)[1]) for src in page.images}
    assert embedded == {written[k].read_bytes() for k in figures}  # drawn once, the same files


def test_links_to_the_other_outputs_are_relative_and_exist(run):
    *_, out, page = run
    for name in ("trees.csv", "sections.csv", "stand.csv", "dbh_classes.csv", "run.json",
                 "trees.geojson", "small_trees.laz", "small_circles.laz"):  # fmt: skip
        assert name in page.links, name
    for href in page.links:
        assert not re.match(r"^([a-z]+:|/)", href), href  # relative: no scheme, no root
        assert (out / href).is_file(), href


def test_the_stand_table_shows_stand_csv_rounded(run):
    _, written, _, page = run
    with written["stand_csv"].open(encoding="utf-8") as f:
        stand = {k: v for k, v in next(csv.DictReader(f)).items()}
    shown = {row[0]: row[1] for row in page.tables["stand"]}
    assert shown["Stems"] == f"{float(stand['stems_per_ha']):.0f} /ha"
    assert shown["Basal area"].startswith(f"{float(stand['basal_area_m2_per_ha']):.2f} m²/ha (")
    assert shown["Quadratic mean DBH"] == f"{100 * float(stand['qmd_m']):.1f} cm"
    assert shown["Mean height"] == f"{float(stand['mean_height_m']):.1f} m"
    assert shown["Stem volume"].startswith(f"{float(stand['volume_m3_per_ha']):.1f} m³/ha")
    assert shown["Plot area"].startswith(f"{float(stand['area_ha']):.3f} ha")
    assert shown["Trees in the plot"] == f"{stand['n_trees']} (1 without a DBH, 1 of them imputed)"
    assert shown["Basal area"].endswith(f"({stand['basal_area_method']})")
    assert "imputed for 1: stem profile 1" in stand["basal_area_method"]  # its sections are there
    classes = page.tables["classes"][1:]
    with written["dbh_classes_csv"].open(encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    assert [c[3] for c in classes] == [f"{float(r['stems_per_ha']):.0f}" for r in rows]
    assert sum(int(c[2]) for c in classes) == 1  # the failed tree, in its imputed class


def test_a_tiled_run_writes_the_figures_and_the_report_of_an_untiled_one(small_plot, tmp_path):
    from macif.tiles import process_tiled, write_tiled_outputs

    config = PlotConfig(method="lsq", plot_radius_m=5.0)
    whole = write_outputs(process_plot(small_plot, config=config), tmp_path / "whole")
    tiled_result = process_tiled(small_plot, tile_size_m=6.0, buffer_m=6.0, config=config,
                                 outdir=tmp_path / "tiled")  # fmt: skip
    assert len(tiled_result.tiles) >= 2
    tiled = write_tiled_outputs(tiled_result, tmp_path / "tiled")
    assert {k for k in tiled if k.startswith("fig_")} == {k for k in whole if k.startswith("fig_")}
    pages = [_parse(w["report"]) for w in (whole, tiled)]
    assert "small" in pages[1].title and len(pages[1].images) == len(pages[0].images)
    assert pages[1].tables["stand"] == pages[0].tables["stand"]
    assert len(pages[1].tables["trees"]) == len(pages[0].tables["trees"])
    assert all((tmp_path / "tiled" / href).is_file() for href in pages[1].links)
    assert "report" not in write_tiled_outputs(tiled_result, tmp_path / "bare", figures=False)


def test_the_doubtful_list_names_the_failed_tree_with_its_message_and_the_wide_interval(run):
    result, _, _, page = run
    first, second = (int(t) for t in result.trees["tree_id"][:2])
    items = page.lists["doubtful"]
    failed = [i for i in items if i.startswith(f"tree {first}:")]
    assert failed and "DBH failed: too few points at breast height (12)" in failed[0]
    assert re.search(r"the stand counts it with an imputed diameter of \d+\.\d cm \(stem profile\)", failed[0])
    wide = [i for i in items if i.startswith(f"tree {second}:")]
    assert wide and "wide DBH interval" in wide[0]


def test_the_tree_table_is_rounded_for_people_with_units(run):
    result, _, _, page = run
    head, *rows = page.tables["trees"]
    assert head[:5] == ["Tree", "x (m)", "y (m)", "DBH (cm)", "DBH 95 % interval (cm)"]
    assert "Height (m)" in head and len(rows) == len(result.trees)
    col = {h: i for i, h in enumerate(head)}
    assert rows[0][col["DBH (cm)"]] == "–" and rows[0][col["DBH status"]] == "failed"
    for row in rows[1:]:
        assert re.fullmatch(r"\d+\.\d", row[col["DBH (cm)"]])
        assert re.fullmatch(r"\d+\.\d-\d+\.\d", row[col["DBH 95 % interval (cm)"]])
        assert re.fullmatch(r"\d+\.\d\d", row[col["x (m)"]])
        assert re.fullmatch(r"\d+\.\d|–", row[col["Height (m)"]])


def test_no_number_is_printed_with_more_than_three_decimals(run):
    text = " ".join(run[3].text)
    assert re.search(r"\d\.\d{3}", text)  # the check can see volumes (m³, three decimals)
    assert not re.search(r"\d\.\d{4,}", text), re.search(r"\S*\d\.\d{4,}\S*", text).group()


def _trees(**columns) -> Table:
    n = len(columns["tree_id"])
    base = {"dbh_m": [0.3] * n, "dbh_status": ["measured"] * n, "dbh_quality": ["good"] * n,
            "dbh_ci_low_m": [0.29] * n, "dbh_ci_high_m": [0.31] * n, "height_m": [20.0] * n,
            "height_status": ["measured"] * n, "message": [""] * n}  # fmt: skip
    base.update(columns)
    return Table({k: np.asarray(v, dtype=object if isinstance(v[0], str) else float)
                  for k, v in base.items()})  # fmt: skip


def test_doubtful_trees_gives_each_reason_and_leaves_good_trees_out():
    trees = _trees(
        tree_id=[1, 2, 3, 4, 5, 6, 7],
        dbh_status=["measured", "failed", "interpolated", "measured", "measured", "measured", "corrected"],
        dbh_quality=["good", "none", "good", "one_sided", "good", "good", "good"],
        dbh_ci_high_m=[0.31, 0.31, 0.31, 0.31, 0.33, 0.31, 0.31],
        height_status=["measured", "measured", "measured", "measured", "measured", "short", "modelled"],
        message=["", "no circle at breast height", "", "", "", "", ""],
    )
    found = dict(doubtful_trees(trees))
    assert 1 not in found
    assert found[2] == ["DBH failed: no circle at breast height"]  # "none" is not repeated
    assert found[3] == ["DBH interpolated from the sections around breast height"]
    assert found[4][0].startswith("DBH quality one_sided (")
    assert found[5] == ["wide DBH interval: 29.0-33.0 cm"]
    assert "short" in found[6][0] and "modelled" in found[7][0]


def test_a_wide_interval_grade_is_given_once_with_its_interval():
    trees = _trees(tree_id=[1, 2], dbh_m=[0.3, 0.1], dbh_quality=["wide_interval"] * 2,
                   dbh_ci_low_m=[0.25, 0.088], dbh_ci_high_m=[0.35, 0.112])  # fmt: skip
    found = dict(doubtful_trees(trees))
    assert found[1] == [
        "DBH quality wide_interval (95 % interval 25.0-35.0 cm, more than 10 % of the DBH on "
        "either side)"
    ]
    assert found[2][0].startswith("DBH quality wide_interval (95 % interval 8.8-11.2 cm")


def test_the_map_draws_a_polygon_plot_and_greys_the_trees_outside():
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    plot = PlotArea(area_ha=0.01, area_source="boundary plot.gpkg", boundary_m=square)
    trees = _trees(tree_id=[1, 2], x_m=[5.0, 15.0], y_m=[5.0, 5.0], in_plot=[True, False])
    ax = plot_map(trees, plot=plot)
    boundary = [ln for ln in ax.lines if len(ln.get_xdata()) == 5]
    assert boundary and np.allclose(boundary[0].get_xydata(), np.vstack([square, square[:1]]))
    (circles,) = ax.collections  # the trees' circles, one artist
    colours = circles.get_edgecolor()[:, :3]
    assert not np.allclose(colours[0], colours[1]) and np.allclose(colours[1], [0.55] * 3)
    assert [ls[1] is None for ls in circles.get_linestyle()] == [True, False]  # outside: dashed
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "outside the plot" in labels and "plot (boundary plot.gpkg)" in labels


def test_the_height_chart_marks_short_and_modelled_heights_apart_from_measured():
    trees = _trees(tree_id=[1, 2, 3, 4], dbh_m=[0.2, 0.3, 0.4, 0.25],
                   height_status=["measured", "measured", "short", "modelled"])  # fmt: skip
    ax = plot_height_curve(trees, {"a": 0.012, "b": 0.2, "rmse_m": 1.0})
    by_label = {ln.get_label(): ln for ln in ax.lines}
    assert set(by_label) >= {"measured height (2)", "short (a lower bound) (1)",
                             "modelled (Näslund curve) (1)", "Näslund curve (RMSE 1.0 m)"}  # fmt: skip
    markers = {by_label[k].get_marker() for k in by_label if "(1)" in k or "(2)" in k}
    assert len(markers) == 3

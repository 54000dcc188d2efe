"""`macif demo` end to end, and the HTML report in a real browser when one is installed."""

from __future__ import annotations

import shutil
import subprocess

import pytest
from click.testing import CliRunner

from macif.cli import cli


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    result = CliRunner().invoke(cli, ["demo", "-o", str(out)])
    assert result.exit_code == 0, result.output
    return out, result.output


def test_demo_finds_the_trees_and_prints_them_beside_the_truth(demo_out):
    out, text = demo_out
    assert "found 10 of 10 trees" in text
    assert "dbh_true_cm" in text
    for name in (
        "trees.csv",
        "sections.csv",
        "trees.geojson",
        "demo_plot_trees.laz",
        "demo_plot_circles.laz",
        "report.html",
        "run.json",
        "truth.csv",
    ):
        assert (out / name).exists(), name


def _browser() -> str | None:
    return next(
        (b for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None
    )


@pytest.mark.skipif(_browser() is None, reason="no Chromium installed (apt-get install chromium)")
def test_report_renders_in_headless_chromium(demo_out, tmp_path):
    out, _ = demo_out
    shot = tmp_path / "report.png"
    subprocess.run(
        [
            _browser(),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            f"--screenshot={shot}",
            "--window-size=1200,1600",
            (out / "report.html").as_uri(),
        ],
        check=True,
        capture_output=True,
        timeout=120,
    )
    assert shot.stat().st_size > 20_000  # a page with tables and figures, not a blank one
    dom = subprocess.run(
        [
            _browser(),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--dump-dom",
            (out / "report.html").as_uri(),
        ],
        check=True,
        capture_output=True,
        text=True,
        timeout=120,
    ).stdout
    assert dom.count("<tr>") >= 10 and "plot_map.png" in dom  # linked under its figure
    assert dom.count('src="data:image/png;base64,') >= 4  # and embedded: map, histogram, heights, profiles

"""Resumable batches: finished inputs are skipped, a failing input is reported, the rest runs."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

import macif.batch
import macif.pipeline
from macif.batch import run_batch, warm_up_worker
from macif.errors import InvalidInputError
from macif.pipeline import PlotConfig

CONFIG = PlotConfig(method="lsq")


@pytest.fixture
def two_plots(small_plot, tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    paths = [folder / "a.laz", folder / "b.laz"]
    for p in paths:
        shutil.copy(small_plot, p)
    return paths


def test_interrupted_batch_resumes(two_plots, tmp_path, monkeypatch):
    out = tmp_path / "out"
    real = macif.pipeline.process_plot

    def second_crashes(path, **kwargs):
        if str(path).endswith("b.laz"):
            raise RuntimeError("killed")
        return real(path, **kwargs)

    monkeypatch.setattr(macif.batch, "process_plot", second_crashes)
    first = run_batch(two_plots, out, config=CONFIG, figures=False)
    assert [i.status for i in first.inputs] == ["done", "failed"]
    assert "RuntimeError: killed" in first.inputs[1].error
    assert not (out / "b" / "run.json").exists()
    record = json.loads((out / "a" / "run.json").read_text())
    assert record["peak_memory_mb"]["main"] > 0 and record["timings_s"]["total"] > 0

    monkeypatch.setattr(macif.batch, "process_plot", real)
    again = run_batch(two_plots, out, config=CONFIG, figures=False)
    assert [i.status for i in again.inputs] == ["skipped", "done"]
    assert again.inputs[0].n_trees == first.inputs[0].n_trees == 4
    merged = (out / "trees.csv").read_text().splitlines()
    assert len(merged) == 1 + 8 and merged[0].startswith("source,tree_id")
    stands = (out / "stand.csv").read_text().splitlines()  # one stand row per input
    assert len(stands) == 3 and stands[0].startswith("input,area_ha,area_source")
    assert [line.split(",")[0] for line in stands[1:]] == ["a.laz", "b.laz"]
    assert (out / "a" / "dbh_classes.csv").exists() and (out / "b" / "dbh_classes.csv").exists()

    forced = run_batch(two_plots[:1], out / "a", config=CONFIG, figures=False, force=True)
    assert forced.inputs[0].status == "done"


def test_workers_give_the_same_outputs_and_record_their_memory(two_plots, tmp_path):
    one = run_batch(two_plots[:1], tmp_path / "one", config=CONFIG, workers=1)
    two = run_batch(two_plots[:1], tmp_path / "two", config=CONFIG, workers=2)
    assert [i.status for i in one.inputs + two.inputs] == ["done", "done"]
    for name in ("trees.csv", "sections.csv", "figures/plot_map.png", "figures/profiles_1.png"):
        assert (tmp_path / "two" / name).read_bytes() == (tmp_path / "one" / name).read_bytes()
    memory = json.loads((tmp_path / "two" / "run.json").read_text())["peak_memory_mb"]
    assert memory["main"] > 0 and memory["worker_max"] > 0
    assert "worker_max" not in json.loads((tmp_path / "one" / "run.json").read_text())["peak_memory_mb"]


def test_a_batch_keeps_its_workers_for_every_input_and_renews_them_after_a_failure(
    two_plots, tmp_path, monkeypatch
):
    """One pool of workers serves the inputs in turn (their imports and kernels load once);
    an input that fails stops it, and the next input starts a new one. The results are those
    of one process."""
    from macif.parallel import ProcessMap

    pools = []
    new_pool = ProcessMap._new_pool
    monkeypatch.setattr(ProcessMap, "_new_pool", lambda self: pools.append(1) or new_pool(self))
    broken = two_plots[0].parent / "broken.laz"
    broken.write_bytes(b"not a LAZ file")
    kept = run_batch(two_plots, tmp_path / "kept", config=CONFIG, workers=2, figures=False)
    assert [i.status for i in kept.inputs] == ["done", "done"] and len(pools) == 1
    renewed = run_batch(
        [two_plots[0], broken, two_plots[1]], tmp_path / "renewed", config=CONFIG, workers=2,
        figures=False,
    )  # fmt: skip
    assert [i.status for i in renewed.inputs] == ["done", "failed", "done"] and len(pools) == 3
    alone = run_batch(two_plots[1:], tmp_path / "alone", config=CONFIG, figures=False)
    for out in (tmp_path / "kept" / "b", tmp_path / "renewed" / "b"):
        assert (out / "trees.csv").read_bytes() == (tmp_path / "alone" / "trees.csv").read_bytes()
    assert alone.inputs[0].n_trees == 4


@pytest.mark.parametrize(("method", "figures"), [("macif", False), ("lsq", True)])
def test_the_worker_warm_up_runs(method, figures):
    warm_up_worker(PlotConfig(method=method), figures)  # a failure would be silent in a worker


def test_a_worker_that_fits_stems_loads_no_scipy_module_it_does_not_use():
    """A pool worker's warm-up (the stem fit and the figures) leaves out scipy's spatial,
    sparse and ndimage packages, a third of a second of CPU at each worker's start."""
    code = (
        "import sys; from macif.batch import warm_up_worker; from macif.pipeline import PlotConfig;"
        "warm_up_worker(PlotConfig(), figures=True);"
        "print(sorted(m for m in ('scipy.spatial', 'scipy.sparse', 'scipy.ndimage') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.split("\n")[-2] == "[]"


def test_changed_settings_redo_the_input(two_plots, tmp_path):
    out = tmp_path / "out"
    run_batch(two_plots[:1], out, config=CONFIG, figures=False)
    again = run_batch(two_plots[:1], out, config=CONFIG, figures=False, tile_size_m=8.0)
    assert again.inputs[0].status == "done"
    record = json.loads((out / "run.json").read_text())
    assert record["tiling"] == {"tile_size_m": 8.0, "buffer_m": 10.0}
    assert record["n_trees"] == 4 and (out / "tiles").is_dir()
    assert run_batch(two_plots[:1], out, config=CONFIG, tile_size_m=8.0).inputs[0].status == (
        "skipped"
    )


def test_cli_tiled_run(two_plots, tmp_path):
    from click.testing import CliRunner

    from macif.cli import cli

    out = tmp_path / "cli"
    args = [
        "run",
        str(two_plots[0]),
        "-o",
        str(out),
        "--method",
        "lsq",
        "--no-figures",
        "--tile-size",
        "8",
        "--buffer",
        "4",
        "--workers",
        "2",
    ]
    res = CliRunner().invoke(cli, args)
    assert res.exit_code == 0, res.output
    record = json.loads((out / "run.json").read_text())
    assert record["tiling"]["buffer_m"] == 4.0
    assert record["stand"]["area_source"] == "ground footprint" and record["stand"]["n_trees"] == 4
    assert (out / "stand.csv").exists() and (out / "dbh_classes.csv").exists()
    bad = CliRunner().invoke(cli, ["run", str(two_plots[0]), "-o", str(out), "--buffer", "4"])
    assert bad.exit_code != 0 and "--tile-size" in bad.output


def test_inputs_of_the_same_name_are_refused_and_one_given_twice_runs_once(two_plots, tmp_path):
    other = tmp_path / "elsewhere"
    other.mkdir()
    shutil.copy(two_plots[1], other / "a.laz")  # a different file named as the first input
    with pytest.raises(InvalidInputError, match=r"same name, so both would write into .*a"):
        run_batch([two_plots[0], other / "a.laz"], tmp_path / "out", config=CONFIG)
    assert not (tmp_path / "out").exists()  # refused before any work

    twice = [two_plots[0], two_plots[0].parent / ".." / "in" / "a.laz", two_plots[1]]
    done = run_batch(twice, tmp_path / "out", config=CONFIG, figures=False)
    assert [i.path.name for i in done.inputs] == ["a.laz", "b.laz"]
    assert [i.status for i in done.inputs] == ["done", "done"]


def test_a_skipped_input_reports_the_failures_its_run_recorded(two_plots, tmp_path):
    out = tmp_path / "out"
    run_batch(two_plots[:1], out, config=CONFIG, figures=False)
    record = json.loads((out / "run.json").read_text())
    record["failures"] = [{"tree_id": 1, "stage": "dbh", "reason": "x"}] * 2  # as a run with two
    (out / "run.json").write_text(json.dumps(record))
    again = run_batch(two_plots[:1], out, config=CONFIG, figures=False)
    assert again.inputs[0].status == "skipped" and again.inputs[0].n_failures == 2

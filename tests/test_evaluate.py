"""Tests of macif.evaluate (metrics, matching, the comparison, readers, writers) and ``macif evaluate``."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from conftest import shared_data
from macif.errors import InvalidInputError
from macif.evaluate import (
    HEIGHT_BANDS_M,
    ReferenceSample,
    error_table,
    evaluate_datasets,
    evaluate_stems,
    markdown_tables,
    match_trees,
    pine_profile_sample,
    reference_samples,
    treescope_samples,
    write_evaluation,
)
from macif.simulate import simulate_stem


def _csv_header(path):
    with open(path, newline="", encoding="utf-8") as fh:
        return next(csv.reader(fh))


# ------------------------------------------------------------------ metrics


def test_error_table_hand_computed():
    # errors 1, -2, 4 cm on references 30, 30, 40 cm; the fourth estimate failed.
    t = error_table([0.31, 0.28, 0.44, np.nan], [0.30, 0.30, 0.40, 0.30])
    assert (t["n"], t["n_failed"]) == (4, 1)
    # mean 1; deviations 0, -3, 3 -> sample variance 18 / 2 = 9
    assert_allclose([t["error_cm"], t["error_cm_std"]], [1.0, 3.0], rtol=1e-9)
    # abs 1, 2, 4: mean 7/3; squared deviations 16/9 + 1/9 + 25/9 = 42/9, / 2 = 7/3
    assert_allclose([t["abs_error_cm"], t["abs_error_cm_std"]], [7 / 3, math.sqrt(7 / 3)])
    # percent of the reference: 10/3, -20/3, 10 -> mean 20/9
    assert_allclose(t["error_pct"], 20 / 9, rtol=1e-9)
    assert_allclose(t["abs_error_pct"], (10 / 3 + 20 / 3 + 10) / 3, rtol=1e-9)
    # squared 1, 4, 16: mean 7; deviations -6, -3, 9 -> variance 126 / 2 = 63
    assert_allclose([t["squared_error_cm2"], t["squared_error_cm2_std"]], [7.0, math.sqrt(63)])
    assert_allclose(t["rmse_cm"], math.sqrt(7))
    # within 1 cm: the 1 cm error (of 4 stems); within 2 cm: also the -2 cm one (at the bound)
    assert (t["within_1cm"], t["within_2cm"]) == (0.25, 0.5)


def test_error_table_all_failed_and_single_value():
    t = error_table([np.nan, np.nan], [0.3, 0.3])
    assert (t["n"], t["n_failed"]) == (2, 2)
    assert math.isnan(t["error_cm"]) and math.isnan(t["abs_error_cm_std"])
    assert t["within_2cm"] == 0.0
    one = error_table([0.32], [0.30])
    assert_allclose(one["error_cm"], 2.0)
    assert math.isnan(one["error_cm_std"])  # ddof=1 needs two values


@pytest.mark.parametrize(
    ("est", "ref", "match"),
    [([0.3, 0.3], [0.3], "same length"), ([0.3], [0.0], "positive"), ([0.3], [np.nan], "positive")],
)
def test_error_table_rejects_bad_input(est, ref, match):
    with pytest.raises(InvalidInputError, match=match):
        error_table(est, ref)


def test_match_trees_radius_and_nan():
    det = [[0.0, 0.0], [np.nan, np.nan], [3.0, 3.0], [10.0, 0.0]]
    ref = [[10.3, 0.0], [0.1, 0.1], [3.0, 4.0]]
    i_det, i_ref = match_trees(det, ref, max_distance_m=0.5)
    # (3.0, 3.0) is 1 m from its reference: unmatched; the NaN position never matches.
    assert i_det.tolist() == [3, 0]
    assert i_ref.tolist() == [0, 1]
    assert match_trees(np.empty((0, 2)), ref)[0].size == 0


# ------------------------------------------------------------------ the comparison


@pytest.fixture(scope="module")
def tiny_stems():
    return [
        simulate_stem(rng=i, dbh_m=d, height_m=3.0, points_per_m2=2000.0)
        for i, d in enumerate((0.25, 0.32, 0.40))
    ]


@pytest.fixture(scope="module")
def tiny_result(tiny_stems):
    return evaluate_stems(tiny_stems, dataset="tiny", methods=("lsq", "hyper_rlts"), seed=3)


def test_evaluate_stems_rows_and_summary(tiny_stems, tiny_result):
    stems = tiny_result.stems
    assert len(stems) == 3 * 2
    assert stems["method"].tolist() == ["lsq", "hyper_rlts"] * 3
    assert set(stems["dataset"]) == {"tiny"}
    assert_allclose(stems["dbh_ref_m"][::2], [s.dbh_m for s in tiny_stems])
    assert_allclose(stems["error_m"], stems["dbh_m"] - stems["dbh_ref_m"])
    # clean, dense stems: every method within 1 cm of the tape DBH and centre
    assert np.all(np.abs(stems["error_m"]) < 0.01)
    assert np.all(stems["centre_error_m"] < 0.01)
    assert np.all(stems["seconds"] > 0)
    # the summary is error_table over the per-stem rows
    summary = tiny_result.summary
    assert summary["method"].tolist() == ["lsq", "hyper_rlts"]
    lsq = stems.select(stems["method"] == "lsq")
    assert_allclose(
        summary["abs_error_cm"][0], error_table(lsq["dbh_m"], lsq["dbh_ref_m"])["abs_error_cm"]
    )
    assert_allclose(summary["centre_error_median_cm"][0], 100 * np.median(lsq["centre_error_m"]))
    assert tiny_result.params["seed"] == 3
    assert tiny_result.params["n_stems"] == {"tiny": 3}


def test_evaluate_stems_profile_bands(tiny_result):
    bands = tiny_result.bands
    # 3 m stems: only the first two height bands have reference diameters
    assert sorted(set(bands["band_m"])) == ["0-2", "2-4"]
    assert np.all(bands["abs_error_cm"] < 1.0)
    profile = tiny_result.profile
    in_first = profile.select(
        (profile["z_m"] < HEIGHT_BANDS_M[0][1]) & (profile["method"] == "lsq")
    )
    assert bands["n"][0] == len(in_first)


def test_evaluate_does_not_mutate_and_is_reproducible(tiny_stems):
    sample = tiny_stems[0]
    before = sample.xyz.copy()
    a = evaluate_stems([sample], methods=("hyper_rlts",), seed=5)
    b = evaluate_stems([sample], methods=("hyper_rlts",), seed=5, workers=2)
    np.testing.assert_array_equal(sample.xyz, before)
    assert a.stems["dbh_m"][0] == b.stems["dbh_m"][0]


def test_evaluate_datasets_without_centre_and_progress(tiny_stems):
    real = ReferenceSample(name="r", xyz=tiny_stems[1].xyz, dbh_m=0.33, note="suspect")
    calls = []
    res = evaluate_datasets(
        {"sim": tiny_stems[:1], "field": [real]},
        methods=("lsq",),
        progress=lambda done, total: calls.append((done, total)),
    )
    assert res.datasets == ("sim", "field")
    assert calls[-1] == (2, 2)
    field = res.stems.select(res.stems["dataset"] == "field")
    assert field["note"].tolist() == ["suspect"]
    assert math.isnan(field["centre_error_m"][0])
    assert math.isnan(res.summary["centre_error_median_cm"][1])
    assert_allclose(field["error_m"], field["dbh_m"] - 0.33)


def test_evaluate_rejects_unknown_method(tiny_stems):
    with pytest.raises(InvalidInputError, match="method"):
        evaluate_stems(tiny_stems[:1], methods=("kasa",))


# ------------------------------------------------------------------ writers


def test_write_evaluation_files_and_headers(tiny_result, tmp_path):
    written = write_evaluation(tiny_result, tmp_path / "out")
    names = {p.name for p in written.values()}
    assert {"tables.md", "stems.csv", "summary.csv", "profile.csv", "bands.csv"} <= names
    assert {"abs_error.png", "estimates.png", "profile_error.png", "evaluation.json"} <= names
    for p in written.values():
        if p.suffix == ".png":
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert _csv_header(written["stems"])[:8] == [
        "dataset", "stem", "method", "note", "dbh_ref_m", "dbh_m", "error_m", "dbh_unchecked_m",
    ]  # fmt: skip
    summary_header = _csv_header(written["summary"])
    for column in (
        "error_cm",
        "error_cm_std",
        "abs_error_pct",
        "squared_error_cm2_std",
        "n_failed",
    ):
        assert column in summary_header
    md = written["tables"].read_text(encoding="utf-8")
    assert "### tiny (3 stems)" in md
    assert "| Method | Error cm | % | Abs. error cm | % | Squared error cm² |" in md
    lsq_line = next(line for line in md.splitlines() if line.startswith("| LSQ |"))
    row = tiny_result.summary.rows()[0]
    assert f"{row['error_cm']:.2f} ({row['error_cm_std']:.2f})" in lsq_line
    assert not list((tmp_path / "out").glob(".*part*"))  # atomic: no temporary files left


def test_markdown_tables_mark_failures():
    # a stem with too few points fails with every method and is counted as such
    bad = ReferenceSample(name="empty", xyz=np.zeros((4, 3)), dbh_m=0.3)
    res = evaluate_stems([bad], methods=("lsq",))
    assert res.summary["n_failed"][0] == 1
    assert "| 1/1 |" in markdown_tables(res)


# ------------------------------------------------------------------ reference data


def _write_reference(tmp_path, tiny_stems, header=("file", "dbh_cm")):
    for i, s in enumerate(tiny_stems[:2]):
        np.save(tmp_path / f"s{i}.npy", s.xyz)
    ref = tmp_path / "ref.csv"
    rows = [",".join(header)] + [
        f"s{i}.npy,{100 * s.dbh_m:.3f}" for i, s in enumerate(tiny_stems[:2])
    ]
    ref.write_text("\n".join(rows) + "\n", encoding="utf-8")
    return ref


def test_reference_samples_cm_and_selection(tmp_path, tiny_stems):
    ref = _write_reference(tmp_path, tiny_stems)
    samples = reference_samples(ref)
    assert [s.name for s in samples] == ["s0", "s1"]
    assert_allclose([s.dbh_m for s in samples], [s.dbh_m for s in tiny_stems[:2]], atol=1e-5)
    only = reference_samples(ref, files=[tmp_path / "s1.npy"])
    assert [s.name for s in only] == ["s1"]
    with pytest.raises(InvalidInputError, match="no row"):
        reference_samples(ref, files=[tmp_path / "other.npy"])


def test_treescope_samples_real_data():
    samples = treescope_samples(shared_data("treescope"))
    assert len(samples) == 20
    assert sum(s.note == "suspect" for s in samples) == 4
    tree3 = next(s for s in samples if s.name == "tree_3")
    assert_allclose(tree3.dbh_m, 0.257)
    assert tree3.xyz.shape == (10217, 3)


def test_pine_profile_sample_real_data():
    data = shared_data("treels")
    pine = pine_profile_sample(data / "pine.laz", data / "pine_field_diameters.csv")
    assert_allclose(pine.dbh_m, 0.253)
    assert len(pine.truth) == 18
    assert_allclose(pine.truth["radius_m"], pine.truth["diameter_m"] / 2)
    assert pine.xyz.shape == (93520, 3)


# ------------------------------------------------------------------ CLI


def _cli():
    pytest.importorskip("click")
    from click.testing import CliRunner

    from macif.cli import cli

    return CliRunner(), cli


def test_cli_simulate_writes_tables(tmp_path):
    runner, cli = _cli()
    out = tmp_path / "ev"
    result = runner.invoke(
        cli,
        ["evaluate", "--simulate", "2", "--kinds", "original", "--methods", "lsq", "-o", str(out),
         "--no-figures"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "### original (2 stems)" in result.stdout
    assert "| LSQ |" in result.stdout
    assert (out / "tables.md").read_text(encoding="utf-8").startswith("### original (2 stems)")
    assert len((out / "stems.csv").read_text().splitlines()) == 1 + 2


def test_cli_files_with_reference(tmp_path, tiny_stems):
    runner, cli = _cli()
    ref = _write_reference(tmp_path, tiny_stems)
    result = runner.invoke(
        cli, ["evaluate", str(tmp_path / "s0.npy"), "--reference", str(ref), "--methods", "lsq"]
    )
    assert result.exit_code == 0, result.output
    assert "### field (1 stems)" in result.stdout


@pytest.mark.parametrize(
    "args",
    [
        ["--reference", "{bad}"],  # CSV without a DBH column
        ["--reference", "{missing}"],  # no such file
        ["--simulate", "1", "--kinds", "snow"],  # unknown kind
        ["--simulate", "1", "--methods", "lsq,nope"],  # unknown method
    ],
)
def test_cli_bad_input_exits_2_with_one_line(tmp_path, args):
    runner, cli = _cli()
    bad = tmp_path / "bad.csv"
    bad.write_text("file,diameter\na.npy,30\n", encoding="utf-8")
    args = [a.format(bad=bad, missing=tmp_path / "nope.csv") for a in args]
    result = runner.invoke(cli, ["evaluate", *args])
    assert result.exit_code == 2
    message = [line for line in result.stderr.splitlines() if line.startswith("macif: error:")]
    assert len(message) == 1, result.stderr


def test_cli_needs_a_source():
    runner, cli = _cli()
    result = runner.invoke(cli, ["evaluate"])
    assert result.exit_code == 2
    assert "--simulate" in result.stderr

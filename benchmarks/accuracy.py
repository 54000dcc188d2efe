"""Accuracy benchmark: the MACiF paper's comparison (Tables 1-2) and beyond, in one command.

    PYTHONPATH=src python benchmarks/accuracy.py        # writes docs/accuracy/

Every section method (LSQ, RHT, 3DFin-style, HyperRLTS, MACiF) measures

* the synthetic datasets of :func:`macif.simulate.paper_datasets`: 18 stems *original* and the
  same stems with the paper's *branches*, and under what the paper left untested (*noise*,
  *occlusion*, *outliers*, *uav*, and *conifer*: inside a whorled, needled crown, its one-sided
  half again as *conifer_one_sided*); truth is known, so centre errors and the diameter error
  along the stem are measured too;
* real data in ``../shared/data``: the 16 clean TreeScope trunk slices against field DBH (the 4
  suspect ones as a separate dataset), and the TreeLS pine against its field diameter profile.

It writes the tables, CSVs and figures of :func:`macif.evaluate.write_evaluation` and a README
with the command, seed, version, date, machine, the headline numbers and the acceptance checks,
and times ``macif evaluate --simulate 18 --kinds original,branches`` (all five methods).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import macif
from macif.evaluate import (
    DEFAULT_METHODS,
    METHOD_LABELS,
    EvaluationResult,
    evaluate_datasets,
    pine_profile_sample,
    treescope_samples,
    write_evaluation,
)
from macif.simulate import paper_datasets

REPO = Path(__file__).resolve().parents[1]
SYNTHETIC_KINDS = ("original", "branches", "noise", "occlusion", "outliers", "uav", "conifer")
#: The conifer stems seen by a single scan, reported again as a dataset of their own.
ONE_SIDED_CONIFER = "conifer_one_sided"
#: Acceptance limits (the lead's checks), centimetres.
MAX_MACIF_BRANCH_ABS_ERROR_CM = 1.0
MAX_MACIF_BRANCH_CENTRE_MEDIAN_CM = 1.0
MAX_MACIF_BRANCH_VS_CLEAN_CM = 0.1
CLI_LIMIT_S = 120.0
#: "Many centimetres": the smallest mean absolute DBH error the baselines must show on branches.
MIN_BASELINE_BRANCH_ERROR_CM = 5.0
#: A per-stem row is listed as failing when its DBH or centre error exceeds this, centimetres.
STEM_FAILURE_CM = 1.0
#: Conifer acceptance: MACiF's mean absolute DBH error (cm), failed stems of 18, and the cost of a
#: conifer stem against the same stem without its crown (ratio of seconds per stem).
MAX_MACIF_CONIFER_ABS_ERROR_CM = 1.0
MAX_MACIF_CONIFER_FAILED = 1
MAX_CONIFER_TIME_RATIO = 3.0
#: The kinds evaluated a second time in the paper's setting (no stem isolation, every method).
PAPER_SETTING_KINDS = ("original", "branches", "conifer")


def machine() -> str:
    """CPU model, cores, OS and Python of this machine."""
    cpu = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.exists():
        names = [
            ln.split(":", 1)[1].strip()
            for ln in cpuinfo.read_text().splitlines()
            if ln.startswith("model name")
        ]
        cpu = names[0] if names else cpu
    return (
        f"{cpu}, {os.cpu_count()} cores, {platform.platform()}, Python {platform.python_version()}"
    )


def git_revision() -> str:
    """The commit of the working tree, marked when it has uncommitted changes."""
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=REPO,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{rev} (with uncommitted changes)" if dirty else rev


def time_cli(*, seed: int, n_stems: int, workers: int) -> float:
    """Wall-clock seconds of ``macif evaluate --simulate N --kinds original,branches`` (all methods)."""
    cmd = [
        sys.executable,
        "-c",
        "from macif.cli import main; main()",
        "evaluate",
        "--simulate",
        str(n_stems),
        "--kinds",
        "original,branches",
        "--seed",
        str(seed),
        "--workers",
        str(workers),
        "-q",
    ]
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(REPO / "src"), os.environ.get("PYTHONPATH", "")]),
    }
    start = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def _row(result: EvaluationResult, dataset: str, method: str) -> dict:
    sel = result.summary.select(
        (result.summary["dataset"] == dataset) & (result.summary["method"] == method)
    )
    return sel.rows()[0] if len(sel) else {}


def _abs_errors(result: EvaluationResult, dataset: str) -> str:
    """``"LSQ 1.23 cm, ..."``: the mean absolute DBH error of every method on a dataset."""
    return ", ".join(
        f"{METHOD_LABELS[m]} {_row(result, dataset, m)['abs_error_cm']:.2f} cm"
        for m in result.params["methods"]
    )


def _check(ok: bool) -> str:
    return "**pass**" if ok else "**FAIL**"


def _reported(result: EvaluationResult, dataset: str) -> str:
    """What MACiF reports on a dataset: failures, error of the reported DBHs, gross errors."""
    r = _row(result, dataset, "macif")
    return (
        f"MACiF reports {r['n_reported']} of {r['n']} ({r['n'] - r['n_reported']} failed), mean "
        f"absolute error of those {r['abs_error_reported_cm']:.2f} cm, "
        f"{r['n_gross_reported']} off by more than 5 cm ({r['n_gross_good']} of them graded good)"
    )


def time_conifer_ratio(original: list, conifer: list, *, seed: int, rounds: int = 2) -> dict:
    """Seconds of MACiF's ``fit_stem`` on each stem and on the same stem in its conifer crown,
    taking turns in this process (stem i clean, stem i conifer, ...; ``rounds`` times) so that
    a change of the machine's load hits both alike; the ratio of the summed times."""
    times = {"original": 0.0, "conifer": 0.0}
    for _ in range(rounds):
        for clean, crowned in zip(original, conifer):
            for kind, stem in (("original", clean), ("conifer", crowned)):
                start = time.perf_counter()
                macif.fit_stem(stem.xyz, seed=seed)
                times[kind] += time.perf_counter() - start
    n = rounds * len(original)
    return {
        "original_s": times["original"] / n,
        "conifer_s": times["conifer"] / n,
        "ratio": times["conifer"] / times["original"],
    }


def conifer_checks(result: EvaluationResult, timing: dict | None) -> list[str]:
    """The conifer acceptance lines: MACiF's error, failures and gross errors, and its cost."""
    lines = []
    for dataset in ("conifer", ONE_SIDED_CONIFER):
        r = _row(result, dataset, "macif")
        if not r:
            continue
        failed = r["n"] - r["n_reported"]
        lines += [
            f"- MACiF on {dataset} ({r['n']}), mean absolute DBH error of the reported "
            f"{r['abs_error_reported_cm']:.2f} cm (limit {MAX_MACIF_CONIFER_ABS_ERROR_CM:g} cm): "
            f"{_check(r['abs_error_reported_cm'] <= MAX_MACIF_CONIFER_ABS_ERROR_CM)}",
            f"- MACiF on {dataset}, {failed} failed (at most {MAX_MACIF_CONIFER_FAILED}): "
            f"{_check(failed <= MAX_MACIF_CONIFER_FAILED)}",
            f"- MACiF on {dataset}, {r['n_gross_good']} errors over 5 cm graded good (none allowed), "
            f"{r['n_gross_reported']} reported at all: {_check(r['n_gross_good'] == 0)}",
        ]
    if timing is not None:
        lines.append(
            f"- A conifer stem costs {timing['ratio']:.2f}x the same stem without its crown "
            f"({timing['conifer_s']:.2f} vs {timing['original_s']:.2f} s per stem, MACiF, the two "
            f"taking turns in one process; limit {MAX_CONIFER_TIME_RATIO:g}x): "
            f"{_check(timing['ratio'] <= MAX_CONIFER_TIME_RATIO)}"
        )
    return lines


def findings(
    result: EvaluationResult,
    *,
    paper: EvaluationResult | None,
    timing: dict | None,
    cli_seconds: float | None,
    cli_workers: int,
) -> list[str]:
    """The headline findings and acceptance checks, as Markdown lines, from the measured numbers."""
    lines = []
    methods = result.params["methods"]
    clean = [_row(result, "original", m)["abs_error_cm"] for m in methods]
    lines.append(
        f"- **Clean synthetic stems (original, {result.params['n_stems']['original']}):** mean absolute "
        f"DBH error {min(clean):.2f}-{max(clean):.2f} cm across the five methods."
    )
    lines.append(f"- **Branches:** mean absolute DBH error {_abs_errors(result, 'branches')}.")
    for dataset in ("conifer", ONE_SIDED_CONIFER):
        if dataset in result.datasets:
            lines.append(
                f"- **{dataset.replace('_', ' ').capitalize()} ({result.params['n_stems'][dataset]}):** "
                f"mean absolute DBH error (every prediction) {_abs_errors(result, dataset)}; "
                f"{_reported(result, dataset)}."
            )
    if paper is not None:
        for dataset in ("branches", "conifer"):
            if dataset in paper.datasets:
                lines.append(
                    f"- **{dataset.capitalize()}, the paper's setting (no stem isolation):** mean "
                    f"absolute DBH error {_abs_errors(paper, dataset)}; {_reported(paper, dataset)}."
                )
    mo, mb = _row(result, "original", "macif"), _row(result, "branches", "macif")
    if mo and mb:
        diff = abs(mb["abs_error_cm"] - mo["abs_error_cm"])
        lines += [
            "",
            "Acceptance checks:",
            "",
            f"- MACiF on branches, mean absolute DBH error {mb['abs_error_cm']:.2f} cm "
            f"(limit {MAX_MACIF_BRANCH_ABS_ERROR_CM:g} cm): {_check(mb['abs_error_cm'] <= MAX_MACIF_BRANCH_ABS_ERROR_CM)}",
            f"- MACiF on branches, median centre error at breast height {mb['centre_error_median_cm']:.2f} cm "
            f"(limit {MAX_MACIF_BRANCH_CENTRE_MEDIAN_CM:g} cm): "
            f"{_check(mb['centre_error_median_cm'] <= MAX_MACIF_BRANCH_CENTRE_MEDIAN_CM)}",
            f"- MACiF branches vs original, difference of mean absolute error {diff:.3f} cm "
            f"(limit {MAX_MACIF_BRANCH_VS_CLEAN_CM:g} cm): {_check(diff <= MAX_MACIF_BRANCH_VS_CLEAN_CM)}",
        ]
        if paper is not None and "branches" in paper.datasets:
            others = [m for m in methods if m != "macif"]
            best = min(_row(paper, "branches", m)["abs_error_cm"] for m in others)
            lines.append(
                f"- In the paper's setting (no stem isolation) every baseline errs by many "
                f"centimetres on branches (smallest mean absolute error {best:.2f} cm, at least "
                f"{MIN_BASELINE_BRANCH_ERROR_CM:g} cm): {_check(best >= MIN_BASELINE_BRANCH_ERROR_CM)}"
            )
        lines += conifer_checks(result, timing)
    if cli_seconds is not None:
        lines.append(
            f"- `macif evaluate --simulate 18 --kinds original,branches --workers {cli_workers}` (all five methods) "
            f"took {cli_seconds:.0f} s (limit {CLI_LIMIT_S:.0f} s): {_check(cli_seconds <= CLI_LIMIT_S)}"
        )
    if "treescope" in result.datasets:
        ts = ", ".join(
            f"{METHOD_LABELS[m]} {_row(result, 'treescope', m)['error_cm']:+.2f} / {_row(result, 'treescope', m)['rmse_cm']:.2f}"
            for m in methods
        )
        lines += ["", f"- **TreeScope, 16 clean slices, bias / RMSE (cm):** {ts}."]
    pine = result.bands.select(result.bands["dataset"] == "pine") if len(result.bands) else None
    if pine is not None and len(pine):
        labels = list(dict.fromkeys(pine["band_m"].tolist()))
        parts = []
        for m in methods:
            sel = pine.select(pine["method"] == m)
            by_band = dict(zip(sel["band_m"].tolist(), sel["abs_error_cm"].tolist()))
            parts.append(
                f"{METHOD_LABELS[m]} " + " / ".join(f"{by_band.get(b, np.nan):.1f}" for b in labels)
            )
        lines.append(
            f"- **TreeLS pine, mean abs. diameter error by height band {' / '.join(labels)} m (cm):** "
            f"{'; '.join(parts)}."
        )
    return lines


def failing_stems(result: EvaluationResult) -> list[str]:
    """MACiF's per-stem rows on synthetic data with a DBH or centre error above STEM_FAILURE_CM."""
    s = result.stems
    err_cm = 100 * np.abs(np.asarray(s["error_m"], float))
    centre_cm = 100 * np.asarray(s["centre_error_m"], float)
    bad = (
        (s["method"] == "macif")
        & np.isin(s["dataset"], SYNTHETIC_KINDS)
        & ~((err_cm <= STEM_FAILURE_CM) & (centre_cm <= STEM_FAILURE_CM))
    )
    rows = s.select(bad).rows()
    if not rows:
        return [
            f"No MACiF stem on synthetic data errs by more than {STEM_FAILURE_CM:g} cm (DBH or centre)."
        ]
    out = [
        f"MACiF stems on synthetic data with DBH or centre error above {STEM_FAILURE_CM:g} cm "
        f"({len(rows)}; all rows in `stems.csv`):",
        "",
        "| dataset | stem | DBH ref cm | DBH cm | error cm | centre error cm | status |",
        "|---|---|---:|---:|---:|---:|---|",
    ]
    for r in rows:
        cm = [
            "–" if r[k] is None else f"{100 * r[k]:{'+' if k == 'error_m' else ''}.2f}"
            for k in ("dbh_ref_m", "dbh_m", "error_m", "centre_error_m")
        ]
        out.append(f"| {r['dataset']} | {r['stem']} | {' | '.join(cm)} | {r['dbh_status']} |")
    return out


def write_readme(
    result: EvaluationResult,
    outdir: Path,
    *,
    argv: list[str],
    paper: EvaluationResult | None,
    timing: dict | None,
    cli_seconds: float | None,
    cli_workers: int,
    seconds: float,
) -> None:
    """``outdir/README.md``: how the results were made and what they show."""
    from macif._atomic import atomic_write_text

    n = result.params["n_stems"]
    text = "\n".join(
        [
            "# Accuracy: the MACiF paper's comparison and beyond",
            "",
            "Generated by one command (do not edit by hand):",
            "",
            "```",
            "PYTHONPATH=src python benchmarks/accuracy.py " + " ".join(argv),
            "```",
            "",
            f"- seed: {result.params['seed']} (datasets and every fit)",
            f"- macif {macif.__version__}, revision {git_revision()}",
            f"- date: {dt.datetime.now(dt.timezone.utc):%Y-%m-%d %H:%M} UTC",
            f"- machine: {machine()}",
            f"- methods: {', '.join(METHOD_LABELS[m] for m in result.params['methods'])}; breast height "
            f"{result.params['breast_height_m']} m; {sum(n.values())} stems x {len(result.params['methods'])} "
            f"methods in {seconds:.0f} s",
            "- datasets: " + ", ".join(f"{k} ({v})" for k, v in n.items()),
            "",
            "## Headline findings",
            "",
            *findings(
                result, paper=paper, timing=timing, cli_seconds=cli_seconds, cli_workers=cli_workers
            ),
            "",
            *failing_stems(result),
            "",
            "## Files",
            "",
            "- `tables.md`: one table per dataset in the layout of the paper's Tables 1-2 (values are "
            "mean (sample standard deviation, ddof=1); failed fits are counted in *Failed* and left out "
            "of the means), then the diameter error along the stem by height band.",
            "- `summary.csv` (per dataset and method), `stems.csv` (per stem and method, metres), "
            "`profile.csv` and `bands.csv` (diameter error along the stem), `evaluation.json` (parameters).",
            "- `abs_error.png` (mean absolute DBH error by method and dataset), `estimates.png` "
            "(estimate against reference per method), `profile_error.png` (error by height band).",
            "- `paper_setting/`: the same files for "
            + ", ".join(PAPER_SETTING_KINDS)
            + " fitted as the MACiF paper does (`isolate=\"none\"`: no stem isolation before the "
            "fits), which reproduces the paper's Tables 1-2 comparison.",
            "",
            "Every method runs with stem isolation (`isolate=\"auto\"`, the default of `fit_stem` and "
            "`macif run`) unless said otherwise. The tables score every prediction regardless of its "
            "quality, as the paper's tables do (`dbh_unchecked_m`: a DBH the evidence check rejected "
            "counts with its value); `summary.csv` also gives what a user is shown "
            "(`n_reported`, `abs_error_reported_cm`, `n_gross_reported`, `n_gross_good`).",
            "",
            "Synthetic datasets: `macif.simulate.paper_datasets` (pine-like stems; *branches* follows the "
            "paper's section 3.3; *conifer* puts them in whorled, needled crowns, "
            "`macif.simulate.with_conifer_crown`, and `conifer_one_sided` is its half seen by a single "
            "scan). Real data: `../shared/data/treescope` (16 clean slices as `treescope`, "
            "the 4 the data README marks suspect as `treescope_suspect`) and `../shared/data/treels` "
            "(`pine`: field diameter profile, 1-15 m).",
            "",
            "## Tables",
            "",
            (outdir / "tables.md").read_text(encoding="utf-8"),
        ]
    )
    atomic_write_text(outdir / "README.md", text)


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--outdir", type=Path, default=REPO / "docs" / "accuracy")
    parser.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-stems", type=int, default=18)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument(
        "--skip-cli-timing", action="store_true", help="Do not time `macif evaluate`."
    )
    args = parser.parse_args(argv)

    datasets: dict[str, list] = dict(
        paper_datasets(n_stems=args.n_stems, seed=args.seed, kinds=SYNTHETIC_KINDS)
    )
    datasets[ONE_SIDED_CONIFER] = [s for s in datasets["conifer"] if s.params["one_sided"]]
    slices = treescope_samples(args.data / "treescope")
    datasets["treescope"] = [s for s in slices if s.note != "suspect"]
    datasets["treescope_suspect"] = [s for s in slices if s.note == "suspect"]
    treels = args.data / "treels"
    datasets["pine"] = [
        pine_profile_sample(treels / "pine.laz", treels / "pine_field_diameters.csv")
    ]

    total = sum(map(len, datasets.values())) * len(DEFAULT_METHODS)

    def progress(done: int, _total: int) -> None:
        if done % 25 == 0 or done == total:
            print(f"  {done}/{total} fits", file=sys.stderr, flush=True)

    start = time.perf_counter()
    result = evaluate_datasets(
        datasets, methods=DEFAULT_METHODS, seed=args.seed, workers=args.workers, progress=progress
    )
    seconds = time.perf_counter() - start
    write_evaluation(result, args.outdir)
    print("the paper's setting (no stem isolation) ...", file=sys.stderr)
    paper = evaluate_datasets(
        {k: datasets[k] for k in PAPER_SETTING_KINDS},
        methods=DEFAULT_METHODS,
        seed=args.seed,
        isolate="none",
        workers=args.workers,
    )
    write_evaluation(paper, args.outdir / "paper_setting")
    print("timing conifer stems against the same stems without their crowns ...", file=sys.stderr)
    timing = time_conifer_ratio(datasets["original"], datasets["conifer"], seed=args.seed)
    cli_seconds = None
    if not args.skip_cli_timing:
        print("timing macif evaluate --simulate 18 --kinds original,branches ...", file=sys.stderr)
        cli_seconds = time_cli(seed=args.seed, n_stems=18, workers=args.workers)
    write_readme(
        result,
        args.outdir,
        argv=list(argv if argv is not None else sys.argv[1:]),
        paper=paper,
        timing=timing,
        cli_seconds=cli_seconds,
        cli_workers=args.workers,
        seconds=seconds,
    )
    print((args.outdir / "README.md").read_text(encoding="utf-8"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

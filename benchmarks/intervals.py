"""Coverage and width of the 95 % DBH intervals (``macif.stem.dbh_interval``) on known truth.

    PYTHONPATH=src python benchmarks/intervals.py              # report, seed 0, library constants
    PYTHONPATH=src python benchmarks/intervals.py --calibrate  # fit the constants on seed 1 first

Every stem of :func:`macif.simulate.paper_datasets` (18 stems per kind) is measured with
:func:`macif.fit_stem`, the 16 clean TreeScope slices (``../shared/data/treescope``, field tape
DBH) likewise, and the synthetic TLS and UAV plots of :func:`macif.simulate.simulate_plot` with
:func:`macif.process_plot`, their trees matched to the truth by :func:`macif.evaluate.match_trees`.
Per kind it prints the stems with a DBH, the share of them whose interval holds the true (tape)
DBH and the median width of the intervals. ``--calibrate`` measures the calibration set
(``paper_datasets`` seed 1, the plots of ``rng=1`` and the TreeScope slices), picks the constants
of :func:`macif.stem.dbh_interval` on a grid and reports seed 0 and the plots of ``rng=0`` with
them, out of sample; TreeScope has one set only, so each slice is reported with the constants
calibrated without it (leave one out). Refitting nothing, the grid search reads only the section
tables. Without ``--calibrate`` the library's constants are reported (TreeScope in sample).
"""

from __future__ import annotations

import argparse
import datetime as dt
import itertools
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

import macif
from macif.evaluate import match_trees, treescope_samples
from macif.simulate import paper_datasets, simulate_plot
from macif.stem import (
    DBH_CI_INTERP,
    DBH_CI_MODEL,
    DBH_CI_ROUGH,
    DBH_CI_SIDE,
    interval_bounds,
    interval_evidence,
)
from macif.table import Table

TREESCOPE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "treescope"
KINDS = ("original", "branches", "noise", "occlusion", "outliers", "uav", "conifer")
PLOTS = ("tls", "uav")
#: Targets: coverage of the true DBH (share) and the largest median width, metres.
COVERAGE_TARGET = (0.85, 0.99)
MAX_MEDIAN_WIDTH_M = 0.03
#: The calibration asks every kind for at least this coverage (2 misses in 16 TreeScope slices).
CALIBRATION_MIN_COVERAGE = 0.875
#: The calibration grid of (model, side, rough, interp).
GRID = (
    (0.005, 0.01, 0.015, 0.02, 0.025, 0.03, 0.035, 0.04),
    (0.0, 0.02, 0.05, 0.075, 0.1, 0.15),
    (0.0, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.75, 1.0),
    (1.0, 2.0, 3.0),
)
#: The names of the grid's constants, as :func:`macif.stem.interval_bounds` takes them.
CONSTANTS = ("model", "side", "rough", "interp")


@dataclass(frozen=True)
class Measured:
    """One measured stem: its kind, the true DBH and what the interval reads (metres)."""

    kind: str
    true_dbh_m: float
    dbh_m: float
    dbh_status: str
    sections: Table
    breast_height_m: float

    @cached_property
    def evidence(self) -> tuple[float, float, float, float, bool]:
        """``(dbh, spread, coverage, roughness, interpolated)`` (NaN DBH when failed)."""
        if self.dbh_status == "failed" or not np.isfinite(self.dbh_m) or not len(self.sections):
            return (np.nan, 0.0, 0.0, 0.0, False)
        e = interval_evidence(self.sections, self.breast_height_m, self.dbh_status)
        return (self.dbh_m, e.spread_m, e.coverage, e.roughness_m, e.interpolated)


def measure_stems(seed: int) -> list[Measured]:
    """The paper datasets of ``seed``, measured by ``fit_stem``."""
    out = []
    for kind, stems in paper_datasets(n_stems=18, seed=seed, kinds=KINDS).items():
        for stem in stems:
            res = macif.fit_stem(stem.xyz, seed=0)
            out.append(Measured(kind, stem.dbh_m, res.dbh_m, res.dbh_status, res.sections, 1.3))
    return out


def measure_treescope() -> list[Measured]:
    """The 16 clean TreeScope slices (field tape DBH), measured by ``fit_stem``."""
    out = []
    for sample in treescope_samples(TREESCOPE):
        if sample.note != "suspect":
            res = macif.fit_stem(sample.xyz, seed=0)
            out.append(
                Measured("treescope", sample.dbh_m, res.dbh_m, res.dbh_status, res.sections, 1.3)
            )
    return out


def measure_plots(rng: int) -> list[Measured]:
    """The synthetic TLS and UAV plots of ``rng`` by ``process_plot``, matched to their truth."""
    out = []
    for preset in PLOTS:
        sim = simulate_plot(rng=rng, preset=preset)
        result = macif.process_plot(sim.cloud, seed=0)
        trees, truth = result.trees, sim.truth
        i_det, i_ref = match_trees(
            np.c_[trees["x_m"], trees["y_m"]], np.c_[truth["x_m"], truth["y_m"]]
        )
        tree_of_section = np.asarray(result.sections["tree_id"])
        for i, j in zip(i_det, i_ref):
            rows = tree_of_section == trees["tree_id"][i]
            sections = result.sections.select(rows)
            out.append(
                Measured(
                    f"plot_{preset}", float(truth["dbh_m"][j]), float(trees["dbh_m"][i]),
                    str(trees["dbh_status"][i]), sections, result.config.breast_height_m,
                )
            )  # fmt: skip
    return out


def intervals(measured: list[Measured], constants: tuple[float, ...]) -> np.ndarray:
    """``(n, 2)`` bounds of every stem's interval with the constants of :data:`CONSTANTS`, metres
    (the evidence read once per stem, the bounds for all stems at once)."""
    if not measured:
        return np.zeros((0, 2))
    cols = list(zip(*(m.evidence for m in measured)))
    low, high = interval_bounds(*(np.array(c) for c in cols), **dict(zip(CONSTANTS, constants)))
    return np.c_[low, high]


def summary(measured: list[Measured], bounds: np.ndarray) -> dict[str, tuple[int, int, float, float]]:
    """Per kind: stems, stems with a DBH, coverage of the true DBH (share), median width (m)."""
    kinds = np.array([m.kind for m in measured])
    truth = np.array([m.true_dbh_m for m in measured])
    has = np.isfinite(bounds).all(axis=1) & np.isfinite(truth)
    inside = (bounds[:, 0] <= truth) & (truth <= bounds[:, 1])
    width = bounds[:, 1] - bounds[:, 0]
    out = {}
    for kind in [*dict.fromkeys(kinds.tolist()), "all"]:
        sel = (kinds == kind) if kind != "all" else np.ones(len(kinds), bool)
        k = sel & has
        cover = float(inside[k].mean()) if k.any() else np.nan
        out[kind] = (int(sel.sum()), int(k.sum()), cover, float(np.median(width[k])) if k.any() else np.nan)
    return out


def calibrate(measured: list[Measured]) -> tuple[float, ...]:
    """The grid's constants with the narrowest widest-kind median width (the target is per
    kind), then the narrowest pooled one, among those giving every kind at least
    ``CALIBRATION_MIN_COVERAGE``; failing that, the best worst-kind coverage."""
    best, best_key = GRID[0][0], None
    for constants in itertools.product(*GRID):
        s = summary(measured, intervals(measured, constants))
        worst = min(v[2] for k, v in s.items() if k != "all")
        widest = max(v[3] for k, v in s.items() if k != "all")
        key = (0, widest, s["all"][3]) if worst >= CALIBRATION_MIN_COVERAGE else (1, -worst, 0.0)
        if best_key is None or key < best_key:
            best, best_key = constants, key
    return best  # type: ignore[return-value]


def leave_one_out(calibration: list[Measured], held: list[Measured]) -> np.ndarray:
    """``(n, 2)`` bounds of every ``held`` stem with the constants calibrated on
    ``calibration`` and the other held stems (metres): out of sample for a set without a
    second seed."""
    return np.concatenate([
        intervals([m], calibrate(calibration + held[:i] + held[i + 1 :])) for i, m in enumerate(held)
    ]).reshape(-1, 2)  # fmt: skip


def table(s: dict[str, tuple[int, int, float, float]]) -> str:
    """The summary as a Markdown table, with the targets each kind misses."""
    lines = [
        "| kind | stems | with DBH | coverage of true DBH | median width (cm) | misses |",
        "|---|---|---|---|---|---|",
    ]
    for kind, (n, k, cover, width) in s.items():
        miss = []
        if cover < COVERAGE_TARGET[0]:
            miss.append("coverage low")
        elif cover > COVERAGE_TARGET[1]:
            miss.append("coverage high")
        if not width <= MAX_MEDIAN_WIDTH_M:
            miss.append("width")
        lines.append(
            f"| {kind} | {n} | {k} | {100 * cover:.0f} % | {100 * width:.2f} | {', '.join(miss) or '-'} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--calibrate", action="store_true", help="fit the constants on seed 1 and TreeScope"
    )
    args = parser.parse_args(argv)
    constants: tuple[float, ...] = (DBH_CI_MODEL, DBH_CI_SIDE, DBH_CI_ROUGH, DBH_CI_INTERP)
    report, treescope = measure_stems(0) + measure_plots(0), measure_treescope()
    ts_bounds = intervals(treescope, constants)
    if args.calibrate:
        calibration = measure_stems(1) + measure_plots(1)
        constants = calibrate(calibration + treescope)
        print("calibrated on paper_datasets seed 1, plots rng=1 and TreeScope; "
              f"(model, side, rough, interp) = {constants}")  # fmt: skip
        print(table(summary(calibration + treescope, intervals(calibration + treescope, constants))))
        ts_bounds = leave_one_out(calibration, treescope)
    bounds = np.concatenate([intervals(report, constants), ts_bounds])
    print(f"\n{dt.date.today()} macif {macif.__version__}, seed 0, constants "
          f"(model, side, rough, interp) = {constants}; TreeScope "
          f"{'left out one slice at a time' if args.calibrate else 'in sample'}")  # fmt: skip
    print(table(summary(report + treescope, bounds)))


if __name__ == "__main__":
    main()

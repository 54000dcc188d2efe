"""Stem benchmark: fit_stem time on pine per method, ``macif stem pine.laz --json`` wall time,
MACiF's time on the paper's branch stems against the same stems without branches, and the
ablation of MACiF's candidate guards on stems with the paper's simulated branches.

Run: ``PYTHONPATH=src python benchmarks/bench_stem.py [--stems N] [--ratio-stems N] [--rounds N]``
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import macif
from macif.continuity import MacifParams
from macif.simulate import add_branches, paper_datasets, simulate_stem

PINE = Path(__file__).resolve().parents[2] / "shared" / "data" / "treels" / "pine.laz"

#: Guard ablation: the paper's rule, each addition alone, and everything (the default).
CONFIGS = {
    "paper rule": MacifParams.paper(),
    "+ refine": MacifParams.paper(refine=True),
    "+ taper": MacifParams.paper(guards=("taper",)),
    "+ coverage": MacifParams.paper(guards=("coverage",)),
    "+ prediction": MacifParams.paper(guards=("prediction",)),
    "guards, no refine": MacifParams(refine=False),
    "all (default)": MacifParams(),
}


def bench_pine() -> None:
    if not PINE.exists():
        print(f"skipping pine: {PINE} not found")
        return
    cloud = macif.read_cloud(PINE)
    print(f"fit_stem on pine.laz ({len(cloud)} points)")
    for method in ("macif", "hyper_rlts", "lsq", "3dfin", "rht"):
        t0 = time.perf_counter()
        res = macif.fit_stem(cloud, method, seed=0)
        print(f"  {method:10s} {time.perf_counter() - t0:6.2f} s   DBH {100 * res.dbh_m:6.2f} cm")
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1] / "src"))
    cmd = [sys.executable, "-c", "from macif.cli import main; main()", "stem", str(PINE), "--json"]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True, env=env)
    print(f"  `macif stem pine.laz --json` wall time: {time.perf_counter() - t0:.2f} s (limit 5 s)")


#: Acceptance of issue 12: MACiF on the branch stems at most this many times its clean time.
MAX_BRANCH_RATIO = 4.0


def bench_branch_ratio(n_stems: int, rounds: int) -> None:
    """MACiF ``fit_stem`` on ``paper_datasets`` "original" and "branches" stems (seed 0), taking
    turns in this process (stem i clean, stem i with branches, ...) so a change of the machine's
    load hits both alike; per round the summed seconds of each kind, then their medians."""
    data = paper_datasets(n_stems=n_stems, seed=0, kinds=("original", "branches"))
    macif.fit_stem(data["original"][0].xyz, seed=0)  # compiled kernels loaded before timing
    sums: dict[str, list[float]] = {"original": [], "branches": []}
    for _ in range(rounds):
        spent = dict.fromkeys(sums, 0.0)
        for clean, branched in zip(data["original"], data["branches"]):
            for kind, stem in (("original", clean), ("branches", branched)):
                t0 = time.perf_counter()
                macif.fit_stem(stem.xyz, seed=0)
                spent[kind] += time.perf_counter() - t0
        for kind, seconds in spent.items():
            sums[kind].append(seconds)
    clean_s = float(np.median(sums["original"])) / n_stems
    branch_s = float(np.median(sums["branches"])) / n_stems
    ratio = float(np.median(np.divide(sums["branches"], sums["original"])))
    print(
        f"MACiF fit_stem over {n_stems} paper stems, {rounds} rounds taking turns (load "
        f"{os.getloadavg()[0]:.2f}): clean {clean_s:.3f} s/stem, branches {branch_s:.3f} s/stem, "
        f"ratio {ratio:.2f} (median of rounds; limit {MAX_BRANCH_RATIO:g})"
    )


def bench_guards(n_stems: int) -> None:
    print(f"mean abs DBH error (cm) over {n_stems} synthetic stems, with / without paper branches")
    errors: dict[str, tuple[list[float], list[float]]] = {k: ([], []) for k in [*CONFIGS, "hyper_rlts"]}
    for i in range(n_stems):
        st = simulate_stem(rng=100 + i, height_m=4.0, dbh_m=0.25 + 0.05 * (i % 4), points_per_m2=3000)
        br = add_branches(st.xyz, rng=200 + i)
        for name, params in CONFIGS.items():
            errors[name][0].append(abs(macif.fit_stem(br.xyz, seed=i, params=params).dbh_m - st.dbh_m))
            errors[name][1].append(abs(macif.fit_stem(st.xyz, seed=i, params=params).dbh_m - st.dbh_m))
        errors["hyper_rlts"][0].append(abs(macif.fit_stem(br.xyz, "hyper_rlts", seed=i).dbh_m - st.dbh_m))
        errors["hyper_rlts"][1].append(abs(macif.fit_stem(st.xyz, "hyper_rlts", seed=i).dbh_m - st.dbh_m))
    for name, (branched, clean) in errors.items():
        print(f"  {name:18s} branches {100 * np.mean(branched):8.2f}   clean {100 * np.mean(clean):6.2f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--stems", type=int, default=8, help="synthetic stems in the guard ablation")
    parser.add_argument("--ratio-stems", type=int, default=6, help="paper stems in the branch ratio")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the branch ratio")
    parser.add_argument("--ratio-only", action="store_true", help="only the branch ratio")
    args = parser.parse_args()
    bench_branch_ratio(args.ratio_stems, args.rounds)
    if args.ratio_only:
        return
    bench_pine()
    bench_guards(args.stems)


if __name__ == "__main__":
    main()

"""Segmentation speed and detection on synthetic 30 x 30 m plots (TLS and UAV-like), with 3DFin.

Run: ``PYTHONPATH=src python benchmarks/bench_segmentation.py [--seed N] [--3dfin PATH]``.
Prints the time per stage, trees found within 5 and 10 cm of the truth, and false stems; with
``--3dfin`` (the ``3DFin`` executable, GPL, used only as a peer), runs ``3DFin cli --normalize``
on the same plot and reports its wall time and number of trees.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from _peers import run_3dfin

from macif.segmentation import (
    detect_stems,
    estimate_density,
    height_above_ground,
    individualize_trees,
)
from macif.simulate import simulate_plot, write_plot


def _score(stems, truth_xy):
    found = np.array([[s.x_m, s.y_m] for s in stems]).reshape(-1, 2)
    gap = np.linalg.norm(truth_xy[:, None] - found[None], axis=-1)
    nearest = gap.min(axis=1)
    false = int((gap.min(axis=0) > 0.25).sum())
    return int((nearest < 0.05).sum()), int((nearest < 0.10).sum()), false


def bench(preset: str, seed: int) -> tuple[dict[str, float], object]:
    plot = simulate_plot(rng=seed, size_m=(30, 30), n_trees=25, preset=preset)
    xyz = plot.cloud.xyz
    truth_xy = np.c_[plot.truth["x_m"], plot.truth["y_m"]] - plot.cloud.offset[:2]
    times = {}
    t0 = time.perf_counter()
    hag, _ = height_above_ground(xyz)
    times["ground_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    density = estimate_density(xyz, hag)
    times["density_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    stems = detect_stems(xyz, hag, rng=seed)
    times["stems_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    individualize_trees(xyz, hag, stems)
    times["trees_s"] = time.perf_counter() - t0
    within_5, within_10, false = _score(stems, truth_xy)
    total = times["ground_s"] + times["stems_s"] + times["trees_s"]
    print(
        f"{preset}: {len(xyz):,} points, spacing {density['stripe_spacing_m'] * 100:.2f} cm | "
        + " ".join(f"{k} {v:.2f}" for k, v in times.items())
        + f" | segmentation {total:.2f} s | found {len(stems)}: {within_5}/25 within 5 cm, "
        f"{within_10}/25 within 10 cm, {false} false"
    )
    return times, plot


def bench_3dfin(plot, executable: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        las, _ = write_plot(plot, Path(tmp) / "plot.laz")
        params = Path(tmp) / "params.ini"
        params.write_text("[basic]\nis_normalized = False\n")
        out = Path(tmp) / "out"
        out.mkdir()
        run = run_3dfin(las, out, executable=executable, params=params)
        elapsed = run["seconds"]
        located = list(out.glob("*tree_locator*"))
        txt = list(out.glob("*dbh_and_heights*.txt"))
        n_trees = len(txt[0].read_text().splitlines()) if txt else -1
        print(
            f"3DFin: exit {run['returncode']}, {elapsed:.2f} s, trees {n_trees} "
            f"({len(located)} locator file(s))"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--3dfin", dest="peer", default=None, help="path of the 3DFin executable")
    args = parser.parse_args()
    for preset in ("tls", "uav"):
        _, plot = bench(preset, args.seed)
        if args.peer and preset == "tls":
            bench_3dfin(plot, args.peer)


if __name__ == "__main__":
    main()

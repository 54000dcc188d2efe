"""Acceptance benchmark of ``stand.csv`` on synthetic TLS and UAV plots with a 12 m circular plot.

Run: ``python benchmarks/stand.py [--seeds 0,1] [--presets tls,uav] [--radius 12] [--workers 2]``.

Uses the seeded 30 x 30 m plots of ``bench_plot.py`` (:func:`bench_plot.build_plot`, the same
cache), runs ``macif run PLOT.laz -o OUT --plot-radius 12 --no-figures`` on each as a user
would (the circle's centre is the default, the centre of the cloud's extent, read back from
``run.json``), and compares ``stand.csv`` with the truth CSV restricted to the same circle (a
true tree is in it by its position). Acceptance: stems per hectare within one tree of the truth,
basal area per hectare within 3 %, the area exactly ``pi R^2``. Writes
``benchmarks/results/stand.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from _peers import first_error_line, run_measured
from bench_plot import build_plot, macif_cmd, num, read_csv

import macif

HERE = Path(__file__).resolve().parent
#: Acceptance: stems within this many trees of the truth, basal area within this share.
MAX_TREE_ERROR = 1
MAX_BASAL_AREA_ERROR = 0.03


def truth_stand(truth: list[dict[str, str]], center_m: list[float], radius_m: float) -> dict[str, Any]:
    """The true trees in the circle: their number, basal area (m²) and DBHs (m)."""
    x = np.array([num(r["x_m"]) for r in truth])
    y = np.array([num(r["y_m"]) for r in truth])
    d = np.array([num(r["dbh_m"]) for r in truth])
    inside = np.hypot(x - center_m[0], y - center_m[1]) <= radius_m
    return {"n_trees": int(inside.sum()), "basal_area_m2": float(np.sum(math.pi * d[inside] ** 2 / 4))}


def measure(preset: str, seed: int, radius_m: float, workers: int, cache: Path) -> dict[str, Any]:
    """One ``macif run --plot-radius`` and its stand against the truth."""
    laz, truth_path, n_points = build_plot(preset, seed, cache)
    out = cache / f"out_stand_{preset}_seed{seed}_r{radius_m:g}"
    cmd = [*macif_cmd(laz, out, workers), "--plot-radius", f"{radius_m:g}", "--no-figures", "--force"]
    run = run_measured(cmd)
    entry: dict[str, Any] = {"preset": preset, "seed": seed, "laz": str(laz), "n_points": n_points,
                             "command": " ".join(cmd[1:]), "seconds": run["seconds"]}  # fmt: skip
    if run["returncode"] or not (out / "stand.csv").exists():
        entry["error"] = first_error_line(run)
        return entry
    plot = json.loads((out / "run.json").read_text())["plot"]
    stand = read_csv(out / "stand.csv")[0]
    truth = truth_stand(read_csv(truth_path), plot["center_m"], plot["radius_m"])
    area = num(stand["area_ha"])
    exact = math.pi * radius_m**2 / 10_000
    true_ba = truth["basal_area_m2"] / exact
    entry.update(
        area_ha=area,
        area_exact=abs(area - exact) <= 1e-12 * exact,  # stand.csv keeps 12 significant digits
        n_trees=int(stand["n_trees"]),
        n_true=truth["n_trees"],
        n_without_dbh=int(stand["n_trees_without_dbh"]),
        n_dbh_imputed=int(stand["n_dbh_imputed"]),
        basal_area_method=stand["basal_area_method"],
        stems_per_ha=num(stand["stems_per_ha"]),
        true_stems_per_ha=truth["n_trees"] / exact,
        basal_area_m2_per_ha=num(stand["basal_area_m2_per_ha"]),
        true_basal_area_m2_per_ha=true_ba,
        basal_area_error=num(stand["basal_area_m2_per_ha"]) / true_ba - 1,
    )
    entry["pass"] = bool(
        entry["area_exact"]
        and abs(entry["n_trees"] - entry["n_true"]) <= MAX_TREE_ERROR
        and abs(entry["basal_area_error"]) <= MAX_BASAL_AREA_ERROR
    )
    return entry


def table(entries: list[dict[str, Any]]) -> str:
    """The results as a Markdown table."""
    lines = [
        "| plot | seed | area (ha) | trees (truth) | stems/ha (truth) | no DBH / imputed | "
        "basal area m²/ha (truth) | error | pass |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for e in entries:
        if "error" in e:
            lines.append(f"| {e['preset']} | {e['seed']} | run failed: {e['error']} | | | | | | FAIL |")
            continue
        lines.append(
            f"| {e['preset']} | {e['seed']} | {e['area_ha']:.6f}{'' if e['area_exact'] else ' (not exact)'} "
            f"| {e['n_trees']} ({e['n_true']}) | {e['stems_per_ha']:.1f} ({e['true_stems_per_ha']:.1f}) "
            f"| {e['n_without_dbh']} / {e['n_dbh_imputed']} "
            f"| {e['basal_area_m2_per_ha']:.2f} ({e['true_basal_area_m2_per_ha']:.2f}) "
            f"| {100 * e['basal_area_error']:+.1f} % | {'PASS' if e['pass'] else 'FAIL'} |"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1", help="comma list of plot seeds (default 0,1)")
    parser.add_argument("--presets", default="tls,uav", help="comma list of presets (default tls,uav)")
    parser.add_argument("--radius", type=float, default=12.0, help="plot radius, m (default 12)")
    parser.add_argument("--workers", type=int, default=2, help="macif run --workers (default 2)")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "macif_bench_plot",
                        help="folder of the plots and runs (bench_plot.py's)")  # fmt: skip
    parser.add_argument("--results", type=Path, default=HERE / "results", help="md/json folder")
    args = parser.parse_args()
    started = dt.datetime.now().astimezone()
    print(f"stand: macif {macif.__version__}, radius {args.radius:g} m, load {os.getloadavg()[0]:.2f}")
    entries = []
    for seed in (int(s) for s in args.seeds.split(",") if s.strip()):
        for preset in (p.strip() for p in args.presets.split(",") if p.strip()):
            entries.append(measure(preset, seed, args.radius, args.workers, args.cache))
            e = entries[-1]
            print(f"  {preset} seed {seed}: {e.get('basal_area_method', e.get('error'))}", flush=True)
    text = table(entries)
    print(text)
    n_pass = sum(e.get("pass", False) for e in entries)
    print(f"{n_pass} of {len(entries)} plots pass (stems within {MAX_TREE_ERROR} tree, basal area "
          f"within {100 * MAX_BASAL_AREA_ERROR:.0f} %, area exact)")  # fmt: skip
    args.results.mkdir(parents=True, exist_ok=True)
    command = "python benchmarks/stand.py " + " ".join(sys.argv[1:])
    (args.results / "stand.json").write_text(json.dumps(
        {"date": started.isoformat(timespec="seconds"), "macif_version": macif.__version__,
         "command": command, "load_1min": os.getloadavg()[0], "plots": entries}, indent=2))  # fmt: skip
    (args.results / "stand.md").write_text(
        f"# stand.csv against the truth, {args.radius:g} m circular plots\n\n"
        f"{started:%Y-%m-%d %H:%M %Z}, macif {macif.__version__}, `{command}`\n\n{text}\n\n"
        f"{n_pass} of {len(entries)} plots pass.\n"
    )
    sys.exit(0 if n_pass == len(entries) else 1)


if __name__ == "__main__":
    main()

"""Scale benchmark: a 100 m x 100 m synthetic plot, untiled vs tiled, 1 vs 2 workers, Dask, 3DFin.

Each configuration runs in a fresh process so its peak memory (``ru_maxrss`` of the process and
of its pool workers) is its own. The plot is generated once and reused::

    PYTHONPATH=src python benchmarks/bench_scale.py --plot /tmp/scale/plot100_15m.laz \
        --runs untiled2,tiled2,dask2,3dfin
    PYTHONPATH=src python benchmarks/bench_scale.py --plot /tmp/scale/plot100_15m.laz \
        --runs tiled1,tiled2 --rounds 3

Prints one line per run (seconds, peak MiB, trees) and the ratios the acceptance asks for:
tiled vs untiled trees (positions within 1 cm, DBH within 1 mm), 2 workers vs 1 (per round and
their median), Dask vs local, and every run's trees against the plot's truth CSV.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np

RUN_ONE = r"""
import json, sys, time
from macif.parallel import peak_memory_mb
from macif.pipeline import PlotConfig, process_plot
from macif.tiles import process_tiled, write_tiled_outputs
kind, plot, out, method, workers, tile, buffer = sys.argv[1:8]
cfg = PlotConfig(method=method)
t0 = time.perf_counter()
if kind == "untiled":
    from macif.parallel import make_map
    r = process_plot(plot, config=cfg, tree_map=make_map(workers=int(workers)) if int(workers) > 1 else None)
    r.trees.to_csv(out + "/trees.csv")
    worker = peak_memory_mb(children=True)
elif kind == "dask":
    from dask.distributed import LocalCluster
    with LocalCluster(n_workers=int(workers), threads_per_worker=1, processes=True,
                      host="127.0.0.1", dashboard_address=":0", memory_limit="8GiB") as cl:
        t0 = time.perf_counter()
        r = process_tiled(plot, tile_size_m=float(tile), buffer_m=float(buffer), config=cfg,
                          scheduler=cl.scheduler_address, outdir=out)
    write_tiled_outputs(r, out)
    worker = max(t.peak_memory_mb for t in r.tiles)
else:
    r = process_tiled(plot, tile_size_m=float(tile), buffer_m=float(buffer), config=cfg,
                      workers=int(workers), outdir=out)
    write_tiled_outputs(r, out)
    worker = max(t.peak_memory_mb for t in r.tiles)
print(json.dumps({"seconds": time.perf_counter() - t0, "main_mb": peak_memory_mb(),
                  "worker_mb": worker, "n_trees": len(r.trees), "timings_s": dict(r.timings_s)}))
"""

RUNS = {
    "untiled": ("untiled", 1),
    "untiled2": ("untiled", 2),
    "tiled1": ("tiled", 1),
    "tiled2": ("tiled", 2),
    "dask2": ("dask", 2),
}


def _table(path: Path) -> Any:
    import csv

    from macif.table import Table

    with path.open() as fh:
        rows = list(csv.DictReader(fh))
    cols = {k: [r[k] for r in rows] for k in ("tree_id", "x_m", "y_m", "dbh_m")}
    return Table(
        {k: np.array([float(v) if v else np.nan for v in vals]) for k, vals in cols.items()}
    )


def _run(name: str, args: argparse.Namespace) -> dict:
    out = Path(args.workdir) / name
    out.mkdir(parents=True, exist_ok=True)
    if name == "3dfin":
        return _run_3dfin(out, args)
    kind, workers = RUNS[name]
    cmd = [
        sys.executable,
        "-c",
        RUN_ONE,
        kind,
        args.plot,
        str(out),
        args.method,
        str(workers),
        str(args.tile_size),
        str(args.buffer),
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode:
        raise SystemExit(f"{name} failed:\n{res.stderr[-3000:]}")
    return {**json.loads(res.stdout.strip().splitlines()[-1]), "dir": str(out)}


def _run_3dfin(out: Path, args: argparse.Namespace) -> dict:
    from _peers import run_3dfin

    exe = Path(args.peer)
    if not exe.exists():
        return {"skipped": f"{exe} not found"}
    run = run_3dfin(args.plot, out, executable=str(exe), params=args.params)
    return {
        "seconds": run["seconds"],
        "main_mb": run["peak_tree_mib"],
        "worker_mb": 0.0,
        "returncode": run["returncode"],
        "tail": run["stderr"][-400:] if run["returncode"] else "",
        "dir": str(out),
    }


def _score(name: str, result: dict, truth_csv: Path) -> str:
    """Trees found and DBH within 2 cm of the simulated truth (bench_plot's scoring)."""
    from bench_plot import read_csv, score_3dfin, score_macif

    truth = read_csv(truth_csv)
    out = Path(result["dir"])
    res = score_3dfin(out, truth, 0.02) if name == "3dfin" else score_macif(out, truth, 0.02)
    if res is None:
        return f"{name:9s} no tree table"
    return (
        f"{name:9s} truth {res['n_truth']}: found {res['found']}, DBH reported for "
        f"{res['dbh_reliable']}, within 2 cm {res['dbh_within']}; position median "
        f"{res['pos_median_cm']:.2f} cm"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--plot", required=True, help="LAZ of the plot (simulate_plot + write_plot)"
    )
    parser.add_argument("--method", default="macif")
    parser.add_argument("--tile-size", type=float, default=50.0)
    parser.add_argument("--buffer", type=float, default=10.0)
    parser.add_argument("--runs", default="untiled,tiled1,tiled2,dask2,3dfin")
    parser.add_argument("--workdir", default="/tmp/macif_bench_scale")
    parser.add_argument("--peer", default="/tmp/venv-peer/bin/3DFin")
    parser.add_argument(
        "--params",
        default="/tmp/venv-peer/lib/python3.11/site-packages/three_d_fin/3DFinconfig.ini",
        help="3DFin parameter file (its shipped defaults)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="run the list this many times in turn (the machine's load drifts; the speed-up is "
        "also given per round and as the median of the rounds)",
    )
    args = parser.parse_args()
    results: dict[str, dict] = {}
    rounds: list[dict[str, dict]] = []
    for round_no in range(args.rounds):
        rounds.append({})
        for name in args.runs.split(","):
            rounds[-1][name] = r = _run(name, args)
            results.setdefault(name, r)
            if "skipped" in r:
                print(f"{name:9s} skipped: {r['skipped']}", flush=True)
                continue
            print(
                f"{name:9s} {r['seconds']:8.1f} s  main {r['main_mb']:7.0f} MiB  "
                f"worker {r['worker_mb']:7.0f} MiB  trees {r.get('n_trees', '-')}"
                + (f"  (round {round_no + 1})" if args.rounds > 1 else ""),
                flush=True,
            )
    _compare(results)
    truth_csv = Path(args.plot).with_name(Path(args.plot).stem + "_truth.csv")
    if truth_csv.exists():
        for name, r in results.items():
            if "skipped" not in r:
                print(_score(name, r, truth_csv))
    ratios = [
        r["tiled1"]["seconds"] / r["tiled2"]["seconds"]
        for r in rounds
        if {"tiled1", "tiled2"} <= r.keys()
    ]
    if len(ratios) > 1:
        print(
            "speed-up 2 workers vs 1 (tiled), per round: "
            + ", ".join(f"{x:.2f}" for x in ratios)
            + f"; median {np.median(ratios):.2f} x"
        )
    record = rounds if args.rounds > 1 else results
    Path(args.workdir, "results.json").write_text(json.dumps(record, indent=2))


def _compare(results: dict) -> None:
    from macif.tiles import pair_trees_by_position

    def trees(name: str):
        return _table(Path(results[name]["dir"]) / "trees.csv")

    untiled = next((name for name in ("untiled", "untiled2") if name in results), None)
    tiled = next((name for name in ("tiled1", "tiled2") if name in results), None)
    if untiled and tiled:
        u, t = trees(untiled), trees(tiled)
        ia, ib, dist = pair_trees_by_position(u, t, max_distance_m=0.05)
        ddbh = np.abs(np.asarray(u["dbh_m"])[ia] - np.asarray(t["dbh_m"])[ib])
        both = np.isfinite(ddbh)  # a DBH in both runs
        print(
            f"{tiled} vs {untiled}: {len(u)} / {len(t)} trees, {len(ia)} matched; position diff max "
            f"{dist.max() * 1000:.3f} mm; |dDBH| max {ddbh[both].max() * 1000:.3f} mm; within "
            f"1 cm & 1 mm: {int(np.sum((dist < 0.01)[both] & (ddbh[both] < 1e-3)))} of "
            f"{int(both.sum())} with a DBH in both"
        )
    if "tiled1" in results and "tiled2" in results:
        print(
            f"speed-up 2 workers vs 1 (tiled): "
            f"{results['tiled1']['seconds'] / results['tiled2']['seconds']:.2f} x"
        )
    if "untiled" in results and "untiled2" in results:
        print(
            f"speed-up 2 workers vs 1 (untiled, trees in parallel): "
            f"{results['untiled']['seconds'] / results['untiled2']['seconds']:.2f} x"
        )
    for a, b in (("tiled2", "dask2"),):
        if a in results and b in results:
            x, y = trees(a), trees(b)
            same = all(np.array_equal(x[c], y[c], equal_nan=True) for c in x.columns)
            print(f"{b} vs {a}: identical tree tables: {same}")


if __name__ == "__main__":
    main()

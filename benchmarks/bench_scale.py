"""Scale benchmark: a 100 m x 100 m synthetic plot, untiled vs tiled, 1 vs 2 workers, Dask, 3DFin;
and the cost per point of a 250 m x 250 m plot (~100 million points) against it.

Each configuration runs in a fresh process so its peak memory (``ru_maxrss`` of the process and
of its pool workers, and the RSS sum of its whole process tree, sampled with psutil) is its own.
The plots are generated once and reused::

    PYTHONPATH=src python benchmarks/bench_scale.py --plot /tmp/scale/plot100_15m.laz \
        --runs untiled2,tiled2,dask2,3dfin
    PYTHONPATH=src python benchmarks/bench_scale.py --plot /tmp/scale/plot100_15m.laz \
        --runs tiled1,tiled2 --rounds 3
    PYTHONPATH=src python benchmarks/bench_scale.py --plot /tmp/scale/plot250.laz --build 250 \
        --runs ""                              # simulate the 250 m plot, streamed to the LAZ
    PYTHONPATH=src python benchmarks/bench_scale.py --runs tiled2 --rounds 3 \
        --plot /tmp/scale/plot100_15m.laz /tmp/scale/plot250.laz   # cost per point, in turn

Prints one line per run (seconds, peak MiB, trees, seconds per million points, load) and the
ratios the acceptance asks for: tiled vs untiled trees (positions within 1 cm, DBH within 1 mm),
2 workers vs 1 (per round and their median), Dask vs local, every run's trees against the plot's
truth CSV, and with several plots each run's seconds per million points against the first
plot's (per round and median; also the ``summary`` of ``WORKDIR/results.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from _peers import compile_macif_bytecode, run_measured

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


def _run(name: str, plot: str, args: argparse.Namespace) -> dict:
    out = Path(args.workdir) / (Path(plot).stem if len(args.plot) > 1 else "") / name
    out.mkdir(parents=True, exist_ok=True)
    if name == "3dfin":
        return _run_3dfin(plot, out, args)
    kind, workers = RUNS[name]
    cmd = [
        sys.executable,
        "-c",
        RUN_ONE,
        kind,
        plot,
        str(out),
        args.method,
        str(workers),
        str(args.tile_size),
        str(args.buffer),
    ]
    res = run_measured(cmd, poll_s=0.1)
    if res["returncode"]:
        raise SystemExit(f"{name} failed:\n{res['stderr'][-3000:]}")
    return {
        **json.loads(res["stdout"].strip().splitlines()[-1]),
        "tree_mb": res["peak_tree_mib"],
        "cpu_s": res["cpu_s"],
        "load": [res["load_before"], res["load_after"]],
        "n_points": _n_points(plot),
        "dir": str(out),
    }


def _n_points(path: str) -> int:
    from macif.io import read_bounds

    return int(read_bounds(path)[4])


def _run_3dfin(plot: str, out: Path, args: argparse.Namespace) -> dict:
    from _peers import run_3dfin

    exe = Path(args.peer)
    if not exe.exists():
        return {"skipped": f"{exe} not found"}
    run = run_3dfin(plot, out, executable=str(exe), params=args.params)
    return {
        "seconds": run["seconds"],
        "main_mb": run["peak_tree_mib"],
        "tree_mb": run["peak_tree_mib"],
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


#: Trees per hectare of the benchmark plots (330 on the 100 m x 100 m plot).
TREES_PER_HA = 330.0


def build_plot(path: str, side_m: float, seed: int = 2024) -> dict:
    """Simulate a ``side_m`` square TLS plot straight into ``path`` (and its truth CSV), chunk
    by chunk (:func:`macif.simulate.write_plot_streamed`); seconds, peak MiB, points."""
    import resource
    import time

    from macif.io import read_bounds
    from macif.simulate import write_plot_streamed

    t0 = time.perf_counter()
    n_trees = round(TREES_PER_HA * side_m * side_m / 1e4)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    write_plot_streamed(path, rng=seed, size_m=(side_m, side_m), n_trees=n_trees)
    return {
        "seconds": time.perf_counter() - t0,
        "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "n_points": int(read_bounds(path)[4]),
        "n_trees": n_trees,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--plot",
        required=True,
        nargs="+",
        help="LAZ of the plot (simulate_plot + write_plot, or --build); with several, every "
        "round runs the list on each in turn and the cost per million points is compared",
    )
    parser.add_argument(
        "--build",
        type=float,
        metavar="SIDE_M",
        help="first simulate a SIDE_M x SIDE_M TLS plot (330 trees/ha, seed 2024) into the last "
        "--plot, streamed chunk by chunk (e.g. 250: about 100 million points)",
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
    compile_macif_bytecode()
    if args.build:
        built = build_plot(args.plot[-1], args.build)
        print(
            f"built {args.plot[-1]}: {built['n_points']} points, {built['n_trees']} trees, "
            f"{built['seconds']:.1f} s, peak {built['peak_mb']:.0f} MiB",
            flush=True,
        )
        if not args.runs:
            return
    rounds: list[dict[str, dict[str, dict]]] = []  # round -> plot -> run -> result
    for round_no in range(args.rounds):
        rounds.append({})
        for plot in args.plot:
            rounds[-1][plot] = {}
            for name in args.runs.split(","):
                rounds[-1][plot][name] = r = _run(name, plot, args)
                _print_run(name, r, round_no if args.rounds > 1 else None, plot, args)
    for plot in args.plot:
        _report_plot(plot, [r[plot] for r in rounds], args)
    if len(args.plot) > 1:
        record: Any = {"summary": _cost_per_point(rounds, args.plot), "rounds": rounds}
    else:
        only = [r[args.plot[0]] for r in rounds]
        record = only if args.rounds > 1 else only[0]
    Path(args.workdir).mkdir(parents=True, exist_ok=True)
    Path(args.workdir, "results.json").write_text(json.dumps(record, indent=2))


def _print_run(
    name: str, r: dict, round_no: int | None, plot: str, args: argparse.Namespace
) -> None:
    """One line of a run: wall time, memory, trees, seconds per million points, load."""
    label = f"{name:9s}" + (f" {Path(plot).stem}" if len(args.plot) > 1 else "")
    if "skipped" in r:
        print(f"{label} skipped: {r['skipped']}", flush=True)
        return
    print(
        f"{label} {r['seconds']:8.1f} s  main {r['main_mb']:7.0f} MiB  "
        f"worker {r['worker_mb']:7.0f} MiB  process tree {r.get('tree_mb', 0):7.0f} MiB"
        f"  trees {r.get('n_trees', '-')}"
        + (f"  {_per_mpt(r):.2f} s per million points" if "n_points" in r else "")
        + (f" (CPU {_per_mpt(r, 'cpu_s'):.2f} s)" if "cpu_s" in r else "")
        + (f"  load {r['load'][0]:.1f}-{r['load'][1]:.1f}" if "load" in r else "")
        + (f"  (round {round_no + 1})" if round_no is not None else ""),
        flush=True,
    )


def _per_mpt(r: dict, key: str = "seconds") -> float:
    """Seconds (wall, or ``key``: ``cpu_s``) per million points of a run."""
    return r[key] / r["n_points"] * 1e6


def _report_plot(plot: str, rounds: list[dict[str, dict]], args: argparse.Namespace) -> None:
    """Agreement tiled vs untiled, speed-ups, and scores against the truth of one plot."""
    results = rounds[0]
    if len(args.plot) > 1:
        print(f"-- {plot}")
    _compare(results)
    truth_csv = Path(plot).with_name(Path(plot).stem + "_truth.csv")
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


def _cost_per_point(rounds: list[dict[str, dict[str, dict]]], plots: list[str]) -> dict:
    """Seconds (wall and CPU of the process tree) per million points of every run on every plot
    (median of the rounds), their ratio to the first plot's (per round, the runs taking turns,
    and median), peak memory."""
    summary: dict[str, dict] = {}
    names = [  # macif's runs (3DFin's have no point count)
        n for n in rounds[0][plots[0]] if all("cpu_s" in r[p][n] for r in rounds for p in plots)
    ]
    for name in names:
        summary[name] = {}
        for p in plots:
            runs = [r[p][name] for r in rounds]
            row: dict[str, Any] = {"n_points": runs[0]["n_points"]}
            for key, label in (("seconds", "wall"), ("cpu_s", "CPU")):
                per = [_per_mpt(r[p][name], key) for r in rounds]
                ratio = [a / _per_mpt(r[plots[0]][name], key) for a, r in zip(per, rounds)]
                row[key] = [r[key] for r in runs]
                row[f"{key}_per_million_points"] = float(np.median(per))
                row[f"{key}_ratio_to_first"] = float(np.median(ratio))
                print(
                    f"{name:9s} {Path(p).stem}: {runs[0]['n_points'] / 1e6:.1f} M points, {label} "
                    f"{np.median(per):.2f} s per million points (median; per round "
                    + ", ".join(f"{x:.2f}" for x in per)
                    + f"); vs {Path(plots[0]).stem}: "
                    + ", ".join(f"{x:.3f}" for x in ratio)
                    + f", median {np.median(ratio):.3f} x"
                )
            row.update(
                tree_mb_max=max(r.get("tree_mb", 0.0) for r in runs),
                main_mb_max=max(r["main_mb"] for r in runs),
                worker_mb_max=max(r["worker_mb"] for r in runs),
                timings_s=runs[0].get("timings_s", {}),
            )
            print(f"{name:9s} {Path(p).stem}: process tree peak {row['tree_mb_max']:.0f} MiB")
            summary[name][p] = row
    return summary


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

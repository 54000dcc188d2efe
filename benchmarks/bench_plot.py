"""Acceptance benchmark of ``macif run`` on synthetic 30 x 30 m plots (TLS and UAV), with 3DFin.

Run: ``python benchmarks/bench_plot.py [--skip-3dfin] [--seed N] [--workers N] [--rounds N]``.

Builds three seeded plots of 25 trees with :func:`macif.simulate.simulate_plot` (presets
``tls``, ``uav`` and ``conifer``: whorled, needled crowns from the ground up), caches them as
LAZ + truth CSV outside the repository, runs
``macif run PLOT.laz -o OUT --workers N`` on each exactly as a user would (plus ``--workers 1`` on
the TLS plot), then 3DFin 0.6.0 (``3DFin cli PLOT OUT 3DFinconfig.ini --normalize
--export_txt``, its shipped defaults) on the same files in the same run. Trees are matched to the
truth with :func:`macif.comparison.compare_trees` (the one-to-one matching of
:func:`macif.evaluate.match_trees`, 0.5 m; ``macif compare`` gives the same figures) in the file
frame. On the TLS plot, ``macif run --workers N`` and 3DFin take turns ``--rounds`` times (3):
wall time and memory are the medians of the rounds, so a change of the machine's load hits both
alike. Prints one summary table and the acceptance checks, and writes
``benchmarks/results/bench_plot.md`` and ``.json``.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import os
import platform
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from _peers import (
    THREEDFIN_EXE,
    compile_macif_bytecode,
    first_error_line,
    read_3dfin_trees,
    run_3dfin,
    run_measured,
)

import macif
from macif.comparison import compare_trees
from macif.simulate import simulate_plot, write_plot
from macif.table import Table

HERE = Path(__file__).resolve().parent
#: DBH tolerance of the acceptance checks per preset, metres.
DBH_TOL_M = {"tls": 0.02, "uav": 0.03, "conifer": 0.02}
STATUSES = ("measured", "corrected", "interpolated", "failed")
MATCH_M = 0.5
#: Acceptance of issue 12 on the TLS plot: macif's wall time and peak memory (largest process,
#: ``ru_maxrss``) at most these shares of 3DFin's.
MAX_TIME_SHARE = 0.4
MAX_MEMORY_SHARE = 0.5
#: Measures of a run that are the medians of its rounds.
MEASURES = ("seconds", "peak_tree_mib", "maxrss_mib")


# --------------------------------------------------------------------------------------------
# Data


def build_plot(preset: str, seed: int, cache: Path) -> tuple[Path, Path, int]:
    """The cached LAZ and truth CSV of one plot (written on first use) and its number of points."""
    import laspy

    cache.mkdir(parents=True, exist_ok=True)
    import hashlib

    from macif import simulate as simulator

    # the cache is keyed on the simulator's source, so a changed simulator is never served stale
    source = b"".join(p.read_bytes() for p in sorted(Path(simulator.__file__).parent.glob("*.py")))
    tag = hashlib.sha1(source).hexdigest()[:8]
    laz = cache / f"plot_{preset}_seed{seed}_{tag}.laz"
    truth = laz.with_name(f"{laz.stem}_truth.csv")
    if not (laz.exists() and truth.exists()):
        plot = simulate_plot(rng=seed, size_m=(30.0, 30.0), n_trees=25, preset=preset)
        write_plot(plot, laz)
    with laspy.open(laz) as fh:
        n_points = int(fh.header.point_count)
    return laz, truth, n_points


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


def num(value: str | None) -> float:
    try:
        return float(value) if value not in (None, "") else float("nan")
    except ValueError:
        return float("nan")


# --------------------------------------------------------------------------------------------
# Scoring


def score(
    det_xy: np.ndarray, det_dbh: np.ndarray, det_ok: np.ndarray, truth: list[dict], tol_m: float
) -> dict[str, Any]:
    """Detection, position and DBH metrics against the truth.

    ``det_ok`` marks DBHs the tool itself reports as usable (macif: a finite DBH, status not
    ``failed``; 3DFin: DBH > 0). DBH metrics are over matched trees with a usable DBH; the share
    within ``tol_m`` is given of the trees found and of all truth trees.
    """
    reference = Table({k: [num(r[k]) for r in truth] for k in ("x_m", "y_m", "dbh_m")})
    detected = Table(
        {"x_m": det_xy[:, 0], "y_m": det_xy[:, 1], "dbh_m": det_dbh, "has_dbh": det_ok}
    )
    result = compare_trees(detected, reference, max_distance_m=MATCH_M)
    s = result.summary
    i_det, i_ref = result.detected_index, result.reference_index
    n_found = s["matched"]
    pairs = result.matches.select(np.arange(n_found))
    pos_cm = np.asarray(pairs["distance_m"], dtype=float) * 100
    err_cm = np.asarray(pairs["dbh_error_m"], dtype=float) * 100  # NaN without a usable DBH
    usable = np.isfinite(err_cm)
    within = usable & (np.abs(err_cm) <= tol_m * 100 + 1e-9)

    return {
        "n_truth": s["n_reference"],
        "n_detected": s["n_detected"],
        "found": n_found,
        "false_or_unmatched": s["commission"],
        "dbh_reliable": s["n_dbh_compared"],
        "dbh_within": int(within.sum()),
        "dbh_within_share_of_found": within.sum() / n_found if n_found else float("nan"),
        "dbh_within_share_of_truth": within.sum() / len(truth),
        "pos_median_cm": s["position_median_m"] * 100,
        "pos_max_cm": s["position_max_m"] * 100,
        "dbh_median_abs_cm": float(np.median(np.abs(err_cm[usable]))) if usable.any() else float("nan"),
        "dbh_mean_abs_cm": s["dbh_mae_m"] * 100,
        "dbh_bias_cm": s["dbh_bias_m"] * 100,
        "pairs": [
            {
                "truth_row": int(r),
                "det_row": int(d),
                "pos_cm": float(p),
                "dbh_err_cm": float(e),
                "usable": bool(u),
            }
            for d, r, p, e, u in zip(i_det, i_ref, pos_cm, err_cm, usable)
        ],
        "unmatched_truth_rows": sorted(set(range(len(truth))) - {int(r) for r in i_ref}),
    }


def score_macif(out: Path, truth: list[dict], tol_m: float) -> dict[str, Any]:
    rows = read_csv(out / "trees.csv")
    xy = np.array([[num(r["x_m"]), num(r["y_m"])] for r in rows]).reshape(-1, 2)
    dbh = np.array([num(r["dbh_m"]) for r in rows])
    ok = np.array([r["dbh_status"] != "failed" for r in rows], dtype=bool) & np.isfinite(dbh)
    res = score(xy, dbh, ok, truth, tol_m)
    res["status"] = {s: sum(r["dbh_status"] == s for r in rows) for s in STATUSES}
    other = sum(r["dbh_status"] not in STATUSES for r in rows)
    if other:
        res["status"]["other"] = other
    res["rows"] = rows
    return res


def score_3dfin(out: Path, truth: list[dict], tol_m: float) -> dict[str, Any] | None:
    table = read_3dfin_trees(out)
    if table is None:
        return None
    xy, dbh = table[:, 2:4], table[:, 1]
    res = score(xy, dbh, dbh > 0, truth, tol_m)
    res["rows"] = [{"TH": t[0], "DBH": t[1], "X": t[2], "Y": t[3]} for t in table.tolist()]
    return res


# --------------------------------------------------------------------------------------------
# Evidence for failed checks


def sections_near_bh(out: Path, tree_id: str, lo: float = 1.2, hi: float = 1.4) -> list[dict]:
    path = out / "sections.csv"
    if not path.exists():
        return []
    keep = ("z_m", "diameter_m", "status", "n_points", "rmse_m", "arc_coverage")
    with path.open(newline="") as fh:
        return [
            {k: r.get(k, "") for k in keep}
            for r in csv.DictReader(fh)
            if r["tree_id"] == tree_id and lo <= num(r["z_m"]) <= hi
        ]


def macif_evidence(
    res: dict, truth: list[dict], out: Path, tol_m: float, pos_tol_cm: float | None
) -> list[dict]:
    """Trees behind failed checks: missed, DBH off by more than ``tol_m``, position off."""
    rows = res["rows"]
    t_xy = np.array([[num(r["x_m"]), num(r["y_m"])] for r in truth])
    d_xy = np.array([[num(r["x_m"]), num(r["y_m"])] for r in rows]).reshape(-1, 2)
    items = []
    for r in res["unmatched_truth_rows"]:
        t = truth[r]
        gap = np.linalg.norm(d_xy - t_xy[r], axis=1) if len(d_xy) else np.array([np.inf])
        near = int(np.nanargmin(gap)) if np.isfinite(gap).any() else None
        items.append(
            {
                "kind": "missed",
                "truth": _truth_brief(t),
                "nearest_detection_m": float(gap[near]) if near is not None else None,
                "nearest_detection": _det_brief(rows[near]) if near is not None else None,
            }
        )
    for p in res["pairs"]:
        bad_dbh = not p["usable"] or abs(p["dbh_err_cm"]) > tol_m * 100 + 1e-9
        bad_pos = pos_tol_cm is not None and p["pos_cm"] > pos_tol_cm
        if not (bad_dbh or bad_pos):
            continue
        det = rows[p["det_row"]]
        items.append(
            {
                "kind": "+".join(k for k, b in (("dbh", bad_dbh), ("position", bad_pos)) if b),
                "truth": _truth_brief(truth[p["truth_row"]]),
                "detected": _det_brief(det),
                "pos_err_cm": round(p["pos_cm"], 2),
                "dbh_err_cm": round(p["dbh_err_cm"], 2),
                "sections_1.2_1.4m": sections_near_bh(out, det["tree_id"]),
            }
        )
    return items


def _truth_brief(t: dict) -> dict:
    keys = ("tree_id", "x_m", "y_m", "dbh_m", "lean_deg", "has_branches", "occluded")
    return {k: t.get(k) for k in keys}


def _det_brief(d: dict) -> dict:
    keys = (
        "tree_id",
        "x_m",
        "y_m",
        "dbh_m",
        "dbh_status",
        "n_points",
        "n_sections",
        "n_sections_ok",
        "message",
    )
    return {k: d.get(k) for k in keys}


# --------------------------------------------------------------------------------------------
# Runs


def macif_cmd(laz: Path, out: Path, workers: int) -> list[str]:
    exe = shutil.which("macif") or str(Path(sys.executable).with_name("macif"))
    return [exe, "run", str(laz), "-o", str(out), "--workers", str(workers)]


def run_macif(laz: Path, out: Path, workers: int) -> dict[str, Any]:
    if out.exists():
        shutil.rmtree(out)
    run = run_measured(macif_cmd(laz, out, workers))
    if run["returncode"] or not (out / "trees.csv").exists():
        run["error"] = first_error_line(run)
    return run


def fmt(v: Any, spec: str = ".1f") -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return "nan" if not np.isfinite(v) else format(v, spec)
    return str(v)


def machine() -> dict[str, Any]:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = "unknown"
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f"{kb / 2**20:.1f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    return {
        "nproc": os.cpu_count(),
        "cpu": cpu,
        "memory": mem,
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


# --------------------------------------------------------------------------------------------
# Main


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-3dfin", action="store_true", help="do not run 3DFin")
    parser.add_argument("--seed", type=int, default=0, help="plot seed (default 0)")
    parser.add_argument("--workers", type=int, default=2, help="macif run --workers (default 2)")
    parser.add_argument(
        "--presets", default="tls,uav,conifer", help="comma list of tls, uav, conifer"
    )
    parser.add_argument("--peer", default=THREEDFIN_EXE, help="3DFin executable")
    parser.add_argument(
        "--cache",
        type=Path,
        default=Path(tempfile.gettempdir()) / "macif_bench_plot",
        help="folder for the plots and the run outputs (outside the repository)",
    )
    parser.add_argument("--results", type=Path, default=HERE / "results", help="md/json folder")
    parser.add_argument(
        "--rounds", type=int, default=3, help="turns of macif and 3DFin on the TLS plot (default 3)"
    )
    args = parser.parse_args()
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    peer = None if args.skip_3dfin else args.peer
    if peer and not Path(peer).exists() and not shutil.which(peer):
        print(f"3DFin not found at {peer}; skipping it")
        peer = None

    started = dt.datetime.now().astimezone()
    info = machine()
    print(
        f"bench_plot: macif {macif.__version__}, seed {args.seed}, workers {args.workers}, "
        f"{info['nproc']} cores ({info['cpu']}), load {os.getloadavg()[0]:.2f}"
    )
    compile_macif_bytecode()
    plots: dict[str, dict[str, Any]] = {}
    runs: list[dict[str, Any]] = []
    for preset in presets:
        laz, truth_path, n_points = build_plot(preset, args.seed, args.cache)
        truth = read_csv(truth_path)
        plots[preset] = {"laz": str(laz), "truth": str(truth_path), "n_points": n_points}
        print(f"{preset}: {n_points:,} points, {len(truth)} trees -> {laz}")
        runs += run_preset(preset, laz, truth, args, peer)
    checks = acceptance(runs, args.workers)
    report = {
        "date": started.isoformat(timespec="seconds"),
        "machine": info,
        "macif_version": macif.__version__,
        "seed": args.seed,
        "workers": args.workers,
        "benchmark_command": "python benchmarks/bench_plot.py " + " ".join(a for a in sys.argv[1:]),
        "plots": plots,
        "runs": [{k: v for k, v in r.items() if k not in ("stdout", "stderr")} for r in runs],
        "checks": checks,
    }
    for r in report["runs"]:
        if "metrics" in r:
            r["metrics"] = {k: v for k, v in r["metrics"].items() if k != "rows"}
    table = summary_table(runs)
    print()
    print(table)
    print()
    for c in checks:
        print(f"{'PASS' if c['pass'] else 'FAIL'}  {c['name']}: {c['value']}")
    write_results(args.results, report, table, runs, checks)


def run_preset(
    preset: str, laz: Path, truth: list[dict], args: argparse.Namespace, peer: str | None
) -> list[dict[str, Any]]:
    """The runs of one plot: macif (``--workers N``, and 1 on the TLS plot) and 3DFin; on the
    TLS plot macif N and 3DFin take turns ``args.rounds`` times and keep their medians."""
    rounds = max(1, args.rounds) if preset == "tls" else 1
    entries: dict[tuple[str, int], dict[str, Any]] = {}
    for turn in range(rounds):
        jobs = [("macif", args.workers)]
        if turn == 0 and preset == "tls" and args.workers != 1:
            jobs.append(("macif", 1))
        jobs += [("3DFin", 1)] if peer else []
        for tool, w in jobs:
            entry = (
                macif_entry(preset, laz, truth, w, args)
                if tool == "macif"
                else peer_entry(preset, laz, truth, args, peer)  # type: ignore[arg-type]
            )
            kept = entries.setdefault((tool, w), {**entry, "rounds": []})
            kept["rounds"].append({k: entry[k] for k in (*MEASURES, "load_before", "load_after")})
            print(f"  round {turn + 1}/{rounds}", end="")
            _print_run(entry)
    for entry in entries.values():
        for key in MEASURES:
            entry[key] = float(np.median([r[key] for r in entry["rounds"]]))
    return list(entries.values())


def macif_entry(
    preset: str, laz: Path, truth: list[dict], w: int, args: argparse.Namespace
) -> dict[str, Any]:
    """One ``macif run`` of a plot, scored against its truth."""
    tol = DBH_TOL_M[preset]
    out = args.cache / f"out_{preset}_seed{args.seed}_w{w}"
    print(f"  macif run --workers {w} ...", flush=True)
    run = run_macif(laz, out, w)
    entry = {"preset": preset, "tool": "macif", "workers": w, "out": str(out), **run}
    if (out / "run.json").exists():
        entry["macif_timings_s"] = json.loads((out / "run.json").read_text()).get("timings_s")
    if "error" not in run:
        res = score_macif(out, truth, tol)
        entry["metrics"] = res
        entry["evidence"] = macif_evidence(res, truth, out, tol, 5.0 if preset == "tls" else None)
    return entry


def peer_entry(
    preset: str, laz: Path, truth: list[dict], args: argparse.Namespace, peer: str
) -> dict[str, Any]:
    """One 3DFin run of a plot, scored against its truth."""
    out = args.cache / f"out_{preset}_seed{args.seed}_3dfin"
    if out.exists():
        shutil.rmtree(out)
    print("  3DFin cli --normalize ...", flush=True)
    run = run_3dfin(laz, out, executable=peer)
    entry = {"preset": preset, "tool": "3DFin", "workers": 1, "out": str(out), **run}
    res = score_3dfin(out, truth, DBH_TOL_M[preset])
    if run["returncode"] or res is None:
        entry["error"] = first_error_line(run)
    if res is not None:
        entry["metrics"] = res
    return entry


def _print_run(e: dict) -> None:
    base = (
        f"  {e['tool']} {e['preset']} w{e['workers']}: exit {e['returncode']}, "
        f"{e['seconds']:.1f} s, peak {e['peak_tree_mib']:.0f} MiB "
        f"(maxrss {e['maxrss_mib']:.0f}), load {e['load_before']:.2f}->{e['load_after']:.2f}"
    )
    if "error" in e:
        base += f" | ERROR: {e['error']}"
    m = e.get("metrics")
    if m:
        base += (
            f" | found {m['found']}/{m['n_truth']}, DBH ok {m['dbh_within']}, "
            f"pos med {m['pos_median_cm']:.2f} max {m['pos_max_cm']:.2f} cm"
        )
    print(base, flush=True)


def _time_of(runs: list[dict], preset: str, tool: str, workers: int | None = None) -> float | None:
    for r in runs:
        if (
            r["preset"] == preset
            and r["tool"] == tool
            and (workers is None or r["workers"] == workers)
        ):
            return None if "error" in r else r["seconds"]
    return None


def summary_table(runs: list[dict]) -> str:
    head = (
        "| plot | tool | workers | found /25 | DBH within tol (n, % of found) | pos median / max "
        "(cm) | DBH err median / mean abs (cm) | DBH bias (cm) | measured / corrected / "
        "interpolated / failed | unmatched det. | wall (s) | peak RSS tree / max proc (MiB) | "
        "time / 3DFin |"
    )
    lines = [head, "|" + "---|" * 14]
    for r in runs:
        m = r.get("metrics")
        tol = f"{DBH_TOL_M[r['preset']] * 100:.0f} cm"
        peer = _time_of(runs, r["preset"], "3DFin")
        ratio = f"{r['seconds'] / peer:.2f}" if peer and r["tool"] == "macif" else "-"
        if m is None:
            cells = [f"ERROR: {r.get('error', '')}"] + ["-"] * 7
        else:
            if r["tool"] == "macif":
                st = m["status"]
                status = " / ".join(str(st.get(s, 0)) for s in STATUSES)
            else:
                status = (
                    f"reliable DBH {m['dbh_reliable']} / DBH=0 {m['found'] - m['dbh_reliable']}"
                )
            cells = [
                f"{m['found']}",
                f"{m['dbh_within']} ({fmt(100 * m['dbh_within_share_of_found'], '.0f')} %) "
                f"[tol {tol}]",
                f"{fmt(m['pos_median_cm'], '.2f')} / {fmt(m['pos_max_cm'], '.2f')}",
                f"{fmt(m['dbh_median_abs_cm'], '.2f')} / {fmt(m['dbh_mean_abs_cm'], '.2f')}",
                fmt(m["dbh_bias_cm"], "+.2f"),
                status,
                str(m["false_or_unmatched"]),
            ]
            if "error" in r:
                cells[0] = f"{cells[0]} (ERROR: {r['error']})"
        lines.append(
            "| "
            + " | ".join(
                [
                    r["preset"],
                    r["tool"],
                    str(r["workers"]),
                    *cells,
                    f"{r['seconds']:.1f}",
                    f"{r['peak_tree_mib']:.0f} / {r['maxrss_mib']:.0f}",
                    ratio,
                ]
            )
            + " |"
        )
    return "\n".join(lines)


def acceptance(runs: list[dict], workers: int) -> list[dict]:
    def get(preset: str, tool: str, w: int | None = None) -> dict | None:
        for r in runs:
            if r["preset"] == preset and r["tool"] == tool and (w is None or r["workers"] == w):
                return r
        return None

    checks = []

    def add(name: str, ok: bool | None, value: str) -> None:
        checks.append({"name": name, "pass": bool(ok), "value": value})

    tls = get("tls", "macif", workers)
    for preset in DBH_TOL_M:
        run = get(preset, "macif", workers)
        if run is None:
            continue
        m = run.get("metrics")
        need_found = 22 if preset == "uav" else 24
        need_share = 0.8 if preset == "uav" else 0.9
        tol = DBH_TOL_M[preset] * 100
        if m is None:
            add(f"{preset}: macif run succeeds", False, run.get("error", ""))
            continue
        add(
            f"{preset}: >= {need_found} of 25 trees found",
            m["found"] >= need_found,
            f"{m['found']} of 25",
        )
        # on the conifer plot the share is of all 25 trees (a missed tree counts as wrong)
        share = "truth" if preset == "conifer" else "found"
        add(
            f"{preset}: DBH within {tol:.0f} cm for >= {need_share:.0%} of the trees {share}",
            m[f"dbh_within_share_of_{share}"] >= need_share,
            f"{m['dbh_within']} of {m['found']} found "
            f"({100 * m['dbh_within_share_of_found']:.0f} %; {100 * m['dbh_within_share_of_truth']:.0f} % of 25)",
        )
        if preset == "tls":
            add(
                "tls: positions within 5 cm (all trees found)",
                m["pos_max_cm"] <= 5.0,
                f"max {m['pos_max_cm']:.2f} cm, median {m['pos_median_cm']:.2f} cm",
            )
    if tls is not None:
        peer = get("tls", "3DFin")
        time_check = f"tls: macif wall time <= {MAX_TIME_SHARE:g}x 3DFin's"
        memory_check = f"tls: macif peak memory (largest process) <= {MAX_MEMORY_SHARE:g}x 3DFin's"
        if peer is None:
            add(time_check, False, "3DFin not run (--skip-3dfin)")
            add(memory_check, False, "3DFin not run (--skip-3dfin)")
        else:
            n = len(tls.get("rounds", [])) or 1
            add(
                time_check,
                tls["seconds"] <= MAX_TIME_SHARE * peer["seconds"],
                f"macif {tls['seconds']:.1f} s vs 3DFin {peer['seconds']:.1f} s "
                f"(ratio {tls['seconds'] / peer['seconds']:.3f}; medians of {n} rounds taking turns)",
            )
            add(
                memory_check,
                tls["maxrss_mib"] <= MAX_MEMORY_SHARE * peer["maxrss_mib"],
                f"macif {tls['maxrss_mib']:.0f} MiB vs 3DFin {peer['maxrss_mib']:.0f} MiB "
                f"(ratio {tls['maxrss_mib'] / peer['maxrss_mib']:.2f}; process tree "
                f"{tls['peak_tree_mib']:.0f} vs {peer['peak_tree_mib']:.0f} MiB, ratio "
                f"{tls['peak_tree_mib'] / peer['peak_tree_mib']:.2f})",
            )
    return checks


def write_results(
    folder: Path, report: dict, table: str, runs: list[dict], checks: list[dict]
) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "bench_plot.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    info = report["machine"]
    lines = [
        "# bench_plot: `macif run` acceptance benchmark",
        "",
        f"* date: {report['date']}",
        f"* machine: {info['nproc']} cores, {info['cpu']}, {info['memory']}, "
        f"Python {info['python']}, {info['platform']}",
        f"* macif {report['macif_version']}, seed {report['seed']}, workers {report['workers']}",
        "* plots: "
        + "; ".join(f"{k}: {v['n_points']:,} points, 25 trees" for k, v in report["plots"].items()),
        "* load average before / after each run (each round): "
        + "; ".join(
            f"{r['tool']} {r['preset']} w{r['workers']} "
            + ", ".join(f"{x['load_before']:.2f}/{x['load_after']:.2f}" for x in r["rounds"])
            for r in runs
        ),
        "* per round, wall s / peak RSS tree / max proc MiB: "
        + "; ".join(
            f"{r['tool']} {r['preset']} w{r['workers']} "
            + ", ".join(
                f"{x['seconds']:.1f}/{x['peak_tree_mib']:.0f}/{x['maxrss_mib']:.0f}" for x in r["rounds"]
            )
            for r in runs
            if len(r["rounds"]) > 1
        ),
        "",
        "## Commands",
        "",
        "```",
        report["benchmark_command"],
        *(" ".join(r["cmd"]) for r in runs),
        "```",
        "",
        "## Summary",
        "",
        table,
        "",
        "DBH tolerance 2 cm (TLS) / 3 cm (UAV); trees matched one to one within 0.5 m "
        "(`macif.evaluate.match_trees`, file frame). 3DFin DBHs count only when 3DFin reports "
        "them (DBH > 0; it writes 0 when its checks at breast height fail). Peak RSS tree: "
        "largest sum of RSS over the child and its descendants (psutil, 50 ms polling; pages "
        "shared by forked workers counted per process); max proc: `ru_maxrss` from `wait4`.",
        "",
        "## Acceptance",
        "",
        *(f"* **{'PASS' if c['pass'] else 'FAIL'}** {c['name']}: {c['value']}" for c in checks),
        "",
    ]
    lines += ["## macif stage times (run.json `timings_s`)", ""]
    for r in runs:
        if r.get("macif_timings_s"):
            t = ", ".join(f"{k} {v:.1f}" for k, v in r["macif_timings_s"].items())
            lines.append(f"* {r['preset']} --workers {r['workers']}: {t} s")
    lines.append("")
    shown: dict[str, list] = {}
    for r in runs:
        if not r.get("evidence"):
            continue
        title = f"## Trees behind the checks: {r['preset']} macif --workers {r['workers']}"
        if shown.get(r["preset"]) == r["evidence"]:
            lines += [title, "", "Identical to the run above.", ""]
            continue
        shown[r["preset"]] = r["evidence"]
        lines += [
            title,
            "",
            "| kind | truth id | truth x, y (m) | truth DBH (cm) | lean | branches | occluded | "
            "macif id | DBH (cm) | err (cm) | pos err (cm) | dbh_status | sections ok/all | "
            "message | sections 1.2-1.4 m: z diameter_cm status arc_coverage |",
            "|" + "---|" * 15,
        ]
        for ev in r["evidence"]:
            t = ev["truth"]
            d = ev.get("detected") or ev.get("nearest_detection") or {}
            secs = "; ".join(
                f"{num(x['z_m']):.3f} {100 * num(x['diameter_m']):.2f} {x['status']} "
                f"{num(x['arc_coverage']):.2f}"
                for x in ev.get("sections_1.2_1.4m", [])
            )
            kind = ev["kind"]
            if kind == "missed" and ev.get("nearest_detection_m") is not None:
                kind += f" (nearest detection {ev['nearest_detection_m']:.2f} m)"
            cells = [
                kind,
                str(t["tree_id"]),
                f"{num(t['x_m']):.3f}, {num(t['y_m']):.3f}",
                f"{100 * num(t['dbh_m']):.2f}",
                f"{num(t['lean_deg']):.1f}",
                str(t["has_branches"]),
                str(t["occluded"]),
                str(d.get("tree_id", "-")),
                f"{100 * num(d.get('dbh_m')):.2f}" if d else "-",
                fmt(ev.get("dbh_err_cm"), "+.2f"),
                fmt(ev.get("pos_err_cm"), ".2f"),
                str(d.get("dbh_status", "-")),
                f"{d.get('n_sections_ok', '-')}/{d.get('n_sections', '-')}",
                (d.get("message") or "").replace("|", "/"),
                secs,
            ]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    (folder / "bench_plot.md").write_text("\n".join(lines))
    print(f"wrote {folder / 'bench_plot.md'} and {folder / 'bench_plot.json'}")


if __name__ == "__main__":
    main()

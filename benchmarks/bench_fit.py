"""Circle-fit benchmark: speed on 1000-point sections and DBH accuracy on the TreeScope slices.

Run ``python benchmarks/bench_fit.py`` (see benchmarks/README.md). Times are medians of many
calls in this process; with dendromatics importable (here, or in ``--peer PYTHON``), 3DFin's LS
fit is timed beside macif's. It prints the HyperRLTS median with and without the reweighting step,
with the exhaustive search (``shortlist=None``: every candidate refitted) for comparison, and which
implementation ran it.
"""

from __future__ import annotations

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import timeit
from collections.abc import Callable
from pathlib import Path

import numpy as np

import macif
from macif.fit import METHODS, fit_circle
from macif.fit.hyper_rlts import fit_circle_hyper_rlts
from macif.fit.lsq import fit_circle_lsq

TREESCOPE = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "treescope"


def sections(n_sections: int, n_points: int = 1000) -> list[np.ndarray]:
    """Noisy 1000-point stem sections (sigma 1 cm, 20 % clutter) in a plot-local frame.

    Local, not UTM, coordinates: dendromatics fits without centring, and at UTM offsets MINPACK's
    relative tolerances stop it after 4 evaluations, millimetres from the optimum.
    """
    rng = np.random.default_rng(0)
    out = []
    for _ in range(n_sections):
        r = rng.uniform(0.1, 0.3)
        n_clutter = n_points // 5
        t = rng.uniform(0, 2 * np.pi, n_points - n_clutter)
        stem = np.c_[r * np.cos(t), r * np.sin(t)] + rng.normal(0, 0.01, (len(t), 2))
        clutter = rng.uniform(-2 * r, 2 * r, (n_clutter, 2))
        out.append(np.r_[stem, clutter] + rng.uniform(-15, 15, 2))
    return out


def interleaved_medians(funcs: dict[str, Callable[[np.ndarray], object]],
                        data: list[np.ndarray], repeats: int, rounds: int = 10) -> dict[str, float]:
    """Median wall time of one call of every function, milliseconds.

    The functions take turns in ``rounds`` rounds, each running ``repeats / rounds`` passes over
    the sections in a block: a load change on this shared machine slows every function alike,
    and within a block the caches are warm as in real use (a stem fit calls one method on
    hundreds of sections in a row; alternating call by call would charge every function with
    the others' cache misses).
    """
    times: dict[str, list[float]] = {name: [] for name in funcs}
    per_round = max(1, repeats // rounds)
    for _ in range(rounds):
        for name, func in funcs.items():
            for _ in range(per_round):
                for xy in data:
                    times[name].append(timeit.timeit(lambda xy=xy, func=func: func(xy), number=1))
    return {name: 1e3 * float(np.median(t)) for name, t in times.items()}


def hyper_rlts_path() -> str:
    """Which implementation runs the HyperRLTS search: the numba kernel (compiled or cached)."""
    try:
        import numba
    except ImportError:
        return "numpy (numba not importable)"
    return f"numba {numba.__version__} (macif.fit._hyper_rlts_kernel)"


_PEER_TIMER = """
import sys, timeit
import numpy as np
from dendromatics.sections import fit_circle
data, repeats = np.load(sys.argv[1]), int(sys.argv[2])
times = [timeit.timeit(lambda xy=xy: fit_circle(xy[:, 0], xy[:, 1]), number=1)
         for _ in range(repeats) for xy in data]
print(1e3 * float(np.median(times)))
"""


def dendromatics_fit() -> Callable[[np.ndarray], object] | None:
    """3DFin's LS fit on one section, or None when dendromatics is not importable here."""
    try:
        from dendromatics.sections import fit_circle as dendro_fit
    except ImportError:
        return None
    return lambda xy: dendro_fit(xy[:, 0], xy[:, 1])


def peer_dendromatics_ms(data: list[np.ndarray], repeats: int, peer: str) -> float | None:
    """Median ms of dendromatics' LS fit timed by ``peer`` (another Python) on the same sections.

    Not interleaved with macif's fits: prefer running this script with a Python that imports both.
    """
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "sections.npy"
        np.save(path, np.stack(data))
        done = subprocess.run([peer, "-c", _PEER_TIMER, str(path), str(repeats)],
                              capture_output=True, text=True, check=False)
    if done.returncode:
        print(f"dendromatics in {peer} failed: {done.stderr.strip().splitlines()[-1:]}")
        return None
    return float(done.stdout.strip())


def speed(repeats: int, peer: str | None = None) -> None:
    data = sections(10)
    fit_circle_hyper_rlts(data[0], rng=0)  # first call: load (or compile) the numba kernel
    funcs: dict[str, Callable[[np.ndarray], object]] = {
        "macif hyper_rlts (69 it.)": lambda xy: fit_circle_hyper_rlts(xy, rng=0),
        "macif hyper_rlts reweight=False": lambda xy: fit_circle_hyper_rlts(
            xy, rng=0, reweight=False),
        "macif hyper_rlts shortlist=None": lambda xy: fit_circle_hyper_rlts(
            xy, rng=0, shortlist=None),
        "macif lsq": fit_circle_lsq,
    }
    dendro_name = "dendromatics.sections.fit_circle"
    dendro_fit = dendromatics_fit()
    if dendro_fit is not None:
        funcs[dendro_name] = dendro_fit
    medians = interleaved_medians(funcs, data, repeats)
    if dendro_fit is None and peer is not None:
        ms = peer_dendromatics_ms(data, repeats, peer)
        if ms is not None:
            medians[dendro_name + " (peer process)"] = ms
    dendro = next((ms for name, ms in medians.items() if name.startswith(dendro_name)), None)
    if dendro is None:
        print("dendromatics not importable: run with a Python that has it (e.g. "
              "PYTHONPATH=src /tmp/venv-peer/bin/python) or pass --peer PYTHON")
    print(f"\nSpeed: median of {repeats} x {len(data)} calls on 1000-point sections, "
          f"{'all' if dendro_fit else 'macif fits'} taking turns in 10 rounds")
    print(f"HyperRLTS path: {hyper_rlts_path()}")
    print(f"{'fit':36s} {'median ms':>10s} {'/ macif lsq':>12s} {'/ dendromatics':>15s}")
    lsq = medians["macif lsq"]
    for name, ms in medians.items():
        vs_dendro = f"{ms / dendro:15.2f}" if dendro else f"{'-':>15s}"
        print(f"{name:36s} {ms:10.3f} {ms / lsq:12.2f} {vs_dendro}")
    on, off = medians["macif hyper_rlts (69 it.)"], medians["macif hyper_rlts reweight=False"]
    versus = f", {on / dendro:.2f}x dendromatics (target <= 0.25x)" if dendro else ""
    print(f"HyperRLTS 1000 points, 69 it.: reweight on {on:.3f} ms, off {off:.3f} ms{versus}; "
          "target < 0.3 ms on an idle machine")


def treescope_sections() -> list[tuple[str, np.ndarray, float]]:
    with open(TREESCOPE / "reference_dbh.csv", newline="") as fh:
        rows = [row for row in csv.DictReader(fh) if not row["note"]]
    out = []
    for row in rows:
        xyz = macif.read_cloud(TREESCOPE / row["file"]).xyz
        keep = (xyz[:, 2] >= 1.265) & (xyz[:, 2] < 1.335)
        out.append((row["tree"], xyz[keep, :2], float(row["dbh_cm"])))
    return out


def accuracy(n_seeds: int) -> None:
    if not TREESCOPE.exists():
        print(f"\n{TREESCOPE} not found: accuracy table skipped")
        return
    data = treescope_sections()
    variants = [(m, {}) for m in METHODS] + [("rht", {"variant": "corrected"}),
                                             ("lsq", {"variant": "lm"})]
    print(f"\nTreeScope: DBH of the 7 cm section at 1.3 m on {len(data)} clean slices, seed 0 (cm)")
    print(f"{'method':22s} {'bias':>7s} {'RMSE':>7s} {'max |e|':>8s}")
    for method, options in variants:
        e = np.array([200 * fit_circle(xy, method, seed=0, **options).radius_m - dbh
                      for _, xy, dbh in data])
        name = method + (f" ({options['variant']})" if options else "")
        print(f"{name:22s} {e.mean():7.2f} {np.sqrt(np.mean(e**2)):7.2f} {np.abs(e).max():8.2f}")
    spread = [("hyper_rlts", {}), ("hyper_rlts", {"reweight": False}),
              ("hyper_rlts", {"shortlist": None}),
              ("hyper_rlts", {"shortlist": None, "reweight": False}), ("rht", {})]
    for method, options in spread:
        rmse = [np.sqrt(np.mean([
            (200 * fit_circle(xy, method, seed=s, **options).radius_m - dbh) ** 2
            for _, xy, dbh in data])) for s in range(n_seeds)]
        name = method + "".join(f" {k}={v}" for k, v in options.items())
        print(f"{name}: RMSE over seeds 0-{n_seeds - 1}: median {np.median(rmse):.3f}, "
              f"mean {np.mean(rmse):.3f}, min {min(rmse):.2f}, max {max(rmse):.2f} cm")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30, help="passes over the 10 sections")
    parser.add_argument("--seeds", type=int, default=20, help="seeds for the seed spread")
    parser.add_argument("--no-accuracy", action="store_true")
    parser.add_argument("--peer", default=None,
                        help="python of an env with dendromatics (e.g. /tmp/venv-peer/bin/python)")
    args = parser.parse_args(argv)
    blas = {k: os.environ.get(k) for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")}
    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, macif {macif.__version__}, "
          f"{os.cpu_count()} cpus, {blas}")
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        pass
    else:
        for pool in threadpool_info():
            print(f"  {pool.get('internal_api')} {pool.get('version')} "
                  f"core={pool.get('architecture')} threads={pool.get('num_threads')}")
    speed(args.repeats, args.peer)
    if not args.no_accuracy:
        accuracy(args.seeds)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

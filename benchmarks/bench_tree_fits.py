"""The plot's stem fits alone: CPU of :func:`macif.pipeline.measure_tree` over every tree of the
30 x 30 m synthetic TLS plot of ``bench_plot.py``, this checkout against a baseline commit.

Run: ``PYTHONPATH=src python benchmarks/bench_tree_fits.py [--baseline REF] [--rounds N]
[--plot PLOT.laz]``

The plot's trees are found once (:func:`macif.process_plot` with a map that keeps the tasks) and
their tasks pickled to a temporary folder; the baseline commit (default ``db2cb14``) is exported
there with ``git archive``. Then the two take turns ``--rounds`` times (3), each a fresh process
that loads the compiled kernels on one tree and times all trees serially (``time.process_time``
and wall). Prints each run with the load average, the medians and their ratio, and whether the
two give the same results (every tree's DBH and section table, all digits).
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
PLOT = Path(tempfile.gettempdir()) / "macif_bench_plot" / "plot_tls_seed0_9dcd4e6b.laz"

#: What each timed process runs: argv = tasks.pkl, results.txt.
CHILD = """
import pickle, sys, time
from macif.pipeline import measure_tree
tasks = pickle.load(open(sys.argv[1], "rb"))
measure_tree(*tasks[0])  # compiled kernels loaded before timing
cpu, wall = time.process_time(), time.perf_counter()
results = [measure_tree(*t) for t in tasks]
cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
with open(sys.argv[2], "w") as out:
    for t, r in zip(tasks, results):
        out.write(f"tree {t[2]} {r.dbh_m!r} {r.dbh_status}\\n")
        out.write(r.sections.to_csv(float_format="{!r}") if len(r.sections) else "none\\n")
print(cpu, wall)
"""


def collect_tasks(plot: Path, path: Path) -> int:
    """Pickle the plot's per-tree tasks (the arguments of ``measure_tree``) to ``path``."""
    import macif

    tasks: list[tuple[object, ...]] = []

    def keep(function, arguments):  # a tree map that fits nothing
        tasks.extend(arguments)
        return [ValueError("not fitted")] * len(arguments)

    macif.process_plot(plot, tree_map=keep)
    path.write_bytes(pickle.dumps(tasks))
    return len(tasks)


def timed(src: Path, tasks: Path, results: Path) -> tuple[float, float, float]:
    """CPU and wall seconds of one child process with ``src`` on its path, and the load."""
    env = dict(os.environ, PYTHONPATH=str(src))
    for name in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        env.pop(name, None)
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(tasks), str(results)],
        env=env, check=True, capture_output=True, text=True,
    )  # fmt: skip
    cpu, wall = (float(v) for v in out.stdout.split())
    return cpu, wall, os.getloadavg()[0]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="db2cb14", help="git commit to compare with")
    parser.add_argument("--rounds", type=int, default=3, help="turns of each (default 3)")
    parser.add_argument("--plot", type=Path, default=PLOT, help="the plot (bench_plot.py's TLS)")
    args = parser.parse_args()
    if not args.plot.exists():
        sys.exit(f"{args.plot} not found: `python benchmarks/bench_plot.py` builds it")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        tasks = folder / "tasks.pkl"
        print(f"{collect_tasks(args.plot, tasks)} trees of {args.plot.name}")
        base = folder / "baseline"
        base.mkdir()
        archive = subprocess.run(
            ["git", "-C", str(HERE.parent), "archive", args.baseline, "src"],
            check=True, capture_output=True,
        ).stdout  # fmt: skip
        subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
        sources = {args.baseline: base / "src", "this checkout": HERE.parent / "src"}
        runs: dict[str, list[tuple[float, float, float]]] = {name: [] for name in sources}
        for src in sources.values():  # the first run of each compiles its kernel cache
            timed(src, tasks, folder / "warm.txt")
        for r in range(args.rounds):
            for name, src in sources.items():
                runs[name].append(timed(src, tasks, folder / f"{name}.txt"))
                cpu, wall, load = runs[name][-1]
                print(f"round {r + 1} {name:14s} cpu {cpu:6.2f} s  wall {wall:6.2f} s  load {load:.2f}")
        cpu_median = {name: float(np.median([c for c, _, _ in v])) for name, v in runs.items()}
        wall_median = {name: float(np.median([w for _, w, _ in v])) for name, v in runs.items()}
        old, new = cpu_median[args.baseline], cpu_median["this checkout"]
        for name in sources:
            print(f"median {name:14s} cpu {cpu_median[name]:6.2f} s  wall {wall_median[name]:6.2f} s")
        print(f"CPU this checkout / {args.baseline}: {new / old:.2f} ({100 * (1 - new / old):.0f} % less)")
        same = (folder / f"{args.baseline}.txt").read_text() == (folder / "this checkout.txt").read_text()
        print(f"same DBH and sections, all digits: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()

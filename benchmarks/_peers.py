"""Shared helpers of the benchmarks: run a child process with wall time and peak memory, run 3DFin.

3DFin (GPL-3) is a comparison peer only; it lives in its own environment (``/tmp/venv-peer``)
and is run as a subprocess, never imported.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

#: Default 3DFin executable and its shipped parameter file (its documented defaults).
THREEDFIN_EXE = "/tmp/venv-peer/bin/3DFin"
THREEDFIN_DEFAULT_INI = "/tmp/venv-peer/lib/python3.11/site-packages/three_d_fin/3DFinconfig.ini"


def compile_macif_bytecode() -> None:
    """Write the bytecode of the imported macif package, as ``pip install .`` does on install.

    An editable install under ``PYTHONDONTWRITEBYTECODE`` (the development machine sets it)
    has none, so every ``macif`` process, and each of its workers, would compile macif's
    modules from source again: a cost no installed macif, and no installed peer, pays.
    """
    import compileall

    import macif

    compileall.compile_dir(Path(macif.__file__).parent, quiet=1)


def run_measured(cmd: list[str], *, poll_s: float = 0.05, **popen: Any) -> dict[str, Any]:
    """Run ``cmd`` to completion; wall time (perf_counter) and peak memory of its process tree.

    ``peak_tree_mib`` is the largest sum of RSS over the child and all its descendants seen while
    polling with psutil (pages shared between forked workers are counted once per process);
    ``maxrss_mib`` is the kernel's ``ru_maxrss`` from ``wait4`` (the largest single process among
    the child and the descendants it waited for); ``cpu_s`` is its user + system CPU time, of
    the child and the descendants it waited for (pool workers joined at exit), from the same
    ``wait4``. stdout/stderr are captured as text.
    """
    import psutil

    load_before = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)
    # drain the pipes in threads so a chatty child never blocks
    chunks: dict[str, list[str]] = {"out": [], "err": []}

    def drain(stream: Any, key: str) -> None:
        for line in stream:
            chunks[key].append(line)

    threads = [
        threading.Thread(target=drain, args=(proc.stdout, "out"), daemon=True),
        threading.Thread(target=drain, args=(proc.stderr, "err"), daemon=True),
    ]
    for t in threads:
        t.start()
    root = psutil.Process(proc.pid)
    peak = 0
    while True:
        pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
        if pid:
            break
        try:
            procs = [root, *root.children(recursive=True)]
        except psutil.Error:
            procs = []
        rss = 0
        for p in procs:
            with contextlib.suppress(psutil.Error):
                rss += p.memory_info().rss
        peak = max(peak, rss)
        time.sleep(poll_s)
    seconds = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    for t in threads:
        t.join()
    return {
        "cmd": [str(c) for c in cmd],
        "returncode": proc.returncode,
        "seconds": seconds,
        "peak_tree_mib": peak / 2**20,
        "maxrss_mib": usage.ru_maxrss / 1024,
        "cpu_s": usage.ru_utime + usage.ru_stime,
        "load_before": load_before,
        "load_after": os.getloadavg()[0],
        "stdout": "".join(chunks["out"]),
        "stderr": "".join(chunks["err"]),
    }


def first_error_line(run: dict[str, Any]) -> str:
    """The first line of a failed run's error: the exception line of a traceback, else stderr."""
    lines = [ln for ln in run["stderr"].splitlines() if ln.strip()]
    if not lines:
        lines = [ln for ln in run["stdout"].splitlines() if ln.strip()]
    for ln in reversed(lines):
        if not ln.startswith((" ", "\t")) and ("Error" in ln or "Exception" in ln):
            return ln.strip()
    return lines[-1].strip() if lines else f"exit code {run['returncode']}"


def run_3dfin(
    las: str | Path,
    outdir: str | Path,
    *,
    executable: str = THREEDFIN_EXE,
    params: str | Path | None = None,
    export_txt: bool = True,
) -> dict[str, Any]:
    """``3DFin cli LAS OUTDIR PARAMS --normalize [--export_txt]``, measured with :func:`run_measured`.

    ``params`` defaults to 3DFin's shipped ``3DFinconfig.ini`` when it exists; otherwise a file
    with an empty ``[basic]`` section is written into ``outdir`` (3DFin's built-in defaults,
    which differ from the shipped file only in ``minimum_diameter``, 0.09 vs 0.06 m).
    ``--normalize`` is the one departure from the defaults needed on a non-normalised cloud.
    """
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    if params is None:
        if Path(THREEDFIN_DEFAULT_INI).exists():
            params = THREEDFIN_DEFAULT_INI
        else:
            params = outdir.parent / f"{outdir.name}_params.ini"
            Path(params).write_text("[basic]\n")
    cmd = [executable, "cli", str(las), str(outdir), str(params), "--normalize"]
    if export_txt:
        cmd.append("--export_txt")
    run = run_measured(cmd)
    run["params"] = str(params)
    return run


def read_3dfin_trees(outdir: str | Path) -> np.ndarray | None:
    """3DFin's ``*_dbh_and_heights.txt`` (``--export_txt``): columns TH, DBH, X, Y per tree, metres.

    3DFin writes DBH = 0 when its own checks at breast height fail (the tree is then located from
    its axis); only DBH > 0 is a DBH 3DFin reports as reliable. ``None`` when the file is absent.
    """
    found = sorted(Path(outdir).glob("*_dbh_and_heights.txt"))
    if not found:
        return None
    return np.loadtxt(found[0], ndmin=2).reshape(-1, 4)

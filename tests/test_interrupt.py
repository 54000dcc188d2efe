"""Stopped runs: Ctrl-C gives one line and exit 130 with no process left, workers die with their
parent even on SIGKILL, and an input stopped while being written is marked and redone."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import macif
import macif.outputs
from macif.batch import INCOMPLETE_MARKER, BatchInterrupted, run_batch
from macif.pipeline import PlotConfig

linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")


@pytest.fixture(autouse=True)
def _ctrl_c_raises():
    """Ctrl-C raises in these tests, as in a terminal: a test run started as a background job
    of a script (``pytest &``) inherits SIGINT ignored, which macif rightly leaves ignored."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


#: Runs ``macif`` (argv[2:]) with the plot's processing replaced by two 60 s tasks in the
#: workers; writes the workers' pids to argv[1] once they are busy. The kernels are compiled
#: first, so a fresh install's one-off compile (its own lines, tens of seconds in the workers
#: when the cache is partial) is not what the test times. Ctrl-C raises as in a terminal,
#: whatever SIGINT disposition the test run inherited (``nohup ... &`` leaves it ignored).
_BUSY_WORKERS = """
import json, pathlib, signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)  # as a terminal's foreground job
import macif.pipeline
started = pathlib.Path(sys.argv[1])
def busy(path, *, tree_map, **kwargs):
    futures = [tree_map.submit(time.sleep, 60) for _ in range(2)]
    time.sleep(0.5)
    started.write_text(json.dumps([p.pid for p in tree_map._pool._processes.values()]))
    [f.result() for f in futures]
macif.pipeline.process_plot = busy
from macif.batch import warm_up_plot  # after the patch: batch takes process_plot at import
warm_up_plot(macif.pipeline.PlotConfig())  # every kernel compiled and cached before the run
from macif.cli import main
main(sys.argv[2:])
"""

#: Starts two workers (and the resource tracker), writes their pids to argv[1], then waits.
_POOL_THEN_WAIT = """
import json, pathlib, sys, time
from multiprocessing import resource_tracker
from macif.parallel import ProcessMap
pool = ProcessMap(2)
pool.start()
pids = [p.pid for p in pool._pool._processes.values()] + [resource_tracker._resource_tracker._pid]
pathlib.Path(sys.argv[1]).write_text(json.dumps(pids))
time.sleep(60)
"""


def _python(script: str, *args: str) -> subprocess.Popen[str]:
    src = str(Path(macif.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([src, os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen(
        [sys.executable, "-c", script, *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, as a terminal's foreground job
    )


def _wait_for(path: Path, process: subprocess.Popen[str], timeout_s: float = 60.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"never started: {process.communicate()}")
        time.sleep(0.05)
    return json.loads(path.read_text())


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _gone(pids: list[int], timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while any(map(_alive, pids)):
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def _stop_busy_run(small_plot: Path, tmp_path: Path, stop) -> None:
    """Start ``macif run`` with two busy workers, ``stop(process)`` it, and check that it ends
    with the one Ctrl-C line, exit 130, its workers gone."""
    started = tmp_path / "started"
    process = _python(
        _BUSY_WORKERS, str(started), "run", str(small_plot), "-o", str(tmp_path / "o"), "--workers", "2"
    )
    workers = _wait_for(started, process)
    stop(process)
    try:
        _, err = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 130
    assert err.splitlines() == ["macif: interrupted; 0 of 1 inputs done"]
    assert _gone(workers), "workers left running"


@linux_only
def test_ctrl_c_is_one_line_exit_130_and_stops_the_workers(small_plot, tmp_path):
    # what Ctrl-C in a terminal does: SIGINT to the whole process group
    _stop_busy_run(small_plot, tmp_path, lambda process: os.killpg(process.pid, signal.SIGINT))


@linux_only
def test_sigterm_stops_a_run_as_ctrl_c_does(small_plot, tmp_path):
    """A batch system's stop (SIGTERM, e.g. a job's time limit; `kill`) ends ``macif run`` as
    Ctrl-C does."""
    _stop_busy_run(small_plot, tmp_path, lambda process: process.send_signal(signal.SIGTERM))


@linux_only
def test_workers_and_the_resource_tracker_die_with_a_killed_parent(tmp_path):
    started = tmp_path / "started"
    process = _python(_POOL_THEN_WAIT, str(started))
    pids = _wait_for(started, process)
    assert len(pids) == 3 and all(map(_alive, pids))
    process.kill()  # SIGKILL: no cleanup of its own
    process.communicate(timeout=30)
    assert _gone(pids), [pid for pid in pids if _alive(pid)]


def test_an_input_stopped_while_written_is_marked_and_redone(small_plot, tmp_path, monkeypatch):
    inputs = [tmp_path / "a.laz", tmp_path / "b.laz"]
    for path in inputs:
        shutil.copy(small_plot, path)
    out = tmp_path / "out"
    config = PlotConfig(method="lsq")
    run_batch(inputs[1:], out / "b", config=config, figures=False)  # b complete, from before
    real = macif.outputs.write_cloud  # the tree cloud (written in a thread) and the circles

    def ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(macif.outputs, "write_cloud", ctrl_c)
    with pytest.raises(BatchInterrupted) as stopped:
        run_batch(inputs, out, config=config, figures=False)
    assert str(stopped.value) == "interrupted; 0 of 2 inputs done"
    assert (out / "a" / "trees.csv").exists() and not (out / "a" / "run.json").exists()
    assert (out / "a" / INCOMPLETE_MARKER).exists()

    monkeypatch.setattr(macif.outputs, "write_cloud", real)
    with pytest.raises(BatchInterrupted):  # b redone with --force, stopped: its old record goes
        monkeypatch.setattr(macif.outputs, "write_cloud", ctrl_c)
        run_batch(inputs[1:], out / "b", config=config, figures=False, force=True)
    monkeypatch.setattr(macif.outputs, "write_cloud", real)
    assert not (out / "b" / "run.json").exists()

    again = run_batch(inputs, out, config=config, figures=False)
    assert [i.status for i in again.inputs] == ["done", "done"]
    for name in ("a", "b"):
        assert (out / name / "run.json").exists() and not (out / name / INCOMPLETE_MARKER).exists()
    assert [i.status for i in run_batch(inputs, out, config=config).inputs] == ["skipped"] * 2


def _ctrl_c_turned_into(error: type[Exception], message: str):
    """A stand-in for compiled code that gets a Ctrl-C in a Python callback and reports it as an
    error of its own (lazrs: ``LazrsError('Failed to call write')``; numba: ``SystemError``)."""

    def call(*args, **kwargs):
        try:
            signal.raise_signal(signal.SIGINT)  # the handler runs here, as in the callback
        except KeyboardInterrupt:
            raise error(message) from None  # what the library does: the interrupt is gone

    return call


def test_a_ctrl_c_that_the_laz_writer_turns_into_its_error_stops_the_batch(
    small_plot, tmp_path, monkeypatch
):
    inputs = [tmp_path / "a.laz", tmp_path / "b.laz"]
    for path in inputs:
        shutil.copy(small_plot, path)
    import threading

    real, lost = macif.outputs.write_cloud, _ctrl_c_turned_into(RuntimeError, "Failed to call write")

    def writer(*args, **kwargs):  # the circles, in the main thread (the tree cloud has its own)
        main = threading.current_thread() is threading.main_thread()
        return (lost if main else real)(*args, **kwargs)

    monkeypatch.setattr(macif.outputs, "write_cloud", writer)
    with pytest.raises(BatchInterrupted) as stopped:
        run_batch(inputs, tmp_path / "out", config=PlotConfig(method="lsq"), figures=False)
    assert str(stopped.value) == "interrupted; 0 of 2 inputs done"  # not "a failed", then b
    assert not (tmp_path / "out" / "b").exists()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back


def test_a_ctrl_c_that_numba_turns_into_an_error_is_not_a_failed_tree(monkeypatch):
    import macif.pipeline
    from macif._interrupts import interrupted, noticing_interrupts

    monkeypatch.setattr(
        macif.pipeline, "measure_tree", _ctrl_c_turned_into(SystemError, "returned a result with an exception set")
    )
    with pytest.raises(KeyboardInterrupt), noticing_interrupts():
        macif.pipeline.safe_measure_tree(None, None, 7)
    assert interrupted()

    def bad_tree(*args):
        raise SystemError("a real failure")

    monkeypatch.setattr(macif.pipeline, "measure_tree", bad_tree)
    with noticing_interrupts():  # a new block starts with a clear record
        failed = macif.pipeline.safe_measure_tree(None, None, 7)
    assert isinstance(failed, SystemError) and not interrupted()  # still a failed tree


def test_an_ignored_ctrl_c_stays_ignored():
    from macif._interrupts import noticing_interrupts

    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # a script's background job
    try:
        with noticing_interrupts():
            assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
            signal.raise_signal(signal.SIGINT)  # nothing happens
    finally:
        signal.signal(signal.SIGINT, previous)


def test_the_library_leaves_sigterm_alone():
    from macif._interrupts import noticing_interrupts

    with noticing_interrupts():
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    with noticing_interrupts(sigterm=True):
        assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_ctrl_c_during_the_threaded_kd_tree_query_waits_for_it(monkeypatch):
    # scipy's cKDTree.query(workers=2) joins its threads in Python: a Ctrl-C there freed the
    # arrays its threads still wrote (a segfault under SIGTERM during the stem detection)
    import scipy.spatial

    from macif.segmentation.stems import _verticality

    finished = []

    class Tree(scipy.spatial.cKDTree):
        def query(self, *args, **kwargs):
            signal.raise_signal(signal.SIGINT)  # Ctrl-C while the query's threads would run
            result = super().query(*args, **kwargs)
            finished.append(kwargs.get("workers"))
            return result

    monkeypatch.setattr(scipy.spatial, "cKDTree", Tree)
    points = np.random.default_rng(0).uniform(0.0, 1.0, (500, 3))
    with pytest.raises(KeyboardInterrupt):
        _verticality(points, 0.2)
    assert len(finished) == 1  # the query returned before the interrupt was raised
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back

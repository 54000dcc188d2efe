"""The one map over work units: serial, local processes and a real Dask cluster agree."""

from __future__ import annotations

import os
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from macif.errors import InvalidInputError
from macif.parallel import DaskMap, ProcessMap, make_map, peak_memory_mb, serial_map
from macif.pipeline import PlotConfig, process_plot
from macif.tiles import process_tiled


def _draw(seed: int, n: int) -> float:
    return float(np.random.default_rng(seed).normal(size=n).sum())


TASKS = [(seed, 1000) for seed in range(7)]


def test_process_map_keeps_task_order_and_matches_serial():
    calls = []
    mapper = ProcessMap(2, progress=lambda done, total: calls.append((done, total)))
    assert mapper(_draw, TASKS) == serial_map(_draw, TASKS)
    assert calls[-1] == (7, 7)


def _mark_warm(folder: str) -> None:
    Path(folder, str(os.getpid())).touch()


def _fail_warm() -> None:
    raise RuntimeError("warm-up failed")


def _pid(_: int) -> int:
    return os.getpid()


def _pid_of_task(values: np.ndarray, size: int) -> int:
    time.sleep(0.2 if size > 100 else 0.0)  # the worker is busy while the caller runs the rest
    return os.getpid()


def _wait_for(condition, seconds=60.0):
    deadline = time.monotonic() + seconds
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.01)
    return condition()


def test_started_pool_warms_each_worker_once_and_serves_every_map(tmp_path):
    mapper = ProcessMap(2, warm_up=partial(_mark_warm, str(tmp_path)))
    with mapper:
        # every worker starts and warms up before any map (in the background: no wait here)
        assert _wait_for(lambda: len(list(tmp_path.iterdir())) == 2)
        mapper.start()  # nested, as process_plot does with a map it is given
        pids = mapper(_pid, [(i,) for i in range(6)])
        mapper.close()  # the outer start keeps the workers
        pids += [*mapper(_pid, [(0,)]), mapper.submit(os.getpid).result()]
    warmed = {int(p.name) for p in tmp_path.iterdir()}
    assert len(warmed) == 2 and set(pids) <= warmed
    assert mapper.worker_peak_memory_mb is not None and mapper.worker_peak_memory_mb > 10
    with pytest.raises(RuntimeError, match="started"):
        mapper.submit(os.getpid)  # closed
    assert mapper(_draw, TASKS) == serial_map(_draw, TASKS)  # a pool of its own



def _thread_niceness() -> int:
    import threading

    return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())


def _record_niceness(folder: str) -> None:
    staged = Path(folder, f"{os.getpid()}.tmp")
    staged.write_text(str(_thread_niceness()))
    os.replace(staged, Path(folder, "warm_up"))  # whole when it appears


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="threads have a niceness on Linux")
def test_the_worker_warm_up_yields_the_cores_but_the_tasks_do_not(tmp_path):
    """The warm-up thread runs niced by BACKGROUND_NICENESS (the caller's work before the first
    map is what the run waits for); the worker's tasks run at the worker's own priority."""
    from macif.parallel import BACKGROUND_NICENESS

    with ProcessMap(2, warm_up=partial(_record_niceness, str(tmp_path))) as mapper:
        assert _wait_for(lambda: (tmp_path / "warm_up").exists())
        task = mapper.submit(_thread_niceness).result()
    assert task == os.getpriority(os.PRIO_PROCESS, 0)  # as this process
    assert int((tmp_path / "warm_up").read_text()) == min(task + BACKGROUND_NICENESS, 19)

def test_warm_up_once_runs_in_one_worker_only(tmp_path):
    (tmp_path / "all").mkdir()
    (tmp_path / "once").mkdir()
    mapper = ProcessMap(
        2,
        warm_up=partial(_mark_warm, str(tmp_path / "all")),
        warm_up_once=partial(_mark_warm, str(tmp_path / "once")),
    )
    with mapper:
        assert _wait_for(lambda: len(list((tmp_path / "all").iterdir())) == 2)
        assert _wait_for(lambda: len(list((tmp_path / "once").iterdir())) == 1)
    assert len(list((tmp_path / "once").iterdir())) == 1


def test_a_caller_that_works_takes_the_small_tasks_and_gets_the_same_results():
    tasks = [(np.ones(size), size) for size in (5000, 4000, 3000, 20, 10, 1)]
    with ProcessMap(2, caller_works=True) as mapper:
        pids = mapper(_pid_of_task, tasks)
    assert len(set(pids) - {os.getpid()}) == 1  # one process fewer: the caller is a worker
    assert pids[-1] == os.getpid() and pids[0] != os.getpid()  # the smallest here, the largest there
    with ProcessMap(2, caller_works=True) as mapper:
        assert mapper(_draw, TASKS) == serial_map(_draw, TASKS)


def test_closing_does_not_wait_for_a_warm_up():
    mapper = ProcessMap(2, warm_up=partial(time.sleep, 60))
    start = time.monotonic()
    with mapper:
        assert mapper(_pid, [(0,), (1,)])
    assert time.monotonic() - start < 30


def test_a_failing_warm_up_does_not_break_the_pool():
    mapper = ProcessMap(2, warm_up=_fail_warm)
    mapper.start()
    try:
        assert mapper(_draw, TASKS) == serial_map(_draw, TASKS)
    finally:
        mapper.close()


def test_one_worker_maps_in_this_process():
    mapper = ProcessMap(1, warm_up=_fail_warm)
    mapper.start()
    assert mapper(_pid, [(0,), (1,)]) == [os.getpid()] * 2
    mapper.close()


def test_make_map_rejects_zero_workers():
    with pytest.raises(InvalidInputError):
        make_map(workers=0)


def test_peak_memory_is_positive():
    assert peak_memory_mb() > 10


def _same(a, b):
    assert a.columns == b.columns
    for name in a.columns:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        if x.dtype.kind == "f":
            np.testing.assert_array_equal(x, y, err_msg=name)
        else:
            assert x.tolist() == y.tolist(), name


@pytest.fixture(scope="module")
def serial_result(small_plot):
    return process_plot(small_plot, config=PlotConfig(method="macif", seed=7))


def test_two_workers_give_the_same_table_as_one(small_plot, serial_result):
    two = process_plot(
        small_plot, config=PlotConfig(method="macif", seed=7), tree_map=ProcessMap(2)
    )
    assert len(two.trees) == 4
    np.testing.assert_array_equal(two.tree_id, serial_result.tree_id)  # stems found in a worker
    _same(serial_result.trees, two.trees)
    _same(serial_result.sections, two.sections)


def test_no_stems_found_by_a_worker_is_the_same_error_as_here():
    """The stem detection runs in a started pool's worker: its NoTreesFoundError, with the
    measured numbers, reaches the caller as it would from this process."""
    from macif.cloud import PointCloud
    from macif.errors import NoTreesFoundError
    from macif.simulate import LABEL_GROUND, simulate_plot

    plot = simulate_plot(rng=3, size_m=(10, 10), n_trees=3, preset="tls")
    labels = np.asarray(plot.cloud.attributes["sim_label"])
    cloud = PointCloud.from_xyz(plot.cloud.xyz[np.isin(labels, [LABEL_GROUND, 2])])
    messages = []
    for tree_map in (None, ProcessMap(2)):
        with pytest.raises(NoTreesFoundError) as info:
            process_plot(cloud, tree_map=tree_map)
        messages.append(str(info.value))
    assert "points 0.7-2.7 m above ground" in messages[0] and messages[1] == messages[0]


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=":0",
        memory_limit="2GiB",
        silence_logs=40,
    ) as cl:
        yield cl


def test_dask_cluster_gives_the_same_trees_as_local(small_plot, serial_result, cluster):
    dask_run = process_plot(
        small_plot,
        config=PlotConfig(method="macif", seed=7),
        tree_map=DaskMap(cluster.scheduler_address),
    )
    _same(serial_result.trees, dask_run.trees)
    _same(serial_result.sections, dask_run.sections)


def test_tiles_on_dask_match_local_tiles(small_plot, cluster):
    config = PlotConfig(method="lsq")
    local = process_tiled(small_plot, tile_size_m=8.0, buffer_m=4.0, config=config, workers=2)
    dask_run = process_tiled(
        small_plot,
        tile_size_m=8.0,
        buffer_m=4.0,
        config=config,
        scheduler=cluster.scheduler_address,
    )
    assert len(local.tiles) == 2 and len(local.trees) == 4
    _same(local.trees, dask_run.trees)
    _same(local.sections, dask_run.sections)


def test_a_batch_connects_to_its_scheduler_once_for_every_input(small_plot, tmp_path, cluster, monkeypatch):
    import shutil

    import macif.parallel
    from macif.batch import run_batch

    inputs = [tmp_path / "a.laz", tmp_path / "b.laz"]
    for path in inputs:
        shutil.copy(small_plot, path)
    real, clients = macif.parallel._dask_client_class(), []

    def counted(*args, **kwargs):
        clients.append(real(*args, **kwargs))
        return clients[-1]

    monkeypatch.setattr(macif.parallel, "_dask_client_class", lambda: counted)
    done = run_batch(inputs, tmp_path / "out", config=PlotConfig(method="lsq"), figures=False,
                     scheduler=cluster.scheduler_address)  # fmt: skip
    assert [i.status for i in done.inputs] == ["done", "done"]
    assert len(clients) == 1 and clients[0].status == "closed"


@pytest.mark.parametrize("address", ["no-port", "tcp://127.0.0.1:1"])
def test_an_unreachable_scheduler_is_one_error_before_any_work(small_plot, tmp_path, address):
    dask = pytest.importorskip("dask")
    pytest.importorskip("dask.distributed")
    from macif.batch import run_batch

    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}), pytest.raises(
        InvalidInputError, match="cannot reach the Dask scheduler at"
    ):
        run_batch([small_plot], tmp_path / "out", scheduler=address)
    assert not (tmp_path / "out").exists()


def test_the_callers_warm_up_runs_once_in_the_calling_thread_when_asked_or_at_the_first_map():
    """Not in start (the caller may hand a worker a task first, and warm up meanwhile): on the
    caller's own thread (not beside its work), once; a Ctrl-C there ends the workers."""
    import threading

    seen = []
    with ProcessMap(
        2, caller_works=True, caller_warm_up=lambda: seen.append(threading.get_ident())
    ) as mapper:
        assert seen == [] and mapper.running
        mapper.warm_up_caller()
        mapper.warm_up_caller()
        assert mapper(_pid, [(0,), (1,)])
        assert seen == [threading.get_ident()]
    assert not mapper.running
    with ProcessMap(2, caller_works=True, caller_warm_up=lambda: seen.append(0)) as mapper:
        mapper(_pid, [(0,), (1,)])  # the first map warms the caller up
        assert seen[-1] == 0

    def interrupted_warm_up():
        raise KeyboardInterrupt

    mapper = ProcessMap(2, caller_works=True, caller_warm_up=interrupted_warm_up)
    mapper.start()
    with pytest.raises(KeyboardInterrupt):
        mapper.warm_up_caller()
    assert mapper._pool is None


def test_a_ctrl_c_during_the_callers_warm_up_is_held_until_it_returns():
    """Raised inside numba's kernel loading, a KeyboardInterrupt could be swallowed (and the
    run go on): it comes once the warm-up is done, and the workers stop."""
    import signal

    steps = []

    def warm_up():
        signal.raise_signal(signal.SIGINT)
        steps.append("finished")

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        mapper = ProcessMap(2, caller_works=True, caller_warm_up=warm_up)
        mapper.start()
        with pytest.raises(KeyboardInterrupt):
            mapper.warm_up_caller()
    finally:
        signal.signal(signal.SIGINT, previous)
    assert steps == ["finished"] and not mapper.running


def _once_seen_after(folders: tuple[str, str], pause_s: float) -> bool:
    """A first task: waits for the worker's warm-up, a little more, then says whether the
    once-warm-up has run meanwhile."""
    assert _wait_for(lambda: any(Path(folders[0]).iterdir()))
    time.sleep(pause_s)
    return any(Path(folders[1]).iterdir())


@pytest.mark.parametrize("after_first_task", [True, False])
def test_warm_up_once_can_wait_for_the_workers_first_task(tmp_path, after_first_task):
    """With ``once_after_first_task`` the worker's first task (e.g. the stem detection) runs
    before the once-warm-up (e.g. matplotlib), which then follows it; without, beside it."""
    folders = (str(tmp_path / "all"), str(tmp_path / "once"))
    for folder in folders:
        Path(folder).mkdir()
    mapper = ProcessMap(
        2,
        warm_up=partial(_mark_warm, folders[0]),
        warm_up_once=partial(_mark_warm, folders[1]),
        once_after_first_task=after_first_task,
    )
    with mapper:
        seen = mapper.submit(_once_seen_after, folders, 0.5).result()
        assert seen is not after_first_task
        assert _wait_for(lambda: len(list(Path(folders[1]).iterdir())) == 1)

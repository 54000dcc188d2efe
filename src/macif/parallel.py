"""One map over work units (trees, tiles, files): a loop, local processes, or a Dask cluster.

Every unit's randomness comes from its own seed (see :func:`macif.pipeline.tree_seed`), so the
results are identical, seed for seed, whichever way the map runs.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from typing import Any

from ._interrupts import interrupted, interrupts_deferred
from .errors import InvalidInputError, MissingDependencyError

logger = logging.getLogger(__name__)

TaskMap = Callable[[Callable[..., Any], Sequence[tuple[Any, ...]]], list[Any]]


def serial_map(function: Callable[..., Any], tasks: Sequence[tuple[Any, ...]]) -> list[Any]:
    """Run ``function(*task)`` for every task in this process."""
    return [function(*task) for task in tasks]


def usable_cores() -> int:
    """The CPU cores this process may run on: its affinity where the system has one (a batch
    job's allocation, e.g. 4 cores of a 64-core node), else the machine's count."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else os.cpu_count() or 1


def cpu_threads() -> int:
    """Threads this process may run numeric work on: ``OMP_NUM_THREADS`` when set (1 in macif's
    pool workers, whose pool already uses every core), else :func:`usable_cores`."""
    value = os.environ.get("OMP_NUM_THREADS", "")
    if value.isdigit() and int(value) > 0:
        return int(value)
    return usable_cores()


def thread_map(function: Callable[..., Any], tasks: Sequence[tuple[Any, ...]]) -> list[Any]:
    """``function(*task)`` for every task on :func:`cpu_threads` threads, results in task
    order: for work that releases the GIL (numpy on large arrays, nogil kernels). The memory
    the threads freed is handed back to the system at the end."""
    threads = min(cpu_threads(), len(tasks))
    if threads <= 1:
        return serial_map(function, tasks)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(threads, thread_name_prefix="macif") as pool:
        results = list(pool.map(lambda task: function(*task), tasks))
    release_free_memory()  # what the threads freed stays in their malloc arenas otherwise
    return results


class ProcessMap:
    """``function(*task)`` over a local pool of ``workers`` processes, results in task order.

    :meth:`start` launches the workers ahead of the first map, each running ``warm_up`` once
    (imports, compiled kernels) while the caller goes on working, and the first of them also
    ``warm_up_once`` (what only one worker will need, e.g. matplotlib for the figures); with
    ``once_after_first_task``, that worker runs it only once its first task is done (a task the
    caller hands it ahead of the maps, e.g. the plot's stem detection, is not slowed by it).
    With ``caller_works``, the calling process is one of the ``workers``: the pool has one
    process fewer, and during a map the caller takes back the smallest tasks no worker has
    started and runs them itself (it would only wait otherwise). It then also runs
    ``caller_warm_up`` (default ``warm_up``) once, so its own first task does not pay for the
    imports and kernels either: in its own thread, not in one beside its work (such a thread
    shared the interpreter lock with the caller's reading and ground filter, and a 30 m TLS
    plot's run took 0.23-0.26 s longer and 0.6 s more CPU that way), at the first map or
    earlier when the caller calls :meth:`warm_up_caller`, e.g. while a worker runs a task it
    :meth:`submit`-ted. Starts nest: the last matching :meth:`close` shuts the workers down, so
    a caller can keep them past a map that starts and closes them itself, and submit more work.
    Without ``start``, each map uses a pool of its own.

    Attributes
    ----------
    worker_peak_memory_mb : float or None
        The largest peak memory a worker reported with a mapped task, MiB.
    """

    def __init__(
        self,
        workers: int,
        *,
        progress: Callable[[int, int], None] | None = None,
        warm_up: Callable[[], None] | None = None,
        warm_up_once: Callable[[], None] | None = None,
        once_after_first_task: bool = False,
        caller_works: bool = False,
        caller_warm_up: Callable[[], None] | None = None,
    ) -> None:
        if workers < 1:
            raise InvalidInputError(f"workers must be at least 1, got {workers}")
        self.workers = workers
        self.caller_works = caller_works
        self.progress = progress
        self.warm_up = warm_up
        self.warm_up_once = warm_up_once
        self.once_after_first_task = once_after_first_task
        self.caller_warm_up = caller_warm_up or warm_up
        self.worker_peak_memory_mb: float | None = None
        self._pool: ProcessPoolExecutor | None = None
        self._starts = 0
        self._caller_warm = False

    @property
    def running(self) -> bool:
        """Whether started workers are up (never with one worker): :meth:`submit` works."""
        return self._pool is not None

    def start(self) -> None:
        """Launch the worker processes, unless started already (no-op with one worker)."""
        self._starts += 1
        if self._pool is None and self.workers > 1:
            self._pool = self._new_pool()
            self._caller_warm = False

    def warm_up_caller(self) -> None:
        """Run ``caller_warm_up`` in this thread, once per start, if the caller works and the
        workers are up (else nothing); a Ctrl-C there stops the workers.

        The Ctrl-C (or SIGTERM) is held back until the warm-up returns (a fraction of a second
        with the kernels cached): raised inside llvmlite while numba loads a kernel, it was
        swallowed by an object's ``__del__``, which printed a traceback, and the run went on
        (1 of 30 SIGTERMs sent 1.0-1.9 s into ``macif run`` on the TLS benchmark plot).
        """
        if self._caller_warm or self._pool is None or not self.caller_works:
            return
        self._caller_warm = True
        if self.caller_warm_up is not None:
            try:
                with interrupts_deferred():
                    _warm_up_quietly(self.caller_warm_up)
            except BaseException:  # a Ctrl-C: no worker outlives it
                self.terminate()
                raise

    def close(self) -> None:
        """End one :meth:`start`; the last shuts the workers down (waiting for their work)."""
        self._starts = max(self._starts - 1, 0)
        if self._starts == 0 and self._pool is not None:
            pool, self._pool = self._pool, None
            pool.shutdown()

    def terminate(self) -> None:
        """Stop the workers now, their work abandoned (after Ctrl-C or an error), whatever the
        number of starts."""
        self._starts = 0
        if self._pool is not None:
            pool, self._pool = self._pool, None
            _terminate(pool)

    def __enter__(self) -> ProcessMap:
        self.start()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, *exc_info: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate()

    def submit(self, function: Callable[..., Any], *args: Any) -> Future[Any]:
        """Run ``function(*args)`` in a worker of the started pool."""
        if self._pool is None:
            raise RuntimeError("ProcessMap.submit needs started workers (two or more)")
        return self._pool.submit(_run_task, function, *args)

    def __call__(self, function: Callable[..., Any], tasks: Sequence[tuple[Any, ...]]) -> list[Any]:
        if self._pool is not None:
            return self._map(self._pool, function, tasks)
        if self.workers == 1 or len(tasks) <= 1:
            out = []
            for i, task in enumerate(tasks, 1):
                out.append(function(*task))
                if self.progress:
                    self.progress(i, len(tasks))
            return out
        pool = self._new_pool()
        try:
            results = self._map(pool, function, tasks)
        except BaseException:
            _terminate(pool)
            raise
        pool.shutdown()
        return results

    def _new_pool(self) -> ProcessPoolExecutor:
        # spawn, not fork: the parent may hold threads (OpenMP in the ground filter, Dask, BLAS)
        # whose locks a forked child would inherit held, and deadlock on
        context = multiprocessing.get_context("spawn")
        size = self.workers - 1 if self.caller_works else self.workers
        with _single_threaded_children(), _sigint_ignored_by_children():
            pool = ProcessPoolExecutor(
                max_workers=size,
                mp_context=context,
                initializer=_start_worker,
                initargs=(
                    (self.warm_up, self.warm_up_once, self.once_after_first_task),
                    context.Lock(),
                    context.Value("b", 0, lock=False),  # set by the worker that ran warm_up_once
                    os.getpid(),
                ),
            )
            for _ in range(size):  # a spawn pool starts one worker per pending task
                pool.submit(os.getpid)
        return pool

    def _map(
        self,
        pool: ProcessPoolExecutor,
        function: Callable[..., Any],
        tasks: Sequence[tuple[Any, ...]],
    ) -> list[Any]:
        results: list[Any] = [None] * len(tasks)
        # largest tasks first (by the size of their first array: a tree's points), so the
        # last worker does not start a big tree when the others are done
        order = sorted(range(len(tasks)), key=lambda i: -_task_size(tasks[i]))
        futures = {pool.submit(_with_peak_memory, function, *tasks[i]): i for i in order}
        self.warm_up_caller()
        here = self._work_here(function, tasks, futures, results) if self.caller_works else 0
        for done, future in enumerate(as_completed(futures), here + 1):
            results[futures[future]], memory_mb = future.result()
            self.worker_peak_memory_mb = max(self.worker_peak_memory_mb or 0.0, memory_mb)
            if self.progress:
                self.progress(done, len(tasks))
        return results

    def _work_here(
        self,
        function: Callable[..., Any],
        tasks: Sequence[tuple[Any, ...]],
        futures: dict[Future[Any], int],
        results: list[Any],
    ) -> int:
        """Run tasks in this process, smallest first, while the workers take the largest: each
        task no worker has started yet is taken back (cancelled) and run here, until one has
        been started. The tasks run here leave ``futures``; returns their number."""
        done = 0
        for future in reversed(list(futures)):
            if not future.cancel():
                break
            i = futures.pop(future)
            results[i] = function(*tasks[i])
            done += 1
            if self.progress:
                self.progress(done, len(tasks))
        return done


def _warm_up_quietly(warm_up: Callable[[], None]) -> None:
    """Run ``warm_up``; a failure is logged, not raised (the work it prepares for then pays for
    its imports itself, or reports the real error). A Ctrl-C raises, also when numba turned it
    into a ``SystemError``."""
    try:
        warm_up()
    except Exception as exc:
        if interrupted():
            raise KeyboardInterrupt from exc
        logger.warning("warm-up failed: %s: %s", type(exc).__name__, exc)


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Shut ``pool`` down without waiting for its work: pending tasks cancelled, workers ended.

    The pool's manager thread is then waited for: once it sees the workers gone it closes the
    pool's queues, which releases their semaphores. A process that ends at once after this (the
    CLI's ``os._exit``, e.g. after an unreadable input) would otherwise leave them to
    multiprocessing's resource tracker, which printed a warning of "5 leaked semaphore
    objects" under the run's one-line error (2 runs in 3 with a truncated LAZ).
    """
    processes = list((getattr(pool, "_processes", None) or {}).values())
    manager = getattr(pool, "_executor_manager_thread", None)
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        process.terminate()
    for process in processes:
        process.join(5)
    if manager is not None:
        manager.join(5)  # it closes the queues once it sees the workers gone


@contextlib.contextmanager
def _sigint_ignored_by_children() -> Iterator[None]:
    """Spawn workers that ignore SIGINT from their first instruction (an ignored signal stays
    ignored across ``exec``, and Python then installs no KeyboardInterrupt handler): a Ctrl-C,
    which the terminal sends to the workers too, is the parent's to handle (it stops them).

    SIGINT is blocked in this thread meanwhile and delivered when the handler is back, so this
    process keeps its Ctrl-C (unless another thread of it takes the signal in those few ms).
    Signal handlers can only change in the main thread: elsewhere the workers' initializer
    ignores SIGINT, a moment later.
    """
    if threading.current_thread() is not threading.main_thread() or not hasattr(
        signal, "pthread_sigmask"
    ):
        yield
        return
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


#: ``prctl`` option that sends the caller a signal when its parent exits (linux/prctl.h).
_PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    """Have the kernel kill this worker when the process that spawned it dies, even by SIGKILL
    (Linux; elsewhere the pool's own shutdown is all there is). Strictly, when the spawning
    *thread* ends: macif starts its pools from the thread that keeps them. The resource tracker
    then sees its last writers gone and exits too."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        logger.debug("prctl(PR_SET_PDEATHSIG) unavailable", exc_info=True)
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _start_worker(
    warm_ups: tuple[Callable[[], None] | None, Callable[[], None] | None, bool],
    turn: Any,
    once_done: Any,
    parent_pid: int,
) -> None:
    """A worker's initializer: ignore Ctrl-C (the parent stops the workers), die with the parent,
    run the pool's ``warm_up`` (and ``warm_up_once`` unless ``once_done`` says another worker
    did, after the worker's first task if the third item says so) in a daemon thread, so that a
    pool shut down early does not wait for it, niced by :data:`BACKGROUND_NICENESS` and one
    worker at a time (holding the lock ``turn``) to leave the cores to the caller; and let the
    worker skip the interpreter's teardown when it exits.

    A worker exits when the pool shuts down, its results sent; tearing down numba and
    matplotlib module by module would hold the shutdown up for most of a second.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    share_one_malloc_arena()  # before the warm-up thread
    _die_with_parent(parent_pid)
    atexit.register(os._exit, 0)
    if any(w is not None for w in warm_ups[:2]):
        threading.Thread(target=_warm_up, args=(warm_ups, turn, once_done), daemon=True).start()


#: Niceness added to threads whose work is off a run's critical path (Linux): a pool worker's
#: warm-up, which then leaves the cores to the caller's read and ground filter, and the tree
#: cloud written beside the stem fits (:class:`macif.outputs.TreeCloudWriter`), which then
#: leaves them to the fits and finishes while the figures are drawn. On the 30 m TLS plot, in
#: alternating runs of ``macif run --workers 2``: the warm-up's, medians 4.84 / 4.67 s against
#: 5.16 / 4.85 s without it; then the writer's, stem fitting 1.54-1.66 s against 1.72-2.21 s.
BACKGROUND_NICENESS = 10


def nice_this_thread(increment: int = BACKGROUND_NICENESS) -> None:
    """Lower the calling thread's scheduling priority by ``increment`` (Linux, where a thread has
    a niceness of its own; elsewhere nothing, as ``setpriority`` would renice a process)."""
    if not sys.platform.startswith("linux"):
        return
    tid = threading.get_native_id()
    with contextlib.suppress(OSError):  # e.g. a sandbox refusing setpriority
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + increment)


#: Set in a worker once it has run its first task (see ``once_after_first_task``).
_FIRST_TASK_DONE = threading.Event()


def _warm_up(
    warm_ups: tuple[Callable[[], None] | None, Callable[[], None] | None, bool],
    turn: Any,
    once_done: Any,
) -> None:
    warm_up, once, once_after_first_task = warm_ups
    nice_this_thread()
    with turn:
        if once is not None and not once_done.value:
            once_done.value = 1
        else:
            once = None
        if warm_up is not None:
            _warm_up_quietly(warm_up)
    if once is not None:
        if once_after_first_task:
            _FIRST_TASK_DONE.wait()
        with turn:
            _warm_up_quietly(once)


def _run_task(function: Callable[..., Any], *task: Any) -> Any:
    """``function(*task)`` in a worker, which then counts its first task done."""
    try:
        return function(*task)
    finally:
        _FIRST_TASK_DONE.set()


def _with_peak_memory(function: Callable[..., Any], *task: Any) -> tuple[Any, float]:
    """``function(*task)`` in a worker, and the worker's peak memory so far (MiB)."""
    return _run_task(function, *task), peak_memory_mb()


def _task_size(task: tuple[Any, ...]) -> int:
    first = task[0] if task else None
    return int(getattr(first, "size", 0))


#: Thread-count variables of the numeric libraries, set to 1 in worker processes: the pool
#: already uses every core, and nested BLAS/OpenMP threads would oversubscribe them.
_THREAD_VARIABLES = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "RAYON_NUM_THREADS",  # lazrs's parallel LAZ decompression
)


@contextlib.contextmanager
def _single_threaded_children() -> Iterator[None]:
    """Spawned workers inherit one thread per numeric library (the parent is left as it was)."""
    saved = {k: os.environ.get(k) for k in _THREAD_VARIABLES}
    os.environ.update({k: "1" for k in _THREAD_VARIABLES})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _dask_client_class() -> Any:
    """``dask.distributed.Client``, or a MissingDependencyError that says how to install it."""
    try:
        from dask.distributed import Client
    except ImportError:
        raise MissingDependencyError(
            "running on a Dask scheduler needs dask.distributed: pip install 'macif[dask]'"
        ) from None
    return Client


@contextlib.contextmanager
def connected_scheduler(scheduler: Any) -> Iterator[Any]:
    """``scheduler`` for the block as a connected ``dask.distributed.Client`` (closed after) when
    it is an address; a Client, or None, as it is.

    An address that cannot be reached (or is not one) is a one-line InvalidInputError here,
    before any work, instead of a connection timeout (30 s by default) at every input's map.
    """
    if scheduler is None or hasattr(scheduler, "submit"):
        yield scheduler
        return
    client_class = _dask_client_class()
    try:
        client = client_class(scheduler)
    except (OSError, ValueError) as exc:  # refused, timed out (an OSError), malformed
        raise InvalidInputError(
            f"cannot reach the Dask scheduler at {scheduler!r}: {exc}; start it (dask scheduler) "
            "or give its address (tcp://host:port)"
        ) from None
    try:
        yield client
    finally:
        client.close()


class DaskMap:
    """``function(*task)`` on a ``dask.distributed`` cluster at ``address``, results in task order.

    ``address`` is a scheduler address or a ``Client``. Each map connects on its own, unless
    the map is used as a context manager: then one connection serves every map inside it.
    """

    def __init__(self, address: Any, *, progress: Callable[[int, int], None] | None = None) -> None:
        self._client_factory = _dask_client_class()
        self.address = address
        self.progress = progress
        self._client: Any = None
        self._entered = 0

    def __enter__(self) -> DaskMap:
        self._entered += 1
        if self._client is None and not hasattr(self.address, "submit"):
            self._client = self._client_factory(self.address)
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._entered = max(self._entered - 1, 0)
        if self._entered == 0 and self._client is not None:
            client, self._client = self._client, None
            client.close()

    def __call__(self, function: Callable[..., Any], tasks: Sequence[tuple[Any, ...]]) -> list[Any]:
        from dask.distributed import as_completed

        if hasattr(self.address, "submit"):
            client = self.address
        else:
            client = self._client or self._client_factory(self.address)
        try:
            futures = [client.submit(function, *task, pure=False) for task in tasks]
            for done, _ in enumerate(as_completed(futures), 1):
                if self.progress:
                    self.progress(done, len(tasks))
            return client.gather(futures)
        finally:
            if client is not self.address and client is not self._client:
                client.close()


def peak_memory_mb(*, children: bool = False) -> float:
    """Peak resident memory of this process so far, MiB (``getrusage().ru_maxrss``).

    With ``children``, the largest peak of its finished child processes (pool workers) instead.
    """
    import resource
    import sys

    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    rss = resource.getrusage(who).ru_maxrss
    return rss / (1024 * 1024) if sys.platform == "darwin" else rss / 1024


#: ``mallopt`` parameter: the most malloc arenas threads may create (glibc's malloc.h).
_M_ARENA_MAX = -8


def share_one_malloc_arena() -> None:
    """Have every thread of this process allocate from glibc's main arena (``M_ARENA_MAX`` = 1;
    nothing elsewhere). Call it before starting threads.

    A thread's own arena keeps what the thread freed at its top, which ``malloc_trim`` cannot
    hand back: the 45 MiB of temporaries of a plot's ground filter on threads (:func:`thread_map`)
    would stay resident for the rest of the run. macif's threads allocate few, large blocks:
    on a 30 m TLS plot, four alternating ``macif run`` with and without it gave median walls of
    5.5 and 5.4 s, a difference within the runs' spread (5.0-5.7 s).
    """
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None).mallopt(_M_ARENA_MAX, 1)
    except (OSError, AttributeError):  # not glibc
        logger.debug("mallopt unavailable", exc_info=True)


def release_free_memory() -> None:
    """Hand the memory this process has freed back to the system (glibc's ``malloc_trim``, all
    arenas; nothing elsewhere), so that large temporaries of one stage do not stay resident
    under the next stage's."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError):  # not glibc (musl has no malloc_trim)
        logger.debug("malloc_trim unavailable", exc_info=True)


def make_map(
    *, workers: int = 1, scheduler: Any = None, progress: Callable[[int, int], None] | None = None
) -> TaskMap:
    """The map for the given settings: Dask if ``scheduler`` is set, else ``workers`` processes."""
    if scheduler is not None:
        return DaskMap(scheduler, progress=progress)
    return ProcessMap(workers, progress=progress)

"""A batch of plot files: each processed and written in turn, failures contained, resumable.

An input's folder gets an ``INCOMPLETE`` file before anything is written into it and loses it
when ``run.json``, the last file, is in place. An input whose ``run.json`` exists (without
``INCOMPLETE``) with the same configuration and tiling is not redone unless ``force`` is set, so a
batch that was interrupted or had failures picks up where it stopped when run again.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_write_text
from ._interrupts import interrupted, noticing_interrupts
from .errors import InvalidInputError, MacifError, error_line
from .outputs import TreeCloudWriter, import_output_libraries, write_outputs
from .parallel import ProcessMap, connected_scheduler, make_map, peak_memory_mb
from .pipeline import PlotConfig, measure_tree, process_plot
from .segmentation.stems import load_kernel as load_detection_kernel
from .segmentation.trees import load_kernel as load_tree_kernel
from .tiles import DEFAULT_BUFFER_M, process_tiled, write_tiled_outputs

logger = logging.getLogger(__name__)

#: File in an input's output folder while its outputs are being written (removed at the end).
INCOMPLETE_MARKER = "INCOMPLETE"
_INCOMPLETE_TEXT = (
    "macif is writing this folder, or a run writing it was stopped: its files may be partial.\n"
    "Run the same 'macif run' again to redo it; run.json appears when it is complete.\n"
)


class BatchInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a batch; ``outcome`` holds the inputs finished (or skipped) before it."""

    def __init__(self, outcome: BatchOutcome, n_inputs: int) -> None:
        super().__init__(f"interrupted; {len(outcome.inputs)} of {n_inputs} inputs done")
        self.outcome = outcome
        self.n_inputs = n_inputs


@dataclass
class InputOutcome:
    """What happened to one input."""

    path: Path
    outdir: Path
    status: str  # "done" | "skipped" | "failed"
    n_trees: int = 0
    n_dbh: int = 0
    n_failures: int = 0
    seconds: float = 0.0
    error: str = ""


@dataclass
class BatchOutcome:
    """What happened to every input of a batch."""

    inputs: list[InputOutcome] = field(default_factory=list)

    @property
    def all_ok(self) -> bool:
        """True when no input failed."""
        return all(i.status != "failed" for i in self.inputs)

    def summary_text(self) -> str:
        """A small fixed-width table for the terminal."""
        lines = [f"{'input':32} {'status':8} {'trees':>6} {'dbh':>5} {'fail':>5} {'time_s':>7}"]
        for i in self.inputs:
            lines.append(
                f"{i.path.name[:32]:32} {i.status:8} {i.n_trees:6d} {i.n_dbh:5d} {i.n_failures:5d} {i.seconds:7.1f}"
            )
            if i.error:
                lines.append(f"  error: {i.error}")
        return "\n".join(lines)


def _completed(
    outdir: Path, config: PlotConfig, tiling: dict[str, float] | None
) -> dict[str, Any] | None:
    record_path = outdir / "run.json"
    if not record_path.exists() or (outdir / INCOMPLETE_MARKER).exists():
        return None
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    same = record.get("config") == json.loads(json.dumps(config.to_dict()))
    return record if same and record.get("tiling") == tiling else None


def run_batch(
    paths: Sequence[str | Path],
    outdir: str | Path,
    *,
    config: PlotConfig | None = None,
    workers: int = 1,
    scheduler: Any = None,
    figures: bool = True,
    force: bool = False,
    tile_size_m: float | None = None,
    buffer_m: float | None = None,
    echo: Callable[[str], None] | None = None,
    progress_factory: Callable[[str, int], Callable[[int, int], None]] | None = None,
) -> BatchOutcome:
    """Process and write every input; one failing input is reported and the rest complete.

    With one input, outputs go into ``outdir``; with several, into ``outdir/<input stem>/`` and the
    tree tables and stand rows are also merged into ``outdir/trees.csv`` (with a ``source`` column)
    and ``outdir/stand.csv``. With
    ``tile_size_m``, each input is processed in tiles (:func:`macif.tiles.process_tiled`, the
    tiles being the parallel work units); otherwise whole, with its trees as the work units,
    on ``workers`` local processes (this one among them) that serve every input in turn.
    ``run.json`` records each stage's time and the peak memory. A ``scheduler`` (a Dask
    scheduler address, or a ``Client``) runs every input's work units on that cluster; an address
    is connected once, before any input (:func:`macif.parallel.connected_scheduler`).

    Raises
    ------
    InvalidInputError
        When the ``scheduler`` address cannot be reached, before any input is processed.
    BatchInterrupted
        On Ctrl-C (a KeyboardInterrupt), with the outcome of the inputs finished before it; the
        input being written keeps its ``INCOMPLETE`` marker and is redone by the next run.
    """

    config = config or PlotConfig()
    tiling = (
        None
        if tile_size_m is None
        else {
            "tile_size_m": float(tile_size_m),
            "buffer_m": float(DEFAULT_BUFFER_M if buffer_m is None else buffer_m),
        }
    )
    out = Path(outdir)
    paths = _distinct_inputs(paths, out)
    outcome = BatchOutcome()
    try:
        # one connection to a Dask scheduler for every input, made (or refused) before any work
        with noticing_interrupts(), connected_scheduler(scheduler) as cluster:
            _run_all(paths, out, outcome, config, tiling, workers, cluster, figures, force,
                     echo, progress_factory)  # fmt: skip
    except KeyboardInterrupt:
        raise BatchInterrupted(outcome, len(paths)) from None
    return outcome


def _distinct_inputs(paths: Sequence[str | Path], outdir: Path) -> list[Path]:
    """The inputs, each once (a file given twice is run once), checked before any work: several
    inputs write into ``outdir/<input stem>/``, so two files of the same name would share one
    folder (the second one "already done") and are refused."""
    inputs: dict[Path, Path] = {}
    for raw in paths:
        inputs.setdefault(Path(raw).resolve(), Path(raw))
    if len(inputs) < len(paths):
        logger.info("%d input(s) given more than once: each is run once", len(paths) - len(inputs))
    by_stem: dict[str, Path] = {}
    for path in inputs.values():
        other = by_stem.setdefault(path.stem, path)
        if other is not path:
            raise InvalidInputError(
                f"{other} and {path} have the same name, so both would write into "
                f"{outdir / path.stem}; rename one, or run them into separate output folders"
            )
    return list(inputs.values())


def _run_all(
    paths: Sequence[str | Path],
    out: Path,
    outcome: BatchOutcome,
    config: PlotConfig,
    tiling: dict[str, float] | None,
    workers: int,
    scheduler: Any,
    figures: bool,
    force: bool,
    echo: Callable[[str], None] | None,
    progress_factory: Callable[[str, int], Callable[[int, int], None]] | None,
) -> None:
    """The inputs one by one, their outcomes appended to ``outcome``; a whole-plot pool of
    workers (:func:`_plot_pool`) is started for the first input run and kept for the next ones
    (one that failed stops it, and the next input starts it anew)."""
    import time

    several = len(paths) > 1
    pool = _plot_pool(config, workers, figures) if tiling is None and scheduler is None else None
    with _stopped_at_the_end(pool):
        for raw in paths:
            path = Path(raw)
            target = out / path.stem if several else out
            done = None if force else _completed(target, config, tiling)
            if done is not None:
                outcome.inputs.append(
                    InputOutcome(
                        path, target, "skipped", done.get("n_trees", 0),
                        done.get("n_dbh_measured", 0),
                        len(done.get("failures", ())),  # as the run that did it counted them
                    )
                )
                if echo:
                    echo(f"{path.name}: already done in {target} (use --force to redo)")
                continue
            t0 = time.perf_counter()
            progress = progress_factory(path.name, 0) if progress_factory else None
            if pool is not None and not pool.running:
                pool.start()  # kept for every input: its workers load kernels and imports once
            try:
                result = _run_one(path, target, config, tiling, workers, scheduler, figures,
                                  progress, pool)  # fmt: skip
            except Exception as exc:  # one bad input never stops a batch; a Ctrl-C does
                if interrupted():  # one that compiled code turned into its own error
                    raise KeyboardInterrupt from exc
                message = error_line(exc)
                if not isinstance(exc, MacifError | OSError | ValueError):
                    message = f"{type(exc).__name__}: {message}"
                if str(path) not in message and path.name not in message:
                    message = f"{path}: {message}"
                # the outcome carries the message (the CLI prints it once); the log has the details
                logger.info("%s", message, exc_info=logger.isEnabledFor(logging.DEBUG))
                outcome.inputs.append(
                    InputOutcome(
                        path, target, "failed", seconds=time.perf_counter() - t0, error=message
                    )
                )
                continue
            rec = result.run_record()
            outcome.inputs.append(
                InputOutcome(
                    path,
                    target,
                    "done",
                    result.n_trees,
                    rec["n_dbh_measured"],
                    len(result.failures),
                    time.perf_counter() - t0,
                )
            )
            if echo:
                echo(f"{path.name}: {result.n_trees} trees -> {target}")
    if several:
        merge_tables(outcome.inputs, "trees.csv", out / "trees.csv", source_column=True)
        merge_tables(outcome.inputs, "stand.csv", out / "stand.csv", source_column=False)


@contextlib.contextmanager
def _stopped_at_the_end(pool: ProcessMap | None) -> Iterator[None]:
    """Shut ``pool`` down after the block (its workers' work done), or stop it at once when the
    block raises (e.g. a Ctrl-C); nothing without a pool or one never started."""
    try:
        yield
    except BaseException:
        if pool is not None:
            pool.terminate()
        raise
    if pool is not None:
        pool.close()


@contextlib.contextmanager
def _writing(target: Path) -> Iterator[None]:
    """Mark ``target`` incomplete (and drop an older ``run.json``) while its outputs are made;
    the mark is removed when they all are written, ``run.json`` last, or when an input that
    failed left nothing else in the folder."""
    marker = target / INCOMPLETE_MARKER
    atomic_write_text(marker, _INCOMPLETE_TEXT)
    (target / "run.json").unlink(missing_ok=True)
    try:
        yield
    except Exception:
        if [p.name for p in target.iterdir()] == [INCOMPLETE_MARKER]:
            marker.unlink()
        raise
    marker.unlink()


def _run_one(
    path: Path,
    target: Path,
    config: PlotConfig,
    tiling: dict[str, float] | None,
    workers: int,
    scheduler: Any,
    figures: bool,
    progress: Callable[[int, int], None] | None,
    pool: ProcessMap | None,
) -> Any:
    """Process one input (whole or tiled) and write its outputs; the result, for the summary.
    A whole input's trees are fitted by the local ``pool`` (see :func:`_plot_pool`) unless a
    ``scheduler`` is given."""
    if tiling is not None:
        with _writing(target):  # the tiles' tables are written into target as they come
            tiled = process_tiled(
                path,
                **tiling,
                config=config,
                workers=workers,
                scheduler=scheduler,
                outdir=target,
                progress=progress,
            )
            write_tiled_outputs(tiled, target, figures=figures)
        return tiled

    if pool is not None:
        pool.progress = progress
        pool.worker_peak_memory_mb = None
    tree_map = make_map(scheduler=scheduler, progress=progress) if scheduler is not None else pool
    # the tree cloud is written while the stems are fitted
    with pool if pool is not None else contextlib.nullcontext(), TreeCloudWriter(target) as early:
        result = process_plot(
            path, config=config, tree_map=tree_map, progress=progress, segmented=early
        )
        memory = {"main": round(peak_memory_mb(), 1)}
        if pool is not None and pool.worker_peak_memory_mb is not None:
            memory["worker_max"] = round(pool.worker_peak_memory_mb, 1)
        result = replace(result, extra={**result.extra, "peak_memory_mb": memory})
        with _writing(target):
            write_outputs(result, target, figures=figures, executor=pool, tree_cloud=early)
    return result


def _plot_pool(config: PlotConfig, workers: int, figures: bool) -> ProcessMap | None:
    """The local worker processes of a batch's whole-plot runs (None for one worker), started
    by the first input and kept for the others: their imports and kernels load once. Kept past
    each input's stem fits too: one worker draws the figures while the clouds are written. (A
    worker's peak memory, as this process's, is then its largest so far in the batch.)"""
    if workers <= 1:
        return None
    return ProcessMap(
        workers,
        warm_up=partial(warm_up_plot, config),  # a worker finds the stems too (process_plot)
        # one worker draws the figures and writes trees.gpkg: it loads what they need once it
        # has found the first input's stems, which that would slow (it imports matplotlib)
        warm_up_once=partial(import_output_libraries, figures),
        once_after_first_task=True,
        caller_works=True,  # this process fits trees too, instead of waiting for a worker
        caller_warm_up=partial(warm_up_plot, config),
    )


def warm_up_worker(config: PlotConfig, figures: bool = False) -> None:
    """Load the stem fit's modules and compiled kernels (by fitting a tiny synthetic stem),
    and the output libraries with ``figures`` (:func:`macif.outputs.import_output_libraries`):
    the stem fit's part of :func:`warm_up_plot`."""
    rng = np.random.default_rng(0)
    angle = rng.uniform(0.0, 2 * np.pi, 200)
    xy = 0.15 * np.c_[np.cos(angle), np.sin(angle)] + rng.normal(0.0, 0.003, (200, 2))
    measure_tree(xy, rng.uniform(0.0, 2.0, 200), 0, config)
    if figures:
        import_output_libraries()


def warm_up_plot(config: PlotConfig) -> None:
    """:func:`warm_up_worker`, and the compiled kernels of the plot's own stages (the stem
    detection's verticality, the trees' nearest axis): what a plot's pool workers load as they
    start, while the main process reads the cloud and filters the ground (one of them then finds
    the stems), what the main process loads meanwhile, and what the first run after installing
    compiles up front.

    In the order a pool worker needs them: the detection (its first task), the stem fits (its
    next ones), the trees' kernel last (the main process individualises a whole plot's trees;
    workers only a tile's).
    """
    load_detection_kernel()
    warm_up_worker(config)
    load_tree_kernel()


def merge_tables(
    outcomes: Sequence[InputOutcome], name: str, path: Path, *, source_column: bool
) -> None:
    """Concatenate the inputs' ``name`` files (``trees.csv``, ``stand.csv``) into ``path``, with
    a leading ``source`` column (the input's file name) if ``source_column`` (``stand.csv``
    names its input in its own ``input`` column)."""
    import csv
    import io

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    header_written = False
    for item in outcomes:
        table_path = item.outdir / name
        if item.status == "failed" or not table_path.exists():
            continue
        with table_path.open(encoding="utf-8", newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                continue
            lead = [item.path.name] if source_column else []
            if not header_written:
                writer.writerow(["source", *header] if source_column else header)
                header_written = True
            for row in reader:
                writer.writerow([*lead, *row])
    if header_written:
        atomic_write_text(path, buf.getvalue())

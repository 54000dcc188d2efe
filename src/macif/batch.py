"""A batch of plot files: each processed and written in turn, failures contained, resumable.

An input whose ``run.json`` already exists (the last file a run writes) with the same
configuration is not redone unless ``force`` is set.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import MacifError
from .pipeline import PlotConfig

logger = logging.getLogger(__name__)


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


def _completed(outdir: Path, config: PlotConfig) -> dict[str, Any] | None:
    record_path = outdir / "run.json"
    if not record_path.exists():
        return None
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return record if record.get("config") == json.loads(json.dumps(config.to_dict())) else None


def run_batch(
    paths: Sequence[str | Path],
    outdir: str | Path,
    *,
    config: PlotConfig | None = None,
    workers: int = 1,
    scheduler: Any = None,
    figures: bool = True,
    force: bool = False,
    echo: Callable[[str], None] | None = None,
    progress_factory: Callable[[str, int], Callable[[int, int], None]] | None = None,
) -> BatchOutcome:
    """Process and write every input; one failing input is reported and the rest complete.

    With one input, outputs go into ``outdir``; with several, into ``outdir/<input stem>/`` and the
    tree tables are also merged into ``outdir/trees.csv`` (with a ``source`` column).
    """
    import time

    from .outputs import write_outputs
    from .parallel import make_map
    from .pipeline import process_plot

    config = config or PlotConfig()
    out = Path(outdir)
    outcome = BatchOutcome()
    several = len(paths) > 1
    for raw in paths:
        path = Path(raw)
        target = out / path.stem if several else out
        done = None if force else _completed(target, config)
        if done is not None:
            outcome.inputs.append(
                InputOutcome(
                    path, target, "skipped", done.get("n_trees", 0), done.get("n_dbh_measured", 0)
                )
            )
            if echo:
                echo(f"{path.name}: already done in {target} (use --force to redo)")
            continue
        t0 = time.perf_counter()
        try:
            tree_map = make_map(workers=workers, scheduler=scheduler)
            result = process_plot(
                path,
                config=config,
                tree_map=tree_map if (workers > 1 or scheduler) else None,
                progress=progress_factory(path.name, 0) if progress_factory else None,
            )
            write_outputs(result, target, figures=figures)
        except (MacifError, OSError, ValueError) as exc:
            message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            logger.error("%s: %s", path, message)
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
        merge_tree_tables(outcome.inputs, out / "trees.csv")
    return outcome


def merge_tree_tables(outcomes: Sequence[InputOutcome], path: Path) -> None:
    """Concatenate the inputs' ``trees.csv`` files into one, with a leading ``source`` column."""
    import csv
    import io

    from ._atomic import atomic_write_text

    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    header_written = False
    for item in outcomes:
        table_path = item.outdir / "trees.csv"
        if item.status == "failed" or not table_path.exists():
            continue
        with table_path.open(encoding="utf-8", newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                continue
            if not header_written:
                writer.writerow(["source", *header])
                header_written = True
            for row in reader:
                writer.writerow([item.path.name, *row])
    if header_written:
        atomic_write_text(path, buf.getvalue())

"""Evaluation against reference values: the MACiF paper's experiment and more.

The paper (Prendes et al., section 3.5 and Tables 1-2) compares five section methods on the DBH
of 18 stems, with and without simulated branches, by the mean error, mean absolute error and
mean squared error with their standard deviations. This module runs that comparison on any set
of stems with a reference DBH (:func:`evaluate_stems`, :func:`evaluate_datasets`), adds what the
paper left unquantified (centre error at breast height, diameter error along the stem by height
band, failures, run time), reads the real reference data (:func:`reference_samples`,
:func:`treescope_samples`, :func:`pine_profile_sample`) and writes the tables and figures
(:func:`write_evaluation`). It also matches detected trees to reference trees
(:func:`match_trees`).

A *sample* is any object with ``xyz`` (n, 3) metres, z = height above ground, ``name`` and
``dbh_m`` (the reference DBH); optionally ``x_m``, ``y_m`` (true centre at breast height),
``truth`` (a Table with ``z_m`` and ``diameter_m``: a reference diameter profile) and ``note``.
The samples of :func:`macif.simulate.paper_datasets` and :class:`ReferenceSample` are such
objects.
"""

from __future__ import annotations

import csv
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist

from ._atomic import atomic_path, atomic_write_text
from ._plotting import pyplot
from ._typing import FloatArray, IntArray
from ._validation import check_choice
from ._version import __version__
from .errors import InvalidInputError, MacifError, error_line
from .io import read_cloud
from .isolation import ISOLATE_CHOICES
from .outputs import dumps_json
from .parallel import make_map
from .sections import BREAST_HEIGHT_M, SECTION_STEP_M
from .stem import fit_stem, stem_method
from .table import Table

logger = logging.getLogger(__name__)

#: The methods of the paper's comparison, in the order of its tables.
DEFAULT_METHODS: tuple[str, ...] = ("lsq", "rht", "3dfin", "hyper_rlts", "macif")
#: Display names used in the paper's tables.
METHOD_LABELS: dict[str, str] = {
    "lsq": "LSQ",
    "rht": "RHT",
    "3dfin": "3DFin",
    "hyper_rlts": "HyperRLTS",
    "macif": "MACiF",
}
#: Height bands (lower, upper) of the stem-profile error, metres above ground.
HEIGHT_BANDS_M: tuple[tuple[float, float], ...] = (
    (0.0, 2.0),
    (2.0, 4.0),
    (4.0, 6.0),
    (6.0, 8.0),
    (8.0, math.inf),
)
#: DBH error thresholds of the "share within" metrics, centimetres.
WITHIN_CM: tuple[float, ...] = (1.0, 2.0)
#: Rounding slack of the "within" thresholds, centimetres (so 28.0 vs 30.0 cm counts as 2 cm).
_WITHIN_TOLERANCE_CM = 1e-9
#: A reference diameter height is matched to the nearest fitted section within this distance:
#: half the paper's section step (3.5 cm), metres.
PROFILE_MATCH_TOLERANCE_M = SECTION_STEP_M / 2 + 1e-9


def match_trees(
    detected_xy: npt.ArrayLike, reference_xy: npt.ArrayLike, *, max_distance_m: float = 0.5
) -> tuple[IntArray, IntArray]:
    """One-to-one matching of detected to reference positions (Hungarian, within a radius), metres.

    Returns index arrays ``(i_detected, i_reference)`` of the matched pairs, sorted by reference.
    Detected positions that are NaN never match.

    Examples
    --------
    >>> match_trees([[0, 0], [5, 5]], [[5.1, 5], [0.2, 0], [9, 9]])
    (array([1, 0]), array([0, 1]))
    """
    det = np.asarray(detected_xy, dtype=np.float64).reshape(-1, 2)
    ref = np.asarray(reference_xy, dtype=np.float64).reshape(-1, 2)
    if not len(det) or not len(ref):
        return np.empty(0, np.int64), np.empty(0, np.int64)
    dist = cdist(np.nan_to_num(det, nan=1e12), ref)
    far = 1e9
    cost = np.where(dist <= max_distance_m, dist, far)
    rows, cols = linear_sum_assignment(cost)
    keep = cost[rows, cols] < far
    rows, cols = rows[keep], cols[keep]
    order = np.argsort(cols)
    return rows[order].astype(np.int64), cols[order].astype(np.int64)


# --------------------------------------------------------------------------------------------
# Metrics


def _mean_std(values: FloatArray) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof=1); NaN where undefined (n=0, or n=1 for std)."""
    mean = float(values.mean()) if values.size else math.nan
    std = float(values.std(ddof=1)) if values.size > 1 else math.nan
    return mean, std


def error_table(estimates_m: npt.ArrayLike, references_m: npt.ArrayLike) -> dict[str, float]:
    """The paper's error metrics of diameter estimates against reference diameters.

    Parameters
    ----------
    estimates_m : array-like of shape (n,)
        Estimated diameters, metres; NaN marks a failed estimate.
    references_m : array-like of shape (n,)
        Reference diameters, metres, finite and positive.

    Returns
    -------
    dict
        ``n`` (stems), ``n_failed`` (NaN estimates, left out of every other metric), and over
        the others, with error = estimate - reference: ``error_cm``, ``error_pct`` (of the
        reference), ``abs_error_cm``, ``abs_error_pct``, ``squared_error_cm2``, each with its
        sample standard deviation (ddof=1, NaN below two values) under ``<name>_std``;
        ``rmse_cm``; and ``within_1cm``, ``within_2cm``: the share of the ``n`` stems whose
        absolute error is at most 1 cm, 2 cm (failures count as outside; NaN when ``n == 0``).

    Examples
    --------
    >>> t = error_table([0.31, 0.28, float("nan")], [0.30, 0.30, 0.30])
    >>> t["n"], t["n_failed"], round(t["error_cm"], 6), round(t["abs_error_cm"], 6)
    (3, 1, -0.5, 1.5)
    """
    est = np.asarray(estimates_m, dtype=np.float64).ravel()
    ref = np.asarray(references_m, dtype=np.float64).ravel()
    if est.shape != ref.shape:
        raise InvalidInputError(
            f"estimates_m and references_m must have the same length, got {est.size} and {ref.size}"
        )
    if not (np.isfinite(ref) & (ref > 0)).all():
        raise InvalidInputError("references_m must be finite positive diameters in metres")
    ok = np.isfinite(est)
    err_cm = 100.0 * (est[ok] - ref[ok])
    err_pct = 100.0 * (est[ok] - ref[ok]) / ref[ok]
    out: dict[str, float] = {"n": int(est.size), "n_failed": int((~ok).sum())}
    for name, values in (
        ("error_cm", err_cm),
        ("error_pct", err_pct),
        ("abs_error_cm", np.abs(err_cm)),
        ("abs_error_pct", np.abs(err_pct)),
        ("squared_error_cm2", err_cm**2),
    ):
        out[name], out[f"{name}_std"] = _mean_std(values)
    out["rmse_cm"] = math.sqrt(out["squared_error_cm2"])
    for cm in WITHIN_CM:
        within = int((np.abs(err_cm) <= cm + _WITHIN_TOLERANCE_CM).sum())
        out[f"within_{cm:g}cm"] = within / est.size if est.size else math.nan
    return out


# --------------------------------------------------------------------------------------------
# Samples with reference values


@dataclass(frozen=True)
class ReferenceSample:
    """A stem cloud with reference values (field DBH, optionally a diameter profile).

    Attributes
    ----------
    name : str
        A label (file stem or tree id).
    xyz : ndarray of shape (n_points, 3)
        Points, metres, z = height above ground.
    dbh_m : float
        Reference DBH, metres.
    x_m, y_m : float
        Reference stem centre at breast height in the frame of ``xyz``, metres (NaN: unknown).
    truth : Table or None
        Reference diameter profile: ``z_m``, ``diameter_m``, ``radius_m``, metres.
    note : str
        Free text from the reference file (for example ``"suspect"``).
    """

    name: str
    xyz: FloatArray
    dbh_m: float
    x_m: float = math.nan
    y_m: float = math.nan
    truth: Table | None = None
    note: str = ""


def _read_csv_rows(path: Path) -> list[dict[str, str]]:
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            return list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InvalidInputError(f"reference file {path}: {exc}") from None


def _number(row: dict[str, str], column: str, path: Path, line: int) -> float:
    try:
        value = float(row[column])
    except (TypeError, ValueError):
        raise InvalidInputError(
            f"{path}, line {line}: {column} must be a number, got {row[column]!r}"
        ) from None
    if not (math.isfinite(value) and value > 0):
        raise InvalidInputError(f"{path}, line {line}: {column} must be positive, got {value}")
    return value


def read_reference_csv(path: str | Path) -> list[tuple[Path, float, str]]:
    """``(cloud path, reference DBH in metres, note)`` per row of a reference CSV.

    The CSV has a ``file`` or ``path`` column (relative paths are relative to the CSV's folder),
    a ``dbh_m`` or ``dbh_cm`` column and optionally a ``note`` column.
    """
    path = Path(path)
    rows = _read_csv_rows(path)
    columns = set(rows[0]) if rows else set()
    file_col = next((c for c in ("file", "path") if c in columns), None)
    dbh_col = next((c for c in ("dbh_m", "dbh_cm") if c in columns), None)
    if file_col is None or dbh_col is None:
        raise InvalidInputError(
            f"reference file {path} needs a 'file' (or 'path') column and a 'dbh_m' (or 'dbh_cm') "
            f"column, got {sorted(columns) or 'no rows'}"
        )
    scale = 0.01 if dbh_col == "dbh_cm" else 1.0
    out = []
    for line, row in enumerate(rows, 2):
        cloud = Path(row[file_col])
        out.append(
            (
                cloud if cloud.is_absolute() else path.parent / cloud,
                scale * _number(row, dbh_col, path, line),
                (row.get("note") or "").strip(),
            )
        )
    return out


def reference_samples(
    reference_csv: str | Path, *, files: Sequence[str | Path] | None = None
) -> list[ReferenceSample]:
    """Stem clouds with field DBH from a reference CSV (see :func:`read_reference_csv`).

    Parameters
    ----------
    reference_csv : str or path
        The CSV of reference values.
    files : sequence of paths, optional
        Only these clouds, in this order; each must be in the CSV (matched by resolved path, or
        else by file name). All rows of the CSV by default.
    """
    rows = read_reference_csv(reference_csv)
    if files is not None:
        by_path = {p.resolve(): (p, d, n) for p, d, n in rows}
        by_name = {p.name: (p, d, n) for p, d, n in rows}
        selected = []
        for f in map(Path, files):
            hit = by_path.get(f.resolve()) or by_name.get(f.name)
            if hit is None:
                raise InvalidInputError(f"{f} has no row in the reference file {reference_csv}")
            selected.append((f, hit[1], hit[2]))
        rows = selected
    return [
        ReferenceSample(name=p.stem, xyz=read_cloud(p).xyz, dbh_m=dbh, note=note)
        for p, dbh, note in rows
    ]


def treescope_samples(folder: str | Path) -> list[ReferenceSample]:
    """The TreeScope trunk slices with field DBH (``folder/reference_dbh.csv``).

    Slices the reference file marks ``suspect`` keep that ``note``; judge accuracy on the others.
    """
    return reference_samples(Path(folder) / "reference_dbh.csv")


def pine_profile_sample(path: str | Path, field_csv: str | Path) -> ReferenceSample:
    """A stem cloud with a field diameter profile (CSV ``height_m, diameter_m``), such as TreeLS's pine.

    The reference DBH is the profile's diameter at 1.3 m (linear interpolation).
    """
    field_csv = Path(field_csv)
    rows = _read_csv_rows(field_csv)
    if not rows or not {"height_m", "diameter_m"} <= set(rows[0]):
        raise InvalidInputError(f"{field_csv} needs columns height_m and diameter_m")
    z = np.array([_number(r, "height_m", field_csv, i) for i, r in enumerate(rows, 2)])
    d = np.array([_number(r, "diameter_m", field_csv, i) for i, r in enumerate(rows, 2)])
    order = np.argsort(z)
    z, d = z[order], d[order]
    truth = Table({"z_m": z, "diameter_m": d, "radius_m": d / 2})
    return ReferenceSample(
        name=Path(path).stem,
        xyz=read_cloud(path).xyz,
        dbh_m=float(np.interp(BREAST_HEIGHT_M, z, d)),
        truth=truth,
    )


# --------------------------------------------------------------------------------------------
# Running the comparison


@dataclass(frozen=True)
class EvaluationResult:
    """Everything an evaluation measured.

    Attributes
    ----------
    stems : Table
        One row per stem and method: ``dataset, stem, method, note, dbh_ref_m, dbh_m`` (the
        reported DBH, NaN when failed), ``error_m``, ``dbh_unchecked_m`` (before fit_stem's
        evidence check), ``centre_error_m`` (NaN when the true centre is unknown),
        ``dbh_status`` (fit_stem's, or ``"error"`` when it raised: see ``message``),
        ``dbh_quality`` and ``seconds``.
    summary : Table
        One row per dataset and method: the :func:`error_table` metrics (cm, %, cm²) of every
        prediction regardless of its quality (``dbh_unchecked_m``, as the MACiF paper's tables),
        and of what a user is shown: ``n_reported``, ``abs_error_reported_cm``,
        ``n_gross_reported`` and ``n_gross_good`` (reported DBHs, and those of quality "good",
        off by more than :data:`GROSS_ERROR_CM`); the median and mean centre error at breast
        height (cm), and ``seconds_per_stem``.
    profile : Table
        One row per reference diameter along a stem and method (stems with a ``truth``):
        ``dataset, stem, method, z_m, diameter_ref_m, diameter_m, error_m``.
    bands : Table
        Profile error by height band (:data:`HEIGHT_BANDS_M`) per dataset and method: ``n``,
        ``n_failed``, ``error_cm``, ``abs_error_cm`` (means over the matched sections).
    params : dict
        ``methods, seed, breast_height_m, macif_version`` and the number of stems per dataset.
    """

    stems: Table
    summary: Table
    profile: Table
    bands: Table
    params: Mapping[str, Any] = field(default_factory=dict)

    @property
    def datasets(self) -> tuple[str, ...]:
        """Dataset names, in evaluation order."""
        return tuple(dict.fromkeys(self.summary["dataset"].tolist())) if len(self.summary) else ()


def _fit_one(
    xyz: FloatArray, method: str, seed: int, breast_height: float, isolate: str
) -> dict[str, Any]:
    """Fit one stem with one method; a macif error becomes a failed row (logged)."""
    start = time.perf_counter()
    try:
        res = fit_stem(
            xyz, method=method, seed=seed, breast_height=breast_height, isolate=isolate  # type: ignore[arg-type]
        )
    except MacifError as exc:
        logger.warning("%s failed: %s", method, exc)
        return {
            "dbh_m": math.nan,
            "dbh_unchecked_m": math.nan,
            "x_m": math.nan,
            "y_m": math.nan,
            "dbh_status": "error",
            "dbh_quality": "none",
            "message": error_line(exc),
            "seconds": time.perf_counter() - start,
            "z_m": np.empty(0),
            "diameter_m": np.empty(0),
        }
    seconds = time.perf_counter() - start
    return {
        "dbh_m": float(res.dbh_m),
        "dbh_unchecked_m": float(res.unchecked_dbh_m),
        "x_m": float(res.x_m),
        "y_m": float(res.y_m),
        "dbh_status": str(res.dbh_status),
        "dbh_quality": str(res.dbh_quality),
        "message": res.message,
        "seconds": seconds,
        "z_m": np.asarray(res.sections["z_m"], dtype=np.float64),
        "diameter_m": np.asarray(res.sections["diameter_m"], dtype=np.float64),
    }


def _profile_rows(
    dataset: str, stem: str, method: str, truth: Table, fit: dict[str, Any]
) -> list[dict[str, Any]]:
    """Reference diameters along the stem against the nearest fitted section (within tolerance)."""
    rows = []
    z_fit, d_fit = fit["z_m"], fit["diameter_m"]
    for z_ref, d_ref in zip(
        np.asarray(truth["z_m"], float), np.asarray(truth["diameter_m"], float)
    ):
        d = math.nan
        if z_fit.size:
            k = int(np.argmin(np.abs(z_fit - z_ref)))
            if abs(z_fit[k] - z_ref) <= PROFILE_MATCH_TOLERANCE_M:
                d = float(d_fit[k])
        rows.append(
            {
                "dataset": dataset,
                "stem": stem,
                "method": method,
                "z_m": float(z_ref),
                "diameter_ref_m": float(d_ref),
                "diameter_m": d,
                "error_m": d - float(d_ref),
            }
        )
    return rows


#: A reported DBH off by more than this counts as a confident wrong number, centimetres.
GROSS_ERROR_CM = 5.0


def _reported(sel: Table) -> dict[str, float]:
    """What a user is shown: DBHs not failed, their mean absolute error (cm), and how many of
    them are off by more than :data:`GROSS_ERROR_CM` (all of them, and with quality "good")."""
    err = 100.0 * np.abs(np.asarray(sel["error_m"], dtype=np.float64))
    shown = np.isfinite(err)
    gross = shown & (err > GROSS_ERROR_CM)
    good = np.asarray(sel["dbh_quality"]).astype(str) == "good"
    return {
        "n_reported": int(shown.sum()),
        "abs_error_reported_cm": float(err[shown].mean()) if shown.any() else math.nan,
        "n_gross_reported": int(gross.sum()),
        "n_gross_good": int((gross & good).sum()),
    }


def _summary(stems: Table, datasets: Sequence[str], methods: Sequence[str]) -> Table:
    rows = []
    for dataset in datasets:
        for method in methods:
            sel = stems.select((stems["dataset"] == dataset) & (stems["method"] == method))
            if not len(sel):
                continue
            centre_cm = 100.0 * np.asarray(sel["centre_error_m"], dtype=np.float64)
            centre_cm = centre_cm[np.isfinite(centre_cm)]
            rows.append(
                {
                    "dataset": dataset,
                    "method": method,
                    **error_table(sel["dbh_unchecked_m"], sel["dbh_ref_m"]),
                    **_reported(sel),
                    "centre_error_median_cm": float(np.median(centre_cm))
                    if centre_cm.size
                    else math.nan,
                    "centre_error_mean_cm": float(centre_cm.mean()) if centre_cm.size else math.nan,
                    "seconds_per_stem": float(np.mean(sel["seconds"])),
                }
            )
    return Table.from_rows(rows)


def band_label(lower_m: float, upper_m: float) -> str:
    """``"0-2"``, ..., ``"8+"``: the label of a height band, metres."""
    return f"{lower_m:g}+" if math.isinf(upper_m) else f"{lower_m:g}-{upper_m:g}"


def _bands(profile: Table, datasets: Sequence[str], methods: Sequence[str]) -> Table:
    rows = []
    if not len(profile):
        return Table.from_rows(rows)
    z = np.asarray(profile["z_m"], dtype=np.float64)
    err_cm = 100.0 * np.asarray(profile["error_m"], dtype=np.float64)
    for dataset in datasets:
        for method in methods:
            in_run = (profile["dataset"] == dataset) & (profile["method"] == method)
            for lo, hi in HEIGHT_BANDS_M:
                sel = in_run & (z >= lo) & (z < hi)
                if not sel.any():
                    continue
                e = err_cm[sel]
                ok = np.isfinite(e)
                rows.append(
                    {
                        "dataset": dataset,
                        "method": method,
                        "band_m": band_label(lo, hi),
                        "n": int(sel.sum()),
                        "n_failed": int((~ok).sum()),
                        "error_cm": float(e[ok].mean()) if ok.any() else math.nan,
                        "abs_error_cm": float(np.abs(e[ok]).mean()) if ok.any() else math.nan,
                    }
                )
    return Table.from_rows(rows)


def evaluate_datasets(
    datasets: Mapping[str, Sequence[Any]],
    *,
    methods: Sequence[str] = DEFAULT_METHODS,
    seed: int = 0,
    breast_height: float = BREAST_HEIGHT_M,
    isolate: str = "auto",
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> EvaluationResult:
    """Fit every stem of every dataset with every method and compare with the references.

    Parameters
    ----------
    datasets : mapping of str to sequence of samples
        Dataset name -> samples (see the module docstring), for example the output of
        :func:`macif.simulate.paper_datasets`.
    methods : sequence of str, default=DEFAULT_METHODS
        Section methods passed to :func:`macif.fit_stem`.
    seed : int, default=0
        Seed of every fit (each fit gets the same seed, so results do not depend on the order).
    breast_height : float, default=1.3
        Breast height, metres.
    isolate : {"auto", "none"}, default="auto"
        Stem isolation of every fit (:func:`macif.fit_stem`); ``"none"`` is the paper's setting.
    workers : int, default=1
        Local worker processes (results are identical for any number).
    progress : callable(done, total), optional
        Called after each fit.

    Returns
    -------
    EvaluationResult
    """
    methods = tuple(stem_method(m) for m in methods)
    if not methods:
        raise InvalidInputError("methods must name at least one method")
    check_choice(isolate, ISOLATE_CHOICES, "isolate")
    tasks, keys = [], []
    for dataset, samples in datasets.items():
        for sample in samples:
            if not (math.isfinite(float(sample.dbh_m)) and sample.dbh_m > 0):
                raise InvalidInputError(
                    f"{dataset}/{sample.name}: reference DBH must be positive, got {sample.dbh_m}"
                )
            for method in methods:
                tasks.append((sample.xyz, method, int(seed), float(breast_height), isolate))
                keys.append((dataset, sample, method))
    logger.info("evaluating %d fits (%d methods)", len(tasks), len(methods))
    fits = make_map(workers=workers, progress=progress)(_fit_one, tasks)

    stem_rows, profile_rows = [], []
    for (dataset, sample, method), fit in zip(keys, fits):
        x_true, y_true = getattr(sample, "x_m", math.nan), getattr(sample, "y_m", math.nan)
        stem_rows.append(
            {
                "dataset": dataset,
                "stem": str(sample.name),
                "method": method,
                "note": str(getattr(sample, "note", "")),
                "dbh_ref_m": float(sample.dbh_m),
                "dbh_m": fit["dbh_m"],
                "error_m": fit["dbh_m"] - float(sample.dbh_m),
                "dbh_unchecked_m": fit["dbh_unchecked_m"],
                "centre_error_m": float(np.hypot(fit["x_m"] - x_true, fit["y_m"] - y_true)),
                "dbh_status": fit["dbh_status"],
                "dbh_quality": fit["dbh_quality"],
                "message": fit["message"],
                "seconds": fit["seconds"],
            }
        )
        truth = getattr(sample, "truth", None)
        if truth is not None and len(truth):
            profile_rows.extend(_profile_rows(dataset, str(sample.name), method, truth, fit))
    stems = Table.from_rows(stem_rows)
    profile = Table.from_rows(profile_rows)
    names = list(datasets)
    return EvaluationResult(
        stems=stems,
        summary=_summary(stems, names, methods),
        profile=profile,
        bands=_bands(profile, names, methods),
        params={
            "methods": list(methods),
            "seed": int(seed),
            "breast_height_m": float(breast_height),
            "isolate": isolate,
            "macif_version": __version__,
            "n_stems": {name: len(samples) for name, samples in datasets.items()},
        },
    )


def evaluate_stems(
    samples: Sequence[Any],
    *,
    dataset: str = "stems",
    methods: Sequence[str] = DEFAULT_METHODS,
    seed: int = 0,
    breast_height: float = BREAST_HEIGHT_M,
    isolate: str = "auto",
    workers: int = 1,
    progress: Callable[[int, int], None] | None = None,
) -> EvaluationResult:
    """:func:`evaluate_datasets` on one dataset of samples, named ``dataset``."""
    return evaluate_datasets(
        {dataset: samples},
        methods=methods,
        seed=seed,
        breast_height=breast_height,
        isolate=isolate,
        workers=workers,
        progress=progress,
    )


# --------------------------------------------------------------------------------------------
# Tables and figures

#: The paper's table columns: (header, metric) pairs shown as "mean (std)".
_PAPER_COLUMNS: tuple[tuple[str, str], ...] = (
    ("Error cm", "error_cm"),
    ("%", "error_pct"),
    ("Abs. error cm", "abs_error_cm"),
    ("%", "abs_error_pct"),
    ("Squared error cm²", "squared_error_cm2"),
)


def _fmt(value: Any, spec: str = ".2f") -> str:
    return "–" if value is None or not math.isfinite(float(value)) else format(float(value), spec)


def markdown_tables(result: EvaluationResult) -> str:
    """One Markdown table per dataset, formatted like the paper's Tables 1-2, plus more columns.

    Values are "mean (standard deviation)", the standard deviation being the sample one (ddof=1);
    failed fits are counted and left out of the means.
    """
    header = (
        ["Method"]
        + [h for h, _ in _PAPER_COLUMNS]
        + ["RMSE cm", "≤ 1 cm", "≤ 2 cm", "Centre err. cm (median)", "Failed", "s / stem"]
    )
    parts = []
    for dataset in result.datasets:
        sel = result.summary.select(result.summary["dataset"] == dataset)
        n = int(sel["n"][0])
        parts.append(f"### {dataset} ({n} stems)\n")
        parts.append("| " + " | ".join(header) + " |")
        parts.append("|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|")
        for row in sel.rows():
            cells = [METHOD_LABELS.get(row["method"], row["method"])]
            cells += [f"{_fmt(row[k])} ({_fmt(row[k + '_std'])})" for _, k in _PAPER_COLUMNS]
            cells += [
                _fmt(row["rmse_cm"]),
                _fmt(100 * row["within_1cm"], ".0f") + " %",
                _fmt(100 * row["within_2cm"], ".0f") + " %",
                _fmt(row["centre_error_median_cm"]),
                f"{row['n_failed']}/{row['n']}",
                _fmt(row["seconds_per_stem"], ".3f"),
            ]
            parts.append("| " + " | ".join(cells) + " |")
        parts.append("")
    if len(result.bands):
        parts.append("### Diameter error along the stem (mean abs. error cm, by height band)\n")
        bands = [band_label(lo, hi) for lo, hi in HEIGHT_BANDS_M]
        parts.append("| Dataset | Method | " + " | ".join(f"{b} m" for b in bands) + " |")
        parts.append("|---|---|" + "---:|" * len(bands))
        for dataset in result.datasets:
            for method in result.params["methods"]:
                sel = result.bands.select(
                    (result.bands["dataset"] == dataset) & (result.bands["method"] == method)
                )
                if not len(sel):
                    continue
                by_band = {r["band_m"]: r for r in sel.rows()}
                cells = [
                    f"{_fmt(by_band[b]['abs_error_cm'])} ({by_band[b]['n'] - by_band[b]['n_failed']})"
                    if b in by_band
                    else ""
                    for b in bands
                ]
                parts.append(
                    f"| {dataset} | {METHOD_LABELS.get(method, method)} | "
                    + " | ".join(cells)
                    + " |"
                )
        parts.append("\n(in parentheses: sections compared)\n")
    return "\n".join(parts)


def plot_abs_error(result: EvaluationResult, *, ax: Any = None) -> Any:
    """Bar chart of the mean absolute DBH error (cm, with its std) by method and dataset."""
    plt = pyplot()
    if ax is None:
        _, ax = plt.subplots(figsize=(9, 4.5))
    methods, datasets = result.params["methods"], result.datasets
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(datasets))
    for i, method in enumerate(methods):
        sel = result.summary.select(result.summary["method"] == method)
        lookup = {r["dataset"]: r for r in sel.rows()}
        mean = [lookup.get(d, {}).get("abs_error_cm") for d in datasets]
        std = [lookup.get(d, {}).get("abs_error_cm_std") for d in datasets]
        upper = [0.0 if v is None else v for v in std]
        ax.bar(
            x + (i - (len(methods) - 1) / 2) * width,
            [np.nan if v is None else v for v in mean],
            width,
            yerr=[[0.0] * len(upper), upper],
            label=METHOD_LABELS.get(method, method),
            capsize=2,
        )
    ax.set_xticks(x, datasets)
    ax.set_yscale("log")
    ax.set_ylabel("mean absolute DBH error (cm, log scale)")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    return ax


def plot_estimates(result: EvaluationResult, *, fig: Any = None) -> Any:
    """Estimated against reference DBH (cm), one panel per method, colour by dataset."""
    plt = pyplot()
    methods = result.params["methods"]
    if fig is None:
        fig = plt.figure(figsize=(3.2 * len(methods), 3.9))
    axes = fig.subplots(1, len(methods), squeeze=False)[0]
    stems = result.stems
    ref_cm = 100 * np.asarray(stems["dbh_ref_m"], dtype=float)
    lo, hi = float(np.nanmin(ref_cm)) * 0.8, float(np.nanmax(ref_cm)) * 1.2
    for ax, method in zip(axes, methods):
        for dataset in result.datasets:
            sel = (stems["method"] == method) & (stems["dataset"] == dataset)
            est = 100 * np.asarray(stems["dbh_m"][sel], dtype=float)
            ax.scatter(ref_cm[sel], np.clip(est, lo, hi), s=10, label=dataset)
        ax.plot([lo, hi], [lo, hi], "k--", lw=0.8)
        ax.set(xlim=(lo, hi), ylim=(lo, hi), title=METHOD_LABELS.get(method, method))
        ax.set_xlabel("reference DBH (cm)")
    axes[0].set_ylabel("estimated DBH (cm, clipped to the axes)")
    handles, names = axes[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=min(len(names), 6), fontsize=7)
    fig.tight_layout(rect=(0, 0.06 * math.ceil(len(names) / 6), 1, 1))
    return fig


def plot_profile_error(result: EvaluationResult, *, fig: Any = None) -> Any:
    """Mean absolute diameter error (cm) by height band, one panel per dataset with profiles."""
    plt = pyplot()
    bands = result.bands
    datasets = [d for d in result.datasets if (bands["dataset"] == d).any()]
    n_cols = min(len(datasets), 3) or 1
    n_rows = max(math.ceil(len(datasets) / n_cols), 1)
    if fig is None:
        fig = plt.figure(figsize=(4.5 * n_cols, 3.4 * n_rows))
    axes = fig.subplots(n_rows, n_cols, squeeze=False).ravel()
    labels = [band_label(lo, hi) for lo, hi in HEIGHT_BANDS_M]
    for ax, dataset in zip(axes, datasets):
        for method in result.params["methods"]:
            sel = bands.select((bands["dataset"] == dataset) & (bands["method"] == method))
            lookup = {r["band_m"]: r["abs_error_cm"] for r in sel.rows()}
            values = [lookup.get(b) for b in labels]
            ax.plot(
                np.arange(len(labels)),
                [np.nan if v is None else v for v in values],
                marker="o",
                label=METHOD_LABELS.get(method, method),
            )
        ax.set_xticks(np.arange(len(labels)), labels)
        ax.set_yscale("log")
        ax.set(title=dataset, xlabel="height band (m)", ylabel="mean abs. diameter error (cm)")
    for ax in axes[len(datasets) :]:
        ax.set_visible(False)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return fig


def _save(fig: Any, path: Path) -> Path:
    plt = pyplot()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def write_evaluation(
    result: EvaluationResult, outdir: str | Path, *, figures: bool = True
) -> dict[str, Path]:
    """Write the evaluation's tables and figures into ``outdir`` (each file atomically).

    Files: ``tables.md`` (:func:`markdown_tables`), ``stems.csv``, ``summary.csv``,
    ``profile.csv`` and ``bands.csv`` (when reference profiles were given), ``evaluation.json``
    (parameters: methods, seed, version), and with ``figures``: ``abs_error.png``,
    ``estimates.png``, ``profile_error.png`` (with profiles). Returns ``{name: path}``.
    """
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    atomic_write_text(out / "tables.md", markdown_tables(result))
    written["tables"] = out / "tables.md"
    for name in ("stems", "summary", "profile", "bands"):
        table = getattr(result, name)
        if len(table):
            table.to_csv(out / f"{name}.csv")
            written[name] = out / f"{name}.csv"
    atomic_write_text(out / "evaluation.json", dumps_json(dict(result.params)) + "\n")
    written["params"] = out / "evaluation.json"
    if figures and len(result.stems):
        written["fig_abs_error"] = _save(plot_abs_error(result).figure, out / "abs_error.png")
        written["fig_estimates"] = _save(plot_estimates(result), out / "estimates.png")
        if len(result.bands):
            written["fig_profile_error"] = _save(
                plot_profile_error(result), out / "profile_error.png"
            )
    return written

"""HyperRLTS: repeated least trimmed squares with the Hyper fit (Nurunnabi et al.).

For ``n_iter`` random triples of points: the exact circle through the triple, the ``h`` points
(50 %) closest to its perimeter, a Hyper refit of those; the refit with the lowest mean squared
residual wins. MACiF fits every section with it first (paper section 3.4). On sections of more
than :data:`SHORTLIST_MIN_POINTS` points only the :data:`SHORTLIST` candidates that fit a
:data:`RANK_POINTS`-point subsample best are refitted, on smaller sections of more than
:data:`EXHAUSTIVE_MAX_POINTS` the :data:`SMALL_SHORTLIST` best (docs/algorithms.md §2.3). The
triples are drawn here with the numpy Generator; everything after the draws (the input check,
centring, the triples' circles, ranking, refits and the reweighting step) is one call of the
compiled kernel :mod:`macif.fit._hyper_rlts_kernel`.

References
----------
Nurunnabi, A., Sadahiro, Y., Laefer, D. F. (2018). Robust statistical approaches for circle
fitting in laser scanning three-dimensional point cloud data. Pattern Recognition 81, 417-431.
https://doi.org/10.1016/j.patcog.2018.04.010
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from types import MappingProxyType, ModuleType
from typing import Literal

import numpy as np
import numpy.typing as npt

from .._scalar import circumcircle_scalar
from .._typing import FloatArray, RNGLike
from .._validation import MAX_COORDINATE_M, check_choice, check_in_range, check_rng, check_xy
from ..errors import InvalidInputError
from ._result import CircleFit

METHOD = "hyper_rlts"
_OBJECTIVES = ("hsubset", "trimmed")
_ALL = np.empty(0, dtype=np.int64)  # "every point" for the kernel's ``keep``
_SEEDED = threading.local()  # per thread: int seed -> (generator, its seeded state)
#: Candidates refitted on all points after the ranking, on sections of more than
#: :data:`SHORTLIST_MIN_POINTS` points (:func:`hyper_rlts_runs`).
SHORTLIST = 1
#: Points the candidates are ranked on (every ``n / RANK_POINTS``-th).
RANK_POINTS = 256
#: Sections of more than this many points refit ``shortlist`` candidates; smaller ones
#: :data:`SMALL_SHORTLIST`.
SHORTLIST_MIN_POINTS = 512
#: Candidates refitted on sections of :data:`EXHAUSTIVE_MAX_POINTS` to
#: :data:`SHORTLIST_MIN_POINTS` points (at least ``shortlist``), ranked on up to 256 of their
#: points. 8 lost the top three sections of the TreeLS pine's profile (12 and 16 gave the
#: exhaustive search's profile); 16 leaves a margin (docs/algorithms.md §2.3).
SMALL_SHORTLIST = 16
#: Sections of at most this many points get the exhaustive search (every candidate refitted).
EXHAUSTIVE_MAX_POINTS = 32


def refitted_candidates(n_points: int, shortlist: int | None) -> int:
    """How many best-ranked candidates a search over ``n_points`` points refits on all of them
    (0: every candidate, the exhaustive search)."""
    if shortlist is None or n_points <= EXHAUSTIVE_MAX_POINTS:
        return 0
    return shortlist if n_points > SHORTLIST_MIN_POINTS else max(shortlist, SMALL_SHORTLIST)


def n_iterations(
    probability: float = 0.9999, outlier_fraction: float = 0.5, sample_size: int = 3
) -> int:
    """Random subsets needed so one is outlier-free with ``probability`` (docs/algorithms.md §2.3).

    ``ceil(log(1 - P) / log(1 - (1 - eps)**h0))``; the defaults give the paper's 69.

    >>> n_iterations()
    69
    """
    if not (0 < probability < 1 and 0 <= outlier_fraction < 1 and sample_size >= 1):
        raise InvalidInputError(
            "n_iterations needs 0 < probability < 1, 0 <= outlier_fraction < 1, sample_size >= 1"
        )
    p_clean = (1 - outlier_fraction) ** sample_size
    return math.ceil(math.log(1 - probability) / math.log(1 - p_clean))


def _draw_triples(
    x: FloatArray, y: FloatArray, n_iter: int, rng: np.random.Generator,
    first: npt.NDArray[np.int64] | None = None,
) -> FloatArray:
    """Up to ``n_iter`` non-degenerate random triples' circumcircles, shape (k, 3): x, y, r.

    Degenerate triples (repeated index, collinear) are redrawn and not counted, with at most
    ``10 * n_iter`` draws in total; ``first``: the first batch, already drawn (:func:`_first_batch`).
    """
    from .._geometry_kernel import triple_circles

    found: list[FloatArray] = []
    n_found = 0
    n_drawn = 0
    while n_found < n_iter and n_drawn < 10 * n_iter:
        batch = _batch_size(n_iter - n_found)
        idx = rng.integers(0, len(x), size=(batch, 3)) if first is None else first
        first = None
        good = triple_circles(x, y, idx)
        n_drawn += len(idx)
        found.append(good)
        n_found += len(good)
    circles = found[0] if len(found) == 1 else np.concatenate(found)
    return circles[:n_iter]


def _batch_size(n_iter: int) -> int:
    """Triples in the first batch of :func:`_draw_triples`."""
    return max(2 * n_iter, 8)


def _first_batch(n_points: int, n_iter: int, rng: np.random.Generator) -> npt.NDArray[np.int64]:
    """The first batch of random triples :func:`_draw_triples` draws (indices, shape (k, 3))."""
    return rng.integers(0, n_points, size=(_batch_size(n_iter), 3))


#: The default number of random triples, :func:`n_iterations` ``()``.
N_ITER = n_iterations()


def _uint32_words(value: int) -> list[int]:
    """``value`` (>= 0) as 32-bit words, lowest first ([0] for 0), as SeedSequence splits it."""
    words = [value & 0xFFFFFFFF]
    value >>= 32
    while value:
        words.append(value & 0xFFFFFFFF)
        value >>= 32
    return words


@dataclass(frozen=True)
class SpawnedSeed:
    """The seed of ``Generator(PCG64(SeedSequence(entropy, spawn_key=spawn_key)))``, a
    generator not built until needed: HyperRLTS draws its first triples from it with a compiled
    copy of numpy's algorithms (:mod:`macif.fit._pcg_kernel`; the same integers) and builds the
    numpy generator only when it needs more draws.

    Attributes
    ----------
    entropy : int
        Non-negative seed.
    spawn_key : tuple of int
        Non-negative words of the spawn key, each below 2**32.
    """

    entropy: int
    spawn_key: tuple[int, ...]

    def generator(self) -> np.random.Generator:
        """The numpy generator this seed stands for."""
        sequence = np.random.SeedSequence(self.entropy, spawn_key=self.spawn_key)
        return np.random.Generator(np.random.PCG64(sequence))

    def entropy_words(self) -> npt.NDArray[np.uint32]:
        """SeedSequence's assembled entropy: the seed's words (zero-padded to its pool of 4
        when there is a spawn key), then the spawn key's."""
        words = _uint32_words(self.entropy)
        if self.spawn_key:
            words += [0] * (4 - len(words))
        return np.array(words + list(self.spawn_key), dtype=np.uint32)


def fit_circle_hyper_rlts(
    xy: npt.ArrayLike,
    *,
    n_iter: int | None = None,
    h_frac: float = 0.5,
    mse_on: Literal["hsubset", "trimmed"] = "hsubset",
    r_max_m: float | None = None,
    reweight: bool = True,
    reweight_cutoff: float = 2.5,
    max_points: int | None = None,
    shortlist: int | None = SHORTLIST,
    rank_points: int = RANK_POINTS,
    rng: RNGLike | SpawnedSeed = None,
) -> CircleFit:
    """HyperRLTS circle fit of planar points.

    Parameters
    ----------
    xy : array-like of shape (n_points, 2)
        Planar coordinates, metres.
    n_iter : int, optional
        Random triples; default :func:`n_iterations` ``()`` = 69 (P = 0.9999, eps = 0.5, h0 = 3).
    h_frac : float, default=0.5
        Share of the points kept closest to each candidate circle, ``h = ceil(h_frac * n)``.
    mse_on : {"hsubset", "trimmed"}, default="hsubset"
        Objective of the refit: mean squared residual over the h-subset it was fitted on, or the
        mean of the ``h`` smallest squared residuals over all points (the exact LTS objective).
    r_max_m : float, optional
        Reject refits with a larger radius (a dense straight branch fits a huge circle well).
    reweight : bool, default=True
        Finish with the reweighting step of reweighted LTS (Rousseeuw; Nurunnabi et al.'s
        RLTS): a Hyper refit of every point whose residual to the winning circle has a robust
        z-score <= ``reweight_cutoff``. Not described in the MACiF paper; ``False`` gives the
        paper's plain LTS winner. It halves the spread of the radius on real sections (TreeScope
        DBH RMSE over seeds 0-9: median 1.53 cm without, 1.09 cm with).
    reweight_cutoff : float, default=2.5
        Robust z-score cutoff of the reweighting step (MACiF's Rz cutoff).
    max_points : int, optional
        Cap on the points the LTS search sees (a seeded random sample; see
        :func:`hyper_rlts_runs`); default: all.
    shortlist : int or None, default=SHORTLIST (1)
        On more than :data:`SHORTLIST_MIN_POINTS` (512) points, refit only this many candidates:
        those whose circle fits best a subsample of ``rank_points`` points (the h-th smallest
        residual there); on 33-512 points, the :data:`SMALL_SHORTLIST` (16) best (at least
        ``shortlist``). None: refit every candidate (the paper's exhaustive search, also used
        on sections of at most 32 points). See docs/algorithms.md §2.3 for what it changes.
    rank_points : int, default=RANK_POINTS (256)
        Size of that subsample (every ``n / rank_points``-th point).
    rng : {numpy.random.Generator, int, SpawnedSeed, None}, default=None
        Random source; an int is a seed.

    Returns
    -------
    CircleFit
        ``quality["mse_m2"]`` is the winning objective; ``rmse_m`` its square root.
    """
    return hyper_rlts_runs(
        xy,
        1,
        n_iter=n_iter,
        h_frac=h_frac,
        mse_on=mse_on,
        r_max_m=r_max_m,
        reweight=reweight,
        reweight_cutoff=reweight_cutoff,
        max_points=max_points,
        shortlist=shortlist,
        rank_points=rank_points,
        rng=rng,
    )[0]


def hyper_rlts_runs(
    xy: npt.ArrayLike,
    n_runs: int,
    *,
    n_iter: int | None = None,
    h_frac: float = 0.5,
    mse_on: Literal["hsubset", "trimmed"] = "hsubset",
    r_max_m: float | None = None,
    reweight: bool = True,
    reweight_cutoff: float = 2.5,
    max_points: int | None = None,
    shortlist: int | None = SHORTLIST,
    rank_points: int = RANK_POINTS,
    rng: RNGLike | SpawnedSeed = None,
) -> list[CircleFit]:
    """``n_runs`` independent HyperRLTS fits of the same points, computed in one batch.

    The triples of all runs are drawn at once (run ``i`` gets the ``i``-th block of ``n_iter``),
    so this is one compiled pass instead of ``n_runs`` calls; ``n_runs=1`` is exactly
    :func:`fit_circle_hyper_rlts` (same options). MACiF's Monte Carlo refits use it.

    ``max_points`` (default None: all) caps the points the LTS search sees with a seeded random
    sample; the reweighting step still refits from every point. It bounds the cost on the very
    dense sections of simulated branches (tens of thousands of points). ``shortlist`` and
    ``rank_points`` apply to each run's candidates.
    """
    if mse_on not in _OBJECTIVES:
        check_choice(mse_on, _OBJECTIVES, "mse_on")
    if not (type(h_frac) is float and 0.0 < h_frac <= 1.0):  # the check builds its message
        h_frac = check_in_range(h_frac, "h_frac", 0, 1)
    if max_points is not None and max_points < 3:
        raise InvalidInputError(f"max_points must be at least 3, got {max_points!r}")
    if shortlist is not None and shortlist < 1:
        raise InvalidInputError(f"shortlist must be at least 1 or None, got {shortlist!r}")
    if rank_points < 3:
        raise InvalidInputError(f"rank_points must be at least 3, got {rank_points!r}")
    pts = _points(xy)
    n = len(pts)
    if n < 3:
        return [CircleFit.failure(METHOD, n, f"needs at least 3 points, got {n}")] * n_runs
    seed = rng if isinstance(rng, SpawnedSeed) else None
    generator = None if seed is not None else _generator(rng)
    n_iter = N_ITER if n_iter is None else int(n_iter)
    if n == 3:
        return [_three_points(pts)] * n_runs
    # the LTS search runs on at most max_points of the points; the reweighting step uses all
    keep = _ALL
    if max_points is not None and n > max_points:
        generator = generator or seed.generator()  # type: ignore[union-attr]
        keep = np.sort(generator.choice(n, int(max_points), replace=False))
    m = len(keep) or n
    need = n_iter * n_runs
    if generator is None:  # the first batch of a fresh generator, drawn by the compiled copy
        from ._pcg_kernel import seeded_integers

        first = seeded_integers(seed.entropy_words(), m, 3 * _batch_size(need)).reshape(-1, 3)  # type: ignore[union-attr]
    else:
        first = _first_batch(m, need, generator)
    h = max(3, math.ceil(h_frac * m))
    n_keep = refitted_candidates(m, shortlist)
    options = (
        n_runs, h, mse_on == "trimmed", math.inf if r_max_m is None else float(r_max_m),
        n_keep, int(rank_points),
        float(reweight_cutoff) if reweight else math.nan,
    )
    kernel = _kernel()
    out, ox, oy, status = kernel.fit_triples(pts, MAX_COORDINATE_M, keep, first, need, *options)
    if status == 1:
        check_xy(xy)  # raises its one-line message
    if status == 2:  # too few good triples in the first batch: draw on, as _draw_triples does
        if generator is None:  # the numpy generator, past the same first batch
            generator = seed.generator()  # type: ignore[union-attr]
            first = _first_batch(m, need, generator)
        x_all, y_all, ox, oy, _ = kernel.centred_columns(pts, MAX_COORDINATE_M)
        x, y = (x_all[keep], y_all[keep]) if len(keep) else (x_all, y_all)
        seeds = _draw_triples(x, y, need, generator, first)
        if len(seeds) == 0:
            return [
                CircleFit.failure(METHOD, n, "all random triples were collinear or repeated")
            ] * n_runs
        out = kernel.fit_seeds(x_all, y_all, x, y, seeds, *options)
    return [_circle_fit(row, n, h, ox, oy) for row in out.tolist()]


def _generator(rng: RNGLike) -> np.random.Generator:
    """:func:`macif._validation.check_rng`, with a fresh generator for an int seed made by
    resetting a cached one (per thread) to the seeded state: ``default_rng(seed)`` hashes the
    seed anew each time, a few microseconds, more than a whole fit's Python side."""
    if type(rng) is not int or rng < 0:
        return check_rng(rng, name="rng")
    cache = _SEEDED.__dict__.setdefault("generators", {})
    entry = cache.get(rng)
    if entry is None:
        if len(cache) >= 64:
            cache.clear()
        generator = np.random.default_rng(rng)
        entry = cache[rng] = (generator, generator.bit_generator.state)
    generator, state = entry
    generator.bit_generator.state = state
    return generator


def _points(xy: npt.ArrayLike) -> FloatArray:
    """``xy`` as a C-contiguous float64 (n, 2) array, not copied when it already is one (it is
    only read). Finite values are checked by the kernel (``status`` 1, then :func:`check_xy`
    raises); anything but a float array, and sets of 3 points or fewer, go through
    :func:`check_xy` at once."""
    if (isinstance(xy, np.ndarray) and xy.ndim == 2 and xy.shape[1] == 2
            and xy.dtype.kind == "f" and len(xy) > 3):
        return np.ascontiguousarray(xy, dtype=np.float64)
    return check_xy(xy)


def _circle_fit(row: list[float], n: int, h: int, ox: float, oy: float) -> CircleFit:
    """The CircleFit of one run from a row of :func:`macif.fit._hyper_rlts_kernel.fit_seeds`."""
    ca, cb, cr, mse, ra, rb, rr, rrmse, n_inliers, n_cand = row
    if not math.isfinite(mse):
        return CircleFit.failure(
            METHOD, n, "no refined circle was valid (degenerate or above r_max_m)"
        )
    quality = {"mse_m2": mse, "n_iter": n_cand, "h": float(h)}
    if n_inliers > 0:  # reweighted (else the LTS circle stands)
        quality["n_inliers"] = n_inliers
        circle = (ra + ox, rb + oy, rr, rrmse)
    else:
        circle = (ca + ox, cb + oy, cr, math.sqrt(mse))
    # a read-only view of a dict nobody else holds: CircleFit keeps it without copying
    return CircleFit(*circle, n, METHOD, quality=MappingProxyType(quality))


def _three_points(pts: FloatArray) -> CircleFit:
    """The exact circle through three points (centred on their centroid first)."""
    origin = (float(pts[:, 0].sum()) / 3, float(pts[:, 1].sum()) / 3)
    corners = (float(v) - o for p in pts for v, o in zip(p, origin))
    cx, cy, r, valid = circumcircle_scalar(*corners)
    if not valid:
        return CircleFit.failure(METHOD, 3, "the 3 points are collinear")
    return CircleFit(
        float(cx + origin[0]), float(cy + origin[1]), float(r), 0.0, 3, METHOD,
        quality={"mse_m2": 0.0},
    )


def _kernel() -> ModuleType:
    """The numba kernels, imported on first use so ``import macif`` does not load numba."""
    from . import _hyper_rlts_kernel

    return _hyper_rlts_kernel


__all__ = ["SpawnedSeed", "fit_circle_hyper_rlts", "hyper_rlts_runs", "n_iterations"]

"""MACiF's stem-continuity correction over the sections of one stem.

Stems change gradually in diameter and in centre position, so a good group of adjacent section
circles can correct the bad ones (MACiF paper, section 3.4; ``docs/algorithms.md`` §3):

1. **Reference group.** A window of ``window`` (10) consecutive sections slides along the stem;
   each window is scored by the RelMSE of its centres and radii against straight-line models of
   ``x``, ``y`` and ``R`` over height (paper Eq. 2); the lowest score wins.
2. **Repair.** Inside the group, values of ``x``, ``y`` or ``R`` with a robust z-score above
   ``rz_cutoff`` (2.5) are replaced by linear interpolation over height (Nurunnabi et al. 2015).
3. **Propagation.** Up from the top of the group and down from its bottom, each adjacent circle is
   accepted when its IoU with the last reference circle is at least ``iou_threshold`` (0.75);
   otherwise the section is cropped to ``k * R`` around the last reference centre for each crop
   factor, refitted ``n_mc`` times with HyperRLTS, and among the ``top_k`` (5) lowest-MSE
   candidates the one with the highest IoU wins. With no usable candidate the last reference
   circle is carried.

Where the paper leaves a choice, :class:`MacifParams` names it, with the default chosen and its
source (``docs/algorithms.md`` §3). Three guards that the paper does not have are on by default (``guards``):
the literal "lowest MSE, then highest IoU" rule picks small circles fitted to the dense base of a
branch inside the crop and shrinks the stem section by section, and HyperRLTS alone can lock onto
a sub-arc with a tiny MSE on a clean stem. :meth:`MacifParams.paper` is the paper's rule.

References
----------
Prendes, C., et al. "Tree stem diameter estimation using inexpensive UAV photogrammetric data and
Monte Carlo methods" (the MACiF paper), sections 3.4-3.5.
Nurunnabi, A., West, G., Belton, D. (2015). Outlier detection and robust normal-curvature
estimation in mobile laser scanning 3D point cloud data. Pattern Recognition 48(4), 1404-1419.
https://doi.org/10.1016/j.patcog.2014.10.014
Nurunnabi, A., Sadahiro, Y., Laefer, D. F. (2018). Robust statistical approaches for circle
fitting in laser scanning three-dimensional point cloud data. Pattern Recognition 81, 417-431.
https://doi.org/10.1016/j.patcog.2018.04.010
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import numpy as np

from ._scalar import disc_iou_scalar
from ._typing import FloatArray
from ._validation import check_choice, check_in_range, check_number, check_positive_int
from .errors import InvalidInputError
from .fit import CircleFit
from .fit.hyper_rlts import hyper_rlts_runs
from .fit.quality import quality_settings, section_quality
from .robust import robust_z

logger = logging.getLogger(__name__)

#: Guards of the default candidate rule (see :class:`MacifParams`); ``()`` is the paper's rule.
GUARDS: tuple[str, ...] = ("taper", "coverage", "prediction")

#: Section statuses of the MACiF profile.
STATUSES: tuple[str, ...] = ("reference", "accepted", "corrected", "carried", "empty", "failed")


@dataclass(frozen=True)
class MacifParams:
    """Every parameter of MACiF, with its default and where the default comes from.

    Attributes
    ----------
    window : int, default=10
        Sections per reference window, moved one section at a time [paper 3.4].
    relmse : {"literal", "ratio"}, default="literal"
        RelMSE of a window: paper Eq. 2 with per-sample denominators ``(y - mean_window)^2``
        guarded by ``relmse_eps_m2``, or ``sum (y - yhat)^2 / sum (y - mean)^2`` [docs/algorithms.md §3.2].
    relmse_eps_m2 : float, default=1e-12
        Floor of the RelMSE denominators, m^2 [docs/algorithms.md §3.2].
    regression : {"global", "window"}, default="global"
        Straight-line models of ``x``, ``y``, ``R`` over height fitted once on all eligible
        sections ("adjusted from the circles fitted across the entire stem", paper 3.4), or inside
        each window [docs/algorithms.md §3.2].
    ref_min_arc_coverage : float, default=0.3
        A section is eligible for the reference window only when its initial circle has at least
        this arc coverage (FSCT CCI, 0-1, :func:`macif.fit.quality.section_quality`) [not in the
        paper: excludes sub-arc and branch fits from the reference group].
    ref_max_radius_spread : float, default=0.1
        ... and a window only when all its radii are within this fraction of their median [not
        in the paper: consistent radii; the literal Eq. 2 even favours a window with one outlier,
        whose large deviations from the window mean inflate the denominators].
    ref_max_height_m : float or None, default=4.0
        The reference window is searched among the sections below this height first, metres;
        only when no full window of eligible sections lies there is the whole stem searched
        (None: always the whole stem, as in the paper). The lower stem is the best-seen part
        (the paper notes errors grow higher up, with occlusion and sparsity), and the literal
        Eq. 2 scores every clean window alike, so without this a window in a pre-segmented
        tree's crown can win and the propagation never reaches breast height [not in the paper].
    rz_cutoff : float, default=2.5
        Robust z-score above which ``x``, ``y`` or ``R`` of a reference circle is replaced by
        linear interpolation over height [paper 3.4; Nurunnabi et al. 2015].
    iou_threshold : float, default=0.75
        IoU with the last reference circle at or above which a circle is accepted [paper 3.4].
    crop_factors : tuple of float, default=(1.1, 1.3, 1.5)
        Crop radii as multiples of the last reference radius ("three cropping radii ... between
        1.1 and 1.5 times", paper 3.4) [docs/algorithms.md §3.2].
    n_mc : int, default=10
        HyperRLTS refits per crop radius (Monte Carlo repetitions; not stated) [docs/algorithms.md §3.2].
    top_k : int, default=5
        Lowest-MSE candidates among which the highest IoU wins [paper 3.4].
    min_points : int, default=10
        Fewer points in a section make it "empty"; fewer in a crop, no candidate
        [docs/algorithms.md §3.2].
    n_iter : int or None, default=None
        HyperRLTS random triples (None: 69) [paper 3.4; docs/algorithms.md §2.3].
    h_frac : float, default=0.5
        HyperRLTS h-subset share [paper 3.4].
    r_max_m : float, default=1.0
        HyperRLTS rejects refits with a larger radius (a straight branch fits a huge circle)
        [docs/algorithms.md §2.3, optional guard].
    max_fit_points : int or None, default=1000
        HyperRLTS searches on at most this many points of a section or crop (a seeded random
        sample; its reweighting step and the refinement use every point). Bounds the cost of the
        paper's dense simulated branches (tens of thousands of points per section) [not in the
        paper; None: all points].
    guards : tuple of str, default=("taper", "coverage", "prediction")
        Guards of acceptance and of the candidate choice, not in the paper; ``()`` is the paper's
        rule. ``"taper"``: a circle's radius must lie within the radius tolerance of the taper
        model of the last reference circles; ``"coverage"``: its arc coverage over the section
        must be at least ``min_arc_coverage``; ``"prediction"``: candidates are scored by IoU
        against the centre-line and taper prediction instead of the last reference circle, and
        so is a circle's acceptance (a single wrong reference circle then cannot spoil the next).
    radius_tolerance : float, default=0.1
        Taper guard: relative tolerance of the radius around the prediction.
    radius_tolerance_m : float, default=0.005
        Taper guard: absolute floor of that tolerance, metres.
    min_arc_coverage : float, default=0.25
        Coverage guard: the minimum arc coverage (0-1).
    prediction_span_m : float, default=1.0
        Height span of the last reference circles whose radius slope gives the taper prediction,
        metres; the level is the median of the last ``window`` reference circles.
    max_radius_slope : float or None, default=0.0
        Largest magnitude of the radius slope of the taper prediction, metres of radius per
        metre of height (None: unbounded). The default 0 predicts the radius level (the median
        of the last ``window`` circles, which follows the taper as the chain grows): a slope
        fitted over a few sparse, noisy sections extrapolates into nonsense across a run of
        carried sections (synthetic UAV-like stems, DBH mean absolute error 3.74 cm unbounded,
        1.45 cm level; unchanged on the other synthetic kinds) [not in the paper].
    max_carried : int, default=30
        Propagation in a direction stops after this many consecutive carried sections (about
        1 m: the crown or the stem top is reached); the sections beyond are "failed" [not in the
        paper; bounds the run time and keeps extrapolated circles out of the profile].
    refine : bool, default=True
        Refit every final circle with the Hyper fit on the section points within
        ``refine_band_m`` of it (the reweighting step of reweighted LTS, docs/algorithms.md §3.6; not in
        the paper). HyperRLTS keeps half of the points, so its radius is noisy; the refit uses the
        whole perimeter. A refit is kept only when its IoU with the circle is at least
        ``refine_min_iou``.
    refine_band_m : float, default=0.02
        Half-width of the band of points the refinement uses, metres.
    refine_min_iou : float, default=0.6
        IoU a refinement must keep with the circle it refines.
    refine_rounds : int, default=5
        Most refinement rounds (band, refit, band again ...).
    """

    window: int = 10
    relmse: Literal["literal", "ratio"] = "literal"
    relmse_eps_m2: float = 1e-12
    regression: Literal["global", "window"] = "global"
    ref_min_arc_coverage: float = 0.3
    ref_max_radius_spread: float = 0.1
    ref_max_height_m: float | None = 4.0
    rz_cutoff: float = 2.5
    iou_threshold: float = 0.75
    crop_factors: tuple[float, ...] = (1.1, 1.3, 1.5)
    n_mc: int = 10
    top_k: int = 5
    min_points: int = 10
    n_iter: int | None = None
    h_frac: float = 0.5
    r_max_m: float = 1.0
    max_fit_points: int | None = 1000
    guards: tuple[str, ...] = GUARDS
    radius_tolerance: float = 0.1
    radius_tolerance_m: float = 0.005
    min_arc_coverage: float = 0.25
    prediction_span_m: float = 1.0
    max_radius_slope: float | None = 0.0
    max_carried: int = 30
    refine: bool = True
    refine_band_m: float = 0.02
    refine_min_iou: float = 0.6
    refine_rounds: int = 5

    def __post_init__(self) -> None:
        check_choice(self.relmse, ("literal", "ratio"), "relmse")
        check_choice(self.regression, ("global", "window"), "regression")
        object.__setattr__(self, "crop_factors", tuple(float(k) for k in self.crop_factors))
        object.__setattr__(self, "guards", tuple(self.guards))
        for guard in self.guards:
            check_choice(guard, GUARDS, "each of guards")
        for name in ("window", "n_mc", "top_k", "min_points", "max_carried"):
            check_positive_int(getattr(self, name), name)
        if not self.crop_factors or min(self.crop_factors) <= 0:
            raise InvalidInputError(
                f"crop_factors must be positive numbers, got {self.crop_factors!r}"
            )
        if self.max_radius_slope is not None and not self.max_radius_slope >= 0:
            raise InvalidInputError(
                f"max_radius_slope must be >= 0 or None, got {self.max_radius_slope!r}"
            )
        check_in_range(self.iou_threshold, "iou_threshold", 0, 1)
        self._check_numbers()

    def _check_numbers(self) -> None:
        """Types and ranges of the remaining fields (the values are kept as given)."""
        for name in ("ref_min_arc_coverage", "min_arc_coverage", "refine_min_iou"):
            check_number(getattr(self, name), name, minimum=0, maximum=1)
        check_in_range(self.h_frac, "h_frac", 0, 1)
        for name in ("relmse_eps_m2", "rz_cutoff", "prediction_span_m", "refine_band_m"):
            check_number(getattr(self, name), name, minimum=0, above_minimum=True)
        check_number(self.r_max_m, "r_max_m", minimum=0, above_minimum=True, allow_inf=True)
        for name in ("radius_tolerance", "radius_tolerance_m"):
            check_number(getattr(self, name), name, minimum=0)
        check_number(self.ref_max_radius_spread, "ref_max_radius_spread", minimum=0, allow_inf=True)
        if self.ref_max_height_m is not None:
            check_number(self.ref_max_height_m, "ref_max_height_m", minimum=0, above_minimum=True)
        check_positive_int(self.refine_rounds, "refine_rounds")
        if self.n_iter is not None:
            check_positive_int(self.n_iter, "n_iter")
        if self.max_fit_points is not None and check_positive_int(
            self.max_fit_points, "max_fit_points"
        ) < 3:
            raise InvalidInputError(
                f"max_fit_points must be at least 3, got {self.max_fit_points!r}"
            )
        if not isinstance(self.refine, bool | np.bool_):
            raise InvalidInputError(f"refine must be True or False, got {self.refine!r}")

    @classmethod
    def paper(cls, **overrides: Any) -> MacifParams:
        """The paper's rule: no guards, no refinement, every window eligible."""
        base: dict[str, Any] = {
            "guards": (),
            "refine": False,
            "ref_min_arc_coverage": 0.0,
            "ref_max_radius_spread": math.inf,
            "ref_max_height_m": None,
        }
        base.update(overrides)
        return cls(**base)

    @classmethod
    def from_any(cls, params: MacifParams | dict[str, Any] | None) -> MacifParams:
        """``params`` as MacifParams: None gives the defaults, a dict overrides them."""
        if params is None:
            return cls()
        if isinstance(params, cls):
            return params
        if isinstance(params, dict):
            known = {f.name for f in fields(cls)}
            unknown = sorted(set(params) - known)
            if unknown:
                raise InvalidInputError(
                    f"unknown MACiF parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}"
                )
            return cls(**params)
        raise InvalidInputError(
            f"params must be a MacifParams, a dict or None, got {type(params).__name__}"
        )

    def as_dict(self) -> dict[str, Any]:
        """Plain dictionary (tuples as lists), for JSON run records."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Correction:
    """The corrected circles of a stem's sections (arrays of shape (n_sections,)).

    Attributes
    ----------
    x_m, y_m, radius_m : ndarray
        Final circles, metres; NaN for "empty" and "failed" sections.
    status : ndarray of str
        One of :data:`STATUSES` per section.
    iou_ref : ndarray
        IoU of the section's initial circle (refined when ``refine``) with the last reference
        circle; NaN inside the reference group, for failed and for empty sections.
    reference : tuple of int
        Indices of the reference window's sections.
    quality : tuple of (dict or None)
        Per section, the :func:`~macif.fit.quality.section_quality` values of its final circle
        when the coverage guard computed them (accepted and corrected sections), else None; so
        a caller needs not compute them again.
    """

    x_m: FloatArray
    y_m: FloatArray
    radius_m: FloatArray
    status: np.ndarray
    iou_ref: FloatArray
    reference: tuple[int, ...]
    quality: tuple[dict[str, float] | None, ...] = ()


def _line(z: FloatArray, v: FloatArray) -> tuple[float, float]:
    """Least-squares line ``v = c0 + c1 z`` (c1 = 0 with fewer than 2 distinct heights)."""
    if len(z) < 2 or np.ptp(z) == 0:
        return float(np.mean(v)) if len(v) else math.nan, 0.0
    z_mean, v_mean = float(np.mean(z)), float(np.mean(v))
    dz = z - z_mean
    c1 = float(np.dot(dz, v - v_mean) / np.dot(dz, dz))  # closed-form least squares
    return v_mean - c1 * z_mean, c1


def _relmse(
    z: FloatArray, values: FloatArray, models: FloatArray | None, params: MacifParams
) -> float:
    """RelMSE (paper Eq. 2) of one window: ``values`` (3, N) of x, y, R at heights ``z``."""
    total = 0.0
    for m in range(values.shape[0]):
        y = values[m]
        c0, c1 = _line(z, y) if models is None else models[m]
        resid2 = (y - (c0 + c1 * z)) ** 2
        dev2 = (y - y.mean()) ** 2
        if params.relmse == "literal":
            total += float(np.sum(resid2 / np.maximum(dev2, params.relmse_eps_m2)))
        else:
            total += float(np.sum(resid2) / max(float(np.sum(dev2)), params.relmse_eps_m2))
    return total / values.shape[0]


def reference_window(
    z_m: FloatArray, circles: FloatArray, eligible: np.ndarray, params: MacifParams
) -> tuple[int, ...]:
    """Indices of the reference group: the lowest-RelMSE window of eligible sections.

    Parameters
    ----------
    z_m : ndarray of shape (n,)
        Section heights, metres.
    circles : ndarray of shape (n, 3)
        Initial circles ``x, y, R``, metres (NaN where the fit failed).
    eligible : ndarray of bool, shape (n,)
        Sections that may belong to the reference group.
    params : MacifParams

    Returns
    -------
    tuple of int
        ``window`` consecutive section indices; with fewer eligible sections than ``window`` in a
        row anywhere, the longest run of eligible sections (ties: the lowest). Empty if no section
        is eligible. Ties between windows go to the lowest index.
    """
    n = len(z_m)
    w = params.window
    idx = np.flatnonzero(eligible)
    if idx.size == 0:
        return ()
    models = None
    if params.regression == "global":
        models = np.array([_line(z_m[idx], circles[idx, m]) for m in range(3)])
    run = np.zeros(n + 1, dtype=np.int64)  # run[i + 1] = eligible sections in a row ending at i
    for i in range(n):
        run[i + 1] = run[i] + 1 if eligible[i] else 0
    ends = np.flatnonzero(run[w:] >= w) + w - 1  # windows of eligible sections, by last index
    if len(ends):
        scores = _window_scores(z_m, circles, ends, models, params)
        radii = _windows(circles[:, 2], ends, w)
        spread = np.max(np.abs(radii / np.median(radii, axis=1)[:, None] - 1), axis=1)
        consistent = np.flatnonzero(~(spread > params.ref_max_radius_spread))
        if len(consistent):  # the lowest score, ties to the lowest window
            end = int(ends[consistent[_first_min(scores[consistent])]])
            return tuple(range(end - w + 1, end + 1))
    # no full window of consistent eligible sections: the longest run of eligible sections
    end = int(np.argmax(run[1:]))
    length = int(run[end + 1])
    if length >= w:  # full windows exist but none has consistent radii: take the best score
        end = int(ends[_first_min(scores)])
        length = w
    return tuple(range(end - length + 1, end + 1))


def _windows(values: FloatArray, ends: np.ndarray, w: int) -> FloatArray:
    """The ``w`` values up to each of ``ends``, one window a row (a contiguous copy)."""
    return np.ascontiguousarray(values[ends[:, None] + np.arange(1 - w, 1)])


def _first_min(scores: FloatArray) -> int:
    """Index of the smallest score, the first of equal ones, as a loop keeping a new best only
    when it is strictly smaller would find it (a NaN first score stays, later NaNs never win)."""
    if math.isnan(scores[0]):
        return 0
    return int(np.argmin(np.where(np.isnan(scores), np.inf, scores)))


def _window_scores(
    z_m: FloatArray, circles: FloatArray, ends: np.ndarray, models: FloatArray | None,
    params: MacifParams,
) -> FloatArray:
    """:func:`_relmse` of every window ending at ``ends`` (``params.window`` sections each).

    With the global models the windows are scored all at once, with the arithmetic of
    :func:`_relmse` row by row (the same values); with a line per window, one by one."""
    w = params.window
    if models is None:
        return np.array([
            _relmse(z_m[e - w + 1 : e + 1], circles[e - w + 1 : e + 1].T, None, params)
            for e in ends
        ])  # fmt: skip
    z = _windows(z_m, ends, w)
    total = np.zeros(len(ends))
    for m in range(3):
        y = _windows(circles[:, m], ends, w)
        c0, c1 = models[m]
        resid2 = (y - (c0 + c1 * z)) ** 2
        dev2 = (y - y.mean(axis=1)[:, None]) ** 2
        if params.relmse == "literal":
            total += np.sum(resid2 / np.maximum(dev2, params.relmse_eps_m2), axis=1)
        else:
            total += np.sum(resid2, axis=1) / np.maximum(np.sum(dev2, axis=1), params.relmse_eps_m2)
    return total / 3


def repair_reference(
    z_m: FloatArray, circles: FloatArray, *, rz_cutoff: float
) -> tuple[FloatArray, np.ndarray]:
    """Replace robust-z outliers of ``x``, ``y``, ``R`` in the group by linear interpolation.

    Per variable: values with ``robust_z > rz_cutoff`` are replaced by ``np.interp`` over height
    from the others (end values held); with fewer than 2 unflagged values nothing changes.

    Returns
    -------
    repaired : ndarray of shape (n, 3)
        The group's circles after repair (a new array).
    changed : ndarray of bool, shape (n,)
        Sections with at least one repaired value.
    """
    out = circles.copy()
    changed = np.zeros(len(z_m), dtype=bool)
    for m in range(3):
        flagged = robust_z(circles[:, m]) > rz_cutoff
        if flagged.any() and (~flagged).sum() >= 2:
            out[flagged, m] = np.interp(z_m[flagged], z_m[~flagged], circles[~flagged, m])
            changed |= flagged
    return out, changed


class _Chain:
    """The growing reference chain of one propagation direction: heights and circles, in
    arrays the compiled propagation (:func:`macif._continuity_kernel.accept_sections`) grows
    in place; room for every section of the stem."""

    def __init__(self, n_sections: int, z: FloatArray, circles: FloatArray) -> None:
        self.z = np.empty(n_sections + len(z))
        self.circles = np.empty((n_sections + len(z), 3))
        self.n = len(z)
        self.z[: self.n] = z
        self.circles[: self.n] = circles

    @property
    def last(self) -> tuple[float, float, float]:
        a, b, r = self.circles[self.n - 1]
        return float(a), float(b), float(r)

    def append(self, z: float, circle: tuple[float, float, float]) -> None:
        self.z[self.n] = z
        self.circles[self.n] = circle
        self.n += 1


def _prediction_args(params: MacifParams) -> tuple[int, float, float]:
    """``window, span_m, max_radius_slope`` (NaN: unbounded) of the compiled prediction."""
    bound = params.max_radius_slope
    return int(params.window), float(params.prediction_span_m), math.nan if bound is None else float(bound)


def _iou(c1: Sequence[float], c2: Sequence[float]) -> float:
    """:func:`macif.geometry.circle_iou` of two (x, y, r) circles."""
    return disc_iou_scalar(
        float(c1[0]), float(c1[1]), float(c1[2]), float(c2[0]), float(c2[1]), float(c2[2])
    )


def _plausible(
    xy: FloatArray, circle: Sequence[float], predicted: Sequence[float], params: MacifParams
) -> tuple[bool, dict[str, float] | None]:
    """The taper and coverage guards (always passed without them): whether the circle passes,
    and its :func:`~macif.fit.quality.section_quality` values if the coverage guard computed
    them (None otherwise)."""
    if "taper" in params.guards:
        tol = max(params.radius_tolerance * predicted[2], params.radius_tolerance_m)
        if abs(circle[2] - predicted[2]) > tol:
            return False, None
    if "coverage" in params.guards:
        quality = section_quality(xy, circle[0], circle[1], circle[2])
        return bool(quality["arc_coverage"] >= params.min_arc_coverage), quality
    return True, None


def _monte_carlo(
    xy: FloatArray,
    last: Sequence[float],
    predicted: Sequence[float],
    rng: np.random.Generator,
    params: MacifParams,
) -> tuple[tuple[float, float, float], dict[str, float] | None] | None:
    """The paper's Monte Carlo cropping for one section: the circle and its quality values (see
    :func:`_plausible`); None when no candidate is usable.

    Candidates are the HyperRLTS refits of the crops; the ``top_k`` lowest-MSE ones are ranked by
    IoU (against the prediction with the ``"prediction"`` guard, else the last reference circle).
    The best one wins (refined when ``refine``); with the taper or coverage guard the first
    one in that order whose (refined) circle passes them wins.
    """
    d = np.hypot(xy[:, 0] - last[0], xy[:, 1] - last[1])
    cands: list[tuple[float, float, float, float]] = []  # mse, x, y, r
    for k in params.crop_factors:
        crop = xy[d <= k * last[2]]
        if len(crop) < params.min_points:
            continue
        # the n_mc refits in one batch; no reweighting step: the paper ranks plain LTS winners
        # by their MSE, and the winner is refined afterwards when ``refine`` is on
        for f in hyper_rlts_runs(
            crop,
            params.n_mc,
            n_iter=params.n_iter,
            h_frac=params.h_frac,
            r_max_m=params.r_max_m,
            max_points=params.max_fit_points,
            reweight=False,
            rng=rng,
        ):
            if f.success and f.radius_m > 0:
                cands.append((f.quality["mse_m2"], f.x_m, f.y_m, f.radius_m))
    cands.sort(key=lambda c: c[0])
    target = predicted if "prediction" in params.guards else last
    ranked = sorted(cands[: params.top_k], key=lambda c: -_iou(target, c[1:]))
    for cand in ranked:
        circle = _refine(xy, cand[1:], params) if params.refine else cand[1:]
        passed, quality = _plausible(xy, circle, predicted, params)
        if passed:
            return (circle[0], circle[1], circle[2]), quality
    return None


def _refine(
    xy: FloatArray, circle: Sequence[float], params: MacifParams
) -> tuple[float, float, float]:
    """Hyper refits on the points within ``refine_band_m`` of the circle, until it settles.

    Then the same with half the band, so branch points near the stem surface drop out. Each of
    80 sectors (4.5 degrees) of the band keeps at most the median number of points of the
    occupied sectors, the closest to the circle, so a dense branch base on one side weighs no
    more than the bark elsewhere. At most ``refine_rounds`` rounds per band; a band stops when
    the circle moves less than 0.5 mm, when the band has fewer than ``min_points`` points, or
    when a refit is not consistent (IoU below ``refine_min_iou`` with the circle it refines: the
    band jumped to something else). Returns the last consistent circle. Compiled:
    :func:`macif._continuity_kernel.refine_circle`.
    """
    from ._continuity_kernel import refine_circle

    a, b, r = refine_circle(
        np.ascontiguousarray(xy[:, 0]),
        np.ascontiguousarray(xy[:, 1]),
        float(circle[0]),
        float(circle[1]),
        float(circle[2]),
        float(params.refine_band_m),
        int(params.refine_rounds),
        int(params.min_points),
        float(params.refine_min_iou),
    )
    return float(a), float(b), float(r)


def _propagate(
    sections_xy: Sequence[FloatArray],
    z_m: FloatArray,
    init: FloatArray,
    valid: np.ndarray,
    empty: np.ndarray,
    ref: tuple[int, ...],
    repaired: FloatArray,
    out: FloatArray,
    iou_ref: FloatArray,
    quality: list[dict[str, float] | None],
    status: np.ndarray,
    rngs: Sequence[np.random.Generator],
    params: MacifParams,
) -> np.ndarray:
    """MACiF's propagation up and down the stem from the reference group, filling ``out``,
    ``iou_ref``, ``quality`` and the statuses of the corrected and carried sections in place;
    returns the mask of the accepted sections.

    Each section's (refined) initial circle is accepted when it agrees with the chain's
    prediction (IoU) and passes the guards, in compiled form
    (:func:`macif._continuity_kernel.accept_sections`); the others get the Monte Carlo search
    here (:func:`_monte_carlo`), else carry the prediction (or the last circle).
    """
    from ._continuity_kernel import ACCEPTED, accept_sections

    n = len(z_m)
    starts = np.zeros(n + 1, dtype=np.int64)
    np.cumsum([len(xy) for xy in sections_xy], out=starts[1:])
    packed = np.concatenate([np.asarray(xy, dtype=np.float64).reshape(-1, 2) for xy in sections_xy])
    x, y = np.ascontiguousarray(packed[:, 0]), np.ascontiguousarray(packed[:, 1])
    codes = np.zeros(n, dtype=np.int64)
    known = np.full((n, 3), np.nan)
    has_known = np.zeros(n, dtype=bool)
    predicted = np.empty(3)
    guards = params.guards
    settings = (
        *_prediction_args(params),
        bool(params.refine), float(params.refine_band_m), int(params.refine_rounds),
        int(params.min_points), float(params.refine_min_iou),
        "prediction" in guards, "taper" in guards, "coverage" in guards,
        float(params.iou_threshold), float(params.radius_tolerance),
        float(params.radius_tolerance_m), float(params.min_arc_coverage), *quality_settings(),
    )  # fmt: skip
    for direction in (1, -1):
        chain = _Chain(n, z_m[np.array(ref)][::direction], repaired[::direction])
        j = (ref[-1] + 1) if direction == 1 else (ref[0] - 1)
        run = 0
        while True:
            j, chain.n, run = accept_sections(
                x, y, starts, z_m, init, valid, empty, j, direction, run, int(params.max_carried),
                chain.z, chain.circles, chain.n, *settings,
                out, codes, iou_ref, known, has_known, predicted,
            )  # fmt: skip
            if not (0 <= j < n and run < params.max_carried):
                break
            # section j needs the Monte Carlo search: its initial circle was not accepted
            last = chain.last
            guess = (float(predicted[0]), float(predicted[1]), float(predicted[2]))
            found = _monte_carlo(sections_xy[j], last, guess, rngs[j], params)
            circle, quality[j] = found if found is not None else (None, None)
            if circle is None:
                out[j] = guess if "prediction" in guards else last
                status[j] = "carried"
                run += 1
            else:
                status[j] = "corrected"
                run = 0
                out[j] = circle
                chain.append(float(z_m[j]), circle)
            j += direction
    for j in np.flatnonzero(has_known):
        occupancy, inner, arc = known[j].tolist()
        quality[j] = {"sector_occupancy_pct": occupancy, "inner_points": inner, "arc_coverage": arc}
    return codes == ACCEPTED


def correct_sections(
    sections_xy: Sequence[FloatArray],
    z_m: FloatArray,
    initial: Sequence[CircleFit],
    *,
    arc_coverage: FloatArray,
    rngs: Sequence[np.random.Generator],
    params: MacifParams | None = None,
) -> Correction:
    """MACiF's correction of the initial circles of a stem's sections.

    Parameters
    ----------
    sections_xy : sequence of ndarray of shape (n_i, 2)
        Each section's planar points (stem straightened), metres.
    z_m : ndarray of shape (n_sections,)
        Section centre heights, metres, ascending.
    initial : sequence of CircleFit
        The initial (HyperRLTS) fit of each section.
    arc_coverage : ndarray of shape (n_sections,)
        Arc coverage (0-1) of each initial circle over its section (NaN for failed fits).
    rngs : sequence of numpy.random.Generator
        One generator per section for its Monte Carlo refits, so a section's result does not
        depend on the order in which sections are processed.
    params : MacifParams, optional
        Defaults: :class:`MacifParams` ``()``.

    Returns
    -------
    Correction
        Never raises on bad data: sections without a usable circle become "empty" or "failed";
        with no reference circle at all every non-empty section is "failed".
    """
    params = MacifParams() if params is None else params
    z_m = np.asarray(z_m, dtype=np.float64)
    n = len(z_m)
    init = np.array([[f.x_m, f.y_m, f.radius_m] for f in initial], dtype=np.float64).reshape(n, 3)
    n_pts = np.array([len(s) for s in sections_xy])
    empty = n_pts < params.min_points
    valid = ~empty & np.isfinite(init).all(axis=1) & (init[:, 2] > 0)
    eligible = valid & (np.nan_to_num(arc_coverage, nan=-1.0) >= params.ref_min_arc_coverage)
    out = np.full((n, 3), np.nan)
    status = np.array(["failed"] * n, dtype=object)
    status[empty] = "empty"
    iou_ref = np.full(n, np.nan)
    ref: tuple[int, ...] = ()
    if params.ref_max_height_m is not None:
        ref = reference_window(z_m, init, eligible & (z_m <= params.ref_max_height_m), params)
    if len(ref) < params.window:  # no full window low on the stem: search the whole stem
        ref = reference_window(z_m, init, eligible, params) or ref
    if not ref:
        logger.info("no section is eligible for a reference group: nothing to correct from")
        return Correction(out[:, 0], out[:, 1], out[:, 2], status, iou_ref, (), (None,) * n)
    ref_idx = np.array(ref)
    repaired, changed = repair_reference(z_m[ref_idx], init[ref_idx], rz_cutoff=params.rz_cutoff)
    if params.refine:
        repaired = np.array([_refine(sections_xy[i], c, params) for i, c in zip(ref, repaired)])
    out[ref_idx] = repaired
    status[ref_idx] = np.where(changed, "corrected", "reference")
    quality: list[dict[str, float] | None] = [None] * n
    accepted = _propagate(sections_xy, z_m, init, valid, empty, ref, repaired, out, iou_ref,
                          quality, status, rngs, params)  # fmt: skip
    status[accepted] = "accepted"
    return Correction(out[:, 0], out[:, 1], out[:, 2], status, iou_ref, ref, tuple(quality))


__all__ = [
    "GUARDS",
    "STATUSES",
    "Correction",
    "MacifParams",
    "correct_sections",
    "reference_window",
    "repair_reference",
]

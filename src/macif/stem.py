"""One stem: straighten it, cut it into sections, fit a circle per section, correct (MACiF).

:func:`fit_stem` is the library's main entry point for a single stem. With ``method="macif"``
every section is first fitted with HyperRLTS and then corrected by stem continuity
(:mod:`macif.continuity`); with a baseline method (``"lsq"``, ``"rht"``, ``"3dfin"``,
``"hyper_rlts"``) every section is fitted with that method and nothing is corrected, as the
paper's baselines (section 3.5).

References
----------
Prendes, C., et al. "Tree stem diameter estimation using inexpensive UAV photogrammetric data
and Monte Carlo methods" (the MACiF paper), sections 3.3-3.5; the method as implemented here:
``docs/algorithms.md`` sections 1, 3 and 5.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from ._typing import FloatArray
from ._validation import check_choice, check_finite, check_positive, check_seed, check_xyz
from ._version import __version__
from .cloud import PointCloud
from .continuity import MacifParams, correct_sections
from .errors import InvalidInputError
from .fit import CircleFit, canonical_method, fit_circle
from .fit.hyper_rlts import SpawnedSeed, fit_circle_hyper_rlts
from .fit.quality import checked_section_quality, section_quality
from .io import check_projected_crs
from .isolation import ISOLATE_CHOICES, MIN_RIM_CONTRAST, StemIsolation, isolate_stem, rim_contrast
from .robust import robust_line
from .sections import BREAST_HEIGHT_M, SECTION_STEP_M, SECTION_THICKNESS_M, section_grid
from .table import Table

logger = logging.getLogger(__name__)

#: Methods of :func:`fit_stem`: MACiF and the paper's baselines.
STEM_METHODS: tuple[str, ...] = ("macif", "lsq", "rht", "3dfin", "hyper_rlts")


def stem_method(method: str) -> str:
    """The canonical name of a :data:`STEM_METHODS` method, whatever its case or alias.

    >>> stem_method("MACiF"), stem_method("hyper-rlts")
    ('macif', 'hyper_rlts')
    """
    name = method.strip().lower() if isinstance(method, str) else None
    if name is not None and name != "macif":
        try:
            name = canonical_method(name)
        except InvalidInputError:
            name = None
    if name not in STEM_METHODS:
        raise InvalidInputError(
            f"unknown method {method!r}; choose one of {', '.join(STEM_METHODS)}"
        )
    return name


#: An interpolated DBH uses good sections at most this far from breast height, metres.
DBH_INTERP_MAX_M = 0.5

#: Axis estimation (``align="auto"``): slab thickness, metres; minimum length of valid slabs
#: before a tilt is trusted, metres; minimum tilt that is corrected, degrees.
AXIS_SLAB_M = 0.3
#: Points of a slab the axis's HyperRLTS search sees at most (a seeded sample).
AXIS_MAX_FIT_POINTS = 2000
AXIS_MIN_LENGTH_M = 1.5
AXIS_MIN_TILT_DEG = 1.0

# spawn-key streams of the per-section generators (see _section_seed)
_STREAM_INITIAL, _STREAM_MC, _STREAM_AXIS, _STREAM_ISOLATE = 0, 1, 2, 3
_KEY_OFFSET = 1 << 20

#: Section statuses whose circle counts as measured (what ``n_sections_ok`` counts, what the
#: profile, taper and volume use): a reference, accepted, corrected or (baseline) fitted circle.
GOOD_STATUSES: tuple[str, ...] = ("reference", "accepted", "corrected", "fitted")

SECTION_COLUMNS: tuple[str, ...] = (
    "z_m", "x_m", "y_m", "radius_m", "diameter_m", "n_points", "rmse_m", "iou_ref", "status",
    "sector_occupancy_pct", "inner_points", "arc_coverage", "rim_contrast",
    "initial_x_m", "initial_y_m", "initial_radius_m",
)  # fmt: skip


@dataclass(frozen=True)
class StemFrame:
    """The straightening of a stem: heights are measured along the axis from the ground.

    A point ``p`` maps to ``rotation @ (p - pivot_m) + pivot_m``; ``pivot_m`` is the axis point at
    ground level (z = 0), so heights stay heights above ground.

    Attributes
    ----------
    pivot_m : ndarray of shape (3,)
        Axis point at z = 0, metres.
    rotation : ndarray of shape (3, 3)
        Rotation taking the axis direction to +z (identity when not aligned).
    lean_deg : float
        Axis angle from the vertical, degrees (NaN when the stem is too short to tell).
    lean_azimuth_deg : float
        Direction of the lean, degrees counted from +x towards +y (NaN when unknown).
    aligned : bool
        Whether the points were rotated.
    """

    pivot_m: FloatArray
    rotation: FloatArray
    lean_deg: float
    lean_azimuth_deg: float
    aligned: bool

    def forward(self, xyz: FloatArray) -> FloatArray:
        """Points into the straightened frame (a new array)."""
        if not self.aligned:
            return xyz.copy()
        return (xyz - self.pivot_m) @ self.rotation.T + self.pivot_m

    def backward(self, xyz: FloatArray) -> FloatArray:
        """Points from the straightened frame back to the input frame (a new array)."""
        if not self.aligned:
            return xyz.copy()
        return (xyz - self.pivot_m) @ self.rotation + self.pivot_m


def _rotation_to_z(direction: FloatArray) -> FloatArray:
    """Rotation matrix taking the unit vector ``direction`` (z > 0) to +z (Rodrigues)."""
    d = direction / np.linalg.norm(direction)
    v = np.cross(d, [0.0, 0.0, 1.0])
    s, c = float(np.linalg.norm(v)), float(d[2])
    if s < 1e-15:
        return np.eye(3)
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]]) / s
    return np.eye(3) + s * k + (1 - c) * (k @ k)


def _section_seed(entropy: int, stream: int, key: int) -> SpawnedSeed:
    """The seed of a section's (or the axis's, the isolation's) generator in one stream."""
    return SpawnedSeed(entropy, (stream, key + _KEY_OFFSET))


def _section_rng(entropy: int, stream: int, key: int) -> np.random.Generator:
    # what np.random.default_rng(seed_sequence) builds, without its argument dispatch (~5 us)
    return _section_seed(entropy, stream, key).generator()


class _LazySectionRngs(Sequence[np.random.Generator]):
    """Every section's generator of one stream, created when first used (most sections never
    need their Monte Carlo generator, and creating one costs ~30 us)."""

    def __init__(self, entropy: int, stream: int, keys: npt.NDArray[np.int64]) -> None:
        self._entropy, self._stream, self._keys = entropy, stream, keys
        self._made: dict[int, np.random.Generator] = {}

    def __len__(self) -> int:
        return len(self._keys)

    def __getitem__(self, i: int) -> np.random.Generator:  # type: ignore[override]
        if i not in self._made:
            self._made[i] = _section_rng(self._entropy, self._stream, int(self._keys[i]))
        return self._made[i]


def estimate_axis(
    xyz: FloatArray, *, entropy: int, align: Literal["auto", "none", "pca"] = "auto"
) -> StemFrame:
    """Robust stem axis from coarse slabs; rotate only when the stem is long enough to tell.

    The points are cut into ``AXIS_SLAB_M`` (0.3 m) slabs; each slab with at least 10 points is
    fitted with HyperRLTS (radius at most 1 m) and kept when its circle covers at least 30 % of
    its perimeter; lines of centre x and y over height are fitted with robust-z rejection of
    outlying slabs. The tilt is trusted when the kept slabs span at least ``AXIS_MIN_LENGTH_M``
    (1.5 m), and corrected (``align="auto"``) when it is at least ``AXIS_MIN_TILT_DEG`` (1 deg);
    a 0.4 m slice is never tipped over. ``align="pca"`` rotates the first principal axis of all
    points to z, as the paper does (section 3.3); ``"none"`` never rotates.
    """
    nan = math.nan
    identity = StemFrame(np.zeros(3), np.eye(3), nan, nan, False)
    if len(xyz) < 3:
        return identity
    if align == "pca":
        centred = xyz - xyz.mean(axis=0)
        direction = np.linalg.svd(centred, full_matrices=False)[2][0]
        direction = direction if direction[2] >= 0 else -direction
    else:
        z = xyz[:, 2]
        z0 = max(float(z.min()), 0.0) if len(z) else 0.0
        n_slabs = int(np.ceil((float(z.max()) - z0) / AXIS_SLAB_M)) if len(z) else 0
        if n_slabs < 2:
            return identity
        order = np.argsort(z, kind="stable")
        bounds = np.searchsorted(z[order], z0 + AXIS_SLAB_M * np.arange(n_slabs + 1))
        zc, xc, yc = [], [], []
        for i in range(n_slabs):
            pts = xyz[order[bounds[i] : bounds[i + 1]]]
            if len(pts) < 10:
                continue
            f = fit_circle_hyper_rlts(
                pts[:, :2],
                r_max_m=1.0,
                max_points=AXIS_MAX_FIT_POINTS,
                rng=_section_seed(entropy, _STREAM_AXIS, i),
            )
            if (
                f.success
                and section_quality(pts[:, :2], f.x_m, f.y_m, f.radius_m)["arc_coverage"] >= 0.3
            ):
                zc.append(float(pts[:, 2].mean()))
                xc.append(f.x_m)
                yc.append(f.y_m)
        if len(zc) < 3:
            return identity
        zc_a, xc_a, yc_a = np.array(zc), np.array(xc), np.array(yc)
        x0, sx, keep_x = robust_line(zc_a, xc_a)
        y0, sy, keep_y = robust_line(zc_a, yc_a)
        kept = zc_a[keep_x & keep_y]
        if kept.size < 3 or np.ptp(kept) < AXIS_MIN_LENGTH_M:
            return identity
        direction = np.array([sx, sy, 1.0])
    direction = direction / np.linalg.norm(direction)
    lean = math.degrees(math.acos(min(1.0, float(direction[2]))))
    azimuth = math.degrees(math.atan2(direction[1], direction[0])) % 360.0
    if align == "pca":
        centroid = xyz.mean(axis=0)
        t = -centroid[2] / direction[2]
        pivot = centroid + t * direction
    else:
        pivot = np.array([x0, y0, 0.0])
    rotate = align == "pca" or (align == "auto" and lean >= AXIS_MIN_TILT_DEG)
    rotation = _rotation_to_z(direction) if rotate else np.eye(3)
    return StemFrame(pivot, rotation, lean, azimuth, rotate)


@dataclass(frozen=True)
class StemResult:
    """DBH, centre, lean, taper, volume and the section profile of one stem.

    Attributes
    ----------
    dbh_m : float
        Diameter at breast height, metres (NaN when ``dbh_status == "failed"``).
    dbh_status : {"measured", "corrected", "interpolated", "failed"}
        "measured": the breast-height circle is a reference, accepted or fitted circle;
        "corrected": MACiF replaced it; "interpolated": the section was carried, empty or failed
        and DBH comes from good sections within 0.5 m (``DBH_INTERP_MAX_M``); "failed": nothing
        to measure, or a circle without the evidence :func:`breast_height_estimate` asks for
        (the message says which).
    dbh_quality : {"good", "wide_interval", "one_sided", "few_sections", "low_support", "none"}
        How much to trust the DBH (:func:`breast_height_estimate`); "wide_interval" for one that
        would be "good" but whose 95 % interval reaches farther than 10 % of it
        (:func:`interval_grade`); "none" when failed.
    unchecked_dbh_m : float
        The DBH before the evidence check: ``dbh_m``, or the circle the check rejected (for
        comparisons that include every prediction regardless of its quality, as the MACiF
        paper's tables do); NaN when there was no circle at all.
    dbh_ci_low_m, dbh_ci_high_m : float
        95 % interval of the tape DBH (girth / pi), metres (:func:`dbh_interval`); NaN when the
        DBH failed.
    x_m, y_m : float
        Stem centre at breast height, metres, in the frame of the input (the file frame for a
        :class:`~macif.cloud.PointCloud`).
    lean_deg, lean_azimuth_deg : float
        Stem axis angle from the vertical and its direction (from +x towards +y), degrees.
    taper_m_per_m : float
        Slope of the final diameter over height (usually negative), metres per metre.
    volume_m3 : float
        ``sum(pi r^2 * step)`` over the covered height, gaps interpolated, cubic metres.
    z_min_m, z_max_m : float
        Height range of the measured sections, metres.
    method, seed, params, version, message
        How the result was made (``params`` holds every parameter used) and why it failed.
    sections : Table
        One row per section (columns :data:`SECTION_COLUMNS`).
    axis : StemFrame
        The straightening that was applied.
    """

    dbh_m: float
    dbh_status: str
    dbh_quality: str
    unchecked_dbh_m: float
    dbh_ci_low_m: float
    dbh_ci_high_m: float
    x_m: float
    y_m: float
    lean_deg: float
    lean_azimuth_deg: float
    taper_m_per_m: float
    volume_m3: float
    z_min_m: float
    z_max_m: float
    method: str
    seed: int
    params: dict[str, Any]
    version: str
    message: str
    sections: Table
    axis: StemFrame = field(repr=False)
    isolation: StemIsolation | None = field(default=None, repr=False)

    def status_counts(self) -> dict[str, int]:
        """Number of sections per status."""
        values, counts = np.unique(
            np.asarray(self.sections["status"], dtype=str), return_counts=True
        )
        return {str(v): int(c) for v, c in zip(values, counts)}

    def isolation_summary(self) -> dict[str, Any]:
        """Whether the stem was isolated, its radius at breast height (metres) and why not."""
        iso = self.isolation
        if iso is None:
            return {"used": False, "found": False, "radius_m": None, "message": ""}
        radius = (
            float(iso.circle_at(np.array([self.params["breast_height_m"]]))[2][0])
            if iso.found
            else None
        )
        return {"used": True, "found": iso.found, "radius_m": radius, "message": iso.message}

    def to_dict(self) -> dict[str, Any]:
        """The result as a JSON object (``macif stem --json``; NaN as None)."""

        def plain(v: Any) -> Any:
            if isinstance(v, (float, np.floating)):
                return float(v) if math.isfinite(v) else None
            return v

        out = {
            "dbh_m": plain(self.dbh_m),
            "dbh_status": self.dbh_status,
            "dbh_quality": self.dbh_quality,
            "unchecked_dbh_m": plain(self.unchecked_dbh_m),
            "dbh_ci_low_m": plain(self.dbh_ci_low_m),
            "dbh_ci_high_m": plain(self.dbh_ci_high_m),
            "x_m": plain(self.x_m),
            "y_m": plain(self.y_m),
            "method": self.method,
            "seed": self.seed,
            "version": self.version,
            "lean_deg": plain(self.lean_deg),
            "lean_azimuth_deg": plain(self.lean_azimuth_deg),
            "taper_m_per_m": plain(self.taper_m_per_m),
            "volume_m3": plain(self.volume_m3),
            "z_min_m": plain(self.z_min_m),
            "z_max_m": plain(self.z_max_m),
            "message": self.message,
            "isolation": self.isolation_summary(),
            "status_counts": self.status_counts(),
            "params": {k: plain(v) for k, v in self.params.items()},
            "sections": self.sections.rows(),
        }
        return out


def input_points(cloud_or_xyz: PointCloud | npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Points with z = height above ground (a new array) and the x/y offset of the output frame."""
    if isinstance(cloud_or_xyz, PointCloud):
        check_projected_crs(cloud_or_xyz.crs_wkt, cloud_or_xyz.source, cloud_or_xyz.las_header)
        xyz = np.array(cloud_or_xyz.xyz, dtype=np.float64)
        hfield = cloud_or_xyz.height_field
        if hfield is not None:
            xyz[:, 2] = np.asarray(cloud_or_xyz.attributes[hfield], dtype=np.float64)
        offset = np.array([cloud_or_xyz.offset[0], cloud_or_xyz.offset[1], 0.0])
        return xyz, offset
    return check_xyz(cloud_or_xyz, name="stem points"), np.zeros(3)


def _interp_good(z: FloatArray, values: FloatArray, good: np.ndarray, at: FloatArray) -> FloatArray:
    """Linear interpolation of ``values[good]`` over height at ``at`` (NaN outside their range)."""
    if not good.any():
        return np.full(len(at), np.nan)
    zg = z[good]
    out = np.interp(at, zg, values[good])
    return np.where((at >= zg.min()) & (at <= zg.max()), out, np.nan)


#: Evidence a DBH needs (:func:`breast_height_estimate`): good sections within this distance of
#: breast height, metres ...
DBH_NEIGHBOUR_SPAN_M = 0.35
#: ... at least this many of them, and this share of them, with radii within
#: ``DBH_NEIGHBOUR_RADIUS_TOL`` of the DBH's ...
DBH_MIN_NEIGHBOURS = 2
DBH_MIN_AGREEING_SHARE = 0.5
DBH_NEIGHBOUR_RADIUS_TOL = 0.15
#: ... the circle's arc coverage (FSCT CCI, 0-1) at least this (bark on its rim) ...
DBH_MIN_COVERAGE = 0.15
#: ... and its IoU with the isolated stem at least this, when the stem was isolated.
DBH_MIN_ISOLATION_IOU = 0.5
#: Quality grades: fewer good neighbours than this are "few_sections", a coverage below the
#: first value "low_support", below the second "one_sided".
DBH_GOOD_NEIGHBOURS = 6
DBH_COVERAGE_GRADES = (0.25, 0.6)
#: A "good" DBH whose 95 % interval (:func:`dbh_interval`) reaches farther than this share of
#: the DBH on either side is graded "wide_interval" instead: its sections near breast height
#: scatter (or are sparse), so the number is not one to take without its interval. 0.10 flags
#: 9 of the 323 "good" DBHs of the paper datasets (seeds 0 and 1), the TreeScope slices,
#: pine.laz, the synthetic TLS, UAV and conifer plots (rng 0 and 1) and pine_plot (their
#: median half-width 1.7 %, 90th percentile 7 %).
DBH_GOOD_MAX_HALF_WIDTH = 0.10


#: The 95 % DBH interval (:func:`dbh_interval`, ``docs/algorithms.md`` section 5.1): the
#: normal quantile ...
DBH_CI_Z = 1.959964
#: ... the model error of a circle for the tape DBH (rough, elliptic bark), a share of the DBH ...
DBH_CI_MODEL = 0.005
#: ... the error of a one-sided view, a share of the DBH per unit of missing arc coverage ...
DBH_CI_SIDE = 0.02
#: ... the weight of the bark roughness (twice the point RMSE of the breast-height circle) ...
DBH_CI_ROUGH = 0.35
#: ... and the factor on the profile's spread for an interpolated DBH.
DBH_CI_INTERP = 2.0


@dataclass(frozen=True)
class BreastHeight:
    """The DBH of a stem profile, its status, quality grade and why it failed (metres)."""

    dbh_m: float
    x_m: float
    y_m: float
    status: str
    quality: str
    message: str = ""
    #: The DBH before the evidence check (NaN when there was no circle at all).
    unchecked_dbh_m: float = math.nan

    @classmethod
    def failed(cls, message: str, unchecked_dbh_m: float = math.nan) -> BreastHeight:
        return cls(math.nan, math.nan, math.nan, "failed", "none", message, unchecked_dbh_m)


def breast_height_estimate(
    z_m: FloatArray,
    circles: FloatArray,
    status: npt.ArrayLike,
    good: np.ndarray,
    arc_coverage: FloatArray,
    bh: int,
    *,
    rim_contrast: FloatArray | None = None,
    isolation: StemIsolation | None = None,
    offset_m: FloatArray | None = None,
) -> BreastHeight:
    """The DBH rule: the breast-height circle, or one interpolated from good sections near it,
    kept only with evidence.

    Parameters
    ----------
    z_m : ndarray of shape (n,)
        Section heights, metres.
    circles : ndarray of shape (n, 3)
        Final ``x, y, radius`` of every section, metres (x, y in the output frame).
    status : array-like of str, shape (n,)
        Section statuses; ``good`` marks the usable ones.
    arc_coverage : ndarray of shape (n,)
        Arc coverage (0-1) of each final circle over its section's points.
    bh : int
        Index of the breast-height section.
    rim_contrast : ndarray of shape (n,), optional
        :func:`macif.isolation.rim_contrast` of each final circle (bark is a sharp rim).
    isolation : StemIsolation, optional
        The isolated stem (in the output frame less ``offset_m``), when one was found.

    Returns
    -------
    BreastHeight
        "measured" / "corrected": the breast-height section's circle is good; "interpolated":
        from good sections within ``DBH_INTERP_MAX_M``. Any of them becomes "failed" (with the
        reason) unless: at least ``DBH_MIN_NEIGHBOURS`` good sections within
        ``DBH_NEIGHBOUR_SPAN_M``, and ``DBH_MIN_AGREEING_SHARE`` of those, have radii within
        ``DBH_NEIGHBOUR_RADIUS_TOL`` of the DBH's,
        the circle's arc coverage (the best of those neighbours' for an interpolated DBH) is at
        least ``DBH_MIN_COVERAGE``, the median rim contrast of those sections is at least
        :data:`macif.isolation.MIN_RIM_CONTRAST` (a haze of needles has no sharp rim), and it overlaps the isolated stem by at least
        ``DBH_MIN_ISOLATION_IOU`` (IoU). The quality grade is "low_support" below the first of
        ``DBH_COVERAGE_GRADES``, "few_sections" with fewer than ``DBH_GOOD_NEIGHBOURS`` consistent
        neighbours, "one_sided" below the second grade, else "good".
    """
    status = np.asarray(status).astype(str)
    near = good & (np.abs(z_m - z_m[bh]) <= DBH_INTERP_MAX_M)
    if good[bh]:
        kind = "corrected" if status[bh] == "corrected" else "measured"
        x, y, r = (float(v) for v in circles[bh])
        coverage = float(arc_coverage[bh])
    elif near.any():
        x, y, r = (float(_interp_good(z_m, circles[:, k], near, z_m[bh : bh + 1])[0]) for k in range(3))
        if not math.isfinite(r):
            return BreastHeight.failed(
                f"no usable circle on both sides within {DBH_INTERP_MAX_M:g} m of breast height "
                f"({status[bh]} section)"
            )
        kind = "interpolated"
        coverage = float(np.nanmax(arc_coverage[near])) if np.isfinite(arc_coverage[near]).any() else math.nan
    else:
        return BreastHeight.failed(
            f"no usable circle within {DBH_INTERP_MAX_M:g} m of breast height ({status[bh]} section)"
        )
    span = good & (np.abs(z_m - z_m[bh]) <= DBH_NEIGHBOUR_SPAN_M)
    consistent = int(np.sum(np.abs(circles[span, 2] / r - 1) <= DBH_NEIGHBOUR_RADIUS_TOL))
    why = ""
    if consistent < max(DBH_MIN_NEIGHBOURS, DBH_MIN_AGREEING_SHARE * int(span.sum())):
        why = (
            f"only {consistent} of {int(span.sum())} good sections within {DBH_NEIGHBOUR_SPAN_M:g} m "
            f"of breast height agree with its {200 * r:.1f} cm circle (a DBH needs at least "
            f"{DBH_MIN_NEIGHBOURS} of them, and at least {DBH_MIN_AGREEING_SHARE:.0%})"
        )
    elif not coverage >= DBH_MIN_COVERAGE:
        why = f"the {200 * r:.1f} cm breast-height circle has almost no points on its rim (arc coverage {coverage:.2f})"
    elif rim_contrast is not None and not np.nanmedian(rim_contrast[span]) >= MIN_RIM_CONTRAST:
        why = (
            f"the {200 * r:.1f} cm breast-height circle has no sharp rim of bark (rim contrast "
            f"{np.nanmedian(rim_contrast[span]):.1f}, a stem has at least {MIN_RIM_CONTRAST:g})"
        )
    elif isolation is not None:
        off = np.zeros(2) if offset_m is None else np.asarray(offset_m, dtype=np.float64)[:2]
        iou = isolation.agreement(x - off[0], y - off[1], r, float(z_m[bh]))
        if not iou >= DBH_MIN_ISOLATION_IOU:
            iso_r = float(isolation.circle_at(np.array([z_m[bh]]))[2][0])
            why = (
                f"the {200 * r:.1f} cm breast-height circle disagrees with the isolated stem "
                f"({200 * iso_r:.1f} cm; IoU {iou:.2f})"
            )
    if why:
        return BreastHeight.failed(f"{kind} DBH rejected: {why}", 2 * r)
    if coverage < DBH_COVERAGE_GRADES[0]:
        quality = "low_support"
    elif consistent < DBH_GOOD_NEIGHBOURS:
        quality = "few_sections"
    elif coverage < DBH_COVERAGE_GRADES[1]:
        quality = "one_sided"
    else:
        quality = "good"
    return BreastHeight(2 * r, x, y, kind, quality, "", 2 * r)


@dataclass(frozen=True)
class IntervalEvidence:
    """What a DBH's 95 % interval reads from a section table (:func:`interval_evidence`).

    Attributes
    ----------
    spread_m : float
        Spread of the good sections' diameters near breast height around their line, metres.
    coverage : float
        Arc coverage of the breast-height circle (0-1).
    roughness_m : float
        Twice the breast-height circle's point RMSE, metres.
    interpolated : bool
        Whether the DBH was interpolated.
    """

    spread_m: float
    coverage: float
    roughness_m: float
    interpolated: bool


def interval_grade(quality: str, dbh_m: float, interval_m: tuple[float, float]) -> str:
    """``quality``, or "wide_interval" for a "good" DBH whose 95 % interval ``(low, high)``
    (metres) reaches farther than :data:`DBH_GOOD_MAX_HALF_WIDTH` of ``dbh_m`` on either side.

    >>> interval_grade("good", 0.30, (0.29, 0.31)), interval_grade("good", 0.30, (0.25, 0.34))
    ('good', 'wide_interval')
    """
    if quality != "good":
        return quality
    reach = max(dbh_m - interval_m[0], interval_m[1] - dbh_m)
    return "wide_interval" if reach > DBH_GOOD_MAX_HALF_WIDTH * dbh_m else quality


def interval_evidence(sections: Table, breast_height_m: float, dbh_status: str) -> IntervalEvidence:
    """The evidence :func:`dbh_interval` reads from a stem's section table (see there)."""
    z = np.asarray(sections["z_m"], dtype=np.float64)
    d = np.asarray(sections["diameter_m"], dtype=np.float64)
    good = np.isin(np.asarray(sections["status"]).astype(str), GOOD_STATUSES) & np.isfinite(d)
    span = good & (np.abs(z - breast_height_m) <= DBH_NEIGHBOUR_SPAN_M)
    n = int(span.sum())
    if n >= 3:
        line = np.polyval(np.polyfit(z[span], d[span], 1), z[span])
        spread = math.sqrt(float(np.sum((d[span] - line) ** 2)) / (n - 2) * (1 + 1 / n))
    else:
        spread = float(np.std(d[span], ddof=1)) if n == 2 else 0.0
    bh = int(np.argmin(np.abs(z - breast_height_m)))
    near = good & (np.abs(z - breast_height_m) <= DBH_INTERP_MAX_M)
    pick = near if dbh_status == "interpolated" else (np.arange(len(z)) == bh)
    cover = np.asarray(sections["arc_coverage"], dtype=np.float64)[pick]
    rmse = np.asarray(sections["rmse_m"], dtype=np.float64)[pick]
    coverage = float(np.nanmax(cover)) if np.isfinite(cover).any() else 0.0
    roughness = 2 * float(np.nanmedian(rmse)) if np.isfinite(rmse).any() else 0.0
    return IntervalEvidence(spread, min(coverage, 1.0), roughness, dbh_status == "interpolated")


def interval_bounds(
    dbh_m: npt.ArrayLike,
    spread_m: npt.ArrayLike,
    coverage: npt.ArrayLike,
    roughness_m: npt.ArrayLike,
    interpolated: npt.ArrayLike,
    *,
    model: float = DBH_CI_MODEL,
    side: float = DBH_CI_SIDE,
    rough: float = DBH_CI_ROUGH,
    interp: float = DBH_CI_INTERP,
) -> tuple[FloatArray, FloatArray]:
    """Lower and upper bounds of the 95 % DBH interval from its evidence (:func:`dbh_interval`),
    element-wise over arrays (metres)."""
    d = np.asarray(dbh_m, dtype=np.float64)
    f = np.where(np.asarray(interpolated, dtype=bool), interp, 1.0)
    half = DBH_CI_Z * np.sqrt(
        (f * np.asarray(spread_m)) ** 2 + (model * d) ** 2
        + (side * (1 - np.asarray(coverage)) * d) ** 2 + (rough * np.asarray(roughness_m)) ** 2
    )  # fmt: skip
    return d - half, d + half


def dbh_interval(
    sections: Table,
    breast_height_m: float,
    dbh_m: float,
    dbh_status: str,
    **constants: float,
) -> tuple[float, float]:
    """The 95 % interval of the tape DBH (girth / pi) from a stem's section profile, metres.

    ``half_width = z * sqrt((f * s)^2 + (model * dbh)^2 + (side * (1 - c) * dbh)^2
    + (rough * R)^2)``: ``s`` is the spread of
    the good sections' diameters within ``DBH_NEIGHBOUR_SPAN_M`` of breast height around their
    straight line over height (residual standard deviation, inflated by ``sqrt(1 + 1/n)`` for
    ``n`` sections; the standard deviation of two sections; 0 for one), ``f`` is ``interp`` for
    an interpolated DBH and 1 otherwise, ``c`` the breast-height circle's arc coverage (the
    best of the good sections within ``DBH_INTERP_MAX_M`` when interpolated) and ``R`` twice
    its point RMSE (their median when interpolated), sensor noise and bark roughness together.
    No refit: the section table is all it reads (:func:`interval_evidence`, then
    :func:`interval_bounds`).

    Parameters
    ----------
    sections : Table
        The section table of :func:`fit_stem` (``z_m``, ``diameter_m``, ``status``,
        ``arc_coverage``, ``rmse_m``; metres).
    breast_height_m : float
        Breast height, metres.
    dbh_m : float
        The DBH, metres.
    dbh_status : str
        The DBH's status; "failed" (or a NaN DBH) gives NaN bounds.
    **constants : float
        ``model``, ``side``, ``rough``, ``interp`` (defaults ``DBH_CI_MODEL``, ``DBH_CI_SIDE``,
        ``DBH_CI_ROUGH``, ``DBH_CI_INTERP``, calibrated by ``benchmarks/intervals.py``).

    Returns
    -------
    (float, float)
        Lower and upper bound, metres.
    """
    if dbh_status == "failed" or not math.isfinite(dbh_m) or not len(sections):
        return math.nan, math.nan
    e = interval_evidence(sections, breast_height_m, dbh_status)
    low, high = interval_bounds(dbh_m, e.spread_m, e.coverage, e.roughness_m, e.interpolated, **constants)
    return float(low), float(high)


def fit_stem(
    cloud_or_xyz: PointCloud | npt.ArrayLike,
    method: str = "macif",
    *,
    seed: int | None = 0,
    breast_height: float = BREAST_HEIGHT_M,
    thickness_m: float = SECTION_THICKNESS_M,
    step_m: float = SECTION_STEP_M,
    align: Literal["auto", "none", "pca"] = "auto",
    isolate: Literal["auto", "none"] = "auto",
    params: MacifParams | dict[str, Any] | None = None,
) -> StemResult:
    """Measure one stem: DBH, centre, lean, taper, volume and the section profile.

    Parameters
    ----------
    cloud_or_xyz : PointCloud or array-like of shape (n_points, 3)
        The stem's points, metres, z = height above ground. For a PointCloud with a height
        attribute (:attr:`~macif.cloud.PointCloud.height_field`) that attribute is z, and x/y
        outputs are in the file frame (``+ offset``). Never modified.
    method : {"macif", "lsq", "rht", "3dfin", "hyper_rlts"}, default="macif"
        MACiF, or a baseline that fits every section and corrects nothing (``"hyper-rlts"`` is
        accepted too).
    seed : int or None, default=0
        Seed of every random choice; each section gets its own generator derived from the seed
        and the section's grid index, so results do not depend on processing order. None draws
        fresh entropy (recorded in ``result.seed``).
    breast_height : float, default=1.3
        Height of the DBH section's centre, metres.
    thickness_m, step_m : float, default=0.07, 0.035
        Section thickness and spacing, metres (paper section 3.3).
    align : {"auto", "none", "pca"}, default="auto"
        Stem straightening (:func:`estimate_axis`).
    isolate : {"auto", "none"}, default="auto"
        Stem isolation before any fit (:func:`macif.isolation.isolate_stem`): ``"auto"`` finds
        the stem among branches and needles by where surface normals meet, slab after slab, and
        fits only the points in an annulus around it (all points when no stem is found);
        ``"none"`` fits every point, as the MACiF paper does.
    params : MacifParams or dict, optional
        MACiF parameters (a dict overrides the defaults); also the HyperRLTS options of the
        ``hyper_rlts`` baseline are taken from it.

    Returns
    -------
    StemResult
        Numerical failure (no points at breast height, nothing fittable) is a result with
        ``dbh_status="failed"`` and a message, never an exception.

    Raises
    ------
    InvalidInputError
        On unusable input: wrong shape, NaN, unknown method or option.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(1)
    >>> t, z = rng.uniform(0, 2 * np.pi, 6000), rng.uniform(0.5, 2.5, 6000)
    >>> xyz = np.c_[0.15 * np.cos(t), 0.15 * np.sin(t), z]
    >>> res = fit_stem(xyz, seed=0)
    >>> round(res.dbh_m, 3), res.dbh_status
    (0.3, 'measured')
    """
    s = _stem_settings(method, seed, breast_height, thickness_m, step_m, align, isolate, params)
    xyz, offset = input_points(cloud_or_xyz)
    xyz, isolation = _isolate(xyz, s)
    axis = estimate_axis(xyz, entropy=s.seed, align=align)
    pts = axis.forward(xyz)
    z = pts[:, 2]
    z_lo = max(float(z.min()), 0.0) if len(z) else 0.0
    z_hi = float(z.max()) if len(z) else -1.0
    grid = section_grid(
        z_lo, z_hi, thickness_m=s.thickness_m, step_m=s.step_m, breast_height_m=s.breast_height
    )
    centers = grid.centers_m
    keys = np.rint((centers - s.breast_height) / s.step_m).astype(np.int64)
    sections_xy = [pts[m, :2] for m in grid.members(z)]
    n_sec = len(centers)

    initial = _initial_fits(sections_xy, keys, s)
    init = np.array([[f.x_m, f.y_m, f.radius_m] for f in initial], dtype=np.float64).reshape(
        n_sec, 3
    )
    init_ok = np.isfinite(init).all(axis=1) & (init[:, 2] > 0)
    init[~init_ok] = np.nan
    final, status, iou_ref, known = _corrected(sections_xy, centers, keys, initial, init, init_ok, s)
    quality, rmse = _section_quality(sections_xy, final, s.mparams.h_frac, known)

    # back to the input frame (and the file frame for a PointCloud)
    fx, fy = _to_input_frame(final[:, :2], centers, axis, offset)
    ix, iy = _to_input_frame(init[:, :2], centers, axis, offset)
    sections = Table({
        "z_m": centers, "x_m": fx, "y_m": fy, "radius_m": final[:, 2], "diameter_m": 2 * final[:, 2],
        "n_points": np.array([len(xy) for xy in sections_xy], dtype=np.int64), "rmse_m": rmse,
        "iou_ref": iou_ref, "status": np.asarray(status, dtype=object),
        **quality, "initial_x_m": ix, "initial_y_m": iy, "initial_radius_m": init[:, 2],
    })  # fmt: skip

    good = np.isin(status.astype(str), GOOD_STATUSES) & np.isfinite(final).all(axis=1)
    if grid.breast_height_index is None:
        dbh = BreastHeight.failed(
            f"no points around breast height {s.breast_height:g} m (stem covers z {z_lo:.2f}-{z_hi:.2f} m)"
            if len(z)
            else "the stem has no points"
        )
    else:
        dbh = breast_height_estimate(
            centers, np.c_[fx, fy, final[:, 2]], status, good, quality["arc_coverage"], grid.breast_height_index,
            rim_contrast=quality["rim_contrast"],
            isolation=isolation if isolation is not None and isolation.found else None,
            offset_m=offset,
        )  # fmt: skip
    message = dbh.message
    if not good.any() and not message:
        message = "no section could be fitted"
    profile = _profile(dbh.status, good, centers, final[:, 2], s.step_m, axis)
    ci = dbh_interval(sections, s.breast_height, dbh.dbh_m, dbh.status)
    if message:
        logger.info("fit_stem: %s", message)
    return StemResult(
        dbh_m=dbh.dbh_m, dbh_status=dbh.status, dbh_quality=interval_grade(dbh.quality, dbh.dbh_m, ci),
        unchecked_dbh_m=dbh.unchecked_dbh_m, dbh_ci_low_m=ci[0], dbh_ci_high_m=ci[1], x_m=dbh.x_m, y_m=dbh.y_m, **profile,
        method=s.method, seed=s.seed, params=s.all_params, version=__version__, message=message,
        sections=sections, axis=axis, isolation=isolation,
    )  # fmt: skip


@dataclass(frozen=True)
class _StemSettings:
    """The checked settings of one :func:`fit_stem` call."""

    method: str
    seed: int
    breast_height: float
    thickness_m: float
    step_m: float
    isolate: str
    mparams: MacifParams
    all_params: dict[str, Any]


def _stem_settings(
    method: str,
    seed: int | None,
    breast_height: float,
    thickness_m: float,
    step_m: float,
    align: str,
    isolate: str,
    params: MacifParams | dict[str, Any] | None,
) -> _StemSettings:
    """Check :func:`fit_stem`'s arguments, draw a seed for ``seed=None``, and collect the
    parameters recorded in ``result.params``."""
    method = stem_method(method)
    check_choice(align, ("auto", "none", "pca"), "align")
    check_choice(isolate, ISOLATE_CHOICES, "isolate")
    breast_height = check_finite(breast_height, "breast_height", "metres")
    thickness_m = check_positive(thickness_m, "thickness_m")
    step_m = check_positive(step_m, "step_m")
    mparams = MacifParams.from_any(params)
    checked_seed = check_seed(seed, allow_none=True)
    if checked_seed is None:
        checked_seed = int(np.random.SeedSequence().entropy % (1 << 63))  # type: ignore[operator]
    all_params: dict[str, Any] = {
        "breast_height_m": breast_height, "thickness_m": thickness_m, "step_m": step_m, "align": align,
        "isolate": isolate,
    }  # fmt: skip
    if method in ("macif", "hyper_rlts"):
        all_params.update(
            mparams.as_dict()
            if method == "macif"
            else {"n_iter": mparams.n_iter, "h_frac": mparams.h_frac}
        )
    return _StemSettings(
        method, checked_seed, breast_height, thickness_m, step_m, isolate, mparams, all_params
    )


def _isolate(xyz: FloatArray, s: _StemSettings) -> tuple[FloatArray, StemIsolation | None]:
    """The stem isolation stage: the points kept (all of them when no stem is isolated)."""
    if s.isolate != "auto" or not len(xyz):
        return xyz, None
    isolation = isolate_stem(
        xyz,
        breast_height_m=s.breast_height,
        r_max_m=s.mparams.r_max_m,
        rng=_section_rng(s.seed, _STREAM_ISOLATE, 0),
    )
    return (xyz[isolation.keep(xyz)] if isolation.found else xyz), isolation


def _initial_fits(
    sections_xy: list[FloatArray], keys: np.ndarray, s: _StemSettings
) -> list[CircleFit]:
    """The first circle of every section: HyperRLTS for MACiF, else the baseline's own fit."""
    mparams = s.mparams
    initial: list[CircleFit] = []
    for xy, key in zip(sections_xy, keys):
        if len(xy) < mparams.min_points:
            initial.append(
                CircleFit.failure(s.method, len(xy), f"fewer than {mparams.min_points} points")
            )
            continue
        # HyperRLTS builds the section's generator only if it needs more than its first draws
        seed = _section_seed(s.seed, _STREAM_INITIAL, int(key))
        if s.method == "macif":
            initial.append(
                fit_circle_hyper_rlts(
                    xy,
                    n_iter=mparams.n_iter,
                    h_frac=mparams.h_frac,
                    r_max_m=mparams.r_max_m,
                    max_points=mparams.max_fit_points,
                    rng=seed,
                )
            )
        elif s.method == "hyper_rlts":
            initial.append(
                fit_circle_hyper_rlts(xy, n_iter=mparams.n_iter, h_frac=mparams.h_frac, rng=seed)
            )
        else:
            initial.append(fit_circle(xy, s.method, seed=seed.generator()))
    return initial


def _corrected(
    sections_xy: list[FloatArray],
    centers: FloatArray,
    keys: np.ndarray,
    initial: list[CircleFit],
    init: FloatArray,
    init_ok: np.ndarray,
    s: _StemSettings,
) -> tuple[FloatArray, np.ndarray, FloatArray, Sequence[dict[str, float] | None]]:
    """Final circles ``(n, 3)``, section statuses, IoU with the reference and the quality values
    of the final circles already known (None where not): MACiF's correction
    (:func:`macif.continuity.correct_sections`), or a baseline's circles as they are."""
    if s.method == "macif":
        coverage = np.array([
            checked_section_quality(xy, *c)["arc_coverage"] if ok else np.nan
            for xy, c, ok in zip(sections_xy, init, init_ok)
        ])  # fmt: skip
        rngs = _LazySectionRngs(s.seed, _STREAM_MC, keys)
        corr = correct_sections(
            sections_xy, centers, initial, arc_coverage=coverage, rngs=rngs, params=s.mparams
        )
        final = np.c_[corr.x_m, corr.y_m, corr.radius_m]
        return final, corr.status.astype(object), corr.iou_ref, corr.quality
    n_pts = np.array([len(xy) for xy in sections_xy])
    status = np.where(
        n_pts < s.mparams.min_points, "empty", np.where(init_ok, "fitted", "failed")
    ).astype(object)
    return init.copy(), status, np.full(len(centers), np.nan), (None,) * len(centers)


def _section_quality(
    sections_xy: list[FloatArray],
    final: FloatArray,
    h_frac: float,
    known: Sequence[dict[str, float] | None],
) -> tuple[dict[str, FloatArray], FloatArray]:
    """The quality columns of the section table (NaN where a section has no circle; ``known``
    holds the section_quality values already computed, or None) and the RMSE of the ``h_frac``
    best-fitting points of each section, metres."""
    n_sec = len(final)
    quality = {"sector_occupancy_pct": np.full(n_sec, np.nan), "inner_points": np.full(n_sec, np.nan),
               "arc_coverage": np.full(n_sec, np.nan), "rim_contrast": np.full(n_sec, np.nan)}  # fmt: skip
    rmse = np.full(n_sec, np.nan)
    for i in np.flatnonzero(np.isfinite(final).all(axis=1)):
        xy, (x, y, r) = sections_xy[i], final[i].tolist()
        if len(xy):
            values = known[i]
            if values is None:
                values = checked_section_quality(xy, x, y, r)
            for k, v in values.items():
                quality[k][i] = v
            quality["rim_contrast"][i] = rim_contrast(xy, x, y, r)
            resid2 = np.sort((np.hypot(xy[:, 0] - x, xy[:, 1] - y) - r) ** 2)
            n_best = max(1, math.ceil(h_frac * len(xy)))
            rmse[i] = math.sqrt(np.add.reduce(resid2[:n_best]) / n_best)  # the mean, less overhead
    return quality, rmse


def _to_input_frame(
    xy: FloatArray, centers: FloatArray, axis: StemFrame, offset: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Section centres ``xy`` at heights ``centers`` (straightened frame) as x, y of the input
    frame (the file frame for a PointCloud)."""
    if not len(centers):
        return xy[:, 0], xy[:, 1]
    back = axis.backward(np.c_[xy, centers])[:, :2] + offset[:2]
    return back[:, 0], back[:, 1]


def _profile(
    dbh_status: str,
    good: np.ndarray,
    centers: FloatArray,
    radius: FloatArray,
    step_m: float,
    axis: StemFrame,
) -> dict[str, float]:
    """Lean, taper, volume and the height range of the good sections (:class:`StemResult`
    fields); all NaN when the DBH failed, since such a stem has no profile to report."""
    taper = volume = z_min = z_max = math.nan
    lean = (axis.lean_deg, axis.lean_azimuth_deg)
    if dbh_status == "failed":
        lean = (math.nan, math.nan)
    elif good.any():
        zg = centers[good]
        z_min, z_max = float(zg.min()), float(zg.max())
        if good.sum() >= 2 and np.ptp(zg) > 0:
            taper = float(np.polyfit(zg, 2 * radius[good], 1)[0])
        covered = (centers >= z_min) & (centers <= z_max)
        r = _interp_good(centers, radius, good, centers[covered])
        volume = float(np.sum(np.pi * r**2) * step_m)
    return {
        "lean_deg": lean[0], "lean_azimuth_deg": lean[1], "taper_m_per_m": taper,
        "volume_m3": volume, "z_min_m": z_min, "z_max_m": z_max,
    }  # fmt: skip

__all__ = [
    "GOOD_STATUSES",
    "SECTION_COLUMNS",
    "STEM_METHODS",
    "BreastHeight",
    "IntervalEvidence",
    "StemFrame",
    "StemResult",
    "breast_height_estimate",
    "dbh_interval",
    "estimate_axis",
    "fit_stem",
    "interval_bounds",
    "interval_evidence",
    "interval_grade",
    "stem_method",
]

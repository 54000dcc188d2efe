"""Conifer crowns: whorled, drooping, needled branches on a synthetic stem, seen as by TLS.

A spruce- or pine-like crown reaches down to the first whorl, 0.3-1 m above the ground, so breast
height lies inside it. Whorls of 4-7 branches follow every 0.25-0.5 m up to the top, with 0-3
thinner internodal branches between them; dead stubs sit below the first whorl. A branch is a
tapered cylinder whose axis leaves the stem surface at an elevation of -10 to +40 degrees and
droops, ``p(s) = start + s u - sag s^2 z``; its bark is sampled at the stem's density (points per
square metre of surface) and its outer part carries a haze of needles and twigs. The numbers are
not taken from the literature: they are chosen to match a real 16 m Norway spruce TLS scan
reported to the project (DBH 22.6 cm, whorls from 1 m up, needles, the stem seen as a half arc
from one scan position and holding well under half of each 7 cm slice's points).

The needle density is scaled per tree so that the stem holds a drawn share (7-30 %) of the points
of the 7 cm slice centred at 1.3 m, after visibility. Visibility is a single scan (stem and bark
points facing one scanner, nothing in the stem's shadow: the stem is a half arc) or a multi-scan
with 1-3 occluded sectors on the stem.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._typing import FloatArray, RNGLike
from ..errors import InvalidInputError
from ..sections import BREAST_HEIGHT_M, SECTION_THICKNESS_M
from .stems import LABEL_BRANCH, LABEL_CLUTTER, LABEL_STEM, SyntheticStem

logger = logging.getLogger(__name__)

#: Branches per whorl (inclusive) and internodal branches between two whorls (inclusive).
BRANCHES_PER_WHORL = (4, 7)
INTERNODAL_BRANCHES = (0, 3)
#: Branch base diameters, metres (thickest low on the tree and on thick stems).
BRANCH_DIAMETER_M = (0.005, 0.04)
#: Stems this thick at 1.3 m (metres) and thicker carry the thickest branches.
STOUT_DBH_M = 0.4
#: Elevation of a branch's base above the horizontal, degrees.
BRANCH_ELEVATION_DEG = (-10.0, 40.0)
#: Droop: the axis falls ``sag * s**2`` at distance ``s`` along it; sag per metre.
SAG_PER_M = (0.05, 0.3)
#: Radius of the needle haze around a branch's outer part, metres.
NEEDLE_TUBE_RADIUS_M = (0.05, 0.2)
#: Dead stubs below the first whorl: length and diameter, metres.
STUB_LENGTH_M, STUB_DIAMETER_M = (0.03, 0.3), (0.01, 0.03)
#: Width of an occluded sector of a multi-scan, degrees, and its height extent, metres.
GAP_WIDTH_DEG, GAP_HEIGHT_M = (30.0, 90.0), (0.5, 3.0)
#: Horizontal distance of a single scanner from the stem, metres, and its height, metres.
SCANNER_DISTANCE_M, SCANNER_HEIGHT_M = (4.0, 12.0), 1.5
#: Needle points per cubic metre of haze before calibration, per bark point per square metre.
NEEDLES_PER_M3_PER_BARK_DENSITY = 30.0


@dataclass(frozen=True)
class _StemAxis:
    """The truth table as functions of height: centre (x, y) and radius, metres."""

    z_m: FloatArray
    xy_m: FloatArray
    radius_m: FloatArray

    @classmethod
    def of(cls, stem: SyntheticStem) -> _StemAxis:
        t = stem.truth
        xy = np.c_[np.asarray(t["x_m"], float), np.asarray(t["y_m"], float)]
        return cls(np.asarray(t["z_m"], float), xy, np.asarray(t["radius_m"], float))

    def centre(self, z_m: FloatArray) -> FloatArray:
        """Stem centre at each height (clamped to the truth's range), shape (n, 2), metres."""
        return np.c_[
            np.interp(z_m, self.z_m, self.xy_m[:, 0]), np.interp(z_m, self.z_m, self.xy_m[:, 1])
        ]

    def radius(self, z_m: FloatArray) -> FloatArray:
        """Stem radius at each height, 0 above the top and below the bottom, metres."""
        return np.interp(z_m, self.z_m, self.radius_m, left=0.0, right=0.0)

    def inside(self, xyz: FloatArray) -> np.ndarray:
        """Mask of the points inside the stem."""
        d = np.hypot(*(xyz[:, :2] - self.centre(xyz[:, 2])).T)
        return d < self.radius(xyz[:, 2])


@dataclass(frozen=True)
class _Branches:
    """Tapered, drooping branches: one row per branch (arrays of shape (n,) or (n, 3))."""

    start_m: FloatArray
    azimuth_rad: FloatArray
    elevation_rad: FloatArray
    sag_per_m: FloatArray
    length_m: FloatArray
    radius_m: FloatArray
    tip_fraction: FloatArray
    #: Radius of the needle haze around the outer part, metres (0: bare).
    haze_radius_m: FloatArray

    def __len__(self) -> int:
        return len(self.length_m)

    def direction(self) -> FloatArray:
        """Unit direction at the base, shape (n, 3)."""
        a, e = self.azimuth_rad, self.elevation_rad
        return np.c_[np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)]

    def frame(self, idx: np.ndarray, s_m: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Axis point and two unit normals of branch ``idx`` at distance ``s_m``, each (n, 3)."""
        u = self.direction()[idx]
        sag = self.sag_per_m[idx] * s_m**2
        axis = self.start_m[idx] + s_m[:, None] * u
        axis[:, 2] -= sag
        tangent = u.copy()
        tangent[:, 2] -= 2 * self.sag_per_m[idx] * s_m
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        # the tangent is never vertical (its horizontal part is u's), so t x z is a normal
        n1 = np.c_[tangent[:, 1], -tangent[:, 0], np.zeros(len(idx))]
        n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
        return axis, n1, np.cross(tangent, n1)

    def radius_at(self, idx: np.ndarray, s_m: FloatArray) -> FloatArray:
        """Bark radius of branch ``idx`` at distance ``s_m``: linear taper to the tip, metres."""
        return self.radius_m[idx] * (1 - (1 - self.tip_fraction[idx]) * s_m / self.length_m[idx])

    def speed(self, idx: np.ndarray, s_m: FloatArray) -> FloatArray:
        """Arc length of the axis per metre of ``s``."""
        u = self.direction()[idx]
        return np.sqrt(u[:, 0] ** 2 + u[:, 1] ** 2 + (u[:, 2] - 2 * self.sag_per_m[idx] * s_m) ** 2)

    def grid(self, n: int = 17) -> tuple[np.ndarray, FloatArray]:
        """Branch index and distance ``s`` of ``n`` points spread evenly along each branch."""
        idx = np.repeat(np.arange(len(self)), n)
        return idx, np.tile(np.linspace(0.0, 1.0, n), len(self)) * self.length_m[idx]

    def near_height(self, z_m: float, margin_m: float) -> np.ndarray:
        """Mask of the branches whose needle haze may come within ``margin_m`` of height ``z_m``."""
        idx, s = self.grid()
        z = self.frame(idx, s)[0][:, 2].reshape(len(self), -1)
        reach = self.haze_radius_m + self.radius_m + margin_m
        return (z.min(axis=1) - reach <= z_m) & (z.max(axis=1) + reach >= z_m)

    def take(self, mask: np.ndarray) -> _Branches:
        return _Branches(*(getattr(self, f.name)[mask] for f in dataclasses.fields(self)))

    @staticmethod
    def concat(parts: list[_Branches]) -> _Branches:
        return _Branches(
            *(
                np.concatenate([getattr(p, f.name) for p in parts])
                for f in dataclasses.fields(_Branches)
            )
        )


def _on_stem(
    rng: np.random.Generator, axis: _StemAxis, z_m: FloatArray, **fields: FloatArray
) -> _Branches:
    """Branches starting on the stem surface at heights ``z_m``, pointing outwards (+-15 deg)."""
    out = fields.pop("azimuth_rad", None)
    if out is None:
        out = rng.uniform(0, 2 * np.pi, len(z_m))
    start = np.c_[
        axis.centre(z_m) + axis.radius(z_m)[:, None] * np.c_[np.cos(out), np.sin(out)], z_m
    ]
    azimuth = out + np.radians(rng.uniform(-15.0, 15.0, len(z_m)))
    return _Branches(start_m=start, azimuth_rad=azimuth, **fields)


def _live_branches(
    rng: np.random.Generator,
    axis: _StemAxis,
    first_whorl_m: float,
    whorl_spacing_m: tuple[float, float],
    max_length_m: float,
) -> tuple[_Branches, int]:
    """Whorls and internodal branches from the first whorl to the top; and the number of whorls."""
    top = float(axis.z_m[-1])
    gaps = rng.uniform(*whorl_spacing_m, int((top - first_whorl_m) / whorl_spacing_m[0]) + 2)
    whorls = first_whorl_m + np.r_[0.0, np.cumsum(gaps)]
    whorls = whorls[whorls < top - 0.1]
    heights, azimuths, scale = [], [], []
    for k, z in enumerate(whorls):
        n = int(rng.integers(BRANCHES_PER_WHORL[0], BRANCHES_PER_WHORL[1] + 1))
        spread = 2 * np.pi * (np.arange(n) + rng.normal(0, 0.15, n)) / n
        heights.append(np.full(n, z))
        azimuths.append(rng.uniform(0, 2 * np.pi) + spread)
        scale.append(np.ones(n))
        if k + 1 < len(whorls):
            m = int(rng.integers(INTERNODAL_BRANCHES[0], INTERNODAL_BRANCHES[1] + 1))
            heights.append(rng.uniform(z, whorls[k + 1], m))
            azimuths.append(rng.uniform(0, 2 * np.pi, m))
            scale.append(np.full(m, 0.5))  # internodal branches: half as thick and long
    z, s = np.concatenate(heights), np.concatenate(scale)
    # 1 at the first whorl, 0 at the top: a conical crown, thick branches low on thick stems
    low = np.clip((top - z) / max(top - first_whorl_m, 1e-9), 0, 1) ** 0.8
    dbh_m = 2 * float(axis.radius(np.array([BREAST_HEIGHT_M]))[0])
    stout = np.clip(dbh_m / STOUT_DBH_M, 0.25, 1.0)
    n = len(z)
    diameter = np.clip(
        BRANCH_DIAMETER_M[0]
        + np.diff(BRANCH_DIAMETER_M)[0] * low * stout * rng.uniform(0.7, 1.0, n) * s,
        *BRANCH_DIAMETER_M,
    )
    branches = _on_stem(
        rng,
        axis,
        z,
        azimuth_rad=np.concatenate(azimuths),
        elevation_rad=np.radians(rng.uniform(*BRANCH_ELEVATION_DEG, n)),
        sag_per_m=rng.uniform(*SAG_PER_M, n),
        length_m=(0.15 + (max_length_m - 0.15) * low * rng.uniform(0.7, 1.0, n)) * s,
        radius_m=diameter / 2,
        tip_fraction=np.full(n, 0.2),
        haze_radius_m=rng.uniform(*NEEDLE_TUBE_RADIUS_M, n),
    )
    return branches, len(whorls)


def _twigs(rng: np.random.Generator, primary: _Branches) -> _Branches:
    """Short bare secondary twigs along the outer part of branches longer than 0.4 m."""
    counts = np.where(primary.length_m > 0.4, rng.poisson(2.5 * primary.length_m), 0)
    idx = np.repeat(np.arange(len(primary)), counts)
    n = len(idx)
    at = rng.uniform(0.25, 0.9, n)
    s = at * primary.length_m[idx]
    start = primary.frame(idx, s)[0]
    side = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)
    return _Branches(
        start_m=start,
        azimuth_rad=primary.azimuth_rad[idx] + side * np.radians(rng.uniform(35, 80, n)),
        elevation_rad=np.radians(rng.uniform(-15, 15, n)),
        sag_per_m=rng.uniform(0.1, 0.5, n),
        length_m=0.05 + rng.uniform(0.05, 0.3, n) * (1 - at),
        radius_m=np.maximum(0.35 * primary.radius_at(idx, s), 0.0015),
        tip_fraction=np.full(n, 0.3),
        haze_radius_m=np.zeros(n),
    )


def _stubs(rng: np.random.Generator, axis: _StemAxis, first_whorl_m: float) -> _Branches:
    """Dead stubs (bare, straight) between 0.1 m (or the stem's foot) and the first whorl."""
    z_lo = max(0.1, float(axis.z_m[0]))
    n = int(rng.integers(3, 13)) if first_whorl_m - 0.05 > z_lo else 0
    return _on_stem(
        rng,
        axis,
        rng.uniform(z_lo, first_whorl_m - 0.05, n),
        elevation_rad=np.radians(rng.uniform(-10, 30, n)),
        sag_per_m=np.zeros(n),
        length_m=rng.uniform(*STUB_LENGTH_M, n),
        radius_m=rng.uniform(*STUB_DIAMETER_M, n) / 2,
        tip_fraction=np.full(n, 0.8),
        haze_radius_m=np.zeros(n),
    )


def _bark(
    rng: np.random.Generator,
    branches: _Branches,
    points_per_m2: float,
    decay_per_m: float,
    noise_m: float,
) -> tuple[FloatArray, FloatArray]:
    """Points uniform on the branches' bark (density ``points_per_m2 exp(-decay z)``) and their
    outward normals, each (n, 3).

    Rejection sampling on the distance ``s`` along each branch with weight radius x arc speed x
    the density decay; the angle around the axis is uniform.
    """
    n_b = len(branches)

    def weight(idx: np.ndarray, s: FloatArray) -> FloatArray:
        z = branches.frame(idx, s)[0][:, 2]
        return branches.radius_at(idx, s) * branches.speed(idx, s) * np.exp(-decay_per_m * z)

    w_max = 1.05 * weight(*branches.grid()).reshape(n_b, -1).max(axis=1) if n_b else np.empty(0)
    counts = rng.poisson(points_per_m2 * 2 * np.pi * w_max * branches.length_m)
    idx = np.repeat(np.arange(n_b), counts)
    s = rng.uniform(0, 1, len(idx)) * branches.length_m[idx]
    keep = rng.uniform(0, 1, len(idx)) * w_max[idx] < weight(idx, s)
    idx, s = idx[keep], s[keep]
    axis_pt, n1, n2 = branches.frame(idx, s)
    psi = rng.uniform(0, 2 * np.pi, len(idx))[:, None]
    normal = np.cos(psi) * n1 + np.sin(psi) * n2
    r = branches.radius_at(idx, s) + rng.normal(0, noise_m, len(idx))
    return axis_pt + r[:, None] * normal, normal


def _needles(
    rng: np.random.Generator, branches: _Branches, needles_per_m3: float, decay_per_m: float
) -> FloatArray:
    """Needle and twig haze: points in a tube around each haired branch's outer part, denser
    near the axis (radial density ~ 1 / distance) and decaying with height like the bark
    (``needles_per_m3 exp(-decay z)``), shape (n, 3)."""
    start = rng.uniform(0.2, 0.5, len(branches)) * branches.length_m
    volume = np.pi * branches.haze_radius_m**2 * (branches.length_m - start)
    idx = np.repeat(np.arange(len(branches)), rng.poisson(needles_per_m3 * volume))
    s = start[idx] + rng.uniform(0, 1, len(idx)) * (branches.length_m - start)[idx]
    axis_pt, n1, n2 = branches.frame(idx, s)
    rho = (branches.haze_radius_m[idx] * rng.uniform(0, 1, len(idx)))[:, None]
    psi = rng.uniform(0, 2 * np.pi, len(idx))[:, None]
    xyz = axis_pt + rho * (np.cos(psi) * n1 + np.sin(psi) * n2)
    return xyz[rng.uniform(0, 1, len(xyz)) < np.exp(-decay_per_m * np.maximum(xyz[:, 2], 0.0))]


@dataclass(frozen=True)
class _View:
    """What the scans see: one scanner at ``scanner_m``, or (None) every side but the stem's
    occluded sectors ``gaps`` (centre and width, rad; lowest and highest z, metres)."""

    axis: _StemAxis
    scanner_m: FloatArray | None
    gaps: tuple[tuple[float, float, float, float], ...]
    record: dict[str, Any]

    @classmethod
    def draw(cls, rng: np.random.Generator, axis: _StemAxis, one_sided: bool) -> _View:
        """One scanner ``SCANNER_DISTANCE_M`` from the stem at a random azimuth; or 1-3 spread
        (never overlapping) occluded sectors of ``GAP_WIDTH_DEG`` over ``GAP_HEIGHT_M``."""
        if one_sided:
            azimuth, distance = rng.uniform(0, 2 * np.pi), rng.uniform(*SCANNER_DISTANCE_M)
            xy = axis.centre(np.array([BREAST_HEIGHT_M]))[0] + distance * np.array(
                [math.cos(azimuth), math.sin(azimuth)]
            )
            record = {"scanner_azimuth_deg": math.degrees(azimuth), "scanner_distance_m": distance}
            return cls(axis, np.r_[xy, SCANNER_HEIGHT_M], (), {**record, "gaps": []})
        n_gaps, phase = int(rng.integers(1, 4)), rng.uniform(0, 2 * np.pi)
        gaps = []
        for k in range(n_gaps):
            centre = phase + 2 * np.pi * k / n_gaps + math.radians(rng.uniform(-15, 15))
            width = math.radians(rng.uniform(*GAP_WIDTH_DEG))
            z_mid = rng.uniform(0.3, min(float(axis.z_m[-1]), 5.0))
            half_height = rng.uniform(*GAP_HEIGHT_M) / 2
            gaps.append((centre, width, z_mid - half_height, z_mid + half_height))
        record = {
            "scanner_azimuth_deg": math.nan,
            "scanner_distance_m": math.nan,
            "gaps": [
                {
                    "azimuth_deg": math.degrees(c) % 360,
                    "width_deg": math.degrees(w),
                    "z_lo_m": lo,
                    "z_hi_m": hi,
                }
                for c, w, lo, hi in gaps
            ],
        }
        return cls(axis, None, tuple(gaps), record)

    def stem(self, xyz: FloatArray, is_stem: np.ndarray) -> np.ndarray:
        """Mask of the stem's points seen: bark facing the scanner, or outside the sectors (the
        stem cloud's other points: outside the shadow)."""
        rel = xyz[:, :2] - self.axis.centre(xyz[:, 2])
        if self.scanner_m is None:
            theta = np.arctan2(rel[:, 1], rel[:, 0])
            hidden = np.zeros(len(xyz), dtype=bool)
            for centre, width, z_lo, z_hi in self.gaps:
                off = np.abs(np.angle(np.exp(1j * (theta - centre))))
                hidden |= (off < width / 2) & (xyz[:, 2] >= z_lo) & (xyz[:, 2] <= z_hi)
            return ~(hidden & is_stem)
        faces = np.einsum("ij,ij->i", rel, self.scanner_m[:2] - xyz[:, :2]) > 0
        return np.where(is_stem, faces, self.unshadowed(xyz))

    def bark(self, xyz: FloatArray, normals: FloatArray) -> np.ndarray:
        """Mask of the branch bark seen: facing the scanner and outside the stem's shadow."""
        if self.scanner_m is None:
            return np.ones(len(xyz), dtype=bool)
        faces = np.einsum("ij,ij->i", normals, self.scanner_m - xyz) > 0
        return faces & self.unshadowed(xyz)

    def unshadowed(self, xyz: FloatArray) -> np.ndarray:
        """Mask of the points whose line of sight to the scanner misses the stem."""
        if self.scanner_m is None:
            return np.ones(len(xyz), dtype=bool)
        d = xyz - self.scanner_m
        dxy2 = np.maximum((d[:, :2] ** 2).sum(axis=1), 1e-12)
        z = xyz[:, 2]
        for _ in range(2):  # the stem centre at the height where the ray passes closest to it
            c = self.axis.centre(z) - self.scanner_m[:2]
            t = (c * d[:, :2]).sum(axis=1) / dxy2
            z = self.scanner_m[2] + np.clip(t, 0, 1) * d[:, 2]
        miss = np.hypot(*(t[:, None] * d[:, :2] - c).T)
        return ~((t > 0) & (t < 1) & (miss < self.axis.radius(z)))

    def needles(
        self, rng: np.random.Generator, branches: _Branches, per_m3: float, decay_per_m: float
    ) -> FloatArray:
        """The needle haze of ``branches`` (see :func:`_needles`) outside the stem, as seen."""
        xyz = _needles(rng, branches, per_m3, decay_per_m)
        return xyz[~self.axis.inside(xyz) & self.unshadowed(xyz)]


def _stem_share(stem_in_slice: int, others_in_slice: int) -> float:
    total = stem_in_slice + others_in_slice
    return stem_in_slice / total if total else math.nan


def _calibrate_needles(
    rng: np.random.Generator,
    in_slice: tuple[int, int, int],
    needles_in_slice: np.ndarray,
    target_share: float,
) -> tuple[np.ndarray, float]:
    """Mask thinning needles so the breast-height slice's stem share reaches ``target_share``,
    and the kept fraction (then the density factor of every other needle).

    ``in_slice`` counts the stem, bark and other visible points in the slice.
    """
    n_stem, n_bark, n_other = in_slice
    wanted = n_stem * (1 - target_share) / target_share - n_bark - n_other
    available = int(needles_in_slice.sum())
    fraction = float(np.clip(wanted / available, 0.0, 1.0)) if available else 1.0
    keep = rng.uniform(0, 1, len(needles_in_slice)) < fraction
    return keep, fraction


def _bark_density(stem: SyntheticStem) -> float:
    """The stem's bark density, points per square metre: its ``points_per_m2`` parameter, or its
    stem points over the lateral surface of its truth sections."""
    if "points_per_m2" in stem.params:
        return float(stem.params["points_per_m2"])
    z, r = np.asarray(stem.truth["z_m"], float), np.asarray(stem.truth["radius_m"], float)
    area_m2 = 2 * np.pi * float(np.sum(r)) * float(np.median(np.diff(z)))
    return float(np.count_nonzero(stem.labels == LABEL_STEM)) / area_m2


def _in_breast_height_slice(xyz: FloatArray) -> np.ndarray:
    return np.abs(xyz[:, 2] - BREAST_HEIGHT_M) <= SECTION_THICKNESS_M / 2


def _calibrated_needles(
    rng: np.random.Generator,
    view: _View,
    live: _Branches,
    visible: tuple[FloatArray, np.ndarray, FloatArray],
    bark_points_per_m2: float,
    decay_per_m: float,
    target_share: float,
) -> tuple[FloatArray, float, float]:
    """The seen needles of the live branches, at the density (the same everywhere) that gives
    the stem ``target_share`` of the breast-height slice (at most the nominal density); that
    density, points per cubic metre; and the share reached.

    ``visible`` holds the seen stem-cloud points, their labels and the seen bark. The needles of
    the branches that may reach the slice are drawn first at the nominal density and thinned;
    the others are drawn at the thinned density.
    """
    stem_xyz, stem_labels, bark = visible
    near = live.near_height(BREAST_HEIGHT_M, SECTION_THICKNESS_M / 2)
    nominal = NEEDLES_PER_M3_PER_BARK_DENSITY * bark_points_per_m2
    close = view.needles(rng, live.take(near), nominal, decay_per_m)
    at_bh = _in_breast_height_slice(stem_xyz)
    n_stem = int(np.count_nonzero(at_bh & (stem_labels == LABEL_STEM)))
    counts = (n_stem, int(_in_breast_height_slice(bark).sum()), int(at_bh.sum()) - n_stem)
    thin, fraction = _calibrate_needles(rng, counts, _in_breast_height_slice(close), target_share)
    far = view.needles(rng, live.take(~near), nominal * fraction, decay_per_m)
    needles = np.concatenate([close[thin], far])
    share = _stem_share(n_stem, sum(counts[1:]) + int(_in_breast_height_slice(needles).sum()))
    return needles, nominal * fraction, share


def with_conifer_crown(
    stem: SyntheticStem,
    *,
    rng: RNGLike = None,
    one_sided: bool | None = None,
    first_whorl_m: tuple[float, float] = (0.3, 1.0),
    whorl_spacing_m: tuple[float, float] = (0.25, 0.5),
    max_branch_length_m: float = 1.5,
    stem_share: tuple[float, float] = (0.1, 0.28),
) -> SyntheticStem:
    """The same stem (same truth) inside a branchy conifer crown, seen by one or several scans.

    Parameters
    ----------
    stem : SyntheticStem
        Stem points and truth (z = height above ground, metres); not modified.
    rng : {numpy.random.Generator, int, None}, default=None
        Random source; the same seed gives the same cloud.
    one_sided : bool or None, default=None
        True: one TLS scan (a half-arc stem, shadow behind it); False: several scans with 1-3
        occluded sectors of 30-90 degrees on the stem; None: either, with probability 1/2.
    first_whorl_m : (float, float), default=(0.3, 1.0)
        Height range of the first live whorl (uniform), metres; dead stubs lie below it.
    whorl_spacing_m : (float, float), default=(0.25, 0.5)
        Range of the distance between whorls (uniform), metres.
    max_branch_length_m : float, default=1.5
        Length of the longest (lowest) branches, metres; lengths shrink towards the top.
    stem_share : (float, float), default=(0.1, 0.28)
        Range of the target share of stem points in the 7 cm slice at 1.3 m (the needle
        density is scaled to it; the bark alone may keep the share below it).

    Returns
    -------
    SyntheticStem
        Visible stem points first (label 0, coordinates unchanged), then bark of branches,
        twigs and stubs (1), then needles (2). ``params`` adds the arguments, ``one_sided``, the
        crown's counts, the view and ``stem_share_breast_height`` (measured).

    Examples
    --------
    >>> from macif.simulate import simulate_stem
    >>> stem = simulate_stem(rng=0, height_m=4.0, points_per_m2=2000.0)
    >>> tree = with_conifer_crown(stem, rng=1, one_sided=True)
    >>> tree.truth is stem.truth, 0.07 <= tree.params["stem_share_breast_height"] <= 0.3
    (True, True)
    """
    options = {k: v for k, v in locals().items() if k not in ("stem", "rng")}
    crown_seed = rng if isinstance(rng, int) else None
    z_truth = np.asarray(stem.truth["z_m"], float)
    if len(z_truth) < 2 or not z_truth[0] < BREAST_HEIGHT_M < z_truth[-1]:
        raise InvalidInputError("the stem's truth must span breast height (1.3 m)")
    if not 0 <= first_whorl_m[0] <= first_whorl_m[1] < z_truth[-1] - 0.1:
        raise InvalidInputError(
            f"first_whorl_m must be a (low, high) range below the stem's top, got {first_whorl_m}"
        )
    rng = np.random.default_rng(rng)
    axis = _StemAxis.of(stem)
    one_sided = bool(rng.uniform() < 0.5) if one_sided is None else bool(one_sided)
    density, decay = _bark_density(stem), float(stem.params.get("density_decay_per_m", 0.0))
    first = float(rng.uniform(*first_whorl_m))
    live, n_whorls = _live_branches(rng, axis, first, whorl_spacing_m, max_branch_length_m)
    twigs, stubs = _twigs(rng, live), _stubs(rng, axis, first)
    view = _View.draw(rng, axis, one_sided)
    bark, normals = _bark(
        rng,
        _Branches.concat([live, twigs, stubs]),
        density,
        decay,
        float(stem.params.get("noise_m", 0.0)),
    )
    bark = bark[~axis.inside(bark) & view.bark(bark, normals)]
    keep_stem = view.stem(stem.xyz, stem.labels == LABEL_STEM)
    stem_xyz, stem_labels = stem.xyz[keep_stem], stem.labels[keep_stem]
    target = float(rng.uniform(*stem_share))
    needles, needles_per_m3, share = _calibrated_needles(
        rng, view, live, (stem_xyz, stem_labels, bark), density, decay, target
    )
    xyz = np.concatenate([stem_xyz, bark, needles])
    labels = np.concatenate(
        [
            stem_labels,
            np.full(len(bark), LABEL_BRANCH, np.int8),
            np.full(len(needles), LABEL_CLUTTER, np.int8),
        ]
    )
    xyz.setflags(write=False)
    labels.setflags(write=False)
    params = {
        **stem.params,
        **options,
        "crown_seed": crown_seed,
        "one_sided": one_sided,
        "first_whorl_height_m": first,
        "n_whorls": n_whorls,
        "n_branches": len(live),
        "n_twigs": len(twigs),
        "n_stubs": len(stubs),
        "bark_points_per_m2": density,
        "needles_per_m3": needles_per_m3,
        "stem_share_target": target,
        "stem_share_breast_height": share,
        **view.record,
    }
    return SyntheticStem(xyz, labels, stem.truth, params, stem.name)


def one_sided_half(rng: RNGLike, n: int) -> np.ndarray:
    """Mask of ``n // 2`` items, drawn at random: the ones seen by a single scan.

    Examples
    --------
    >>> int(one_sided_half(0, 18).sum())
    9
    """
    flags = np.zeros(n, dtype=bool)
    flags[np.random.default_rng(rng).permutation(n)[: n // 2]] = True
    return flags

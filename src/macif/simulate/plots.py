"""Synthetic plots: ground with slope and relief, understory, leaning stems, branches, crowns.

The plot is generated tree by tree in its own frame (origin at the south-west corner), the chunks
are concatenated once and shifted in place to the file frame, so a 100 x 100 m plot of about 15
million points needs roughly two copies of its coordinates in memory. :func:`write_plot_streamed`
instead hands the chunks to a LAS/LAZ writer as they are made (the same points), so a 250 x 250 m
plot of 100 million points needs only its ground points and a chunk in memory.
"""

from __future__ import annotations

import inspect
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from .._atomic import atomic_path
from .._typing import FloatArray, RNGLike
from .._validation import check_choice, check_positive
from ..cloud import PointCloud
from ..errors import InvalidInputError
from ..io import write_cloud
from ..table import Table
from ._crs import crs_wkt
from .branches import add_branches, scatter_segments
from .conifer import one_sided_half, with_conifer_crown
from .stems import LABEL_BRANCH, LABEL_CLUTTER, SyntheticStem, simulate_stem

logger = logging.getLogger(__name__)

#: Extra point labels of plots (besides those of :mod:`macif.simulate.stems`).
LABEL_GROUND, LABEL_CROWN = 4, 5
#: Height-diameter curve ``h = 1.3 + H_ASYMPTOTE_M * (1 - exp(-H_RATE_PER_M * dbh))``, metres.
H_ASYMPTOTE_M, H_RATE_PER_M = 22.0, 5.0
#: Largest stem lean in a plot, degrees.
MAX_LEAN_DEG = 5.0
#: Plot edge kept free of stems, metres.
EDGE_MARGIN_M = 1.0


@dataclass(frozen=True)
class _Preset:
    """Sensor-like densities of a synthetic plot."""

    bark_points_per_m2: tuple[float, float]
    noise_m: tuple[float, float]
    density_decay_per_m: float
    ground_points_per_m2: float
    ground_noise_m: float
    shrubs_per_m2: float
    points_per_shrub: int
    crown_points: int
    crown_branch_points_per_m: float
    two_view_fraction: float
    #: Occluded stems: a hidden sector of this many degrees (multi-scan TLS: the shadow of a
    #: neighbour), or None: seen from one side only (UAV photogrammetry along a flight line).
    occluded_sector_deg: tuple[float, float] | None
    #: Conifers: stems up to the top inside :func:`with_conifer_crown` crowns (half of them seen
    #: by one scan), instead of stems up to the crown base under an ellipsoid crown.
    conifer: bool = False


#: ``tls``: terrestrial laser scanning; ``uav``: under-canopy UAV photogrammetry (the paper's data);
#: ``conifer``: TLS of a spruce stand, whorled crowns down to 0.3-1 m.
PRESETS: dict[str, _Preset] = {
    "tls": _Preset(
        (3000.0, 6000.0), (0.002, 0.003), 0.1, 170.0, 0.01, 0.02, 2500, 9000, 400.0, 0.0,
        (90.0, 180.0),
    ),
    "uav": _Preset(
        (1300.0, 1700.0), (0.013, 0.017), 0.25, 20.0, 0.03, 0.01, 600, 500, 40.0, 0.7, None
    ),
    "conifer": _Preset(
        (2500.0, 5000.0), (0.002, 0.003), 0.1, 170.0, 0.01, 0.02, 2500, 0, 0.0, 0.0, None, True
    ),
}


@dataclass(frozen=True)
class _Ground:
    """Plane with slope plus a few sines: elevation (file frame) over plot-frame x, y, metres."""

    z0_m: float
    centre_m: FloatArray
    gradient: FloatArray
    waves_per_m: FloatArray
    phases_rad: FloatArray
    amplitudes_m: FloatArray

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        size_m: FloatArray,
        z0_m: float,
        slope_deg: float,
        relief_m: float,
    ) -> _Ground:
        aspect = rng.uniform(0, 2 * np.pi)
        n_waves = 3
        direction = rng.uniform(0, 2 * np.pi, n_waves)
        wavelength = rng.uniform(8.0, 25.0, n_waves)
        weights = rng.uniform(0.3, 1.0, n_waves)
        return cls(
            z0_m=float(z0_m),
            centre_m=np.asarray(size_m, dtype=np.float64) / 2,
            gradient=math.tan(math.radians(slope_deg))
            * np.array([math.cos(aspect), math.sin(aspect)]),
            waves_per_m=np.c_[np.cos(direction), np.sin(direction)]
            * (2 * np.pi / wavelength)[:, None],
            phases_rad=rng.uniform(0, 2 * np.pi, n_waves),
            amplitudes_m=relief_m * weights / weights.sum(),
        )

    def __call__(self, x: npt.ArrayLike, y: npt.ArrayLike) -> FloatArray:
        """Ground elevation at plot-frame coordinates, metres."""
        x = np.asarray(x, dtype=np.float64) - self.centre_m[0]
        y = np.asarray(y, dtype=np.float64) - self.centre_m[1]
        z = self.z0_m + self.gradient[0] * x + self.gradient[1] * y
        for k, phase, amp in zip(self.waves_per_m, self.phases_rad, self.amplitudes_m):
            z = z + amp * np.sin(k[0] * x + k[1] * y + phase)
        return z


@dataclass(frozen=True)
class SyntheticPlot:
    """A synthetic plot cloud and its tree list.

    Attributes
    ----------
    cloud : PointCloud
        Local x/y plus a UTM-sized offset, the CRS WKT and one attribute, ``sim_label`` (0 stem,
        1 branch, 2 understory, 4 ground, 5 crown).
    truth : Table
        One row per tree: ``tree_id``, ``x_m, y_m`` (file frame, stem centre 1.3 m above the
        ground), ``dbh_m``, ``height_m``, ``crown_base_m``, ``lean_deg``, ``has_branches``,
        ``occluded`` (TLS: a 90-180 degree sector hidden, as behind a neighbour in a multi-scan;
        UAV: seen from one or two sides only; conifer: seen by a single scan, and
        ``crown_base_m`` is the first live whorl).
    params : dict
        The arguments the plot was made with.
    """

    cloud: PointCloud
    truth: Table
    params: dict[str, Any]
    _ground: _Ground = field(repr=False)
    _origin_m: FloatArray = field(repr=False)

    def ground_height(self, x_file: npt.ArrayLike, y_file: npt.ArrayLike) -> FloatArray:
        """True ground elevation at file-frame coordinates, metres."""
        return self._ground(
            np.asarray(x_file) - self._origin_m[0], np.asarray(y_file) - self._origin_m[1]
        )


def _place_trees(
    rng: np.random.Generator, n_trees: int, size_m: FloatArray, min_spacing_m: float
) -> FloatArray:
    """Dart throwing: ``n_trees`` positions at least ``min_spacing_m`` apart, 1 m from the edges."""
    lo, hi = EDGE_MARGIN_M, size_m - EDGE_MARGIN_M
    if np.any(hi <= lo):
        raise InvalidInputError(f"size_m must exceed {2 * EDGE_MARGIN_M} m, got {size_m.tolist()}")
    placed = np.empty((n_trees, 2))
    n = 0
    for _ in range(200 * n_trees):
        if n == n_trees:
            break
        p = rng.uniform(lo, hi)
        if n == 0 or np.min(np.hypot(*(placed[:n] - p).T)) >= min_spacing_m:
            placed[n] = p
            n += 1
    if n < n_trees:
        raise InvalidInputError(
            f"could place only {n} of {n_trees} trees {min_spacing_m} m apart in a "
            f"{size_m[0]:g} x {size_m[1]:g} m plot; lower n_trees or min_spacing_m"
        )
    return placed


def _crown(
    rng: np.random.Generator,
    preset: _Preset,
    top_xy: FloatArray,
    crown_base_m: float,
    height_m: float,
    crown_radius_m: float,
) -> tuple[FloatArray, FloatArray]:
    """Foliage (a noisy ellipsoid shell) and a few branches of one crown, tree frame (z above
    ground at the base)."""
    half_depth = (height_m - crown_base_m) / 2
    d = rng.normal(size=(preset.crown_points, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    shell = d * np.array([crown_radius_m, crown_radius_m, half_depth])
    shell *= rng.uniform(0.75, 1.0, (len(d), 1))
    foliage = np.r_[top_xy, crown_base_m + half_depth] + shell + rng.normal(0, 0.03, shell.shape)
    n_branches = int(rng.integers(3, 9))
    lengths = crown_radius_m * rng.uniform(0.6, 1.0, n_branches)
    starts = np.c_[
        np.tile(top_xy, (n_branches, 1)),
        rng.uniform(crown_base_m, crown_base_m + 1.2 * half_depth, n_branches),
    ]
    counts = np.round(lengths * preset.crown_branch_points_per_m).astype(np.int64)
    branches = scatter_segments(
        rng,
        starts,
        rng.uniform(0, 2 * np.pi, n_branches),
        np.radians(rng.uniform(0, 40, n_branches)),
        lengths,
        counts,
        0.03,
    )
    return foliage, branches


class _Points:
    """The plot's points as they are made: chunks of points and their labels.

    With a ``sink``, every ``chunk_points`` points or so are concatenated and handed to
    ``sink(xyz, labels)`` (plot frame) as soon as they are made, instead of being kept.
    """

    def __init__(
        self,
        sink: Callable[[FloatArray, np.ndarray], None] | None = None,
        chunk_points: int = 0,
    ) -> None:
        self.chunks: list[FloatArray] = []
        self.labels: list[np.ndarray] = []
        self.sink, self.chunk_points, self.n_held = sink, chunk_points, 0

    def add(self, points: FloatArray, label: int | np.ndarray, dz_m: float = 0.0) -> None:
        """Add ``points`` (raised by ``dz_m``) with one label or a label per point."""
        self.chunks.append(points + np.array([0.0, 0.0, dz_m]) if dz_m else points)
        self.labels.append(np.broadcast_to(np.asarray(label, np.int8), (len(points),)))
        self.n_held += len(points)
        if self.sink is not None and self.n_held >= self.chunk_points:
            self.flush()

    def take(self) -> tuple[FloatArray, np.ndarray]:
        """All points and labels, concatenated; the chunks are released."""
        xyz = np.concatenate(self.chunks)
        self.chunks.clear()
        labels = np.concatenate(self.labels)
        self.labels.clear()
        self.n_held = 0
        return xyz, labels

    def flush(self) -> None:
        """Hand the points held to the sink."""
        if self.sink is not None and self.chunks:
            self.sink(*self.take())


def _ground_and_understory(
    acc: _Points,
    rng: np.random.Generator,
    setting: _Preset,
    ground: _Ground,
    size: FloatArray,
    understory: bool,
) -> None:
    """Ground points over the plot, and shrubs when ``understory``."""
    n_ground = rng.poisson(setting.ground_points_per_m2 * size.prod())
    gx, gy = rng.uniform(0, size[0], n_ground), rng.uniform(0, size[1], n_ground)
    acc.add(
        np.c_[gx, gy, ground(gx, gy) + rng.normal(0, setting.ground_noise_m, n_ground)],
        LABEL_GROUND,
    )
    del gx, gy
    if understory:
        n_shrubs = rng.poisson(setting.shrubs_per_m2 * size.prod())
        for centre in rng.uniform(0, size, (n_shrubs, 2)):
            m = setting.points_per_shrub
            xy = centre + rng.normal(0, rng.uniform(0.3, 0.8), (m, 2))
            acc.add(
                np.c_[xy, ground(xy[:, 0], xy[:, 1]) + rng.uniform(0, rng.uniform(0.4, 1.0), m)],
                LABEL_CLUTTER,
            )


def _tree(
    acc: _Points,
    rng: np.random.Generator,
    setting: _Preset,
    ground: _Ground,
    tree_id: int,
    bx: float,
    by: float,
    *,
    one_sided: bool | None,
    origin: FloatArray,
    dbh_range_m: tuple[float, float],
    occluded_fraction: float,
    branch_fraction: float,
    crowns: bool,
) -> dict[str, Any]:
    """Draw one tree at ``(bx, by)``: add its stem (branches, crown) points; its truth row."""
    dbh = rng.uniform(*dbh_range_m)
    height = (1.3 + H_ASYMPTOTE_M * (1 - math.exp(-H_RATE_PER_M * dbh))) * rng.uniform(0.9, 1.1)
    crown_base = height * rng.uniform(0.45, 0.65)
    lean, lean_az = rng.uniform(0, MAX_LEAN_DEG), rng.uniform(0, 360)
    occluded = rng.uniform() < occluded_fraction
    n_views = 1 if occluded else (2 if rng.uniform() < setting.two_view_fraction else None)
    hidden_deg = 0.0
    if occluded and setting.occluded_sector_deg is not None:
        n_views, hidden_deg = None, rng.uniform(*setting.occluded_sector_deg)
    if setting.conifer:  # the crown's view hides the stem instead
        n_views, hidden_deg = None, 0.0
    stem = simulate_stem(
        rng=rng,
        dbh_m=dbh,
        height_m=height if setting.conifer else crown_base,
        x_m=bx,
        y_m=by,
        points_per_m2=rng.uniform(*setting.bark_points_per_m2),
        noise_m=rng.uniform(*setting.noise_m),
        density_decay_per_m=setting.density_decay_per_m,
        butt_swell=rng.uniform(0.05, 0.2),
        lean_deg=lean,
        lean_azimuth_deg=lean_az,
        sweep_m=rng.uniform(0, 0.02),
        ellipticity=rng.uniform(0, 0.08),
        n_views=n_views,
        occluded_sector_deg=hidden_deg,
    )
    z_base = float(ground(bx, by))
    has_branches = rng.uniform() < branch_fraction
    if setting.conifer:
        if crowns:
            stem = with_conifer_crown(stem, rng=rng, one_sided=bool(one_sided))
            crown_base = stem.params["first_whorl_height_m"]
        occluded = crowns and bool(stem.params["one_sided"])
        has_branches = crowns
        acc.add(stem.xyz, stem.labels, z_base)
    elif has_branches:
        branched = add_branches(
            stem.xyz,
            rng=rng,
            n_branches=(1, 4),
            length_m=(0.3, 1.2),
            size_ratio=(1.1, 1.4),
            breast_height_m=rng.uniform(1.0, crown_base),
            z_range_m=(1.0, crown_base),
        )
        acc.add(
            branched.xyz,
            np.where(branched.is_branch, LABEL_BRANCH, 0).astype(np.int8),
            z_base,
        )
    else:
        acc.add(stem.xyz, stem.labels, z_base)
    if crowns and not setting.conifer:
        top = np.array([bx, by]) + crown_base * math.tan(math.radians(lean)) * np.array(
            [math.cos(math.radians(lean_az)), math.sin(math.radians(lean_az))]
        )
        radius = 4 * dbh + rng.uniform(0.5, 1.5)
        foliage, twigs = _crown(rng, setting, top, crown_base, height, crown_radius_m=radius)
        acc.add(foliage, LABEL_CROWN, z_base)
        acc.add(twigs, LABEL_BRANCH, z_base)
    return {
        "tree_id": tree_id,
        "x_m": stem.x_m + origin[0],
        "y_m": stem.y_m + origin[1],
        "dbh_m": stem.dbh_m,
        "height_m": height,
        "crown_base_m": crown_base,
        "lean_deg": lean,
        "has_branches": has_branches,
        "occluded": occluded or n_views is not None,
    }


def _draw_plot(
    acc: _Points, rng: RNGLike, params: dict[str, Any]
) -> tuple[list[dict[str, Any]], _Ground, FloatArray]:
    """Draw the ground, understory and trees of :func:`simulate_plot` ``params`` into ``acc``;
    the truth rows, the ground and the origin (file frame, metres)."""
    setting = PRESETS[check_choice(params["preset"], tuple(PRESETS), "preset")]
    size = np.array([check_positive(s, "size_m") for s in params["size_m"]])
    origin = np.asarray(params["origin_m"], dtype=np.float64).reshape(3)
    rng = np.random.default_rng(rng)
    ground = _Ground.random(rng, size, origin[2], params["slope_deg"], params["relief_m"])
    positions = _place_trees(rng, int(params["n_trees"]), size, float(params["min_spacing_m"]))
    one_sided = one_sided_half(rng, len(positions)) if setting.conifer else None
    _ground_and_understory(acc, rng, setting, ground, size, params["understory"])
    rows = [
        _tree(
            acc, rng, setting, ground, tree_id, bx, by,
            one_sided=None if one_sided is None else bool(one_sided[tree_id - 1]),
            origin=origin, dbh_range_m=params["dbh_range_m"],
            occluded_fraction=params["occluded_fraction"],
            branch_fraction=params["branch_fraction"], crowns=params["crowns"],
        )
        for tree_id, (bx, by) in enumerate(positions, start=1)
    ]  # fmt: skip
    return rows, ground, origin


def simulate_plot(
    *,
    rng: RNGLike = None,
    size_m: tuple[float, float] = (30.0, 30.0),
    n_trees: int = 25,
    preset: str = "tls",
    origin_m: tuple[float, float, float] = (500000.0, 4500000.0, 600.0),
    crs_epsg: int = 25830,
    slope_deg: float = 5.0,
    relief_m: float = 0.5,
    understory: bool = True,
    crowns: bool = True,
    branch_fraction: float = 0.3,
    occluded_fraction: float = 0.2,
    min_spacing_m: float = 2.5,
    dbh_range_m: tuple[float, float] = (0.15, 0.55),
) -> SyntheticPlot:
    """A synthetic forest plot with known stem positions, DBH, heights and ground.

    Parameters
    ----------
    rng : {numpy.random.Generator, int, None}, default=None
        Random source; the same seed gives the same plot.
    size_m : (float, float), default=(30.0, 30.0)
        Plot extent in x and y, metres.
    n_trees : int, default=25
        Number of trees, placed at least ``min_spacing_m`` apart and 1 m from the edges.
    preset : {"tls", "uav", "conifer"}, default="tls"
        ``"tls"``: 3000-6000 bark points per m2, 2-3 mm noise, crowns, understory, dense ground
        (about 1.3 million points for the default plot). ``"uav"``: under-canopy photogrammetry
        like the paper's, about 1500 points per m2 and 1.5 cm noise, most stems seen from one or
        two sides, little crown, sparse ground. ``"conifer"``: TLS densities and understory,
        every stem up to its top inside a :func:`with_conifer_crown` crown (whorls from 0.3-1 m
        up, needles), a random half of the trees seen by a single scan, the others by several
        scans with occluded sectors; no ellipsoid crowns and none of the paper's branches
        (about 3.6 million points for the default plot).
    origin_m : (float, float, float), default=(500000.0, 4500000.0, 600.0)
        File coordinates of the plot's south-west corner and the ground elevation at its centre,
        metres.
    crs_epsg : {25830, 32630}, default=25830
        CRS of the file coordinates.
    slope_deg : float, default=5.0
        Slope of the ground plane (random aspect), degrees.
    relief_m : float, default=0.5
        Total amplitude of the smooth relief (three sines of 8-25 m wavelength), metres.
    understory : bool, default=True
        Shrub clusters 0-1 m above the ground.
    crowns : bool, default=True
        Crowns (noisy ellipsoid shells and a few branches) from crown base to tree top; with
        ``"conifer"``, the conifer crowns.
    branch_fraction : float, default=0.3
        Share of stems given branches (the paper's rule, at random heights below the crown).
    occluded_fraction : float, default=0.2
        Share of occluded stems (TLS: a hidden sector; UAV: one side seen, see the presets).
    min_spacing_m : float, default=2.5
        Least distance between stems, metres.
    dbh_range_m : (float, float), default=(0.15, 0.55)
        DBH range (uniform), metres.

    Returns
    -------
    SyntheticPlot
    """
    params = {k: v for k, v in locals().items() if k != "rng"}
    params["seed"] = rng if isinstance(rng, int) else None
    wkt = crs_wkt(crs_epsg)
    acc = _Points()
    rows, ground, origin = _draw_plot(acc, rng, params)
    size = np.asarray(size_m, dtype=np.float64)

    xyz, sim_label = acc.take()
    # the local frame PointCloud.from_xyz would choose (floor of the file minimum), shifted in
    # place instead of through from_xyz's full-size temporaries
    offset = np.zeros(3)
    offset[:2] = np.floor(origin[:2] + xyz[:, :2].min(axis=0))
    xyz[:, :2] += origin[:2] - offset[:2]
    cloud = PointCloud(
        xyz, offset=offset, attributes={"sim_label": sim_label}, crs_wkt=wkt, source=None
    )
    del xyz
    truth = Table.from_rows(rows)
    logger.info("simulated a %g x %g m plot: %d trees, %d points", *size, len(rows), len(cloud))
    return SyntheticPlot(cloud=cloud, truth=truth, params=params, _ground=ground, _origin_m=origin)


def write_plot(plot: SyntheticPlot | SyntheticStem, path: str | Path) -> tuple[Path, Path]:
    """Write a plot's (or a stem's) cloud and its truth CSV.

    The cloud goes through :func:`macif.io.write_cloud` (LAS/LAZ: LAS 1.4, point format 6, 1 mm
    scale, the CRS as a WKT VLR, ``sim_label`` as an extra dimension); the truth table goes to
    ``<stem>_truth.csv`` beside it. Both are written atomically.

    Returns
    -------
    (Path, Path)
        The cloud path and the truth CSV path.
    """
    if isinstance(plot, SyntheticStem):
        cloud = PointCloud(plot.xyz, attributes={"sim_label": plot.labels})
    else:
        cloud = plot.cloud
    cloud_path = Path(path)
    truth_path = cloud_path.with_name(f"{cloud_path.stem}_truth.csv")
    write_cloud(cloud, cloud_path)
    plot.truth.to_csv(truth_path)
    return cloud_path, truth_path


#: Points handed to the file at a time by :func:`write_plot_streamed` (about 120 MB of xyz).
STREAM_CHUNK_POINTS = 5_000_000


def write_plot_streamed(
    path: str | Path, *, chunk_points: int = STREAM_CHUNK_POINTS, **kwargs: Any
) -> tuple[Path, Path]:
    """Simulate a plot straight into a LAS/LAZ file and write its truth CSV, never whole in memory.

    The points, labels, their order and the truth are those of
    ``write_plot(simulate_plot(**kwargs), path)``, but they go to the file (LAS 1.4, point format
    6, 1 mm scale, the CRS as a WKT VLR, ``sim_label`` as an extra dimension) about
    ``chunk_points`` at a time as the trees are drawn: memory follows the chunk and the plot's
    ground points, not the plot (for plots of hundreds of millions of points).

    Parameters
    ----------
    path : str or Path
        ``.las`` or ``.laz`` file; the truth goes to ``<stem>_truth.csv`` beside it.
    chunk_points : int, default=5_000_000
        Points written at a time.
    **kwargs
        The keyword arguments of :func:`simulate_plot`.

    Returns
    -------
    (Path, Path)
        The cloud path and the truth CSV path.
    """
    import laspy
    from laspy.vlrs.known import WktCoordinateSystemVlr

    bound = inspect.signature(simulate_plot).bind(**kwargs)
    bound.apply_defaults()
    params = dict(bound.arguments)
    rng = params.pop("rng")
    cloud_path = Path(path)
    if cloud_path.suffix.lower() not in (".las", ".laz"):
        raise InvalidInputError(f"{cloud_path}: write_plot_streamed writes .las or .laz files")
    header = laspy.LasHeader(version="1.4", point_format=6)
    header.add_extra_dim(laspy.ExtraBytesParams(name="sim_label", type=np.int8))
    origin = np.asarray(params["origin_m"], dtype=np.float64).reshape(3)
    header.scales, header.offsets = np.full(3, 0.001), np.floor(origin)
    header.vlrs.append(WktCoordinateSystemVlr(crs_wkt(params["crs_epsg"])))
    header.global_encoding.wkt = True
    with atomic_path(cloud_path) as tmp, laspy.open(
        tmp, mode="w", header=header, do_compress=cloud_path.suffix.lower() == ".laz"
    ) as writer:

        def sink(xyz: FloatArray, labels: np.ndarray) -> None:
            record = laspy.ScaleAwarePointRecord.zeros(len(xyz), header=header)
            record.x, record.y = xyz[:, 0] + origin[0], xyz[:, 1] + origin[1]
            record.z = xyz[:, 2]
            record["sim_label"] = labels
            writer.write_points(record)

        acc = _Points(sink, max(1, int(chunk_points)))
        rows, _, _ = _draw_plot(acc, rng, params)
        acc.flush()
    truth_path = cloud_path.with_name(f"{cloud_path.stem}_truth.csv")
    Table.from_rows(rows).to_csv(truth_path)
    logger.info("streamed a %g x %g m plot: %d trees to %s", *params["size_m"], len(rows), path)
    return cloud_path, truth_path

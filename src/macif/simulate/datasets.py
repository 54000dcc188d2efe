"""The evaluation datasets: the paper's original and branches sets, and what it could not test.

The MACiF paper evaluated 18 real stems (*original*) and the same stems with simulated branches
(*branches*); its section 5 leaves random noise and occlusion untested. ``paper_datasets`` builds
synthetic pine-like stems with known truth and the same stems under each condition, and inside
a branchy conifer crown (:func:`with_conifer_crown`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ..errors import InvalidInputError
from .branches import with_branches
from .conifer import one_sided_half, with_conifer_crown
from .stems import SyntheticStem, simulate_stem

#: Bark density of the dataset stems, points per m2 (a 12 m stem holds about 20-60 thousand).
POINTS_PER_M2 = 3000.0
#: What each kind changes on the original stem (``simulate_stem`` arguments); ranges are drawn
#: per stem.
_KIND_OPTIONS: dict[str, dict[str, Any]] = {
    "original": {},
    "branches": {},
    "noise": {"noise_m": (0.01, 0.02)},
    "occlusion": {"n_views": (1, 2)},
    "outliers": {"outlier_fraction": (0.1, 0.3)},
    "uav": {
        "points_per_m2": (1200.0, 1800.0),
        "noise_m": (0.012, 0.018),
        "n_views": (1, 2),
        "density_decay_per_m": (0.1, 0.2),
        "clutter_points": (200, 1500),
    },
    # last, so the kinds before it keep their random streams (``KINDS.index``)
    "conifer": {},
}
KINDS: tuple[str, ...] = tuple(_KIND_OPTIONS)


def _draw(rng: np.random.Generator, value: tuple[Any, Any]) -> Any:
    lo, hi = value
    return int(rng.integers(lo, hi + 1)) if isinstance(lo, int) else float(rng.uniform(lo, hi))


def paper_datasets(
    *,
    n_stems: int = 18,
    seed: int = 0,
    kinds: Sequence[str] = KINDS,
) -> dict[str, list[SyntheticStem]]:
    """Synthetic evaluation datasets: the same stems under several conditions.

    Parameters
    ----------
    n_stems : int, default=18
        Stems per dataset (the paper's plot had 18).
    seed : int, default=0
        Seed; the same seed gives the same datasets.
    kinds : sequence of str, default=all
        Any of ``"original"`` (pine-like stems: DBH 0.2-0.45 m, heights 8-14 m, lean up to
        4 degrees, slight sweep, mild ellipticity, 3 mm noise), ``"branches"`` (the original
        stems through :func:`add_branches`, the paper's rule), ``"noise"`` (1-2 cm radial noise),
        ``"occlusion"`` (seen from one or two sides), ``"outliers"`` (10-30 % random
        outliers), ``"uav"`` (sparse, 1.2-1.8 cm noise, one- or two-sided, some clutter) and
        ``"conifer"`` (the original stems in a whorled, needled crown from 0.3-1 m up, by
        :func:`with_conifer_crown`; a random half of them, ``params["one_sided"]``, seen by a
        single scan, the others by several scans with occluded sectors).

    Returns
    -------
    dict of str to list of SyntheticStem
        Item ``i`` of every kind is the same stem with the same ``truth``; ``name`` is
        ``"<kind>_<i>"`` (from 1).

    Examples
    --------
    >>> data = paper_datasets(n_stems=1, kinds=("original", "branches"))
    >>> data["branches"][0].dbh_m == data["original"][0].dbh_m
    True
    """
    unknown = [k for k in kinds if k not in _KIND_OPTIONS]
    if unknown:
        raise InvalidInputError(f"unknown dataset kinds {unknown}; choose from {', '.join(KINDS)}")
    rng = np.random.default_rng(seed)
    one_sided = one_sided_half([seed, KINDS.index("conifer")], n_stems)
    out: dict[str, list[SyntheticStem]] = {kind: [] for kind in kinds}
    for i in range(1, n_stems + 1):
        stem_seed = int(rng.integers(2**31))
        geometry = {
            "dbh_m": rng.uniform(0.2, 0.45),
            "height_m": rng.uniform(8.0, 14.0),
            "lean_deg": rng.uniform(0.0, 4.0),
            "lean_azimuth_deg": rng.uniform(0.0, 360.0),
            "sweep_m": rng.uniform(0.0, 0.03),
            "ellipticity": rng.uniform(0.0, 0.05),
            "butt_swell": rng.uniform(0.05, 0.2),
            "points_per_m2": POINTS_PER_M2,
            "noise_m": 0.003,
        }
        original = simulate_stem(rng=stem_seed, **geometry)
        for kind in kinds:
            # one stream per stem and kind, so a subset of kinds gives the same items
            kind_rng = np.random.default_rng([seed, i, KINDS.index(kind)])
            if kind == "original":
                stem = original
            elif kind == "branches":
                stem = with_branches(original, rng=kind_rng)
            elif kind == "conifer":
                stem = with_conifer_crown(original, rng=kind_rng, one_sided=bool(one_sided[i - 1]))
            else:
                options = {k: _draw(kind_rng, v) for k, v in _KIND_OPTIONS[kind].items()}
                stem = simulate_stem(rng=stem_seed, **{**geometry, **options})
            params = {**stem.params, "kind": kind}
            out[kind].append(
                SyntheticStem(stem.xyz, stem.labels, stem.truth, params, f"{kind}_{i}")
            )
    return out

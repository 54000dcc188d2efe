"""Shared fixtures: seeded generators, synthetic circles, and the real data in ../shared/data."""

from __future__ import annotations

import os
from pathlib import Path

import hypothesis
import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"

# The property tests draw the same examples on every run and machine (as SciPy's do), so a
# failure can be reproduced and CI does not fail by chance; MACIF_HYPOTHESIS_PROFILE=random
# explores new examples.
hypothesis.settings.register_profile("deterministic", derandomize=True, database=None)
hypothesis.settings.register_profile("random", database=None)
hypothesis.settings.load_profile(os.environ.get("MACIF_HYPOTHESIS_PROFILE", "deterministic"))


def shared_data(*parts: str) -> Path:
    """Path to a file of ../shared/data; skips the test when the folder is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} not available (the shared data folder is beside the repository in CI)")
    return path


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def circle_points(
    n: int,
    *,
    x_m: float = 0.0,
    y_m: float = 0.0,
    radius_m: float = 0.15,
    sigma_m: float = 0.0,
    arc_rad: float = 2 * np.pi,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """n points on a circle (optionally a partial arc) with Gaussian radial noise."""
    rng = np.random.default_rng(0) if rng is None else rng
    t = rng.uniform(0, arc_rad, n) if sigma_m > 0 else np.linspace(0, arc_rad, n, endpoint=arc_rad < 2 * np.pi)
    r = radius_m + (rng.normal(0, sigma_m, n) if sigma_m > 0 else 0.0)
    return np.c_[x_m + r * np.cos(t), y_m + r * np.sin(t)]


@pytest.fixture(scope="session")
def small_plot(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 16 m x 8 m synthetic TLS plot (4 trees, ~130 000 points, UTM coordinates) as LAZ."""
    from macif.simulate import simulate_plot, write_plot

    plot = simulate_plot(
        rng=3, size_m=(16.0, 8.0), n_trees=4, preset="tls", crowns=False, understory=False
    )
    path = tmp_path_factory.mktemp("plots") / "small.laz"
    write_plot(plot, path)
    return path

"""macif: tree stem diameters (DBH) and stem profiles from noisy point clouds.

Implements MACiF (Morphology-Aware Circle Fit) and its baselines (least squares, randomized Hough
transform, the 3DFin-style fit, HyperRLTS), and the whole chain from a plot's point cloud to a
tree table.
"""

from __future__ import annotations

import logging

from ._version import __version__
from .cloud import PointCloud
from .errors import (
    InvalidInputError,
    MacifError,
    MissingDependencyError,
    NoTreesFoundError,
    UnsupportedFormatError,
)
from .fit import METHODS as CIRCLE_METHODS
from .fit import CircleFit, fit_circle
from .geometry import circle_iou
from .robust import mad, robust_z
from .sections import SectionGrid, section_grid

logging.getLogger(__name__).addHandler(logging.NullHandler())

# Heavier parts of the API load on first use, so ``import macif`` (and the CLI) start fast.
_LAZY = {
    "read_cloud": "macif.io",
    "write_cloud": "macif.io",
    "fit_stem": "macif.stem",
    "StemResult": "macif.stem",
    "StemFrame": "macif.stem",
    "MacifParams": "macif.continuity",
    "StemIsolation": "macif.isolation",
    "PlotConfig": "macif.pipeline",
    "process_plot": "macif.pipeline",
    "PlotResult": "macif.pipeline",
    "simulate": "macif.simulate",
    "evaluate": "macif.evaluate",
}


def __getattr__(name: str) -> object:
    module_name = _LAZY.get(name)
    if module_name is None:
        raise AttributeError(f"module 'macif' has no attribute {name!r}")
    import importlib

    module = importlib.import_module(module_name)
    return module if module_name.endswith("." + name) else getattr(module, name)


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])


__all__ = [
    "CIRCLE_METHODS",
    "CircleFit",
    "InvalidInputError",
    "MacifError",
    "MacifParams",
    "MissingDependencyError",
    "NoTreesFoundError",
    "PlotConfig",
    "PlotResult",
    "PointCloud",
    "SectionGrid",
    "StemFrame",
    "StemIsolation",
    "StemResult",
    "UnsupportedFormatError",
    "__version__",
    "circle_iou",
    "evaluate",
    "fit_circle",
    "fit_stem",
    "mad",
    "process_plot",
    "read_cloud",
    "robust_z",
    "section_grid",
    "simulate",
    "write_cloud",
]

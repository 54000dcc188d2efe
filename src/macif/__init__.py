"""macif: tree stem diameters (DBH) and stem profiles from noisy point clouds.

Implements MACiF (Morphology-Aware Circle Fit) and its baselines (least squares, randomized Hough
transform, the 3DFin-style fit, HyperRLTS), and the whole chain from a plot's point cloud to a
tree table.
"""

from __future__ import annotations

import logging

from ._version import __version__
from .errors import (
    InvalidInputError,
    MacifError,
    MissingDependencyError,
    NoTreesFoundError,
    UnsupportedFormatError,
)

logging.getLogger(__name__).addHandler(logging.NullHandler())

# The API loads on first use, so ``import macif`` (and the CLI) start fast, and the ``macif``
# command can set up its process before numpy loads (macif.cli.console_main).
_LAZY = {
    "PointCloud": "macif.cloud",
    "CIRCLE_METHODS": "macif.fit",
    "CircleFit": "macif.fit",
    "fit_circle": "macif.fit",
    "circle_iou": "macif.geometry",
    "mad": "macif.robust",
    "robust_z": "macif.robust",
    "SectionGrid": "macif.sections",
    "section_grid": "macif.sections",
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
#: Names whose module calls them otherwise (``macif.fit.METHODS``).
_RENAMED = {"CIRCLE_METHODS": "METHODS"}


def __getattr__(name: str) -> object:
    import importlib
    import importlib.util

    module_name = _LAZY.get(name)
    if module_name is None:  # a subpackage not imported yet: ``import macif; macif.fit``
        if name.startswith("_") or importlib.util.find_spec(f"{__name__}.{name}") is None:
            raise AttributeError(f"module 'macif' has no attribute {name!r}")
        return importlib.import_module(f"{__name__}.{name}")
    module = importlib.import_module(module_name)
    if module_name.endswith("." + name):
        return module
    return getattr(module, _RENAMED.get(name, name))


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

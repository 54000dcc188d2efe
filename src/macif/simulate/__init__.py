"""Synthetic stems and plots with known truth, and the MACiF paper's branch simulation.

``simulate_stem`` makes one stem (taper, butt swell, lean, sweep, elliptical and ridged sections,
occlusion, outliers, clutter, forks); ``add_branches`` adds branches as the paper's section 3.3
does; ``with_conifer_crown`` puts a stem inside a whorled, needled conifer crown seen by TLS;
``simulate_plot`` and ``write_plot`` make and write whole plots (``write_plot_streamed`` writes
one as it is made, for plots larger than memory); ``paper_datasets`` builds the
evaluation datasets.
"""

from __future__ import annotations

from .branches import BranchedStem, add_branches, with_branches
from .conifer import with_conifer_crown
from .datasets import KINDS, paper_datasets
from .plots import (
    LABEL_CROWN,
    LABEL_GROUND,
    SyntheticPlot,
    simulate_plot,
    write_plot,
    write_plot_streamed,
)
from .stems import (
    LABEL_BRANCH,
    LABEL_CLUTTER,
    LABEL_OUTLIER,
    LABEL_STEM,
    SyntheticStem,
    simulate_stem,
)

__all__ = [
    "KINDS",
    "LABEL_BRANCH",
    "LABEL_CLUTTER",
    "LABEL_CROWN",
    "LABEL_GROUND",
    "LABEL_OUTLIER",
    "LABEL_STEM",
    "BranchedStem",
    "SyntheticPlot",
    "SyntheticStem",
    "add_branches",
    "paper_datasets",
    "simulate_plot",
    "simulate_stem",
    "with_branches",
    "with_conifer_crown",
    "write_plot",
    "write_plot_streamed",
]

"""Plot segmentation: ground and height above ground, stem detection, tree individualisation.

``ground_dtm`` / ``dtm_from_file`` (streamed) / ``classify_ground`` / ``build_dtm`` /
``height_above_ground`` (:mod:`.ground`) normalise a plot;
``estimate_density`` and ``detect_stems`` (:mod:`.stems`) find stem axes in a height stripe;
``individualize_trees`` (:mod:`.trees`) gives every point a tree and marks each tree's stem points.
"""

from __future__ import annotations

from .ground import (
    Dtm,
    build_dtm,
    classify_ground,
    dtm_from_file,
    ground_dtm,
    height_above_ground,
)
from .stems import StemAxis, detect_stems, estimate_density
from .trees import TreeSegmentation, individualize_trees

__all__ = [
    "Dtm",
    "StemAxis",
    "TreeSegmentation",
    "build_dtm",
    "classify_ground",
    "detect_stems",
    "dtm_from_file",
    "estimate_density",
    "ground_dtm",
    "height_above_ground",
    "individualize_trees",
]

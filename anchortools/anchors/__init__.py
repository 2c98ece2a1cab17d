"""Trajectory-pattern anchors (the paper's DAAR codebook): k-means, labels, soft targets, residuals.

Library entry points:

- :class:`~anchortools.anchors.codebook.AnchorCodebook` (fit a codebook) and
  :func:`~anchortools.anchors.codebook.load_codebook` (read one back, for later stages);
- :func:`~anchortools.anchors.soft_targets.compute_soft_targets` (the paper's soft anchor target);
- :func:`~anchortools.anchors.residuals.residual_stats` (per-anchor residual mean / std).
"""

from __future__ import annotations

from anchortools.anchors.codebook import AnchorCodebook, Codebook, build_codebook, load_codebook
from anchortools.anchors.residuals import ResidualStats, residual_stats
from anchortools.anchors.soft_targets import (
    DEFAULT_GAMMA,
    DEFAULT_TOP_N,
    SoftTargets,
    compute_soft_targets,
    paper_distance,
)

__all__ = [
    "DEFAULT_GAMMA",
    "DEFAULT_TOP_N",
    "AnchorCodebook",
    "Codebook",
    "ResidualStats",
    "SoftTargets",
    "build_codebook",
    "compute_soft_targets",
    "load_codebook",
    "paper_distance",
    "residual_stats",
]

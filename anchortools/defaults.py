"""Defaults shared by the library and the CLI, in a module that imports nothing heavy (the
CLI reads them to build its options before any stage's code is imported)."""

from __future__ import annotations

__all__ = ["DEFAULT_GAMMA", "DEFAULT_TOP_N"]

#: Nearest anchors sharing the paper's soft target (top-N).
DEFAULT_TOP_N = 8
#: Temperature in metres: an anchor ``gamma`` metres farther than the nearest one gets
#: ``1/e`` of its weight (see docs/anchors.md for how this was chosen).
DEFAULT_GAMMA = 0.5

"""Figures of a codebook and its residuals (matplotlib, Agg backend, PNG files)."""

from __future__ import annotations

import contextlib
import io
import threading
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from anchortools.anchors.labels import LABELS
from anchortools.background import start_thread

__all__ = [
    "label_colour",
    "plot_coverage",
    "plot_fan",
    "plot_residual_hist",
    "png_bytes",
    "prefetch",
]

_COLOURS = {
    "stop": "#d62728",
    "turn_left": "#1f77b4",
    "turn_right": "#ff7f0e",
    "lane_change_left": "#17becf",
    "lane_change_right": "#bcbd22",
    "brake": "#9467bd",
    "accelerate": "#2ca02c",
    "keep_lane_cruise": "#7f7f7f",
}


def label_colour(label: str) -> str:
    """The colour of an anchor label in ``fan.png`` (black for a label without one); the
    notebook draws anchors with it too."""
    return _COLOURS.get(label, "k")


_prefetching: threading.Thread | None = None


def prefetch() -> None:
    """Start importing matplotlib in a daemon thread, so that a stage which plots at the end
    has it ready: the import costs a second or two of CPU, which then overlaps the stage's
    reading and numeric work (numpy, numba and Arrow release the GIL) instead of following
    it. Safe to call more than once; a failed import is left for the plot to raise."""
    global _prefetching
    if _prefetching is not None:
        return

    def load() -> None:
        with contextlib.suppress(Exception):  # the plotting call imports again and raises
            _plt()

    _prefetching = start_thread(load, name="matplotlib-import")


def _plt():
    if _prefetching is not None and _prefetching is not threading.current_thread():
        _prefetching.join()
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def png_bytes(draw: Callable[[BinaryIO], None]) -> bytes:
    """The PNG file ``draw(file)`` writes (e.g. ``lambda f: plot_fan(anchors, labels, f)``), as
    bytes: a figure drawn in a thread before its output folder is opened."""
    buf = io.BytesIO()
    draw(buf)
    return buf.getvalue()


def plot_fan(anchors: np.ndarray, labels: list[str], path: str | Path | BinaryIO,
             title: str = "") -> None:
    """All anchors in the ego frame, x forward drawn up, y left drawn left, coloured by label."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 8), dpi=110)
    seen = set()
    for a, lab in zip(np.asarray(anchors), labels, strict=True):
        xs = np.concatenate([[0.0], a[:, 0]])
        ys = np.concatenate([[0.0], a[:, 1]])
        ax.plot(-ys, xs, "-", lw=1.0, color=label_colour(lab), alpha=0.85,
                label=None if lab in seen else lab)
        ax.plot(-ys[-1], xs[-1], "o", ms=2.5, color=label_colour(lab))
        seen.add(lab)
    ax.plot(0, 0, "k^", ms=8)
    ax.set_xlabel("y (m, left of the ego is left)")
    ax.set_ylabel("x (m, forward)")
    ax.set_aspect("equal", adjustable="datalim")
    ticks = ax.get_xticks()
    ax.set_xticks(ticks, [f"{-t + 0.0:g}" for t in ticks])
    ax.grid(alpha=0.3)
    handles, names = ax.get_legend_handles_labels()
    order = sorted(range(len(names)), key=lambda i: LABELS.index(names[i]) if names[i] in LABELS
                   else 99)
    counts = {lab: labels.count(lab) for lab in set(labels)}
    ax.legend([handles[i] for i in order], [f"{names[i]} ({counts[names[i]]})" for i in order],
              loc="lower right", fontsize=8)
    ax.set_title(title or f"{len(labels)} anchors (ego frame, x forward)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_coverage(dist: np.ndarray, path: str | Path, title: str = "") -> None:
    """Histogram of each sample's distance to its nearest anchor (paper's distance, metres)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    d = np.asarray(dist, dtype=np.float64)
    hi = float(np.quantile(d, 0.999)) if len(d) else 1.0
    ax.hist(np.clip(d, 0, hi), bins=80, color="#1f77b4")
    for q, ls in ((0.5, "-"), (0.9, "--"), (0.99, ":")):
        v = float(np.quantile(d, q)) if len(d) else 0.0
        ax.axvline(v, color="k", ls=ls, lw=1, label=f"p{int(q * 100)} = {v:.2f} m")
    ax.set_xlabel("distance to nearest anchor, 1/T Σ‖τ_t − a_t‖ (m)")
    ax.set_ylabel("samples")
    ax.legend()
    ax.set_title(title or f"coverage of {len(d):,} samples")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_residual_hist(
    residual_norm: np.ndarray, full_norm: np.ndarray, path: str | Path, title: str = ""
) -> None:
    """Per-waypoint residual magnitudes ``||tau_t - a_k,t||`` against ``||tau_t||``."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    r = np.asarray(residual_norm, dtype=np.float64)
    f = np.asarray(full_norm, dtype=np.float64)
    hi = float(np.quantile(np.concatenate([r, f]), 0.999)) if len(r) else 1.0
    bins = np.linspace(0, hi, 100)
    ax.hist(np.clip(f, 0, hi), bins=bins, alpha=0.6, label="full trajectory ‖τ_t‖", color="#7f7f7f")
    ax.hist(np.clip(r, 0, hi), bins=bins, alpha=0.7, label="residual ‖τ_t − a_k,t‖",
            color="#1f77b4")
    ax.set_xlabel("per-waypoint magnitude (m)")
    ax.set_ylabel("waypoints")
    ax.set_yscale("log")
    ax.legend()
    ax.set_title(title or "residual vs full-trajectory magnitudes")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)

"""``anchortools residual-stats``: per-anchor residual mean / std and the flow-matching scale."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from anchortools.cli.common import AsJson, Overwrite, choices, emit, guarded
from anchortools.defaults import DEFAULT_FIT_SPLIT, DEFAULT_MIN_COUNT, FIT_SPLITS
from anchortools.progress import progress_bar

if TYPE_CHECKING:
    class FitSplit(str, Enum): ...
else:
    FitSplit = choices("FitSplit", FIT_SPLITS)


def residual_stats_cmd(
    samples: Annotated[Path, typer.Argument(help="Sample store folder (normalize's output).")],
    codebook: Annotated[Path, typer.Option(help="Codebook folder (build-codebook).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Residuals folder to write.")],
    min_count: Annotated[
        int, typer.Option(help="Anchors with fewer samples are listed as thin.")
    ] = DEFAULT_MIN_COUNT,
    fit_split: Annotated[
        FitSplit,
        typer.Option(help="train: statistics of the sample store's train logs only; all: "
                          "every log (recorded)."),
    ] = FitSplit(DEFAULT_FIT_SPLIT),
    overwrite: Overwrite = False,
    as_json: AsJson = False,
) -> None:
    """Residuals tau - a_k against each sample's nearest anchor: per anchor and step count,
    mean and std; the global residual std and the full-trajectory std.

    Example:

    \b
        anchortools residual-stats out/samples --codebook out/codebook -o out/residuals
    """
    from anchortools.anchors.residuals import build_residual_stats

    with progress_bar(desc="residuals", unit="sample") as bar:
        summary = guarded(
            lambda: build_residual_stats(samples, codebook, output, min_count=min_count,
                                         overwrite=overwrite, progress=bar.update,
                                         fit_split=fit_split.value),
            as_json=as_json,
        )
    ratio = "n/a" if summary["ratio"] is None else f"{summary['ratio']:.3f}"
    human = (
        f"residuals: {summary['n_samples']:,} samples ({summary['fit_split']} logs) -> "
        f"{summary['output']}\n"
        f"residual std {summary['residual_std']:.3f} m vs full-trajectory std "
        f"{summary['full_std']:.3f} m (ratio {ratio}); "
        f"{summary['thin_anchors']} thin anchors"
    )
    emit(summary, as_json, human, output=output)


def register(app: typer.Typer) -> None:
    """Add ``residual-stats`` to the root app."""
    app.command("residual-stats")(residual_stats_cmd)

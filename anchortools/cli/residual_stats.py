"""``anchortools residual-stats``: per-anchor residual mean / std and the flow-matching scale."""

from __future__ import annotations

from pathlib import Path

import typer

from anchortools.cli.common import emit, guarded
from anchortools.progress import progress_bar


def residual_stats_cmd(
    samples: Path = typer.Argument(..., help="Sample store folder (normalize's output)."),
    codebook: Path = typer.Option(..., "--codebook", help="Codebook folder (build-codebook)."),
    output: Path = typer.Option(..., "-o", "--output", help="Residuals folder to write."),
    min_count: int = typer.Option(10, "--min-count", help="Anchors with fewer samples are "
                                  "listed as thin."),
    fit_split: str = typer.Option("train", "--fit-split", help="train: statistics of the "
                                  "sample store's train logs only; all: every log (recorded)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable summary on stdout."),
) -> None:
    """Residuals tau - a_k against each sample's nearest anchor: per anchor and step count,
    mean and std; the global residual std and the full-trajectory std.

    Example:

        anchortools residual-stats out/samples --codebook out/codebook -o out/residuals
    """
    from anchortools.anchors.residuals import build_residual_stats

    with progress_bar(desc="residuals", unit="sample") as bar:
        summary = guarded(
            lambda: build_residual_stats(samples, codebook, output, min_count=min_count,
                                         overwrite=overwrite, progress=bar.update,
                                         fit_split=fit_split),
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
    emit(summary, as_json, human)


def register(app: typer.Typer) -> None:
    """Add ``residual-stats`` to the root app."""
    app.command("residual-stats")(residual_stats_cmd)

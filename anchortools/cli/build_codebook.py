"""``anchortools build-codebook``: k-means anchors (the paper's trajectory-pattern codebook)."""

from __future__ import annotations

from pathlib import Path

import typer

from anchortools.cli.common import emit, guarded
from anchortools.progress import progress_bar


def build_codebook_cmd(
    samples: Path = typer.Argument(..., help="Sample store folder (normalize's output)."),
    output: Path = typer.Option(..., "-o", "--output", help="Codebook folder to write."),
    k: int = typer.Option(None, "-k", "--k", help="Number of anchors K (default 100, or "
                          "the --init-from codebook's K)."),
    seed: int = typer.Option(0, "--seed", help="Random seed (same seed, same codebook)."),
    n_init: int = typer.Option(12, "--n-init", help="k-means++ + warm-start runs; best kept."),
    max_iter: int = typer.Option(None, "--max-iter", help="Lloyd iterations at most "
                                 "(default 300); minibatch: passes over the data (default 5)."),
    method: str = typer.Option("lloyd", "--method", help="lloyd (in memory) or minibatch "
                               "(streams the parquet files)."),
    init_from: Path = typer.Option(None, "--init-from", help="Refit from an existing "
                                   "codebook's anchors (T must match)."),
    fit_split: str = typer.Option("train", "--fit-split", help="train: fit on the sample "
                                  "store's train logs only (the split normalize decided); all: "
                                  "every log (recorded in the manifest)."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing output."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable summary on stdout."),
) -> None:
    """Cluster the samples' futures into K anchors (k-means) and label them.

    Writes anchors.npy (K, T, 2), codebook.json (coverage under the paper's distance, labels,
    anchors_sha256), manifest.json, fan.png and coverage.png.

    Example:

        anchortools build-codebook out/samples -o out/codebook -k 100 --seed 0
    """
    from anchortools.anchors.codebook import build_codebook

    with progress_bar(desc="k-means", unit="iterations") as bar:
        summary = guarded(
            lambda: build_codebook(
                samples, output, k=k, seed=seed, n_init=n_init, max_iter=max_iter,
                method=method, init_from=init_from, overwrite=overwrite, progress=bar.update,
                fit_split=fit_split,
            ),
            as_json=as_json,
        )
    cov = summary["coverage"]
    human = (
        f"codebook: {summary['K']} anchors from {summary['n_samples']:,} samples "
        f"({summary['fit_split']} logs) in "
        f"{summary['iterations']} full-data Lloyd iteration(s) after the seeding runs -> "
        f"{summary['output']}\n"
        f"coverage (paper's distance): mean {cov['mean']:.3f} m, p90 {cov['p90']:.3f} m, "
        f"within 1 m {cov['within_1m']:.1%}\n"
        f"labels: {summary['label_counts']}\nanchors_sha256 {summary['anchors_sha256']}"
    )
    emit(summary, as_json, human)


def register(app: typer.Typer) -> None:
    """Add ``build-codebook`` to the root app."""
    app.command("build-codebook")(build_codebook_cmd)

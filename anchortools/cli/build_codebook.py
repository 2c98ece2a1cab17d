"""``anchortools build-codebook``: k-means anchors (the paper's trajectory-pattern codebook)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from anchortools.cli.common import AsJson, Overwrite, choices, emit, guarded
from anchortools.defaults import (
    CODEBOOK_METHODS,
    DEFAULT_CODEBOOK_METHOD,
    DEFAULT_FIT_SPLIT,
    DEFAULT_N_INIT,
    FIT_SPLITS,
)
from anchortools.progress import PhaseProgress

if TYPE_CHECKING:
    class Method(str, Enum): ...

    class FitSplit(str, Enum): ...
else:
    Method = choices("Method", CODEBOOK_METHODS)
    FitSplit = choices("FitSplit", FIT_SPLITS)


def build_codebook_cmd(
    samples: Annotated[Path, typer.Argument(help="Sample store folder (normalize's output).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Codebook folder to write.")],
    k: Annotated[
        int | None,
        typer.Option("-k", "--k", help="Number of anchors K (default 100, or the "
                                              "--init-from codebook's K)."),
    ] = None,
    seed: Annotated[int, typer.Option(help="Random seed (same seed, same codebook).")] = 0,
    n_init: Annotated[
        int, typer.Option(help="k-means++ + warm-start runs; best kept.")
    ] = DEFAULT_N_INIT,
    max_iter: Annotated[
        int | None,
        typer.Option(help="Lloyd iterations at most (default 300); minibatch: passes "
                                 "over the data (default 5)."),
    ] = None,
    method: Annotated[
        Method, typer.Option(help="lloyd (in memory) or minibatch (streams the parquet files).")
    ] = Method(DEFAULT_CODEBOOK_METHOD),
    init_from: Annotated[
        Path | None,
        typer.Option(help="Refit from an existing codebook's anchors (T must match)."),
    ] = None,
    fit_split: Annotated[
        FitSplit,
        typer.Option(help="train: fit on the sample store's train logs only (the split "
                          "normalize decided); all: every log (recorded in the manifest)."),
    ] = FitSplit(DEFAULT_FIT_SPLIT),
    overwrite: Overwrite = False,
    as_json: AsJson = False,
) -> None:
    """Cluster the samples' futures into K anchors (k-means) and label them.

    Writes anchors.npy (K, T, 2), codebook.json (coverage under the paper's distance, labels,
    anchors_sha256), manifest.json, fan.png and coverage.png.

    Example:

    \b
        anchortools build-codebook out/samples -o out/codebook -k 100 --seed 0
    """
    from anchortools.anchors.codebook import build_codebook

    phases = {"init": ("k-means init", "runs"), "lloyd": ("k-means", "iterations"),
              "pass": ("k-means", "passes")}
    with PhaseProgress(phases) as bar:
        summary = guarded(
            lambda: build_codebook(
                samples, output, k=k, seed=seed, n_init=n_init, max_iter=max_iter,
                method=method.value, init_from=init_from, overwrite=overwrite, progress=bar,
                fit_split=fit_split.value,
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
    emit(summary, as_json, human, output=output)


def register(app: typer.Typer) -> None:
    """Add ``build-codebook`` to the root app."""
    app.command("build-codebook")(build_codebook_cmd)

"""``anchortools soft-targets``: the paper's soft anchor target of every sample."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from anchortools.cli.common import AsJson, Overwrite, emit, guarded
from anchortools.defaults import DEFAULT_GAMMA, DEFAULT_TOP_N
from anchortools.progress import progress_bar


def soft_targets_cmd(
    samples: Annotated[Path, typer.Argument(help="Sample store folder (normalize's output).")],
    codebook: Annotated[Path, typer.Option(help="Codebook folder (build-codebook).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Targets store to write.")],
    top_n: Annotated[
        int, typer.Option(help="Nearest anchors sharing the target (the paper's N).")
    ] = DEFAULT_TOP_N,
    gamma: Annotated[
        float,
        typer.Option(help="Temperature in metres: weights exp(-d/gamma) over the top-N."),
    ] = DEFAULT_GAMMA,
    overwrite: Overwrite = False,
    as_json: AsJson = False,
) -> None:
    """Nearest anchor and top-N soft weights exp(-d/gamma) of every sample.

    d is the paper's distance, 1/T sum_t ||tau_t - a_t|| (metres).

    Example:

    \b
        anchortools soft-targets out/samples --codebook out/codebook -o out/targets --top-n 8
    """
    from anchortools.anchors.soft_targets import build_soft_targets

    with progress_bar(desc="soft targets", unit="sample") as bar:
        summary = guarded(
            lambda: build_soft_targets(samples, codebook, output, top_n=top_n, gamma=gamma,
                                       overwrite=overwrite, progress=bar.update),
            as_json=as_json,
        )
    human = (
        f"targets: {summary['n_samples']:,} samples in {summary['logs']} logs, top-{top_n}, "
        f"gamma {gamma:g} m -> {summary['output']}\n"
        f"nearest-anchor distance mean {summary['nearest_dist_mean']:.3f} m, "
        f"mean top-1 weight {summary['top1_weight_mean']:.3f}"
    )
    emit(summary, as_json, human, output=output)


def register(app: typer.Typer) -> None:
    """Add ``soft-targets`` to the root app."""
    app.command("soft-targets")(soft_targets_cmd)

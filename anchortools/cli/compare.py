"""``anchortools compare``: variants over seeds, from eval and drive reports, in one table."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from anchortools.cli.common import AsJson, Overwrite, emit, guarded
from anchortools.defaults import DEFAULT_BOOTSTRAP


def compare_cmd(
    reports: Annotated[list[Path], typer.Argument(help="eval and/or drive report folders.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Comparison folder to write.")],
    order: Annotated[
        str | None,
        typer.Option(help="Variants in table order, comma-separated (as the table names them; "
                          "default: as first seen). Adjacent variants are tested against each "
                          "other."),
    ] = None,
    bootstrap: Annotated[int, typer.Option(help="Bootstrap resamples.")] = DEFAULT_BOOTSTRAP,
    overwrite: Overwrite = False,
    as_json: AsJson = False,
) -> None:
    """Group reports by their run's variant (decision, flow and every non-default setting but
    the seed) and write OUT/metrics.json, summary.md and variants.png: mean ± std over seeds of
    the open-loop metrics (expert and dream rows) and the closed-loop scores, the baselines of
    the same rows and episodes, and paired bootstrap tests between adjacent variants and of
    each variant against constant velocity.

    Example:

    \b
        anchortools compare out/report out/drive -o out/compare
    """
    from anchortools.evaluate.compare import compare

    names = [v.strip() for v in order.split(",") if v.strip()] if order else None
    metrics = guarded(lambda: compare(reports, output, order=names, bootstrap=bootstrap,
                                      overwrite=overwrite),
                      as_json=as_json)
    lines = [f"compare: {len(metrics['variants'])} variant(s) from {len(reports)} report(s) "
             f"-> {output}"]
    for v, e in metrics["variants"].items():
        ol = e.get("open_loop", {}).get("model", {}).get("expert", {}).get("ade")
        cl = (e.get("closed_loop") or {}).get("ds")
        part = f"  {v}: seeds {e['seeds']}"
        if ol and ol["n"]:
            part += f", expert ADE {ol['mean']:.3f} ± {ol['std']:.3f}"
        if cl and cl["n"]:
            part += f", DS {cl['mean']:.1f} ± {cl['std']:.1f}"
        lines.append(part)
    emit(metrics, as_json, "\n".join(lines), output=output)


def register(app: typer.Typer) -> None:
    """Add ``compare`` to the root app."""
    app.command("compare")(compare_cmd)

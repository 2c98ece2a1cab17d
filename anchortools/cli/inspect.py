"""``anchortools inspect``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from anchortools.cli.common import emit, guarded


def inspect_cmd(
    store: Annotated[Path, typer.Argument(help="A dataset folder (or any store folder).")],
    rows: Annotated[int, typer.Option(min=0, help="Example rows to print.")] = 5,
    plot: Annotated[
        Path | None, typer.Option(help="Draw a few rows (trajectories, anchor, agents) to PNG.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the description as JSON.")] = False,
) -> None:
    """Describe a dataset (counts per split, kind and instruction; a few rows) or, briefly, any
    other store by its manifest.

    Example:

    \b
        anchortools inspect out/dataset --rows 3 --plot out/dataset_rows.png
    """
    from anchortools.dataset.inspect import describe, format_description

    desc = guarded(lambda: describe(store, rows=rows, plot=plot), as_json=as_json)
    emit(desc, as_json, format_description(desc), output=plot)


def register(app: typer.Typer) -> None:
    app.command("inspect")(inspect_cmd)

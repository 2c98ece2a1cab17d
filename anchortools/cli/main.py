"""``anchortools`` root command: composes one module per command (``cli/<command>.py``).

Each module in :data:`COMMANDS` defines ``register(app: typer.Typer) -> None``.
"""

from __future__ import annotations

import importlib
from typing import Annotated, Any

import typer

from anchortools import __version__

#: Columns --help may use where the terminal has them (click's default stops at 80).
HELP_WIDTH = 120

#: Command modules under ``anchortools.cli``, in the order of the pipeline.
COMMANDS: tuple[str, ...] = (
    "ingest",
    "normalize",
    "build_codebook",
    "soft_targets",
    "residual_stats",
    "make_dataset",
    "inspect",
    "simulate",
    "train",
    "eval",
    "drive",
    "compare",
)

app = typer.Typer(
    name="anchortools",
    help=(
        "Driving logs to decision-anchored VLA planners (AnchorVLA).\n\n"
        "The stages form a DAG; each reads the folders of earlier ones and writes one folder "
        "(-o):\n\n"
        "\b\n"
        "  (simulate ->) ingest -> normalize -> build-codebook\n"
        "  normalize + build-codebook -> soft-targets | residual-stats | make-dataset "
        "(+ ingest's logs)\n"
        "  make-dataset (+ residual-stats) -> train -> eval | drive -> compare\n\n"
        "inspect describes any store. Each command's --help has an example; --json "
        "prints a machine-readable summary (an error as {\"error\": ...})."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # click's own help layout: it honours the context's width (below) and prints the examples
    # (``\b`` blocks) as written, never wrapped, at any terminal width
    rich_markup_mode=None,
    context_settings={"max_content_width": HELP_WIDTH},
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"anchortools {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True,
                     help="Print the version and exit."),
    ] = False,
) -> None:
    """anchortools: driving logs to decision-anchored VLA planners."""


for _name in COMMANDS:
    importlib.import_module(f"anchortools.cli.{_name}").register(app)


def cli() -> Any:
    """The root command as click runs it: flags show no ``<bool>`` type in ``--help`` (an on/off
    switch takes no value)."""
    cmd = typer.main.get_command(app)
    stack = [cmd]
    while stack:
        c = stack.pop()
        stack.extend(getattr(c, "commands", {}).values())
        for p in c.params:
            if getattr(p, "param_type_name", "") == "option" and getattr(p, "is_flag", False):
                p.metavar = ""
        c.get_help_option = _bare_help(c.get_help_option)  # type: ignore[method-assign]
    return cmd


def _bare_help(make: Any) -> Any:
    def get_help_option(ctx: Any) -> Any:
        opt = make(ctx)
        if opt is not None:
            opt.metavar = ""
        return opt

    return get_help_option


def main() -> None:
    """Console-script entry point."""
    cli()()


if __name__ == "__main__":
    main()

"""``anchortools`` root command: composes one module per command (``cli/<command>.py``).

Each module in :data:`COMMANDS` defines ``register(app: typer.Typer) -> None``.
"""

from __future__ import annotations

import importlib
from typing import Annotated, Any

import typer

from anchortools import __version__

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
        "Pipeline: (simulate ->) ingest -> normalize -> build-codebook -> soft-targets -> "
        "residual-stats -> make-dataset -> train -> eval -> drive (-> compare); inspect shows "
        "any store. "
        "Every command: "
        "`anchortools CMD INPUT -o OUTPUT`, with an example in its --help."
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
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

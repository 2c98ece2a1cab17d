"""``anchortools`` root command: composes one module per command (``cli/<command>.py``).

Each module in :data:`COMMANDS` defines ``register(app: typer.Typer) -> None``.
"""

from __future__ import annotations

import importlib
import sys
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

#: The root's ``--help`` text.
HELP = (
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
)


def build_app(commands: tuple[str, ...] = COMMANDS) -> typer.Typer:
    """The root app with the command modules ``commands`` (all of :data:`COMMANDS` by
    default) registered."""
    root = typer.Typer(
        name="anchortools",
        help=HELP,
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
        # click's own help layout: it honours the context's width (below) and prints the
        # examples (``\b`` blocks) as written, never wrapped, at any terminal width
        rich_markup_mode=None,
        context_settings={"max_content_width": HELP_WIDTH},
    )
    root.callback()(_root)
    for name in commands:
        importlib.import_module(f"anchortools.cli.{name}").register(root)
    return root


def _version(value: bool) -> None:
    if value:
        typer.echo(f"anchortools {__version__}")
        raise typer.Exit()


def _root(
    version: Annotated[
        bool,
        typer.Option("--version", callback=_version, is_eager=True,
                     help="Print the version and exit."),
    ] = False,
) -> None:
    """anchortools: driving logs to decision-anchored VLA planners."""


_APP: typer.Typer | None = None


def __getattr__(name: str) -> Any:
    # ``app`` (every command) is built on first use: ``main`` builds only the command it runs
    global _APP
    if name == "app":
        if _APP is None:
            _APP = build_app()
        return _APP
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def _app_for(argv: list[str]) -> typer.Typer:
    """The app ``main`` runs for ``argv``: only the named command's module when the first
    argument names one (start-up then imports one command, not twelve), else every command
    (the root's ``--help``, ``--version``, a misspelt command's suggestions)."""
    first = argv[0] if argv else ""
    module = first.replace("-", "_")
    if module in COMMANDS and not first.startswith("-"):
        lean = build_app((module,))
        if any(c.name == first for c in lean.registered_commands):
            return lean
    return __getattr__("app")  # type: ignore[no-any-return]


def cli(root: typer.Typer | None = None) -> Any:
    """The root command as click runs it (``root``: default every command): flags show no
    ``<bool>`` type in ``--help`` (an on/off switch takes no value)."""
    cmd = typer.main.get_command(root if root is not None else __getattr__("app"))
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
    cli(_app_for(sys.argv[1:]))()


if __name__ == "__main__":
    main()

"""Shared behaviour of every command: error handling, exit codes, ``--json`` output."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer

from anchortools.errors import AnchortoolsError, InputError

__all__ = ["EXIT_BAD_INPUT", "emit", "fail", "guarded"]

EXIT_BAD_INPUT = 2

T = TypeVar("T")


def fail(message: str, code: int = EXIT_BAD_INPUT) -> typer.Exit:
    """Print ``error: message`` on one line to stderr and return the Exit to raise."""
    typer.echo(f"error: {' '.join(message.split())}", err=True)
    return typer.Exit(code)


def guarded(fn: Callable[[], T]) -> T:
    """Run a library call; bad input becomes one line on stderr and exit code 2."""
    try:
        return fn()
    except InputError as err:
        raise fail(str(err)) from None
    except AnchortoolsError as err:
        raise fail(str(err), code=1) from None
    except KeyboardInterrupt:
        raise fail("interrupted; nothing was written", code=130) from None


def emit(summary: dict[str, Any], as_json: bool, human: str) -> None:
    """Print the summary's warnings on stderr (``warning: ...``, one a line), then the
    machine-readable summary (``--json``) or the human line(s) on stdout."""
    for w in summary.get("warnings") or []:
        typer.echo(f"warning: {w}", err=True)
    if as_json:
        sys.stdout.write(json.dumps(summary, indent=2, default=str) + "\n")
    else:
        typer.echo(human)

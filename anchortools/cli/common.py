"""Shared behaviour of every command: error handling, exit codes, signals, ``--json`` output."""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from anchortools.background import settle
from anchortools.errors import AnchortoolsError, InputError, Interrupted, squash

__all__ = [
    "EXIT_BAD_INPUT",
    "Overwrite",
    "choices",
    "emit",
    "fail",
    "guarded",
    "terminate_as_interrupt",
]

EXIT_BAD_INPUT = 2

T = TypeVar("T")

#: ``--overwrite``, the same for every command that writes a folder.
Overwrite = Annotated[
    bool, typer.Option("--overwrite", help="Replace an existing output folder.")
]
#: The ``--json`` flag of a command whose JSON document is its summary.
AsJson = Annotated[bool, typer.Option("--json", help="Machine-readable summary on stdout.")]


def choices(name: str, values: Iterable[str]) -> Any:
    """A ``str`` Enum of ``values`` (each member named as its value) for an option that takes
    one of a fixed set: ``--help`` lists the set and the parser refuses anything else (exit
    2). Modules declare the name as an empty ``str`` Enum for the type checker."""
    return Enum(name, {v: v for v in values}, type=str)


def fail(message: str, code: int = EXIT_BAD_INPUT, *, as_json: bool = False) -> typer.Exit:
    """Print ``error: message`` on one line to stderr and return the Exit to raise; with
    ``as_json`` (the command's ``--json``) stdout also gets one document
    ``{"error": {"message", "exit_code"}}`` so a pipeline reading stdout sees the failure as
    JSON too."""
    text = squash(message)
    typer.echo(f"error: {text}", err=True)
    if as_json:
        sys.stdout.write(json.dumps({"error": {"message": text, "exit_code": code}}) + "\n")
        sys.stdout.flush()
    return typer.Exit(code)


def _raise_interrupted(signum: int, frame: Any) -> None:
    from anchortools.workers import stop_children

    stop_children()  # pool workers stop now rather than finish their tasks
    raise Interrupted(signum)


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Inside, SIGTERM and SIGINT raise :class:`Interrupted` (a KeyboardInterrupt), so the same
    clean-up runs for both (worker processes stopped, temporary output removed, locks
    released). A no-op off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, _raise_interrupted) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            if handler is not None:
                signal.signal(s, handler)


def _written_since(t0: float) -> str | None:
    store = sys.modules.get("anchortools.store")  # not imported: nothing was written
    done = [str(p) for t, p in getattr(store, "WRITTEN", []) if t >= t0]
    return f"{', '.join(done)} was written before the interrupt" if done else None


def guarded(fn: Callable[[], T], *, as_json: bool = False) -> T:
    """Run a library call; bad input becomes one line on stderr and exit code 2; SIGINT and
    SIGTERM become one line saying what was left on disk, exit code 130 / 143. ``as_json``:
    the command's ``--json``, under which the error is a JSON document on stdout too
    (:func:`fail`)."""
    t0 = time.monotonic()
    try:
        with terminate_as_interrupt():
            return fn()
    except InputError as err:
        raise _leaving(fail(str(err), as_json=as_json)) from None
    except AnchortoolsError as err:
        raise _leaving(fail(str(err), code=1, as_json=as_json)) from None
    except KeyboardInterrupt as err:
        signum = int(getattr(err, "signum", signal.SIGINT))
        left = getattr(err, "left", None) or _written_since(t0) or "nothing was written"
        what = "terminated" if signum == signal.SIGTERM else "interrupted"
        raise _leaving(fail(f"{what}; {left}", code=128 + signum, as_json=as_json)) from None


SETTLE_S = 10.0


def _leaving(exit_: typer.Exit) -> typer.Exit:
    """A failing command's way out: the stage's background work (a plot being drawn, inputs
    being hashed) may still be inside C++ code, and finalizing the interpreter under it can
    abort the process after the error was printed. Wait for it up to ``SETTLE_S``; past that,
    the process ends with the command's code when the interpreter exits, without finalizing
    (its clean-up has run by then: temporary output removed, locks released). A caller in the
    same process (a test's CliRunner) goes on as usual."""
    if not settle(SETTLE_S):
        atexit.register(_end_unfinalized, exit_.exit_code)
    return exit_


def _end_unfinalized(code: int) -> None:
    if settle(0.0):
        return  # the work ended meanwhile: finalize as usual
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def emit(summary: dict[str, Any], as_json: bool, human: str, *,
         output: str | Path | None) -> None:
    """Print the summary's warnings on stderr (``warning: ...``, one a line), then the
    machine-readable summary (``--json``) or the human line(s) on stdout.

    ``output``: what the command wrote, its ``-o`` folder (``inspect``: its ``--plot`` file,
    ``None`` without one); every ``--json`` document starts with it, as the absolute path under
    the key ``"output"``."""
    for w in summary.get("warnings") or []:
        typer.echo(f"warning: {w}", err=True)
    if as_json:
        where = None if output is None else str(Path(output).absolute())
        doc = {"output": where, **{k: v for k, v in summary.items() if k != "output"}}
        sys.stdout.write(json.dumps(doc, indent=2, default=str) + "\n")
    else:
        typer.echo(human)

"""Errors raised by anchortools.

Every error about *input* names the file and says what is wrong in one line; the CLI prints it
and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path

__all__ = [
    "AnchortoolsError",
    "CompatibilityError",
    "InputError",
    "Interrupted",
    "one_line",
    "squash",
]


class AnchortoolsError(Exception):
    """Base class of all anchortools errors."""


class InputError(AnchortoolsError):
    """Bad input: the file (or folder) and what is wrong with it.

    Args:
        path: the offending file or folder.
        message: what is wrong, one line, no trailing period needed.
    """

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = str(path)
        self.message = squash(message)  # always one line
        super().__init__(f"{self.path}: {self.message}")

    def __reduce__(self) -> tuple[type, tuple[str, str]]:  # survives process pools
        return (type(self), (self.path, self.message))


class CompatibilityError(InputError):
    """A store or manifest written with a format version this reader does not know."""


class Interrupted(KeyboardInterrupt):
    """SIGINT or SIGTERM, carrying what the interrupted command left on disk.

    Args:
        signum: the signal (2 SIGINT, 15 SIGTERM); the CLI exits with ``128 + signum``.
        left: what is on disk now, e.g. ``"RUN holds epoch 3 of 4; continue with --resume"``
            (None: nothing was written).
    """

    def __init__(self, signum: int = 2, left: str | None = None) -> None:
        super().__init__(signum, left)
        self.signum = signum
        self.left = left


def squash(text: object) -> str:
    """``text`` on one line: every run of whitespace (newlines included) one space."""
    return " ".join(str(text).split())


def one_line(err: BaseException, limit: int | None = 200) -> str:
    """A library exception's message on one line (its type's name when it has none), at most
    ``limit`` characters (None: all of it), for the InputError that names the file it came
    from."""
    text = squash(err) or type(err).__name__
    return text if limit is None or len(text) <= limit else text[: limit - 3] + "..."

"""Work a stage starts in a thread while it goes on (hashing its inputs, importing matplotlib,
drawing a plot), and the one rule for ending a process while such work runs.

A daemon thread still inside C or C++ code (matplotlib's Agg renderer, a numba kernel, Arrow)
when the interpreter finalizes can abort the process ("terminate called without an active
exception", exit -6) after the command has already printed its error. :func:`settle` is what a
command calls on the way out of a failure: it waits, bounded, for that work to end.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

__all__ = ["Background", "settle", "start_thread"]

_LIVE: set[threading.Thread] = set()
_LIVE_LOCK = threading.Lock()


def start_thread(target: Callable[[], None], name: str | None = None) -> threading.Thread:
    """Start ``target()`` in a daemon thread that :func:`settle` knows of."""

    def run() -> None:
        try:
            target()
        finally:
            with _LIVE_LOCK:
                _LIVE.discard(threading.current_thread())

    thread = threading.Thread(target=run, name=name, daemon=True)
    with _LIVE_LOCK:
        _LIVE.add(thread)
    thread.start()
    return thread


def settle(timeout: float) -> bool:
    """Wait up to ``timeout`` seconds in all for the threads started by :func:`start_thread`
    (and so by :class:`Background`) to end; True when none is left running."""
    deadline = time.monotonic() + timeout
    while True:
        with _LIVE_LOCK:
            live = [t for t in _LIVE if t.is_alive() and t is not threading.current_thread()]
        if not live:
            return True
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        live[0].join(left)


class Background:
    """``fn(*args)`` started now in a daemon thread; :meth:`result` waits for it and returns
    its value (or raises its exception).

    For work a stage needs only at the end and that releases the GIL, e.g. hashing its inputs
    (``hashlib`` and ``xxhash`` do) while the stage reads and computes. As a context manager,
    leaving the block waits for the thread.
    """

    def __init__(self, fn: Callable[..., Any], *args: Any) -> None:
        self._out: list[Any] = []
        self._err: list[BaseException] = []

        def run() -> None:
            try:
                self._out.append(fn(*args))
            except BaseException as err:  # handed to the caller of result()
                self._err.append(err)

        self._thread = start_thread(run)

    def __enter__(self) -> Background:
        return self

    def __exit__(self, *exc: object) -> None:
        self._thread.join()  # done, whichever way the block ends (its errors: result())

    def result(self) -> Any:
        self._thread.join()
        if self._err:
            raise self._err[0]
        return self._out[0]

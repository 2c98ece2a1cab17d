"""Worker process pools that never outlive the command that started them.

A pool's workers die with their parent: on Linux the kernel sends them SIGKILL when the parent
exits (``PR_SET_PDEATHSIG``, so even a SIGKILL of the parent leaves no orphan); elsewhere a
watchdog thread in each worker exits within a second of the parent's death.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor

__all__ = ["process_pool", "stop_children"]

_PR_SET_PDEATHSIG = 1


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(0.5)
        if os.getppid() != parent:
            os._exit(1)


def die_with_parent(parent: int) -> None:
    """Pool initializer: end this worker when process ``parent`` exits."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the parent died before the line above
        os._exit(1)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


def process_pool(workers: int, context: str | None = None) -> ProcessPoolExecutor:
    """A ``ProcessPoolExecutor`` of ``workers`` processes (``context``: ``spawn``, ``fork``,
    ... or the platform default) whose workers die with this process."""
    ctx = mp.get_context(context) if context else None
    return ProcessPoolExecutor(
        workers, mp_context=ctx, initializer=die_with_parent, initargs=(os.getpid(),)
    )


def stop_children() -> None:
    """Terminate this process's multiprocessing children (pool workers), e.g. on SIGTERM, so
    an interrupted command does not wait for its running tasks."""
    for child in mp.active_children():
        with contextlib.suppress(OSError, ValueError):
            child.terminate()

"""Running a ``pipelines/*.sh`` script from a test: this interpreter's environment first on
``PATH`` (so the script's ``anchortools`` and ``python`` are the ones under test), no display,
matplotlib's file backend."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

__all__ = ["run_pipeline"]


def run_pipeline(script: Path, *args: str | Path, timeout: float = 900,
                 **env: str) -> subprocess.CompletedProcess[str]:
    """``bash SCRIPT ARGS...`` with ``env`` added to the environment; its output captured, its
    exit status left to the caller."""
    full = dict(os.environ)
    full["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{full.get('PATH', '')}"
    full.update(SDL_VIDEODRIVER="dummy", MPLBACKEND="Agg", **env)
    return subprocess.run(["bash", str(script), *map(str, args)], env=full,
                          capture_output=True, text=True, timeout=timeout, check=False)

"""Checkpoints: ``RUN/checkpoints/last/{model.safetensors, optimizer.pt, state.json}``.

A checkpoint folder is written next to its final place and renamed over it, so an interrupted
save leaves the previous checkpoint intact.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_model, save_model

from anchortools.errors import InputError
from anchortools.store import clean_stale, sibling_name

__all__ = [
    "CHECKPOINT_DIR",
    "load_checkpoint",
    "read_state",
    "save_checkpoint",
    "update_state",
]

CHECKPOINT_DIR = Path("checkpoints") / "last"


def save_checkpoint(
    run_dir: str | Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None,
    state: dict[str, Any],
    name: str = "last",
) -> Path:
    """Write weights (safetensors), optimizer state and ``state.json`` to
    ``RUN/checkpoints/NAME`` (``last``: resume; ``best``: the selected epoch); returns the
    folder."""
    final = Path(run_dir).absolute() / "checkpoints" / name
    final.parent.mkdir(parents=True, exist_ok=True)
    clean_stale(final)  # a killed save's leftovers (their owner process is gone)
    tmp = sibling_name(final, "tmp")
    tmp.mkdir()
    try:
        save_model(model, str(tmp / "model.safetensors"))
        torch.save(optimizer.state_dict() if optimizer is not None else {}, tmp / "optimizer.pt")
        (tmp / "state.json").write_text(json.dumps(state, indent=2, default=str) + "\n")
        if final.exists():
            old = sibling_name(final, "old")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def update_state(run_dir: str | Path, name: str, **fields: Any) -> Path:
    """Replace fields of a checkpoint's ``state.json`` (atomically; the weights are untouched)."""
    path = Path(run_dir) / "checkpoints" / name / "state.json"
    state = json.loads(path.read_text())
    state.update(fields)
    tmp = path.with_name(f".state.json.tmp-{os.getpid()}")
    tmp.write_text(json.dumps(state, indent=2, default=str) + "\n")
    os.replace(tmp, path)
    return path


def read_state(run_dir: str | Path, name: str = "last") -> dict[str, Any]:
    """A checkpoint's ``state.json`` (``RUN/checkpoints/NAME``).

    Raises:
        InputError: the run has no (readable) checkpoint.
    """
    rel = Path("checkpoints") / name / "state.json"
    path = Path(run_dir) / rel
    if not path.is_file():
        raise InputError(run_dir, f"run has no checkpoint ({rel})")
    try:
        return json.loads(path.read_text())
    except ValueError as err:
        raise InputError(path, f"unreadable checkpoint state: {err}") from None


def load_checkpoint(
    run_dir: str | Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    map_location: str | torch.device = "cpu",
    name: str = "last",
) -> dict[str, Any]:
    """Load a checkpoint's weights (strict) and, if given, optimizer state; returns the
    state dict."""
    state = read_state(run_dir, name)
    folder = Path(run_dir) / "checkpoints" / name
    try:
        missing, unexpected = load_model(model, str(folder / "model.safetensors"), strict=True)
    except (RuntimeError, OSError) as err:
        raise InputError(
            folder / "model.safetensors", f"weights do not fit the model: {err}"
        ) from None
    del missing, unexpected
    if optimizer is not None:
        opt_state = torch.load(folder / "optimizer.pt", map_location=map_location)
        if opt_state:
            optimizer.load_state_dict(opt_state)
    return state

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
from safetensors import SafetensorError
from safetensors.torch import load_model, save_model

from anchortools.errors import InputError, one_line
from anchortools.schema import FORMAT_VERSION
from anchortools.store import clean_stale, read_json, read_manifest, sibling_name

__all__ = [
    "CHECKPOINT_DIR",
    "RUN_CODEBOOK_KIND",
    "STATE_KIND",
    "load_checkpoint",
    "read_state",
    "save_checkpoint",
    "update_state",
]

CHECKPOINT_DIR = Path("checkpoints") / "last"
#: ``kind`` of ``state.json``.
STATE_KIND = "checkpoint_state"
#: ``kind`` of a run's ``codebook.json`` (written by ``train``, read by ``eval``).
RUN_CODEBOOK_KIND = "run_codebook"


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
        state = {"format_version": FORMAT_VERSION, "kind": STATE_KIND, **state}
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
    """A checkpoint's ``state.json`` (``RUN/checkpoints/NAME``; format_version and kind
    checked; the run's ``manifest.json``, where there is one, too).

    Raises:
        InputError: the run has no (readable) checkpoint, or a damaged manifest.
    """
    run_dir = Path(run_dir)
    if (run_dir / "manifest.json").exists():
        read_manifest(run_dir, kind="run")
    rel = Path("checkpoints") / name / "state.json"
    path = run_dir / rel
    if not path.is_file():
        raise InputError(run_dir, f"run has no checkpoint ({rel})")
    state = read_json(path, kind=STATE_KIND)
    for key in ("model_config", "epochs_done", "step", "stage"):
        if key not in state:
            raise InputError(path, f"checkpoint state has no {key!r}")
    return state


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
    weights = folder / "model.safetensors"
    if not weights.is_file():
        raise InputError(weights, "no such file")
    try:
        load_model(model, str(weights), strict=True)
    except SafetensorError as err:
        raise InputError(weights, f"unreadable safetensors file: {one_line(err)}") from None
    except (RuntimeError, OSError, ValueError, KeyError) as err:
        raise InputError(weights, f"weights do not fit the model: {one_line(err)}") from None
    if optimizer is not None:
        opt_path = folder / "optimizer.pt"
        if not opt_path.is_file():
            raise InputError(opt_path, "no such file")
        try:
            # weights_only: tensors and plain containers only, never arbitrary pickled code
            opt_state = torch.load(opt_path, map_location=map_location, weights_only=True)
        except Exception as err:  # torch raises many kinds on a damaged file
            raise InputError(opt_path, f"unreadable optimizer state: {one_line(err)}") from None
        if opt_state:
            if not isinstance(opt_state, dict):
                raise InputError(opt_path, "optimizer state is not a state dict")
            try:
                optimizer.load_state_dict(opt_state)
            except (ValueError, KeyError, TypeError, RuntimeError) as err:
                raise InputError(
                    opt_path, f"optimizer state does not fit the model: {one_line(err)}"
                ) from None
    return state

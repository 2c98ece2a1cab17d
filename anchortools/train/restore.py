"""Load a trained run back: config, anchors, labels, tokenizer and the last weights."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from anchortools.errors import InputError
from anchortools.store import read_manifest
from anchortools.train.checkpoint import load_checkpoint, read_state

__all__ = ["TrainedRun", "load_run"]


@dataclass
class TrainedRun:
    """A run folder's model (eval mode) and what it was trained with."""

    model: torch.nn.Module
    model_config: Any
    state: dict[str, Any]
    manifest: dict[str, Any]
    anchors: np.ndarray
    labels: list[str]
    dt: float
    codebook_sha256: str
    checkpoint: Path  # the checkpoint folder the weights came from (best, else last)


def load_run(run_dir: str | Path, device: str | torch.device = "cpu") -> TrainedRun:
    """Rebuild the model of ``run_dir`` from its selected checkpoint: ``checkpoints/best`` (the
    lowest validation loss of the stage the run reached) when there is one, else
    ``checkpoints/last``.

    Raises:
        InputError: not a run folder, or weights that do not fit the saved config.
    """
    from anchortools.model.config import ModelConfig
    from anchortools.train.loop import build_model, load_tokenizer_and_lm

    run_dir = Path(run_dir)
    manifest = read_manifest(run_dir, kind="run")
    state = read_state(run_dir)
    checkpoint = "last"
    if (run_dir / "checkpoints" / "best" / "state.json").is_file():
        best = read_state(run_dir, "best")
        if best.get("stage") == state.get("stage"):  # the selected epoch of the stage reached
            state, checkpoint = best, "best"
    try:
        cfg = ModelConfig.from_dict(state["model_config"])
    except (KeyError, ValueError) as err:
        raise InputError(
            run_dir / "checkpoints", f"bad model config in state.json: {err}"
        ) from None
    apath, cpath = run_dir / "anchors.npy", run_dir / "codebook.json"
    if not apath.is_file() or not cpath.is_file():
        raise InputError(run_dir, "run folder has no anchors.npy / codebook.json")
    anchors = np.load(apath)
    cb = json.loads(cpath.read_text())
    tokenizer, lm = load_tokenizer_and_lm(run_dir, cfg)
    model = build_model(cfg, anchors, tokenizer, lm)
    load_checkpoint(run_dir, model, name=checkpoint)
    model.to(device).eval()
    return TrainedRun(
        model=model,
        model_config=cfg,
        state=state,
        manifest=manifest,
        anchors=anchors,
        labels=list(cb["labels"]),
        dt=float(cb["dt"]),
        codebook_sha256=str(cb["anchors_sha256"]),
        checkpoint=run_dir / "checkpoints" / checkpoint,
    )

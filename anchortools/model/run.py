"""Load a trained run back: config, anchors, labels, tokenizer and the last weights."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from anchortools.errors import InputError
from anchortools.model.checkpoint import (
    RUN_CODEBOOK_KIND,
    load_checkpoint,
    read_state,
)
from anchortools.store import file_sha256, load_npy, read_json, read_manifest

if TYPE_CHECKING:
    from anchortools.model.planner import AnchorVLA
    from anchortools.model.processor import Processor

__all__ = ["TrainedRun", "export_hf", "load_run", "read_run_anchors"]


@dataclass
class TrainedRun:
    """A run folder's model (eval mode) and what it was trained with."""

    model: AnchorVLA
    model_config: Any
    state: dict[str, Any]
    manifest: dict[str, Any]
    anchors: np.ndarray
    labels: list[str]
    dt: float
    codebook_sha256: str
    checkpoint: Path  # the checkpoint folder the weights came from (best, else last)
    frame: str = "rep103"

    @property
    def processor(self) -> Processor:
        """The processor of the run's batches (its tokenizer and model config)."""
        from anchortools.model.processor import processor_for

        return processor_for(self.model)


def read_run_anchors(run_dir: str | Path) -> tuple[np.ndarray, dict[str, Any]]:
    """A run's ``anchors.npy`` (checked against the sha256 its own ``codebook.json`` records)
    and that ``codebook.json``.

    Raises:
        InputError: a missing or damaged file, or anchors that are not the recorded ones.
    """
    run_dir = Path(run_dir)
    apath, cpath = run_dir / "anchors.npy", run_dir / "codebook.json"
    cb = read_json(cpath, kind=RUN_CODEBOOK_KIND)
    for key, typ in (("anchors_sha256", str), ("anchors_npy_sha256", str), ("labels", list),
                     ("dt", (int, float)), ("frame", str)):
        if not isinstance(cb.get(key), typ):
            raise InputError(cpath, f"has no {key!r}")
    anchors = load_npy(apath)
    if file_sha256(apath) != cb["anchors_npy_sha256"]:
        raise InputError(apath, "sha256 differs from the anchors_npy_sha256 in codebook.json")
    if anchors.ndim != 3 or anchors.shape[2] != 2 or len(cb["labels"]) != len(anchors):
        raise InputError(apath, f"shape {anchors.shape} does not fit {len(cb['labels'])} labels")
    return anchors.astype(np.float32, copy=False), cb


def load_run(run_dir: str | Path, device: str | torch.device = "cpu") -> TrainedRun:
    """Rebuild the model of ``run_dir`` from its selected checkpoint: ``checkpoints/best`` (the
    lowest validation loss of the stage the run reached) when there is one, else
    ``checkpoints/last``.

    Raises:
        InputError: not a run folder, or weights that do not fit the saved config.
    """
    from anchortools.model.build import build_model, load_tokenizer_and_lm, load_vision
    from anchortools.model.config import ModelConfig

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
    except (KeyError, ValueError, TypeError) as err:
        raise InputError(
            run_dir / "checkpoints" / checkpoint / "state.json",
            f"bad model config in state.json: {err}"
        ) from None
    anchors, cb = read_run_anchors(run_dir)
    tokenizer, lm = load_tokenizer_and_lm(run_dir, cfg)
    model = build_model(cfg, anchors, tokenizer, lm, load_vision(run_dir, cfg))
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
        frame=str(cb["frame"]),
    )


def export_hf(run_dir: str | Path, out: str | Path, overwrite: bool = False) -> Path:
    """The fine-tuned LM of an ``hf``-backbone run (its selected checkpoint) as a folder that
    ``AutoModelForCausalLM.from_pretrained`` / ``AutoTokenizer.from_pretrained`` load: weights,
    config and the tokenizer with the anchor tokens; plus a ``manifest.json`` (kind
    ``hf_export``) naming the run. Written atomically (``OutputDir``).

    Raises:
        InputError: not a run, not an ``hf``-backbone run, or ``out`` may not be written.
    """
    from anchortools.model.hf import HFBackbone
    from anchortools.store import OutputDir, write_manifest

    trained = load_run(run_dir)
    if trained.model_config.backbone != "hf":
        raise InputError(Path(run_dir), "only a run with backbone hf has a Hugging Face LM to "
                                        "export (this one is the small backbone)")
    backbone = trained.model.backbone
    assert isinstance(backbone, HFBackbone)  # what backbone "hf" builds
    with OutputDir(out, overwrite=overwrite, inputs=[run_dir], kind="hf_export") as tmp:
        backbone.lm.save_pretrained(str(tmp))
        trained.model.tokenizer.save(tmp)
        write_manifest(tmp, "hf_export", run=str(Path(run_dir).absolute()),
                       checkpoint=trained.state.get("epochs_done"))
    return Path(out)


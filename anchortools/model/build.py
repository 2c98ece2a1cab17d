"""Building an AnchorVLA from a run's files, shared by the trainer, ``eval`` and ``drive``
(which must not import the trainer): the model from its config, the tokenizer and LM, the
vision tower, batches to a device."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from anchortools.model.planner import AnchorVLA

__all__ = ["HF_DIR", "VISION_DIR", "build_model", "load_tokenizer_and_lm", "load_vision",
           "move_batch"]

#: The run's own Hugging Face files (tokenizer, LM config) for ``backbone="hf"``.
HF_DIR = "hf"
#: The run's own Hugging Face vision files (tower config, image processor) for ``vision="hf"``.
VISION_DIR = "vision"


def move_batch(batch: dict[str, Any], device: torch.device) -> dict[str, Any]:
    """Tensors of a collated batch to ``device`` (lists of strings stay as they are)."""
    return {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}


def build_model(model_cfg: Any, anchors: Any, tokenizer: Any, lm: Any = None,
                vision: tuple[Any, Any] | None = None) -> AnchorVLA:
    """``AnchorVLA(config, anchors, tokenizer)`` (imported here: the model package is heavy);
    ``lm`` and ``vision`` (``(tower, image_processor)``) as :func:`load_tokenizer_and_lm` and
    :func:`load_vision` give them."""
    from anchortools.model.planner import AnchorVLA

    a = torch.as_tensor(anchors, dtype=torch.float32)
    return AnchorVLA(model_cfg, a, tokenizer, lm=lm, vision=vision)


def load_vision(run_dir: Path, model_cfg: Any, from_run: bool = True
                ) -> tuple[Any, Any] | None:
    """For ``vision="hf"`` the vision tower and its image processor: from the run's own
    ``RUN/vision/`` (``from_run``, where it exists: the weights come from the checkpoint, so
    the source folder may be gone), else pretrained from ``vision_path``; None for the other
    visions (the patch stem needs no files)."""
    if model_cfg.vision != "hf":
        return None
    from anchortools.model.vision import load_hf_vision, load_hf_vision_from_run

    saved = Path(run_dir) / VISION_DIR
    if from_run and (saved / "config.json").is_file():
        return load_hf_vision_from_run(saved)
    return load_hf_vision(model_cfg.vision_path)


def load_tokenizer_and_lm(run_dir: Path, model_cfg: Any, from_run: bool = True
                          ) -> tuple[Any, Any]:
    """The run's tokenizer (``RUN/tokenizer.json``), or for ``backbone="hf"`` the LM and its
    tokenizer (returned as ``(tokenizer, lm)``; ``lm`` None otherwise): from the run's own
    ``RUN/hf/`` (``from_run``, where it exists: the weights come from the checkpoint, so the
    source folder may be gone), else pretrained from ``hf_path``."""
    if model_cfg.backbone == "hf":
        from anchortools.model.hf import load_hf, load_hf_from_config

        saved = Path(run_dir) / HF_DIR
        if from_run and (saved / "config.json").is_file():
            lm, tok = load_hf_from_config(saved, int(model_cfg.num_anchors))
        else:
            lm, tok = load_hf(model_cfg.hf_path, int(model_cfg.num_anchors))
        return tok, lm
    from anchortools.model.tokenizer import load_tokenizer

    return load_tokenizer(run_dir / "tokenizer.json", int(model_cfg.num_anchors)), None

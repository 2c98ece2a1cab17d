"""The AnchorVLA model: backbone, DAAR decision heads, DARF decoder (see docs/model.md)."""

from __future__ import annotations

from anchortools.model.config import ModelConfig
from anchortools.model.planner import AnchorVLA, Prediction
from anchortools.model.processor import Processor
from anchortools.model.tokenizer import Tokenizer, build_tokenizer, load_tokenizer

__all__ = ["AnchorVLA", "ModelConfig", "Prediction", "Processor", "Tokenizer",
           "build_tokenizer", "load_tokenizer"]

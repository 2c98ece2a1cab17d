"""A Hugging Face causal LM (Qwen2 family, ...) from a LOCAL folder, behind the backbone interface.

``transformers`` is imported only here, inside the functions, so the small backbone works
without it. Nothing is downloaded (``local_files_only=True``).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any, cast

import torch

from anchortools.dataset.prompts import ANCHOR_CONTROL_TOKEN, anchor_token, special_tokens
from anchortools.errors import InputError
from anchortools.model.backbone import Backbone

__all__ = ["HFBackbone", "HFTokenizer", "load_hf", "load_hf_from_config", "save_hf_files"]


class HFTokenizer:
    """A ``transformers`` tokenizer with the interface of
    :class:`anchortools.model.tokenizer.Tokenizer` (``encode``, ``token_id``, ``anchor_ids``,
    ``control_id``, ``pad_id``, ``vocab_size``)."""

    def __init__(self, tok: Any, num_anchors: int) -> None:
        self.hf = tok
        self.num_anchors = int(num_anchors)
        self.pad_id = int(tok.pad_token_id)
        self.unk_id = tok.unk_token_id

    @property
    def vocab_size(self) -> int:
        return len(self.hf)

    def token_id(self, token: str) -> int:
        i = self.hf.convert_tokens_to_ids(token)
        if i is None or i == self.hf.unk_token_id:
            raise KeyError(token)
        return int(i)

    @property
    def anchor_ids(self) -> list[int]:
        return [self.token_id(anchor_token(k)) for k in range(self.num_anchors)]

    @property
    def control_id(self) -> int:
        return self.token_id(ANCHOR_CONTROL_TOKEN)

    def encode(self, text: str) -> list[int]:
        return list(self.hf(text, add_special_tokens=False)["input_ids"])

    def decode(self, ids: Iterable[int]) -> str:
        return self.hf.decode([int(i) for i in ids])

    def save(self, path: str | Path) -> Path:
        """``save_pretrained`` into the folder ``path``."""
        self.hf.save_pretrained(str(path))
        return Path(path)


def load_hf(path: str | Path, num_anchors: int) -> tuple[Any, HFTokenizer]:
    """Causal LM and tokenizer from a local folder, with the dataset's special tokens added
    (``prompts.special_tokens(K)``) and the embeddings resized to the new vocabulary.

    Raises:
        InputError: ``path`` is not a folder or holds no loadable model/tokenizer.
    """
    from transformers import AutoModelForCausalLM, AutoTokenizer

    p = Path(path)
    if not p.is_dir():
        raise InputError(p, "not a folder (a local Hugging Face model is needed)")
    try:
        tok = AutoTokenizer.from_pretrained(str(p), local_files_only=True)
        lm = AutoModelForCausalLM.from_pretrained(str(p), local_files_only=True)
    except (OSError, ValueError) as err:
        raise InputError(p, f"cannot load a causal LM: {str(err).splitlines()[0]}") from None
    tok.add_tokens(special_tokens(num_anchors), special_tokens=True)
    if tok.pad_token_id is None:
        if tok.eos_token is not None:
            tok.pad_token = tok.eos_token
        else:
            tok.add_special_tokens({"pad_token": "<pad>"})
    _fit_embeddings(lm, tok)
    return lm, HFTokenizer(tok, num_anchors)


def _fit_embeddings(lm: Any, tok: Any) -> None:
    """Grow the LM's token embeddings to the tokenizer's vocabulary (the added tokens)."""
    # a causal LM's input embeddings are an nn.Embedding (resize_token_embeddings needs one)
    embeddings = cast(torch.nn.Embedding, lm.get_input_embeddings())
    if embeddings.num_embeddings < len(tok):
        lm.resize_token_embeddings(len(tok))


def save_hf_files(folder: str | Path, lm: Any, tokenizer: HFTokenizer) -> Path:
    """What rebuilds the LM without its source folder: the tokenizer (with the added tokens)
    and the LM's config, ``save_pretrained`` into ``folder`` (no weights: the run's checkpoint
    holds them)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tokenizer.save(folder)
    lm.config.save_pretrained(str(folder))
    return folder


def load_hf_from_config(folder: str | Path, num_anchors: int) -> tuple[Any, HFTokenizer]:
    """The LM built from :func:`save_hf_files`' config (weights random until a checkpoint is
    loaded into it) and the saved tokenizer.

    Raises:
        InputError: ``folder`` holds no loadable tokenizer or config.
    """
    from transformers import AutoConfig, AutoModelForCausalLM, AutoTokenizer

    p = Path(folder)
    try:
        tok = AutoTokenizer.from_pretrained(str(p), local_files_only=True)
        config = AutoConfig.from_pretrained(str(p), local_files_only=True)
    except (OSError, ValueError) as err:
        raise InputError(p, f"cannot load the run's LM files: {str(err).splitlines()[0]}"
                         ) from None
    lm = AutoModelForCausalLM.from_config(config)
    _fit_embeddings(lm, tok)
    return lm, HFTokenizer(tok, num_anchors)


class HFBackbone(Backbone):
    """The LM fed through ``inputs_embeds``; hidden states come back as float32."""

    def __init__(self, lm: Any) -> None:
        super().__init__()
        self.lm = lm
        self.hidden_size = int(lm.config.hidden_size)
        self.vocab_size = int(lm.get_input_embeddings().num_embeddings)

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        return self.lm.get_input_embeddings()(ids).float()

    def forward(self, embeds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        dtype = self.lm.get_input_embeddings().weight.dtype
        out = self.lm.base_model(inputs_embeds=embeds.to(dtype), attention_mask=mask.long(),
                                 use_cache=False)
        return out.last_hidden_state.float()

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        head = self.lm.get_output_embeddings()
        return head(hidden.to(head.weight.dtype)).float()

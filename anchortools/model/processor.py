"""The processor: a collated batch's texts to the token tensors :class:`~anchortools.model.
planner.AnchorVLA` reads. Tokenising and padding happen here, outside the model, so the model
sees tensors only; training, ``eval`` and ``drive`` all pass their batches through it.

What it adds to the batch (every other key is kept as it is)::

    prompt_ids  (B, P) long  each row's prompt tokens (at most ``max_prompt_tokens``), padded
    prompt_len  (B,)   long  the real tokens of each row of ``prompt_ids``
    answer_ids  (B, A) long  each row's logged answer without its ``<ANCHOR> <anchor_k>``
                             suffix (at most ``max_answer_tokens``; none for driving rows in
                             the no-reasoning layout), padded
    answer_len  (B,)   long

Padding is the tokenizer's ``pad_id``; the model reads ``ids[:len]`` of each row, so the pad
value never reaches it.

For training, :meth:`Processor.table` tokenises a whole split once (a :class:`TokenTable`) and
:meth:`TokenTable.take` gives any batch of its rows the same four tensors ``__call__`` would,
without tokenising again; :meth:`TokenTable.lengths` are what the length buckets of
:mod:`anchortools.train.batches` sort by.
"""

from __future__ import annotations

from typing import Any

import torch

from anchortools.dataset.prompts import ANCHOR_TOKEN_RE

__all__ = ["PROCESSED_KEYS", "Processor", "TokenTable", "pad_ids", "processor_for", "token_rows"]

#: The keys :meth:`Processor.__call__` adds.
PROCESSED_KEYS = ("prompt_ids", "prompt_len", "answer_ids", "answer_len")


class Processor:
    """Tokenises and pads a batch for a model of ``config`` with ``tokenizer``.

    Args:
        tokenizer: the run's tokenizer (:class:`~anchortools.model.tokenizer.Tokenizer` or the
            :class:`~anchortools.model.hf.HFTokenizer`).
        config: the model's :class:`~anchortools.model.config.ModelConfig` (its
            ``max_prompt_tokens``, ``max_answer_tokens`` and ``reason_first``).
    """

    def __init__(self, tokenizer: Any, config: Any) -> None:
        self.tokenizer = tokenizer
        self.config = config

    def prompt_ids(self, batch: dict[str, Any]) -> list[list[int]]:
        """Token ids of each row's prompt, cut at ``max_prompt_tokens``."""
        n = int(self.config.max_prompt_tokens)
        return [self.tokenizer.encode(str(p))[:n] for p in batch["prompt"]]

    def answer_ids(self, batch: dict[str, Any]) -> list[list[int]]:
        """Token ids of each row's logged answer text (without the anchor suffix), cut at
        ``max_answer_tokens``; empty for driving rows in the no-reasoning layout (they carry
        no language)."""
        c, tok = self.config, self.tokenizer
        n = len(batch["prompt"])
        kinds = list(batch.get("kind", ["driving"] * n))
        answers = list(batch.get("answer", [""] * n))
        out: list[list[int]] = []
        for i in range(n):
            if not c.reason_first and kinds[i] == "driving":
                out.append([])
                continue
            text = ANCHOR_TOKEN_RE.sub("", str(answers[i])).strip()
            out.append(tok.encode(text)[: c.max_answer_tokens] if text else [])
        return out

    def __call__(self, batch: dict[str, Any]) -> dict[str, Any]:
        """A copy of ``batch`` with :data:`PROCESSED_KEYS` added (CPU tensors)."""
        pad = int(self.tokenizer.pad_id)
        out = dict(batch)
        out["prompt_ids"], out["prompt_len"] = pad_ids(self.prompt_ids(batch), pad)
        out["answer_ids"], out["answer_len"] = pad_ids(self.answer_ids(batch), pad)
        return out

    def table(self, data: dict[str, Any]) -> TokenTable:
        """Every row of ``data`` (a split's columns: ``prompt``, ``answer``, ``kind``; e.g.
        ``AnchorDataset.data``) tokenised once."""
        rows = {"prompt": list(data.get("prompt", [])), "answer": list(data.get("answer", [])),
                "kind": list(data.get("kind", []))}
        n = len(rows["prompt"])
        for k, default in (("answer", ""), ("kind", "driving")):
            if len(rows[k]) != n:
                rows[k] = [default] * n
        return TokenTable(self.prompt_ids(rows), self.answer_ids(rows),
                          int(self.tokenizer.pad_id))

    def decode(self, ids: list[int]) -> str:
        """Text of generated token ids."""
        return str(self.tokenizer.decode(ids))


def pad_ids(rows: list[list[int]], pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Id lists as a right-padded ``(B, max len)`` tensor and their lengths ``(B,)``."""
    width = max((len(r) for r in rows), default=0)
    ids = torch.full((len(rows), width), pad, dtype=torch.long)
    for i, r in enumerate(rows):
        if r:
            ids[i, : len(r)] = torch.tensor(r, dtype=torch.long)
    return ids, torch.tensor([len(r) for r in rows], dtype=torch.long)


class TokenTable:
    """A split's prompt and answer ids, tokenised once and padded to the split's longest.

    ``take(rows)`` is what :meth:`Processor.__call__` adds to a batch of those rows: each
    tensor cut to the batch's own longest row, so a batch is never padded wider than it
    needs."""

    def __init__(self, prompts: list[list[int]], answers: list[list[int]], pad: int) -> None:
        if len(prompts) != len(answers):
            raise ValueError(f"{len(prompts)} prompts, {len(answers)} answers")
        self.pad = int(pad)
        self.prompt_ids, self.prompt_len = pad_ids(prompts, self.pad)
        self.answer_ids, self.answer_len = pad_ids(answers, self.pad)

    def __len__(self) -> int:
        return int(self.prompt_len.shape[0])

    def lengths(self) -> torch.Tensor:
        """Prompt plus answer tokens of every row ``(N,)``: the part of a row's sequence whose
        length varies (the scene tokens and the control token are the same for all)."""
        return self.prompt_len + self.answer_len

    def take(self, rows: Any) -> dict[str, torch.Tensor]:
        """:data:`PROCESSED_KEYS` of a batch of ``rows`` (indices into the table)."""
        sel = torch.as_tensor(rows, dtype=torch.long).reshape(-1)
        out: dict[str, torch.Tensor] = {}
        for key in ("prompt", "answer"):
            ids, lens = getattr(self, f"{key}_ids"), getattr(self, f"{key}_len")[sel]
            width = int(lens.max()) if len(sel) else 0
            out[f"{key}_ids"] = ids[sel, :width].clone()
            out[f"{key}_len"] = lens.clone()
        return out


def token_rows(batch: dict[str, Any], key: str) -> list[list[int]]:
    """The unpadded rows of ``batch[key]`` (``prompt_ids`` or ``answer_ids``) as id lists.

    Raises:
        ValueError: the batch did not go through a :class:`Processor`.
    """
    if key not in batch or f"{key[:-4]}_len" not in batch:
        raise ValueError(f"the batch has no {key!r}: pass it through "
                         "anchortools.model.processor.Processor first")
    ids = batch[key].tolist()
    lens = batch[f"{key[:-4]}_len"].tolist()
    return [row[: int(n)] for row, n in zip(ids, lens, strict=True)]


def processor_for(model: Any) -> Processor:
    """The processor of a built model (its tokenizer and config)."""
    return Processor(model.tokenizer, model.config)

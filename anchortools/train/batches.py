"""The trainer's batches: an epoch's row order (shuffled, optionally in length buckets) and the
collated, tokenised batches of a split, without a per-item ``DataLoader``.

The split is tokenised once (:meth:`~anchortools.model.processor.Processor.table`); each batch
is one gather per column (:meth:`~anchortools.dataset.torch_dataset.AnchorDataset.batch`) plus
the token table's rows, the same batch the ``DataLoader`` + ``default_collate`` + ``Processor``
path gives.

Order of an epoch (:func:`epoch_batches`), from one ``torch.Generator``:

- ``length_buckets == 0``: ``torch.randperm(n)`` cut into consecutive batches: exactly the
  order of ``DataLoader(shuffle=True, generator=gen)`` (which first draws one int64 from the
  generator, its workers' base seed; so does this).
- ``length_buckets == c > 0``: the same permutation cut into chunks of ``c`` batches; each
  chunk's rows are sorted by token length (stable, so ties keep the shuffled order) and cut
  into batches; then the order of all the batches is shuffled with a second ``randperm``.
  Rows of one batch have similar lengths, so the padding to the batch's longest row is
  small; every row is still in exactly one batch per epoch, there are as many batches as
  without buckets (only the last chunk can end in a short batch), and the same seed gives the
  same batches.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from anchortools.dataset.torch_dataset import AnchorDataset
from anchortools.model.processor import TokenTable

__all__ = ["SplitBatches", "epoch_batches"]


def epoch_batches(n: int, batch_size: int, generator: torch.Generator,
                  lengths: torch.Tensor | None = None, length_buckets: int = 0
                  ) -> list[torch.Tensor]:
    """The row indices of each batch of one epoch over ``n`` rows (see the module docstring).

    Args:
        n: rows.
        batch_size: rows per batch (the last batch may be shorter).
        generator: the epoch's generator (its draws: the permutation, then, with buckets, the
            batch order).
        lengths: each row's token length ``(n,)`` (needed with ``length_buckets``).
        length_buckets: batches per sorted chunk; 0: no buckets.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if length_buckets < 0:
        raise ValueError(f"length_buckets must be >= 0, got {length_buckets}")
    torch.empty((), dtype=torch.int64).random_(generator=generator)  # as DataLoader does
    perm = torch.randperm(n, generator=generator)
    if n == 0:
        return []
    if length_buckets == 0 or n <= batch_size:
        return list(perm.split(batch_size))
    if lengths is None or len(lengths) != n:
        raise ValueError("length buckets need each row's length")
    chunk = batch_size * length_buckets
    batches: list[torch.Tensor] = []
    for part in perm.split(chunk):
        order = torch.sort(lengths[part], stable=True).indices
        batches.extend(part[order].split(batch_size))
    shuffle = torch.randperm(len(batches), generator=generator)
    return [batches[int(i)] for i in shuffle]


class SplitBatches:
    """Collated, tokenised batches of one split.

    Args:
        dataset: the split.
        tokens: its :class:`~anchortools.model.processor.TokenTable` (the run's processor's).
        agents: the length buckets also count each row's valid agent slots (the scene tokens
            the model keeps, ``scene="agents"``), beside its prompt and answer tokens.
    """

    def __init__(self, dataset: AnchorDataset, tokens: TokenTable, agents: bool = False
                 ) -> None:
        if len(tokens) != len(dataset):
            raise ValueError(f"token table of {len(tokens)} rows for a split of {len(dataset)}")
        self.dataset = dataset
        self.tokens = tokens
        #: each row's real tokens of varying count (what the buckets sort by)
        self.lengths = tokens.lengths()
        if agents and len(dataset):
            valid = torch.from_numpy(np.asarray(dataset.data["agents_mask"], bool).sum(1))
            self.lengths = self.lengths + valid.long()

    def __len__(self) -> int:
        return len(self.dataset)

    def batch(self, rows: torch.Tensor) -> dict[str, Any]:
        """The processed batch of ``rows``."""
        out = self.dataset.batch(rows.numpy())
        out.update(self.tokens.take(rows))
        return out

    def epoch(self, batch_size: int, generator: torch.Generator,
              length_buckets: int = 0) -> list[torch.Tensor]:
        """One training epoch's batches of row indices (:func:`epoch_batches`)."""
        return epoch_batches(len(self), batch_size, generator, self.lengths, length_buckets)

    def sequential(self, batch_size: int) -> list[torch.Tensor]:
        """Consecutive batches in row order (validation)."""
        return list(torch.arange(len(self)).split(batch_size)) if len(self) else []

    def iterate(self, order: list[torch.Tensor]) -> Iterator[dict[str, Any]]:
        """The processed batches of ``order``, one at a time."""
        for rows in order:
            yield self.batch(rows)

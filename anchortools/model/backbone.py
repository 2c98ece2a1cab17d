"""The interface both backbones share, the scene/nav input encoder, and the small backbone.

A backbone maps input embeddings ``(B, L, D)`` and a key mask ``(B, L)`` (True = real token) to
the last hidden states ``(B, L, D)``, and hidden states to vocabulary logits. The planner builds
the input embeddings itself: scene tokens from :class:`SceneEncoder`, prompt tokens from
:meth:`Backbone.embed_tokens` with the ``<TARGET_POINT>`` placeholders replaced by an MLP of the
target points.
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["COORD_SCALE", "Backbone", "SceneEncoder", "SmallBackbone", "mlp"]

#: Metres, m/s and the other raw scene inputs are multiplied by this before their MLPs.
COORD_SCALE = 0.1


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    """Linear -> GELU -> Linear."""
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class SceneEncoder(nn.Module):
    """Scene tokens and target-point embeddings, in the backbone's width ``dim``.

    Scene tokens, in order: one for speed + command, one for the history (flattened ``H x 2``),
    one per agent slot (valid where ``agents_mask``); without ``agents`` (``scene="none"``) the
    two ego tokens only.
    """

    def __init__(self, dim: int, history_steps: int, agent_features: int,
                 agents: bool = True) -> None:
        super().__init__()
        self.speed = mlp(1, dim, dim)
        self.command = nn.Embedding(8, dim)
        self.history = mlp(2 * history_steps, dim, dim)
        self.agent = mlp(agent_features, dim, dim) if agents else None
        self.target_point = mlp(2, dim, dim)

    def forward(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """Scene tokens ``(B, 2 + A, dim)`` and their mask ``(B, 2 + A)`` (``A = 0`` without
        ``agents``)."""
        speed = batch["speed"].float().reshape(-1, 1) * COORD_SCALE
        ego = self.speed(speed) + self.command(batch["command"].long().clamp(0, 7))
        hist = self.history(batch["history"].float().flatten(1) * COORD_SCALE)
        parts = [ego[:, None], hist[:, None]]
        b = ego.shape[0]
        masks = [torch.ones(b, 2, dtype=torch.bool, device=ego.device)]
        if self.agent is not None:
            parts.append(self.agent(batch["agents"].float() * COORD_SCALE))
            masks.append(batch["agents_mask"].bool())
        return torch.cat(parts, dim=1), torch.cat(masks, dim=1)

    def target_points(self, batch: dict) -> torch.Tensor:
        """Embeddings of ``target_point`` and ``target_point_next``: ``(B, 2, dim)``."""
        tp = torch.stack([batch["target_point"], batch["target_point_next"]], dim=1).float()
        return self.target_point(tp * COORD_SCALE)


class Backbone(nn.Module):
    """What the planner needs from a backbone (subclasses implement all four)."""

    hidden_size: int
    vocab_size: int

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        """Token embeddings ``(..., hidden_size)`` of ids."""
        raise NotImplementedError

    def forward(self, embeds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Causal pass: last hidden states ``(B, L, hidden_size)`` (float32)."""
        raise NotImplementedError

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """Vocabulary logits ``(..., vocab_size)`` of hidden states (the LM head)."""
        raise NotImplementedError


class SmallBackbone(Backbone):
    """Token + learned position embeddings, a pre-LN causal transformer, LM head tied to the
    token embeddings."""

    def __init__(self, vocab_size: int, dim: int, layers: int, heads: int,
                 max_positions: int) -> None:
        super().__init__()
        self.hidden_size = dim
        self.vocab_size = vocab_size
        self.heads = heads
        self.tokens = nn.Embedding(vocab_size, dim)
        self.positions = nn.Embedding(max_positions, dim)
        nn.init.normal_(self.tokens.weight, std=0.02)
        nn.init.normal_(self.positions.weight, std=0.02)
        layer = nn.TransformerEncoderLayer(dim, heads, 4 * dim, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(dim)

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        return self.tokens(ids)

    def forward(self, embeds: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        length = embeds.shape[1]
        if length > self.positions.num_embeddings:
            raise ValueError(f"sequence of {length} tokens > {self.positions.num_embeddings}")
        pos = torch.arange(length, device=embeds.device)
        x = embeds + self.positions(pos)[None]
        causal = torch.ones(length, length, dtype=torch.bool, device=x.device).triu(1)
        if not bool(mask[:, 0].all()):
            # a row that starts with masked tokens (an invalid camera frame's, first in the
            # row): its first queries would see no key at all (NaN), so every token may also
            # attend to itself; no real token attends to a masked one
            eye = torch.eye(length, dtype=torch.bool, device=x.device)
            blocked = (causal[None] | ~mask[:, None, :]) & ~eye[None]
            x = self.encoder(x, mask=blocked.repeat_interleave(self.heads, dim=0))
        else:  # every row starts with a real token: each query sees at least that one
            x = self.encoder(x, mask=causal, src_key_padding_mask=~mask)
        return self.norm(x)

    def logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return hidden @ self.tokens.weight.T

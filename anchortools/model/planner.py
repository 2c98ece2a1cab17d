"""AnchorVLA: backbone + DAAR decision head + DARF decoder, with the two training stages' losses.

Sequence of every row (right-padded to the batch's longest), with ``reason_first`` (the
paper's layout, the default)::

    [image]?[speed+command][history][agent_1 .. agent_A]?[prompt tokens][answer]?[query token]?
    [<ANCHOR>]

and without it (the no-reasoning variant)::

    [image]?[speed+command][history][agent_1 .. agent_A]?[prompt tokens][query token]?
    [<ANCHOR>][answer]?

- the image tokens (``vision`` ``patch`` or ``hf``, :mod:`anchortools.model.vision`) come first,
  as SimLingo puts the image before the prompt: ``1 + history_frames`` frames, oldest first, each
  frame's tokens masked out of attention where ``image_valid`` is false; the agent tokens only
  with ``scene="agents"`` (the default);

- the two ``<TARGET_POINT>`` placeholders of the prompt get the MLP embeddings of
  ``target_point`` and ``target_point_next`` (in that order) instead of their token embeddings;
- the query token with ``decision="query"`` and, as an auxiliary head that gives the backbone
  the same trajectory supervision as the other modes, with ``decision="none"`` (whose inference
  hands all K anchors to DARF); agent tokens of empty slots are masked out;
- the answer is the row's answer text without its ``<ANCHOR> <anchor_k>`` suffix (commentary,
  VQA answer, "Waypoints:"). With ``reason_first`` the decision (causal attention) sees it: in
  training the logged answer (teacher forcing), at inference the answer the model generates
  greedily (at most ``max_answer_tokens``, until it emits ``<ANCHOR>``). The LM loss is next-token
  cross-entropy on the answer and on the ``<ANCHOR>`` that ends it. Without ``reason_first`` the
  answer comes after the control token (stage 1 only), the decision never sees it, and the LM
  loss leaves the control position's logits to the anchor tokens.

The model tokenises nothing: every batch it takes has been through
:class:`~anchortools.model.processor.Processor`, which adds the prompt and answer token ids
(padded tensors and their lengths) to the collated batch.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from anchortools.dataset.prompts import TARGET_POINT_TOKEN
from anchortools.model import flow as fm
from anchortools.model.backbone import (
    COORD_SCALE,
    Backbone,
    SceneEncoder,
    SmallBackbone,
    pack_tokens,
)
from anchortools.model.config import ModelConfig
from anchortools.model.darf import DARF
from anchortools.model.heads import ARHead, QueryHead, soft_target_ce, soft_targets
from anchortools.model.processor import pad_ids, token_rows
from anchortools.model.vision import VisionEncoder, build_vision

__all__ = ["AnchorVLA", "Prediction", "gumbel_topm", "paper_distance", "sample_candidates"]

_TENSOR_KEYS = ("trajectory", "history", "target_point", "target_point_next", "speed",
                "agents", "agents_mask", "topn_ids", "topn_weights", "anchor_id", "command",
                "image", "image_valid")


@dataclass
class Prediction:
    """What :meth:`AnchorVLA.predict` returns (tensors on the model's device)."""

    anchor_logits: torch.Tensor  # (B, K); zeros with decision "none"
    topm_ids: torch.Tensor  # (B, M) anchor ids, best first (all K, in id order, for "none")
    candidates: torch.Tensor  # (B, M, T, 2) anchor + generated residual (full traj for "full")
    confidence: torch.Tensor  # (B, M) logits
    trajectory: torch.Tensor  # (B, T, 2) = candidates[b, chosen[b]]
    chosen: torch.Tensor  # (B,) index into topm_ids
    answers: list[str] = field(default_factory=list)  # generated text (reason_first), per row
    # (S, B, M, T, 2): candidates from the flow's own noise (eps, noise scale 1), one per
    # generator passed as ``sample_generators`` ((S, B, 1, T, 2) with ``sample_anchor_ids``);
    # the backbone and decision pass is shared
    samples: torch.Tensor | None = None
    timings: dict[str, float] = field(default_factory=dict)  # seconds per part, whole batch

    def cpu(self) -> Prediction:
        """The same prediction on the CPU."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        moved: dict[str, Any] = {k: v.cpu() if torch.is_tensor(v) else v for k, v in out.items()}
        return Prediction(**moved)


def paper_distance(traj: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """``d(tau, a) = mean_t ||tau_t - a_t||_2``: ``traj (B, T, 2)``, ``anchors (B, M, T, 2)``
    -> ``(B, M)``."""
    return (traj[:, None] - anchors).norm(dim=-1).mean(-1)


def gumbel_topm(logits: torch.Tensor, m: int, temperature: float,
                generator: torch.Generator | None = None) -> torch.Tensor:
    """``m`` ids per row drawn without replacement from ``softmax(logits / temperature)``
    (Gumbel top-k), ordered by perturbed score; ``temperature == 0`` is the plain top-m."""
    if temperature <= 0:
        return logits.topk(m, dim=-1).indices
    u = torch.rand(logits.shape, generator=generator,
                   device=generator.device if generator is not None else "cpu")
    g = -torch.log(-torch.log(u.clamp(1e-10, 1 - 1e-7))).to(logits.device)
    return (logits.float() / temperature + g).topk(m, dim=-1).indices


def sample_candidates(dist: torch.Tensor, s: int, generator: torch.Generator | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A subset of ``s`` of each row's ``M`` candidates, from their distances to the row's
    target ``dist (B, M)``: the ``h = s // 2`` nearest (the match among them) and ``s - h``
    drawn uniformly from the rest. Returns the subset's indices ``(B, s)`` in ascending order,
    the match's position in it ``(B,)`` and each member's log weight ``(B, s)``: 0 for the
    nearest, ``log((M - h) / (s - h))`` for a drawn one (it stands for that many of the rest:
    each of them is drawn with probability ``(s - h) / (M - h)``), so that a sum of
    ``exp(logit + log weight)`` over the subset is an unbiased estimate of the sum over all
    ``M`` (a sampled softmax with the hard candidates kept)."""
    b, m = dist.shape
    h = s // 2
    rows = torch.arange(b, device=dist.device)
    match = dist.argmin(dim=1)
    near = dist.detach().clone()
    near[rows, match] = -torch.inf  # the match is always among the nearest, ties or not
    hard = near.topk(h, dim=1, largest=False).indices  # (B, h)
    dev = generator.device if generator is not None else torch.device("cpu")
    keys = torch.rand((b, m), generator=generator, device=dev).to(dist.device)
    keys.scatter_(1, hard, -1.0)  # below every draw: the nearest first
    idx, order = keys.topk(s, dim=1, largest=False).indices.sort(dim=1)
    drawn = (order >= h).float()  # topk's first h are the nearest
    log_w = drawn * math.log((m - h) / (s - h))
    return idx, (idx == match[:, None]).int().argmax(dim=1), log_w


@dataclass
class _Seq:
    embeds: torch.Tensor  # (B, L, D)
    mask: torch.Tensor  # (B, L) True = real token
    ctrl_pos: torch.Tensor  # (B,)
    query_pos: torch.Tensor  # (B,)
    last_pos: torch.Tensor  # (B,) last prompt/answer token (predicts the next answer token)
    lm_pos: torch.Tensor  # (N,) flat positions b * L + l whose next token is a label
    lm_labels: torch.Tensor  # (N,)


def _subset(batch: dict, idx: list[int]) -> dict:
    """The rows ``idx`` of a batch (tensors and per-row lists; anything else as it is)."""
    sel = torch.tensor(idx, dtype=torch.long)
    out: dict = {}
    for k, v in batch.items():
        if torch.is_tensor(v):
            out[k] = v[sel.to(v.device)]
        elif isinstance(v, (list, tuple)):
            out[k] = [v[i] for i in idx]
        else:
            out[k] = v
    return out


class AnchorVLA(nn.Module):
    """The paper's planner. Its losses and :meth:`predict` take a collated batch that went
    through :class:`~anchortools.model.processor.Processor` (the token ids of the prompts and
    answers); ``tokenizer`` gives the model its vocabulary size and special ids and decodes
    the answers it generates.

    Args:
        config: the model configuration.
        anchors: the codebook's anchors ``(K, T, 2)`` (metres, ego frame).
        tokenizer: :class:`~anchortools.model.tokenizer.Tokenizer` (small backbone) or the
            :class:`~anchortools.model.hf.HFTokenizer` of :func:`~anchortools.model.hf.load_hf`.
        lm: optional already-loaded causal LM for ``backbone="hf"`` (else ``load_hf(hf_path)``).
        vision: optional already-loaded ``(tower, image_processor)`` for ``vision="hf"`` (else
            :func:`~anchortools.model.vision.load_hf_vision` of ``vision_path``).
    """

    anchors: torch.Tensor  # buffer (K, T, 2)

    def __init__(self, config: ModelConfig, anchors: torch.Tensor, tokenizer: Any,
                 lm: Any = None, vision: tuple[Any, Any] | None = None) -> None:
        super().__init__()
        c = config
        anchors = torch.as_tensor(anchors, dtype=torch.float32)
        if tuple(anchors.shape) != (c.num_anchors, c.steps, 2):
            raise ValueError(f"anchors of shape {tuple(anchors.shape)}, config wants "
                             f"({c.num_anchors}, {c.steps}, 2)")
        if getattr(tokenizer, "num_anchors", c.num_anchors) != c.num_anchors:
            raise ValueError(f"tokenizer built for {tokenizer.num_anchors} anchors, "
                             f"config has {c.num_anchors}")
        self.config = c
        self.tokenizer = tokenizer
        self.register_buffer("anchors", anchors, persistent=False)
        #: scene tokens (ego + history, and the agent slots with ``scene="agents"``)
        self.scene_len = 2 + (c.max_agents if c.scene == "agents" else 0)
        self.backbone: Backbone
        tower, image_processor = vision if vision is not None else (None, None)
        self.vision: VisionEncoder | None
        if c.backbone == "small":
            self.vision = build_vision(c, c.hidden, tower, image_processor)
            #: tokens before the prompt: the image tokens, then the scene tokens
            self.prefix_len = self.scene_len + (self.vision.num_tokens if self.vision else 0)
            max_pos = self.prefix_len + 2 * c.max_prompt_tokens + c.max_answer_tokens + 3
            self.backbone = SmallBackbone(tokenizer.vocab_size, c.hidden, c.layers, c.heads,
                                          max_pos)
        else:
            from anchortools.model.hf import HFBackbone, load_hf

            if lm is None:
                if c.hf_path is None:  # ModelConfig already requires it for backbone "hf"
                    raise ValueError("backbone 'hf' needs hf_path")
                lm, _ = load_hf(c.hf_path, c.num_anchors)
            self.backbone = HFBackbone(lm)
            if tokenizer.vocab_size > self.backbone.vocab_size:
                raise ValueError(f"tokenizer has {tokenizer.vocab_size} ids, the LM's embeddings "
                                 f"{self.backbone.vocab_size}")
            self.vision = build_vision(c, self.backbone.hidden_size, tower, image_processor)
            self.prefix_len = self.scene_len + (self.vision.num_tokens if self.vision else 0)
        dim = self.backbone.hidden_size
        self.scene = SceneEncoder(dim, c.history_steps, c.agent_features,
                                  agents=c.scene == "agents")
        self.query_head = (QueryHead(dim, c.num_anchors) if c.decision in ("query", "none")
                           else None)
        self.ar_head = ARHead(tokenizer.anchor_ids)
        self.darf = DARF(dim, c.steps, c.hidden, c.heads, c.darf_layers,
                         ego_features=1 + 2 * c.history_steps + 4 if c.darf_ego_token else 0,
                         anchor_offset=c.darf_anchor_offset,
                         anchor_state=c.darf_anchor_state, ego_film=c.darf_ego_film)
        self.flow_norm = self._flow_norm(c)
        self._tp_id = tokenizer.token_id(TARGET_POINT_TOKEN)

    @staticmethod
    def _flow_norm(c: ModelConfig) -> fm.FlowNorm:
        if c.flow_scale is not None and c.flow_center is not None:
            center = torch.tensor(c.flow_center, dtype=torch.float32).reshape(c.steps, 2)
            scale = torch.tensor(c.flow_scale, dtype=torch.float32).reshape(c.steps, 2)
            basis = (None if c.flow_basis is None else
                     torch.tensor(c.flow_basis, dtype=torch.float64).reshape(-1, c.steps, 2))
            return fm.FlowNorm(center, scale, basis)
        else:
            s = c.full_scale if c.flow == "full" else c.residual_scale
            center = torch.zeros(c.steps, 2)
            scale = torch.full((c.steps, 2), float(s))
        return fm.FlowNorm(center, scale)

    # -- parameter groups --------------------------------------------------------------------
    def backbone_parameters(self) -> list[nn.Parameter]:
        """Backbone + scene/target-point encoders (the LM head is the tied token embedding) +
        the vision (stem or tower, projector, frame embeddings): what stage 1 trains and stage 2
        freezes, as the paper freezes the whole VLM in stage 2."""
        vision = [] if self.vision is None else list(self.vision.parameters())
        return [*self.backbone.parameters(), *self.scene.parameters(), *vision]

    def decision_parameters(self) -> list[nn.Parameter]:
        """Query token + its MLP (``query``, and the auxiliary head of ``none``); empty for
        ``ar`` (the LM head is the backbone's)."""
        return [] if self.query_head is None else list(self.query_head.parameters())

    def darf_parameters(self) -> list[nn.Parameter]:
        """The DARF decoder, its context projection included."""
        return list(self.darf.parameters())

    # -- inputs --------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return self.anchors.device

    def _batch(self, batch: dict) -> dict:
        dev = self.device
        return {k: (v.to(dev) if k in _TENSOR_KEYS and torch.is_tensor(v) else v)
                for k, v in batch.items()}

    def answer_ids(self, batch: dict) -> list[list[int]]:
        """Each row's logged answer ids, as the :class:`~anchortools.model.processor.Processor`
        put them in the batch (``answer_ids`` / ``answer_len``)."""
        return token_rows(batch, "answer_ids")

    def image_tokens(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor] | None:
        """The batch's image tokens ``(B, F * N, D)`` and mask ``(B, F * N)`` (None without a
        vision)."""
        return None if self.vision is None else self.vision(batch)

    def _prefix(self, batch: dict, images: tuple[torch.Tensor, torch.Tensor] | None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """The tokens before the prompt: ``[image tokens][scene tokens]`` and their mask."""
        scene, smask = self.scene(batch)
        if images is None:
            return scene, smask
        tok, mask = images
        return torch.cat([tok.to(scene.dtype), scene], dim=1), torch.cat([mask, smask], dim=1)

    def _encode(self, batch: dict, answers: list[list[int]] | None, lm: bool = False,
                images: tuple[torch.Tensor, torch.Tensor] | None = None) -> _Seq:
        """The embedded sequences of a batch with the given answer ids (None: no answers);
        ``lm``: also list the LM-loss positions and labels; ``images``: the batch's
        :meth:`image_tokens` where already computed (the generation loop's passes share
        them)."""
        c, tok = self.config, self.tokenizer
        if images is None:
            images = self.image_tokens(batch)
        if "prompt_ids" not in batch or "prompt_len" not in batch:
            token_rows(batch, "prompt_ids")  # the error of a batch without the processor
        p_ids, p_len = batch["prompt_ids"].cpu().long(), batch["prompt_len"].cpu().long()
        n = int(p_len.shape[0])
        a_ids, a_len = pad_ids(answers if answers is not None else [[] for _ in range(n)],
                               tok.pad_id)
        ctrl = tok.control_id
        tl = 2 if self.query_head is not None else 1  # [query]? [<ANCHOR>]
        width = int((p_len + a_len).max()) + tl
        s = self.prefix_len
        col = torch.arange(width)[None]  # (1, W)
        pl, al = p_len[:, None], a_len[:, None]
        # the text of each row: [prompt][answer][tail] (reason_first) or [prompt][tail][answer]
        a_start = pl if c.reason_first else pl + tl
        t_start = pl + al if c.reason_first else pl
        in_p, in_a = col < pl, (col >= a_start) & (col < a_start + al)
        in_t = (col >= t_start) & (col < t_start + tl)
        ids_t = torch.full((n, width), tok.pad_id, dtype=torch.long)
        if p_ids.shape[1]:
            ids_t = torch.where(in_p, p_ids.gather(1, col.clamp(max=p_ids.shape[1] - 1)
                                                   .expand(n, -1)), ids_t)
        if a_ids.shape[1]:
            ja = (col - a_start).clamp(0, a_ids.shape[1] - 1)
            ids_t = torch.where(in_a, a_ids.gather(1, ja), ids_t)
        ids_t = torch.where(in_t & (col == t_start + tl - 1), torch.tensor(ctrl), ids_t)
        tmask = col < pl + al + tl
        # the <TARGET_POINT> placeholders of the prompt: the first gets target_point (0), any
        # later one target_point_next (1)
        is_tp = in_p & (ids_t == self._tp_id)
        rank = (is_tp.long().cumsum(1) - 1).clamp(0, 1)
        tp_sel = torch.where(is_tp, rank, torch.full_like(rank, -1))
        query_pos = s + t_start[:, 0]
        last_pos = query_pos - 1
        ctrl_pos = query_pos + tl - 1
        row0 = torch.arange(n)[:, None] * (s + width)
        if lm and c.reason_first:  # the last prompt token predicts a[0], ..., a[-1] <ANCHOR>
            j = torch.arange(a_ids.shape[1] + 1)[None]
            take = j <= al
            labels = torch.full((n, j.shape[1]), ctrl, dtype=torch.long)
            if a_ids.shape[1]:
                labels[:, :-1] = torch.where(j[:, :-1] < al, a_ids, labels[:, :-1])
            pos = row0 + s + pl - 1 + j
            lm_pos, lm_lab = pos[take], labels[take]
        elif lm and a_ids.shape[1] > 1:  # the answer after the control token: a[j-1] -> a[j]
            j = torch.arange(1, a_ids.shape[1])[None]
            take = j < al
            pos = row0 + s + pl + tl + j - 1
            lm_pos, lm_lab = pos[take], a_ids[:, 1:][take]
        else:
            lm_pos = lm_lab = torch.zeros(0, dtype=torch.long)
        dev = self.device
        ids_t, tmask, tp_sel = ids_t.to(dev), tmask.to(dev), tp_sel.to(dev)
        emb = self.backbone.embed_tokens(ids_t)
        tp = self.scene.target_points(batch).to(emb.dtype)
        emb = torch.where((tp_sel == 0)[..., None], tp[:, 0:1], emb)
        emb = torch.where((tp_sel == 1)[..., None], tp[:, 1:2], emb)
        qpos = query_pos.to(dev)
        if self.query_head is not None:
            is_q = torch.arange(width, device=dev)[None] == (qpos - s)[:, None]
            emb = torch.where(is_q[..., None], self.query_head.query.to(emb.dtype), emb)
        prefix, pmask = self._prefix(batch, images)
        return _Seq(
            embeds=torch.cat([prefix.to(emb.dtype), emb], dim=1),
            mask=torch.cat([pmask, tmask], dim=1),
            ctrl_pos=ctrl_pos.to(dev),
            query_pos=qpos,
            last_pos=last_pos.to(dev),
            lm_pos=lm_pos.to(dev),
            lm_labels=lm_lab.to(dev),
        )

    # -- pieces --------------------------------------------------------------------------------
    def _head_logits(self, hidden: torch.Tensor, seq: _Seq) -> torch.Tensor | None:
        """The trained anchor head's logits: the AR head, the query head, or the auxiliary
        query head of ``none``."""
        rows = torch.arange(hidden.shape[0], device=hidden.device)
        if self.config.decision == "ar":
            return self.ar_head(self.backbone.logits(hidden[rows, seq.ctrl_pos]))
        if self.query_head is not None:
            return self.query_head(hidden[rows, seq.query_pos])
        return None

    def _decision_logits(self, hidden: torch.Tensor, seq: _Seq) -> torch.Tensor | None:
        """The decision's logits (None for ``decision="none"``: no decision at inference)."""
        return None if self.config.decision == "none" else self._head_logits(hidden, seq)

    def _topm(self, logits: torch.Tensor | None, b: int) -> torch.Tensor:
        k = self.config.num_anchors
        if logits is None:
            return torch.arange(k, device=self.device).expand(b, k)
        return logits.detach().topk(self.config.top_m, dim=-1).indices

    # -- stage 1 -------------------------------------------------------------------------------
    def stage1_loss(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """DAAR soft-target CE of the selected head (the auxiliary head for ``none``) +
        ``lm_loss_weight`` x the answer LM loss."""
        batch = self._batch(batch)
        c = self.config
        w = float(c.lm_loss_weight)
        answers = self.answer_ids(batch) if (c.reason_first or w > 0) else None
        seq = self._encode(batch, answers, lm=w > 0)
        hidden = self.backbone(seq.embeds, seq.mask)
        logits = self._head_logits(hidden, seq)
        loss = hidden.sum() * 0.0
        logs: dict[str, float] = {}
        if logits is not None:
            q = soft_targets(batch["topn_ids"], batch["topn_weights"], c.num_anchors)
            ce = soft_target_ce(logits, q)
            loss = loss + ce
            logs["decision_ce"] = float(ce.detach())
            logs["decision_top1"] = float((logits.argmax(-1) == batch["anchor_id"].long())
                                          .float().mean())
        if w > 0 and seq.lm_pos.numel():
            h = hidden.reshape(-1, hidden.shape[-1])[seq.lm_pos]
            lm = F.cross_entropy(self.backbone.logits(h), seq.lm_labels)
            loss = loss + w * lm
            logs["lm_ce"] = float(lm.detach())
        logs["lm_tokens"] = float(seq.lm_pos.numel())
        logs["loss"] = float(loss.detach())
        return loss, logs

    # -- stage 2 -------------------------------------------------------------------------------
    def _context(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        answers = self.answer_ids(batch) if self.config.reason_first else None
        seq = self._encode(batch, answers)
        hidden = self.backbone(seq.embeds, seq.mask)
        return hidden, seq.mask, self._decision_logits(hidden, seq)

    def ego_state(self, batch: dict) -> torch.Tensor:
        """The ego state DARF's ego token reads: speed, history and both target points, scaled
        like the backbone's scene inputs: ``(B, 1 + 2H + 4)``."""
        parts = [batch["speed"].float().reshape(-1, 1), batch["history"].float().flatten(1),
                 batch["target_point"].float().reshape(-1, 2),
                 batch["target_point_next"].float().reshape(-1, 2)]
        return torch.cat(parts, dim=1) * COORD_SCALE

    def anchor_offset(self, batch: dict, anchors: torch.Tensor) -> torch.Tensor | None:
        """Each candidate's offset from the ego's constant-velocity rollout (straight ahead at
        the row's speed, ``dt`` apart), scaled like the scene inputs: ``(B, M, T, 2)`` for
        anchors ``(B, M, T, 2)``; None without ``darf_anchor_offset``. Only the present speed
        enters: nothing of the future."""
        c = self.config
        if not c.darf_anchor_offset:
            return None
        t = torch.arange(1, c.steps + 1, device=anchors.device, dtype=torch.float32) * c.dt
        cv = torch.zeros(anchors.shape[0], 1, c.steps, 2, device=anchors.device)
        cv[..., 0] = batch["speed"].float().reshape(-1, 1, 1).to(anchors.device) * t
        return (cv - anchors.float()) * COORD_SCALE

    def flow_target(self, gt: torch.Tensor, anchor: torch.Tensor) -> torch.Tensor:
        """What the flow generates, in its unit space: the residual ``gt - a`` (``residual``,
        ``deterministic``) or the trajectory (``full``), through :attr:`flow_norm`."""
        x = gt.expand(anchor.shape) if self.config.flow == "full" else gt - anchor
        return self.flow_norm.encode(x)

    def flow_output(self, z: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
        """Trajectories in metres from the flow's unit-space output (inverse of
        :meth:`flow_target`)."""
        x = self.flow_norm.decode(z)
        return x if self.config.flow == "full" else anchors + x

    @torch.no_grad()
    def stage2_context(self, batch: dict
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """What stage 2 reads of the frozen parts (backbone, scene and vision encoders,
        decision head) for a batch: the backbone's states of the real tokens only, packed to
        the left ``(B, W, D)``, their mask ``(B, W)`` and the decision logits ``(B, K)`` (None
        for ``decision="none"``). Stage 2 never trains these parts, so where they draw nothing
        random (no dropout) a row's context is the same every stage-2 epoch
        (:mod:`anchortools.train.stage2_cache` keeps it)."""
        hidden, mask, logits = self._context(self._batch(batch))
        # DARF attends to the real tokens only: drop the masked ones (fewer keys to
        # project, the same attention)
        hidden, mask = pack_tokens(hidden, mask)
        return hidden, mask, logits

    def stage2_loss(self, batch: dict, generator: torch.Generator | None = None,
                    context: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None = None
                    ) -> tuple[torch.Tensor, dict]:
        """DARF loss: flow L1 on the matched anchor ``k† = argmin_{top-M} d(tau_gt, a_k)`` (or,
        with ``flow_supervision="topm"``, on every candidate's residual ``tau_gt - a_k``) +
        confidence CE over the top-M with ``k†`` as label. The backbone and the decision head
        run under ``torch.no_grad``; in training the top-M is drawn with
        ``candidate_temperature`` (:func:`gumbel_topm`), at validation it is the plain top-M.
        ``context``: the batch's :meth:`stage2_context` where already computed (a cache of
        it; the frozen parts then do not run). With ``candidate_sample`` ``S`` smaller than a
        row's candidates, training runs both branches on ``S`` of them (:func:`sample_candidates`:
        the ``S // 2`` nearest, ``k†`` among them, and the rest drawn) and the confidence CE is
        the sampled softmax (a drawn logit gains its log weight); ``conf_top1`` is then over the
        subset."""
        c = self.config
        batch = self._batch(batch)
        with torch.no_grad():
            hidden, mask, logits = (self.stage2_context(batch) if context is None
                                    else context)
            b = hidden.shape[0]
            if logits is not None and self.training and c.candidate_temperature > 0:
                topm = gumbel_topm(logits.detach(), c.top_m, c.candidate_temperature, generator)
            else:
                topm = self._topm(logits, b)
        ego = self.ego_state(batch)
        ctx, mask = self.darf.context(hidden, mask, ego)
        cand = self.anchors[topm]  # (B, M, T, 2)
        gt = batch["trajectory"].float()
        dist = paper_distance(gt, cand)  # (B, M)
        match = dist.argmin(1)  # (B,) index into M
        rows = torch.arange(b, device=gt.device)
        dev = gt.device
        nearest = batch["anchor_id"].long()
        nearest_in_topm = (topm == nearest[:, None]).any(1).float().mean()
        m_all, s = cand.shape[1], c.candidate_sample
        # a random subset of the candidates (the match kept) where a row has more than that
        sampled = self.training and 2 <= s < m_all
        if sampled:
            keep, match, log_w = sample_candidates(dist, s, generator)
            topm = topm.gather(1, keep)
            cand = self.anchors[topm]
        # the flow's anchors: the matched one (the paper), or every candidate (topm)
        a = cand if c.flow_supervision == "topm" else cand[rows, match][:, None]  # (B, S, T, 2)
        r = self.flow_target(gt[:, None], a)
        shape_t = tuple(r.shape[:2])
        if c.flow == "deterministic":
            z, t, v_star = torch.zeros_like(r), torch.zeros(shape_t, device=dev), r
        else:
            eps = fm.sample_noise(tuple(r.shape), dev, generator)
            t = fm.sample_time(shape_t, dev, generator)
            z, v_star = fm.interpolate(eps, r, t), fm.target_velocity(eps, r)
        off = self.anchor_offset(batch, cand)  # (B, M, T, 2) or None
        off_a = off if off is None or c.flow_supervision == "topm" else off[rows, match][:, None]
        v = self.darf.velocity(z, t, a, ctx, mask, off_a, ego)
        flow_l1 = (v - v_star).abs().mean()
        conf = self.darf.confidence(cand, ctx, mask, off)
        scored = conf
        if sampled:  # sampled softmax: a drawn candidate stands for (M - h) / (S - h)
            scored = conf + log_w
        conf_ce = F.cross_entropy(scored, match)
        loss = flow_l1 + conf_ce
        logs = {
            "loss": float(loss.detach()),
            "flow_l1": float(flow_l1.detach()),
            "conf_ce": float(conf_ce.detach()),
            "conf_top1": float((conf.argmax(1) == match).float().mean()),
            "nearest_in_topm": float(nearest_in_topm),
        }
        return loss, logs

    def forward(self, batch: dict, stage: int = 1, generator: torch.Generator | None = None,
                context: tuple[torch.Tensor, torch.Tensor, torch.Tensor | None] | None = None
                ) -> tuple[torch.Tensor, dict[str, float]]:
        """The loss of a training stage and its logs: 1 :meth:`stage1_loss` (DAAR + LM), 2
        :meth:`stage2_loss` (DARF; ``generator`` draws its flow noise and time, the global
        generator without one; ``context``: its cached :meth:`stage2_context`). What the
        trainer calls, through DDP under torchrun (DDP wraps this module)."""
        if stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {stage!r}")
        if stage == 1:
            return self.stage1_loss(batch)
        return self.stage2_loss(batch, generator, context)

    # -- inference -----------------------------------------------------------------------------
    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def _generate(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor, _Seq, list[list[int]]]:
        """Greedy answer generation, then the sequence with the answer and the control token.

        Every pass runs the whole sequence ``[image?][scene][prompt][answer so far][query?]
        [<ANCHOR>]`` (the image tokens computed once);
        the causal mask keeps the tail from touching earlier positions, so the logits at the
        last answer position give the next token, and the pass in which a row emits
        ``<ANCHOR>`` (or reaches ``max_answer_tokens``) already is that row's final sequence.
        Anchor tokens and padding are never generated (they follow the control token only).
        Returns ``(hidden, mask, seq, answers)`` of the final sequences, right-padded.
        """
        c, tok = self.config, self.tokenizer
        n = len(token_rows(batch, "prompt_ids"))
        answers: list[list[int]] = [[] for _ in range(n)]
        done_h: list[torch.Tensor | None] = [None] * n
        done_m: list[torch.Tensor | None] = [None] * n
        done_ctrl = [0] * n
        done_query = [0] * n
        banned = torch.tensor([tok.pad_id, *tok.anchor_ids], device=self.device)
        active = list(range(n))
        images = self.image_tokens(batch)
        while active:
            sub = _subset(batch, active) if len(active) < n else batch
            sub_images = images
            if images is not None and len(active) < n:
                sel = torch.tensor(active, dtype=torch.long, device=images[0].device)
                sub_images = (images[0][sel], images[1][sel])
            seq = self._encode(sub, [answers[i] for i in active], images=sub_images)
            hidden = self.backbone(seq.embeds, seq.mask)
            rows = torch.arange(len(active), device=hidden.device)
            logits = self.backbone.logits(hidden[rows, seq.last_pos]).float()
            logits[:, banned] = float("-inf")
            nxt = logits.argmax(-1).tolist()
            still = []
            for j, i in enumerate(active):
                if nxt[j] == tok.control_id or len(answers[i]) >= c.max_answer_tokens:
                    length = int(seq.ctrl_pos[j]) + 1  # the control token ends the row
                    done_h[i], done_m[i] = hidden[j, :length], seq.mask[j, :length]
                    done_ctrl[i], done_query[i] = int(seq.ctrl_pos[j]), int(seq.query_pos[j])
                else:
                    answers[i].append(int(nxt[j]))
                    still.append(i)
            active = still
        width = max(int(h.shape[0]) for h in done_h if h is not None)
        h0 = done_h[0]
        assert h0 is not None  # every row leaves the loop above with its final sequence
        hid = torch.zeros(n, width, h0.shape[-1], device=self.device, dtype=h0.dtype)
        mask = torch.zeros(n, width, dtype=torch.bool, device=self.device)
        for i in range(n):
            h, m = done_h[i], done_m[i]
            assert h is not None and m is not None
            hid[i, : h.shape[0]] = h
            mask[i, : m.shape[0]] = m
        empty = torch.zeros(0, dtype=torch.long, device=self.device)
        seq = _Seq(embeds=hid, mask=mask,
                   ctrl_pos=torch.tensor(done_ctrl, device=self.device),
                   query_pos=torch.tensor(done_query, device=self.device),
                   last_pos=torch.tensor(done_query, device=self.device) - 1,
                   lm_pos=empty, lm_labels=empty)
        return hid, mask, seq, answers

    def select(self, conf: torch.Tensor, logits: torch.Tensor, topm: torch.Tensor,
               selection: str | None = None) -> torch.Tensor:
        """The chosen candidate per row: argmax confidence (the paper), or with
        ``selection="joint"`` argmax of the confidence's plus the decision's log-probabilities
        over the candidates (a product of the two experts; ``none`` has no decision, so its
        confidence alone). ``selection`` overrides the config's."""
        selection = self.config.selection if selection is None else selection
        if selection == "joint" and self.config.decision != "none":
            prior = torch.log_softmax(logits.float().gather(1, topm), dim=1)
            return (torch.log_softmax(conf.float(), dim=1) + prior).argmax(1)
        return conf.argmax(1)

    def _samples(self, generators: tuple[torch.Generator, ...], anchor_ids: torch.Tensor | None,
                 topm: torch.Tensor, cands: torch.Tensor, cand_a: torch.Tensor,
                 offset: torch.Tensor | None, ctx: torch.Tensor, mask: torch.Tensor,
                 ego: torch.Tensor | None, steps: int) -> torch.Tensor:
        """:meth:`predict`'s ``samples``: per generator the candidates from ``z_0 = eps``, of
        every top-M anchor or, with ``anchor_ids``, of that anchor only (NaN off the top-M)."""
        b = cand_a.shape[0]
        miss = None
        if anchor_ids is not None:
            hit = topm == anchor_ids.to(topm.device).long()[:, None]  # (B, M)
            pos = hit.to(torch.uint8).argmax(1)
            rows = torch.arange(b, device=cand_a.device)
            miss = ~hit.any(1)
            cand_a, cands = cand_a[rows, pos][:, None], cands[rows, pos][:, None]
            offset = None if offset is None else offset[rows, pos][:, None]
        m = cand_a.shape[1]

        def vel(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.darf.velocity(z, t, cand_a, ctx, mask, offset, ego)

        draws = []
        for g in generators:
            if self.config.flow == "deterministic":
                draws.append(cands)
                continue
            zs = fm.sample_noise(tuple(cand_a.shape), self.device, g)
            draws.append(self.flow_output(fm.euler_integrate(vel, zs, steps, (b, m)), cand_a))
        out = torch.stack(draws)  # a new tensor: the NaNs below touch no candidate
        if miss is not None and bool(miss.any()):
            out[:, miss] = float("nan")
        return out

    @torch.no_grad()
    def predict(self, batch: dict, flow_steps: int | None = None,
                generator: torch.Generator | None = None, noise_scale: float | None = None,
                selection: str | None = None,
                sample_generators: tuple[torch.Generator, ...] = (),
                sample_anchor_ids: torch.Tensor | None = None) -> Prediction:
        """Top-M anchors, a candidate per anchor from ``z_0 = noise_scale x eps`` by
        ``flow_steps`` Euler steps (decoded by :meth:`flow_output`; one regression pass for
        ``deterministic``), the candidate :meth:`select` picks. Each of ``sample_generators``
        adds one more set of candidates from ``z_0 = eps`` (``Prediction.samples``) on the
        same backbone pass (DARF's sample spread without generating the answer again);
        with ``sample_anchor_ids (B,)`` only that anchor's candidate per row is sampled
        (``samples (S, B, 1, T, 2)``, NaN where the anchor is not in the row's top-M): the flow
        runs on one candidate instead of M.
        ``flow_steps``, ``noise_scale`` and ``selection`` override the config's for this call.
        With ``reason_first`` (and an LM loss to have taught it) the answer is generated first
        and the decision reads the control token after it. ``Prediction.timings`` holds the
        seconds in ``backbone`` — generation included —, ``decision``,
        ``darf``; the device synchronised at each boundary)."""
        c = self.config
        steps = c.flow_steps if flow_steps is None else int(flow_steps)
        noise = c.noise_scale if noise_scale is None else float(noise_scale)
        batch = self._batch(batch)
        t0 = time.perf_counter()
        texts: list[str] = []
        if c.reason_first and c.lm_loss_weight > 0 and c.max_answer_tokens > 0:
            hidden, mask, seq, ans = self._generate(batch)
            texts = [self.tokenizer.decode(a) for a in ans]
        else:
            seq = self._encode(batch, None)
            hidden, mask = self.backbone(seq.embeds, seq.mask), seq.mask
        self._sync()
        t1 = time.perf_counter()
        logits = self._decision_logits(hidden, seq)
        b = hidden.shape[0]
        topm = self._topm(logits, b)
        if logits is None:
            logits = torch.zeros(b, c.num_anchors, device=self.device)
        self._sync()
        t2 = time.perf_counter()
        ego = self.ego_state(batch)
        ctx, mask = self.darf.context(hidden, mask, ego)
        cand_a = self.anchors[topm]  # (B, M, T, 2)
        m = topm.shape[1]
        offset = self.anchor_offset(batch, cand_a)
        conf = self.darf.confidence(cand_a, ctx, mask, offset)

        def vel(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.darf.velocity(z, t, cand_a, ctx, mask, offset, ego)

        if c.flow == "deterministic":
            z1 = vel(torch.zeros_like(cand_a), torch.zeros(b, m, device=self.device))
        else:
            z0 = noise * fm.sample_noise(tuple(cand_a.shape), self.device, generator)
            z1 = fm.euler_integrate(vel, z0, steps, (b, m))
        cands = self.flow_output(z1, cand_a)
        samples = None
        if sample_generators:
            samples = self._samples(sample_generators, sample_anchor_ids, topm, cands, cand_a,
                                    offset, ctx, mask, ego, steps)
        chosen = self.select(conf, logits, topm, selection)
        traj = cands[torch.arange(b, device=self.device), chosen]
        self._sync()
        t3 = time.perf_counter()
        timings = {"backbone": t1 - t0, "decision": t2 - t1, "darf": t3 - t2}
        return Prediction(anchor_logits=logits, topm_ids=topm, candidates=cands,
                          confidence=conf, trajectory=traj, chosen=chosen, answers=texts,
                          timings=timings, samples=samples)

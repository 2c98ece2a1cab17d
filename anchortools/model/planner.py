"""AnchorVLA: backbone + DAAR decision head + DARF decoder, with the two training stages' losses.

Sequence of every row (right-padded to the batch's longest)::

    [speed+command][history][agent_1 .. agent_A][prompt tokens][query token]?[<ANCHOR>][answer]?

- the two ``<TARGET_POINT>`` placeholders of the prompt get the MLP embeddings of
  ``target_point`` and ``target_point_next`` (in that order) instead of their token embeddings;
- the query token only with ``decision="query"``; agent tokens of empty slots are masked out;
- the answer text (the answer without its ``<ANCHOR> <anchor_k>`` suffix) only in stage 1, only
  for language rows (``kind != "driving"``) and only with ``lm_loss_weight > 0``. It comes after
  the control token, so the decision (causal attention) never sees it: stage 1, stage 2 and
  ``predict`` give the decision the same inputs. The LM loss is next-token cross-entropy on the
  answer tokens after the first (each predicted from the previous answer token), leaving the
  control position's logits to the anchor tokens.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from anchortools.dataset.prompts import ANCHOR_TOKEN_RE, TARGET_POINT_TOKEN
from anchortools.model import flow as fm
from anchortools.model.backbone import Backbone, SceneEncoder, SmallBackbone
from anchortools.model.config import ModelConfig
from anchortools.model.darf import DARF
from anchortools.model.heads import ARHead, QueryHead, soft_target_ce, soft_targets

__all__ = ["AnchorVLA", "Prediction", "paper_distance"]

_TENSOR_KEYS = ("trajectory", "history", "target_point", "target_point_next", "speed",
                "agents", "agents_mask", "topn_ids", "topn_weights", "anchor_id", "command")


@dataclass
class Prediction:
    """What :meth:`AnchorVLA.predict` returns (tensors on the model's device)."""

    anchor_logits: torch.Tensor  # (B, K); zeros with decision "none"
    topm_ids: torch.Tensor  # (B, M) anchor ids, best first (all K, in id order, for "none")
    candidates: torch.Tensor  # (B, M, T, 2) anchor + generated residual (full traj for "full")
    confidence: torch.Tensor  # (B, M) logits
    trajectory: torch.Tensor  # (B, T, 2) = candidates[b, chosen[b]]
    chosen: torch.Tensor  # (B,) index into topm_ids

    def cpu(self) -> Prediction:
        """The same prediction on the CPU."""
        return Prediction(**{f.name: getattr(self, f.name).cpu() for f in fields(self)})


def paper_distance(traj: torch.Tensor, anchors: torch.Tensor) -> torch.Tensor:
    """``d(tau, a) = mean_t ||tau_t - a_t||_2``: ``traj (B, T, 2)``, ``anchors (B, M, T, 2)``
    -> ``(B, M)``."""
    return (traj[:, None] - anchors).norm(dim=-1).mean(-1)


@dataclass
class _Seq:
    embeds: torch.Tensor  # (B, L, D)
    mask: torch.Tensor  # (B, L) True = real token
    ctrl_pos: torch.Tensor  # (B,)
    query_pos: torch.Tensor  # (B,)
    lm_pos: torch.Tensor  # (N,) flat positions b * L + l whose next token is a label
    lm_labels: torch.Tensor  # (N,)


class AnchorVLA(nn.Module):
    """The paper's planner.

    Args:
        config: the model configuration.
        anchors: the codebook's anchors ``(K, T, 2)`` (metres, ego frame).
        tokenizer: :class:`~anchortools.model.tokenizer.Tokenizer` (small backbone) or the
            :class:`~anchortools.model.hf.HFTokenizer` of :func:`~anchortools.model.hf.load_hf`.
        lm: optional already-loaded causal LM for ``backbone="hf"`` (else ``load_hf(hf_path)``).
    """

    def __init__(self, config: ModelConfig, anchors: torch.Tensor, tokenizer: Any,
                 lm: Any = None) -> None:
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
        self.scene_len = 2 + c.max_agents
        self.backbone: Backbone
        if c.backbone == "small":
            max_pos = self.scene_len + 2 * c.max_prompt_tokens + 2
            self.backbone = SmallBackbone(tokenizer.vocab_size, c.hidden, c.layers, c.heads,
                                          max_pos)
        else:
            from anchortools.model.hf import HFBackbone, load_hf

            if lm is None:
                lm, _ = load_hf(c.hf_path, c.num_anchors)
            self.backbone = HFBackbone(lm)
            if tokenizer.vocab_size > self.backbone.vocab_size:
                raise ValueError(f"tokenizer has {tokenizer.vocab_size} ids, the LM's embeddings "
                                 f"{self.backbone.vocab_size}")
        dim = self.backbone.hidden_size
        self.scene = SceneEncoder(dim, c.history_steps, c.agent_features)
        self.query_head = QueryHead(dim, c.num_anchors) if c.decision == "query" else None
        self.ar_head = ARHead(tokenizer.anchor_ids)
        self.darf = DARF(dim, c.steps, c.hidden, c.heads, c.darf_layers)
        self._tp_id = tokenizer.token_id(TARGET_POINT_TOKEN)
        self.timings: dict[str, float] = {}

    # -- parameter groups --------------------------------------------------------------------
    def backbone_parameters(self) -> list[nn.Parameter]:
        """Backbone + scene/target-point encoders (the LM head is the tied token embedding)."""
        return [*self.backbone.parameters(), *self.scene.parameters()]

    def decision_parameters(self) -> list[nn.Parameter]:
        """Query token + its MLP (``query``); empty for ``ar`` (the LM head is the backbone's)
        and ``none``."""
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

    def _encode(self, batch: dict, with_answers: bool) -> _Seq:
        c, tok = self.config, self.tokenizer
        prompts = list(batch["prompt"])
        n = len(prompts)
        kinds = list(batch.get("kind", ["driving"] * n))
        answers = list(batch.get("answer", [""] * n))
        tail = ([-2] if self.query_head is not None else []) + [tok.control_id]
        rows, n_prompt = [], []
        for i in range(n):
            ids = tok.encode(prompts[i])[: c.max_prompt_tokens]
            ans: list[int] = []
            if with_answers and kinds[i] != "driving":
                text = ANCHOR_TOKEN_RE.sub("", answers[i]).strip()
                ans = tok.encode(text)[: c.max_prompt_tokens] if text else []
            n_prompt.append(len(ids))
            rows.append((ids, ans))
        width = max(len(p) + len(tail) + len(a) for p, a in rows)
        s = self.scene_len
        ids_t = torch.full((n, width), tok.pad_id, dtype=torch.long)
        tmask = torch.zeros(n, width, dtype=torch.bool)
        tp_sel = torch.full((n, width), -1, dtype=torch.long)
        lm_pos, lm_lab = [], []
        for i, (p, a) in enumerate(rows):
            seq = [*p, *tail, *a]
            ids_t[i, : len(seq)] = torch.tensor([t if t >= 0 else tok.pad_id for t in seq])
            tmask[i, : len(seq)] = True
            tps = [j for j, t in enumerate(p) if t == self._tp_id]
            for r, j in enumerate(tps):
                tp_sel[i, j] = min(r, 1)
            start = s + len(p) + len(tail)
            for j in range(1, len(a)):
                lm_pos.append(i * (s + width) + start + j - 1)
                lm_lab.append(a[j])
        dev = self.device
        ids_t, tmask, tp_sel = ids_t.to(dev), tmask.to(dev), tp_sel.to(dev)
        np_t = torch.tensor(n_prompt, device=dev)
        emb = self.backbone.embed_tokens(ids_t)
        tp = self.scene.target_points(batch).to(emb.dtype)
        emb = torch.where((tp_sel == 0)[..., None], tp[:, 0:1], emb)
        emb = torch.where((tp_sel == 1)[..., None], tp[:, 1:2], emb)
        query_pos = s + np_t
        if self.query_head is not None:
            is_q = torch.arange(width, device=dev)[None] == np_t[:, None]
            emb = torch.where(is_q[..., None], self.query_head.query.to(emb.dtype), emb)
        scene, smask = self.scene(batch)
        return _Seq(
            embeds=torch.cat([scene.to(emb.dtype), emb], dim=1),
            mask=torch.cat([smask, tmask], dim=1),
            ctrl_pos=query_pos + len(tail) - 1,
            query_pos=query_pos,
            lm_pos=torch.tensor(lm_pos, dtype=torch.long, device=dev),
            lm_labels=torch.tensor(lm_lab, dtype=torch.long, device=dev),
        )

    # -- pieces --------------------------------------------------------------------------------
    def _decision_logits(self, hidden: torch.Tensor, seq: _Seq) -> torch.Tensor | None:
        rows = torch.arange(hidden.shape[0], device=hidden.device)
        if self.config.decision == "ar":
            return self.ar_head(self.backbone.logits(hidden[rows, seq.ctrl_pos]))
        if self.config.decision == "query":
            assert self.query_head is not None
            return self.query_head(hidden[rows, seq.query_pos])
        return None

    def _topm(self, logits: torch.Tensor | None, b: int) -> torch.Tensor:
        k = self.config.num_anchors
        if logits is None:
            return torch.arange(k, device=self.device).expand(b, k)
        return logits.detach().topk(self.config.top_m, dim=-1).indices

    # -- stage 1 -------------------------------------------------------------------------------
    def stage1_loss(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        """DAAR soft-target CE of the selected head + ``lm_loss_weight`` x the answer LM loss."""
        batch = self._batch(batch)
        w = float(self.config.lm_loss_weight)
        seq = self._encode(batch, with_answers=w > 0)
        hidden = self.backbone(seq.embeds, seq.mask)
        logits = self._decision_logits(hidden, seq)
        loss = hidden.sum() * 0.0
        logs: dict[str, float] = {}
        if logits is not None:
            q = soft_targets(batch["topn_ids"], batch["topn_weights"], self.config.num_anchors)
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
        seq = self._encode(batch, with_answers=False)
        hidden = self.backbone(seq.embeds, seq.mask)
        return hidden, seq.mask, self._decision_logits(hidden, seq)

    def stage2_loss(self, batch: dict,
                    generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
        """DARF loss: flow L1 on the matched anchor ``k† = argmin_{top-M} d(tau_gt, a_k)`` +
        confidence CE over the top-M with ``k†`` as label. The backbone and the decision head
        run under ``torch.no_grad`` (the top-M from their detached probabilities)."""
        c = self.config
        batch = self._batch(batch)
        with torch.no_grad():
            hidden, mask, logits = self._context(batch)
            b = hidden.shape[0]
            topm = self._topm(logits, b)
        ctx = self.darf.context(hidden)
        cand = self.anchors[topm]  # (B, M, T, 2)
        gt = batch["trajectory"].float()
        match = paper_distance(gt, cand).argmin(1)  # (B,) index into M
        rows = torch.arange(b, device=gt.device)
        a = cand[rows, match]  # (B, T, 2)
        dev = gt.device
        r = gt / c.full_scale if c.flow == "full" else (gt - a) / c.residual_scale
        if c.flow == "deterministic":
            z, t, v_star = torch.zeros_like(r), torch.zeros(b, device=dev), r
        else:
            eps = fm.sample_noise(tuple(r.shape), dev, generator)
            t = fm.sample_time((b,), dev, generator)
            z, v_star = fm.interpolate(eps, r, t), fm.target_velocity(eps, r)
        v = self.darf.velocity(z[:, None], t[:, None], a[:, None], ctx, mask)[:, 0]
        flow_l1 = (v - v_star).abs().mean()
        conf = self.darf.confidence(cand, ctx, mask)
        conf_ce = F.cross_entropy(conf, match)
        loss = flow_l1 + conf_ce
        nearest = batch["anchor_id"].long()
        logs = {
            "loss": float(loss.detach()),
            "flow_l1": float(flow_l1.detach()),
            "conf_ce": float(conf_ce.detach()),
            "conf_top1": float((conf.argmax(1) == match).float().mean()),
            "nearest_in_topm": float((topm == nearest[:, None]).any(1).float().mean()),
        }
        return loss, logs

    # -- inference -----------------------------------------------------------------------------
    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @torch.no_grad()
    def predict(self, batch: dict, flow_steps: int | None = None,
                generator: torch.Generator | None = None) -> Prediction:
        """Top-M anchors, a candidate per anchor from ``z_0 = eps`` by ``flow_steps`` Euler
        steps (``tau_k = a_k + residual_scale * z_1``; ``full_scale * z_1`` for ``full``; one
        regression pass for ``deterministic``), the argmax-confidence candidate. Fills
        :attr:`timings` (seconds in ``backbone``, ``decision``, ``darf``)."""
        c = self.config
        steps = c.flow_steps if flow_steps is None else int(flow_steps)
        batch = self._batch(batch)
        t0 = time.perf_counter()
        seq = self._encode(batch, with_answers=False)
        hidden = self.backbone(seq.embeds, seq.mask)
        self._sync()
        t1 = time.perf_counter()
        logits = self._decision_logits(hidden, seq)
        b = hidden.shape[0]
        topm = self._topm(logits, b)
        if logits is None:
            logits = torch.zeros(b, c.num_anchors, device=self.device)
        self._sync()
        t2 = time.perf_counter()
        ctx = self.darf.context(hidden)
        cand_a = self.anchors[topm]  # (B, M, T, 2)
        m = topm.shape[1]
        conf = self.darf.confidence(cand_a, ctx, seq.mask)

        def vel(z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            return self.darf.velocity(z, t, cand_a, ctx, seq.mask)

        if c.flow == "deterministic":
            z1 = vel(torch.zeros_like(cand_a), torch.zeros(b, m, device=self.device))
        else:
            z0 = fm.sample_noise(tuple(cand_a.shape), self.device, generator)
            z1 = fm.euler_integrate(vel, z0, steps, (b, m))
        cands = c.full_scale * z1 if c.flow == "full" else cand_a + c.residual_scale * z1
        chosen = conf.argmax(1)
        traj = cands[torch.arange(b, device=self.device), chosen]
        self._sync()
        t3 = time.perf_counter()
        self.timings = {"backbone": t1 - t0, "decision": t2 - t1, "darf": t3 - t2}
        return Prediction(anchor_logits=logits, topm_ids=topm, candidates=cands,
                          confidence=conf, trajectory=traj, chosen=chosen)

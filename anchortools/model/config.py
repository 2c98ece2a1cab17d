"""The model's configuration: one validated dataclass, saved beside every checkpoint."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

from anchortools.defaults import SCENES, VISIONS

__all__ = ["BACKBONES", "DECISIONS", "FLOWS", "FLOW_SPACES", "SCENES", "VISIONS", "ModelConfig"]

#: DAAR decision heads: autoregressive anchor tokens, a learnable query, or none (all K anchors).
DECISIONS = ("ar", "query", "none")
#: DARF formulations: residual flow (the paper), full-trajectory flow, deterministic regression.
FLOWS = ("residual", "full", "deterministic")
#: The flow's unit space: principal shapes of its target, or each waypoint coordinate alone.
FLOW_SPACES = ("principal", "coordinate")
#: Backbones behind one interface.
BACKBONES = ("small", "hf")


#: What a saved config without these (later) fields was trained with.
_ABSENT_MEANS: dict[str, Any] = {"darf_anchor_state": False, "darf_ego_film": False,
                                  "flow_space": "coordinate"}


@dataclass
class ModelConfig:
    """Every knob of :class:`anchortools.model.planner.AnchorVLA`.

    Args:
        num_anchors: K, codebook size.
        steps: T, waypoints per trajectory.
        history_steps: H, past ego positions in the batch's ``history``.
        max_agents: A, agent slots in the batch's ``agents``.
        agent_features: F, features per agent.
        top_m: M, candidate anchors handed to DARF (ignored by ``decision="none"``: all K).
        hidden: width of the small backbone and of DARF.
        layers: small backbone transformer layers.
        heads: attention heads (small backbone and DARF).
        darf_layers: layers of each DARF branch.
        decision: ``"ar"``, ``"query"`` or ``"none"``.
        flow: ``"residual"``, ``"full"`` or ``"deterministic"``.
        flow_steps: Euler steps at inference.
        backbone: ``"small"`` or ``"hf"``.
        hf_path: local folder of a Hugging Face causal LM (required for ``backbone="hf"``).
        max_prompt_tokens: prompt (and answer) tokens kept per row; longer text is cut at the end.
        residual_scale: residuals are divided by this for the network (``residuals.json``
            ``scales.residual_std``) when ``flow_scale`` is not set.
        full_scale: full trajectories are divided by this in ``flow="full"``
            (``scales.full_std``) when ``flow_scale`` is not set.
        flow_center, flow_scale: per-waypoint-coordinate normalisation of the flow's target
            (the residual, or the trajectory for ``flow="full"``), ``T * 2`` values each, fitted
            by the trainer on the rows DARF trains on (:func:`anchortools.model.flow.
            fit_flow_norm`); they replace the scalar scales when set.
        flow_basis: with ``flow_center`` / ``flow_scale``: ``k * T * 2`` values, the ``k``
            orthonormal principal shapes of the flow's target (:func:`anchortools.model.flow.
            fit_flow_basis`); the flow is trained on and generates only their span.
        flow_space: what the trainer fits: ``"principal"`` (``flow_scale`` and ``flow_basis``,
            the default) or ``"coordinate"`` (``flow_scale`` alone, every waypoint coordinate
            generated on its own; configs saved without this field were trained so).
        flow_variance: share of the target's variance the principal shapes hold (picks ``k``).
        lm_loss_weight: weight of the next-token loss on language answers in stage 1.
        reason_first: the language answer (commentary, reasoning) comes before the decision
            position, as in the paper: the model generates it at inference, then the anchor is
            read at the control token. ``False``: the no-reasoning variant (the answer after the
            control token, which the decision never sees).
        max_answer_tokens: bound of the generated answer at inference (``reason_first``).
        candidate_temperature: stage 2 trains DARF on top-M candidates drawn without
            replacement from ``softmax(logits / candidate_temperature)`` (Gumbel top-M) so that
            train candidates are as hard as the deterministic top-M at test; 0 takes the plain
            top-M. The trainer calibrates it on the validation split at the start of stage 2.
        candidate_sample: stage 2 trains DARF on this many of a row's candidates where a row
            has more (the half nearest its trajectory, the matched one among them, and the rest
            drawn uniformly); 0: on every one. What it saves is the decision ``none``'s cost,
            whose rows carry all K. The confidence CE over the subset is corrected for the
            sampling (a sampled softmax: a drawn candidate's logit gains the log of how many it
            stands for, so the subset's partition sum estimates the full one); validation and
            inference score every candidate.
        darf_ego_token: DARF's context gets one more token, an MLP of the ego state (speed,
            history, target points), beside the backbone's hidden states.
        darf_anchor_offset: DARF's velocity and confidence branches also read each candidate
            anchor's offset from the ego's constant-velocity rollout (the present speed only).
        darf_anchor_state: the velocity branch's initial state also carries the candidate's
            anchor feature (and its offset), not only the query bias: the residual ``tau - a_k``
            depends on ``a_k`` itself, which a bias on the attention's query alone passes on
            only through the attention weights.
        darf_ego_film: the ego token's MLP joins the time feature in every FiLM of the velocity
            branch (DiT-style conditioning), a direct path from the ego state to the residual.
        dt: seconds between waypoints (from the dataset's spec).
        flow_supervision: ``matched`` (the paper: the flow loss on the matched anchor only) or
            ``topm`` (on every top-M candidate's residual, so that DARF refines whichever
            candidate the confidence picks).
        selection: the final candidate: ``confidence`` (argmax of DARF's confidence branch, the
            paper) or ``joint`` (argmax of the confidence's and the decision's
            log-probabilities over the top-M).
        noise_scale: the flow starts from ``z_0 = noise_scale * eps`` at inference (1 = the
            paper; smaller values move each candidate toward its conditional mean).
        vision: what reads the batch's camera frames (``image``, ``image_valid``): ``none``
            (no image tokens), ``patch`` (a small convolutional stem,
            :class:`anchortools.model.vision.PatchStem`) or ``hf`` (the vision tower of the
            local Hugging Face model at ``vision_path``); the image tokens come first in the
            sequence, as in SimLingo.
        vision_path: local folder of a Hugging Face vision model (required for ``vision="hf"``).
        image_size: ``[width, height]`` of the frames the model reads (the dataset's
            ``info.json["images"]["size"]``; required with a vision); frames of another size
            are resized inside the model.
        history_frames: past frames per row besides the current one (the dataset's
            ``info.json["images"]["history_frames"]``): the model reads ``1 + history_frames``.
        patch_grid: the ``patch`` stem's largest token grid side: at most ``patch_grid ** 2``
            tokens per frame (its stride-32 grid average-pooled down to it; 4: 16 tokens of a
            224 x 224 frame's 7 x 7).
        scene: ``agents``: one scene token per agent slot (the agent list) after the ego
            tokens; ``none``: no agent tokens (the speed + command and history tokens stay), so
            a run reads the camera only, the agent list only, or both.
    """

    num_anchors: int
    steps: int
    history_steps: int
    max_agents: int
    agent_features: int
    top_m: int = 6
    hidden: int = 128
    layers: int = 2
    heads: int = 4
    darf_layers: int = 2
    decision: str = "ar"
    flow: str = "residual"
    flow_steps: int = 2
    backbone: str = "small"
    hf_path: str | None = None
    max_prompt_tokens: int = 96
    residual_scale: float = 1.0
    full_scale: float = 1.0
    lm_loss_weight: float = 1.0
    flow_center: list[float] | None = None
    flow_scale: list[float] | None = None
    flow_basis: list[float] | None = None
    flow_space: str = "principal"
    flow_variance: float = 0.995
    reason_first: bool = True
    max_answer_tokens: int = 48
    candidate_temperature: float = 0.0
    candidate_sample: int = 0
    darf_ego_token: bool = True
    darf_anchor_offset: bool = True
    darf_anchor_state: bool = True
    darf_ego_film: bool = True
    dt: float = 0.25
    flow_supervision: str = "topm"
    selection: str = "confidence"
    noise_scale: float = 1.0
    vision: str = "none"
    vision_path: str | None = None
    image_size: list[int] | None = None
    history_frames: int = 0
    patch_grid: int = 4
    scene: str = "agents"

    def __post_init__(self) -> None:
        def need(ok: bool, name: str, what: str) -> None:
            if not ok:
                raise ValueError(f"ModelConfig.{name}: {what} (got {getattr(self, name)!r})")

        for name in ("num_anchors", "steps", "history_steps", "agent_features", "top_m",
                     "hidden", "layers", "heads", "darf_layers", "flow_steps"):
            v = getattr(self, name)
            need(isinstance(v, int) and not isinstance(v, bool) and v >= 1, name,
                 "must be an integer >= 1")
        need(isinstance(self.max_agents, int) and self.max_agents >= 0, "max_agents",
             "must be an integer >= 0")
        need(self.top_m <= self.num_anchors, "top_m",
             f"must be <= num_anchors ({self.num_anchors})")
        need(self.hidden % self.heads == 0, "hidden", f"must be divisible by heads ({self.heads})")
        need(self.decision in DECISIONS, "decision", f"must be one of {DECISIONS}")
        need(self.flow in FLOWS, "flow", f"must be one of {FLOWS}")
        need(self.backbone in BACKBONES, "backbone", f"must be one of {BACKBONES}")
        need(self.backbone != "hf" or bool(self.hf_path), "hf_path",
             'is required with backbone="hf"')
        need(isinstance(self.max_prompt_tokens, int) and self.max_prompt_tokens >= 4,
             "max_prompt_tokens", "must be an integer >= 4")
        for name in ("residual_scale", "full_scale"):
            v = getattr(self, name)
            need(isinstance(v, (int, float)) and v > 0 and v == v, name, "must be > 0")
        need(isinstance(self.lm_loss_weight, (int, float)) and self.lm_loss_weight >= 0,
             "lm_loss_weight", "must be >= 0")
        need((self.flow_center is None) == (self.flow_scale is None), "flow_scale",
             "flow_center and flow_scale are set together")
        need(self.flow_basis is None or self.flow_scale is not None, "flow_basis",
             "needs flow_center and flow_scale")
        need(self.flow_basis is None or (
            0 < len(self.flow_basis) <= 4 * self.steps ** 2
            and len(self.flow_basis) % (2 * self.steps) == 0
            and all(isinstance(x, (int, float)) and x == x for x in self.flow_basis)),
             "flow_basis", f"must be k * {2 * self.steps} finite numbers, 1 <= k <= "
             f"{2 * self.steps}")
        need(self.flow_space in FLOW_SPACES, "flow_space", f"must be one of {FLOW_SPACES}")
        need(isinstance(self.flow_variance, (int, float)) and 0 < self.flow_variance <= 1,
             "flow_variance", "must be in (0, 1]")
        for name in ("flow_center", "flow_scale"):
            v = getattr(self, name)
            need(v is None or (len(v) == 2 * self.steps
                               and all(isinstance(x, (int, float)) and x == x for x in v)),
                 name, f"must be {2 * self.steps} finite numbers")
        need(self.flow_scale is None or all(x > 0 for x in self.flow_scale), "flow_scale",
             "every scale must be > 0")
        need(isinstance(self.reason_first, bool), "reason_first", "must be true or false")
        need(isinstance(self.max_answer_tokens, int) and self.max_answer_tokens >= 0,
             "max_answer_tokens", "must be an integer >= 0")
        need(self.flow_supervision in ("matched", "topm"), "flow_supervision",
             "must be matched or topm")
        need(self.selection in ("confidence", "joint"), "selection",
             "must be confidence or joint")
        need(isinstance(self.darf_anchor_offset, bool), "darf_anchor_offset",
             "must be true or false")
        need(isinstance(self.dt, (int, float)) and self.dt > 0, "dt", "must be > 0")
        for name in ("darf_anchor_state", "darf_ego_film"):
            need(isinstance(getattr(self, name), bool), name, "must be true or false")
        need(isinstance(self.darf_ego_token, bool), "darf_ego_token", "must be true or false")
        need(isinstance(self.noise_scale, (int, float)) and 0 <= self.noise_scale <= 10,
             "noise_scale", "must be in [0, 10]")
        need(isinstance(self.candidate_temperature, (int, float))
             and self.candidate_temperature >= 0, "candidate_temperature", "must be >= 0")
        need(isinstance(self.candidate_sample, int) and not isinstance(self.candidate_sample, bool)
             and (self.candidate_sample == 0 or self.candidate_sample >= 2), "candidate_sample",
             "must be 0 (every candidate) or an integer >= 2")
        need(self.vision in VISIONS, "vision", f"must be one of {VISIONS}")
        need(self.vision != "hf" or bool(self.vision_path), "vision_path",
             'is required with vision="hf"')
        need(self.vision_path is None or isinstance(self.vision_path, str), "vision_path",
             "must be a folder path")
        need(self.image_size is None or (
            isinstance(self.image_size, (list, tuple)) and len(self.image_size) == 2
            and all(isinstance(x, int) and not isinstance(x, bool) and 8 <= x <= 4096
                    for x in self.image_size)), "image_size",
             "must be [width, height], each 8 to 4096 pixels")
        need(self.vision == "none" or self.image_size is not None, "image_size",
             "is required with a vision (the dataset's images.size)")
        need(isinstance(self.history_frames, int) and not isinstance(self.history_frames, bool)
             and 0 <= self.history_frames <= 64, "history_frames",
             "must be an integer in [0, 64]")
        need(isinstance(self.patch_grid, int) and not isinstance(self.patch_grid, bool)
             and 1 <= self.patch_grid <= 16, "patch_grid", "must be an integer in [1, 16]")
        need(self.scene in SCENES, "scene", f"must be one of {SCENES}")
        if self.image_size is not None:
            self.image_size = [int(x) for x in self.image_size]

    @property
    def num_frames(self) -> int:
        """Frames per row the vision reads: the current one and ``history_frames`` past ones."""
        return 1 + int(self.history_frames)

    @property
    def num_candidates(self) -> int:
        """Candidates DARF scores per row: M, or K without a decision head."""
        return self.num_anchors if self.decision == "none" else self.top_m

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-serialisable dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown or missing keys raise ``ValueError``."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"ModelConfig: unknown field(s) {unknown}")
        # a config saved before a field existed keeps the behaviour it was trained with
        d = {**{k: v for k, v in _ABSENT_MEANS.items() if k not in d}, **d}
        try:
            return cls(**d)
        except TypeError as err:
            raise ValueError(f"ModelConfig: {err}") from None

"""``train --stage1-from RUN``: start a run at stage 2 from another run's stage-1 weights.

The paper's flow variants (residual, full, deterministic) share stage 1: it trains the backbone
and the decision only, and stage 2 freezes them. A run that differs from another in stage-2
settings only may therefore take that run's backbone and decision and train DARF alone. The
source must be on the same dataset and codebook, agree on every stage-1 setting and have
finished stage 1; its stage-1 epoch records are copied (marked) into the new run's history.

Decision ``none`` trains in stage 1 exactly what ``query`` does (the query head, as the
auxiliary head that gives its backbone the same trajectory supervision; only inference differs:
``none`` hands DARF all K anchors), so a ``none`` run may start from a ``query`` run's stage 1
and the other way round (:data:`STAGE1_DECISION`; tested to give the same weights).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from anchortools.errors import InputError
from anchortools.model.checkpoint import read_state
from anchortools.store import file_sha256

__all__ = ["STAGE1_DECISION", "STAGE2_FIELDS", "Stage1Source", "read_stage1_source",
           "stage1_settings"]

#: ModelConfig fields stage 1 never reads (DARF and inference): they may differ from the source.
STAGE2_FIELDS = frozenset({
    "flow", "flow_steps", "top_m", "darf_layers", "residual_scale", "full_scale",
    "flow_center", "flow_scale", "flow_basis", "flow_space", "flow_variance",
    "candidate_temperature", "candidate_sample", "darf_ego_token",
    "darf_anchor_offset", "darf_anchor_state", "darf_ego_film", "flow_supervision",
    "selection", "noise_scale",
})

#: The decision whose stage 1 a decision trains (``none`` trains the query head in stage 1).
STAGE1_DECISION = {"none": "query"}


def stage1_settings(model_cfg: dict[str, Any]) -> dict[str, Any]:
    """The model settings stage 1 reads: every one but :data:`STAGE2_FIELDS`, the decision
    given as the one stage 1 trains."""
    out = {k: v for k, v in model_cfg.items() if k not in STAGE2_FIELDS}
    if "decision" in out:
        out["decision"] = STAGE1_DECISION.get(out["decision"], out["decision"])
    return out


class Stage1Source:
    """A run whose stage-1 weights another run starts from."""

    def __init__(self, run: Path, state: dict[str, Any], checkpoint: str) -> None:
        self.run = run
        self.state = state
        self.checkpoint = checkpoint
        self.weights = run / "checkpoints" / checkpoint / "model.safetensors"

    @property
    def model_config(self) -> dict[str, Any]:
        return dict(self.state["model_config"])

    def history(self) -> list[dict[str, Any]]:
        """The source's stage-1 epoch records, each marked with where it came from."""
        return [{**r, "from_run": str(self.run)} for r in self.state.get("history", [])
                if r.get("stage") == 1]

    def steps(self) -> int:
        recs = self.history()
        return int(recs[-1]["step"]) if recs else 0

    def check(self, model_cfg: dict[str, Any], stage1_epochs: int, codebook_sha256: str,
              info_sha256: str) -> None:
        """Refuse a source that does not share this run's stage 1 (one line naming it)."""
        src = self.state
        if src.get("codebook_sha256") != codebook_sha256:
            raise InputError(self.run, "--stage1-from: that run used another codebook")
        if src.get("dataset_info_sha256") != info_sha256:
            raise InputError(self.run, "--stage1-from: that run was trained on another dataset")
        theirs, mine = stage1_settings(self.model_config), stage1_settings(model_cfg)
        diff = sorted(k for k in set(theirs) | set(mine) if theirs.get(k) != mine.get(k))
        if diff:
            k = diff[0]
            raise InputError(self.run, f"--stage1-from: stage-1 setting {k} differs (that run "
                             f"{self.model_config.get(k)!r}, this one {model_cfg.get(k)!r})")
        their_epochs = int(src.get("train_config", {}).get("stage1_epochs", -1))
        if their_epochs != int(stage1_epochs):
            raise InputError(self.run, f"--stage1-from: that run trained stage 1 for "
                             f"{their_epochs} epochs, this one asks for {stage1_epochs} "
                             "(pass --stage1-epochs to match)")

    def load_into(self, model: torch.nn.Module) -> dict[str, str]:
        """Load every weight but DARF's from the source into ``model``; returns the record
        kept in the run's state (path, checkpoint, weights sha256)."""
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            weights = load_file(str(self.weights))
        except (SafetensorError, OSError) as err:
            raise InputError(self.weights, f"unreadable safetensors file: {err}") from None
        keep = {k: v for k, v in weights.items() if not k.startswith("darf.")}
        missing, unexpected = model.load_state_dict(keep, strict=False)
        bad = [k for k in missing if not k.startswith("darf.")] + list(unexpected)
        if bad:
            raise InputError(self.weights, f"--stage1-from: weights do not fit the model "
                             f"({bad[0]})")
        return {"path": str(self.run), "checkpoint": self.checkpoint,
                "weights_sha256": file_sha256(self.weights)}


def read_stage1_source(run: str | Path) -> Stage1Source:
    """The source run and the checkpoint that holds its stage-1 weights: any stage-2
    checkpoint (stage 2 starts from stage 1's selected epoch and never changes those
    weights), else the best stage-1 epoch, else its last.

    Raises:
        InputError: not a run, or one that has not finished stage 1.
    """
    run = Path(run).absolute()
    state = read_state(run)
    done = int(state.get("epochs_done", 0))
    need = int(state.get("train_config", {}).get("stage1_epochs", 0))
    if need < 1 or done < need:
        raise InputError(run, f"--stage1-from: that run has not finished stage 1 ({done} of "
                         f"{need} epochs)")
    if int(state.get("stage", 1)) == 2:
        return Stage1Source(run, state, "last")
    best = state.get("best")
    if best and best.get("stage") == 1 and (run / "checkpoints" / "best").is_dir():
        return Stage1Source(run, state, "best")
    return Stage1Source(run, state, "last")

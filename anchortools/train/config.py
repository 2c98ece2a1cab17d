"""``TrainConfig``: the optimisation side of a run (the model side is ``ModelConfig``)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import Any

__all__ = ["TrainConfig"]

DEVICES = ("cpu", "cuda")
SCHEDULES = ("cosine", "constant")
SELECTS = ("best", "last")


#: Accepted Python types per annotation (``from __future__ import annotations``: strings).
_KINDS: dict[str, tuple[type, ...]] = {
    "int": (int,), "float": (int, float), "float | None": (int, float), "str": (str,),
    "str | None": (str,), "bool": (bool,), "dict[str, Any]": (dict,),
}
_KIND_NAMES = {"int": "an integer", "float": "a number", "float | None": "a number",
               "str": "a string", "str | None": "a string", "bool": "true or false",
               "dict[str, Any]": "a table"}


@dataclass
class TrainConfig:
    """Optimisation parameters of a two-stage run.

    ``model`` holds overrides of ``ModelConfig`` fields (``hidden``, ``decision``, ``flow``,
    ``backbone``, ...); the shape fields (K, T, H, A, F) always come from the dataset, and the
    flow's per-coordinate normalisation is fitted on the train rows.

    ``schedule``: ``cosine`` (linear warm-up over the first ``warmup`` fraction of each stage's
    steps, then cosine decay to 10 % of the rate) or ``constant``. ``select``: ``best`` keeps,
    per stage, the epoch with the lowest validation loss (stage 2 starts from stage 1's best and
    eval reads the best stage-2 epoch), ``last`` the last epoch. ``calibrate_candidates``: set
    the stage-2 candidate temperature so that the nearest anchor is among the train rows' drawn
    top-M as often as among the validation rows' plain top-M. ``tune_inference``: after the
    last epoch, choose the flow's start (``noise_scale`` 1 or 0) and the final selection
    (``confidence`` or ``joint``) by the validation ADE (settings given as flags are kept).
    ``stage1_from``: a run whose backbone and decision this one starts from, at stage 2
    (:mod:`anchortools.train.share`; the paper's flow variants share stage 1).
    ``log_every``: steps between the step lines of ``RUN/metrics.jsonl`` (every epoch gets a
    line too). ``length_buckets``: each epoch's shuffled rows are cut into chunks of this many
    batches and each chunk sorted by token length before it is cut into batches (whose order
    is then shuffled), so a batch's rows have similar lengths and little padding
    (:mod:`anchortools.train.batches`); 0: plain shuffled batches (the order of a
    ``DataLoader`` with ``shuffle=True``). Not under ``torchrun``, whose ``DistributedSampler``
    order is kept. ``stage2_cache_mb``: stage 2 computes each row's context of the frozen parts
    (the backbone's states, the decision logits) once and reuses it every stage-2 epoch, where
    that is exact (no dropout in the frozen parts) and the cache's bound is at most this many
    MiB (else the run's warnings say it was skipped); 0: never cached. The same losses either
    way (:mod:`anchortools.train.stage2_cache`); not under ``torchrun``.
    """

    stage1_epochs: int = 15
    stage2_epochs: int = 15
    batch_size: int = 32
    lr: float = 1e-3
    stage2_lr: float | None = None
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    seed: int = 0
    device: str = "cpu"
    schedule: str = "cosine"
    warmup: float = 0.05
    select: str = "best"
    calibrate_candidates: bool = True
    tune_inference: bool = True
    log_every: int = 50
    length_buckets: int = 16
    stage2_cache_mb: float = 2048.0
    stage1_from: str | None = None
    model: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for f in fields(self):  # a config file's values arrive untyped: check each kind
            v = getattr(self, f.name)
            want = _KINDS.get(str(f.type))
            if want is None or (v is None and "None" in str(f.type)):
                continue
            if (isinstance(v, bool) and bool not in want) or not isinstance(v, want):
                raise ValueError(f"{f.name} must be {_KIND_NAMES[str(f.type)]}, got {v!r}")
        for name in ("stage1_epochs", "stage2_epochs"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if int(self.log_every) < 1:
            raise ValueError(f"log_every must be >= 1, got {self.log_every}")
        if int(self.length_buckets) < 0:
            raise ValueError(f"length_buckets must be >= 0, got {self.length_buckets}")
        if not self.stage2_cache_mb >= 0:
            raise ValueError(f"stage2_cache_mb must be >= 0, got {self.stage2_cache_mb}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.stage2_lr is not None and not self.stage2_lr > 0:
            raise ValueError(f"stage2_lr must be > 0, got {self.stage2_lr}")
        if self.grad_clip < 0:
            raise ValueError(f"grad_clip must be >= 0, got {self.grad_clip}")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if not 0 <= self.warmup < 1:
            raise ValueError(f"warmup must be in [0, 1), got {self.warmup}")
        if self.select not in SELECTS:
            raise ValueError(f"select must be one of {SELECTS}, got {self.select!r}")
        if self.device not in DEVICES:
            raise ValueError(f"device must be one of {DEVICES}, got {self.device!r}")

    @property
    def total_epochs(self) -> int:
        """Stage 1 plus stage 2 epochs."""
        return self.stage1_epochs + self.stage2_epochs

    def lr_factor(self, step_in_stage: int, stage_steps: int) -> float:
        """The learning-rate multiplier at a 0-based step of a stage of ``stage_steps``."""
        if self.schedule == "constant" or stage_steps <= 0:
            return 1.0
        warm = max(1, round(self.warmup * stage_steps)) if self.warmup > 0 else 0
        if step_in_stage < warm:
            return (step_in_stage + 1) / warm
        span = max(1, stage_steps - warm)
        frac = min(1.0, (step_in_stage - warm) / span)
        return 0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * frac))

    def stage_of(self, epoch: int) -> int:
        """The stage (1 or 2) of a 0-based global epoch index."""
        return 1 if epoch < self.stage1_epochs else 2

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict` (unknown keys are ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

"""A run folder's life: one writer, the old run kept until the new one has a checkpoint, resume
flags checked against the checkpoint, and an interrupt that says what is on disk.

A new run is written in the temporary sibling of ``RUN`` (:class:`anchortools.store.OutputDir`)
until its first checkpoint, then renamed into place (replacing an earlier run only then, with
``overwrite``); from there on every epoch's checkpoint makes ``RUN`` resumable. The run's lock
(:class:`anchortools.store.OutputLock`) is held from start to end, resume included.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from anchortools.errors import InputError
from anchortools.model.checkpoint import CHECKPOINT_DIR, read_state
from anchortools.store import OutputDir, OutputLock, check_not_input, check_output, clean_stale
from anchortools.train.config import TrainConfig

__all__ = ["RunFolder", "check_resume_flags", "epoch_config", "resume_config"]

#: TrainConfig fields that may change on ``--resume`` (they change neither the model nor the
#: data order); the epoch counts may only grow.
_FREE = ("device",)
_EPOCHS = ("stage1_epochs", "stage2_epochs")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


class RunFolder:
    """Where a run's files go (:attr:`path`): the temporary sibling until the first checkpoint,
    then ``RUN``.

    Args:
        run_dir: the run folder.
        resume: continue an existing run (written in place; it must have a checkpoint).
        overwrite: a new run may replace an earlier anchortools output at ``run_dir``.
        inputs: the run's input folders (``run_dir`` may not be, contain or lie inside one).
        is_main: only the main process checks, locks and writes.

    Raises:
        InputError: ``run_dir`` may not be written (see :func:`anchortools.store.check_output`).
    """

    def __init__(self, run_dir: str | Path, *, resume: bool, overwrite: bool,
                 inputs: list[Any], is_main: bool = True) -> None:
        self.final = Path(os.path.abspath(run_dir))
        self.resume = resume
        self.overwrite = overwrite
        self.inputs = inputs
        self.is_main = is_main
        self.path = self.final
        self.lock: OutputLock | None = None
        self._out: OutputDir | None = None
        self.epochs_done: int | None = None
        self.total_epochs: int | None = None
        if is_main:
            if resume:
                if not self.final.is_dir():
                    raise InputError(self.final, "no run to resume (no such folder)")
                check_not_input(self.final, inputs)
            else:
                check_output(self.final, overwrite=overwrite, inputs=inputs, kind="run")

    def lock_now(self) -> None:
        """Take the run's lock (main process); on resume, tidy a killed save's leftovers."""
        if not self.is_main or self.lock is not None:
            return
        self.lock = OutputLock(self.final).acquire()
        if self.resume:
            clean_stale(self.final)
            clean_stale(self.final / CHECKPOINT_DIR)

    def start(self) -> Path:
        """A new run: open the temporary sibling and return it (the main process writes the
        run's setup files there); on resume, ``RUN`` itself."""
        self.lock_now()
        if self.is_main and not self.resume and self._out is None:
            self._out = OutputDir(self.final, overwrite=self.overwrite, inputs=self.inputs,
                                  kind="run", lock=self.lock)
            self.path = self._out.__enter__()
        return self.path

    def checkpointed(self, epochs_done: int, total_epochs: int) -> None:
        """Call after a checkpoint and the manifest are written in :attr:`path`: the first one
        moves the run into place."""
        if self._out is not None:
            self._out.__exit__(None, None, None)
            self._out = None
            self.path = self.final
        self.epochs_done, self.total_epochs = epochs_done, total_epochs

    def close(self, exc: BaseException | None = None) -> None:
        """End the run: a new run that never reached a checkpoint leaves nothing (an earlier
        run at ``RUN`` is kept); the lock is released."""
        try:
            if self._out is not None:
                err = exc if exc is not None else RuntimeError("no checkpoint was written")
                self._out.__exit__(type(err), err, None)
                self._out = None
                self.path = self.final
        finally:
            if self.lock is not None:
                self.lock.release()
                self.lock = None

    def left(self) -> str:
        """What an interrupt leaves on disk, in words."""
        if self.epochs_done is None:
            if self.resume:
                return f"{self.final} is as it was (its last checkpoint); continue with --resume"
            return "nothing was written" + (
                f" ({self.final} is as it was)" if self.final.exists() else ""
            )
        return (f"{self.final} holds a checkpoint after epoch {self.epochs_done} of "
                f"{self.total_epochs}; continue with --resume")


def check_resume_flags(state: dict[str, Any], cfg: TrainConfig, run_dir: str | Path,
                       world_size: int = 1) -> None:
    """Refuse a resume whose configuration changes the model or the data order.

    Every ``TrainConfig`` field and model override of ``cfg`` must equal the checkpoint's,
    except ``device`` (free) and the epoch counts, which may only grow (``--stage1-epochs`` not
    at all once stage 2 has begun). The world size (``torchrun --nproc_per_node``) must match
    too: it changes the data order.

    Raises:
        InputError: naming the flag and both values.
    """
    run_dir = Path(run_dir)
    where = run_dir / CHECKPOINT_DIR / "state.json"
    old = dict(state.get("train_config") or {})
    new = cfg.to_dict()
    done = int(state.get("epochs_done", 0))
    for name, value in new.items():
        if name == "model" or name in _FREE or name not in old:
            continue
        was = old[name]
        if name in _EPOCHS:
            if int(value) < int(was):
                raise InputError(where, f"{_flag(name)} {value} is less than the run's {was} "
                                 "(on --resume epoch counts may only grow)")
            if name == "stage1_epochs" and int(value) != int(was) and done > int(was):
                raise InputError(where, f"{_flag(name)} {value} differs from the run's {was}, "
                                 f"and stage 2 has begun (epoch {done} done); cannot resume")
            continue
        if value != was:
            raise InputError(where, f"{_flag(name)} {value!r} differs from the run's {was!r}; "
                             "cannot resume with another model or data order")
    model_cfg = state.get("model_config") or {}
    for name, value in (new.get("model") or {}).items():
        if name in model_cfg and value != model_cfg[name]:
            raise InputError(where, f"{_flag(name)} {value!r} differs from the run's "
                             f"{model_cfg[name]!r}; cannot resume with another model")
    ws = state.get("world_size")
    if ws is not None and int(ws) != int(world_size):
        raise InputError(where, f"world size {world_size} differs from the run's {ws} "
                         "(torchrun --nproc_per_node changes the data order); cannot resume")


def resume_config(run_dir: str | Path, given: dict[str, Any],
                  given_model: dict[str, Any]) -> TrainConfig:
    """The configuration of ``train --resume``: the checkpoint's, with the flags the user gave
    (``given``: TrainConfig fields, ``given_model``: model overrides) checked against it by
    :func:`check_resume_flags` (world size excepted; the loop checks it).

    Raises:
        InputError: no checkpoint, or a flag that changes the model or the data order.
    """
    state = read_state(run_dir)
    base = dict(state.get("train_config") or {})
    base.setdefault("length_buckets", 0)  # a run from before the buckets: its plain order
    model = dict(base.get("model") or {})
    model.update({k: v for k, v in given_model.items() if v is not None})
    merged = {**base, **{k: v for k, v in given.items() if v is not None}, "model": model}
    try:
        cfg = TrainConfig.from_dict(merged)
    except (TypeError, ValueError) as err:
        raise InputError(run_dir, f"bad configuration: {err}") from None
    check_resume_flags({**state, "world_size": None}, cfg, run_dir)
    return cfg


def epoch_config(cfg: TrainConfig, stage: int, device: Any, world_size: int) -> dict[str, Any]:
    """What an epoch actually used (recorded in its history entry)."""
    lr = cfg.lr if stage == 1 or cfg.stage2_lr is None else cfg.stage2_lr
    return {"lr": lr, "batch_size": cfg.batch_size, "seed": cfg.seed, "device": str(device),
            "world_size": int(world_size), "stage1_epochs": cfg.stage1_epochs,
            "stage2_epochs": cfg.stage2_epochs, "weight_decay": cfg.weight_decay,
            "grad_clip": cfg.grad_clip, "length_buckets": cfg.length_buckets}

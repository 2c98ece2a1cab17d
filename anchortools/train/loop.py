"""The two-stage training loop behind ``anchortools train``.

Stage 1 trains the backbone and the decision head (DAAR soft-target CE + LM loss) with AdamW;
stage 2 freezes them and trains the DARF decoder. Every epoch ends with a validation loss on the
``val`` split and a checkpoint (``RUN/checkpoints/last``) plus an updated ``RUN/manifest.json``,
so an interrupted run resumes from its last finished epoch with ``resume=True``.

Determinism: the data order of epoch ``e`` and every random draw inside it (flow noise, flow
time, dropout) are seeded by ``(seed, e)``, so a resumed run gives the same weights as an
uninterrupted one on a deterministic device.

Under ``torchrun`` (``WORLD_SIZE > 1``) the losses run inside DistributedDataParallel with a
DistributedSampler; only rank 0 writes.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch.utils.data import DataLoader
from torch.utils.data.distributed import DistributedSampler

from anchortools.dataset.torch_dataset import AnchorDataset
from anchortools.errors import InputError, Interrupted
from anchortools.model.build import (
    HF_DIR,
    VISION_DIR,
    build_model,
    load_tokenizer_and_lm,
    load_vision,
    move_batch,
)
from anchortools.model.checkpoint import (
    RUN_CODEBOOK_KIND,
    load_checkpoint,
    read_state,
    save_checkpoint,
    update_state,
)
from anchortools.model.processor import Processor
from anchortools.progress import progress_bar
from anchortools.schema import FORMAT_VERSION
from anchortools.store import file_sha256, write_manifest
from anchortools.train import distributed as D
from anchortools.train.batches import SplitBatches
from anchortools.train.calibrate import (
    calibrate_candidate_temperature,
    fit_flow_normalisation,
    tune_inference,
)
from anchortools.train.config import TrainConfig
from anchortools.train.config_file import CONFIG_FORMATS, config_path, write_config_file
from anchortools.train.inputs import RunInputs, read_inputs
from anchortools.train.metrics_log import LOG_TARGETS, MetricsLog, require_tensorboard
from anchortools.train.run_dir import RunFolder, check_resume_flags, epoch_config
from anchortools.train.share import read_stage1_source
from anchortools.train.stage2_cache import Stage2Cache, cache_problem, estimate_mb

if TYPE_CHECKING:
    from anchortools.model.config import ModelConfig
    from anchortools.model.planner import AnchorVLA

__all__ = ["epoch_seed", "train"]


def epoch_seed(seed: int, epoch: int) -> int:
    """The seed of every random draw in global epoch ``epoch``."""
    return int(seed) * 100_003 + int(epoch) * 7_919 + 17


def make_tokenizer(inputs: RunInputs, model_cfg: Any, train_prompts: list[str]) -> Any:
    """The small backbone's word-level tokenizer from the train split's prompts and answers."""
    from anchortools.model.tokenizer import build_tokenizer

    return build_tokenizer(train_prompts, int(model_cfg.num_anchors))


def _stage_params(model: Any, stage: int) -> list[torch.nn.Parameter]:
    """Trainable parameters of a stage; the others are frozen (requires_grad False)."""
    if stage == 1:
        train = list(model.backbone_parameters()) + list(model.decision_parameters())
    else:
        train = list(model.darf_parameters())
    ids = {id(p) for p in train}
    for p in model.parameters():
        p.requires_grad_(id(p) in ids)
    seen: set[int] = set()
    out = []
    for p in train:
        if id(p) not in seen:
            seen.add(id(p))
            out.append(p)
    return out


def _optimizer(params: list[torch.nn.Parameter], cfg: TrainConfig, stage: int
               ) -> torch.optim.AdamW:
    """AdamW over the stage's parameters: the fused kernel (one pass over all of them; the
    same update as the per-tensor loop) where the device has it, else the ``foreach`` one."""
    lr = cfg.lr if stage == 1 or cfg.stage2_lr is None else cfg.stage2_lr
    try:
        return torch.optim.AdamW(params, lr=lr, weight_decay=cfg.weight_decay, fused=True)
    except (RuntimeError, ValueError):  # no fused AdamW for this device or dtype
        return torch.optim.AdamW(params, lr=lr, weight_decay=cfg.weight_decay, foreach=True)


def _processed(processor: Processor, batch: dict[str, Any]) -> dict[str, Any]:
    """A batch through the processor, unless it already carries the token ids (the
    :class:`~anchortools.train.batches.SplitBatches` of the run's own processor)."""
    return batch if "prompt_ids" in batch else processor(batch)


@torch.no_grad()
def _validate(model: Any, processor: Processor, loader: Iterable[dict[str, Any]], stage: int,
              device: torch.device, contexts: Iterable[Any] | None = None) -> float | None:
    """Mean validation loss of a stage (rows weighted), None for an empty split;
    ``contexts``: each batch's cached stage-2 context."""
    was = model.training
    model.eval()
    total, n = 0.0, 0
    gen = torch.Generator().manual_seed(20_240_611)  # the same flow noise every epoch
    ctx_iter = iter(contexts) if contexts is not None else None
    for batch in loader:
        b = move_batch(_processed(processor, batch), device)
        ctx = next(ctx_iter) if ctx_iter is not None else None
        loss, _ = model(b, stage, generator=gen, context=ctx)
        bs = len(batch["anchor_id"])
        total += float(loss) * bs
        n += bs
    model.train(was)
    return total / n if n else None


def _check_resume(state: dict[str, Any], inputs: RunInputs, run_dir: Path) -> list[str]:
    if state.get("codebook_sha256") != inputs.codebook_sha256:
        raise InputError(
            inputs.codebook_dir,
            f"codebook sha256 {inputs.codebook_sha256[:12]} differs from the run's "
            f"({str(state.get('codebook_sha256'))[:12]}, {run_dir}); cannot resume",
        )
    warnings = []
    if state.get("dataset_info_sha256") != inputs.info_sha256:
        warnings.append("resumed on a dataset whose info.json differs from the run's")
    return warnings


@dataclass
class _Run:
    """What :func:`_setup` prepares and every epoch of one :func:`train` call shares."""

    cfg: TrainConfig
    run_dir: Path
    inputs: RunInputs
    dinfo: D.DistInfo
    device: torch.device
    folder: RunFolder
    train_ds: AnchorDataset
    val_ds: AnchorDataset
    model: AnchorVLA
    processor: Processor
    train_batches: SplitBatches
    val_batches: SplitBatches
    model_cfg: ModelConfig
    resume: bool
    config_format: str
    progress: bool | None
    history: list[dict[str, Any]]
    warnings: list[str]
    start_epoch: int = 0
    step: int = 0
    opt_state_stage: int | None = None  # the stage of the optimizer state a resume loads
    stage1_record: dict[str, str] | None = None
    best: dict[str, Any] | None = None
    inference: dict[str, Any] | None = None
    calibration: Any = None
    t_start: float = 0.0
    opt: torch.optim.AdamW | None = None
    opt_stage: int | None = None
    wrapped: torch.nn.Module | None = None  # the model, or DDP around it
    metrics_log: MetricsLog | None = None
    #: stage 2's cached context of the train and val rows (None: not built, or not cached)
    stage2_cache: tuple[Stage2Cache, Stage2Cache] | None = None
    stage2_cache_tried: bool = False


def train(
    dataset_dir: str | Path,
    codebook_dir: str | Path | None,
    run_dir: str | Path,
    cfg: TrainConfig,
    residuals: str | Path | None = None,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool | None = None,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
    config_format: str = "json",
    log: str | None = None,
) -> dict[str, Any]:
    """Train a run; returns the summary (also written to ``RUN/manifest.json``).

    Args:
        dataset_dir: a ``make-dataset`` folder (train and val splits).
        codebook_dir: the codebook the dataset was built with (None: the dataset's own copy,
            ``DATASET/codebook/``).
        run_dir: the run folder (``checkpoints/last``, ``tokenizer.json``, ``manifest.json``).
        cfg: optimisation parameters and ModelConfig overrides.
        residuals: a ``residual-stats`` folder (or its ``residuals.json``) for the flow scales.
        resume: continue from ``run_dir``'s last checkpoint (epochs already done are skipped).
        overwrite: replace an existing run folder.
        progress: a bar on a terminal, a line every few seconds elsewhere (None or True; False:
            nothing; :mod:`anchortools.progress`).
        on_epoch: called with each epoch's record (tests).
        config_format: ``json`` or ``toml``: the format of ``RUN/config.*``, the resolved
            settings (:mod:`anchortools.train.config_file`; a resumed run keeps its file's).
        log: None, or ``"tensorboard"``: the scalars of ``RUN/metrics.jsonl`` (step loss,
            epoch train and validation losses) also into ``RUN/tensorboard/``
            (:mod:`anchortools.train.metrics_log`).

    Raises:
        InputError: bad inputs, an existing run without ``overwrite``/``resume``, or a resume
            with another codebook.
        MissingPackage: ``log="tensorboard"`` without the ``tensorboard`` package (before
            anything is read or written).
    """
    if config_format not in CONFIG_FORMATS:
        raise ValueError(f"config_format must be one of {CONFIG_FORMATS}, got {config_format!r}")
    if log is not None:
        if log not in LOG_TARGETS:
            raise ValueError(f"log must be one of {LOG_TARGETS} or None, got {log!r}")
        require_tensorboard()
    run_dir = Path(run_dir).absolute()
    inputs = read_inputs(dataset_dir, codebook_dir, residuals)
    vision = _vision_of(cfg, run_dir, resume)
    if vision != "none":  # refused before anything is written
        inputs.image_shape(vision)
    dinfo, device = D.setup(cfg.device)
    folder: RunFolder | None = None
    run: _Run | None = None
    try:
        folder = RunFolder(run_dir, resume=resume, overwrite=overwrite, is_main=dinfo.is_main,
                           inputs=[inputs.dataset_dir, inputs.codebook_dir, inputs.residuals_path])
        run = _setup(folder, inputs, dinfo, device, run_dir, cfg, resume, config_format,
                     progress, log)
        for epoch in range(run.start_epoch, cfg.total_epochs):
            rec, t0 = _train_epoch(run, epoch)
            if dinfo.is_main:
                _save_epoch(run, epoch, rec, t0)
                if on_epoch is not None:
                    on_epoch(rec)
            D.barrier(dinfo)
        if dinfo.is_main and run.start_epoch >= cfg.total_epochs:
            run.warnings.append(f"nothing to do: the run already has {run.start_epoch} epochs")
            _write_run_manifest(run_dir, inputs, run.model_cfg, cfg, run.history, run.warnings,
                                complete=True, wall=0.0)
        return {
            "run": str(run_dir),
            "epochs": len(run.history),
            "step": run.step,
            "history": run.history,
            "model_config": run.model_cfg.to_dict(),
            "warnings": run.warnings,
            "world_size": dinfo.world_size,
        }
    except KeyboardInterrupt as err:
        if folder is not None:
            folder.close(err)
        left = folder.left() if folder is not None else None
        raise Interrupted(getattr(err, "signum", 2), left) from None
    except BaseException as err:
        if folder is not None:
            folder.close(err)
        raise
    finally:
        if run is not None and run.metrics_log is not None:
            run.metrics_log.close()
        if folder is not None:
            folder.close()
        D.cleanup(dinfo)


def _vision_of(cfg: TrainConfig, run_dir: Path, resume: bool) -> str:
    """The run's ``vision``: the resumed checkpoint's, else the configured one."""
    if resume:
        try:
            return str(read_state(run_dir)["model_config"].get("vision") or "none")
        except (InputError, AttributeError):  # the resume itself reports a bad run folder
            pass
    return str(cfg.model.get("vision") or "none")


def _setup(folder: RunFolder, inputs: RunInputs, dinfo: D.DistInfo, device: torch.device,
           run_dir: Path, cfg: TrainConfig, resume: bool, config_format: str,
           progress: bool | None, log: str | None = None) -> _Run:
    """Everything before the first epoch: the splits, the model configuration (fitted flow
    space, or the resumed run's), the tokenizer, the model (the seed's initialisation, then a
    resumed checkpoint or a ``stage1_from`` source), the processor, and for a new run the run
    folder's fixed files (anchors, codebook, config, tokenizer); the metrics log (``log``: also
    TensorBoard)."""
    from anchortools.model.config import ModelConfig

    warnings: list[str] = []
    history: list[dict[str, Any]] = []
    if not resume and cfg.total_epochs < 1:
        raise InputError(run_dir, "nothing to train: --stage1-epochs and --stage2-epochs "
                         "are both 0")
    folder.lock_now()
    vision = _vision_of(cfg, run_dir, resume)
    train_ds = AnchorDataset(inputs.dataset_dir, "train", images=vision != "none")
    val_ds = AnchorDataset(inputs.dataset_dir, "val", images=vision != "none")
    if len(train_ds) == 0:
        raise InputError(inputs.dataset_dir, "train split is empty")
    source = None
    vision_files: tuple[Any, Any] | None = None
    if resume:
        state = read_state(run_dir)
        warnings += _check_resume(state, inputs, run_dir)
        check_resume_flags(state, cfg, run_dir, world_size=dinfo.world_size)
        model_cfg = ModelConfig.from_dict(state["model_config"])
        history = list(state.get("history", []))
        tokenizer, lm = load_tokenizer_and_lm(run_dir, model_cfg)
        vision_files = load_vision(run_dir, model_cfg)
    else:
        state = None
        lm = None
        if cfg.stage1_from:
            source = read_stage1_source(cfg.stage1_from)
        shape = inputs.model_shape()
        if vision != "none":
            shape.update(inputs.image_shape(vision))
        try:
            model_cfg = ModelConfig(**{**cfg.model, **shape})
            if model_cfg.flow_scale is None:
                fitted = fit_flow_normalisation(
                    train_ds.data, inputs.anchors, model_cfg.flow,
                    model_cfg.flow_supervision, model_cfg.num_candidates,
                    model_cfg.flow_space, model_cfg.flow_variance)
                model_cfg = ModelConfig(**{**model_cfg.to_dict(), **fitted})
        except (TypeError, ValueError) as err:
            raise InputError(inputs.dataset_dir, f"bad model configuration: {err}") from None
        if source is not None:
            source.check(model_cfg.to_dict(), cfg.stage1_epochs, inputs.codebook_sha256,
                         inputs.info_sha256)
            tokenizer, lm = load_tokenizer_and_lm(source.run, model_cfg)
            vision_files = load_vision(source.run, model_cfg)
        else:
            if model_cfg.backbone == "hf":  # pretrained, from hf_path
                tokenizer, lm = load_tokenizer_and_lm(run_dir, model_cfg, from_run=False)
            else:
                texts = [str(t) for t in train_ds.data["prompt"]] + [
                    str(t) for t in train_ds.data["answer"]
                ]
                tokenizer = make_tokenizer(inputs, model_cfg, texts)
            vision_files = load_vision(run_dir, model_cfg, from_run=False)  # from vision_path
    torch.manual_seed(cfg.seed)
    model = build_model(model_cfg, inputs.anchors, tokenizer, lm, vision_files).to(device)
    processor = Processor(tokenizer, model_cfg)
    run = _Run(cfg=cfg, run_dir=run_dir, inputs=inputs, dinfo=dinfo, device=device,
               folder=folder, train_ds=train_ds, val_ds=val_ds, model=model,
               processor=processor,
               train_batches=SplitBatches(train_ds, processor.table(train_ds.data),
                                          agents=model_cfg.scene == "agents"),
               val_batches=SplitBatches(val_ds, processor.table(val_ds.data)),
               model_cfg=model_cfg, resume=resume,
               config_format=config_format, progress=progress, history=history,
               warnings=warnings,
               stage1_record=state.get("stage1_from") if state else None)
    if state is None and source is not None:  # stage 1 is the source's: start at stage 2
        run.stage1_record = source.load_into(model)
        run.start_epoch, run.step = cfg.stage1_epochs, source.steps()
        run.history = source.history()
    if state is not None:
        load_checkpoint(run_dir, model)
        run.start_epoch, run.step = int(state["epochs_done"]), int(state["step"])
        run.opt_state_stage = int(state["stage"])
    elif dinfo.is_main:
        _write_run_files(folder.start(), inputs, cfg, model, tokenizer, config_format)
    D.barrier(dinfo)
    run.t_start = time.perf_counter()
    if state is not None:
        run.best, run.inference = state.get("best"), state.get("inference")
        run.calibration = state.get("calibration")
    run.metrics_log = MetricsLog(lambda: folder.path, log=log if dinfo.is_main else None)
    return run


def _write_run_files(tmp: Path, inputs: RunInputs, cfg: TrainConfig, model: AnchorVLA,
                     tokenizer: Any, config_format: str) -> None:
    """A new run's fixed files in its temporary folder (there until the first checkpoint):
    anchors, ``codebook.json``, the settings file and the tokenizer (or the HF files)."""
    np.save(tmp / "anchors.npy", inputs.anchors)
    (tmp / "codebook.json").write_text(json.dumps({
        "format_version": FORMAT_VERSION, "kind": RUN_CODEBOOK_KIND,
        "anchors_npy_sha256": file_sha256(tmp / "anchors.npy"),
        "anchors_sha256": inputs.codebook_sha256,
        "frame": inputs.info.get("frame", "rep103"),
        "units": "m",
        "dt": inputs.dt,
        "labels": inputs.labels,
    }, indent=2) + "\n")
    write_config_file(tmp / f"config.{config_format}", cfg)
    if model.config.backbone != "hf":
        tokenizer.save(tmp / "tokenizer.json")
    else:  # the tokenizer with its added tokens and the LM's config: a portable run
        from anchortools.model.hf import save_hf_files

        save_hf_files(tmp / HF_DIR, model.backbone.lm, tokenizer)
    if model.config.vision == "hf":  # the tower's config and image processor, likewise
        from anchortools.model.vision import HFVision, save_hf_vision_files

        assert isinstance(model.vision, HFVision)  # what vision "hf" builds
        save_hf_vision_files(tmp / VISION_DIR, model.vision.tower, model.vision.processor)


def _enter_stage(run: _Run, stage: int, epoch: int) -> None:
    """A stage's start (or a resume inside it): for a fresh stage 2 the selected stage-1
    weights and the candidate temperature, then the stage's parameters, optimizer (a resumed
    one's state) and the module the steps call."""
    cfg, model, dinfo = run.cfg, run.model, run.dinfo
    if stage == 2 and run.opt_state_stage != 2:  # entering stage 2 afresh
        if dinfo.enabled and epoch > 0:  # only rank 0 tracks it: read what it saved
            run.best = read_state(run.folder.path).get("best")
        best = run.best
        if (cfg.select == "best" and best is not None and best["stage"] == 1
                and best["epoch"] != epoch):
            load_checkpoint(run.folder.path, model, name="best")
        if cfg.calibrate_candidates and run.model_cfg.decision != "none":
            run.calibration = calibrate_candidate_temperature(
                model, run.train_ds, run.val_ds, cfg.batch_size, run.device,
                processor=run.processor)
            run.model_cfg.candidate_temperature = float(run.calibration["temperature"])
    params = _stage_params(model, stage)
    if not params:
        raise InputError(run.run_dir, f"the model has no stage-{stage} parameters")
    run.opt = _optimizer(params, cfg, stage)
    run.opt_stage = stage
    if run.opt_state_stage == stage:  # resumed inside this stage
        load_checkpoint(run.run_dir, model, run.opt, map_location=run.device)
        run.opt_state_stage = None
    wrapped: torch.nn.Module = model  # its forward(batch, stage) is the stage's loss
    if dinfo.enabled:
        wrapped = torch.nn.parallel.DistributedDataParallel(
            model,
            device_ids=[run.device.index] if run.device.type == "cuda" else None,
            find_unused_parameters=True,
        )
    run.wrapped = wrapped


def _train_epoch(run: _Run, epoch: int) -> tuple[dict[str, Any], float]:
    """One epoch of steps (the stage entered first where it changes): its record without the
    validation loss, and when it began (``time.perf_counter``)."""
    cfg, dinfo, device = run.cfg, run.dinfo, run.device
    stage = cfg.stage_of(epoch)
    if run.opt_stage != stage:
        _enter_stage(run, stage, epoch)
    opt, wrapped, metrics_log = run.opt, run.wrapped, run.metrics_log
    assert opt is not None and wrapped is not None and metrics_log is not None
    seed = epoch_seed(cfg.seed, epoch)
    gen = torch.Generator().manual_seed(seed)
    loader: Iterable[dict[str, Any]]
    if dinfo.enabled:
        sampler: DistributedSampler[int] = DistributedSampler(
            run.train_ds, num_replicas=dinfo.world_size, rank=dinfo.rank, shuffle=True,
            seed=seed,
        )
        loader = DataLoader(run.train_ds, batch_size=cfg.batch_size, sampler=sampler)
        per_epoch = len(sampler) // cfg.batch_size + bool(len(sampler) % cfg.batch_size)
    else:  # the split tokenised once, batches gathered in (optional) length buckets
        order = run.train_batches.epoch(cfg.batch_size, gen, cfg.length_buckets)
        loader, per_epoch = run.train_batches.iterate(order), len(order)
    torch.manual_seed(seed + dinfo.rank)
    stage_first = 0 if stage == 1 else cfg.stage1_epochs
    stage_epochs = cfg.stage1_epochs if stage == 1 else cfg.stage2_epochs
    base_lr = cfg.lr if stage == 1 or cfg.stage2_lr is None else cfg.stage2_lr
    run.model.train()
    t0 = time.perf_counter()
    rows_iter = None
    if stage == 2 and not dinfo.enabled:
        _build_stage2_cache(run)
        if run.stage2_cache is not None:
            rows_iter = iter(order)
    tot, n = 0.0, 0
    logs_sum: dict[str, float] = {}
    bar = progress_bar(loader, total=per_epoch,
                       desc=f"stage {stage} epoch {epoch + 1}/{cfg.total_epochs}",
                       unit="steps", enabled=run.progress if dinfo.is_main else False)
    for i_batch, batch in enumerate(bar):
        factor = cfg.lr_factor((epoch - stage_first) * per_epoch + i_batch,
                               stage_epochs * per_epoch)
        for group in opt.param_groups:
            group["lr"] = base_lr * factor
        b = move_batch(_processed(run.processor, batch), device)
        if rows_iter is not None and run.stage2_cache is not None:
            loss, logs = wrapped(b, stage, context=run.stage2_cache[0].context(next(rows_iter)))
        else:
            loss, logs = wrapped(b, stage)
        if not torch.isfinite(loss):
            raise RuntimeError(f"non-finite stage-{stage} loss at step {run.step}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(
                [p for g in opt.param_groups for p in g["params"]], cfg.grad_clip,
                foreach=True,
            )
        opt.step()
        run.step += 1
        bs = len(batch["anchor_id"])
        loss_value = float(loss.detach())  # one device sync per step
        tot += loss_value * bs
        n += bs
        for k, v in logs.items():
            logs_sum[k] = logs_sum.get(k, 0.0) + float(v) * bs
        bar.set_postfix(loss=f"{loss_value:.4f}")
        if dinfo.is_main and run.step % cfg.log_every == 0:
            metrics_log.write("step", {"step": run.step, "epoch": epoch + 1,
                                       "stage": stage, "loss": loss_value,
                                       "lr": base_lr * factor, **logs})
    bar.close()
    return {
        "epoch": epoch + 1,
        "stage": stage,
        "step": run.step,
        "train_loss": tot / n if n else math.nan,
        "train_logs": {k: v / n for k, v in logs_sum.items()} if n else {},
        "wall_s": time.perf_counter() - t0,
        "config": epoch_config(cfg, stage, device, dinfo.world_size),
    }, t0


def _build_stage2_cache(run: _Run) -> None:
    """Once per :func:`train` call, at its first stage-2 epoch (after the stage's weights are
    in place): the train and val rows' stage-2 context, where caching it is exact and within
    ``stage2_cache_mb`` (a warning in the run's manifest otherwise)."""
    if run.stage2_cache_tried:
        return
    run.stage2_cache_tried = True
    limit = float(run.cfg.stage2_cache_mb)
    if limit <= 0:
        return
    model = run.model
    problem = cache_problem(model)
    if problem is not None:
        run.warnings.append(f"stage 2 context not cached: {problem}")
        return
    need = estimate_mb(model, [run.train_batches, run.val_batches])
    if need > limit:
        run.warnings.append(f"stage 2 context not cached: it needs up to {need:.0f} MiB, "
                            f"over stage2_cache_mb {limit:g}")
        return
    was = model.training
    model.train()  # as the steps run it (the frozen parts draw nothing random either way)
    train_cache = Stage2Cache(model, run.train_batches, run.cfg.batch_size, run.device)
    model.eval()  # as the validation runs it
    val_cache = Stage2Cache(model, run.val_batches, run.cfg.batch_size, run.device)
    model.train(was)
    run.stage2_cache = (train_cache, val_cache)


def _save_epoch(run: _Run, epoch: int, rec: dict[str, Any], t0: float) -> None:
    """Rank 0 after an epoch: the validation loss into the record, the metrics line, the
    checkpoints (``last``, and ``best`` when it improved), after the last epoch the tuned
    inference settings, the manifest."""
    cfg, model, model_cfg, folder = run.cfg, run.model, run.model_cfg, run.folder
    opt, metrics_log = run.opt, run.metrics_log
    assert opt is not None and metrics_log is not None
    stage = int(rec["stage"])
    val = run.val_batches
    order = val.sequential(cfg.batch_size)
    contexts = None
    if stage == 2 and run.stage2_cache is not None:
        contexts = (run.stage2_cache[1].context(rows) for rows in order)
    rec["val_loss"] = _validate(model, run.processor, val.iterate(order), stage, run.device,
                                contexts)
    rec["wall_s"] = time.perf_counter() - t0
    rec["lr_last"] = float(opt.param_groups[0]["lr"])
    if stage == 2 and run.calibration is not None:
        rec["candidate_temperature"] = model_cfg.candidate_temperature
    run.history.append(rec)
    metrics_log.write("epoch", {k: v for k, v in rec.items() if k != "config"})
    best = run.best
    improved = rec["val_loss"] is not None and (
        best is None or best["stage"] != stage or rec["val_loss"] < best["val_loss"])
    if cfg.select == "best" and improved:
        run.best = best = {"stage": stage, "epoch": epoch + 1, "val_loss": rec["val_loss"]}
    new_state = {
        "model_config": model_cfg.to_dict(),
        "train_config": cfg.to_dict(),
        "stage": stage,
        "epochs_done": epoch + 1,
        "step": run.step,
        "codebook_sha256": run.inputs.codebook_sha256,
        "dataset_info_sha256": run.inputs.info_sha256,
        "seeds": {"seed": cfg.seed, "epoch_seed": epoch_seed(cfg.seed, epoch),
                  "rule": "seed*100003 + epoch*7919 + 17 (+ rank for draws)"},
        "history": run.history,
        "best": best,
        "calibration": run.calibration,
        "inference": run.inference,
        "world_size": run.dinfo.world_size,
        "stage1_from": run.stage1_record,
    }
    save_checkpoint(folder.path, model, opt, new_state)
    if cfg.select == "best" and improved:
        save_checkpoint(folder.path, model, None, {**new_state, "selected": best},
                        name="best")
    if epoch + 1 == cfg.total_epochs and cfg.tune_inference and stage == 2:
        run.inference = _tune_inference(folder.path, model, run.processor, model_cfg, cfg,
                                        best, epoch, run.val_ds, run.device)
    if run.resume:  # the resumed settings (epoch counts may have grown), with the
        # epoch's checkpoint: a resume refused before it leaves the run as it was
        saved = config_path(folder.path)
        write_config_file(saved or folder.path / f"config.{run.config_format}", cfg)
    _write_run_manifest(folder.path, run.inputs, model_cfg, cfg, run.history, run.warnings,
                        complete=epoch + 1 == cfg.total_epochs,
                        wall=time.perf_counter() - run.t_start,
                        world_size=run.dinfo.world_size, selected=best,
                        calibration=run.calibration, inference=run.inference)
    folder.checkpointed(epoch + 1, cfg.total_epochs)


def _tune_inference(run_dir: Path, model: Any, processor: Processor, model_cfg: Any,
                    cfg: TrainConfig,
                    best: dict[str, Any] | None, epoch: int, val_ds: Any,
                    device: torch.device) -> dict[str, Any] | None:
    """After the last epoch: choose the inference settings on the validation split with the
    weights eval will read (the selected epoch's), and write them into the config of both
    checkpoints (their weights stay as they are)."""
    if cfg.select == "best" and best is not None and best["epoch"] != epoch + 1:
        load_checkpoint(run_dir, model, name="best")
    keep = {k: cfg.model[k] for k in ("noise_scale", "selection") if cfg.model.get(k) is not None}
    result = tune_inference(model, val_ds, cfg.batch_size, device, keep=keep,
                            processor=processor)
    if result is None:
        return None
    for name in ("last", "best"):
        if (run_dir / "checkpoints" / name / "state.json").is_file():
            update_state(run_dir, name, model_config=model_cfg.to_dict(), inference=result)
    return result


def _write_run_manifest(
    run_dir: Path,
    inputs: RunInputs,
    model_cfg: Any,
    cfg: TrainConfig,
    history: list[dict[str, Any]],
    warnings: list[str],
    complete: bool,
    wall: float,
    world_size: int = 1,
    selected: dict[str, Any] | None = None,
    calibration: dict[str, Any] | None = None,
    inference: dict[str, Any] | None = None,
) -> None:
    write_manifest(
        run_dir,
        "run",
        parameters={"train": cfg.to_dict(), "model": model_cfg.to_dict(),
                    "world_size": world_size},
        inputs=inputs.hashes(),
        complete=complete,
        counts={"epochs": len(history), "steps": history[-1]["step"] if history else 0},
        epochs=history,
        selected=selected,
        calibration=calibration,
        inference=inference,
        wall_s={"this_invocation": wall, "epochs_total": sum(h["wall_s"] for h in history)},
        warnings=warnings,
    )

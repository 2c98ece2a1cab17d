"""``anchortools train``: two-stage AnchorVLA training (stage 1 DAAR, stage 2 DARF)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import typer

from anchortools.cli.common import emit, fail, guarded


def train_cmd(
    dataset: Path = typer.Argument(..., help="Dataset folder (make-dataset's output)."),
    codebook: Path | None = typer.Option(None, "--codebook", help="Codebook folder the dataset "
                                         "used (default: the copy the dataset carries)."),
    output: Path = typer.Option(..., "-o", "--output", help="Run folder to write."),
    config: Path | None = typer.Option(
        None, "--config", help="Settings file (TOML or JSON: TrainConfig keys, ModelConfig "
        "keys under [model]); flags win over it. Every run saves its resolved settings as "
        "RUN/config.toml or RUN/config.json, which repeats it."),
    residuals: Path | None = typer.Option(
        None, "--residuals", help="residual-stats folder (flow scales); default scales 1."),
    decision: str = typer.Option(None, "--decision", help="DAAR head: ar (default) | query | "
                                 "none."),
    flow: str = typer.Option(None, "--flow", help="DARF: residual (default) | full | "
                             "deterministic."),
    backbone: str = typer.Option(None, "--backbone", help="small (default) | hf."),
    hf_path: Path | None = typer.Option(None, "--hf-path", help="Local Hugging Face model."),
    hidden: int = typer.Option(None, "--hidden", help="Width of the small backbone and DARF "
                               "(default 128)."),
    stage1_epochs: int = typer.Option(None, "--stage1-epochs", help="Epochs of stage 1 (DAAR; "
                                      "default 15, the paper)."),
    stage2_epochs: int = typer.Option(None, "--stage2-epochs", help="Epochs of stage 2 (DARF; "
                                      "default 15, the paper)."),
    batch_size: int = typer.Option(None, "--batch-size", help="Rows per batch (per process; "
                                   "default 32)."),
    lr: float = typer.Option(None, "--lr", help="AdamW learning rate (default 1e-3)."),
    seed: int = typer.Option(None, "--seed", help="Seed of initialisation, data order and noise "
                             "(default 0)."),
    reason_first: bool = typer.Option(
        None, "--reason-first/--no-reason-first",
        help="The answer text (commentary, reasoning) before the decision, generated at "
             "inference (the paper; default); --no-reason-first: the no-reasoning variant."),
    schedule: str = typer.Option(None, "--schedule", help="Learning rate per stage: cosine "
                                 "(warm-up + decay; default) | constant."),
    select: str = typer.Option(None, "--select", help="Epoch eval reads: best (lowest val "
                               "loss per stage; default) | last."),
    selection: str = typer.Option(None, "--selection", help="Final candidate: confidence (the "
                                  "paper; default) | joint (confidence x decision)."),
    flow_supervision: str = typer.Option(None, "--flow-supervision", help="Flow loss on the "
                                         "matched anchor (the paper) | topm (every top-M "
                                         "candidate's residual; default)."),
    flow_space: str = typer.Option(None, "--flow-space", help="The flow's unit space: "
                                   "principal (the target's principal shapes; default) | "
                                   "coordinate (each waypoint coordinate scaled alone)."),
    noise_scale: float = typer.Option(None, "--noise-scale", help="Flow start z0 = noise_scale "
                                      "* eps at inference (default 1, the paper)."),
    device: str = typer.Option(None, "--device", help="cpu (default) | cuda."),
    stage1_from: Path | None = typer.Option(
        None, "--stage1-from", help="Start at stage 2 from this run's backbone and decision "
        "(same dataset, codebook and stage-1 settings; e.g. the flow variants)."),
    resume: bool = typer.Option(False, "--resume", help="Continue from the run's checkpoint: "
                                "flags not given keep the run's values; a flag that changes "
                                "the model or the data order is an error; epoch counts may "
                                "grow."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing run."),
    log: str | None = typer.Option(
        None, "--log", help="Also log to: tensorboard (the step loss and each epoch's train and "
        "val loss of RUN/metrics.jsonl as scalars in RUN/tensorboard/; needs the tensorboard "
        "package)."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable summary on stdout."),
) -> None:
    """Train AnchorVLA in two stages: stage 1 the backbone and the decision head (soft-target
    CE + LM loss), stage 2 the DARF decoder on the frozen backbone. Writes
    RUN/checkpoints/last (weights, optimizer, state), RUN/tokenizer.json and RUN/manifest.json;
    --resume continues an interrupted run. Multi-GPU: launch with torchrun.

    Example:

        anchortools train out/dataset -o out/run --stage1-epochs 2 --stage2-epochs 2

        anchortools train out/dataset -o out/run2 --config out/run/config.json --seed 1

        torchrun --nproc_per_node 4 "$(which anchortools)" train out/dataset \\
            -o out/run --device cuda
    """
    from anchortools.train.config import TrainConfig
    from anchortools.train.loop import train
    from anchortools.train.metrics_log import LOG_TARGETS, MissingPackage, require_tensorboard

    if log is not None:  # before any input is read
        if log not in LOG_TARGETS:
            raise fail(f"--log must be one of: {', '.join(LOG_TARGETS)} (got {log!r})")
        try:
            require_tensorboard()
        except MissingPackage as err:
            raise fail(str(err)) from None

    model: dict[str, Any] = {
        "decision": decision, "flow": flow, "backbone": backbone, "hidden": hidden,
        "hf_path": str(hf_path) if hf_path else None, "reason_first": reason_first,
        "selection": selection, "flow_supervision": flow_supervision,
        "flow_space": flow_space, "noise_scale": noise_scale}
    given: dict[str, Any] = {
        "stage1_epochs": stage1_epochs, "stage2_epochs": stage2_epochs,
        "batch_size": batch_size, "lr": lr, "seed": seed, "device": device,
        "schedule": schedule, "select": select,
        "stage1_from": str(stage1_from.absolute()) if stage1_from else None}
    fmt = "json"
    if config is not None:
        from anchortools.train.config_file import config_format, read_config_file

        from_file = guarded(lambda: read_config_file(config))
        fmt = config_format(config)
        model = {**from_file.pop("model"), **{k: v for k, v in model.items() if v is not None}}
        given = {**from_file, **{k: v for k, v in given.items() if v is not None}}
    if resume:
        from anchortools.train.run_dir import resume_config

        cfg = guarded(lambda: resume_config(output, given, model))
    else:
        defaults = {"decision": "ar", "flow": "residual", "backbone": "small", "hidden": 128}
        model = {**defaults, "hf_path": None, **{k: v for k, v in model.items() if v is not None}}
        try:
            cfg = TrainConfig(**{k: v for k, v in given.items() if v is not None}, model=model)
        except (TypeError, ValueError) as err:
            raise fail(f"{config}: {err}" if config is not None else str(err)) from None
    try:
        summary = guarded(lambda: train(dataset, codebook, output, cfg, residuals=residuals,
                                        resume=resume, overwrite=overwrite, config_format=fmt,
                                        log=log))
    except typer.Exit:
        raise
    except RuntimeError as err:  # e.g. --device cuda without CUDA, a non-finite loss
        raise fail(str(err), code=1) from None
    last = summary["history"][-1] if summary["history"] else {}
    human = (
        f"run: {summary['epochs']} epochs, {summary['step']} steps -> {summary['run']}\n"
        f"last epoch: stage {last.get('stage')} "
        f"train loss {last.get('train_loss', float('nan')):.4f} val loss {last.get('val_loss')}"
    )
    if _rank() == 0:  # under torchrun every process returns the summary: one prints it
        emit(summary, as_json, human)


def _rank() -> int:
    try:
        return int(os.environ.get("RANK", "0") or 0)
    except ValueError:
        return 0


def register(app: typer.Typer) -> None:
    """Add ``train`` to the root app."""
    app.command("train")(train_cmd)

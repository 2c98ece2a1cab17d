"""``anchortools train``: two-stage AnchorVLA training (stage 1 DAAR, stage 2 DARF)."""

from __future__ import annotations

import os
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from anchortools.cli.common import AsJson, Overwrite, choices, emit, fail, guarded
from anchortools.defaults import (
    BACKBONES,
    DECISIONS,
    DEFAULT_BACKBONE,
    DEFAULT_DECISION,
    DEFAULT_FLOW,
    DEFAULT_FLOW_SPACE,
    DEFAULT_FLOW_SUPERVISION,
    DEFAULT_HIDDEN,
    DEFAULT_NOISE_SCALE,
    DEFAULT_SCENE,
    DEFAULT_SELECTION,
    DEFAULT_VISION,
    FLOW_SPACES,
    FLOW_SUPERVISIONS,
    FLOWS,
    LOG_TARGETS,
    SCENES,
    SELECTIONS,
    VISIONS,
)
from anchortools.train.config import DEVICES, SCHEDULES, SELECTS, TrainConfig

if TYPE_CHECKING:
    class Decision(str, Enum): ...

    class Flow(str, Enum): ...

    class Backbone(str, Enum): ...

    class Schedule(str, Enum): ...

    class Select(str, Enum): ...

    class Selection(str, Enum): ...

    class FlowSupervision(str, Enum): ...

    class FlowSpace(str, Enum): ...

    class Device(str, Enum): ...
    class LogTarget(str, Enum): ...

    class Vision(str, Enum): ...

    class Scene(str, Enum): ...
else:
    Decision = choices("Decision", DECISIONS)
    Flow = choices("Flow", FLOWS)
    Backbone = choices("Backbone", BACKBONES)
    Schedule = choices("Schedule", SCHEDULES)
    Select = choices("Select", SELECTS)
    Selection = choices("Selection", SELECTIONS)
    FlowSupervision = choices("FlowSupervision", FLOW_SUPERVISIONS)
    FlowSpace = choices("FlowSpace", FLOW_SPACES)
    Device = choices("Device", DEVICES)
    LogTarget = choices("LogTarget", LOG_TARGETS)
    Vision = choices("Vision", VISIONS)
    Scene = choices("Scene", SCENES)

_T = TrainConfig  # the defaults of the flags below are TrainConfig's and ModelConfig's


def train_cmd(
    dataset: Annotated[Path, typer.Argument(help="Dataset folder (make-dataset's output).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Run folder to write.")],
    codebook: Annotated[
        Path | None,
        typer.Option(help="Codebook folder the dataset used (default: the copy the dataset "
                          "carries)."),
    ] = None,
    config: Annotated[
        Path | None,
        typer.Option(help="Settings file (TOML or JSON: TrainConfig keys, ModelConfig keys "
                          "under [model]); flags win over it. Every run saves its resolved "
                          "settings as RUN/config.toml or RUN/config.json, which repeats it."),
    ] = None,
    residuals: Annotated[
        Path | None,
        typer.Option(help="residual-stats folder (flow scales); default: the scales the "
                          "dataset carries (make-dataset --residuals), else 1."),
    ] = None,
    decision: Annotated[
        Decision | None, typer.Option(help=f"DAAR head (default {DEFAULT_DECISION}).")
    ] = None,
    flow: Annotated[
        Flow | None, typer.Option(help=f"DARF's formulation (default {DEFAULT_FLOW}).")
    ] = None,
    backbone: Annotated[
        Backbone | None, typer.Option(help=f"Backbone (default {DEFAULT_BACKBONE}).")
    ] = None,
    hf_path: Annotated[
        Path | None, typer.Option(help="Local Hugging Face model (--backbone hf).")
    ] = None,
    hidden: Annotated[
        int | None,
        typer.Option(help=f"Width of the small backbone and DARF (default {DEFAULT_HIDDEN})."),
    ] = None,
    vision: Annotated[
        Vision | None,
        typer.Option(help=f"What reads the camera frames (a dataset made with --images): none, "
                          f"patch (a small conv stem, trains on a CPU) or hf (the vision tower "
                          f"of --vision-path); default {DEFAULT_VISION}."),
    ] = None,
    vision_path: Annotated[
        Path | None,
        typer.Option(help="Local Hugging Face vision model folder (--vision hf): SigLIP, "
                          "CLIP, ... with its image processor."),
    ] = None,
    scene: Annotated[
        Scene | None,
        typer.Option(help=f"The agent-list scene tokens: agents (kept) or none (dropped: the "
                          f"camera only with --vision); default {DEFAULT_SCENE}."),
    ] = None,
    stage1_epochs: Annotated[
        int | None,
        typer.Option(help=f"Epochs of stage 1 (DAAR; default {_T.stage1_epochs}, the paper)."),
    ] = None,
    stage2_epochs: Annotated[
        int | None,
        typer.Option(help=f"Epochs of stage 2 (DARF; default {_T.stage2_epochs}, the paper)."),
    ] = None,
    batch_size: Annotated[
        int | None,
        typer.Option(help=f"Rows per batch (per process; default {_T.batch_size})."),
    ] = None,
    length_buckets: Annotated[
        int | None,
        typer.Option(help=f"Batches per length-sorted chunk of each epoch's shuffled rows "
                          f"(little padding; default {_T.length_buckets}); 0: plain shuffled "
                          "batches.", min=0),
    ] = None,
    stage2_cache_mb: Annotated[
        float | None,
        typer.Option("--stage2-cache-mb",
                     help=f"Memory (MB) for stage 2's cache of the frozen parts' context per "
                          f"row (default {_T.stage2_cache_mb:g}; exact, refused where it would "
                          "not be); 0: recompute it every step.", min=0),
    ] = None,
    lr: Annotated[
        float | None, typer.Option(help=f"AdamW learning rate (default {_T.lr:g}).")
    ] = None,
    seed: Annotated[
        int | None,
        typer.Option(help=f"Seed of initialisation, data order and noise (default {_T.seed})."),
    ] = None,
    reason_first: Annotated[
        bool | None,
        typer.Option("--reason-first/--no-reason-first",
                     help="The answer text (commentary, reasoning) before the decision, "
                          "generated at inference (the paper; default); --no-reason-first: "
                          "the no-reasoning variant."),
    ] = None,
    schedule: Annotated[
        Schedule | None,
        typer.Option(help=f"Learning rate per stage: cosine (warm-up + decay) or constant "
                          f"(default {_T.schedule})."),
    ] = None,
    select: Annotated[
        Select | None,
        typer.Option(help=f"Epoch eval reads: best (lowest val loss per stage) or last "
                          f"(default {_T.select})."),
    ] = None,
    selection: Annotated[
        Selection | None,
        typer.Option(help=f"Final candidate: confidence (the paper) or joint (confidence x "
                          f"decision; default {DEFAULT_SELECTION})."),
    ] = None,
    flow_supervision: Annotated[
        FlowSupervision | None,
        typer.Option(help=f"Flow loss on the matched anchor (the paper) or topm (every top-M "
                          f"candidate's residual); default {DEFAULT_FLOW_SUPERVISION}."),
    ] = None,
    flow_space: Annotated[
        FlowSpace | None,
        typer.Option(help=f"The flow's unit space: principal (the target's principal shapes) "
                          f"or coordinate (each waypoint coordinate scaled alone); default "
                          f"{DEFAULT_FLOW_SPACE}."),
    ] = None,
    noise_scale: Annotated[
        float | None,
        typer.Option(help=f"Flow start z0 = noise_scale * eps at inference (default "
                          f"{DEFAULT_NOISE_SCALE:g}, the paper)."),
    ] = None,
    candidate_sample: Annotated[
        int | None,
        typer.Option(min=0, help="Stage 2 trains DARF on this many candidates per row (the "
                                 "half nearest the row's trajectory, the rest drawn; the "
                                 "confidence CE corrected for the sampling) where a row has "
                                 "more: a "
                                 "cheaper stage 2 for --decision none, whose rows carry all K. "
                                 "0 (default): every candidate."),
    ] = None,
    device: Annotated[
        Device | None, typer.Option(help=f"Where training runs (default {_T.device}).")
    ] = None,
    stage1_from: Annotated[
        Path | None,
        typer.Option(help="Start at stage 2 from this run's backbone and decision (same "
                          "dataset, codebook and stage-1 settings; e.g. the flow variants)."),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option("--resume", help="Continue from the run's checkpoint: flags not given keep "
                                      "the run's values; a flag that changes the model or the "
                                      "data order is an error; epoch counts may grow."),
    ] = False,
    overwrite: Overwrite = False,
    log: Annotated[
        LogTarget | None,
        typer.Option(help="Also log to: tensorboard (the step loss and each epoch's train and "
                          "val loss of RUN/metrics.jsonl as scalars in RUN/tensorboard/; needs "
                          "the tensorboard package)."),
    ] = None,
    as_json: AsJson = False,
) -> None:
    """Train AnchorVLA in two stages: stage 1 the backbone and the decision head (soft-target
    CE + LM loss), stage 2 the DARF decoder on the frozen backbone. Writes
    RUN/checkpoints/last (weights, optimizer, state), RUN/tokenizer.json and RUN/manifest.json;
    --resume continues an interrupted run. Multi-GPU: launch with torchrun.

    Example:

    \b
        anchortools train out/dataset -o out/run --stage1-epochs 2 --stage2-epochs 2
        anchortools train out/dataset -o out/run2 --config out/run/config.json --seed 1
        anchortools train out/dataset-img -o out/run-cam --vision patch --scene none
        torchrun --nproc_per_node 4 "$(which anchortools)" train out/dataset \\
            -o out/run --device cuda
    """
    from anchortools.train.loop import train
    from anchortools.train.metrics_log import MissingPackage, require_tensorboard

    if log is not None:  # before any input is read
        try:
            require_tensorboard()
        except MissingPackage as err:
            raise fail(str(err), as_json=as_json) from None

    def value(choice: Enum | None) -> str | None:
        return None if choice is None else str(choice.value)

    model: dict[str, Any] = {
        "decision": value(decision), "flow": value(flow), "backbone": value(backbone),
        "hidden": hidden, "hf_path": str(hf_path) if hf_path else None,
        "reason_first": reason_first, "selection": value(selection),
        "flow_supervision": value(flow_supervision), "flow_space": value(flow_space),
        "noise_scale": noise_scale, "candidate_sample": candidate_sample,
        "vision": value(vision),
        "vision_path": str(vision_path.absolute()) if vision_path else None,
        "scene": value(scene)}
    given: dict[str, Any] = {
        "stage1_epochs": stage1_epochs, "stage2_epochs": stage2_epochs,
        "batch_size": batch_size, "length_buckets": length_buckets,
        "stage2_cache_mb": stage2_cache_mb, "lr": lr, "seed": seed,
        "device": value(device),
        "schedule": value(schedule), "select": value(select),
        "stage1_from": str(stage1_from.absolute()) if stage1_from else None}
    fmt = "json"
    if config is not None:
        from anchortools.train.config_file import config_format, read_config_file

        from_file = guarded(lambda: read_config_file(config), as_json=as_json)
        fmt = config_format(config)
        model = {**from_file.pop("model"), **{k: v for k, v in model.items() if v is not None}}
        given = {**from_file, **{k: v for k, v in given.items() if v is not None}}
    if resume:
        from anchortools.train.run_dir import resume_config

        cfg = guarded(lambda: resume_config(output, given, model), as_json=as_json)
    else:
        defaults = {"decision": DEFAULT_DECISION, "flow": DEFAULT_FLOW,
                    "backbone": DEFAULT_BACKBONE, "hidden": DEFAULT_HIDDEN}
        model = {**defaults, "hf_path": None, **{k: v for k, v in model.items() if v is not None}}
        try:
            cfg = TrainConfig(**{k: v for k, v in given.items() if v is not None}, model=model)
        except (TypeError, ValueError) as err:
            raise fail(f"{config}: {err}" if config is not None else str(err),
                       as_json=as_json) from None
    try:
        summary = guarded(lambda: train(dataset, codebook, output, cfg, residuals=residuals,
                                        resume=resume, overwrite=overwrite, config_format=fmt,
                                        log=value(log)),
                          as_json=as_json)
    except typer.Exit:
        raise
    except RuntimeError as err:  # e.g. --device cuda without CUDA, a non-finite loss
        raise fail(str(err), code=1, as_json=as_json) from None
    last = summary["history"][-1] if summary["history"] else {}
    human = (
        f"run: {summary['epochs']} epochs, {summary['step']} steps -> {summary['run']}\n"
        f"last epoch: stage {last.get('stage')} "
        f"train loss {last.get('train_loss', float('nan')):.4f} val loss {last.get('val_loss')}"
    )
    if _rank() == 0:  # under torchrun every process returns the summary: one prints it
        emit(summary, as_json, human, output=output)


def _rank() -> int:
    try:
        return int(os.environ.get("RANK", "0") or 0)
    except ValueError:
        return 0


def register(app: typer.Typer) -> None:
    """Add ``train`` to the root app."""
    app.command("train")(train_cmd)

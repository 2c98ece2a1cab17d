"""``anchortools make-dataset``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from anchortools.cli.common import Overwrite, choices, emit, guarded
from anchortools.defaults import (
    AUGMENTATIONS,
    DEFAULT_FRAME,
    DEFAULT_GAMMA,
    DEFAULT_MAX_AGENTS,
    DEFAULT_SHIFT_FRACTION,
    DEFAULT_SHIFT_MAX_DEG,
    DEFAULT_SHIFT_MAX_M,
    DEFAULT_SPEED_LIMIT_KMH,
    DEFAULT_TOP_N,
    EXPORT_FRAMES,
)
from anchortools.errors import InputError

if TYPE_CHECKING:
    from anchortools.dataset.augment import ShiftConfig

    class Frame(str, Enum): ...
    class Augment(str, Enum): ...
else:
    Frame = choices("Frame", EXPORT_FRAMES)
    Augment = choices("Augment", AUGMENTATIONS)


def _shift_config(fraction: float, max_m: float, max_deg: float) -> ShiftConfig:
    from anchortools.dataset.augment import ShiftConfig

    try:
        return ShiftConfig(fraction=fraction, max_lateral_m=max_m, max_yaw_deg=max_deg)
    except ValueError as err:
        raise InputError("--augment shift", str(err)) from None


def make_dataset_cmd(
    samples: Annotated[Path, typer.Argument(help="Sample store (normalize's output).")],
    codebook: Annotated[Path, typer.Option("--codebook", help="Codebook folder (build-codebook).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Dataset folder to write.")],
    logs: Annotated[
        Path | None, typer.Option("--logs", help="Log store (ingest) for agents and camera frames.")
    ] = None,
    mix: Annotated[
        str | None,
        typer.Option(
            help="Kind weights, e.g. 'driving=1,commentary=1,vqa=1,dream=3' (SimLingo's "
            "default: driving data 0.5 split a third each, dream 0.5)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of every per-row choice.")] = 0,
    max_agents: Annotated[
        int, typer.Option(min=0, help="Nearest agents kept per row.")
    ] = DEFAULT_MAX_AGENTS,
    top_n: Annotated[
        int, typer.Option(min=1, help="Anchors sharing the soft target.")
    ] = DEFAULT_TOP_N,
    gamma: Annotated[float, typer.Option(help="Soft-target temperature, metres.")] = DEFAULT_GAMMA,
    speed_limit: Annotated[
        float, typer.Option(help="A dream faster than this (km/h) is unsafe.")
    ] = DEFAULT_SPEED_LIMIT_KMH,
    frame: Annotated[
        Frame, typer.Option(help="Export frame: rep103 (x forward, y left) or carla (y right).")
    ] = Frame(DEFAULT_FRAME),
    augment: Annotated[
        Augment | None,
        typer.Option(
            help="shift: add recovery rows to the train split (SimLingo's shift "
            "augmentation: the ego moved sideways and turned, its label steering back onto the "
            "expert's path)."
        ),
    ] = None,
    shift_fraction: Annotated[
        float, typer.Option(min=0.0, max=1.0, help="Share of moving train samples shifted.")
    ] = DEFAULT_SHIFT_FRACTION,
    shift_max_m: Annotated[
        float, typer.Option(min=0.0, help="Largest lateral shift, metres.")
    ] = DEFAULT_SHIFT_MAX_M,
    shift_max_deg: Annotated[
        float, typer.Option(min=0.0, help="Largest rotation, degrees.")
    ] = DEFAULT_SHIFT_MAX_DEG,
    overwrite: Overwrite = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print info.json as JSON.")] = False,
) -> None:
    """Build SimLingo-style training rows (driving, commentary, VQA, dream) with anchor targets,
    from a sample store and a codebook (and optionally the log store's agents and camera
    frames). Rows go to the split the sample store gives their log (normalize --split); each
    row's nav_source says whether its target points and command came from a route or from the
    driven path.

    Example:

    \b
        anchortools make-dataset out/samples --codebook out/codebook --logs out/logs -o out/dataset
        anchortools make-dataset out/samples --codebook out/cb -o out/ds --mix driving=1,dream=1
        anchortools make-dataset out/samples --codebook out/cb -o out/ds --augment shift
    """
    from anchortools.dataset.build import make_dataset

    shift = None
    if augment is not None:
        shift = guarded(lambda: _shift_config(shift_fraction, shift_max_m, shift_max_deg),
                        as_json=as_json)
    info = guarded(
        lambda: make_dataset(
            samples,
            codebook,
            output,
            logs_dir=logs,
            mix=mix,
            seed=seed,
            max_agents=max_agents,
            top_n=top_n,
            gamma=gamma,
            speed_limit_kmh=speed_limit,
            frame=frame.value,
            overwrite=overwrite,
            progress=not as_json,
            augment=shift,
        ),
        as_json=as_json,
    )
    sp = info["splits"]
    human = (
        f"wrote {output}: {info['rows']} rows (train {sp['train']['rows']}, val "
        f"{sp['val']['rows']}, test {sp['test']['rows']}); "
        + ", ".join(f"{k}={sum(sp[s]['kind'].get(k, 0) for s in sp)}" for k in info["mix"])
    )
    emit(info, as_json, human, output=output)


def register(app: typer.Typer) -> None:
    app.command("make-dataset")(make_dataset_cmd)

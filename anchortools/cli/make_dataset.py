"""``anchortools make-dataset``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from anchortools.cli.common import Overwrite, choices, emit, guarded
from anchortools.dataset.config import DEFAULTS, DatasetConfig, mix_weights
from anchortools.defaults import (
    AUGMENTATIONS,
    DEFAULT_HISTORY_FRAMES,
    DEFAULT_IMAGE_QUALITY,
    DEFAULT_IMAGE_SIZE,
    DEFAULT_ON_MISSING_IMAGE,
    DEFAULT_SHIFT_FRACTION,
    DEFAULT_SHIFT_MAX_DEG,
    DEFAULT_SHIFT_MAX_M,
    EXPORT_FRAMES,
    IMAGE_ENCODINGS,
    MISSING_IMAGE,
)
from anchortools.errors import InputError

if TYPE_CHECKING:
    from anchortools.dataset.augment import ShiftConfig
    from anchortools.dataset.images import ImageOptions

    class Frame(str, Enum): ...
    class Augment(str, Enum): ...
    class OnMissing(str, Enum): ...
    class Encoding(str, Enum): ...
else:
    Frame = choices("Frame", EXPORT_FRAMES)
    Augment = choices("Augment", AUGMENTATIONS)
    OnMissing = choices("OnMissing", MISSING_IMAGE)
    Encoding = choices("Encoding", IMAGE_ENCODINGS)


def _shift_config(fraction: float, max_m: float, max_deg: float) -> ShiftConfig:
    from anchortools.dataset.augment import ShiftConfig

    try:
        return ShiftConfig(fraction=fraction, max_lateral_m=max_m, max_yaw_deg=max_deg)
    except ValueError as err:
        raise InputError("--augment shift", str(err)) from None


def _image_options(size: str, crop: str | None, encoding: str, quality: int, history: int,
                   on_missing: str) -> ImageOptions:
    from anchortools.dataset.images import ImageOptions
    from anchortools.images import ImageSpec, parse_crop, parse_size

    try:
        spec = ImageSpec(size=parse_size(size), crop=None if crop is None else parse_crop(crop),
                         format=encoding, quality=quality)
        return ImageOptions(spec=spec, history_frames=history, on_missing=on_missing)
    except ValueError as err:
        raise InputError("--images", str(err)) from None


def make_dataset_cmd(
    samples: Annotated[Path, typer.Argument(help="Sample store (normalize's output).")],
    codebook: Annotated[Path, typer.Option("--codebook", help="Codebook folder (build-codebook).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Dataset folder to write.")],
    logs: Annotated[
        Path | None, typer.Option("--logs", help="Log store (ingest) for agents and camera frames.")
    ] = None,
    residuals: Annotated[
        Path | None,
        typer.Option(help="residual-stats folder of the same codebook: its flow scales go into "
                          "the dataset, so train needs no other folder."),
    ] = None,
    mix: Annotated[
        str | None,
        typer.Option(
            help="Kind weights, e.g. 'driving=1,commentary=1,vqa=1,dream=3' (SimLingo's "
            "default: driving data 0.5 split a third each, dream 0.5)."
        ),
    ] = None,
    seed: Annotated[int, typer.Option(help="Seed of every per-row choice.")] = DEFAULTS.seed,
    max_agents: Annotated[
        int, typer.Option(min=0, help="Nearest agents kept per row.")
    ] = DEFAULTS.max_agents,
    top_n: Annotated[
        int, typer.Option(min=1, help="Anchors sharing the soft target.")
    ] = DEFAULTS.top_n,
    gamma: Annotated[
        float, typer.Option(help="Soft-target temperature, metres.")
    ] = DEFAULTS.gamma,
    speed_limit: Annotated[
        float, typer.Option(help="A dream faster than this (km/h) is unsafe.")
    ] = DEFAULTS.speed_limit_kmh,
    rows_per_part: Annotated[
        int, typer.Option(min=1, help="Rows per Parquet file of a split.")
    ] = DEFAULTS.rows_per_part,
    frame: Annotated[
        Frame, typer.Option(help="Export frame: rep103 (x forward, y left) or carla (y right).")
    ] = Frame(DEFAULTS.frame),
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
    images: Annotated[
        bool,
        typer.Option(
            "--images",
            help="Store each row's camera frame (the log store's primary camera, nearest to t0) "
            "in the row, resized and encoded: the Hugging Face Image column 'image'. Needs --logs.",
        ),
    ] = False,
    image_size: Annotated[
        str, typer.Option(help="Stored frame size WIDTHxHEIGHT (after --crop).")
    ] = DEFAULT_IMAGE_SIZE,
    crop: Annotated[
        str | None,
        typer.Option(help="Crop before resizing: LEFT,TOP,RIGHT,BOTTOM fractions, e.g. 0,0.2,1,1."),
    ] = None,
    image_format: Annotated[
        Encoding, typer.Option(help="Encoding of the stored frames.")
    ] = Encoding(IMAGE_ENCODINGS[0]),
    image_quality: Annotated[
        int, typer.Option(min=1, max=100, help="JPEG quality of the stored frames.")
    ] = DEFAULT_IMAGE_QUALITY,
    history_frames: Annotated[
        int, typer.Option(min=0, max=16, help="Previous camera frames stored with each row.")
    ] = DEFAULT_HISTORY_FRAMES,
    on_missing_image: Annotated[
        OnMissing,
        typer.Option(help="A row without a readable frame: drop it, or store a black frame "
                     "flagged image_missing."),
    ] = OnMissing(DEFAULT_ON_MISSING_IMAGE),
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
        anchortools make-dataset out/samples --codebook out/codebook --residuals out/residuals \
            -o out/dataset-res
        anchortools make-dataset out/samples --codebook out/codebook -o out/dataset-mix \
            --mix driving=1,dream=1
        anchortools make-dataset out/samples --codebook out/codebook -o out/dataset-shift \
            --augment shift
        anchortools make-dataset out/samples --codebook out/codebook --logs out/logs \
            -o out/dataset-img --images
    """
    from anchortools.dataset.build import make_dataset

    shift = None
    if augment is not None:
        shift = guarded(lambda: _shift_config(shift_fraction, shift_max_m, shift_max_deg),
                        as_json=as_json)
    img = None
    if images:
        img = guarded(lambda: _image_options(image_size, crop, image_format.value, image_quality,
                                             history_frames, on_missing_image.value),
                      as_json=as_json)

    def config() -> DatasetConfig:
        try:
            weights = DEFAULTS.mix if mix is None else mix_weights(mix)
        except ValueError as err:
            raise InputError(output, f"--mix: {err}") from None
        try:
            return DatasetConfig(mix=weights, seed=seed,
                                 max_agents=max_agents, top_n=top_n, gamma=gamma,
                                 speed_limit_kmh=speed_limit, rows_per_part=rows_per_part,
                                 frame=frame.value, augment=shift, images=img)
        except ValueError as err:
            raise InputError(output, str(err)) from None

    cfg = guarded(config, as_json=as_json)
    info = guarded(
        lambda: make_dataset(samples, codebook, output, cfg, logs_dir=logs,
                             residuals_dir=residuals, overwrite=overwrite,
                             progress=not as_json),
        as_json=as_json,
    )
    sp = info["splits"]
    human = (
        f"wrote {output}: {info['rows']} rows (train {sp['train']['rows']}, val "
        f"{sp['val']['rows']}, test {sp['test']['rows']}); "
        + ", ".join(f"{k}={sum(sp[s]['kind'].get(k, 0) for s in sp)}" for k in info["mix"])
    )
    if info.get("images"):
        im = info["images"]
        human += (f"; images {im['size'][0]}x{im['size'][1]}: {im['rows_with_image']} rows with "
                  f"a frame, {im['rows_blank']} blank, {im['rows_dropped']} dropped")
    emit(info, as_json, human, output=output)


def register(app: typer.Typer) -> None:
    app.command("make-dataset")(make_dataset_cmd)

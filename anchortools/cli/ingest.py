"""``anchortools ingest``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from anchortools.cli.common import Overwrite, choices, emit, fail, guarded
from anchortools.defaults import DEFAULT_MAX_GAP_S, LOG_FORMATS, TABLE_PRESETS, TIME_UNITS

if TYPE_CHECKING:
    class Format(str, Enum): ...

    class TablePreset(str, Enum): ...

    class TimeUnit(str, Enum): ...
else:
    Format = choices("Format", ("auto", *LOG_FORMATS))
    TablePreset = choices("TablePreset", TABLE_PRESETS)
    TimeUnit = choices("TimeUnit", TIME_UNITS)


class OnError(str, Enum):
    fail = "fail"
    skip = "skip"


class ClockChoice(str, Enum):
    auto = "auto"
    header = "header"
    log = "log"


def _parse_mapping(text: str | None, as_json: bool) -> dict[str, str] | None:
    if not text:
        return None
    out: dict[str, str] = {}
    for item in text.split(","):
        if "=" not in item:
            raise fail(f"--map: expected FIELD=COLUMN pairs separated by commas, got {item!r}",
                       as_json=as_json)
        k, v = item.split("=", 1)
        out[k.strip()] = v.strip()
    return out


def ingest_cmd(
    inputs: Annotated[list[Path], typer.Argument(help="Log files or folders (searched).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Log store folder to write.")],
    fmt: Annotated[
        Format, typer.Option("--format", help="auto (by content), or the logs' format.")
    ] = Format("auto"),
    topic: Annotated[str | None, typer.Option(help="Pose topic (default: the best one).")] = None,
    route_topic: Annotated[
        str | None,
        typer.Option(help="Route topic, a nav_msgs/Path (default: the best-named one)."),
    ] = None,
    clock: Annotated[
        ClockChoice, typer.Option(help="Stamps: header, log (receive) time, or auto.")
    ] = ClockChoice.auto,
    preset: Annotated[
        TablePreset | None, typer.Option(help="Column preset of tables (default: by columns).")
    ] = None,
    mapping: Annotated[
        str | None,
        typer.Option("--map", help="Table columns, e.g. 't_ns=timestamp,x=px,y=py,yaw=heading'."),
    ] = None,
    time_unit: Annotated[
        TimeUnit, typer.Option(help="Unit of a mapped time column.")
    ] = TimeUnit("ns"),
    max_gap: Annotated[
        float, typer.Option(help="Split a log where a step exceeds max(this, 5x median step), s.")
    ] = DEFAULT_MAX_GAP_S,
    workers: Annotated[int, typer.Option(
        min=1, help="Parallel processes: one input each, or one MCAP's chunks split between "
                    "them (same store as 1).")] = 1,
    on_error: Annotated[
        OnError, typer.Option(help="fail: stop at bad input; skip: record it and go on.")
    ] = OnError.fail,
    overwrite: Overwrite = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the manifest as JSON.")] = False,
) -> None:
    """Read driving logs (MCAP, ROS1/ROS2 bags, Parquet/CSV/Feather, KITTI, comma2k19) into a
    log store: ego poses (+ agents, camera-frame references) in each log's own world frame.

    Example:

    \b
        anchortools ingest ../shared/data/evo/nav2_turtlebot.mcap -o out/logs
        anchortools ingest my_logs/ -o out/logs --workers 2 --on-error skip
    """
    from anchortools.ingest.base import IngestOptions
    from anchortools.ingest.clean import CleanOptions
    from anchortools.ingest.pipeline import ingest

    options = IngestOptions(
        topic=topic,
        route_topic=route_topic,
        clock=clock.value,  # type: ignore[arg-type]
        mapping=_parse_mapping(mapping, as_json),
        time_unit=time_unit.value,
        preset=None if preset is None else preset.value,
    )
    manifest = guarded(
        lambda: ingest(
            inputs,
            output,
            fmt=fmt.value,
            options=options,
            clean=CleanOptions(max_gap_s=max_gap),
            workers=workers,
            on_error=on_error.value,  # type: ignore[arg-type]
            overwrite=overwrite,
            progress=not as_json,
        ),
        as_json=as_json,
    )
    c = manifest["counts"]
    human = (
        f"wrote {output}: {c['logs']} logs, {c['poses']} poses in {c['segments']} segments, "
        f"{c['agent_rows']} agent rows; {c['inputs_skipped']} inputs skipped"
    )
    for line in skip_lines(manifest["skipped"]):
        typer.echo(line, err=True)
    emit(manifest, as_json, human, output=output)


def skip_lines(skipped: list[dict[str, str]], each_up_to: int = 3) -> list[str]:
    """One line per skipped input where a reason has at most ``each_up_to`` of them, else one
    line for the reason with the count and an example (the manifest lists every one)."""
    groups: dict[str, list[str]] = {}
    for s in skipped:
        groups.setdefault(s["reason"], []).append(s["path"])
    lines = []
    for reason, paths in groups.items():
        if len(paths) <= each_up_to:
            lines += [f"skipped: {p}: {reason}" for p in paths]
        else:
            lines.append(f"skipped {len(paths)} inputs: {reason} (e.g. {paths[0]}; the "
                         "manifest's 'skipped' lists each)")
    return lines


def register(app: typer.Typer) -> None:
    app.command("ingest")(ingest_cmd)

"""``anchortools drive``: closed-loop driving of trained runs beside reference drivers."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from anchortools.cli.common import Overwrite, choices, emit, guarded
from anchortools.defaults import (
    DEFAULT_DEVICE,
    DEFAULT_DRIVE_EPISODES,
    DEFAULT_DRIVE_SEED,
    DEFAULT_FLOW_STEPS,
    DEFAULT_PLAN_HZ,
    DRIVE_PLANNERS,
)
from anchortools.sim.catalog import ABILITIES, ABILITY, SCENARIOS
from anchortools.train.config import DEVICES

if TYPE_CHECKING:
    class Scenario(str, Enum): ...

    class Planner(str, Enum): ...

    class Device(str, Enum): ...
else:
    #: ``all``, a scenario, or an ability some scenario is scored under.
    Scenario = choices("Scenario", ("all", *SCENARIOS,
                                    *(a for a in ABILITIES if a in ABILITY.values())))
    Planner = choices("Planner", DRIVE_PLANNERS)
    Device = choices("Device", DEVICES)


def drive_cmd(
    output: Annotated[Path, typer.Option("-o", "--output", help="Report folder to write.")],
    runs: Annotated[
        list[Path] | None,
        typer.Argument(help="Run folders (train's output); none: only the reference drivers."),
    ] = None,
    scenario: Annotated[
        Scenario,
        typer.Option(help="all, a scenario, or an ability (every scenario scored under it)."),
    ] = Scenario("all"),
    episodes: Annotated[
        int, typer.Option(min=1, help="Episodes per driver.")
    ] = DEFAULT_DRIVE_EPISODES,
    seed: Annotated[
        int, typer.Option(help="Episode seed (held out from training).")
    ] = DEFAULT_DRIVE_SEED,
    planner: Annotated[
        list[Planner] | None,
        typer.Option(help="Drivers (repeatable; expert and constant-velocity are always "
                          "driven; default: run and the references)."),
    ] = None,
    plan_hz: Annotated[
        int, typer.Option(help="Replanning rate of a run (Hz).")
    ] = DEFAULT_PLAN_HZ,
    flow_steps: Annotated[int, typer.Option(help="Euler steps of DARF.")] = DEFAULT_FLOW_STEPS,
    workers: Annotated[int, typer.Option(min=1, help="Parallel processes.")] = 1,
    record: Annotated[
        bool, typer.Option("--record", help="Write each episode as a ROS2 MCAP (with /plan).")
    ] = False,
    video: Annotated[
        int, typer.Option(min=0, help="Render the first N episodes of each driver (GIF/MP4).")
    ] = 0,
    device: Annotated[Device, typer.Option(help="Where a run's model runs.")] = Device(
        DEFAULT_DEVICE),
    time_limit: Annotated[
        float | None,
        typer.Option(min=0.5, help="Seconds per episode instead of each route's own limit "
                                   "(quick smoke runs; short routes time out)."),
    ] = None,
    allow_train_seeds: Annotated[
        bool, typer.Option("--allow-train-seeds", help="Allow episodes a run was trained on.")
    ] = False,
    overwrite: Overwrite = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print metrics.json on stdout.")] = False,
) -> None:
    """Drive trained runs and reference drivers (expert, idm, constant-velocity) on the same
    highway-env episodes and score them the Bench2Drive way: route completion, infractions,
    driving score, success rate, efficiency, comfort, success per ability, planner latency.
    Writes REPORT/metrics.json, summary.md, episodes.parquet (and with --record MCAP logs,
    with --video N videos). Needs the optional simulator: pip install 'anchortools[sim]'.

    Example:

    \b
        anchortools drive out/run -o out/drive --episodes 16 --workers 2
    """
    from anchortools.drive.pipeline import drive

    metrics = guarded(lambda: drive(
        list(runs or []), output, scenario=scenario.value, episodes=episodes, seed=seed,
        planners=[p.value for p in planner] if planner else None, plan_hz=plan_hz,
        flow_steps=flow_steps,
        workers=workers, record=record, video=video, device=device.value, overwrite=overwrite,
        allow_train_seeds=allow_train_seeds, progress=not as_json, time_limit_s=time_limit,
    ), as_json=as_json)
    lines = [f"drive: {metrics['episodes']} episodes per driver -> {output}"]
    for name, d in metrics["drivers"].items():
        ds, sr = d["ds"]["mean"], d["sr"]["rate"]
        lines.append(f"  {name:<20} DS {100 * ds:5.1f}  SR {100 * sr:5.1f} %  "
                     f"infractions {sum(d['infractions'].values())}")
    emit(metrics, as_json, "\n".join(lines), output=output)


def register(app: typer.Typer) -> None:
    """Add ``drive`` to the root app."""
    app.command("drive")(drive_cmd)

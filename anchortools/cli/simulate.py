"""``anchortools simulate``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from anchortools.cli.common import Overwrite, emit, guarded
from anchortools.sim.catalog import PRESETS, SCENARIOS

if TYPE_CHECKING:
    # Built from the catalog below; the type checker sees str enums whose members it cannot list.
    class ScenarioChoice(str, Enum): ...

    class PresetChoice(str, Enum): ...
else:
    ScenarioChoice = Enum("ScenarioChoice", {n: n for n in (*SCENARIOS, "all")}, type=str)
    PresetChoice = Enum("PresetChoice", {n: n for n in PRESETS}, type=str)


class CameraView(str, Enum):
    ego = "ego"
    world = "world"


class DriverChoice(str, Enum):
    expert = "expert"
    idm = "idm"
    reckless = "reckless"


def simulate_cmd(
    output: Annotated[Path, typer.Option("-o", "--output", help="Folder of MCAP logs to write.")],
    scenario: Annotated[
        ScenarioChoice, typer.Option(help="Scenario; all = round robin over every scenario.")
    ] = ScenarioChoice("all"),
    episodes: Annotated[
        int | None, typer.Option(min=1, help="Episodes to simulate [default: the preset's, or 4].")
    ] = None,
    seed: Annotated[int, typer.Option(help="Run seed (same seed, same bytes).")] = 0,
    duration: Annotated[
        float | None,
        typer.Option(min=0.1, help="Seconds per episode [default: the preset's, or 40]."),
    ] = None,
    preset: Annotated[
        PresetChoice | None,
        typer.Option(help="Corpus size: quickstart (48 x 40 s) or ablation (324 x 60 s, "
                          ">= 20,000 train windows)."),
    ] = None,
    camera: Annotated[
        bool, typer.Option(help="Also log camera frames (top-down render, PNG, 2 Hz) on "
                                "/camera/front/compressed.")
    ] = False,
    camera_view: Annotated[
        CameraView,
        typer.Option(help="Camera view: ego (ego-centred, heading up, 60 m ahead) or world "
                          "(highway-env's world-aligned render)."),
    ] = CameraView.ego,
    driver: Annotated[
        DriverChoice,
        typer.Option(help="Ego: expert (IDM+MOBIL+yielding), idm (highway-env's), reckless."),
    ] = DriverChoice.expert,
    workers: Annotated[int, typer.Option(min=1, help="Parallel processes (one episode each).")] = 1,
    overwrite: Overwrite = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the run summary as JSON.")] = False,
) -> None:
    """Simulate expert driving in highway-env (highway, merge, roundabout, intersection,
    emergency_brake, cut_in, overtaking, merging, give_way) and write one ROS2 MCAP log per
    episode: /ego/odom (nav_msgs/Odometry), /perception/objects
    (vision_msgs/Detection3DArray), /route (nav_msgs/Path) and, with --camera, rendered frames.
    Episodes where the expert crashes are dropped and listed in manifest.json.
    Needs the optional simulator: pip install 'anchortools[sim]'.

    Example:

    \b
        anchortools simulate -o out/sim --scenario all --episodes 18 --workers 2
        anchortools simulate -o out/ablation --preset ablation --workers 2
        anchortools ingest out/sim -o out/logs
    """
    from anchortools.sim.pipeline import simulate

    summary = guarded(
        lambda: simulate(
            output,
            scenario=ScenarioChoice(scenario).value,
            episodes=episodes,
            seed=seed,
            workers=workers,
            camera=camera,
            camera_view=camera_view.value,
            duration=duration,
            preset=None if preset is None else PresetChoice(preset).value,
            driver=driver.value,
            overwrite=overwrite,
            progress=not as_json,
        ),
        as_json=as_json,
    )
    c = summary["counts"]
    human = (
        f"wrote {output}: {c['written']} of {c['requested']} episodes "
        f"({c['logged_s']:.0f} s of driving), {c['dropped']} dropped; "
        f"{summary['speed']['sim_steps_per_s']} sim steps/s"
    )
    for d in summary["dropped"]:
        typer.echo(f"dropped: {d['file']}: {d['reason']}", err=True)
    emit(summary, as_json, human, output=output)


def register(app: typer.Typer) -> None:
    app.command("simulate")(simulate_cmd)

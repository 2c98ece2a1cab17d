"""``anchortools drive``: closed-loop driving of trained runs beside reference drivers."""

from __future__ import annotations

from pathlib import Path

import typer

from anchortools.cli.common import emit, guarded


def drive_cmd(
    runs: list[Path] = typer.Argument(None, help="Run folders (train's output); none: only "
                                                 "the reference drivers."),
    output: Path = typer.Option(..., "-o", "--output", help="Report folder to write."),
    scenario: str = typer.Option("all", "--scenario",
                                 help="all | a scenario (highway, merge, roundabout, "
                                      "intersection, ...) | an ability (e.g. Give_Way)."),
    episodes: int = typer.Option(16, "--episodes", min=1, help="Episodes per driver."),
    seed: int = typer.Option(1000, "--seed", help="Episode seed (held out from training)."),
    planner: list[str] = typer.Option(None, "--planner",
                                      help="run | expert | idm | constant-velocity "
                                           "(repeatable; expert and constant-velocity are "
                                           "always driven)."),
    plan_hz: int = typer.Option(10, "--plan-hz", help="Replanning rate of a run (Hz)."),
    flow_steps: int = typer.Option(2, "--flow-steps", help="Euler steps of DARF."),
    workers: int = typer.Option(1, "--workers", min=1, help="Parallel processes."),
    record: bool = typer.Option(False, "--record",
                                help="Write each episode as a ROS2 MCAP (with /plan)."),
    video: int = typer.Option(0, "--video", min=0,
                              help="Render the first N episodes of each driver (GIF/MP4)."),
    device: str = typer.Option("cpu", "--device", help="cpu | cuda."),
    time_limit: float = typer.Option(None, "--time-limit", min=0.5,
                                     help="Seconds per episode instead of each route's own "
                                          "limit (quick smoke runs; short routes time out)."),
    allow_train_seeds: bool = typer.Option(False, "--allow-train-seeds",
                                           help="Allow episodes a run was trained on."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing report."),
    as_json: bool = typer.Option(False, "--json", help="Print metrics.json on stdout."),
) -> None:
    """Drive trained runs and reference drivers (expert, idm, constant-velocity) on the same
    highway-env episodes and score them the Bench2Drive way: route completion, infractions,
    driving score, success rate, efficiency, comfort, success per ability, planner latency.
    Writes REPORT/metrics.json, summary.md, episodes.parquet (and with --record MCAP logs,
    with --video N videos). Needs the optional simulator: pip install 'anchortools\\[sim]'.

    Example:

        anchortools drive out/run -o out/drive --episodes 16 --workers 2
    """
    from anchortools.drive.pipeline import drive

    metrics = guarded(lambda: drive(
        list(runs or []), output, scenario=scenario, episodes=episodes, seed=seed,
        planners=list(planner) if planner else None, plan_hz=plan_hz, flow_steps=flow_steps,
        workers=workers, record=record, video=video, device=device, overwrite=overwrite,
        allow_train_seeds=allow_train_seeds, progress=not as_json, time_limit_s=time_limit,
    ), as_json=as_json)
    lines = [f"drive: {metrics['episodes']} episodes per driver -> {output}"]
    for name, d in metrics["drivers"].items():
        ds, sr = d["ds"]["mean"], d["sr"]["rate"]
        lines.append(f"  {name:<20} DS {100 * ds:5.1f}  SR {100 * sr:5.1f} %  "
                     f"infractions {sum(d['infractions'].values())}")
    emit(metrics, as_json, "\n".join(lines))


def register(app: typer.Typer) -> None:
    """Add ``drive`` to the root app."""
    app.command("drive")(drive_cmd)

"""``anchortools eval``: open-loop evaluation of a trained run on a dataset split."""

from __future__ import annotations

from pathlib import Path

import typer

from anchortools.cli.common import emit, guarded


def eval_cmd(
    run: Path = typer.Argument(..., help="Run folder (train's output)."),
    dataset: Path = typer.Option(..., "--dataset", help="Dataset folder (make-dataset)."),
    output: Path = typer.Option(..., "-o", "--output", help="Report folder to write."),
    split: str = typer.Option("test", "--split", help="train | val | test."),
    flow_steps: int = typer.Option(2, "--flow-steps", help="Euler steps of DARF."),
    batch_size: int = typer.Option(64, "--batch-size", help="Rows per batch."),
    device: str = typer.Option("cpu", "--device", help="cpu | cuda."),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an existing report."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable summary on stdout."),
) -> None:
    """Predict a split with the run's last checkpoint and write REPORT/metrics.json (ADE, FDE,
    L2 per-step and cumulative, minADE, miss rate, anchor accuracy, collisions, comfort,
    latency; overall and per maneuver), summary.md, predictions.npz and plots.

    Example:

        anchortools eval out/run --dataset out/dataset --split test -o out/report
    """
    from anchortools.evaluate.run import evaluate

    metrics = guarded(lambda: evaluate(run, dataset, output, split=split, flow_steps=flow_steps,
                                       batch_size=batch_size, device=device,
                                       overwrite=overwrite))
    o = metrics["overall"]
    l2 = ", ".join(f"{h} {v:.3f}" for h, v in o["l2_per_step"].items())
    human = (
        f"eval: {o['n']} samples -> {output}\n"
        f"ADE {o['ade']:.3f} m, FDE {o['fde']:.3f} m, L2 (per-step) {l2}, "
        f"miss rate {o['miss_rate']:.3f}, comfort {o['comfort']['pass_rate']:.3f}"
    )
    emit({"output": str(output), "overall": o, "latency": metrics["latency"]}, as_json, human)


def register(app: typer.Typer) -> None:
    """Add ``eval`` to the root app."""
    app.command("eval")(eval_cmd)

"""``anchortools eval``: open-loop evaluation of a trained run on a dataset split."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from anchortools.cli.common import AsJson, Overwrite, choices, emit, guarded
from anchortools.defaults import (
    DEFAULT_DEVICE,
    DEFAULT_EVAL_BATCH_SIZE,
    DEFAULT_EVAL_SPLIT,
    DEFAULT_FLOW_STEPS,
    DEFAULT_LATENCY_FRAMES,
    DEFAULT_SPREAD_SAMPLES,
    SPLITS,
)
from anchortools.train.config import DEVICES

if TYPE_CHECKING:
    class Split(str, Enum): ...

    class Device(str, Enum): ...
else:
    Split = choices("Split", SPLITS)
    Device = choices("Device", DEVICES)


def eval_cmd(
    run: Annotated[Path, typer.Argument(help="Run folder (train's output).")],
    dataset: Annotated[Path, typer.Option(help="Dataset folder (make-dataset).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Report folder to write.")],
    split: Annotated[Split, typer.Option(help="The dataset split to predict.")] = Split(
        DEFAULT_EVAL_SPLIT),
    flow_steps: Annotated[
        int, typer.Option(help="Euler steps of DARF.")
    ] = DEFAULT_FLOW_STEPS,
    batch_size: Annotated[
        int, typer.Option(help="Rows per batch.")
    ] = DEFAULT_EVAL_BATCH_SIZE,
    device: Annotated[Device, typer.Option(help="Where the model runs.")] = Device(
        DEFAULT_DEVICE),
    spread_samples: Annotated[
        int, typer.Option(help="Flow samples per row for DARF's sample spread (0: skip).")
    ] = DEFAULT_SPREAD_SAMPLES,
    latency_frames: Annotated[
        int, typer.Option(help="Rows predicted one at a time for the latency per frame.")
    ] = DEFAULT_LATENCY_FRAMES,
    threads: Annotated[
        int,
        typer.Option(help="torch CPU threads (0: torch's default); latency is per frame."),
    ] = 0,
    overwrite: Overwrite = False,
    as_json: AsJson = False,
) -> None:
    """Predict a split with the run's last checkpoint and write REPORT/metrics.json (ADE, FDE,
    L2 per-step and cumulative, minADE, miss rate, anchor accuracy, collisions, comfort; for
    the model and, on the same rows, constant velocity, the top-1 anchor without DARF and the
    oracle nearest anchor as an upper bound; expert and dream rows apart; DARF's sample
    spread; latency per frame at batch 1 and throughput), summary.md, predictions.npz and
    plots.

    Example:

    \b
        anchortools eval out/run --dataset out/dataset --split test -o out/report
    """
    from anchortools.evaluate.run import evaluate

    metrics = guarded(lambda: evaluate(run, dataset, output, split=split.value,
                                       flow_steps=flow_steps,
                                       batch_size=batch_size, device=device.value,
                                       overwrite=overwrite, spread_samples=spread_samples,
                                       latency_frames=latency_frames,
                                       threads=threads or None),
                      as_json=as_json)
    o = metrics["overall"]
    l2 = ", ".join(f"{h} {v:.3f}" for h, v in o["l2_per_step"].items())
    lines = [
        f"eval: {o['n']} samples -> {output}",
        f"model: ADE {o['ade']:.3f} m, FDE {o['fde']:.3f} m, L2 (per-step) {l2}, "
        f"miss rate {o['miss_rate']:.3f}, comfort {o['comfort']['pass_rate']:.3f}",
    ]
    for name, m in metrics["methods"].items():
        for rows in ("expert", "dream"):
            g = m["rows"][rows]
            if g["n"]:
                lines.append(f"  {name:<18} {rows:<6} n {g['n']:>5}  ADE {g['ade']:.3f}  "
                             f"FDE {g['fde']:.3f}  comfort {g['comfort']['pass_rate']:.3f}")
    tp = metrics.get("throughput") or {}
    lat = metrics["latency"].get("total")
    if lat and tp.get("samples_per_s"):
        lines.append(f"latency per frame (batch 1) median {lat['median_s'] * 1e3:.2f} ms; "
                     f"throughput {tp['samples_per_s']:.1f} samples/s at batch "
                     f"{tp['batch_size']}")
    keys = ("overall", "methods", "latency", "throughput", "sample_spread")
    summary: dict[str, Any] = {k: metrics[k] for k in keys if k in metrics}
    emit(summary, as_json, "\n".join(lines), output=output)


def register(app: typer.Typer) -> None:
    """Add ``eval`` to the root app."""
    app.command("eval")(eval_cmd)

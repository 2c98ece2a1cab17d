"""Latency per frame at batch size 1, and throughput at the eval batch size: two different
numbers, named as what they are."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

__all__ = ["PARTS", "frame_latency", "throughput"]

#: The parts the model times itself (``Prediction.timings``).
PARTS = ("backbone", "decision", "darf")


def frame_latency(
    trained: Any, dataset: Any, flow_steps: int | None, device: Any, frames: int = 32,
    warmup: int = 3,
) -> dict[str, np.ndarray]:
    """Seconds per frame of each part and of the whole ``predict`` call (``total``), one row
    per call, over ``frames`` rows of ``dataset`` (cycled if fewer) after ``warmup`` calls."""
    import torch
    from torch.utils.data import default_collate

    from anchortools.model.build import move_batch

    dev = torch.device(device)
    model = trained.model
    n = len(dataset)
    rec: dict[str, list[float]] = {p: [] for p in (*PARTS, "total")}
    if n == 0 or frames <= 0:
        return {k: np.zeros(0) for k in rec}

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    with torch.no_grad():
        for i in range(warmup + frames):
            b = move_batch(trained.processor(default_collate([dataset[i % n]])), dev)
            sync()
            t0 = time.perf_counter()
            pred = model.predict(b, flow_steps=flow_steps)
            sync()
            wall = time.perf_counter() - t0
            if i < warmup:
                continue
            timings = pred.timings
            for p in PARTS:
                if p in timings:
                    rec[p].append(float(timings[p]))
            rec["total"].append(wall)
    return {k: np.asarray(v, np.float64) for k, v in rec.items()}


def throughput(batch_wall_s: np.ndarray, rows: int, batch_size: int) -> dict[str, Any]:
    """``{"batch_size", "rows", "wall_s", "samples_per_s"}`` from the summed wall time of the
    eval pass's predict calls."""
    wall = float(np.sum(batch_wall_s))
    return {"batch_size": int(batch_size), "rows": int(rows), "wall_s": wall,
            "samples_per_s": rows / wall if wall > 0 else None}

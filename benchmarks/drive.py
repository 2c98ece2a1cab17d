"""Benchmark ``drive``: simulator steps per second per driver and the planner's share of it.

A run's planning step is split into building the input row (the live stream through the
offline stages' functions) and the model's ``predict``; the reference drivers show what the
simulator alone costs.

    .venv/bin/python benchmarks/drive.py                     # a tiny run trained here
    .venv/bin/python benchmarks/drive.py --run out/quickstart/run --episodes 8
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _tiny_run(root: Path) -> Path:
    from anchortools.dataset.build import make_dataset
    from anchortools.testing.stores import write_synthetic_codebook, write_synthetic_stores
    from anchortools.train.config import TrainConfig
    from anchortools.train.loop import train

    write_synthetic_stores(root, n_logs=2, duration_s=10.0, sample_every=8, seed=1)
    write_synthetic_codebook(root / "cb", k=64)
    make_dataset(root / "samples", root / "cb", root / "ds", logs_dir=root / "logs",
                 mix="driving=1")
    cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=16,
                      model={"hidden": 64, "layers": 2, "heads": 2, "darf_layers": 1})
    train(root / "ds", root / "cb", root / "run", cfg, progress=False)
    return root / "run"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--run", type=Path, default=None, help="a trained run (default: tiny)")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--time-limit", type=float, default=10.0, help="seconds per episode")
    ap.add_argument("--flow-steps", type=int, default=2)
    args = ap.parse_args()

    import torch

    from anchortools.drive.pipeline import drive

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        run = args.run or _tiny_run(root)
        t = time.perf_counter()
        m = drive([run], root / "report", episodes=args.episodes, flow_steps=args.flow_steps,
                  planners=["run", "expert", "idm", "constant-velocity"],
                  time_limit_s=args.time_limit, allow_train_seeds=True, progress=False)
        wall = time.perf_counter() - t
        import pyarrow.parquet as pq

        eps = pq.read_table(root / "report" / "episodes.parquet").to_pylist()
    print(f"drive: {args.episodes} episodes x {len(m['drivers'])} drivers, "
          f"{args.time_limit:.0f} s limit, {wall:.1f} s wall in all (1 process)")
    print(f"{'driver':<20} {'sim steps/s':>12} {'planner share':>14} {'plan p50 ms':>12} "
          f"{'model p50 ms':>13} {'inputs p50 ms':>14}")
    for name, d in m["drivers"].items():
        sp, lat = d["speed"], d["latency"]
        share = sp["planner_share"] or 0.0
        p50 = lat["planner_step"]["median_s"]
        mod = lat["model"]["median_s"]
        inputs = p50 - mod if p50 is not None and mod is not None else None

        def ms(v: float | None) -> str:
            return f"{1e3 * v:.2f}" if v is not None else "–"

        print(f"{name:<20} {sp['sim_steps_per_s']:>12.0f} {100 * share:>13.1f}% "
              f"{ms(p50):>12} {ms(mod):>13} {ms(inputs):>14}")
    steps = np.array([e["steps"] for e in eps])
    print(f"episodes ran {steps.mean():.0f} simulator steps on average (20 Hz; a run replans "
          "at 10 Hz)")


if __name__ == "__main__":
    main()

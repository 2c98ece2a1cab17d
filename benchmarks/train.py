"""Training throughput: ``anchortools train`` (the trainer, one epoch per stage, the default
config) beside a plain PyTorch loop over the same model, rows and batch size, in one process,
with the model's FLOPs per sample and the machine's measured float32 matmul rate, so the share
of the peak each loop reaches is printed too.

    python benchmarks/train.py DATASET [--threads 2] [--batch-size 32] [--steps 60]

The trainer's figure is its own epoch wall time (``manifest.json``: the training loop, without
validation and calibration); the plain loop is ``DataLoader`` -> ``stage1_loss`` /
``stage2_loss`` -> ``backward`` -> clip -> ``AdamW.step`` for ``--steps`` batches after 5 warm-up
batches. FLOPs: ``torch.utils.flop_counter`` over one forward + backward of one batch.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from anchortools.model.processor import processor_for


def matmul_gflops(n: int = 1024, reps: int = 20) -> float:
    """Measured float32 matmul rate (GFLOP/s) of ``n x n`` products on this machine."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(3):
        a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * n ** 3 * reps / (time.perf_counter() - t0) / 1e9


def flops_per_sample(model: torch.nn.Module, batch: dict, stage: int) -> float:
    from torch.utils.flop_counter import FlopCounterMode

    loss_fn = model.stage1_loss if stage == 1 else model.stage2_loss
    batch = processor_for(model)(batch)
    with FlopCounterMode(display=False) as fc:
        loss, _ = loss_fn(batch)
        loss.backward()
    model.zero_grad(set_to_none=True)
    return fc.get_total_flops() / len(batch["anchor_id"])


def plain_loop(model: torch.nn.Module, loader: DataLoader, stage: int, steps: int) -> float:
    """Samples per second of a plain loop over the stage's loss (after 5 warm-up batches)."""
    if stage == 1:
        params = [*model.backbone_parameters(), *model.decision_parameters()]
    else:
        params = list(model.darf_parameters())
    ids = {id(p) for p in params}
    for p in model.parameters():
        p.requires_grad_(id(p) in ids)
    params = list({id(p): p for p in params}.values())
    opt = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.01)
    loss_fn = model.stage1_loss if stage == 1 else model.stage2_loss
    processor = processor_for(model)
    model.train()
    it = iter(loader)
    n, t0 = 0, 0.0
    for i in range(steps + 5):
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        if i == 5:
            t0, n = time.perf_counter(), 0
        loss, _ = loss_fn(processor(batch))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        n += len(batch["anchor_id"])
    return n / (time.perf_counter() - t0)


def main() -> None:
    from anchortools.dataset.torch_dataset import AnchorDataset
    from anchortools.model.run import load_run
    from anchortools.train.config import TrainConfig
    from anchortools.train.loop import train

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--vision", choices=("none", "patch"), default="none",
                    help="patch: the small convolutional stem reads the dataset's frames "
                    "(a dataset made with make-dataset --images)")
    ap.add_argument("--scene", choices=("agents", "none"), default="agents")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    peak = matmul_gflops()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        cfg = TrainConfig(stage1_epochs=1, stage2_epochs=1, batch_size=args.batch_size,
                          tune_inference=False,
                          model={"vision": args.vision, "scene": args.scene})
        train(args.dataset, None, run, cfg, progress=False)
        epochs = json.loads((run / "manifest.json").read_text())["epochs"]
        trained = load_run(run)
    images = args.vision != "none"
    rows = len(AnchorDataset(args.dataset, "train", images=images))
    ours = {e["stage"]: rows / e["wall_s"] for e in epochs}
    model = trained.model
    loader = DataLoader(AnchorDataset(args.dataset, "train", images=images),
                        batch_size=args.batch_size,
                        shuffle=True, generator=torch.Generator().manual_seed(0))
    batch = next(iter(loader))
    print(f"{rows} train rows, batch {args.batch_size}, {args.threads} threads, vision "
          f"{args.vision}, scene {args.scene}; "
          f"float32 matmul (1024^3) {peak:.1f} GFLOP/s")
    print("| stage | trainer samples/s | plain loop samples/s | ratio | GFLOP per sample "
          "| trainer share of matmul peak |")
    print("|---|---|---|---|---|---|")
    for stage in (1, 2):
        plain = plain_loop(model, loader, stage, args.steps)
        fl = flops_per_sample(model, batch, stage)
        share = ours[stage] * fl / 1e9 / peak
        print(f"| {stage} | {ours[stage]:.1f} | {plain:.1f} | {ours[stage] / plain:.2f} | "
              f"{fl / 1e9:.3f} | {100 * share:.1f} % |")


if __name__ == "__main__":
    main()

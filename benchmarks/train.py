"""Training throughput: ``anchortools train`` (the trainer, one epoch per stage, the default
config) beside a plain PyTorch loop over the same model, rows and batch size, in one process,
with the model's FLOPs per sample and the machine's measured float32 matmul rate, so the share
of the peak each loop reaches is printed too.

    python benchmarks/train.py DATASET [--threads 2] [--batch-size 32] [--steps 60]
        [--stage2-epochs 2] [--baseline CHECKOUT [--baseline-dataset DIR]] [--repeats 2]

The trainer's figure is its own epoch wall time (``manifest.json``: the epoch's training loop
and its validation pass, without the calibration before stage 2). Stage 1 runs one epoch,
stage 2 ``--stage2-epochs`` (default 2): a trainer that caches stage 2's frozen context builds
it in its first stage-2 epoch (inside that epoch's time) and reads it in the later ones, so the
table gives stage 2's first epoch, its later epochs (their mean time), and the stage-2 rate of
the default config's 15 stage-2 epochs (one first epoch and 14 later ones). The plain loop is
``DataLoader`` -> ``stage1_loss`` / ``stage2_loss`` -> ``backward`` -> clip -> ``AdamW.step``
for ``--steps`` batches after 5 warm-up batches. FLOPs: ``torch.utils.flop_counter`` over
forward + backward of the first 8 batches the trainer's own batching gives (its length buckets
where it has them), per sample; the share of the peak is samples/s x FLOPs per sample / the
matmul rate.

``--baseline CHECKOUT`` (a git worktree of another commit, e.g. ``git worktree add /tmp/base
main``; ``--baseline-dataset DIR``: the same data built by that checkout, where its dataset
format differs from this one's): the trainer of that checkout and this one's each run
``--repeats`` times as fresh
subprocesses, alternating (ours, baseline, baseline, ours, ...), so the two share the
machine's state; the table gives the median samples/s of each and their ratio, and each
one's FLOPs per sample (the baseline counted with its own code: the work it does per sample).
``--step-costs`` (with ``--baseline``): instead of whole epochs, each run times ``--steps``
trainer steps per stage on a fresh model and reports CPU and wall milliseconds per sample
(:func:`step_costs`), minutes instead of an hour on a loaded machine.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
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


def trainer_batches(dataset: Path, model: torch.nn.Module, batch_size: int, n: int
                    ) -> list[dict]:
    """The first ``n`` batches of the trainer's own epoch-0 order, processed: its length
    buckets where the checkout has them (``anchortools.train.batches``), else the
    ``DataLoader`` shuffle."""
    from anchortools.dataset.torch_dataset import AnchorDataset
    from anchortools.train.config import TrainConfig
    from anchortools.train.loop import epoch_seed

    ds = AnchorDataset(dataset, "train", images=False)
    cfg = TrainConfig()
    gen = torch.Generator().manual_seed(epoch_seed(cfg.seed, 0))
    processor = processor_for(model)
    try:
        from anchortools.train.batches import SplitBatches
    except ImportError:  # a checkout from before the length buckets
        loader = DataLoader(ds, batch_size=batch_size, shuffle=True, generator=gen)
        it = iter(loader)
        return [processor(next(it)) for _ in range(min(n, len(loader)))]
    sb = SplitBatches(ds, processor.table(ds.data),
                      agents=getattr(model.config, "scene", "agents") == "agents")
    order = sb.epoch(batch_size, gen, cfg.length_buckets)
    return [sb.batch(rows) for rows in order[:n]]


#: stage-2 epochs of the default config (the rate over them: one first epoch, the rest later)
DEFAULT_STAGE2_EPOCHS = 15


def trainer_run(dataset: Path, batch_size: int, vision: str, scene: str,
                stage2_epochs: int = 2) -> tuple[dict, torch.nn.Module]:
    """One stage-1 epoch and ``stage2_epochs`` stage-2 epochs of ``anchortools train``
    (whichever ``anchortools`` is imported): train rows, samples/s (``1``; ``2``: stage 2's
    first epoch; ``2 later``: the mean time of its later epochs; ``2 x15``: over the default
    config's 15 stage-2 epochs) and FLOPs per sample per stage (its own batches); and the
    trained model."""
    from anchortools.dataset.torch_dataset import AnchorDataset
    from anchortools.model.run import load_run
    from anchortools.train.config import TrainConfig
    from anchortools.train.loop import train

    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        cfg = TrainConfig(stage1_epochs=1, stage2_epochs=stage2_epochs, batch_size=batch_size,
                          tune_inference=False, model={"vision": vision, "scene": scene})
        train(dataset, None, run, cfg, progress=False)
        epochs = json.loads((run / "manifest.json").read_text())["epochs"]
        model = load_run(run).model
    # counted as the trainer runs it: in eval mode nn.TransformerEncoderLayer (the baseline's
    # backbone) takes a fused fast path under no_grad that the FLOP counter does not see
    model.train()
    rows = len(AnchorDataset(dataset, "train", images=vision != "none"))
    out: dict = {"rows": rows, "samples_per_s": {}, "flops_per_sample": {}}
    batches = trainer_batches(dataset, model, batch_size, 8) if vision == "none" else []
    walls = {1: [e["wall_s"] for e in epochs if int(e["stage"]) == 1],
             2: [e["wall_s"] for e in epochs if int(e["stage"]) == 2]}
    sps = out["samples_per_s"]
    sps["1"] = rows / walls[1][0]
    sps["2"] = rows / walls[2][0]
    if len(walls[2]) > 1:
        later = statistics.mean(walls[2][1:])
        sps["2 later"] = rows / later
        n2 = DEFAULT_STAGE2_EPOCHS
        sps["2 x15"] = n2 * rows / (walls[2][0] + (n2 - 1) * later)
    for stage in (1, 2):
        if batches:
            fl = [flops_per_sample(model, b, stage) * len(b["anchor_id"])
                  for b in batches]
            out["flops_per_sample"][str(stage)] = sum(fl) / sum(len(b["anchor_id"])
                                                             for b in batches)
    return out, model


def step_costs(dataset: Path, batch_size: int, steps: int) -> dict:
    """CPU time (``time.process_time``: this process's, every thread's) and wall time per
    sample of the trainer's step — its next batch (its own batching), loss, backward,
    clipping, optimizer step — over ``steps`` batches after 3 warm-up ones, per stage, on a
    freshly initialised default model. On a machine shared with other work the CPU time is
    the steadier measure of the work a step does (the wall clock counts the waits)."""
    from anchortools.dataset.torch_dataset import AnchorDataset
    from anchortools.model.build import build_model
    from anchortools.model.config import ModelConfig
    from anchortools.train import loop
    from anchortools.train.calibrate import fit_flow_normalisation
    from anchortools.train.config import TrainConfig
    from anchortools.train.inputs import read_inputs

    inputs = read_inputs(dataset)
    ds = AnchorDataset(dataset, "train", images=False)
    mc = ModelConfig(**inputs.model_shape())
    mc = ModelConfig(**{**mc.to_dict(), **fit_flow_normalisation(
        ds.data, inputs.anchors, mc.flow, mc.flow_supervision, mc.num_candidates,
        mc.flow_space, mc.flow_variance)})
    texts = [str(t) for t in ds.data["prompt"]] + [str(t) for t in ds.data["answer"]]
    tok = loop.make_tokenizer(inputs, mc, texts)
    cfg = TrainConfig(batch_size=batch_size)
    torch.manual_seed(cfg.seed)
    model = build_model(mc, inputs.anchors, tok, None, None)
    model.train()
    batches = iter(trainer_batches(dataset, model, batch_size, 2 * (steps + 3)))
    out: dict = {}
    for stage in (1, 2):
        params = loop._stage_params(model, stage)
        opt = loop._optimizer(params, cfg, stage)
        cpu = wall = 0.0
        n = 0
        for k in range(steps + 3):
            c0, w0 = time.process_time(), time.perf_counter()
            b = next(batches)
            loss, _ = model(b, stage)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            opt.step()
            float(loss.detach())
            if k >= 3:
                cpu += time.process_time() - c0
                wall += time.perf_counter() - w0
                n += len(b["anchor_id"])
        out[str(stage)] = {"cpu_ms": 1000 * cpu / n, "wall_ms": 1000 * wall / n}
    return out


def _subprocess_run(checkout: Path, args: argparse.Namespace, dataset: Path) -> dict:
    """:func:`trainer_run` in a fresh process with ``checkout`` first on the path."""
    env = {**os.environ, "PYTHONPATH": str(checkout.absolute()),
           "OMP_NUM_THREADS": str(args.threads)}
    cmd = [sys.executable, str(Path(__file__).absolute()), str(dataset), "--trainer-only",
           "--threads", str(args.threads), "--batch-size", str(args.batch_size),
           "--vision", args.vision, "--scene", args.scene, "--steps", str(args.steps),
           "--stage2-epochs", str(args.stage2_epochs)]
    if args.step_costs:
        cmd.append("--step-costs")
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if done.returncode != 0:
        sys.exit(f"{checkout}: the trainer run failed:\n{done.stderr[-2000:]}")
    return dict(json.loads(done.stdout.strip().splitlines()[-1]))


_STAGE_NAMES = {"1": "1", "2": "2 (first epoch)", "2 later": "2 (later epochs)",
                "2 x15": "2 (15 epochs)"}


def _stage_keys(sps: dict) -> list[str]:
    return [k for k in _STAGE_NAMES if k in sps]


def _load() -> str:
    try:
        return " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        return "n/a"


def compare(args: argparse.Namespace, peak: float) -> None:
    """Ours against ``--baseline``, alternating fresh subprocesses."""
    ours_dir = Path(__file__).absolute().parents[1]
    runs: dict[str, list[dict]] = {"ours": [], "baseline": []}
    loads = [_load()]
    for r in range(args.repeats):
        pair = [("ours", ours_dir, args.dataset),
                ("baseline", args.baseline, args.baseline_dataset or args.dataset)]
        for name, checkout, data in (pair if r % 2 == 0 else pair[::-1]):
            runs[name].append(_subprocess_run(checkout, args, data))
            loads.append(_load())
            if args.step_costs:
                print(f"  run {r + 1}/{args.repeats} {name}: " + ", ".join(
                    f"stage {k} {v['cpu_ms']:.2f} CPU ms / {v['wall_ms']:.2f} wall ms per "
                    f"sample" for k, v in runs[name][-1].items()), flush=True)
                continue
            print(f"  run {r + 1}/{args.repeats} {name}: " + ", ".join(
                f"stage {k} {v:.1f} samples/s"
                for k, v in runs[name][-1]["samples_per_s"].items()), flush=True)
    if args.step_costs:
        print(f"trainer step, {args.steps} batches of {args.batch_size} after 3 warm-up, "
              f"{args.threads} threads, {args.repeats} alternating runs each; load average "
              f"before and after each run: {'; '.join(loads)}")
        print("| stage | ours CPU ms/sample | baseline CPU ms/sample | ratio (baseline / ours) "
              "| ours wall ms/sample | baseline wall ms/sample |")
        print("|---|---|---|---|---|---|")
        for stage in ("1", "2"):
            m = {k: {f: statistics.median(r[stage][f] for r in v) for f in ("cpu_ms", "wall_ms")}
                 for k, v in runs.items()}
            print(f"| {stage} | {m['ours']['cpu_ms']:.2f} | {m['baseline']['cpu_ms']:.2f} | "
                  f"{m['baseline']['cpu_ms'] / m['ours']['cpu_ms']:.2f} | "
                  f"{m['ours']['wall_ms']:.2f} | {m['baseline']['wall_ms']:.2f} |")
        return
    rows = runs["ours"][0]["rows"]
    if runs["baseline"][0]["rows"] != rows:
        print(f"warning: the baseline's dataset has {runs['baseline'][0]['rows']} train rows, "
              f"ours {rows}")
    print(f"{rows} train rows, batch {args.batch_size}, {args.threads} threads, vision "
          f"{args.vision}, scene {args.scene}; float32 matmul (1024^3) {peak:.1f} GFLOP/s; "
          f"{args.repeats} alternating runs each; load average (1/5/15 min) before and after "
          f"each run: {'; '.join(loads)}")
    print("| stage | ours samples/s | baseline samples/s | ratio | ours GFLOP/sample | "
          "baseline GFLOP/sample | ours share of peak | baseline share of peak |")
    print("|---|---|---|---|---|---|---|---|")
    for stage in _stage_keys(runs["ours"][0]["samples_per_s"]):
        med = {k: statistics.median(r["samples_per_s"][stage] for r in v)
               for k, v in runs.items()}
        fl = {k: v[0]["flops_per_sample"].get(stage[0], float("nan"))
              for k, v in runs.items()}
        share = {k: med[k] * fl[k] / 1e9 / peak for k in med}
        print(f"| {_STAGE_NAMES[stage]} | {med['ours']:.1f} | {med['baseline']:.1f} | "
              f"{med['ours'] / med['baseline']:.2f} | {fl['ours'] / 1e9:.3f} | "
              f"{fl['baseline'] / 1e9:.3f} | {100 * share['ours']:.1f} % | "
              f"{100 * share['baseline']:.1f} % |")


def main() -> None:
    from anchortools.dataset.torch_dataset import AnchorDataset

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--vision", choices=("none", "patch"), default="none",
                    help="patch: the small convolutional stem reads the dataset's frames "
                    "(a dataset made with make-dataset --images)")
    ap.add_argument("--scene", choices=("agents", "none"), default="agents")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="a checkout of another commit whose trainer runs beside this one's")
    ap.add_argument("--baseline-dataset", type=Path, default=None,
                    help="the same data built by the --baseline checkout (its dataset format)")
    ap.add_argument("--stage2-epochs", type=int, default=2,
                    help="stage-2 epochs of each trainer run (>= 2: its later epochs too)")
    ap.add_argument("--repeats", type=int, default=2,
                    help="trainer runs of each checkout with --baseline")
    ap.add_argument("--step-costs", action="store_true",
                    help="with --baseline: CPU and wall time per sample of --steps trainer "
                    "steps per stage instead of whole epochs (steadier on a shared machine)")
    ap.add_argument("--trainer-only", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.stage2_epochs < 1:
        ap.error("--stage2-epochs must be >= 1")
    torch.set_num_threads(args.threads)
    if args.trainer_only and args.step_costs:
        print(json.dumps(step_costs(args.dataset, args.batch_size, args.steps)))
        return
    if args.trainer_only:  # the subprocess of --baseline: one JSON line
        print(json.dumps(trainer_run(args.dataset, args.batch_size, args.vision, args.scene,
                                     args.stage2_epochs)[0]))
        return

    peak = matmul_gflops()
    if args.baseline is not None:
        compare(args, peak)
        return
    res, model = trainer_run(args.dataset, args.batch_size, args.vision, args.scene,
                             args.stage2_epochs)
    ours = res["samples_per_s"]
    images = args.vision != "none"
    rows = res["rows"]
    loader = DataLoader(AnchorDataset(args.dataset, "train", images=images),
                        batch_size=args.batch_size,
                        shuffle=True, generator=torch.Generator().manual_seed(0))
    print(f"{rows} train rows, batch {args.batch_size}, {args.threads} threads, vision "
          f"{args.vision}, scene {args.scene}; "
          f"float32 matmul (1024^3) {peak:.1f} GFLOP/s; load average {_load()}")
    print("| stage | trainer samples/s | plain loop samples/s | ratio | GFLOP per sample "
          "| trainer share of matmul peak |")
    print("|---|---|---|---|---|---|")
    plains = {stage: plain_loop(model, loader, int(stage), args.steps) for stage in ("1", "2")}
    for key in _stage_keys(ours):
        stage = key[0]
        plain = plains[stage]
        fl = res["flops_per_sample"].get(stage, float("nan"))
        share = ours[key] * fl / 1e9 / peak
        print(f"| {_STAGE_NAMES[key]} | {ours[key]:.1f} | {plain:.1f} | {ours[key] / plain:.2f} | "
              f"{fl / 1e9:.3f} | {100 * share:.1f} % |")


if __name__ == "__main__":
    main()

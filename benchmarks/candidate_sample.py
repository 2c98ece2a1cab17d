"""Stage 2 of a decision-``none`` run on every candidate against a sampled subset of them.

    python benchmarks/candidate_sample.py RUN DATASET [--sample 12] [--steps 40] [--rounds 3]

``RUN``: a trained run (its backbone, decision head and DARF give the model; only DARF trains,
as in stage 2). Times optimizer steps of ``stage2_loss`` (forward, backward, AdamW) on the same
batches of DATASET's train split, with ``candidate_sample`` 0 (all K candidates, what the
decision ``none`` trains on otherwise) and ``--sample`` S, alternating in rounds in one process,
from the trainer's cached stage-2 context (the frozen parts run once per batch, before the
clock). Prints steps/s of each and their ratio; the trainer's stage 2 does the same per step.
"""

from __future__ import annotations

import argparse
import copy
import time

import torch
from torch.utils.data import DataLoader

from anchortools.dataset.torch_dataset import AnchorDataset
from anchortools.model.run import load_run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("dataset")
    ap.add_argument("--sample", type=int, default=12)
    ap.add_argument("--steps", type=int, default=40, help="optimizer steps per round and setting")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    tr = load_run(args.run)
    base = tr.model
    k = base.config.num_candidates
    if args.sample >= k:
        raise SystemExit(f"error: {args.run}: its rows carry {k} candidates; --sample "
                         f"{args.sample} samples nothing (a decision-none run has K)")
    loader = DataLoader(AnchorDataset(args.dataset, "train"), batch_size=args.batch_size,
                        shuffle=True, generator=torch.Generator().manual_seed(0))
    batches = []
    with torch.no_grad():
        for i, b in enumerate(loader):
            if i == args.steps:
                break
            pb = tr.processor(b)
            batches.append((pb, base.stage2_context(pb)))
    models = {}
    for s in (0, args.sample):
        m = copy.deepcopy(base)
        m.config.candidate_sample = s
        for p in m.parameters():
            p.requires_grad_(False)
        for p in m.darf.parameters():
            p.requires_grad_(True)
        m.train()
        models[s] = (m, torch.optim.AdamW(m.darf.parameters(), 1e-4))
    times: dict[int, float] = {s: 0.0 for s in models}
    for r in range(args.rounds + 1):  # round 0 warms up
        for s, (m, opt) in models.items():
            gen = torch.Generator().manual_seed(r)
            t0 = time.perf_counter()
            for pb, ctx in batches:
                loss, _ = m.stage2_loss(pb, generator=gen, context=ctx)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
            if r:
                times[s] += time.perf_counter() - t0
    n = args.rounds * len(batches)
    sps = {s: n / t for s, t in times.items()}
    print(f"run {args.run}: K = {k} candidates per row, batch {args.batch_size}, "
          f"{len(batches)} batches x {args.rounds} rounds, torch threads "
          f"{torch.get_num_threads()}")
    print(f"stage 2, all {k} candidates:   {sps[0]:.2f} steps/s")
    print(f"stage 2, {args.sample} sampled candidates: {sps[args.sample]:.2f} steps/s")
    print(f"ratio: {sps[args.sample] / sps[0]:.2f}x")


if __name__ == "__main__":
    main()

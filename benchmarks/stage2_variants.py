"""Retrain stage 2 (DARF) on a run's frozen stage-1 backbone with other decoder settings, and
report open-loop ADE on a split beside the baselines of the same rows.

    python benchmarks/stage2_variants.py RUN DATASET --set flow_supervision=matched \
        --set darf_anchor_state=false --epochs 15 --lr 1e-3

Isolates the decoder: every variant reads the same backbone and decision, trains for the same
steps, and is scored on the same rows with constant velocity, the backbone's top-1 anchor and
the oracle nearest anchor (an upper bound) beside it. Used for the table in docs/model.md.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch
from torch.utils.data import DataLoader

from anchortools.dataset.torch_dataset import AnchorDataset
from anchortools.evaluate.baselines import constant_velocity
from anchortools.model.darf import DARF
from anchortools.model.run import load_run
from anchortools.train.config import TrainConfig


def _value(text: str) -> object:
    try:
        return json.loads(text)
    except ValueError:
        return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run")
    ap.add_argument("dataset")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="ModelConfig override (JSON value), repeatable")
    ap.add_argument("--epochs", type=int, default=15)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--split", default="test")
    ap.add_argument("--refit-norm", action="store_true",
                    help="refit the flow normalisation for the (overridden) supervision")
    args = ap.parse_args()

    tr = load_run(args.run)
    model = tr.model
    for item in args.set:
        key, _, val = item.partition("=")
        setattr(model.config, key, _value(val))
    c = model.config
    train = AnchorDataset(args.dataset, "train")
    if args.refit_norm:  # the trainer's rule for this config's supervision
        from anchortools.train.calibrate import fit_flow_normalisation

        fitted = fit_flow_normalisation(train.data, tr.anchors, c.flow, c.flow_supervision,
                                        c.num_candidates, c.flow_space, c.flow_variance)
        c.flow_basis = None
        for key, val in fitted.items():
            setattr(c, key, val)
        model.flow_norm = model._flow_norm(c)
    torch.manual_seed(args.seed)
    model.darf = DARF(model.backbone.hidden_size, c.steps, c.hidden, c.heads, c.darf_layers,
                      ego_features=1 + 2 * c.history_steps + 4 if c.darf_ego_token else 0,
                      anchor_offset=c.darf_anchor_offset, anchor_state=c.darf_anchor_state,
                      ego_film=c.darf_ego_film)
    for p in model.parameters():
        p.requires_grad_(False)
    for p in model.darf.parameters():
        p.requires_grad_(True)
    loader = DataLoader(train, batch_size=args.batch_size, shuffle=True,
                        generator=torch.Generator().manual_seed(args.seed))
    opt = torch.optim.AdamW(model.darf.parameters(), args.lr, weight_decay=0.01)
    total, step = args.epochs * len(loader), 0
    schedule = TrainConfig()
    gen = torch.Generator().manual_seed(args.seed)
    for epoch in range(args.epochs):
        model.train()
        flow_l1 = 0.0
        for batch in loader:
            for g in opt.param_groups:  # the trainer's schedule: warm-up, cosine to 10 %
                g["lr"] = args.lr * schedule.lr_factor(step, total)
            loss, logs = model.stage2_loss(tr.processor(batch), generator=gen)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            flow_l1 += logs["flow_l1"]
        print(f"epoch {epoch + 1}: flow_l1 {flow_l1 / len(loader):.4f}", flush=True)
    model.eval()
    anchors = torch.as_tensor(tr.anchors)
    rows = AnchorDataset(args.dataset, args.split)
    for noise, selection in ((1.0, "confidence"), (0.0, "confidence"), (0.0, "joint")):
        out: dict[str, list[torch.Tensor]] = {k: [] for k in
                                              ("model", "top1", "cv", "oracle")}
        plans: list[np.ndarray] = []
        kinds: list[str] = []
        with torch.no_grad():
            for b in DataLoader(rows, batch_size=128):
                p = model.predict(tr.processor(b), generator=torch.Generator().manual_seed(0),
                                  noise_scale=noise, selection=selection)
                gt = b["trajectory"].float()
                cv = torch.as_tensor(constant_velocity(b["speed"].numpy(), gt.shape[1], tr.dt),
                                     dtype=torch.float32)
                for name, x in (("model", p.trajectory), ("top1", anchors[p.topm_ids[:, 0]]),
                                ("cv", cv), ("oracle", anchors[b["anchor_id"]])):
                    out[name].append((x - gt).norm(dim=-1).mean(-1))
                kinds += list(b["kind"])
                plans.append(p.trajectory.numpy())
        k = np.asarray(kinds)
        from anchortools.evaluate.comfort import comfort_pass

        ok = comfort_pass(np.concatenate(plans), tr.dt)["all"]
        r = {name: torch.cat(v).numpy() for name, v in out.items()}
        for group, sel in (("expert", k != "dream"), ("dream", k == "dream")):
            print(f"noise {noise} {selection:<10} {group:<6} n {int(sel.sum()):>5} "
                  + " ".join(f"{name} {v[sel].mean():.3f}" for name, v in r.items())
                  + f" comfort(unfiltered) {ok[sel].mean():.3f}")


if __name__ == "__main__":
    main()

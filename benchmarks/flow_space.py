"""Where a flow's plans jerk: project an eval's plans onto the k leading principal shapes of the
flow's training targets and report ADE and comfort per k, beside the ground truth and the
chosen anchor of the same rows (expert rows).

If the projection keeps the ADE and raises the comfort pass rate, the jerk lives in the shapes
that vary little across the training rows — what no input predicts — and a flow that generates
only the leading shapes (``flow_space="principal"``) does not produce it.

    python benchmarks/flow_space.py RUN.eval RUN DATASET [--ranks 3,4,6,8,12,16]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    from anchortools.dataset.torch_dataset import AnchorDataset
    from anchortools.evaluate.comfort import comfort_pass
    from anchortools.model.flow import fit_flow_basis
    from anchortools.train.calibrate import flow_targets

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("eval_dir", type=Path)
    ap.add_argument("run", type=Path)
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--ranks", default="3,4,6,8,12,16")
    args = ap.parse_args()

    man = json.loads((args.run / "manifest.json").read_text())
    mc = man["parameters"]["model"]
    anchors = np.load(args.run / "anchors.npy").astype(np.float64)
    dt = float(mc.get("dt", 0.25))
    train = AnchorDataset(args.dataset, "train")
    m = mc["top_m"] if mc.get("flow_supervision", "matched") == "topm" else 1
    x = flow_targets(train.data, anchors, mc["flow"], mc.get("flow_supervision", "matched"), m)
    center, full = fit_flow_basis(x, variance=1.0)
    center = np.asarray(center)
    q = np.reshape(full, (-1, center.size))  # orthonormal rows: the principal shapes
    var = (((x.reshape(len(x), -1) - center) @ q.T) ** 2).mean(0)
    share = np.cumsum(var) / var.sum()

    z = np.load(args.eval_dir / "predictions.npz")
    expert = z["kind"] != "dream"
    rows = np.arange(int(expert.sum()))
    pred = z["trajectory"][expert].astype(np.float64)
    gt = z["gt"][expert].astype(np.float64)
    chosen = z["chosen"][expert]
    anc = anchors[z["topm_ids"][expert][rows, chosen]]
    base = anc if mc["flow"] != "full" else 0.0 * anc
    d = (pred - base).reshape(len(pred), -1) - center

    def line(name: str, p: np.ndarray) -> None:
        ade = float(np.linalg.norm(p - gt, axis=-1).mean())
        c = float(comfort_pass(p, dt, "savgol")["all"].mean())
        u = float(comfort_pass(p, dt, "finite")["all"].mean())
        print(f"| {name} | {ade:.3f} | {c:.3f} | {u:.3f} |")

    print(f"{len(pred)} expert rows of {args.eval_dir}; flow targets: {len(x)} "
          f"({mc['flow']}, {mc.get('flow_supervision', 'matched')})")
    print("| plan | ADE (m) | comfort | comfort unfiltered |")
    print("|---|---|---|---|")
    line("the run's plans", pred)
    for k in [int(v) for v in args.ranks.split(",")]:
        k = min(k, len(q))
        p = base + (center + (d @ q[:k].T) @ q[:k]).reshape(pred.shape)
        line(f"projected on {k} shapes ({100 * share[k - 1]:.2f} % of the variance)", p)
    line("its chosen anchor", anc)
    line("ground truth", gt)


if __name__ == "__main__":
    main()

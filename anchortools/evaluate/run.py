"""The ``eval`` stage: predict a split with a trained run and write the report folder.

Report folder: ``metrics.json`` (every number with its protocol), ``summary.md``,
``predictions.npz`` (what the metrics were computed from, per sample), ``trajectories.png``,
``ade_hist.png`` and ``manifest.json`` (kind ``"eval"``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import InputError
from anchortools.evaluate import metrics as M
from anchortools.evaluate.report import plot_ade_hist, plot_trajectories, summary_markdown
from anchortools.schema import FORMAT_VERSION
from anchortools.store import OutputDir, file_sha256, write_manifest

__all__ = ["compute_report", "evaluate", "predict_split"]

PARTS = ("backbone", "decision", "darf")


def predict_split(
    trained: Any, dataset: Any, batch_size: int, flow_steps: int | None, device: Any,
    progress: bool | None = None,
) -> dict[str, np.ndarray]:
    """Run ``predict`` over a dataset; per-sample arrays plus per-part seconds per sample."""
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from anchortools.train.loop import move_batch

    keys = ("trajectory", "candidates", "confidence", "anchor_logits", "topm_ids", "chosen")
    out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for k in ("gt", "anchor_id", "agents", "agents_mask", "sample_id", "kind", "speed"):
        out[k] = []
    lat: dict[str, list[np.ndarray]] = {p: [] for p in (*PARTS, "total")}
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    model = trained.model
    with torch.no_grad():
        for batch in tqdm(loader, desc="eval", disable=None if progress is None else not progress,
                          leave=False):
            b = move_batch(batch, device)
            t0 = time.perf_counter()
            pred = model.predict(b, flow_steps=flow_steps)
            wall = time.perf_counter() - t0
            bs = len(batch["anchor_id"])
            for k in keys:
                out[k].append(getattr(pred, k).detach().float().cpu().numpy()
                              if k not in ("topm_ids", "chosen")
                              else getattr(pred, k).detach().cpu().numpy())
            out["gt"].append(batch["trajectory"].numpy())
            for k in ("anchor_id", "agents", "agents_mask", "speed"):
                out[k].append(batch[k].numpy())
            out["sample_id"].append(np.array(batch["sample_id"], dtype=str))
            out["kind"].append(np.array(batch["kind"], dtype=str))
            timings = dict(getattr(model, "timings", {}) or {})
            for p in PARTS:
                if p in timings:
                    lat[p].append(np.full(bs, float(timings[p]) / bs))
            lat["total"].append(np.full(bs, wall / bs))
    res = {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}
    for p, v in lat.items():
        res[f"latency_{p}"] = np.concatenate(v) if v else np.zeros(0)
    return res


def compute_report(
    preds: dict[str, np.ndarray], labels: list[str], dt: float, decision: str = "ar"
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """``(metrics dict, per-sample arrays)`` from saved predictions (pure numpy).

    Without a decision head (``decision="none"``) there are no anchor logits and every anchor
    is a candidate, so the anchor accuracies are left out.
    """
    gt = preds["gt"]
    steps = gt.shape[1]
    has_head = decision != "none"
    ps = M.per_sample(
        preds["trajectory"], gt, dt,
        candidates=preds["candidates"],
        anchor_logits=preds["anchor_logits"] if has_head else None,
        topm_ids=preds["topm_ids"] if has_head else None, anchor_id=preds["anchor_id"],
        agents=preds["agents"], agents_mask=preds["agents_mask"],
    )
    lab = [labels[int(a)] for a in preds["anchor_id"]]
    latency = M.latency_stats(
        {p: preds[f"latency_{p}"] for p in (*PARTS, "total") if len(preds[f"latency_{p}"])}
    )
    metrics = {
        "format_version": FORMAT_VERSION,
        "protocols": M.PROTOCOLS,
        "steps": int(steps),
        "dt": float(dt),
        "horizon_s": float(steps * dt),
        "horizons": M.horizon_steps(steps, dt)[0],
        "overall": M.aggregate(ps, steps, dt),
        "by_maneuver": M.by_label(ps, lab, steps, dt),
        "by_kind": M.by_label(ps, [str(k) for k in preds["kind"]], steps, dt),
        "latency": latency,
    }
    return metrics, ps


def evaluate(
    run_dir: str | Path,
    dataset_dir: str | Path,
    out: str | Path,
    split: str = "test",
    flow_steps: int | None = 2,
    batch_size: int = 64,
    device: str = "cpu",
    overwrite: bool = False,
    progress: bool | None = None,
    n_plots: int = 6,
) -> dict[str, Any]:
    """Evaluate ``run_dir``'s last checkpoint on ``dataset_dir``'s ``split``; returns metrics.

    Raises:
        InputError: not a run, a dataset built with another codebook, an empty split, or an
            existing report folder without ``overwrite``.
    """
    import torch

    from anchortools.dataset.reader import read_info
    from anchortools.dataset.torch_dataset import AnchorDataset
    from anchortools.train.restore import load_run

    if flow_steps is not None and flow_steps < 1:
        raise InputError(out, f"flow_steps must be >= 1, got {flow_steps}")
    if batch_size < 1:
        raise InputError(out, f"batch_size must be >= 1, got {batch_size}")
    dataset_dir, run_dir = Path(dataset_dir), Path(run_dir)
    info = read_info(dataset_dir)
    OutputDir(out, overwrite=overwrite)  # refuse an existing report before the work
    try:
        dev = torch.device(device)
    except RuntimeError as err:
        raise InputError(out, f"bad device {device!r}: {err}") from None
    trained = load_run(run_dir, dev)
    if info["codebook"]["sha256"] != trained.codebook_sha256:
        raise InputError(dataset_dir, "dataset was built with another codebook than the run's")
    frame = info.get("frame", "rep103")
    if frame != trained.frame:
        raise InputError(
            dataset_dir / "info.json",
            f"dataset is in the {frame!r} frame, the run {run_dir} was trained in "
            f"{trained.frame!r} (make the dataset with --frame {trained.frame})",
        )
    ds = AnchorDataset(dataset_dir, split)
    if len(ds) == 0:
        raise InputError(dataset_dir, f"split {split!r} is empty")
    t0 = time.perf_counter()
    torch.manual_seed(0)  # the flow's noise: the same report for the same run
    preds = predict_split(trained, ds, batch_size, flow_steps, dev, progress)
    metrics, ps = compute_report(preds, trained.labels, trained.dt,
                                 trained.model_config.decision)
    metrics.update(split=split, flow_steps=flow_steps, device=str(dev),
                   model=trained.model_config.to_dict())
    wall = time.perf_counter() - t0
    with OutputDir(out, overwrite=overwrite) as tmp:
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        np.savez_compressed(tmp / "predictions.npz", **preds)
        (tmp / "summary.md").write_text(summary_markdown(metrics, run_dir, dataset_dir))
        plot_trajectories(tmp / "trajectories.png", preds, trained.anchors, n_plots)
        plot_ade_hist(tmp / "ade_hist.png", ps["ade"])
        ck = run_dir / "checkpoints" / "last"
        write_manifest(
            tmp, "eval",
            parameters={"split": split, "flow_steps": flow_steps, "batch_size": batch_size,
                        "device": str(dev)},
            inputs={
                "run": {"path": str(run_dir.absolute()),
                        "weights_sha256": file_sha256(ck / "model.safetensors"),
                        "state_sha256": file_sha256(ck / "state.json")},
                "dataset": {"path": str(dataset_dir.absolute()),
                            "info_sha256": file_sha256(dataset_dir / "info.json")},
            },
            counts={"samples": len(preds["gt"])},
            wall_s=wall,
            warnings=[],
        )
    return metrics

"""The ``eval`` stage: predict a split with a trained run and write the report folder.

Report folder: ``metrics.json`` (every number with its protocol; the model and the baselines of
:mod:`anchortools.evaluate.baselines` on the same rows, split into expert and dream rows and by
``nav_source`` where the dataset has it; DARF's sample spread; latency per frame at batch 1 and
throughput at the eval batch size), ``summary.md``, ``predictions.npz`` (what the metrics were
computed from, per sample), ``trajectories.png``, ``ade_hist.png`` and ``manifest.json`` (kind
``"eval"``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from anchortools.errors import InputError
from anchortools.evaluate import metrics as M
from anchortools.evaluate.baselines import BASELINES, MODEL, baseline_plans
from anchortools.evaluate.latency import frame_latency, throughput
from anchortools.evaluate.report import plot_ade_hist, plot_trajectories, summary_markdown
from anchortools.evaluate.spread import draw_samples, spread_stats
from anchortools.schema import FORMAT_VERSION
from anchortools.store import OutputDir, file_sha256, write_manifest

__all__ = ["compute_report", "evaluate", "predict_split", "read_nav_source"]


def predict_split(
    trained: Any, dataset: Any, batch_size: int, flow_steps: int | None, device: Any,
    progress: bool | None = None,
) -> dict[str, np.ndarray]:
    """Run ``predict`` over a dataset: per-sample arrays, plus ``batch_wall_s`` (seconds of
    each batch's predict call) and ``batch_rows`` (its rows) for the throughput."""
    import torch
    from torch.utils.data import DataLoader

    from anchortools.model.build import move_batch
    from anchortools.progress import progress_bar

    keys = ("trajectory", "candidates", "confidence", "anchor_logits", "topm_ids", "chosen")
    out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for k in ("gt", "anchor_id", "agents", "agents_mask", "sample_id", "kind", "speed"):
        out[k] = []
    walls: list[float] = []
    rows: list[int] = []
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False)
    model = trained.model
    with torch.no_grad():
        for batch in progress_bar(loader, desc="eval", unit="batch", enabled=progress):
            b = move_batch(trained.processor(batch), device)
            _sync(device)
            t0 = time.perf_counter()
            pred = model.predict(b, flow_steps=flow_steps)
            _sync(device)
            walls.append(time.perf_counter() - t0)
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
            rows.append(bs)
    res = {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}
    res["batch_wall_s"] = np.asarray(walls, np.float64)
    res["batch_rows"] = np.asarray(rows, np.int64)
    return res


def _sync(device: Any) -> None:
    import torch

    dev = torch.device(device)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def read_nav_source(dataset_dir: str | Path, split: str) -> np.ndarray | None:
    """The split's ``nav_source`` column (``"route"`` / ``"driven"``) in row order, or ``None``
    when some part of the split does not carry it (datasets built before it existed)."""
    import pyarrow.parquet as pq

    from anchortools.dataset.reader import split_files

    files = split_files(dataset_dir, split)
    if not files or any("nav_source" not in pq.read_schema(f).names for f in files):
        return None
    vals = [pq.read_table(f, columns=["nav_source"]).column("nav_source").to_pylist()
            for f in files]
    return np.array([str(v) for part in vals for v in part], dtype=str)


def compute_report(
    preds: dict[str, np.ndarray], labels: list[str], dt: float, decision: str = "ar",
    anchors: np.ndarray | None = None, nav_source: np.ndarray | None = None,
    latency_s: dict[str, np.ndarray] | None = None, throughput_info: dict[str, Any] | None = None,
    spread_samples: np.ndarray | None = None,
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """``(metrics dict, the model's per-sample arrays)`` from saved predictions (pure numpy).

    Without a decision head (``decision="none"``) there are no anchor logits and every anchor
    is a candidate, so the anchor accuracies and the top-1 anchor baseline are left out.
    ``methods`` scores the model and constant velocity, with ``anchors`` also the anchor
    baselines; ``nav_source`` adds ``by_nav_source`` groups; ``latency_s`` (per-frame
    seconds per part, :func:`~anchortools.evaluate.latency.frame_latency`), ``throughput_info``
    and ``spread_samples`` (``(N, S, T, 2)`` for the chosen anchors) fill ``latency``,
    ``throughput`` and ``sample_spread``.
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
    kinds = [str(k) for k in preds["kind"]]
    methods: dict[str, Any] = {"model": {**MODEL, **M.row_groups(ps, kinds, steps, dt,
                                                                 nav_source)}}
    for name, plan in baseline_plans(preds, anchors, dt, decision).items():
        bps = M.per_sample(plan["trajectory"], gt, dt, candidates=plan["candidates"],
                           agents=preds["agents"], agents_mask=preds["agents_mask"])
        desc, upper = BASELINES[name]
        methods[name] = {"description": desc, "upper_bound": upper,
                         **M.row_groups(bps, kinds, steps, dt, nav_source)}
    metrics: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "protocols": M.PROTOCOLS,
        "steps": int(steps),
        "dt": float(dt),
        "horizon_s": float(steps * dt),
        "horizons": M.horizon_steps(steps, dt)[0],
        "overall": M.aggregate(ps, steps, dt),
        "by_maneuver": M.by_label(ps, lab, steps, dt),
        "by_kind": M.by_label(ps, kinds, steps, dt),
        "methods": methods,
        "latency": M.latency_stats(latency_s or {}),
    }
    if latency_s:
        metrics["latency_frames"] = len(latency_s.get("total", ()))
    if throughput_info is not None:
        metrics["throughput"] = throughput_info
    if spread_samples is not None and anchors is not None:
        n = len(gt)
        ids = np.asarray(preds["topm_ids"])[np.arange(n), np.asarray(preds["chosen"])]
        a = np.asarray(anchors, np.float64)[ids]
        dream = np.asarray(kinds) == "dream"
        metrics["sample_spread"] = {
            name: spread_stats(spread_samples[m], a[m], gt[m])
            for name, m in (("all", np.ones(n, bool)), ("expert", ~dream), ("dream", dream))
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
    spread_samples: int = 8,
    latency_frames: int = 32,
    latency_warmup: int = 3,
    threads: int | None = None,
) -> dict[str, Any]:
    """Evaluate ``run_dir``'s last checkpoint on ``dataset_dir``'s ``split``; returns metrics.

    ``spread_samples`` extra predict passes (0: none) give DARF's sample spread;
    ``latency_frames`` rows are predicted one at a time (after ``latency_warmup``) for the
    latency per frame. ``threads`` sets torch's intra-op threads (default: torch's own); on a
    shared CPU one thread gives a steadier batch-1 latency.

    Raises:
        InputError: not a run, a dataset built with another codebook, an empty split, a
            negative count, or an existing report folder without ``overwrite``.
    """
    import torch

    from anchortools.dataset.reader import read_info
    from anchortools.dataset.torch_dataset import AnchorDataset
    from anchortools.model.run import load_run

    if flow_steps is not None and flow_steps < 1:
        raise InputError(out, f"flow_steps must be >= 1, got {flow_steps}")
    if batch_size < 1:
        raise InputError(out, f"batch_size must be >= 1, got {batch_size}")
    for name, v in (("spread_samples", spread_samples), ("latency_frames", latency_frames),
                    ("latency_warmup", latency_warmup)):
        if v < 0:
            raise InputError(out, f"{name} must be >= 0, got {v}")
    if threads is not None and threads < 1:
        raise InputError(out, f"threads must be >= 1, got {threads}")
    dataset_dir, run_dir = Path(dataset_dir), Path(run_dir)
    info = read_info(dataset_dir)
    # refuse a bad -o before the work
    OutputDir(out, overwrite=overwrite, inputs=[run_dir, dataset_dir], kind="eval")
    try:
        dev = torch.device(device)
    except RuntimeError as err:
        raise InputError(out, f"bad device {device!r}: {err}") from None
    if threads is not None:
        torch.set_num_threads(threads)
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
    cfg = trained.model_config
    ds = AnchorDataset(dataset_dir, split, images=cfg.vision != "none")
    if len(ds) == 0:
        raise InputError(dataset_dir, f"split {split!r} is empty")
    if cfg.vision != "none" and ds.num_frames < cfg.num_frames:
        raise InputError(dataset_dir / "info.json",
                         f"the run reads {cfg.num_frames} camera frame(s) per row (vision "
                         f"{cfg.vision}), the dataset has {ds.num_frames} (make it with "
                         f"make-dataset --images and {cfg.history_frames} history frames)"
                         if ds.num_frames else
                         f"has no camera images: the run {run_dir} reads them (vision "
                         f"{cfg.vision}); make the dataset with make-dataset --images")
    t0 = time.perf_counter()
    torch.manual_seed(0)  # the flow's noise: the same report for the same run
    preds = predict_split(trained, ds, batch_size, flow_steps, dev, progress)
    nav = read_nav_source(dataset_dir, split)
    if nav is not None and len(nav) != len(preds["gt"]):
        raise InputError(dataset_dir, f"nav_source has {len(nav)} values for "
                                      f"{len(preds['gt'])} rows of split {split!r}")
    spread = None
    if spread_samples:
        chosen_ids = preds["topm_ids"][np.arange(len(preds["gt"])), preds["chosen"]]
        spread = draw_samples(trained, ds, chosen_ids, spread_samples, batch_size, flow_steps,
                              dev, seed=0, progress=progress)
        preds["spread_samples"] = spread.astype(np.float32)
    if nav is not None:
        preds["nav_source"] = nav
    lat = frame_latency(trained, ds, flow_steps, dev, latency_frames, latency_warmup)
    metrics, ps = compute_report(
        preds, trained.labels, trained.dt, trained.model_config.decision,
        anchors=trained.anchors, nav_source=nav, latency_s=lat,
        throughput_info=throughput(preds["batch_wall_s"], len(preds["gt"]), batch_size),
        spread_samples=spread,
    )
    metrics.update(split=split, flow_steps=flow_steps, device=str(dev),
                   model=trained.model_config.to_dict(), latency_threads=torch.get_num_threads())
    preds.update({f"latency_{k}": v for k, v in lat.items()})
    wall = time.perf_counter() - t0
    with OutputDir(out, overwrite=overwrite, inputs=[run_dir, dataset_dir], kind="eval") as tmp:
        (tmp / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        # numpy's stub: a ** dict might name the keyword allow_pickle (a bool)
        np.savez_compressed(tmp / "predictions.npz", **preds)  # type: ignore[arg-type]
        (tmp / "summary.md").write_text(summary_markdown(metrics, run_dir, dataset_dir))
        plot_trajectories(tmp / "trajectories.png", preds, trained.anchors, n_plots,
                          trained.dt)
        plot_ade_hist(tmp / "ade_hist.png", ps["ade"])
        ck = trained.checkpoint  # the weights eval read (best, else last)
        write_manifest(
            tmp, "eval",
            parameters={"split": split, "flow_steps": flow_steps, "batch_size": batch_size,
                        "device": str(dev), "spread_samples": spread_samples,
                        "latency_frames": latency_frames, "latency_warmup": latency_warmup,
                        "threads": torch.get_num_threads()},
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

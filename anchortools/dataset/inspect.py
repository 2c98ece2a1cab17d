"""Describe a store folder: a dataset in detail (counts, a few rows), other kinds briefly."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from anchortools.dataset.reader import iter_batches, read_info, split_files
from anchortools.dataset.split import SPLITS
from anchortools.errors import InputError
from anchortools.store import parquet_schema, read_manifest

__all__ = ["describe", "format_description"]


def describe(folder: str | Path, rows: int = 5, plot: str | Path | None = None) -> dict[str, Any]:
    """A JSON-able description of a store; for a dataset also ``rows`` example rows and an
    optional PNG of them (``plot``).

    Raises:
        InputError: not a store (neither ``info.json`` nor ``manifest.json``).
    """
    folder = Path(folder)
    if not (folder / "info.json").is_file():
        man = read_manifest(folder)
        if plot is not None:
            raise InputError(
                folder, f"--plot draws dataset rows; this is a {man.get('kind')!r} store"
            )
        keep = ("kind", "format_version", "created", "counts", "spec", "K", "warnings")
        return {"path": str(folder), **{k: man[k] for k in keep if k in man}}
    info = read_info(folder)
    try:
        return _describe_dataset(folder, info, rows, plot)
    except (KeyError, TypeError, AttributeError) as err:
        raise InputError(folder / "info.json", f"malformed dataset info: missing {err}") from None


#: What an example row shows.
_EXAMPLE_COLUMNS = ("sample_id", "kind", "instruction_type", "prompt", "answer", "anchor_id",
                    "anchor_dist", "agents_mask", "frame_ref", "trajectory")


def _describe_dataset(
    folder: Path, info: dict[str, Any], rows: int, plot: str | Path | None
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "path": str(folder),
        "kind": "dataset",
        "format_version": info["format_version"],
        "rows": info["rows"],
        "spec": info["spec"],
        "codebook": {k: info["codebook"][k] for k in ("sha256", "K", "top_n", "gamma")},
        "splits": {
            s: {k: info["splits"][s][k] for k in ("rows", "kind", "instruction_type", "safe")}
            | {"logs": len(info["splits"][s]["logs"])}
            for s in SPLITS
        },
        "warnings": info.get("warnings", []),
        "images": info.get("images"),
        "examples": [],
    }
    split = next((s for s in SPLITS if split_files(folder, s)), None)
    if split is None or (rows <= 0 and plot is None):
        return out
    parquet_schema(split_files(folder, split)[0], _EXAMPLE_COLUMNS)
    batch = next(iter_batches(folder, split, max(rows, 6)))
    for i in range(min(rows, len(batch["kind"]))):
        out["examples"].append(
            {
                "split": split,
                "sample_id": str(batch["sample_id"][i]),
                "kind": str(batch["kind"][i]),
                "instruction_type": batch["instruction_type"][i],
                "prompt": str(batch["prompt"][i]),
                "answer": str(batch["answer"][i]),
                "anchor_id": int(batch["anchor_id"][i]),
                "anchor_dist": round(float(batch["anchor_dist"][i]), 3),
                "agents": int(np.asarray(batch["agents_mask"][i]).sum()),
                "frame_ref": batch["frame_ref"][i],
            }
        )
        if "image" in batch:
            from anchortools.images import decode_image

            cell = batch["image"][i]
            img = decode_image(cell["bytes"])
            out["examples"][-1]["image"] = {
                "size": [int(img.shape[1]), int(img.shape[0])], "bytes": len(cell["bytes"]),
                "missing": bool(batch["image_missing"][i]),
            }
    if plot is not None:
        from anchortools.dataset.plot import plot_rows

        anchors = None
        cb = Path(info["codebook"]["path"]) / "anchors.npy"
        if cb.is_file():
            anchors = np.load(cb)
        out["plot"] = str(plot_rows(_pick_varied(folder, split), anchors, plot))
    return out


def _pick_varied(folder: Path, split: str) -> dict[str, Any]:
    """Up to six rows of the split's first 2048, one per kind (and dream instruction)."""
    b = next(iter_batches(folder, split, 2048))
    seen: dict[str, int] = {}
    for i, (k, it) in enumerate(zip(b["kind"], b["instruction_type"], strict=True)):
        key = f"{k}/{it if k == 'dream' else ''}"
        if key not in seen:
            seen[key] = i
    idx = list(seen.values())[:6]
    return {k: (v[idx] if isinstance(v, np.ndarray) else [v[j] for j in idx]) for k, v in b.items()}


def format_description(desc: dict[str, Any]) -> str:
    """Human-readable text of :func:`describe`'s output."""
    lines = [f"{desc['path']}: {desc.get('kind')} (format_version {desc.get('format_version')})"]
    if desc.get("kind") != "dataset":
        for k in ("counts", "spec", "K"):
            if k in desc:
                lines.append(f"  {k}: {desc[k]}")
        return "\n".join(lines)
    cb = desc["codebook"]
    lines.append(f"  rows: {desc['rows']}  codebook K={cb['K']} sha256={str(cb['sha256'])[:12]}")
    for s, v in desc["splits"].items():
        kinds = ", ".join(f"{k}={c}" for k, c in v["kind"].items())
        lines.append(f"  {s}: {v['rows']} rows from {v['logs']} log(s)  [{kinds}]")
    im = desc.get("images")
    if im:
        lines.append(f"  images: {im['size'][0]}x{im['size'][1]} {im['format']}, "
                     f"{im['rows_with_image']} rows with a frame, {im['rows_blank']} blank, "
                     f"{im['rows_dropped']} dropped, history {im['history_frames']}")
    for w in desc["warnings"]:
        lines.append(f"  warning: {w}")
    for ex in desc["examples"]:
        lines.append(
            f"  - [{ex['split']}] {ex['kind']}"
            + (f"/{ex['instruction_type']}" if ex["instruction_type"] else "")
            + f"  {ex['sample_id']}  agents={ex['agents']}"
            + (f"  image={ex['image']['size'][0]}x{ex['image']['size'][1]}"
               + (" (blank)" if ex["image"]["missing"] else "") if "image" in ex else "")
        )
        lines.append(f"      prompt: {ex['prompt']}")
        lines.append(f"      answer: {ex['answer']}")
    if "plot" in desc:
        lines.append(f"  plot: {desc['plot']}")
    return "\n".join(lines)

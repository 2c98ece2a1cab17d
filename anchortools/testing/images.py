"""Camera frames for a test dataset: the columns ``make-dataset --images`` writes, added to an
existing dataset folder (tests and benchmarks, not the pipeline).

Each row gets ``image`` (:data:`anchortools.images.IMAGE_STRUCT`), ``history_images`` (a list of
``history_frames`` of them, oldest first, only when ``history_frames > 0``) and
``image_missing``; ``info.json`` gets its ``images`` entry. The pixels are synthetic: a
horizontal gradient whose brightness follows the row's speed, plus noise, so that a model could
read something from them; a ``missing`` share of the rows get the black frame and
``image_missing`` true.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchortools.dataset.reader import split_files
from anchortools.dataset.split import SPLITS
from anchortools.images import IMAGE_STRUCT, blank, encode_image

__all__ = ["add_images", "synthetic_frame"]


def synthetic_frame(size: tuple[int, int], level: float, rng: np.random.Generator
                    ) -> np.ndarray:
    """A ``(H, W, 3)`` uint8 frame of ``size = (width, height)``: a gradient scaled by
    ``level`` in [0, 1] plus noise (never all black)."""
    w, h = size
    ramp = np.linspace(0.2, 1.0, w, dtype=np.float32)[None, :, None]
    base = 40.0 + 200.0 * float(np.clip(level, 0.0, 1.0)) * ramp
    noise = rng.normal(0.0, 12.0, (h, w, 3)).astype(np.float32)
    return np.clip(base + noise, 8, 255).astype(np.uint8)


def _cell(arr: np.ndarray, fmt: str) -> dict[str, object]:
    return {"bytes": encode_image(arr, fmt), "path": None}


def add_images(dataset_dir: str | Path, size: tuple[int, int] = (64, 64),
               history_frames: int = 1, missing: float = 0.1, seed: int = 0,
               fmt: str = "jpeg") -> dict[str, object]:
    """Add the image columns to every split of ``dataset_dir`` and ``images`` to its
    ``info.json`` (returned)."""
    dataset_dir = Path(dataset_dir)
    rng = np.random.default_rng(seed)
    for split in SPLITS:
        for f in split_files(dataset_dir, split):
            table = pq.read_table(f)
            speed = np.asarray(table.column("speed").to_numpy(zero_copy_only=False), np.float32)
            cur, hist, miss = [], [], []
            for v in speed:
                level = float(v) / 20.0
                gone = bool(rng.random() < missing)
                frame = blank(size) if gone else synthetic_frame(size, level, rng)
                cur.append(_cell(frame, fmt))
                miss.append(gone)
                hist.append([_cell(synthetic_frame(size, level, rng), fmt)
                             for _ in range(history_frames)])
            table = table.append_column("image", pa.array(cur, IMAGE_STRUCT))
            if history_frames:
                table = table.append_column("history_images",
                                            pa.array(hist, pa.list_(IMAGE_STRUCT)))
            table = table.append_column("image_missing", pa.array(miss, pa.bool_()))
            pq.write_table(table, f)
    info_path = dataset_dir / "info.json"
    info = json.loads(info_path.read_text())
    info["images"] = {"size": list(size), "crop": None, "format": fmt,
                      "quality": 90, "history_frames": int(history_frames)}
    info_path.write_text(json.dumps(info, indent=2) + "\n")
    return info
